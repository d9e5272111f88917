//! The store's one error enum, and which of its cases are worth retrying.

use std::path::PathBuf;

use thiserror::Error;

use super::records::JobStatus;

/// What can go wrong in the store.
#[derive(Debug, Error)]
pub enum StoreError {
    /// The database refused or failed an operation.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrations could not be applied.
    #[error("database migration: {}", migration_advice(.0))]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A file operation on the data directory failed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An `Idempotency-Key` was reused for a different request.
    #[error(
        "Idempotency-Key `{key}` was already used for a different request (job {job_id}); use a new key for each new submission or retry"
    )]
    IdempotencyConflict {
        /// The key.
        key: String,
        /// The job the key belongs to.
        job_id: String,
    },
    /// No such row.
    #[error("{what} {id} not found")]
    NotFound {
        /// `job` or `certificate`.
        what: &'static str,
        /// The id asked for.
        id: String,
    },
    /// The job is in a state that does not allow the operation.
    #[error("job {id} is already {status}")]
    Finished {
        /// The job.
        id: String,
        /// Its terminal state.
        status: JobStatus,
    },
    /// The job is queued or running, and the operation needs it finished (or not running).
    #[error("job {id} is {status}: {what}")]
    Active {
        /// The job.
        id: String,
        /// Its state.
        status: JobStatus,
        /// What cannot be done, and what to do instead.
        what: &'static str,
    },
    /// The job's stored upload was deleted (retention or `DELETE /jobs/{id}`).
    #[error(
        "the upload of job {id} was deleted at {deleted_at}; submit the rollouts again to run them"
    )]
    UploadDeleted {
        /// The job.
        id: String,
        /// RFC 3339.
        deleted_at: String,
    },
    /// A label, the metadata object or the settings are over their size cap.
    #[error("{field} is {bytes} bytes, over the limit of {limit} bytes")]
    TooLarge {
        /// The field (`metadata.policy_id`, `metadata`, `config`, …).
        field: String,
        /// Its size.
        bytes: usize,
        /// The cap.
        limit: usize,
    },
    /// The SQLite file could not be opened, for a reason its error code tells.
    #[error("{}: {why} ({source})", file.display())]
    SqliteFile {
        /// The database file.
        file: PathBuf,
        /// What the code means, and what to do.
        why: &'static str,
        /// sqlx's error.
        source: sqlx::Error,
    },
    /// A label with a NUL character, which PostgreSQL keeps in no text.
    #[error(
        "{0} holds a NUL character (U+0000), which no store keeps (PostgreSQL refuses it in any text); remove it"
    )]
    NulInLabel(&'static str),
    /// A label a page cannot show as itself (a control character, nothing visible, a space
    /// at an end: `store/limits.rs`).
    #[error("{field} \"{label}\" {why}; give an id that reads as itself, or leave {field} out")]
    UnreadableLabel {
        /// `metadata.policy_id` or `metadata.env_id`.
        field: &'static str,
        /// The label, escaped (`\u{200b}`).
        label: String,
        /// What a page would show.
        why: &'static str,
    },
    /// A job whose stored row is damaged cannot be retried.
    #[error(
        "job {id}'s stored row is corrupt ({what}); it cannot be retried: submit its rollouts again"
    )]
    CorruptJob {
        /// The job.
        id: String,
        /// What of its row could not be decoded.
        what: String,
    },
    /// A `policy_id` that names no page of its own: empty or blank, `.` or `..`.
    #[error(
        "metadata.policy_id \"{0}\" cannot name a policy: an empty or blank id, `.` and `..` \
         are no path step of their own (`/ui/policies/..` is read as the jobs page); give \
         another id, or leave policy_id out"
    )]
    UnaddressablePolicy(String),
    /// The queue already holds `--max-queued` jobs (checked in the insert's transaction).
    #[error("the queue is full ({depth} jobs waiting, --max-queued {max}); retry later")]
    QueueFull {
        /// Queued jobs now.
        depth: i64,
        /// The cap.
        max: i64,
    },
    /// A number to be stored is NaN or infinite (SQLite would store NULL).
    #[error("{field} is {value}, not a finite number; nothing was stored")]
    NonFinite {
        /// Which value.
        field: String,
        /// The value.
        value: f64,
    },
    /// `riskcert migrate-store` into a store that already holds rows.
    #[error(
        "the target store already holds {rows} rows; migrate into a new, empty database (nothing was copied)"
    )]
    NotEmpty {
        /// Rows in the target's tables.
        rows: i64,
    },
    /// A database URL of a scheme the store does not run on.
    #[error(
        "`{scheme}://` is not a database riskcert runs on; give sqlite://PATH or \
         postgres://USER@HOST/DATABASE"
    )]
    UnsupportedUrl {
        /// The URL's scheme.
        scheme: String,
    },
    /// A SQLite URL that opens the database read-only: every process writes to it.
    #[error(
        "the SQLite URL asks for a read-only database (`{setting}`), but riskcert writes to \
         its store (migrations, jobs, leases, certificates); drop `{setting}` from the URL"
    )]
    ReadOnly {
        /// The URL's read-only setting, e.g. `mode=ro`.
        setting: String,
    },
    /// A PostgreSQL URL parameter the driver does not read: it would be ignored (and sqlx
    /// would log its value, which may be a secret such as libpq's `sslpassword`).
    #[error(
        "the PostgreSQL URL has the parameter {key}, which riskcert's PostgreSQL driver does \
         not read (it would be ignored): it reads sslmode, sslrootcert, sslcert, sslkey, host, \
         hostaddr, port, dbname, user, password, application_name, options and \
         statement-cache-capacity. An encrypted client key (libpq's sslpassword) is not \
         supported: give an unencrypted sslkey file that only the server's user can read"
    )]
    UnknownPostgresParameter {
        /// The parameter's name in backquotes, or a placeholder where the name does not look
        /// like one (a misplaced secret is not echoed).
        key: String,
    },
    /// A PostgreSQL URL parameter given twice (one of a known name, so it is shown).
    #[error(
        "the PostgreSQL URL gives the parameter `{key}` twice; give it once (the driver would \
         keep one of them without a word)"
    )]
    RepeatedPostgresParameter {
        /// The parameter's name.
        key: String,
    },
    /// A database URL with no scheme.
    #[error(
        "the database URL has no scheme; give sqlite://PATH or postgres://USER@HOST/DATABASE \
         (a libpq `host=… dbname=…` string is not read: write it as a postgres:// URL)"
    )]
    NoScheme,
    /// A SQLite URL of an in-memory database: accepted jobs would not outlive the process.
    #[error(
        "the SQLite URL names an in-memory SQLite database (`{setting}`), which would forget \
         every accepted job when the process exits, and which no `riskcert worker` can share: \
         give a file (sqlite://PATH), or leave --database-url out for <data-dir>/riskcert.db"
    )]
    InMemory {
        /// The URL's in-memory setting, e.g. `mode=memory`.
        setting: String,
    },
    /// A SQLite URL that names no plain database file.
    #[error("the SQLite URL cannot hold riskcert's store: {reason}")]
    NoSqliteFile {
        /// What it names instead, and what to give.
        reason: String,
    },
    /// The directory of a SQLite database file does not exist.
    #[error("the directory {} of the SQLite database does not exist; create it first", dir.display())]
    MissingDirectory {
        /// The missing directory.
        dir: PathBuf,
    },
    /// The data directory holds none of the newest uploads the database records: an
    /// unmounted volume, or another deployment's directory.
    #[error(
        "{} holds none of the {looked} newest uploads the database records (the newest: \
         {sha256}): is the data directory's volume mounted, and is it this database's? \
         Nothing in the database was changed; start again once it is",
        dir.display()
    )]
    UploadsMissing {
        /// `<data-dir>/uploads`.
        dir: PathBuf,
        /// How many uploads were looked for.
        looked: usize,
        /// The newest of them.
        sha256: String,
    },
    /// A database without riskcert's schema beside a data directory holding an earlier
    /// store's uploads: the database was lost or replaced.
    #[error(
        "the database holds no riskcert store (it is new, empty or replaced), but {} holds \
         {}{files} stored upload(s) of an earlier store: starting would begin a new, empty \
         store and forget their jobs and certificates. Restore the database from its backup \
         (deploy/README.md, \"Backups and restores\"), or give this database a data \
         directory of its own; to start over on purpose, move that directory's uploads/ away \
         first. Nothing was migrated",
        dir.display(),
        if *files >= super::migrations::REPLACED_COUNTED { "at least " } else { "" }
    )]
    ReplacedDatabase {
        /// `<data-dir>/uploads`.
        dir: PathBuf,
        /// How many stored uploads it holds (counted up to a limit).
        files: usize,
    },
    /// `riskcert migrate-store` from a store that processes are still using.
    #[error(
        "the source store has {count} running job(s) with live leases (first: {first}): stop \
         every riskcert serve and worker that uses it, or wait a lease (30 s by default) after \
         one was killed, then migrate (nothing was copied)"
    )]
    InUse {
        /// Running jobs whose lease has not expired.
        count: usize,
        /// One of them.
        first: String,
    },
    /// A stored row could not be decoded (corrupt or hand-edited database).
    #[error("stored {what} is corrupt: {reason}")]
    Corrupt {
        /// Which row.
        what: String,
        /// What is wrong.
        reason: String,
    },
}

impl StoreError {
    /// Whether the call was refused before it changed anything, for what it was asked
    /// (a target that holds rows, a source still in use): a refusal, not a failure.
    pub fn is_refusal(&self) -> bool {
        matches!(self, StoreError::NotEmpty { .. } | StoreError::InUse { .. })
    }

    /// Whether the same call may succeed if retried shortly: the database was locked or
    /// busy (SQLite's SQLITE_BUSY / SQLITE_LOCKED; PostgreSQL's serialization failures,
    /// deadlocks and shutdowns), the connection broke, or no pooled connection came free in
    /// time.
    pub fn is_transient(&self) -> bool {
        match self {
            StoreError::Database(e) => super::engine::is_transient(e),
            _ => false,
        }
    }

    /// Whether a file of the data directory could not be written for want of permission
    /// or because its file system is read-only: an operator's to fix, not a bug.
    pub fn is_unwritable(&self) -> bool {
        matches!(self, StoreError::Io { source, .. } if matches!(
            source.kind(),
            std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::ReadOnlyFilesystem
        ))
    }

    /// Whether a file could not be opened for want of a file descriptor: the process's
    /// (EMFILE) or the system's (ENFILE) are all open. Nothing is wrong with the request; it
    /// may succeed once connections or files close.
    pub fn is_out_of_descriptors(&self) -> bool {
        matches!(self, StoreError::Io { source, .. } if out_of_descriptors(source))
    }

    /// Whether the disk (or the database's) is full: a file write that met `ENOSPC` or
    /// `EDQUOT`, SQLite's SQLITE_FULL, PostgreSQL's `disk_full` (53100). Nothing is wrong
    /// with the request; it may succeed once space is freed.
    pub fn is_storage_full(&self) -> bool {
        match self {
            StoreError::Io { source, .. } => {
                source.kind() == std::io::ErrorKind::StorageFull
                    || source.kind() == std::io::ErrorKind::QuotaExceeded
            }
            StoreError::Database(e) => super::engine::is_storage_full(e),
            _ => false,
        }
    }
}

/// Whether `e` says the process (EMFILE) or the system (ENFILE) has no file descriptor left:
/// the machine's state, not a request's or a job's.
pub fn out_of_descriptors(e: &std::io::Error) -> bool {
    matches!(e.raw_os_error(), Some(23 | 24))
}

/// Result type of the store.
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// sqlx's migration error `e`, with what to do where the cause is the database's history
/// rather than this process: a migration this riskcert does not have (a newer riskcert
/// wrote the database), one changed since it was applied, one left half applied. sqlx
/// checks the applied migrations before it applies any, so the first two change nothing.
fn migration_advice(e: &sqlx::migrate::MigrateError) -> String {
    use sqlx::migrate::MigrateError as M;
    match e {
        M::VersionMissing(v) => format!(
            "the database has migration {v}, which this riskcert does not have: a newer \
             riskcert wrote it. Run that version or a newer one, or restore the backup taken \
             before the upgrade; nothing was migrated"
        ),
        M::VersionMismatch(v) => format!(
            "migration {v} in the database is not this riskcert's (it was changed since it \
             was applied, by hand or by another build): restore a backup; nothing was migrated"
        ),
        M::Dirty(v) => format!(
            "migration {v} was interrupted and is half applied: restore the backup taken \
             before the upgrade"
        ),
        other => other.to_string(),
    }
}

/// Whether `e` is SQLite's SQLITE_READONLY (any of its extended codes).
pub(super) fn is_sqlite_read_only(e: &sqlx::Error) -> bool {
    sqlite_code(e).is_some_and(|c| c & 0xff == 8)
}

/// The SQLite result code of `e`, if it is a database error.
fn sqlite_code(e: &sqlx::Error) -> Option<i64> {
    e.as_database_error()
        .and_then(|d| d.code())
        .and_then(|c| c.parse::<i64>().ok())
}

/// `e`, met while opening the SQLite file `file`, named with the file and what to do where
/// its primary result code says why (sqlx's text says only "unable to open database file"
/// or "disk I/O error", and names no file).
pub(super) fn sqlite_open_error(file: &std::path::Path, e: sqlx::Error) -> StoreError {
    let code = sqlite_code(&e);
    // SQLITE_IOERR_SHMSIZE: the -shm file beside the database cannot grow, a full disk.
    const IOERR_SHMSIZE: i64 = 4874;
    let why = match code.map(|c| if c == IOERR_SHMSIZE { 13 } else { c & 0xff }) {
        Some(8) => {
            "it is read-only to this process (its mode, owner or file system), and \
                    riskcert writes every job to it"
        }
        Some(10) => {
            "a disk I/O error: is the disk full or failing, or was a file beside it removed?"
        }
        Some(11) => {
            "the database is damaged: restore a backup (deploy/README.md, \"Backups and restores\")"
        }
        Some(13) => "the disk is full: free space and start again",
        Some(14) => {
            "it cannot be opened: is it a file, and are it and its directory writable by \
                     this user (SQLite writes its -wal and -shm files beside it)?"
        }
        Some(26) => {
            "it is no SQLite database (another file, or a damaged one): restore a backup \
                     (deploy/README.md, \"Backups and restores\")"
        }
        _ => return StoreError::Database(e),
    };
    StoreError::SqliteFile {
        file: file.to_path_buf(),
        why,
        source: e,
    }
}
