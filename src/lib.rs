//! riskcert: PAC-Bayes risk certificates for reinforcement-learning policies.
//!
//! Layers, bottom to top (each uses only those below it):
//! [`bounds`] (pure f64 arithmetic), [`rollout`] and [`ingest`] (the data and its parsers),
//! [`fit`] (the Bayesian value network, the only module that names burn), [`certify`]
//! (portions, targets, stages, the certificate); the service on top: [`store`] (SQLite or
//! PostgreSQL via sqlx, upload files), [`jobs`] (the worker pool), [`api`] (axum),
//! [`metrics`], [`app`] (the wiring `riskcert serve` and `riskcert worker` share); [`cli`]
//! (the command line).

pub mod api;
pub mod app;
pub mod bounds;
pub mod certify;
pub mod cli;
pub mod fit;
pub mod ingest;
pub mod jobs;
pub mod metrics;
pub mod rollout;
pub mod shown;
pub mod store;
pub mod strict_json;
