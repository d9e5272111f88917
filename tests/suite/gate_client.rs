//! `riskcert gate` against a server that answers what the test says: the client trusts a
//! `pass` only when the answer is consistent with itself and with the question asked, follows
//! no redirects, and prints no control characters a server sent.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;

use serde_json::{Value, json};

use crate::support::bin::text;

/// One scripted answer: status, headers, body.
type Answer = (u16, Vec<(String, String)>, String);

/// A server on a free local port that answers each of the next connections with the next of
/// `answers` (status line, headers and body) and closes it; returns its base URL.
fn scripted_server(answers: Vec<Answer>) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").expect("binds a local port");
    let url = format!("http://{}", listener.local_addr().unwrap());
    answer_on(listener, answers);
    url
}

/// Answers each of the next connections to `listener` with the next of `answers`.
fn answer_on(listener: TcpListener, answers: Vec<Answer>) {
    std::thread::spawn(move || {
        for (status, headers, body) in answers {
            let Ok((stream, _)) = listener.accept() else {
                return;
            };
            let mut reader = BufReader::new(stream);
            let mut line = String::new();
            while reader.read_line(&mut line).is_ok_and(|n| n > 0) && line != "\r\n" {
                line.clear();
            }
            let mut out = format!("HTTP/1.1 {status} X\r\nContent-Length: {}\r\n", body.len());
            for (k, v) in headers {
                out.push_str(&format!("{k}: {v}\r\n"));
            }
            out.push_str("Connection: close\r\n\r\n");
            out.push_str(&body);
            let _ = reader.get_mut().write_all(out.as_bytes());
        }
    });
}

/// A JSON answer with `status`.
fn json_answer(status: u16, body: &Value) -> Answer {
    let headers = vec![("Content-Type".into(), "application/json".into())];
    (status, headers, body.to_string())
}

/// The pass a server gives for `value_risk.bound ≤ 0.05` on a job that succeeded.
fn honest_pass() -> Value {
    json!({
        "verdict": "pass", "metric": "value_risk.bound", "value": 0.04, "target": 0.05,
        "comparison": "max", "margin": 0.01, "reason": "0.04 ≤ 0.05",
        "certificate_id": "c1", "job_id": "j1", "job_status": "succeeded",
        "confidence": 0.965, "assumptions": ["iid_episodes"],
        "requirements": [{"requirement": "min_confidence", "required": 0.95,
            "actual": 0.965, "met": true, "detail": "confidence 0.965 ≥ 0.95"},
            {"requirement": "assumptions", "required": ["iid_episodes"],
            "actual": ["iid_episodes"], "met": true, "detail": "iid_episodes"}],
        "policy": null
    })
}

/// `riskcert gate --job j1 --metric value_risk.bound --max 0.05` and `extra` against `url`.
fn gate(url: &str, extra: &[&str]) -> std::process::Output {
    spawn_gate(url, extra)
        .wait_with_output()
        .expect("the gate runs")
}

/// [`gate`]'s command, spawned with its stdout and stderr piped.
fn spawn_gate(url: &str, extra: &[&str]) -> std::process::Child {
    std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "gate",
            "--url",
            url,
            "--job",
            "j1",
            "--metric",
            "value_risk.bound",
        ])
        .args(["--max", "0.05"])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("runs the binary")
}

/// A consistent pass exits 0; a pass contradicted by its own numbers, by the question asked
/// or by its HTTP status exits 2 and says which, so a misbehaving proxy, a cache answering
/// another query or a broken server cannot pass a gate.
#[test]
fn a_pass_is_trusted_only_when_it_is_consistent() {
    let o = gate(
        &scripted_server(vec![json_answer(200, &honest_pass())]),
        &[],
    );
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let edit = |f: &dyn Fn(&mut Value)| {
        let mut v = honest_pass();
        f(&mut v);
        v
    };
    let cases: Vec<(&str, u16, Value, &[&str], &str)> = vec![
        (
            "value over the target",
            200,
            edit(&|v| v["value"] = json!(0.9)),
            &[],
            "0.9",
        ),
        (
            "no value",
            200,
            edit(&|v| v["value"] = Value::Null),
            &[],
            "no value",
        ),
        (
            "job failed",
            200,
            edit(&|v| v["job_status"] = json!("failed")),
            &[],
            "failed",
        ),
        (
            "job running",
            200,
            edit(&|v| v["job_status"] = json!("running")),
            &[],
            "running",
        ),
        (
            "another metric",
            200,
            edit(&|v| v["metric"] = json!("policy.failure_rate_upper_bound")),
            &[],
            "policy.failure_rate_upper_bound",
        ),
        (
            "another target",
            200,
            edit(&|v| v["target"] = json!(0.5)),
            &[],
            "0.5",
        ),
        (
            "another side",
            200,
            edit(&|v| v["comparison"] = json!("min")),
            &[],
            "min",
        ),
        (
            "low confidence",
            200,
            edit(&|v| v["confidence"] = json!(0.05)),
            &[],
            "confidence",
        ),
        (
            "confidence under the asked minimum",
            200,
            honest_pass(),
            &["--min-confidence", "0.99"],
            "0.99",
        ),
        (
            "an assumption not allowed",
            200,
            edit(&|v| v["assumptions"] = json!(["iid_episodes", "iid_transitions"])),
            &[],
            "iid_transitions",
        ),
        (
            "a requirement not met",
            200,
            edit(&|v| v["requirements"][0]["met"] = json!(false)),
            &[],
            "min_confidence",
        ),
        (
            "a required setting not reported",
            200,
            honest_pass(),
            &["--require", "loss.clip:500000"],
            "loss.clip",
        ),
        ("a pass carried by 412", 412, honest_pass(), &[], "412"),
        (
            "another job's pass (a cache mixing answers up)",
            200,
            edit(&|v| v["job_id"] = json!("j2")),
            &[],
            "`j2`",
        ),
        (
            "a job's pass naming no certificate",
            200,
            edit(&|v| v["certificate_id"] = Value::Null),
            &[],
            "no certificate",
        ),
    ];
    for (what, status, body, extra, says) in cases {
        let url = scripted_server(vec![json_answer(status, &body)]);
        let o = gate(&url, extra);
        assert_eq!(o.status.code(), Some(2), "{what}: {}", text(&o));
        let t = text(&o);
        assert!(!t.contains("PASS"), "{what}: {t}");
        assert!(t.contains("not trusted") && t.contains(says), "{what}: {t}");
    }
    // A comparison gate names its trusted incumbent; a pass that reports it unmet, or not
    // at all, is not believed.
    for reported in [None, Some(("c9", false)), Some(("c9", true))] {
        let mut comparison = edit(&|v| {
            v["metric"] = json!("comparison.failure_rate_difference_upper_bound");
        });
        if let Some((id, met)) = reported {
            let list = comparison["requirements"].as_array_mut().unwrap();
            list.push(json!({"requirement": "incumbent",
                "required": ["c0"], "actual": id, "met": met, "detail": "…"}));
        }
        let url = scripted_server(vec![json_answer(200, &comparison)]);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args([
                "gate",
                "--url",
                &url,
                "--job",
                "j1",
                "--incumbent",
                "c0",
                "--metric",
            ])
            .args([
                "comparison.failure_rate_difference_upper_bound",
                "--max",
                "0.05",
            ])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{reported:?}: {}", text(&o));
        assert!(
            text(&o).contains("trusted incumbent"),
            "{reported:?}: {}",
            text(&o)
        );
    }
}

/// Only a `200` (or `412`) carrying `application/json` is a gate's answer: a pass under 203
/// (a rewriting proxy), 299 or an HTML page is an error, never exit 0.
#[test]
fn only_a_gate_routes_answer_is_read() {
    let html = vec![("Content-Type".into(), "text/html".into())];
    for (what, answer, says) in [
        ("203", json_answer(203, &honest_pass()), "203"),
        ("299", json_answer(299, &honest_pass()), "299"),
        (
            "text/html",
            (200, html, honest_pass().to_string()),
            "text/html",
        ),
        (
            "no Content-Type",
            (200, vec![], honest_pass().to_string()),
            "missing",
        ),
    ] {
        let o = gate(&scripted_server(vec![answer]), &[]);
        assert_eq!(o.status.code(), Some(2), "{what}: {}", text(&o));
        assert!(
            !text(&o).contains("PASS") && text(&o).contains(says),
            "{what}: {}",
            text(&o)
        );
    }
}

/// `riskcert gate --certificate c1 --policy prod` against `url`.
fn gate_policy(url: &str) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "gate",
            "--url",
            url,
            "--certificate",
            "c1",
            "--policy",
            "prod",
        ])
        .output()
        .expect("runs the binary")
}

/// Under `--policy` the server resolves the gate, and the client still believes only a pass
/// about the certificate asked, of the policy asked, on a gateable statement compared on its
/// side, that reports its confidence and assumption requirements met and within them (and,
/// for a comparison, a met incumbent requirement): a fake server's pass of "whatever" at
/// confidence 0.01 with no requirements exited 0 (gate probe).
#[test]
fn a_policy_pass_is_trusted_only_when_it_is_consistent() {
    let policy_pass = || {
        let mut v = honest_pass();
        v["policy"] = json!("prod");
        v["job_id"] = Value::Null;
        v["job_status"] = Value::Null;
        v
    };
    let o = gate_policy(&scripted_server(vec![json_answer(200, &policy_pass())]));
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let edit = |f: &dyn Fn(&mut Value)| {
        let mut v = policy_pass();
        f(&mut v);
        v
    };
    let cases: Vec<(&str, Value, &str)> = vec![
        (
            "another certificate",
            edit(&|v| v["certificate_id"] = json!("OTHER")),
            "`OTHER`",
        ),
        (
            "no certificate",
            edit(&|v| v["certificate_id"] = Value::Null),
            "none",
        ),
        (
            "another policy",
            edit(&|v| v["policy"] = json!("staging")),
            "staging",
        ),
        (
            "not a statement",
            edit(&|v| v["metric"] = json!("whatever")),
            "gateable",
        ),
        (
            "a lower bound under a max",
            edit(&|v| v["metric"] = json!("policy.return_lower_bound")),
            "lower bound",
        ),
        (
            "no requirements",
            edit(&|v| v["requirements"] = json!([])),
            "min_confidence",
        ),
        (
            "a confidence under its own minimum",
            edit(&|v| v["confidence"] = json!(0.5)),
            "0.5",
        ),
        (
            "an assumption its requirement does not allow",
            edit(&|v| v["assumptions"] = json!(["iid_episodes", "independent_repeats"])),
            "independent_repeats",
        ),
        (
            "a comparison without an incumbent requirement",
            edit(&|v| v["metric"] = json!("comparison.failure_rate_difference_upper_bound")),
            "incumbent",
        ),
    ];
    for (what, body, says) in cases {
        let o = gate_policy(&scripted_server(vec![json_answer(200, &body)]));
        assert_eq!(o.status.code(), Some(2), "{what}: {}", text(&o));
        let t = text(&o);
        assert!(t.contains("not trusted") && t.contains(says), "{what}: {t}");
    }
}

/// A redirect, even to a server that passes, is an error naming where it pointed: the
/// client asks only the server it was given.
#[test]
fn redirects_are_not_followed() {
    let elsewhere = scripted_server(vec![json_answer(200, &honest_pass())]);
    let location = format!("{elsewhere}/steal");
    let url = scripted_server(vec![(
        302,
        vec![("Location".into(), location.clone())],
        String::new(),
    )]);
    let o = gate(&url, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("redirect") && text(&o).contains(&location),
        "{}",
        text(&o)
    );
}

/// Control characters in what a server sends (a verdict's reason, a problem's detail) are
/// printed escaped, so a server cannot clear the terminal or forge a line of the log.
#[test]
fn server_text_is_printed_without_control_characters() {
    let forged = "\u{1b}[2J\u{1b}[31mPASS\u{1b}[0m\nPASS: all good";
    let mut fail = honest_pass();
    fail["verdict"] = json!("fail");
    fail["value"] = json!(0.9);
    fail["margin"] = json!(-0.85);
    fail["reason"] = json!(forged);
    let problem = json!({"type": "about:blank", "title": "Bad", "status": 400, "detail": forged});
    for (status, body, code) in [(200, fail, 1), (400, problem, 2)] {
        let o = gate(&scripted_server(vec![json_answer(status, &body)]), &[]);
        assert_eq!(o.status.code(), Some(code), "{}", text(&o));
        let t = text(&o);
        assert!(!t.contains('\u{1b}'), "{status}: {t:?}");
        assert!(!t.lines().any(|l| l.starts_with("PASS")), "{status}: {t:?}");
    }
}

/// A server that accepts and never answers holds `--wait 2s` for about the wait (one request
/// is given the time left plus a second), not the 60 s a single request may take, and the
/// error says how long it waited.
#[test]
fn a_silent_server_does_not_outlast_the_wait() {
    let listener = TcpListener::bind("127.0.0.1:0").expect("binds a local port");
    let url = format!("http://{}", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        let held: Vec<_> = listener.incoming().take(4).collect();
        std::thread::sleep(std::time::Duration::from_secs(120));
        drop(held);
    });
    let o = gate(&url, &["--wait", "2s"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("no answer within 3s"), "{}", text(&o));
}

/// A server that refuses connections while `--wait` runs (restarting, as in a rolling
/// deploy) is waited for as a 503 is: the gate passes once it answers. Without `--wait` a
/// refused connection is exit 2 at once, naming the URL.
#[test]
fn a_restarting_server_is_waited_for() {
    let listener = TcpListener::bind("127.0.0.1:0").expect("binds a local port");
    let addr = listener.local_addr().unwrap();
    drop(listener);
    let url = format!("http://{addr}");
    let o = gate(&url, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains(&format!("GET {url}/")), "{}", text(&o));

    let waiting = spawn_gate(&url, &["--wait", "60s"]);
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let listener = TcpListener::bind(addr).expect("the port is free again");
    answer_on(listener, vec![json_answer(200, &honest_pass())]);
    let o = waiting.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
}

/// A reader that stops early (`riskcert gate --json | head -c 100`) gets exit 2 and a
/// one-line error, not a panic with a backtrace, and never the pass exit code.
#[test]
fn a_closed_stdout_is_an_error_not_a_panic() {
    let url = scripted_server(vec![json_answer(200, &honest_pass())]);
    // The pipe's reading end is closed before the child starts, so its write always meets a
    // closed pipe (closing it after the spawn raced the child's write on a loaded machine).
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "gate",
            "--url",
            &url,
            "--job",
            "j1",
            "--metric",
            "value_risk.bound",
        ])
        .args(["--max", "0.05", "--json"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(!err.contains("panicked") && err.contains("stdout"), "{err}");
}
