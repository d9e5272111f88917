//! `riskcert serve`: settings (flags or `RISKCERT_*` environment variables), wiring of store,
//! worker pool and API, and the shutdown order (drain → stop fits and release leases →
//! finish in-flight requests → close the database).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use crate::api::{self, ApiConfig, AppState, Scope, Token};
use crate::jobs::{Pool, PoolConfig};
use crate::metrics::Metrics;
use crate::store::Store;

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// Arguments of `riskcert serve` (each also read from its `RISKCERT_*` variable).
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on (port 0 picks a free port; the chosen address is printed).
    #[arg(long, env = "RISKCERT_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// Directory for the SQLite database and the uploads (created if missing).
    #[arg(long, env = "RISKCERT_DATA_DIR", default_value = "riskcert-data")]
    pub data_dir: PathBuf,
    /// Database URL (default: `sqlite://<data-dir>/riskcert.db`).
    #[arg(long, env = "RISKCERT_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Async workers claiming jobs (default: the number of cores).
    #[arg(long, env = "RISKCERT_WORKERS")]
    pub workers: Option<usize>,
    /// Fits running at once, one core each (default: the number of cores).
    #[arg(long, env = "RISKCERT_CONCURRENT_FITS")]
    pub concurrent_fits: Option<usize>,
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
    /// `SECRET:read` (GET routes and gates only). None: no authentication.
    #[arg(long = "token", env = "RISKCERT_TOKENS", value_delimiter = ',', value_parser = parse_token)]
    pub tokens: Vec<TokenArg>,
    /// Longest wall-clock time of one run of a job (e.g. 6h); a run still going is stopped
    /// and the job failed, saying so. None: no limit.
    #[arg(long, env = "RISKCERT_JOB_TIMEOUT", value_parser = parse_duration)]
    pub job_timeout: Option<Duration>,
    /// Delete a job's upload this many days after the job finished (certificates and their
    /// portion rows stay; the job and certificate then show `upload_deleted_at`). None: keep.
    #[arg(long, env = "RISKCERT_RETAIN_UPLOADS")]
    pub retain_uploads: Option<u32>,
    /// Delete the uploads of failed and cancelled jobs as soon as they finish.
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

/// How `riskcert serve` writes its logs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines with key=value fields.
    Text,
    /// One JSON object per line.
    Json,
}

/// A parsed `--token`.
#[derive(Clone)]
pub struct TokenArg(Token);

impl std::fmt::Debug for TokenArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

fn parse_token(s: &str) -> Result<TokenArg, String> {
    let (secret, scope) = match s.rsplit_once(':') {
        Some((secret, "read")) => (secret, Scope::Read),
        Some((secret, "write")) => (secret, Scope::Write),
        _ => (s, Scope::Write),
    };
    if secret.len() < 16 || !secret.bytes().all(|b| b.is_ascii_graphic()) {
        return Err("a token must be at least 16 visible ASCII characters (then optionally :read or :write)".into());
    }
    Ok(TokenArg(Token {
        secret: secret.to_string(),
        scope,
    }))
}

fn parse_duration(s: &str) -> Result<Duration, String> {
    humantime::parse_duration(s).map_err(|e| format!("`{s}` is not a duration like 30s or 2m: {e}"))
}

/// Bytes with an optional binary suffix: `1048576`, `64KiB`, `512MiB`, `1GiB`.
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mult) = [
        ("GiB", 1u64 << 30),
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

/// A signal this soon after the first is taken as the same request, not a second one.
const DUPLICATE_SIGNAL: Duration = Duration::from_secs(1);

/// Run the service until SIGTERM or Ctrl-C.
pub fn run(args: &ServeArgs) -> Result<(), String> {
    let workers = args.workers.unwrap_or_else(cores);
    let fits = args.concurrent_fits.unwrap_or_else(cores);
    if workers == 0 || fits == 0 {
        return Err("--workers and --concurrent-fits must be at least 1".into());
    }
    if args.lease < Duration::from_secs(3) {
        return Err(format!(
            "--lease {} is too short: heartbeats need a lease of at least 3s",
            humantime::format_duration(args.lease)
        ));
    }
    if args.lease > Duration::from_secs(3600) {
        return Err(format!(
            "--lease {} is too long: a job whose process died waits this long before another worker takes it over; at most 1h",
            humantime::format_duration(args.lease)
        ));
    }
    if args.upload_idle_timeout.is_zero() {
        return Err("--upload-idle-timeout must be more than 0s".into());
    }
    if args.max_queued < 1 {
        return Err("--max-queued must be at least 1".into());
    }
    if args.job_timeout.is_some_and(|t| t < Duration::from_secs(1)) {
        return Err("--job-timeout must be at least 1s".into());
    }
    if args.sweep_interval < Duration::from_secs(1) {
        return Err("--sweep-interval must be at least 1s".into());
    }
    let filter = tracing_subscriber::EnvFilter::try_new(&args.log)
        .map_err(|e| format!("--log `{}`: {e}", args.log))?;
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match args.log_format {
        LogFormat::Text => logs
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .try_init(),
        LogFormat::Json => logs.json().try_init(),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the async runtime: {e}"))?;
    runtime.block_on(serve(args, workers, fits))
}

/// Wire a store, a worker pool (started on the current tokio runtime) and the API state that
/// [`api::router`] serves; they share one [`Metrics`].
pub fn wire(store: &Store, pool: PoolConfig, api: ApiConfig) -> (Pool, AppState) {
    let metrics = Arc::new(Metrics::default());
    let pool = Pool::start(store.clone(), pool, metrics.clone());
    let state = AppState::new(store.clone(), pool.handle(), metrics, api);
    (pool, state)
}

async fn serve(args: &ServeArgs, workers: usize, fits: usize) -> Result<(), String> {
    let store = Store::open(&args.data_dir, args.database_url.as_deref())
        .await
        .map_err(|e| format!("cannot open the store in {}: {e}", args.data_dir.display()))?;
    // Jobs left `running` by a dead process are not re-queued here: another live process
    // may hold them. Workers take a job over once its lease has expired (see store::claim).
    store.set_max_queued(args.max_queued);
    let listener = tokio::net::TcpListener::bind(args.bind)
        .await
        .map_err(|e| format!("cannot listen on {}: {e}", args.bind))?;
    let addr = listener
        .local_addr()
        .map_err(|e| format!("cannot read the bound address: {e}"))?;
    let mut pool_config = PoolConfig::new(workers, fits, args.lease);
    pool_config.job_timeout = args.job_timeout;
    let (pool, state) = wire(
        &store,
        pool_config,
        ApiConfig {
            max_upload_bytes: args.max_upload_bytes,
            max_queued: args.max_queued,
            upload_idle_timeout: args.upload_idle_timeout,
            tokens: args.tokens.iter().map(|t| t.0.clone()).collect(),
        },
    );
    // Housekeeping, at start-up and every --sweep-interval: partial uploads of crashed
    // requests, retention, and a WAL checkpoint that keeps the WAL file bounded.
    let retention = crate::store::Retention {
        keep_uploads: args
            .retain_uploads
            .map(|d| Duration::from_secs(u64::from(d) * 86_400)),
        delete_failed: args.delete_failed_uploads,
    };
    let sweeper = tokio::spawn(sweep(
        store.clone(),
        retention,
        args.sweep_interval,
        state.clone(),
    ));
    tracing::info!(%addr, workers, fits, data_dir = %args.data_dir.display(), auth = !args.tokens.is_empty(), "riskcert serving");
    println!("riskcert listening on http://{addr}");

    let drain = args.drain;
    let (stopped_tx, stopped_rx) = tokio::sync::oneshot::channel::<Pool>();
    let pool_slot = Arc::new(tokio::sync::Mutex::new(Some(pool)));
    let shutdown = {
        let state = state.clone();
        let pool_slot = pool_slot.clone();
        async move {
            shutdown_signal().await;
            tracing::info!(drain = %humantime::format_duration(drain), "shutdown: draining (a second signal exits at once)");
            let first = std::time::Instant::now();
            tokio::spawn(async move {
                loop {
                    shutdown_signal().await;
                    // One signal delivered twice (a wrapper such as `timeout` forwarding it to
                    // its child, a group kill) is not a second request.
                    if first.elapsed() >= DUPLICATE_SIGNAL {
                        tracing::warn!(
                            "second signal: exiting now; jobs still running are re-queued at the next start"
                        );
                        std::process::exit(130);
                    }
                    tracing::info!("signal within 1s of the first: taken as the same request");
                }
            });
            state.set_draining();
            // Stop fits now (their jobs go back to the queue) while /readyz says 503.
            if let Some(pool) = pool_slot.lock().await.take() {
                let _ = stopped_tx.send(pool);
            }
            tokio::time::sleep(drain).await;
            tracing::info!("shutdown: closing the listener; in-flight requests finish");
        }
    };
    let stopper = tokio::spawn(async move {
        if let Ok(pool) = stopped_rx.await {
            pool.shutdown().await;
            tracing::info!("shutdown: workers stopped, leases released");
        }
    });
    let served = api::serve(listener, state, shutdown).await;
    // The listener closed because of a signal: wait for the workers; otherwise stop them.
    if let Some(pool) = pool_slot.lock().await.take() {
        pool.shutdown().await;
    }
    let _ = stopper.await;
    sweeper.abort();
    store.close().await;
    tracing::info!("shutdown complete");
    served.map_err(|e| format!("server error: {e}"))
}

/// The housekeeping loop (see [`serve`]).
async fn sweep(store: Store, retention: crate::store::Retention, every: Duration, state: AppState) {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let s = store.clone();
        let _ = tokio::task::spawn_blocking(move || s.clean_partial_uploads()).await;
        if retention != crate::store::Retention::default() {
            match store.apply_retention(&retention).await {
                Ok(n) => state.uploads_deleted(n),
                Err(e) => tracing::error!(error = %e, "retention sweep failed"),
            }
        }
        if let Err(e) = store.checkpoint().await {
            tracing::warn!(error = %e, "WAL checkpoint failed");
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
