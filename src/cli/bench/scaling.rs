//! `riskcert bench scaling`: the cost of `riskcert certify` as the episode count grows, on
//! rollouts repeated to 100, 400 and 1,000 episodes.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{BenchArgs, cpu_seconds, peak_rss_mib, reset_peak_rss, test_file, threads_of};
use crate::certify::{self, config::ConfigSources};
use crate::cli::{CertifyArgs, run_certify};

/// Write `episodes` episodes to `out` (gzip JSONL, a new file): the JSONL episodes of `source`
/// (plain or gzip) over and over, its metadata line once at the top, copy k with its
/// `episode` renumbered, its declared `seed` dropped (a seed repeated is refused) and its
/// first observation's first value moved k units in the last place of its f32 (away from
/// zero, toward it at the largest finite values), so that no copy repeats its source
/// episode or another copy of it (certify refuses duplicates) at any magnitude. (Two source
/// episodes that differ only in that value, by a few units in its last place, could still
/// meet; certify then names them.) Streams one line at a time, so the
/// benchmark's own memory (which the table's peak RSS would show) stays small.
fn repeat_into(source: &Path, episodes: u64, out: &Path) -> Result<(), String> {
    const JSONL_ONLY: &str =
        "bench scaling repeats JSONL rollouts, plain or gzip, one episode per line";
    let at = |e: &dyn std::fmt::Display| format!("{}: {e}", source.display());
    let open = || -> Result<Box<dyn BufRead>, String> {
        let mut f = BufReader::new(std::fs::File::open(source).map_err(|e| at(&e))?);
        let gzip = crate::ingest::is_gzip(f.fill_buf().map_err(|e| at(&e))?);
        Ok(match gzip {
            true => Box::new(BufReader::new(flate2::bufread::MultiGzDecoder::new(f))),
            false => Box::new(f),
        })
    };
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(out)
        .map_err(|e| format!("{}: {e}", out.display()))?;
    let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::fast());
    let (mut lines, mut copy, mut written) = (open()?.lines(), 0u32, 0);
    while written < episodes {
        let Some(line) = lines.next() else {
            if written == 0 {
                return Err(at(&"no episodes"));
            }
            (lines, copy) = (open()?.lines(), copy + 1);
            continue;
        };
        let line = line.map_err(|e| at(&format!("{e} ({JSONL_ONLY})")))?;
        if line.trim().is_empty() {
            continue;
        }
        let mut ep: serde_json::Value =
            serde_json::from_str(&line).map_err(|e| at(&format!("{e} ({JSONL_ONLY})")))?;
        if !ep.is_object() || ep.get("episodes").is_some() {
            return Err(at(&format!(
                "a line is not one episode's JSON object ({JSONL_ONLY}; a JSON document with an `episodes` list is not JSONL)"
            )));
        }
        if ep.get("metadata").is_some() {
            if copy == 0 {
                serde_json::to_writer(&mut gz, &ep).map_err(|e| e.to_string())?;
                gz.write_all(b"\n").map_err(|e| e.to_string())?;
            }
            continue;
        }
        ep["episode"] = written.into();
        if copy > 0 {
            if let Some(fields) = ep.as_object_mut() {
                fields.remove("seed");
            }
            if let Some(v) = ep.pointer_mut("/observations/0/0")
                && let Some(x) = v.as_f64()
            {
                *v = f64::from(ulps_away(x as f32, copy)).into();
            }
        }
        serde_json::to_writer(&mut gz, &ep).map_err(|e| e.to_string())?;
        gz.write_all(b"\n").map_err(|e| e.to_string())?;
        written += 1;
    }
    gz.finish().map_err(|e| e.to_string())?;
    Ok(())
}

/// `x` moved `k` units in the last place of an f32: away from zero (so k ↦ the result is
/// one-to-one for every finite x), or toward it where that would overflow to infinity.
fn ulps_away(x: f32, k: u32) -> f32 {
    let away = f32::from_bits(x.to_bits().wrapping_add(k));
    if away.is_finite() && away.is_sign_negative() == x.is_sign_negative() {
        away
    } else {
        f32::from_bits(x.to_bits() - k)
    }
}

/// The most episodes one row repeats the file to (about 10 GB of JSONL for the Ant fixture's
/// 850-step episodes, written gzipped to the temporary directory before the fit).
pub const MAX_EPISODES: u64 = 10_000;

/// Run the scaling benchmark and print its table. The source file, the test file and the
/// settings are checked first, as certify checks an upload (reading each file once), so a
/// mistake costs a second, not the minutes of writing the repeated files.
pub fn run(path: &Path, args: &BenchArgs) -> Result<(), String> {
    let threads = threads_of(args);
    let test = test_file(args, path)?;
    let source = checked(path)?;
    let test_set = test.as_deref().map(checked).transpose()?;
    let sources = ConfigSources::default()
        .with_sets(settings(args))
        .map_err(|e| e.to_string())?;
    // Everything certify checks before fitting (settings against the data, the test set's
    // dimensions, time limits, duplicates), on the source: the copies have its lengths,
    // flags and settings.
    certify::check_submission(&source, test_set.as_ref(), &sources)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    drop((source, test_set));
    let scratch = ScratchDir::new()?;
    scratch.remove_on_signal();
    table(path, test.as_deref(), &scratch.0, threads, args)
}

/// The rollouts at `path`, checked as a full read checks them but without their step
/// columns (`ingest::check_path`, what the service checks an upload with): the checks
/// before the run and the memory estimate need the counts, lengths and digests only.
fn checked(path: &Path) -> Result<crate::rollout::RolloutSet, String> {
    crate::ingest::check_path(path, &crate::ingest::IngestLimits::default())
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// `loss.clip=500000` and the `--set`s, in that order (later ones win).
fn settings(args: &BenchArgs) -> Vec<String> {
    let mut sets = vec!["loss.clip=500000".to_string()];
    sets.extend(args.sets.iter().cloned());
    sets
}

/// A new directory of this process's own under the temporary directory (`TMPDIR`, else
/// `/tmp`), mode 0700, removed with everything in it when dropped (the run's end, an error,
/// a panic such as a closed stdout). Never one that exists already: another user's
/// directory or link at the predicted name would otherwise receive the repeated files.
struct ScratchDir(PathBuf);

impl ScratchDir {
    fn new() -> Result<ScratchDir, String> {
        let base = std::env::temp_dir();
        let base = if base.as_os_str().is_empty() {
            PathBuf::from("/tmp")
        } else {
            base
        };
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let mut builder = std::fs::DirBuilder::new();
        #[cfg(unix)]
        std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
        for attempt in 0..100u32 {
            let dir = base.join(format!(
                "riskcert-scaling-{}-{:08x}",
                std::process::id(),
                nanos.wrapping_add(attempt.wrapping_mul(0x9e37_79b9))
            ));
            match builder.create(&dir) {
                Ok(()) => return Ok(ScratchDir(dir)),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => {
                    return Err(format!(
                        "cannot create a scratch directory in {} (the temporary directory, TMPDIR): {e}",
                        base.display()
                    ));
                }
            }
        }
        Err(format!(
            "cannot create a scratch directory in {}: 100 new names were all taken",
            base.display()
        ))
    }

    /// Removes the directory and exits with 128 + the signal's number when one that ends a
    /// process arrives while the benchmark runs: Ctrl-C (130), SIGTERM (143), SIGHUP (129, a
    /// closed terminal), SIGQUIT (131). A thread waits for them, left behind when the run
    /// ends normally (the process exits soon after). The handlers are installed before this
    /// returns, so no such signal during the run meets the default action, which would leave
    /// the directory behind. (SIGKILL cannot be caught.)
    #[cfg(unix)]
    fn remove_on_signal(&self) {
        use tokio::signal::unix::{SignalKind, signal};
        let dir = self.0.clone();
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_io()
            .build()
        else {
            return;
        };
        let kinds = [
            (SignalKind::interrupt(), 130),
            (SignalKind::terminate(), 143),
            (SignalKind::hangup(), 129),
            (SignalKind::quit(), 131),
        ];
        let Some(mut streams) = rt.block_on(async {
            kinds
                .into_iter()
                .map(|(kind, code)| Some((signal(kind).ok()?, code)))
                .collect::<Option<Vec<_>>>()
        }) else {
            return;
        };
        let _ = std::thread::Builder::new()
            .name("bench-signals".into())
            .spawn(move || {
                let code = rt.block_on(async {
                    let waits = streams.iter_mut().map(|(s, code)| {
                        let code = *code;
                        Box::pin(async move {
                            s.recv().await;
                            code
                        })
                    });
                    futures_util::future::select_all(waits).await.0
                });
                let _ = std::fs::remove_dir_all(&dir);
                std::process::exit(code);
            });
    }

    #[cfg(not(unix))]
    fn remove_on_signal(&self) {}
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn table(
    path: &Path,
    test: Option<&Path>,
    dir: &Path,
    threads: usize,
    args: &BenchArgs,
) -> Result<(), String> {
    println!(
        "bench scaling: {} repeated, test {}, {threads} thread(s), settings: loss.clip=500000 {}",
        path.display(),
        test.map_or("none".into(), |t| t.display().to_string()),
        args.sets.join(" ")
    );
    println!(
        "{:>8} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7} {:>8} {:>8} {:>10} {:>10}",
        "episodes",
        "steps",
        "wall_s",
        "cpu_s",
        "parse_s",
        "fit_s",
        "bound_s",
        "rss_MiB",
        "est_MiB",
        "ms/episode",
        "bound_raw"
    );
    for &episodes in args.episodes.as_deref().unwrap_or(&super::DEFAULT_EPISODES) {
        let file: PathBuf = dir.join(format!("validation-{episodes}.jsonl.gz"));
        repeat_into(path, episodes, &file)?;
        let sets = settings(args);
        let certify_args = CertifyArgs {
            validation: file.clone(),
            test: test.map(Path::to_path_buf),
            config: None,
            sets,
            out: None,
            json: false,
            gate: None,
            incumbent: None,
            incumbent_id: None,
            threads: u16::try_from(threads).ok(),
        };
        reset_peak_rss();
        let cpu0 = cpu_seconds();
        let t = Instant::now();
        let cert = run_certify(&certify_args).map_err(|e| {
            format!(
                "{episodes} episodes ({} repeated): {}",
                path.display(),
                e.message
            )
        })?;
        let wall = t.elapsed().as_secs_f64();
        let cpu = cpu_seconds().zip(cpu0).map(|(b, a)| b - a);
        let rss = peak_rss_mib().unwrap_or(f64::NAN);
        let estimate = estimated_mib(&certify_args, threads)?;
        let _ = std::fs::remove_file(&file);
        println!(
            "{:>8} {:>8} {:>8.2} {:>7} {:>7.2} {:>7.2} {:>7.2} {:>8.0} {:>8.0} {:>10.1} {:>10.0}",
            episodes,
            cert.input.steps,
            wall,
            cpu.map_or("-".into(), |c| format!("{c:.2}")),
            cert.timing.parse_seconds,
            cert.timing.fit_seconds,
            cert.timing.bound_seconds,
            rss,
            estimate,
            1e3 * wall / episodes.max(1) as f64,
            cert.value_risk.bound_raw,
        );
    }
    println!(
        "(wall_s and cpu_s: the whole `riskcert certify` run, parsing both files included; \
         est_MiB: the peak memory the service's --max-job-memory and certify's check estimate)"
    );
    Ok(())
}

/// The estimated peak memory of the run `args` on `threads` threads, in MiB, read after the
/// run so that reading the rollouts again does not count in its peak.
fn estimated_mib(args: &CertifyArgs, threads: usize) -> Result<f64, String> {
    let validation = checked(&args.validation)?;
    let test = args.test.as_deref().map(checked).transpose()?;
    let sources = ConfigSources::default()
        .with_sets(&args.sets)
        .map_err(|e| e.to_string())?;
    let (_, _, cost) = certify::estimate_run(&validation, test.as_ref(), &sources, threads)
        .ok_or("the settings do not resolve")?;
    Ok(cost.bytes / f64::from(1u32 << 20))
}
