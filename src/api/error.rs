//! Errors of the API and their RFC 9457 `application/problem+json` responses. Only this
//! layer knows status codes; internal details are logged, never returned.

use std::borrow::Cow;
use std::path::Path;
use std::sync::RwLock;

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::json;
use thiserror::Error;

use crate::store::StoreError;

/// `Retry-After` (seconds) of a 503 from `/readyz` (draining, or the database unreachable):
/// about one probe interval of a load balancer, so a probe soon after sees the new state.
pub(crate) const RETRY_AFTER_NOT_READY: u64 = 5;
/// `Retry-After` (seconds) of a 503 for a full job queue: a job takes seconds to minutes, so
/// asking again within a second or two would only meet the same full queue.
pub(crate) const RETRY_AFTER_QUEUE_FULL: u64 = 30;
/// `Retry-After` (seconds) of a 503 for a transient database error (busy, lock timeout):
/// such contention clears within moments, so a short wait suffices.
pub(crate) const RETRY_AFTER_DATABASE_BUSY: u64 = 2;
/// `Retry-After` (seconds) of a 503 when the disk is full: space comes back when an
/// operator frees it, so asking again in seconds would only fill the log.
pub(crate) const RETRY_AFTER_STORAGE_FULL: u64 = 60;
/// `Retry-After` (seconds) of a 503 while this server drains and refuses new jobs: long
/// enough for a restart to begin, short enough that a client behind a load balancer soon
/// reaches another instance.
pub(crate) const RETRY_AFTER_DRAINING: u64 = 10;

/// `Retry-After` (seconds) of a 429 to a client at `--max-connections-per-client`: one of
/// its own requests in progress usually ends within moments.
pub(crate) const RETRY_AFTER_CLIENT_BUSY: u64 = 1;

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
    /// The route exists, the method does not (the `Allow` header lists those that do).
    #[error("{0}")]
    MethodNotAllowed(String),
    /// 408: the client stopped sending the body.
    #[error(
        "no part of the upload arrived for {0:?}; the upload was abandoned and nothing was stored"
    )]
    RequestTimeout(std::time::Duration),
    /// 429: the client's address already has this many connections open, the per-client
    /// cap; answered before its request is read.
    #[error(
        "this client address already has as many connections open as this server gives one client ({0}, --max-connections-per-client); send the requests over the open ones (HTTP keep-alive), or wait for one to close"
    )]
    TooManyConnections(usize),
    /// 409: the resource's state forbids the operation.
    #[error("{0}")]
    Conflict(String),
    /// 413: the body is over the limit (bytes).
    #[error("the upload is larger than this server's limit of {0} bytes (--max-upload-bytes)")]
    PayloadTooLarge(u64),
    /// 413: what the body decodes to is over a limit (decoded bytes, line, episodes,
    /// steps); the message names the limit and its value.
    #[error("{0}")]
    ContentTooLarge(String),
    /// 413: the body of a route other than `POST /jobs` is over its small limit (bytes).
    #[error(
        "this route accepts request bodies of at most {0} bytes; only POST /jobs takes uploads"
    )]
    BodyTooLarge(u64),
    /// 408: the whole upload did not arrive within `--upload-timeout` (or a small body within
    /// `--idle-timeout`).
    #[error(
        "the request body did not arrive completely within {0:?}; nothing was stored (a slow or stalled client)"
    )]
    BodyTooSlow(std::time::Duration),
    /// 415.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// 421: the `Host` header names a server this one is not (DNS rebinding).
    #[error("{0}")]
    Misdirected(String),
    /// 422: well-formed but invalid content (rollouts, settings, idempotency reuse).
    #[error("{0}")]
    Unprocessable(String),
    /// 503 with `Retry-After: 60` (`RETRY_AFTER_STORAGE_FULL`): the data directory's or the
    /// database's disk is full (the cause is logged, not returned).
    #[error("the server is out of disk space; retry later")]
    OutOfSpace,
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
    /// 503: the process has no file descriptor left; nothing was stored.
    pub fn out_of_descriptors() -> ApiError {
        ApiError::Unavailable {
            detail: "the server has no file descriptor left (too many open connections or \
                     files); nothing was stored, retry shortly"
                .into(),
            retry_after: RETRY_AFTER_DATABASE_BUSY,
        }
    }

    /// Whether this is the `503` of a full disk (the data directory's or the database's).
    pub fn is_out_of_space(&self) -> bool {
        matches!(self, ApiError::OutOfSpace)
    }

    /// The status code.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::TooManyConnections(_) => StatusCode::TOO_MANY_REQUESTS,
            ApiError::PayloadTooLarge(_)
            | ApiError::ContentTooLarge(_)
            | ApiError::BodyTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::BodyTooSlow(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Misdirected(_) => StatusCode::MISDIRECTED_REQUEST,
            ApiError::Unprocessable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Unavailable { .. } | ApiError::OutOfSpace => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn slug(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad-request",
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::NotFound(_) => "not-found",
            ApiError::MethodNotAllowed(_) => "method-not-allowed",
            ApiError::RequestTimeout(_) => "request-timeout",
            ApiError::Conflict(_) => "conflict",
            ApiError::TooManyConnections(_) => "too-many-connections",
            ApiError::PayloadTooLarge(_) | ApiError::BodyTooLarge(_) => "payload-too-large",
            ApiError::ContentTooLarge(_) => "content-too-large",
            ApiError::BodyTooSlow(_) => "request-timeout",
            ApiError::UnsupportedMediaType(_) => "unsupported-media-type",
            ApiError::Misdirected(_) => "misdirected-request",
            ApiError::Unprocessable(_) => "unprocessable",
            ApiError::Unavailable { .. } | ApiError::OutOfSpace => "unavailable",
            ApiError::Internal(_) => "internal",
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { .. } => ApiError::NotFound(e.to_string()),
            // The store's key is `<caller>:<key>` (submit::idempotency_key); the caller
            // gave only `<key>`, so that is what the answer names.
            StoreError::IdempotencyConflict { key, job_id } => {
                let given = key.split_once(':').map_or(key.as_str(), |(_, k)| k);
                ApiError::Unprocessable(
                    StoreError::IdempotencyConflict {
                        key: given.to_string(),
                        job_id,
                    }
                    .to_string(),
                )
            }
            StoreError::Finished { .. } | StoreError::CorruptJob { .. } => {
                ApiError::Conflict(e.to_string())
            }
            StoreError::Active { .. } | StoreError::UploadDeleted { .. } => {
                ApiError::Conflict(e.to_string())
            }
            StoreError::TooLarge { .. }
            | StoreError::UnaddressablePolicy(_)
            | StoreError::NulInLabel(_)
            | StoreError::UnreadableLabel { .. } => ApiError::Unprocessable(e.to_string()),
            StoreError::QueueFull { .. } => ApiError::Unavailable {
                detail: e.to_string(),
                retry_after: RETRY_AFTER_QUEUE_FULL,
            },
            e if e.is_storage_full() => {
                tracing::error!(error = %e, "out of disk space");
                ApiError::OutOfSpace
            }
            e if e.is_out_of_descriptors() => {
                tracing::error!(error = %e, "out of file descriptors");
                ApiError::out_of_descriptors()
            }
            e if e.is_unwritable() => {
                tracing::error!(error = %e, "the data directory cannot be written");
                ApiError::Unavailable {
                    detail: "the data directory cannot be written (is its volume mounted \
                             read-only, or owned by another user?); nothing was stored, \
                             retry once it is writable"
                        .into(),
                    retry_after: RETRY_AFTER_STORAGE_FULL,
                }
            }
            e if e.is_transient() => ApiError::Unavailable {
                detail: "the database is unavailable or busy; retry shortly".into(),
                retry_after: RETRY_AFTER_DATABASE_BUSY,
            },
            other => ApiError::Internal(other.to_string()),
        }
    }
}

/// The `detail` of a problem answer, kept in the response's extensions so the request log
/// can say why a request was refused without parsing the body.
#[derive(Debug, Clone)]
pub struct Problem(pub String);

/// Directories whose absolute paths never reach a client (the data directories of every
/// API state in this process); see [`redact`].
static PRIVATE_PATHS: RwLock<Vec<String>> = RwLock::new(Vec::new());

/// Register `dir` (as given and canonicalized) as private: [`redact`] replaces it by
/// `<data-dir>` in every text sent to a client.
pub fn register_private_path(dir: &Path) {
    let mut forms = vec![dir.to_path_buf()];
    forms.extend(std::fs::canonicalize(dir));
    forms.extend(std::path::absolute(dir));
    if let Ok(mut list) = PRIVATE_PATHS.write() {
        for f in forms {
            // With the separator: `data/` matches the directory, not the word `data`.
            let f = format!("{}{}", f.display(), std::path::MAIN_SEPARATOR);
            // Not `/` or `./` alone, which ordinary text contains.
            if f.len() > 2 && !list.contains(&f) {
                list.push(f);
            }
        }
        // Longest first: `/a/b/data/` before its relative form `data/`.
        list.sort_by_key(|f| std::cmp::Reverse(f.len()));
    }
}

/// `text` with every registered private directory replaced by `<data-dir>/`: messages from
/// lower layers name files (`cannot read /var/lib/riskcert/tmp/….partial`), which a client
/// must not learn. The full message is logged where it is redacted.
pub fn redact(text: &str) -> Cow<'_, str> {
    let mut out = Cow::Borrowed(text);
    if let Ok(list) = PRIVATE_PATHS.read() {
        for p in list.iter() {
            if out.contains(p.as_str()) {
                out = Cow::Owned(out.replace(p.as_str(), "<data-dir>/"));
            }
        }
    }
    match data_dir_paths(&out) {
        Some(masked) => Cow::Owned(masked),
        None => out,
    }
}

/// `text` with every absolute path into a data directory's `uploads/` or `tmp/` cut to
/// `<data-dir>/uploads/…`; `None` when there is none. The registered spelling of this
/// process's data directory is not the only one a stored error can hold: a worker reaching
/// the shared volume by another mount point or symlink, or a row written before the data
/// directory moved (`migrate-store`), named it otherwise (secrets probe).
fn data_dir_paths(text: &str) -> Option<String> {
    const MARKS: [&str; 2] = ["/uploads/", "/tmp/"];
    if !MARKS.iter().any(|m| text.contains(m)) {
        return None;
    }
    let mut out = String::with_capacity(text.len());
    let mut changed = false;
    for (i, word) in text.split(' ').enumerate() {
        if i > 0 {
            out.push(' ');
        }
        // A path starts at the word's first `/`, after nothing but quotes or brackets, and
        // the data directory ends where its last `uploads/` or `tmp/` starts.
        let start = word
            .find('/')
            .filter(|&s| word[..s].chars().all(|c| "`'\"([<".contains(c)));
        let mark = MARKS.iter().filter_map(|m| word.rfind(m)).max();
        match (start, mark) {
            (Some(s), Some(at)) if s <= at => {
                out.push_str(&word[..s]);
                out.push_str("<data-dir>");
                out.push_str(&word[at..]);
                changed = true;
            }
            _ => out.push_str(word),
        }
    }
    changed.then_some(out)
}

/// The problem's `title`: the status's reason phrase as RFC 9110 names it (§15.5.14 and
/// §15.5.21 renamed 413 and 422; the `http` crate keeps the older names).
fn title(status: StatusCode) -> &'static str {
    match status {
        StatusCode::PAYLOAD_TOO_LARGE => "Content Too Large",
        StatusCode::UNPROCESSABLE_ENTITY => "Unprocessable Content",
        s => s.canonical_reason().unwrap_or("error"),
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        // The log copies at most MAX_REASON characters of a detail, without control
        // characters: a detail may quote the client (a 60 kB parameter name with a `%0A`
        // and the data directory's path in it forged whole lines here).
        let logged = |d: &str| super::audit::printable(d, super::audit::MAX_REASON);
        if let ApiError::Internal(detail) = &self {
            tracing::error!(detail = %logged(detail), "internal error");
        }
        let full = self.to_string();
        let detail = redact(&full);
        if matches!(detail, Cow::Owned(_)) {
            tracing::info!(detail = %logged(&full), "a server path was removed from an error answer");
        }
        let body = json!({
            "type": format!("urn:riskcert:problem:{}", self.slug()),
            "title": title(status),
            "status": status.as_u16(),
            "detail": detail,
        });
        let mut resp = (status, body.to_string()).into_response();
        resp.extensions_mut().insert(Problem(detail.into_owned()));
        let h = resp.headers_mut();
        h.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        match &self {
            ApiError::Unavailable { retry_after, .. } => {
                h.insert(header::RETRY_AFTER, HeaderValue::from(*retry_after));
            }
            ApiError::TooManyConnections(_) => {
                h.insert(
                    header::RETRY_AFTER,
                    HeaderValue::from(RETRY_AFTER_CLIENT_BUSY),
                );
                h.insert(header::CONNECTION, HeaderValue::from_static("close"));
            }
            ApiError::OutOfSpace => {
                h.insert(
                    header::RETRY_AFTER,
                    HeaderValue::from(RETRY_AFTER_STORAGE_FULL),
                );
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

#[cfg(test)]
mod tests {
    use super::redact;

    /// A data directory's upload and partial paths are cut to `<data-dir>/…` in any
    /// spelling (another mount point, a moved directory), with what quotes them kept; other
    /// text, URLs and already redacted paths are left as they are.
    #[test]
    fn upload_paths_are_redacted_in_any_spelling() {
        let sha = "9e10cebe981c";
        for (text, shown) in [
            (
                format!(
                    "stored validation upload: cannot read `/mnt/other/riskcert/uploads/{sha}`: gone"
                ),
                format!("stored validation upload: cannot read `<data-dir>/uploads/{sha}`: gone"),
            ),
            (
                "cannot read /tmp/probe/data/tmp/01a2.partial: Too many open files".to_string(),
                "cannot read <data-dir>/tmp/01a2.partial: Too many open files".to_string(),
            ),
            (
                format!("(\"/srv/x/uploads/{sha}\")"),
                format!("(\"<data-dir>/uploads/{sha}\")"),
            ),
        ] {
            assert_eq!(redact(&text), shown);
        }
        for kept in [
            "see https://example.org/tmp/notes",
            "<data-dir>/uploads/abc cannot be read",
            "episode 3, step 2: reward is NaN",
        ] {
            assert_eq!(redact(kept), kept);
        }
    }
}
