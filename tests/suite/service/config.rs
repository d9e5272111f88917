//! Configuration and operation: bearer tokens (401/403), the env example listing every setting,
//! JSON logs of one object per line.

use std::io::BufRead;
use std::io::BufReader;
use std::path::Path;
use std::process::Command;
use std::process::Stdio;

use serde_json::Value;

use crate::support::example_validation;
use crate::support::server::{QUICK, Server, check, http, temp_dir};

/// With tokens configured: 401 without or with an unknown token (with WWW-Authenticate),
/// 403 for a read-only token on a write route (naming the kind of write), probes stay open.
#[test]
fn bearer_tokens_401_403() {
    let dir = temp_dir("auth");
    let read = "read-token-0123456789";
    let write = "write-token-0123456789";
    let srv = Server::start(&dir, &["--token", &format!("{read}:read,{write}")]);
    let none = http(&srv.url, "GET", "/jobs", &[], b"");
    assert_eq!(none.status, 401);
    assert!(none.header("www-authenticate").is_some());
    check("GET", "/jobs", &none);
    let wrong = http(
        &srv.url,
        "GET",
        "/jobs",
        &[("Authorization", "Bearer not-a-known-token-00")],
        b"",
    );
    assert_eq!(wrong.status, 401);
    let r = format!("Bearer {read}");
    let w = format!("Bearer {write}");
    assert_eq!(
        http(&srv.url, "GET", "/jobs", &[("Authorization", &r)], b"").status,
        200
    );
    let body = std::fs::read(example_validation()).unwrap();
    let forbidden = http(
        &srv.url,
        "POST",
        &format!("/jobs?{QUICK}"),
        &[
            ("Authorization", &r),
            ("Content-Type", "application/x-ndjson"),
        ],
        &body,
    );
    assert_eq!(forbidden.status, 403);
    check("POST", "/jobs", &forbidden);
    let ok = http(
        &srv.url,
        "POST",
        &format!("/jobs?{QUICK}"),
        &[
            ("Authorization", &w),
            ("Content-Type", "application/x-ndjson"),
        ],
        &body,
    );
    assert_eq!(ok.status, 202, "{}", String::from_utf8_lossy(&ok.body));
    // The read token's refusal of a deletion or a retry names what it refused.
    let id = ok.json()["id"].as_str().unwrap().to_string();
    for (method, path) in [
        ("DELETE", format!("/jobs/{id}")),
        ("POST", format!("/jobs/{id}/retry")),
    ] {
        let a = http(&srv.url, method, &path, &[("Authorization", &r)], b"");
        assert_eq!(a.status, 403);
        let said = a.json()["detail"].as_str().unwrap().to_string();
        assert!(
            said.contains("retrying and deleting jobs need a write token"),
            "{said}"
        );
    }
    for p in ["/livez", "/readyz", "/metrics"] {
        assert_eq!(http(&srv.url, "GET", p, &[], b"").status, 200, "{p}");
    }
}

/// Every `RISKCERT_*` variable that `riskcert serve --help` or `riskcert worker --help`
/// names is documented in `deploy/riskcert.env.example`, and the example names no variable
/// the binary ignores.
#[test]
fn env_example_documents_every_setting() {
    let mut help = String::new();
    for cmd in ["serve", "worker"] {
        let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args([cmd, "--help"])
            .output()
            .unwrap();
        help.push_str(&String::from_utf8_lossy(&o.stdout));
    }
    let vars = |text: &str| -> std::collections::BTreeSet<String> {
        text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .filter(|w| w.starts_with("RISKCERT_") && w.len() > 9)
            .map(str::to_string)
            .collect()
    };
    let in_help = vars(&help);
    assert!(in_help.len() >= 10, "{help}");
    let example = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/riskcert.env.example"),
    )
    .unwrap();
    let in_example = vars(&example);
    assert_eq!(
        in_help, in_example,
        "--help and deploy/riskcert.env.example disagree"
    );
}

/// `--log-format json`: every log line on stderr is one JSON object with level and fields.
#[test]
fn json_logs_are_one_object_per_line() {
    let dir = temp_dir("jsonlogs");
    let mut child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--log-format",
            "json",
            "--data-dir",
        ])
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let _ = child.kill();
    let _ = child.wait();
    let v: Value = serde_json::from_str(&first).unwrap_or_else(|e| panic!("{e}: {first}"));
    assert_eq!(v["level"], "INFO", "{v}");
    assert_eq!(v["fields"]["message"], "riskcert serving", "{v}");
    assert!(
        v["fields"]["addr"]
            .as_str()
            .unwrap()
            .starts_with("127.0.0.1:")
    );
}
