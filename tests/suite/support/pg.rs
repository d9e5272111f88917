//! Throw-away PostgreSQL clusters for the tests: `initdb` and `pg_ctl` from the
//! distribution's `/usr/lib/postgresql/*/bin/`, run as the `postgres` user when the tests run
//! as root (PostgreSQL refuses root), in a temporary directory on a free TCP port of
//! 127.0.0.1, with trust authentication. One cluster is shared by the tests (each gets its
//! own database); a watchdog stops it when the test process ends. [`Cluster::start`] gives a
//! private one (stopped when dropped) for tests that stop and restart the server.
//! Without the binaries (`apt-get install postgresql`), the PostgreSQL tests skip, saying so.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::support::server::free_port;

/// The newest installed PostgreSQL's `bin/` directory.
fn bin_dir() -> Option<PathBuf> {
    let mut dirs: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .flatten()
        .filter_map(|e| {
            let v: u32 = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").exists().then_some((v, bin))
        })
        .collect();
    dirs.sort();
    dirs.pop().map(|(_, b)| b)
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

/// A command run as the cluster's owner (`postgres` when we are root).
fn as_owner(program: &Path) -> Command {
    if is_root() {
        let mut c = Command::new("runuser");
        c.args(["-u", "postgres", "--"]).arg(program);
        c
    } else {
        Command::new(program)
    }
}

/// A running PostgreSQL cluster.
#[derive(Debug)]
pub struct Cluster {
    bin: PathBuf,
    dir: PathBuf,
    /// Its TCP port on 127.0.0.1.
    pub port: u16,
    /// Stop it (and remove its directory) when dropped.
    owned: bool,
}

static NEXT_DB: AtomicU64 = AtomicU64::new(0);

impl Cluster {
    /// `initdb` a cluster in a new temporary directory and start it; `None` (saying why on
    /// stderr) when PostgreSQL is not installed.
    pub fn start() -> Option<Cluster> {
        Cluster::start_in(&std::env::temp_dir())
    }

    /// [`Cluster::start`] with the cluster's directory under `parent` (a small file system
    /// that a test fills, say; `parent` must let the cluster's owner through).
    pub fn start_in(parent: &Path) -> Option<Cluster> {
        let Some(bin) = bin_dir() else {
            eprintln!(
                "SKIP: no PostgreSQL binaries under /usr/lib/postgresql/*/bin (apt-get install postgresql); PostgreSQL test skipped"
            );
            return None;
        };
        let dir = parent.join(format!(
            "riskcert-pg-{}-{}",
            std::process::id(),
            riskcert::store::new_id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        if is_root() {
            let ok = Command::new("chown")
                .arg("postgres:postgres")
                .arg(&dir)
                .status()
                .is_ok_and(|s| s.success());
            assert!(ok, "cannot chown {} to postgres", dir.display());
        }
        let out = as_owner(&bin.join("initdb"))
            .arg("-D")
            .arg(dir.join("data"))
            .args([
                "-U",
                "postgres",
                "--auth=trust",
                "--locale=C",
                "-E",
                "UTF8",
                "--no-sync",
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "initdb: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let cluster = Cluster {
            bin,
            dir,
            port: free_port(),
            owned: true,
        };
        cluster.resume();
        Some(cluster)
    }

    /// Start the server (again) on its port and wait until it accepts connections.
    pub fn resume(&self) {
        // The Unix socket goes to the temporary directory itself (its name holds the port):
        // under a deep `dir` its path would pass the 107-byte limit of a socket address.
        let opts = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=300",
            self.port,
            std::env::temp_dir().display()
        );
        let status = as_owner(&self.bin.join("pg_ctl"))
            .arg("-D")
            .arg(self.dir.join("data"))
            .args(["-o", &opts, "-l"])
            .arg(self.dir.join("log"))
            .args(["-w", "-t", "60", "start"])
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(
            status.success(),
            "pg_ctl start failed (see {}/log)",
            self.dir.display()
        );
        let until = Instant::now() + Duration::from_secs(30);
        while !self.ready() {
            assert!(Instant::now() < until, "PostgreSQL did not become ready");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn ready(&self) -> bool {
        Command::new(self.bin.join("pg_isready"))
            .args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-q"])
            .status()
            .is_ok_and(|s| s.success())
    }

    /// Stop the server at once (`immediate`: like a crash of the database host).
    pub fn stop(&self) {
        let _ = as_owner(&self.bin.join("pg_ctl"))
            .arg("-D")
            .arg(self.dir.join("data"))
            .args(["-m", "immediate", "-w", "stop"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }

    /// A new empty database on this cluster; its URL.
    pub fn database(&self) -> String {
        let name = format!("t{}", NEXT_DB.fetch_add(1, Ordering::SeqCst));
        let out = Command::new(self.bin.join("createdb"))
            .args([
                "-h",
                "127.0.0.1",
                "-p",
                &self.port.to_string(),
                "-U",
                "postgres",
                &name,
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "createdb: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        format!("postgres://postgres@127.0.0.1:{}/{name}", self.port)
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if self.owned {
            self.stop();
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// The cluster shared by the tests, started at first use; a watchdog process stops it once
/// this test process has exited. `None` (saying why) without PostgreSQL.
pub fn shared() -> Option<&'static Cluster> {
    static SHARED: OnceLock<Option<Cluster>> = OnceLock::new();
    SHARED
        .get_or_init(|| {
            let mut c = Cluster::start()?;
            c.owned = false;
            let script = format!(
                "while [ -d /proc/{pid} ]; do sleep 1; done; {ctl} -D {data} -m immediate stop >/dev/null 2>&1; rm -rf {dir}",
                pid = std::process::id(),
                ctl = c.bin.join("pg_ctl").display(),
                data = c.dir.join("data").display(),
                dir = c.dir.display(),
            );
            let _ = as_owner(Path::new("sh"))
                .args(["-c", &script])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn();
            Some(c)
        })
        .as_ref()
}

/// A new database on the shared cluster, or `None` (saying why) without PostgreSQL.
pub fn database() -> Option<String> {
    shared().map(Cluster::database)
}
