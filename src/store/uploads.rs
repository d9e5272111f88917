//! Upload files in the data directory: starting and committing uploads, the sweep of
//! partial uploads left by crashes and of stored uploads no job needs, and retention
//! (deleting the uploads of finished jobs while their certificates and portion rows stay).
//!
//! An upload file is shared by every job with the same bytes, so deleting "a job's upload"
//! marks the job (`upload_deleted_at`) and removes the file only once no job that still
//! needs it refers to it. File removal and [`Store::commit_upload`] both run inside a write
//! transaction, so a submission of the same bytes at the same moment either keeps the file
//! or brings it back.

use std::time::Duration;

use sqlx::Row;

use super::engine::{Engine, on_pool};
use super::upload::{PARTIAL, UploadSink, is_live};
use super::{Job, JobStatus, PendingUpload, Result, Store, StoreError, UploadInfo};

/// Age after which an unlocked file in `tmp/` that is not a `.partial` upload (one caught
/// between its creation and its lock, or unknown) is taken for a crash's leftover. An
/// unlocked `.partial` goes at once: its writer locked it before giving it that name, so
/// nobody is writing it. A live upload holds its lock and is never swept, whatever its age.
pub const STALE_PARTIAL: Duration = Duration::from_secs(15 * 60);

/// Age after which an upload file that no job needs is removed by the sweep
/// ([`Store::purge_unneeded_uploads`]): one stored for a submission then refused (the queue
/// filled between admission and insert), one whose deletion a crash interrupted, or one a
/// racing submission of the same bytes kept from `DELETE` without a job of its own. A
/// submission's job row follows its upload's commit within its request, so an upload this
/// old with no job is nobody's.
pub const UNNEEDED_UPLOAD_GRACE: Duration = Duration::from_secs(15 * 60);

/// What the retention sweep deletes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Retention {
    /// Delete the uploads of jobs that finished at least this long ago.
    pub keep_uploads: Option<Duration>,
    /// Delete the uploads of failed and cancelled jobs (at the first sweep after they finish).
    pub delete_failed: bool,
}

/// How many of the newest uploads [`Store::check_uploads_present`] looks for.
const UPLOADS_LOOKED_FOR: i64 = 3;

impl Store {
    /// Refuse a data directory that holds none of the [`UPLOADS_LOOKED_FOR`] newest uploads
    /// the database records as kept: its volume is not mounted (the empty mount point is
    /// there), or it is another deployment's. A process on it would say it is ready and
    /// fail every queued job for want of its upload. One missing file of several (deleted
    /// by hand, or by a crash between a purge's delete and its row) is no such sign.
    pub(super) async fn check_uploads_present(&self) -> Result<()> {
        let newest: Vec<(String,)> = on_pool!(&self.pool, |p| {
            sqlx::query_as(
                "SELECT sha256 FROM uploads WHERE deleted_at IS NULL \
                 ORDER BY COALESCE(committed_at, created_at) DESC LIMIT $1",
            )
            .bind(UPLOADS_LOOKED_FOR)
            .fetch_all(p)
            .await?
        });
        match newest.first() {
            Some((sha,)) if !newest.iter().any(|(s,)| self.upload_path(s).exists()) => {
                Err(StoreError::UploadsMissing {
                    dir: self.data_dir.join("uploads"),
                    looked: newest.len(),
                    sha256: sha.clone(),
                })
            }
            _ => Ok(()),
        }
    }

    /// Where the upload with this hash lives.
    pub fn upload_path(&self, sha256: &str) -> std::path::PathBuf {
        self.data_dir.join("uploads").join(sha256)
    }

    /// Directory fsyncs made by [`Store::commit_upload`] (durability tests).
    #[doc(hidden)]
    pub fn directory_syncs(&self) -> u64 {
        self.dir_syncs.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Remove partial uploads left by a crash: nothing refers to them (a job row is only
    /// written after its upload's rename). A file goes only when no writer holds its lock
    /// (see `upload`), so an upload still arriving, in this process or another one on the
    /// same data directory, is kept: an unlocked `.partial` at once (a process killed
    /// mid-upload leaves nothing once any process on the directory starts or sweeps), any
    /// other file once untouched for [`STALE_PARTIAL`].
    pub fn clean_partial_uploads(&self) {
        let dir = self.data_dir.join("tmp");
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return;
        };
        for e in entries.flatten() {
            let partial = e.path().extension().is_some_and(|x| x == PARTIAL);
            let stale = || {
                e.metadata()
                    .and_then(|m| m.modified())
                    .ok()
                    .and_then(|t| t.elapsed().ok())
                    .is_some_and(|age| age >= STALE_PARTIAL)
            };
            if !(partial || stale()) || is_live(&e.path()) {
                continue;
            }
            if let Err(err) = std::fs::remove_file(e.path()) {
                tracing::warn!(path = %e.path().display(), %err, "cannot remove a partial upload");
            }
        }
    }

    /// Start streaming an upload into `tmp/`.
    pub async fn begin_upload(&self) -> Result<UploadSink> {
        UploadSink::create(&self.data_dir).await
    }

    /// Make a validated upload durable: rename it to `uploads/<sha256>` (over an existing
    /// file of that name, which a change on disk may have damaged), fsync the directory, and
    /// record its row.
    pub async fn commit_upload(&self, pending: PendingUpload, info: &UploadInfo) -> Result<()> {
        let now = self.now();
        on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            pending
                .commit(&self.upload_path(&info.sha256), &self.dir_syncs)
                .await?;
            sqlx::query(
            "INSERT INTO uploads (sha256, bytes, format, episodes, steps, created_at, committed_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $6) \
             ON CONFLICT (sha256) DO UPDATE SET committed_at = $6, deleted_at = NULL",
        )
        .bind(&info.sha256)
        .bind(i64::try_from(info.bytes).unwrap_or(i64::MAX))
        .bind(&info.format)
        .bind(i64::try_from(info.episodes).unwrap_or(i64::MAX))
        .bind(i64::try_from(info.steps).unwrap_or(i64::MAX))
        .bind(now)
        .execute(&mut *tx)
        .await?;
            tx.commit().await?;
        });
        Ok(())
    }

    /// `DELETE /jobs/{id}`: give up a queued or finished job's upload. A queued job is
    /// cancelled (it cannot run without its bytes); a running one is [`StoreError::Active`];
    /// deleting twice is the same as once (the second changes nothing and returns `false`
    /// with the job: no log line, no count). The file goes once no other job needs it.
    pub async fn delete_job_upload(&self, id: &str) -> Result<(Job, bool)> {
        let now = self.now();
        let (status, newly) = on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            let status: String = sqlx::query(p.pick(
                "SELECT status FROM jobs WHERE id = $1",
                "SELECT status FROM jobs WHERE id = $1 FOR UPDATE",
            ))
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| StoreError::NotFound {
                what: "job",
                id: id.to_string(),
            })?
            .try_get("status")?;
            let status: JobStatus = status.parse().map_err(|reason| StoreError::Corrupt {
                what: format!("job {id}"),
                reason,
            })?;
            match status {
                JobStatus::Running => {
                    tx.rollback().await?;
                    return Err(StoreError::Active {
                        id: id.to_string(),
                        status,
                        what: "its upload is in use; cancel the job first, then delete it",
                    });
                }
                JobStatus::Queued => {
                    sqlx::query(
                    "UPDATE jobs SET status = 'cancelled', finished_at = $2, updated_at = $2, upload_deleted_at = $2, \
                     error = 'cancelled before it started: its upload was deleted (DELETE /jobs/{id})' WHERE id = $1",
                )
                .bind(id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                    tx.commit().await?;
                    (status, true)
                }
                _ => {
                    let changed = sqlx::query(
                    "UPDATE jobs SET upload_deleted_at = $2, updated_at = $2 WHERE id = $1 AND upload_deleted_at IS NULL",
                )
                .bind(id)
                .bind(now)
                .execute(&mut *tx)
                .await?
                .rows_affected();
                    tx.commit().await?;
                    (status, changed > 0)
                }
            }
        });
        if newly {
            tracing::info!(job = %id, was = %status, reason = "DELETE /jobs/{id}", "job upload deleted");
        }
        let job = self.job(id).await?;
        self.purge_uploads_of(&job).await?;
        Ok((job, newly))
    }

    /// One retention sweep: mark the uploads of the jobs `policy` names as deleted and
    /// remove the files no job needs any more. Returns how many jobs were marked.
    pub async fn apply_retention(&self, policy: &Retention) -> Result<u64> {
        let now = self.now();
        let mut marked: Vec<(String, &'static str)> = Vec::new();
        if let Some(keep) = policy.keep_uploads {
            let cutoff = now.saturating_sub(i64::try_from(keep.as_millis()).unwrap_or(i64::MAX));
            let ids: Vec<String> = on_pool!(&self.pool, |p| {
                sqlx::query_scalar(
                    "UPDATE jobs SET upload_deleted_at = $1 WHERE upload_deleted_at IS NULL AND finished_at IS NOT NULL \
                     AND finished_at <= $2 AND status IN ('succeeded', 'failed', 'cancelled') RETURNING id",
                )
                .bind(now)
                .bind(cutoff)
                .fetch_all(p)
                .await?
            });
            marked.extend(ids.into_iter().map(|id| (id, "--retain-uploads")));
        }
        if policy.delete_failed {
            let ids: Vec<String> = on_pool!(&self.pool, |p| {
                sqlx::query_scalar(
                    "UPDATE jobs SET upload_deleted_at = $1 WHERE upload_deleted_at IS NULL AND finished_at IS NOT NULL \
                     AND status IN ('failed', 'cancelled') RETURNING id",
                )
                .bind(now)
                .fetch_all(p)
                .await?
            });
            marked.extend(ids.into_iter().map(|id| (id, "--delete-failed-uploads")));
        }
        for (id, reason) in &marked {
            tracing::info!(job = %id, reason, "job upload deleted");
            let job = self.job(id).await?;
            self.purge_uploads_of(&job).await?;
        }
        Ok(marked.len() as u64)
    }

    /// Remove every upload file that no job needs (no job refers to it, or every job that
    /// does has given it up) and that no submission committed in the last `grace`
    /// ([`UNNEEDED_UPLOAD_GRACE`] in the sweep). Returns how many files went.
    pub async fn purge_unneeded_uploads(&self, grace: Duration) -> Result<u64> {
        let cutoff = self
            .now()
            .saturating_sub(i64::try_from(grace.as_millis()).unwrap_or(i64::MAX));
        let shas: Vec<String> = on_pool!(&self.pool, |p| {
            sqlx::query_scalar(
                "SELECT u.sha256 FROM uploads u WHERE u.deleted_at IS NULL \
                 AND COALESCE(u.committed_at, u.created_at) <= $1 \
                 AND NOT EXISTS (SELECT 1 FROM jobs j WHERE (j.validation_sha256 = u.sha256 \
                                 OR j.test_sha256 = u.sha256) AND j.upload_deleted_at IS NULL)",
            )
            .bind(cutoff)
            .fetch_all(p)
            .await?
        });
        let mut purged = 0;
        for sha in shas {
            purged += u64::from(self.purge_upload(&sha, Some(cutoff)).await?);
        }
        Ok(purged)
    }

    /// Remove the files of `job`'s uploads that no job still needs.
    async fn purge_uploads_of(&self, job: &Job) -> Result<()> {
        let shas = std::iter::once(job.validation.sha256.clone()).chain(job.test_sha256.clone());
        for sha in shas {
            self.purge_upload(&sha, None).await?;
        }
        Ok(())
    }

    /// Remove `uploads/<sha>` when every job that refers to it has given it up and no
    /// submission committed it after `committed_by` or, when that is `None`, after the newest
    /// of those jobs was created (its job row may be on its way). Runs in a write
    /// transaction, like [`Store::commit_upload`].
    async fn purge_upload(&self, sha: &str, committed_by: Option<i64>) -> Result<bool> {
        let now = self.now();
        on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            let unneeded = sqlx::query(
            "SELECT 1 FROM uploads u WHERE u.sha256 = $1 AND u.deleted_at IS NULL \
             AND NOT EXISTS (SELECT 1 FROM jobs j WHERE (j.validation_sha256 = $1 OR j.test_sha256 = $1) \
                             AND j.upload_deleted_at IS NULL) \
             AND COALESCE(u.committed_at, u.created_at) <= COALESCE($2, \
                 (SELECT MAX(created_at) FROM jobs j WHERE j.validation_sha256 = $1 OR j.test_sha256 = $1))",
        )
        .bind(sha)
        .bind(committed_by)
        .fetch_optional(&mut *tx)
        .await?
        .is_some();
            if !unneeded {
                tx.rollback().await?;
                return Ok(false);
            }
            let path = self.upload_path(sha);
            match tokio::fs::remove_file(&path).await {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(source) => {
                    tx.rollback().await?;
                    return Err(StoreError::Io {
                        action: "cannot delete",
                        path,
                        source,
                    });
                }
            }
            sqlx::query("UPDATE uploads SET deleted_at = $2 WHERE sha256 = $1")
                .bind(sha)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
        });
        tracing::info!(sha256 = %sha, "upload file deleted: no job needs it");
        Ok(true)
    }
}
