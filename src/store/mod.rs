//! Durable state of the service: database rows (SQLite by default, or PostgreSQL; sqlx) for
//! uploads, jobs, certificates and per-portion metrics, and the content-addressed upload
//! files in the data directory (shared by every process of a deployment).
//!
//! Durability rules (design.md, "Service behaviour users rely on"):
//! - SQLite runs in WAL mode with `synchronous=FULL`, so a committed transaction
//!   survives a power cut; the WAL file is kept bounded (`journal_size_limit` and a
//!   periodic `wal_checkpoint(TRUNCATE)`, [`Store::checkpoint`]);
//! - an upload is streamed to `tmp/`, fsync'd, validated, renamed to `uploads/<sha256>` and its
//!   directory fsync'd **before** the job row that names it commits (also when the same
//!   bytes were already there);
//! - a job changes state only through compare-and-set updates (`WHERE status = … AND
//!   lease_owner = …`), and a certificate is written in the same transaction as the job's
//!   `succeeded` state, so every job reaches exactly one terminal state with at most one
//!   certificate; a job whose cancel was accepted never becomes `succeeded`.
//!
//! Files: `engine` (what differs between SQLite and PostgreSQL), `error` (the error enum),
//! `records` (rows and listings' types), `jobs` (the job life cycle), `lease` (when a lease
//! has expired on SQLite), `certificates`, `uploads` (files, sweeps, retention), `limits`
//! (size caps), `migrations`, `copy` (`riskcert migrate-store`).

mod certificates;
mod copy;
mod engine;
mod error;
mod jobs;
mod lease;
mod limits;
mod migrations;
mod records;
mod secret;
mod upload;
mod uploads;

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sqlx::Row;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use tokio::sync::Notify;

use engine::{DbPool, on_pool};
pub use engine::{
    EngineKind, has_sqlite_scheme, is_url_scheme, looks_like_a_parameter_name,
    shows_parameter_value,
};

pub use copy::Copied;
pub use error::{Result, StoreError, out_of_descriptors};
pub use jobs::{CORRUPT_ROW, Claim, Outcome};
pub use limits::{
    MAX_LABEL_BYTES, MAX_METADATA_BYTES, MAX_SETTINGS_BYTES, check_labels, check_settings,
    check_submission,
};
pub use records::{
    CertificateRecord, CertificateSummary, Cursor, Job, JobRequest, JobStatus, NewJob, Page,
    PolicySummary, PortionRow, Submitted, UploadInfo, metadata_label, new_id, now_ms, rfc3339,
};
pub use upload::{PendingUpload, UploadSink};
pub use uploads::{Retention, STALE_PARTIAL, UNNEEDED_UPLOAD_GRACE};

/// A log directive that leaves out PostgreSQL's notices below a warning (sqlx logs each at
/// INFO, e.g. `relation "_sqlx_migrations" already exists, skipping` at every start).
pub const QUIET_NOTICES: &str = "sqlx::postgres::notice=warn";

/// Largest WAL file kept on disk after a checkpoint (SQLite's `journal_size_limit`).
pub const WAL_SIZE_LIMIT: u64 = 64 << 20;

/// The durable state: a database pool and the data directory.
#[derive(Debug, Clone)]
pub struct Store {
    pool: DbPool,
    /// Woken (one waiter each time) when a job is queued: by this process's inserts, and on
    /// PostgreSQL by every process's `NOTIFY`.
    job_queued: Arc<Notify>,
    /// The PostgreSQL `LISTEN` task, aborted at [`Store::close`].
    listener: Arc<Mutex<Option<tokio::task::JoinHandle<()>>>>,
    data_dir: PathBuf,
    leases: Arc<Mutex<lease::LeaseWatch>>,
    /// Queued jobs beyond which [`Store::insert_job`] refuses (`i64::MAX`: no cap).
    max_queued: Arc<AtomicI64>,
    /// Added to the wall clock (tests of clock steps; 0 otherwise).
    wall_offset_ms: Arc<AtomicI64>,
    /// Directory fsyncs of committed uploads.
    dir_syncs: Arc<std::sync::atomic::AtomicU64>,
    /// The order key this process read last ([`Store::order_secret`] says when it changes).
    key_seen: Arc<Mutex<Option<[u8; 32]>>>,
}

impl Store {
    /// Open (creating if needed) the database at `database_url` (`sqlite://…` or
    /// `postgres://…`; default `sqlite://<data_dir>/riskcert.db`) and the upload directories
    /// under `data_dir`, and apply the migrations. On PostgreSQL, a task on the current tokio
    /// runtime listens for new jobs (see [`Store::job_queued`]). A database without
    /// riskcert's schema beside stored uploads is refused ([`StoreError::ReplacedDatabase`]).
    pub async fn open(data_dir: &Path, database_url: Option<&str>) -> Result<Store> {
        Store::open_as(data_dir, database_url, Beside::Deployment).await
    }

    /// Open the database `riskcert migrate-store` copies into: like [`Store::open`], but a
    /// new database beside the source's uploads is what it expects.
    pub async fn open_copy_target(data_dir: &Path, database_url: &str) -> Result<Store> {
        Store::open_as(data_dir, Some(database_url), Beside::CopySource).await
    }

    async fn open_as(data_dir: &Path, database_url: Option<&str>, beside: Beside) -> Result<Store> {
        create_dir(data_dir)?;
        let job_queued = Arc::new(Notify::new());
        let (pool, listener) = match (EngineKind::of_url(database_url)?, database_url) {
            (EngineKind::Postgres, Some(url)) => {
                let pool = engine::connect_postgres(url, data_dir, beside).await?;
                let task =
                    tokio::spawn(engine::listen_for_jobs(url.to_string(), job_queued.clone()));
                (DbPool::Postgres(pool), Some(task))
            }
            _ => (
                DbPool::Sqlite(open_sqlite(data_dir, database_url, beside).await?),
                None,
            ),
        };
        let store = Store {
            pool,
            job_queued,
            listener: Arc::new(Mutex::new(listener)),
            data_dir: data_dir.to_path_buf(),
            leases: Arc::default(),
            max_queued: Arc::new(AtomicI64::new(i64::MAX)),
            wall_offset_ms: Arc::default(),
            dir_syncs: Arc::default(),
            key_seen: Arc::default(),
        };
        // The upload directories are made only once the store is known to be this
        // directory's: a refused start leaves nothing behind (on an unmounted volume's empty
        // mount point, say).
        // So is the order secret; a damaged one stops the start.
        let key_was_missing = !data_dir.join(secret::ORDER_KEY_FILE).exists();
        let checked = store.check_uploads_present().await.and_then(|()| {
            ["uploads", "tmp"]
                .iter()
                .try_for_each(|sub| create_dir(&data_dir.join(sub)))?;
            secret::load_or_create(data_dir, true).map(|key| store.saw_key(&key, false))
        });
        if let Err(e) = checked {
            store.close().await;
            return Err(e);
        }
        if key_was_missing {
            store.warn_new_key_beside_jobs().await;
        }
        store.clean_partial_uploads();
        Ok(store)
    }

    /// A new order key beside a store that already holds jobs (a migration or restore that
    /// left `order.key` behind: PostgreSQL probe) gives every stored upload submitted again
    /// another order, a second draw: said in the log, with what to do.
    async fn warn_new_key_beside_jobs(&self) {
        let jobs: std::result::Result<(i64,), sqlx::Error> = on_pool!(&self.pool, |p| {
            sqlx::query_as("SELECT COUNT(*) FROM jobs")
                .fetch_one(p)
                .await
        });
        if let Ok((jobs @ 1..,)) = jobs {
            tracing::warn!(
                path = %self.data_dir.join(secret::ORDER_KEY_FILE).display(),
                jobs,
                "made a new order key beside a store that already holds jobs: an upload submitted again gets another episode order than its certificate records. If this store was migrated or restored, stop every process, copy order.key from the old data directory (cp -p) and start again"
            );
        }
    }

    /// Which engine this store runs on.
    pub fn engine(&self) -> EngineKind {
        EngineKind::from(&self.pool)
    }

    /// Resolves when a job may have been queued (one waiter per wake-up): after an insert or
    /// retry in this process, and on PostgreSQL after one in any process (`LISTEN`). Idle
    /// workers wait on it besides their slow poll.
    pub async fn job_queued(&self) {
        self.job_queued.notified().await;
    }

    /// The data directory.
    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// The secret that keys every upload's episode order under this data directory
    /// (`DATA_DIR/order.key`, checked at open and read again at each use, so that every
    /// process of a deployment uses the file's key).
    pub fn order_secret(&self) -> Result<crate::certify::order::OrderSecret> {
        let existed = self.data_dir.join(secret::ORDER_KEY_FILE).exists();
        let key = secret::load_or_create(&self.data_dir, false)?;
        self.saw_key(&key, existed);
        Ok(key)
    }

    /// Note the key read; one that replaced the key read before (`replaced_file`: the file
    /// was there, not made now) is said in the log (re-probe: another valid key copied over
    /// the file while the service ran was used without a word, and an upload submitted
    /// again got another order). A key made because the file was missing is said where it
    /// is made.
    fn saw_key(&self, key: &crate::certify::order::OrderSecret, replaced_file: bool) {
        let Ok(mut seen) = self.key_seen.lock() else {
            return;
        };
        if replaced_file && seen.is_some_and(|k| k != key.0) {
            tracing::warn!(
                path = %self.data_dir.join(secret::ORDER_KEY_FILE).display(),
                "the order key changed while this process ran (replaced?), so an upload submitted again gets another episode order than its certificate records. If it was replaced by mistake, stop every process, restore order.key from a backup (cp -p) and start again"
            );
        }
        *seen = Some(key.0);
    }

    /// Cap the queue: [`Store::insert_job`] and [`Store::retry_job`] refuse with
    /// [`StoreError::QueueFull`] when `max` jobs are queued, checked in the insert's own
    /// transaction (so concurrent submissions cannot overshoot it).
    pub fn set_max_queued(&self, max: i64) {
        self.max_queued.store(max, Ordering::SeqCst);
    }

    /// Step this store's wall clock by `ms` (simulates an NTP step or a resumed VM in
    /// tests). Leases do not depend on it; only the recorded times do.
    #[doc(hidden)]
    pub fn step_wall_clock(&self, ms: i64) {
        self.wall_offset_ms.fetch_add(ms, Ordering::SeqCst);
    }

    /// The wall clock (Unix ms) this store records times with.
    pub fn now(&self) -> i64 {
        now_ms().saturating_add(self.wall_offset_ms.load(Ordering::SeqCst))
    }

    /// Whether the database answers.
    pub async fn ping(&self) -> Result<()> {
        on_pool!(&self.pool, |p| sqlx::query("SELECT 1")
            .execute(p)
            .await
            .map(drop)?);
        Ok(())
    }

    /// Whether uploads can be stored (`write`: `uploads/` and `tmp/` under the data directory
    /// are directories that are not read-only) or read (`uploads/` is a directory): a lost
    /// volume mount, or a file put in their place, fails every `POST /jobs` (or every job)
    /// while the database still answers. Read by `/readyz`.
    pub async fn uploads_usable(&self, write: bool) -> Result<()> {
        let subs: &[&str] = if write {
            &["uploads", "tmp"]
        } else {
            &["uploads"]
        };
        for sub in subs {
            let path = self.data_dir.join(sub);
            let meta = tokio::fs::metadata(&path)
                .await
                .map_err(|source| StoreError::Io {
                    action: "cannot read",
                    path: path.clone(),
                    source,
                })?;
            if !meta.is_dir() || (write && meta.permissions().readonly()) {
                return Err(StoreError::Io {
                    action: "cannot use for uploads",
                    path,
                    source: std::io::Error::other("not a writable directory"),
                });
            }
        }
        Ok(())
    }

    /// Copy the WAL into the database and truncate it to zero bytes
    /// (`wal_checkpoint(TRUNCATE)`); returns whether it completed (a reader in another
    /// connection can hold it back; the next call catches up). With `journal_size_limit`
    /// this keeps the WAL file bounded however large a burst of writes was. On PostgreSQL
    /// there is nothing to do (the server manages its WAL): `true`.
    pub async fn checkpoint(&self) -> Result<bool> {
        let DbPool::Sqlite(pool) = &self.pool else {
            return Ok(true);
        };
        let r = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
            .fetch_one(pool)
            .await?;
        let busy: i64 = r.try_get(0)?;
        Ok(busy == 0)
    }

    /// Close the pool (on SQLite this checkpoints the WAL) and stop listening.
    pub async fn close(&self) {
        if let Some(task) = self.listener.lock().ok().and_then(|mut l| l.take()) {
            task.abort();
        }
        on_pool!(&self.pool, |p| p.close().await);
    }
}

/// Create a missing SQLite database file readable by its owner only (0600: it holds every
/// certificate and job) before SQLite opens it, which gives its `-wal` and `-shm` files the
/// same mode; its directory must exist. An existing file is left alone.
fn private_db_file(path: &Path) -> Result<()> {
    if path.as_os_str().is_empty() || path.exists() {
        return Ok(());
    }
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
    if let Some(dir) = dir.filter(|d| !d.is_dir()) {
        return Err(StoreError::MissingDirectory {
            dir: dir.to_path_buf(),
        });
    }
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    match o.open(path) {
        Ok(_) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(()),
        Err(source) => Err(StoreError::Io {
            action: "cannot create the database file",
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// `url` with its `sqlite:` scheme in lower case, as sqlx reads it: sqlx strips only a
/// lower-case scheme, so `SQLITE:x.db` would open a file named `SQLITE:x.db`.
fn lower_sqlite_scheme(url: &str) -> std::borrow::Cow<'_, str> {
    if engine::has_sqlite_scheme(url) && !url.starts_with("sqlite:") {
        format!("sqlite:{}", &url[7..]).into()
    } else {
        url.into()
    }
}

/// Why the SQLite `url` (its scheme in lower case) names a database the store cannot use,
/// if it does: read-only (`mode=ro`, `immutable`: a server would start and then fail every
/// job it accepted, and a missing file would be created before SQLite refused it), in memory
/// (`:memory:`, percent-encoded or not, `mode=memory`: every accepted job would be forgotten
/// when the process exits, and no `riskcert worker` could share it), or no plain file: an
/// empty path (a private temporary database for each connection), a SQLite `file:` URI
/// (whose own parameters, `mode=memory` among them, SQLite reads), another VFS (`memdb`).
/// The query is decoded as sqlx decodes it (a percent-encoded `mode=r%6F` is caught too),
/// and the path as sqlx resolves it; from the URL as given, since sqlx's own rebuilt URL of
/// an in-memory database does not parse.
fn unusable_sqlite_url(url: &str) -> Option<StoreError> {
    let rest = url
        .trim_start_matches("sqlite://")
        .trim_start_matches("sqlite:");
    let (database, query) = rest.split_once('?').unwrap_or((rest, ""));
    let in_memory = |setting: &str| StoreError::InMemory {
        setting: setting.to_string(),
    };
    let no_file = |reason: String| StoreError::NoSqliteFile { reason };
    if database == ":memory:" {
        return Some(in_memory(":memory:"));
    }
    let pairs: Vec<(String, String)> = serde_urlencoded::from_str(query).unwrap_or_default();
    let refused = pairs
        .iter()
        .find_map(|(k, v)| match (k.as_str(), v.as_str()) {
            ("mode", "ro") => Some(StoreError::ReadOnly {
                setting: "mode=ro".into(),
            }),
            ("immutable", "true" | "1") => Some(StoreError::ReadOnly {
                setting: "immutable".into(),
            }),
            ("mode", "memory") => Some(in_memory("mode=memory")),
            ("vfs", vfs) => Some(no_file(format!(
                "it asks for the SQLite VFS `{vfs}`; riskcert's store runs on the default one \
             (a `memdb` one would be forgotten at exit): drop `vfs`"
            ))),
            _ => None,
        });
    if refused.is_some() {
        return refused;
    }
    let options = SqliteConnectOptions::from_str(url).ok()?;
    let file = options.get_filename().to_string_lossy();
    if file.is_empty() {
        Some(no_file(
            "it names no file (SQLite would give each connection a private temporary \
             database): give sqlite://PATH"
                .into(),
        ))
    } else if file == ":memory:" {
        Some(in_memory(":memory:"))
    } else if file.starts_with("file:") {
        Some(no_file(format!(
            "its path `{file}` is a SQLite `file:` URI, whose own parameters (mode=memory, \
             vfs) SQLite would read: give the path itself (sqlite://PATH)"
        )))
    } else {
        None
    }
}

/// The database file a SQLite URL names (`None` for another engine or a URL sqlx cannot
/// read), for a caller that must not create it (`riskcert migrate-store --from`).
pub fn sqlite_file(url: &str) -> Option<PathBuf> {
    let url = lower_sqlite_scheme(url);
    match EngineKind::of_url(Some(&url)) {
        Ok(EngineKind::Sqlite) if unusable_sqlite_url(&url).is_none() => {
            let options = SqliteConnectOptions::from_str(&url).ok()?;
            Some(options.get_filename().to_path_buf())
        }
        _ => None,
    }
}

/// Create the directory `p` (and its parents) if missing, readable by its owner alone.
fn create_dir(p: &Path) -> Result<()> {
    if p.is_dir() {
        return Ok(());
    }
    let mut b = std::fs::DirBuilder::new();
    b.recursive(true);
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut b, 0o700);
    b.create(p).map_err(|source| StoreError::Io {
        action: "cannot create directory",
        path: p.to_path_buf(),
        source,
    })
}

/// What a store is opened beside: what a database without riskcert's schema may mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Beside {
    /// A deployment's data directory: stored uploads there mean a lost database.
    Deployment,
    /// `riskcert migrate-store`'s source: the uploads are the source's.
    CopySource,
}

impl Beside {
    /// Refuse to migrate a database without the schema (`has_schema` false) beside stored
    /// uploads, unless they are a copy source's.
    fn check(self, has_schema: bool, data_dir: &Path) -> Result<()> {
        match (self, has_schema) {
            (Beside::Deployment, false) => migrations::refuse_replaced_database(data_dir),
            _ => Ok(()),
        }
    }
}

/// Open the SQLite database (WAL, `synchronous=FULL`, foreign keys, a bounded WAL) and
/// apply its migrations.
async fn open_sqlite(
    data_dir: &Path,
    database_url: Option<&str>,
    beside: Beside,
) -> Result<sqlx::SqlitePool> {
    let options = match database_url {
        Some(url) => {
            let url = lower_sqlite_scheme(url);
            if let Some(e) = unusable_sqlite_url(&url) {
                return Err(e);
            }
            SqliteConnectOptions::from_str(&url)?
        }
        None => SqliteConnectOptions::new().filename(data_dir.join("riskcert.db")),
    };
    let file = options.get_filename().to_path_buf();
    private_db_file(&file)?;
    let options = options
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Full)
        .foreign_keys(true)
        .pragma("journal_size_limit", WAL_SIZE_LIMIT.to_string())
        .busy_timeout(Duration::from_secs(10));
    let _turn = migrations::sqlite_turn(&file).await?;
    let pool = SqlitePoolOptions::new()
        .max_connections(8)
        .acquire_timeout(Duration::from_secs(10))
        .connect_with(options)
        .await
        .map_err(|e| error::sqlite_open_error(&file, e))?;
    if let Err(e) = beside.check(migrations::sqlite_has_schema(&pool).await?, data_dir) {
        pool.close().await;
        return Err(e);
    }
    migrations::sqlite().run(&pool).await?;
    match writable(&pool).await {
        Ok(()) => {}
        Err(e) if error::is_sqlite_read_only(&e) => return Err(error::sqlite_open_error(&file, e)),
        // A full disk or a busy file now may pass: the store waits for them as it runs.
        Err(e) => {
            tracing::warn!(file = %file.display(), error = %e, "the database could not be written at start-up")
        }
    }
    Ok(pool)
}

/// Whether the database can be written: SQLite opens a file it may not write (its mode,
/// its owner, an immutable flag) read-only without a word, and a migrated one needs no
/// write to open, so a read-only store started "ready" and answered `500` to every upload.
/// Setting `user_version` to the value it has writes the header and nothing else.
async fn writable(pool: &sqlx::SqlitePool) -> std::result::Result<(), sqlx::Error> {
    let version: i64 = sqlx::query_scalar("PRAGMA user_version")
        .fetch_one(pool)
        .await?;
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "PRAGMA user_version = {version}"
    )))
    .execute(pool)
    .await?;
    Ok(())
}
