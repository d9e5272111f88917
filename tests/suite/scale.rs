//! Scaling out on PostgreSQL, black-box: one API process (`riskcert serve --workers 0`) and
//! `riskcert worker` processes on one database and one shared data directory. Every job
//! succeeds exactly once with one certificate through `kill -9`s of workers mid-fit and a
//! database outage; an API killed mid-upload leaves no job and no upload; `riskcert
//! migrate-store` copies a SQLite store into PostgreSQL without loss. The tests skip,
//! saying why, without PostgreSQL binaries (see `pg`). The benchmark (`#[ignore]`) prints
//! jobs/s and queue latencies for 1, 2 and 4 workers on both engines.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::support::server::{
    Server, TINY, get_json, http, submit, temp_dir, tiny_rollouts, wait_terminal,
};

/// A running `riskcert worker`.
struct Worker {
    child: Child,
    /// `http://…` of its `/livez`, `/readyz` and `/metrics`.
    url: String,
}

impl Worker {
    fn start(data_dir: &Path, url: &str, extra: &[&str]) -> Worker {
        let mut child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .arg("worker")
            .args([
                "--listen",
                "127.0.0.1:0",
                "--database-url",
                url,
                "--data-dir",
            ])
            .arg(data_dir)
            .args(["--log", "warn", "--concurrent-fits", "1"])
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawn riskcert worker");
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let url = loop {
            match lines.next() {
                Some(Ok(l)) if l.starts_with("riskcert worker listening on ") => {
                    let addr = l["riskcert worker listening on ".len()..].trim();
                    break format!("http://{}", addr.trim_start_matches("http://"));
                }
                Some(Ok(_)) => {}
                _ => panic!("riskcert worker exited before listening"),
            }
        };
        std::thread::spawn(move || for _ in lines {});
        Worker { child, url }
    }

    fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// An API-only server on `url`.
fn api(dir: &Path, url: &str) -> Server {
    Server::start(
        dir,
        &[
            "--workers",
            "0",
            "--database-url",
            url,
            "--max-queued",
            "100000",
        ],
    )
}

fn submit_tiny(url: &str, i: usize) -> String {
    submit(url, TINY, i)
}

/// Small jobs that train long enough (about half a second each, since the training step runs
/// without burn's graph) to be caught mid-fit.
fn slower() -> String {
    TINY.replace("train.epochs=1", "train.epochs=400")
}

fn count(url: &str, status: &str) -> usize {
    get_json(url, &format!("/jobs?status={status}&limit=500"), 200)["items"]
        .as_array()
        .map_or(0, Vec::len)
}

fn running(url: &str) -> usize {
    count(url, "running")
}

/// Every job of `ids` ended `succeeded`, each with exactly one certificate, and its
/// attempts add up: one successful run, plus one per lease loss, plus one per release
/// (with `outage`, the runs cut short by a database outage count as attempts only, and
/// none as a lease loss).
fn assert_exactly_once(url: &str, ids: &[String], timeout: Duration, outage: bool) -> Vec<Value> {
    let jobs: Vec<Value> = ids
        .iter()
        .map(|id| wait_terminal(url, id, timeout))
        .collect();
    for j in &jobs {
        assert_eq!(j["status"], "succeeded", "{j}");
        let (a, l, r) = (
            j["attempts"].as_i64().unwrap(),
            j["lease_losses"].as_i64().unwrap(),
            j["releases"].as_i64().unwrap(),
        );
        match outage {
            false => assert_eq!(a, 1 + l + r, "attempts recorded: {j}"),
            true => assert!(a > r && l == 0, "attempts recorded: {j}"),
        }
    }
    let certs = get_json(url, "/certificates?limit=500", 200);
    let mut of: Vec<&str> = certs["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["job_id"].as_str().unwrap())
        .collect();
    assert_eq!(of.len(), ids.len(), "one certificate per job, no more");
    of.sort_unstable();
    of.dedup();
    assert_eq!(of.len(), ids.len(), "no job has two certificates");
    jobs
}

/// 1 API + 3 workers, 50 small jobs; workers are `kill -9`ed at random (seeded) while jobs
/// run and restarted: every job still succeeds exactly once, with one certificate, and the
/// lost runs are recorded as attempts (lease losses).
#[test]
fn workers_killed_mid_fit_lose_no_job_on_postgres() {
    let Some(url) = crate::support::pg::database() else {
        return;
    };
    let dir = temp_dir("scale-kill");
    let srv = api(&dir, &url);
    let lease = ["--lease", "3s"];
    let settings = slower();
    // Every job is queued before the workers start, so the kills below find work running
    // however slow submissions are next to fits (on a loaded machine they raced: every
    // job could finish during the submissions, leaving nothing to kill).
    let ids: Vec<String> = (0..50).map(|i| submit(&srv.url, &settings, i)).collect();
    let mut workers: Vec<Worker> = (0..3).map(|_| Worker::start(&dir, &url, &lease)).collect();
    let mut rng: u64 = 0x5eed_1234;
    let mut kills = 0;
    let until = Instant::now() + Duration::from_secs(120);
    while kills < 6 && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(300));
        if running(&srv.url) == 0 {
            if count(&srv.url, "queued") == 0 {
                break;
            }
            continue;
        }
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let k = (rng % 3) as usize;
        workers[k].kill9();
        workers[k] = Worker::start(&dir, &url, &lease);
        kills += 1;
    }
    assert!(kills > 0, "no worker was killed while a job ran");
    let jobs = assert_exactly_once(&srv.url, &ids, Duration::from_secs(300), false);
    let lost: i64 = jobs
        .iter()
        .map(|j| j["lease_losses"].as_i64().unwrap())
        .sum();
    eprintln!("{kills} kills while jobs ran; {lost} runs lost and re-run");
}

/// `GET path` from a client that gives up after `patience` (a probe's or a scrape's own
/// timeout): the status and body, or `None` when no answer came in time.
fn probe(url: &str, path: &str, patience: Duration) -> Option<(u16, String)> {
    let addr = url.trim_start_matches("http://");
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(patience)).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = Vec::new();
    match std::io::Read::read_to_end(&mut s, &mut raw) {
        Ok(_) => {}
        Err(e) if raw.is_empty() && e.kind() == std::io::ErrorKind::WouldBlock => return None,
        Err(e) if raw.is_empty() && e.kind() == std::io::ErrorKind::TimedOut => return None,
        Err(_) => {}
    }
    let text = String::from_utf8_lossy(&raw).to_string();
    let status = text.split(' ').nth(1)?.parse().ok()?;
    Some((status, text))
}

/// A worker whose database goes away for 10 s (the PostgreSQL server stopped at once, as
/// in a crash, then started again) recovers: every job submitted before the outage
/// succeeds exactly once, and no run the outage cut short counts as a lease loss. Meanwhile the API's and the worker's `/readyz` answer 503 and
/// their `/metrics` answer with their own counters and `riskcert_store_up 0`, each before
/// a client with a 5 s timeout gives up (the store's own timeout is 10 s).
#[test]
fn a_worker_survives_a_database_outage() {
    let Some(cluster) = crate::support::pg::Cluster::start() else {
        return;
    };
    let url = cluster.database();
    let dir = temp_dir("scale-outage");
    let srv = api(&dir, &url);
    let worker = Worker::start(&dir, &url, &["--lease", "5s"]);
    let settings = slower();
    let ids: Vec<String> = (0..8).map(|i| submit(&srv.url, &settings, i)).collect();
    let until = Instant::now() + Duration::from_secs(60);
    while running(&srv.url) == 0 {
        assert!(Instant::now() < until, "no job started");
        std::thread::sleep(Duration::from_millis(50));
    }
    for base in [&srv.url, &worker.url] {
        let (status, text) = probe(base, "/metrics", Duration::from_secs(5)).unwrap();
        assert_eq!(status, 200, "{text}");
        assert!(text.contains("riskcert_store_up 1"), "{text}");
    }
    let down = Instant::now();
    cluster.stop();
    for base in [&srv.url, &worker.url] {
        let answer = |path| {
            probe(base, path, Duration::from_secs(5)).unwrap_or_else(|| {
                panic!("{base}{path}: no answer in 5 s while the database is down")
            })
        };
        let (status, text) = answer("/readyz");
        assert_eq!(status, 503, "{text}");
        assert!(text.contains("the database is unreachable"), "{text}");
        let (status, text) = answer("/metrics");
        assert_eq!(status, 200, "{text}");
        assert!(text.contains("riskcert_store_up 0"), "{text}");
        assert!(text.contains("riskcert_http_requests_total"), "{text}");
        assert!(!text.contains("riskcert_queue_depth "), "{text}");
    }
    std::thread::sleep(Duration::from_secs(10).saturating_sub(down.elapsed()));
    cluster.resume();
    assert_exactly_once(&srv.url, &ids, Duration::from_secs(180), true);
}

/// An API replica `kill -9`ed in the middle of an upload leaves no job and no file: nothing
/// in `uploads/`, and its partial file in `tmp/` (unlocked once its writer died) is removed
/// by the next process that opens the data directory.
#[test]
fn an_api_killed_mid_upload_leaves_nothing_on_postgres() {
    let Some(url) = crate::support::pg::database() else {
        return;
    };
    let dir = temp_dir("scale-cut");
    let srv = api(&dir, &url);
    let body = tiny_rollouts(3);
    let addr = srv.url.trim_start_matches("http://").to_string();
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    write!(
        s,
        "POST /jobs?{TINY} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/x-ndjson\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    s.write_all(&body[..body.len() / 2]).unwrap();
    s.flush().unwrap();
    let until = Instant::now() + Duration::from_secs(20);
    while std::fs::read_dir(dir.join("tmp")).unwrap().count() == 0 {
        assert!(Instant::now() < until, "the upload never reached tmp/");
        std::thread::sleep(Duration::from_millis(20));
    }
    srv.kill9();
    let srv = api(&dir, &url);
    let jobs = get_json(&srv.url, "/jobs", 200);
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0, "{jobs}");
    assert_eq!(std::fs::read_dir(dir.join("uploads")).unwrap().count(), 0);
    let left: Vec<_> = std::fs::read_dir(dir.join("tmp"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "partial files left behind: {left:?}");
}

/// `riskcert migrate-store` copies a SQLite store (an upload, a finished job with its
/// certificate and portion rows, a queued job) into an empty PostgreSQL database: every row
/// reads back equal through the store API; a second run into the now non-empty target is
/// refused and changes nothing.
#[test]
fn migrate_store_copies_sqlite_into_postgres() {
    let Some(url) = crate::support::pg::database() else {
        return;
    };
    let dir = temp_dir("scale-migrate");
    let srv = Server::start(&dir, &["--max-queued", "100000"]);
    let ids: Vec<String> = (0..3).map(|i| submit_tiny(&srv.url, i)).collect();
    let before: Vec<Value> = ids
        .iter()
        .map(|id| wait_terminal(&srv.url, id, Duration::from_secs(120)))
        .collect();
    let certs_before = get_json(&srv.url, "/certificates?limit=500", 200);
    let cert_id = before[0]["certificate_id"].as_str().unwrap().to_string();
    let cert_before = http(
        &srv.url,
        "GET",
        &format!("/certificates/{cert_id}"),
        &[],
        b"",
    );
    let portions_before = get_json(&srv.url, &format!("/certificates/{cert_id}/portions"), 200);
    srv.sigterm();
    srv.wait_exit(Duration::from_secs(30));
    let migrate = || {
        Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .arg("migrate-store")
            .arg("--from")
            .arg(format!("sqlite://{}", dir.join("riskcert.db").display()))
            .args(["--to", &url, "--data-dir"])
            .arg(&dir)
            .output()
            .unwrap()
    };
    let o = migrate();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("3 jobs"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    // A second run into the now non-empty target is refused (exit 2), copying nothing.
    let again = migrate();
    assert_eq!(again.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("already holds"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let srv = Server::start(&dir, &["--database-url", &url]);
    for (id, b) in ids.iter().zip(&before) {
        assert_eq!(&get_json(&srv.url, &format!("/jobs/{id}"), 200), b);
    }
    assert_eq!(
        get_json(&srv.url, "/certificates?limit=500", 200),
        certs_before
    );
    let cert_after = http(
        &srv.url,
        "GET",
        &format!("/certificates/{cert_id}"),
        &[],
        b"",
    );
    assert_eq!(
        cert_after.body, cert_before.body,
        "the certificate byte for byte"
    );
    assert_eq!(
        get_json(&srv.url, &format!("/certificates/{cert_id}/portions"), 200),
        portions_before
    );
}

/// p50 and p99 of [`riskcert::store::Store::claim`] on a queue of `n` jobs, in ms.
fn claim_latency(url: Option<&str>, n: usize) -> (f64, f64) {
    use riskcert::store::{JobRequest, NewJob, Store};
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let dir = temp_dir("bench-claim");
        let store = Store::open(&dir, url).await.unwrap();
        let info = crate::support::store::commit_bytes(&store, b"bench").await;
        for i in 0..n {
            store
                .insert_job(NewJob {
                    validation: info.clone(),
                    test: None,
                    request: JobRequest::default(),
                    request_sha256: format!("r{i}"),
                    idempotency_key: None,
                    policy_id: None,
                    env_id: None,
                })
                .await
                .unwrap();
        }
        let mut lat = Vec::new();
        for _ in 0..n {
            let t = Instant::now();
            store
                .claim("bench", Duration::from_secs(30))
                .await
                .unwrap()
                .unwrap();
            lat.push(t.elapsed().as_secs_f64() * 1e3);
        }
        lat.sort_by(f64::total_cmp);
        store.close().await;
        (percentile(&lat, 0.5), percentile(&lat, 0.99))
    })
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted
        .get(((sorted.len() as f64 - 1.0) * q).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

fn ms_between(a: &Value, b: &Value) -> f64 {
    let t = |v: &Value| {
        humantime::parse_rfc3339(v.as_str().unwrap())
            .unwrap()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64()
    };
    (t(b) - t(a)) * 1e3
}

/// One run of the benchmark: `jobs` small jobs through `server`; jobs/s from the first
/// submission to the last finish, and the queue latency (submit → first claim) p50/p99.
fn measure(url: &str, jobs: usize) -> (f64, f64, f64) {
    let started = Instant::now();
    let ids: Vec<String> = (0..jobs).map(|i| submit_tiny(url, i)).collect();
    let done: Vec<Value> = ids
        .iter()
        .map(|id| wait_terminal(url, id, Duration::from_secs(600)))
        .collect();
    let secs = started.elapsed().as_secs_f64();
    let mut lat: Vec<f64> = done
        .iter()
        .map(|j| ms_between(&j["created_at"], &j["started_at"]))
        .collect();
    lat.sort_by(f64::total_cmp);
    (
        jobs as f64 / secs,
        percentile(&lat, 0.5),
        percentile(&lat, 0.99),
    )
}

/// Benchmark (run with `cargo test --release -- --ignored --nocapture bench_scale_out`):
/// jobs/s and queue latency with 1, 2 and 4 worker processes on PostgreSQL against the
/// in-process pool on SQLite with as many workers, `RISKCERT_BENCH_JOBS` (default 40) small
/// jobs each, and the claim latency of the store on both engines.
#[test]
#[ignore = "benchmark: prints a table, asserts nothing about speed"]
fn bench_scale_out() {
    let jobs: usize = std::env::var("RISKCERT_BENCH_JOBS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(40);
    for url in [None, crate::support::pg::database()] {
        let (p50, p99) = claim_latency(url.as_deref(), 200);
        let engine = if url.is_some() { "postgres" } else { "sqlite" };
        println!("claim latency on {engine}: p50 {p50:.2} ms, p99 {p99:.2} ms (200 claims)");
    }
    println!("| engine | workers | jobs/s | queue p50 ms | queue p99 ms |");
    println!("|---|---|---|---|---|");
    for n in [1usize, 2, 4] {
        let dir = temp_dir("bench-sqlite");
        let n_s = n.to_string();
        let srv = Server::start(
            &dir,
            &[
                "--workers",
                &n_s,
                "--concurrent-fits",
                &n_s,
                "--max-queued",
                "100000",
            ],
        );
        let (rate, p50, p99) = measure(&srv.url, jobs);
        println!("| sqlite (in-process) | {n} | {rate:.2} | {p50:.0} | {p99:.0} |");
    }
    let Some(url0) = crate::support::pg::database() else {
        return;
    };
    drop(url0);
    for n in [1usize, 2, 4] {
        let url = crate::support::pg::database().unwrap();
        let dir = temp_dir("bench-pg");
        let srv = api(&dir, &url);
        let _w: Vec<Worker> = (0..n).map(|_| Worker::start(&dir, &url, &[])).collect();
        let (rate, p50, p99) = measure(&srv.url, jobs);
        println!("| postgres ({n} worker processes) | {n} | {rate:.2} | {p50:.0} | {p99:.0} |");
    }
}
