//! The job life cycle in the database: insert (idempotency keys, the queue cap), claim
//! under a lease, heartbeat, the one terminal outcome, graceful release, cancel, retry,
//! and the listings.
//!
//! Attempts: `attempts` counts every claim; `lease_losses` counts the runs that ended
//! without an outcome (another worker found the lease expired), `releases` the runs handed
//! back at a graceful shutdown. Only lease losses count towards giving up on a job, and a
//! take-over by a claimer that saw the store fail meanwhile adds none (`claim_job`).

use std::time::{Duration, Instant};

use sqlx::sqlite::SqliteRow;
use sqlx::{PgPool, Row, SqlitePool};

use super::engine::{DbPool, Engine, on_pool, pg_now};
use super::lease::Sighting;
use super::records::job_from_row;
use super::{
    CertificateRecord, Job, JobStatus, NewJob, Page, Result, Store, StoreError, Submitted, rfc3339,
};

/// How the error of a job failed at its claim for a row that cannot be decoded begins.
pub const CORRUPT_ROW: &str = "corrupt row:";

macro_rules! job_select {
    ($tail:literal) => {
        concat!(
            "SELECT j.id, j.status, j.created_at, j.updated_at, j.started_at, j.finished_at, j.attempts, ",
            "j.lease_losses, j.releases, j.retry_of, j.upload_deleted_at, ",
            "j.validation_sha256, u.bytes AS v_bytes, u.format AS v_format, u.episodes AS v_episodes, u.steps AS v_steps, ",
            "j.test_sha256, j.request, j.request_sha256, j.policy_id, j.env_id, j.lease_owner, j.lease_expires_at, ",
            "j.cancel_requested, j.progress, j.error, j.certificate_id ",
            "FROM jobs j JOIN uploads u ON u.sha256 = j.validation_sha256 ",
            $tail
        )
    };
}

/// How [`Store::succeed`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The certificate and `succeeded` were committed.
    Succeeded,
    /// A cancel had been accepted (`cancel_requested`): the job was finished `cancelled`
    /// instead, and no certificate was stored.
    Cancelled,
    /// The lease is no longer the caller's: nothing was written.
    LeaseLost,
}

fn millis(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX / 4)
}

/// [`StoreError::QueueFull`] when the queue cap is reached, counted inside the caller's
/// write transaction `$tx` (so concurrent submissions cannot overshoot it).
macro_rules! check_queue {
    ($store:expr, $tx:expr) => {{
        let max = $store.max_queued.load(std::sync::atomic::Ordering::SeqCst);
        if max != i64::MAX {
            let depth: i64 = sqlx::query("SELECT COUNT(*) AS n FROM jobs WHERE status = 'queued'")
                .fetch_one(&mut *$tx)
                .await?
                .try_get("n")?;
            if depth >= max {
                return Err(StoreError::QueueFull { depth, max });
            }
        }
    }};
}

fn status_of(id: &str, s: &str) -> Result<JobStatus> {
    s.parse().map_err(|reason| StoreError::Corrupt {
        what: format!("job {id}"),
        reason,
    })
}

impl Store {
    /// Whether a job was submitted under this (caller-scoped) `Idempotency-Key`.
    pub async fn idempotency_key_used(&self, key: &str) -> Result<bool> {
        let used = on_pool!(&self.pool, |p| {
            sqlx::query("SELECT 1 AS one FROM jobs WHERE idempotency_key = $1")
                .bind(key)
                .fetch_optional(p)
                .await?
                .is_some()
        });
        Ok(used)
    }

    /// Find the job an `Idempotency-Key` names: `Ok(Some)` when the request matches,
    /// [`StoreError::IdempotencyConflict`] when it does not.
    pub async fn find_idempotent(&self, key: &str, request_sha256: &str) -> Result<Option<Job>> {
        let job = on_pool!(&self.pool, |p| {
            sqlx::query(job_select!("WHERE j.idempotency_key = $1"))
                .bind(key)
                .fetch_optional(p)
                .await?
                .map(|r| job_from_row(&r))
                .transpose()?
        });
        match job {
            Some(job) if job.request_sha256 == request_sha256 => Ok(Some(job)),
            Some(job) => Err(StoreError::IdempotencyConflict {
                key: key.to_string(),
                job_id: job.id,
            }),
            None => Ok(None),
        }
    }

    /// Queue a job (its uploads already committed). With an `Idempotency-Key` already used,
    /// the same request gives back the existing job and a different one an error. Labels and
    /// settings over their caps are [`StoreError::TooLarge`]; a full queue (see
    /// [`Store::set_max_queued`]) is [`StoreError::QueueFull`], decided in the insert's own
    /// transaction.
    pub async fn insert_job(&self, new: NewJob) -> Result<Submitted> {
        super::check_labels(new.policy_id.as_deref(), new.env_id.as_deref())?;
        super::check_settings(&new.request)?;
        let request = serde_json::to_string(&new.request).map_err(|e| StoreError::Corrupt {
            what: "job request".into(),
            reason: e.to_string(),
        })?;
        let id = super::new_id();
        let now = self.now();
        on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            if let Some(key) = &new.idempotency_key {
                let row =
                    sqlx::query("SELECT id, request_sha256 FROM jobs WHERE idempotency_key = $1")
                        .bind(key)
                        .fetch_optional(&mut *tx)
                        .await?;
                if let Some(r) = row {
                    let (job_id, sha): (String, String) =
                        (r.try_get("id")?, r.try_get("request_sha256")?);
                    tx.rollback().await?;
                    if sha != new.request_sha256 {
                        return Err(StoreError::IdempotencyConflict {
                            key: key.clone(),
                            job_id,
                        });
                    }
                    return Ok(Submitted::Replayed(self.job(&job_id).await?));
                }
            }
            check_queue!(self, tx);
            sqlx::query(
            "INSERT INTO jobs (id, status, created_at, updated_at, validation_sha256, test_sha256, request, \
             request_sha256, idempotency_key, policy_id, env_id) \
             VALUES ($1, 'queued', $2, $2, $3, $4, $5, $6, $7, $8, $9)",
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
        .execute(&mut *tx)
        .await?;
            tx.commit().await?;
        });
        self.announce_job().await;
        Ok(Submitted::Created(self.job(&id).await?))
    }

    /// Wake idle workers: this process's on SQLite, every process's on PostgreSQL
    /// (`NOTIFY`, which this process also receives). A failed notification is only logged:
    /// workers also poll.
    async fn announce_job(&self) {
        match &self.pool {
            DbPool::Sqlite(_) => self.job_queued.notify_one(),
            DbPool::Postgres(p) => {
                if let Err(e) = sqlx::query("SELECT pg_notify($1, '')")
                    .bind(super::engine::JOBS_CHANNEL)
                    .execute(p)
                    .await
                {
                    tracing::warn!(error = %e, "cannot notify workers of a new job; they find it at their next poll");
                }
            }
        }
    }

    /// One job.
    pub async fn job(&self, id: &str) -> Result<Job> {
        on_pool!(&self.pool, |p| {
            let row = sqlx::query(job_select!("WHERE j.id = $1"))
                .bind(id)
                .fetch_optional(p)
                .await?
                .ok_or_else(|| StoreError::NotFound {
                    what: "job",
                    id: id.to_string(),
                })?;
            job_from_row(&row)
        })
    }

    /// Jobs, newest first, optionally of one state: one query per filter, each served by an
    /// index in order (`jobs_created_id`, `jobs_status_created_id`), so a page costs
    /// O(limit) with a cursor whatever the table's size.
    pub async fn jobs(&self, status: Option<JobStatus>, page: Page) -> Result<Vec<Job>> {
        let (t, id) = page
            .cursor
            .as_ref()
            .map_or((i64::MAX, String::new()), |c| (c.created_at, c.id.clone()));
        let offset = if page.cursor.is_some() {
            0
        } else {
            page.offset
        };
        let q = match (status, page.cursor.is_some()) {
            (None, false) => {
                job_select!("ORDER BY j.created_at DESC, j.id DESC LIMIT $3 OFFSET $4")
            }
            (None, true) => {
                job_select!(
                    "WHERE (j.created_at, j.id) < ($1, $2) ORDER BY j.created_at DESC, j.id DESC LIMIT $3 OFFSET $4"
                )
            }
            (Some(_), false) => {
                job_select!(
                    "WHERE j.status = $5 ORDER BY j.created_at DESC, j.id DESC LIMIT $3 OFFSET $4"
                )
            }
            (Some(_), true) => {
                job_select!(
                    "WHERE j.status = $5 AND (j.created_at, j.id) < ($1, $2) ORDER BY j.created_at DESC, j.id DESC LIMIT $3 OFFSET $4"
                )
            }
        };
        on_pool!(&self.pool, |p| {
            let rows = sqlx::query(q)
                .bind(t)
                .bind(&id)
                .bind(page.limit)
                .bind(offset)
                .bind(status.map(JobStatus::as_str))
                .fetch_all(p)
                .await?;
            rows.iter().map(job_from_row).collect()
        })
    }

    /// Jobs per state (every state present, zero included).
    pub async fn job_counts(&self) -> Result<Vec<(JobStatus, i64)>> {
        let rows: Vec<(String, i64)> = on_pool!(&self.pool, |p| {
            sqlx::query_as("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status")
                .fetch_all(p)
                .await?
        });
        let mut counts: Vec<(JobStatus, i64)> = JobStatus::ALL.iter().map(|s| (*s, 0)).collect();
        for (s, n) in rows {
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
        Ok(on_pool!(&self.pool, |p| {
            sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE status = 'queued'")
                .fetch_one(p)
                .await?
        }))
    }

    /// Claim a runnable job for `owner` under a lease of `lease`: first a running job whose
    /// lease has expired (its run counts as a lease loss), else the oldest queued one. Each
    /// claim is one compare-and-set statement, so two workers never hold one job. On SQLite
    /// expiry is judged on this process's monotonic clock (see `lease`), never by comparing
    /// wall-clock times; on PostgreSQL by the database's clock, in the claim statement itself
    /// (`FOR UPDATE SKIP LOCKED`: concurrent claims take different rows without waiting). A
    /// claimed row that cannot be decoded is failed ("corrupt row") instead of being claimed
    /// again and again.
    ///
    /// Every `UPDATE … RETURNING` here is read to its end (`fetch_all`), never only its
    /// first row: SQLite commits an autocommit statement when it finishes, so a commit that
    /// fails (a full disk) is only reported to a reader that steps it to the end; a reader
    /// that stops at the row would hold a claim or lease the database never recorded.
    pub async fn claim(&self, owner: &str, lease: Duration) -> Result<Option<Job>> {
        Ok(self.claim_job(owner, lease, 0).await?.map(|c| c.job))
    }

    /// [`Store::claim`], saying whether the job was taken over from a run whose lease had
    /// expired without an outcome. That run counts as a lease loss (its `lease_losses` grows
    /// by one in the claim) unless the claimer saw the store fail while the lease ran out
    /// (the run may have ended for want of the store, not by the job's doing) and the job
    /// has had fewer than `forgive` runs cut short so (`attempts − 1 − lease_losses −
    /// releases`; 0: none is forgiven). The cap keeps a job that kills its worker from
    /// running for ever while outages come and go.
    pub async fn claim_job(
        &self,
        owner: &str,
        lease: Duration,
        forgive: i64,
    ) -> Result<Option<Claim>> {
        let now = self.now();
        let lease_ms = millis(lease);
        let loss = Loss(forgive);
        let claimed = match &self.pool {
            DbPool::Postgres(p) => claim_postgres(p, owner, lease_ms, now, loss).await?,
            DbPool::Sqlite(p) => match self
                .take_over_expired(p, owner, lease_ms, now, loss)
                .await?
            {
                Some(id) => Some((id, true)),
                None => claim_queued_sqlite(p, owner, lease_ms, now)
                    .await?
                    .map(|id| (id, false)),
            },
        };
        let Some((id, taken_over)) = claimed else {
            return Ok(None);
        };
        Ok(self
            .claimed(&id, owner)
            .await?
            .map(|job| Claim { job, taken_over }))
    }

    /// SQLite: the first running job whose lease this process has seen expire (judged by
    /// observation on a monotonic clock, `lease.rs`) taken over by `owner`, if any; a
    /// compare-and-set on its lease sequence, so a heartbeat in between wins.
    async fn take_over_expired(
        &self,
        pool: &SqlitePool,
        owner: &str,
        lease_ms: i64,
        now: i64,
        loss: Loss,
    ) -> Result<Option<String>> {
        let running: Vec<Sighting> = sqlx::query(
            "SELECT id, lease_seq, COALESCE(lease_ms, 30000) AS lease_ms FROM jobs WHERE status = 'running' \
             ORDER BY created_at, id",
        )
        .fetch_all(pool)
        .await?
        .iter()
        .map(|r: &SqliteRow| {
            Ok(Sighting {
                id: r.try_get("id")?,
                seq: r.try_get("lease_seq")?,
                lease: Duration::from_millis(u64::try_from(r.try_get::<i64, _>("lease_ms")?).unwrap_or(0)),
            })
        })
        .collect::<Result<_>>()?;
        let expired = self
            .leases
            .lock()
            .map(|mut w| w.expired(&running, Instant::now()))
            .unwrap_or_default();
        for s in expired {
            // The runs this job has had cut short by outages (its counts change only with a
            // claim or a release, which the compare-and-set below would see).
            let cut: Option<i64> = sqlx::query_scalar(
                "SELECT attempts - 1 - lease_losses - releases FROM jobs WHERE id = $1",
            )
            .bind(&s.id)
            .fetch_optional(pool)
            .await?;
            let counted = loss.counts(cut.unwrap_or(0));
            let taken = sqlx::query(
                "UPDATE jobs SET lease_owner = $1, lease_expires_at = $2, lease_ms = $3, lease_seq = lease_seq + 1, \
                 attempts = attempts + 1, lease_losses = lease_losses + $7, updated_at = $4, progress = NULL \
                 WHERE id = $5 AND status = 'running' AND lease_seq = $6 RETURNING id",
            )
            .bind(owner)
            .bind(now.saturating_add(lease_ms))
            .bind(lease_ms)
            .bind(now)
            .bind(&s.id)
            .bind(s.seq)
            .bind(i64::from(counted))
            .fetch_all(pool)
            .await?;
            if !taken.is_empty() {
                loss.log(&s.id, owner, counted);
                return Ok(Some(s.id));
            }
        }
        Ok(None)
    }

    /// Read a job just claimed; a row that cannot be decoded is failed at once, its error
    /// beginning with [`CORRUPT_ROW`].
    async fn claimed(&self, id: &str, owner: &str) -> Result<Option<Job>> {
        let e = match self.job(id).await {
            Ok(Job {
                corrupt: Some(what),
                ..
            }) => StoreError::Corrupt {
                what: format!("job {id}"),
                reason: what,
            },
            Ok(job) => return Ok(Some(job)),
            Err(e @ StoreError::Corrupt { .. }) => e,
            Err(e) => return Err(e),
        };
        tracing::error!(job = %id, error = %e, "claimed job cannot be decoded; failing it");
        let why = format!("{CORRUPT_ROW} {e}; the job cannot be run (submit it again)");
        self.finish(id, owner, JobStatus::Failed, Some(&why))
            .await?;
        Ok(None)
    }

    /// Extend `owner`'s lease on a running job and record its progress. Returns whether a
    /// cancel was requested, or `None` when the lease is no longer `owner`'s (it expired and
    /// another worker claimed the job): the caller must then stop and discard its result.
    pub async fn heartbeat(
        &self,
        id: &str,
        owner: &str,
        lease: Duration,
        progress: Option<&serde_json::Value>,
    ) -> Result<Option<bool>> {
        let now = self.now();
        let cancel: Vec<i64> = on_pool!(&self.pool, |p| {
            sqlx::query_scalar(p.pick(
                "UPDATE jobs SET lease_expires_at = $3, updated_at = $4, lease_ms = $6, lease_seq = lease_seq + 1, \
                 progress = COALESCE($5, progress) \
                 WHERE id = $1 AND lease_owner = $2 AND status = 'running' RETURNING cancel_requested",
                concat!(
                    "UPDATE jobs SET lease_expires_at = ", pg_now!(), " + $6, updated_at = $4, lease_ms = $6, \
                     lease_seq = lease_seq + 1, progress = COALESCE($5, progress) \
                     WHERE id = $1 AND lease_owner = $2 AND status = 'running' RETURNING cancel_requested"
                ),
            ))
            .bind(id)
            .bind(owner)
            .bind(now.saturating_add(millis(lease)))
            .bind(now)
            .bind(progress.map(serde_json::Value::to_string))
            .bind(millis(lease))
            .fetch_all(p)
            .await?
        });
        Ok(cancel.first().map(|&c| c != 0))
    }

    /// Finish `owner`'s running job with its certificate: the certificate rows and the
    /// `succeeded` state commit together, or neither does. A job whose cancel was accepted
    /// is finished `cancelled` instead ([`Outcome::Cancelled`]); a job no longer `owner`'s is
    /// left alone ([`Outcome::LeaseLost`]). A non-finite number is
    /// [`StoreError::NonFinite`] before anything is written.
    pub async fn succeed(&self, owner: &str, cert: &CertificateRecord) -> Result<Outcome> {
        cert.check_finite()?;
        let now = self.now();
        on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            let cancel: Option<i64> = sqlx::query_scalar(p.pick(
                "SELECT cancel_requested FROM jobs WHERE id = $1 AND lease_owner = $2 AND status = 'running'",
                "SELECT cancel_requested FROM jobs WHERE id = $1 AND lease_owner = $2 AND status = 'running' FOR UPDATE",
            ))
            .bind(&cert.job_id)
            .bind(owner)
            .fetch_optional(&mut *tx)
            .await?;
            let Some(cancel) = cancel else {
                tx.rollback().await?;
                return Ok(Outcome::LeaseLost);
            };
            if cancel != 0 {
                sqlx::query(
                    "UPDATE jobs SET status = 'cancelled', finished_at = $2, updated_at = $2, lease_owner = NULL, \
                     lease_expires_at = NULL, progress = NULL, \
                     error = 'cancelled by request (the run had finished; its result was discarded)' WHERE id = $1",
                )
                .bind(&cert.job_id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                tx.commit().await?;
                return Ok(Outcome::Cancelled);
            }
            sqlx::query(
                "UPDATE jobs SET status = 'succeeded', finished_at = $2, updated_at = $2, lease_owner = NULL, \
                 lease_expires_at = NULL, certificate_id = $3, error = NULL, progress = NULL WHERE id = $1",
            )
            .bind(&cert.job_id)
            .bind(now)
            .bind(&cert.id)
            .execute(&mut *tx)
            .await?;
            super::certificates::insert_certificate!(tx, cert);
            tx.commit().await?;
        });
        Ok(Outcome::Succeeded)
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
        let now = self.now();
        let n = on_pool!(&self.pool, |p| {
            sqlx::query(
                "UPDATE jobs SET status = $3, finished_at = $4, updated_at = $4, lease_owner = NULL, lease_expires_at = NULL, \
                 error = $5, progress = NULL WHERE id = $1 AND lease_owner = $2 AND status = 'running'",
            )
            .bind(id)
            .bind(owner)
            .bind(status.as_str())
            .bind(now)
            .bind(error)
            .execute(p)
            .await?
            .rows_affected()
        });
        Ok(n == 1)
    }

    /// Give a running job back to the queue (graceful shutdown): it loses its progress, and
    /// the run counts as a release, never as a crash. Returns `false` when the lease is no
    /// longer `owner`'s.
    pub async fn release(&self, id: &str, owner: &str) -> Result<bool> {
        let now = self.now();
        let n = on_pool!(&self.pool, |p| {
            sqlx::query(
                "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires_at = NULL, progress = NULL, \
                 releases = releases + 1, updated_at = $3 WHERE id = $1 AND lease_owner = $2 AND status = 'running'",
            )
            .bind(id)
            .bind(owner)
            .bind(now)
            .execute(p)
            .await?
            .rows_affected()
        });
        if n == 1 {
            self.announce_job().await;
        }
        Ok(n == 1)
    }

    /// Ask for a job's cancellation: a queued job is cancelled at once, a running one gets
    /// `cancel_requested` (its worker stops at the next check, and it can no longer end
    /// `succeeded`); a finished one is [`StoreError::Finished`].
    pub async fn request_cancel(&self, id: &str) -> Result<Job> {
        let now = self.now();
        let status = on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            let status: Option<String> = sqlx::query_scalar(p.pick(
                "SELECT status FROM jobs WHERE id = $1",
                "SELECT status FROM jobs WHERE id = $1 FOR UPDATE",
            ))
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
            let status = status_of(
                id,
                &status.ok_or_else(|| StoreError::NotFound {
                    what: "job",
                    id: id.to_string(),
                })?,
            )?;
            match status {
                JobStatus::Queued => {
                    sqlx::query(
                        "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = $2, updated_at = $2, \
                         error = 'cancelled before it started' WHERE id = $1",
                    )
                    .bind(id)
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
                }
                JobStatus::Running => {
                    sqlx::query(
                        "UPDATE jobs SET cancel_requested = 1, updated_at = $2 WHERE id = $1",
                    )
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
            status
        });
        tracing::info!(job = %id, was = %status, "cancel requested");
        self.job(id).await
    }

    /// Queue a new job from a finished job's stored upload(s) and settings, linked to it by
    /// `retry_of`: [`StoreError::Active`] while the job is queued or running,
    /// [`StoreError::UploadDeleted`] once its upload is gone, [`StoreError::QueueFull`] at
    /// the queue cap (checked in the same transaction).
    pub async fn retry_job(&self, id: &str, key: Option<&str>) -> Result<Submitted> {
        // A damaged row's request cannot be copied into a job that could run.
        if let Ok(Job {
            corrupt: Some(what),
            ..
        }) = self.job(id).await
        {
            return Err(StoreError::CorruptJob {
                id: id.to_string(),
                what,
            });
        }
        let now = self.now();
        let new_id = super::new_id();
        let status = on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            if let Some(key) = key {
                // The key names an earlier retry of this job: the same request, replayed.
                let row = sqlx::query("SELECT id, retry_of FROM jobs WHERE idempotency_key = $1")
                    .bind(key)
                    .fetch_optional(&mut *tx)
                    .await?;
                if let Some(r) = row {
                    let (job_id, of): (String, Option<String>) =
                        (r.try_get("id")?, r.try_get("retry_of")?);
                    tx.rollback().await?;
                    if of.as_deref() != Some(id) {
                        return Err(StoreError::IdempotencyConflict {
                            key: key.to_string(),
                            job_id,
                        });
                    }
                    return Ok(Submitted::Replayed(self.job(&job_id).await?));
                }
            }
            let row = sqlx::query(
                "SELECT j.status, COALESCE(j.upload_deleted_at, v.deleted_at, t.deleted_at) AS deleted \
                 FROM jobs j JOIN uploads v ON v.sha256 = j.validation_sha256 \
                 LEFT JOIN uploads t ON t.sha256 = j.test_sha256 WHERE j.id = $1",
            )
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| StoreError::NotFound {
                what: "job",
                id: id.to_string(),
            })?;
            let status = status_of(id, &row.try_get::<String, _>("status")?)?;
            if !status.is_terminal() {
                tx.rollback().await?;
                return Err(StoreError::Active {
                    id: id.to_string(),
                    status,
                    what: "only a finished job can be retried (cancel it first, or wait)",
                });
            }
            if let Some(at) = row.try_get::<Option<i64>, _>("deleted")? {
                tx.rollback().await?;
                return Err(StoreError::UploadDeleted {
                    id: id.to_string(),
                    deleted_at: rfc3339(at),
                });
            }
            check_queue!(self, tx);
            sqlx::query(
                "INSERT INTO jobs (id, status, created_at, updated_at, validation_sha256, test_sha256, request, \
                 request_sha256, policy_id, env_id, retry_of, idempotency_key) \
                 SELECT $1, 'queued', $2, $2, validation_sha256, test_sha256, request, request_sha256, policy_id, env_id, id, $4 \
                 FROM jobs WHERE id = $3",
            )
            .bind(&new_id)
            .bind(now)
            .bind(id)
            .bind(key)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            status
        });
        self.announce_job().await;
        tracing::info!(job = %new_id, retry_of = %id, was = %status, "job queued as a retry");
        Ok(Submitted::Created(self.job(&new_id).await?))
    }
}

/// How many runs cut short by a store outage a take-over may leave uncounted (see
/// [`Store::claim_job`]).
#[derive(Debug, Clone, Copy)]
struct Loss(i64);

impl Loss {
    /// Whether taking over a job that has had `cut` runs cut short by outages counts as a
    /// lease loss.
    fn counts(self, cut: i64) -> bool {
        cut >= self.0
    }

    fn log(self, id: &str, owner: &str, counted: bool) {
        match counted {
            false => {
                tracing::warn!(job = %id, owner, "lease expired without an outcome during a store outage; job taken over (not counted towards giving up)")
            }
            true => {
                tracing::warn!(job = %id, owner, "lease expired without an outcome; job taken over")
            }
        }
    }
}

/// A job claimed by [`Store::claim_job`].
#[derive(Debug, Clone)]
pub struct Claim {
    /// The job, now `running` under the claimer's lease.
    pub job: Job,
    /// Whether it was taken over from a run whose lease expired without an outcome.
    pub taken_over: bool,
}

/// PostgreSQL: the oldest queued job, or else a running one whose lease has expired by the
/// database's clock, claimed by `owner` in one statement (`FOR UPDATE SKIP LOCKED`); with
/// whether it was such a takeover.
async fn claim_postgres(
    p: &PgPool,
    owner: &str,
    lease_ms: i64,
    now: i64,
    loss: Loss,
) -> Result<Option<(String, bool)>> {
    let row = sqlx::query(concat!(
        "WITH c AS (SELECT id, status AS was, attempts - 1 - lease_losses - releases AS cut ",
        "FROM jobs WHERE status = 'queued' ",
        "OR (status = 'running' AND lease_expires_at < ",
        pg_now!(),
        ") ORDER BY status = 'queued', created_at, id LIMIT 1 FOR UPDATE SKIP LOCKED) ",
        "UPDATE jobs j SET status = 'running', lease_owner = $1, lease_ms = $2, ",
        "lease_expires_at = ",
        pg_now!(),
        " + $2, lease_seq = j.lease_seq + 1, attempts = j.attempts + 1, ",
        "lease_losses = j.lease_losses + CASE WHEN c.was = 'running' AND c.cut >= $4 THEN 1 ELSE 0 END, ",
        "started_at = COALESCE(j.started_at, $3), updated_at = $3, progress = NULL ",
        "FROM c WHERE j.id = c.id RETURNING j.id, c.was, c.cut"
    ))
    .bind(owner)
    .bind(lease_ms)
    .bind(now)
    .bind(loss.0)
    .fetch_all(p)
    .await?;
    let Some(r) = row.first() else {
        return Ok(None);
    };
    let (id, was): (String, String) = (r.try_get("id")?, r.try_get("was")?);
    let taken_over = was == "running";
    if taken_over {
        loss.log(&id, owner, loss.counts(r.try_get("cut")?));
    }
    Ok(Some((id, taken_over)))
}

/// SQLite: the oldest queued job claimed by `owner`.
async fn claim_queued_sqlite(
    pool: &SqlitePool,
    owner: &str,
    lease_ms: i64,
    now: i64,
) -> Result<Option<String>> {
    let claimed = sqlx::query(
        "UPDATE jobs SET status = 'running', lease_owner = $1, lease_expires_at = $2, lease_ms = $4, \
         lease_seq = lease_seq + 1, attempts = attempts + 1, \
         started_at = COALESCE(started_at, $3), updated_at = $3, progress = NULL \
         WHERE id = (SELECT id FROM jobs WHERE status = 'queued' ORDER BY created_at, id LIMIT 1) \
         RETURNING id",
    )
    .bind(owner)
    .bind(now.saturating_add(lease_ms))
    .bind(now)
    .bind(lease_ms)
    .fetch_all(pool)
    .await?;
    claimed
        .first()
        .map(|r| r.try_get::<String, _>("id"))
        .transpose()
        .map_err(Into::into)
}
