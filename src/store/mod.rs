//! Durable state of the service: SQLite (sqlx) rows for uploads, jobs, certificates and
//! per-portion metrics, and the content-addressed upload files beside the database.
//!
//! Durability rules (design.md, "Service behaviour users rely on"):
//! - the database runs in WAL mode with `synchronous=FULL`, so a committed transaction
//!   survives a power cut;
//! - an upload is streamed to `tmp/`, fsync'd, validated, renamed to `uploads/<sha256>` and its
//!   directory fsync'd **before** the job row that names it commits;
//! - a job changes state only through compare-and-set updates (`WHERE status = … AND
//!   lease_owner = …`), and a certificate is written in the same transaction as the job's
//!   `succeeded` state, so every job reaches exactly one terminal state with at most one
//!   certificate.

mod upload;

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::Row;
use sqlx::SqlSafeStr;
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use thiserror::Error;

pub use upload::{PendingUpload, UploadSink};

/// What can go wrong in the store.
#[derive(Debug, Error)]
pub enum StoreError {
    /// The database refused or failed an operation.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrations could not be applied.
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A file operation on the data directory failed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An `Idempotency-Key` was reused for a different request.
    #[error(
        "Idempotency-Key `{key}` was already used for a different request (job {job_id}); use a new key for new bytes or settings"
    )]
    IdempotencyConflict {
        /// The key.
        key: String,
        /// The job the key belongs to.
        job_id: String,
    },
    /// No such row.
    #[error("{what} {id} not found")]
    NotFound {
        /// `job` or `certificate`.
        what: &'static str,
        /// The id asked for.
        id: String,
    },
    /// The job is in a state that does not allow the operation.
    #[error("job {id} is already {status}")]
    Finished {
        /// The job.
        id: String,
        /// Its terminal state.
        status: JobStatus,
    },
    /// A stored row could not be decoded (corrupt or hand-edited database).
    #[error("stored {what} is corrupt: {reason}")]
    Corrupt {
        /// Which row.
        what: String,
        /// What is wrong.
        reason: String,
    },
}

impl StoreError {
    /// Whether the same call may succeed if retried shortly: the database was locked
    /// (SQLITE_BUSY / SQLITE_LOCKED) or no pooled connection came free in time.
    pub fn is_transient(&self) -> bool {
        match self {
            StoreError::Database(e) => {
                matches!(e, sqlx::Error::PoolTimedOut)
                    || e.as_database_error()
                        .and_then(|d| d.code())
                        .is_some_and(|c| c == "5" || c == "6")
            }
            _ => false,
        }
    }
}

/// Result type of the store.
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// Milliseconds since the Unix epoch, now.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

/// RFC 3339 (UTC, milliseconds) of a unix-millisecond time.
pub fn rfc3339(ms: i64) -> String {
    let t = UNIX_EPOCH + Duration::from_millis(u64::try_from(ms).unwrap_or(0));
    humantime::format_rfc3339_millis(t).to_string()
}

/// The filterable label of run metadata `key` (`policy_id`, `env_id`): a string as it is, a
/// number or boolean as its JSON text (`1234`), anything else none.
pub fn metadata_label(metadata: &serde_json::Map<String, Value>, key: &str) -> Option<String> {
    match metadata.get(key)? {
        Value::String(s) => Some(s.clone()),
        v @ (Value::Number(_) | Value::Bool(_)) => Some(v.to_string()),
        _ => None,
    }
}

/// A new time-ordered id (UUIDv7).
pub fn new_id() -> String {
    uuid::Uuid::now_v7().to_string()
}

/// The life cycle of a job: `queued → running → succeeded | failed | cancelled`
/// (`running → queued` again when a lease is released or expires).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    /// Waiting for a worker.
    Queued,
    /// Held by a worker under a lease.
    Running,
    /// Finished with a certificate.
    Succeeded,
    /// Finished with an error.
    Failed,
    /// Cancelled by a user.
    Cancelled,
}

impl JobStatus {
    /// Every state, in life-cycle order.
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    /// The name stored and shown.
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    /// Whether no further transition can happen.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

impl std::fmt::Display for JobStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        JobStatus::ALL
            .into_iter()
            .find(|v| v.as_str() == s)
            .ok_or_else(|| {
                format!("unknown job status `{s}` (expected queued, running, succeeded, failed or cancelled)")
            })
    }
}

/// An upload's identity, as recorded beside its file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UploadInfo {
    /// Hex SHA-256 of the bytes (also the file name).
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
    /// `json`, `jsonl` or `mcap`.
    pub format: String,
    /// Episodes it holds.
    pub episodes: u64,
    /// Steps it holds.
    pub steps: u64,
}

/// What a submission asks for, stored with the job so a worker (in any process, after any
/// restart) runs exactly that.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JobRequest {
    /// A JSON config object (the certificate's `config` keys, nested), if given.
    pub config: Option<Value>,
    /// `key=value` settings in order (query parameters).
    pub sets: Vec<(String, String)>,
}

/// A new job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// The validation upload (already committed with [`Store::commit_upload`]).
    pub validation: UploadInfo,
    /// The test upload, if any.
    pub test: Option<UploadInfo>,
    /// Settings.
    pub request: JobRequest,
    /// Hex SHA-256 over the uploads' hashes and the request: equal requests, equal hash.
    pub request_sha256: String,
    /// The client's `Idempotency-Key`.
    pub idempotency_key: Option<String>,
    /// `metadata.policy_id` of the validation upload.
    pub policy_id: Option<String>,
    /// `metadata.env_id` of the validation upload.
    pub env_id: Option<String>,
}

/// A job row.
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    /// UUIDv7.
    pub id: String,
    /// State.
    pub status: JobStatus,
    /// Unix ms.
    pub created_at: i64,
    /// Unix ms of the last change (state, progress, heartbeat).
    pub updated_at: i64,
    /// Unix ms of the first claim.
    pub started_at: Option<i64>,
    /// Unix ms of the terminal state.
    pub finished_at: Option<i64>,
    /// How many times a worker claimed it.
    pub attempts: i64,
    /// The validation upload.
    pub validation: UploadInfo,
    /// The test upload's hash.
    pub test_sha256: Option<String>,
    /// Settings.
    pub request: JobRequest,
    /// Hash of the request (idempotency).
    pub request_sha256: String,
    /// `metadata.policy_id`.
    pub policy_id: Option<String>,
    /// `metadata.env_id`.
    pub env_id: Option<String>,
    /// The worker holding the lease.
    pub lease_owner: Option<String>,
    /// Unix ms at which the lease expires.
    pub lease_expires_at: Option<i64>,
    /// A cancel was asked for while running.
    pub cancel_requested: bool,
    /// The latest progress report (JSON).
    pub progress: Option<Value>,
    /// Why it failed.
    pub error: Option<String>,
    /// Its certificate, once succeeded.
    pub certificate_id: Option<String>,
}

/// A certificate and its per-portion rows, ready to store.
#[derive(Debug, Clone)]
pub struct CertificateRecord {
    /// UUIDv7.
    pub id: String,
    /// The job that made it.
    pub job_id: String,
    /// Unix ms.
    pub created_at: i64,
    /// `input.metadata.policy_id`.
    pub policy_id: Option<String>,
    /// `input.metadata.env_id`.
    pub env_id: Option<String>,
    /// `value_risk.method`.
    pub method: String,
    /// `value_risk.bound`.
    pub bound: f64,
    /// `value_risk.bound_raw`.
    pub bound_raw: f64,
    /// The certificate JSON.
    pub body: String,
    /// One row per statement.
    pub portions: Vec<PortionRow>,
}

/// One statement of a chain, as stored in `portion_metrics`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PortionRow {
    /// `recursive`, `nr-ni` or `nr-i`.
    pub chain: String,
    /// Statement index t, 1-based.
    pub index: i64,
    /// Episodes [from, to) of the bound sample.
    pub episodes: [i64; 2],
    /// Kept steps used to train.
    pub n_train: i64,
    /// Units in the bound.
    pub n_bound: i64,
    /// KL(ρ_t‖prior).
    pub kl: f64,
    /// ε_t = (KL + ln(…))/n.
    pub epsilon: f64,
    /// E_t (absent for the first statement).
    pub e_t: Option<f64>,
    /// B_t.
    pub b_t: f64,
    /// Training loss of the stage.
    pub train_loss: Option<f64>,
    /// Seconds training the stage.
    pub seconds: Option<f64>,
}

/// A certificate's list entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CertificateSummary {
    /// Certificate id.
    pub id: String,
    /// Job id.
    pub job_id: String,
    /// RFC 3339.
    pub created_at: String,
    /// `input.metadata.policy_id`.
    pub policy_id: Option<String>,
    /// `input.metadata.env_id`.
    pub env_id: Option<String>,
    /// `value_risk.method`.
    pub method: String,
    /// `value_risk.bound`.
    pub bound: f64,
    /// `value_risk.bound_raw`.
    pub bound_raw: f64,
}

/// A page request: at most `limit` rows after skipping `offset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Page {
    /// Rows to return (1..=500).
    pub limit: i64,
    /// Rows to skip.
    pub offset: i64,
}

/// What a submission turned into.
#[derive(Debug, Clone)]
pub enum Submitted {
    /// A new job was queued.
    Created(Job),
    /// The same `Idempotency-Key` and the same request: the existing job.
    Replayed(Job),
}

/// The migrations, embedded in the binary (`migrations/`).
fn migrator() -> Migrator {
    let m = |version: i64, description: &'static str, sql: &'static str| {
        Migration::new(
            version,
            Cow::Borrowed(description),
            MigrationType::Simple,
            sql.into_sql_str(),
            false,
        )
    };
    Migrator::with_migrations(vec![m(
        1,
        "service",
        include_str!("../../migrations/0001_service.sql"),
    )])
}

/// Age after which a partial upload in `tmp/` is taken for a crash's leftover.
pub const STALE_PARTIAL: Duration = Duration::from_secs(15 * 60);

/// The durable state: a SQLite pool and the data directory.
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    data_dir: PathBuf,
}

macro_rules! job_select {
    ($tail:literal) => {
        concat!(
            "SELECT j.id, j.status, j.created_at, j.updated_at, j.started_at, j.finished_at, j.attempts, ",
            "j.validation_sha256, u.bytes AS v_bytes, u.format AS v_format, u.episodes AS v_episodes, u.steps AS v_steps, ",
            "j.test_sha256, j.request, j.request_sha256, j.policy_id, j.env_id, j.lease_owner, j.lease_expires_at, ",
            "j.cancel_requested, j.progress, j.error, j.certificate_id ",
            "FROM jobs j JOIN uploads u ON u.sha256 = j.validation_sha256 ",
            $tail
        )
    };
}

impl Store {
    /// Open (creating if needed) the database at `database_url` (`sqlite://…`; default
    /// `sqlite://<data_dir>/riskcert.db`) and the upload directories under `data_dir`, and
    /// apply the migrations.
    pub async fn open(data_dir: &Path, database_url: Option<&str>) -> Result<Store> {
        for sub in ["uploads", "tmp"] {
            let p = data_dir.join(sub);
            std::fs::create_dir_all(&p).map_err(|source| StoreError::Io {
                action: "cannot create directory",
                path: p.clone(),
                source,
            })?;
        }
        let options = match database_url {
            Some(url) => SqliteConnectOptions::from_str(url)?,
            None => SqliteConnectOptions::new().filename(data_dir.join("riskcert.db")),
        }
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Full)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(10));
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options)
            .await?;
        migrator().run(&pool).await?;
        let store = Store {
            pool,
            data_dir: data_dir.to_path_buf(),
        };
        store.clean_partial_uploads();
        Ok(store)
    }

    /// The data directory.
    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// Where the upload with this hash lives.
    pub fn upload_path(&self, sha256: &str) -> PathBuf {
        self.data_dir.join("uploads").join(sha256)
    }

    /// Remove partial uploads left by a crash: nothing refers to them (a job row is only
    /// written after its upload's rename). Only files untouched for [`STALE_PARTIAL`] go, so
    /// a second process on the same data directory keeps the uploads it is receiving.
    pub fn clean_partial_uploads(&self) {
        let dir = self.data_dir.join("tmp");
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return;
        };
        for e in entries.flatten() {
            let stale = e
                .metadata()
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age >= STALE_PARTIAL);
            if stale && let Err(err) = std::fs::remove_file(e.path()) {
                tracing::warn!(path = %e.path().display(), %err, "cannot remove a partial upload");
            }
        }
    }

    /// Whether the database answers.
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    /// Close the pool (checkpoints the WAL).
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// Start streaming an upload into `tmp/`.
    pub async fn begin_upload(&self) -> Result<UploadSink> {
        UploadSink::create(&self.data_dir).await
    }

    /// Make a validated upload durable: rename it to `uploads/<sha256>` (keeping an existing
    /// identical file), fsync the directory, and record its row.
    pub async fn commit_upload(&self, pending: PendingUpload, info: &UploadInfo) -> Result<()> {
        pending.commit(&self.upload_path(&info.sha256)).await?;
        sqlx::query(
            "INSERT INTO uploads (sha256, bytes, format, episodes, steps, created_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6) \
             ON CONFLICT (sha256) DO NOTHING",
        )
        .bind(&info.sha256)
        .bind(i64::try_from(info.bytes).unwrap_or(i64::MAX))
        .bind(&info.format)
        .bind(i64::try_from(info.episodes).unwrap_or(i64::MAX))
        .bind(i64::try_from(info.steps).unwrap_or(i64::MAX))
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Find the job an `Idempotency-Key` names: `Ok(Some)` when the request matches,
    /// [`StoreError::IdempotencyConflict`] when it does not.
    pub async fn find_idempotent(&self, key: &str, request_sha256: &str) -> Result<Option<Job>> {
        let row = sqlx::query(job_select!("WHERE j.idempotency_key = ?1"))
            .bind(key)
            .fetch_optional(&self.pool)
            .await?;
        match row.map(|r| job_from_row(&r)).transpose()? {
            Some(job) if job.request_sha256 == request_sha256 => Ok(Some(job)),
            Some(job) => Err(StoreError::IdempotencyConflict {
                key: key.to_string(),
                job_id: job.id,
            }),
            None => Ok(None),
        }
    }

    /// Queue a job (its uploads already committed). With an `Idempotency-Key` already used,
    /// the same request gives back the existing job and a different one an error.
    pub async fn insert_job(&self, new: NewJob) -> Result<Submitted> {
        if let Some(key) = &new.idempotency_key
            && let Some(job) = self.find_idempotent(key, &new.request_sha256).await?
        {
            return Ok(Submitted::Replayed(job));
        }
        let id = new_id();
        let now = now_ms();
        let request = serde_json::to_string(&new.request).map_err(|e| StoreError::Corrupt {
            what: "job request".into(),
            reason: e.to_string(),
        })?;
        let inserted = sqlx::query(
            "INSERT INTO jobs (id, status, created_at, updated_at, validation_sha256, test_sha256, request, \
             request_sha256, idempotency_key, policy_id, env_id) \
             VALUES (?1, 'queued', ?2, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
        )
        .bind(&id)
        .bind(now)
        .bind(&new.validation.sha256)
        .bind(new.test.as_ref().map(|t| t.sha256.clone()))
        .bind(request)
        .bind(&new.request_sha256)
        .bind(&new.idempotency_key)
        .bind(&new.policy_id)
        .bind(&new.env_id)
        .execute(&self.pool)
        .await;
        match inserted {
            Ok(_) => Ok(Submitted::Created(self.job(&id).await?)),
            // Two submissions with one key raced: the loser answers like a replay.
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                let key = new.idempotency_key.as_deref().unwrap_or_default();
                match self.find_idempotent(key, &new.request_sha256).await? {
                    Some(job) => Ok(Submitted::Replayed(job)),
                    None => Err(StoreError::Database(sqlx::Error::Database(e))),
                }
            }
            Err(e) => Err(e.into()),
        }
    }

    /// One job.
    pub async fn job(&self, id: &str) -> Result<Job> {
        let row = sqlx::query(job_select!("WHERE j.id = ?1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound {
                what: "job",
                id: id.to_string(),
            })?;
        job_from_row(&row)
    }

    /// Jobs, newest first, optionally of one state.
    pub async fn jobs(&self, status: Option<JobStatus>, page: Page) -> Result<Vec<Job>> {
        let rows = sqlx::query(job_select!(
            "WHERE (?1 IS NULL OR j.status = ?1) ORDER BY j.created_at DESC, j.id DESC LIMIT ?2 OFFSET ?3"
        ))
        .bind(status.map(JobStatus::as_str))
        .bind(page.limit)
        .bind(page.offset)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(job_from_row).collect()
    }

    /// Jobs per state (every state present, zero included).
    pub async fn job_counts(&self) -> Result<Vec<(JobStatus, i64)>> {
        let rows = sqlx::query("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status")
            .fetch_all(&self.pool)
            .await?;
        let mut counts: Vec<(JobStatus, i64)> = JobStatus::ALL.iter().map(|s| (*s, 0)).collect();
        for r in rows {
            let s: String = r.try_get("status")?;
            let n: i64 = r.try_get("n")?;
            if let Ok(s) = s.parse::<JobStatus>()
                && let Some(c) = counts.iter_mut().find(|c| c.0 == s)
            {
                c.1 = n;
            }
        }
        Ok(counts)
    }

    /// Jobs waiting for a worker.
    pub async fn queue_depth(&self) -> Result<i64> {
        Ok(
            sqlx::query("SELECT COUNT(*) AS n FROM jobs WHERE status = 'queued'")
                .fetch_one(&self.pool)
                .await?
                .try_get("n")?,
        )
    }

    /// Claim the oldest runnable job for `owner` under a lease of `lease`: a queued job, or a
    /// running one whose lease has expired (its worker died). One atomic statement, so two
    /// workers never hold one job.
    pub async fn claim(&self, owner: &str, lease: Duration) -> Result<Option<Job>> {
        let now = now_ms();
        let expires = now + i64::try_from(lease.as_millis()).unwrap_or(i64::MAX / 2);
        let claimed = sqlx::query(
            "UPDATE jobs SET status = 'running', lease_owner = ?1, lease_expires_at = ?2, attempts = attempts + 1, \
             started_at = COALESCE(started_at, ?3), updated_at = ?3, progress = NULL \
             WHERE id = (SELECT id FROM jobs WHERE status = 'queued' OR (status = 'running' AND lease_expires_at < ?3) \
                         ORDER BY created_at, id LIMIT 1) \
             RETURNING id",
        )
        .bind(owner)
        .bind(expires)
        .bind(now)
        .fetch_optional(&self.pool)
        .await?;
        match claimed {
            Some(r) => {
                let id: String = r.try_get("id")?;
                Ok(Some(self.job(&id).await?))
            }
            None => Ok(None),
        }
    }

    /// Extend `owner`'s lease on a running job and record its progress. Returns whether a
    /// cancel was requested, or `None` when the lease is no longer `owner`'s (it expired and
    /// another worker claimed the job): the caller must then stop and discard its result.
    pub async fn heartbeat(
        &self,
        id: &str,
        owner: &str,
        lease: Duration,
        progress: Option<&Value>,
    ) -> Result<Option<bool>> {
        let now = now_ms();
        let expires = now + i64::try_from(lease.as_millis()).unwrap_or(i64::MAX / 2);
        let row = sqlx::query(
            "UPDATE jobs SET lease_expires_at = ?3, updated_at = ?4, progress = COALESCE(?5, progress) \
             WHERE id = ?1 AND lease_owner = ?2 AND status = 'running' RETURNING cancel_requested",
        )
        .bind(id)
        .bind(owner)
        .bind(expires)
        .bind(now)
        .bind(progress.map(Value::to_string))
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| r.try_get::<i64, _>("cancel_requested").map(|c| c != 0))
            .transpose()
            .map_err(Into::into)
    }

    /// Finish `owner`'s running job with its certificate: the certificate rows and the
    /// `succeeded` state commit together, or neither does. Returns `false` (writing nothing)
    /// when the lease is no longer `owner`'s.
    pub async fn succeed(&self, owner: &str, cert: &CertificateRecord) -> Result<bool> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let now = now_ms();
        let updated = sqlx::query(
            "UPDATE jobs SET status = 'succeeded', finished_at = ?3, updated_at = ?3, lease_owner = NULL, \
             lease_expires_at = NULL, certificate_id = ?4, error = NULL, progress = NULL \
             WHERE id = ?1 AND lease_owner = ?2 AND status = 'running'",
        )
        .bind(&cert.job_id)
        .bind(owner)
        .bind(now)
        .bind(&cert.id)
        .execute(&mut *tx)
        .await?;
        if updated.rows_affected() != 1 {
            tx.rollback().await?;
            return Ok(false);
        }
        sqlx::query(
            "INSERT INTO certificates (id, job_id, created_at, policy_id, env_id, method, bound, bound_raw, body) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
        )
        .bind(&cert.id)
        .bind(&cert.job_id)
        .bind(cert.created_at)
        .bind(&cert.policy_id)
        .bind(&cert.env_id)
        .bind(&cert.method)
        .bind(cert.bound)
        .bind(cert.bound_raw)
        .bind(&cert.body)
        .execute(&mut *tx)
        .await?;
        for p in &cert.portions {
            sqlx::query(
                "INSERT INTO portion_metrics (certificate_id, chain, idx, episode_from, episode_to, n_train, n_bound, \
                 kl, epsilon, e_t, b_t, train_loss, seconds) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
            )
            .bind(&cert.id)
            .bind(&p.chain)
            .bind(p.index)
            .bind(p.episodes[0])
            .bind(p.episodes[1])
            .bind(p.n_train)
            .bind(p.n_bound)
            .bind(p.kl)
            .bind(p.epsilon)
            .bind(p.e_t)
            .bind(p.b_t)
            .bind(p.train_loss)
            .bind(p.seconds)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Finish `owner`'s running job as `failed` (with the user-facing `error`) or
    /// `cancelled`. Returns `false` when the lease is no longer `owner`'s.
    pub async fn finish(
        &self,
        id: &str,
        owner: &str,
        status: JobStatus,
        error: Option<&str>,
    ) -> Result<bool> {
        debug_assert!(matches!(status, JobStatus::Failed | JobStatus::Cancelled));
        let now = now_ms();
        let r = sqlx::query(
            "UPDATE jobs SET status = ?3, finished_at = ?4, updated_at = ?4, lease_owner = NULL, lease_expires_at = NULL, \
             error = ?5, progress = NULL WHERE id = ?1 AND lease_owner = ?2 AND status = 'running'",
        )
        .bind(id)
        .bind(owner)
        .bind(status.as_str())
        .bind(now)
        .bind(error)
        .execute(&self.pool)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Give a running job back to the queue (graceful shutdown): it keeps its attempts and
    /// loses its progress. Returns `false` when the lease is no longer `owner`'s.
    pub async fn release(&self, id: &str, owner: &str) -> Result<bool> {
        let r = sqlx::query(
            "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires_at = NULL, progress = NULL, \
             updated_at = ?3 WHERE id = ?1 AND lease_owner = ?2 AND status = 'running'",
        )
        .bind(id)
        .bind(owner)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Re-queue every `running` job (start-up of the embedded single-process service: no
    /// other process can hold a lease, so these were left by a crash). Returns how many.
    pub async fn requeue_running(&self) -> Result<u64> {
        let r = sqlx::query(
            "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires_at = NULL, progress = NULL, \
             updated_at = ?1 WHERE status = 'running'",
        )
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(r.rows_affected())
    }

    /// Ask for a job's cancellation: a queued job is cancelled at once, a running one gets
    /// `cancel_requested` (its worker stops at the next check); a finished one is
    /// [`StoreError::Finished`].
    pub async fn request_cancel(&self, id: &str) -> Result<Job> {
        let now = now_ms();
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let status: Option<String> = sqlx::query("SELECT status FROM jobs WHERE id = ?1")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .map(|r| r.try_get("status"))
            .transpose()?;
        let status = status
            .ok_or_else(|| StoreError::NotFound {
                what: "job",
                id: id.to_string(),
            })?
            .parse::<JobStatus>()
            .map_err(|reason| StoreError::Corrupt {
                what: format!("job {id}"),
                reason,
            })?;
        match status {
            JobStatus::Queued => {
                sqlx::query(
                    "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = ?2, updated_at = ?2, \
                     error = 'cancelled before it started' WHERE id = ?1",
                )
                .bind(id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            }
            JobStatus::Running => {
                sqlx::query("UPDATE jobs SET cancel_requested = 1, updated_at = ?2 WHERE id = ?1")
                    .bind(id)
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
            }
            s => {
                tx.rollback().await?;
                return Err(StoreError::Finished {
                    id: id.to_string(),
                    status: s,
                });
            }
        }
        tx.commit().await?;
        self.job(id).await
    }

    /// A certificate's JSON.
    pub async fn certificate(&self, id: &str) -> Result<String> {
        sqlx::query("SELECT body FROM certificates WHERE id = ?1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .map(|r| r.try_get("body"))
            .transpose()?
            .ok_or_else(|| StoreError::NotFound {
                what: "certificate",
                id: id.to_string(),
            })
    }

    /// Certificates, newest first, optionally of one policy and/or environment.
    pub async fn certificates(
        &self,
        policy_id: Option<&str>,
        env_id: Option<&str>,
        page: Page,
    ) -> Result<Vec<CertificateSummary>> {
        let rows = sqlx::query(
            "SELECT id, job_id, created_at, policy_id, env_id, method, bound, bound_raw FROM certificates \
             WHERE (?1 IS NULL OR policy_id = ?1) AND (?2 IS NULL OR env_id = ?2) \
             ORDER BY created_at DESC, id DESC LIMIT ?3 OFFSET ?4",
        )
        .bind(policy_id)
        .bind(env_id)
        .bind(page.limit)
        .bind(page.offset)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(CertificateSummary {
                    id: r.try_get("id")?,
                    job_id: r.try_get("job_id")?,
                    created_at: rfc3339(r.try_get("created_at")?),
                    policy_id: r.try_get("policy_id")?,
                    env_id: r.try_get("env_id")?,
                    method: r.try_get("method")?,
                    bound: r.try_get("bound")?,
                    bound_raw: r.try_get("bound_raw")?,
                })
            })
            .collect()
    }

    /// How many certificates a job has (0 or 1 by the schema's `UNIQUE (job_id)`).
    pub async fn certificates_of_job(&self, job_id: &str) -> Result<i64> {
        Ok(
            sqlx::query("SELECT COUNT(*) AS n FROM certificates WHERE job_id = ?1")
                .bind(job_id)
                .fetch_one(&self.pool)
                .await?
                .try_get("n")?,
        )
    }

    /// A certificate's per-portion rows (chain, then index order); `NotFound` for an unknown
    /// certificate.
    pub async fn portions(&self, certificate_id: &str) -> Result<Vec<PortionRow>> {
        let exists = sqlx::query("SELECT 1 FROM certificates WHERE id = ?1")
            .bind(certificate_id)
            .fetch_optional(&self.pool)
            .await?;
        if exists.is_none() {
            return Err(StoreError::NotFound {
                what: "certificate",
                id: certificate_id.to_string(),
            });
        }
        let rows = sqlx::query(
            "SELECT chain, idx, episode_from, episode_to, n_train, n_bound, kl, epsilon, e_t, b_t, train_loss, seconds \
             FROM portion_metrics WHERE certificate_id = ?1 ORDER BY chain, idx",
        )
        .bind(certificate_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(PortionRow {
                    chain: r.try_get("chain")?,
                    index: r.try_get("idx")?,
                    episodes: [r.try_get("episode_from")?, r.try_get("episode_to")?],
                    n_train: r.try_get("n_train")?,
                    n_bound: r.try_get("n_bound")?,
                    kl: r.try_get("kl")?,
                    epsilon: r.try_get("epsilon")?,
                    e_t: r.try_get("e_t")?,
                    b_t: r.try_get("b_t")?,
                    train_loss: r.try_get("train_loss")?,
                    seconds: r.try_get("seconds")?,
                })
            })
            .collect()
    }
}

fn job_from_row(r: &SqliteRow) -> Result<Job> {
    let id: String = r.try_get("id")?;
    let corrupt = |reason: String| StoreError::Corrupt {
        what: format!("job {id}"),
        reason,
    };
    let status: String = r.try_get("status")?;
    let request: String = r.try_get("request")?;
    let progress: Option<String> = r.try_get("progress")?;
    let to_u64 = |v: i64| u64::try_from(v).unwrap_or(0);
    Ok(Job {
        status: status.parse().map_err(corrupt)?,
        created_at: r.try_get("created_at")?,
        updated_at: r.try_get("updated_at")?,
        started_at: r.try_get("started_at")?,
        finished_at: r.try_get("finished_at")?,
        attempts: r.try_get("attempts")?,
        validation: UploadInfo {
            sha256: r.try_get("validation_sha256")?,
            bytes: to_u64(r.try_get("v_bytes")?),
            format: r.try_get("v_format")?,
            episodes: to_u64(r.try_get("v_episodes")?),
            steps: to_u64(r.try_get("v_steps")?),
        },
        test_sha256: r.try_get("test_sha256")?,
        request: serde_json::from_str(&request).map_err(|e| corrupt(e.to_string()))?,
        request_sha256: r.try_get("request_sha256")?,
        policy_id: r.try_get("policy_id")?,
        env_id: r.try_get("env_id")?,
        lease_owner: r.try_get("lease_owner")?,
        lease_expires_at: r.try_get("lease_expires_at")?,
        cancel_requested: r.try_get::<i64, _>("cancel_requested")? != 0,
        progress: progress
            .map(|p| serde_json::from_str(&p))
            .transpose()
            .map_err(|e| corrupt(e.to_string()))?,
        error: r.try_get("error")?,
        certificate_id: r.try_get("certificate_id")?,
        id,
    })
}

#[cfg(test)]
mod tests {
    use super::metadata_label;
    use serde_json::json;

    /// Labels: strings as they are, numbers and booleans as JSON text, the rest none.
    #[test]
    fn metadata_labels() {
        let m = json!({"policy_id": "sac-7", "env_id": 3, "flag": true, "nested": {"a": 1}, "nothing": null});
        let m = m.as_object().unwrap();
        assert_eq!(metadata_label(m, "policy_id").as_deref(), Some("sac-7"));
        assert_eq!(metadata_label(m, "env_id").as_deref(), Some("3"));
        assert_eq!(metadata_label(m, "flag").as_deref(), Some("true"));
        assert_eq!(metadata_label(m, "nested"), None);
        assert_eq!(metadata_label(m, "nothing"), None);
        assert_eq!(metadata_label(m, "absent"), None);
    }
}
