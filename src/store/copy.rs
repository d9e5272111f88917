//! `riskcert migrate-store`: copy every row (uploads, jobs, certificates, portion metrics)
//! from one store into an empty one, e.g. from the embedded SQLite file to PostgreSQL, in
//! one transaction on the target: all rows or none. Values are copied as stored (times,
//! lease fields, counters, certificate JSON text byte for byte); the upload files stay where
//! they are (both stores use the same data directory).

use sqlx::Row;

use super::engine::{Engine, on_pool, pg_now};
use super::{Result, Store, StoreError};

/// A column's type, as both schemas declare it.
#[derive(Debug, Clone, Copy)]
enum Kind {
    Int,
    Text,
    Real,
}

/// One stored value.
#[derive(Debug, Clone, PartialEq)]
enum Value {
    Int(Option<i64>),
    Text(Option<String>),
    Real(Option<f64>),
}

use Kind::{Int, Real, Text};

/// A table: its name, its columns, and the order its rows are copied in.
type Table = (&'static str, &'static [(&'static str, Kind)], &'static str);

/// The tables in foreign-key order.
const TABLES: &[Table] = &[
    (
        "uploads",
        &[
            ("sha256", Text),
            ("bytes", Int),
            ("format", Text),
            ("episodes", Int),
            ("steps", Int),
            ("created_at", Int),
            ("deleted_at", Int),
            ("committed_at", Int),
        ],
        "created_at, sha256",
    ),
    (
        "jobs",
        &[
            ("id", Text),
            ("status", Text),
            ("created_at", Int),
            ("updated_at", Int),
            ("started_at", Int),
            ("finished_at", Int),
            ("attempts", Int),
            ("validation_sha256", Text),
            ("test_sha256", Text),
            ("request", Text),
            ("request_sha256", Text),
            ("idempotency_key", Text),
            ("policy_id", Text),
            ("env_id", Text),
            ("lease_owner", Text),
            ("lease_expires_at", Int),
            ("cancel_requested", Int),
            ("progress", Text),
            ("error", Text),
            ("certificate_id", Text),
            ("lease_seq", Int),
            ("lease_ms", Int),
            ("lease_losses", Int),
            ("releases", Int),
            ("retry_of", Text),
            ("upload_deleted_at", Int),
        ],
        // A retry is created after the job it re-runs (`retry_of` refers back).
        "created_at, id",
    ),
    (
        "certificates",
        &[
            ("id", Text),
            ("job_id", Text),
            ("created_at", Int),
            ("policy_id", Text),
            ("env_id", Text),
            ("method", Text),
            ("bound", Real),
            ("bound_raw", Real),
            ("body", Text),
        ],
        "created_at, id",
    ),
    (
        "portion_metrics",
        &[
            ("certificate_id", Text),
            ("chain", Text),
            ("idx", Int),
            ("episode_from", Int),
            ("episode_to", Int),
            ("n_train", Int),
            ("n_bound", Int),
            ("kl", Real),
            ("epsilon", Real),
            ("e_t", Real),
            ("b_t", Real),
            ("train_loss", Real),
            ("seconds", Real),
        ],
        "certificate_id, chain, idx",
    ),
];

/// Rows copied, per table, in foreign-key order (uploads, jobs, certificates, portion rows).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Copied {
    /// `(table, rows)`.
    pub tables: Vec<(&'static str, u64)>,
}

impl std::fmt::Display for Copied {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let parts: Vec<String> = self
            .tables
            .iter()
            .map(|(t, n)| format!("{n} {t}"))
            .collect();
        f.write_str(&parts.join(", "))
    }
}

fn select(table: &str, cols: &[(&str, Kind)], order: &str) -> String {
    let names: Vec<&str> = cols.iter().map(|c| c.0).collect();
    format!("SELECT {} FROM {table} ORDER BY {order}", names.join(", "))
}

fn insert(table: &str, cols: &[(&str, Kind)]) -> String {
    let names: Vec<&str> = cols.iter().map(|c| c.0).collect();
    let marks: Vec<String> = (1..=cols.len()).map(|i| format!("${i}")).collect();
    format!(
        "INSERT INTO {table} ({}) VALUES ({})",
        names.join(", "),
        marks.join(", ")
    )
}

impl Store {
    /// Every row of `table`, in copy order.
    async fn rows_of(
        &self,
        table: &str,
        cols: &[(&str, Kind)],
        order: &str,
    ) -> Result<Vec<Vec<Value>>> {
        let sql = sqlx::AssertSqlSafe(select(table, cols, order));
        on_pool!(&self.pool, |p| {
            let rows = sqlx::query(sql).fetch_all(p).await?;
            rows.iter()
                .map(|r| {
                    cols.iter()
                        .map(|(name, kind)| {
                            Ok(match kind {
                                Int => Value::Int(r.try_get(*name)?),
                                Text => Value::Text(r.try_get(*name)?),
                                Real => Value::Real(r.try_get(*name)?),
                            })
                        })
                        .collect::<Result<Vec<Value>>>()
                })
                .collect::<Result<Vec<_>>>()
        })
    }

    /// Rows in this store's tables, all together.
    async fn row_count(&self) -> Result<i64> {
        let mut n = 0;
        for (table, _, _) in TABLES {
            let sql = sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}"));
            let c: i64 = on_pool!(&self.pool, |p| sqlx::query_scalar(sql).fetch_one(p).await?);
            n += c;
        }
        Ok(n)
    }

    /// Running jobs whose lease has not expired, oldest first (by this store's clock; on
    /// PostgreSQL the database's): a process still works on them, or was killed less than a
    /// lease ago.
    async fn live_leases(&self) -> Result<Vec<String>> {
        let now = self.now();
        let ids: Vec<String> = on_pool!(&self.pool, |p| {
            sqlx::query_scalar(p.pick(
                "SELECT id FROM jobs WHERE status = 'running' AND lease_expires_at > $1 \
                 ORDER BY created_at, id",
                concat!(
                    "SELECT id FROM jobs WHERE status = 'running' AND lease_expires_at > ",
                    pg_now!(),
                    " ORDER BY created_at, id"
                ),
            ))
            .bind(now)
            .fetch_all(p)
            .await?
        });
        Ok(ids)
    }

    /// Copy every row of `from` into this store, which must be empty (a target with rows is
    /// refused, so running the copy twice cannot duplicate or mix anything): all rows in one
    /// transaction, or none. Returns the rows copied per table.
    ///
    /// A source with live leases is refused: the processes using it would go on accepting
    /// and finishing jobs that the copy never sees.
    pub async fn copy_from(&self, from: &Store) -> Result<Copied> {
        let existing = self.row_count().await?;
        if existing > 0 {
            return Err(StoreError::NotEmpty { rows: existing });
        }
        let live = from.live_leases().await?;
        if let Some(first) = live.first() {
            return Err(StoreError::InUse {
                count: live.len(),
                first: first.clone(),
            });
        }
        let mut data = Vec::new();
        for (table, cols, order) in TABLES {
            data.push(from.rows_of(table, cols, order).await?);
        }
        let mut copied = Vec::new();
        on_pool!(&self.pool, |p| {
            let mut tx = p.begin_write().await?;
            for ((table, cols, _), rows) in TABLES.iter().zip(&data) {
                let sql = insert(table, cols);
                for row in rows {
                    let mut q = sqlx::query(sqlx::AssertSqlSafe(sql.clone()));
                    for v in row {
                        q = match v {
                            Value::Int(x) => q.bind(*x),
                            Value::Text(x) => q.bind(x.clone()),
                            Value::Real(x) => q.bind(*x),
                        };
                    }
                    q.execute(&mut *tx).await?;
                }
                copied.push((*table, rows.len() as u64));
            }
            tx.commit().await?;
        });
        Ok(Copied { tables: copied })
    }
}
