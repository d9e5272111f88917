//! Bounds on request bodies, per route: only `POST /jobs` streams large bodies (its size
//! budget is the submit handler's, `--max-upload-bytes`); every other route accepts at most
//! [`SMALL_BODY_LIMIT`] bytes. Every body has a wall-clock deadline — `--upload-timeout`
//! for uploads, `--idle-timeout` for small bodies — so a client trickling bytes cannot pin
//! a connection and a handler forever. Over the size: 413; past the deadline: 408, both
//! problem+json, decided while reading (nothing larger than the limit is buffered).

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{MatchedPath, Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use http_body::{Frame, SizeHint};

use super::security::HostPolicy;
use super::{ApiError, AppState};

/// Largest body of every route but `POST /jobs` (the Flagger webhook, gates, cancels).
pub const SMALL_BODY_LIMIT: u64 = 64 << 10;

/// HTTP-level limits and checks of the API (beyond the upload settings of
/// [`ApiConfig`](super::ApiConfig)).
#[derive(Debug, Clone)]
pub struct HttpPolicy {
    /// `Host` and `Origin` checks.
    pub hosts: HostPolicy,
    /// Longest time for the whole body of `POST /jobs` (`--upload-timeout`).
    pub upload_timeout: Duration,
    /// Longest time for the body of any other route (`--idle-timeout`).
    pub body_timeout: Duration,
}

impl Default for HttpPolicy {
    fn default() -> Self {
        HttpPolicy {
            hosts: HostPolicy::default(),
            upload_timeout: Duration::from_secs(3600),
            body_timeout: Duration::from_secs(60),
        }
    }
}

/// Whether `(method, route)` is the one upload route.
fn is_upload(method: &Method, route: Option<&str>) -> bool {
    *method == Method::POST && route == Some("/jobs")
}

const OK: u8 = 0;
const TOO_SLOW: u8 = 1;
const TOO_LARGE: u8 = 2;

/// Middleware: give every request body its limit and deadline; an answer produced after the
/// body tripped either is replaced by the 413/408 that says why.
pub async fn bodies(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let policy = &st.inner.config.http;
    let route = req.extensions().get::<MatchedPath>().map(|m| m.as_str());
    let upload = is_upload(req.method(), route);
    let (limit, deadline) = if upload {
        (None, policy.upload_timeout)
    } else {
        (Some(SMALL_BODY_LIMIT), policy.body_timeout)
    };
    if let Some(limit) = limit
        && let Some(len) = req
            .headers()
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<u64>().ok())
        && len > limit
    {
        return ApiError::BodyTooLarge(limit).into_response();
    }
    if http_body::Body::is_end_stream(req.body()) {
        return next.run(req).await;
    }
    let tripped = Arc::new(AtomicU8::new(OK));
    let (parts, body) = req.into_parts();
    let body = Body::new(Bounded {
        inner: body,
        deadline: Box::pin(tokio::time::sleep(deadline)),
        limit,
        seen: 0,
        tripped: tripped.clone(),
    });
    let resp = next.run(Request::from_parts(parts, body)).await;
    match tripped.load(Ordering::SeqCst) {
        TOO_SLOW => ApiError::BodyTooSlow(deadline).into_response(),
        TOO_LARGE => ApiError::BodyTooLarge(SMALL_BODY_LIMIT).into_response(),
        _ => resp,
    }
}

/// Why a [`Bounded`] body stopped.
#[derive(Debug, thiserror::Error)]
enum Tripped {
    #[error("the request body did not arrive within its deadline")]
    Slow,
    #[error("the request body is over {0} bytes")]
    Large(u64),
}

/// A body that fails once its deadline passes or more than `limit` bytes arrived, and
/// records which in `tripped` for [`bodies`].
struct Bounded {
    inner: Body,
    deadline: Pin<Box<tokio::time::Sleep>>,
    limit: Option<u64>,
    seen: u64,
    tripped: Arc<AtomicU8>,
}

impl http_body::Body for Bounded {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        if self.deadline.as_mut().poll(cx).is_ready() {
            self.tripped.store(TOO_SLOW, Ordering::SeqCst);
            return Poll::Ready(Some(Err(axum::Error::new(Tripped::Slow))));
        }
        let frame = match Pin::new(&mut self.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(f))) => f,
            other => return other,
        };
        if let Some(data) = frame.data_ref() {
            self.seen += data.len() as u64;
            if let Some(limit) = self.limit
                && self.seen > limit
            {
                self.tripped.store(TOO_LARGE, Ordering::SeqCst);
                return Poll::Ready(Some(Err(axum::Error::new(Tripped::Large(limit)))));
            }
        }
        Poll::Ready(Some(Ok(frame)))
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}
