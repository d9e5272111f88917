//! `riskcert worker`: a process that only claims and runs jobs from a shared database
//! (PostgreSQL, or one SQLite file on one machine), reading uploads from the shared data
//! directory; its HTTP surface is `/livez`, `/readyz` and `/metrics` on `--listen`. Any
//! number of workers and API processes (`riskcert serve --workers 0`) share one database.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::api::{self, ApiConfig, ConnLimits};
use crate::app::{self, LogFormat};

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// Arguments of `riskcert worker` (each also read from its `RISKCERT_*` variable).
#[derive(Debug, clap::Args)]
pub struct WorkerArgs {
    /// Database URL shared with the API processes: `postgres://user:password@host/db`
    /// (or `sqlite://<data-dir>/riskcert.db` on one machine).
    #[arg(long, env = "RISKCERT_DATABASE_URL")]
    pub database_url: String,
    /// The data directory the API processes write uploads to (shared: NFS, a ReadWriteMany
    /// volume); workers read `uploads/` in it.
    #[arg(long, env = "RISKCERT_DATA_DIR", default_value = "riskcert-data")]
    pub data_dir: PathBuf,
    /// Address of the probes and metrics (`/livez`, `/readyz`, `/metrics`; port 0 picks a
    /// free port, printed).
    #[arg(long, env = "RISKCERT_WORKER_LISTEN", default_value = "127.0.0.1:9091",
          value_parser = super::parse_listen_addr)]
    pub listen: SocketAddr,
    /// Fits running at once (default: the number of cores).
    #[arg(long, env = "RISKCERT_CONCURRENT_FITS")]
    pub concurrent_fits: Option<usize>,
    /// Threads of each fit (default: cores / concurrent fits, at least 1); certificates are
    /// the same at any value. Give the API processes the same value (the same variable): they
    /// size each job's memory for it before the `202`.
    #[arg(long, env = "RISKCERT_THREADS_PER_FIT", value_parser = super::parse_threads)]
    pub threads_per_fit: Option<u16>,
    /// How long a claim on a job lasts without a heartbeat (e.g. 30s); a job whose worker
    /// died is taken over by another after it.
    #[arg(long, env = "RISKCERT_LEASE", default_value = "30s", value_parser = parse_duration)]
    pub lease: Duration,
    /// After SIGTERM, how long `/readyz` answers 503 before the listener closes; the fits
    /// stop at once and their jobs go back to the queue (e.g. 2s).
    #[arg(long, env = "RISKCERT_DRAIN", default_value = "2s", value_parser = parse_duration)]
    pub drain: Duration,
    /// Longest wall-clock time of one run of a job (e.g. 6h). None: no limit.
    #[arg(long, env = "RISKCERT_JOB_TIMEOUT", value_parser = parse_duration)]
    pub job_timeout: Option<Duration>,
    /// A file of bearer tokens in the syntax of `riskcert serve --token-file` (the API's own
    /// file will do). A worker serves only probes and metrics: with a `SECRET:metrics` token
    /// in it, `/metrics` needs that token (or a read or write one); `/livez` and `/readyz`
    /// stay open. None: `/metrics` is open to whoever reaches --listen.
    #[arg(long, env = "RISKCERT_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// Log filter (tracing env-filter syntax), e.g. `info` or `riskcert=debug`.
    #[arg(long, env = "RISKCERT_LOG", default_value = "info")]
    pub log: String,
    /// Log lines on stderr: `text` or `json`.
    #[arg(long, env = "RISKCERT_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

fn parse_duration(s: &str) -> Result<Duration, String> {
    humantime::parse_duration(s).map_err(|e| format!("`{s}`: {e} (e.g. 30s, 5m)"))
}

/// Run a worker until SIGTERM or Ctrl-C: claim, fit, write outcomes; at shutdown, stop the
/// fits and release their leases.
pub fn run(args: &WorkerArgs) -> Result<(), String> {
    crate::app::private_umask();
    super::warn_secrets_in_args(&[], &["--database-url"]);
    if args.token_file.is_none() && std::env::var_os("RISKCERT_TOKENS").is_some() {
        super::warn(
            "warning: riskcert worker does not read RISKCERT_TOKENS (the API's --token); its \
             /metrics stays open: give the tokens in a file, --token-file (RISKCERT_TOKEN_FILE)",
        );
    }
    let fits = args.concurrent_fits.unwrap_or_else(cores);
    if fits == 0 {
        return Err("--concurrent-fits must be at least 1".into());
    }
    app::check_lease(args.lease)?;
    app::check_shutdown_wait("--drain", args.drain)?;
    if args.job_timeout.is_some_and(|t| t < Duration::from_secs(1)) {
        return Err("--job-timeout must be at least 1s".into());
    }
    let tokens = match &args.token_file {
        Some(path) => super::serve::distinct_secrets(super::serve::file_tokens(path)?)?,
        None => Vec::new(),
    };
    app::init_logs(&args.log, args.log_format)?;
    app::runtime()?.block_on(work(args, fits, tokens))
}

async fn work(args: &WorkerArgs, fits: usize, tokens: Vec<api::Token>) -> Result<(), String> {
    let store = app::open_store(&args.data_dir, Some(&args.database_url)).await?;
    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .map_err(|e| format!("cannot listen on {}: {e}", args.listen))?;
    let addr = listener
        .local_addr()
        .map_err(|e| format!("cannot read the bound address: {e}"))?;
    let mut config = app::pool_config(&store, fits, fits, args.lease);
    config.job_timeout = args.job_timeout;
    if let Some(t) = args.threads_per_fit {
        config.threads_per_fit = usize::from(t);
    }
    let api_config = ApiConfig {
        tokens,
        ..ApiConfig::default()
    };
    let threads_per_fit = config.threads_per_fit;
    let (pool, state) = app::wire(&store, config, api_config);
    tracing::info!(%addr, fits, threads_per_fit, engine = store.engine().as_str(), data_dir = %args.data_dir.display(), "riskcert worker running");
    super::say(&format!("riskcert worker listening on http://{addr}"));
    let (shutdown, stopper) = app::shutdown_on_signal(state.clone(), pool, args.drain);
    let served = api::serve_worker(listener, state, ConnLimits::default(), shutdown).await;
    stopper.finish().await;
    store.close().await;
    tracing::info!("worker stopped");
    served.map_err(|e| format!("server error: {e}"))
}
