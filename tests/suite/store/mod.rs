//! The job store's guarantees, through its library API, on both engines (a temporary SQLite
//! file, and a database on a throw-away PostgreSQL cluster, see `pg`; one test body, run by
//! `on_both_engines!` as `<name>::sqlite` and `<name>::postgres`): leases
//! (an expired lease is re-claimed, the old holder can then write nothing; a wall-clock step
//! expires nothing), exactly one terminal state and at most one certificate per job,
//! idempotency keys, cancellation (an accepted cancel never ends `succeeded`), graceful
//! releases that never count as crashes, corrupt rows, size caps, the atomic queue cap,
//! keyset pages; the uploads (retry, deletion and retention, partial-upload sweeps, durability
//! of de-duplicated uploads, WAL checkpoints) in `uploads`.

use std::time::Duration;

use riskcert::store::{
    CertificateRecord, JobRequest, JobStatus, NewJob, Outcome, Page, PortionRow, Store, StoreError,
    Submitted, UploadInfo,
};

use crate::support::store::{claim, claimed};

thread_local! {
    /// The database URL of the engine the current test runs on (`None`: SQLite in the data
    /// directory).
    static ENGINE_URL: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// The database URL of the current test's engine.
fn engine_url() -> Option<String> {
    ENGINE_URL.with(|u| u.borrow().clone())
}

/// Run `body` with the stores it opens on the engine of `url`.
pub fn with_engine(url: Option<String>, body: impl FnOnce()) {
    ENGINE_URL.with(|u| *u.borrow_mut() = url);
    body();
}

/// One test body, two tests: `$name::sqlite` and `$name::postgres` (which skips, saying
/// why, without PostgreSQL binaries).
macro_rules! on_both_engines {
    ($(#[$m:meta])* fn $name:ident() $body:block) => {
        $(#[$m])*
        mod $name {
            #[allow(unused_imports)]
            use super::*;
            #[test]
            fn sqlite() {
                super::with_engine(None, || $body);
            }
            #[test]
            fn postgres() {
                if let Some(url) = crate::support::pg::database() {
                    super::with_engine(Some(url), || $body);
                }
            }
        }
    };
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// A store with one committed upload of `bytes`.
async fn store_with_upload(name: &str, bytes: &[u8]) -> (Store, UploadInfo) {
    let dir = crate::support::server::temp_dir(name);
    let store = Store::open(&dir, engine_url().as_deref()).await.unwrap();
    let info = crate::support::store::commit_bytes(&store, bytes).await;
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
/// Runs a pool under `config` until job `id` is terminal, and stops it; the job then.
async fn run_until_terminal(
    store: &Store,
    id: &str,
    config: riskcert::jobs::PoolConfig,
) -> riskcert::store::Job {
    let metrics = std::sync::Arc::new(riskcert::metrics::Metrics::default());
    let pool = riskcert::jobs::Pool::start(store.clone(), config, metrics);
    let done = until_terminal(store, id).await;
    pool.shutdown().await;
    done
}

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

on_both_engines! {
    /// A lease that expires is claimed by another worker; the first holder's heartbeat says
    /// so and its result is refused; the job ends once, with one certificate.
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
                claim(&store, "B").await.is_none()
            );
            tokio::time::sleep(Duration::from_millis(120)).await;
            let b = claimed(&store, "B").await;
            assert_eq!(b.id, job.id);
            assert_eq!(b.attempts, 2);
            assert_eq!(
                store
                    .heartbeat(&job.id, "A", Duration::from_secs(30), None)
                    .await
                    .unwrap(),
                None
            );
            assert_eq!(
                store.succeed("A", &certificate(&job.id)).await.unwrap(),
                Outcome::LeaseLost
            );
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
            assert_eq!(
                store.succeed("B", &certificate(&job.id)).await.unwrap(),
                Outcome::Succeeded
            );
            // Terminal: no second outcome, no second certificate.
            assert_eq!(
                store.succeed("B", &certificate(&job.id)).await.unwrap(),
                Outcome::LeaseLost
            );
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
                .certificates(Some("policy-a"), None, Page::first(10))
                .await
                .unwrap();
            assert_eq!(listed.len(), 1);
            assert!(
                store
                    .certificates(Some("policy-b"), None, Page::first(10))
                    .await
                    .unwrap()
                    .is_empty()
            );
        });
    }
}

on_both_engines! {
    /// Same key + same request → the same job; same key + another request → an error naming
    /// the key; no key → a new job each time.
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
}

on_both_engines! {
    /// Cancel: a queued job is cancelled at once; a running one is flagged (its heartbeat
    /// reports it) and ends `cancelled` through its worker; a finished one is `Finished`.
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
            claimed(&store, "A").await;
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

            // A crash leaves a job running: once its lease expires another worker takes it
            // over, and that run counts as a lease loss.
            let s = created(store.insert_job(new_job(&up, None, "r3")).await.unwrap());
            store
                .claim("dead", Duration::from_millis(100))
                .await
                .unwrap()
                .unwrap();
            let back = claim_after_expiry(&store, "B", Duration::from_secs(30)).await;
            assert_eq!(back.id, s.id);
            assert_eq!((back.attempts, back.lease_losses), (2, 1));
            // Released (graceful shutdown): queued again, only by the holder.
            assert!(!store.release(&s.id, "C").await.unwrap());
            assert!(store.release(&s.id, "B").await.unwrap());
            let back = store.job(&s.id).await.unwrap();
            assert_eq!(back.status, JobStatus::Queued);
            assert_eq!(back.lease_owner, None);
            assert_eq!(back.releases, 1);
            let counts = store.job_counts().await.unwrap();
            let count = |st: JobStatus| counts.iter().find(|c| c.0 == st).unwrap().1;
            assert_eq!(
                (count(JobStatus::Queued), count(JobStatus::Cancelled)),
                (1, 2)
            );
        });
    }
}

/// Claim with `owner` once some running job's lease has expired (polls for 10 s at most):
/// the first sightings start the store's observation of the leases.
async fn claim_after_expiry(store: &Store, owner: &str, lease: Duration) -> riskcert::store::Job {
    claim_expired(store, owner, lease, 0).await
}

/// [`claim_after_expiry`] by a claimer that forgives up to `forgive` runs cut short by a
/// store outage (0: it saw none).
async fn claim_expired(
    store: &Store,
    owner: &str,
    lease: Duration,
    forgive: i64,
) -> riskcert::store::Job {
    let until = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(c) = store.claim_job(owner, lease, forgive).await.unwrap() {
            return c.job;
        }
        assert!(std::time::Instant::now() < until, "no lease expired");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

on_both_engines! {
    /// A take-over by a claimer that saw the store fail while the lease ran out (a full disk,
    /// the database down) adds no lease loss: the run may have ended for want of the store,
    /// and counting it failed sound jobs after an outage. Any other take-over adds one, and
    /// so does one past the cap of runs forgiven so (a job that kills its worker while
    /// outages come and go is still given up on, re-probe).
    fn a_takeover_after_a_store_outage_is_no_lease_loss() {
        rt().block_on(async {
            let (store, up) = store_with_upload("outage-takeover", b"o").await;
            let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            let short = Duration::from_millis(100);
            store.claim("cut-off", short).await.unwrap().unwrap();
            let back = claim_expired(&store, "B", short, 2).await;
            assert_eq!(back.id, job.id);
            assert_eq!((back.attempts, back.lease_losses), (2, 0));
            let again = claim_expired(&store, "C", short, 0).await;
            assert_eq!((again.attempts, again.lease_losses), (3, 1));
            let forgiven = claim_expired(&store, "D", short, 2).await;
            assert_eq!((forgiven.attempts, forgiven.lease_losses), (4, 1));
            let capped = claim_expired(&store, "E", short, 2).await;
            assert_eq!((capped.attempts, capped.lease_losses), (5, 2));
        });
    }
}

on_both_engines! {
    /// A job whose runs never end (its process died every time, so its lease expired) is failed
    /// after `max_attempts` such runs instead of crashing servers forever, and the message says
    /// that the leases expired.
    fn jobs_past_max_attempts_fail() {
        rt().block_on(async {
            let (store, up) = store_with_upload("attempts", b"w").await;
            let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            let mut config = riskcert::jobs::PoolConfig::new(1, 1, Duration::from_secs(30));
            config.max_attempts = 2;
            config.poll = Duration::from_millis(50);
            let short = Duration::from_millis(100);
            store.claim("dying", short).await.unwrap().unwrap();
            claim_after_expiry(&store, "dying", short).await;
            let done = run_until_terminal(&store, &job.id, config).await;
            assert_eq!(done.status, JobStatus::Failed);
            let error = done.error.unwrap();
            assert!(
                error.contains("gave up after 2 runs") && error.contains("lease expired"),
                "{error}"
            );
        });
    }
}

on_both_engines! {
    /// A job whose run fails (here: its stored upload is not rollouts, which only a store
    /// written by hand can hold) ends `failed` with a message a user can act on, and the pool
    /// goes on to the next job.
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
            let text = metrics.render(Some(&Default::default()));
            assert!(
                text.contains("riskcert_job_duration_seconds_count{state=\"failed\"} 1"),
                "{text}"
            );
        });
    }
}

on_both_engines! {
    /// A job whose upload is not in this process's data directory (a worker on a volume the
    /// API does not share) fails saying so, without the server path (the job's error reaches
    /// clients; a worker's data directory is not the API's to redact: deploy probe).
    fn a_missing_upload_fails_naming_the_data_dir_not_its_path() {
        rt().block_on(async {
            let (store, up) = store_with_upload("missing-upload", b"gone before the run").await;
            std::fs::remove_file(store.upload_path(&up.sha256)).unwrap();
            let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            let config = riskcert::jobs::PoolConfig::new(1, 1, Duration::from_secs(30));
            let done = run_until_terminal(&store, &job.id, config).await;
            assert_eq!(done.status, JobStatus::Failed);
            let error = done.error.unwrap();
            let dir = store.data_dir().display().to_string();
            assert!(
                error.contains("cannot be read") && error.contains("--data-dir"),
                "{error}"
            );
            assert!(!error.contains(&dir), "{error}");
        });
    }
}

on_both_engines! {
    /// F8: graceful releases (a shutdown handing the job back) never count as crashes. After
    /// more releases than `max_attempts`, the next run is a real run (here it fails on the
    /// upload's bytes, with that reason), not "gave up".
    fn graceful_releases_never_count_as_crashes() {
        rt().block_on(async {
            let (store, up) = store_with_upload("releases", b"not rollouts").await;
            let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            for n in 1..=6 {
                let j = claimed(&store, &format!("deploy-{n}")).await;
                assert_eq!(j.id, job.id);
                assert!(
                    store
                        .release(&job.id, &format!("deploy-{n}"))
                        .await
                        .unwrap()
                );
            }
            let j = store.job(&job.id).await.unwrap();
            assert_eq!((j.attempts, j.releases, j.lease_losses), (6, 6, 0));
            let mut config = riskcert::jobs::PoolConfig::new(1, 1, Duration::from_secs(30));
            config.max_attempts = 2;
            let done = run_until_terminal(&store, &job.id, config).await;
            let error = done.error.unwrap();
            assert!(error.contains("stored validation upload"), "{error}");
            assert!(!error.contains("gave up"), "{error}");
        });
    }
}

on_both_engines! {
    /// F9: once a cancel has been accepted on a running job, `succeed` stores no certificate
    /// and finishes the job `cancelled`.
    fn an_accepted_cancel_never_ends_succeeded() {
        rt().block_on(async {
            let (store, up) = store_with_upload("cancel-race", b"c").await;
            let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            claimed(&store, "A").await;
            assert!(
                store
                    .request_cancel(&job.id)
                    .await
                    .unwrap()
                    .cancel_requested
            );
            assert_eq!(
                store.succeed("A", &certificate(&job.id)).await.unwrap(),
                Outcome::Cancelled
            );
            let done = store.job(&job.id).await.unwrap();
            assert_eq!(done.status, JobStatus::Cancelled);
            assert_eq!(done.certificate_id, None);
            assert_eq!(store.certificates_of_job(&job.id).await.unwrap(), 0);
        });
    }
}

/// F14: a job whose row cannot be decoded once claimed is failed ("corrupt row") instead of
/// being claimed again forever; the next claim finds nothing.
#[test]
fn a_corrupt_row_fails_instead_of_looping() {
    rt().block_on(async {
        let (store, up) = store_with_upload("corrupt", b"k").await;
        let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        let raw = crate::support::store::raw_pool(&store).await;
        sqlx::query("UPDATE jobs SET request = '{not json' WHERE id = ?1")
            .bind(&job.id)
            .execute(&raw)
            .await
            .unwrap();
        assert!(claim(&store, "A").await.is_none());
        let (status, error): (String, String) =
            sqlx::query_as("SELECT status, error FROM jobs WHERE id = ?1")
                .bind(&job.id)
                .fetch_one(&raw)
                .await
                .unwrap();
        assert_eq!(status, "failed");
        assert!(error.starts_with("corrupt row"), "{error}");
        assert!(claim(&store, "A").await.is_none());
    });
}

/// A claim or heartbeat whose change SQLite cannot commit (a full disk; here a deferred
/// foreign key that fails at the statement's commit, after its `RETURNING` row was made) is
/// an error, not a claim or lease held only in memory: the job stays queued, and a worker
/// told it holds a job it does not hold would fit it again and again (the disk-full probe).
#[test]
fn a_claim_or_heartbeat_that_cannot_commit_is_an_error() {
    rt().block_on(async {
        let (store, up) = store_with_upload("commit-fails", b"c").await;
        let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
        let raw = crate::support::store::raw_pool(&store).await;
        // The trigger makes every update of the named column violate the deferred key.
        let fail_commits = |trigger: &'static str| {
            let raw = raw.clone();
            async move {
                for sql in ["DROP TRIGGER IF EXISTS fail_at_commit", trigger] {
                    sqlx::query(sql).execute(&raw).await.unwrap();
                }
            }
        };
        sqlx::query("CREATE TABLE commit_guard (id TEXT PRIMARY KEY)")
            .execute(&raw)
            .await
            .unwrap();
        sqlx::query(
            "ALTER TABLE jobs ADD COLUMN doomed TEXT \
             REFERENCES commit_guard(id) DEFERRABLE INITIALLY DEFERRED",
        )
        .execute(&raw)
        .await
        .unwrap();
        fail_commits(
            "CREATE TRIGGER fail_at_commit AFTER UPDATE OF status ON jobs \
             BEGIN UPDATE jobs SET doomed = 'none' WHERE id = NEW.id; END",
        )
        .await;
        let claim = store.claim("A", Duration::from_secs(30)).await;
        assert!(claim.is_err(), "a claim that did not commit: {claim:?}");
        assert_eq!(store.job(&job.id).await.unwrap().status, JobStatus::Queued);
        sqlx::query("DROP TRIGGER fail_at_commit")
            .execute(&raw)
            .await
            .unwrap();
        claimed(&store, "A").await;
        fail_commits(
            "CREATE TRIGGER fail_at_commit AFTER UPDATE OF lease_expires_at ON jobs \
             BEGIN UPDATE jobs SET doomed = 'none' WHERE id = NEW.id; END",
        )
        .await;
        let beat = store
            .heartbeat(&job.id, "A", Duration::from_secs(30), None)
            .await;
        assert!(beat.is_err(), "a heartbeat that did not commit: {beat:?}");
    });
}

on_both_engines! {
    /// F13: a NaN or infinite number is refused before anything is written, naming the value;
    /// the job is still the worker's, so it can be failed with that cause.
    fn non_finite_numbers_are_refused_before_writing() {
        rt().block_on(async {
            let (store, up) = store_with_upload("nan", b"n").await;
            let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            claimed(&store, "A").await;
            let mut cert = certificate(&job.id);
            cert.portions[0].kl = f64::NAN;
            let e = store.succeed("A", &cert).await.unwrap_err();
            assert!(!e.is_transient());
            assert!(
                e.to_string().contains("portions[recursive 1].kl is NaN"),
                "{e}"
            );
            assert_eq!(store.certificates_of_job(&job.id).await.unwrap(), 0);
            assert!(
                store
                    .finish(&job.id, "A", JobStatus::Failed, Some(&e.to_string()))
                    .await
                    .unwrap()
            );
        });
    }
}

on_both_engines! {
    /// F15: a forward wall-clock step (NTP, a resumed VM) expires no lease: another worker still
    /// cannot claim the job, the holder's heartbeat still holds it; only a lease left without
    /// heartbeats for its length (on the monotonic clock) is taken over.
    fn a_wall_clock_step_expires_no_lease() {
        rt().block_on(async {
            let (store, up) = store_with_upload("clock", b"t").await;
            let job = created(store.insert_job(new_job(&up, None, "r1")).await.unwrap());
            let lease = Duration::from_millis(400);
            store.claim("A", lease).await.unwrap().unwrap();
            store.step_wall_clock(3_600_000);
            for _ in 0..4 {
                assert!(store.claim("B", lease).await.unwrap().is_none());
                assert_eq!(
                    store.heartbeat(&job.id, "A", lease, None).await.unwrap(),
                    Some(false)
                );
                tokio::time::sleep(Duration::from_millis(150)).await;
            }
            store.step_wall_clock(-7_200_000);
            let taken = claim_after_expiry(&store, "B", lease).await;
            assert_eq!((taken.id, taken.lease_losses), (job.id, 1));
        });
    }
}

on_both_engines! {
    /// Start-up of a second process on the same data directory takes over no job whose holder
    /// is alive (heartbeating), however long it has run.
    fn a_second_store_takes_no_live_lease() {
        rt().block_on(async {
            let (a, up) = store_with_upload("peer", b"p").await;
            let job = created(a.insert_job(new_job(&up, None, "r1")).await.unwrap());
            let lease = Duration::from_millis(300);
            a.claim("A", lease).await.unwrap().unwrap();
            let b = Store::open(a.data_dir(), engine_url().as_deref())
                .await
                .unwrap();
            for _ in 0..8 {
                assert!(b.claim("B", lease).await.unwrap().is_none());
                a.heartbeat(&job.id, "A", lease, None)
                    .await
                    .unwrap()
                    .unwrap();
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            assert_eq!(
                b.job(&job.id).await.unwrap().lease_owner.as_deref(),
                Some("A")
            );
        });
    }
}

on_both_engines! {
    /// Item 4: labels and settings over their caps are refused, naming the field.
    fn oversized_labels_and_settings_are_refused() {
        rt().block_on(async {
            let (store, up) = store_with_upload("caps", b"l").await;
            let mut big = new_job(&up, None, "r1");
            big.policy_id = Some("p".repeat(riskcert::store::MAX_LABEL_BYTES + 1));
            match store.insert_job(big).await {
                Err(e @ StoreError::TooLarge { .. }) => {
                    assert!(
                        e.to_string().starts_with("metadata.policy_id is 257 bytes"),
                        "{e}"
                    )
                }
                other => panic!("{other:?}"),
            }
            let mut big = new_job(&up, None, "r1");
            big.request.config = Some(serde_json::json!({"x": "y".repeat(70_000)}));
            assert!(matches!(
                store.insert_job(big).await,
                Err(StoreError::TooLarge { .. })
            ));
            assert_eq!(store.queue_depth().await.unwrap(), 0);
        });
    }
}

on_both_engines! {
    /// O7: the queue cap is decided in the insert's transaction: 12 concurrent submissions
    /// against `--max-queued 3` queue exactly 3.
    fn the_queue_cap_holds_under_concurrency() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(4)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let (store, up) = store_with_upload("maxq", b"q").await;
            store.set_max_queued(3);
            let tasks: Vec<_> = (0..12)
                .map(|i| {
                    let (store, up) = (store.clone(), up.clone());
                    tokio::spawn(
                        async move { store.insert_job(new_job(&up, None, &format!("r{i}"))).await },
                    )
                })
                .collect();
            let mut ok = 0;
            for t in tasks {
                match t.await.unwrap() {
                    Ok(_) => ok += 1,
                    Err(StoreError::QueueFull { max: 3, .. }) => {}
                    Err(e) => panic!("{e}"),
                }
            }
            assert_eq!(ok, 3);
            assert_eq!(store.queue_depth().await.unwrap(), 3);
        });
    }
}

on_both_engines! {
    /// Keyset pages: following `next` cursors visits every job exactly once, newest first, with
    /// and without a status filter.
    fn cursor_pages_visit_every_job_once() {
        rt().block_on(async {
            let (store, up) = store_with_upload("pages", b"g").await;
            let mut ids = Vec::new();
            for i in 0..23 {
                ids.push(
                    created(
                        store
                            .insert_job(new_job(&up, None, &format!("r{i}")))
                            .await
                            .unwrap(),
                    )
                    .id,
                );
            }
            ids.reverse();
            for status in [None, Some(JobStatus::Queued)] {
                let mut seen = Vec::new();
                let mut page = Page::first(10);
                loop {
                    let rows = store.jobs(status, page.clone()).await.unwrap();
                    seen.extend(rows.iter().map(|j| j.id.clone()));
                    let Some(last) = rows.last().filter(|_| rows.len() == 10) else {
                        break;
                    };
                    page.cursor = Some(riskcert::store::Cursor {
                        created_at: last.created_at,
                        id: last.id.clone(),
                    });
                    assert!(seen.len() <= 23);
                }
                assert_eq!(seen, ids);
            }
            // The old offset pages still work.
            let third = store
                .jobs(
                    None,
                    Page {
                        limit: 10,
                        offset: 20,
                        cursor: None,
                    },
                )
                .await
                .unwrap();
            assert_eq!(third.len(), 3);
        });
    }
}

on_both_engines! {
    /// `policies` groups the certificates by `policy_id`: exact counts, the sorted env_ids,
    /// the newest certificate (a tie in `created_at` goes to the larger id), the policy with
    /// the newest certificate first; certificates without a policy are left out.
    fn policies_group_the_certificates_by_policy() {
        rt().block_on(async {
            let (store, up) = store_with_upload("policies", b"p").await;
            let made = [
                ("c-1", Some("p-a"), Some("E1"), 1_000),
                ("c-2", Some("p-a"), Some("E2"), 3_000),
                ("c-3", Some("p-a"), Some("E1"), 3_000),
                ("c-4", Some("p-b"), Some("E1"), 2_000),
                ("c-5", None, Some("E1"), 5_000),
                ("c-6", Some("p-c"), None, 4_000),
                ("c-7", Some("p-a"), None, 500),
            ];
            for (i, (id, policy, env, at)) in made.into_iter().enumerate() {
                let job = created(
                    store
                        .insert_job(new_job(&up, None, &format!("r{i}")))
                        .await
                        .unwrap(),
                );
                assert_eq!(claimed(&store, "A").await.id, job.id);
                let mut cert = certificate(&job.id);
                cert.id = id.into();
                cert.policy_id = policy.map(String::from);
                cert.env_id = env.map(String::from);
                cert.created_at = at;
                cert.bound = at as f64;
                assert_eq!(store.succeed("A", &cert).await.unwrap(), Outcome::Succeeded);
            }
            let got: Vec<(String, i64, Vec<String>, String, f64)> = store
                .policies()
                .await
                .unwrap()
                .into_iter()
                .map(|p| {
                    (p.policy_id, p.certificates, p.env_ids, p.latest.id, p.latest.bound)
                })
                .collect();
            let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
            assert_eq!(
                got,
                vec![
                    ("p-c".into(), 1, s(&[]), "c-6".into(), 4_000.0),
                    ("p-a".into(), 4, s(&["E1", "E2"]), "c-3".into(), 3_000.0),
                    ("p-b".into(), 1, s(&["E1"]), "c-4".into(), 2_000.0),
                ]
            );
        });
    }
}

// Declared after `on_both_engines!` and the helpers, which it uses.
mod migrate;
mod schema;
mod uploads;

/// Two processes on one data directory never hold different order keys: a key deleted
/// while both run is replaced once, by whichever needs it first, and both then use the new
/// one (re-probe: the running processes kept the old key and a restarted one made a new,
/// so one upload got two orders, a free second try).
#[test]
fn processes_on_one_data_dir_share_the_order_key_after_it_is_deleted() {
    rt().block_on(async {
        let dir = crate::support::server::temp_dir("order-key-shared");
        let a = Store::open(&dir, None).await.unwrap();
        let b = Store::open(&dir, None).await.unwrap();
        let before = a.order_secret().unwrap();
        assert_eq!(b.order_secret().unwrap(), before);
        std::fs::remove_file(dir.join("order.key")).unwrap();
        let after = b.order_secret().unwrap();
        assert_ne!(after, before);
        assert_eq!(a.order_secret().unwrap(), after);
        a.close().await;
        b.close().await;
    });
}
