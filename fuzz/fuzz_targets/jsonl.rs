//! Fuzzes JSONL ingest (`riskcert::ingest::read_bytes`; the seeds are one episode object per
//! line with an optional metadata line, plain and gzip-compressed).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = riskcert::ingest::read_bytes(data);
});
