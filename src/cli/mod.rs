//! The `riskcert` command line: argument parsing, summaries, exit codes, benchmarks.
//!
//! Exit codes: 0 success, 2 bad input (unreadable or invalid rollouts, bad configuration),
//! 1 anything else (e.g. the output file cannot be written). Gates (`riskcert gate`,
//! `riskcert certify --gate`) exit 0 pass, 1 fail, 2 inconclusive.

mod bench;
mod certify;
pub mod gate;
mod memory;
pub mod migrate;
mod out_file;
pub mod serve;
mod summary;
pub mod worker;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub use certify::{CertifyArgs, run_certify};

/// Most threads per core a fit may be given: more only slow it (its certificate is the same
/// at any count), and thousands stall the machine.
const MAX_THREADS_PER_CORE: usize = 8;

/// A listening address (`--bind`, `--listen`): an IP address and a port. A host name is
/// refused saying so (`localhost:8080` would otherwise get "invalid socket address syntax").
pub(crate) fn parse_listen_addr(s: &str) -> Result<std::net::SocketAddr, String> {
    s.parse().map_err(|_| {
        let loopback = s
            .rsplit_once(':')
            .is_some_and(|(host, _)| host.eq_ignore_ascii_case("localhost"));
        format!(
            "`{s}` is not an IP address and port, e.g. 127.0.0.1:8080 or [::1]:8080 (a host \
             name is not looked up{})",
            if loopback {
                "; for localhost give 127.0.0.1"
            } else {
                ""
            }
        )
    })
}

/// A thread count (`--threads`, `--threads-per-fit`): 1 to [`MAX_THREADS_PER_CORE`] per
/// core this process may use.
pub(crate) fn parse_threads(s: &str) -> Result<u16, String> {
    let n: u16 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a whole number from 1 to 65535"))?;
    let cores = crate::fit::available_threads();
    let max = cores.saturating_mul(MAX_THREADS_PER_CORE);
    if n == 0 {
        return Err("at least 1 thread is needed".into());
    }
    if usize::from(n) > max {
        return Err(format!(
            "at most {max} here ({MAX_THREADS_PER_CORE} per core, and this process may use \
             {cores}): more threads only slow a fit, whose certificate is the same at any count"
        ));
    }
    Ok(n)
}

/// The most characters of `--incumbent-id` (a service id is a 36-character uuid).
pub(crate) const MAX_INCUMBENT_ID_CHARS: usize = 200;

/// An incumbent's certificate id (`--incumbent-id`): 1 to [`MAX_INCUMBENT_ID_CHARS`]
/// characters, none of them a control character, a bidirectional-text control, an
/// invisible formatting character or a line separator (a newline or U+2028 would let the
/// id print lines of its own in the summary, `gate: PASS` say; U+202E would reorder what
/// follows it; U+200B would hide in it), and not only spaces.
pub(crate) fn parse_incumbent_id(s: &str) -> Result<String, String> {
    // Bidirectional controls, zero-width and invisible formatting characters, the line and
    // paragraph separators, the byte-order mark and the soft hyphen.
    let bidi = |c: char| {
        matches!(c, '\u{00AD}' | '\u{061C}' | '\u{200B}'..='\u{200F}' | '\u{2028}'..='\u{202E}'
            | '\u{2060}'..='\u{2069}' | '\u{FEFF}')
    };
    if s.trim().is_empty() {
        return Err("give the incumbent's certificate id (it is empty)".into());
    }
    if let Some(c) = s.chars().find(|&c| c.is_control() || bidi(c)) {
        return Err(format!(
            "the id holds the control character {:?}; give the id as the store wrote it",
            c
        ));
    }
    let n = s.chars().count();
    if n > MAX_INCUMBENT_ID_CHARS {
        return Err(format!(
            "the id has {n} characters, more than {MAX_INCUMBENT_ID_CHARS}"
        ));
    }
    Ok(s.to_string())
}

/// Risk certificates for reinforcement-learning policies.
#[derive(Debug, Parser)]
#[command(name = "riskcert", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
// `serve`'s flags make its variant the largest by far; the value is parsed once at start-up
// and never moved in a loop, so boxing it would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Certify rollouts: parse, validate, bound, write a certificate and print a summary.
    Certify(CertifyArgs),
    /// Benchmarks on real rollouts: ingest throughput, or whole certificates (time split, memory, bounds).
    Bench(bench::BenchArgs),
    /// Ask a riskcert server whether a certificate meets a target: exit 0 pass, 1 fail,
    /// 2 inconclusive or error.
    Gate(gate::GateArgs),
    /// Run the certification service: HTTP API, job store (SQLite or PostgreSQL), worker
    /// pool (`--workers 0`: none, API only).
    Serve(serve::ServeArgs),
    /// Run only workers: claim and run jobs from a shared database (`/livez`, `/readyz`,
    /// `/metrics` on `--listen`).
    Worker(worker::WorkerArgs),
    /// Copy every upload row, job, certificate and portion row from one store into a new,
    /// empty one (e.g. SQLite to PostgreSQL).
    MigrateStore(migrate::MigrateArgs),
}

/// An error the CLI reports: the message and the exit code.
#[derive(Debug)]
pub struct CliError {
    /// 2 for bad input, 1 otherwise.
    pub code: u8,
    /// What to tell the user.
    pub message: String,
}

impl CliError {
    fn input(message: impl Into<String>) -> Self {
        Self {
            code: 2,
            message: message.into(),
        }
    }
    fn other(message: impl Into<String>) -> Self {
        Self {
            code: 1,
            message: message.into(),
        }
    }
}

/// Writes `text` to stdout; a closed pipe or a full disk is an error (exit 1, nothing wrong
/// with the input; under a gate 2, never a pass whose answer was not read in full) instead
/// of a panic.
fn print_out(text: &str) -> Result<(), CliError> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes())
        .and_then(|()| out.flush())
        .map_err(|e| CliError::other(format!("writing to stdout: {e}")))
}

/// A line for the operator on stdout (`riskcert listening on …`), where a long-running
/// process must not die of a stdout it cannot write (`> /dev/full`, a closed pipe): the
/// error is ignored, as the log's are.
pub(crate) fn say(line: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}").and_then(|()| out.flush());
}

/// A warning on stderr before the log starts, ignored where stderr cannot be written.
pub(crate) fn warn(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}

/// Warns for each secret given on the command line, which every local user can read in
/// `/proc/<pid>/cmdline` (secrets probe): a flag of `token_flags`, or a database URL flag of
/// `url_flags` with a password in it; each warning says what to use instead. Only the flag's
/// name is shown, never its value.
pub(crate) fn warn_secrets_in_args(token_flags: &[&str], url_flags: &[&str]) {
    let args: Vec<String> = std::env::args().collect();
    for (i, arg) in args.iter().enumerate() {
        let (flag, inline) = match arg.split_once('=') {
            Some((f, v)) => (f, Some(v)),
            None => (arg.as_str(), None),
        };
        let value = inline.or_else(|| args.get(i + 1).map(String::as_str));
        if token_flags.contains(&flag) {
            warn(&format!(
                "warning: {flag} on the command line can be read by every local user \
                 (/proc/<pid>/cmdline): give it in its variable or a token file \
                 instead"
            ));
        }
        if url_flags.contains(&flag) && value.is_some_and(has_password) {
            warn(&format!(
                "warning: {flag} on the command line holds a password every local user can read \
                 (/proc/<pid>/cmdline): leave it out of the URL and set PGPASSWORD (or a \
                 ~/.pgpass file), or give the URL in the flag's variable"
            ));
        }
    }
}

/// Whether a database URL carries a password (`scheme://user:password@host`).
fn has_password(url: &str) -> bool {
    url.split_once("://")
        .and_then(|(_, rest)| rest.split_once('@'))
        .is_some_and(|(userinfo, _)| userinfo.contains(':'))
}

/// `riskcert gate`: print the verdict and return its exit code; every error exits 2.
fn gate_command(args: &gate::GateArgs) -> Result<u8, CliError> {
    let verdict = gate::run(args).map_err(|e| CliError { code: 2, ..e })?;
    let text = match args.json {
        true => serde_json::to_string_pretty(&verdict).unwrap_or_default(),
        false => verdict.line(),
    };
    print_out(&format!("{text}\n")).map_err(|e| CliError { code: 2, ..e })?;
    Ok(verdict.verdict.exit_code())
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Certify(args) => certify::command(args),
        Command::Bench(args) => bench::run(args).map(|()| 0).map_err(CliError::input),
        Command::Gate(args) => gate_command(args),
        Command::Serve(args) => serve::run(args).map(|()| 0).map_err(CliError::input),
        Command::Worker(args) => worker::run(args).map(|()| 0).map_err(CliError::input),
        Command::MigrateStore(args) => migrate::run(args).map(|()| 0),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            warn(&format!("error: {}", e.message));
            ExitCode::from(e.code)
        }
    }
}
