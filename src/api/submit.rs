//! `POST /jobs`: stream the upload(s) to `tmp/` under the size limit, validate them and the
//! settings (422 with the precise message, nothing stored), then make the files durable and
//! commit the job row, in that order, before answering `202`.
//!
//! Admission ([`Admission`]) bounds the work of a request before anything large is
//! allocated: validation reads under [`IngestLimits`] (decoded bytes, line length,
//! episodes, steps: 413 naming the limit) without keeping the step columns, at most
//! `max_validations` at once (a request waits up to `validation_wait` for a slot, then
//! 503 with Retry-After), and the job's estimated cost must fit the [`JobBudget`] (422 saying
//! what it would cost and the limit).
//!
//! `incumbent=CERTIFICATE_ID` names the certificate to compare the candidate with; it is
//! resolved before the body is read (404 unknown, 409 its upload deleted, see
//! [`crate::jobs::incumbent`]) and stored in the job's request.

use axum::Json;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::StreamExt;
use serde_json::Value;
use sha2::{Digest, Sha256};

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::comparing;
use super::query::Params;
use super::security::Caller;
use super::{ApiError, AppState, job_json};
use crate::certify::cost::Budget as JobBudget;
use crate::certify::{self, CertifyError, config::ConfigSources};
use crate::ingest::{self, IngestError, IngestLimits, Limit};
use crate::jobs::incumbent::IncumbentUpload;
use crate::rollout::{Format, RolloutSet};
use crate::store::{JobRequest, NewJob, PendingUpload, Submitted, UploadInfo, UploadSink};

/// Media types of raw uploads.
const RAW_TYPES: &[&str] = &[
    "application/x-mcap",
    "application/json",
    "application/x-ndjson",
];

/// Largest `config` part of a multipart upload: a job's settings are stored in at most
/// 64 KiB (`store::limits::MAX_SETTINGS_BYTES`).
const MAX_CONFIG_PART: usize = 64 << 10;

/// The most JSON values a `config` part may hold, counted as it parses (every setting of a
/// certificate's `config` block is under 200): 1 MiB of nested objects took 550 MB to parse
/// before any check, outside the validation slots.
const MAX_CONFIG_VALUES: usize = 4_096;

/// How long a request waits for a validation slot before 503.
pub const VALIDATION_WAIT: Duration = Duration::from_secs(30);
/// `Retry-After` (seconds) of a 503 for a full validation queue: a slot frees as soon as one
/// validation in flight ends, so a short wait, shorter than a full job queue's.
const VALIDATION_RETRY_AFTER: u64 = 5;

/// What `POST /jobs` admits (see the module docs).
#[derive(Debug, Clone)]
pub struct Admission {
    /// Limits of reading an upload.
    pub limits: IngestLimits,
    /// What one job may cost.
    pub budget: JobBudget,
    /// Threads a job's fit runs on (`--threads-per-fit`): its memory estimate counts the
    /// fits and bound passes that can run at once on them.
    pub fit_threads: usize,
    /// Validations running at once.
    pub max_validations: usize,
    /// Longest wait for a validation slot.
    pub validation_wait: Duration,
    slots: Arc<Semaphore>,
    /// The incumbent rollouts last read for a comparison check.
    incumbents: comparing::LastIncumbent,
}

impl Admission {
    /// Admission under `limits` and `budget`, at most `max_validations` (≥ 1) at once.
    pub fn new(limits: IngestLimits, budget: JobBudget, max_validations: usize) -> Self {
        let n = max_validations.max(1);
        Admission {
            limits,
            budget,
            fit_threads: 1,
            max_validations: n,
            validation_wait: VALIDATION_WAIT,
            slots: Arc::new(Semaphore::new(n)),
            incumbents: comparing::LastIncumbent::default(),
        }
    }

    /// This admission for jobs whose fits run on `threads` threads.
    pub fn on_threads(self, threads: usize) -> Self {
        Admission {
            fit_threads: threads.max(1),
            ..self
        }
    }

    /// A validation slot, waiting at most `validation_wait`; 503 with Retry-After when
    /// none frees up. The slot is held until the permit is dropped (by the validation
    /// itself, so a client that disconnects does not free it early).
    pub async fn slot(&self) -> Result<OwnedSemaphorePermit, ApiError> {
        match tokio::time::timeout(self.validation_wait, self.slots.clone().acquire_owned()).await {
            Ok(Ok(permit)) => Ok(permit),
            _ => Err(ApiError::Unavailable {
                detail: format!(
                    "{} uploads are being validated (--max-validations {}); retry later",
                    self.max_validations, self.max_validations
                ),
                retry_after: VALIDATION_RETRY_AFTER,
            }),
        }
    }
}

impl Default for Admission {
    /// `riskcert serve`'s defaults for a 1 GiB upload limit on one core.
    fn default() -> Self {
        Admission::new(
            IngestLimits {
                max_decoded_bytes: 8 << 30,
                max_line_bytes: 64 << 20,
                max_episodes: 1_000_000,
                max_steps: 20_000_000,
            },
            JobBudget::default(),
            1,
        )
    }
}

/// Counts bytes against the request's limit.
struct Budget {
    used: u64,
    max: u64,
}

impl Budget {
    fn take(&mut self, n: usize) -> Result<(), ApiError> {
        self.used += n as u64;
        if self.used > self.max {
            Err(ApiError::PayloadTooLarge(self.max))
        } else {
            Ok(())
        }
    }
}

fn body_error(e: impl std::fmt::Display) -> ApiError {
    ApiError::BadRequest(format!(
        "the request body could not be read to its end (connection cut or malformed chunking): {e}"
    ))
}

/// Await the next piece of a body, at most the configured idle time.
async fn idle<T>(st: &AppState, next: impl std::future::Future<Output = T>) -> Result<T, ApiError> {
    let limit = st.inner.config.upload_idle_timeout;
    tokio::time::timeout(limit, next)
        .await
        .map_err(|_| ApiError::RequestTimeout(limit))
}

/// The uploaded parts, fsync'd in `tmp/`.
struct Parts {
    validation: PendingUpload,
    test: Option<PendingUpload>,
    config: Option<Value>,
}

pub(super) async fn submit(State(st): State<AppState>, params: Params, req: Request) -> Response {
    let _in_flight = st.inner.metrics.upload_started();
    match accept(&st, params, req).await {
        Ok(resp) => resp,
        Err(e) => {
            if matches!(
                e,
                ApiError::PayloadTooLarge(_)
                    | ApiError::ContentTooLarge(_)
                    | ApiError::Unprocessable(_)
                    | ApiError::UnsupportedMediaType(_)
                    | ApiError::NotFound(_)
                    | ApiError::Conflict(_)
                    | ApiError::BadRequest(_)
                    | ApiError::RequestTimeout(_)
            ) {
                st.inner.metrics.upload_rejected();
            }
            if e.is_out_of_space() {
                st.inner.metrics.upload_refused_out_of_space();
            }
            e.into_response()
        }
    }
}

pub(super) fn media_type(headers: &HeaderMap) -> Option<String> {
    let ct = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(
        ct.split(';')
            .next()
            .unwrap_or_default()
            .trim()
            .to_ascii_lowercase(),
    )
}

/// The `Idempotency-Key` header, scoped to the caller: the store sees
/// `<token id>:<key>` (`anonymous:<key>` without tokens), so two tenants using the same key
/// never meet each other's job or conflict.
pub(super) fn idempotency_key(
    headers: &HeaderMap,
    caller: Option<&Caller>,
) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let bad =
        || ApiError::BadRequest("Idempotency-Key must be 1 to 255 visible ASCII characters".into());
    let s = v.to_str().map_err(|_| bad())?.trim();
    if s.is_empty() || s.len() > 255 || !s.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(bad());
    }
    let scope = caller.and_then(|c| c.0.as_deref()).unwrap_or("anonymous");
    Ok(Some(format!("{scope}:{s}")))
}

/// `POST /jobs`: admit (not draining, queue not full), resolve the incumbent, read the body
/// into uploads within the size limit, validate them, then store the job (or replay the one
/// an idempotency key already names) and answer `202`.
async fn accept(st: &AppState, mut params: Params, req: Request) -> Result<Response, ApiError> {
    let headers = req.headers().clone();
    let key = idempotency_key(&headers, req.extensions().get::<Caller>())?;
    admit(st, key.as_deref()).await?;
    // Before the body is read: an unusable incumbent stores nothing.
    let incumbent = match params.take("incumbent")? {
        Some(id) if id.trim().is_empty() => {
            return Err(ApiError::BadRequest(
                "query parameter `incumbent` is empty; give the incumbent's certificate id, or leave it out".into(),
            ));
        }
        Some(id) => Some(
            comparing::incumbent_of(st, &crate::certify::gate::requirements::certificate_id(&id))
                .await?,
        ),
        None => None,
    };
    let sets = params.settings()?;
    // A typo'd setting is refused before the body is read, not after it streamed.
    certify::config::check_set_keys(&sets)
        .map_err(|e| ApiError::Unprocessable(CertifyError::from(e).to_string()))?;
    let max = st.inner.config.max_upload_bytes;
    check_body_headers(&headers, max)?;
    let mut budget = Budget { used: 0, max };
    let parts = read_parts(st, req, &headers, &mut budget).await?;
    let request = JobRequest {
        config: parts.config.clone(),
        sets,
        incumbent: incumbent.as_ref().map(|i| i.certificate_id.clone()),
    };
    if let Some(inc) = &incumbent {
        comparing::check_not_own_upload(inc, &parts.validation.sha256)?;
    }
    let checked = check_parts(st, &parts, &request, incumbent).await?;
    crate::store::check_submission(&checked.0.metadata, &request)?;
    store_job(st, parts, request, key, &checked).await
}

/// Refuses a submission while the server drains or its queue is full (`503` with a retry),
/// before its body is read. A full queue lets through a request whose `Idempotency-Key` was
/// used, a likely retry of a lost `202`: its body decides (a replay is answered with its
/// job; anything else meets the cap again when the job is inserted).
async fn admit(st: &AppState, key: Option<&str>) -> Result<(), ApiError> {
    if st.draining() {
        return Err(ApiError::Unavailable {
            detail: "this server is shutting down and accepts no new jobs; retry on another instance or after the restart".into(),
            retry_after: super::error::RETRY_AFTER_DRAINING,
        });
    }
    let depth = st.inner.store.queue_depth().await?;
    if depth >= st.inner.config.max_queued {
        if let Some(k) = key
            && st.inner.store.idempotency_key_used(k).await?
        {
            return Ok(());
        }
        return Err(ApiError::Unavailable {
            detail: format!(
                "the queue is full ({depth} jobs waiting, --max-queued {}); retry later",
                st.inner.config.max_queued
            ),
            retry_after: super::error::RETRY_AFTER_QUEUE_FULL,
        });
    }
    Ok(())
}

/// Refuses a body whose declared length is over `max` or whose encoding is not gzip or
/// identity, before any of it is read.
fn check_body_headers(headers: &HeaderMap, max: u64) -> Result<(), ApiError> {
    if let Some(len) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
        && len > max
    {
        return Err(ApiError::PayloadTooLarge(max));
    }
    if let Some(enc) = headers.get(header::CONTENT_ENCODING) {
        let enc = enc.to_str().unwrap_or_default().trim().to_ascii_lowercase();
        if enc != "gzip" && enc != "identity" {
            return Err(ApiError::UnsupportedMediaType(format!(
                "Content-Encoding `{enc}` is not supported; send gzip or uncompressed bytes"
            )));
        }
    }
    Ok(())
}

/// Whether the request says `Content-Encoding: gzip`.
fn declares_gzip(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_ENCODING)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim().eq_ignore_ascii_case("gzip"))
}

/// `Content-Encoding: gzip` on a body that does not start with gzip's magic bytes
/// (`1f 8b`) is a 400: the sender meant to compress and did not, or labelled another body;
/// reading it as plain bytes would certify something other than what was declared.
fn check_declared_gzip(headers: &HeaderMap, head: &[u8]) -> Result<(), ApiError> {
    if declares_gzip(headers) && !crate::ingest::is_gzip(head) {
        return Err(ApiError::BadRequest(
            "Content-Encoding is gzip, but the body does not start with gzip's magic bytes 1f 8b; \
             compress the body, or leave the header out"
                .into(),
        ));
    }
    Ok(())
}

/// The body's uploads, by media type: multipart parts, or one raw validation upload,
/// streamed to the store's scratch space within `budget`.
async fn read_parts(
    st: &AppState,
    req: Request,
    headers: &HeaderMap,
    budget: &mut Budget,
) -> Result<Parts, ApiError> {
    let media = media_type(headers).unwrap_or_default();
    Ok(if media == "multipart/form-data" {
        // A multipart body is read as it comes: a gzip-compressed one would not parse, and
        // one that is not compressed was taken whatever the header said.
        if declares_gzip(headers) {
            return Err(ApiError::UnsupportedMediaType(
                "Content-Encoding gzip is for a raw upload; in multipart/form-data, gzip each part instead (a part may be a .gz file)".into(),
            ));
        }
        let mp = Multipart::from_request(req, st)
            .await
            .map_err(|e| ApiError::BadRequest(e.body_text()))?;
        multipart_parts(st, mp, budget).await?
    } else if RAW_TYPES.contains(&media.as_str()) {
        let mut sink = st.inner.store.begin_upload().await?;
        let mut body = req.into_body().into_data_stream();
        let mut head = Vec::with_capacity(2);
        while let Some(chunk) = idle(st, body.next()).await? {
            let chunk = chunk.map_err(body_error)?;
            budget.take(chunk.len())?;
            let more = 2usize.saturating_sub(head.len()).min(chunk.len());
            head.extend_from_slice(&chunk[..more]);
            sink.write(&chunk).await?;
        }
        check_declared_gzip(headers, &head)?;
        Parts {
            validation: sink.finish().await?,
            test: None,
            config: None,
        }
    } else {
        return Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type `{}` is not accepted; send application/x-mcap, application/json or application/x-ndjson (optionally gzip), or multipart/form-data with parts validation, test, config",
            if media.is_empty() { "(none)" } else { &media }
        )));
    })
}

/// Validates the uploads with the request's settings on a blocking thread (parsing is CPU
/// work), one admission slot held.
async fn check_parts(
    st: &AppState,
    parts: &Parts,
    request: &JobRequest,
    incumbent: Option<IncumbentUpload>,
) -> Result<(RolloutSet, Option<RolloutSet>), ApiError> {
    // Validate on a blocking thread: parsing is CPU work.
    let (v_path, t_path) = (
        parts.validation.path().to_path_buf(),
        parts.test.as_ref().map(|t| t.path().to_path_buf()),
    );
    let sources = ConfigSources {
        file: request.config.clone(),
        sets: request.sets.clone(),
        order_secret: Some(st.inner.store.order_secret()?),
    };
    let admission = st.inner.config.admission.clone();
    let permit = admission.slot().await?;
    tokio::task::spawn_blocking(move || {
        let checked = validate(
            &v_path,
            t_path.as_deref(),
            incumbent.as_ref(),
            &sources,
            &admission,
        );
        drop(permit);
        checked
    })
    .await
    .map_err(|e| ApiError::Internal(format!("validation task: {e}")))?
}

/// Stores the job with its uploads, or answers with the job `key` already names for the
/// same request.
async fn store_job(
    st: &AppState,
    parts: Parts,
    request: JobRequest,
    key: Option<String>,
    checked: &(RolloutSet, Option<RolloutSet>),
) -> Result<Response, ApiError> {
    let request_sha256 = request_hash(&parts, &request);
    if let Some(k) = &key
        && let Some(job) = st.inner.store.find_idempotent(k, &request_sha256).await?
    {
        return Ok(accepted(&job, true));
    }
    let bytes = parts.validation.bytes + parts.test.as_ref().map_or(0, |t| t.bytes);
    let v_info = upload_info(&parts.validation, &checked.0);
    let t_info = parts
        .test
        .as_ref()
        .zip(checked.1.as_ref())
        .map(|(p, set)| upload_info(p, set));
    let meta = |k: &str| crate::store::metadata_label(&checked.0.metadata, k);
    let new = NewJob {
        validation: v_info.clone(),
        test: t_info.clone(),
        request,
        request_sha256,
        idempotency_key: key,
        policy_id: meta("policy_id"),
        env_id: meta("env_id"),
    };
    st.inner
        .store
        .commit_upload(parts.validation, &v_info)
        .await?;
    if let (Some(p), Some(info)) = (parts.test, &t_info) {
        st.inner.store.commit_upload(p, info).await?;
    }
    let (job, replayed) = match st.inner.store.insert_job(new).await? {
        Submitted::Created(job) => (job, false),
        Submitted::Replayed(job) => (job, true),
    };
    if !replayed {
        st.inner.metrics.upload(bytes);
        st.inner.pool.notify();
        tracing::info!(job = %job.id, bytes, episodes = job.validation.episodes, "job queued");
    }
    Ok(accepted(&job, replayed))
}

/// `202` with the job and its `Location`, and `Idempotent-Replayed: true` for a replay.
pub(super) fn accepted(job: &crate::store::Job, replayed: bool) -> Response {
    let mut resp = (StatusCode::ACCEPTED, Json(job_json(job))).into_response();
    if let Ok(loc) = HeaderValue::from_str(&format!("/jobs/{}", job.id)) {
        resp.headers_mut().insert(header::LOCATION, loc);
    }
    if replayed {
        resp.headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    resp
}

/// The checked rollouts of a submission (without step columns, see
/// [`ingest::check_path`]).
type Checked = (RolloutSet, Option<RolloutSet>);

/// The serve flag that sets an ingest limit.
fn limit_flag(limit: Limit) -> &'static str {
    match limit {
        Limit::DecodedBytes => "--max-decoded-bytes",
        Limit::LineBytes | Limit::DocumentBytes => "--max-line-bytes",
        Limit::Episodes => "--max-episodes",
        Limit::Steps => "--max-steps",
    }
}

/// 413 for an upload over a size limit (naming the flag), 422 for bad content, 503 for an
/// upload that could not be opened for want of a file descriptor (the machine's state: a
/// `422` would tell the client not to retry).
fn ingest_error(which: &str, e: IngestError) -> ApiError {
    match &e {
        IngestError::Io { source, .. } if crate::store::out_of_descriptors(source) => {
            tracing::error!(error = %e, "out of file descriptors reading {which}");
            ApiError::out_of_descriptors()
        }
        IngestError::LimitExceeded { limit, .. } => ApiError::ContentTooLarge(format!(
            "{which}: {e} (server setting {})",
            limit_flag(*limit)
        )),
        _ if e.is_size_limit() => ApiError::ContentTooLarge(format!("{which}: {e}")),
        _ => ApiError::Unprocessable(format!("{which}: {e}")),
    }
}

fn validate(
    validation: &std::path::Path,
    test: Option<&std::path::Path>,
    incumbent: Option<&IncumbentUpload>,
    sources: &ConfigSources,
    admission: &Admission,
) -> Result<Checked, ApiError> {
    let limits = &admission.limits;
    let v = ingest::check_path(validation, limits)
        .map_err(|e| ingest_error("validation rollouts", e))?;
    let t = test
        .map(|p| ingest::check_path(p, limits))
        .transpose()
        .map_err(|e| ingest_error("test rollouts", e))?;
    let threads = admission.fit_threads;
    let (config, _) =
        certify::check_submission_within(&v, t.as_ref(), sources, &admission.budget, threads)
            .map_err(|e| match e {
                CertifyError::OverBudget(o) => ApiError::Unprocessable(format!(
                    "{o} (server settings --max-job-cost {:e} FLOPs, --max-job-memory {} bytes)",
                    admission.budget.max_flops, admission.budget.max_bytes
                )),
                other => ApiError::Unprocessable(other.to_string()),
            })?;
    if let Some(inc) = incumbent {
        comparing::check_comparison(&v, inc, &config, sources, &admission.incumbents)?;
    }
    Ok((v, t))
}

fn upload_info(p: &PendingUpload, set: &RolloutSet) -> UploadInfo {
    UploadInfo {
        sha256: p.sha256.clone(),
        bytes: p.bytes,
        format: match set.source.format {
            Format::Json => "json",
            Format::Jsonl => "jsonl",
            Format::Mcap => "mcap",
        }
        .to_string(),
        episodes: set.episodes() as u64,
        steps: set.steps() as u64,
    }
}

/// SHA-256 over the uploads' hashes and the settings: equal for equal requests, whatever
/// the order of their query parameters (see [`canonical_sets`]).
fn request_hash(parts: &Parts, request: &JobRequest) -> String {
    let mut h = Sha256::new();
    h.update(parts.validation.sha256.as_bytes());
    h.update(b"\0");
    if let Some(t) = &parts.test {
        h.update(t.sha256.as_bytes());
    }
    h.update(b"\0");
    let canonical = JobRequest {
        config: request.config.clone(),
        sets: canonical_sets(&request.sets),
        incumbent: request.incumbent.clone(),
    };
    h.update(serde_json::to_vec(&canonical).unwrap_or_default());
    crate::ingest::hex(&h.finalize())
}

/// The settings in an order that does not change their meaning: sorted by key, keeping the
/// order of repeats of one key (the last wins). Where one key is a dotted prefix of another
/// (`model` and `model.hidden`), their relative order can matter, so the pairs keep the
/// order they came in (a reordered retry is then a 422, never a wrong replay).
fn canonical_sets(sets: &[(String, String)]) -> Vec<(String, String)> {
    let keys: std::collections::BTreeSet<&str> = sets.iter().map(|(k, _)| k.as_str()).collect();
    // O(n log n): the keys under `a.` follow `a.` in sorted order.
    let nested = keys.iter().any(|a| {
        let under = format!("{a}.");
        keys.range(under.as_str()..)
            .next()
            .is_some_and(|b| b.starts_with(&under))
    });
    let mut out = sets.to_vec();
    if !nested {
        out.sort_by(|x, y| x.0.cmp(&y.0));
    }
    out
}

async fn multipart_parts(
    st: &AppState,
    mut mp: Multipart,
    budget: &mut Budget,
) -> Result<Parts, ApiError> {
    let mut validation: Option<PendingUpload> = None;
    let mut test: Option<PendingUpload> = None;
    let mut config: Option<Value> = None;
    while let Some(mut field) = idle(st, mp.next_field())
        .await?
        .map_err(|e| ApiError::BadRequest(e.body_text()))?
    {
        let name = field.name().unwrap_or_default().to_string();
        match name.as_str() {
            "validation" | "test" => {
                let slot = if name == "validation" {
                    &mut validation
                } else {
                    &mut test
                };
                if slot.is_some() {
                    return Err(ApiError::BadRequest(format!(
                        "multipart part `{name}` given twice"
                    )));
                }
                let mut sink: UploadSink = st.inner.store.begin_upload().await?;
                while let Some(chunk) = idle(st, field.chunk())
                    .await?
                    .map_err(|e| ApiError::BadRequest(e.body_text()))?
                {
                    budget.take(chunk.len())?;
                    sink.write(&chunk).await?;
                }
                *slot = Some(sink.finish().await?);
            }
            "config" => {
                if config.is_some() {
                    return Err(ApiError::BadRequest(
                        "multipart part `config` given twice".into(),
                    ));
                }
                let mut buf = Vec::new();
                while let Some(chunk) = idle(st, field.chunk())
                    .await?
                    .map_err(|e| ApiError::BadRequest(e.body_text()))?
                {
                    budget.take(chunk.len())?;
                    buf.extend_from_slice(&chunk);
                    if buf.len() > MAX_CONFIG_PART {
                        return Err(ApiError::Unprocessable(format!(
                            "the config part is over {MAX_CONFIG_PART} bytes"
                        )));
                    }
                }
                let v: Value = crate::strict_json::from_slice_within(&buf, MAX_CONFIG_VALUES)
                    .map_err(|e| match crate::strict_json::refusal(&e) {
                        Some(why) => ApiError::Unprocessable(format!("config part: {why}")),
                        None => ApiError::Unprocessable(format!("config part: invalid JSON: {e}")),
                    })?;
                if !v.is_object() {
                    return Err(ApiError::Unprocessable(
                        "config part: expected a JSON object with the certificate's config keys"
                            .into(),
                    ));
                }
                config = Some(v);
            }
            other => {
                return Err(ApiError::BadRequest(format!(
                    "unknown multipart part `{other}` (expected validation, test, config)"
                )));
            }
        }
    }
    let validation = validation.ok_or_else(|| {
        ApiError::BadRequest("multipart upload without a `validation` part".into())
    })?;
    Ok(Parts {
        validation,
        test,
        config,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An upload that cannot be opened for want of a file descriptor (EMFILE, ENFILE) is a
    /// `503` with Retry-After, not a `422` that tells the client its input is bad (re-probe:
    /// under `--nofile=32` one upload got "cannot read …partial: Too many open files" as a
    /// 422); any other I/O error stays a 422.
    #[test]
    fn an_upload_without_a_descriptor_is_a_503() {
        for errno in [24, 23] {
            let e = IngestError::Io {
                path: "/data/tmp/x.partial".into(),
                source: std::io::Error::from_raw_os_error(errno),
            };
            match ingest_error("validation rollouts", e) {
                ApiError::Unavailable {
                    retry_after,
                    detail,
                } => {
                    assert!(
                        retry_after > 0 && detail.contains("file descriptor"),
                        "{detail}"
                    );
                }
                other => panic!("errno {errno}: {other:?}"),
            }
        }
        let e = IngestError::Io {
            path: "/data/tmp/x.partial".into(),
            source: std::io::Error::from_raw_os_error(5),
        };
        assert!(matches!(
            ingest_error("validation rollouts", e),
            ApiError::Unprocessable(_)
        ));
    }

    /// With every slot taken, a request waits `validation_wait` and gets 503 with
    /// Retry-After; once a slot frees, the next one gets it (requests queue, bounded).
    #[tokio::test]
    async fn validation_slots_queue_then_refuse() {
        let mut a = Admission::new(IngestLimits::default(), JobBudget::default(), 1);
        a.validation_wait = Duration::from_millis(50);
        let held = a.slot().await.unwrap();
        let t = std::time::Instant::now();
        match a.slot().await {
            Err(ApiError::Unavailable {
                retry_after,
                detail,
            }) => {
                assert_eq!(retry_after, VALIDATION_RETRY_AFTER);
                assert!(detail.contains("--max-validations 1"), "{detail}");
            }
            other => panic!("expected 503, got {other:?}"),
        }
        assert!(t.elapsed() >= Duration::from_millis(50));
        let waiter = {
            let a = a.clone();
            tokio::spawn(async move { a.slot().await.map(drop) })
        };
        drop(held);
        waiter.await.unwrap().unwrap();
    }

    fn pairs(q: &str) -> Vec<(String, String)> {
        q.split('&')
            .map(|p| {
                let (k, v) = p.split_once('=').unwrap();
                (k.to_string(), v.to_string())
            })
            .collect()
    }

    /// Reordered distinct keys give one canonical order; repeats of a key keep their order
    /// (the last wins); a key nested under another keeps the request's order.
    #[test]
    fn canonical_order() {
        assert_eq!(
            canonical_sets(&pairs("b=1&a=2&c=3")),
            canonical_sets(&pairs("c=3&a=2&b=1"))
        );
        assert_ne!(
            canonical_sets(&pairs("a=1&b=2&a=3")),
            canonical_sets(&pairs("a=3&b=2&a=1"))
        );
        let nested = pairs("model.hidden=8&model-x=1&model={}");
        assert_eq!(canonical_sets(&nested), nested);
    }
}
