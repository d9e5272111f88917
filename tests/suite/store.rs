//! The job store's guarantees, through its library API on a temporary SQLite file: leases
//! (an expired lease is re-claimed, the old holder can then write nothing), exactly one
//! terminal state and at most one certificate per job, idempotency keys, cancellation,
//! and start-up re-queueing.

use std::time::Duration;

use riskcert::store::{
    CertificateRecord, JobRequest, JobStatus, NewJob, Page, PortionRow, Store, StoreError,
    Submitted, UploadInfo,
};

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// A store with one committed upload of `bytes`.
async fn store_with_upload(name: &str, bytes: &[u8]) -> (Store, UploadInfo) {
    let dir = crate::service::temp_dir(name);
    let store = Store::open(&dir, None).await.unwrap();
    let mut sink = store.begin_upload().await.unwrap();
    sink.write(bytes).await.unwrap();
    let pending = sink.finish().await.unwrap();
    let info = UploadInfo {
        sha256: pending.sha256.clone(),
        bytes: pending.bytes,
        format: "jsonl".into(),
        episodes: 1,
        steps: 1,
    };
    store.commit_upload(pending, &info).await.unwrap();
    (store, info)
}

fn new_job(upload: &UploadInfo, key: Option<&str>, request_sha256: &str) -> NewJob {
    NewJob {
        validation: upload.clone(),
        test: None,
        request: JobRequest::default(),
        request_sha256: request_sha256.into(),
        idempotency_key: key.map(str::to_string),
        policy_id: Some("policy-a".into()),
        env_id: Some("Ant-v4".into()),
    }
}

fn created(s: Submitted) -> riskcert::store::Job {
    match s {
        Submitted::Created(j) => j,
        Submitted::Replayed(j) => panic!("expected a new job, got a replay of {}", j.id),
    }
}

/// Poll the store until the job is terminal (20 s at most).
async fn until_terminal(store: &Store, id: &str) -> riskcert::store::Job {
    let until = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        let j = store.job(id).await.unwrap();
        if j.status.is_terminal() {
            return j;
        }
        assert!(std::time::Instant::now() < until, "{j:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn certificate(job_id: &str) -> CertificateRecord {
    CertificateRecord {
        id: riskcert::store::new_id(),
        job_id: job_id.into(),
        created_at: riskcert::store::now_ms(),
        policy_id: Some("policy-a".into()),
        env_id: Some("Ant-v4".into()),
        method: "recursive".into(),
        bound: 0.1,
        bound_raw: 50_000.0,
        body: "{}".into(),
        portions: vec![PortionRow {
            chain: "recursive".into(),
            index: 1,
            episodes: [0, 10],
            n_train: 100,
            n_bound: 10,
            kl: 1.5,
            epsilon: 0.2,
            e_t: None,
            b_t: 0.1,
            train_loss: Some(0.05),
            seconds: Some(1.0),
        }],
    }
}

/// The upload file is content-addressed: its name is the SHA-256 of its bytes, and nothing
/// is left in `tmp/`.
#[test]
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

/// A lease that expires is claimed by another worker; the first holder's heartbeat says
/// so and its result is refused; the job ends once, with one certificate.
#[test]
fn expired_lease_is_reclaimed_and_the_old_holder_writes_nothing() {
    rt().block_on(async {
        let (store, up) = store_with_upload("lease", b"x").await;
        let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        let a = store
            .claim("A", Duration::from_millis(50))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(a.id, job.id);
        assert_eq!(a.status, JobStatus::Running);
        // Live lease: nobody else can take it.
        assert!(
            store
                .claim("B", Duration::from_secs(30))
                .await
                .unwrap()
                .is_none()
        );
        tokio::time::sleep(Duration::from_millis(120)).await;
        let b = store
            .claim("B", Duration::from_secs(30))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(b.id, job.id);
        assert_eq!(b.attempts, 2);
        assert_eq!(
            store
                .heartbeat(&job.id, "A", Duration::from_secs(30), None)
                .await
                .unwrap(),
            None
        );
        assert!(!store.succeed("A", &certificate(&job.id)).await.unwrap());
        assert!(
            !store
                .finish(&job.id, "A", JobStatus::Failed, Some("x"))
                .await
                .unwrap()
        );
        assert_eq!(
            store
                .heartbeat(&job.id, "B", Duration::from_secs(30), None)
                .await
                .unwrap(),
            Some(false)
        );
        assert!(store.succeed("B", &certificate(&job.id)).await.unwrap());
        // Terminal: no second outcome, no second certificate.
        assert!(!store.succeed("B", &certificate(&job.id)).await.unwrap());
        assert!(
            !store
                .finish(&job.id, "B", JobStatus::Failed, Some("late"))
                .await
                .unwrap()
        );
        let done = store.job(&job.id).await.unwrap();
        assert_eq!(done.status, JobStatus::Succeeded);
        assert_eq!(done.lease_owner, None);
        assert_eq!(store.certificates_of_job(&job.id).await.unwrap(), 1);
        let cid = done.certificate_id.unwrap();
        let rows = store.portions(&cid).await.unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(rows[0].kl, 1.5);
        let listed = store
            .certificates(
                Some("policy-a"),
                None,
                Page {
                    limit: 10,
                    offset: 0,
                },
            )
            .await
            .unwrap();
        assert_eq!(listed.len(), 1);
        assert!(
            store
                .certificates(
                    Some("policy-b"),
                    None,
                    Page {
                        limit: 10,
                        offset: 0
                    }
                )
                .await
                .unwrap()
                .is_empty()
        );
    });
}

/// Same key + same request → the same job; same key + another request → an error naming
/// the key; no key → a new job each time.
#[test]
fn idempotency_keys() {
    rt().block_on(async {
        let (store, up) = store_with_upload("idem", b"y").await;
        let first = created(
            store
                .insert_job(new_job(&up, Some("k1"), "r1"))
                .await
                .unwrap(),
        );
        match store
            .insert_job(new_job(&up, Some("k1"), "r1"))
            .await
            .unwrap()
        {
            Submitted::Replayed(j) => assert_eq!(j.id, first.id),
            Submitted::Created(j) => panic!("a replay created job {}", j.id),
        }
        match store.insert_job(new_job(&up, Some("k1"), "r2")).await {
            Err(StoreError::IdempotencyConflict { key, job_id }) => {
                assert_eq!(key, "k1");
                assert_eq!(job_id, first.id);
            }
            other => panic!("expected a conflict, got {other:?}"),
        }
        let a = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        let b = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        assert_ne!(a.id, b.id);
        assert_eq!(store.queue_depth().await.unwrap(), 3);
    });
}

/// Cancel: a queued job is cancelled at once; a running one is flagged (its heartbeat
/// reports it) and ends `cancelled` through its worker; a finished one is `Finished`.
#[test]
fn cancellation_and_requeue() {
    rt().block_on(async {
        let (store, up) = store_with_upload("cancel", b"z").await;
        let q = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        assert_eq!(
            store.request_cancel(&q.id).await.unwrap().status,
            JobStatus::Cancelled
        );
        assert!(matches!(
            store.request_cancel(&q.id).await,
            Err(StoreError::Finished {
                status: JobStatus::Cancelled,
                ..
            })
        ));
        let r = created(store.insert_job(new_job(&up, None, "r2")).await.unwrap());
        store
            .claim("A", Duration::from_secs(30))
            .await
            .unwrap()
            .unwrap();
        let flagged = store.request_cancel(&r.id).await.unwrap();
        assert_eq!(flagged.status, JobStatus::Running);
        assert!(flagged.cancel_requested);
        assert_eq!(
            store
                .heartbeat(&r.id, "A", Duration::from_secs(30), None)
                .await
                .unwrap(),
            Some(true)
        );
        assert!(
            store
                .finish(
                    &r.id,
                    "A",
                    JobStatus::Cancelled,
                    Some("cancelled by request")
                )
                .await
                .unwrap()
        );
        assert!(matches!(
            store.request_cancel("no-such-job").await,
            Err(StoreError::NotFound { .. })
        ));

        // A crash leaves a job running: start-up puts it back in the queue.
        let s = created(store.insert_job(new_job(&up, None, "r3")).await.unwrap());
        store
            .claim("dead", Duration::from_secs(3600))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(store.requeue_running().await.unwrap(), 1);
        let back = store.job(&s.id).await.unwrap();
        assert_eq!(back.status, JobStatus::Queued);
        assert_eq!(back.lease_owner, None);
        // Released (graceful shutdown) is the same state, only for the holder.
        store
            .claim("B", Duration::from_secs(30))
            .await
            .unwrap()
            .unwrap();
        assert!(!store.release(&s.id, "C").await.unwrap());
        assert!(store.release(&s.id, "B").await.unwrap());
        let counts = store.job_counts().await.unwrap();
        let count = |st: JobStatus| counts.iter().find(|c| c.0 == st).unwrap().1;
        assert_eq!(
            (count(JobStatus::Queued), count(JobStatus::Cancelled)),
            (1, 2)
        );
    });
}

/// A job whose runs never end (its process died every time) is failed after
/// `max_attempts` claims instead of crashing servers forever.
#[test]
fn jobs_past_max_attempts_fail() {
    rt().block_on(async {
        let (store, up) = store_with_upload("attempts", b"w").await;
        let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        let mut config = riskcert::jobs::PoolConfig::new(1, 1, Duration::from_secs(30));
        config.max_attempts = 2;
        for _ in 0..config.max_attempts {
            store
                .claim("dying", Duration::from_secs(30))
                .await
                .unwrap()
                .unwrap();
            store.requeue_running().await.unwrap();
        }
        let metrics = std::sync::Arc::new(riskcert::metrics::Metrics::default());
        let pool = riskcert::jobs::Pool::start(store.clone(), config, metrics);
        let done = until_terminal(&store, &job.id).await;
        pool.shutdown().await;
        assert_eq!(done.status, JobStatus::Failed);
        assert!(done.error.unwrap().contains("gave up after 2 attempts"));
    });
}

/// A job whose run fails (here: its stored upload is not rollouts, which only a store
/// written by hand can hold) ends `failed` with a message a user can act on, and the pool
/// goes on to the next job.
#[test]
fn a_failing_run_ends_failed_with_its_reason() {
    rt().block_on(async {
        let (store, up) = store_with_upload("fails", b"this is not a rollout file").await;
        let bad = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        let config = riskcert::jobs::PoolConfig::new(1, 1, Duration::from_secs(30));
        let metrics = std::sync::Arc::new(riskcert::metrics::Metrics::default());
        let pool = riskcert::jobs::Pool::start(store.clone(), config, metrics.clone());
        let done = until_terminal(&store, &bad.id).await;
        pool.shutdown().await;
        assert_eq!(done.status, JobStatus::Failed);
        assert_eq!(done.lease_owner, None);
        let error = done.error.unwrap();
        assert!(error.contains("stored validation upload"), "{error}");
        assert_eq!(store.certificates_of_job(&bad.id).await.unwrap(), 0);
        let text = metrics.render(&Default::default());
        assert!(
            text.contains("riskcert_job_duration_seconds_count{state=\"failed\"} 1"),
            "{text}"
        );
    });
}
