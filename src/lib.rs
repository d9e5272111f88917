//! riskcert: PAC-Bayes risk certificates for reinforcement-learning policies.
//!
//! Layers, bottom to top (each uses only those below it):
//! [`bounds`] (pure f64 arithmetic), [`rollout`] and [`ingest`] (the data and its parsers),
//! [`fit`] (the Bayesian value network, the only module that names burn), [`certify`]
//! (portions, targets, stages, the certificate) and [`cli`] (the command line).

pub mod bounds;
pub mod certify;
pub mod cli;
pub mod fit;
pub mod ingest;
pub mod rollout;
