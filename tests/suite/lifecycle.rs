//! Black-box tests of the job life cycle and storage of `riskcert serve` (issue 9): retry,
//! upload deletion and retention, keyset listings, size caps on labels, the per-job
//! timeout, graceful restarts that never fail a job, and the life-cycle metrics.

use std::time::{Duration, Instant};

use serde_json::Value;

use crate::support::server::{
    QUICK, SLOW, Server, TINY, check, get_json, http, submit_example, temp_dir, tiny_rollouts,
    wait_job, wait_terminal,
};

fn id_of(a: &crate::support::server::Answer) -> String {
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    a.json()["id"].as_str().unwrap().to_string()
}

/// `POST /jobs/{id}/retry` re-runs a finished job from its stored upload (202, `retry_of`,
/// Location); `DELETE /jobs/{id}` is 409 while it runs and deletes a finished job's upload
/// (the job and certificate then say `upload_deleted_at`); a retry after that is 409; every
/// answer is as openapi.yaml says; a retry repeated with its Idempotency-Key and a
/// repeated DELETE change nothing; the metrics count one retry and one deletion.
#[test]
fn retry_and_delete_over_http() {
    let dir = temp_dir("retry-http");
    let srv = Server::start(&dir, &[]);
    let first = id_of(&submit_example(&srv.url, QUICK, &[]));
    let early = http(&srv.url, "POST", &format!("/jobs/{first}/retry"), &[], b"");
    if early.status == 409 {
        check("POST", "/jobs/{id}/retry", &early);
    }
    let done = wait_terminal(&srv.url, &first, Duration::from_secs(180));
    assert_eq!(done["status"], "succeeded", "{done}");

    // A route that takes no query parameters refuses one (a typo such as `dry_run` must
    // not delete or retry as if it meant something), and one given twice, changing nothing.
    for (method, path, template) in [
        ("DELETE", format!("/jobs/{first}"), "/jobs/{id}"),
        ("POST", format!("/jobs/{first}/retry"), "/jobs/{id}/retry"),
        ("POST", format!("/jobs/{first}/cancel"), "/jobs/{id}/cancel"),
        ("GET", format!("/jobs/{first}"), "/jobs/{id}"),
    ] {
        for query in ["dry_run=1", "a=1&a=2"] {
            let a = http(&srv.url, method, &format!("{path}?{query}"), &[], b"");
            assert_eq!(a.status, 400, "{method} {path}?{query}");
            check(method, template, &a);
            let detail = a.json()["detail"].as_str().unwrap().to_string();
            assert!(
                detail.contains("this route takes no query parameters"),
                "{detail}"
            );
        }
    }
    let untouched = get_json(&srv.url, &format!("/jobs/{first}"), 200);
    assert!(untouched["upload_deleted_at"].is_null(), "{untouched}");
    let listed = get_json(&srv.url, "/jobs", 200);
    assert_eq!(listed["items"].as_array().unwrap().len(), 1, "{listed}");

    let key = [("Idempotency-Key", "retry-1")];
    let r = http(&srv.url, "POST", &format!("/jobs/{first}/retry"), &key, b"");
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    check("POST", "/jobs/{id}/retry", &r);
    let second = r.json();
    let second_id = second["id"].as_str().unwrap().to_string();
    // The same retry sent again with its key (a double click) is the same job, not a
    // second one (the metrics below count one retry).
    let replay = http(&srv.url, "POST", &format!("/jobs/{first}/retry"), &key, b"");
    assert_eq!(replay.status, 202);
    assert_eq!(replay.header("idempotent-replayed"), Some("true"));
    assert_eq!(replay.json()["id"], second_id.as_str());
    assert_eq!(
        r.header("location"),
        Some(format!("/jobs/{second_id}").as_str())
    );
    assert_eq!(second["retry_of"], first.as_str());
    assert_eq!(second["input"], done["input"]);
    assert_eq!(second["request"], done["request"]);
    let again = wait_terminal(&srv.url, &second_id, Duration::from_secs(180));
    assert_eq!(again["status"], "succeeded", "{again}");
    // The key on a retry of another job is a conflict, said in a retry's terms.
    let reused = http(
        &srv.url,
        "POST",
        &format!("/jobs/{second_id}/retry"),
        &key,
        b"",
    );
    assert_eq!(reused.status, 422);
    check("POST", "/jobs/{id}/retry", &reused);
    let said = reused.json()["detail"].as_str().unwrap().to_string();
    assert!(
        said.contains("`retry-1` was already used") && said.contains("new submission or retry"),
        "{said}"
    );

    // A running job's upload cannot be deleted.
    let slow = id_of(&submit_example(&srv.url, SLOW, &[]));
    wait_job(&srv.url, &slow, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    let busy = http(&srv.url, "DELETE", &format!("/jobs/{slow}"), &[], b"");
    assert_eq!(busy.status, 409, "{}", String::from_utf8_lossy(&busy.body));
    check("DELETE", "/jobs/{id}", &busy);
    http(&srv.url, "POST", &format!("/jobs/{slow}/cancel"), &[], b"");

    let d = http(&srv.url, "DELETE", &format!("/jobs/{first}"), &[], b"");
    assert_eq!(d.status, 200, "{}", String::from_utf8_lossy(&d.body));
    check("DELETE", "/jobs/{id}", &d);
    assert!(d.json()["upload_deleted_at"].is_string());
    // Deleting again changes nothing (the metrics below count one deletion).
    let twice = http(&srv.url, "DELETE", &format!("/jobs/{first}"), &[], b"");
    assert_eq!(twice.status, 200);
    assert_eq!(
        twice.json()["upload_deleted_at"],
        d.json()["upload_deleted_at"]
    );
    let cid = done["certificate_id"].as_str().unwrap();
    let cert = http(&srv.url, "GET", &format!("/certificates/{cid}"), &[], b"");
    check("GET", "/certificates/{id}", &cert);
    assert!(cert.json()["upload_deleted_at"].is_string());
    let portions = get_json(&srv.url, &format!("/certificates/{cid}/portions"), 200);
    assert!(!portions["items"].as_array().unwrap().is_empty());
    let refused = http(&srv.url, "POST", &format!("/jobs/{first}/retry"), &[], b"");
    assert_eq!(refused.status, 409);
    check("POST", "/jobs/{id}/retry", &refused);
    assert!(
        String::from_utf8_lossy(&refused.body).contains("was deleted"),
        "{}",
        String::from_utf8_lossy(&refused.body)
    );
    let missing = http(&srv.url, "DELETE", "/jobs/no-such-job", &[], b"");
    assert_eq!(missing.status, 404);

    let m = String::from_utf8_lossy(&http(&srv.url, "GET", "/metrics", &[], b"").body).to_string();
    assert!(m.contains("riskcert_jobs_retried_total 1"), "{m}");
    assert!(m.contains("riskcert_uploads_deleted_total 1"), "{m}");
}

/// `GET /jobs` and `GET /certificates` pages follow `next_cursor` through every row once,
/// and the last page, even a full one, has neither `next_cursor` nor `next_offset`;
/// `cursor` with `offset` is 400; a bad cursor is 400.
#[test]
fn listings_page_by_cursor() {
    let dir = temp_dir("cursor-http");
    let srv = Server::start(&dir, &["--concurrent-fits", "1", "--workers", "1"]);
    let mut ids: Vec<String> = (0..5)
        .map(|i| {
            let a = http(
                &srv.url,
                "POST",
                &format!("/jobs?{TINY}&seed={i}"),
                &[("Content-Type", "application/x-ndjson")],
                &tiny_rollouts(i),
            );
            id_of(&a)
        })
        .collect();
    ids.reverse();
    let mut seen = Vec::new();
    let mut path = "/jobs?limit=2".to_string();
    for _ in 0..10 {
        let a = http(&srv.url, "GET", &path, &[], b"");
        check("GET", "/jobs", &a);
        let page = a.json();
        seen.extend(
            page["items"]
                .as_array()
                .unwrap()
                .iter()
                .map(|j| j["id"].as_str().unwrap().to_string()),
        );
        match page["next_cursor"].as_str() {
            Some(c) => path = format!("/jobs?limit=2&cursor={c}"),
            None => break,
        }
    }
    assert_eq!(seen, ids);
    for id in &ids {
        assert_eq!(
            wait_terminal(&srv.url, id, Duration::from_secs(120))["status"],
            "succeeded"
        );
    }
    let first = get_json(&srv.url, "/certificates?limit=3", 200);
    let c = first["next_cursor"].as_str().unwrap();
    let rest = get_json(&srv.url, &format!("/certificates?limit=3&cursor={c}"), 200);
    assert_eq!(
        first["items"].as_array().unwrap().len() + rest["items"].as_array().unwrap().len(),
        5
    );
    assert!(rest["next_cursor"].is_null());
    // A full last page (5 of 5) says it is the last: no cursor, no offset to an empty page.
    let all = get_json(&srv.url, "/certificates?limit=5", 200);
    assert_eq!(all["items"].as_array().unwrap().len(), 5);
    assert!(
        all["next_cursor"].is_null() && all["next_offset"].is_null(),
        "{all}"
    );
    let jobs = get_json(&srv.url, "/jobs?limit=5", 200);
    assert_eq!(jobs["items"].as_array().unwrap().len(), 5);
    assert!(
        jobs["next_cursor"].is_null() && jobs["next_offset"].is_null(),
        "{jobs}"
    );
    let four = get_json(&srv.url, "/jobs?limit=4", 200);
    let c4 = four["next_cursor"].as_str().unwrap();
    assert_eq!(four["next_offset"], 4);
    let tail = get_json(&srv.url, &format!("/jobs?limit=1&cursor={c4}"), 200);
    assert_eq!(tail["items"].as_array().unwrap().len(), 1);
    assert!(tail["next_cursor"].is_null(), "{tail}");
    // A filter's typo is refused naming the filters this listing has.
    let typo = http(&srv.url, "GET", "/certificates?policy=redq", &[], b"");
    assert_eq!(typo.status, 400);
    let said = typo.json()["detail"].as_str().unwrap().to_string();
    assert!(
        said.contains("did you mean `policy_id`?") && said.contains("`env_id`"),
        "{said}"
    );
    assert_eq!(
        http(
            &srv.url,
            "GET",
            &format!("/jobs?cursor={c}&offset=2"),
            &[],
            b""
        )
        .status,
        400
    );
    assert_eq!(
        http(&srv.url, "GET", "/jobs?cursor=nonsense", &[], b"").status,
        400
    );
}

/// F7: a `policy_id` over 256 bytes or a metadata object over 64 KiB is a 422 naming the
/// field, before anything is stored; so is a `policy_id` that can have no page of its own
/// (empty, blank, `.` or `..`: a browser reads `/ui/policies/..` as the jobs page), or a
/// label no page shows as itself (a control character, nothing visible, a space at an end).
#[test]
fn oversized_metadata_is_422() {
    let dir = temp_dir("caps-http");
    let srv = Server::start(&dir, &[]);
    for (meta, field) in [
        (
            serde_json::json!({"policy_id": "A".repeat(300)}),
            "metadata.policy_id",
        ),
        (
            serde_json::json!({"notes": "n".repeat(70_000)}),
            "metadata is",
        ),
        (
            serde_json::json!({"policy_id": ".."}),
            "metadata.policy_id \"..\"",
        ),
        (
            serde_json::json!({"policy_id": "."}),
            "metadata.policy_id \".\"",
        ),
        (
            serde_json::json!({"policy_id": ""}),
            "metadata.policy_id \"\"",
        ),
        // Blank: its page had an empty heading (dashboard probe).
        (
            serde_json::json!({"policy_id": "  "}),
            "metadata.policy_id \"  \"",
        ),
        // Escaped in the message (re-probe: U+3000 was shown raw between backticks).
        (
            serde_json::json!({"policy_id": "\u{3000}"}),
            "metadata.policy_id \"\\u{3000}\"",
        ),
        // PostgreSQL keeps a NUL in no text: it was a 500 there.
        (
            serde_json::json!({"policy_id": ".\u{0}."}),
            "metadata.policy_id holds a NUL",
        ),
        (
            serde_json::json!({"env_id": "Ant\u{0}"}),
            "metadata.env_id holds a NUL",
        ),
        // Ids no page shows as themselves (re-probe: stored, and their rows looked alike).
        (
            serde_json::json!({"policy_id": "\u{200B}"}),
            "metadata.policy_id \"\\u{200b}\" shows as nothing",
        ),
        (
            serde_json::json!({"policy_id": "\u{FEFF} \u{AD}\u{3164}"}),
            "shows as nothing",
        ),
        (
            serde_json::json!({"policy_id": "a\nb"}),
            "metadata.policy_id \"a\\u{a}b\" holds a control character",
        ),
        (
            serde_json::json!({"policy_id": "sac\u{7f}"}),
            "holds a control character",
        ),
        (
            serde_json::json!({"policy_id": "  padded  "}),
            "begins or ends with a space",
        ),
        (
            serde_json::json!({"env_id": " "}),
            "metadata.env_id \" \" shows as nothing",
        ),
    ] {
        let mut body = serde_json::to_vec(&serde_json::json!({ "metadata": meta })).unwrap();
        body.push(b'\n');
        body.extend(tiny_rollouts(1));
        let a = http(
            &srv.url,
            "POST",
            &format!("/jobs?{TINY}"),
            &[("Content-Type", "application/x-ndjson")],
            &body,
        );
        assert_eq!(a.status, 422, "{}", String::from_utf8_lossy(&a.body));
        check("POST", "/jobs", &a);
        let detail = a.json()["detail"].as_str().unwrap().to_string();
        assert!(detail.contains(field), "{detail}");
    }
    let jobs = get_json(&srv.url, "/jobs", 200);
    assert!(jobs["items"].as_array().unwrap().is_empty(), "{jobs}");
}

/// `--job-timeout`: a run longer than the limit is stopped and the job failed with a message
/// that names the flag; the metric counts it.
#[test]
fn job_timeout_fails_the_job() {
    let dir = temp_dir("timeout");
    let srv = Server::start(&dir, &["--job-timeout", "2s"]);
    let id = id_of(&submit_example(&srv.url, SLOW, &[]));
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(60));
    assert_eq!(done["status"], "failed", "{done}");
    assert!(
        done["error"].as_str().unwrap().contains("--job-timeout 2s"),
        "{done}"
    );
    let m = String::from_utf8_lossy(&http(&srv.url, "GET", "/metrics", &[], b"").body).to_string();
    assert!(m.contains("riskcert_job_timeouts_total 1"), "{m}");
}

/// F8: six graceful restarts (SIGTERM, then a new process on the same data directory)
/// during one job's run never fail it: it is queued or running after each, with
/// `releases` = 6 and no lease loss.
#[test]
fn graceful_restarts_never_fail_a_job() {
    let dir = temp_dir("rolling");
    let flags = ["--lease", "3s", "--drain", "0s"];
    let mut srv = Server::start(&dir, &flags);
    let id = id_of(&submit_example(&srv.url, SLOW, &[]));
    for n in 1..=6 {
        wait_job(&srv.url, &id, Duration::from_secs(60), |j| {
            j["status"] == "running"
        });
        srv.sigterm();
        assert!(srv.wait_exit(Duration::from_secs(60)).success());
        srv = Server::start(&dir, &flags);
        let job = get_json(&srv.url, &format!("/jobs/{id}"), 200);
        assert!(
            matches!(job["status"].as_str(), Some("queued" | "running")),
            "{job}"
        );
        assert_eq!(job["releases"], n, "{job}");
        assert_eq!(job["lease_losses"], 0, "{job}");
    }
}

/// `--delete-failed-uploads`: a cancelled job's upload is deleted by the next sweep (the job
/// shows `upload_deleted_at`, the file is gone).
#[test]
fn delete_failed_uploads_flag() {
    let dir = temp_dir("delete-failed");
    let srv = Server::start(&dir, &["--delete-failed-uploads", "--sweep-interval", "1s"]);
    let a = submit_example(&srv.url, SLOW, &[]);
    let id = id_of(&a);
    let sha = a.json()["input"]["sha256"].as_str().unwrap().to_string();
    wait_job(&srv.url, &id, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    http(&srv.url, "POST", &format!("/jobs/{id}/cancel"), &[], b"");
    let done: Value = wait_job(&srv.url, &id, Duration::from_secs(60), |j| {
        j["upload_deleted_at"].is_string()
    });
    assert_eq!(done["status"], "cancelled");
    let until = Instant::now() + Duration::from_secs(10);
    while dir.join("uploads").join(&sha).exists() {
        assert!(Instant::now() < until, "the file was not deleted");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// O2 benchmark (`--ignored`): 10⁶ jobs (bulk-loaded into the SQLite file), then
/// Writes `n` jobs i = 1..=n into a new SQLite store in `dir` by SQL, with the given SQL
/// expressions of `i` for the status, policy_id and env_id (ids and times increase with i;
/// one shared upload, row and file): a store of a million rows in seconds, where submitting them would
/// take hours.
fn load_jobs(dir: &std::path::Path, n: i64, status: &str, policy: &str, env: &str) {
    load_sql(
        dir,
        "INSERT INTO uploads (sha256, bytes, format, episodes, steps, created_at) \
         VALUES ('00000000000000000000000000000000000000000000000000000000000000aa', 1, 'jsonl', 1, 1, 0)",
    );
    // Its file too: a store whose directory holds none of its uploads is not opened.
    let upload = "00000000000000000000000000000000000000000000000000000000000000aa";
    std::fs::write(dir.join("uploads").join(upload), b"x").unwrap();
    load_sql(
        dir,
        &format!(
            "WITH RECURSIVE k(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM k WHERE i < {n}) \
             INSERT INTO jobs (id, status, created_at, updated_at, validation_sha256, request, request_sha256, policy_id, env_id) \
             SELECT printf('%08x-0000-7000-8000-%012x', i, i), {status}, 1700000000000 + i, 1700000000000 + i, \
                    '00000000000000000000000000000000000000000000000000000000000000aa', \
                    '{{\"config\":null,\"sets\":[[\"seed\",\"1\"]]}}', 'r', {policy}, {env} FROM k"
        ),
    );
}

/// Runs one SQL statement on the SQLite store in `dir` (created if need be), then
/// checkpoints and closes it.
fn load_sql(dir: &std::path::Path, sql: &str) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let store = riskcert::store::Store::open(dir, None).await.unwrap();
        let raw = crate::support::store::raw_pool(&store).await;
        sqlx::query(sqlx::AssertSqlSafe(sql.to_string()))
            .execute(&raw)
            .await
            .unwrap();
        raw.close().await;
        store.checkpoint().await.unwrap();
        store.close().await;
    });
}

/// `GET /policies` counts every certificate: 100,001 certificates of three policies are
/// counted exactly, and `truncated` is false. It walked the listing and stopped at 100,000
/// summaries (0.4–0.5 s a request there), answering lower bounds with `truncated`.
#[test]
fn policies_count_every_certificate() {
    let dir = temp_dir("policies-100k");
    let n: i64 = 100_001;
    load_jobs(
        &dir,
        n,
        "'succeeded'",
        "'policy-' || (i % 3)",
        "'Env-' || (i % 2)",
    );
    load_sql(
        &dir,
        "INSERT INTO certificates (id, job_id, created_at, policy_id, env_id, method, bound, bound_raw, body) \
         SELECT replace(id, '-8000-', '-9000-'), id, created_at, policy_id, env_id, 'holdout', 0.1, 50000.0, '{}' FROM jobs",
    );
    let srv = Server::start(&dir, &["--workers", "0"]);
    let a = http(&srv.url, "GET", "/policies", &[], b"");
    check("GET", "/policies", &a);
    let p = a.json();
    assert_eq!(p["truncated"], false, "{p}");
    let items = p["items"].as_array().unwrap();
    let count = |id: &str| {
        items
            .iter()
            .find(|i| i["policy_id"] == id)
            .map(|i| (i["certificates"].as_i64().unwrap(), i["env_ids"].clone()))
    };
    assert_eq!(
        count("policy-0"),
        Some((33_333, serde_json::json!(["Env-0", "Env-1"])))
    );
    assert_eq!(
        count("policy-1"),
        Some((33_334, serde_json::json!(["Env-0", "Env-1"])))
    );
    assert_eq!(
        count("policy-2"),
        Some((33_334, serde_json::json!(["Env-0", "Env-1"])))
    );
    // The newest certificate (i = 100,001, policy-2) puts its policy first.
    assert_eq!(items[0]["policy_id"], "policy-2");
    assert_eq!(
        items[0]["latest"]["id"],
        format!("{:08x}-0000-7000-9000-{:012x}", n, n)
    );
}

/// `GET /jobs?limit=50` through the binary: p50/p99 of the first page, of a page deep in
/// the listing by cursor, and of a status-filtered page. Prints the numbers.
#[test]
#[ignore]
fn listing_a_million_jobs() {
    let dir = temp_dir("million");
    let n: i64 = 1_000_000;
    let loaded = Instant::now();
    load_jobs(
        &dir,
        n,
        "CASE i % 10 WHEN 0 THEN 'failed' WHEN 1 THEN 'cancelled' ELSE 'succeeded' END",
        "'policy-' || (i % 100)",
        "'Ant-v4'",
    );
    eprintln!("loaded {n} jobs in {:.1} s", loaded.elapsed().as_secs_f64());
    let srv = Server::start(&dir, &["--workers", "1", "--concurrent-fits", "1"]);
    let deep = {
        // Walk 200 pages in by cursor, then time the page there.
        let mut path = "/jobs?limit=50".to_string();
        for _ in 0..200 {
            let p = get_json(&srv.url, &path, 200);
            path = format!(
                "/jobs?limit=50&cursor={}",
                p["next_cursor"].as_str().unwrap()
            );
        }
        path
    };
    for (what, path) in [
        ("first page", "/jobs?limit=50".to_string()),
        ("page 201 by cursor", deep),
        ("status=failed", "/jobs?limit=50&status=failed".to_string()),
        (
            "offset 500000 (deprecated)",
            "/jobs?limit=50&offset=500000".to_string(),
        ),
    ] {
        let mut ms: Vec<f64> = (0..200)
            .map(|_| {
                let t = Instant::now();
                let a = http(&srv.url, "GET", &path, &[], b"");
                assert_eq!(a.status, 200);
                t.elapsed().as_secs_f64() * 1000.0
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        eprintln!(
            "GET {path} ({what}) at {n} jobs: p50 {:.2} ms, p99 {:.2} ms",
            ms[ms.len() / 2],
            ms[ms.len() * 99 / 100]
        );
        if !what.starts_with("offset") {
            assert!(ms[ms.len() * 99 / 100] < 100.0, "{what}: p99 over 100 ms");
        }
    }
}

/// One undecodable row does not take the listing down: with one job's `request` and
/// `progress` and another job's certificate body damaged by hand, `GET /jobs` and
/// `GET /jobs/{id}` still answer `200`, the damaged job saying that its row is corrupt
/// (and `request` null), and the damaged certificate is a `500` problem, not a `200` of
/// bytes that are no JSON. Before, `GET /jobs` was a `500` for every job.
#[test]
fn a_corrupt_row_is_named_not_fatal_to_the_listing() {
    let dir = temp_dir("corrupt-rows");
    let srv = Server::start(&dir, &[]);
    let a = crate::support::server::submit(&srv.url, TINY, 1);
    let b = crate::support::server::submit(&srv.url, TINY, 2);
    let c = crate::support::server::submit(&srv.url, TINY, 3);
    let d = crate::support::server::submit(&srv.url, TINY, 4);
    wait_terminal(&srv.url, &c, Duration::from_secs(60));
    wait_terminal(&srv.url, &d, Duration::from_secs(60));
    let cert_b = wait_terminal(&srv.url, &b, Duration::from_secs(60))["certificate_id"]
        .as_str()
        .unwrap()
        .to_string();
    wait_terminal(&srv.url, &a, Duration::from_secs(60));
    drop(srv);
    load_sql(
        &dir,
        &format!("UPDATE jobs SET request = 'not json {{', progress = '[[[' WHERE id = '{a}'"),
    );
    load_sql(
        &dir,
        &format!("UPDATE certificates SET body = 'not json {{' WHERE id = '{cert_b}'"),
    );
    // A status no state has (past the CHECK constraint), a time that is no number.
    load_sql(
        &dir,
        &format!(
            "PRAGMA ignore_check_constraints = ON; UPDATE jobs SET status = 'bogus' WHERE id = '{c}'"
        ),
    );
    load_sql(
        &dir,
        &format!("UPDATE jobs SET created_at = 'yesterday' WHERE id = '{d}'"),
    );
    let srv = Server::start(&dir, &[]);
    let listed = get_json(&srv.url, "/jobs", 200);
    let items = listed["items"].as_array().unwrap();
    assert_eq!(items.len(), 4, "{listed}");
    let damaged = items.iter().find(|j| j["id"] == a.as_str()).unwrap();
    let one = get_json(&srv.url, &format!("/jobs/{a}"), 200);
    for job in [damaged, &one] {
        let error = job["error"].as_str().unwrap_or_default();
        assert!(
            error.contains("corrupt") && error.contains("request"),
            "{job}"
        );
        assert!(job["request"].is_null(), "{job}");
        assert_eq!(job["status"], "succeeded", "{job}");
    }
    for (id, what) in [(&c, "status"), (&d, "created_at")] {
        let job = get_json(&srv.url, &format!("/jobs/{id}"), 200);
        let error = job["error"].as_str().unwrap_or_default();
        assert!(error.contains("corrupt") && error.contains(what), "{job}");
        assert!(
            items.iter().any(|j| j["id"] == id.as_str()),
            "{id} not listed"
        );
    }
    // A damaged job's request cannot be retried.
    let retry = http(&srv.url, "POST", &format!("/jobs/{a}/retry"), &[], b"");
    assert_eq!(
        retry.status,
        409,
        "{}",
        String::from_utf8_lossy(&retry.body)
    );
    let cert = http(
        &srv.url,
        "GET",
        &format!("/certificates/{cert_b}"),
        &[],
        b"",
    );
    assert_eq!(cert.status, 500, "{}", String::from_utf8_lossy(&cert.body));
    assert_eq!(
        cert.header("content-type"),
        Some("application/problem+json")
    );
}
