//! `riskcert bench`: throughput and peak memory of the pipeline's phases on real rollouts.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::ingest;

/// Arguments of `riskcert bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// What to measure.
    #[arg(value_enum, default_value = "ingest")]
    pub what: BenchKind,
    /// Rollout file (default: ../shared/fixtures/ant-redq-100k/validation.jsonl.gz, else the
    /// shipped example).
    #[arg(long)]
    pub file: Option<PathBuf>,
    /// Repetitions (the best and the median are reported).
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
}

/// Benchmarks.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum BenchKind {
    /// Parse + validate + hash: MB/s of decompressed JSON and peak memory.
    Ingest,
}

/// The default benchmark input.
pub fn default_file() -> PathBuf {
    let fixture = Path::new("../shared/fixtures/ant-redq-100k/validation.jsonl.gz");
    if fixture.exists() {
        fixture.to_path_buf()
    } else {
        PathBuf::from("examples/ant-redq-100k-validation.jsonl.gz")
    }
}

/// Peak resident set size of this process (VmHWM), in MiB; None where /proc is absent.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn decompressed_len(bytes: &[u8]) -> std::io::Result<u64> {
    if bytes.starts_with(&[0x1f, 0x8b]) {
        let mut d = flate2::read::MultiGzDecoder::new(bytes);
        std::io::copy(&mut d, &mut std::io::sink())
    } else {
        let mut r = bytes;
        let mut buf = Vec::new();
        r.read_to_end(&mut buf).map(|n| n as u64)
    }
}

/// Run a benchmark and print its report.
pub fn run(args: &BenchArgs) -> Result<(), String> {
    let path = args.file.clone().unwrap_or_else(default_file);
    match args.what {
        BenchKind::Ingest => bench_ingest(&path, args.repeat.max(1)),
    }
}

fn bench_ingest(path: &Path, repeat: usize) -> Result<(), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let raw_mb = decompressed_len(&bytes).map_err(|e| e.to_string())? as f64 / 1e6;
    let rss_before = peak_rss_mib();
    let mut times = Vec::with_capacity(repeat);
    let mut steps = 0;
    for _ in 0..repeat {
        let t = Instant::now();
        let set = ingest::read_reader(std::fs::File::open(path).map_err(|e| e.to_string())?)
            .map_err(|e| e.to_string())?;
        times.push(t.elapsed().as_secs_f64());
        steps = set.steps();
    }
    times.sort_by(f64::total_cmp);
    let (best, median) = (times[0], times[times.len() / 2]);
    println!("bench ingest: {}", path.display());
    println!(
        "  input {:.1} MB on disk, {raw_mb:.1} MB decompressed JSON, {steps} steps",
        bytes.len() as f64 / 1e6
    );
    println!(
        "  best {best:.3} s ({:.0} MB/s decompressed), median {median:.3} s ({:.0} MB/s), {repeat} runs, 1 thread",
        raw_mb / best,
        raw_mb / median
    );
    if let (Some(b), Some(a)) = (rss_before, peak_rss_mib()) {
        println!("  peak RSS {a:.0} MiB (before parsing {b:.0} MiB, the file bytes included)");
    }
    Ok(())
}
