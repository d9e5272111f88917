//! The store's uploads on both engines: content addressing, durability of de-duplicated
//! uploads, partial-upload sweeps, the sweep of uploads no job needs, upload deletion and
//! retention, the WAL's checkpoints, and a database from an earlier release.

use super::*;

on_both_engines! {
    /// The upload file is content-addressed: its name is the SHA-256 of its bytes, and nothing
    /// is left in `tmp/`.
    fn upload_is_content_addressed() {
        rt().block_on(async {
            let (store, info) = store_with_upload("addressed", b"hello rollouts").await;
            let on_disk = std::fs::read(store.upload_path(&info.sha256)).unwrap();
            assert_eq!(on_disk, b"hello rollouts");
            use sha2::Digest;
            let expect: String = sha2::Sha256::digest(b"hello rollouts")
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect();
            assert_eq!(info.sha256, expect);
            assert_eq!(
                std::fs::read_dir(store.data_dir().join("tmp"))
                    .unwrap()
                    .count(),
                0
            );
        });
    }
}

/// F11: a partial upload still being written is never swept, however old its mtime (here
/// set 20 minutes back), by a second store opening the same directory; it then commits. A
/// dead writer's `.partial` is swept at once, a file caught before its lock only when stale.
#[test]
fn the_sweeper_keeps_live_partial_uploads() {
    rt().block_on(async {
        let dir = crate::support::server::temp_dir("sweep");
        let store = Store::open(&dir, None).await.unwrap();
        let mut sink = store.begin_upload().await.unwrap();
        sink.write(b"validation part").await.unwrap();
        let pending = sink.finish().await.unwrap();
        let old = std::time::SystemTime::now() - Duration::from_secs(20 * 60);
        std::fs::File::options()
            .write(true)
            .open(pending.path())
            .unwrap()
            .set_modified(old)
            .unwrap();
        let second = Store::open(&dir, None).await.unwrap();
        second.clean_partial_uploads();
        assert!(pending.path().exists(), "a live upload was swept");
        let info = crate::support::store::upload_info(&pending.sha256, pending.bytes);
        store.commit_upload(pending, &info).await.unwrap();
        assert!(store.upload_path(&info.sha256).exists());
        // A crash's leftover (nobody holds it) of the same age goes.
        let leftover = dir.join("tmp").join("crashed.partial");
        std::fs::write(&leftover, b"x").unwrap();
        std::fs::File::options()
            .write(true)
            .open(&leftover)
            .unwrap()
            .set_modified(old)
            .unwrap();
        second.clean_partial_uploads();
        assert!(!leftover.exists());
        // An unlocked `.partial` goes at once, however young (its writer locked it before
        // naming it so, hence is gone); a young unlocked `.creating` (a writer between its
        // create and its lock) stays until it is STALE_PARTIAL old.
        let young = dir.join("tmp").join("killed.partial");
        std::fs::write(&young, b"x").unwrap();
        let creating = dir.join("tmp").join("racing.creating");
        std::fs::write(&creating, b"").unwrap();
        second.clean_partial_uploads();
        assert!(!young.exists(), "a dead writer's young .partial was kept");
        assert!(creating.exists(), "a young .creating file was swept");
        std::fs::File::options()
            .write(true)
            .open(&creating)
            .unwrap()
            .set_modified(old)
            .unwrap();
        second.clean_partial_uploads();
        assert!(!creating.exists(), "an old .creating file was kept");
    });
}

on_both_engines! {
    /// F12: committing bytes that are already stored (de-duplication) still fsyncs the
    /// directory before returning, like a first commit.
    fn a_deduplicated_upload_is_made_durable() {
        rt().block_on(async {
            let (store, info) = store_with_upload("dedup", b"same bytes").await;
            let before = store.directory_syncs();
            let mut sink = store.begin_upload().await.unwrap();
            sink.write(b"same bytes").await.unwrap();
            let pending = sink.finish().await.unwrap();
            let tmp = pending.path().to_path_buf();
            store.commit_upload(pending, &info).await.unwrap();
            assert_eq!(store.directory_syncs(), before + 1);
            assert!(!tmp.exists(), "the duplicate temp file is removed");
        });
    }
}

on_both_engines! {
    /// Retry: refused while the job is active; afterwards a new queued job with the same upload
    /// and settings, `retry_of` the old one; refused once the upload is deleted.
    fn retry_and_upload_deletion() {
        rt().block_on(async {
            let (store, up) = store_with_upload("retry", b"r").await;
            let job = created(
                store
                    .insert_job(new_job(&up, Some("key"), "r1"))
                    .await
                    .unwrap(),
            );
            assert!(matches!(
                store.retry_job(&job.id, None).await,
                Err(StoreError::Active { .. })
            ));
            claimed(&store, "A").await;
            assert!(matches!(
                store.retry_job(&job.id, None).await,
                Err(StoreError::Active { .. })
            ));
            assert!(matches!(
                store.delete_job_upload(&job.id).await,
                Err(StoreError::Active { .. })
            ));
            assert_eq!(
                store.succeed("A", &certificate(&job.id)).await.unwrap(),
                Outcome::Succeeded
            );
            let again = created(store.retry_job(&job.id, Some("k:r1")).await.unwrap());
            // The same key again is the same retry; on another job's retry it is a conflict.
            assert!(matches!(
                store.retry_job(&job.id, Some("k:r1")).await.unwrap(),
                Submitted::Replayed(j) if j.id == again.id
            ));
            assert!(matches!(
                store.retry_job(&again.id, Some("k:r1")).await,
                Err(StoreError::IdempotencyConflict { .. })
            ));
            assert_eq!(again.status, JobStatus::Queued);
            assert_eq!(again.retry_of.as_deref(), Some(job.id.as_str()));
            assert_eq!(again.validation, job.validation);
            assert_eq!(again.request, job.request);
            assert_ne!(again.id, job.id);

            // Delete the first job's upload: the file stays while the retry (same bytes) needs it.
            let (deleted, newly) = store.delete_job_upload(&job.id).await.unwrap();
            assert!(newly && deleted.upload_deleted_at.is_some());
            assert!(store.upload_path(&up.sha256).exists());
            assert!(matches!(
                store.retry_job(&job.id, None).await,
                Err(StoreError::UploadDeleted { .. })
            ));
            // The certificate and its rows stay, and the certificate says the upload is gone.
            let cid = deleted.certificate_id.unwrap();
            let body: serde_json::Value =
                serde_json::from_str(&store.certificate(&cid).await.unwrap()).unwrap();
            assert!(body["upload_deleted_at"].is_string(), "{body}");
            assert_eq!(store.portions(&cid).await.unwrap().len(), 1);
            // Deleting the queued retry cancels it, and now no job needs the file.
            let (cancelled, newly) = store.delete_job_upload(&again.id).await.unwrap();
            assert!(newly);
            assert_eq!(cancelled.status, JobStatus::Cancelled);
            assert!(!store.upload_path(&up.sha256).exists());
            // Deleting twice is the same as once, and says it deleted nothing (not counted
            // or logged again, `updated_at` unchanged).
            let (twice, newly) = store.delete_job_upload(&job.id).await.unwrap();
            assert!(!newly);
            assert_eq!(twice.upload_deleted_at, deleted.upload_deleted_at);
            assert_eq!(twice.updated_at, deleted.updated_at);
        });
    }
}

on_both_engines! {
    /// Retention: uploads of jobs finished longer ago than the period are deleted (the job says
    /// so); younger ones stay; `delete_failed` deletes failed/cancelled jobs' uploads at once.
    fn retention_deletes_old_and_failed_uploads() {
        rt().block_on(async {
            let (store, up) = store_with_upload("retention", b"old").await;
            let old = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            claimed(&store, "A").await;
            assert_eq!(
                store.succeed("A", &certificate(&old.id)).await.unwrap(),
                Outcome::Succeeded
            );
            let policy = riskcert::store::Retention {
                keep_uploads: Some(Duration::from_secs(86_400)),
                delete_failed: false,
            };
            assert_eq!(store.apply_retention(&policy).await.unwrap(), 0);
            assert!(store.upload_path(&up.sha256).exists());
            store.step_wall_clock(86_400_000 + 1000);
            assert_eq!(store.apply_retention(&policy).await.unwrap(), 1);
            assert!(
                store
                    .job(&old.id)
                    .await
                    .unwrap()
                    .upload_deleted_at
                    .is_some()
            );
            assert!(!store.upload_path(&up.sha256).exists());
            assert_eq!(store.certificates_of_job(&old.id).await.unwrap(), 1);

            let info = crate::support::store::commit_bytes(&store, b"failed one").await;
            let bad = created(store.insert_job(new_job(&info, None, "r2")).await.unwrap());
            store.request_cancel(&bad.id).await.unwrap();
            let failed = riskcert::store::Retention {
                keep_uploads: None,
                delete_failed: true,
            };
            assert_eq!(store.apply_retention(&failed).await.unwrap(), 1);
            assert!(!store.upload_path(&info.sha256).exists());
        });
    }
}

on_both_engines! {
    /// The sweep removes upload files no job needs once they are older than the grace: one
    /// stored for a submission that was then refused (no job row), and one a racing
    /// submission of the same bytes (answered 503, say) kept from `DELETE`; a young one
    /// stays (its job row may be on its way), and so does one a job still needs, however old.
    fn the_sweep_removes_uploads_no_job_needs() {
        rt().block_on(async {
            let grace = Duration::from_secs(600);
            let (store, needed) = store_with_upload("unneeded", b"needed").await;
            let kept = created(store.insert_job(new_job(&needed, None, "k1")).await.unwrap());
            let refused = crate::support::store::commit_bytes(&store, b"refused").await;
            // Job `done` finishes; then its bytes are stored again for a submission refused
            // after the commit, which keeps `DELETE` of `done` from removing them.
            let racing = crate::support::store::commit_bytes(&store, b"deleted").await;
            let done = created(store.insert_job(new_job(&racing, None, "d1")).await.unwrap());
            store.request_cancel(&done.id).await.unwrap();
            store.step_wall_clock(5);
            crate::support::store::commit_bytes(&store, b"deleted").await;
            let (deleted, _) = store.delete_job_upload(&done.id).await.unwrap();
            assert!(deleted.upload_deleted_at.is_some());
            let path = |u: &riskcert::store::UploadInfo| store.upload_path(&u.sha256);
            assert!(path(&racing).exists(), "a just-committed upload was removed");
            assert_eq!(store.purge_unneeded_uploads(grace).await.unwrap(), 0);
            assert!(path(&refused).exists() && path(&racing).exists());
            store.step_wall_clock(600_000 + 1000);
            assert_eq!(store.purge_unneeded_uploads(grace).await.unwrap(), 2);
            assert!(!path(&refused).exists() && !path(&racing).exists());
            assert!(path(&needed).exists(), "a queued job's upload was removed");
            assert_eq!(store.job(&kept.id).await.unwrap().status, JobStatus::Queued);
            // Nothing is left to remove; the same bytes submitted again are stored again.
            assert_eq!(store.purge_unneeded_uploads(grace).await.unwrap(), 0);
            crate::support::store::commit_bytes(&store, b"refused").await;
            assert!(path(&refused).exists());
        });
    }
}

/// WAL: after a burst of large writes a checkpoint truncates the WAL file to (nearly) zero,
/// and `journal_size_limit` keeps it under [`riskcert::store::WAL_SIZE_LIMIT`].
#[test]
fn checkpoints_keep_the_wal_bounded() {
    rt().block_on(async {
        let (store, up) = store_with_upload("wal", b"w").await;
        let wal = store.data_dir().join("riskcert.db-wal");
        let big = serde_json::json!({"notes": "x".repeat(60_000)});
        for i in 0..150 {
            let mut j = new_job(&up, None, &format!("r{i}"));
            j.request.config = Some(big.clone());
            store.insert_job(j).await.unwrap();
        }
        let burst = std::fs::metadata(&wal).map_or(0, |m| m.len());
        assert!(burst <= riskcert::store::WAL_SIZE_LIMIT, "{burst}");
        assert!(store.checkpoint().await.unwrap());
        let after = std::fs::metadata(&wal).map_or(0, |m| m.len());
        assert!(
            after < 64 << 10,
            "WAL {after} bytes after a checkpoint (burst {burst})"
        );
    });
}

/// A database created before the migrations moved to `migrations/sqlite/` (by the previous
/// release, both migrations applied, `tests/data/sqlite-schema-v2.db`) still opens: sqlx
/// finds the same checksums, and jobs can be queued and claimed in it.
#[test]
fn an_existing_sqlite_database_still_opens() {
    rt().block_on(async {
        let dir = crate::support::server::temp_dir("old-db");
        std::fs::copy(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/sqlite-schema-v2.db"),
            dir.join("riskcert.db"),
        )
        .unwrap();
        let store = Store::open(&dir, None).await.unwrap();
        let info = crate::support::store::commit_bytes(&store, b"old").await;
        let job = created(store.insert_job(new_job(&info, None, "r1")).await.unwrap());
        let claimed = claimed(&store, "A").await;
        assert_eq!(claimed.id, job.id);
    });
}

on_both_engines! {
    /// A store whose data directory holds none of the newest uploads its database records
    /// (an unmounted volume, another deployment's directory) is not opened: a worker on it
    /// said ready and failed every queued job ("cannot read … No such file"). One upload
    /// missing of two (deleted by hand, say) is no reason to refuse.
    fn a_data_directory_without_the_databases_uploads_is_refused() {
        rt().block_on(async {
            let (store, first) = store_with_upload("uploads-missing", b"first bytes").await;
            let second = crate::support::store::commit_bytes(&store, b"second bytes").await;
            let dir = store.data_dir().to_path_buf();
            store.close().await;
            std::fs::remove_file(dir.join("uploads").join(&first.sha256)).unwrap();
            let reopened = Store::open(&dir, engine_url().as_deref()).await.unwrap();
            reopened.close().await;

            std::fs::remove_file(dir.join("uploads").join(&second.sha256)).unwrap();
            let Err(e) = Store::open(&dir, engine_url().as_deref()).await else {
                panic!("a data directory without any of the uploads was opened");
            };
            let text = e.to_string();
            assert!(
                text.contains("mounted") && text.contains(&second.sha256[..12]),
                "{text}"
            );
        });
    }
}

/// A database in place of the store's own: for SQLite the file emptied to 0 bytes (or
/// deleted), for PostgreSQL a new database.
fn replaced_database(dir: &std::path::Path, emptied: bool) -> Option<String> {
    match engine_url() {
        Some(_) => crate::support::pg::database(),
        None => {
            for suffix in ["-wal", "-shm"] {
                let _ = std::fs::remove_file(dir.join(format!("riskcert.db{suffix}")));
            }
            let db = dir.join("riskcert.db");
            match emptied {
                true => std::fs::File::create(&db).map(drop).unwrap(),
                false => std::fs::remove_file(&db).unwrap(),
            }
            None
        }
    }
}

on_both_engines! {
    /// A database without riskcert's schema beside stored uploads (a 0-byte or deleted
    /// `riskcert.db`, a new PostgreSQL database) is refused, saying what to do, and stays
    /// refused (nothing is migrated); `migrate-store`'s target, which is such a database by
    /// design, opens; so does the new database once the uploads are moved away.
    fn a_new_database_beside_stored_uploads_is_refused() {
        rt().block_on(async {
            let (store, _) = store_with_upload("replaced-db", b"first bytes").await;
            let dir = store.data_dir().to_path_buf();
            store.close().await;
            // A directory named like an upload is none (re-probe), and a refused start makes
            // no tmp/ (it was made by the start-up code before the store opened).
            std::fs::create_dir(dir.join("uploads").join("b".repeat(64))).unwrap();
            std::fs::remove_dir(dir.join("tmp")).unwrap();
            for emptied in [true, false] {
                let url = replaced_database(&dir, emptied);
                for attempt in 0..2 {
                    let Err(e) = Store::open(&dir, url.as_deref()).await else {
                        panic!("a new database beside stored uploads was opened ({attempt})");
                    };
                    let text = e.to_string();
                    assert!(!dir.join("tmp").exists());
                    assert!(
                        matches!(e, StoreError::ReplacedDatabase { files: 1, .. })
                            && text.contains("1 stored upload")
                            && text.contains("Restore the database"),
                        "{text}"
                    );
                }
                if emptied {
                    let sqlite = format!("sqlite://{}", dir.join("riskcert.db").display());
                    let target = url.clone().unwrap_or(sqlite);
                    let target = Store::open_copy_target(&dir, &target).await.unwrap();
                    target.close().await;
                    std::fs::remove_dir(dir.join("tmp")).unwrap();
                }
            }
            let url = replaced_database(&dir, true);
            // The whole start-up too (its own directory setup ran before the store's).
            if url.is_none() {
                let data = dir.to_str().unwrap();
                let out = crate::support::bin::riskcert(&[
                    "serve", "--bind", "127.0.0.1:0", "--data-dir", data, "--workers", "0",
                ]);
                let said = crate::support::bin::text(&out);
                assert!(!out.status.success() && said.contains("Restore the database"), "{said}");
                assert!(!dir.join("tmp").exists(), "{said}");
            }
            std::fs::rename(dir.join("uploads"), dir.join("uploads.moved")).unwrap();
            let fresh = Store::open(&dir, url.as_deref()).await.unwrap();
            fresh.close().await;
        });
    }
}
