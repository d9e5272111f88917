//! Throughput and memory of the reader (run with `--ignored --nocapture`).

use std::time::Instant;

use riskcert::ingest::mcap::{self as rmcap};
use riskcert::ingest::{self, content_sha256};
use riskcert::rollout::RolloutSet;

use crate::support::ant_fixture;

use super::fixture::{episodes_of, metadata_strings, write_large};
use crate::support::mcap_files::*;
use crate::support::tmp::TempDir;

/// A field of `/proc/self/status` in MiB (Linux), e.g. `VmHWM` (peak RSS) or `VmRSS`.
fn status_mib(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn peak_rss_mib() -> Option<f64> {
    status_mib("VmHWM:")
}

#[test]
#[ignore = "benchmark; run with --ignored --nocapture"]
fn throughput() {
    let Some((validation, _)) = ant_fixture() else {
        return;
    };
    let gz = std::fs::read(&validation).unwrap();
    let reference = ingest::read_bytes(&gz).unwrap();
    let column_bytes = |s: &RolloutSet| {
        (s.observations.len() * 4 + s.actions.len() * 4 + s.rewards.len() * 8) as f64
    };
    let cols = column_bytes(&reference);
    let text_len = {
        use std::io::Read;
        let mut d = flate2::read::MultiGzDecoder::new(&gz[..]);
        let mut v = Vec::new();
        d.read_to_end(&mut v).unwrap();
        v.len() as f64
    };
    let steps = episodes_of(&reference);
    let meta = metadata_strings(&reference);
    let mut rows = vec![("jsonl.gz".to_string(), gz.clone(), text_len)];
    for (name, enc, c) in [
        (
            "mcap protobuf lz4",
            Enc::Protobuf,
            Some(mcap::Compression::Lz4),
        ),
        (
            "mcap protobuf zstd",
            Enc::Protobuf,
            Some(mcap::Compression::Zstd),
        ),
        ("mcap protobuf none", Enc::Protobuf, None),
        ("mcap json zstd", Enc::Json, Some(mcap::Compression::Zstd)),
    ] {
        let cfg = Cfg {
            chunk_size: Some(1 << 20),
            ..Cfg::new(enc, c)
        };
        let bytes = write_large(&cfg, &steps, &meta);
        // Decoded payload: the decompressed message bytes.
        let payload: usize = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| m.channel.topic == rmcap::STEP_TOPIC)
            .map(|m| m.data.len())
            .sum();
        rows.push((name.to_string(), bytes, payload as f64));
    }
    eprintln!(
        "{} steps, obs {} act {}, columns {:.1} MB",
        reference.steps(),
        reference.obs_dim,
        reference.act_dim,
        cols / 1e6
    );
    eprintln!(
        "format                 file MB  payload MB   best s   payload MB/s  columns MB/s  peak RSS MiB"
    );
    // `MCAP_BENCH_ONLY=<substring>` keeps matching rows, `MCAP_BENCH_ITERS` sets the
    // repetitions (for profiling one format).
    let only = std::env::var("MCAP_BENCH_ONLY").unwrap_or_default();
    let iters: usize = std::env::var("MCAP_BENCH_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let digest = content_sha256(&reference);
    let dir = TempDir::new("bench");
    for (name, bytes, payload) in rows.iter().filter(|r| r.0.contains(&only)) {
        let mut best = f64::INFINITY;
        for _ in 0..iters {
            let t = Instant::now();
            let set = ingest::read_bytes(bytes).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            assert_eq!(set.steps(), reference.steps());
        }
        assert_eq!(content_sha256(&ingest::read_bytes(bytes).unwrap()), digest);
        // Peak memory of `read_path` on the file, in a fresh process (this test binary
        // running `throughput_child`).
        let path = dir.join(name.replace(' ', "-"));
        std::fs::write(&path, bytes).unwrap();
        let child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "mcap::throughput::throughput_child",
                "--ignored",
                "--exact",
                "--nocapture",
            ])
            .env("MCAP_BENCH_FILE", &path)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&child.stderr).into_owned();
        let peak = text
            .lines()
            .find_map(|l| l.strip_prefix("peak_rss_mib="))
            .unwrap_or("?")
            .to_string();
        eprintln!(
            "{name:<22} {:>7.1} {:>11.1} {:>8.3} {:>14.0} {:>13.0} {peak:>12}",
            bytes.len() as f64 / 1e6,
            payload / 1e6,
            best,
            payload / 1e6 / best,
            cols / 1e6 / best
        );
    }
    eprintln!(
        "peak RSS: of a fresh test process running read_path on the file (its baseline: \
         the test harness, a few MiB)"
    );
}

/// The child of [`throughput`]: reads `$MCAP_BENCH_FILE` with `read_path` and prints the
/// process's peak RSS. Does nothing without the variable.
#[test]
#[ignore = "run by mcap::throughput"]
fn throughput_child() {
    let Ok(path) = std::env::var("MCAP_BENCH_FILE") else {
        return;
    };
    let set = ingest::read_path(std::path::Path::new(&path)).unwrap();
    assert!(set.steps() > 0);
    if let Some(peak) = peak_rss_mib() {
        eprintln!("peak_rss_mib={peak:.1}");
    }
}
