//! Store fixtures: an upload committed from bytes (the one-episode JSONL row every store
//! test starts from), and a store's SQLite file opened directly, for tests that damage rows
//! or bulk-load them as no API can.

use std::time::Duration;

use riskcert::store::{Job, Store, UploadInfo};

/// Stream `bytes` into `store` as an upload and commit it, recorded as one JSONL episode of
/// one step (the store does not parse uploads).
pub async fn commit_bytes(store: &Store, bytes: &[u8]) -> UploadInfo {
    let mut sink = store.begin_upload().await.unwrap();
    sink.write(bytes).await.unwrap();
    let pending = sink.finish().await.unwrap();
    let info = upload_info(&pending.sha256, pending.bytes);
    store.commit_upload(pending, &info).await.unwrap();
    info
}

/// The row of a one-episode, one-step JSONL upload with this hash and size.
pub fn upload_info(sha256: &str, bytes: u64) -> UploadInfo {
    UploadInfo {
        sha256: sha256.to_string(),
        bytes,
        format: "jsonl".into(),
        episodes: 1,
        steps: 1,
    }
}

/// Open the store's SQLite file directly (to damage rows or bulk-load them as no API can).
pub async fn raw_pool(store: &Store) -> sqlx::SqlitePool {
    let path = store.data_dir().join("riskcert.db");
    sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(
            sqlx::sqlite::SqliteConnectOptions::new()
                .filename(path)
                .busy_timeout(Duration::from_secs(10)),
        )
        .await
        .unwrap()
}

/// `owner`'s claim under a 30 s lease: the job it got, or `None` when nothing is claimable.
pub async fn claim(store: &Store, owner: &str) -> Option<Job> {
    store.claim(owner, Duration::from_secs(30)).await.unwrap()
}

/// `owner`'s claim under a 30 s lease, which must get a job.
pub async fn claimed(store: &Store, owner: &str) -> Job {
    claim(store, owner)
        .await
        .unwrap_or_else(|| panic!("{owner} found nothing to claim"))
}
