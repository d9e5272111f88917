//! Fuzzes JSONL ingest (`riskcert::ingest::read_bytes`; the seeds are one episode object per
//! line with an optional metadata line, plain and gzip-compressed).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    read(data);
});

/// Reads `data`, and formats the error as a user would see it: its `Display` must not
/// panic either.
fn read(data: &[u8]) {
    if let Err(e) = riskcert::ingest::read_bytes(data) {
        std::hint::black_box(e.to_string());
    }
}
