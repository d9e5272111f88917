//! The dashboard in a real browser: headless Chromium driven through chromedriver over the
//! W3C WebDriver HTTP protocol (with `ureq`), against the real `riskcert serve` binary with
//! real jobs on the shipped example. Each page loads without console errors, shows the
//! numbers the JSON API gives (read from the DOM after the scripts ran, formatted as the
//! page formats them), the history lists every certificate of the policy in order, the
//! buttons act through the API, and the token flow keeps the token in `sessionStorage`,
//! never in the URL. A screenshot of each page is written to
//! `<target>/ui-screenshots/<page>.png` for a reviewer.
//!
//! Skips, saying why, only where `/usr/bin/chromium` or `/usr/bin/chromedriver` is absent
//! (`.ci/run` installs them with apt-get). The WebDriver client is `webdriver`; the page's
//! number formats and the check of every shown number are `numbers`; the jobs page's flows
//! are `jobs`; hostile strings are `hostile`.

mod hostile;
mod jobs;
mod numbers;
mod webdriver;

use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::support::server::{QUICK, Server, get_json, http, submit_example, temp_dir, wait_job};
use crate::support::{example_test, example_validation};
use jobs::jobs_page;
use numbers::{at, check_fields, page_format};
use webdriver::{Browser, Driver, missing_browser};

/// Submit the shipped example with `query` (optionally with the test rollouts) and wait for
/// its certificate.
fn certify_example(url: &str, query: &str, with_test: bool, auth: &[(&str, &str)]) -> String {
    let a = if with_test {
        let boundary = "riskcert-ui-test";
        let mut body = Vec::new();
        for (name, path) in [
            ("validation", example_validation()),
            ("test", example_test()),
        ] {
            body.extend_from_slice(
                format!(
                    "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}.jsonl.gz\"\r\nContent-Type: application/x-ndjson\r\n\r\n"
                )
                .as_bytes(),
            );
            body.extend_from_slice(&std::fs::read(path).unwrap());
            body.extend_from_slice(b"\r\n");
        }
        body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
        let ct = format!("multipart/form-data; boundary={boundary}");
        let mut headers = vec![("Content-Type", ct.as_str())];
        headers.extend_from_slice(auth);
        http(url, "POST", &format!("/jobs?{query}"), &headers, &body)
    } else {
        submit_example(url, query, auth)
    };
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    a.json()["id"].as_str().unwrap().to_string()
}

fn wait_certificate(url: &str, job: &str) -> String {
    let j = wait_job(url, job, Duration::from_secs(180), |j| {
        j["status"] != "queued" && j["status"] != "running"
    });
    assert_eq!(j["status"], "succeeded", "{j}");
    j["certificate_id"].as_str().unwrap().to_string()
}

/// A seed that is not a safe integer in JavaScript (2^53 + 1).
const BIG_SEED: &str = "9007199254740993";

/// A named gate policy of the test server that takes its incumbent from the request.
const TRUSTING_POLICY: &str = "trusting";

/// Every page, on a server without tokens, with three certificates of the example's policy
/// (two quick fits, one of them with a seed past 2^53, one with the test rollouts and the
/// default `method=select`) and a cancelled job: no console errors anywhere; the certificate
/// page shows the API's numbers, integers past 2^53 exactly, and downloads the API's bytes;
/// the gate tester shows the API's verdict; the history lists the policy's certificates
/// oldest first; the jobs page lists every job and its cancel button cancels; compare shows
/// both certificates.
#[test]
fn dashboard_pages_show_the_apis_numbers() {
    if let Some(why) = missing_browser() {
        eprintln!("{why}");
        return;
    }
    let dir = temp_dir("browser");
    let policies = dir.join("gate-policies.json");
    std::fs::write(
        &policies,
        json!({"policies": {TRUSTING_POLICY: {
            "description": "a comparison with the incumbent the request names",
            "metric": "comparison.return_difference_lower_bound", "min": -1e9,
            "allow": ["iid_transitions"],
        }}})
        .to_string(),
    )
    .unwrap();
    // Two threads per fit, so that the slow job's chains are fitted at once (jobs page).
    let srv = Server::start(
        &dir,
        &[
            "--workers",
            "2",
            "--threads-per-fit",
            "2",
            "--gate-policies",
            policies.to_str().unwrap(),
        ],
    );
    let url = srv.url.clone();
    // The second seed is past 2^53: a double would show it as …992.
    let jobs = [
        certify_example(&url, &format!("{QUICK}&seed=1"), false, &[]),
        certify_example(&url, &format!("{QUICK}&seed={BIG_SEED}"), false, &[]),
        certify_example(&url, "loss.clip=500000", true, &[]),
    ];
    let certs: Vec<String> = jobs.iter().map(|j| wait_certificate(&url, j)).collect();
    // The test rollouts as a candidate compared with the first certificate.
    let a = http(
        &url,
        "POST",
        &format!(
            "/jobs?{QUICK}&return_range=-1000,7000&incumbent={}",
            certs[0]
        ),
        &[("Content-Type", "application/x-ndjson")],
        &std::fs::read(example_test()).unwrap(),
    );
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let candidate = wait_certificate(&url, a.json()["id"].as_str().unwrap());
    let driver = Driver::start();
    let profile = temp_dir("browser-profile");
    let b = driver.session(&profile);

    // One browser session visits every page in turn.
    page_checks_and_formats(&b, &url);
    let cert = certificate_page(&b, &url, &certs[2]);
    gate_tester(&b, &url, &certs[2]);
    exact_certificate(&b, &url, &certs[1]);
    policy_pages(&b, &url, &cert, &certs);
    empty_and_error_states(&b, &url);
    compare_and_certificates_pages(&b, &url, &certs);
    comparison_pages(&b, &url, &candidate, &certs[0]);
    jobs_page(&b, &url);
    let _ = std::fs::remove_dir_all(&profile);
}

/// The log channel catches what the pages are checked for (an error and a CSP refusal), and
/// this file's copy of the page's number formats agrees with the page's own.
fn page_checks_and_formats(b: &Browser<'_>, url: &str) {
    assert_eq!(b.open(&format!("{url}/ui/jobs")), "ready");
    b.console();
    b.js(
        "console.error('probe'); const s = document.createElement('script'); \
         s.textContent = 'window.inlineRan = 1'; document.head.append(s);",
        json!([]),
    );
    let probe = b.console();
    let said = |needle: &str| {
        probe
            .iter()
            .any(|e| e["level"] == "SEVERE" && e["message"].as_str().unwrap_or("").contains(needle))
    };
    assert!(said("probe"), "console.error was not logged: {probe:?}");
    assert!(
        said("Content Security Policy"),
        "an inline script was not refused: {probe:?}"
    );
    assert!(b.js("return window.inlineRan ?? null", json!([])).is_null());
    let samples: Vec<(&str, f64)> = [
        ("unit", vec![0.0, 0.29191717322159444, 0.99995, 1.385917754]),
        (
            "raw",
            vec![
                0.0,
                0.0123456,
                0.846811,
                12.3456,
                99.99,
                100.0,
                145958.5866,
                500000.0,
            ],
        ),
        // A δ below 10⁻⁴ keeps 3 significant digits (dashboard probe: 1e-10 was shown as 0;
        // re-probe: 9.999e-5 as "0.0001").
        (
            "p",
            vec![
                0.965,
                0.97875,
                0.99375,
                1.0,
                0.123456789,
                1e-10,
                2.5e-7,
                1.23456e-5,
                9.999e-5,
                1e-300,
                0.0,
            ],
        ),
        (
            "ret",
            vec![
                2003.1941532440128,
                -1000.0,
                0.04,
                0.0,
                9.87654,
                -0.0052,
                10.0,
            ],
        ),
        ("int", vec![0.0, 24.0, 20601.0, 1234567.0, -1234.0]),
    ]
    .into_iter()
    .flat_map(|(k, xs)| xs.into_iter().map(move |x| (k, x)))
    .collect();
    let js = b.js(
        "return arguments[0].map(([k, x]) => window.RC.fmt[k](x))",
        json!([samples]),
    );
    let ours: Vec<String> = samples.iter().map(|(k, x)| page_format(k, *x)).collect();
    assert_eq!(js, json!(ours), "page formats for {samples:?}");
    // Bounds, rounded away from what they state (the probe's cases: a lower bound 2304.083
    // shown as 2304.1 failed a gate at min=2304.1, an upper bound 0.891204 shown as 0.8912
    // failed one at max=0.8912); numbers of 1e21 and more are no longer grouped digits of
    // an exponent ("6.822,963,075,242,841e+24").
    let directed: Vec<(&str, f64, &str)> = vec![
        ("ret-", 2304.0831266884925, "2304.0"),
        ("ret-", -1000.04, "-1000.1"),
        ("ret+", 2304.0831266884925, "2304.1"),
        ("unit+", 0.8912042341370575, "0.8913"),
        ("unit+", 0.8912, "0.8912"),
        ("unit+", 0.99996, "1.0000"),
        ("raw+", 445601.2, "445,602"),
        ("raw+", 12.34561, "12.35"),
        ("raw+", 6.822963075242841e24, "6.823e+24"),
        ("raw", 6.822963075242841e24, "6.823e+24"),
        ("raw+", 6.822263075242841e24, "6.823e+24"),
        ("p-", 0.97875, "0.97875"),
        ("p-", 0.123456789, "0.12345"),
        ("p", 1e-10, "1.00e-10"),
        ("p+", 1.23456e-5, "1.24e-5"),
        ("p-", 2.5e-7, "2.50e-7"),
        ("p+", 9.999e-5, "1.00e-4"),
        ("p+", 9.9999e-5, "1.00e-4"),
        ("p+", 1.23456e-7, "1.24e-7"),
        ("p+", 1.2345e-4, "0.00013"),
        // The re-probe's cases: a digit kept across a decade, no negative zero.
        ("raw-", 0.99995, "0.9999"),
        ("raw+", -99.9951, "-99.99"),
        ("raw-", 99.9951, "99.99"),
        ("ret+", -0.04, "-0.0400"),
        // A small return keeps three significant digits (0.005213 was shown as 0.1, above
        // its range's top of 0.01), also across a decade.
        ("ret+", 0.005213, "0.00522"),
        ("ret-", 0.0380612, "0.0380"),
        ("ret-", 9.9996, "9.99"),
        ("ret+", 9.9996, "10.0"),
        ("unit+", -1e-7, "0.0000"),
        // At the largest doubles the nearest rounding ("1.798e+308") reads as infinity: a
        // lower bound there is shown one unit down, not as that infinity.
        ("raw-", f64::MAX, "1.797e+308"),
        ("raw+", -f64::MAX, "-1.797e+308"),
        ("raw+", f64::MAX, "1.798e+308"),
        ("raw-", 6.822963075242841e24, "6.822e+24"),
    ];
    let js = b.js(
        "return arguments[0].map(([k, x]) => window.RC.num(x, k))",
        json!([directed
            .iter()
            .map(|(k, x, _)| json!([k, x]))
            .collect::<Vec<_>>()]),
    );
    let ours: Vec<&str> = directed
        .iter()
        .map(|(k, x, want)| {
            assert_eq!(page_format(k, *x), *want, "{k} {x}");
            *want
        })
        .collect();
    assert_eq!(js, json!(ours), "directed page formats");
}

/// Open certificate `id`'s page: every number on it is the API's ([`check_fields`]), and
/// each of `must` is among them. Returns the certificate's JSON.
fn open_certificate(b: &Browser<'_>, url: &str, id: &str, must: &[&str]) -> Value {
    let cert = get_json(url, &format!("/certificates/{id}"), 200);
    assert_eq!(b.open(&format!("{url}/ui/certificates/{id}")), "ready");
    let checked = check_fields(b, "#main", &cert);
    for m in must {
        assert!(checked.iter().any(|c| c == m), "{m} is not shown");
    }
    cert
}

/// The certificate page shows every number as the API gives it, formatted as documented,
/// with its headline sentence, plots and config table; returns the certificate's JSON.
fn certificate_page(b: &Browser<'_>, url: &str, cert_id: &str) -> Value {
    let cert = open_certificate(
        b,
        url,
        cert_id,
        &[
            "value_risk.bound",
            "value_risk.bound_raw",
            "value_risk.confidence",
            "value_risk.test",
            "policy.return_lower_bound.value",
            "policy.failure_rate_upper_bound.value",
            "input.episodes",
            "baselines.constant.bound",
        ],
    );
    let sentence = b.js(
        "return document.querySelector('#headline .statement').innerText",
        json!([]),
    );
    let sentence = sentence.as_str().unwrap();
    let bound = page_format("unit+", cert["value_risk"]["bound"].as_f64().unwrap());
    let raw = page_format("raw+", cert["value_risk"]["bound_raw"].as_f64().unwrap());
    assert!(
        sentence.starts_with("With probability ≥ 0.965 the critic")
            && sentence.contains(&format!(
                "at most {bound} on the [0, 1] scale, i.e. {raw} raw"
            )),
        "{sentence}"
    );
    let canvases = b.js(
        "return ['#chart-portions', '#chart-candidates'].map(s => document.querySelectorAll(s + ' canvas').length)",
        json!([]),
    );
    assert_eq!(canvases, json!([1, 1]), "the plots are missing");
    let config_rows = b.js(
        "return document.querySelectorAll('#config tbody tr').length",
        json!([]),
    );
    assert!(config_rows.as_u64().unwrap() > 20, "{config_rows}");
    b.assert_clean_console("certificate");
    b.screenshot("certificate", 1280);
    b.screenshot("certificate-narrow", 420);

    cert
}

/// Submits the gate tester's form and waits for the verdict it shows.
fn submitted_gate_verdict(b: &Browser<'_>) -> Value {
    b.click("#gate-form button[type=submit]");
    b.wait_for(
        "a gate verdict",
        "const v = document.querySelector('#gate-result [data-verdict]'); return v && v.dataset.verdict",
    )
}

/// The compare page ranks no bound across certificates that state it with other
/// confidences: the same rollouts as `cert` at `policy.delta=0.2` have tighter policy
/// statements than at 0.025, which would be marked best for their lower confidence alone.
/// (Not the headline: at the quick settings it is often the trivial 1 at either δ.)
fn bounds_at_other_confidences(b: &Browser<'_>, url: &str, cert: &str) {
    let loose = wait_certificate(
        url,
        &certify_example(url, &format!("{QUICK}&seed=1&policy.delta=0.2"), false, &[]),
    );
    assert_eq!(
        b.open(&format!("{url}/ui/compare?ids={cert},{loose}")),
        "ready"
    );
    let marked = |path: &str| {
        b.js(
            "return [...document.querySelectorAll(`#compare tr[data-row=\"${arguments[0]}\"] td`)].map(td => td.className === 'best')",
            json!([path]),
        )
    };
    for path in [
        "policy.return_lower_bound.value",
        "policy.failure_rate_upper_bound.value",
    ] {
        assert_eq!(marked(path), json!([false, false]), "{path}");
    }
    let notes = b.js(
        "return document.getElementById('compare-notes').innerText",
        json!([]),
    );
    assert!(
        notes
            .as_str()
            .is_some_and(|n| n.contains("E[return] ≥: not ranked, the confidences differ")),
        "{notes}"
    );
    b.assert_clean_console("compare across confidences");
}

/// The gate tester shows the verdict the gate route gives for the same question.
fn gate_tester(b: &Browser<'_>, url: &str, cert_id: &str) {
    b.type_into("#gate-target", "0.5");
    let shown = submitted_gate_verdict(b);
    let api = get_json(
        url,
        &format!("/certificates/{cert_id}/gate?metric=value_risk.bound&max=0.5"),
        200,
    );
    assert_eq!(shown, api["verdict"]);
    b.assert_clean_console("gate tester");
}

/// The certificate page keeps what a double cannot: its resolved configuration shows a seed
/// past 2^53 as its digits, and "Download JSON" is the API's answer byte for byte (not the
/// browser's re-serialization, which rounds such an integer and writes `100.0` as `100`).
fn exact_certificate(b: &Browser<'_>, url: &str, id: &str) {
    let api = http(url, "GET", &format!("/certificates/{id}"), &[], b"");
    assert_eq!(api.status, 200);
    let api = String::from_utf8(api.body).unwrap();
    assert!(api.contains(BIG_SEED), "no seed {BIG_SEED}: {api}");
    assert_eq!(b.open(&format!("{url}/ui/certificates/{id}")), "ready");
    let seed = b.js(
        "return [...document.querySelectorAll('#config tbody tr')] \
           .filter(r => r.cells[0].textContent === 'seed').map(r => r.cells[1].textContent)",
        json!([]),
    );
    assert_eq!(seed, json!([BIG_SEED]), "the configuration's seed");
    b.click("#download");
    let saved = b.downloaded(&format!("certificate-{id}.json"));
    let saved = String::from_utf8(saved).unwrap();
    assert!(
        saved == api,
        "the download ({} bytes) is not GET /certificates/{id} ({} bytes)",
        saved.len(),
        api.len()
    );
    b.assert_clean_console("certificate with a seed past 2^53");
}

/// The policy history lists every certificate of the policy, oldest first, with the API's
/// bounds and gate verdicts; the policies page lists the policy.
fn policy_pages(b: &Browser<'_>, url: &str, cert: &Value, certs: &[String]) {
    let policy = cert["input"]["metadata"]["policy_id"].as_str().unwrap();
    let listing = get_json(
        url,
        &format!("/certificates?policy_id={policy}&limit=500"),
        200,
    );
    let mut want: Vec<String> = listing["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_str().unwrap().to_string())
        .collect();
    want.reverse();
    assert!(want.len() >= 3 && certs.iter().all(|c| want.contains(c)));
    assert_eq!(b.open(&format!("{url}/ui/policies/{policy}")), "ready");
    let rows = b.js(
        "return [...document.querySelectorAll('#history tbody tr')].map(r => r.dataset.certificateId)",
        json!([]),
    );
    assert_eq!(rows, json!(want), "the history's rows, oldest first");
    let first_bound = b.js(
        "return document.querySelector('#history tbody tr [data-field=\"value_risk.bound\"]').dataset.value",
        json!([]),
    );
    let oldest = get_json(url, &format!("/certificates/{}", want[0]), 200);
    assert_eq!(
        first_bound.as_str().unwrap().parse::<f64>().unwrap(),
        oldest["value_risk"]["bound"].as_f64().unwrap()
    );
    // The plot's hover values round its bounds as the table does: the cursor swept across
    // the plot shows each series' values in the format of its kind.
    let hovered = b.js(
        "const over = document.querySelector('#chart-history .u-over'), r = over.getBoundingClientRect(); \
         const seen = {}; \
         for (let i = 0; i <= 1000; i++) { \
           over.dispatchEvent(new MouseEvent('mousemove', { clientX: r.left + r.width * i / 1000, clientY: r.top + r.height / 2, bubbles: true })); \
           for (const tr of document.querySelectorAll('#chart-history .u-legend .u-series')) { \
             const v = tr.querySelector('.u-value').textContent; \
             if (v !== '—') (seen[tr.querySelector('.u-label').textContent] ||= []).push(v); \
           } \
         } \
         return seen;",
        json!([]),
    );
    let history: Vec<Value> = want
        .iter()
        .map(|id| get_json(url, &format!("/certificates/{id}"), 200))
        .collect();
    for (label, path, kind) in [
        ("headline bound", "value_risk.bound", "unit+"),
        (
            "P(failure) ≤",
            "policy.failure_rate_upper_bound.value",
            "unit+",
        ),
        ("E[return] ≥", "policy.return_lower_bound.value", "ret-"),
    ] {
        let expected: Vec<String> = history
            .iter()
            .filter_map(|c| at(c, path).as_f64())
            .map(|x| page_format(kind, x))
            .collect();
        let shown = hovered[label].as_array();
        assert!(
            shown.is_some_and(|s| !s.is_empty()),
            "{label}: no hover values in {hovered}"
        );
        for v in shown.unwrap() {
            let v = v.as_str().unwrap();
            assert!(
                expected.iter().any(|e| e == v),
                "{label}: hover value {v}, not one of {expected:?} ({kind})"
            );
        }
    }
    b.type_into("#gate-target", "0.9");
    b.click("#gate-form button[type=submit]");
    let verdicts = b.wait_for(
        "a verdict per certificate",
        "const v = [...document.querySelectorAll('#history td[data-verdict]')].map(c => c.dataset.verdict); \
         return v.length === document.querySelectorAll('#history tbody tr').length ? v : null",
    );
    let api_verdicts: Vec<Value> = want
        .iter()
        .map(|id| {
            get_json(
                url,
                &format!("/certificates/{id}/gate?metric=value_risk.bound&max=0.9"),
                200,
            )["verdict"]
                .clone()
        })
        .collect();
    assert_eq!(verdicts, json!(api_verdicts));
    b.assert_clean_console("policy history");
    b.screenshot("policy-history", 1280);

    assert_eq!(b.open(&format!("{url}/ui/policies")), "ready");
    let listed = b.js(
        "return [...document.querySelectorAll('#policies tbody tr')].map(r => r.dataset.policyId)",
        json!([]),
    );
    assert_eq!(listed, json!([policy]));
    let api = get_json(url, "/policies", 200);
    let checked = check_fields(b, "#policies tbody tr", &api["items"][0]);
    assert_eq!(checked, ["latest.bound", "latest.bound_raw"]);
    b.assert_clean_console("policies");
    b.screenshot("policies", 1280);
}

/// Empty and error states say so (and an API error is the API's message, not a crash); an
/// address the server answers 404 is no page on the dashboard either.
fn empty_and_error_states(b: &Browser<'_>, url: &str) {
    assert_eq!(b.open(&format!("{url}/ui/jobs?status=failed")), "ready");
    let jobs_state = b.wait_for(
        "the failed jobs",
        "return document.getElementById('jobs-body').dataset.state",
    );
    assert_eq!(jobs_state, "empty");
    assert_eq!(
        b.open(&format!("{url}/ui/policies/no-such-policy")),
        "empty"
    );
    // A policy id with reserved characters, as its link encodes it, is decoded whole (the
    // page names `team/ppo@v2`, not `team%2Fppo%40v2`); a malformed escape is an error
    // state, not an uncaught exception.
    assert_eq!(
        b.open(&format!("{url}/ui/policies/team%2Fppo%40v2")),
        "empty"
    );
    let said = b.main_text();
    assert!(said.contains("“team/ppo@v2”"), "{said}");
    // An address that cannot be decoded says which part, and what such an address looks like
    // (not a bare "URI malformed").
    for (page, shape) in [
        ("policies", "/ui/policies/{policy_id}"),
        ("certificates", "/ui/certificates/{id}"),
    ] {
        assert_eq!(b.open(&format!("{url}/ui/{page}/%E0%A4%A")), "error");
        let said = b.main_text();
        assert!(
            said.contains("cannot be decoded")
                && said.contains("“%E0%A4%A”")
                && said.contains(shape),
            "{said}"
        );
    }
    // A page's address with a trailing slash is the server's 404, and the page agrees: no such
    // page (with a link to the address without the slash), not the page's list.
    for page in ["/ui/jobs/", "/ui/certificates/", "/ui/policies/"] {
        assert_eq!(http(url, "GET", page, &[], b"").status, 404, "{page}");
        assert_eq!(b.open(&format!("{url}{page}")), "error", "{page}");
        let said = b.main_text();
        let bare = page.trim_end_matches('/');
        assert!(
            said.contains(&format!("No dashboard page at {page}."))
                && said.contains(&format!("Did you mean {bare}?")),
            "{said}"
        );
    }
    assert_eq!(
        b.open(&format!("{url}/ui/certificates/no-such-id")),
        "error"
    );
    let said = b.main_text();
    assert!(said.starts_with("404: "), "{said}");
    // An address the dashboard has no page for (its 404 carries the shell) says so and
    // links to the jobs, rather than showing a problem document.
    assert_eq!(b.open(&format!("{url}/ui/no-such-page")), "error");
    let said = b.main_text();
    assert!(
        said.contains("No dashboard page at /ui/no-such-page") && said.contains("Go to the jobs"),
        "{said}"
    );
    for e in b.console() {
        let m = e["message"].as_str().unwrap_or("");
        assert!(m.contains("404"), "unexpected console entry: {e}");
    }
    b.screenshot("certificate-not-found", 1280);
}

/// `s` percent-encoded for a query value (everything but RFC 3986's unreserved characters).
fn query_value(s: &str) -> String {
    s.bytes()
        .map(|c| match c {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                char::from(c).to_string()
            }
            _ => format!("%{c:02X}"),
        })
        .collect()
}

/// Compare shows both certificates side by side with their B_t curves overlaid, a certificate
/// named twice once (saying so), and a seed past 2^53 exactly; the certificates page shows
/// each bound as the API gives it, rounded up, and its ticks survive paging.
fn compare_and_certificates_pages(b: &Browser<'_>, url: &str, certs: &[String]) {
    let pair = format!("{},{}", certs[0], certs[2]);
    assert_eq!(b.open(&format!("{url}/ui/compare?ids={pair}")), "ready");
    let heads = b.js(
        "return [...document.querySelectorAll('#compare thead a')].map(a => a.getAttribute('href'))",
        json!([]),
    );
    assert_eq!(
        heads,
        json!([
            format!("/ui/certificates/{}", certs[0]),
            format!("/ui/certificates/{}", certs[2])
        ])
    );
    let bounds = b.js(
        "return [...document.querySelectorAll('#compare tr[data-row=\"value_risk.bound\"] [data-value]')].map(e => Number(e.dataset.value))",
        json!([]),
    );
    let bound_of = |id: &str| {
        get_json(url, &format!("/certificates/{id}"), 200)["value_risk"]["bound"]
            .as_f64()
            .unwrap()
    };
    let bounds: Vec<f64> = bounds
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_f64().unwrap())
        .collect();
    assert_eq!(bounds, [bound_of(&certs[0]), bound_of(&certs[2])]);
    assert_eq!(
        b.js(
            "return document.querySelectorAll('#chart-compare canvas').length",
            json!([])
        ),
        json!(1)
    );
    b.assert_clean_console("compare");
    b.screenshot("compare", 1280);

    // A repeated id is compared once (not with itself), and the page says so.
    let (big, other) = (&certs[1], &certs[0]);
    assert_eq!(
        b.open(&format!("{url}/ui/compare?ids={big},{big},{other}")),
        "ready"
    );
    let shown = b.js(
        "const e = document.getElementById('compare-repeated'); \
         return [document.querySelector('h1').textContent, \
           [...document.querySelectorAll('#compare thead a')].map(a => a.getAttribute('href')), \
           e && [...e.querySelectorAll('a')].map(a => a.getAttribute('href')), \
           [...document.querySelectorAll('#compare tr[data-row=\"config.seed\"] td')].map(td => td.textContent)]",
        json!([]),
    );
    assert_eq!(
        shown,
        json!([
            "Comparing 2 certificates",
            [
                format!("/ui/certificates/{big}"),
                format!("/ui/certificates/{other}")
            ],
            [format!("/ui/certificates/{big}")],
            // The seed past 2^53 as its digits, grouped as the page groups integers.
            ["9,007,199,254,740,993", "1"]
        ]),
        "{shown}"
    );
    b.assert_clean_console("compare with a repeated id");
    bounds_at_other_confidences(b, url, &certs[0]);

    let listing = get_json(url, "/certificates?limit=200", 200);
    let items = listing["items"].as_array().unwrap();
    assert_eq!(b.open(&format!("{url}/ui/certificates")), "ready");
    for c in items {
        let row = format!(
            "#certificates tr[data-certificate-id=\"{}\"]",
            c["id"].as_str().unwrap()
        );
        assert_eq!(check_fields(b, &row, c), ["bound", "bound_raw"], "{row}");
    }
    b.assert_clean_console("certificates");
    b.screenshot("certificates", 1280);

    // Ticks survive paging: ticked on an older page (a cursor past the newest two), the tick
    // is in the "← newest" link, and the newest page shows it ticked.
    let cursor = get_json(url, "/certificates?limit=2", 200)["next_cursor"]
        .as_str()
        .unwrap()
        .to_string();
    let oldest = items.last().unwrap()["id"].as_str().unwrap();
    assert_eq!(
        b.open(&format!(
            "{url}/ui/certificates?cursor={}",
            query_value(&cursor)
        )),
        "ready"
    );
    b.click(&format!(
        "#certificates tr[data-certificate-id=\"{oldest}\"] input[type=checkbox]"
    ));
    let pager = b.js(
        "return [...document.querySelectorAll('nav.pager a')].map(a => [a.textContent, a.getAttribute('href')])",
        json!([]),
    );
    let newest = format!("/ui/certificates?ids={oldest}");
    assert_eq!(pager, json!([["← newest", newest]]), "{pager}");
    assert_eq!(b.open(&format!("{url}{newest}")), "ready");
    let ticked = b.js(
        "return [[...document.querySelectorAll('#certificates tbody tr')] \
           .filter(r => r.querySelector('input[type=checkbox]').checked).map(r => r.dataset.certificateId), \
           document.getElementById('compare-go').textContent]",
        json!([]),
    );
    assert_eq!(ticked, json!([[oldest], "Compare 1 selected"]));
    b.assert_clean_console("certificates, paged with a tick");
}

/// The gate tester on a comparison (dashboard probe: it never named an incumbent, so the API
/// always answered 400): choosing a comparison metric shows the incumbent field, the form
/// asks for it before the API is asked, and with it (and the assumption allowed) the
/// verdict is the gate route's.
fn comparison_gate(b: &Browser<'_>, url: &str, candidate: &str, incumbent: &str, cert: &Value) {
    let metric = "comparison.return_difference_lower_bound";
    let shown = b.js(
        "const m = document.querySelector('#gate-metric'); m.value = arguments[0]; \
         m.dispatchEvent(new Event('change')); \
         return [document.querySelector('#gate-cmp').value, document.querySelector('#gate-incumbent').closest('label').hidden]",
        json!([metric]),
    );
    assert_eq!(
        shown,
        json!(["min", false]),
        "the incumbent field is not shown"
    );
    let lower = cert["comparison"]["return_difference_lower_bound"]["value"]
        .as_f64()
        .unwrap();
    let target = format!("{}", (lower - 1.0).floor());
    b.type_into("#gate-target", &target);
    b.click("#gate-form button[type=submit]");
    let asked = b.js(
        "return [document.querySelector('#gate-incumbent').validationMessage, \
           document.querySelector('#gate-result [data-verdict]') === null]",
        json!([]),
    );
    assert_eq!(
        asked,
        json!(["name the incumbent certificate this gate trusts", true]),
        "{asked}"
    );
    b.type_into("#gate-incumbent", incumbent);
    // `preset=paper` states at the transition unit: the gate must allow it to pass.
    b.type_into("#gate-allow", "iid_transitions");
    let verdict = submitted_gate_verdict(b);
    let api = get_json(
        url,
        &format!(
            "/certificates/{candidate}/gate?metric={metric}&min={target}&incumbent={incumbent}&allow=iid_transitions"
        ),
        200,
    );
    assert_eq!(verdict, api["verdict"]);
    assert_eq!(verdict, "pass", "{api}");
    // A named policy that takes its incumbent from the request (re-probe: the page sent the
    // policy alone, a 400, and hid the incumbent's field under a non-comparison metric).
    let hidden = || {
        b.js(
            "return document.querySelector('#gate-incumbent').closest('label').hidden",
            json!([]),
        )
    };
    b.js(
        "const m = document.querySelector('#gate-metric'); m.value = 'value_risk.bound'; \
         m.dispatchEvent(new Event('change'))",
        json!([]),
    );
    assert_eq!(hidden(), json!(true));
    b.type_into("#gate-policy", TRUSTING_POLICY);
    assert_eq!(
        hidden(),
        json!(false),
        "the incumbent field is not shown for a policy"
    );
    let verdict = submitted_gate_verdict(b);
    let api = get_json(
        url,
        &format!("/certificates/{candidate}/gate?policy={TRUSTING_POLICY}&incumbent={incumbent}"),
        200,
    );
    assert_eq!(verdict, api["verdict"]);
    assert_eq!(verdict, "pass", "{api}");
    b.assert_clean_console("comparison gate");
}

/// A candidate's certificate page shows its comparison statements as the API gives them
/// (bounds rounded away from what they state), its incumbent as a link, and a compare link
/// with both; compare shows the comparison rows, ranking them only among certificates of
/// one incumbent; once the incumbent's rollouts are deleted, its page says it can be no
/// incumbent.
fn comparison_pages(b: &Browser<'_>, url: &str, candidate: &str, incumbent: &str) {
    let cert = open_certificate(
        b,
        url,
        candidate,
        &[
            "comparison.return_difference_lower_bound.value",
            "comparison.return_difference_upper_bound.value",
            "comparison.failure_rate_difference_upper_bound.value",
            "comparison.return_difference_lower_bound.confidence",
            "comparison.incumbent.episodes",
            "comparison.mean_return_difference",
        ],
    );
    assert_eq!(cert["incumbent_id"], incumbent);
    let links = b.js(
        "return [document.querySelector('#incumbent a').getAttribute('href'), \
           [...document.querySelectorAll('.page-head a')].map(a => a.getAttribute('href')).find(h => h.startsWith('/ui/compare'))]",
        json!([]),
    );
    assert_eq!(
        links,
        json!([
            format!("/ui/certificates/{incumbent}"),
            format!("/ui/compare?ids={incumbent},{candidate}")
        ])
    );
    b.assert_clean_console("comparison certificate");
    b.screenshot("certificate-comparison", 1280);
    comparison_gate(b, url, candidate, incumbent, &cert);

    assert_eq!(
        b.open(&format!("{url}/ui/compare?ids={incumbent},{candidate}")),
        "ready"
    );
    let row = b.js(
        "return [...document.querySelectorAll('#compare tr[data-row=\"comparison.return_difference_lower_bound.value\"] td')] \
           .map(td => [td.querySelector('[data-value]') ? Number(td.querySelector('[data-value]').dataset.value) : null, td.className])",
        json!([]),
    );
    let lower = cert["comparison"]["return_difference_lower_bound"]["value"].clone();
    // The incumbent has no comparison: nothing to rank, nothing marked.
    assert_eq!(row, json!([[null, ""], [lower, ""]]), "{row}");
    // Measured numbers are not ranked: the two rollouts' mean returns and empirical risks
    // differ, and none is marked best (a higher mean return certifies nothing).
    for path in [
        "policy.mean_return",
        "value_risk.empirical",
        "value_risk.test",
    ] {
        let cells = b.js(
            "return [...document.querySelectorAll(`#compare tr[data-row=\"${arguments[0]}\"] td`)] \
               .map(td => [td.querySelector('[data-value]') ? Number(td.querySelector('[data-value]').dataset.value) : null, td.className])",
            json!([path]),
        );
        let cells = cells.as_array().unwrap();
        assert!(cells.iter().all(|c| c[1] == ""), "{path}: {cells:?}");
        if path != "value_risk.test" {
            assert_ne!(cells[0][0], cells[1][0], "{path}: nothing to rank");
        }
    }
    b.assert_clean_console("compare with the incumbent");

    // Once the incumbent's rollouts are deleted, its page says it can be no incumbent.
    let gone = |b: &Browser<'_>| {
        assert_eq!(
            b.open(&format!("{url}/ui/certificates/{incumbent}")),
            "ready"
        );
        b.js(
            "const e = document.getElementById('upload-gone'); return e && e.textContent",
            json!([]),
        )
    };
    assert!(gone(b).is_null());
    let job = get_json(url, &format!("/certificates/{incumbent}"), 200)["job_id"].clone();
    let a = http(
        url,
        "DELETE",
        &format!("/jobs/{}", job.as_str().unwrap()),
        &[],
        b"",
    );
    assert_eq!(a.status, 200, "{}", String::from_utf8_lossy(&a.body));
    let said = gone(b);
    assert!(
        said.as_str()
            .is_some_and(|t| t.contains("can no longer be the incumbent")),
        "{said}"
    );
    b.assert_clean_console("a certificate whose rollouts are deleted");
}

/// With tokens, a page prompts for one (its data request got 401), refuses at once a token no
/// `Authorization` header can carry (storing nothing), loads once a token is entered, keeps
/// it in `sessionStorage` and never in the URL, carries it to the next page, and shows the
/// API's 403 when a read token presses a write button.
#[test]
fn dashboard_token_flow() {
    if let Some(why) = missing_browser() {
        eprintln!("{why}");
        return;
    }
    let dir = temp_dir("browser-token");
    let read = "read-token-0123456789abcdef";
    let write = "write-token-0123456789abcdef";
    let tokens = format!("{read}:read,{write}:write");
    let srv = Server::start(&dir, &["--token", &tokens]);
    let url = srv.url.clone();
    let bearer = format!("Bearer {write}");
    let job = certify_example(&url, QUICK, false, &[("Authorization", &bearer)]);
    let until = Instant::now() + Duration::from_secs(180);
    let cert = loop {
        let a = http(
            &url,
            "GET",
            &format!("/jobs/{job}"),
            &[("Authorization", &bearer)],
            b"",
        );
        let j = a.json();
        if j["status"] == "succeeded" {
            break j["certificate_id"].as_str().unwrap().to_string();
        }
        assert!(j["status"] == "queued" || j["status"] == "running", "{j}");
        assert!(Instant::now() < until, "{j}");
        std::thread::sleep(Duration::from_millis(200));
    };
    let driver = Driver::start();
    let profile = temp_dir("browser-token-profile");
    let b = driver.session(&profile);

    assert_eq!(b.open(&format!("{url}/ui/jobs")), "error");
    let prompt = b.js(
        "return !document.getElementById('token-form').hidden",
        json!([]),
    );
    assert_eq!(prompt, json!(true), "no token prompt after a 401");
    b.screenshot("token-prompt", 1280);
    // The 401 itself is the only thing the console may have said.
    for e in b.console() {
        let m = e["message"].as_str().unwrap_or("");
        assert!(m.contains("401"), "unexpected console entry: {e}");
    }
    // Not visible ASCII (a typo, a pasted smart quote or non-breaking space): refused at the
    // prompt, not sent and reported as an unreachable server.
    for bad in ["tökén✓", "read-token\u{201d}", "read\u{a0}token"] {
        b.type_into("#token-input", bad);
        b.click("#token-save");
        let refused = b.js(
            "return [document.getElementById('token-form').hidden, \
               document.getElementById('token-reason').textContent, \
               sessionStorage.getItem('riskcert-token')]",
            json!([]),
        );
        assert_eq!(refused[0], false, "{bad}: the prompt closed");
        assert!(
            refused[1]
                .as_str()
                .unwrap()
                .contains("this token contains characters a bearer token cannot have"),
            "{bad}: {refused}"
        );
        assert!(refused[2].is_null(), "{bad} was stored: {refused}");
    }
    b.type_into("#token-input", read);
    b.click("#token-save");
    b.wait_for(
        "the jobs after the token",
        &format!("return document.querySelector('tr[data-job-id=\"{job}\"]')"),
    );
    let stored = b.js("return sessionStorage.getItem('riskcert-token')", json!([]));
    assert_eq!(stored, json!(read));
    let href = b.js("return location.href", json!([]));
    assert!(!href.as_str().unwrap().contains(read), "{href}");
    b.assert_clean_console("jobs with a token");

    // A read token may not retry: the page shows the API's 403.
    b.click(&format!(
        "tr[data-job-id=\"{job}\"] button[data-action=retry]"
    ));
    let notice = b.wait_for(
        "the refusal",
        "const n = document.querySelector('.notice.error'); return n && n.textContent",
    );
    assert!(notice.as_str().unwrap().contains("403"), "{notice}");
    b.console(); // the 403 of that request

    // The next page reads the same tab's token without a prompt.
    assert_eq!(b.open(&format!("{url}/ui/certificates/{cert}")), "ready");
    let cert_json = http(
        &url,
        "GET",
        &format!("/certificates/{cert}"),
        &[("Authorization", &bearer)],
        b"",
    )
    .json();
    check_fields(&b, "#headline", &cert_json);
    assert_eq!(
        b.js(
            "return document.getElementById('token-form').hidden",
            json!([])
        ),
        json!(true)
    );
    assert!(
        !b.js("return location.href", json!([]))
            .as_str()
            .unwrap()
            .contains(read)
    );
    b.assert_clean_console("certificate with a token");
    let _ = std::fs::remove_dir_all(&profile);
}
