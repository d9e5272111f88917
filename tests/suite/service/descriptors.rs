//! A machine out of file descriptors is the machine's state, not the job's: a worker that
//! cannot open a job's upload for want of one (EMFILE) hands the job back to the queue and
//! waits before its next claim, and the job runs once descriptors are back; an upload the
//! API cannot store for want of one is a `503` with `Retry-After`, not a `500`.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use super::disk_full::worker;
use crate::support::server::{QUICK, Server, get_json, submit_example, temp_dir, wait_terminal};

/// Whether `prlimit` (util-linux) can change another process's limits here; where it
/// cannot, test `test` says it is skipped and why.
fn prlimit_works(test: &str) -> bool {
    let works = Command::new("prlimit")
        .args(["--pid", &std::process::id().to_string(), "--nofile"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !works {
        eprintln!("SKIP {test}: prlimit cannot set another process's limits here");
    }
    works
}

/// Set the soft limit on open files of process `pid` (its hard limit kept).
fn set_soft_nofile(pid: u32, soft: u64) {
    let s = Command::new("prlimit")
        .args(["--pid", &pid.to_string(), &format!("--nofile={soft}:")])
        .status()
        .unwrap();
    assert!(s.success(), "prlimit --pid {pid} --nofile={soft}:");
}

/// The lowest file descriptor process `pid` does not hold open: the one its next open
/// would get, and the soft limit under which it can open nothing more.
fn lowest_free_fd(pid: u32) -> u64 {
    let open: std::collections::BTreeSet<u64> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u64>().ok())
        .collect();
    (0..).find(|fd| !open.contains(fd)).unwrap()
}

/// Wait until `path` holds `text`.
fn wait_log(path: &Path, text: &str, timeout: Duration) {
    let until = Instant::now() + timeout;
    while !std::fs::read_to_string(path)
        .unwrap_or_default()
        .contains(text)
    {
        assert!(Instant::now() < until, "no {text:?} in {}", path.display());
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A worker that cannot open a file (its soft limit on open files at its lowest free
/// descriptor) while a job is queued does not fail the job: it is handed back, the log says
/// why, and once the limit is raised the job succeeds on a later attempt. On the old code
/// the job failed for good with "Too many open files" (resource probe).
#[test]
fn a_worker_out_of_file_descriptors_hands_the_job_back() {
    if !prlimit_works("a_worker_out_of_file_descriptors_hands_the_job_back") {
        return;
    }
    let data = temp_dir("descriptors-worker");
    let api = Server::start(&data, &["--workers", "0"]);
    let log = data.join("worker.log");
    let w = worker(&data, &log);
    wait_log(&log, "riskcert worker running", Duration::from_secs(30));
    let pid = w.0.id();
    std::thread::sleep(Duration::from_millis(500));
    set_soft_nofile(pid, lowest_free_fd(pid));
    let a = submit_example(&api.url, QUICK, &[]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let id = a.json()["id"].as_str().unwrap().to_string();
    wait_log(
        &log,
        "the machine lacks a resource",
        Duration::from_secs(60),
    );
    let job = get_json(&api.url, &format!("/jobs/{id}"), 200);
    assert_ne!(job["status"], "failed", "{job}");
    set_soft_nofile(pid, 1024);
    let done = wait_terminal(&api.url, &id, Duration::from_secs(180));
    assert_eq!(done["status"], "succeeded", "{done}");
    assert!(done["attempts"].as_u64().unwrap() >= 2, "{done}");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("Too many open files"), "{text}");
}

/// An upload that arrives on a connection accepted before the API process ran out of file
/// descriptors (its soft limit at its lowest free descriptor) cannot be stored: the answer
/// is a `503` with `Retry-After` saying so, and nothing is stored; once the limit is raised
/// the same upload is accepted. It was a `500 internal error` (resource probe).
#[test]
fn an_upload_without_a_file_descriptor_is_a_503() {
    use std::io::Write;
    if !prlimit_works("an_upload_without_a_file_descriptor_is_a_503") {
        return;
    }
    let data = temp_dir("descriptors-api");
    let api = Server::start(&data, &["--workers", "0"]);
    let addr = api.url.trim_start_matches("http://").to_string();
    let body = std::fs::read(crate::support::example_validation()).unwrap();
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    // Accepted (one descriptor more), then no descriptor is left for anything else.
    let ready = get_json(&api.url, "/readyz", 200);
    assert_eq!(ready["status"], "ready", "{ready}");
    std::thread::sleep(Duration::from_millis(300));
    set_soft_nofile(api.pid(), lowest_free_fd(api.pid()));
    let head = format!(
        "POST /jobs?{QUICK} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/x-ndjson\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).unwrap();
    let _ = s.write_all(&body);
    let a = crate::support::server::read_answer(&mut s);
    set_soft_nofile(api.pid(), 1024);
    assert_eq!(a.status, 503, "{}", String::from_utf8_lossy(&a.body));
    assert!(a.header("retry-after").is_some(), "{:?}", a.headers);
    assert!(crate::support::server::detail(&a).contains("file descriptor"));
    let jobs = get_json(&api.url, "/jobs", 200);
    assert_eq!(jobs["items"].as_array().map(Vec::len), Some(0), "{jobs}");
    let again = submit_example(&api.url, QUICK, &[]);
    assert_eq!(
        again.status,
        202,
        "{}",
        String::from_utf8_lossy(&again.body)
    );
}
