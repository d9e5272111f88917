//! The schema migrations of both engines, embedded in the binary from
//! `migrations/sqlite/` and `migrations/postgres/` and applied at open. The SQLite files keep
//! their contents (sqlx checks each applied migration's checksum), so databases created
//! before the PostgreSQL engine existed still open. Concurrent openers take turns: sqlx
//! locks PostgreSQL's migrations itself, and SQLite's behind a file lock of ours.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use super::{Result, StoreError};

use sqlx::SqlSafeStr;
use sqlx::migrate::{Migration, MigrationType, Migrator};

fn migration(version: i64, description: &'static str, sql: &'static str) -> Migration {
    Migration::new(
        version,
        Cow::Borrowed(description),
        MigrationType::Simple,
        sql.into_sql_str(),
        false,
    )
}

/// A turn to open and migrate the SQLite database in the file `db`: an exclusive lock on
/// `<db>-migrate.lock`, to hold until [`sqlite`]'s migrations have run. sqlx's SQLite
/// migrator takes no lock, and of two processes opening a new store at once, both ran
/// migration 1 and one failed (`table uploads already exists`), or the first connections'
/// switch to WAL found the file busy (`database is locked`). The one that waited finds
/// everything applied. An in-memory database has no other opener and takes no turn.
pub(super) async fn sqlite_turn(db: &Path) -> Result<Option<std::fs::File>> {
    if db.as_os_str().is_empty() || db == Path::new(":memory:") {
        return Ok(None);
    }
    lock_file(db).await.map(Some)
}

/// An exclusive lock on `<db>-migrate.lock` (created 0600 if missing, and left in place:
/// removing a lock file races the next opener), waiting for it on a blocking thread.
async fn lock_file(db: &Path) -> Result<std::fs::File> {
    // One lock per file, however it is named (a symlink, `..`): the file exists by now.
    let db = std::fs::canonicalize(db).unwrap_or_else(|_| db.to_path_buf());
    let mut name = db.as_os_str().to_owned();
    name.push("-migrate.lock");
    let path = PathBuf::from(name);
    let at = path.clone();
    let locked = tokio::task::spawn_blocking(move || {
        let mut o = std::fs::OpenOptions::new();
        o.create(true).truncate(false).write(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
        let f = o.open(&at)?;
        f.lock()?;
        Ok(f)
    })
    .await
    .unwrap_or_else(|e| Err(std::io::Error::other(e)));
    locked.map_err(|source| StoreError::Io {
        action: "cannot lock the store's migrations with",
        path,
        source,
    })
}

/// Every SQLite migration, in order.
pub(super) fn sqlite() -> Migrator {
    Migrator::with_migrations(vec![
        migration(
            1,
            "service",
            include_str!("../../migrations/sqlite/0001_service.sql"),
        ),
        migration(
            2,
            "lifecycle retention",
            include_str!("../../migrations/sqlite/0002_lifecycle_retention.sql"),
        ),
        migration(
            3,
            "policy env index",
            include_str!("../../migrations/sqlite/0003_policy_env_index.sql"),
        ),
    ])
}

/// Every PostgreSQL migration, in order.
pub(super) fn postgres() -> Migrator {
    Migrator::with_migrations(vec![
        migration(
            1,
            "service",
            include_str!("../../migrations/postgres/0001_service.sql"),
        ),
        migration(
            2,
            "policy env index",
            include_str!("../../migrations/postgres/0002_policy_env_index.sql"),
        ),
    ])
}

/// Whether riskcert's schema is in the SQLite database (any migration applied), asked before
/// migrating: a new, emptied (0-byte) or replaced file has none.
pub(super) async fn sqlite_has_schema(pool: &sqlx::SqlitePool) -> Result<bool> {
    let tables: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations'",
    )
    .fetch_one(pool)
    .await?;
    Ok(tables > 0)
}

/// Whether riskcert's schema is in the PostgreSQL database (in the schema the connection
/// uses), asked before migrating.
pub(super) async fn postgres_has_schema(pool: &sqlx::PgPool) -> Result<bool> {
    let present: bool = sqlx::query_scalar("SELECT to_regclass('_sqlx_migrations') IS NOT NULL")
        .fetch_one(pool)
        .await?;
    Ok(present)
}

/// Refuse a database without riskcert's schema beside a data directory that holds stored
/// uploads: an earlier store's uploads with no database to name their jobs and certificates
/// mean the database was lost or replaced (a 0-byte `riskcert.db`, a deleted file, a new
/// PostgreSQL database), and migrating it would start a new, empty store over them. Nothing
/// is migrated, so the refusal stands until the database is restored or the directory
/// changed. A crash between an upload's rename and its row leaves a file beside a migrated
/// database, which this does not refuse.
pub(super) fn refuse_replaced_database(data_dir: &Path) -> Result<()> {
    let dir = data_dir.join("uploads");
    let stored = std::fs::read_dir(&dir)
        .map(|entries| {
            entries
                .flatten()
                .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
                .filter(|e| is_upload_name(&e.file_name().to_string_lossy()))
                .take(REPLACED_COUNTED)
                .count()
        })
        .unwrap_or(0);
    match stored {
        0 => Ok(()),
        files => Err(StoreError::ReplacedDatabase { dir, files }),
    }
}

/// How many stored uploads [`refuse_replaced_database`] counts at most (for its message).
pub(super) const REPLACED_COUNTED: usize = 10_000;

/// Whether a file name is a stored upload's: its SHA-256 in lowercase hex.
fn is_upload_name(name: &str) -> bool {
    name.len() == 64 && name.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}
