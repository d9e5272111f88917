//! Fuzzes JSON-document ingest (`riskcert::ingest::read_bytes`; the seeds are
//! `{"metadata": …, "episodes": […]}` documents, plain and gzip-compressed).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = riskcert::ingest::read_bytes(data);
});
