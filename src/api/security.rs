//! Who may ask what, before any handler runs: bearer tokens (scheme matched
//! case-insensitively, secrets compared in constant time, a short non-secret id for logs and
//! idempotency scopes), the `Host` check against DNS rebinding, the `Origin` check against
//! cross-site requests, the optional `/metrics` token (scope `metrics`), and the headers every HTML answer
//! carries (Content-Security-Policy, X-Frame-Options, nosniff).

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, Version, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

use super::{ApiError, AppState, PUBLIC, Scope, Token};

/// Who sent a request, as far as the logs may say: the id of the token it presented (never
/// the secret), or `None` when the server has no tokens or the route is public. Set on the
/// response by [`auth`].
#[derive(Debug, Clone)]
pub struct Caller(pub Option<String>);

impl Token {
    /// A short, stable, non-secret name for this token: the first 12 hex digits of the
    /// SHA-256 of its secret (48 bits: enough to tell an operator's tokens apart, far too
    /// few to help guess a 16-character secret). Used in logs and to scope idempotency keys.
    pub fn id(&self) -> String {
        token_id(&self.secret)
    }
}

/// See [`Token::id`].
pub fn token_id(secret: &str) -> String {
    let digest = Sha256::digest(secret.as_bytes());
    crate::ingest::hex(&digest[..6])
}

/// Compare secrets in time independent of where they differ (the length may leak).
fn same_secret(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

/// The credentials of `Authorization: Bearer <token>`; the scheme is case-insensitive
/// (RFC 9110 §11.1), surrounding blanks are ignored.
pub fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?.trim();
    let (scheme, rest) = v.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| rest.trim())
        .filter(|t| !t.is_empty())
}

fn matched_route(req: &Request) -> Option<String> {
    req.extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
}

/// Bearer-token auth. Public routes answer without a token, except `/metrics` when a
/// `metrics`-scoped token is configured (then it, or any other token, is required). Write
/// routes need a write token; a metrics token opens nothing else (403 there, saying so). The request (for the handlers) and the response (for the log) carry a [`Caller`]
/// naming the token.
pub async fn auth(State(st): State<AppState>, mut req: Request, next: Next) -> Response {
    match check_token(&st, &req) {
        Ok(caller) => {
            req.extensions_mut().insert(caller.clone());
            let mut resp = next.run(req).await;
            resp.extensions_mut().insert(caller);
            resp
        }
        Err((e, caller)) => {
            let mut resp = e.into_response();
            resp.extensions_mut().insert(caller);
            resp
        }
    }
}

/// The caller a request's token names, or the refusal with the caller known so far (a
/// recognised read token refused a write is logged under its id, an unknown one as `-`).
fn check_token(st: &AppState, req: &Request) -> Result<Caller, (ApiError, Caller)> {
    let tokens = &st.inner.config.tokens;
    let route = matched_route(req);
    let unknown = || (ApiError::Unauthorized, Caller(None));
    let found = || {
        bearer(req.headers())
            .and_then(|p| tokens.iter().find(|t| same_secret(&t.secret, p)))
            .ok_or_else(unknown)
    };
    if route.as_deref() == Some("/metrics") && tokens.iter().any(|t| t.scope == Scope::Metrics) {
        return found().map(|t| Caller(Some(t.id())));
    }
    let public = match route.as_deref() {
        Some(r) => PUBLIC.contains(&r),
        None => super::ui::is_page_address(req),
    };
    if tokens.is_empty() || public {
        return Ok(Caller(None));
    }
    // A metrics token is no API token: elsewhere it is refused, saying so (a 401 would
    // read as "no token sent"), and logged under its id.
    let token = found().and_then(|t| match t.scope {
        Scope::Metrics => Err((
            ApiError::Forbidden(
                "this token is a metrics token: it opens only GET /metrics; other routes need a read token (a write token to submit or cancel)".into(),
            ),
            Caller(Some(t.id())),
        )),
        _ => Ok(t),
    })?;
    // Every method but GET/HEAD changes state (POST, and DELETE or PUT on routes added
    // later: fail closed), except the webhook, which only reads a verdict.
    let writes = !matches!(*req.method(), Method::GET | Method::HEAD)
        && route.as_deref() != Some("/gate/flagger");
    if writes && token.scope != Scope::Write {
        return Err((
            ApiError::Forbidden(
                "this token is read-only; submitting, cancelling, retrying and deleting jobs need a write token"
                    .into(),
            ),
            Caller(Some(token.id())),
        ));
    }
    Ok(Caller(Some(token.id())))
}

/// What `guard` accepts in `Host` and `Origin`.
#[derive(Debug, Clone, Default)]
pub struct HostPolicy {
    /// Accepted `Host` values (`name:port`, lower case); empty: any. A server bound to a
    /// loopback address accepts `localhost`, `127.0.0.1` and `[::1]` with its port, plus
    /// `--allowed-hosts`.
    pub hosts: Vec<String>,
    /// Origins (`scheme://host[:port]`) that may send state-changing requests besides the
    /// server's own (`--allowed-origins`).
    pub origins: Vec<String>,
}

impl HostPolicy {
    /// The `Host` values of a server bound to a loopback address on `port` (with the bare
    /// names too where the port is HTTP's default, 80).
    pub fn loopback(port: u16) -> Vec<String> {
        let mut v = Vec::new();
        for name in ["localhost", "127.0.0.1", "[::1]"] {
            v.push(format!("{name}:{port}"));
            if port == 80 {
                v.push(name.to_string());
            }
        }
        v
    }
}

/// DNS rebinding and cross-site request checks, before auth:
/// * with a `Host` list, a request whose `Host` is not on it is 421 (a page on
///   `evil.example` that rebinds its name to 127.0.0.1 sends `Host: evil.example:PORT`);
/// * a request other than GET/HEAD/OPTIONS with an `Origin` that is neither the server's
///   own (`http(s)://` + its `Host`) nor on the allow-list is 403 (a cross-site form POST
///   needs no CORS preflight, and the browser would send it).
///
/// Before both, the `Host` header itself (RFC 9112 §3.2): an HTTP/1.1 request without one, a
/// request with more than one, or one that is not a `host[:port]` is 400. A request whose
/// target is in absolute form (`GET http://name:port/path`) is judged by that authority,
/// which RFC 9112 §3.2.2 says replaces the `Host` header.
pub async fn guard(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let checked = request_host(&req).and_then(|host| {
        check_origin(
            &st.inner.config.http.hosts,
            req.method(),
            req.headers(),
            host,
        )
    });
    match checked {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

/// The name the request is addressed to, in [`normal_host`]'s form: the authority of an
/// absolute-form target, else the one `Host` header.
fn request_host(req: &Request) -> Result<Option<String>, ApiError> {
    let host = one_host(req.version(), req.headers())?;
    match req.uri().authority() {
        Some(a) => normal_host(a.as_str()).map(Some).ok_or_else(|| {
            ApiError::BadRequest(format!(
                "the request target's authority `{}` is not a host[:port] (RFC 9112 §3.2.2)",
                printable(a.as_str())
            ))
        }),
        None => Ok(host),
    }
}

/// The request's one `Host`, in [`normal_host`]'s form (`None`: an HTTP/1.0 request without
/// one).
fn one_host(version: Version, headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let hosts: Vec<&HeaderValue> = headers.get_all(header::HOST).iter().collect();
    let h = match hosts[..] {
        [h] => h,
        [] if version < Version::HTTP_11 => return Ok(None),
        [] => {
            return Err(ApiError::BadRequest(
                "the request has no Host header; HTTP/1.1 requires one (RFC 9112 §3.2)".into(),
            ));
        }
        _ => {
            return Err(ApiError::BadRequest(format!(
                "the request has {} Host headers; give one (RFC 9112 §3.2)",
                hosts.len()
            )));
        }
    };
    match h.to_str().ok().and_then(normal_host) {
        Some(v) => Ok(Some(v)),
        None => Err(ApiError::BadRequest(format!(
            "the Host header `{}` is not a host[:port] (RFC 9112 §3.2)",
            printable(&String::from_utf8_lossy(h.as_bytes()))
        ))),
    }
}

/// `host[:port]` (RFC 3986 §3.2.2–3.2.3) in one spelling per address, or `None` when it is
/// not one:
/// * `host` is a reg-name (letters, digits, `-._~`, `%`-escapes, sub-delims), an IPv4 address
///   or `[IPv6]`; it is lower-cased, a reg-name loses one trailing dot (`localhost.` is
///   `localhost`), an IPv6 address is written in its shortest form (`[0:0::1]` is `[::1]`);
/// * `port` is digits naming 0–65535, written without leading zeros; an empty
///   port (`name:`) is no port.
///
/// No spaces, commas, slashes or user info: `a.example, b.example` or `u@a.example` is none.
pub fn normal_host(v: &str) -> Option<String> {
    let v = v.trim().to_ascii_lowercase();
    let (name, port) = if let Some(rest) = v.strip_prefix('[') {
        let (ip, after) = rest.split_once(']')?;
        let ip: std::net::Ipv6Addr = ip.parse().ok()?;
        (
            format!("[{ip}]"),
            after.strip_prefix(':').or(after.is_empty().then_some(""))?,
        )
    } else {
        let (name, port) = v.split_once(':').unwrap_or((&v, ""));
        let reg = |c: char| c.is_ascii_alphanumeric() || "-._~%!$&'()*+;=".contains(c);
        let name = name.strip_suffix('.').unwrap_or(name);
        if name.is_empty() || !name.chars().all(reg) {
            return None;
        }
        (name.to_string(), port)
    };
    if port.is_empty() {
        return Some(name);
    }
    if !port.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let port: u16 = port.parse().ok()?;
    Some(format!("{name}:{port}"))
}

fn check_origin(
    policy: &HostPolicy,
    method: &Method,
    headers: &HeaderMap,
    host: Option<String>,
) -> Result<(), ApiError> {
    if !policy.hosts.is_empty()
        && let Some(h) = &host
        && !policy.hosts.iter().any(|a| a.eq_ignore_ascii_case(h))
    {
        // The accepted names go to the log, not to the client: a rebinding page can read
        // the answer, and the list may hold internal names and addresses (secrets probe).
        tracing::info!(host = %printable(h), accepted = %policy.hosts.join(", "), "request for another Host refused");
        return Err(ApiError::Misdirected(format!(
            "Host `{}` is not a name of this server (the operator adds names with \
             --allowed-hosts; the server's log lists those it accepts)",
            printable(h),
        )));
    }
    let safe = matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS);
    let Some(origin) = headers.get(header::ORIGIN) else {
        return Ok(());
    };
    if safe {
        return Ok(());
    }
    let origin = origin.to_str().unwrap_or("").trim().to_ascii_lowercase();
    // The Origin's host in Host's spelling (`http://LocalHost.:8080` is this server too).
    let origin_host = ["http://", "https://"]
        .iter()
        .find_map(|scheme| origin.strip_prefix(scheme))
        .and_then(normal_host);
    let own = host.is_some() && origin_host == host;
    let listed = policy
        .origins
        .iter()
        .any(|o| o.eq_ignore_ascii_case(&origin));
    if own || listed {
        return Ok(());
    }
    Err(ApiError::Forbidden(format!(
        "cross-site request refused: Origin `{}` is not this server's origin (allow it with --allowed-origins)",
        printable(&origin)
    )))
}

/// At most 100 characters of a header value, for an error message.
fn printable(s: &str) -> String {
    s.chars().filter(|c| !c.is_control()).take(100).collect()
}

/// `X-Content-Type-Options: nosniff` on every answer, and `Cache-Control: no-store` on
/// every answer that sets no caching of its own (jobs, certificates and verdicts are not
/// for a cache to keep or to hand to another client, whatever it makes of
/// `Authorization`); on HTML answers also the [`DASHBOARD_CSP`], `X-Frame-Options: DENY`
/// for browsers without `frame-ancestors`, and `Referrer-Policy: no-referrer`.
pub async fn headers(req: Request, next: Next) -> Response {
    let mut resp = next.run(req).await;
    let h = resp.headers_mut();
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    if !h.contains_key(header::CACHE_CONTROL) {
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    let html = h
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("text/html"));
    if html {
        h.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(DASHBOARD_CSP),
        );
        h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
        h.insert(
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        );
    }
    resp
}

/// The Content-Security-Policy of the dashboard's pages: scripts and styles only from this
/// origin's files (the embedded `/ui/assets/…`; nothing inline, no `eval`), fetches only to
/// this origin, images only from it, no framing, no plugins, no base or form targets.
/// Inline style *attributes* stay blocked; scripts set styles through the CSSOM, which a
/// CSP does not govern.
pub const DASHBOARD_CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
     connect-src 'self'; img-src 'self'; base-uri 'none'; form-action 'none'; \
     frame-ancestors 'none'";

#[cfg(test)]
mod tests {
    use super::*;

    /// The scheme is case-insensitive; other schemes and empty credentials are none.
    #[test]
    fn bearer_scheme_any_case() {
        for (v, want) in [
            ("Bearer abc", Some("abc")),
            ("BEARER abc", Some("abc")),
            ("bEaReR   abc ", Some("abc")),
            ("Basic abc", None),
            ("Bearer ", None),
            ("Bearerabc", None),
        ] {
            let mut h = HeaderMap::new();
            h.insert(header::AUTHORIZATION, HeaderValue::from_str(v).unwrap());
            assert_eq!(bearer(&h), want, "{v:?}");
        }
    }

    /// `normal_host` gives one spelling per address and refuses what is not `host[:port]`.
    #[test]
    fn host_spellings() {
        for (given, want) in [
            ("LocalHost:8080", Some("localhost:8080")),
            ("localhost.:8080", Some("localhost:8080")),
            ("localhost:08080", Some("localhost:8080")),
            ("localhost:", Some("localhost")),
            ("certs.example", Some("certs.example")),
            ("127.0.0.1:80", Some("127.0.0.1:80")),
            ("[0:0::1]:8080", Some("[::1]:8080")),
            ("[::1]", Some("[::1]")),
            ("[::1]8080", None),
            ("[::1", None),
            ("[evil.example]:80", None),
            ("localhost:8080x", None),
            ("localhost:65536", None),
            ("localhost:000008080", Some("localhost:8080")),
            ("localhost:+80", None),
            ("a:b:c", None),
            ("", None),
            (".", None),
            (":8080", None),
            ("u@localhost:8080", None),
            ("a.example, b.example", None),
            ("a.example/x", None),
        ] {
            assert_eq!(normal_host(given).as_deref(), want, "{given:?}");
        }
    }

    /// Host and Origin decisions, one case per rule.
    #[test]
    fn host_and_origin_rules() {
        let p = HostPolicy {
            hosts: HostPolicy::loopback(8080),
            origins: vec!["https://ci.example".into()],
        };
        let req = |host: &str, origin: Option<&str>| {
            let mut h = HeaderMap::new();
            h.insert(header::HOST, HeaderValue::from_str(host).unwrap());
            if let Some(o) = origin {
                h.insert(header::ORIGIN, HeaderValue::from_str(o).unwrap());
            }
            h
        };
        let status = |m: Method, h: HeaderMap| {
            one_host(Version::HTTP_11, &h)
                .and_then(|host| check_origin(&p, &m, &h, host))
                .map_err(|e| e.status())
        };
        assert!(status(Method::GET, req("localhost:8080", None)).is_ok());
        assert!(status(Method::GET, req("[::1]:8080", None)).is_ok());
        assert_eq!(
            status(Method::GET, req("evil.example:8080", None)),
            Err(axum::http::StatusCode::MISDIRECTED_REQUEST)
        );
        assert_eq!(
            status(Method::GET, req("127.0.0.1:9999", None)),
            Err(axum::http::StatusCode::MISDIRECTED_REQUEST)
        );
        let post = |o: &str| status(Method::POST, req("127.0.0.1:8080", Some(o)));
        assert!(post("http://127.0.0.1:8080").is_ok());
        assert!(post("https://ci.example").is_ok());
        assert!(post("http://127.0.0.1:08080").is_ok());
        assert_eq!(
            post("http://127.0.0.1:8080.evil.example"),
            Err(axum::http::StatusCode::FORBIDDEN)
        );
        assert_eq!(
            post("http://evil.example"),
            Err(axum::http::StatusCode::FORBIDDEN)
        );
        assert_eq!(post("null"), Err(axum::http::StatusCode::FORBIDDEN));
        // A cross-site GET is harmless (the browser withholds the answer without CORS).
        assert!(
            status(
                Method::GET,
                req("127.0.0.1:8080", Some("http://evil.example"))
            )
            .is_ok()
        );
    }
}
