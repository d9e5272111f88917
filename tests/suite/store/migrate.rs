//! `riskcert migrate-store` refuses what would lose rows or leak a secret: a source that a
//! running process still uses, a URL of a scheme no store runs on or of none, a source that
//! does not exist, a SQLite file in a missing directory, a data directory that does not
//! exist (nothing created); passwords in
//! URLs never reach its output; the SQLite file it creates is its owner's only (0600).

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use crate::support::server::{SLOW, Server, submit_example, temp_dir, wait_job};

/// `riskcert migrate-store`, run in `data_dir` where it exists (so a URL taken for a
/// relative file name would leave that file there).
fn migrate(from: &str, to: &str, data_dir: &Path) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_riskcert"));
    c.args(["migrate-store", "--from", from, "--to", to, "--data-dir"])
        .arg(data_dir);
    if data_dir.is_dir() {
        c.current_dir(data_dir);
    }
    c.output().unwrap()
}

/// The exit code 2 (nothing copied, as a refused `serve` start-up) and stderr of a refused
/// migration, with a check that no secret leaked.
fn refused(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(!err.contains("S3cretPW"), "a password in the output: {err}");
    err
}

fn sqlite_url(path: &Path) -> String {
    format!("sqlite://{}", path.display())
}

#[test]
fn migrate_store_refuses_a_store_in_use() {
    let dir = temp_dir("migrate-live");
    let srv = Server::start(&dir, &[]);
    let answer = submit_example(&srv.url, SLOW, &[]);
    let job = answer.json()["id"].as_str().unwrap().to_string();
    wait_job(&srv.url, &job, Duration::from_secs(60), |j| {
        j["status"] == "running"
    });
    let from = sqlite_url(&dir.join("riskcert.db"));
    let target = temp_dir("migrate-live-target").join("copy.db");
    let err = refused(&migrate(&from, &sqlite_url(&target), &dir));
    for part in [
        "1 running job(s) with live leases",
        &job,
        "nothing was copied",
    ] {
        assert!(err.contains(part), "{part:?} not in {err}");
    }
    // Stopped, the server releases its lease, and the same migration copies every row.
    srv.sigterm();
    srv.wait_exit(Duration::from_secs(60));
    std::fs::remove_file(&target).unwrap();
    let o = migrate(&from, &sqlite_url(&target), &dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("1 jobs"));
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&target).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "the migrated database is {mode:o}");
    }
}

#[test]
fn migrate_store_names_bad_urls_and_directories_without_their_passwords() {
    let dir = temp_dir("migrate-urls");
    // An empty file is an empty SQLite database: a source to copy from.
    std::fs::write(dir.join("copy.db"), b"").unwrap();
    let target = sqlite_url(&dir.join("copy.db"));
    // A setting PostgreSQL's driver refuses at once; the password stays hidden.
    let err = refused(&migrate(
        "postgres://rc:S3cretPW@127.0.0.1:1/rc?sslmode=bogus",
        &target,
        &dir,
    ));
    assert!(
        err.contains("--from: cannot open the database postgres://rc:***@127.0.0.1:1/rc"),
        "{err}"
    );
    assert!(err.contains("bogus"), "{err}");
    // Another scheme is not taken for a SQLite file name.
    let err = refused(&migrate(&target, "mysql://rc:S3cretPW@db/rc", &dir));
    assert!(
        err.contains("--to: cannot open the database mysql://rc:***@db/rc"),
        "{err}"
    );
    assert!(
        err.contains("`mysql://` is not a database riskcert runs on"),
        "{err}"
    );
    // A SQLite file in a directory that does not exist names the directory.
    let missing = dir.join("no-such-dir");
    let err = refused(&migrate(
        &target,
        &sqlite_url(&missing.join("copy.db")),
        &dir,
    ));
    assert!(
        err.contains(&format!(
            "the directory {} of the SQLite database does not exist",
            missing.display()
        )),
        "{err}"
    );
    // A data directory that does not exist is named, and not created.
    let err = refused(&migrate(&target, &target, &missing));
    assert!(
        err.contains(&format!(
            "--data-dir {}: not a directory",
            missing.display()
        )),
        "{err}"
    );
    assert!(!missing.exists());
    // A libpq key=value string (or any string with no scheme) is refused, not opened as a
    // SQLite file named after it, with its password hidden.
    let libpq = "host=127.0.0.1 port=1 user=rc password=S3cretPW dbname=rc";
    let err = refused(&migrate(&target, libpq, &dir));
    // However the password is spelled (libpq allows spaces, quotes, tabs; a URL without
    // its `//`), it is never shown.
    for odd in [
        "host=db password = S3cretPW user=app",
        "host=db password='S3cretPW x' user=app",
        "host=db\tpassword=S3cretPW",
        "postgres:app:S3cretPW@h/db",
        "host=db password=S3cretPW options=a://b",
        "postgres://rc:S3cretPW/x@127.0.0.1:1/rc",
        "postgres://rc@127.0.0.1:1/rc?pass%77ord=S3cretPW",
    ] {
        refused(&migrate(&target, odd, &dir));
    }
    assert!(
        err.contains("the database URL has no scheme") && err.contains("not shown"),
        "{err}"
    );
    assert!(
        !dir.join(libpq).exists(),
        "a SQLite file named after the string"
    );
    // A source that does not exist is refused, not created empty and "copied".
    let typo = dir.join("typo.db");
    let err = refused(&migrate(&sqlite_url(&typo), &target, &dir));
    assert!(
        err.contains(&format!(
            "--from: {} is no SQLite database file",
            typo.display()
        )),
        "{err}"
    );
    assert!(!typo.exists(), "the missing source was created");
    // A scheme in capitals names the same file (sqlx strips only `sqlite:`: it opened a
    // file named `SQLITE:…`), and a store in memory is no target.
    let upper = dir.join("upper.db");
    let o = migrate(&target, &format!("SQLITE:{}", upper.display()), &dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        upper.is_file(),
        "the migrated store is not at {}",
        upper.display()
    );
    let err = refused(&migrate(
        &target,
        &format!("sqlite://{}?vfs=memdb", dir.join("m.db").display()),
        &dir,
    ));
    assert!(err.contains("the SQLite VFS `memdb`"), "{err}");
}
