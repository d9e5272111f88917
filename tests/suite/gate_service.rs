//! Gates through the binary (black-box): a running `riskcert serve` over HTTP, the
//! `riskcert gate` CLI and `riskcert certify --gate`. Only statements can be gated, every
//! verdict states the statement's confidence and the certificate's assumptions, requirements
//! travel with the gate (query, Flagger metadata, CLI flags, `certify --gate` words, named
//! policies of `--gate-policies`), and the shipped example's gate gamed as in review F10 is
//! `inconclusive`, never `pass`.

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use serde_json::{Value, json};

use crate::support::bin::{riskcert, text};
use crate::support::example_validation;
use crate::support::server::{
    Answer, QUICK, Server, get_json, http, submit_example, temp_dir, wait_terminal,
};
use crate::support::tmp::TempDir;

/// The F10 game on top of the quick settings: a clip of 1e15, i.i.d. transitions, δ = 0.9 and
/// δ_mc = 0.05 (confidence 0.05).
const GAMED: &str = "loss.clip=1e15&sample_unit=transition&delta=0.9&delta_mc=0.05";

fn example_policies() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/gate-policies.example.json")
}

/// Assert `a` is a `status` problem whose detail contains `says` (`what` names the case in
/// the failure message).
fn assert_refused(a: &Answer, status: u16, says: &str, what: &str) {
    assert_eq!(
        a.status,
        status,
        "{what}: {}",
        String::from_utf8_lossy(&a.body)
    );
    let detail = a.json()["detail"].as_str().unwrap_or_default().to_string();
    assert!(detail.contains(says), "{what}: {detail}");
}

/// Assert the answer is as openapi.yaml says.
fn check(method: &str, template: &str, a: &Answer) {
    let ct = a.header("content-type").unwrap_or_default().to_string();
    if let Err(e) =
        crate::support::openapi::validate_response(method, template, a.status, &ct, &a.json())
    {
        panic!(
            "{method} {template} → {}: not as openapi.yaml says: {e}",
            a.status
        );
    }
}

/// Submit the example with `query` and wait for its certificate; (job id, certificate).
fn certify(url: &str, query: &str) -> (String, Value) {
    let a = submit_example(url, &format!("{query}&baselines=false"), &[]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_str().unwrap().to_string();
    let done = wait_terminal(url, &id, Duration::from_secs(300));
    assert_eq!(done["status"], "succeeded", "{done}");
    let cid = done["certificate_id"].as_str().unwrap();
    (id, get_json(url, &format!("/certificates/{cid}"), 200))
}

fn unmet(v: &Value) -> Vec<String> {
    v["requirements"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["met"] == false)
        .map(|r| r["requirement"].as_str().unwrap().to_string())
        .collect()
}

/// One server with the shipped example policies, an honest certificate of the example
/// (clip 500000) and the F10-gamed one; every requirement and every refusal of the gate
/// routes, the Flagger webhook and the `riskcert gate` CLI.
#[test]
fn gates_check_statements_and_requirements() {
    let dir = temp_dir("gates");
    let policies = example_policies();
    let srv = Server::start(&dir, &["--gate-policies", policies.to_str().unwrap()]);
    let (_, honest) = certify(&srv.url, QUICK);
    // GAMED's clip replaces QUICK's (a setting given twice in a query is a 400).
    let quick_unclipped = QUICK.replace("loss.clip=500000&", "");
    let (gamed_job, gamed) = certify(&srv.url, &format!("{quick_unclipped}&{GAMED}"));
    let hid = honest["id"].as_str().unwrap().to_string();
    let gid = gamed["id"].as_str().unwrap().to_string();
    assert!((gamed["value_risk"]["confidence"].as_f64().unwrap() - 0.05).abs() < 1e-9);
    let gate = |cid: &str, q: &str| {
        let a = http(
            &srv.url,
            "GET",
            &format!("/certificates/{cid}/gate?{q}"),
            &[],
            b"",
        );
        check("GET", "/certificates/{id}/gate", &a);
        a
    };
    let verdict = |cid: &str, q: &str| {
        let a = gate(cid, q);
        assert_eq!(a.status, 200, "{q}: {}", String::from_utf8_lossy(&a.body));
        a.json()
    };

    // The honest certificate still fails at 0.05, and says with what trust.
    let f10 = "metric=value_risk.bound&max=0.05";
    let v = verdict(&hid, f10);
    assert_eq!(v["verdict"], "fail", "{v}");
    assert_eq!(v["confidence"], honest["value_risk"]["confidence"]);
    assert_eq!(v["assumptions"], json!(["iid_episodes"]));
    assert!(unmet(&v).is_empty(), "{v}");
    assert!(
        v["reason"]
            .as_str()
            .unwrap()
            .contains("assuming iid_episodes"),
        "{v}"
    );

    // The gamed certificate has a bound under 0.05, and is inconclusive for both reasons.
    let gamed_bound = gamed["value_risk"]["bound"].as_f64().unwrap();
    assert!(
        gamed_bound <= 0.05,
        "the game no longer games: {gamed_bound}"
    );
    let v = verdict(&gid, f10);
    assert_eq!(v["verdict"], "inconclusive", "{v}");
    assert_eq!(v["value"], gamed_bound);
    assert!(v["margin"].is_null(), "{v}");
    assert_eq!(v["assumptions"], json!(["iid_transitions"]));
    assert_eq!(unmet(&v), ["min_confidence", "assumptions"]);
    let reason = v["reason"].as_str().unwrap();
    assert!(
        reason.contains("confidence 0.05 < min_confidence 0.95"),
        "{reason}"
    );
    assert!(
        reason.contains("allow=iid_transitions accepts it"),
        "{reason}"
    );
    // Only a gate that accepts both lets it pass; a required clip refuses it again.
    let lax = format!("{f10}&min_confidence=0.01&allow=iid_transitions");
    assert_eq!(verdict(&gid, &lax)["verdict"], "pass");
    let v = verdict(&gid, &format!("{lax}&require=loss.clip:500000"));
    assert_eq!(v["verdict"], "inconclusive");
    assert_eq!(unmet(&v), ["config.loss.clip"]);
    assert!(
        v["reason"]
            .as_str()
            .unwrap()
            .contains("config.loss.clip = 1e15, required 500000")
    );
    // Strict mode: an inconclusive verdict is a 412 with the verdict.
    let a = gate(&gid, &format!("{f10}&strict=true"));
    assert_eq!(a.status, 412);
    // The job route gives the same verdict.
    let a = http(
        &srv.url,
        "GET",
        &format!("/jobs/{gamed_job}/gate?{f10}"),
        &[],
        b"",
    );
    check("GET", "/jobs/{id}/gate", &a);
    assert_eq!(a.json()["verdict"], "inconclusive");
    assert_eq!(a.json()["job_status"], "succeeded");

    // Required settings: numbers compared as numbers, repeatable and comma-separated.
    let v = verdict(
        &hid,
        "metric=value_risk.bound&max=1&require=loss.clip:5e5,sample_unit:episode&require=seed:0",
    );
    assert_eq!(v["verdict"], "pass", "{v}");
    assert_eq!(v["requirements"].as_array().unwrap().len(), 5);
    let v = verdict(
        &hid,
        "metric=value_risk.bound&max=1&require=sample_unit:transition",
    );
    assert_eq!(v["verdict"], "inconclusive");
    assert_eq!(unmet(&v), ["config.sample_unit"]);
    let v = verdict(&hid, "metric=value_risk.bound&max=1&min_confidence=0.99");
    assert_eq!(v["verdict"], "inconclusive");
    assert_eq!(unmet(&v), ["min_confidence"]);
    // A policy statement's confidence is 1 − its δ.
    let v = verdict(
        &hid,
        "metric=policy.failure_rate_upper_bound&max=1&min_confidence=0.975",
    );
    assert_eq!(v["verdict"], "pass", "{v}");

    // Refusals: 400 naming the metric or parameter, whatever the certificate.
    for (q, says) in [
        (
            "metric=value_risk.test&max=1",
            "`value_risk.test` is not a statement",
        ),
        (
            "metric=value_risk.train&max=1",
            "`value_risk.train` is not a statement",
        ),
        (
            "metric=value_risk.empirical&max=1",
            "`value_risk.empirical`",
        ),
        ("metric=value_risk.nothing&max=1", "`value_risk.nothing`"),
        ("metric=policy.mean_return&min=0", "`policy.mean_return`"),
        (
            "metric=policy.return_lower_bound&max=1",
            "gate it with `min`",
        ),
        ("metric=value_risk.bound&min=0", "gate it with `max`"),
        ("metric=value_risk.bound", "`max`"),
        (
            "metric=value_risk.bound&max=1&min_confidence=1.5",
            "min_confidence",
        ),
        // No statement holds surely: a certificate at δ = 1e-300 states confidence 1.0.
        (
            "metric=value_risk.bound&max=1&min_confidence=1",
            "no statement holds with probability 1",
        ),
        (
            "metric=value_risk.bound&max=1&require=loss.clip",
            "KEY:VALUE",
        ),
        // An unknown parameter is named with the route's own and the closest of them.
        (
            "metric=value_risk.bound&maxx=1",
            "unknown query parameter `maxx`; did you mean `max`? this route takes",
        ),
        // A setting no certificate has (a typo) would leave the gate inconclusive forever.
        (
            "metric=value_risk.bound&max=1&require=loss.clp:500000",
            "did you mean `loss.clip`",
        ),
        (
            "metric=value_risk.bound&max=1&allow=iid%20transitions",
            "`allow`",
        ),
        ("policy=staging", "no gate policy `staging`"),
        ("policy=prod&max=1", "drop `max`"),
        ("policy=prod&min_confidence=0.01", "drop `min_confidence`"),
    ] {
        for cid in [hid.as_str(), "no-such-certificate"] {
            let a = gate(cid, q);
            assert_eq!(a.status, 400, "{q}: {}", String::from_utf8_lossy(&a.body));
            let detail = a.json()["detail"].as_str().unwrap().to_string();
            assert!(detail.contains(says), "{q}: {detail}");
        }
    }

    // Named policies: the operator's gate; the (stricter) Ant-v4 override of `prod`
    // applies, and Ant's looser target is a policy of its own name.
    let bound = honest["value_risk"]["bound"].as_f64().unwrap();
    let v = verdict(&hid, "policy=prod");
    assert_eq!(v["policy"], "prod");
    assert_eq!(v["target"], 0.04);
    assert!(unmet(&v).is_empty(), "{v}");
    assert_eq!(
        v["verdict"],
        if bound <= 0.04 { "pass" } else { "fail" },
        "{v}"
    );
    let v = verdict(&hid, "policy=prod-ant");
    assert_eq!(
        (v["policy"].clone(), v["target"].clone()),
        (json!("prod-ant"), json!(0.9))
    );
    assert_eq!(
        v["verdict"],
        if bound <= 0.9 { "pass" } else { "fail" },
        "{v}"
    );
    let v = verdict(&gid, "policy=prod");
    assert_eq!(v["verdict"], "inconclusive");
    assert_eq!(
        unmet(&v),
        [
            "min_confidence",
            "assumptions",
            "config.loss.clip",
            "config.sample_unit"
        ]
    );
    let v = verdict(&hid, "policy=failures");
    assert!(unmet(&v).is_empty(), "{v}");
    assert_ne!(v["verdict"], "inconclusive", "{v}");
    // A statement this certificate does not make (no incumbent): inconclusive.
    let v = verdict(&hid, "policy=no-regression&incumbent=some-certificate");
    assert_eq!(v["verdict"], "inconclusive");
    assert!(v["reason"].as_str().unwrap().contains("comparison"), "{v}");

    // Flagger: the same requirements in the metadata, or a policy name.
    let hook = |meta: Value| {
        let body = json!({"name": "podinfo", "namespace": "test", "phase": "Progressing",
            "metadata": meta});
        let a = http(
            &srv.url,
            "POST",
            "/gate/flagger",
            &[("Content-Type", "application/json")],
            body.to_string().as_bytes(),
        );
        check("POST", "/gate/flagger", &a);
        a
    };
    let a = hook(json!({"certificate_id": gid, "metric": "value_risk.bound", "max": "0.05"}));
    assert_eq!(a.status, 412);
    assert_eq!(a.json()["verdict"], "inconclusive");
    let a = hook(
        json!({"certificate_id": gid, "metric": "value_risk.bound", "max": "0.05",
        "min_confidence": "0.01", "allow": "iid_transitions"}),
    );
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    let a = hook(
        json!({"certificate_id": gid, "metric": "value_risk.bound", "max": "0.05",
        "min_confidence": "0.01", "allow": "iid_transitions", "require": "loss.clip:500000,sample_unit:episode"}),
    );
    assert_eq!(a.status, 412);
    assert_eq!(unmet(&a.json()), ["config.loss.clip", "config.sample_unit"]);
    let a = hook(json!({"certificate_id": gid, "policy": "prod"}));
    assert_eq!(a.status, 412);
    assert_eq!(a.json()["policy"], "prod");
    let a = hook(json!({"certificate_id": hid, "policy": "prod-ant"}));
    assert_eq!(a.status, if bound <= 0.9 { 200 } else { 412 });
    let a = hook(json!({"certificate_id": "gone", "policy": "prod"}));
    assert_eq!(a.status, 412);
    assert_eq!(a.json()["verdict"], "inconclusive");
    for (meta, says) in [
        (
            json!({"certificate_id": hid, "policy": "staging"}),
            "no gate policy `staging`",
        ),
        (
            json!({"certificate_id": hid, "metric": "value_risk.test", "max": "1"}),
            "`value_risk.test`",
        ),
        (
            json!({"certificate_id": hid, "policy": "prod", "max": "1"}),
            "drop `max`",
        ),
    ] {
        let a = hook(meta.clone());
        assert_eq!(a.status, 400, "{meta}");
        let detail = a.json()["detail"].as_str().unwrap().to_string();
        assert!(
            detail.starts_with("metadata: ") && detail.contains(says),
            "{detail}"
        );
    }

    // The CLI a CI step runs: the same requirements as flags, or --policy.
    let cli = |args: &[&str]| {
        let mut argv = vec!["gate", "--url", srv.url.as_str(), "--certificate"];
        argv.extend_from_slice(args);
        riskcert(&argv)
    };
    let o = cli(&[&gid, "--metric", "value_risk.bound", "--max", "0.05"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).starts_with("INCONCLUSIVE: "), "{}", text(&o));
    assert!(text(&o).contains("min_confidence 0.95"), "{}", text(&o));
    let o = cli(&[
        &gid,
        "--metric",
        "value_risk.bound",
        "--max",
        "0.05",
        "--min-confidence",
        "0.01",
        "--allow",
        "iid_transitions",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let o = cli(&[
        &gid,
        "--metric",
        "value_risk.bound",
        "--max",
        "0.05",
        "--min-confidence",
        "0.01",
        "--allow",
        "iid_transitions",
        "--require",
        "loss.clip:500000",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let o = cli(&[&hid, "--metric", "value_risk.bound", "--max", "0.05"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let o = cli(&[&gid, "--policy", "prod", "--json"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["policy"], "prod");
    let o = cli(&[&hid, "--policy", "staging"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("no gate policy `staging`"),
        "{}",
        text(&o)
    );
}

/// Without `--gate-policies`, a policy name is a 400 saying the server has none.
/// A gate is read exactly as written: a parameter that takes one value given twice
/// (`max=0.01&max=0.9`: the last would loosen the gate, `strict=true&strict=false` defeat
/// `curl --fail`) is a `400`, as are an unknown key or a repeated key in Flagger's metadata
/// (a typo such as `requires` would drop a requirement). The repeatable `allow` and
/// `require` stay repeatable; every refusal comes before the certificate is looked up.
#[test]
fn gates_refuse_repeated_and_unknown_parameters() {
    let dir = temp_dir("gates-repeats");
    let srv = Server::start(&dir, &[]);
    let gate = "/certificates/x/gate?metric=value_risk.bound";
    for (query, key) in [
        ("&max=0.01&max=0.9", "max"),
        ("&max=0.01&strict=true&strict=false", "strict"),
        (
            "&max=0.01&min_confidence=0.99&min_confidence=0.5",
            "min_confidence",
        ),
        ("&max=0.01&metric=value_risk.test", "metric"),
    ] {
        let a = http(&srv.url, "GET", &format!("{gate}{query}"), &[], b"");
        let says = format!("`{key}` is given more than once");
        assert_refused(&a, 400, &says, query);
    }
    let repeatable = format!(
        "{gate}&max=0.01&require=loss.clip:1&require=stride:5&allow=iid_transitions&allow=iid_episodes"
    );
    assert_eq!(http(&srv.url, "GET", &repeatable, &[], b"").status, 404);

    let hook = |metadata: &str| {
        let body = format!(
            r#"{{"name": "c", "namespace": "n", "phase": "pre-rollout", "metadata": {metadata}}}"#
        );
        let ct = [("Content-Type", "application/json")];
        http(&srv.url, "POST", "/gate/flagger", &ct, body.as_bytes())
    };
    let known = r#"{"certificate_id": "x", "metric": "value_risk.bound", "max": "0.05"}"#;
    assert_eq!(hook(known).status, 412);
    for (metadata, says) in [
        (
            r#"{"certificate_id": "x", "metric": "value_risk.bound", "max": "0.05", "requires": "loss.clip:1"}"#,
            "`requires`",
        ),
        (
            r#"{"certificate_id": "x", "metric": "value_risk.bound", "max": "0.01", "max": "0.9"}"#,
            "`metadata.max` appears twice",
        ),
    ] {
        assert_refused(&hook(metadata), 400, says, metadata);
    }
    // A JSON array is no webhook, even one whose items serde could read as the fields; the
    // answer names no internal type.
    let ct = [("Content-Type", "application/json")];
    for body in [
        format!(r#"["c", "n", "pre-rollout", {known}]"#),
        "[]".to_string(),
    ] {
        let a = http(&srv.url, "POST", "/gate/flagger", &ct, body.as_bytes());
        assert_refused(&a, 400, "must be a JSON object", &body);
        assert!(!String::from_utf8_lossy(&a.body).contains("FlaggerHook"));
    }
    // Flagger posts JSON: a form or text body, or none declared, is a 415.
    let body = format!(r#"{{"name": "c", "metadata": {known}}}"#);
    for ct in [
        &[("Content-Type", "text/plain")][..],
        &[("Content-Type", "application/x-www-form-urlencoded")][..],
        &[][..],
    ] {
        let a = http(&srv.url, "POST", "/gate/flagger", ct, body.as_bytes());
        assert_refused(&a, 415, "application/json", &format!("{ct:?}"));
        check("POST", "/gate/flagger", &a);
    }
}

#[test]
fn policy_without_a_file_is_400() {
    let dir = temp_dir("gates-nofile");
    let srv = Server::start(&dir, &[]);
    let a = http(
        &srv.url,
        "GET",
        "/certificates/x/gate?policy=prod",
        &[],
        b"",
    );
    assert_eq!(a.status, 400);
    let detail = a.json()["detail"].as_str().unwrap().to_string();
    assert!(
        detail.contains("`prod`") && detail.contains("--gate-policies"),
        "{detail}"
    );
}

/// A malformed `--gate-policies` file (or `RISKCERT_GATE_POLICIES`) stops start-up with exit
/// 2, naming the file and the problem; nothing listens.
#[test]
fn malformed_policy_file_stops_start_up() {
    let dir = temp_dir("gates-bad");
    let cases = [
        ("syntax.json", "{\"policies\": {", "EOF"),
        (
            "estimate.json",
            r#"{"policies": {"prod": {"metric": "value_risk.test", "max": 0.05}}}"#,
            "gate policy `prod`: metric `value_risk.test` is not a statement",
        ),
        (
            "typo.json",
            r#"{"policies": {"prod": {"metric": "value_risk.bound", "max": 0.05, "min_confidense": 0.9}}}"#,
            "unknown field `min_confidense`",
        ),
    ];
    for (name, body, says) in cases {
        let file = dir.join(name);
        std::fs::write(&file, body).unwrap();
        for via_env in [false, true] {
            let mut cmd = Command::new(env!("CARGO_BIN_EXE_riskcert"));
            cmd.args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
                .arg(dir.join("data"))
                .env_remove("RISKCERT_GATE_POLICIES");
            if via_env {
                cmd.env("RISKCERT_GATE_POLICIES", &file);
            } else {
                cmd.arg("--gate-policies").arg(&file);
            }
            let o = cmd.output().unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{name}: {err}");
            assert!(err.contains(&file.display().to_string()), "{name}: {err}");
            assert!(err.contains(says), "{name}: {err}");
            assert!(!String::from_utf8_lossy(&o.stdout).contains("listening"));
        }
    }
    let o = riskcert(&["serve", "--gate-policies", "/nonexistent/policies.json"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("/nonexistent/policies.json"),
        "{}",
        text(&o)
    );
}

/// Settings that make `riskcert certify` on the example take a second or two.
const QUICK_SETS: &[&str] = &[
    "loss.clip=500000",
    "preset=paper",
    "episode_order=shuffled",
    "stages=2",
    "train.epochs=2",
    "baselines=false",
];

fn certify_gate(extra_sets: &[&str], gate: &str) -> Output {
    let validation = example_validation();
    let mut args = vec!["certify", validation.to_str().unwrap()];
    for s in QUICK_SETS.iter().chain(extra_sets) {
        args.extend(["--set", *s]);
    }
    args.extend(["--gate", gate]);
    riskcert(&args)
}

/// `certify --gate` exits by verdict: 0 pass, 1 fail, 2 inconclusive; the requirement words
/// are applied to the local certificate (defaults: confidence ≥ 0.95, i.i.d. episodes only).
#[test]
fn certify_gate_exit_codes() {
    let o = certify_gate(&[], "value_risk.bound<=1");
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(
        text(&o).contains("gate: PASS: value_risk.bound = "),
        "{}",
        text(&o)
    );
    assert!(
        text(&o).contains("with confidence 0.965, assuming iid_episodes"),
        "{}",
        text(&o)
    );
    let o = certify_gate(&[], "value_risk.bound<=0.000001");
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("gate: FAIL: "), "{}", text(&o));
    let o = certify_gate(
        &[],
        "value_risk.bound<=1 min_confidence=0.99 require=loss.clip:500000",
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("gate: INCONCLUSIVE: ")
            && text(&o).contains("confidence 0.965 < min_confidence 0.99"),
        "{}",
        text(&o)
    );
    // The F10 game: inconclusive by default, for the two reasons.
    let gamed = [
        "loss.clip=1e15",
        "sample_unit=transition",
        "delta=0.9",
        "delta_mc=0.05",
    ];
    let o = certify_gate(&gamed, "value_risk.bound<=0.05");
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    for says in [
        "min_confidence 0.95",
        "iid_transitions, which the gate does not allow",
    ] {
        assert!(text(&o).contains(says), "{says}: {}", text(&o));
    }
    let o = certify_gate(
        &["sample_unit=transition"],
        "value_risk.bound<=1 allow=iid_transitions require=loss.clip:5e5",
    );
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
}

/// A gate that is not well formed — a bad condition, a metric that is not a statement, a
/// bound on the wrong side — exits 2 before certifying (no summary, no certificate written),
/// naming the metric.
#[test]
fn certify_bad_gate_exits_2_first() {
    let tmp = TempDir::new("gate");
    let out = tmp.join("certificate.json");
    for (gate, says) in [
        ("value_risk.bound<0.05", "<="),
        (
            "value_risk.test<=0.05",
            "`value_risk.test` is not a statement",
        ),
        (
            "nonexistent.metric<=1",
            "`nonexistent.metric` is not a statement",
        ),
        ("policy.return_lower_bound<=1", "gate it with `min`"),
        ("value_risk.bound<=1 min_confidence=high", "min_confidence"),
    ] {
        let o = riskcert(&[
            "certify",
            example_validation().to_str().unwrap(),
            "--gate",
            gate,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{gate}: {}", text(&o));
        assert!(text(&o).contains(says), "{gate}: {}", text(&o));
        assert!(!text(&o).contains("failure rate"), "{}", text(&o));
        assert!(!out.exists());
    }
}

/// `riskcert gate`: argument errors, metrics that are not statements, a URL with
/// credentials (never echoed) and an unreachable server exit 2, and the message says what
/// was wrong (`""` = any message).
#[test]
fn gate_command_errors_exit_2() {
    const LOCAL: &str = "http://127.0.0.1:9"; // nothing listens on discard: connection refused
    let cases: &[(&str, &[&str], &str)] = &[
        (
            "both --max and --min",
            &[
                "--metric",
                "value_risk.bound",
                "--job",
                "j",
                "--max",
                "1",
                "--min",
                "0",
            ],
            "",
        ),
        (
            "neither --certificate nor --job",
            &["--metric", "value_risk.bound", "--max", "1"],
            "",
        ),
        (
            "--wait only makes sense for a job",
            &[
                "--metric",
                "value_risk.bound",
                "--certificate",
                "c",
                "--max",
                "1",
                "--wait",
                "1s",
            ],
            "",
        ),
        (
            "not a number",
            &[
                "--metric",
                "value_risk.bound",
                "--certificate",
                "c",
                "--max",
                "abc",
            ],
            "abc",
        ),
        (
            "no target",
            &["--metric", "value_risk.bound", "--certificate", "c"],
            "--max",
        ),
        (
            "no metric and no policy",
            &["--certificate", "c", "--max", "1"],
            "--metric",
        ),
        (
            "an estimate is not a statement",
            &[
                "--metric",
                "value_risk.test",
                "--certificate",
                "c",
                "--max",
                "1",
            ],
            "`value_risk.test` is not a statement",
        ),
        (
            "a lower bound under a maximum",
            &[
                "--metric",
                "policy.return_lower_bound",
                "--certificate",
                "c",
                "--max",
                "1",
            ],
            "--min",
        ),
        (
            "a bad requirement",
            &[
                "--metric",
                "value_risk.bound",
                "--certificate",
                "c",
                "--max",
                "1",
                "--require",
                "loss.clip",
            ],
            "KEY:VALUE",
        ),
        (
            "--policy with a metric",
            &[
                "--policy",
                "prod",
                "--metric",
                "value_risk.bound",
                "--certificate",
                "c",
            ],
            "--metric",
        ),
        (
            "no TLS in this client",
            &[
                "--metric",
                "value_risk.bound",
                "--certificate",
                "c",
                "--max",
                "1",
                "--url",
                "https://127.0.0.1:9",
            ],
            "https is not supported",
        ),
        (
            "credentials in the URL (never echoed)",
            &[
                "--metric",
                "value_risk.bound",
                "--certificate",
                "c",
                "--max",
                "1",
                "--url",
                "http://user:hunter2@127.0.0.1:9",
            ],
            "--token",
        ),
        (
            "unreachable server",
            &[
                "--metric",
                "value_risk.bound",
                "--certificate",
                "c",
                "--max",
                "-1",
            ],
            "127.0.0.1:9",
        ),
    ];
    for (what, args, says) in cases {
        let mut argv = vec!["gate"];
        if !args.contains(&"--url") {
            argv.extend(["--url", LOCAL]);
        }
        argv.extend_from_slice(args);
        let o = riskcert(&argv);
        assert_eq!(o.status.code(), Some(2), "{what}: {}", text(&o));
        assert!(text(&o).contains(says), "{what}: {}", text(&o));
        assert!(!text(&o).contains("hunter2"), "{what}: {}", text(&o));
    }
}
