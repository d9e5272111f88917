//! Refused submissions store nothing: cut, stalled (408) and invalid uploads, and a full queue
//! (503 with Retry-After).

use std::time::Duration;

use crate::support::server::{
    QUICK, SLOW, Server, TINY, assert_nothing_stored, check, get_json, http, partial_upload,
    read_answer, submit, submit_example, temp_dir, wait_job, wait_terminal,
};
use crate::support::{example_test, example_validation};

/// An upload cut off mid-body leaves no job and no file (neither in `uploads/` nor `tmp/`);
/// while it is being received `riskcert_uploads_in_flight` counts it, and after it is gone
/// the gauge is back at 0.
#[test]
fn cut_upload_leaves_nothing() {
    let dir = temp_dir("cut");
    let srv = Server::start(&dir, &[]);
    let body = std::fs::read(example_validation()).unwrap();
    let metrics =
        || String::from_utf8_lossy(&http(&srv.url, "GET", "/metrics", &[], b"").body).to_string();
    {
        let _s = partial_upload(&srv.url, &body, body.len() / 3);
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while !metrics().contains("riskcert_uploads_in_flight 1") {
            assert!(std::time::Instant::now() < deadline, "{}", metrics());
            std::thread::sleep(Duration::from_millis(50));
        }
    } // dropped: the connection closes mid-body
    std::thread::sleep(Duration::from_millis(500));
    assert_nothing_stored(&srv.url, &dir);
    let m = String::from_utf8_lossy(&http(&srv.url, "GET", "/metrics", &[], b"").body).to_string();
    assert!(m.contains("riskcert_uploads_rejected_total 1"), "{m}");
    assert!(m.contains("riskcert_uploads_in_flight 0"), "{m}");
}

/// Malformed uploads: 422 naming the episode/step/field (or the setting), 415 for other
/// media types, 400 for a body declared gzip that is not, 413 over the size limit; none
/// stores a job or a file.
#[test]
fn bad_uploads_are_refused_and_store_nothing() {
    let dir = temp_dir("bad");
    let srv = Server::start(&dir, &["--max-upload-bytes", "2MiB"]);
    let post = |ct: &str, query: &str, body: &[u8]| {
        http(
            &srv.url,
            "POST",
            &format!("/jobs?{query}"),
            &[("Content-Type", ct)],
            body,
        )
    };
    let nan = br#"{"observations": [[0.0], [1.0]], "actions": [[0.0], [0.0]], "rewards": [1.0, NaN], "terminated": true, "truncated": false}"#;
    let a = post("application/x-ndjson", "loss.clip=10", nan);
    assert_eq!(a.status, 422, "{}", String::from_utf8_lossy(&a.body));
    assert_eq!(a.header("content-type"), Some("application/problem+json"));
    check("POST", "/jobs", &a);
    let detail = a.json()["detail"].as_str().unwrap().to_string();
    assert!(
        detail.contains("episode") && detail.contains("line 1"),
        "{detail}"
    );

    let ragged = b"{\"observations\": [[0.0], [1.0, 2.0]], \"actions\": [[0.0], [0.0]], \"rewards\": [1.0, 1.0], \"terminated\": true, \"truncated\": false}\n";
    let a = post("application/x-ndjson", "loss.clip=10", ragged);
    assert_eq!(a.status, 422);
    assert!(
        a.json()["detail"].as_str().unwrap().contains("step 1"),
        "{}",
        a.json()
    );

    // A valid file with a setting the data cannot satisfy (no loss.clip): 422 naming it.
    let small: Vec<u8> = {
        let mut s = String::new();
        for e in 0..24 {
            s.push_str(&format!(
                "{{\"observations\": [[{e}.0], [1.0]], \"actions\": [[0.0], [0.0]], \"rewards\": [1.0, 0.5], \"terminated\": true, \"truncated\": false}}\n"
            ));
        }
        s.into_bytes()
    };
    let a = post("application/x-ndjson", "preset=paper", &small);
    assert_eq!(a.status, 422);
    assert!(
        a.json()["detail"].as_str().unwrap().contains("loss.clip"),
        "{}",
        a.json()
    );
    let a = post("application/x-ndjson", "loss.clip=10&no.such.key=1", &small);
    assert_eq!(a.status, 422);
    assert!(
        a.json()["detail"].as_str().unwrap().contains("no.such.key"),
        "{}",
        a.json()
    );

    // Returns outside the declared return_range: refused before a job exists.
    let a = post(
        "application/x-ndjson",
        "loss.clip=10&return_range=0,1",
        &small,
    );
    assert_eq!(a.status, 422);
    assert!(
        a.json()["detail"]
            .as_str()
            .unwrap()
            .contains("return_range"),
        "{}",
        a.json()
    );

    let rejected = || {
        let m = http(&srv.url, "GET", "/metrics", &[], b"");
        let m = String::from_utf8_lossy(&m.body).to_string();
        m.lines()
            .find_map(|l| l.strip_prefix("riskcert_uploads_rejected_total "))
            .map(|n| n.trim().parse::<u64>().unwrap())
            .unwrap()
    };
    let before = rejected();
    let a = post("text/plain", "loss.clip=10", &small);
    assert_eq!(a.status, 415);
    check("POST", "/jobs", &a);
    // Counted as refused (PostgreSQL probe: the 415s were not).
    assert_eq!(rejected(), before + 1);
    // So is one naming an incumbent there is no certificate of (re-probe: the 404s were not).
    let a = post(
        "application/x-ndjson",
        "loss.clip=10&incumbent=01a2acf0-b3b3-72e9-8ef2-57701841ee6b",
        &small,
    );
    assert_eq!(a.status, 404, "{}", String::from_utf8_lossy(&a.body));
    assert_eq!(rejected(), before + 2);
    // A body declared gzip that is not: 400, not read as plain bytes; a real gzip body with
    // the same header is read (the 422 is about its missing clip, after decoding).
    let declared = |body: &[u8]| {
        http(
            &srv.url,
            "POST",
            "/jobs?preset=paper",
            &[
                ("Content-Type", "application/x-ndjson"),
                ("Content-Encoding", "gzip"),
            ],
            body,
        )
    };
    let a = declared(&small);
    assert_eq!(a.status, 400, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    assert!(
        a.json()["detail"].as_str().unwrap().contains("magic bytes"),
        "{}",
        a.json()
    );
    let a = declared(&crate::support::ingest::gzip(&small));
    assert_eq!(a.status, 422, "{}", String::from_utf8_lossy(&a.body));
    assert!(a.json()["detail"].as_str().unwrap().contains("loss.clip"));
    // Multipart is read as it comes: a gzip header on it is refused, not ignored.
    let mut form = b"--b7\r\nContent-Disposition: form-data; name=\"validation\"; filename=\"v.jsonl\"\r\nContent-Type: application/x-ndjson\r\n\r\n".to_vec();
    form.extend_from_slice(&small);
    form.extend_from_slice(b"\r\n--b7--\r\n");
    let a = http(
        &srv.url,
        "POST",
        "/jobs?preset=paper&loss.clip=10",
        &[
            ("Content-Type", "multipart/form-data; boundary=b7"),
            ("Content-Encoding", "gzip"),
        ],
        &form,
    );
    assert_eq!(a.status, 415, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    assert!(
        a.json()["detail"]
            .as_str()
            .unwrap()
            .contains("gzip each part")
    );
    let big = std::fs::read(example_validation()).unwrap();
    assert!(big.len() > 2 << 20);
    let a = post("application/x-ndjson", "loss.clip=10", &big);
    assert_eq!(a.status, 413);
    check("POST", "/jobs", &a);
    let gz_cut = &std::fs::read(example_test()).unwrap()[..4000];
    let a = post("application/x-ndjson", "loss.clip=10", gz_cut);
    assert_eq!(a.status, 422, "{}", String::from_utf8_lossy(&a.body));

    assert_nothing_stored(&srv.url, &dir);
}

/// A client that stops sending mid-body gets 408 after `--upload-idle-timeout`, and the
/// partial upload is deleted: no job, no file.
#[test]
fn stalled_upload_times_out_with_408() {
    let dir = temp_dir("stalled");
    let srv = Server::start(&dir, &["--upload-idle-timeout", "1s"]);
    let body = std::fs::read(example_validation()).unwrap();
    let mut s = partial_upload(&srv.url, &body, body.len() / 4);
    let a = read_answer(&mut s); // the client sends nothing more
    assert_eq!(a.status, 408, "{}", String::from_utf8_lossy(&a.body));
    check("POST", "/jobs", &a);
    assert_nothing_stored(&srv.url, &dir);
}

/// With `--max-queued 1` and one fit slot: a running job, one queued job, and the next
/// submission is 503 with Retry-After (and stores nothing).
#[test]
fn full_queue_is_503_with_retry_after() {
    let dir = temp_dir("full");
    let srv = Server::start(
        &dir,
        &[
            "--max-queued",
            "1",
            "--concurrent-fits",
            "1",
            "--workers",
            "1",
        ],
    );
    let a = submit_example(&srv.url, SLOW, &[]);
    let running = a.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &running, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    assert_eq!(submit_example(&srv.url, QUICK, &[]).status, 202);
    let full = submit_example(&srv.url, &format!("{QUICK}&seed=9"), &[]);
    assert_eq!(full.status, 503, "{}", String::from_utf8_lossy(&full.body));
    assert!(full.header("retry-after").is_some());
    check("POST", "/jobs", &full);
    assert!(
        full.json()["detail"]
            .as_str()
            .unwrap()
            .contains("max-queued")
    );
    assert_eq!(
        get_json(&srv.url, "/jobs", 200)["items"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
}

/// An upload whose bytes change on disk after its `202` (a bit flip, an operator's edit) is
/// not certified: the worker re-reads it, finds that its bytes no longer hash to the name
/// it was stored under (the digest the job records), and fails the job saying so, with no
/// certificate. Before, the job succeeded with a certificate of other bytes than the job's.
#[test]
fn an_upload_changed_after_its_202_fails_its_job() {
    let dir = temp_dir("changed-upload");
    let api = Server::start(&dir, &["--workers", "0"]);
    let id = submit(&api.url, TINY, 3);
    let cut = submit(&api.url, TINY, 4);
    let cut_sha = get_json(&api.url, &format!("/jobs/{cut}"), 200)["input"]["sha256"]
        .as_str()
        .unwrap()
        .to_string();
    let sha = get_json(&api.url, &format!("/jobs/{id}"), 200)["input"]["sha256"]
        .as_str()
        .unwrap()
        .to_string();
    drop(api);

    // One digit of one reward changed: still valid rollouts, other bytes.
    let path = dir.join("uploads").join(&sha);
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes
        .windows(3)
        .position(|w| w == b"0.5")
        .unwrap_or_else(|| bytes.iter().position(|b| b.is_ascii_digit()).unwrap());
    let digit = bytes[at + 2];
    bytes[at + 2] = if digit == b'9' { b'8' } else { digit + 1 };
    std::fs::write(&path, &bytes).unwrap();
    // Another cut in half: no longer parses, and its error must not blame the sender.
    let cut_path = dir.join("uploads").join(&cut_sha);
    let whole = std::fs::read(&cut_path).unwrap();
    std::fs::write(&cut_path, &whole[..whole.len() / 2]).unwrap();

    let srv = Server::start(&dir, &[]);
    let job = wait_terminal(&srv.url, &id, Duration::from_secs(120));
    assert_eq!(job["status"], "failed", "{job}");
    let error = job["error"].as_str().unwrap_or_default();
    assert!(
        error.contains(&sha) && error.contains("changed"),
        "the error names neither the upload nor the change: {error}"
    );
    assert!(job["certificate_id"].is_null(), "{job}");
    let job = wait_terminal(&srv.url, &cut, Duration::from_secs(120));
    let error = job["error"].as_str().unwrap_or_default();
    assert_eq!(job["status"], "failed", "{job}");
    assert!(
        error.contains(&cut_sha) && error.contains("changed on disk"),
        "{error}"
    );
    let listed = get_json(&srv.url, "/certificates", 200);
    assert_eq!(
        listed["items"].as_array().map(Vec::len),
        Some(0),
        "{listed}"
    );

    // Sending the same bytes again replaces the damaged copy: the new job certifies them.
    let id = submit(&srv.url, TINY, 3);
    let job = wait_terminal(&srv.url, &id, Duration::from_secs(120));
    assert_eq!(job["status"], "succeeded", "{job}");
    let cert = get_json(
        &srv.url,
        &format!("/certificates/{}", job["certificate_id"].as_str().unwrap()),
        200,
    );
    assert_eq!(cert["input"]["sha256"], sha.as_str());
}
