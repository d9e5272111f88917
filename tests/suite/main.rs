//! The one integration-test binary: every module below is a group of black-box tests.

mod common;

mod api;
mod bounds_vectors;
mod certify;
mod cli;
mod fit;
mod gate;
mod ingest;
mod layers;
mod lifecycle;
mod mcap;
mod openapi;
mod schema;
mod service;
mod store;
mod value;
