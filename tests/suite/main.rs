//! The one integration-test binary: every module below is a group of black-box tests.

mod common;

mod bounds_vectors;
mod certify;
mod cli;
mod fit;
mod ingest;
mod mcap;
mod schema;
mod value;
