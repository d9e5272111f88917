//! The `certify` subcommand: its arguments, reading the rollouts, certifying (with the
//! incumbent comparison and the thread count), writing the certificate atomically, printing
//! it and applying `--gate`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::out_file::{OutFile, Prepared};
use super::{CliError, summary};
use crate::certify::config::ConfigSources;
use crate::certify::{self, Certificate, Inputs};
use crate::ingest;
use crate::rollout::RolloutSet;

/// Arguments of `riskcert certify`.
#[derive(Debug, clap::Args)]
pub struct CertifyArgs {
    /// Validation rollouts (JSON or JSONL, plain or gzip, or MCAP; see docs/formats.md): the
    /// bounds are computed on these. `-` reads them from standard input (`./-` is a file).
    pub validation: PathBuf,
    /// Held-out test rollouts: only used to report test risks (`-`: standard input).
    #[arg(long)]
    pub test: Option<PathBuf>,
    /// JSON file with settings (the certificate's `config` keys, nested).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// One setting as a dot path, e.g. `--set loss.clip=500000 --set return_range=0,3000`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Where to write the certificate JSON (default: print the summary only).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the certificate JSON on stdout instead of the summary.
    #[arg(long)]
    pub json: bool,
    /// After certifying, gate the certificate: `STATEMENT<=X` (an upper bound) or
    /// `STATEMENT>=X` (a lower bound), then optional requirements separated by spaces:
    /// `min_confidence=C` (default 0.95), `allow=ASSUMPTION,…` (default: only iid_episodes),
    /// `require=KEY:VALUE,…` (settings of the resolved config), e.g.
    /// "value_risk.bound<=0.05 require=loss.clip:500000". Prints `gate: VERDICT: reason` and
    /// exits 0 pass, 1 fail, 2 inconclusive or any error; a gate that is not well formed (a
    /// metric that is not a statement) exits 2 before certifying.
    #[arg(long, value_name = "GATE")]
    pub gate: Option<String>,
    /// The incumbent policy's rollouts: adds a `comparison` block (bounds on the candidate's
    /// expected return minus the incumbent's, and on the difference of failure rates).
    #[arg(long, value_name = "ROLLOUTS")]
    pub incumbent: Option<PathBuf>,
    /// The incumbent's certificate id, recorded as the certificate's `incumbent_id` so a
    /// chain of promotions can be followed (needs `--incumbent`; default null; at most 200
    /// characters, no control characters).
    #[arg(long, value_name = "ID", requires = "incumbent",
          value_parser = super::parse_incumbent_id)]
    pub incumbent_id: Option<String>,
    /// Threads the fit may use (default: every core this process may use). The certificate
    /// is bit-identical at any value (on one CPU model), so it is not recorded in it.
    #[arg(long, value_name = "N", value_parser = super::parse_threads)]
    pub threads: Option<u16>,
}

/// The rollouts at `path`, or on standard input for `-` (streamed, as a file is: gzip and
/// MCAP are told by their first bytes).
fn read_input(path: &Path) -> Result<RolloutSet, ingest::IngestError> {
    if is_stdin(path) {
        ingest::read_reader(std::io::stdin())
    } else {
        ingest::read_path(path)
    }
}

fn is_stdin(path: &Path) -> bool {
    path.as_os_str() == "-"
}

/// `path` as messages name it.
pub(super) fn shown(path: &Path) -> String {
    if is_stdin(path) {
        "(standard input)".into()
    } else {
        path.display().to_string()
    }
}

fn read_rollouts(path: &Path, what: &str) -> Result<RolloutSet, CliError> {
    read_input(path).map_err(|e| CliError::input(format!("{what} {}: {e}", shown(path))))
}

/// At most one input may be standard input: two readers of one stream would each get part
/// of it.
fn check_one_stdin(args: &CertifyArgs) -> Result<(), CliError> {
    let named: Vec<&str> = [
        ("the validation rollouts", Some(&args.validation)),
        ("--test", args.test.as_ref()),
        ("--incumbent", args.incumbent.as_ref()),
    ]
    .into_iter()
    .filter(|(_, p)| p.is_some_and(|p| is_stdin(p)))
    .map(|(what, _)| what)
    .collect();
    if named.len() > 1 {
        return Err(CliError::input(format!(
            "{} are all `-`: only one input can be read from standard input (give the others as files)",
            named.join(" and ")
        )));
    }
    if args.config.as_deref().is_some_and(is_stdin) {
        return Err(CliError::input(
            "--config -: the config is read from a file (give its path, or `--set` pairs)",
        ));
    }
    Ok(())
}

/// Run `riskcert certify`: returns the certificate, having written `--out` if given.
pub fn run_certify(args: &CertifyArgs) -> Result<Certificate, CliError> {
    let (cert, out) = certify_prepared(args)?;
    if let Some(out) = out {
        out.commit()?;
    }
    Ok(cert)
}

/// The certificate, and the `--out` file written beside its destination, not yet in place
/// (so that a run failing after this, on stdout say, leaves nothing).
fn certify_prepared(args: &CertifyArgs) -> Result<(Certificate, Option<Prepared>), CliError> {
    let started = Instant::now();
    check_one_stdin(args)?;
    let mut sources = ConfigSources::default();
    if let Some(p) = &args.config {
        let bytes = std::fs::read(p)
            .map_err(|e| CliError::input(format!("config file {}: {e}", p.display())))?;
        let v = crate::strict_json::from_slice(&bytes).map_err(|e| {
            CliError::input(format!("config file {}: invalid JSON: {e}", p.display()))
        })?;
        certify::config::check_file(&v)
            .map_err(|e| CliError::input(format!("config file {}: {e}", p.display())))?;
        sources.file = Some(v);
    }
    let sources = sources
        .with_sets(&args.sets)
        .map_err(|e| CliError::input(e.to_string()))?;
    let threads = args
        .threads
        .map_or_else(crate::fit::available_threads, usize::from);
    if let Some(why) = super::memory::address_space_floor(threads) {
        return Err(CliError::input(why));
    }
    // Before the fit: a path that cannot be written fails now, not after hours of fitting.
    let inputs: Vec<&Path> = [
        Some(&args.validation),
        args.test.as_ref(),
        args.config.as_ref(),
    ]
    .into_iter()
    .chain([args.incumbent.as_ref()])
    .flatten()
    .map(PathBuf::as_path)
    .collect();
    let out = args
        .out
        .as_deref()
        .map(|p| OutFile::check(p, &inputs))
        .transpose()?;
    let mut cert = match &args.incumbent {
        None => certify_owning(args, &sources, threads, started)?,
        Some(incumbent) => certify_read_first(args, incumbent, &sources, threads, started)?,
    };
    cert.incumbent_id = args.incumbent_id.clone();
    let prepared = match out {
        Some(out) => {
            let json =
                serde_json::to_vec_pretty(&cert).map_err(|e| CliError::other(e.to_string()))?;
            Some(out.prepare(json)?)
        }
        None => None,
    };
    Ok((cert, prepared))
}

/// A certification error as the CLI reports it: bound arithmetic is internal, the rest is
/// about the input.
fn as_cli(e: certify::CertifyError) -> CliError {
    match e {
        certify::CertifyError::Bound(_) => CliError::other(e.to_string()),
        _ => CliError::input(e.to_string()),
    }
}

/// Certify without an incumbent: the run owns the validation set, whose step columns it
/// drops once the network's inputs are built (`certify::certify_validation`), and a test set
/// is read beside the fits, since it only gives test risks (`certify::certify_reading_test`).
fn certify_owning(
    args: &CertifyArgs,
    sources: &ConfigSources,
    threads: usize,
    started: Instant,
) -> Result<Certificate, CliError> {
    let validation = read_rollouts(&args.validation, "validation rollouts")?;
    let parse_seconds = started.elapsed().as_secs_f64();
    check_estimate(&validation, None, sources, threads)?;
    let go = &mut |_: &certify::Progress| certify::Control::Continue;
    let cert = crate::fit::with_threads(threads, || match &args.test {
        None => certify::certify_validation(validation, parse_seconds, sources, go),
        Some(test) => {
            // The message `read_rollouts` gives; `as_cli` makes it an input error, as it was.
            let read_test = || {
                read_input(test).map_err(|e| {
                    certify::CertifyError::Data(format!("test rollouts {}: {e}", shown(test)))
                })
            };
            certify::certify_reading_test(validation, parse_seconds, read_test, sources, go)
        }
    });
    cert.map_err(|e| CliError::other(e.to_string()))?
        .map_err(as_cli)
}

/// Certify with every upload read first, on separate threads: what a comparison with an
/// incumbent needs, since it is checked before anything is fitted.
fn certify_read_first(
    args: &CertifyArgs,
    incumbent: &Path,
    sources: &ConfigSources,
    threads: usize,
    started: Instant,
) -> Result<Certificate, CliError> {
    let (validation, test, incumbent) = std::thread::scope(|s| {
        let test = args
            .test
            .as_ref()
            .map(|p| s.spawn(move || read_rollouts(p, "test rollouts")));
        let incumbent = s.spawn(move || read_rollouts(incumbent, "incumbent rollouts"));
        let validation = read_rollouts(&args.validation, "validation rollouts");
        let join = |h: std::thread::ScopedJoinHandle<'_, _>| {
            h.join()
                .unwrap_or_else(|_| Err(CliError::other("a rollout parser panicked")))
        };
        (validation, test.map(join), join(incumbent))
    });
    let validation = validation?;
    let test = test.transpose()?;
    let incumbent = incumbent?;
    let parse_seconds = started.elapsed().as_secs_f64();
    check_estimate(&validation, test.as_ref(), sources, threads)?;
    // The comparison is checked before anything is fitted.
    let comparison =
        certify::comparison::compare_submission(&validation, test.as_ref(), sources, &incumbent)
            .map_err(as_cli)?;
    let inputs = Inputs {
        validation: &validation,
        test: test.as_ref(),
        parse_seconds,
    };
    let mut cert = crate::fit::with_threads(threads, || certify::certify(inputs, sources))
        .map_err(|e| CliError::other(e.to_string()))?
        .map_err(as_cli)?;
    cert.comparison = Some(comparison);
    Ok(cert)
}

/// The floating-point rate one thread sustains in a fit, for [`note_long_run`]: about
/// 8 GFLOP/s measured on the shipped example (`certify::cost`'s module docs).
const FLOPS_PER_THREAD: f64 = 8e9;

/// A run estimated to take longer than this (seconds) is announced before its fit.
const LONG_RUN_SECONDS: f64 = 600.0;

/// Before the fit, from one [`certify::estimate_run`] of the run on `threads` threads:
/// refuses (exit 2) a run whose estimated peak memory is over the memory this process may
/// still take ([`super::memory::headroom`]: the machine's available memory, the process's
/// address-space limit, its memory cgroup's; no check where none can be read), so a huge
/// `model.hidden` is an error naming it instead of an abort, and says on stderr when it is
/// estimated to take more than [`LONG_RUN_SECONDS`] (`train.epochs=1000000`,
/// `mc_draws=100000`): the CLI has no cost cap (the service's is `--max-job-cost`), so a
/// typo would otherwise run for hours without a word. The estimate counts every epoch, so
/// it is an upper one. Settings that do not resolve are left to the run, which reports them.
fn check_estimate(
    validation: &RolloutSet,
    test: Option<&RolloutSet>,
    sources: &ConfigSources,
    threads: usize,
) -> Result<(), CliError> {
    let Some((config, counts, cost)) = certify::estimate_run(validation, test, sources, threads)
    else {
        return Ok(());
    };
    if let Some((headroom, what)) = super::memory::headroom() {
        let budget = certify::cost::Budget {
            max_flops: f64::INFINITY,
            max_bytes: headroom,
        };
        certify::cost::check(&config, &counts, cost, &budget)
            .map_err(|e| CliError::input(format!("{e} ({what})")))?;
    }
    note_long_run(&config, cost.flops, threads);
    Ok(())
}

/// The stderr note of [`check_estimate`] for a run of `flops` on `threads` threads.
fn note_long_run(config: &certify::config::Config, flops: f64, threads: usize) {
    let seconds = flops / (FLOPS_PER_THREAD * threads.max(1) as f64);
    if seconds <= LONG_RUN_SECONDS {
        return;
    }
    let hours = seconds / 3600.0;
    let took = if hours >= 1.0 {
        format!("{hours:.1} h")
    } else {
        format!("{:.0} min", seconds / 60.0)
    };
    let sooner = match config.train.early_stopping {
        true => " (early stopping may end it sooner)",
        false => "",
    };
    eprintln!(
        "note: these settings are estimated at up to {flops:.2e} FLOPs, about {took} on {threads} \
         thread(s) at 8 GFLOP/s each{sooner}; Ctrl-C stops it"
    );
}

/// `riskcert certify`: certify, print, then apply `--gate` if given. Returns the exit code:
/// 0, or the gate's verdict code. A bad condition fails before anything is certified. Under
/// `--gate` every error exits 2, since 1 is the gate's "fail".
pub(super) fn command(args: &CertifyArgs) -> Result<u8, CliError> {
    let gated = args.gate.is_some();
    certify_and_gate(args).map_err(|e| match gated {
        true => CliError { code: 2, ..e },
        false => e,
    })
}

fn certify_and_gate(args: &CertifyArgs) -> Result<u8, CliError> {
    let gate = args
        .gate
        .as_deref()
        .map(certify::gate::parse_gate)
        .transpose()
        .map_err(CliError::input)?;
    if let Some(g) = gate
        .as_ref()
        .filter(|g| g.metric.starts_with("comparison."))
        && args.incumbent.is_none()
    {
        return Err(CliError::input(format!(
            "--gate {}: a comparison statement needs --incumbent ROLLOUTS (without it the \
             certificate has no comparison block)",
            g.metric
        )));
    }
    let (cert, out) = certify_prepared(args)?;
    match args.json {
        true => super::print_out(&format!(
            "{}\n",
            serde_json::to_string_pretty(&cert).unwrap_or_default()
        ))?,
        false => super::print_out(&summary::render(&cert, args))?,
    }
    // Printed first: a run whose stdout fails leaves no `--out` file.
    if let Some(out) = out {
        out.commit()?;
    }
    let Some(gate) = gate else {
        return Ok(0);
    };
    let value = serde_json::to_value(&cert).map_err(|e| CliError::other(e.to_string()))?;
    let verdict = gate.evaluate(&value);
    // Keep stdout pure JSON under --json.
    if args.json {
        eprintln!("gate: {}", verdict.line());
    } else {
        super::print_out(&format!("gate: {}\n", verdict.line()))?;
    }
    Ok(verdict.verdict.exit_code())
}
