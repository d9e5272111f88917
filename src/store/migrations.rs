//! The schema migrations of both engines, embedded in the binary from
//! `migrations/sqlite/` and `migrations/postgres/` and applied at open. The SQLite files keep
//! their contents (sqlx checks each applied migration's checksum), so databases created
//! before the PostgreSQL engine existed still open.

use std::borrow::Cow;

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
