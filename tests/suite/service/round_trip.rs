//! A job's life over HTTP: the example round trip, multipart and MCAP uploads, the same input
//! giving the same certificate, cancellation and bad settings.

use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::support::ant_fixture;
use crate::support::bin::riskcert;
use crate::support::paths::example_validation;
use crate::support::server::{
    Answer, QUICK, SLOW, Server, TINY, assert_nothing_stored, check, detail, gate_cli, get_json,
    http, submit_example, submit_multipart, temp_dir, tiny_rollouts, wait_job, wait_terminal,
};

/// The whole life of a job on the shipped example: 202 + Location, progress, success, the
/// certificate (schema-valid), its portion rows, gates (pass, fail, strict 412, job gate),
/// the `riskcert gate` CLI, idempotent replays, metrics; every answer as openapi.yaml says.
#[test]
fn example_job_round_trip() {
    let dir = temp_dir("roundtrip");
    let srv = Server::start(&dir, &[]);
    let a = submit_example(&srv.url, QUICK, &[("Idempotency-Key", "example-1")]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    let job = a.json();
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(a.header("location"), Some(format!("/jobs/{id}").as_str()));
    // A worker woken by the new job may claim it before the 202 is written.
    assert!(
        job["status"] == "queued" || job["status"] == "running",
        "{job}"
    );
    assert_eq!(job["input"]["episodes"], 56);

    // Same key, same bytes and settings: the same job. Same key, other settings: 422.
    let again = submit_example(&srv.url, QUICK, &[("Idempotency-Key", "example-1")]);
    assert_eq!(again.status, 202);
    assert_eq!(again.json()["id"], id.as_str());
    assert_eq!(again.header("idempotent-replayed"), Some("true"));
    let other = submit_example(
        &srv.url,
        &format!("{QUICK}&seed=7"),
        &[("Idempotency-Key", "example-1")],
    );
    assert_eq!(
        other.status,
        422,
        "{}",
        String::from_utf8_lossy(&other.body)
    );
    check("POST", "/jobs", &other);

    let done = wait_terminal(&srv.url, &id, Duration::from_secs(180));
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 1);
    assert!(
        done["progress"].is_null(),
        "a finished job has no progress: {done}"
    );
    let a = http(&srv.url, "GET", &format!("/jobs/{id}"), &[], b"");
    check("GET", "/jobs/{id}", &a);
    let cid = done["certificate_id"].as_str().unwrap().to_string();

    let a = http(&srv.url, "GET", &format!("/certificates/{cid}"), &[], b"");
    assert_eq!(a.status, 200);
    check("GET", "/certificates/{id}", &a);
    let cert = a.json();
    assert_eq!(cert["id"], cid.as_str());
    assert_eq!(cert["job_id"], id.as_str());
    let bound = cert["value_risk"]["bound"].as_f64().unwrap();

    let a = http(
        &srv.url,
        "GET",
        &format!("/certificates/{cid}/portions"),
        &[],
        b"",
    );
    check("GET", "/certificates/{id}/portions", &a);
    let portions = a.json();
    let stated = cert["value_risk"]["portions"].as_array().unwrap();
    let rows = portions["items"].as_array().unwrap();
    assert_eq!(rows.len(), stated.len());
    for (r, s) in rows.iter().zip(stated) {
        assert_eq!(r["b_t"], s["b_t"]);
        assert_eq!(r["kl"], s["kl"]);
    }

    let gate = |q: &str| {
        http(
            &srv.url,
            "GET",
            &format!("/certificates/{cid}/gate?{q}"),
            &[],
            b"",
        )
    };
    let pass = gate("metric=value_risk.bound&max=1");
    assert_eq!(pass.status, 200);
    check("GET", "/certificates/{id}/gate", &pass);
    let v = pass.json();
    assert_eq!(v["verdict"], "pass");
    assert!((v["margin"].as_f64().unwrap() - (1.0 - bound)).abs() < 1e-12);
    let fail = gate("metric=value_risk.bound&max=0.0000001");
    assert_eq!(fail.json()["verdict"], "fail");
    let strict = gate("metric=value_risk.bound&max=0.0000001&strict=true");
    assert_eq!(strict.status, 412);
    check("GET", "/certificates/{id}/gate", &strict);
    // A path that is not a statement of the certificate is refused (it was inconclusive
    // before gates took statements only).
    let missing = gate("metric=value_risk.nothing&max=1");
    assert_eq!(missing.status, 400);
    check("GET", "/certificates/{id}/gate", &missing);
    assert_eq!(gate("metric=value_risk.bound").status, 400);
    let jg = http(
        &srv.url,
        "GET",
        &format!("/jobs/{id}/gate?metric=value_risk.bound&max=1"),
        &[],
        b"",
    );
    check("GET", "/jobs/{id}/gate", &jg);
    assert_eq!(jg.json()["verdict"], "pass");

    // The CLI a CI step runs: exit 0 pass, 1 fail.
    let cli = |max: &str| {
        Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args([
                "gate",
                "--url",
                &srv.url,
                "--job",
                &id,
                "--metric",
                "value_risk.bound",
                "--max",
                max,
            ])
            .output()
            .unwrap()
    };
    let o = cli("1");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert_eq!(cli("0.0000001").status.code(), Some(1));
    // `--wait` follows a job that was just submitted until it has a certificate.
    let next = submit_example(&srv.url, &format!("{QUICK}&seed=5"), &[]);
    let next = next.json()["id"].as_str().unwrap().to_string();
    gate_cli(&srv.url, &next, "3m", 0, "PASS");

    // Flagger webhook: 200 lets the canary proceed, 412 halts it.
    let hook = |max: &str| {
        let body = serde_json::json!({"name": "podinfo", "namespace": "test", "phase": "Progressing",
            "metadata": {"certificate_id": cid, "metric": "value_risk.bound", "max": max}});
        http(
            &srv.url,
            "POST",
            "/gate/flagger",
            &[("Content-Type", "application/json")],
            body.to_string().as_bytes(),
        )
    };
    assert_eq!(hook("1").status, 200);
    let halted = hook("0.0000001");
    assert_eq!(halted.status, 412);
    check("POST", "/gate/flagger", &halted);

    let list = http(&srv.url, "GET", "/jobs?status=succeeded", &[], b"");
    check("GET", "/jobs", &list);
    assert_eq!(list.json()["items"].as_array().unwrap().len(), 2);
    let certs = http(&srv.url, "GET", "/certificates", &[], b"");
    check("GET", "/certificates", &certs);
    assert_eq!(certs.json()["items"].as_array().unwrap().len(), 2);
    assert_eq!(
        http(&srv.url, "GET", "/jobs?status=bogus", &[], b"").status,
        400
    );
    assert_eq!(
        http(&srv.url, "GET", "/jobs/does-not-exist", &[], b"").status,
        404
    );

    let m = http(&srv.url, "GET", "/metrics", &[], b"");
    assert_eq!(m.status, 200);
    let text = String::from_utf8_lossy(&m.body).to_string();
    assert!(
        text.contains("riskcert_jobs{state=\"succeeded\"} 2"),
        "{text}"
    );
    assert!(
        text.contains("riskcert_job_duration_seconds_count{state=\"succeeded\"} 2"),
        "{text}"
    );
    assert!(text.contains("route=\"/jobs/{id}\""), "{text}");
    assert!(!text.contains(&id), "job ids must not be metric labels");
    for (p, t) in [
        ("/livez", "/livez"),
        ("/readyz", "/readyz"),
        ("/metrics", "/metrics"),
        ("/ui/", "/ui/"),
        ("/ui/certificates/x", "/ui/certificates/{id}"),
        ("/ui/assets/app.js", "/ui/assets/{file}"),
    ] {
        let a = http(&srv.url, "GET", p, &[], b"");
        assert_eq!(a.status, 200, "{p}");
        check("GET", t, &a);
    }
    let home = http(&srv.url, "GET", "/", &[], b"");
    assert_eq!((home.status, home.header("location")), (303, Some("/ui/")));
    crate::support::openapi::validate_response("GET", "/", 303, "", &Value::Null).unwrap();
    // GET /policies: the example's policy, with both certificates and the newest first.
    let policies = http(&srv.url, "GET", "/policies", &[], b"");
    check("GET", "/policies", &policies);
    let policies = policies.json();
    let newest = &certs.json()["items"][0];
    assert_eq!(policies["items"].as_array().unwrap().len(), 1, "{policies}");
    let p = &policies["items"][0];
    assert_eq!(p["policy_id"], newest["policy_id"]);
    assert_eq!(p["certificates"], 2);
    assert_eq!(p["latest"]["id"], newest["id"]);
    assert_eq!(p["latest"]["bound"], newest["bound"]);
    assert_eq!(policies["truncated"], false);
}

/// The Ant fixture as multipart (validation + test + a JSON config part): the certificate
/// records both inputs and the config part's settings.
#[test]
fn ant_fixture_multipart() {
    let Some((validation, test)) = ant_fixture() else {
        eprintln!("skipped: ../shared/fixtures/ant-redq-100k is absent (set RISKCERT_SHARED)");
        return;
    };
    let dir = temp_dir("ant");
    let srv = Server::start(&dir, &[]);
    let (validation, test) = (
        std::fs::read(&validation).unwrap(),
        std::fs::read(&test).unwrap(),
    );
    let a = submit_multipart(&srv.url, "seed=3", &[
        (
            "validation",
            Some("validation.jsonl.gz"),
            "application/x-ndjson",
            &validation,
        ),
        ("test", Some("test.jsonl.gz"), "application/x-ndjson", &test),
        (
            "config",
            None,
            "application/json",
            br#"{"preset": "paper", "stages": 2, "loss": {"clip": 500000}, "train": {"epochs": 2}}"#,
        ),
    ]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_str().unwrap().to_string();
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(300));
    assert_eq!(done["status"], "succeeded", "{done}");
    let cert = get_json(
        &srv.url,
        &format!("/certificates/{}", done["certificate_id"].as_str().unwrap()),
        200,
    );
    assert_eq!(cert["input"]["episodes"], 100);
    assert_eq!(cert["input"]["test"]["episodes"], 100);
    assert_eq!(cert["config"]["seed"], 3);
    assert_eq!(cert["config"]["loss"]["clip"].as_f64(), Some(500000.0));
    assert!(cert["value_risk"]["test"].as_f64().is_some());
}

/// POST `rollouts` (JSONL) as the `validation` part, with one more part (name, filename,
/// content type, bytes), under the [`TINY`] settings.
fn submit_validation_and(
    url: &str,
    rollouts: &[u8],
    part: (&str, Option<&str>, &str, &[u8]),
) -> Answer {
    let validation = (
        "validation",
        Some("v.jsonl"),
        "application/x-ndjson",
        rollouts,
    );
    submit_multipart(url, TINY, &[validation, part])
}

/// `a` is a `422` whose problem detail says `says`.
fn assert_refused(a: &Answer, says: &str) {
    assert_eq!(a.status, 422, "{}", String::from_utf8_lossy(&a.body));
    assert!(detail(a).contains(says), "{}", detail(a));
}

/// Validity review F11 at the door: a test upload that repeats validation episodes step for
/// step, or a validation upload that repeats one of its own episodes (here with the fields
/// of the repeat in another order), is a `422` naming both episodes before anything is
/// stored: the submission keeps no step columns but digests each episode as it streams.
#[test]
fn uploads_repeating_episodes_are_refused_before_202() {
    let dir = temp_dir("dup-test");
    let srv = Server::start(&dir, &[]);
    let rollouts = tiny_rollouts(5);
    let a = submit_validation_and(
        &srv.url,
        &rollouts,
        ("test", Some("t.jsonl"), "application/x-ndjson", &rollouts),
    );
    assert_refused(&a, "test episode 0 repeats validation episode 0");
    let text = String::from_utf8(rollouts).unwrap();
    let third: serde_json::Map<String, Value> =
        serde_json::from_str(text.lines().nth(2).unwrap()).unwrap();
    let reordered: serde_json::Map<String, Value> = third.into_iter().rev().collect();
    let repeated = format!("{text}{}\n", Value::Object(reordered));
    let b = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}"),
        &[("Content-Type", "application/x-ndjson")],
        repeated.as_bytes(),
    );
    assert_refused(&b, "validation episode 24 repeats validation episode 2");
    assert_nothing_stored(&srv.url, &dir);
}

/// A key given twice, in the `config` part or in the upload's run metadata, is a `422`
/// naming it before anything is stored: serde_json alone would keep the last value, so the
/// settings a reviewer reads first would not be the ones certified.
#[test]
fn repeated_keys_in_config_or_metadata_are_refused_before_202() {
    let dir = temp_dir("dup-keys");
    let srv = Server::start(&dir, &[]);
    let rollouts = tiny_rollouts(7);
    let a = submit_validation_and(
        &srv.url,
        &rollouts,
        (
            "config",
            None,
            "application/json",
            br#"{"policy": {"delta": 0.001, "delta": 0.5}}"#,
        ),
    );
    assert_refused(&a, "the key `policy.delta` appears twice");
    let with_metadata = [
        br#"{"metadata": {"env_id": "Ant-v4", "gamma": 0.99, "env_id": "Pendulum-v1"}}"#.as_slice(),
        b"\n",
        &rollouts,
    ]
    .concat();
    let b = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}"),
        &[("Content-Type", "application/x-ndjson")],
        &with_metadata,
    );
    assert_refused(&b, "the key `metadata.env_id` appears twice");
    assert!(!detail(&b).contains("wrong type"), "{}", detail(&b));
    assert_nothing_stored(&srv.url, &dir);
}

/// The `config` part and the run metadata are bounded while they parse, by bytes and by
/// the number of JSON values: a parsed value costs far more memory than its text (1 MiB of
/// nested objects in a `config` part took 550 MB, outside the validation slots; 8 MB of
/// metadata 2 GB before its 64 KiB check). Each is a `422` before anything is stored; a
/// realistic config (a certificate's own `config` block) still passes the count.
#[test]
fn config_and_metadata_are_bounded_while_they_parse() {
    let dir = temp_dir("bounded-json");
    let srv = Server::start(&dir, &[]);
    let rollouts = tiny_rollouts(7);
    let nested = format!(
        r#"{{"notes": [{}]}}"#,
        vec![r#"{"a":{"a":1}}"#; 2_000].join(",")
    );
    assert!(nested.len() < 64 << 10);
    let a = submit_validation_and(
        &srv.url,
        &rollouts,
        ("config", None, "application/json", nested.as_bytes()),
    );
    assert_refused(&a, "config part: more than 4096 JSON values");
    let big = format!(r#"{{"notes": "{}"}}"#, "n".repeat(70 << 10));
    let b = submit_validation_and(
        &srv.url,
        &rollouts,
        ("config", None, "application/json", big.as_bytes()),
    );
    assert_refused(&b, "the config part is over 65536 bytes");
    let zeros = vec!["0"; 40_000].join(",");
    let with_metadata = [
        format!(r#"{{"metadata": {{"env_id": "Ant-v4", "x": [{zeros}]}}}}"#).as_bytes(),
        b"\n",
        &rollouts,
    ]
    .concat();
    let c = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}"),
        &[("Content-Type", "application/x-ndjson")],
        &with_metadata,
    );
    assert_refused(
        &c,
        "more than 32768 JSON values (objects, arrays and scalars) at `metadata.x[",
    );
    assert_nothing_stored(&srv.url, &dir);
    // A certificate's whole `config` block is far inside the count.
    let cert = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "loss.clip=500000",
        "--set",
        "preset=paper",
        "--set",
        "stages=2",
        "--set",
        "train.epochs=1",
        "--json",
    ]);
    let config = serde_json::from_slice::<Value>(&cert.stdout).unwrap()["config"].to_string();
    assert!(riskcert::strict_json::from_slice_within(config.as_bytes(), 4_096).is_ok());
}

/// A typo in a query setting is a `422` naming it before the body is read: the refusal came
/// after the whole upload had streamed and been validated (here a body that is no upload at
/// all was refused for itself first).
#[test]
fn a_typo_in_a_setting_is_refused_before_the_body() {
    let dir = temp_dir("typo-first");
    let srv = Server::start(&dir, &[]);
    let a = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}&loss.clpi=5"),
        &[("Content-Type", "application/x-ndjson")],
        b"this is no upload",
    );
    assert_refused(
        &a,
        "unknown config key `loss.clpi`; did you mean `loss.clip`?",
    );
    assert_nothing_stored(&srv.url, &dir);
}

/// An MCAP upload (protobuf messages, zstd chunks) is certified like JSON: the job
/// succeeds and the certificate says `format: mcap` with the metadata record's env_id.
#[test]
fn mcap_upload_is_certified() {
    let dir = temp_dir("mcap");
    let srv = Server::start(&dir, &[]);
    let bytes = crate::support::mcap_files::generated_upload(24, 30);
    let a = http(
        &srv.url,
        "POST",
        &format!("/jobs?{TINY}"),
        &[("Content-Type", "application/x-mcap")],
        &bytes,
    );
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    let job = a.json();
    assert_eq!(job["input"]["format"], "mcap");
    let done = wait_terminal(
        &srv.url,
        job["id"].as_str().unwrap(),
        Duration::from_secs(120),
    );
    assert_eq!(done["status"], "succeeded", "{done}");
    let cert = get_json(
        &srv.url,
        &format!("/certificates/{}", done["certificate_id"].as_str().unwrap()),
        200,
    );
    assert_eq!(cert["input"]["format"], "mcap");
    assert_eq!(cert["input"]["episodes"], 24);
    assert_eq!(done["env_id"], "Toy-v0");
    assert_eq!(cert["input"]["metadata"]["env_id"], "Toy-v0");
}

/// The same bytes, settings and seed give the same certificate through the service (two
/// jobs, no idempotency key): every section but ids, times and timings is equal.
#[test]
fn same_input_same_certificate() {
    let dir = temp_dir("determinism");
    let srv = Server::start(&dir, &[]);
    let certs: Vec<Value> = (0..2)
        .map(|_| {
            submit_example(&srv.url, QUICK, &[]).json()["id"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|id| {
            let done = wait_terminal(&srv.url, &id, Duration::from_secs(180));
            assert_eq!(done["status"], "succeeded", "{done}");
            let cid = done["certificate_id"].as_str().unwrap();
            get_json(&srv.url, &format!("/certificates/{cid}"), 200)
        })
        .collect();
    assert_ne!(certs[0]["id"], certs[1]["id"]);
    let strip_seconds = |v: &Value| {
        let mut v = v.clone();
        if let Some(ps) = v["portions"].as_array_mut() {
            for p in ps {
                p.as_object_mut().unwrap().remove("seconds");
            }
        }
        v
    };
    for key in ["input", "config", "assumes", "baselines", "policy", "notes"] {
        assert_eq!(certs[0][key], certs[1][key], "{key} differs");
    }
    assert_eq!(
        strip_seconds(&certs[0]["value_risk"]),
        strip_seconds(&certs[1]["value_risk"]),
        "value_risk differs"
    );
}

/// Cancelling a running job stops its fit at the next check: it ends `cancelled` without a
/// certificate; a second cancel is 409, and a bad start-up value stops the binary with 2.
#[test]
fn cancel_running_job_and_bad_settings() {
    let dir = temp_dir("cancel");
    let srv = Server::start(&dir, &[]);
    let a = submit_example(&srv.url, SLOW, &[]);
    let id = a.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &id, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    // A gate that waits less than the job needs: inconclusive, exit 2, never a pass.
    gate_cli(&srv.url, &id, "1s", 2, "INCONCLUSIVE");
    let c = http(&srv.url, "POST", &format!("/jobs/{id}/cancel"), &[], b"");
    assert_eq!(c.status, 202);
    check("POST", "/jobs/{id}/cancel", &c);
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(30));
    assert_eq!(done["status"], "cancelled", "{done}");
    assert!(done["certificate_id"].is_null());
    let again = http(&srv.url, "POST", &format!("/jobs/{id}/cancel"), &[], b"");
    assert_eq!(again.status, 409);
    check("POST", "/jobs/{id}/cancel", &again);
    let g = http(
        &srv.url,
        "GET",
        &format!("/jobs/{id}/gate?metric=value_risk.bound&max=1&strict=true"),
        &[],
        b"",
    );
    assert_eq!(g.status, 412);
    assert_eq!(g.json()["verdict"], "inconclusive");

    for bad in [
        ["--concurrent-fits", "0"],
        ["--lease", "1s"],
        ["--max-upload-bytes", "lots"],
        ["--token", "short"],
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(&dir)
            .args(bad)
            .output()
            .unwrap();
        assert_eq!(
            o.status.code(),
            Some(2),
            "{bad:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            String::from_utf8_lossy(&o.stderr)
                .contains(bad[0].trim_start_matches('-').split('-').next().unwrap())
                || !o.stderr.is_empty()
        );
    }
}

/// `GET /certificates/{id}/portions` holds the statements of every chain the job fitted:
/// under the default selection each chain candidate's (the chosen one or not), `chain`
/// naming it, row for row as the certificate states them. (The list held the headline's
/// chain alone, and so was empty whenever a fixed predictor was the headline.)
#[test]
fn portions_list_every_fitted_chain() {
    let dir = temp_dir("portions");
    let srv = Server::start(&dir, &[]);
    let a = http(
        &srv.url,
        "POST",
        "/jobs?loss.clip=100&stages=2&train.epochs=1&model.hidden=16,16&baselines=false",
        &[("Content-Type", "application/x-ndjson")],
        &tiny_rollouts(11),
    );
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_str().unwrap().to_string();
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(120));
    assert_eq!(done["status"], "succeeded", "{done}");
    let cid = done["certificate_id"].as_str().unwrap();
    let cert = get_json(&srv.url, &format!("/certificates/{cid}"), 200);
    assert_eq!(cert["config"]["method"], "select", "{}", cert["config"]);
    let a = http(
        &srv.url,
        "GET",
        &format!("/certificates/{cid}/portions"),
        &[],
        b"",
    );
    check("GET", "/certificates/{id}/portions", &a);
    let rows = a.json()["items"].as_array().unwrap().clone();
    let chains: Vec<&Value> = cert["value_risk"]["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["portions"].as_array().is_some_and(|p| !p.is_empty()))
        .collect();
    assert!(
        chains.len() >= 2,
        "recursive and nr-i: {}",
        cert["value_risk"]
    );
    let mut expected = 0;
    for c in &chains {
        let name = c["method"].as_str().unwrap();
        let stored: Vec<&Value> = rows.iter().filter(|r| r["chain"] == name).collect();
        let stated = c["portions"].as_array().unwrap();
        assert_eq!(stored.len(), stated.len(), "{name}: {rows:?}");
        for (r, s) in stored.iter().zip(stated) {
            assert_eq!(
                (&r["index"], &r["b_t"], &r["kl"]),
                (&s["index"], &s["b_t"], &s["kl"])
            );
        }
        expected += stated.len();
    }
    assert_eq!(rows.len(), expected, "{rows:?}");
}
