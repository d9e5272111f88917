//! The two database engines behind one [`super::Store`], and every difference between them
//! in one place: connecting, migrations, the write transaction, row locks, the clock that
//! judges leases, wake-ups on new jobs, and which errors are transient.
//!
//! - **SQLite** (the embedded default, one file): a write transaction is `BEGIN IMMEDIATE`
//!   (one writer at a time); leases are judged by observation on each process's monotonic
//!   clock (see `lease`), since processes share no clock.
//! - **PostgreSQL** (several processes on several machines): a write transaction takes one
//!   transaction-scoped advisory lock (the same one-writer order as SQLite for inserts,
//!   uploads and retention, so the queue cap and upload sweeps keep their guarantees); rows
//!   read before a compare-and-set are locked `FOR UPDATE`; claims are one
//!   `FOR UPDATE SKIP LOCKED` statement; a lease is expired when `lease_expires_at`, written
//!   from the database's own clock, is behind that clock (`pg_now!`); a new job sends
//!   `NOTIFY riskcert_jobs`, which idle workers of every process `LISTEN` to.
//!
//! Queries are written once with `$n` placeholders (both drivers accept them) and run on
//! either pool through [`on_pool!`]; where the SQL differs, [`Engine::pick`] chooses.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use sqlx::postgres::{PgPool, PgPoolOptions, PgRow};
use sqlx::sqlite::{SqlitePool, SqliteRow};
use sqlx::{Decode, Postgres, Row, Sqlite, Transaction, Type};
use tokio::sync::Notify;

use super::{Result, StoreError};

/// The database's clock in Unix milliseconds (PostgreSQL), as a literal for `concat!`:
/// `clock_timestamp()`, so two statements of one transaction see time pass.
macro_rules! pg_now {
    () => {
        "(EXTRACT(EPOCH FROM clock_timestamp()) * 1000)::BIGINT"
    };
}
pub(super) use pg_now;

/// Channel of the "a job was queued" notifications (PostgreSQL).
pub(super) const JOBS_CHANNEL: &str = "riskcert_jobs";

/// Key of the advisory lock every PostgreSQL write transaction takes.
const WRITE_LOCK: i64 = 0x7269_736b_6365_7274; // "riskcert"

/// A pool of either engine.
#[derive(Debug, Clone)]
pub(super) enum DbPool {
    /// The embedded default.
    Sqlite(SqlitePool),
    /// A PostgreSQL server.
    Postgres(PgPool),
}

/// `s` is a URL scheme (RFC 3986: a letter, then letters, digits, `+`, `-`, `.`), not the
/// start of a libpq `key=value` string that happens to hold `://`.
pub fn is_url_scheme(s: &str) -> bool {
    let mut chars = s.chars();
    chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c))
}

/// `url` starts with the `sqlite:` scheme, in any case.
pub fn has_sqlite_scheme(url: &str) -> bool {
    url.get(..7)
        .is_some_and(|p| p.eq_ignore_ascii_case("sqlite:"))
}

/// Which engine a store runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EngineKind {
    /// SQLite (one file beside the uploads).
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

impl EngineKind {
    /// The engine a database URL names: `postgres://` or `postgresql://` is PostgreSQL;
    /// `sqlite:…` or none is SQLite; another scheme (`mysql://…`) is refused rather than
    /// taken for a file name, and so is a string with no scheme (a libpq `host=… password=…`
    /// string, a bare path), which sqlx would open as a SQLite file of that name: each
    /// process given it would run on its own private store.
    pub fn of_url(url: Option<&str>) -> Result<EngineKind> {
        let Some(u) = url else {
            return Ok(EngineKind::Sqlite);
        };
        let sqlite_prefix = has_sqlite_scheme(u);
        let plain_scheme = u.split_once("://").is_some_and(|(s, _)| is_url_scheme(s));
        if !plain_scheme && !sqlite_prefix {
            return Err(StoreError::NoScheme);
        }
        match u.split_once("://").map(|(scheme, _)| scheme) {
            Some(s)
                if s.eq_ignore_ascii_case("postgres") || s.eq_ignore_ascii_case("postgresql") =>
            {
                Ok(EngineKind::Postgres)
            }
            Some(s) if !s.eq_ignore_ascii_case("sqlite") => Err(StoreError::UnsupportedUrl {
                scheme: s.to_string(),
            }),
            _ => Ok(EngineKind::Sqlite),
        }
    }

    /// `sqlite` or `postgres` (metrics and logs).
    pub fn as_str(self) -> &'static str {
        match self {
            EngineKind::Sqlite => "sqlite",
            EngineKind::Postgres => "postgres",
        }
    }
}

/// Run `$body` with `$p` bound to the concrete pool (the body is compiled once per engine).
macro_rules! on_pool {
    ($pool:expr, |$p:ident| $body:expr) => {
        match $pool {
            $crate::store::engine::DbPool::Sqlite($p) => $body,
            $crate::store::engine::DbPool::Postgres($p) => $body,
        }
    };
}
pub(super) use on_pool;

/// What differs between the two pools, as methods on the concrete pool types.
pub(super) trait Engine {
    /// The sqlx database.
    type Db: sqlx::Database;

    /// `sqlite` on SQLite, `postgres` on PostgreSQL.
    fn pick(&self, sqlite: &'static str, postgres: &'static str) -> &'static str;

    /// Begin a write transaction: one writer at a time (see the module docs).
    fn begin_write(&self) -> impl Future<Output = Result<Transaction<'static, Self::Db>>> + Send;
}

impl Engine for SqlitePool {
    type Db = Sqlite;

    fn pick(&self, sqlite: &'static str, _postgres: &'static str) -> &'static str {
        sqlite
    }

    async fn begin_write(&self) -> Result<Transaction<'static, Sqlite>> {
        Ok(self.begin_with("BEGIN IMMEDIATE").await?)
    }
}

impl Engine for PgPool {
    type Db = Postgres;

    fn pick(&self, _sqlite: &'static str, postgres: &'static str) -> &'static str {
        postgres
    }

    async fn begin_write(&self) -> Result<Transaction<'static, Postgres>> {
        let mut tx = self.begin().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(WRITE_LOCK)
            .execute(&mut *tx)
            .await?;
        Ok(tx)
    }
}

/// A column type both engines decode.
pub(super) trait Column:
    for<'r> Decode<'r, Sqlite> + Type<Sqlite> + for<'r> Decode<'r, Postgres> + Type<Postgres>
{
}
impl<T> Column for T where
    T: for<'r> Decode<'r, Sqlite> + Type<Sqlite> + for<'r> Decode<'r, Postgres> + Type<Postgres>
{
}

/// A row of either engine, read by column name.
pub(super) trait Cols {
    /// The value of column `name`.
    fn col<T: Column>(&self, name: &str) -> Result<T>;
}

impl Cols for SqliteRow {
    fn col<T: Column>(&self, name: &str) -> Result<T> {
        Ok(self.try_get(name)?)
    }
}

impl Cols for PgRow {
    fn col<T: Column>(&self, name: &str) -> Result<T> {
        Ok(self.try_get(name)?)
    }
}

/// Whether a URL query parameter's decoded `name` looks like one (`sslmode`,
/// `options[search_path]`: lower-case letters, digits, `_-.[]`, at most 40 bytes), so that
/// messages may show it; anything else may be a secret pasted in the wrong place.
pub fn looks_like_a_parameter_name(name: &str) -> bool {
    name.len() <= 40
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b"_-.[]".contains(&b))
}

/// Whether a message may show the value of the PostgreSQL URL parameter `name`: one the
/// driver reads that holds no secret (`sslmode`, `host`, `options`); any other value (a
/// `password`, or one under a name the driver does not read: `pwd`, `token`) is hidden.
pub fn shows_parameter_value(name: &str) -> bool {
    name != "password"
        && (POSTGRES_URL_PARAMETERS.contains(&name)
            || (name.starts_with("options[") && name.ends_with(']')))
}

/// The query parameters sqlx's PostgreSQL driver reads (its `PgConnectOptions` URL parser,
/// besides `options[NAME]`); it skips any other with a warning that logs the value.
const POSTGRES_URL_PARAMETERS: &[&str] = &[
    "sslmode",
    "ssl-mode",
    "sslrootcert",
    "ssl-root-cert",
    "ssl-ca",
    "sslcert",
    "ssl-cert",
    "sslkey",
    "ssl-key",
    "statement-cache-capacity",
    "host",
    "hostaddr",
    "port",
    "dbname",
    "user",
    "password",
    "application_name",
    "options",
];

/// Refuse a PostgreSQL `url` with a query parameter the driver would skip: the setting the
/// operator meant (libpq's `sslpassword`, `connect_timeout`, `target_session_attrs`) would
/// silently not apply, and the driver's warning would write its value (a key's passphrase)
/// to the log. The query is decoded as the driver decodes it (form-urlencoded, up to `#`).
fn check_postgres_parameters(url: &str) -> Result<()> {
    let query = url.split_once('?').map_or("", |(_, q)| q);
    let query = query.split_once('#').map_or(query, |(q, _)| q);
    let pairs: Vec<(String, String)> = serde_urlencoded::from_str(query).unwrap_or_default();
    let unknown = pairs.iter().map(|(k, _)| k.as_str()).find(|k| {
        let per_option = k.starts_with("options[") && k.ends_with(']');
        !(POSTGRES_URL_PARAMETERS.contains(k) || per_option)
    });
    let Some(key) = unknown else {
        // Given twice, the driver keeps one silently (which, the reader must guess).
        let mut seen = std::collections::HashSet::new();
        return match pairs.iter().find(|(k, _)| !seen.insert(k.as_str())) {
            Some((k, _)) => Err(StoreError::RepeatedPostgresParameter { key: k.clone() }),
            None => Ok(()),
        };
    };
    Err(StoreError::UnknownPostgresParameter {
        key: if looks_like_a_parameter_name(key) {
            format!("`{key}`")
        } else {
            "(a name not shown: it does not look like one, and may be a misplaced secret)".into()
        },
    })
}

/// Connect to PostgreSQL at `url` and apply its migrations (sqlx serializes concurrent
/// migrators with an advisory lock, so several processes may start at once).
pub(super) async fn connect_postgres(
    url: &str,
    data_dir: &std::path::Path,
    beside: super::Beside,
) -> Result<PgPool> {
    check_postgres_parameters(url)?;
    let pool = match PgPoolOptions::new()
        .max_connections(8)
        .acquire_timeout(Duration::from_secs(10))
        .connect(url)
        .await
    {
        Ok(pool) => pool,
        // The pool says only that it timed out; one connection of its own says why
        // (refused, unknown host, authentication).
        Err(sqlx::Error::PoolTimedOut) => {
            use sqlx::Connection;
            let why = tokio::time::timeout(
                Duration::from_secs(5),
                sqlx::postgres::PgConnection::connect(url),
            )
            .await;
            return Err(match why {
                Ok(Err(e)) => e.into(),
                _ => sqlx::Error::PoolTimedOut.into(),
            });
        }
        Err(e) => return Err(e.into()),
    };
    let has_schema = super::migrations::postgres_has_schema(&pool).await?;
    if let Err(e) = beside.check(has_schema, data_dir) {
        pool.close().await;
        return Err(e);
    }
    super::migrations::postgres().run(&pool).await?;
    Ok(pool)
}

/// Listen for new-job notifications on `url` and wake one waiter of `wake` for each; on a
/// lost connection, reconnect after a second (workers meanwhile find jobs by their slow
/// poll). Runs until aborted.
pub(super) async fn listen_for_jobs(url: String, wake: Arc<Notify>) {
    loop {
        match sqlx::postgres::PgListener::connect(&url).await {
            Ok(mut listener) => {
                if let Err(e) = listener.listen(JOBS_CHANNEL).await {
                    tracing::warn!(error = %e, "cannot LISTEN for new jobs; retrying");
                } else {
                    loop {
                        match listener.recv().await {
                            Ok(_) => wake.notify_one(),
                            Err(e) => {
                                tracing::warn!(error = %e, "job notifications interrupted; reconnecting");
                                break;
                            }
                        }
                    }
                }
            }
            Err(e) => tracing::warn!(error = %e, "cannot connect to listen for new jobs; retrying"),
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}

/// Whether a database error may go away when the call is repeated: SQLite's busy/locked
/// (extended codes included), PostgreSQL's serialization failures, deadlocks, lock
/// timeouts, shutdowns and connection failures, and on both a pool with no free connection
/// or a broken connection.
pub(super) fn is_transient(e: &sqlx::Error) -> bool {
    if matches!(
        e,
        sqlx::Error::PoolTimedOut | sqlx::Error::Io(_) | sqlx::Error::Tls(_)
    ) {
        return true;
    }
    let Some(code) = e.as_database_error().and_then(|d| d.code()) else {
        return false;
    };
    if e.as_database_error()
        .and_then(|d| d.try_downcast_ref::<sqlx::postgres::PgDatabaseError>())
        .is_some()
    {
        return code.starts_with("08")
            || code.starts_with("57P")
            || matches!(code.as_ref(), "40001" | "40P01" | "55P03" | "53300");
    }
    // SQLite: BUSY, LOCKED, and CANTOPEN, which a pool that cannot open a connection for want
    // of a file descriptor meets (re-probe: under `--nofile=24` an accepted job failed for good
    // storing its certificate, and uploads were 500s).
    code.parse::<i64>()
        .is_ok_and(|c| matches!(c & 0xff, 5 | 6 | 14))
}

/// SQLite's SQLITE_FULL (13, "database or disk is full") or PostgreSQL's `disk_full`
/// (53100).
pub(super) fn is_storage_full(e: &sqlx::Error) -> bool {
    let Some(code) = e.as_database_error().and_then(|d| d.code()) else {
        return false;
    };
    code == "53100" || code.parse::<i64>().is_ok_and(|c| c & 0xff == 13)
}

impl From<&DbPool> for EngineKind {
    fn from(p: &DbPool) -> EngineKind {
        match p {
            DbPool::Sqlite(_) => EngineKind::Sqlite,
            DbPool::Postgres(_) => EngineKind::Postgres,
        }
    }
}

#[cfg(test)]
mod tests {
    /// SQLite's CANTOPEN (14: what a pool meets opening a connection without a file
    /// descriptor left) is transient: the worker hands the job back and the API answers
    /// 503, instead of failing an accepted job for good (re-probe, `--nofile=24`).
    #[tokio::test]
    async fn a_database_that_cannot_be_opened_is_transient() {
        let options = sqlx::sqlite::SqliteConnectOptions::new()
            .filename("/nonexistent-riskcert-directory/riskcert.db")
            .create_if_missing(true);
        let e = sqlx::SqlitePool::connect_with(options).await.unwrap_err();
        let code = e
            .as_database_error()
            .and_then(|d| d.code())
            .map(|c| c.into_owned());
        assert_eq!(code.as_deref(), Some("14"), "{e}");
        assert!(super::is_transient(&e), "{e}");
    }
}
