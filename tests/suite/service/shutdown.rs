//! Shutdown: SIGTERM (or SIGHUP) drains running work and releases its lease; a second
//! SIGTERM exits at once.

use std::io::Write;
use std::time::Duration;
use std::time::Instant;

use crate::support::example_validation;
use crate::support::server::{
    QUICK, SLOW, Server, check, get_json, http, partial_upload, read_answer, submit_example,
    temp_dir, wait_job,
};

/// SIGTERM: `/readyz` answers 503 while draining, an upload already in flight completes
/// with 202, the running job's lease is released (it is queued again, not lost or failed),
/// and the process exits cleanly.
#[test]
fn sigterm_drains_and_releases_the_lease() {
    let dir = temp_dir("sigterm");
    let srv = Server::start(&dir, &["--drain", "3s"]);
    let a = submit_example(&srv.url, SLOW, &[]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let running = a.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &running, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });

    // An upload in flight: headers and half the body now, the rest after SIGTERM.
    let body = std::fs::read(example_validation()).unwrap();
    let half = body.len() / 2;
    let mut s = partial_upload(&srv.url, &body, half);
    std::thread::sleep(Duration::from_millis(300));

    srv.sigterm();
    std::thread::sleep(Duration::from_millis(300));
    let ready = http(&srv.url, "GET", "/readyz", &[], b"");
    assert_eq!(
        ready.status,
        503,
        "{}",
        String::from_utf8_lossy(&ready.body)
    );
    assert!(ready.header("retry-after").is_some());
    check("GET", "/readyz", &ready);
    assert_eq!(http(&srv.url, "GET", "/livez", &[], b"").status, 200);
    let refused = submit_example(&srv.url, QUICK, &[]);
    assert_eq!(refused.status, 503);

    s.write_all(&body[half..]).unwrap();
    let a = read_answer(&mut s);
    assert_eq!(
        a.status,
        202,
        "the in-flight upload completes: {}",
        String::from_utf8_lossy(&a.body)
    );
    let late = a.json()["id"].as_str().unwrap().to_string();

    let status = srv.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "exit status {status:?}");

    let [job, late] = stored_jobs(&dir, [&running, &late]);
    assert_eq!(job.status, riskcert::store::JobStatus::Queued, "{job:?}");
    assert_eq!(job.lease_owner, None);
    assert_eq!(job.attempts, 1);
    assert_eq!(late.status, riskcert::store::JobStatus::Queued);
}

/// The jobs `ids` as the store of `dir` holds them, read after the server exited.
fn stored_jobs<const N: usize>(dir: &std::path::Path, ids: [&str; N]) -> [riskcert::store::Job; N] {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let store = riskcert::store::Store::open(dir, None).await.unwrap();
        let mut jobs = Vec::new();
        for id in ids {
            jobs.push(store.job(id).await.unwrap());
        }
        store.close().await;
        jobs.try_into().unwrap()
    })
}

/// A second SIGTERM during the drain (a second or more after the first) exits at once
/// (status 130) instead of waiting out `--drain`; a duplicate at the same moment does not;
/// the interrupted job is queued again at the next start.
#[test]
fn second_sigterm_exits_at_once() {
    let dir = temp_dir("sigterm2");
    let srv = Server::start(&dir, &["--drain", "60s"]);
    let a = submit_example(&srv.url, SLOW, &[]);
    let id = a.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &id, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    srv.sigterm();
    srv.sigterm(); // the same signal delivered twice at once is one request: still draining
    std::thread::sleep(Duration::from_millis(1200));
    assert_eq!(http(&srv.url, "GET", "/readyz", &[], b"").status, 503);
    srv.sigterm();
    let started = Instant::now();
    let status = srv.wait_exit(Duration::from_secs(20));
    assert!(started.elapsed() < Duration::from_secs(20));
    assert_eq!(status.code(), Some(130), "{status:?}");
    let srv = Server::start(&dir, &["--drain", "1s"]);
    let job = get_json(&srv.url, &format!("/jobs/{id}"), 200);
    assert!(
        matches!(job["status"].as_str(), Some("queued" | "running")),
        "{job}"
    );
}

/// SIGHUP (the terminal that started the server closed) is a graceful stop like SIGTERM: the
/// running job's lease is released and the process exits 0. Its default action killed the
/// process at once (status 129), leaving the lease to expire and count as a lease loss
/// (resource probe).
#[test]
fn sighup_drains_and_releases_the_lease() {
    let dir = temp_dir("sighup");
    let srv = Server::start(&dir, &["--drain", "2s"]);
    let a = submit_example(&srv.url, SLOW, &[]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &id, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    let s = std::process::Command::new("kill")
        .args(["-HUP", &srv.pid().to_string()])
        .status()
        .unwrap();
    assert!(s.success());
    let status = srv.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "exit status {status:?}");
    let [job] = stored_jobs(&dir, [&id]);
    assert_eq!(job.status, riskcert::store::JobStatus::Queued, "{job:?}");
    assert_eq!(
        (job.lease_owner, job.releases, job.lease_losses),
        (None, 1, 0)
    );
}
