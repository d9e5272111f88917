//! Errors of the API and their RFC 9457 `application/problem+json` responses. Only this
//! layer knows status codes; internal details are logged, never returned.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::json;
use thiserror::Error;

use crate::store::StoreError;

/// What a request can fail with; each maps to one status code.
#[derive(Debug, Error)]
pub enum ApiError {
    /// 400: the request itself is malformed (query, headers, multipart structure).
    #[error("{0}")]
    BadRequest(String),
    /// 401: no or unknown bearer token.
    #[error("a valid bearer token is required (Authorization: Bearer <token>)")]
    Unauthorized,
    /// 403: the token may not do this.
    #[error("{0}")]
    Forbidden(String),
    /// 404.
    #[error("{0}")]
    NotFound(String),
    /// 408: the client stopped sending the body.
    #[error(
        "no part of the upload arrived for {0:?}; the upload was abandoned and nothing was stored"
    )]
    RequestTimeout(std::time::Duration),
    /// 409: the resource's state forbids the operation.
    #[error("{0}")]
    Conflict(String),
    /// 413: the body is over the limit (bytes).
    #[error("the upload is larger than this server's limit of {0} bytes (--max-upload-bytes)")]
    PayloadTooLarge(u64),
    /// 415.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// 422: well-formed but invalid content (rollouts, settings, idempotency reuse).
    #[error("{0}")]
    Unprocessable(String),
    /// 503 with `Retry-After`.
    #[error("{detail}")]
    Unavailable {
        /// Why.
        detail: String,
        /// Seconds to wait.
        retry_after: u64,
    },
    /// 500: logged in full, answered generically.
    #[error("internal error")]
    Internal(String),
}

impl ApiError {
    /// The status code.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unprocessable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Unavailable { .. } => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn slug(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad-request",
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::NotFound(_) => "not-found",
            ApiError::RequestTimeout(_) => "request-timeout",
            ApiError::Conflict(_) => "conflict",
            ApiError::PayloadTooLarge(_) => "payload-too-large",
            ApiError::UnsupportedMediaType(_) => "unsupported-media-type",
            ApiError::Unprocessable(_) => "unprocessable",
            ApiError::Unavailable { .. } => "unavailable",
            ApiError::Internal(_) => "internal",
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { .. } => ApiError::NotFound(e.to_string()),
            StoreError::IdempotencyConflict { .. } => ApiError::Unprocessable(e.to_string()),
            StoreError::Finished { .. } => ApiError::Conflict(e.to_string()),
            StoreError::Active { .. } | StoreError::UploadDeleted { .. } => {
                ApiError::Conflict(e.to_string())
            }
            StoreError::TooLarge { .. } => ApiError::Unprocessable(e.to_string()),
            StoreError::QueueFull { .. } => ApiError::Unavailable {
                detail: e.to_string(),
                retry_after: 30,
            },
            e if e.is_transient() => ApiError::Unavailable {
                detail: "the database is busy; retry shortly".into(),
                retry_after: 2,
            },
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        if let ApiError::Internal(detail) = &self {
            tracing::error!(%detail, "internal error");
        }
        let body = json!({
            "type": format!("urn:riskcert:problem:{}", self.slug()),
            "title": status.canonical_reason().unwrap_or("error"),
            "status": status.as_u16(),
            "detail": self.to_string(),
        });
        let mut resp = (status, body.to_string()).into_response();
        let h = resp.headers_mut();
        h.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        match &self {
            ApiError::Unavailable { retry_after, .. } => {
                h.insert(header::RETRY_AFTER, HeaderValue::from(*retry_after));
            }
            ApiError::Unauthorized => {
                h.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"riskcert\""),
                );
            }
            _ => {}
        }
        resp
    }
}
