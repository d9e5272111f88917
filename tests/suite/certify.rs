//! Tests for certify.
