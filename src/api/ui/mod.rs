//! The dashboard: static pages under `/ui/…`, every byte embedded in the binary (no network
//! access, no file reads). Each page route answers the same HTML shell; `app.js` reads the
//! path, fetches the JSON API (with the bearer token the reader typed, kept in the
//! browser's `sessionStorage`) and renders the page. The scripts and styles are files under
//! `/ui/assets/`, so the Content-Security-Policy allows `'self'` and nothing inline. The
//! charting library is uPlot (MIT), vendored under `vendor/` with its licence (see
//! `README.md` beside this file for its version and digest).

use axum::extract::Path;
use axum::http::{HeaderValue, Method, header};
use axum::response::{Html, IntoResponse, Redirect, Response};

use super::ApiError;

/// The page every `/ui/…` route answers (the script picks what to show from the path).
pub const SHELL: &str = include_str!("index.html");

/// The embedded assets served under `/ui/assets/{file}`: `(file, media type, bytes)`.
pub const ASSETS: &[(&str, &str, &[u8])] = &[
    ("app.css", CSS, include_bytes!("app.css")),
    ("app.js", JS, include_bytes!("app.js")),
    ("charts.js", JS, include_bytes!("charts.js")),
    ("jobs.js", JS, include_bytes!("jobs.js")),
    ("certificate.js", JS, include_bytes!("certificate.js")),
    ("policies.js", JS, include_bytes!("policies.js")),
    ("compare.js", JS, include_bytes!("compare.js")),
    ("uPlot.min.css", CSS, include_bytes!("vendor/uPlot.min.css")),
    (
        "uPlot.iife.min.js",
        JS,
        include_bytes!("vendor/uPlot.iife.min.js"),
    ),
    (
        "uPlot.LICENSE",
        TEXT,
        include_bytes!("vendor/uPlot.LICENSE"),
    ),
    ("favicon.svg", SVG, include_bytes!("favicon.svg")),
];

const CSS: &str = "text/css; charset=utf-8";
const JS: &str = "text/javascript; charset=utf-8";
const TEXT: &str = "text/plain; charset=utf-8";
const SVG: &str = "image/svg+xml";

/// `GET /`: 303 to the jobs page.
pub(super) async fn to_dashboard() -> Redirect {
    Redirect::to("/ui/")
}

/// `GET /ui/…` (every page): the shell (a path parameter is the script's to read).
pub(super) async fn page() -> Html<&'static str> {
    Html(SHELL)
}

/// Whether an unmatched request asks for a dashboard page: `GET` or `HEAD` of a path under
/// `/ui/` but not under `/ui/assets/` (a missing asset is a missing file, not a page). Such a
/// request needs no token, as the pages it stands for need none: it is answered the shell.
pub(super) fn is_page_address(req: &axum::extract::Request) -> bool {
    let path = req.uri().path();
    matches!(*req.method(), Method::GET | Method::HEAD)
        && path.starts_with("/ui/")
        && !path.starts_with("/ui/assets/")
}

/// `GET /ui/assets/{file}`: one embedded asset, or 404.
pub(super) async fn asset(Path(file): Path<String>) -> Result<Response, ApiError> {
    let (_, media, bytes) = ASSETS
        .iter()
        .find(|(name, _, _)| *name == file)
        .ok_or_else(|| ApiError::NotFound(format!("no dashboard asset `{file}`")))?;
    let mut resp = bytes.into_response();
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(media));
    // Assets change with the binary only; revalidating each load keeps an upgrade visible.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    Ok(resp)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shell loads only assets that exist, has no inline script, style or handler (the
    /// CSP would block them), and every asset is referenced by the shell or a script.
    #[test]
    fn shell_references_embedded_assets_only() {
        let mut referenced = Vec::new();
        for part in SHELL.split("/ui/assets/").skip(1) {
            let name = part.split('"').next().unwrap();
            assert!(
                ASSETS.iter().any(|a| a.0 == name),
                "the shell loads `{name}`, which is not embedded"
            );
            referenced.push(name);
        }
        for tag in ["<script>", "<style>", " style=", " onclick=", " onload="] {
            assert!(!SHELL.contains(tag), "inline `{tag}` in the shell");
        }
        for (name, _, _) in ASSETS {
            assert!(
                referenced.contains(name),
                "`{name}` is embedded but the shell does not name it"
            );
        }
    }
}
