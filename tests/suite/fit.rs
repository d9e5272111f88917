//! Tests for fit.
