//! The HTTP API (axum): routes (one table per resource, below), errors → problem+json,
//! bearer-token auth, request metrics, gates and the dashboard (`ui`). Handlers are thin: the store holds the state, the worker
//! pool runs the fits, `certify::gate` decides verdicts. The connection loop (timeouts,
//! connection cap, bounded shutdown) is `serve`; body limits `limits`; Host/Origin checks,
//! auth and page headers `security`; the audit log `audit`.

mod audit;
mod comparing;
mod error;
mod gates;
mod lifecycle;
mod limits;
mod policies;
mod query;
mod security;
mod serve;
mod submit;
mod ui;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use axum::Json;
use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodFilter, get, on};
use serde_json::{Value, json};

pub use error::{ApiError, redact};
pub use limits::{HttpPolicy, SMALL_BODY_LIMIT};
pub use security::{HostPolicy, normal_host, token_id};
pub use serve::{ConnLimits, serve, serve_worker};
pub use submit::Admission;

use crate::certify::gate::GatePolicies;
use crate::jobs::PoolHandle;
use crate::metrics::{Metrics, StoreGauges};
use crate::store::{Job, JobStatus, Store, StoreError, rfc3339};

/// Declares the route tables: one block per resource, each line `METHOD "path" => handler`
/// (optionally `, layer L` for a layer on that route alone). It emits [`ROUTES`] (every
/// `(METHOD, path)`, which the OpenAPI test compares with `openapi.yaml`) and
/// `route_tables`, which adds the same routes to a router, so each route is written once.
macro_rules! route_tables {
    ($( $(#[doc = $doc:literal])* $resource:ident { $( $method:ident $path:literal => $handler:expr $(, layer $layer:expr)?; )* } )*) => {
        /// Every route the router serves, as `(METHOD, path)` in axum's path syntax, by
        /// resource (the tables in `api/mod.rs`).
        pub const ROUTES: &[(&str, &str)] = &[ $( $( (stringify!($method), $path), )* )* ];

        fn route_tables(router: Router<AppState>) -> Router<AppState> {
            $( $(
                let route = on(MethodFilter::$method, $handler);
                $( let route = route.layer($layer); )?
                let router = router.route($path, route);
            )* )*
            router
        }
    };
}

route_tables! {
    /// Probes and metrics.
    probes {
        GET "/livez" => livez;
        GET "/readyz" => readyz;
        GET "/metrics" => metrics;
    }
    /// Jobs: submit, list, follow, cancel, retry, delete an upload.
    jobs {
        // The one route that streams large bodies (its budget is --max-upload-bytes).
        POST "/jobs" => submit::submit, layer DefaultBodyLimit::disable();
        GET "/jobs" => lifecycle::list_jobs;
        GET "/jobs/{id}" => get_job;
        DELETE "/jobs/{id}" => lifecycle::delete_job;
        POST "/jobs/{id}/cancel" => cancel_job;
        POST "/jobs/{id}/retry" => lifecycle::retry_job;
    }
    /// Certificates and their per-portion rows.
    certificates {
        GET "/certificates" => lifecycle::list_certificates;
        GET "/certificates/{id}" => get_certificate;
        GET "/certificates/{id}/portions" => get_portions;
    }
    /// The policies certificates were made for.
    policies {
        GET "/policies" => policies::list_policies;
    }
    /// Gates: verdicts on a certificate's or a job's statement, Flagger's webhook.
    gates {
        GET "/jobs/{id}/gate" => gates::job_gate;
        GET "/certificates/{id}/gate" => gates::certificate_gate;
        POST "/gate/flagger" => gates::flagger;
    }
    /// The dashboard: `/` redirects to it; its pages and embedded assets.
    dashboard {
        GET "/" => ui::to_dashboard;
        GET "/ui" => ui::to_dashboard;
        GET "/ui/" => ui::page;
        GET "/ui/jobs" => ui::page;
        GET "/ui/certificates" => ui::page;
        GET "/ui/certificates/{id}" => ui::page;
        GET "/ui/policies" => ui::page;
        GET "/ui/policies/{policy_id}" => ui::page;
        GET "/ui/compare" => ui::page;
        GET "/ui/assets/{file}" => ui::asset;
    }
}

/// Routes that answer without a token: probes, scrapes, and the dashboard's static shell and
/// assets (their data requests carry the reader's token).
pub const PUBLIC: &[&str] = &[
    "/",
    "/ui",
    "/livez",
    "/readyz",
    "/metrics",
    "/ui/",
    "/ui/jobs",
    "/ui/certificates",
    "/ui/certificates/{id}",
    "/ui/policies",
    "/ui/policies/{policy_id}",
    "/ui/compare",
    "/ui/assets/{file}",
];

/// What a bearer token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// GET routes and gates.
    Read,
    /// Everything, submissions and cancels included.
    Write,
    /// Only `GET /metrics`. Configuring one makes `/metrics` require a token (this one or
    /// any other); without one `/metrics` is public.
    Metrics,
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
    /// Limits of `POST /jobs` validation and job cost.
    pub admission: Admission,
    /// Body limits and deadlines, Host/Origin checks.
    pub http: HttpPolicy,
}

impl Default for ApiConfig {
    /// The defaults of `riskcert serve`, without tokens.
    fn default() -> Self {
        ApiConfig {
            max_upload_bytes: 1 << 30,
            max_queued: 1000,
            upload_idle_timeout: std::time::Duration::from_secs(60),
            tokens: Vec::new(),
            http: HttpPolicy::default(),
            admission: Admission::default(),
        }
    }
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
    gate_policies: GatePolicies,
}

impl AppState {
    /// Wire the API to its store, worker pool and metrics.
    pub fn new(store: Store, pool: PoolHandle, metrics: Arc<Metrics>, config: ApiConfig) -> Self {
        // Server paths never reach a client (messages of lower layers name files in it).
        error::register_private_path(store.data_dir());
        AppState {
            inner: Arc::new(Inner {
                store,
                pool,
                metrics,
                config,
                draining: AtomicBool::new(false),
                gate_policies: GatePolicies::default(),
            }),
        }
    }

    /// The same state with the operator's named gate policies (`--gate-policies`); call it
    /// before the state is shared (cloned), as `riskcert serve` does right after wiring.
    pub fn with_gate_policies(mut self, policies: GatePolicies) -> Self {
        Arc::get_mut(&mut self.inner)
            .expect("with_gate_policies is called before the state is shared")
            .gate_policies = policies;
        self
    }

    /// The named gate policies (none without `--gate-policies`).
    fn gate_policies(&self) -> &GatePolicies {
        &self.inner.gate_policies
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

/// The router: every entry of [`ROUTES`], body limits, auth, Host/Origin checks, request
/// metrics, the audit log, security headers, tracing, panic catching.
pub fn router(state: AppState) -> Router {
    route_tables(Router::new())
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(
            state.clone(),
            security::auth,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            limits::bodies,
        ))
        // Extractors buffer at most this (POST /jobs lifts it: it streams to disk).
        .layer(DefaultBodyLimit::max(SMALL_BODY_LIMIT as usize))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            security::guard,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        .layer(middleware::from_fn(query::no_nul_in_path))
        .layer(middleware::from_fn(audit::log))
        .layer(middleware::from_fn(security::headers))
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

/// The HTTP surface of a `riskcert worker`: `/livez`, `/readyz` (the database answers, the
/// uploads can be read, not draining) and `/metrics` (this process's fits and the shared
/// queue), nothing else; `/metrics` needs a token as the API's does (when a metrics token
/// is configured).
pub fn worker_router(state: AppState) -> Router {
    Router::new()
        .route("/livez", get(livez))
        .route("/readyz", get(worker_readyz))
        .route("/metrics", get(metrics))
        .fallback(no_route)
        .layer(middleware::from_fn_with_state(
            state.clone(),
            security::auth,
        ))
        .layer(middleware::from_fn(security::headers))
        .with_state(state)
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::MethodNotAllowed(format!(
        "{} is not a method of {} (the Allow header lists those that are)",
        req.method(),
        req.uri().path()
    ))
}

/// An unknown path: a dashboard page address (`GET /ui/…` outside `/ui/assets/`, a typo or
/// an old link) answers 404 with the dashboard's shell, whose script says there is no such
/// page and links to the jobs; anything else a problem document.
async fn not_found(req: Request) -> Response {
    if ui::is_page_address(&req) {
        return (StatusCode::NOT_FOUND, axum::response::Html(ui::SHELL)).into_response();
    }
    no_route(req).await.into_response()
}

/// An unknown path of a worker (which has no dashboard), or of the API outside `/ui/`.
async fn no_route(req: Request) -> ApiError {
    ApiError::NotFound(format!("no route {} {}", req.method(), req.uri().path()))
}

async fn count_requests(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let method = req.method().clone();
    let resp = next.run(req).await;
    st.inner
        .metrics
        .http_request(&route, method.as_str(), resp.status().as_u16());
    resp
}

async fn livez() -> &'static str {
    "ok\n"
}

/// The API's `/readyz`: its uploads must be storable.
async fn readyz(State(st): State<AppState>) -> Result<Json<Value>, ApiError> {
    ready(&st, true).await
}

/// A worker's `/readyz`: as the API's, but its uploads need only be readable.
async fn worker_readyz(State(st): State<AppState>) -> Result<Json<Value>, ApiError> {
    ready(&st, false).await
}

/// Ready unless draining, the database does not answer, or the uploads cannot be stored
/// (`write`) or read.
async fn ready(st: &AppState, write: bool) -> Result<Json<Value>, ApiError> {
    if st.draining() {
        return Err(ApiError::Unavailable {
            detail: "draining: this server is shutting down".into(),
            retry_after: error::RETRY_AFTER_NOT_READY,
        });
    }
    let answered = tokio::time::timeout(STORE_PROBE_TIMEOUT, st.inner.store.ping()).await;
    let why = match answered {
        Ok(Ok(())) => None,
        Ok(Err(e)) => Some(e.to_string()),
        Err(_) => Some(format!("no answer within {STORE_PROBE_TIMEOUT:?}")),
    };
    if let Some(why) = why {
        tracing::error!(error = %why, "database unreachable");
        return Err(ApiError::Unavailable {
            detail: "the database is unreachable".into(),
            retry_after: error::RETRY_AFTER_NOT_READY,
        });
    }
    uploads_usable(st, write).await?;
    Ok(Json(json!({"status": "ready"})))
}

/// 503 unless the data directory's uploads can be stored (`write`) or read.
async fn uploads_usable(st: &AppState, write: bool) -> Result<(), ApiError> {
    st.inner.store.uploads_usable(write).await.map_err(|e| {
        tracing::error!(error = %e, "the uploads directory is unusable");
        ApiError::Unavailable {
            detail: "the data directory's uploads cannot be used (is its volume mounted?)".into(),
            retry_after: error::RETRY_AFTER_NOT_READY,
        }
    })
}

/// How long `/readyz` waits for the database: under a readiness probe's own timeout (1 s
/// by default in Kubernetes), so that an outage is answered with a 503, not timed out.
const STORE_PROBE_TIMEOUT: std::time::Duration = std::time::Duration::from_millis(800);
/// How long `/metrics` waits for the store's job counts before answering without them:
/// well under a scrape's timeout (10 s by default in Prometheus).
const METRICS_STORE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

async fn metrics(State(st): State<AppState>) -> Result<Response, ApiError> {
    let counts = tokio::time::timeout(METRICS_STORE_TIMEOUT, st.inner.store.job_counts()).await;
    let gauges = match counts {
        Ok(Ok(counts)) => Some(StoreGauges {
            jobs: counts.iter().map(|(s, n)| (s.as_str(), *n)).collect(),
            queue_depth: counts
                .iter()
                .find(|c| c.0 == JobStatus::Queued)
                .map_or(0, |c| c.1),
        }),
        Ok(Err(e)) => {
            tracing::warn!(error = %e, "metrics without the store's job counts");
            None
        }
        Err(_) => {
            tracing::warn!(
                "metrics without the store's job counts: no answer within {METRICS_STORE_TIMEOUT:?}"
            );
            None
        }
    };
    let mut resp = st.inner.metrics.render(gauges.as_ref()).into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    Ok(resp)
}

fn time_or_null(ms: Option<i64>) -> Value {
    ms.map_or(Value::Null, |t| Value::String(rfc3339(t)))
}

/// A job's `error`: why it failed, and for a damaged row what of it is corrupt.
pub(super) fn job_error(job: &Job) -> Option<String> {
    let corrupt = job.corrupt.as_ref().map(|what| {
        format!("the stored job row is corrupt ({what}); the job cannot be run: submit its rollouts again")
    });
    match (
        job.error.as_deref().map(|e| redact(e).into_owned()),
        corrupt,
    ) {
        // Failed at its claim for that reason: said once.
        (Some(e), Some(_)) if e.starts_with(crate::store::CORRUPT_ROW) => Some(e),
        (Some(e), Some(c)) => Some(format!("{e}; {c}")),
        (e, c) => e.or(c),
    }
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
        "error": job_error(job),
        "certificate_id": job.certificate_id,
        "input": {
            "sha256": job.validation.sha256,
            "format": job.validation.format,
            "bytes": job.validation.bytes,
            "episodes": job.validation.episodes,
            "steps": job.validation.steps,
            "test_sha256": job.test_sha256,
        },
        "request": match job.corrupt {
            None => json!({"config": job.request.config, "sets": sets, "incumbent": job.request.incumbent}),
            Some(_) => Value::Null,
        },
        "policy_id": job.policy_id,
        "env_id": job.env_id,
    })
}

async fn get_job(
    _: query::NoQuery,
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    Ok(Json(job_json(&st.inner.store.job(&id).await?)))
}

async fn cancel_job(
    _: query::NoQuery,
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let job = st.inner.store.request_cancel(&id).await?;
    st.inner.pool.cancel_local(&id);
    Ok((StatusCode::ACCEPTED, Json(job_json(&job))))
}

/// `e` as an answer; where it is a missing certificate whose id is a job's (the two look
/// alike, and a `202` names the job), a 404 saying so and naming the job's certificate, or
/// the job's state when it has none.
pub(super) async fn unless_a_job(st: &AppState, id: &str, e: StoreError) -> ApiError {
    if !matches!(
        e,
        StoreError::NotFound {
            what: "certificate",
            ..
        }
    ) {
        return e.into();
    }
    match job_instead(st, id).await {
        Some(hint) => ApiError::NotFound(format!("{e}: {hint}")),
        None => e.into(),
    }
}

/// Where `id`, given as a certificate's, is a job's: which certificate that job has, or its
/// state when it has none.
pub(super) async fn job_instead(st: &AppState, id: &str) -> Option<String> {
    let job = st.inner.store.job(id).await.ok()?;
    Some(match &job.certificate_id {
        Some(cid) => format!("{id} is a job's id; its certificate is {cid}"),
        None => format!(
            "{id} is a job's id, and the job ({}) has no certificate (GET /jobs/{id})",
            job.status.as_str()
        ),
    })
}

async fn get_certificate(
    _: query::NoQuery,
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let body = match st.inner.store.certificate(&id).await {
        Ok(body) => body,
        Err(e) => return Err(unless_a_job(&st, &id, e).await),
    };
    let mut resp = body.into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    Ok(resp)
}

async fn get_portions(
    _: query::NoQuery,
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let rows = match st.inner.store.portions(&id).await {
        Ok(rows) => rows,
        Err(e) => return Err(unless_a_job(&st, &id, e).await),
    };
    Ok(Json(json!({"certificate_id": id, "items": rows})))
}
