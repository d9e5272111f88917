//! Black-box tests of the HTTP layer against hostile or careless clients (issue 9, review
//! F3, F5, F6, O5, O8): per-route body limits, header and body timeouts, write stalls, the
//! connection cap, a shutdown bounded whatever the clients do, a bounded `method` label, the
//! audit log and per-token idempotency (the security checks are `http_security`). Each runs
//! the real binary on 127.0.0.1 with sizes and times of a few seconds.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::Stdio;
use std::time::{Duration, Instant};

use crate::support::server::{
    Answer, QUICK, Server, TINY, assert_nothing_stored, http, partial_upload, peak_rss_kib,
    read_answer, temp_dir, tiny_rollouts,
};
use crate::support::server::{addr, detail, raw};

/// Send `head` (a request line and headers, ending in the blank line), then `body` from a
/// second thread while this one reads the answer: a server that answers early and closes
/// (413) is read before the reset its unread bytes cause.
fn stream_request(url: &str, head: &str, body: Vec<u8>) -> Answer {
    let mut s = TcpStream::connect(addr(url)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    s.set_write_timeout(Some(Duration::from_secs(30))).unwrap();
    s.write_all(head.as_bytes()).unwrap();
    let mut w = s.try_clone().unwrap();
    let writer = std::thread::spawn(move || {
        for piece in body.chunks(1 << 16) {
            if w.write_all(piece).is_err() {
                return;
            }
        }
    });
    let a = read_answer(&mut s);
    drop(s);
    writer.join().unwrap();
    a
}

/// `n` bytes as one HTTP/1.1 chunked body.
fn chunked(n: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(n + n / 1000 + 16);
    let piece = vec![b' '; 1 << 16];
    let mut left = n;
    while left > 0 {
        let k = left.min(piece.len());
        out.extend_from_slice(format!("{k:x}\r\n").as_bytes());
        out.extend_from_slice(&piece[..k]);
        out.extend_from_slice(b"\r\n");
        left -= k;
    }
    out.extend_from_slice(b"0\r\n\r\n");
    out
}

/// A connection that sent the start of a request's headers and then nothing.
fn stalled(url: &str) -> TcpStream {
    let mut s = TcpStream::connect(addr(url)).unwrap();
    write!(s, "GET /livez HTTP/1.1\r\nHost: {}\r\n", addr(url)).unwrap();
    s.flush().unwrap();
    s
}

/// Read until the server closes `s`; how long that took (panics after `max`).
fn closed_within(s: &mut TcpStream, max: Duration) -> Duration {
    let t = Instant::now();
    s.set_read_timeout(Some(max)).unwrap();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return t.elapsed(),
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                panic!("the server kept the connection open for {max:?}")
            }
            Err(_) => return t.elapsed(),
        }
    }
}

/// F3: a 10 MB body to `POST /gate/flagger` is a 413 problem, declared (Content-Length) or
/// streamed (chunked), and the server's peak RSS grows by far less than the body: nothing
/// past the 64 KiB limit is buffered. A cancel declaring a large body is 413 too.
#[test]
fn small_routes_refuse_large_bodies_without_buffering() {
    let dir = temp_dir("flagger-413");
    let srv = Server::start(&dir, &[]);
    assert_eq!(http(&srv.url, "GET", "/livez", &[], b"").status, 200);
    let before = peak_rss_kib(srv.pid()).unwrap();
    let big = 10 << 20;
    let host = addr(&srv.url);
    let declared = stream_request(
        &srv.url,
        &format!(
            "POST /gate/flagger HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {big}\r\n\r\n"
        ),
        vec![b' '; big],
    );
    assert_eq!(
        declared.status,
        413,
        "{}",
        String::from_utf8_lossy(&declared.body)
    );
    assert_eq!(
        declared.header("content-type"),
        Some("application/problem+json")
    );
    assert!(detail(&declared).contains("65536"), "{}", detail(&declared));
    crate::support::server::check("POST", "/gate/flagger", &declared);
    let streamed = stream_request(
        &srv.url,
        &format!(
            "POST /gate/flagger HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
        ),
        chunked(big),
    );
    assert_eq!(
        streamed.status,
        413,
        "{}",
        String::from_utf8_lossy(&streamed.body)
    );
    crate::support::server::check("POST", "/gate/flagger", &streamed);
    // A cancel declaring a large body is refused before routing to the handler (one that
    // streams it chunked is never read: the handler ignores bodies).
    let cancel = stream_request(
        &srv.url,
        &format!(
            "POST /jobs/x/cancel HTTP/1.1\r\nHost: {host}\r\nContent-Length: {}\r\n\r\n",
            1 << 20
        ),
        vec![b' '; 1 << 20],
    );
    assert_eq!(cancel.status, 413);
    crate::support::server::check("POST", "/jobs/{id}/cancel", &cancel);
    let after = peak_rss_kib(srv.pid()).unwrap();
    assert!(
        after.saturating_sub(before) < 6 * 1024,
        "peak RSS grew from {before} KiB to {after} KiB for a refused 10 MiB body"
    );
    // The webhook itself still works with a small body (unknown job: inconclusive, 412).
    let hook = br#"{"name":"c","namespace":"n","phase":"Progressing","metadata":{"job_id":"none","metric":"value_risk.bound","max":"1"}}"#;
    let a = http(
        &srv.url,
        "POST",
        "/gate/flagger",
        &[("Content-Type", "application/json")],
        hook,
    );
    assert_eq!(a.status, 412, "{}", String::from_utf8_lossy(&a.body));
}

/// F5 (slow bodies): an upload that keeps trickling bytes, each within
/// `--upload-idle-timeout`, is still cut at `--upload-timeout` with 408, and nothing is
/// stored; a small body (the webhook) that never arrives is 408 after `--idle-timeout`.
#[test]
fn slow_bodies_end_at_their_deadline() {
    let dir = temp_dir("slow-body");
    let srv = Server::start(
        &dir,
        &[
            "--upload-timeout",
            "2s",
            "--upload-idle-timeout",
            "60s",
            "--idle-timeout",
            "1s",
        ],
    );
    let body = std::fs::read(crate::support::example_validation()).unwrap();
    let s = partial_upload(&srv.url, &body, 1000);
    let mut w = s.try_clone().unwrap();
    let trickle = std::thread::spawn(move || {
        for b in body[1000..1100].iter() {
            std::thread::sleep(Duration::from_millis(200));
            if w.write_all(&[*b]).is_err() {
                return;
            }
        }
    });
    let t = Instant::now();
    let mut s = s;
    let a = read_answer(&mut s);
    assert_eq!(a.status, 408, "{}", String::from_utf8_lossy(&a.body));
    assert!(t.elapsed() < Duration::from_secs(8), "{:?}", t.elapsed());
    assert!(
        detail(&a).contains("did not arrive completely"),
        "{}",
        detail(&a)
    );
    crate::support::server::check("POST", "/jobs", &a);
    drop(s);
    trickle.join().unwrap();
    assert_nothing_stored(&srv.url, &dir);

    let t = Instant::now();
    let a = raw(
        &srv.url,
        &format!(
            "POST /gate/flagger HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{{",
            addr(&srv.url)
        ),
    );
    assert_eq!(a.status, 408, "{}", String::from_utf8_lossy(&a.body));
    assert!(t.elapsed() < Duration::from_secs(6), "{:?}", t.elapsed());
    crate::support::server::check("POST", "/gate/flagger", &a);
}

/// F5 (headers): a connection that sends part of its headers and stalls is closed after
/// `--header-timeout`, and so is a kept-alive connection that sends no next request.
#[test]
fn stalled_headers_and_idle_keepalive_are_closed() {
    let dir = temp_dir("header-timeout");
    let srv = Server::start(&dir, &["--header-timeout", "1s"]);
    let mut s = stalled(&srv.url);
    let took = closed_within(&mut s, Duration::from_secs(10));
    assert!(took < Duration::from_secs(5), "closed after {took:?}");

    let mut k = TcpStream::connect(addr(&srv.url)).unwrap();
    write!(k, "GET /livez HTTP/1.1\r\nHost: {}\r\n\r\n", addr(&srv.url)).unwrap();
    let mut buf = [0u8; 256];
    let n = k.read(&mut buf).unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));
    let took = closed_within(&mut k, Duration::from_secs(10));
    assert!(
        took < Duration::from_secs(5),
        "idle keep-alive closed after {took:?}"
    );
}

/// F5 (slow readers): a client that pipelines many requests for the dashboard shell and
/// then reads nothing stalls the server's writes; after `--idle-timeout` the server gives
/// the connection up instead of holding it (and a task) for as long as the client likes.
#[test]
fn a_client_that_stops_reading_is_dropped_after_the_idle_timeout() {
    let dir = temp_dir("write-stall");
    let srv = Server::start(&dir, &["--idle-timeout", "1s", "--header-timeout", "60s"]);
    let n = 3000; // about 10 MB of answers: more than the socket buffers hold
    let mut s = TcpStream::connect(addr(&srv.url)).unwrap();
    let req = format!("GET /ui/ HTTP/1.1\r\nHost: {}\r\n\r\n", addr(&srv.url));
    let mut w = s.try_clone().unwrap();
    w.set_write_timeout(Some(Duration::from_secs(20))).unwrap();
    let writer = std::thread::spawn(move || {
        for _ in 0..n {
            if w.write_all(req.as_bytes()).is_err() {
                return;
            }
        }
    });
    // The stimulus: read nothing for three idle timeouts.
    std::thread::sleep(Duration::from_secs(3));
    let t = Instant::now();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut got = Vec::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(k) => got.extend_from_slice(&buf[..k]),
        }
    }
    let answers = got.windows(15).filter(|w| w == b"HTTP/1.1 200 OK").count();
    assert!(
        answers < n,
        "all {n} answers were kept waiting for the client ({answers} read)"
    );
    assert!(t.elapsed() < Duration::from_secs(15), "{:?}", t.elapsed());
    drop(s);
    writer.join().unwrap();
}

/// F5 (cap): with `--max-connections` stalled connections open, a new connection is not
/// served until they time out, and then `/livez` answers: the server never holds more
/// connections than the cap (and never runs out of file descriptors for them).
#[test]
fn connection_cap_then_livez_answers_after_the_stalled_ones_time_out() {
    let dir = temp_dir("max-connections");
    let srv = Server::start(&dir, &["--max-connections", "3", "--header-timeout", "2s"]);
    let held: Vec<TcpStream> = (0..3).map(|_| stalled(&srv.url)).collect();
    let t = Instant::now();
    let a = http(&srv.url, "GET", "/livez", &[], b"");
    let waited = t.elapsed();
    assert_eq!(a.status, 200);
    assert!(
        waited >= Duration::from_secs(1) && waited < Duration::from_secs(10),
        "/livez answered after {waited:?}: the cap did not hold it, or the slots never freed"
    );
    drop(held);
    let m = String::from_utf8(http(&srv.url, "GET", "/metrics", &[], b"").body).unwrap();
    let open: u64 = m
        .lines()
        .find_map(|l| l.strip_prefix("riskcert_http_connections "))
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=3).contains(&open), "{open} connections open");
}

/// Open `stalled_n` connections that stall in their headers, one upload stalled mid-body and
/// one idle kept-alive connection; SIGTERM; the process must exit (status 0) within
/// `--drain` + `--shutdown-grace` + 3 s. Returns the time from SIGTERM to exit.
fn shutdown_with_stalled(name: &str, stalled_n: usize) -> Duration {
    let dir = temp_dir(name);
    let srv = Server::start(
        &dir,
        &[
            "--drain",
            "1s",
            "--shutdown-grace",
            "2s",
            "--header-timeout",
            "120s",
            "--upload-idle-timeout",
            "120s",
            "--max-connections",
            "10000",
        ],
    );
    let mut held: Vec<TcpStream> = (0..stalled_n).map(|_| stalled(&srv.url)).collect();
    let body = std::fs::read(crate::support::example_validation()).unwrap();
    held.push(partial_upload(&srv.url, &body, body.len() / 3));
    let mut k = TcpStream::connect(addr(&srv.url)).unwrap();
    write!(k, "GET /livez HTTP/1.1\r\nHost: {}\r\n\r\n", addr(&srv.url)).unwrap();
    let mut buf = [0u8; 256];
    assert!(k.read(&mut buf).unwrap() > 0);
    held.push(k);
    // Every connection is in: the server counts them (plus this scrape).
    let want = stalled_n as u64 + 3;
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let m = String::from_utf8(http(&srv.url, "GET", "/metrics", &[], b"").body).unwrap();
        let open: u64 = m
            .lines()
            .find_map(|l| l.strip_prefix("riskcert_http_connections "))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        if open >= want {
            break;
        }
        assert!(
            Instant::now() < until,
            "only {open} of {want} connections open"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let t = Instant::now();
    srv.sigterm();
    let status = srv.wait_exit(Duration::from_secs(1 + 2 + 3));
    let took = t.elapsed();
    assert!(status.success(), "{status:?}");
    drop(held);
    took
}

/// F5 (shutdown): 50 connections stalled in their headers, an upload stalled mid-body and
/// an idle keep-alive connection do not keep the process alive past drain + grace.
#[test]
fn sigterm_with_stalled_connections_exits_within_drain_plus_grace() {
    let took = shutdown_with_stalled("stalled-sigterm", 50);
    eprintln!("shutdown with 50 stalled connections: {took:?}");
}

/// The issue note's number: 200 stalled connections, then SIGTERM (`--drain 1s
/// --shutdown-grace 2s`). `cargo test --test suite http_hardening::shutdown_200 -- --ignored --nocapture`
#[test]
#[ignore]
fn shutdown_200_stalled_connections() {
    let took = shutdown_with_stalled("stalled-200", 200);
    println!("shutdown with 200 stalled connections: {took:?} (drain 1s + grace 2s)");
}

/// F6: 300 requests with random methods add no series: every `method` label of
/// `riskcert_http_requests_total` is from the fixed set; each is a problem+json 405.
#[test]
fn random_methods_do_not_grow_the_metrics() {
    let dir = temp_dir("methods");
    let srv = Server::start(&dir, &[]);
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    for _ in 0..300 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let method = format!("X{:012X}", x & 0xffff_ffff_ffff);
        let a = http(&srv.url, &method, "/livez", &[], b"");
        assert_eq!(a.status, 405, "{method}");
    }
    // A 405 is a problem like every other error, with the methods that are allowed.
    let a = http(&srv.url, "PUT", "/jobs", &[], b"");
    assert_eq!(a.status, 405);
    assert_eq!(a.header("content-type"), Some("application/problem+json"));
    assert_eq!(a.json()["type"], "urn:riskcert:problem:method-not-allowed");
    assert!(
        a.header("allow").is_some_and(|m| m.contains("POST")),
        "{:?}",
        a.header("allow")
    );
    let m = String::from_utf8(http(&srv.url, "GET", "/metrics", &[], b"").body).unwrap();
    let series: Vec<&str> = m
        .lines()
        .filter(|l| l.starts_with("riskcert_http_requests_total{"))
        .collect();
    assert!(series.len() <= 4, "{series:#?}");
    for l in &series {
        let method = l
            .split("method=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap();
        assert!(
            riskcert::metrics::METHODS.contains(&method) || method == "OTHER",
            "{l}"
        );
    }
    assert!(
        series
            .iter()
            .any(|l| l.contains("method=\"OTHER\",status=\"405\"} 300")),
        "{series:#?}"
    );
}

/// O5: refused uploads, auth failures, cancels, retries and deletions are logged at info with
/// the client's address, the token's id (never its secret; also for a read token refused a
/// write), the job id and the reason, on lines of bounded length whatever the request's.
#[test]
fn refusals_and_cancels_are_logged_with_client_and_token_id() {
    let dir = temp_dir("audit");
    let log = dir.join("serve.log");
    let secret = "audit-write-token-0123456789";
    let read = "audit-read-token-0123456789";
    let tokens = format!("{secret}:write,{read}:read");
    let srv = Server::spawn(
        &dir.join("data"),
        &["--token", &tokens, "--max-upload-bytes", "64KiB"],
        "info",
        Stdio::from(std::fs::File::create(&log).unwrap()),
    );
    let auth = format!("Bearer {secret}");
    let auth = [
        ("Authorization", auth.as_str()),
        ("Content-Type", "application/x-ndjson"),
    ];
    assert_eq!(http(&srv.url, "GET", "/jobs", &[], b"").status, 401);
    let read_auth = format!("Bearer {read}");
    let read_auth = [
        ("Authorization", read_auth.as_str()),
        ("Content-Type", "application/x-ndjson"),
    ];
    assert_eq!(
        http(
            &srv.url,
            "POST",
            &format!("/jobs?{QUICK}"),
            &read_auth,
            b"{"
        )
        .status,
        403
    );
    let big = vec![b'x'; 100 << 10];
    assert_eq!(
        http(&srv.url, "POST", &format!("/jobs?{QUICK}"), &auth, &big).status,
        413
    );
    assert_eq!(
        http(&srv.url, "POST", &format!("/jobs?{QUICK}"), &auth, b"{").status,
        422
    );
    let a = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}"),
        &auth,
        &tiny_rollouts(5),
    );
    assert_eq!(a.status, 202);
    let id = a.json()["id"].as_str().unwrap().to_string();
    let c = http(
        &srv.url,
        "POST",
        &format!("/jobs/{id}/cancel"),
        &auth[..1],
        b"",
    );
    assert!(c.status == 202 || c.status == 409, "{}", c.status);
    let r = http(
        &srv.url,
        "POST",
        &format!("/jobs/{id}/retry"),
        &auth[..1],
        b"",
    );
    assert!(r.status == 202 || r.status == 409, "{}", r.status);
    let d = http(&srv.url, "DELETE", &format!("/jobs/{id}"), &auth[..1], b"");
    assert!(d.status == 200 || d.status == 409, "{}", d.status);
    // Requests that carry their own bulk: a 30,000-character job id on every write route,
    // and a setting with a 30,000-character name. Each used to be copied whole into its
    // audit line (twice for DELETE and retry: 130 kB of log per request at 65,000).
    let long = "a".repeat(30_000);
    for (method, path) in [
        ("DELETE", format!("/jobs/{long}")),
        ("POST", format!("/jobs/{long}/retry")),
        ("POST", format!("/jobs/{long}/cancel")),
        // A newline in the id forged whole log lines through the old handler's line.
        (
            "DELETE",
            "/jobs/x%0A2026-12-24T00:00:00Z%20INFO%20FORGED".to_string(),
        ),
    ] {
        assert_eq!(http(&srv.url, method, &path, &auth[..1], b"").status, 404);
    }
    let bulky = http(
        &srv.url,
        "POST",
        &format!("/jobs?{QUICK}&{long}=1"),
        &auth,
        &tiny_rollouts(5),
    );
    assert_eq!(bulky.status, 422);
    // Text the server logs outside the audit lines: Flagger's names, and an answer's detail
    // that quoted the data directory's path (logged whole before it is removed from the
    // answer). Both copied the client's text unclipped, newlines and all.
    let name = format!(
        "canary\n2026-12-24T00:00:00Z INFO FORGED-flagger {}",
        "n".repeat(30_000)
    );
    let hook = serde_json::json!({
        "name": name, "namespace": "ns", "phase": "Progressing",
        "metadata": {"certificate_id": "none", "metric": "value_risk.bound", "max": "1"},
    });
    let hooked = http(
        &srv.url,
        "POST",
        "/gate/flagger",
        &[auth[0], ("Content-Type", "application/json")],
        hook.to_string().as_bytes(),
    );
    assert_eq!(
        hooked.status,
        412,
        "{}",
        String::from_utf8_lossy(&hooked.body)
    );
    // A hook of more values than any hook holds is refused while it parses.
    let bulky_hook = format!(
        r#"{{"name": "c", "metadata": {{"certificate_id": "none"}}, "x": [{}]}}"#,
        vec!["0"; 2_000].join(",")
    );
    let refused = http(
        &srv.url,
        "POST",
        "/gate/flagger",
        &[auth[0], ("Content-Type", "application/json")],
        bulky_hook.as_bytes(),
    );
    assert_eq!(refused.status, 400);
    let said = refused.json()["detail"].as_str().unwrap().to_string();
    assert!(said.contains("more than 1024 JSON values"), "{said}");
    let data_dir = dir.join("data").display().to_string();
    let forged = format!("/jobs?{data_dir}/%0A2026-12-24T00:00:00Z%20INFO%20FORGED-detail=1");
    assert_eq!(http(&srv.url, "GET", &forged, &auth[..1], b"").status, 400);
    let token_id = riskcert::api::token_id(secret);
    let until = Instant::now() + Duration::from_secs(10);
    let text = loop {
        let text = std::fs::read_to_string(&log).unwrap();
        let cancelled =
            text.contains("cancel requested client=") || text.contains("cancel refused client=");
        if (cancelled && text.matches("upload deletion refused client=").count() >= 1)
            || Instant::now() > until
        {
            break text;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    drop(srv);
    let lines: Vec<&str> = text.lines().collect();
    let find = |what: &str, status: &str| {
        lines
            .iter()
            .find(|l| l.contains(what) && l.contains(status))
            .unwrap_or_else(|| panic!("no `{what}` line with {status}:\n{text}"))
            .to_string()
    };
    let refused = find("request refused", "status=401");
    assert!(
        refused.contains("INFO") && refused.contains("client=127.0.0.1:"),
        "{refused}"
    );
    // A recognised token refused a write is named by its id.
    let forbidden = find("upload refused", "status=403");
    let read_id = riskcert::api::token_id(read);
    assert!(
        forbidden.contains(&format!("token={read_id}")),
        "{forbidden}"
    );
    let too_big = find("upload refused", "status=413");
    assert!(too_big.contains(&format!("token={token_id}")), "{too_big}");
    assert!(too_big.contains("--max-upload-bytes") && too_big.contains("client=127.0.0.1:"));
    let invalid = find("upload refused", "status=422");
    assert!(invalid.contains("reason="), "{invalid}");
    // The audit line (the store logs its own "cancel requested" line without a client).
    let cancel = lines
        .iter()
        .find(|l| {
            (l.contains("cancel requested") || l.contains("cancel refused"))
                && l.contains("client=")
        })
        .unwrap();
    assert!(
        cancel.contains(&id) && cancel.contains(&token_id),
        "{cancel}"
    );
    // Retries and deletions, done or refused, are audit lines too.
    for what in ["retry", "upload deletion"] {
        let line = lines
            .iter()
            .find(|l| {
                l.contains(&id)
                    && (l.contains(&format!("{what} accepted"))
                        || l.contains(&format!("{what} requested"))
                        || l.contains(&format!("{what} refused")))
            })
            .unwrap_or_else(|| panic!("no `{what}` audit line for {id}:\n{text}"));
        assert!(
            line.contains("client=127.0.0.1:") && line.contains(&format!("token={token_id}")),
            "{line}"
        );
    }
    // The bulky requests were logged, each on a short line.
    assert_eq!(
        lines
            .iter()
            .filter(|l| l.contains("refused client=") && l.contains("status=404"))
            .count(),
        4,
        "{text}"
    );
    assert!(
        lines
            .iter()
            .any(|l| l.contains("upload refused") && l.contains("aaaa…")),
        "{text}"
    );
    for (forged, line) in [
        ("FORGED-flagger", "flagger webhook"),
        ("FORGED-detail", "a server path was removed"),
        ("FORGED\"", "upload deletion refused client="),
    ] {
        let with: Vec<&&str> = lines.iter().filter(|l| l.contains(forged)).collect();
        assert!(
            !with.is_empty() && with.iter().all(|l| l.contains(line)),
            "{forged}: {with:#?}"
        );
    }
    let longest = lines.iter().map(|l| l.len()).max().unwrap();
    assert!(longest < 3_000, "a log line of {longest} bytes");
    assert!(!text.contains(secret), "the log contains the secret");
    assert!(!text.contains(read), "the log contains the read token");
}

/// `again` is a replay of `first`: a `202` with its job and `Idempotent-Replayed: true`.
fn assert_replay(first: &Answer, again: &Answer) {
    assert_eq!(
        again.status,
        202,
        "{}",
        String::from_utf8_lossy(&again.body)
    );
    assert_eq!(again.json()["id"], first.json()["id"]);
    assert_eq!(again.header("idempotent-replayed"), Some("true"));
}

/// O8: Idempotency-Keys are scoped per token (two tenants using one key get two jobs, not a
/// 422), and a retry with its query parameters in another order is a replay, not a 422.
#[test]
fn idempotency_keys_per_token_and_query_order_free() {
    let dir = temp_dir("idem");
    let (a, b) = ("tenant-a-token-0123456789", "tenant-b-token-0123456789");
    let srv = Server::start(&dir, &["--token", &format!("{a},{b}")]);
    let submit = |token: &str, query: &str, salt: u64| {
        let auth = format!("Bearer {token}");
        http(
            &srv.url,
            "POST",
            &format!("/jobs?{query}"),
            &[
                ("Authorization", auth.as_str()),
                ("Content-Type", "application/x-ndjson"),
                ("Idempotency-Key", "deploy-42"),
            ],
            &tiny_rollouts(salt),
        )
    };
    let first = submit(a, TINY, 1);
    assert_eq!(
        first.status,
        202,
        "{}",
        String::from_utf8_lossy(&first.body)
    );
    let other = submit(b, TINY, 2);
    assert_eq!(
        other.status,
        202,
        "{}",
        String::from_utf8_lossy(&other.body)
    );
    assert_ne!(first.json()["id"], other.json()["id"]);
    assert_eq!(other.header("idempotent-replayed"), None);
    let reordered: Vec<&str> = TINY.split('&').rev().collect();
    assert_replay(&first, &submit(a, &reordered.join("&"), 1));
    // A different request under the same key and token is still refused.
    let changed = submit(a, &format!("{TINY}&seed=9"), 1);
    assert_eq!(
        changed.status,
        422,
        "{}",
        String::from_utf8_lossy(&changed.body)
    );
}

/// A retry whose `202` was lost is answered with its job even when the queue is full (of that
/// very job): the queue cap refuses new work, not a replay. A new key, or none, still gets the
/// `503` before its body is used.
#[test]
fn a_replay_is_answered_when_the_queue_is_full() {
    let dir = temp_dir("idem-full");
    let srv = Server::start(&dir, &["--workers", "0", "--max-queued", "1"]);
    let submit = |key: Option<&str>, salt: u64| {
        let mut headers = vec![("Content-Type", "application/x-ndjson")];
        if let Some(k) = key {
            headers.push(("Idempotency-Key", k));
        }
        http(
            &srv.url,
            "POST",
            &format!("/jobs?{TINY}"),
            &headers,
            &tiny_rollouts(salt),
        )
    };
    let first = submit(Some("retry-7"), 1);
    assert_eq!(
        first.status,
        202,
        "{}",
        String::from_utf8_lossy(&first.body)
    );
    assert_replay(&first, &submit(Some("retry-7"), 1));
    for (key, salt) in [(Some("retry-8"), 2), (None, 3)] {
        let refused = submit(key, salt);
        assert_eq!(
            refused.status,
            503,
            "{key:?}: {}",
            String::from_utf8_lossy(&refused.body)
        );
    }
}
