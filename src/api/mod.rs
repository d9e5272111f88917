//! The HTTP API (axum): routes, errors → problem+json, bearer-token auth, request metrics,
//! gates and the dashboard page. Handlers are thin: the store holds the state, the worker
//! pool runs the fits, `certify::gate` decides verdicts.

mod error;
mod lifecycle;
mod query;
mod submit;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use axum::Json;
use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Request, State};
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{MethodRouter, get, post};
use serde_json::{Value, json};

pub use error::ApiError;
use query::Params;

use crate::certify::gate::{self, GateVerdict, Target, Verdict};
use crate::jobs::PoolHandle;
use crate::metrics::{Metrics, StoreGauges};
use crate::store::{Job, JobStatus, Store, rfc3339};

/// Every route the router serves, as `(METHOD, path)` in axum's path syntax. The router is
/// built from the same table, and the OpenAPI test compares it with `openapi.yaml`.
pub const ROUTES: &[(&str, &str)] = &[
    ("GET", "/"),
    ("GET", "/livez"),
    ("GET", "/readyz"),
    ("GET", "/metrics"),
    ("POST", "/jobs"),
    ("GET", "/jobs"),
    ("GET", "/jobs/{id}"),
    ("DELETE", "/jobs/{id}"),
    ("POST", "/jobs/{id}/cancel"),
    ("POST", "/jobs/{id}/retry"),
    ("GET", "/jobs/{id}/gate"),
    ("GET", "/certificates"),
    ("GET", "/certificates/{id}"),
    ("GET", "/certificates/{id}/portions"),
    ("GET", "/certificates/{id}/gate"),
    ("POST", "/gate/flagger"),
];

/// Routes that answer without a token (probes, scrapes, the static dashboard shell).
pub const PUBLIC: &[&str] = &["/", "/livez", "/readyz", "/metrics"];

/// What a bearer token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// GET routes and gates.
    Read,
    /// Everything, submissions and cancels included.
    Write,
}

/// A configured bearer token.
#[derive(Clone)]
pub struct Token {
    /// The secret.
    pub secret: String,
    /// Its scope.
    pub scope: Scope,
}

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Token({:?}, ***)", self.scope)
    }
}

/// Limits and auth of the API.
#[derive(Debug, Clone)]
pub struct ApiConfig {
    /// Largest accepted request body (all parts together), bytes.
    pub max_upload_bytes: u64,
    /// Queued jobs beyond which `POST /jobs` answers 503.
    pub max_queued: i64,
    /// Longest wait for the next piece of an upload's body before it is abandoned (408).
    pub upload_idle_timeout: std::time::Duration,
    /// Bearer tokens; empty = no auth.
    pub tokens: Vec<Token>,
}

/// Shared state of every handler.
#[derive(Debug, Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    store: Store,
    pool: PoolHandle,
    metrics: Arc<Metrics>,
    config: ApiConfig,
    draining: AtomicBool,
}

impl AppState {
    /// Wire the API to its store, worker pool and metrics.
    pub fn new(store: Store, pool: PoolHandle, metrics: Arc<Metrics>, config: ApiConfig) -> Self {
        AppState {
            inner: Arc::new(Inner {
                store,
                pool,
                metrics,
                config,
                draining: AtomicBool::new(false),
            }),
        }
    }

    /// Start draining: `/readyz` answers 503 and new submissions are refused with 503;
    /// requests already in flight finish normally.
    pub fn set_draining(&self) {
        self.inner.draining.store(true, Ordering::SeqCst);
    }

    fn draining(&self) -> bool {
        self.inner.draining.load(Ordering::SeqCst)
    }
}

fn handler_for(method: &str, path: &str) -> MethodRouter<AppState> {
    match (method, path) {
        ("GET", "/") => get(dashboard),
        ("GET", "/livez") => get(livez),
        ("GET", "/readyz") => get(readyz),
        ("GET", "/metrics") => get(metrics),
        ("POST", "/jobs") => post(submit::submit),
        ("GET", "/jobs") => get(lifecycle::list_jobs),
        ("GET", "/jobs/{id}") => get(get_job),
        ("POST", "/jobs/{id}/cancel") => post(cancel_job),
        ("POST", "/jobs/{id}/retry") => post(lifecycle::retry_job),
        ("DELETE", "/jobs/{id}") => axum::routing::delete(lifecycle::delete_job),
        ("GET", "/jobs/{id}/gate") => get(job_gate),
        ("GET", "/certificates") => get(lifecycle::list_certificates),
        ("GET", "/certificates/{id}") => get(get_certificate),
        ("GET", "/certificates/{id}/portions") => get(get_portions),
        ("GET", "/certificates/{id}/gate") => get(certificate_gate),
        ("POST", "/gate/flagger") => post(flagger),
        (m, p) => unreachable!("ROUTES lists {m} {p} without a handler"),
    }
}

/// The router: every entry of [`ROUTES`], auth, request metrics, tracing, panic catching.
pub fn router(state: AppState) -> Router {
    let mut router: Router<AppState> = Router::new();
    let mut paths: Vec<&str> = ROUTES.iter().map(|r| r.1).collect();
    paths.dedup();
    for path in paths {
        let mut mr: Option<MethodRouter<AppState>> = None;
        for (m, _) in ROUTES.iter().filter(|r| r.1 == path) {
            let h = handler_for(m, path);
            mr = Some(match mr {
                None => h,
                Some(prev) => prev.merge(h),
            });
        }
        if let Some(mr) = mr {
            router = router.route(path, mr);
        }
    }
    router
        .fallback(not_found)
        .layer(middleware::from_fn_with_state(state.clone(), auth))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        // Uploads are streamed and limited by the submit handler itself.
        .layer(DefaultBodyLimit::disable())
        .layer(tower_http::trace::TraceLayer::new_for_http().on_failure(
            // 5xx answers (503 while draining, above all) are expected states, not crashes.
            tower_http::trace::DefaultOnFailure::new().level(tracing::Level::WARN),
        ))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            |_: Box<dyn std::any::Any + Send>| {
                ApiError::Internal("a handler panicked".into()).into_response()
            },
        ))
        .with_state(state)
}

/// Serve [`router`]`(state)` on `listener` until `shutdown` resolves; requests in flight
/// then finish before this returns.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router(state))
        .with_graceful_shutdown(shutdown)
        .await
}

async fn not_found(req: Request) -> ApiError {
    ApiError::NotFound(format!("no route {} {}", req.method(), req.uri().path()))
}

async fn count_requests(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let method = req.method().to_string();
    let resp = next.run(req).await;
    st.inner
        .metrics
        .http_request(&route, &method, resp.status().as_u16());
    resp
}

/// Compare secrets in time independent of where they differ.
fn same_secret(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

async fn auth(State(st): State<AppState>, req: Request, next: Next) -> Result<Response, ApiError> {
    let tokens = &st.inner.config.tokens;
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string());
    let public = route.as_deref().is_some_and(|r| PUBLIC.contains(&r));
    if tokens.is_empty() || public {
        return Ok(next.run(req).await);
    }
    let presented = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| {
            v.strip_prefix("Bearer ")
                .or_else(|| v.strip_prefix("bearer "))
        })
        .map(str::trim);
    let token = presented
        .and_then(|p| tokens.iter().find(|t| same_secret(&t.secret, p)))
        .ok_or(ApiError::Unauthorized)?;
    let writes = (req.method() == Method::POST || req.method() == Method::DELETE)
        && route.as_deref() != Some("/gate/flagger");
    if writes && token.scope != Scope::Write {
        return Err(ApiError::Forbidden(
            "this token is read-only; submitting and cancelling jobs needs a write token".into(),
        ));
    }
    Ok(next.run(req).await)
}

async fn dashboard() -> Html<&'static str> {
    Html(include_str!("dashboard.html"))
}

async fn livez() -> &'static str {
    "ok\n"
}

async fn readyz(State(st): State<AppState>) -> Result<Json<Value>, ApiError> {
    if st.draining() {
        return Err(ApiError::Unavailable {
            detail: "draining: this server is shutting down".into(),
            retry_after: 5,
        });
    }
    st.inner.store.ping().await.map_err(|e| {
        tracing::error!(error = %e, "database unreachable");
        ApiError::Unavailable {
            detail: "the database is unreachable".into(),
            retry_after: 5,
        }
    })?;
    Ok(Json(json!({"status": "ready"})))
}

async fn metrics(State(st): State<AppState>) -> Result<Response, ApiError> {
    let counts = st.inner.store.job_counts().await?;
    let gauges = StoreGauges {
        jobs: counts.iter().map(|(s, n)| (s.as_str(), *n)).collect(),
        queue_depth: counts
            .iter()
            .find(|c| c.0 == JobStatus::Queued)
            .map_or(0, |c| c.1),
    };
    let mut resp = st.inner.metrics.render(&gauges).into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    Ok(resp)
}

fn time_or_null(ms: Option<i64>) -> Value {
    ms.map_or(Value::Null, |t| Value::String(rfc3339(t)))
}

/// The JSON of a job (`Job` in openapi.yaml).
pub fn job_json(job: &Job) -> Value {
    let sets: Vec<Value> = job
        .request
        .sets
        .iter()
        .map(|(k, v)| json!([k, v]))
        .collect();
    json!({
        "id": job.id,
        "status": job.status,
        "created_at": rfc3339(job.created_at),
        "updated_at": rfc3339(job.updated_at),
        "started_at": time_or_null(job.started_at),
        "finished_at": time_or_null(job.finished_at),
        "attempts": job.attempts,
        "lease_losses": job.lease_losses,
        "releases": job.releases,
        "retry_of": job.retry_of,
        "upload_deleted_at": time_or_null(job.upload_deleted_at),
        "cancel_requested": job.cancel_requested,
        "progress": job.progress.clone().unwrap_or(Value::Null),
        "error": job.error,
        "certificate_id": job.certificate_id,
        "input": {
            "sha256": job.validation.sha256,
            "format": job.validation.format,
            "bytes": job.validation.bytes,
            "episodes": job.validation.episodes,
            "steps": job.validation.steps,
            "test_sha256": job.test_sha256,
        },
        "request": {"config": job.request.config, "sets": sets},
        "policy_id": job.policy_id,
        "env_id": job.env_id,
    })
}

async fn get_job(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    Ok(Json(job_json(&st.inner.store.job(&id).await?)))
}

async fn cancel_job(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let job = st.inner.store.request_cancel(&id).await?;
    st.inner.pool.cancel_local(&id);
    Ok((StatusCode::ACCEPTED, Json(job_json(&job))))
}

async fn get_certificate(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let body = st.inner.store.certificate(&id).await?;
    let mut resp = body.into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    Ok(resp)
}

async fn get_portions(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let rows = st.inner.store.portions(&id).await?;
    Ok(Json(json!({"certificate_id": id, "items": rows})))
}

/// Gate parameters: metric, target, strict.
struct GateQuery {
    metric: String,
    target: Target,
    strict: bool,
}

fn gate_query(mut p: Params) -> Result<GateQuery, ApiError> {
    let metric = p.take("metric").filter(|m| !m.is_empty()).ok_or_else(|| {
        ApiError::BadRequest(
            "query parameter `metric` is required (e.g. metric=value_risk.bound)".into(),
        )
    })?;
    let max = p.take("max");
    let min = p.take("min");
    let target =
        Target::parse_query(max.as_deref(), min.as_deref()).map_err(ApiError::BadRequest)?;
    let strict = p.bool("strict")?.unwrap_or(false);
    p.finish()?;
    Ok(GateQuery {
        metric,
        target,
        strict,
    })
}

fn verdict_response(v: GateVerdict, strict: bool) -> (StatusCode, Json<GateVerdict>) {
    let status = if strict && v.verdict != Verdict::Pass {
        StatusCode::PRECONDITION_FAILED
    } else {
        StatusCode::OK
    };
    (status, Json(v))
}

async fn certificate_verdict(
    st: &AppState,
    id: &str,
    metric: &str,
    target: Target,
) -> Result<GateVerdict, ApiError> {
    let body = st.inner.store.certificate(id).await?;
    let cert: Value = serde_json::from_str(&body)
        .map_err(|e| ApiError::Internal(format!("stored certificate {id} is not JSON: {e}")))?;
    Ok(gate::evaluate(&cert, metric, target))
}

async fn job_verdict(
    st: &AppState,
    job_id: &str,
    metric: &str,
    target: Target,
) -> Result<GateVerdict, ApiError> {
    let job = st.inner.store.job(job_id).await?;
    let mut v = match (&job.status, &job.certificate_id) {
        (JobStatus::Succeeded, Some(cid)) => certificate_verdict(st, cid, metric, target).await?,
        _ => gate::not_finished(
            metric,
            target,
            &job.id,
            job.status.as_str(),
            job.error.as_deref(),
        ),
    };
    v.job_id = Some(job.id.clone());
    v.job_status = Some(job.status.as_str().to_string());
    Ok(v)
}

async fn certificate_gate(
    State(st): State<AppState>,
    Path(id): Path<String>,
    p: Params,
) -> Result<(StatusCode, Json<GateVerdict>), ApiError> {
    let q = gate_query(p)?;
    let v = certificate_verdict(&st, &id, &q.metric, q.target).await?;
    Ok(verdict_response(v, q.strict))
}

async fn job_gate(
    State(st): State<AppState>,
    Path(id): Path<String>,
    p: Params,
) -> Result<(StatusCode, Json<GateVerdict>), ApiError> {
    let q = gate_query(p)?;
    let v = job_verdict(&st, &id, &q.metric, q.target).await?;
    Ok(verdict_response(v, q.strict))
}

/// The body Flagger posts to a webhook (its metadata values are always strings; other
/// top-level fields, such as `checksum`, are ignored).
#[derive(Debug, serde::Deserialize)]
struct FlaggerHook {
    name: Option<String>,
    namespace: Option<String>,
    phase: Option<String>,
    metadata: std::collections::BTreeMap<String, String>,
}

/// Flagger's webhook: `{"name", "namespace", "phase", "metadata": {"certificate_id" |
/// "job_id", "metric", "max" | "min"}}`; 200 lets the rollout proceed, 412 halts it.
async fn flagger(
    State(st): State<AppState>,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<GateVerdict>), ApiError> {
    let hook: FlaggerHook = serde_json::from_slice(&body).map_err(|e| {
        ApiError::BadRequest(format!(
            "the webhook body is not a Flagger webhook ({{\"name\", \"namespace\", \"phase\", \"metadata\": {{string: string}}}}): {e}"
        ))
    })?;
    tracing::info!(canary = ?hook.name, namespace = ?hook.namespace, phase = ?hook.phase, "flagger webhook");
    let field = |k: &str| hook.metadata.get(k).cloned();
    let metric = field("metric")
        .ok_or_else(|| ApiError::BadRequest("metadata.metric is required".into()))?;
    let target = Target::parse_query(field("max").as_deref(), field("min").as_deref())
        .map_err(|e| ApiError::BadRequest(format!("metadata: {e}")))?;
    let v = match (field("certificate_id"), field("job_id")) {
        (Some(c), None) => certificate_verdict(&st, &c, &metric, target).await,
        (None, Some(j)) => job_verdict(&st, &j, &metric, target).await,
        _ => Err(ApiError::BadRequest(
            "metadata needs exactly one of certificate_id and job_id".into(),
        )),
    };
    // An unknown certificate must halt the rollout, not error it out ambiguously.
    let v = match v {
        Err(ApiError::NotFound(detail)) => GateVerdict::inconclusive(&metric, target, detail),
        other => other?,
    };
    Ok(verdict_response(v, true))
}
