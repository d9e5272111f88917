//! Tests for ingest.
