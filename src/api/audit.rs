//! The audit log: one `info` line for every refused upload (408/413/415/422/503 and 400),
//! every cancel, retry and upload deletion (done or refused), and every request refused by
//! auth or the Host/Origin checks, with the client's address, the token's id (never its
//! secret), the job id where known and the reason (the problem's `detail`). Every other
//! request gets a `debug` access line. What the client sent (a path, a job id, a reason that
//! quotes a setting) is clipped, so a line stays short however long the request.

use std::net::SocketAddr;

use axum::extract::{ConnectInfo, MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;

use super::error::Problem;
use super::security::Caller;

/// Middleware writing the audit and access lines.
pub async fn log(req: Request, next: Next) -> Response {
    let client = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map_or_else(|| "-".to_string(), |c| c.0.to_string());
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let method = req.method().clone();
    let path = req.uri().path().to_string();
    let started = std::time::Instant::now();
    let resp = next.run(req).await;
    let status = resp.status().as_u16();
    let token = resp
        .extensions()
        .get::<Caller>()
        .and_then(|c| c.0.clone())
        .unwrap_or_else(|| "-".into());
    let reason = resp
        .extensions()
        .get::<Problem>()
        .map(|p| printable(&p.0, MAX_REASON));
    let reason = reason.as_deref();
    let job = job_id(&route, &path).map(|j| printable(j, MAX_JOB_ID));
    let job = job.as_deref();
    let ms = started.elapsed().as_millis() as u64;
    match (method.as_str(), route.as_str(), status) {
        ("POST", "/jobs", 400..) => {
            tracing::info!(%client, %token, status, reason, ms, "upload refused");
        }
        ("POST", "/jobs", _) => {
            // The submit handler logs the job it queued; this line says who sent it.
            tracing::info!(%client, %token, status, ms, location = resp.headers().get("location").and_then(|v| v.to_str().ok()), "upload accepted");
        }
        ("POST", "/jobs/{id}/cancel", 202) => {
            tracing::info!(%client, %token, job, "cancel requested");
        }
        ("POST", "/jobs/{id}/cancel", _) => {
            tracing::info!(%client, %token, job, status, reason, "cancel refused");
        }
        ("POST", "/jobs/{id}/retry", 202) => {
            tracing::info!(%client, %token, job, location = resp.headers().get("location").and_then(|v| v.to_str().ok()), "retry accepted");
        }
        ("POST", "/jobs/{id}/retry", _) => {
            tracing::info!(%client, %token, job, status, reason, "retry refused");
        }
        ("DELETE", "/jobs/{id}", 200) => {
            tracing::info!(%client, %token, job, "upload deletion requested");
        }
        ("DELETE", "/jobs/{id}", _) => {
            tracing::info!(%client, %token, job, status, reason, "upload deletion refused");
        }
        (_, _, 401 | 403 | 421) => {
            tracing::info!(%client, %token, %method, path = %printable(&path, MAX_PATH), status, reason, "request refused");
        }
        (_, _, 408 | 413) => {
            tracing::info!(%client, %token, %method, %route, status, reason, "request body refused");
        }
        _ => {
            tracing::debug!(%client, %token, %method, %route, status, ms, "request");
        }
    }
    resp
}

/// The `{id}` of a job route, for the log.
fn job_id<'a>(route: &str, path: &'a str) -> Option<&'a str> {
    if !route.starts_with("/jobs/{id}") {
        return None;
    }
    path.strip_prefix("/jobs/")?.split('/').next()
}

/// The most characters of a path, a job id and a reason an audit line copies: a job id is
/// 36, the longest reason riskcert writes (a setting's refusal listing its choices) under
/// 1,000; a request that is longer (a 64 KiB path, an unknown setting's 60 kB name) would
/// otherwise put its own size into the log, once per request.
const MAX_PATH: usize = 200;
const MAX_JOB_ID: usize = 64;
pub(super) const MAX_REASON: usize = 1_000;

/// At most `max` characters of `s`, without control characters, with `…` where it was cut:
/// what a log line may copy of a client's text (no forged lines, no line of its size).
pub(super) fn printable(s: &str, max: usize) -> String {
    crate::shown::clipped_chars(s.chars().filter(|c| !c.is_control()), max)
}
