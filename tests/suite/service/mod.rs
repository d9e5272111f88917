//! Black-box tests of `riskcert serve`: the real binary on loopback with a temporary data
//! directory, driven over HTTP. These are the behaviours a user's trust rests on: durable
//! `202`s, exactly one terminal state and one certificate per job across `kill -9`, graceful
//! drains that release leases, nothing stored for cut-off or invalid uploads, auth.
//!
//! By topic: [`round_trip`], [`uploads`], [`crash`], [`descriptors`], [`environment`], [`connections`], [`disk_full`], [`shutdown`], [`config`],
//! [`load`]; the harness they share is [`crate::support::server`].

mod config;
mod connections;
mod crash;
mod descriptors;
mod disk_full;
mod environment;
mod load;
mod order_key;
mod round_trip;
mod shutdown;
mod uploads;
