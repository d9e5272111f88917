//! Upload bytes → validated `RolloutSet` (JSON, JSONL, gzip), hashing while reading.
