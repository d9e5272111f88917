//! The one integration-test binary: every module below is a group of black-box tests.

mod support;

mod api;
mod arriving;
mod bounds_vectors;
mod browser;
mod certify;
mod cli;
mod comparison;
mod deploy;
mod docs;
mod fit;
mod gate;
mod gate_client;
mod gate_service;
mod http_hardening;
mod http_security;
mod ingest;
mod layers;
mod lifecycle;
mod limits;
mod mcap;
mod openapi;
mod order;
mod promotion;
mod scale;
mod schema;
mod selection;
mod service;
mod store;
mod threads;
mod value;
