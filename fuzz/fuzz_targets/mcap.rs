//! Fuzzes MCAP ingest through the public entry point: any input must give a `RolloutSet`
//! or an `IngestError`, never a panic, an abort or unbounded memory. Inputs that do not
//! start with the MCAP magic get it prepended, so every run reaches the MCAP reader.
#![no_main]

use libfuzzer_sys::fuzz_target;

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

fuzz_target!(|data: &[u8]| {
    if data.starts_with(MAGIC) {
        read(data);
    } else {
        let mut v = MAGIC.to_vec();
        v.extend_from_slice(data);
        read(&v);
    }
});

/// Reads `data`, and formats the error as a user would see it: its `Display` must not
/// panic either.
fn read(data: &[u8]) {
    if let Err(e) = riskcert::ingest::read_bytes(data) {
        std::hint::black_box(e.to_string());
    }
}
