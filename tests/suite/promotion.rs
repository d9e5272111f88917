//! A promotion through the real service (black-box): certify an incumbent, certify a
//! candidate with `POST /jobs?incumbent=CERTIFICATE_ID`, gate the comparison over HTTP and
//! through the Flagger snippet of docs/gates.md; an unknown incumbent is 404 and one whose
//! upload is gone 409, with nothing stored; an upload deleted after the 202 fails the job.

use std::path::Path;
use std::time::Duration;

use serde_json::{Value, json};
use yaml_rust2::YamlLoader;

use crate::support::server::{
    Answer, QUICK, SLOW, Server, check, get_json, http, temp_dir, tiny_rollouts, wait_job,
    wait_terminal,
};
use crate::support::{example_test, example_validation};

/// The declared return range of the example rollouts, for both policies.
const RANGE: &str = "return_range=-1000,6000";

fn post_rollouts(url: &str, body: &[u8], query: &str, extra: &[(&str, &str)]) -> Answer {
    let mut headers = vec![("Content-Type", "application/x-ndjson")];
    headers.extend_from_slice(extra);
    http(url, "POST", &format!("/jobs?{query}"), &headers, body)
}

/// The JSONL rollouts `text` (one episode a line, its flags those of its end) with every
/// episode longer than `steps` cut to its first `steps` steps: truncated there, its next
/// observation the final one.
fn truncated_episodes(text: &str, steps: usize) -> Vec<u8> {
    let mut out = String::new();
    for line in text.lines() {
        let mut v: Value = serde_json::from_str(line).unwrap();
        if v["rewards"].as_array().is_some_and(|r| r.len() > steps) {
            v["final_observation"] = v["observations"][steps].clone();
            for k in ["observations", "actions", "rewards"] {
                v[k].as_array_mut().unwrap().truncate(steps);
            }
            v["terminated"] = json!(false);
            v["truncated"] = json!(true);
        }
        out.push_str(&v.to_string());
        out.push('\n');
    }
    out.into_bytes()
}

fn jobs_count(url: &str) -> usize {
    get_json(url, "/jobs?limit=100", 200)["items"]
        .as_array()
        .unwrap()
        .len()
}

/// Submit and wait for success; (job id, certificate).
fn certified(url: &str, body: &[u8], query: &str) -> (String, Value) {
    let a = post_rollouts(url, body, query, &[]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    let id = a.json()["id"].as_str().unwrap().to_string();
    let done = wait_terminal(url, &id, Duration::from_secs(300));
    assert_eq!(done["status"], "succeeded", "{done}");
    let cid = done["certificate_id"].as_str().unwrap();
    (id, get_json(url, &format!("/certificates/{cid}"), 200))
}

/// The Flagger Canary of docs/gates.md: (webhook path, type, metadata as strings).
fn flagger_snippet() -> (String, String, serde_json::Map<String, Value>) {
    let doc = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/gates.md"))
        .unwrap();
    let block = doc
        .split("```yaml\n")
        .skip(1)
        .map(|b| b.split("```").next().unwrap())
        .find(|b| b.contains("kind: Canary"))
        .expect("docs/gates.md has a ```yaml block with a Flagger Canary");
    let yaml = YamlLoader::load_from_str(block).expect("the Canary snippet is YAML");
    let canary = crate::support::openapi::yaml_to_json(&yaml[0], "Canary");
    assert_eq!(canary["apiVersion"], "flagger.app/v1beta1");
    let hook = canary["spec"]["analysis"]["webhooks"]
        .as_array()
        .expect("spec.analysis.webhooks")
        .iter()
        .find(|h| {
            h["url"]
                .as_str()
                .is_some_and(|u| u.ends_with("/gate/flagger"))
        })
        .expect("a webhook calling /gate/flagger")
        .clone();
    let url = hook["url"].as_str().unwrap();
    let path = &url[url.find("/gate/").unwrap()..];
    let meta = hook["metadata"].as_object().expect("metadata").clone();
    for (k, v) in &meta {
        assert!(
            v.is_string(),
            "Flagger metadata values are strings: {k}: {v}"
        );
    }
    (
        path.to_string(),
        hook["type"].as_str().unwrap().to_string(),
        meta,
    )
}

/// One server with the example gate policies and one worker: the incumbent's certificate,
/// a candidate compared with it (certificate with `comparison` and `incumbent_id`, valid
/// under the schema, gated by `comparison.return_difference_lower_bound --min -25` over
/// HTTP, by `riskcert gate` and by the docs' Flagger snippet), the refusals before the 202
/// (unknown incumbent 404, other dimensions, task, horizon or declared range 422, the
/// incumbent's own upload 422, an empty
/// or repeated `incumbent` and a repeated setting 400, deleted upload 409; nothing stored), the
/// Idempotency-Key covering `incumbent`, and a job whose incumbent upload was deleted while
/// it was queued failing with the reason.
#[test]
fn promotion_through_the_service() {
    let dir = temp_dir("promotion");
    let policies = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/gate-policies.example.json");
    let srv = Server::start(
        &dir,
        &[
            "--gate-policies",
            policies.to_str().unwrap(),
            "--workers",
            "1",
            "--concurrent-fits",
            "1",
        ],
    );
    let url = &srv.url;
    let incumbent_bytes = std::fs::read(example_validation()).unwrap();
    let candidate_bytes = std::fs::read(example_test()).unwrap();
    let quick = format!("{QUICK}&baselines=false&{RANGE}");

    // 1. The incumbent.
    let (inc_job, inc_cert) = certified(url, &incumbent_bytes, &quick);
    let inc_id = inc_cert["id"].as_str().unwrap().to_string();
    assert!(inc_cert["comparison"].is_null() && inc_cert["incumbent_id"].is_null());

    // 2. The candidate against it; the stored request names the incumbent, and the same
    // Idempotency-Key without it is another request (422), with it a replay.
    let with_inc = format!("{quick}&incumbent={inc_id}");
    let key = [("Idempotency-Key", "promote-1")];
    let a = post_rollouts(url, &candidate_bytes, &with_inc, &key);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let cand_job = a.json()["id"].as_str().unwrap().to_string();
    assert_eq!(a.json()["request"]["incumbent"], inc_id.as_str());
    assert!(
        !a.json()["request"]["sets"]
            .as_array()
            .unwrap()
            .iter()
            .any(|kv| kv[0] == "incumbent"),
        "incumbent is not a config setting"
    );
    let replay = post_rollouts(url, &candidate_bytes, &with_inc, &key);
    assert_eq!(replay.status, 202);
    assert_eq!(replay.header("idempotent-replayed"), Some("true"));
    assert_eq!(replay.json()["id"], cand_job.as_str());
    let other = post_rollouts(url, &candidate_bytes, &quick, &key);
    assert_eq!(
        other.status,
        422,
        "{}",
        String::from_utf8_lossy(&other.body)
    );
    // The answer names the key as sent, not the store's caller-scoped form.
    let detail = other.json()["detail"].as_str().unwrap().to_string();
    assert!(
        detail.contains("Idempotency-Key `promote-1` was already used")
            && !detail.contains("anonymous"),
        "{detail}"
    );

    // Refusals before the 202: nothing is stored.
    let before = jobs_count(url);
    let a = post_rollouts(
        url,
        &candidate_bytes,
        &format!("{quick}&incumbent=no-such-certificate"),
        &[],
    );
    assert_eq!(a.status, 404, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    assert!(
        a.json()["detail"]
            .as_str()
            .unwrap()
            .contains("no-such-certificate")
    );
    // A job's id given as the incumbent certificate's (the two look alike) is a 404 that
    // names the job's certificate; so is the job's id at the certificate routes.
    let hint = format!("{inc_job} is a job's id; its certificate is {inc_id}");
    let a = post_rollouts(
        url,
        &candidate_bytes,
        &format!("{quick}&incumbent={inc_job}"),
        &[],
    );
    assert_eq!(a.status, 404, "{}", String::from_utf8_lossy(&a.body));
    assert!(
        a.json()["detail"].as_str().unwrap().contains(&hint),
        "{}",
        a.json()
    );
    for path in [
        format!("/certificates/{inc_job}"),
        format!("/certificates/{inc_job}/portions"),
        format!("/certificates/{inc_job}/gate?metric=value_risk.bound&max=1"),
    ] {
        let a = http(url, "GET", &path, &[], b"");
        assert_eq!(a.status, 404, "{path}");
        assert!(
            a.json()["detail"].as_str().unwrap().contains(&hint),
            "{path}: {}",
            a.json()
        );
    }
    let a = post_rollouts(
        url,
        &tiny_rollouts(1),
        &format!("loss.clip=100&incumbent={inc_id}"),
        &[],
    );
    assert_eq!(a.status, 422, "{}", String::from_utf8_lossy(&a.body));
    assert!(
        a.json()["detail"].as_str().unwrap().contains("obs_dim"),
        "{}",
        a.json()
    );
    // Rollouts of another task (the same columns, another declared `env_id`) are refused
    // before the 202, by the metadata the incumbent's certificate recorded.
    let candidate_text = {
        use std::io::Read;
        let mut text = String::new();
        flate2::read::GzDecoder::new(&candidate_bytes[..])
            .read_to_string(&mut text)
            .unwrap();
        text
    };
    let other_task = candidate_text
        .replacen("\"env_id\": \"Ant-v4\"", "\"env_id\": \"Hopper-v4\"", 1)
        .into_bytes();
    // The candidate declares a narrower return range than the incumbent, and no range is
    // given in the settings: the incumbent's returns are not known to lie in it.
    let narrower = candidate_text
        .replacen(
            "\"return_range\": [-1000, 7000]",
            "\"return_range\": [-500, 7000]",
            1,
        )
        .into_bytes();
    assert_ne!(narrower, candidate_text.as_bytes());
    // The candidate's episodes cut at 900 steps, compared under `time_limit=900`: the
    // incumbent has 1,000-step episodes, returns over another horizon.
    let shorter = truncated_episodes(&candidate_text, 900);
    // The incumbent's own upload as the candidate would compare a policy with itself (422);
    // an empty incumbent id, or a parameter given twice, is a 400 before the body is read.
    for (body, query, status, says) in [
        (
            &other_task,
            with_inc.clone(),
            422,
            "declare env_id \"Ant-v4\", the candidate's \"Hopper-v4\"",
        ),
        (
            &narrower,
            format!("{QUICK}&baselines=false&incumbent={inc_id}"),
            422,
            "declare return_range [-1000, 7000], outside the range [-500, 7000]",
        ),
        (
            &shorter,
            format!("{with_inc}&time_limit=900"),
            422,
            "steps, more than the time limit 900",
        ),
        (
            &incumbent_bytes,
            with_inc.clone(),
            422,
            "incumbent certificate's own upload",
        ),
        (
            &candidate_bytes,
            format!("{quick}&incumbent="),
            400,
            "`incumbent` is empty",
        ),
        (
            &candidate_bytes,
            format!("{with_inc}&incumbent=no-such-certificate"),
            400,
            "`incumbent` is given more than once",
        ),
        (
            &candidate_bytes,
            format!("{quick}&loss.clip=7"),
            400,
            "`loss.clip` is given more than once",
        ),
    ] {
        let a = post_rollouts(url, body, &query, &[]);
        assert_eq!(
            a.status,
            status,
            "{query}: {}",
            String::from_utf8_lossy(&a.body)
        );
        check("POST", "/jobs", &a);
        let detail = a.json()["detail"].as_str().unwrap().to_string();
        assert!(detail.contains(says), "{query}: {detail}");
    }
    assert_eq!(jobs_count(url), before);

    let done = wait_terminal(url, &cand_job, Duration::from_secs(300));
    assert_eq!(done["status"], "succeeded", "{done}");
    let cand_id = done["certificate_id"].as_str().unwrap().to_string();
    let cand = get_json(url, &format!("/certificates/{cand_id}"), 200);
    assert_eq!(cand["incumbent_id"], inc_id.as_str());
    let cmp = &cand["comparison"];
    assert_eq!(cmp["incumbent"]["sha256"], inc_cert["input"]["sha256"]);
    assert_eq!(cmp["incumbent"]["episodes"], inc_cert["input"]["episodes"]);
    let lower = cmp["return_difference_lower_bound"]["value"]
        .as_f64()
        .unwrap();
    assert!(
        lower <= cmp["mean_return_difference"].as_f64().unwrap(),
        "{cmp}"
    );
    assert_eq!(
        cmp["return_difference_lower_bound"]["delta"],
        cand["config"]["policy"]["delta"]
    );
    crate::support::certificate::assert_valid(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/certificate.schema.json"),
        &cand,
    );

    // 3. The gate over HTTP and from the CLI, naming the incumbent it trusts: the verdict
    // follows the comparison's bound.
    let expected = if lower >= -25.0 { "pass" } else { "fail" };
    let gate = "metric=comparison.return_difference_lower_bound&min=-25";
    let a = http(
        url,
        "GET",
        &format!("/certificates/{cand_id}/gate?{gate}&incumbent={inc_id}"),
        &[],
        b"",
    );
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    check("GET", "/certificates/{id}/gate", &a);
    let v = a.json();
    assert_eq!(v["value"], json!(lower));
    assert_eq!(v["verdict"], expected, "{v}");
    let gate_cli = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(["gate", "--url", url, "--job", &cand_job, "--metric"])
            .args(["comparison.return_difference_lower_bound", "--min", "-25"])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = gate_cli(&["--incumbent", &inc_id]);
    assert_eq!(
        out.status.code(),
        Some(if expected == "pass" { 0 } else { 1 }),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // The submitter names a job's incumbent (a made-up one, its rewards lowered, would pass
    // any no-regression gate): a comparison gate that names none is refused before any
    // certificate is read (400, exit 2), and one compared with an incumbent the gate does
    // not trust is inconclusive, never a pass.
    let refused = http(
        url,
        "GET",
        &format!("/certificates/{cand_id}/gate?{gate}"),
        &[],
        b"",
    );
    assert_eq!(
        refused.status,
        400,
        "{}",
        String::from_utf8_lossy(&refused.body)
    );
    check("GET", "/certificates/{id}/gate", &refused);
    assert!(
        refused.json()["detail"]
            .as_str()
            .unwrap()
            .contains("names the incumbent it trusts")
    );
    let out = gate_cli(&[]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("--incumbent"));
    for query in [
        format!("{gate}&incumbent={cand_id}"),
        format!("policy=no-regression&incumbent={cand_id},not-{inc_id}"),
    ] {
        let v = get_json(url, &format!("/certificates/{cand_id}/gate?{query}"), 200);
        assert_eq!(v["verdict"], "inconclusive", "{v}");
        let unmet: Vec<&Value> = v["requirements"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["met"] == false)
            .collect();
        assert_eq!(unmet.len(), 1, "{v}");
        assert_eq!(unmet[0]["requirement"], "incumbent");
        assert_eq!(unmet[0]["actual"], json!(inc_id));
    }
    let out = gate_cli(&["--incumbent", &cand_id]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // The incumbent has no comparison: inconclusive, never a pass.
    let v = get_json(
        url,
        &format!("/certificates/{inc_id}/gate?policy=no-regression&incumbent={inc_id}"),
        200,
    );
    assert_eq!(v["verdict"], "inconclusive", "{v}");

    // 4. Flagger: the docs' snippet, its placeholder replaced by the candidate's id.
    let (path, kind, mut meta) = flagger_snippet();
    assert_eq!(kind, "pre-rollout");
    assert_eq!(meta["policy"], "no-regression");
    assert_eq!(meta["incumbent"], "INCUMBENT_CERTIFICATE_ID");
    meta.insert("certificate_id".into(), json!(cand_id));
    meta.insert("incumbent".into(), json!(inc_id));
    let body = json!({"name": "policy-server", "namespace": "rl", "phase": "Progressing", "metadata": meta});
    let a = http(
        url,
        "POST",
        &path,
        &[("Content-Type", "application/json")],
        body.to_string().as_bytes(),
    );
    check("POST", "/gate/flagger", &a);
    let v = a.json();
    assert_eq!(
        v["metric"], "comparison.return_difference_lower_bound",
        "{v}"
    );
    assert_eq!(v["policy"], "no-regression");
    assert_eq!(v["verdict"], expected, "{v}");
    assert_eq!(a.status, if expected == "pass" { 200 } else { 412 });

    // 5. An upload deleted while its comparison job waits: a long job holds the only
    // worker, the comparison job queues, the incumbent's upload is deleted, the long job is
    // cancelled; the comparison job then fails saying why.
    let blocker = post_rollouts(url, &incumbent_bytes, SLOW, &[]);
    assert_eq!(
        blocker.status,
        202,
        "{}",
        String::from_utf8_lossy(&blocker.body)
    );
    let blocker = blocker.json()["id"].as_str().unwrap().to_string();
    wait_job(url, &blocker, Duration::from_secs(120), |j| {
        j["status"] == "running"
    });
    let a = post_rollouts(
        url,
        &candidate_bytes,
        &format!("{quick}&seed=7&incumbent={inc_id}"),
        &[],
    );
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let orphan = a.json()["id"].as_str().unwrap().to_string();
    let d = http(url, "DELETE", &format!("/jobs/{inc_job}"), &[], b"");
    assert_eq!(d.status, 200, "{}", String::from_utf8_lossy(&d.body));

    // Now the incumbent is gone: 409 before the body is read, and no job.
    let before = jobs_count(url);
    let a = post_rollouts(url, &candidate_bytes, &with_inc, &[]);
    assert_eq!(a.status, 409, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    let detail = a.json()["detail"].as_str().unwrap().to_string();
    assert!(
        detail.contains(&inc_id) && detail.contains("deleted"),
        "{detail}"
    );
    assert_eq!(jobs_count(url), before);

    let c = http(url, "POST", &format!("/jobs/{blocker}/cancel"), &[], b"");
    assert!(
        c.status == 200 || c.status == 202,
        "{}",
        String::from_utf8_lossy(&c.body)
    );
    let done = wait_terminal(url, &orphan, Duration::from_secs(300));
    assert_eq!(done["status"], "failed", "{done}");
    let error = done["error"].as_str().unwrap();
    assert!(
        error.contains(&inc_id) && error.contains("can no longer be compared with"),
        "{error}"
    );
}

/// An incumbent whose stored upload changed on disk after it was certified (a digit
/// changed, the file cut) is refused before the `202` with a `409` that says so, naming
/// the upload: it was accepted, and only the job failed later. Nothing is stored.
#[test]
fn an_incumbent_changed_on_disk_is_refused_before_the_202() {
    let dir = temp_dir("promotion-changed");
    let srv = Server::start(&dir, &[]);
    let quick = format!("{QUICK}&baselines=false&{RANGE}");
    // Plain JSONL, so that a changed digit still parses.
    let mut incumbent = Vec::new();
    std::io::Read::read_to_end(
        &mut flate2::read::GzDecoder::new(std::fs::File::open(example_validation()).unwrap()),
        &mut incumbent,
    )
    .unwrap();
    let (_, inc_cert) = certified(&srv.url, &incumbent, &quick);
    let inc_id = inc_cert["id"].as_str().unwrap().to_string();
    let sha = inc_cert["input"]["sha256"].as_str().unwrap().to_string();
    drop(srv);
    let path = dir.join("uploads").join(&sha);
    let at = incumbent.iter().rposition(|b| b.is_ascii_digit()).unwrap();
    incumbent[at] = if incumbent[at] == b'9' {
        b'8'
    } else {
        incumbent[at] + 1
    };
    std::fs::write(&path, &incumbent).unwrap();
    let candidate = std::fs::read(example_test()).unwrap();
    for damage in ["a digit changed", "cut in half"] {
        let srv = Server::start(&dir, &[]);
        let before = jobs_count(&srv.url);
        let a = post_rollouts(
            &srv.url,
            &candidate,
            &format!("{quick}&incumbent={inc_id}"),
            &[],
        );
        assert_eq!(
            a.status,
            409,
            "{damage}: {}",
            String::from_utf8_lossy(&a.body)
        );
        check("POST", "/jobs", &a);
        let detail = a.json()["detail"].as_str().unwrap().to_string();
        assert!(
            detail.contains(&sha) && detail.contains("changed on disk"),
            "{damage}: {detail}"
        );
        assert_eq!(jobs_count(&srv.url), before);
        drop(srv);
        let whole = std::fs::read(&path).unwrap();
        std::fs::write(&path, &whole[..whole.len() / 2]).unwrap();
    }
}
