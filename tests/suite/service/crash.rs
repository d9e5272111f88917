//! Durability across crashes: after `kill -9` a restarted server finishes each job exactly
//! once, and a dead process's lease expires while a live one's job finishes (and counts
//! the takeover).

use std::time::Duration;

use serde_json::Value;

use crate::support::server::{
    Server, get_json, http, submit_example, temp_dir, wait_job, wait_terminal,
};

/// `kill -9` in the middle of a fit, restart on the same data directory: the job is
/// re-queued, runs again and ends exactly once, with exactly one certificate.
#[test]
fn kill_9_mid_fit_then_restart_finishes_once() {
    let dir = temp_dir("kill9");
    let srv = Server::start(&dir, &["--lease", "3s"]);
    let a = submit_example(
        &srv.url,
        "loss.clip=500000&preset=paper&train.epochs=12&train.early_stopping=false",
        &[],
    );
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &id, Duration::from_secs(60), |j| {
        j["status"] == "running" && !j["progress"].is_null()
    });
    srv.kill9();

    let srv = Server::start(&dir, &["--lease", "3s"]);
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(300));
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(
        done["attempts"], 2,
        "one interrupted run and one complete run: {done}"
    );
    let certs = get_json(&srv.url, "/certificates?limit=500", 200);
    let mine: Vec<&Value> = certs["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["job_id"] == id.as_str())
        .collect();
    assert_eq!(mine.len(), 1, "{certs}");
    assert_eq!(mine[0]["id"], done["certificate_id"]);
}

/// Two server processes on one data directory (one SQLite file): a job held by a process
/// that is killed (`kill -9`) is re-claimed by the live one when its lease expires, without
/// any restart, and still ends exactly once with one certificate.
#[test]
fn a_dead_processs_lease_expires_and_a_live_one_finishes_the_job() {
    let dir = temp_dir("two-processes");
    let a = Server::start(&dir, &["--lease", "3s"]);
    let b = Server::start(&dir, &["--lease", "3s"]);
    let posted = submit_example(
        &a.url,
        "loss.clip=500000&preset=paper&train.epochs=12&train.early_stopping=false",
        &[],
    );
    assert_eq!(
        posted.status,
        202,
        "{}",
        String::from_utf8_lossy(&posted.body)
    );
    let id = posted.json()["id"].as_str().unwrap().to_string();
    wait_job(&b.url, &id, Duration::from_secs(60), |j| {
        j["status"] == "running" && !j["progress"].is_null()
    });
    // Which process holds it: lease owners are `<pid>-<uuid>/w<n>`.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let owner = rt.block_on(async {
        let store = riskcert::store::Store::open(&dir, None).await.unwrap();
        let owner = store.job(&id).await.unwrap().lease_owner.unwrap();
        store.close().await;
        owner
    });
    let holder_pid: u32 = owner.split('-').next().unwrap().parse().unwrap();
    let (dead, live) = if holder_pid == a.pid() {
        (a, b)
    } else {
        (b, a)
    };
    assert_eq!(dead.pid(), holder_pid, "lease owner {owner}");
    dead.kill9();
    let done = wait_terminal(&live.url, &id, Duration::from_secs(300));
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 2, "{done}");
    // The live process counts the takeover: the dead one can count nothing.
    let metrics = http(&live.url, "GET", "/metrics", &[], b"");
    let metrics = String::from_utf8_lossy(&metrics.body);
    assert!(
        metrics.contains("\nriskcert_jobs_taken_over_total 1\n"),
        "{metrics}"
    );
    let certs = get_json(&live.url, "/certificates?limit=500", 200);
    let mine = certs["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["job_id"] == id.as_str())
        .count();
    assert_eq!(mine, 1, "{certs}");
}
