//! Wiring shared by the service's processes (`riskcert serve` and `riskcert worker`): logs,
//! the data directory and store, the worker pool with its metrics, housekeeping, and the
//! shutdown order (signal → draining, `/readyz` 503 → fits stopped and leases released →
//! listener closed after `--drain` → database closed).

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use crate::api::{ApiConfig, AppState};
use crate::jobs::{Pool, PoolConfig};
use crate::metrics::Metrics;
use crate::store::{EngineKind, Store};

/// How the service's processes write their logs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines with key=value fields.
    Text,
    /// One JSON object per line.
    Json,
}

/// How often an idle worker looks for work on PostgreSQL, where `LISTEN/NOTIFY` wakes it on
/// every new job (the poll only catches expired leases and lost notifications).
pub const PG_POLL: Duration = Duration::from_secs(5);

/// The log's stderr, whose write errors are dropped: on a stderr that cannot be written
/// (`2> /dev/full`, a closed pipe) tracing-subscriber reported the failure with `eprintln!`,
/// which panicked, and a server died of its own log line. A lost log line is lost either way.
struct LogSink(std::io::Stderr);

impl std::io::Write for LogSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = self.0.write_all(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let _ = self.0.flush();
        Ok(())
    }
}

/// Install the log subscriber (stderr) with `filter` (tracing env-filter syntax). PostgreSQL's
/// notices below a warning (`relation "_sqlx_migrations" already exists, skipping` at every
/// start, which sqlx logs at INFO) are left out unless the filter names `sqlx`.
pub fn init_logs(filter: &str, format: LogFormat) -> Result<(), String> {
    let quiet = match (filter.contains("sqlx"), filter.trim().is_empty()) {
        (true, _) => filter.to_string(),
        (false, true) => crate::store::QUIET_NOTICES.to_string(),
        (false, false) => format!("{filter},{}", crate::store::QUIET_NOTICES),
    };
    let env = tracing_subscriber::EnvFilter::try_new(&quiet)
        .map_err(|e| format!("--log `{filter}`: {e}"))?;
    let logs = tracing_subscriber::fmt()
        .with_env_filter(env)
        .with_writer(|| LogSink(std::io::stderr()));
    let _ = match format {
        LogFormat::Text => logs
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .try_init(),
        LogFormat::Json => logs.json().try_init(),
    };
    Ok(())
}

/// The multi-threaded tokio runtime the processes run on.
pub fn runtime() -> Result<tokio::runtime::Runtime, String> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the async runtime: {e}"))
}

/// Refuse a lease too short for heartbeats (< 3 s) or so long that a dead worker's job waits
/// for hours (> 1 h).
pub fn check_lease(lease: Duration) -> Result<(), String> {
    if lease < Duration::from_secs(3) {
        return Err(format!(
            "--lease {} is too short: heartbeats need a lease of at least 3s",
            humantime::format_duration(lease)
        ));
    }
    if lease > Duration::from_secs(3600) {
        return Err(format!(
            "--lease {} is too long: a job whose process died waits this long before another worker takes it over; at most 1h",
            humantime::format_duration(lease)
        ));
    }
    Ok(())
}

/// Refuse a shutdown wait (`--drain`, `--shutdown-grace`) over 1 h: shutdown takes at most
/// their sum, which an orchestrator's kill timeout must cover; a day-long drain is a typo.
pub fn check_shutdown_wait(flag: &str, wait: Duration) -> Result<(), String> {
    if wait > Duration::from_secs(3600) {
        return Err(format!(
            "{flag} is too long ({}): shutdown waits this long before it ends; at most 1h",
            humantime::format_duration(wait)
        ));
    }
    Ok(())
}

/// The most `--workers` (job runners) a process starts: each holds a task and a database
/// connection's worth of state, while at most `--concurrent-fits` of them fit at once.
pub const MAX_WORKERS: usize = 1024;

/// Create the private data directory (and the SQLite file when it is the store) and open
/// the store at `database_url` (default: SQLite in `data_dir`).
pub async fn open_store(data_dir: &Path, database_url: Option<&str>) -> Result<Store, String> {
    open_store_as(data_dir, database_url, false).await
}

/// [`open_store`] for `riskcert migrate-store`'s target, a new database beside the source's
/// uploads ([`Store::open_copy_target`]).
pub async fn open_copy_target(data_dir: &Path, database_url: &str) -> Result<Store, String> {
    open_store_as(data_dir, Some(database_url), true).await
}

async fn open_store_as(
    data_dir: &Path,
    database_url: Option<&str>,
    copy_target: bool,
) -> Result<Store, String> {
    private_dirs(data_dir)?;
    // Name what failed to open: the database the URL names (its password redacted), or the
    // data directory's own SQLite file.
    let place = match database_url {
        Some(url) => format!("the database {}", without_password(url)),
        None => format!("the store in {}", data_dir.display()),
    };
    let opened = match (copy_target, database_url) {
        (true, Some(url)) => Store::open_copy_target(data_dir, url).await,
        _ => Store::open(data_dir, database_url).await,
    };
    opened.map_err(|e| format!("cannot open {place}: {e}"))
}

/// `url` with its passwords replaced by `***`, in the user info and in the value of every
/// query parameter but those the driver reads that hold no secret
/// ([`crate::store::shows_parameter_value`]; a name that looks like none is hidden too)
/// (`postgres://app:secret@db/riskcert` → `postgres://app:***@db/riskcert`), for messages. The user info ends at the last `@`,
/// so an unencoded `/`, `?`, `#` or `@` in a password stays hidden. A value that is no URL
/// (its scheme no plain word: a libpq `key=value` string, even one holding `://`) and no
/// `sqlite:PATH` is not shown at all: its password could be spelled in too many ways
/// (`password = x`, quoted, after a tab) to hide each.
pub fn without_password(url: &str) -> String {
    let not_shown = || "(a value that is no URL, not shown: it may hold a password)".to_string();
    if crate::store::has_sqlite_scheme(url) {
        return url.to_string();
    }
    let Some((scheme, rest)) = url.split_once("://") else {
        return not_shown();
    };
    if !crate::store::is_url_scheme(scheme) {
        return not_shown();
    }
    let (user_info, after) = match rest.rsplit_once('@') {
        Some((u, a)) => (Some(u), a),
        None => (None, rest),
    };
    let end = after.find(['/', '?', '#']).unwrap_or(after.len());
    let authority = match user_info {
        Some(u) => {
            let user = u.split_once(':').map_or(u, |(user, _)| user);
            let hidden = if u.contains(':') { ":***" } else { "" };
            format!("{user}{hidden}@{}", &after[..end])
        }
        None => after[..end].to_string(),
    };
    let tail = match after[end..].split_once('?') {
        Some((path, query)) => {
            let params: Vec<String> = query
                .split('&')
                .map(|kv| {
                    let (k, _) = kv.split_once('=').unwrap_or((kv, ""));
                    let decoded: Vec<(String, String)> =
                        serde_urlencoded::from_str(k).unwrap_or_default();
                    let name = decoded.first().map_or(k.to_string(), |(n, _)| n.clone());
                    if !crate::store::looks_like_a_parameter_name(&name) {
                        // A secret pasted in place of a name (`?S3cret`) is no name to show.
                        "***".to_string()
                    } else if !crate::store::shows_parameter_value(&name) {
                        // A password, or a value under a name the driver does not read
                        // (`pwd`, `token`): it may be a secret.
                        format!("{k}=***")
                    } else {
                        kv.to_string()
                    }
                })
                .collect();
            format!("{path}?{}", params.join("&"))
        }
        None => after[end..].to_string(),
    };
    format!("{scheme}://{authority}{tail}")
}

/// Create the data directory and its `uploads/` and `tmp/` readable by this user only
/// (0700); an existing data directory that others may enter is kept as it is, with a warning.
fn private_dirs(dir: &Path) -> Result<(), String> {
    if dir.exists() && !dir.is_dir() {
        return Err(format!(
            "the data directory {} is not a directory; give a directory (it is created if missing)",
            dir.display()
        ));
    }
    #[cfg(unix)]
    if let Ok(meta) = std::fs::metadata(dir) {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            tracing::warn!(data_dir = %dir.display(), mode = format!("{mode:o}"), "the data directory is open to other local users (uploads, certificates, the database); chmod 700 it");
        }
    }
    // Its uploads/ and tmp/ are the store's to make, once it has opened (a refused start
    // leaves none behind).
    if !dir.exists() {
        let mut b = std::fs::DirBuilder::new();
        b.recursive(true);
        #[cfg(unix)]
        std::os::unix::fs::DirBuilderExt::mode(&mut b, 0o700);
        b.create(dir)
            .map_err(|e| format!("cannot create the data directory {}: {e}", dir.display()))?;
    }
    Ok(())
}

/// The pool settings for `workers` workers running `fits` fits at once under `lease`; on
/// PostgreSQL the idle poll is slow ([`PG_POLL`]): notifications wake the workers.
pub fn pool_config(store: &Store, workers: usize, fits: usize, lease: Duration) -> PoolConfig {
    let mut config = PoolConfig::new(workers, fits, lease);
    if store.engine() == EngineKind::Postgres {
        config.poll = PG_POLL;
    }
    config
}

/// Wire a store, a worker pool (started on the current tokio runtime; `pool.workers` 0:
/// none, an API-only process) and the API state that [`crate::api::router`] serves; they
/// share one [`Metrics`].
pub fn wire(store: &Store, pool: PoolConfig, api: ApiConfig) -> (Pool, AppState) {
    let metrics = Arc::new(Metrics::default());
    let pool = Pool::start(store.clone(), pool, metrics.clone());
    let state = AppState::new(store.clone(), pool.handle(), metrics, api);
    (pool, state)
}

/// A signal this soon after the first is taken as the same request, not a second one.
const DUPLICATE_SIGNAL: Duration = Duration::from_secs(1);

/// The shutdown of a process serving `state` with `pool`: returns the future that the
/// connection loop stops on (it resolves `drain` after the first SIGTERM or Ctrl-C, the
/// state draining and the pool stopping meanwhile), and a handle to await at the end, which
/// returns once the pool has stopped (every fit stopped, its lease released).
pub fn shutdown_on_signal(
    state: AppState,
    pool: Pool,
    drain: Duration,
) -> (
    impl std::future::Future<Output = ()> + Send + 'static,
    Stopper,
) {
    let slot = Arc::new(tokio::sync::Mutex::new(Some(pool)));
    let (stopped_tx, stopped_rx) = tokio::sync::oneshot::channel::<Pool>();
    let listener_stop = {
        let slot = slot.clone();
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
                            "second signal: exiting now; jobs still running are taken over once their leases expire"
                        );
                        std::process::exit(130);
                    }
                    tracing::info!("signal within 1s of the first: taken as the same request");
                }
            });
            state.set_draining();
            // Stop fits now (their jobs go back to the queue) while /readyz says 503.
            if let Some(pool) = slot.lock().await.take() {
                let _ = stopped_tx.send(pool);
            }
            tokio::time::sleep(drain).await;
            tracing::info!("shutdown: closing the listener; in-flight requests finish");
        }
    };
    let task = tokio::spawn(async move {
        if let Ok(pool) = stopped_rx.await {
            pool.shutdown().await;
            tracing::info!("shutdown: workers stopped, leases released");
        }
    });
    (listener_stop, Stopper { slot, task })
}

/// See [`shutdown_on_signal`].
#[derive(Debug)]
pub struct Stopper {
    slot: Arc<tokio::sync::Mutex<Option<Pool>>>,
    task: tokio::task::JoinHandle<()>,
}

impl Stopper {
    /// Stop the pool if no signal did (the listener ended for another reason), and wait
    /// until it has stopped.
    pub async fn finish(self) {
        if let Some(pool) = self.slot.lock().await.take() {
            pool.shutdown().await;
        }
        let _ = self.task.await;
    }
}

/// The housekeeping loop of an API process, at start-up and every `every`: partial uploads
/// of crashed requests, stored uploads no job needs (older than
/// [`crate::store::UNNEEDED_UPLOAD_GRACE`]), retention, and (SQLite) a WAL checkpoint that keeps the WAL bounded.
pub async fn sweep(
    store: Store,
    retention: crate::store::Retention,
    every: Duration,
    state: AppState,
) {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let s = store.clone();
        let _ = tokio::task::spawn_blocking(move || s.clean_partial_uploads()).await;
        // Each file removed is logged ("upload file deleted: no job needs it"); the
        // uploads-deleted counter counts jobs whose upload was given up, not files.
        if let Err(e) = store
            .purge_unneeded_uploads(crate::store::UNNEEDED_UPLOAD_GRACE)
            .await
        {
            tracing::error!(error = %e, "sweep of unneeded uploads failed");
        }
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

/// Resolves at SIGTERM, SIGHUP (the terminal that started the process closed: its default
/// action killed the process at once, leases held and unlogged) or Ctrl-C.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let on = |kind: tokio::signal::unix::SignalKind, name: &'static str| async move {
        match tokio::signal::unix::signal(kind) {
            Ok(mut s) => {
                s.recv().await;
                tracing::info!(signal = name, "shutting down");
            }
            Err(e) => {
                tracing::error!(error = %e, signal = name, "cannot listen for the signal");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(unix)]
    let (term, hup) = (
        on(tokio::signal::unix::SignalKind::terminate(), "SIGTERM"),
        on(tokio::signal::unix::SignalKind::hangup(), "SIGHUP"),
    );
    #[cfg(not(unix))]
    let (term, hup) = (std::future::pending::<()>(), std::future::pending::<()>());
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
        _ = hup => {}
    }
}

/// Files and directories this process creates are private to its user whatever umask it
/// was started under: under 0777 they were created mode 0000 (unreadable to riskcert itself
/// when not root), under 0022 the database 0644. Called by `serve` and `worker` before they
/// create anything.
#[allow(unsafe_code)]
pub fn private_umask() {
    // SAFETY: umask(2) only sets the process's file mode creation mask; it takes a plain
    // integer, touches no memory of ours and cannot fail.
    #[cfg(unix)]
    unsafe {
        libc::umask(0o077);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A database URL in a message keeps its user and host, never its password.
    #[test]
    fn database_urls_lose_their_password() {
        for (url, shown) in [
            (
                "postgres://app:secret@db:5432/riskcert",
                "postgres://app:***@db:5432/riskcert",
            ),
            ("postgres://app@db/riskcert", "postgres://app@db/riskcert"),
            (
                "postgres://db/riskcert?sslmode=require&password=x",
                "postgres://db/riskcert?sslmode=require&password=***",
            ),
            ("sqlite:///data/riskcert.db", "sqlite:///data/riskcert.db"),
            ("postgres://a:b@c@db/x", "postgres://a:***@db/x"),
            // The re-probe's: unencoded `/`, `?`, `#` in a password, an encoded key, a
            // libpq string holding `://`.
            (
                "postgres://app:hun/ter2@db:5/x",
                "postgres://app:***@db:5/x",
            ),
            ("postgres://app:hun?ter2@db/x", "postgres://app:***@db/x"),
            ("postgres://app:hun#ter2@db/x", "postgres://app:***@db/x"),
            (
                "postgres://app@db/x?pass%77ord=hunter2&sslpassword=h4",
                "postgres://app@db/x?pass%77ord=***&sslpassword=***",
            ),
            // A secret pasted where a parameter's name goes is not shown either.
            (
                "postgres://app@db/x?sslmode=require&Hunter2_Secret",
                "postgres://app@db/x?sslmode=require&***",
            ),
            // Only the values of parameters the driver reads and that hold no secret show.
            (
                "postgres://app@db/x?pwd=h2&token=h3&connect_timeout=h4&application_name=rc",
                "postgres://app@db/x?pwd=***&token=***&connect_timeout=***&application_name=rc",
            ),
            (
                "host=db password=hunter2 options=a://b",
                "(a value that is no URL, not shown: it may hold a password)",
            ),
        ] {
            assert_eq!(without_password(url), shown, "{url}");
        }
    }
}
