//! The OpenAPI document (`openapi.yaml`): it describes exactly the router's routes
//! ([`riskcert::api::ROUTES`]), it is well formed, and `support::openapi::validate_response`
//! (which the other test modules use) is not vacuous.
//!
//! YAML is loaded with `yaml-rust2` (a dev-dependency that changes no feature of any crate in
//! the normal build), then converted to JSON strictly: anything without a JSON equivalent
//! (a non-scalar key, a bad value) panics. Schemas are validated by the strict validator of
//! `support::json_schema`, which panics on a keyword it does not implement.

use riskcert::api::PUBLIC; // the routes reachable without a token
use std::collections::BTreeSet;

use serde_json::{Value, json};

use crate::support::json_schema as schema;
use crate::support::openapi::*;

/// `(METHOD, path)` of every operation in the document.
fn documented_routes() -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    for (path, item) in spec()["paths"].as_object().expect("paths is a mapping") {
        for key in item.as_object().expect("a path item is a mapping").keys() {
            if METHODS.contains(&key.as_str()) {
                out.insert((key.to_ascii_uppercase(), path.clone()));
            } else {
                assert!(
                    ["summary", "description", "parameters", "servers"].contains(&key.as_str()),
                    "{SPEC}: unexpected key `{key}` in path item `{path}`"
                );
            }
        }
    }
    out
}

/// Every operation: `(METHOD, path, path item, operation)`.
fn operations() -> Vec<(String, String, &'static Value, &'static Value)> {
    let mut out = Vec::new();
    for (path, item) in spec()["paths"].as_object().unwrap() {
        for (key, op) in item.as_object().unwrap() {
            if METHODS.contains(&key.as_str()) {
                out.push((key.to_ascii_uppercase(), path.clone(), item, op));
            }
        }
    }
    out
}

/// The paths of `openapi.yaml` are exactly the routes the router serves.
#[test]
fn routes_match_router() {
    let served: BTreeSet<(String, String)> = riskcert::api::ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(
        served.len(),
        riskcert::api::ROUTES.len(),
        "ROUTES lists a route twice"
    );
    let documented = documented_routes();
    let undocumented: Vec<_> = served.difference(&documented).collect();
    let unserved: Vec<_> = documented.difference(&served).collect();
    assert!(
        undocumented.is_empty() && unserved.is_empty(),
        "served but not in {SPEC}: {undocumented:?}\nin {SPEC} but not served: {unserved:?}"
    );
}

/// The document is OpenAPI 3.1, every operation has a unique operationId and responses,
/// every `$ref` resolves, every path parameter is declared, and auth, problem and header
/// conventions of the contract hold on every operation.
#[test]
fn document_is_well_formed() {
    let docs = documents();
    let spec = spec();
    let mut problems: Vec<String> = Vec::new();

    let version = spec["openapi"].as_str().unwrap_or("");
    if !version.starts_with("3.1.") {
        problems.push(format!("openapi is `{version}`, not 3.1.x"));
    }
    for field in ["title", "version"] {
        if !spec["info"][field].is_string() {
            problems.push(format!("info.{field} is missing"));
        }
    }

    // Every $ref of every document resolves, and the certificate schema is one of them.
    assert!(
        docs.contains_key(CERT_SCHEMA),
        "{SPEC} does not reference {CERT_SCHEMA}"
    );
    let cert_ref = &spec["components"]["schemas"]["Certificate"]["$ref"];
    if cert_ref != "./schemas/certificate.schema.json" {
        problems.push(format!("components.schemas.Certificate.$ref is {cert_ref}"));
    }
    for (name, doc) in docs {
        let mut found = Vec::new();
        refs(doc, "", &mut found);
        for (at, r) in found {
            match schema::resolve_ref(docs, name, &r) {
                Ok((_, target)) if target.is_object() => {}
                Ok(_) => problems.push(format!("{name}#{at}: $ref `{r}` is not an object")),
                Err(e) => problems.push(format!("{name}#{at}: {e}")),
            }
        }
    }

    for name in [
        "Job",
        "JobList",
        "Progress",
        "CertificateList",
        "CertificateSummary",
        "PortionList",
        "Portion",
        "Verdict",
        "FlaggerWebhook",
        "Problem",
        "Ready",
        "Certificate",
    ] {
        if !spec["components"]["schemas"][name].is_object() {
            problems.push(format!("components.schemas.{name} is missing"));
        }
    }

    // Every schema a response can be validated against uses only what the validator
    // implements (it would panic on the rest, but only once a body reaches that corner).
    let mut lint = |s: &Value, at: String| problems.extend(schema::unsupported(s, &at));
    for (name, s) in spec["components"]["schemas"].as_object().unwrap() {
        lint(s, format!("#/components/schemas/{name}"));
    }
    lint(&docs[CERT_SCHEMA], format!("{CERT_SCHEMA}#"));
    let mut responses: Vec<(String, &Value)> = Vec::new();
    for (name, r) in spec["components"]["responses"].as_object().unwrap() {
        responses.push((format!("#/components/responses/{name}"), r));
    }
    for (method, path, _, op) in operations() {
        for (status, r) in op["responses"].as_object().into_iter().flatten() {
            responses.push((format!("{method} {path} {status}"), r));
        }
    }
    for (at, r) in responses {
        for (m, media) in r["content"].as_object().into_iter().flatten() {
            lint(&media["schema"], format!("{at} {m}"));
        }
    }

    // Security: bearer, global, lifted on exactly the public routes.
    let bearer = &spec["components"]["securitySchemes"]["bearer"];
    if bearer["type"] != "http" || bearer["scheme"] != "bearer" {
        problems.push(format!("securitySchemes.bearer is {bearer}"));
    }
    if spec["security"] != json!([{"bearer": []}]) {
        problems.push(format!("global security is {}", spec["security"]));
    }

    let mut ids = BTreeSet::new();
    for (method, path, item, op) in operations() {
        let what = format!("{method} {path}");
        match op["operationId"].as_str() {
            Some(id) if !id.is_empty() => {
                if !ids.insert(id) {
                    problems.push(format!("{what}: operationId `{id}` is used twice"));
                }
            }
            _ => problems.push(format!("{what}: no operationId")),
        }

        // Path parameters: declared (path item or operation level), required, and only those.
        let in_template: BTreeSet<&str> = path
            .split('/')
            .filter_map(|s| s.strip_prefix('{')?.strip_suffix('}'))
            .collect();
        let mut declared = BTreeSet::new();
        for p in item["parameters"]
            .as_array()
            .into_iter()
            .chain(op["parameters"].as_array())
            .flatten()
        {
            let p = match deref(SPEC, p) {
                Ok((_, p)) => p,
                Err(e) => {
                    problems.push(format!("{what}: {e}"));
                    continue;
                }
            };
            if p["in"] == "path" {
                let name = p["name"].as_str().unwrap_or("");
                if p["required"] != true {
                    problems.push(format!("{what}: path parameter `{name}` is not required"));
                }
                declared.insert(name);
            }
        }
        if declared != in_template {
            problems.push(format!(
                "{what}: path parameters declared {declared:?}, in the template {in_template:?}"
            ));
        }

        // Security.
        let public = PUBLIC.contains(&path.as_str());
        match (&op["security"], public) {
            (Value::Null, false) => {}
            (Value::Array(a), true) if a.is_empty() => {}
            (s, _) => problems.push(format!(
                "{what}: security is {s} (want `[]` exactly on {PUBLIC:?}, else the global bearer)"
            )),
        }

        // Responses: present; 401 and 403 on every secured route (a metrics token opens
        // none of them, and a read token no write route); errors are problem+json (412 is a
        // Verdict); 401 has WWW-Authenticate, 503 Retry-After.
        let Some(responses) = op["responses"].as_object().filter(|r| !r.is_empty()) else {
            problems.push(format!("{what}: no responses"));
            continue;
        };
        if !public && !responses.contains_key("401") {
            problems.push(format!("{what}: no 401 although the route needs a token"));
        }
        let has_403 = responses.contains_key("403");
        if has_403 == public {
            problems.push(format!(
                "{what}: 403 declared: {has_403}, needs a token: {}",
                !public
            ));
        }
        for (status, r) in responses {
            let what = format!("{what} {status}");
            let code: u16 = match status.parse() {
                Ok(c) if (100..600).contains(&c) => c,
                _ => {
                    problems.push(format!("{what}: not a status code"));
                    continue;
                }
            };
            let r = match deref(SPEC, r) {
                Ok((_, r)) => r,
                Err(e) => {
                    problems.push(format!("{what}: {e}"));
                    continue;
                }
            };
            if !r["description"].is_string() {
                problems.push(format!("{what}: no description"));
            }
            let content = r["content"].as_object();
            let media: Vec<&String> = content.map(|c| c.keys().collect()).unwrap_or_default();
            if code >= 400 && code != 412 {
                let schema = content.and_then(|c| c.get("application/problem+json"));
                if media != ["application/problem+json"]
                    || schema.map(|m| &m["schema"]["$ref"])
                        != Some(&json!("#/components/schemas/Problem"))
                {
                    problems.push(format!("{what}: not exactly a problem+json Problem"));
                }
            }
            if code == 412
                && content.map(|c| &c["application/json"]["schema"]["$ref"])
                    != Some(&json!("#/components/schemas/Verdict"))
            {
                problems.push(format!("{what}: 412 is not a Verdict"));
            }
            for (c, header) in [
                (401, "WWW-Authenticate"),
                (503, "Retry-After"),
                (202, "Location"),
            ] {
                if code == c && (c != 202 || path == "/jobs") {
                    let h = deref(SPEC, &r["headers"][header]).map(|(_, h)| h);
                    if !h.is_ok_and(|h| h["required"] == true && h["schema"].is_object()) {
                        problems.push(format!("{what}: header {header} is not declared required"));
                    }
                }
            }
            for m in &media {
                let s = &content.unwrap()[m.as_str()]["schema"];
                if !s.is_object() {
                    problems.push(format!("{what}: `{m}` has no schema"));
                }
            }
        }
    }

    assert!(
        problems.is_empty(),
        "{SPEC} is not well formed:\n{}",
        problems.join("\n")
    );
}

/// The project's `schemas/certificate.schema.json` is the contract now; it may add to the
/// v0.1 contract in `../shared/certificate.schema.json` but never drop or rename: every
/// property the shared copy defines (at any depth) is defined at the same path, and every
/// field it requires is still required.
#[test]
fn certificate_schema_extends_the_v01_contract() {
    let Some(shared) = crate::support::shared_file("certificate.schema.json") else {
        return;
    };
    let ours: Value =
        serde_json::from_slice(&std::fs::read(repo().join(CERT_SCHEMA)).unwrap()).unwrap();
    let v01: Value = serde_json::from_slice(&std::fs::read(&shared).unwrap()).unwrap();
    let mut missing = Vec::new();
    fn walk(v01: &Value, ours: &Value, path: &str, missing: &mut Vec<String>) {
        if let Some(req) = v01.get("required").and_then(Value::as_array) {
            let have: Vec<&Value> = ours
                .get("required")
                .and_then(Value::as_array)
                .map(|a| a.iter().collect())
                .unwrap_or_default();
            for r in req {
                if !have.contains(&r) {
                    missing.push(format!("{path}: required {r}"));
                }
            }
        }
        for key in ["properties", "$defs"] {
            if let Some(props) = v01.get(key).and_then(Value::as_object) {
                for (name, sub) in props {
                    match ours.get(key).and_then(|p| p.get(name)) {
                        Some(o) => walk(sub, o, &format!("{path}/{name}"), missing),
                        None => missing.push(format!("{path}/{name}")),
                    }
                }
            }
        }
        if let (Some(a), Some(b)) = (v01.get("items"), ours.get("items")) {
            walk(a, b, &format!("{path}[]"), missing);
        }
    }
    walk(&v01, &ours, "", &mut missing);
    assert!(
        missing.is_empty(),
        "{CERT_SCHEMA} drops parts of the v0.1 contract:\n{}",
        missing.join("\n")
    );
}

/// A hand-built job as the contract describes it.
fn sample_job() -> Value {
    json!({
        "id": "0193a2b4-7c1d-7e2f-8a3b-4c5d6e7f8091",
        "status": "running",
        "created_at": "2025-06-01T12:00:00Z",
        "updated_at": "2025-06-01T12:00:05.123Z",
        "started_at": "2025-06-01T12:00:01+00:00",
        "finished_at": null,
        "attempts": 1,
        "cancel_requested": false,
        "progress": {
            "chain": "recursive", "stage": 1, "stages": 6, "epoch": 3, "batch": 10,
            "batches": 40, "loss": 0.12
        },
        "error": null,
        "certificate_id": null,
        "input": {
            "sha256": "ab".repeat(32), "format": "jsonl", "bytes": 123, "episodes": 24,
            "steps": 20000, "test_sha256": null
        },
        "request": {"config": null, "sets": [["loss.clip", "500000"], ["seed", "3"]]},
        "policy_id": "redq",
        "env_id": null
    })
}

/// A minimal certificate that satisfies the certificate schema.
fn sample_certificate() -> Value {
    json!({
        "schema": "riskcert.certificate/v1",
        "id": "0193a2b4-7c1d-7e2f-8a3b-4c5d6e7f8092",
        "riskcert_version": "0.1.0",
        "created_at": "2025-06-01T12:10:00Z",
        "input": {
            "sha256": "cd".repeat(32), "format": "json", "episodes": 24, "steps": 20000,
            "obs_dim": 27, "act_dim": 8
        },
        "config": {
            "preset": "tight", "method": "recursive", "portions": [0.5, 1.0],
            "sample_unit": "episode", "stride": 1, "discount": 0.99, "excess_gamma": 0.5,
            "delta": 0.025, "delta_mc": 0.025, "loss": {"kind": "value", "clip": 500000.0},
            "seed": 3
        },
        "assumes": ["iid_episodes"],
        "policy": {
            "episodes": 24,
            "failure_rate_upper_bound": {"value": 0.2, "delta": 0.05, "n": 24}
        }
    })
}

/// `validate_response` accepts bodies that follow the contract and rejects ones that do not,
/// through component refs and into the certificate schema's own `$defs`.
#[test]
fn validate_response_is_not_vacuous() {
    let job = sample_job();
    let ok = |m, p, s, c, b: &Value| {
        if let Err(e) = validate_response(m, p, s, c, b) {
            panic!("rejected a valid body: {e}");
        }
    };
    let rejects = |m, p, s, c, b: &Value, why: &str| match validate_response(m, p, s, c, b) {
        Ok(()) => panic!("accepted {m} {p} {s} {c} {b}"),
        Err(e) => assert!(e.contains(why), "error does not mention `{why}`: {e}"),
    };

    ok("GET", "/jobs/{id}", 200, "application/json", &job);
    ok(
        "POST",
        "/jobs",
        202,
        "application/json; charset=utf-8",
        &job,
    );
    let mut queued = job.clone();
    queued["status"] = json!("queued");
    queued["progress"] = Value::Null;
    queued["started_at"] = Value::Null;
    ok(
        "POST",
        "/jobs/{id}/cancel",
        202,
        "application/json",
        &queued,
    );
    let list =
        json!({"items": [job.clone(), queued], "limit": 50, "offset": 0, "next_offset": null});
    ok("GET", "/jobs", 200, "application/json", &list);

    let mut no_status = job.clone();
    no_status.as_object_mut().unwrap().remove("status");
    rejects(
        "GET",
        "/jobs/{id}",
        200,
        "application/json",
        &no_status,
        "`status`",
    );
    let mut bad_status = job.clone();
    bad_status["status"] = json!("done");
    rejects(
        "GET",
        "/jobs/{id}",
        200,
        "application/json",
        &bad_status,
        "/status",
    );
    let mut bad_progress = job.clone();
    bad_progress["progress"]["chain"] = json!("sideways");
    rejects(
        "GET",
        "/jobs/{id}",
        200,
        "application/json",
        &bad_progress,
        "/progress",
    );
    let mut bad_time = job.clone();
    bad_time["created_at"] = json!("yesterday");
    rejects(
        "GET",
        "/jobs/{id}",
        200,
        "application/json",
        &bad_time,
        "date-time",
    );
    let bad_list = json!({"items": [no_status], "limit": 50, "offset": 0, "next_offset": 50});
    rejects(
        "GET",
        "/jobs",
        200,
        "application/json",
        &bad_list,
        "/items/0",
    );

    let problem = json!({
        "type": "urn:riskcert:problem:not-found", "title": "Not found", "status": 404,
        "detail": "no job 0193a2b4-7c1d-7e2f-8a3b-4c5d6e7f8091"
    });
    ok(
        "GET",
        "/jobs/{id}",
        404,
        "application/problem+json",
        &problem,
    );
    rejects(
        "GET",
        "/jobs/{id}",
        404,
        "application/json",
        &problem,
        "content type",
    );
    rejects(
        "GET",
        "/jobs/{id}",
        418,
        "application/problem+json",
        &problem,
        "418",
    );
    rejects("GET", "/nope", 200, "application/json", &job, "path");
    rejects("PUT", "/jobs/{id}", 200, "application/json", &job, "method");
    let mut bad_problem = problem.clone();
    bad_problem["type"] = json!("about:blank");
    rejects(
        "GET",
        "/jobs/{id}",
        404,
        "application/problem+json",
        &bad_problem,
        "/type",
    );

    let verdict = json!({
        "verdict": "fail", "metric": "value_risk.bound", "value": 0.07, "target": 0.05,
        "comparison": "max", "margin": -0.02, "reason": "0.07 > 0.05",
        "certificate_id": "0193a2b4-7c1d-7e2f-8a3b-4c5d6e7f8092", "job_id": null,
        "job_status": null
    });
    ok(
        "GET",
        "/certificates/{id}/gate",
        412,
        "application/json",
        &verdict,
    );
    ok("POST", "/gate/flagger", 412, "application/json", &verdict);
    let mut bad_verdict = verdict.clone();
    bad_verdict["comparison"] = json!("lt");
    rejects(
        "GET",
        "/jobs/{id}/gate",
        200,
        "application/json",
        &bad_verdict,
        "/comparison",
    );

    // Into the certificate schema file, and through its own `#/$defs/statement`.
    let cert = sample_certificate();
    ok("GET", "/certificates/{id}", 200, "application/json", &cert);
    let mut wrong_schema = cert.clone();
    wrong_schema["schema"] = json!("riskcert.certificate/v2");
    rejects(
        "GET",
        "/certificates/{id}",
        200,
        "application/json",
        &wrong_schema,
        "/schema",
    );
    let mut no_n = cert.clone();
    no_n["policy"]["failure_rate_upper_bound"]
        .as_object_mut()
        .unwrap()
        .remove("n");
    rejects(
        "GET",
        "/certificates/{id}",
        200,
        "application/json",
        &no_n,
        "`n`",
    );

    // Text bodies and media type parameters.
    ok(
        "GET",
        "/livez",
        200,
        "text/plain; charset=utf-8",
        &json!("ok"),
    );
    ok(
        "GET",
        "/metrics",
        200,
        "text/plain; version=0.0.4; charset=utf-8",
        &json!("# x\n"),
    );
    rejects(
        "GET",
        "/metrics",
        200,
        "text/plain",
        &json!("# x\n"),
        "content type",
    );
    ok(
        "GET",
        "/readyz",
        200,
        "application/json",
        &json!({"status": "ready"}),
    );
    rejects(
        "GET",
        "/readyz",
        200,
        "application/json",
        &json!({"status": "up"}),
        "/status",
    );
}
