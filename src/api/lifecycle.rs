//! Job life-cycle routes beyond submit and cancel — `POST /jobs/{id}/retry` (a new job from
//! the same stored upload and settings) and `DELETE /jobs/{id}` (give up a job's upload) —
//! and the keyset-paginated listings `GET /jobs` and `GET /certificates`.

use axum::Json;
use axum::extract::{Path, State};

use axum::response::Response;
use serde_json::{Value, json};

use super::query::Params;
use super::{ApiError, AppState, job_json};
use crate::jobs::Event;
use crate::store::{CertificateSummary, Cursor, JobStatus, Page, Submitted};

impl AppState {
    /// Count `n` job uploads deleted by the retention sweep.
    pub fn uploads_deleted(&self, n: u64) {
        self.inner.metrics.lifecycle.add(Event::UploadDeleted, n);
    }
}

/// `limit` (1..=500, default 50) and either `cursor` (a previous page's `next_cursor`) or
/// the deprecated `offset`.
fn page(p: &mut Params) -> Result<Page, ApiError> {
    let limit = p.int("limit", 1, 500)?.unwrap_or(50);
    let offset = p.int("offset", 0, i64::MAX)?;
    let cursor = p
        .take("cursor")?
        .map(|c| c.parse::<Cursor>().map_err(ApiError::BadRequest))
        .transpose()?;
    if offset.is_some() && cursor.is_some() {
        return Err(ApiError::BadRequest(
            "give `cursor` or `offset`, not both (`offset` is deprecated: follow `next_cursor`)"
                .into(),
        ));
    }
    Ok(Page {
        limit,
        offset: offset.unwrap_or(0),
        cursor,
    })
}

/// `page` with one row more: a listing asks the store for `limit + 1` rows, so it knows
/// whether a next page exists. Without that row a full last page (5 rows, `limit=5`) gave a
/// `next_cursor` that led to an empty page, where the spec promises null.
fn one_more(page: &Page) -> Page {
    Page {
        limit: page.limit + 1,
        ..page.clone()
    }
}

/// Keeps the first `page.limit` of `rows` (read with [`one_more`]); whether there were more.
fn trim<T>(rows: &mut Vec<T>, page: &Page) -> bool {
    let more = rows.len() as i64 > page.limit;
    rows.truncate(page.limit as usize);
    more
}

/// A page of `items` with the cursor of its last row when `more` rows follow it (`None` on
/// the final page).
fn listing(items: Vec<Value>, last: Option<Cursor>, page: &Page, more: bool) -> Value {
    let next_cursor = last.filter(|_| more).map(|c| c.to_string());
    let next_offset = (more && page.cursor.is_none()).then_some(page.offset + page.limit);
    json!({
        "items": items,
        "limit": page.limit,
        "offset": page.offset,
        "next_offset": next_offset,
        "next_cursor": next_cursor,
    })
}

pub(super) async fn list_jobs(
    State(st): State<AppState>,
    mut p: Params,
) -> Result<Json<Value>, ApiError> {
    let status = p
        .take("status")?
        .map(|s| s.parse::<JobStatus>().map_err(ApiError::BadRequest))
        .transpose()?;
    let page = page(&mut p)?;
    p.finish()?;
    let mut jobs = st.inner.store.jobs(status, one_more(&page)).await?;
    let more = trim(&mut jobs, &page);
    let last = jobs.last().map(|j| Cursor {
        created_at: j.created_at,
        id: j.id.clone(),
    });
    Ok(Json(listing(
        jobs.iter().map(job_json).collect(),
        last,
        &page,
        more,
    )))
}

pub(super) async fn list_certificates(
    State(st): State<AppState>,
    mut p: Params,
) -> Result<Json<Value>, ApiError> {
    let policy = p.take("policy_id")?;
    let env = p.take("env_id")?;
    let page = page(&mut p)?;
    p.finish()?;
    let mut items = st
        .inner
        .store
        .certificates(policy.as_deref(), env.as_deref(), one_more(&page))
        .await?;
    let more = trim(&mut items, &page);
    let last = items.last().and_then(certificate_cursor);
    let items = items
        .into_iter()
        .map(|c| serde_json::to_value(c).unwrap_or(Value::Null))
        .collect();
    Ok(Json(listing(items, last, &page, more)))
}

/// The cursor that continues a certificate listing after `c`.
pub(super) fn certificate_cursor(c: &CertificateSummary) -> Option<Cursor> {
    let t = humantime::parse_rfc3339(&c.created_at).ok()?;
    let ms = t.duration_since(std::time::UNIX_EPOCH).ok()?.as_millis();
    Some(Cursor {
        created_at: i64::try_from(ms).ok()?,
        id: c.id.clone(),
    })
}

/// `POST /jobs/{id}/retry`: 202 with the new job (`retry_of` names the old one) and its
/// `Location`; 409 while the job is queued or running or once its upload is deleted; 503
/// when the queue is full.
pub(super) async fn retry_job(
    _: super::query::NoQuery,
    State(st): State<AppState>,
    Path(id): Path<String>,
    caller: Option<axum::Extension<super::security::Caller>>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let key = super::submit::idempotency_key(&headers, caller.as_deref())?;
    if st.draining() {
        return Err(ApiError::Unavailable {
            detail: "this server is shutting down and accepts no new jobs; retry on another instance or after the restart".into(),
            retry_after: super::error::RETRY_AFTER_DRAINING,
        });
    }
    let retried = st.inner.store.retry_job(&id, key.as_deref()).await?;
    // A retry sent again with its Idempotency-Key (a double click, a client's retry) gets
    // the job the first one queued.
    let (job, replayed) = match retried {
        Submitted::Created(job) => (job, false),
        Submitted::Replayed(job) => (job, true),
    };
    if !replayed {
        st.inner.metrics.lifecycle.add(Event::Retried, 1);
        st.inner.pool.notify();
    }
    Ok(super::submit::accepted(&job, replayed))
}

/// `DELETE /jobs/{id}`: delete a queued or finished job's upload (a queued job is cancelled);
/// 200 with the job (`upload_deleted_at` set); 409 for a running job.
pub(super) async fn delete_job(
    _: super::query::NoQuery,
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let (job, newly) = st.inner.store.delete_job_upload(&id).await?;
    // A repeated DELETE deleted nothing: it is not counted again.
    if newly {
        st.inner.metrics.lifecycle.add(Event::UploadDeleted, 1);
    }
    Ok(Json(job_json(&job)))
}
