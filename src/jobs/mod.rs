//! The worker pool: claims queued jobs under leases, runs each certification on a blocking
//! thread (never on the async executor) under a semaphore that caps concurrent fits,
//! heartbeats the lease with the latest progress, and writes exactly one terminal state.
//!
//! Life of a claimed job:
//! 1. `claim` (atomic: queued, or running with an expired lease) → `running`, lease `lease`;
//! 2. the fit runs in `spawn_blocking`; its progress callback (between minibatches) checks a
//!    stop flag: a user's cancel, a server shutdown, or a lost lease;
//! 3. a heartbeat task extends the lease every `heartbeat` and stores the progress; it reads
//!    the database's `cancel_requested`, so a cancel reaching another process also stops it;
//! 4. the outcome is written with a compare-and-set on (job, lease owner): `succeeded` with
//!    its certificate in one transaction, `failed`, `cancelled`, or — on shutdown —
//!    released back to `queued` for the next process (a release never counts as a crash);
//!    transient write errors are retried with backoff while the lease is still held, and a
//!    non-transient one fails the job with its cause;
//! 5. a run longer than `job_timeout` is stopped and failed.
//!
//! A job is given up after `max_attempts` runs that ended without an outcome (lease
//! expiries: the process died, e.g. killed for memory), never because of graceful releases,
//! nor for a lease that expired while the store failed (`outage`).

mod counters;
pub mod incumbent;
mod outage;
mod outcome;
mod retry;

pub use counters::{Event, LifecycleCounters};
pub use retry::{Transient, retry_transient};

use outcome::Finisher;

use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tokio::sync::{Notify, Semaphore, watch};
use tokio::task::JoinHandle;

use crate::certify::config::ConfigSources;
use crate::certify::{self, Certificate, CertifyError, Control, Inputs, Progress};
use crate::ingest;
use crate::metrics::Metrics;
use crate::rollout::RolloutSet;
use crate::store::{self, Claim, Job, JobStatus, Store};

/// Settings of the pool.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    /// Async workers claiming jobs.
    pub workers: usize,
    /// Fits running at once (blocking threads), ≤ `workers` useful.
    pub concurrent_fits: usize,
    /// Threads of each fit's own pool (≥ 1); certificates are the same at any value.
    pub threads_per_fit: usize,
    /// How long a claim lasts without a heartbeat.
    pub lease: Duration,
    /// How often the lease is extended and progress stored (well under `lease`).
    pub heartbeat: Duration,
    /// How often an idle worker looks for work when nobody notifies it.
    pub poll: Duration,
    /// Prefix of the lease owners (`<prefix>/w<n>`): unique per process.
    pub owner_prefix: String,
    /// Runs ending without an outcome (its process died each time, e.g. killed for memory,
    /// so its lease expired) after which a job is failed instead of run again. Graceful
    /// releases do not count.
    pub max_attempts: i64,
    /// Longest wall-clock time of one run; a run still going is stopped and failed.
    pub job_timeout: Option<Duration>,
}

impl PoolConfig {
    /// Defaults for `workers` workers and fits: lease 30 s, heartbeat 1 s, poll 1 s, and
    /// ⌊cores / concurrent_fits⌋ (at least 1) threads per fit, so that the fits running at
    /// once use no more threads than there are cores.
    pub fn new(workers: usize, concurrent_fits: usize, lease: Duration) -> PoolConfig {
        PoolConfig {
            workers,
            concurrent_fits,
            threads_per_fit: (certify::available_threads() / concurrent_fits.max(1)).max(1),
            lease,
            heartbeat: (lease / 3).min(Duration::from_secs(1)),
            poll: Duration::from_secs(1),
            owner_prefix: format!("{}-{}", std::process::id(), store::new_id()),
            max_attempts: 5,
            job_timeout: None,
        }
    }
}

/// Why a running fit should stop.
const GO: u8 = 0;
const STOP_CANCEL: u8 = 1;
const STOP_SHUTDOWN: u8 = 2;
const STOP_LEASE_LOST: u8 = 3;
const STOP_TIMEOUT: u8 = 4;

/// The running worker pool.
#[derive(Debug)]
pub struct Pool {
    shared: Arc<Shared>,
    shutdown: watch::Sender<bool>,
    workers: Vec<JoinHandle<()>>,
}

#[derive(Debug)]
struct Shared {
    store: Store,
    config: PoolConfig,
    metrics: Arc<Metrics>,
    fits: Arc<Semaphore>,
    wake: Notify,
    /// Stop flags of the fits running in this process, by job id.
    running: Mutex<HashMap<String, Arc<AtomicU8>>>,
    /// The last store outage this process saw.
    outages: outage::Outages,
}

/// A cheap handle for the API: wake workers, cancel a local fit at once.
#[derive(Debug, Clone)]
pub struct PoolHandle {
    shared: Arc<Shared>,
}

impl PoolHandle {
    /// A job was queued: wake an idle worker now instead of at its next poll.
    pub fn notify(&self) {
        self.shared.wake.notify_one();
    }

    /// Stop the fit of `job_id` at its next check if it runs in this process (the
    /// database flag, set by the caller, reaches other processes through heartbeats).
    pub fn cancel_local(&self, job_id: &str) {
        if let Ok(running) = self.shared.running.lock()
            && let Some(flag) = running.get(job_id)
        {
            let _ = flag.compare_exchange(GO, STOP_CANCEL, Ordering::SeqCst, Ordering::SeqCst);
        }
    }

    /// Fits running in this process now.
    pub fn running(&self) -> usize {
        self.shared.running.lock().map_or(0, |r| r.len())
    }
}

impl Pool {
    /// Start `config.workers` workers on the current tokio runtime (0: none, for an API-only
    /// process).
    pub fn start(store: Store, config: PoolConfig, metrics: Arc<Metrics>) -> Pool {
        let (shutdown, rx) = watch::channel(false);
        let shared = Arc::new(Shared {
            store,
            fits: Arc::new(Semaphore::new(config.concurrent_fits.max(1))),
            config,
            metrics,
            wake: Notify::new(),
            running: Mutex::new(HashMap::new()),
            outages: outage::Outages::default(),
        });
        let workers = (0..shared.config.workers)
            .map(|n| {
                let shared = shared.clone();
                let owner = format!("{}/w{n}", shared.config.owner_prefix);
                tokio::spawn(worker(shared, owner, rx.clone()))
            })
            .collect();
        Pool {
            shared,
            shutdown,
            workers,
        }
    }

    /// A handle for the API.
    pub fn handle(&self) -> PoolHandle {
        PoolHandle {
            shared: self.shared.clone(),
        }
    }

    /// Stop: no new claims; running fits stop at their next check and their jobs go back to
    /// `queued` (leases released); returns when every worker has written its outcome.
    pub async fn shutdown(self) {
        let _ = self.shutdown.send(true);
        if let Ok(running) = self.shared.running.lock() {
            for flag in running.values() {
                let _ =
                    flag.compare_exchange(GO, STOP_SHUTDOWN, Ordering::SeqCst, Ordering::SeqCst);
            }
        }
        for w in self.workers {
            if let Err(e) = w.await {
                tracing::error!(error = %e, "worker task ended abnormally");
            }
        }
    }
}

/// The longest wait between claims that fail (the database unreachable, its disk full).
const MAX_CLAIM_BACKOFF: Duration = Duration::from_secs(30);

async fn worker(shared: Arc<Shared>, owner: String, mut shutdown: watch::Receiver<bool>) {
    // Consecutive failed claims: the wait after each doubles from `poll` to at most
    // `MAX_CLAIM_BACKOFF`, so an outage costs a log line every half minute, not every poll.
    let mut failed_claims: u32 = 0;
    // Consecutive runs handed back because the machine lacked a resource (no file
    // descriptor left): the wait before the next claim doubles likewise.
    let mut short_runs: u32 = 0;
    loop {
        if *shutdown.borrow() {
            return;
        }
        let permit = tokio::select! {
            p = shared.fits.clone().acquire_owned() => match p { Ok(p) => p, Err(_) => return },
            _ = shutdown.changed() => return,
        };
        // A lease that expired while this process saw the store fail is not held against
        // its job: the run it took over may have ended for want of the store.
        let window = outage::window(shared.config.lease, MAX_CLAIM_BACKOFF);
        // At most `max_attempts` such runs per job go uncounted: a job that kills its worker
        // is still given up on while outages come and go.
        let forgive = match shared.outages.seen_within(window) {
            true => shared.config.max_attempts,
            false => 0,
        };
        let claim = (shared.store)
            .claim_job(&owner, shared.config.lease, forgive)
            .await;
        match &claim {
            Ok(_) => failed_claims = 0,
            Err(e) => shared.outages.note(e),
        }
        match claim {
            Ok(Some(Claim { job, taken_over })) => {
                if taken_over {
                    shared.metrics.lifecycle.add(Event::TakenOver, 1);
                }
                let short = run(&shared, &owner, job, &shutdown).await;
                drop(permit);
                short_runs = if short {
                    short_runs.saturating_add(1)
                } else {
                    0
                };
                if short {
                    let wait = shared
                        .config
                        .poll
                        .saturating_mul(1 << short_runs.min(16))
                        .min(MAX_CLAIM_BACKOFF);
                    tokio::select! {
                        _ = tokio::time::sleep(wait) => {}
                        _ = shutdown.changed() => return,
                    }
                }
            }
            Ok(None) => {
                drop(permit);
                tokio::select! {
                    _ = shared.wake.notified() => {}
                    _ = shared.store.job_queued() => {}
                    _ = tokio::time::sleep(shared.config.poll) => {}
                    _ = shutdown.changed() => return,
                }
            }
            Err(e) => {
                drop(permit);
                let wait = shared
                    .config
                    .poll
                    .saturating_mul(1 << failed_claims.min(16))
                    .min(MAX_CLAIM_BACKOFF);
                failed_claims = failed_claims.saturating_add(1);
                tracing::error!(error = %e, retry_in = ?wait, "cannot claim a job; retrying");
                tokio::select! {
                    _ = tokio::time::sleep(wait) => {}
                    _ = shutdown.changed() => return,
                }
            }
        }
    }
}

/// Run one claimed job to its outcome: give up on a job past its attempts, else fit it
/// while [`supervise`] keeps its lease, then write what came of it ([`Finisher::outcome`]).
/// True when the run was handed back because the machine lacked a resource
/// ([`CertifyError::Unavailable`]), so that the worker waits before its next claim.
async fn run(
    shared: &Arc<Shared>,
    owner: &str,
    job: Job,
    shutdown: &watch::Receiver<bool>,
) -> bool {
    let started = Instant::now();
    let id = job.id.clone();
    let to = Finisher {
        shared,
        id: &id,
        owner,
    };
    if job.lease_losses >= shared.config.max_attempts {
        let why = format!(
            "gave up after {} runs that ended without an outcome: each time its lease expired (the server process running it died, e.g. killed for memory, or stalled); {} graceful release(s) at shutdown and the runs cut short by a store outage were not counted; see the server log",
            job.lease_losses, job.releases
        );
        let held_until = started + shared.config.lease;
        if let Err(e) = to.finish(JobStatus::Failed, &why, 0.0, held_until).await {
            tracing::error!(job = %id, error = %e, "cannot fail a job past its attempts");
        }
        return false;
    }
    tracing::info!(job = %id, attempt = job.attempts, lease_losses = job.lease_losses, releases = job.releases, owner, "job started");
    let stop = Arc::new(AtomicU8::new(if *shutdown.borrow() {
        STOP_SHUTDOWN
    } else {
        GO
    }));
    if let Ok(mut r) = shared.running.lock() {
        r.insert(id.clone(), stop.clone());
    }
    let progress: Arc<Mutex<Option<Value>>> = Arc::new(Mutex::new(None));
    let fit = spawn_fit(shared, &job, started, &stop, &progress).await;
    let (outcome, held_until) = supervise(&to, fit, &stop, &progress, shutdown, started).await;
    if let Ok(mut r) = shared.running.lock() {
        r.remove(&id);
    }
    let seconds = started.elapsed().as_secs_f64();
    let reason = stop.load(Ordering::SeqCst);
    let short = matches!(outcome, Ok(Err(CertifyError::Unavailable(_))));
    match to.outcome(outcome, reason, seconds, held_until).await {
        Ok(true) => {}
        Ok(false) => tracing::warn!(job = %id, owner, "outcome not written: lease no longer held"),
        Err(e) => {
            shared.outages.note(&e);
            shared.metrics.lifecycle.add(Event::WriteFailed, 1);
            tracing::error!(job = %id, error = %e, "cannot write the job's outcome; its lease will expire and another worker will run it")
        }
    }
    short
}

/// A fit on the blocking pool: its certificate or the reason it has none.
type FitTask = JoinHandle<Result<Box<Certificate>, CertifyError>>;

/// What a fit's blocking task returns: the certificate, the reason it has none, or its panic.
type FitOutcome = Result<Result<Box<Certificate>, CertifyError>, tokio::task::JoinError>;

/// Resolves the job's incumbent (again at run time: retention may have deleted its upload
/// since submission), then starts the fit on the blocking pool with the configured threads.
async fn spawn_fit(
    shared: &Arc<Shared>,
    job: &Job,
    started: Instant,
    stop: &Arc<AtomicU8>,
    progress: &Arc<Mutex<Option<Value>>>,
) -> FitTask {
    let id = &job.id;
    let incumbent = match job.request.incumbent.as_deref() {
        Some(cid) => retry_transient(
            started + shared.config.lease,
            || incumbent::resolve(&shared.store, cid),
            |e| tracing::warn!(job = %id, error = %e, "transient error reading the incumbent; retrying"),
        )
        .await
        .map(Some)
        .map_err(|e| CertifyError::Data(e.to_string())),
        None => Ok(None),
    };
    let store = shared.store.clone();
    let job = job.clone();
    let (stop, progress) = (stop.clone(), progress.clone());
    let threads = shared.config.threads_per_fit;
    tokio::task::spawn_blocking(move || {
        let incumbent = incumbent?;
        certify::with_threads(threads, || {
            certify_job(&store, &job, incumbent.as_ref(), &stop, &progress)
        })
        .map_err(|e| CertifyError::Data(format!("fit threads: {e}")))?
    })
}

/// Waits for `fit` while keeping its lease: a heartbeat every `heartbeat` (carrying the
/// latest progress; a cancel it brings back, or a lost lease, sets `stop`), the job timeout
/// and the pool's shutdown (each sets `stop` once). Returns the fit's outcome and the
/// instant until which the lease is held (extended by each successful heartbeat).
async fn supervise(
    job: &Finisher<'_>,
    fit: FitTask,
    stop: &AtomicU8,
    progress: &Mutex<Option<Value>>,
    shutdown: &watch::Receiver<bool>,
    started: Instant,
) -> (FitOutcome, Instant) {
    let (shared, id, owner) = (job.shared, job.id, job.owner);
    tokio::pin!(fit);
    let mut beat = tokio::time::interval(shared.config.heartbeat);
    beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut shutdown = shutdown.clone();
    let mut held_until = started + shared.config.lease;
    let deadline = shared
        .config
        .job_timeout
        .map(|t| tokio::time::Instant::from_std(started + t));
    let raise = |reason: u8| {
        let _ = stop.compare_exchange(GO, reason, Ordering::SeqCst, Ordering::SeqCst);
    };
    let outcome = loop {
        tokio::select! {
            out = &mut fit => break out,
            _ = beat.tick() => {
                let p = progress.lock().ok().and_then(|mut p| p.take());
                let sent = Instant::now();
                match shared.store.heartbeat(id, owner, shared.config.lease, p.as_ref()).await {
                    Ok(Some(cancel)) => {
                        held_until = sent + shared.config.lease;
                        if cancel {
                            raise(STOP_CANCEL);
                        }
                    }
                    // Counted and logged once per run: the heartbeats go on until the fit
                    // stops, and each finds the lease gone again.
                    Ok(None) => {
                        if stop.swap(STOP_LEASE_LOST, Ordering::SeqCst) != STOP_LEASE_LOST {
                            tracing::warn!(job = %id, owner, "lease lost (expired and re-claimed); stopping this run");
                            shared.metrics.lifecycle.add(Event::LeaseLost, 1);
                        }
                    }
                    Err(e) => {
                        shared.outages.note(&e);
                        tracing::error!(job = %id, error = %e, "heartbeat failed");
                    }
                }
            }
            _ = sleep_until(deadline), if stop.load(Ordering::SeqCst) == GO => raise(STOP_TIMEOUT),
            _ = shutdown.changed() => raise(STOP_SHUTDOWN),
        }
    };
    (outcome, held_until)
}

/// Resolve at `deadline`, or never without one.
async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

/// Read the job's uploads and certify them (on a blocking thread); with an incumbent, add
/// the comparison with its rollouts (checked before anything is fitted) and its id; without
/// one, the run owns the validation set (`certify::certify_validation`) and the test upload
/// is read beside the fits (`certify::certify_reading_test`).
fn certify_job(
    store: &Store,
    job: &Job,
    incumbent: Option<&incumbent::IncumbentUpload>,
    stop: &AtomicU8,
    progress: &Mutex<Option<Value>>,
) -> Result<Box<Certificate>, CertifyError> {
    let parse_started = Instant::now();
    let read = |sha: &str, what: &str| {
        stored_upload(
            &store.upload_path(sha),
            sha,
            &format!("stored {what} upload"),
        )
    };
    let validation = read(&job.validation.sha256, "validation")?;
    let sources = ConfigSources {
        file: job.request.config.clone(),
        sets: job.request.sets.clone(),
        order_secret: Some(store.order_secret().map_err(|e| {
            tracing::error!(error = %e, "cannot read the order key");
            CertifyError::Unavailable(
                "the order key cannot be read for now (see the server log)".into(),
            )
        })?),
    };
    let mut last_report = Instant::now() - Duration::from_secs(1);
    let mut board = ProgressBoard::default();
    let mut on_progress = |p: &Progress| {
        board.record(p);
        if last_report.elapsed() >= Duration::from_millis(200) {
            last_report = Instant::now();
            if let Ok(mut slot) = progress.lock() {
                *slot = board.json();
            }
        }
        if stop.load(Ordering::Relaxed) == GO {
            Control::Continue
        } else {
            Control::Cancel
        }
    };
    let Some(inc) = incumbent else {
        // With no comparison to check first, the run owns the validation set (and drops its
        // step columns once the network's inputs are built), and a test set is read beside
        // the fits.
        let parse_seconds = parse_started.elapsed().as_secs_f64();
        let cert = match job.test_sha256.as_deref() {
            None => {
                certify::certify_validation(validation, parse_seconds, &sources, &mut on_progress)
            }
            Some(sha) => certify::certify_reading_test(
                validation,
                parse_seconds,
                || read(sha, "test"),
                &sources,
                &mut on_progress,
            ),
        }?;
        return Ok(Box::new(cert));
    };
    let test = job
        .test_sha256
        .as_deref()
        .map(|sha| read(sha, "test"))
        .transpose()?;
    let what = format!("the incumbent certificate {}'s upload", inc.certificate_id);
    let rollouts = stored_upload(&inc.path, &inc.sha256, &what)?;
    let comparison =
        certify::comparison::compare_submission(&validation, test.as_ref(), &sources, &rollouts)?;
    let inputs = Inputs {
        validation: &validation,
        test: test.as_ref(),
        parse_seconds: parse_started.elapsed().as_secs_f64(),
    };
    let mut cert = certify::certify_with_progress(inputs, &sources, &mut on_progress)?;
    cert.comparison = Some(comparison);
    cert.incumbent_id = Some(inc.certificate_id.clone());
    Ok(Box::new(cert))
}

/// The rollouts of `what`, stored at `path` under the name `sha` (the SHA-256 of its bytes
/// when it was accepted, which the job records), if its bytes still hash to that name. An
/// upload changed on disk since (a bit flip, an edit, a cut) is refused as such, not
/// certified as the job's, nor blamed on its sender: where it no longer parses, its hash
/// says whether the bytes are still those that were accepted.
fn stored_upload(
    path: &std::path::Path,
    sha: &str,
    what: &str,
) -> Result<RolloutSet, CertifyError> {
    ingest::stored(path, sha, ingest::read_path).map_err(|e| match e {
        ingest::IngestError::Changed { now } => CertifyError::Data(format!(
            "{what} {sha} has changed on disk since it was accepted (its bytes now hash to \
             {now}): sending the same bytes again, in any job, replaces it"
        )),
        ingest::IngestError::Io { source, .. } if store::out_of_descriptors(&source) => {
            CertifyError::Unavailable(format!("{what} {sha} cannot be opened for now: {source}"))
        }
        // Said without the file's path (the job's error reaches clients, and a worker's data
        // directory is not the API's to redact: deploy probe); the log has it.
        ingest::IngestError::Io { path, source } => {
            tracing::error!(path = %path.display(), error = %source, "cannot read a stored upload");
            let hint = match source.kind() {
                std::io::ErrorKind::NotFound => {
                    " (is this worker's --data-dir the API processes' one, on a shared volume?)"
                }
                _ => "",
            };
            CertifyError::Data(format!("{what} {sha} cannot be read: {source}{hint}"))
        }
        e => CertifyError::Data(format!("{what} {sha}: {e}")),
    })
}

/// The latest progress of each chain of a run. Chains are fitted at once, so the last report
/// alone would jump between them (`recursive 5/6`, `nr-i 2/2`, `recursive 5/6`); the job's
/// `progress` is the chain with the most stages (the longest; ties by name), which only
/// moves forward, with every chain's `stage` of `stages` under `chains`.
#[derive(Debug, Default)]
struct ProgressBoard(std::collections::BTreeMap<&'static str, Progress>);

impl ProgressBoard {
    fn record(&mut self, p: &Progress) {
        self.0.insert(p.chain, p.clone());
    }

    fn json(&self) -> Option<Value> {
        let lead = self.0.values().max_by_key(|p| p.stages)?;
        let mut v = progress_json(lead);
        let chains: serde_json::Map<String, Value> = self
            .0
            .values()
            .map(|p| {
                (
                    p.chain.to_string(),
                    json!({"stage": p.stage, "stages": p.stages}),
                )
            })
            .collect();
        v["chains"] = Value::Object(chains);
        Some(v)
    }
}

/// The progress JSON of one chain, as shown in `GET /jobs/{id}`.
pub fn progress_json(p: &Progress) -> Value {
    json!({
        "chain": p.chain,
        "stage": p.stage,
        "stages": p.stages,
        "epoch": p.epoch,
        "batch": p.batch,
        "batches": p.batches,
        "loss": if p.loss.is_finite() { json!(p.loss) } else { Value::Null },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(chain: &'static str, stage: usize, stages: usize) -> Progress {
        Progress {
            chain,
            stage,
            stages,
            epoch: 1,
            batch: 1,
            batches: 2,
            loss: 0.5,
        }
    }

    /// Reports from chains fitted at once do not make the job's progress jump back: it
    /// follows the chain with the most stages, and lists every chain's stage.
    #[test]
    fn progress_follows_the_longest_chain() {
        let mut board = ProgressBoard::default();
        assert_eq!(board.json(), None);
        board.record(&at("nr-i", 1, 2));
        assert_eq!(board.json().unwrap()["chain"], "nr-i");
        let mut shown = Vec::new();
        for p in [
            at("recursive", 5, 6),
            at("nr-i", 2, 2),
            at("recursive", 6, 6),
        ] {
            board.record(&p);
            let v = board.json().unwrap();
            shown.push((v["chain"].clone(), v["stage"].clone()));
        }
        assert_eq!(
            shown,
            [
                (json!("recursive"), json!(5)),
                (json!("recursive"), json!(5)),
                (json!("recursive"), json!(6))
            ]
        );
        let v = board.json().unwrap();
        assert_eq!(v["chains"]["nr-i"], json!({"stage": 2, "stages": 2}));
        assert_eq!(v["chains"]["recursive"], json!({"stage": 6, "stages": 6}));
    }
}
