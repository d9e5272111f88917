//! `riskcert migrate-store`: move a deployment's rows from one database to another (e.g.
//! from the embedded SQLite file to PostgreSQL) without losing a certificate.

use std::path::PathBuf;

use super::CliError;
use crate::app;

/// Arguments of `riskcert migrate-store`.
#[derive(Debug, clap::Args)]
pub struct MigrateArgs {
    /// The store to copy from, e.g. `sqlite://riskcert-data/riskcert.db`.
    #[arg(long)]
    pub from: String,
    /// The store to copy into: a new, empty database, e.g. `postgres://riskcert@db/riskcert`
    /// (its schema is created; a database that already holds rows is refused).
    #[arg(long)]
    pub to: String,
    /// The data directory both stores use (its `uploads/` stay where they are).
    #[arg(long, env = "RISKCERT_DATA_DIR", default_value = "riskcert-data")]
    pub data_dir: PathBuf,
}

/// Copy every row; stop every `riskcert serve` and `riskcert worker` first (a source with
/// live leases is refused). Messages name a URL with its password replaced by `***`. Exit
/// codes as `serve`'s start-up: 2 when nothing was copied because a store could not be
/// opened or the copy was refused (a target with rows, a source in use); 1 when the copy
/// itself failed (its transaction rolled back).
pub fn run(args: &MigrateArgs) -> Result<(), CliError> {
    super::warn_secrets_in_args(&[], &["--from", "--to"]);
    // The data directory is the deployment's, not one to create: a mistyped one would
    // leave an empty `riskcert-data/` behind.
    if !args.data_dir.is_dir() {
        return Err(CliError::input(format!(
            "--data-dir {}: not a directory; give the data directory both stores use (their \
             uploads/ are there)",
            args.data_dir.display()
        )));
    }
    // The source must exist: opening a mistyped SQLite path would create an empty store
    // and "copy" nothing, successfully.
    if let Some(file) = crate::store::sqlite_file(&args.from)
        && !file.is_file()
    {
        return Err(CliError::input(format!(
            "--from: {} is no SQLite database file; name the store to copy from",
            file.display()
        )));
    }
    let runtime = crate::app::runtime().map_err(CliError::other)?;
    runtime.block_on(async {
        let from = app::open_store(&args.data_dir, Some(&args.from))
            .await
            .map_err(|e| CliError::input(format!("--from: {e}")))?;
        let to = match app::open_copy_target(&args.data_dir, &args.to).await {
            Ok(to) => to,
            Err(e) => {
                from.close().await;
                return Err(CliError::input(format!("--to: {e}")));
            }
        };
        let copied = to.copy_from(&from).await.map_err(|e| {
            let message = format!(
                "copying {} into {}: {e}",
                app::without_password(&args.from),
                app::without_password(&args.to)
            );
            match e.is_refusal() {
                true => CliError::input(message),
                false => CliError::other(message),
            }
        });
        from.close().await;
        to.close().await;
        println!("copied {}", copied?);
        Ok(())
    })
}
