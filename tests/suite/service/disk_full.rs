//! A full disk: an upload is refused with a 503 that says so and when to ask again, a
//! certificate the database has no room for fails no job, and a
//! job whose outcome cannot be written is not fitted again and again while the disk stays
//! full (each takeover the database did not record used to start another fit); once space
//! is freed, the job finishes, its counters recorded, and a run cut short by the full disk
//! counts as no lease loss. The data directory lives on a small
//! tmpfs: the test needs root and `mount`, and skips saying why without them.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::support::server::{
    QUICK, Server, detail, http, submit_example, temp_dir, tiny_rollouts, wait_terminal,
};

/// A tmpfs of `size` mounted on a fresh directory, unmounted when dropped.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(size: &str) -> Option<Tmpfs> {
        Tmpfs::mount_with(size, "0700")
    }

    /// A tmpfs whose root has `mode` (0755 lets PostgreSQL's own user through).
    fn mount_with(size: &str, mode: &str) -> Option<Tmpfs> {
        let dir = temp_dir("tmpfs");
        let mounted = Command::new("mount")
            .args([
                "-t",
                "tmpfs",
                "-o",
                &format!("size={size},mode={mode}"),
                "tmpfs",
            ])
            .arg(&dir)
            .stderr(Stdio::piped())
            .output();
        match mounted {
            Ok(o) if o.status.success() => Some(Tmpfs(dir)),
            Ok(o) => {
                eprintln!(
                    "SKIP: cannot mount a tmpfs (needs root and CAP_SYS_ADMIN): {}; disk-full test skipped",
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                eprintln!("SKIP: no `mount` ({e}); disk-full test skipped");
                None
            }
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
        let _ = std::fs::remove_dir(&self.0);
    }
}

/// Write zeros to `path` until the file system is full.
fn fill(path: &Path) {
    let mut f = std::fs::File::create(path).unwrap();
    let block = vec![0u8; 64 * 1024];
    while f.write_all(&block).is_ok() {}
    let _ = f.sync_all();
}

/// How many times the log says a job was started.
fn starts(log: &Path) -> usize {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .matches("job started")
        .count()
}

/// A child process killed (and reaped) when dropped, so that a failing assertion leaves no
/// worker running.
pub(super) struct KillOnDrop(pub(super) std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A `riskcert worker` on the SQLite store of `data`, logging to `log`.
pub(super) fn worker(data: &Path, log: &Path) -> KillOnDrop {
    let url = format!("sqlite://{}", data.join("riskcert.db").display());
    worker_on(&url, data, log)
}

/// A `riskcert worker` on the store at `url` with the data directory `data`.
pub(super) fn worker_on(url: &str, data: &Path, log: &Path) -> KillOnDrop {
    let child = Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args([
            "worker",
            "--listen",
            "127.0.0.1:0",
            "--concurrent-fits",
            "1",
        ])
        .arg("--database-url")
        .arg(url)
        .arg("--data-dir")
        .arg(data)
        .args(["--lease", "3s", "--log", "info"])
        .stdout(Stdio::null())
        .stderr(Stdio::from(std::fs::File::create(log).unwrap()))
        .spawn()
        .expect("spawn riskcert worker");
    KillOnDrop(child)
}

/// The disk fills after a job was queued: a new upload is answered 503 ("out of disk
/// space", `Retry-After: 60`); a worker started then runs the job at most once while the
/// disk stays full (a claim the database could not record used to be taken for one, and
/// the job, still queued, was fitted again back to back); once space is freed the job
/// succeeds, every claim that ran it recorded (attempts = 1 + lease losses).
#[test]
fn a_full_disk_refuses_uploads_and_refits_nothing_until_space_returns() {
    let Some(fs) = Tmpfs::mount("24m") else {
        return;
    };
    let data = fs.0.join("data");
    let srv = Server::start(&data, &["--workers", "0"]);
    let a = submit_example(&srv.url, QUICK, &[]);
    assert_eq!(a.status, 202, "{}", detail(&a));
    let id = a.json()["id"].as_str().unwrap().to_string();
    let filler = fs.0.join("filler");
    fill(&filler);
    let refused = http(
        &srv.url,
        "POST",
        "/jobs?loss.clip=1",
        &[("content-type", "application/x-ndjson")],
        &tiny_rollouts(7),
    );
    assert_eq!(refused.status, 503, "{}", detail(&refused));
    assert!(
        detail(&refused).contains("out of disk space"),
        "{}",
        detail(&refused)
    );
    assert_eq!(refused.header("retry-after"), Some("60"));
    // An operator sees it in the metrics, apart from a full queue's or a draining 503.
    let m = String::from_utf8_lossy(&http(&srv.url, "GET", "/metrics", &[], b"").body).to_string();
    assert!(
        m.contains("riskcert_uploads_refused_out_of_space_total 1"),
        "{m}"
    );
    let log = temp_dir("disk-full-log").join("worker.log");
    let w = worker(&data, &log);
    std::thread::sleep(Duration::from_secs(12));
    let while_full = starts(&log);
    assert!(
        while_full <= 1,
        "the job was started {while_full} times while the disk was full"
    );
    std::fs::remove_file(&filler).unwrap();
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(180));
    drop(w);
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(
        done["attempts"].as_u64().unwrap(),
        1 + done["lease_losses"].as_u64().unwrap(),
        "{done}"
    );
}

/// The database's disk is full when a job's certificate is stored (on PostgreSQL the job's
/// row, its claim and heartbeats still fit in the table's pages; the certificate does not):
/// the job is not failed for it (it was, for good, with PostgreSQL's "could not extend file
/// … at line N" as its error); its lease expires, and once space is freed it is run again
/// and succeeds, and that run counts as no lease loss. Needs root (tmpfs) and PostgreSQL;
/// skips saying why without them.
#[test]
fn a_full_database_disk_delays_a_certificate_and_fails_no_job() {
    let Some(fs) = Tmpfs::mount_with("96m", "0755") else {
        return;
    };
    let Some(cluster) = crate::support::pg::Cluster::start_in(&fs.0) else {
        return;
    };
    let url = cluster.database();
    let data = temp_dir("db-full-data");
    let srv = Server::start(&data, &["--workers", "0", "--database-url", &url]);
    let log = temp_dir("db-full-log").join("worker.log");
    let w = worker_on(&url, &data, &log);
    // A first job gives the tables their first pages. Then the disk fills with the worker
    // idle: the next job's row, its claim, heartbeats and the failure a worker would write
    // still fit in those pages, its certificate does not.
    let first = submit_example(&srv.url, QUICK, &[]);
    let first = first.json()["id"].as_str().unwrap().to_string();
    let done = wait_terminal(&srv.url, &first, Duration::from_secs(120));
    assert_eq!(done["status"], "succeeded", "{done}");
    let filler = fs.0.join("filler");
    fill(&filler);
    let a = submit_example(&srv.url, QUICK, &[("Idempotency-Key", "second")]);
    assert_eq!(a.status, 202, "{}", detail(&a));
    let id = a.json()["id"].as_str().unwrap().to_string();
    let logged = |what: &str| {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains(what)
    };
    let until = std::time::Instant::now() + Duration::from_secs(90);
    while !logged("cannot write the job's outcome") {
        let job = crate::support::server::get_json(&srv.url, &format!("/jobs/{id}"), 200);
        assert_ne!(job["status"], "failed", "failed for a full disk: {job}");
        assert!(
            std::time::Instant::now() < until,
            "the outcome write never met the full disk: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    std::fs::remove_file(&filler).unwrap();
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(180));
    drop(w);
    assert_eq!(done["status"], "succeeded", "{done}");
    // The run the full disk cut short is no lease loss.
    assert_eq!(done["lease_losses"], 0, "{done}");
    // The worker opened a migrated database: PostgreSQL's INFO notice that the migrations
    // table exists is not in an `info` log.
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains("job started") && !text.contains("already exists, skipping"),
        "{text}"
    );
}

/// A data directory whose upload area cannot be written (its volume mounted read-only,
/// here `tmp/` on a tmpfs remounted `ro`) refuses an upload with a `503` that says so, not
/// a `500` "internal error" (store probe: `uploads/` not writable by the service's user);
/// nothing is stored, and the same upload is accepted once the area is writable again.
#[test]
fn an_unwritable_upload_area_is_a_503_that_says_so() {
    let Some(area) = Tmpfs::mount("16m") else {
        return;
    };
    let dir = temp_dir("read-only-uploads");
    let srv = Server::start(&dir, &[]);
    // The server made its tmp/ at start-up; the tmpfs takes its place.
    let tmp = dir.join("tmp");
    let bind = |args: &[&str]| Command::new("mount").args(args).status().unwrap().success();
    assert!(bind(&[
        "--bind",
        area.0.to_str().unwrap(),
        tmp.to_str().unwrap()
    ]));
    assert!(bind(&["-o", "remount,ro,bind", tmp.to_str().unwrap()]));
    let post = || {
        http(
            &srv.url,
            "POST",
            "/jobs?loss.clip=1",
            &[("Content-Type", "application/x-ndjson")],
            &tiny_rollouts(5),
        )
    };
    let a = post();
    let _ = Command::new("umount").arg("-l").arg(&tmp).status();
    assert_eq!(a.status, 503, "{}", String::from_utf8_lossy(&a.body));
    assert!(a.header("retry-after").is_some());
    let why = detail(&a);
    assert!(why.contains("cannot be written"), "{why}");
    assert_eq!(post().status, 202, "the area is writable again");
}

/// The disk fills while a job is being fitted, so neither its heartbeats nor its outcome
/// can be written and its lease runs out: once space is freed the job is run again and
/// succeeds, and that run cut short by the full disk is no lease loss (the worker saw the
/// store fail). Counting it moved sound jobs towards the give-up limit: 4 attempts and 3
/// losses in the store probe, five would have failed the job.
#[test]
fn a_run_cut_short_by_a_full_disk_is_no_lease_loss() {
    let Some(fs) = Tmpfs::mount("24m") else {
        return;
    };
    let data = fs.0.join("data");
    let srv = Server::start(&data, &["--workers", "0"]);
    let settings = "loss.clip=500000&preset=paper&train.epochs=8&train.early_stopping=false";
    let a = submit_example(&srv.url, settings, &[]);
    assert_eq!(a.status, 202, "{}", detail(&a));
    let id = a.json()["id"].as_str().unwrap().to_string();
    let log = temp_dir("disk-full-cut-log").join("worker.log");
    let w = worker(&data, &log);
    let logged = |what: &str, within: Duration| {
        let until = std::time::Instant::now() + within;
        while !std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains(what)
        {
            assert!(
                std::time::Instant::now() < until,
                "the worker never logged {what:?}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    logged("job started", Duration::from_secs(60));
    let filler = fs.0.join("filler");
    fill(&filler);
    logged("cannot write the job's outcome", Duration::from_secs(180));
    std::fs::remove_file(&filler).unwrap();
    let done = wait_terminal(&srv.url, &id, Duration::from_secs(180));
    drop(w);
    assert_eq!(done["status"], "succeeded", "{done}");
    assert!(done["attempts"].as_u64().unwrap() >= 2, "{done}");
    assert_eq!(done["lease_losses"], 0, "{done}");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("not counted towards giving up"), "{text}");
}
