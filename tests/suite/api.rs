//! The router in-process (`tower::ServiceExt::oneshot`, as in axum's examples): answers that
//! are awkward to provoke through a real server — a database that went away, unknown routes
//! and parameters — are problem+json with the right status.

use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body_util::BodyExt;
use riskcert::api::{self, ApiConfig};
use riskcert::jobs::{Pool, PoolConfig};
use riskcert::store::Store;
use tower::ServiceExt;

async fn app(name: &str) -> (axum::Router, Store, Pool) {
    let store = Store::open(&crate::support::server::temp_dir(name), None)
        .await
        .unwrap();
    let (pool, state) = riskcert::cli::serve::wire(
        &store,
        PoolConfig::new(1, 1, Duration::from_secs(30)),
        ApiConfig {
            max_upload_bytes: 1 << 20,
            max_queued: 10,
            upload_idle_timeout: Duration::from_secs(60),
            tokens: vec![],
            ..ApiConfig::default()
        },
    );
    (api::router(state), store, pool)
}

/// A GET request as an HTTP/1.1 client sends it: with a `Host` (the router refuses a
/// request without one, RFC 9112 §3.2).
fn with_host(req: axum::http::request::Builder) -> Request<Body> {
    req.header("host", "localhost").body(Body::empty()).unwrap()
}

async fn call(
    app: &axum::Router,
    uri: &str,
) -> (StatusCode, String, Option<String>, serde_json::Value) {
    let resp = app
        .clone()
        .oneshot(with_host(Request::get(uri)))
        .await
        .unwrap();
    let status = resp.status();
    let ct = resp
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let retry = resp
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_string());
    let body = resp.into_body().collect().await.unwrap().to_bytes();
    (
        status,
        ct,
        retry,
        serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null),
    )
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// `/readyz` is 503 naming the uploads while the data directory's `uploads/` is not a
/// directory (a lost volume mount: every `POST /jobs` would fail), and 200 again once it is.
#[test]
fn readyz_is_503_while_uploads_cannot_be_stored() {
    rt().block_on(async {
        let dir = crate::support::server::temp_dir("readyz-uploads");
        let store = Store::open(&dir, None).await.unwrap();
        let (pool, state) = riskcert::cli::serve::wire(
            &store,
            PoolConfig::new(1, 1, Duration::from_secs(30)),
            ApiConfig::default(),
        );
        let app = api::router(state);
        assert_eq!(call(&app, "/readyz").await.0, StatusCode::OK);
        let (uploads, aside) = (dir.join("uploads"), dir.join("uploads.aside"));
        std::fs::rename(&uploads, &aside).unwrap();
        std::fs::write(&uploads, b"not a directory").unwrap();
        let (status, _, retry, body) = call(&app, "/readyz").await;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "{body}");
        assert!(retry.is_some());
        assert!(
            body["detail"].as_str().unwrap().contains("uploads"),
            "{body}"
        );
        std::fs::remove_file(&uploads).unwrap();
        std::fs::rename(&aside, &uploads).unwrap();
        assert_eq!(call(&app, "/readyz").await.0, StatusCode::OK);
        pool.shutdown().await;
    });
}

/// `/readyz` is 503 with Retry-After once the database cannot be reached; `/livez` stays 200.
#[test]
fn readyz_is_503_when_the_database_is_gone() {
    rt().block_on(async {
        let (app, store, pool) = app("readyz").await;
        assert_eq!(call(&app, "/readyz").await.0, StatusCode::OK);
        pool.shutdown().await;
        store.close().await;
        let (status, ct, retry, body) = call(&app, "/readyz").await;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(ct, "application/problem+json");
        assert!(retry.is_some());
        assert_eq!(body["status"], 503);
        assert!(
            body["detail"].as_str().unwrap().contains("database"),
            "{body}"
        );
        assert_eq!(call(&app, "/livez").await.0, StatusCode::OK);
    });
}

/// Unknown routes, unknown, malformed or repeated query parameters and unknown ids answer
/// 404/400 problem documents that say what was wrong.
#[test]
fn unknown_routes_and_parameters() {
    rt().block_on(async {
        let (app, _store, pool) = app("unknown").await;
        let (status, ct, _, body) = call(&app, "/nothing/here").await;
        assert_eq!(
            (status, ct.as_str()),
            (StatusCode::NOT_FOUND, "application/problem+json")
        );
        assert!(body["detail"].as_str().unwrap().contains("/nothing/here"));
        let (status, _, _, body) = call(&app, "/jobs?limt=5").await;
        assert_eq!(status, StatusCode::BAD_REQUEST);
        assert!(body["detail"].as_str().unwrap().contains("limt"), "{body}");
        let (status, _, _, body) = call(&app, "/jobs?limit=0").await;
        assert_eq!(status, StatusCode::BAD_REQUEST);
        assert!(body["detail"].as_str().unwrap().contains("limit"), "{body}");
        // A parameter given twice is a 400 on every route, not "the last one wins".
        for (uri, key) in [
            ("/jobs?status=succeeded&status=failed", "status"),
            ("/jobs?limit=abc&limit=1", "limit"),
            ("/certificates?env_id=a&env_id=b", "env_id"),
        ] {
            let (status, _, _, body) = call(&app, uri).await;
            assert_eq!(status, StatusCode::BAD_REQUEST, "{uri}: {body}");
            let detail = body["detail"].as_str().unwrap();
            assert!(
                detail.contains(&format!("`{key}` is given more than once")),
                "{uri}: {detail}"
            );
        }
        // A value or name that is not UTF-8 once decoded is said to be so, not read as U+FFFD;
        // valid escapes (an encoded `é`, `+` for a space) still read as themselves.
        for (uri, said) in [
            (
                "/jobs?status=%ff",
                "query parameter `status`: its value is not UTF-8",
            ),
            ("/jobs?st%C3atus=1", "name (`st%C3atus`) is not UTF-8"),
            (
                "/certificates?env_id=caf%C3%A9+%ff",
                "`env_id`: its value is not UTF-8",
            ),
            // A NUL, which PostgreSQL keeps in no text (a 500 there), in a filter or a path.
            (
                "/certificates?policy_id=a%00b",
                "`policy_id`: its value is not UTF-8 without NUL",
            ),
            ("/jobs/a%00b", "NUL character (%00)"),
            (
                "/certificates/x%00/gate?metric=value_risk.bound&max=1",
                "NUL character",
            ),
        ] {
            let (status, _, _, body) = call(&app, uri).await;
            assert_eq!(status, StatusCode::BAD_REQUEST, "{uri}: {body}");
            let detail = body["detail"].as_str().unwrap();
            assert!(detail.contains(said), "{uri}: {detail}");
        }
        let (status, _, _, body) = call(&app, "/certificates?env_id=caf%C3%A9+x%25ff").await;
        assert_eq!(status, StatusCode::OK, "{body}");
        let (status, _, _, _) = call(&app, "/certificates/01a2-none").await;
        assert_eq!(status, StatusCode::NOT_FOUND);
        let (status, _, _, body) = call(
            &app,
            "/certificates/x/gate?metric=value_risk.bound&max=1&min=0",
        )
        .await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
        pool.shutdown().await;
    });
}

/// `/` and `/ui` redirect to the dashboard; the dashboard's pages and assets are served without a
/// token (on a server that has tokens), with their media types; an unknown asset is a
/// problem+json 404; and every script parses (`node --check`, skipped where Node.js is
/// absent).
#[test]
fn dashboard_pages_and_scripts() {
    rt().block_on(async {
        let store = Store::open(&crate::support::server::temp_dir("dashboard"), None)
            .await
            .unwrap();
        let (pool, state) = riskcert::cli::serve::wire(
            &store,
            PoolConfig::new(1, 1, Duration::from_secs(30)),
            ApiConfig {
                tokens: vec![api::Token {
                    secret: "s3cret-s3cret-s3cret".into(),
                    scope: api::Scope::Read,
                }],
                ..ApiConfig::default()
            },
        );
        let app = api::router(state);
        let get = |uri: &str| {
            let app = app.clone();
            let uri = uri.to_string();
            async move {
                let resp = app
                    .oneshot(with_host(Request::get(uri.as_str())))
                    .await
                    .unwrap();
                let status = resp.status();
                let header = |k: &str| {
                    resp.headers()
                        .get(k)
                        .map(|v| v.to_str().unwrap().to_string())
                        .unwrap_or_default()
                };
                let (ct, loc) = (header("content-type"), header("location"));
                let body = resp
                    .into_body()
                    .collect()
                    .await
                    .unwrap()
                    .to_bytes()
                    .to_vec();
                (status, ct, loc, body)
            }
        };
        for home in ["/", "/ui"] {
            let (status, _, loc, _) = get(home).await;
            assert_eq!(
                (status, loc.as_str()),
                (StatusCode::SEE_OTHER, "/ui/"),
                "{home}"
            );
        }
        // Every page answers the shell; so does, as a 404 and still without a token, an
        // address the dashboard does not have (a typo, an old link), so that the reader sees
        // "no dashboard page" and a link to the jobs rather than a problem document (the
        // browser test reads it).
        let pages = [
            "/ui/",
            "/ui/jobs",
            "/ui/certificates",
            "/ui/certificates/abc",
            "/ui/policies",
            "/ui/policies/p%2F1",
            "/ui/compare",
        ];
        let misses = ["/ui/nope", "/ui/certificates/a/b"];
        let expected = pages
            .iter()
            .map(|p| (*p, StatusCode::OK))
            .chain(misses.iter().map(|p| (*p, StatusCode::NOT_FOUND)));
        for (page, want) in expected {
            let (status, ct, _, body) = get(page).await;
            assert_eq!(status, want, "{page}");
            assert!(ct.starts_with("text/html"), "{page}: {ct}");
            assert!(
                String::from_utf8(body)
                    .unwrap()
                    .contains("/ui/assets/app.js")
            );
        }
        // Anything else unknown still needs the token, and a missing asset is no page.
        assert_eq!(get("/nope").await.0, StatusCode::UNAUTHORIZED);
        // The data still needs the token.
        assert_eq!(get("/jobs").await.0, StatusCode::UNAUTHORIZED);
        assert_eq!(get("/policies").await.0, StatusCode::UNAUTHORIZED);
        let (status, ct, _, _) = get("/ui/assets/nope.js").await;
        assert_eq!(
            (status, ct.as_str()),
            (StatusCode::NOT_FOUND, "application/problem+json")
        );
        let dir = crate::support::server::temp_dir("dashboard-js");
        for name in [
            "app.js",
            "charts.js",
            "jobs.js",
            "certificate.js",
            "policies.js",
            "compare.js",
            "uPlot.iife.min.js",
        ] {
            let (status, ct, _, body) = get(&format!("/ui/assets/{name}")).await;
            assert_eq!(status, StatusCode::OK, "{name}");
            assert_eq!(ct, "text/javascript; charset=utf-8", "{name}");
            let path = dir.join(name);
            std::fs::write(&path, body).unwrap();
            match std::process::Command::new("node")
                .arg("--check")
                .arg(&path)
                .output()
            {
                Ok(o) => assert!(
                    o.status.success(),
                    "{name}: {}",
                    String::from_utf8_lossy(&o.stderr)
                ),
                Err(e) => {
                    eprintln!("skipped the script check: node is not available ({e})");
                    break;
                }
            }
        }
        let (status, ct, _, _) = get("/ui/assets/app.css").await;
        assert_eq!(
            (status, ct.as_str()),
            (StatusCode::OK, "text/css; charset=utf-8")
        );
        pool.shutdown().await;
    });
}

/// F18: an error answer never names the server's data directory: a lower layer's message
/// with a path in it (`cannot read /…/tmp/x.partial`) reaches the client with `<data-dir>/`.
#[test]
fn error_details_have_no_server_paths() {
    use axum::response::IntoResponse;
    rt().block_on(async {
        let (_app, store, pool) = app("redact").await;
        let dir = std::fs::canonicalize(store.data_dir()).unwrap();
        let leak = format!(
            "validation rollouts: cannot read `{}/tmp/x.partial`: gone",
            dir.display()
        );
        let resp = api::ApiError::Unprocessable(leak).into_response();
        let body = resp.into_body().collect().await.unwrap().to_bytes();
        let text = String::from_utf8_lossy(&body);
        assert!(!text.contains(&dir.display().to_string()), "{text}");
        assert!(text.contains("`<data-dir>/tmp/x.partial`"), "{text}");
        pool.shutdown().await;
    });
}
