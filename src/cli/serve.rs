//! `riskcert serve`: settings (flags or `RISKCERT_*` environment variables) of the API
//! process (with in-process workers, or none: `--workers 0`); the wiring and shutdown order
//! it shares with `riskcert worker` live in [`crate::app`].

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::api::{self, ApiConfig, ConnLimits, HostPolicy, HttpPolicy, Scope, Token};
use crate::app;
pub use crate::app::{LogFormat, wire};
use crate::certify::gate::GatePolicies;

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// Arguments of `riskcert serve` (each also read from its `RISKCERT_*` variable).
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on (port 0 picks a free port; the chosen address is printed).
    #[arg(long, env = "RISKCERT_BIND", default_value = "127.0.0.1:8080",
          value_parser = super::parse_listen_addr)]
    pub bind: SocketAddr,
    /// Directory for the uploads (and the SQLite database, when it is the store), created
    /// if missing; with several processes (API replicas, `riskcert worker`s), one directory
    /// they all share (NFS, a ReadWriteMany volume).
    #[arg(long, env = "RISKCERT_DATA_DIR", default_value = "riskcert-data")]
    pub data_dir: PathBuf,
    /// Database URL: `sqlite://…` or `postgres://user:password@host/db` (several processes
    /// on several machines; default: `sqlite://<data-dir>/riskcert.db`).
    #[arg(long, env = "RISKCERT_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Async workers claiming jobs (default: the number of cores); 0: none, an API-only
    /// process (jobs are run by `riskcert worker` processes on the same database).
    #[arg(long, env = "RISKCERT_WORKERS")]
    pub workers: Option<usize>,
    /// Fits running at once (default: the number of cores).
    #[arg(long, env = "RISKCERT_CONCURRENT_FITS")]
    pub concurrent_fits: Option<usize>,
    /// Threads of each fit (default: cores / concurrent fits, at least 1, so the fits running
    /// at once never use more threads than there are cores); certificates are the same at
    /// any value.
    #[arg(long, env = "RISKCERT_THREADS_PER_FIT", value_parser = super::parse_threads)]
    pub threads_per_fit: Option<u16>,
    /// Largest request body, all parts together: bytes, or with a suffix KiB, MiB, GiB.
    #[arg(long, env = "RISKCERT_MAX_UPLOAD_BYTES", default_value = "1GiB", value_parser = parse_size)]
    pub max_upload_bytes: u64,
    /// Longest pause in an upload's body before the upload is abandoned with 408 (its partial
    /// file deleted), e.g. 60s.
    #[arg(long, env = "RISKCERT_UPLOAD_IDLE_TIMEOUT", default_value = "60s", value_parser = parse_duration)]
    pub upload_idle_timeout: Duration,
    /// Queued jobs beyond which `POST /jobs` answers 503 with Retry-After.
    #[arg(long, env = "RISKCERT_MAX_QUEUED", default_value_t = 1000)]
    pub max_queued: i64,
    /// How long a worker's claim on a job lasts without a heartbeat (e.g. 30s); a job whose
    /// worker died is re-claimed after it.
    #[arg(long, env = "RISKCERT_LEASE", default_value = "30s", value_parser = parse_duration)]
    pub lease: Duration,
    /// After SIGTERM, how long `/readyz` answers 503 before the listener closes (load
    /// balancers notice), e.g. 2s.
    #[arg(long, env = "RISKCERT_DRAIN", default_value = "2s", value_parser = parse_duration)]
    pub drain: Duration,
    /// Bearer tokens, comma-separated: `SECRET` or `SECRET:write` (everything) or
    /// `SECRET:read` (GET routes and gates only) or `SECRET:metrics` (only /metrics, which
    /// then needs a token). None: no authentication. Prefer --token-file: arguments are
    /// visible to every local user (`ps`).
    #[arg(long = "token", env = "RISKCERT_TOKENS", value_delimiter = ',', value_parser = token_arg)]
    pub tokens: Vec<TokenArg>,
    /// Named gate policies (a JSON file, see deploy/gate-policies.example.json) that gates
    /// reference as `policy=NAME`; a malformed file stops start-up.
    #[arg(long, env = "RISKCERT_GATE_POLICIES")]
    pub gate_policies: Option<PathBuf>,
    /// Most bytes an upload may decode to (after gzip; plain uploads: their size), e.g.
    /// 8GiB. Over it: 413. Default: 8 × --max-upload-bytes, at most 16GiB (and never more
    /// than 64GiB, what the workers re-read uploads with).
    #[arg(long, env = "RISKCERT_MAX_DECODED_BYTES", value_parser = parse_size)]
    pub max_decoded_bytes: Option<u64>,
    /// Longest JSONL line (one episode), or JSON document, held in memory while it is
    /// parsed (at most 1GiB). Over it: 413.
    #[arg(long, env = "RISKCERT_MAX_LINE_BYTES", default_value = "64MiB", value_parser = parse_size)]
    pub max_line_bytes: u64,
    /// Most episodes in one upload. Over it: 413.
    #[arg(long, env = "RISKCERT_MAX_EPISODES", default_value_t = 1_000_000)]
    pub max_episodes: u64,
    /// Most steps in one upload, all episodes together. Over it: 413.
    #[arg(long, env = "RISKCERT_MAX_STEPS", default_value_t = 20_000_000)]
    pub max_steps: u64,
    /// Most floating-point operations one job may take, as estimated from its settings and
    /// upload before the 202 (e.g. 1e15, about a day of one core). Over it: 422.
    #[arg(long, env = "RISKCERT_MAX_JOB_COST", default_value = "1e15", value_parser = parse_flops)]
    pub max_job_cost: f64,
    /// Most memory one job may need, as estimated before the 202 (bytes, or KiB/MiB/GiB).
    /// Over it: 422.
    #[arg(long, env = "RISKCERT_MAX_JOB_MEMORY", default_value = "4GiB", value_parser = parse_size)]
    pub max_job_memory: u64,
    /// Uploads validated at once (each holds at most one line plus ~8 bytes a step); a
    /// request waits up to 30s for a slot, then gets 503 with Retry-After. Default: the
    /// number of cores.
    #[arg(long, env = "RISKCERT_MAX_VALIDATIONS")]
    pub max_validations: Option<usize>,
    /// A file of bearer tokens, one per line in the syntax of --token (blank lines and lines
    /// starting with # are skipped); added to --token. Keep it mode 0600.
    #[arg(long, env = "RISKCERT_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// Listen on a non-loopback address without any token (anyone who can reach the port
    /// may submit and cancel jobs). Without it such a --bind is refused.
    #[arg(long, env = "RISKCERT_ALLOW_ANONYMOUS")]
    pub allow_anonymous: bool,
    /// Further `Host` names accepted (comma-separated `name:port`, e.g. a reverse proxy's
    /// name). Bound to a loopback address, the server accepts only localhost, 127.0.0.1 and
    /// `[::1]` with its port, and these (421 otherwise: DNS rebinding); bound elsewhere, any
    /// Host unless this is given.
    #[arg(long, env = "RISKCERT_ALLOWED_HOSTS", value_delimiter = ',')]
    pub allowed_hosts: Vec<String>,
    /// Origins (`scheme://host[:port]`, comma-separated) that may send POST requests from a
    /// browser besides the server's own; any other `Origin` on a POST is 403 (cross-site
    /// request forgery).
    #[arg(long, env = "RISKCERT_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub allowed_origins: Vec<String>,
    /// Longest wait for a connection's complete request headers, from its opening or its
    /// previous answer (so also the keep-alive idle limit), e.g. 30s.
    #[arg(long, env = "RISKCERT_HEADER_TIMEOUT", default_value = "30s", value_parser = parse_duration)]
    pub header_timeout: Duration,
    /// Longest time for the body of a request other than POST /jobs, and longest stall of an
    /// answer the client does not read, e.g. 60s.
    #[arg(long, env = "RISKCERT_IDLE_TIMEOUT", default_value = "60s", value_parser = parse_duration)]
    pub idle_timeout: Duration,
    /// Longest time for the whole body of one POST /jobs (408 after it, nothing stored),
    /// whatever its pace; at the default --max-upload-bytes 1GiB, 1h means 300 KB/s.
    #[arg(long, env = "RISKCERT_UPLOAD_TIMEOUT", default_value = "1h", value_parser = parse_duration)]
    pub upload_timeout: Duration,
    /// Connections served at once; more wait in the accept queue until one closes. Keep it
    /// well below the process's open-file limit (`ulimit -n`).
    #[arg(long, env = "RISKCERT_MAX_CONNECTIONS", default_value_t = 1000)]
    pub max_connections: usize,
    /// Connections one client may have open at once (a client: an IPv4 address, or an IPv6
    /// /64); one more is answered 429 at once. None (the default): as many as
    /// --max-connections. Behind a reverse proxy every client has the proxy's address: cap
    /// there instead.
    #[arg(long, env = "RISKCERT_MAX_CONNECTIONS_PER_CLIENT")]
    pub max_connections_per_client: Option<usize>,
    /// After the drain, how long requests in progress may still take; connections open after
    /// it are dropped, so shutdown takes at most --drain plus this (plus stopping the fits).
    #[arg(long, env = "RISKCERT_SHUTDOWN_GRACE", default_value = "10s", value_parser = parse_duration)]
    pub shutdown_grace: Duration,
    /// Longest wall-clock time of one run of a job (e.g. 6h); a run still going is stopped
    /// and the job failed, saying so. None: no limit.
    #[arg(long, env = "RISKCERT_JOB_TIMEOUT", value_parser = parse_duration)]
    pub job_timeout: Option<Duration>,
    /// Delete a job's upload this many days after the job finished (certificates and their
    /// portion rows stay; the job and certificate then show `upload_deleted_at`). None: keep.
    #[arg(long, env = "RISKCERT_RETAIN_UPLOADS")]
    pub retain_uploads: Option<u32>,
    /// Delete the uploads of failed and cancelled jobs at the first sweep after they finish
    /// (at start-up and every `--sweep-interval`).
    #[arg(long, env = "RISKCERT_DELETE_FAILED_UPLOADS")]
    pub delete_failed_uploads: bool,
    /// How often the housekeeping sweep runs: stale partial uploads, retention, WAL
    /// checkpoint (e.g. 5m).
    #[arg(long, env = "RISKCERT_SWEEP_INTERVAL", default_value = "5m", value_parser = parse_duration)]
    pub sweep_interval: Duration,
    /// Log filter (tracing env-filter syntax), e.g. `info` or `riskcert=debug`.
    #[arg(long, env = "RISKCERT_LOG", default_value = "info")]
    pub log: String,
    /// Log lines on stderr: `text` (human-readable, key=value fields) or `json` (one
    /// object per line, for log shippers).
    #[arg(long, env = "RISKCERT_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// A parsed `--token`.
/// One `--token` value as given: parsed (and checked) by `tokens`, so that no error
/// message repeats it; its `Debug` hides it.
#[derive(Clone)]
pub struct TokenArg(String);

impl std::fmt::Debug for TokenArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TokenArg(***)")
    }
}

fn token_arg(s: &str) -> Result<TokenArg, String> {
    Ok(TokenArg(s.to_string()))
}

/// `SECRET`, or `SECRET:SCOPE` with SCOPE exactly `read`, `write` or `metrics`. Anything else
/// after a last `:` is an error rather than part of a write-scoped secret (a mistyped
/// `:READ` or `:ro` would otherwise grant write access); a secret containing `:` is given
/// with its scope written out. Messages never repeat the token.
fn parse_token(s: &str) -> Result<Token, String> {
    let (secret, scope) = match s.rsplit_once(':') {
        Some((secret, "read")) => (secret, Scope::Read),
        Some((secret, "write")) => (secret, Scope::Write),
        Some((secret, "metrics")) => (secret, Scope::Metrics),
        Some(_) => {
            return Err(
                "what follows the last `:` is not a scope: give exactly `read`, `write` \
                        or `metrics` (lower case), or write the scope out (SECRET:write) when \
                        the secret itself contains `:`"
                    .into(),
            );
        }
        None => (s, Scope::Write),
    };
    if secret.len() < 16 || !secret.bytes().all(|b| b.is_ascii_graphic()) {
        return Err("a token must be at least 16 visible ASCII characters (then optionally :read, :write or :metrics)".into());
    }
    Ok(Token {
        secret: secret.to_string(),
        scope,
    })
}

fn parse_flops(s: &str) -> Result<f64, String> {
    s.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && *v > 0.0)
        .ok_or_else(|| format!("`{s}` is not a positive number of FLOPs like 1e15"))
}

/// Default `--max-decoded-bytes`: 8 × the upload limit (gzip of JSON numbers reaches 5–10:1
/// on real rollouts), at most 16 GiB.
pub fn default_max_decoded_bytes(max_upload_bytes: u64) -> u64 {
    max_upload_bytes.saturating_mul(8).min(16 << 30)
}

/// The admission limits of `POST /jobs` from the flags.
fn admission(args: &ServeArgs) -> Result<api::Admission, String> {
    let decoded = args
        .max_decoded_bytes
        .unwrap_or_else(|| default_max_decoded_bytes(args.max_upload_bytes));
    if decoded > crate::ingest::DEFAULT_MAX_DECODED_BYTES {
        return Err(format!(
            "--max-decoded-bytes {decoded} is over {} (the limit the workers re-read uploads with)",
            crate::ingest::DEFAULT_MAX_DECODED_BYTES
        ));
    }
    if args.max_line_bytes > crate::ingest::DEFAULT_MAX_LINE_BYTES {
        return Err(format!(
            "--max-line-bytes {} is over {}",
            args.max_line_bytes,
            crate::ingest::DEFAULT_MAX_LINE_BYTES
        ));
    }
    if args.max_episodes < 2 || args.max_steps < 2 {
        return Err("--max-episodes and --max-steps must be at least 2".into());
    }
    if args.max_validations == Some(0) {
        return Err("--max-validations must be at least 1".into());
    }
    Ok(api::Admission::new(
        crate::ingest::IngestLimits {
            max_decoded_bytes: decoded,
            max_line_bytes: args.max_line_bytes,
            max_episodes: args.max_episodes.min(crate::ingest::DEFAULT_MAX_EPISODES),
            max_steps: args.max_steps.min(crate::ingest::DEFAULT_MAX_STEPS),
        },
        crate::certify::cost::Budget {
            max_flops: args.max_job_cost,
            max_bytes: args.max_job_memory as f64,
        },
        args.max_validations.unwrap_or_else(cores),
    ))
}

fn parse_duration(s: &str) -> Result<Duration, String> {
    humantime::parse_duration(s).map_err(|e| format!("`{s}` is not a duration like 30s or 2m: {e}"))
}

/// Bytes with an optional binary suffix: `1048576`, `64KiB`, `512MiB`, `1GiB`, `1TiB`.
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mult) = [
        ("TiB", 1u64 << 40),
        ("GiB", 1 << 30),
        ("MiB", 1 << 20),
        ("KiB", 1 << 10),
        ("B", 1),
    ]
    .iter()
    .find_map(|(suf, m)| t.strip_suffix(suf).map(|n| (n.trim(), *m)))
    .unwrap_or((t, 1));
    num.parse::<u64>()
        .ok()
        .and_then(|n| n.checked_mul(mult))
        .filter(|n| *n > 0)
        .ok_or_else(|| format!("`{s}` is not a positive size like 1048576, 64MiB or 1GiB"))
}

/// Run the service until SIGTERM or Ctrl-C.
pub fn run(args: &ServeArgs) -> Result<(), String> {
    app::private_umask();
    super::warn_secrets_in_args(&["--token"], &["--database-url"]);
    let workers = args.workers.unwrap_or_else(cores);
    let fits = args.concurrent_fits.unwrap_or_else(cores);
    if fits == 0 {
        return Err("--concurrent-fits must be at least 1".into());
    }
    app::check_lease(args.lease)?;
    if args.max_queued < 1 {
        return Err("--max-queued must be at least 1".into());
    }
    // Under a second, every upload or slow client would time out (`--idle-timeout 1ns`).
    for (flag, d) in [
        ("--header-timeout", args.header_timeout),
        ("--idle-timeout", args.idle_timeout),
        ("--upload-timeout", args.upload_timeout),
        ("--upload-idle-timeout", args.upload_idle_timeout),
    ] {
        if d < Duration::from_secs(1) {
            return Err(format!("{flag} must be at least 1s"));
        }
    }
    app::check_shutdown_wait("--drain", args.drain)?;
    app::check_shutdown_wait("--shutdown-grace", args.shutdown_grace)?;
    if workers > app::MAX_WORKERS {
        return Err(format!(
            "--workers {workers} is over the maximum {}; at most --concurrent-fits ({fits}) of them fit at once",
            app::MAX_WORKERS
        ));
    }
    if args.max_connections == 0 {
        return Err("--max-connections must be at least 1".into());
    }
    if args.max_connections_per_client == Some(0) {
        return Err(
            "--max-connections-per-client must be at least 1 (leave it out for no cap)".into(),
        );
    }
    let tokens = tokens(args)?;
    // `riskcert gate` reads its one token from RISKCERT_TOKEN; the server's are elsewhere,
    // and an operator who set the client's variable believes the server guarded.
    if tokens.is_empty() && std::env::var_os("RISKCERT_TOKEN").is_some() {
        super::warn(
            "warning: riskcert serve does not read RISKCERT_TOKEN (riskcert gate's token); it \
             reads RISKCERT_TOKENS (--token) and RISKCERT_TOKEN_FILE (--token-file): this \
             server runs without tokens",
        );
    }
    let authenticated = tokens.iter().any(|t| t.scope != Scope::Metrics);
    if !args.bind.ip().is_loopback() && !authenticated && !args.allow_anonymous {
        return Err(format!(
            "refusing to listen on {} without a token: anyone who can reach it could submit and cancel jobs and read every certificate. \
             Give --token-file (RISKCERT_TOKEN_FILE) or --token (RISKCERT_TOKENS), bind 127.0.0.1, or pass --allow-anonymous to accept this",
            args.bind
        ));
    }
    let gate_policies = load_gate_policies(args.gate_policies.as_deref())?;
    admission(args)?;
    allowed_hosts(args)?;
    allowed_origins(args)?;
    if args.job_timeout.is_some_and(|t| t < Duration::from_secs(1)) {
        return Err("--job-timeout must be at least 1s".into());
    }
    if args.sweep_interval < Duration::from_secs(1) {
        return Err("--sweep-interval must be at least 1s".into());
    }
    app::init_logs(&args.log, args.log_format)?;
    let runtime = app::runtime()?;
    runtime.block_on(serve(args, tokens, workers, fits, gate_policies))
}

/// Read and check `--gate-policies`; the error names the file and the problem.
pub fn load_gate_policies(path: Option<&std::path::Path>) -> Result<GatePolicies, String> {
    let Some(path) = path else {
        return Ok(GatePolicies::default());
    };
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("--gate-policies {}: {e}", path.display()))?;
    GatePolicies::parse(&text).map_err(|e| format!("--gate-policies {}: {e}", path.display()))
}

/// Says so on stderr when every user may read a token file: its secrets are then not
/// private (`chmod 600` it; group access, as a Kubernetes secret mounted 0440 has, is left
/// to the operator).
fn warn_if_readable_by_others(path: &std::path::Path) {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        if let Ok(m) = std::fs::metadata(path)
            && m.permissions().mode() & 0o007 != 0
        {
            super::warn(&format!(
                "warning: --token-file {}: mode {:o} lets every user read the secrets; chmod 600 it",
                path.display(),
                m.permissions().mode() & 0o777
            ));
        }
    }
}

/// `--token` and the lines of `--token-file` together, each secret once. Errors name the
/// `--token` value by its position or the file's line, never the token.
fn tokens(args: &ServeArgs) -> Result<Vec<Token>, String> {
    let mut out: Vec<(String, Token)> = Vec::new();
    for (k, t) in args.tokens.iter().enumerate() {
        let token = parse_token(t.0.trim()).map_err(|e| format!("--token value {}: {e}", k + 1))?;
        out.push((format!("--token value {}", k + 1), token));
    }
    if let Some(path) = &args.token_file {
        out.extend(file_tokens(path)?);
    }
    distinct_secrets(out)
}

/// The tokens, refused when two give one secret (`at` says where each came from).
pub(super) fn distinct_secrets(out: Vec<(String, Token)>) -> Result<Vec<Token>, String> {
    for (i, (at, t)) in out.iter().enumerate() {
        if let Some((again, _)) = out[..i].iter().find(|(_, u)| u.secret == t.secret) {
            return Err(format!(
                "{again} and {at} give the same secret: each secret has one scope (remove the \
                 line or value you do not mean)"
            ));
        }
    }
    Ok(out.into_iter().map(|(_, t)| t).collect())
}

/// The tokens of a `--token-file`, each with where it is (`--token-file PATH line N`): one
/// a line in the syntax of `--token`, blank lines and `#` comments skipped, at least one.
/// Errors name the file's line, never the token.
pub(super) fn file_tokens(path: &std::path::Path) -> Result<Vec<(String, Token)>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("--token-file {}: {e}", path.display()))?;
    warn_if_readable_by_others(path);
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = format!("--token-file {} line {}", path.display(), n + 1);
        let token = parse_token(line).map_err(|e| format!("{at}: {e}"))?;
        out.push((at, token));
    }
    if out.is_empty() {
        return Err(format!("--token-file {}: no token in it", path.display()));
    }
    Ok(out)
}

async fn serve(
    args: &ServeArgs,
    tokens: Vec<Token>,
    workers: usize,
    fits: usize,
    gate_policies: GatePolicies,
) -> Result<(), String> {
    let store = app::open_store(&args.data_dir, args.database_url.as_deref()).await?;
    // Jobs left `running` by a dead process are not re-queued here: another live process
    // may hold them. Workers take a job over once its lease has expired (see store::claim).
    store.set_max_queued(args.max_queued);
    let listener = tokio::net::TcpListener::bind(args.bind)
        .await
        .map_err(|e| format!("cannot listen on {}: {e}", args.bind))?;
    let addr = listener
        .local_addr()
        .map_err(|e| format!("cannot read the bound address: {e}"))?;
    let auth = tokens.iter().any(|t| t.scope != Scope::Metrics);
    let mut pool_config = app::pool_config(&store, workers, fits, args.lease);
    pool_config.job_timeout = args.job_timeout;
    if let Some(t) = args.threads_per_fit {
        pool_config.threads_per_fit = usize::from(t);
    }
    let fit_threads = pool_config.threads_per_fit;
    let (pool, state) = wire(
        &store,
        pool_config,
        ApiConfig {
            max_upload_bytes: args.max_upload_bytes,
            max_queued: args.max_queued,
            upload_idle_timeout: args.upload_idle_timeout,
            http: http_policy(args, addr)?,
            tokens,
            admission: admission(args)?.on_threads(fit_threads),
        },
    );
    let policy_names = gate_policies.names().join(",");
    let state = state.with_gate_policies(gate_policies);
    // Housekeeping, at start-up and every --sweep-interval: partial uploads of crashed
    // requests, retention, and a WAL checkpoint that keeps the WAL file bounded.
    let retention = crate::store::Retention {
        keep_uploads: args
            .retain_uploads
            .map(|d| Duration::from_secs(u64::from(d) * 86_400)),
        delete_failed: args.delete_failed_uploads,
    };
    let sweeper = tokio::spawn(app::sweep(
        store.clone(),
        retention,
        args.sweep_interval,
        state.clone(),
    ));
    // Fits that can run here at once: none without workers (the start line said fits=2).
    let fits = fits.min(workers);
    tracing::info!(%addr, workers, fits, engine = store.engine().as_str(), data_dir = %args.data_dir.display(), auth, gate_policies = %policy_names, "riskcert serving");
    if !auth && !addr.ip().is_loopback() {
        tracing::warn!(%addr, "--allow-anonymous: listening on a non-loopback address without tokens; anyone who can reach it may submit and cancel jobs");
    }
    super::say(&format!("riskcert listening on http://{addr}"));

    let (shutdown, stopper) = app::shutdown_on_signal(state.clone(), pool, args.drain);
    let limits = ConnLimits {
        header_timeout: args.header_timeout,
        idle_timeout: args.idle_timeout,
        max_connections: args.max_connections,
        shutdown_grace: args.shutdown_grace,
        max_per_client: args.max_connections_per_client,
    };
    let served = api::serve(listener, state, limits, shutdown).await;
    // The listener closed because of a signal: wait for the workers; otherwise stop them.
    stopper.finish().await;
    sweeper.abort();
    store.close().await;
    tracing::info!("shutdown complete");
    served.map_err(|e| format!("server error: {e}"))
}

/// `--allowed-hosts` in the spelling the requests' `Host` is compared in (`Name.` is `name`);
/// a value that is not `host[:port]` is an error naming it.
fn allowed_hosts(args: &ServeArgs) -> Result<Vec<String>, String> {
    let given = args.allowed_hosts.iter().filter(|h| !h.trim().is_empty());
    given
        .map(|h| {
            crate::api::normal_host(h).ok_or_else(|| {
                format!("--allowed-hosts: `{h}` is not a host[:port] (e.g. certs.example:8080)")
            })
        })
        .collect()
}

/// `--allowed-origins` in the spelling a browser's `Origin` is compared in (lowercase, no
/// trailing `/`); a value that is not `http(s)://host[:port]` is an error naming it (deploy
/// probe: `ci.example` without a scheme was taken, and matched no request ever).
fn allowed_origins(args: &ServeArgs) -> Result<Vec<String>, String> {
    let given = args
        .allowed_origins
        .iter()
        .map(|o| o.trim())
        .filter(|o| !o.is_empty());
    given
        .map(|o| {
            let origin = o.trim_end_matches('/').to_ascii_lowercase();
            let host = origin
                .strip_prefix("https://")
                .or_else(|| origin.strip_prefix("http://"));
            match host.and_then(crate::api::normal_host) {
                Some(_) => Ok(origin),
                None => Err(format!(
                    "--allowed-origins: `{o}` is not an origin (http:// or https:// and a \
                     host[:port], e.g. https://ci.example)"
                )),
            }
        })
        .collect()
}

/// The Host/Origin policy and body deadlines for a server listening on `addr`.
fn http_policy(args: &ServeArgs, addr: SocketAddr) -> Result<HttpPolicy, String> {
    let mut hosts = if addr.ip().is_loopback() {
        let mut h = HostPolicy::loopback(addr.port());
        // The bound address itself, e.g. 127.0.0.2:8080.
        h.push(addr.to_string());
        h
    } else {
        Vec::new()
    };
    let allowed = allowed_hosts(args)?;
    // A checked list names the loopback names too, wherever the server listens: a container's
    // health check (`curl http://127.0.0.1:8080/livez`) was a 421 under RISKCERT_ALLOWED_HOSTS,
    // and compose's workers waited for it forever. A rebinding page sends its own name, never
    // a loopback one, so these let no attack in.
    if !allowed.is_empty() && !addr.ip().is_loopback() {
        hosts.extend(HostPolicy::loopback(addr.port()));
    }
    hosts.extend(allowed);
    // Each name once (the bound address is often 127.0.0.1:PORT already), in order.
    let mut seen = std::collections::HashSet::new();
    hosts.retain(|h| seen.insert(h.clone()));
    Ok(HttpPolicy {
        hosts: HostPolicy {
            hosts,
            origins: allowed_origins(args)?,
        },
        upload_timeout: args.upload_timeout,
        body_timeout: args.idle_timeout,
    })
}
