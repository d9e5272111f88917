//! The environment a server starts in: a stdout or stderr it cannot write (`> /dev/full`)
//! is no reason to die, and the data directory is private whatever the umask.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use super::disk_full::KillOnDrop;
use crate::support::server::{QUICK, free_port, get_json, http, submit_example, temp_dir};

/// Wait until `url`'s `/livez` answers 200, or panic if `child` exits first.
fn wait_live(url: &str, child: &mut std::process::Child) {
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            panic!("the process exited before serving: {s:?}");
        }
        let addr = url.trim_start_matches("http://");
        if std::net::TcpStream::connect(addr).is_ok()
            && http(url, "GET", "/livez", &[], b"").status == 200
        {
            return;
        }
        assert!(Instant::now() < until, "{url} never served /livez");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// SIGTERM `child` and wait for it; its exit status.
fn stop(child: &mut std::process::Child) -> std::process::ExitStatus {
    Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(Instant::now() < until, "no exit after SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `serve` and `worker` with stdout and stderr on `/dev/full` start, serve and stop with
/// status 0. They panicked at start-up (exit 101, "failed printing to stdout") when the
/// line announcing their address could not be written (resource probe).
#[test]
fn an_unwritable_stdout_or_stderr_is_no_reason_to_die() {
    if !Path::new("/dev/full").exists() {
        eprintln!("SKIP an_unwritable_stdout_or_stderr_is_no_reason_to_die: no /dev/full here");
        return;
    }
    let dir = temp_dir("dev-full");
    let full = || {
        Stdio::from(
            std::fs::OpenOptions::new()
                .write(true)
                .open("/dev/full")
                .unwrap(),
        )
    };
    let port = free_port();
    let mut serve = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args([
                "serve",
                "--bind",
                &format!("127.0.0.1:{port}"),
                "--data-dir",
            ])
            .arg(&dir)
            .args(["--log", "info"])
            .env_remove("RISKCERT_TOKENS")
            .stdout(full())
            .stderr(full())
            .spawn()
            .unwrap(),
    );
    let url = format!("http://127.0.0.1:{port}");
    wait_live(&url, &mut serve.0);
    let a = submit_example(&url, QUICK, &[]);
    assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
    let port = free_port();
    let mut worker = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args([
                "worker",
                "--listen",
                &format!("127.0.0.1:{port}"),
                "--database-url",
            ])
            .arg(format!("sqlite://{}", dir.join("riskcert.db").display()))
            .arg("--data-dir")
            .arg(&dir)
            .stdout(full())
            .stderr(full())
            .spawn()
            .unwrap(),
    );
    wait_live(&format!("http://127.0.0.1:{port}"), &mut worker.0);
    assert!(stop(&mut worker.0).success());
    assert!(stop(&mut serve.0).success());
}

/// Mode bits of `path`.
fn mode(path: &Path) -> u32 {
    std::fs::metadata(path).unwrap().permissions().mode() & 0o777
}

/// Under umask 0777 (files created mode 0000, unreadable to a server that is not root) and
/// 0000 alike, the data directory is 0700 and the database, its uploads and their
/// directory are 0600 / 0700, as docs/service.md says (they followed the umask: resource
/// probe).
#[test]
fn the_data_directory_is_private_whatever_the_umask() {
    for umask in ["0777", "0000"] {
        let dir = temp_dir(&format!("umask-{umask}")).join("data");
        let mut child = KillOnDrop(Command::new("sh")
            .arg("-c")
            .arg(format!(
                "umask {umask}; exec \"$0\" serve --bind 127.0.0.1:0 --data-dir \"$1\" --log warn"
            ))
            .arg(env!("CARGO_BIN_EXE_riskcert"))
            .arg(&dir)
            .env_remove("RISKCERT_TOKENS")
            .stdout(Stdio::piped())
            .spawn()
            .unwrap());
        let mut lines =
            std::io::BufRead::lines(std::io::BufReader::new(child.0.stdout.take().unwrap()));
        let url = lines
            .find_map(|l| {
                l.ok()?
                    .strip_prefix("riskcert listening on ")
                    .map(str::to_string)
            })
            .expect("the server announces its address");
        let a = submit_example(&url, QUICK, &[]);
        assert_eq!(
            a.status,
            202,
            "umask {umask}: {}",
            String::from_utf8_lossy(&a.body)
        );
        let ready = get_json(&url, "/readyz", 200);
        assert_eq!(ready["status"], "ready");
        assert_eq!(mode(&dir), 0o700, "umask {umask}: the data directory");
        assert_eq!(
            mode(&dir.join("riskcert.db")),
            0o600,
            "umask {umask}: the database"
        );
        let uploads = dir.join("uploads");
        assert_eq!(mode(&uploads), 0o700, "umask {umask}: uploads/");
        for f in std::fs::read_dir(&uploads).unwrap() {
            let p = f.unwrap().path();
            assert_eq!(mode(&p), 0o600, "umask {umask}: {}", p.display());
        }
        assert!(stop(&mut child.0).success());
    }
}
