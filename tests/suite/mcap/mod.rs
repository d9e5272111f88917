//! Tests for MCAP ingest: the protobuf descriptor matches `proto/rollout.proto`; every MCAP
//! form of the same episodes (json or protobuf, uncompressed, zstd or lz4 chunks, with or
//! without summary and indexes, unchunked) decodes to the same `RolloutSet` as JSONL; the
//! Ant fixture gives the same content digest from MCAP as from JSONL; hostile files
//! (truncated, corrupt, unknown compression, bad schemas, out-of-order steps, oversized
//! records, records where MCAP does not allow them) get precise errors without large
//! allocations.
//!
//! By topic: [`descriptor`], [`equivalence`], [`hostile`], [`placement`], [`size_limits`], [`fixture`],
//! [`throughput`], [`fuzz`], [`recorder`]; the files they write come from
//! [`crate::support::mcap_files`].

mod descriptor;
mod equivalence;
mod fixture;
mod fuzz;
mod hostile;
mod placement;
mod recorder;
mod size_limits;
mod throughput;
