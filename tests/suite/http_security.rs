//! Black-box tests of the service's security checks (issue 9, review F16–F18): Host and
//! Origin checks against DNS rebinding and CSRF, no anonymous non-loopback bind, tokens from
//! a file with scopes and a case-insensitive scheme, private data files, the page's CSP and
//! frame headers, and no server paths in answers. The real binary on 127.0.0.1.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::support::server::{
    SLOW, Server, TINY, addr, assert_nothing_stored, detail, files_in, get_json, http, raw,
    temp_dir, tiny_rollouts, wait_job, wait_terminal,
};

/// F16 (rebinding and CSRF): bound to 127.0.0.1, a `Host` that is not a loopback name with
/// the port is 421; a POST whose `Origin` is another site is 403 and stores nothing, while
/// the server's own origin and `--allowed-origins` pass.
#[test]
fn host_and_origin_checks() {
    let dir = temp_dir("host-origin");
    let srv = Server::start(&dir, &["--allowed-origins", "https://ci.example"]);
    let host = addr(&srv.url).to_string();
    let port = host.rsplit(':').next().unwrap();
    let request = |target: &str, h: &str| {
        raw(
            &srv.url,
            &format!("GET {target} HTTP/1.1\r\nHost: {h}\r\nConnection: close\r\n\r\n"),
        )
    };
    let get = |h: &str| request("/jobs", h);
    let rebound = get(&format!("rebind.evil.example:{port}"));
    assert_eq!(
        rebound.status,
        421,
        "{}",
        String::from_utf8_lossy(&rebound.body)
    );
    assert!(detail(&rebound).contains("rebind.evil.example"));
    // The accepted names are not listed (a rebinding page can read the answer; they may be
    // internal names): the server's log has them.
    let own = format!("127.0.0.1:{port}");
    assert!(
        !detail(&rebound).contains(&own) && detail(&rebound).contains("log"),
        "{}",
        detail(&rebound)
    );
    crate::support::server::check("GET", "/jobs", &rebound);
    assert_eq!(get(&format!("localhost:{port}")).status, 200);
    assert_eq!(get(&format!("LOCALHOST:{port}")).status, 200);
    assert_eq!(get("localhost:1").status, 421);
    // One spelling per address: a trailing dot, a leading zero in the port and a long form
    // of ::1 name this server too.
    assert_eq!(get(&format!("localhost.:{port}")).status, 200);
    assert_eq!(get(&format!("localhost:0{port}")).status, 200);
    assert_eq!(get(&format!("[0:0::1]:{port}")).status, 200);
    // RFC 9112 §3.2.2: an absolute-form target's authority replaces Host, so a rebinding
    // page cannot hide its name there behind a loopback Host.
    let absolute = |authority: &str| request(&format!("http://{authority}/jobs"), &host);
    let hidden = absolute(&format!("rebind.evil.example:{port}"));
    assert_eq!(
        hidden.status,
        421,
        "{}",
        String::from_utf8_lossy(&hidden.body)
    );
    assert!(detail(&hidden).contains("rebind.evil.example"));
    assert_eq!(absolute(&host).status, 200);

    // RFC 9112 §3.2: an HTTP/1.1 request without Host, or with two, is a 400; so is a Host
    // that is not a host[:port]. HTTP/1.0 may leave Host out.
    for (request, says) in [
        (
            "GET /jobs HTTP/1.1\r\nConnection: close\r\n\r\n".to_string(),
            "no Host",
        ),
        (
            format!(
                "GET /jobs HTTP/1.1\r\nHost: {host}\r\nHost: rebind.evil.example:{port}\r\nConnection: close\r\n\r\n"
            ),
            "2 Host",
        ),
        (
            format!(
                "GET /jobs HTTP/1.1\r\nHost: {host}, rebind.evil.example\r\nConnection: close\r\n\r\n"
            ),
            "not a host",
        ),
        (
            // A port that is no port is malformed, not a foreign name (400, not 421).
            format!("GET /jobs HTTP/1.1\r\nHost: localhost:{port}x\r\nConnection: close\r\n\r\n"),
            "not a host",
        ),
        (
            "GET /jobs HTTP/1.1\r\nHost: localhost:99999\r\nConnection: close\r\n\r\n".to_string(),
            "not a host",
        ),
        (
            "GET /jobs HTTP/1.1\r\nHost: [::1\r\nConnection: close\r\n\r\n".to_string(),
            "not a host",
        ),
    ] {
        let a = raw(&srv.url, &request);
        assert_eq!(
            a.status,
            400,
            "{request:?}: {}",
            String::from_utf8_lossy(&a.body)
        );
        assert!(detail(&a).contains(says), "{request:?}: {}", detail(&a));
    }
    let old = raw(&srv.url, "GET /livez HTTP/1.0\r\n\r\n");
    assert_eq!(old.status, 200, "{}", String::from_utf8_lossy(&old.body));

    let tiny = tiny_rollouts(7);
    let post = |origin: &str| {
        http(
            &srv.url,
            "POST",
            &format!("/jobs?{TINY}"),
            &[("Content-Type", "application/x-ndjson"), ("Origin", origin)],
            &tiny,
        )
    };
    let forged = post("http://evil.example");
    assert_eq!(
        forged.status,
        403,
        "{}",
        String::from_utf8_lossy(&forged.body)
    );
    assert!(detail(&forged).contains("Origin"), "{}", detail(&forged));
    crate::support::server::check("POST", "/jobs", &forged);
    assert_eq!(post("null").status, 403);
    assert_nothing_stored(&srv.url, &dir);
    let cancel = |origin: &str| {
        http(
            &srv.url,
            "POST",
            "/jobs/none/cancel",
            &[("Origin", origin)],
            b"",
        )
        .status
    };
    assert_eq!(cancel("http://evil.example"), 403);
    assert_eq!(cancel(&format!("http://{host}")), 404);
    assert_eq!(cancel("https://ci.example"), 404);
    let own = post(&format!("http://{host}"));
    assert_eq!(own.status, 202, "{}", String::from_utf8_lossy(&own.body));
}

/// F16: without a token, a non-loopback `--bind` is refused (exit 2, saying how to proceed,
/// flags and variables) before anything is created, as is an `--allowed-hosts` value that
/// is not `host[:port]`; `--allow-anonymous` starts it with a warning. `RISKCERT_TOKEN`
/// (`riskcert gate`'s variable) is said not to be read.
#[test]
fn non_loopback_without_tokens_needs_allow_anonymous() {
    let dir = temp_dir("anonymous").join("data");
    let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(["serve", "--bind", "0.0.0.0:0", "--data-dir"])
        .arg(&dir)
        .env_remove("RISKCERT_TOKENS")
        .env_remove("RISKCERT_TOKEN_FILE")
        .env("RISKCERT_TOKEN", "gate-client-token-0123456789")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--allow-anonymous")
            && err.contains("--token-file (RISKCERT_TOKEN_FILE)")
            && err.contains("does not read RISKCERT_TOKEN (riskcert gate's token)")
            && !err.contains("gate-client-token"),
        "{err}"
    );
    assert!(!dir.exists(), "the refused start created {}", dir.display());
    // A host name for --bind is refused saying what to give instead.
    let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(["serve", "--bind", "localhost:0", "--data-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("for localhost give 127.0.0.1"), "{err}");
    // So is an --allowed-origins value that no browser's Origin could match (deploy probe:
    // one without a scheme was taken, and every POST from that site was a 403).
    for origin in ["ci.example", "bogus!!", "ftp://ci.example"] {
        let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args([
                "serve",
                "--bind",
                "127.0.0.1:0",
                "--allowed-origins",
                origin,
            ])
            .arg("--data-dir")
            .arg(&dir)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{origin}: {err}");
        assert!(
            err.contains(&format!("--allowed-origins: `{origin}` is not an origin")),
            "{err}"
        );
        assert!(!dir.exists(), "the refused start created {}", dir.display());
    }
    // So is an --allowed-hosts value that no Host could match.
    let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(["serve", "--bind", "127.0.0.1:0", "--allowed-hosts"])
        .arg("certs.example:8080,https://certs.example")
        .arg("--data-dir")
        .arg(&dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("`https://certs.example` is not a host"),
        "{err}"
    );
    assert!(!dir.exists(), "the refused start created {}", dir.display());

    let log = dir.with_file_name("serve.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "serve",
            "--bind",
            "0.0.0.0:0",
            "--allow-anonymous",
            "--data-dir",
        ])
        .arg(&dir)
        .env_remove("RISKCERT_TOKENS")
        .env_remove("RISKCERT_TOKEN_FILE")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut out, &mut line).unwrap();
    let _ = child.kill();
    let _ = child.wait();
    assert!(
        line.starts_with("riskcert listening on http://0.0.0.0:"),
        "{line}"
    );
    let logged = std::fs::read_to_string(&log).unwrap();
    assert!(
        logged.contains("allow-anonymous") && logged.contains("WARN"),
        "{logged}"
    );
}

/// F18 / O8 (tokens): tokens from `--token-file` (comments and blank lines skipped) work and
/// are not on the command line; the Bearer scheme is case-insensitive; a `metrics` token
/// makes `/metrics` need a token and opens nothing else (403, saying so); a file others may read
/// is warned about; a bad line stops start-up with exit 2 naming the line, never echoing it.
#[test]
fn token_file_scopes_and_bearer_case() {
    let dir = temp_dir("token-file");
    let (write, read, metrics) = (
        "file-write-token-0123456789",
        "file-read-token-0123456789",
        "file-metrics-token-0123456789",
    );
    let file = dir.join("tokens");
    std::fs::write(
        &file,
        format!("# riskcert tokens\n\n{write}\n  {read}:read\n{metrics}:metrics\n"),
    )
    .unwrap();
    // A token file others may read is warned about; one its group may read (a Kubernetes
    // Secret mounted 0440 with an fsGroup) or only its owner is not.
    for (mode, warned) in [(0o644, true), (0o604, true), (0o440, false), (0o600, false)] {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(mode)).unwrap();
        let log = dir.join(format!("serve-{mode:o}.log"));
        let srv = Server::spawn(
            &dir.join("data"),
            &["--token-file", file.to_str().unwrap()],
            "warn",
            std::fs::File::create(&log).unwrap().into(),
        );
        drop(srv);
        let text = std::fs::read_to_string(&log).unwrap();
        assert_eq!(
            text.contains("lets every user read the secrets"),
            warned,
            "mode {mode:o}: {text}"
        );
    }
    let srv = Server::start(&dir.join("data"), &["--token-file", file.to_str().unwrap()]);
    let cmdline = std::fs::read(format!("/proc/{}/cmdline", srv.pid())).unwrap_or_default();
    let cmdline = String::from_utf8_lossy(&cmdline);
    for secret in [write, read, metrics] {
        assert!(!cmdline.contains(secret));
    }
    let status = |path: &str, auth: Option<String>| {
        let h: Vec<(&str, &str)> = auth.iter().map(|a| ("Authorization", a.as_str())).collect();
        http(&srv.url, "GET", path, &h, b"").status
    };
    assert_eq!(status("/jobs", Some(format!("BEARER {read}"))), 200);
    assert_eq!(status("/jobs", Some(format!("bearer {write}"))), 200);
    assert_eq!(status("/jobs", None), 401);
    assert_eq!(status("/metrics", None), 401);
    assert_eq!(status("/metrics", Some(format!("Bearer {metrics}"))), 200);
    assert_eq!(status("/metrics", Some(format!("Bearer {read}"))), 200);
    // A metrics token elsewhere is refused as what it is, not as no token at all.
    let a = http(
        &srv.url,
        "GET",
        "/jobs",
        &[("Authorization", &format!("Bearer {metrics}"))],
        b"",
    );
    assert_eq!(a.status, 403);
    assert!(detail(&a).contains("a metrics token"), "{}", detail(&a));
    assert_eq!(status("/livez", None), 200);
    drop(srv);

    let secret_like = "tooShortSecretX";
    std::fs::write(&file, format!("{write}\n{secret_like}\n")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(["serve", "--data-dir"])
        .arg(dir.join("data"))
        .args(["--bind", "127.0.0.1:0", "--token-file"])
        .arg(&file)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("line 2"), "{err}");
    assert!(!err.contains(secret_like), "{err}");
}

/// A worker given a token file with a metrics token serves `/metrics` only with a token
/// (metrics, read or write), while `/livez` and `/readyz` stay open; without a token file
/// `/metrics` is open. Its process is killed when the check ends, whatever happens.
#[test]
fn a_workers_metrics_need_its_metrics_token() {
    struct Worker(std::process::Child);
    impl Drop for Worker {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let dir = temp_dir("worker-tokens");
    let (metrics, read) = (
        "worker-metrics-token-0123456789",
        "worker-read-token-0123456789",
    );
    let file = dir.join("tokens");
    std::fs::write(&file, format!("{metrics}:metrics\n{read}:read\n")).unwrap();
    let start = |extra: &[&std::ffi::OsStr]| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(["worker", "--listen", "127.0.0.1:0", "--database-url"])
            .arg(format!("sqlite://{}", dir.join("riskcert.db").display()))
            .arg("--data-dir")
            .arg(&dir)
            .args(extra)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .unwrap();
        let out = std::io::BufReader::new(child.stdout.take().unwrap());
        let line = std::io::BufRead::lines(out)
            .map_while(Result::ok)
            .find_map(|l| {
                l.strip_prefix("riskcert worker listening on ")
                    .map(str::to_string)
            })
            .expect("the worker did not say where it listens");
        (Worker(child), line.trim().to_string())
    };
    let (w, url) = start(&["--token-file".as_ref(), file.as_os_str()]);
    let status = |path: &str, token: Option<&str>| {
        let auth = token.map(|t| format!("Bearer {t}"));
        let h: Vec<(&str, &str)> = auth.iter().map(|a| ("Authorization", a.as_str())).collect();
        http(&url, "GET", path, &h, b"").status
    };
    assert_eq!(status("/metrics", None), 401);
    assert_eq!(status("/metrics", Some("not-a-token-of-this-worker")), 401);
    assert_eq!(status("/metrics", Some(metrics)), 200);
    assert_eq!(status("/metrics", Some(read)), 200);
    assert_eq!(status("/livez", None), 200);
    assert_eq!(status("/readyz", None), 200);
    drop(w);
    let (_w, url) = start(&[]);
    assert_eq!(http(&url, "GET", "/metrics", &[], b"").status, 200);
    // The API's RISKCERT_TOKENS is not the worker's: it says so rather than look guarded.
    let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "worker",
            "--listen",
            "127.0.0.1:0",
            "--concurrent-fits",
            "0",
        ])
        .arg("--database-url")
        .arg(format!("sqlite://{}", dir.join("riskcert.db").display()))
        .env("RISKCERT_TOKENS", format!("{metrics}:metrics"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("does not read RISKCERT_TOKENS"), "{err}");
}

/// A token's scope is one of `read`, `write`, `metrics`, exactly: a mistyped scope
/// (`:READ`, `:ro`) would otherwise become part of a secret with write scope, and one secret
/// given twice (demoted by adding it again as `:read`) would keep its first scope. Either
/// stops start-up with exit 2, naming where, never echoing the secret.
#[test]
fn token_scopes_are_exact_and_secrets_unique() {
    let dir = temp_dir("token-scopes");
    let file = dir.join("tokens");
    let secret = "scope-probe-token-0123456789";
    // A server that starts is killed after 20 s, so a regression fails instead of hanging.
    let start = |args: &[&str]| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(["serve", "--data-dir"])
            .arg(dir.join("data"))
            .args(["--bind", "127.0.0.1:0", "--workers", "0"])
            .args(args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        for _ in 0..200 {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let _ = child.kill();
        child.wait_with_output().unwrap()
    };
    let file_arg = file.to_str().unwrap();
    for (what, lines, says) in [
        ("upper case", format!("{secret}:READ\n"), "line 1"),
        ("unknown scope", format!("# c\n{secret}:ro\n"), "line 2"),
        (
            "twice",
            format!("{secret}\n{secret}:read\n"),
            "line 2 give the same secret",
        ),
    ] {
        std::fs::write(&file, lines).unwrap();
        let o = start(&["--token-file", file_arg]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{what}: {err}");
        assert!(err.contains(says) && !err.contains(secret), "{what}: {err}");
    }
    // A token file every user can read is named in a warning (here before a bad line stops
    // start-up); one private to its owner (and group) is not.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        for (mode, warned) in [(0o644, true), (0o640, false), (0o600, false)] {
            std::fs::write(&file, format!("{secret}\n{secret}x:ro\n")).unwrap();
            std::fs::set_permissions(&file, std::fs::Permissions::from_mode(mode)).unwrap();
            let o = start(&["--token-file", file_arg]);
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{mode:o}: {err}");
            assert_eq!(err.contains("chmod 600"), warned, "{mode:o}: {err}");
        }
    }
    for (what, tokens) in [
        ("unknown scope", format!("{secret}:admin")),
        ("twice", format!("{secret}:write,{secret}:read")),
        ("a space inside", format!("{secret}, {secret} x")),
    ] {
        let o = start(&["--token", &tokens]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{what}: {err}");
        assert!(
            err.contains("--token") && !err.contains(secret),
            "{what}: {err}"
        );
    }
}

/// F18 (files): a data directory the server creates is 0700 with `uploads/` and `tmp/`
/// 0700, and the database, its WAL and every stored upload are 0600.
#[test]
#[cfg(unix)]
fn data_files_are_private() {
    use std::os::unix::fs::PermissionsExt;
    let dir = temp_dir("private").join("data");
    let srv = Server::start(&dir, &[]);
    let a = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}"),
        &[("Content-Type", "application/x-ndjson")],
        &tiny_rollouts(3),
    );
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    for d in [dir.clone(), dir.join("uploads"), dir.join("tmp")] {
        assert_eq!(mode(&d), 0o700, "{}", d.display());
    }
    let mut files = files_in(&dir.join("uploads"));
    files.push(dir.join("riskcert.db"));
    if dir.join("riskcert.db-wal").exists() {
        files.push(dir.join("riskcert.db-wal"));
    }
    assert!(files.len() >= 2);
    for f in files {
        assert_eq!(mode(&f), 0o600, "{}", f.display());
    }
}

/// F17: the dashboard's pages carry a CSP that runs only this origin's script and style
/// files (the shell has no inline script, style or handler, which it would refuse), fetches
/// only from this origin and forbids framing, plus `X-Frame-Options: DENY` and `nosniff`;
/// JSON answers carry `nosniff` and `Cache-Control: no-store`.
#[test]
fn html_answers_carry_csp_and_frame_headers() {
    let dir = temp_dir("csp");
    let srv = Server::start(&dir, &[]);
    let page = http(&srv.url, "GET", "/ui/", &[], b"");
    assert_eq!(page.status, 200);
    let html = String::from_utf8(page.body.clone()).unwrap();
    let csp = page.header("content-security-policy").expect("a CSP");
    for d in [
        "default-src 'none'",
        "script-src 'self';",
        "style-src 'self';",
        "frame-ancestors 'none'",
        "connect-src 'self'",
    ] {
        assert!(csp.contains(d), "{csp}");
    }
    assert!(
        !csp.contains("unsafe-inline") && !csp.contains("unsafe-eval"),
        "{csp}"
    );
    for inline in ["<script>", "<style>", " onclick=", " style="] {
        assert!(!html.contains(inline), "the shell has inline `{inline}`");
    }
    assert!(html.contains("<script defer src=\"/ui/assets/app.js\"></script>"));
    assert_eq!(page.header("x-frame-options"), Some("DENY"));
    assert_eq!(page.header("x-content-type-options"), Some("nosniff"));
    let js = http(&srv.url, "GET", "/ui/assets/app.js", &[], b"");
    assert_eq!(js.header("x-content-type-options"), Some("nosniff"));
    // Assets are revalidated on each load; data answers (and errors) are never stored.
    assert_eq!(js.header("cache-control"), Some("no-cache"));
    let jobs = http(&srv.url, "GET", "/jobs", &[], b"");
    assert_eq!(jobs.header("x-content-type-options"), Some("nosniff"));
    assert_eq!(jobs.header("cache-control"), Some("no-store"));
    let missing = http(&srv.url, "GET", "/certificates/nope", &[], b"");
    assert_eq!(missing.status, 404);
    assert_eq!(missing.header("cache-control"), Some("no-store"));
}

/// F18 (paths): a job whose stored upload cannot be read fails, and neither its `error`
/// nor any answer names the server's data directory.
#[test]
fn job_errors_do_not_name_server_paths() {
    let dir = temp_dir("paths");
    let srv = Server::start(&dir, &["--workers", "1", "--concurrent-fits", "1"]);
    let busy = crate::support::server::submit_example(&srv.url, SLOW, &[]);
    assert_eq!(busy.status, 202);
    let busy = busy.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &busy, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    let a = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}"),
        &[("Content-Type", "application/x-ndjson")],
        &tiny_rollouts(11),
    );
    assert_eq!(a.status, 202);
    let job = a.json();
    let sha = job["input"]["sha256"].as_str().unwrap();
    std::fs::remove_file(dir.join("uploads").join(sha)).unwrap();
    assert_eq!(
        http(&srv.url, "POST", &format!("/jobs/{busy}/cancel"), &[], b"").status,
        202
    );
    let id = job["id"].as_str().unwrap();
    let done = wait_terminal(&srv.url, id, Duration::from_secs(60));
    assert_eq!(done["status"], "failed", "{done}");
    let text = done.to_string();
    let abs = std::fs::canonicalize(&dir).unwrap();
    for p in [dir.display().to_string(), abs.display().to_string()] {
        assert!(!text.contains(&p), "the job names {p}: {text}");
    }
    let listing = get_json(&srv.url, "/jobs", 200).to_string();
    assert!(!listing.contains(&abs.display().to_string()));
}

/// Listening on every address with an `--allowed-hosts` list, the loopback names with the
/// port are allowed too: a container's health check (`curl http://127.0.0.1:8080/livez`)
/// was a 421 under `RISKCERT_ALLOWED_HOSTS`, so compose marked the API unhealthy and its
/// workers never started (deploy probe). A name on neither list is still a 421.
#[test]
fn a_loopback_health_check_passes_an_allowed_hosts_list() {
    let dir = temp_dir("allowed-hosts-loopback");
    let port = crate::support::server::free_port();
    /// Stops the server however the test ends.
    struct Stopped(std::process::Child);
    impl Drop for Stopped {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "serve",
            "--bind",
            &format!("0.0.0.0:{port}"),
            "--allow-anonymous",
        ])
        .args([
            "--allowed-hosts",
            &format!("certs.example:{port}"),
            "--data-dir",
        ])
        .arg(&dir)
        .env_remove("RISKCERT_TOKENS")
        .env_remove("RISKCERT_TOKEN_FILE")
        .env_remove("RISKCERT_ALLOWED_HOSTS")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map(Stopped)
        .unwrap();
    let mut out = std::io::BufReader::new(child.0.stdout.take().unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut out, &mut line).unwrap();
    let url = format!("http://127.0.0.1:{port}");
    let get = |host: &str| {
        raw(
            &url,
            &format!("GET /livez HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"),
        )
        .status
    };
    let answers = [
        get(&format!("127.0.0.1:{port}")),
        get(&format!("localhost:{port}")),
        get(&format!("certs.example:{port}")),
        get(&format!("evil.example:{port}")),
    ];
    // The 421 names none of the accepted names: a rebinding page can read it (secrets probe).
    let refused = raw(
        &url,
        &format!("GET /livez HTTP/1.1\r\nHost: evil.example:{port}\r\nConnection: close\r\n\r\n"),
    );
    drop(child);
    assert_eq!(answers, [200, 200, 200, 421], "{line}");
    let said = detail(&refused);
    assert!(
        said.contains("evil.example") && !said.contains("certs.example"),
        "{said}"
    );
}
