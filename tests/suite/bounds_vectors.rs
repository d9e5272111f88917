//! Tests for bounds_vectors.
