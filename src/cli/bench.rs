//! `riskcert bench`: throughput and peak memory of the pipeline's phases on real rollouts.

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::certify::config::ConfigSources;
use crate::certify::{self, Inputs};
use crate::ingest;

mod scaling;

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
    /// Test rollouts for `certify` and `scaling` (default: the test file beside `--file`:
    /// `test.jsonl.gz`, or `NAME-test.jsonl.gz` beside `NAME-validation.jsonl.gz`).
    #[arg(long)]
    pub test: Option<PathBuf>,
    /// Repetitions of `ingest`, 1 to 1,000 (the best and the median are reported; default 5).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=MAX_RUNS))]
    pub repeat: Option<u64>,
    /// Extra settings for every `certify` or `scaling` run (e.g. `--set time_limit=1000`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Seeds per `certify` configuration, 1 to 1,000 (default 1).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=MAX_RUNS))]
    pub seeds: Option<u64>,
    /// Threads of each `certify` or `scaling` run (default: every core this process may
    /// use); the certificates are the same at any value.
    #[arg(long, value_name = "N", value_parser = super::parse_threads)]
    pub threads: Option<u16>,
    /// Episode counts of `scaling` (comma-separated), each from 1 to 10,000 (the repeated
    /// file is written to the temporary directory first; default 100,400,1000).
    #[arg(long, value_delimiter = ',',
          value_parser = clap::value_parser!(u64).range(1..=scaling::MAX_EPISODES))]
    pub episodes: Option<Vec<u64>>,
}

/// The most `--repeat` and `--seeds` take: each is a whole run, so more would be hours, not
/// a better measurement.
const MAX_RUNS: u64 = 1_000;

/// The episode counts of `scaling` without `--episodes`.
const DEFAULT_EPISODES: [u64; 3] = [100, 400, 1000];

impl BenchArgs {
    /// A flag given for a benchmark that does not read it is an error naming the ones that
    /// do, rather than a run that silently measured something else.
    fn check_flags(&self) -> Result<(), String> {
        use BenchKind::{Certify, Ingest, Scaling};
        let given: [(&str, bool, &[BenchKind]); 6] = [
            ("--test", self.test.is_some(), &[Certify, Scaling]),
            ("--repeat", self.repeat.is_some(), &[Ingest]),
            ("--set", !self.sets.is_empty(), &[Certify, Scaling]),
            ("--seeds", self.seeds.is_some(), &[Certify]),
            ("--threads", self.threads.is_some(), &[Certify, Scaling]),
            ("--episodes", self.episodes.is_some(), &[Scaling]),
        ];
        for (flag, set, readers) in given {
            if set && !readers.contains(&self.what) {
                let names: Vec<String> = readers
                    .iter()
                    .map(|k| format!("bench {}", k.name()))
                    .collect();
                let (who, verb) = match names.len() {
                    1 => (names.join(""), "does"),
                    _ => (names.join(" and "), "do"),
                };
                return Err(format!(
                    "bench {} does not read {flag}; {who} {verb} (leave {flag} out, or run that benchmark)",
                    self.what.name(),
                ));
            }
        }
        Ok(())
    }
}

/// Benchmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchKind {
    /// Parse + validate + hash: MB/s of decompressed JSON and peak memory.
    Ingest,
    /// Whole certificates (R-I T=6, R-I T=2, NR-NI, NR-I × paper, tight) on the Ant data:
    /// transition unit, stride 5, clip 5e5; time split, peak memory, bound, train and test.
    Certify,
    /// `riskcert certify` with its defaults (clip 5e5, `--set` settings added) on the
    /// rollouts repeated to each of `--episodes` episodes (each copy's first observation
    /// moved by a few units in the last place of its f32 and its seed dropped, so that no
    /// copy repeats its source episode), written to a new private temporary directory that
    /// is removed at the end (also on an error, Ctrl-C, SIGTERM, SIGHUP or SIGQUIT): wall and
    /// CPU time, peak RSS and time per episode, parsing included.
    Scaling,
}

impl BenchKind {
    /// The name on the command line (clap's, derived from the variant).
    fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self)
            .map(|v| v.get_name().to_string())
            .unwrap_or_default()
    }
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
    if ingest::is_gzip(bytes) {
        let mut d = flate2::read::MultiGzDecoder::new(bytes);
        std::io::copy(&mut d, &mut std::io::sink())
    } else {
        Ok(bytes.len() as u64)
    }
}

/// What `bench ingest` measured its rate on, and how the parse ran, for `bytes`.
fn ingest_input_kind(bytes: &[u8]) -> (&'static str, &'static str) {
    if ingest::is_gzip(bytes) {
        (
            "decompressed JSON",
            "parsing on 1 thread, gzip inflated on a second",
        )
    } else if bytes.starts_with(b"\x89MCAP") {
        (
            "MCAP as stored",
            "chunks read and decompressed on 1 thread, records decoded on a second",
        )
    } else {
        ("plain JSON", "parsing on 1 thread")
    }
}

/// Run a benchmark and print its report.
pub fn run(args: &BenchArgs) -> Result<(), String> {
    args.check_flags()?;
    let path = args.file.clone().unwrap_or_else(default_file);
    match args.what {
        BenchKind::Ingest => bench_ingest(&path, args.repeat.unwrap_or(5) as usize),
        BenchKind::Certify => bench_certify(&path, args),
        BenchKind::Scaling => scaling::run(&path, args),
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
        let set = ingest::read_path(path).map_err(|e| format!("{}: {e}", path.display()))?;
        times.push(t.elapsed().as_secs_f64());
        steps = set.steps();
    }
    times.sort_by(f64::total_cmp);
    let (best, median) = (times[0], times[times.len() / 2]);
    println!("bench ingest: {}", path.display());
    let (measured, how) = ingest_input_kind(&bytes);
    println!(
        "  input {:.1} MB on disk, {raw_mb:.1} MB {measured}, {steps} steps",
        bytes.len() as f64 / 1e6
    );
    println!(
        "  best {best:.3} s ({:.0} MB/s of {measured}), median {median:.3} s ({:.0} MB/s), {repeat} runs, {how}",
        raw_mb / best,
        raw_mb / median
    );
    if let (Some(b), Some(a)) = (rss_before, peak_rss_mib()) {
        println!("  peak RSS {a:.0} MiB (before parsing {b:.0} MiB, the file bytes included)");
    }
    Ok(())
}

/// The test rollouts: `--test` (which must be a file), else the test file beside `path`
/// when there is one: `NAME-test.jsonl.gz` beside `NAME-validation.jsonl.gz` (the shipped
/// example), else `test.jsonl.gz` (the fixture).
fn test_file(args: &BenchArgs, path: &Path) -> Result<Option<PathBuf>, String> {
    match &args.test {
        Some(t) if t.is_dir() => Err(format!("--test {}: a directory, not a file", t.display())),
        Some(t) if !t.is_file() => Err(format!("--test {}: no such file", t.display())),
        Some(t) => Ok(Some(t.clone())),
        None => {
            let name = path
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or_default();
            let beside = name
                .contains("validation")
                .then(|| path.with_file_name(name.replacen("validation", "test", 1)));
            Ok(beside
                .into_iter()
                .chain([path.with_file_name("test.jsonl.gz")])
                .find(|t| t.is_file() && t != path))
        }
    }
}

/// `--threads`, or every core this process may use.
fn threads_of(args: &BenchArgs) -> usize {
    args.threads
        .map_or_else(crate::fit::available_threads, usize::from)
}

/// CPU seconds (user + system) this process has used so far, all threads together;
/// None where /proc is absent. Assumes the usual 100 clock ticks per second.
pub fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesized command name: state is field 3, utime 14, stime 15.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Reset the kernel's peak-RSS counter (VmHWM) so each configuration reports its own peak.
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The settings each row of `bench certify` fixes (its label says them); `--set` may not
/// change them, or the table would label rows with what did not run.
const ROW_KEYS: [&str; 5] = ["preset", "method", "portions", "stages", "seed"];

fn bench_certify(path: &Path, args: &BenchArgs) -> Result<(), String> {
    for set in &args.sets {
        let key = set.split_once('=').map_or(set.as_str(), |(k, _)| k).trim();
        if ROW_KEYS.contains(&key) {
            return Err(format!(
                "--set {set}: `{key}` is what the rows of bench certify vary (preset, method, \
                 portions, stages, seed via --seeds); give other settings, or run \
                 `riskcert certify` for one configuration"
            ));
        }
    }
    let test_path = test_file(args, path)?;
    let threads = threads_of(args);
    let t = Instant::now();
    let validation = ingest::read_path(path).map_err(|e| e.to_string())?;
    let parse_v = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let test = test_path
        .as_deref()
        .map(|t| ingest::read_path(t).map_err(|e| format!("{}: {e}", t.display())))
        .transpose()?;
    let parse_t = t.elapsed().as_secs_f64();
    println!(
        "bench certify: {} ({} episodes) + {} — parse {parse_v:.2} s + {parse_t:.2} s",
        path.display(),
        validation.episodes(),
        test_path
            .as_deref()
            .map_or("no test set".into(), |t| t.display().to_string())
    );
    println!(
        "{:<7} {:<9} {:>4} {:>7} {:>7} {:>7} {:>7} {:>8} {:>10} {:>9} {:>9}",
        "preset",
        "method",
        "seed",
        "total_s",
        "fit_s",
        "bound_s",
        "rss_MiB",
        "stmts",
        "bound_raw",
        "train_raw",
        "test_raw"
    );
    let configs: [(&str, &str, &[&str]); 4] = [
        ("R-I T=6", "recursive", &["portions=paper", "stages=6"]),
        ("R-I T=2", "recursive", &["portions=paper", "stages=2"]),
        ("NR-NI", "nr-ni", &[]),
        ("NR-I", "nr-i", &[]),
    ];
    let inputs = Inputs {
        validation: &validation,
        test: test.as_ref(),
        parse_seconds: parse_v + parse_t,
    };
    for preset in ["paper", "tight"] {
        for (label, method, extra) in configs {
            for seed in 0..args.seeds.unwrap_or(1) {
                let mut sets: Vec<String> = vec![
                    format!("preset={preset}"),
                    format!("method={method}"),
                    "sample_unit=transition".into(),
                    "stride=5".into(),
                    "loss.clip=500000".into(),
                    "baselines=false".into(),
                    format!("seed={seed}"),
                ];
                sets.extend(extra.iter().map(|s| s.to_string()));
                sets.extend(args.sets.iter().cloned());
                let row = format!("{preset:<7} {label:<9} {seed:>4}");
                let columns = certify_row(inputs, &sets, threads)
                    .map_err(|e| format!("{preset} {label}: {e}"))?;
                println!("{row} {columns}");
            }
        }
    }
    println!(
        "(total_s includes parsing both files, one after the other; {threads} thread(s) per run)"
    );
    Ok(())
}

/// One row of `bench certify`: certify `inputs` under `sets` on `threads` threads and return
/// the columns after the row's label (total, fit and bound seconds, peak RSS, statements,
/// the bound, the train and test risks in raw units).
fn certify_row(inputs: Inputs<'_>, sets: &[String], threads: usize) -> Result<String, String> {
    let sources = ConfigSources::default()
        .with_sets(sets)
        .map_err(|e| e.to_string())?;
    reset_peak_rss();
    let t = Instant::now();
    let cert = crate::fit::with_threads(threads, || certify::certify(inputs, &sources))
        .map_err(|e| e.to_string())?
        .map_err(|e| e.to_string())?;
    let wall = t.elapsed().as_secs_f64() + inputs.parse_seconds;
    let clip = cert.config.loss.clip.unwrap_or(1.0);
    let v = &cert.value_risk;
    Ok(format!(
        "{:>7.2} {:>7.2} {:>7.2} {:>7.0} {:>8} {:>10.0} {:>9.0} {:>9}",
        wall,
        cert.timing.fit_seconds,
        cert.timing.bound_seconds,
        peak_rss_mib().unwrap_or(f64::NAN),
        v.portions.len(),
        v.bound_raw,
        v.train.map_or(f64::NAN, |t| t * clip),
        v.test_raw.map_or("-".into(), |x| format!("{x:.0}")),
    ))
}
