//! The store's schema across processes and versions: several processes that open one new
//! SQLite store at once all come up (one applies the migrations, the others wait for it),
//! and a database that a newer riskcert (or a hand) changed is refused with what to do,
//! nothing written.

use std::time::Duration;

use riskcert::store::Store;

use super::rt;
use crate::support::server::temp_dir;
use crate::support::store::raw_pool;

/// Four stores opened at once on one new SQLite data directory, eight times over: every
/// open succeeds and the schema is applied once. Before, the migrator took no lock, and one
/// open of two usually failed (`table uploads already exists`, `database is locked`).
#[test]
fn stores_opened_at_once_on_a_new_sqlite_file_all_open() {
    for round in 0..8 {
        let dir = temp_dir(&format!("migrate-race-{round}"));
        rt().block_on(async {
            let opens = (0..4).map(|_| {
                let dir = dir.clone();
                tokio::spawn(async move { Store::open(&dir, None).await })
            });
            let stores: Vec<Store> = futures_join(opens).await;
            let raw = raw_pool(&stores[0]).await;
            let applied: Vec<(i64,)> =
                sqlx::query_as("SELECT version FROM _sqlx_migrations ORDER BY version")
                    .fetch_all(&raw)
                    .await
                    .unwrap();
            assert_eq!(applied, [(1,), (2,), (3,)], "round {round}");
            for s in stores {
                s.close().await;
            }
        });
    }
}

/// Openers that name one new database by two paths (the file and a symlink to it) take
/// turns too: the lock is the file's, not the name's. With the lock on the name as given,
/// the re-probe saw 11 failed starts in 10 rounds of four.
#[test]
fn openers_naming_one_database_through_a_symlink_take_turns() {
    for round in 0..6 {
        let dir = temp_dir(&format!("migrate-link-{round}"));
        let real = dir.join("real.db");
        let link = dir.join("link.db");
        std::fs::File::create(&real).unwrap();
        std::os::unix::fs::symlink(&real, &link).unwrap();
        rt().block_on(async {
            let opens = (0..4).map(|i| {
                let data = dir.join(format!("data-{i}"));
                std::fs::create_dir_all(&data).unwrap();
                let url = format!("sqlite://{}", [&real, &link][i % 2].display());
                tokio::spawn(async move { Store::open(&data, Some(&url)).await })
            });
            for s in futures_join(opens).await {
                s.close().await;
            }
        });
    }
}

/// Await every open; each must have succeeded.
async fn futures_join(
    opens: impl Iterator<Item = tokio::task::JoinHandle<riskcert::store::Result<Store>>>,
) -> Vec<Store> {
    let mut stores = Vec::new();
    for (i, h) in opens.collect::<Vec<_>>().into_iter().enumerate() {
        match h.await.unwrap() {
            Ok(s) => stores.push(s),
            Err(e) => panic!("open {i} of 4 failed: {e}"),
        }
    }
    stores
}

/// A database with a migration this binary does not know (a newer riskcert wrote it), or
/// with one of its migrations changed, is refused naming the migration and saying what to
/// do, and the file is not written.
#[test]
fn a_database_from_a_newer_riskcert_is_refused_saying_what_to_do() {
    let cases = [
        (
            "INSERT INTO _sqlx_migrations (version, description, installed_on, success, checksum, execution_time) \
             VALUES (99, 'from the future', CURRENT_TIMESTAMP, 1, x'00', 0)",
            "newer riskcert",
        ),
        (
            "UPDATE _sqlx_migrations SET checksum = x'00' WHERE version = 2",
            "changed",
        ),
    ];
    for (damage, says) in cases {
        let dir = temp_dir("migrate-newer");
        rt().block_on(async {
            let store = Store::open(&dir, None).await.unwrap();
            let raw = raw_pool(&store).await;
            sqlx::query(sqlx::AssertSqlSafe(damage.to_string()))
                .execute(&raw)
                .await
                .unwrap();
            raw.close().await;
            store.close().await;
        });
        let db = dir.join("riskcert.db");
        let before = std::fs::read(&db).unwrap();
        // A refused start makes no directory (it made uploads/ and tmp/ first).
        for sub in ["uploads", "tmp"] {
            std::fs::remove_dir(dir.join(sub)).unwrap();
        }
        let Err(e) = rt().block_on(Store::open(&dir, None)) else {
            panic!("the database opened");
        };
        let text = e.to_string();
        assert!(text.contains(says), "{text}");
        assert!(text.contains("backup"), "no way out in: {text}");
        assert!(!dir.join("uploads").exists() && !dir.join("tmp").exists());
        std::thread::sleep(Duration::from_millis(10));
        assert_eq!(
            std::fs::read(&db).unwrap(),
            before,
            "the refused database was written"
        );
    }
}

/// A SQLite file that cannot be opened is named, with what its error code means and what
/// to do: a directory where the file should be, and a file of other bytes. sqlx's text
/// ("unable to open database file", "file is not a database") named no file.
#[test]
fn an_unopenable_sqlite_file_is_named_with_what_to_do() {
    for (garbage, says) in [(false, "is it a file"), (true, "no SQLite database")] {
        let dir = temp_dir("unopenable");
        let db = dir.join("riskcert.db");
        if garbage {
            std::fs::write(&db, vec![b'x'; 8192]).unwrap();
        } else {
            std::fs::create_dir(&db).unwrap();
        }
        let Err(e) = rt().block_on(Store::open(&dir, None)) else {
            panic!("the store opened");
        };
        let text = e.to_string();
        assert!(
            text.contains("riskcert.db") && text.contains(says),
            "{text}"
        );
    }
}

/// A migrated SQLite file this process may not write (here made immutable) is refused at
/// open, named as read-only: SQLite opened it read-only without a word, and the store
/// started, said it was ready and answered `500` to every upload. Skips, saying why,
/// where `chattr` cannot set the flag (not root, or a file system without it).
#[test]
fn a_read_only_sqlite_file_is_refused_at_open() {
    let dir = temp_dir("read-only-db");
    rt().block_on(async { Store::open(&dir, None).await.unwrap().close().await });
    let db = dir.join("riskcert.db");
    let chattr = |flag: &str| {
        std::process::Command::new("chattr")
            .arg(flag)
            .arg(&db)
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if !chattr("+i") {
        eprintln!("SKIP: chattr +i failed (needs root and a file system with the flag)");
        return;
    }
    let opened = rt().block_on(Store::open(&dir, None));
    chattr("-i");
    let Err(e) = opened else {
        panic!("a read-only database was opened");
    };
    let text = e.to_string();
    assert!(
        text.contains("riskcert.db") && text.contains("read-only"),
        "{text}"
    );
}
