//! The schema migrations, embedded in the binary from `migrations/` and applied at open.

use std::borrow::Cow;

use sqlx::SqlSafeStr;
use sqlx::migrate::{Migration, MigrationType, Migrator};

/// Every migration, in order.
pub(super) fn migrator() -> Migrator {
    let m = |version: i64, description: &'static str, sql: &'static str| {
        Migration::new(
            version,
            Cow::Borrowed(description),
            MigrationType::Simple,
            sql.into_sql_str(),
            false,
        )
    };
    Migrator::with_migrations(vec![
        m(
            1,
            "service",
            include_str!("../../migrations/0001_service.sql"),
        ),
        m(
            2,
            "lifecycle retention",
            include_str!("../../migrations/0002_lifecycle_retention.sql"),
        ),
    ])
}
