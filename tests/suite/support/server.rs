//! The service harness: a real `riskcert serve` on a free port with a temporary data
//! directory, a small HTTP client (and raw-socket helpers for requests it cannot send), job
//! polling, small generated rollouts and the checks every service test shares.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::support::example_validation;

/// Settings that make a job on the example rollouts take about a second.
pub const QUICK: &str =
    "loss.clip=500000&preset=paper&stages=2&train.epochs=2&episode_order=shuffled";
/// Settings that make a job on the example rollouts run for tens of seconds, with progress.
pub const SLOW: &str = "loss.clip=500000&preset=paper&train.epochs=400&train.early_stopping=false";

/// A running `riskcert serve`.
pub struct Server {
    child: Child,
    /// `http://127.0.0.1:PORT`.
    pub url: String,
}

impl Server {
    /// Start the binary on a free port with `extra` flags and wait for its address.
    pub fn start(data_dir: &Path, extra: &[&str]) -> Server {
        Server::spawn(data_dir, extra, "warn", Stdio::inherit())
    }

    /// [`Server::start`] with the log filter `log` and the logs (stderr) sent to `stderr`.
    pub fn spawn(data_dir: &Path, extra: &[&str], log: &str, stderr: Stdio) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .arg("serve")
            .args(["--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(["--log", log])
            .args(extra)
            .env_remove("RISKCERT_TOKENS")
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("spawn riskcert serve");
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let url = loop {
            match lines.next() {
                Some(Ok(l)) => {
                    if let Some(u) = l.strip_prefix("riskcert listening on ") {
                        break u.trim().to_string();
                    }
                }
                _ => panic!("riskcert serve exited before listening"),
            }
        };
        // Keep draining stdout so the child never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        Server { child, url }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL, and reap.
    pub fn kill9(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    /// SIGTERM (the process keeps running while it drains).
    pub fn sigterm(&self) {
        let s = Command::new("kill")
            .args(["-TERM", &self.pid().to_string()])
            .status()
            .unwrap();
        assert!(s.success());
    }

    /// Wait for the process to exit; its exit status.
    pub fn wait_exit(mut self, timeout: Duration) -> std::process::ExitStatus {
        let until = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(
                Instant::now() < until,
                "riskcert serve did not exit in {timeout:?}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// A free local port (bound, then released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A fresh, empty directory for one test.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "riskcert-service-{name}-{}-{}",
        std::process::id(),
        riskcert::store::new_id()
    ));
    std::fs::create_dir_all(&d).unwrap();
    // Private, as a data directory should be (the server warns about one others may enter).
    #[cfg(unix)]
    std::fs::set_permissions(&d, std::os::unix::fs::PermissionsExt::from_mode(0o700)).unwrap();
    d
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An HTTP answer.
#[derive(Debug)]
pub struct Answer {
    /// Status code.
    pub status: u16,
    /// Headers (lower-case names).
    pub headers: Vec<(String, String)>,
    /// Body.
    pub body: Vec<u8>,
}

impl Answer {
    /// The body as JSON.
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "status {}: body is not JSON ({e}): {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }

    /// A header's value.
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }
}

/// A plain HTTP/1.1 request over a fresh connection (the client the tests trust least is
/// the one they wrote the least of: this is 40 lines over `TcpStream`).
pub fn http(url: &str, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Answer {
    let addr = url.trim_start_matches("http://");
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    // A server may answer (401/403/413/415) and close before reading the whole body.
    let _ = s.write_all(body);
    read_answer(&mut s)
}

/// Read one HTTP/1.1 response (Content-Length or chunked; the server closes after it).
pub fn read_answer(s: &mut TcpStream) -> Answer {
    let mut raw = Vec::new();
    // A reset after the answer (the server closed with our body unread) ends the read too.
    let mut buf = [0u8; 1 << 16];
    loop {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => raw.extend_from_slice(&buf[..n]),
            Err(e) if !raw.is_empty() => {
                let _ = e;
                break;
            }
            Err(e) => panic!("reading the answer: {e}"),
        }
    }
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("no header end");
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut lines = head.split("\r\n");
    let status: u16 = lines
        .next()
        .unwrap()
        .split(' ')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let mut body = raw[split + 4..].to_vec();
    if headers
        .iter()
        .any(|(k, v)| k == "transfer-encoding" && v.contains("chunked"))
    {
        body = dechunk(&body);
    }
    Answer {
        status,
        headers,
        body,
    }
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let size = usize::from_str_radix(String::from_utf8_lossy(&b[..eol]).trim(), 16).unwrap();
        if size == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + size]);
        b = &b[eol + 2 + size + 2..];
    }
}

/// `riskcert gate --job ID --metric value_risk.bound --max 1 --wait WAIT`: its exit code and
/// the start of its one-line answer.
pub fn gate_cli(url: &str, job: &str, wait: &str, code: i32, says: &str) {
    let o = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "gate",
            "--url",
            url,
            "--job",
            job,
            "--metric",
            "value_risk.bound",
        ])
        .args(["--max", "1", "--wait", wait])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(code), "{out}");
    assert!(out.starts_with(says), "{out}");
}

/// Start `POST /jobs?{QUICK}` with the whole `body`'s Content-Length but send only its first
/// `sent` bytes; the open connection, for the caller to finish, stall or drop.
pub fn partial_upload(url: &str, body: &[u8], sent: usize) -> TcpStream {
    let addr = url.trim_start_matches("http://");
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    write!(
        s,
        "POST /jobs?{QUICK} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/x-ndjson\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    s.write_all(&body[..sent]).unwrap();
    s.flush().unwrap();
    s
}

/// GET a JSON document, expecting `status`.
pub fn get_json(url: &str, path: &str, status: u16) -> Value {
    let a = http(url, "GET", path, &[], b"");
    assert_eq!(
        a.status,
        status,
        "GET {path}: {}",
        String::from_utf8_lossy(&a.body)
    );
    a.json()
}

/// POST the example validation rollouts with `query` settings.
pub fn submit_example(url: &str, query: &str, extra: &[(&str, &str)]) -> Answer {
    let body = std::fs::read(example_validation()).unwrap();
    let mut headers = vec![("Content-Type", "application/x-ndjson")];
    headers.extend_from_slice(extra);
    http(url, "POST", &format!("/jobs?{query}"), &headers, &body)
}

/// POST a multipart/form-data body of `parts` (name, filename, content type, bytes) to
/// `/jobs?{query}`.
pub fn submit_multipart(
    url: &str,
    query: &str,
    parts: &[(&str, Option<&str>, &str, &[u8])],
) -> Answer {
    let (body, ct) = multipart(parts);
    http(
        url,
        "POST",
        &format!("/jobs?{query}"),
        &[("Content-Type", &ct)],
        &body,
    )
}

/// A multipart/form-data body of `parts` (name, filename, content type, bytes) and its
/// Content-Type header value.
fn multipart(parts: &[(&str, Option<&str>, &str, &[u8])]) -> (Vec<u8>, String) {
    let boundary = "riskcert-boundary-7d3f";
    let mut body = Vec::new();
    for (name, filename, ct, bytes) in parts {
        body.extend_from_slice(
            format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"").as_bytes(),
        );
        if let Some(f) = filename {
            body.extend_from_slice(format!("; filename=\"{f}\"").as_bytes());
        }
        body.extend_from_slice(format!("\r\nContent-Type: {ct}\r\n\r\n").as_bytes());
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (body, format!("multipart/form-data; boundary={boundary}"))
}

/// Poll a job until `done(job)` or the timeout; the last job JSON.
pub fn wait_job(url: &str, id: &str, timeout: Duration, done: impl Fn(&Value) -> bool) -> Value {
    let until = Instant::now() + timeout;
    loop {
        let job = get_json(url, &format!("/jobs/{id}"), 200);
        if done(&job) {
            return job;
        }
        assert!(
            Instant::now() < until,
            "job {id} not done in {timeout:?}: {job}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Poll until the job is in a terminal state.
pub fn wait_terminal(url: &str, id: &str, timeout: Duration) -> Value {
    wait_job(url, id, timeout, |j| {
        matches!(
            j["status"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        )
    })
}

pub fn files_in(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default()
}

/// No job in the store and no file in `uploads/` or `tmp/`.
pub fn assert_nothing_stored(url: &str, dir: &Path) {
    let jobs = get_json(url, "/jobs", 200);
    assert_eq!(jobs["items"].as_array().unwrap().len(), 0, "{jobs}");
    for sub in ["uploads", "tmp"] {
        let files = files_in(&dir.join(sub));
        assert!(files.is_empty(), "{sub}/: {files:?}");
    }
}

/// Validate an answer against openapi.yaml (status, content type, schema).
pub fn check(method: &str, template: &str, a: &Answer) {
    let ct = a.header("content-type").unwrap_or_default().to_string();
    let body = if ct.contains("json") {
        a.json()
    } else {
        Value::String(String::from_utf8_lossy(&a.body).to_string())
    };
    if let Err(e) =
        crate::support::openapi::validate_response(method, template, a.status, &ct, &body)
    {
        panic!(
            "{method} {template} → {}: not as openapi.yaml says: {e}",
            a.status
        );
    }
}

/// Submits job `i`: [`tiny_rollouts`] with salt i mod 8 under `settings` and `seed=i`;
/// asserts the 202 and returns the job id.
pub fn submit(url: &str, settings: &str, i: usize) -> String {
    let a = http(
        url,
        "POST",
        &format!("/jobs?{settings}&seed={i}"),
        &[("Content-Type", "application/x-ndjson")],
        &tiny_rollouts(i as u64 % 8),
    );
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    a.json()["id"].as_str().unwrap().to_string()
}

/// Small generated rollouts (24 episodes × 30 steps, obs 4, act 2): a job on them with
/// [`TINY`] takes a fraction of a second.
pub fn tiny_rollouts(salt: u64) -> Vec<u8> {
    let mut s = String::new();
    let mut x = salt.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x % 1000) as f64 / 1000.0
    };
    for _ in 0..24 {
        let obs: Vec<String> = (0..30)
            .map(|_| {
                format!(
                    "[{:.3}, {:.3}, {:.3}, {:.3}]",
                    next(),
                    next(),
                    next(),
                    next()
                )
            })
            .collect();
        let act: Vec<String> = (0..30)
            .map(|_| format!("[{:.3}, {:.3}]", next(), next()))
            .collect();
        let rew: Vec<String> = (0..30).map(|_| format!("{:.3}", next())).collect();
        s.push_str(&format!(
            "{{\"observations\": [{}], \"actions\": [{}], \"rewards\": [{}], \"terminated\": false, \"truncated\": true}}\n",
            obs.join(", "),
            act.join(", "),
            rew.join(", ")
        ));
    }
    s.into_bytes()
}

/// Settings that make a job on [`tiny_rollouts`] take a fraction of a second.
pub const TINY: &str =
    "loss.clip=100&preset=paper&stages=2&train.epochs=1&model.hidden=16,16&baselines=false";

pub fn peak_rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// `127.0.0.1:PORT` of a server URL.
pub fn addr(url: &str) -> &str {
    url.trim_start_matches("http://")
}

/// A raw request text over a fresh connection (for headers `http` sets itself, like Host).
pub fn raw(url: &str, request: &str) -> Answer {
    let mut s = TcpStream::connect(addr(url)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    read_answer(&mut s)
}

/// The `detail` of a problem answer (empty when there is none).
pub fn detail(a: &Answer) -> String {
    a.json()["detail"].as_str().unwrap_or_default().to_string()
}
