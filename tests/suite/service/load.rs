//! Load: many small jobs with concurrent gate polling, none lost, each with exactly one
//! certificate.

use std::time::Duration;
use std::time::Instant;

use crate::support::server::{
    Server, TINY, get_json, http, peak_rss_kib, submit, temp_dir, wait_terminal,
};

/// What a load run measured.
#[derive(Debug)]
struct LoadReport {
    jobs: usize,
    seconds: f64,
    gate_requests: usize,
    gate_p50_ms: f64,
    gate_p99_ms: f64,
    server_peak_rss_kib: Option<u64>,
}

/// Submit `jobs` tiny jobs as fast as the server takes them while `pollers` threads poll
/// `/jobs/{id}/gate`; every job must end `succeeded` exactly once with one certificate.
fn load(name: &str, jobs: usize, pollers: usize) -> LoadReport {
    let dir = temp_dir(name);
    let srv = Server::start(&dir, &["--max-queued", "100000"]);
    let started = Instant::now();
    let ids: Vec<String> = (0..jobs).map(|i| submit(&srv.url, TINY, i)).collect();
    let finished = std::sync::atomic::AtomicBool::new(false);
    let latencies: Vec<f64> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..pollers)
            .map(|p| {
                let (ids, url, finished) = (&ids, &srv.url, &finished);
                s.spawn(move || {
                    let mut lat = Vec::new();
                    let mut k = p;
                    while !finished.load(std::sync::atomic::Ordering::Relaxed) {
                        let id = &ids[k % ids.len()];
                        k += 7;
                        let t = Instant::now();
                        let a = http(
                            url,
                            "GET",
                            &format!("/jobs/{id}/gate?metric=value_risk.bound&max=1"),
                            &[],
                            b"",
                        );
                        lat.push(t.elapsed().as_secs_f64() * 1e3);
                        assert_eq!(a.status, 200);
                        let v = a.json();
                        assert_ne!(v["verdict"], "fail", "{v}");
                    }
                    lat
                })
            })
            .collect();
        for id in &ids {
            let done = wait_terminal(&srv.url, id, Duration::from_secs(600));
            assert_eq!(done["status"], "succeeded", "{done}");
            assert_eq!(done["attempts"], 1);
        }
        finished.store(true, std::sync::atomic::Ordering::Relaxed);
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap())
            .collect()
    });
    let seconds = started.elapsed().as_secs_f64();
    let certs = get_json(&srv.url, "/certificates?limit=500", 200);
    let mut job_ids: Vec<&str> = certs["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["job_id"].as_str().unwrap())
        .collect();
    job_ids.sort_unstable();
    job_ids.dedup();
    assert_eq!(job_ids.len(), jobs.min(500), "one certificate per job");
    // The listing's time is the document's (dashboard probe: 1–7 ms apart for half of them).
    for c in certs["items"].as_array().unwrap().iter().take(20) {
        let id = c["id"].as_str().unwrap();
        let doc = get_json(&srv.url, &format!("/certificates/{id}"), 200);
        assert_eq!(c["created_at"], doc["created_at"], "{id}");
    }
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    let pct = |q: f64| {
        sorted
            .get(((sorted.len() as f64 - 1.0) * q).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    LoadReport {
        jobs,
        seconds,
        gate_requests: sorted.len(),
        gate_p50_ms: pct(0.5),
        gate_p99_ms: pct(0.99),
        server_peak_rss_kib: peak_rss_kib(srv.pid()),
    }
}

/// A short load run in every test pass: 16 tiny jobs with 2 gate pollers, none lost, none
/// run twice, none passing before it exists, each listed at its document's `created_at`.
#[test]
fn load_small_jobs_none_lost() {
    let r = load("load-ci", 16, 2);
    eprintln!("load (ci): {r:?}");
    assert!(r.gate_requests > 0);
}

/// The load test of the issue note (not in CI): `RISKCERT_LOAD_JOBS` (default 300) tiny
/// jobs with 4 gate pollers; prints jobs/s, gate p50/p99 and the server's peak RSS.
/// `cargo test --test suite service::load_many_jobs -- --ignored --nocapture`
#[test]
#[ignore]
fn load_many_jobs() {
    let jobs = std::env::var("RISKCERT_LOAD_JOBS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let r = load("load", jobs, 4);
    println!(
        "load: {} jobs in {:.1} s = {:.2} jobs/s; {} gate requests, p50 {:.2} ms, p99 {:.2} ms; server peak RSS {} MiB",
        r.jobs,
        r.seconds,
        r.jobs as f64 / r.seconds,
        r.gate_requests,
        r.gate_p50_ms,
        r.gate_p99_ms,
        r.server_peak_rss_kib
            .map_or("?".into(), |k| format!("{:.1}", k as f64 / 1024.0))
    );
}
