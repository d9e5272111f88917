//! The store's records: job states, jobs, uploads, certificates and their portion rows,
//! pages and cursors of listings, and the clock and id helpers they use.

use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::engine::Cols;
use super::{Result, StoreError};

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
    /// The certificate id of the incumbent to compare with (`POST /jobs?incumbent=ID`);
    /// absent from requests stored before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub incumbent: Option<String>,
}

/// A new job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// The validation upload (already committed with `Store::commit_upload`).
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
    /// How many times a worker claimed it (every run, whatever its end).
    pub attempts: i64,
    /// Runs that ended without an outcome: another worker found the lease expired (the
    /// holder's process died, was killed for memory, or lost the database).
    pub lease_losses: i64,
    /// Runs handed back at a graceful shutdown (never counted as a crash).
    pub releases: i64,
    /// The job this one re-runs (`POST /jobs/{id}/retry`).
    pub retry_of: Option<String>,
    /// Unix ms at which this job's upload was deleted (retention or `DELETE /jobs/{id}`).
    pub upload_deleted_at: Option<i64>,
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
    /// What of the stored row could not be decoded (a damaged or hand-edited database):
    /// the job is still listed and shown, with `request` empty, but cannot be run.
    pub corrupt: Option<String>,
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

/// One `policy_id` of the stored certificates, for `GET /policies`.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySummary {
    /// The policy.
    pub policy_id: String,
    /// How many certificates name it.
    pub certificates: i64,
    /// The `env_id`s of those certificates, sorted.
    pub env_ids: Vec<String>,
    /// Its newest certificate (the largest `(created_at, id)`).
    pub latest: CertificateSummary,
}

/// A page request: at most `limit` rows, newest first, starting after `cursor` (keyset,
/// uses the `(…, created_at, id)` indexes) or, without one, after skipping `offset`
/// (deprecated: costs O(offset)).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Page {
    /// Rows to return (the API asks for 1..=500, and one more to tell whether a page follows).
    pub limit: i64,
    /// Rows to skip (ignored with a cursor).
    pub offset: i64,
    /// Start after this row.
    pub cursor: Option<Cursor>,
}

impl Page {
    /// The first `limit` rows.
    pub fn first(limit: i64) -> Page {
        Page {
            limit,
            offset: 0,
            cursor: None,
        }
    }
}

/// A position in a newest-first listing: the `(created_at, id)` of the last row shown.
/// Its text form `<created_at>.<id>` is opaque to clients (`next_cursor`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cursor {
    /// Unix ms of the last row.
    pub created_at: i64,
    /// Id of the last row.
    pub id: String,
}

impl std::fmt::Display for Cursor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}", self.created_at, self.id)
    }
}

impl FromStr for Cursor {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("`{s}` is not a cursor (use the `next_cursor` of the previous page)");
        let (t, id) = s.split_once('.').ok_or_else(bad)?;
        let created_at = t.parse::<i64>().map_err(|_| bad())?;
        if id.is_empty() || id.len() > 64 || !id.bytes().all(|b| b.is_ascii_hexdigit() || b == b'-')
        {
            return Err(bad());
        }
        Ok(Cursor {
            created_at,
            id: id.to_string(),
        })
    }
}

/// What a submission turned into.
#[derive(Debug, Clone)]
pub enum Submitted {
    /// A new job was queued.
    Created(Job),
    /// The same `Idempotency-Key` and the same request: the existing job.
    Replayed(Job),
}

/// The job of row `r`. A row that cannot be decoded whole (an unknown status, a column of
/// the wrong type: a damaged or hand-edited database) is still a job, from what of it can
/// be read, marked [`Job::corrupt`]: one such row must not fail every listing, and a claim
/// of it fails the job instead of running it. Only a row without a readable id is an error.
pub(super) fn job_from_row(r: &impl Cols) -> Result<Job> {
    decode_job(r).or_else(|e| damaged_job(r, &e))
}

/// What of a damaged row `r` can be read, with `e`, the first thing that could not.
fn damaged_job(r: &impl Cols, e: &StoreError) -> Result<Job> {
    fn or_default<T: super::engine::Column + Default>(r: &impl Cols, name: &str) -> T {
        r.col(name).unwrap_or_default()
    }
    let id: String = r.col("id")?;
    // Once per row and process: a listing shows it every time it is read (the dashboard
    // reads every 2 s).
    static LOGGED: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    if let Ok(mut logged) = LOGGED.lock()
        && !logged.contains(&id)
        && logged.len() < 1_000
    {
        logged.push(id.clone());
        tracing::error!(job = %id, error = %e, "a stored job row cannot be decoded");
    }
    let status = or_default::<String>(r, "status")
        .parse()
        .unwrap_or(JobStatus::Failed);
    Ok(Job {
        status,
        created_at: or_default(r, "created_at"),
        updated_at: or_default(r, "updated_at"),
        started_at: or_default(r, "started_at"),
        finished_at: or_default(r, "finished_at"),
        attempts: or_default(r, "attempts"),
        lease_losses: or_default(r, "lease_losses"),
        releases: or_default(r, "releases"),
        retry_of: or_default(r, "retry_of"),
        upload_deleted_at: or_default(r, "upload_deleted_at"),
        validation: UploadInfo {
            sha256: or_default(r, "validation_sha256"),
            bytes: 0,
            format: or_default(r, "v_format"),
            episodes: 0,
            steps: 0,
        },
        test_sha256: or_default(r, "test_sha256"),
        request: JobRequest::default(),
        request_sha256: or_default(r, "request_sha256"),
        policy_id: or_default(r, "policy_id"),
        env_id: or_default(r, "env_id"),
        lease_owner: or_default(r, "lease_owner"),
        lease_expires_at: or_default(r, "lease_expires_at"),
        cancel_requested: or_default::<i64>(r, "cancel_requested") != 0,
        progress: None,
        error: or_default(r, "error"),
        certificate_id: or_default(r, "certificate_id"),
        corrupt: Some(e.to_string()),
        id,
    })
}

fn decode_job(r: &impl Cols) -> Result<Job> {
    let id: String = r.col("id")?;
    let corrupt_status = |reason: String| StoreError::Corrupt {
        what: format!("job {id}"),
        reason,
    };
    let status: String = r.col("status")?;
    let request: String = r.col("request")?;
    let progress: Option<String> = r.col("progress")?;
    let to_u64 = |v: i64| u64::try_from(v).unwrap_or(0);
    // A damaged request keeps the job readable (one bad row must not fail every listing)
    // and marks it corrupt, which stops any run of it; a damaged progress report (shown
    // only while running) is dropped.
    let (request, corrupt) = match serde_json::from_str(&request) {
        Ok(request) => (request, None),
        Err(e) => (JobRequest::default(), Some(format!("its request: {e}"))),
    };
    let progress = progress.and_then(|p| match serde_json::from_str(&p) {
        Ok(v) => Some(v),
        Err(e) => {
            tracing::warn!(job = %id, error = %e, "stored progress is corrupt; not shown");
            None
        }
    });
    Ok(Job {
        status: status.parse().map_err(corrupt_status)?,
        created_at: r.col("created_at")?,
        updated_at: r.col("updated_at")?,
        started_at: r.col("started_at")?,
        finished_at: r.col("finished_at")?,
        attempts: r.col("attempts")?,
        lease_losses: r.col("lease_losses")?,
        releases: r.col("releases")?,
        retry_of: r.col("retry_of")?,
        upload_deleted_at: r.col("upload_deleted_at")?,
        validation: UploadInfo {
            sha256: r.col("validation_sha256")?,
            bytes: to_u64(r.col("v_bytes")?),
            format: r.col("v_format")?,
            episodes: to_u64(r.col("v_episodes")?),
            steps: to_u64(r.col("v_steps")?),
        },
        test_sha256: r.col("test_sha256")?,
        request,
        request_sha256: r.col("request_sha256")?,
        policy_id: r.col("policy_id")?,
        env_id: r.col("env_id")?,
        lease_owner: r.col("lease_owner")?,
        lease_expires_at: r.col("lease_expires_at")?,
        cancel_requested: r.col::<i64>("cancel_requested")? != 0,
        progress,
        error: r.col("error")?,
        certificate_id: r.col("certificate_id")?,
        corrupt,
        id,
    })
}

#[cfg(test)]
mod tests {
    use super::{Cursor, metadata_label};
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

    /// A cursor's text form reads back as itself; anything else is refused.
    #[test]
    fn cursors_round_trip() {
        let c = Cursor {
            created_at: 1_765_800_000_123,
            id: "0190f0a2-7b1c-7def-8000-0123456789ab".into(),
        };
        assert_eq!(c.to_string().parse::<Cursor>().unwrap(), c);
        for bad in ["", "12", "x.abc", "12.", "12.zz'--"] {
            assert!(bad.parse::<Cursor>().is_err(), "{bad}");
        }
    }
}
