//! The outcome writer: a finished fit's terminal state (succeeded with its certificate,
//! failed with its cause, cancelled, or released back to the queue at shutdown), each written
//! with a compare-and-set on (job, lease owner) and transient errors retried while the lease
//! is held.

use std::time::Instant;

use super::retry::{Transient, retry_transient};
use super::{Event, FitOutcome, STOP_CANCEL, STOP_LEASE_LOST, STOP_SHUTDOWN, STOP_TIMEOUT, Shared};
use crate::certify::{Certificate, CertifyError};
use crate::store::{self, CertificateRecord, JobStatus, Outcome, PortionRow};

/// Writes a job's outcome as `owner` (retrying transient errors while the lease is held).
/// Each write returns whether it took effect (`false`: the lease is no longer ours).
pub(super) struct Finisher<'a> {
    pub(super) shared: &'a Shared,
    pub(super) id: &'a str,
    pub(super) owner: &'a str,
}

impl Finisher<'_> {
    /// The outcome of a fit that ended for `reason` (the `stop` flag's last value).
    pub(super) async fn outcome(
        &self,
        outcome: FitOutcome,
        reason: u8,
        seconds: f64,
        held_until: Instant,
    ) -> store::Result<bool> {
        let (shared, id) = (self.shared, self.id);
        match outcome {
            Err(join) => {
                tracing::error!(job = %id, error = %join, "the fit panicked");
                let why = "internal error while certifying (see the server log)";
                self.finish(JobStatus::Failed, why, seconds, held_until)
                    .await
            }
            Ok(_) if reason == STOP_LEASE_LOST => {
                tracing::warn!(job = %id, "result discarded: the lease belongs to another worker");
                Ok(false)
            }
            // The machine, not the job: handed back to the queue like a graceful release
            // (a release counts towards no give-up), and the worker waits before its next
            // claim.
            Ok(Err(CertifyError::Unavailable(why))) => {
                tracing::warn!(job = %id, error = %why, "the machine lacks a resource for this run; the job is queued again (not counted as a failure)");
                self.release(held_until).await
            }
            Ok(Err(CertifyError::Cancelled)) if reason == STOP_SHUTDOWN => {
                let r = self.release(held_until).await;
                if matches!(r, Ok(true)) {
                    tracing::info!(job = %id, "lease released at shutdown; the job is queued again (not counted as a crash)");
                }
                r
            }
            Ok(Err(CertifyError::Cancelled)) if reason == STOP_TIMEOUT => {
                shared.metrics.lifecycle.add(Event::TimedOut, 1);
                let limit = shared.config.job_timeout.unwrap_or_default();
                let why = format!(
                    "the run exceeded --job-timeout {} and was stopped after {seconds:.0} s; raise --job-timeout or ask for less work (train.epochs, mc_draws, model.hidden)",
                    humantime::format_duration(limit)
                );
                self.finish(JobStatus::Failed, &why, seconds, held_until)
                    .await
            }
            // Cancelled by request (also when the cancel was accepted while the last steps
            // ran: the result is discarded).
            Ok(Ok(_)) if reason == STOP_CANCEL => self.cancelled(seconds, held_until).await,
            Ok(Err(CertifyError::Cancelled)) => self.cancelled(seconds, held_until).await,
            Ok(Err(e)) => {
                self.finish(JobStatus::Failed, &e.to_string(), seconds, held_until)
                    .await
            }
            Ok(Ok(cert)) => self.succeed(*cert, seconds, held_until).await,
        }
    }

    /// Hands the job back to the queue (a release, which counts towards no give-up),
    /// counted in the metrics when this worker still held it.
    async fn release(&self, held_until: Instant) -> store::Result<bool> {
        let (shared, id) = (self.shared, self.id);
        let r = with_retry(shared, id, held_until, || {
            shared.store.release(id, self.owner)
        })
        .await;
        if matches!(r, Ok(true)) {
            shared.metrics.lifecycle.add(Event::Released, 1);
        }
        r
    }

    /// Ends the job as cancelled by request.
    async fn cancelled(&self, seconds: f64, held_until: Instant) -> store::Result<bool> {
        let why = "cancelled by request";
        self.finish(JobStatus::Cancelled, why, seconds, held_until)
            .await
    }

    /// Stores the certificate; a write that fails for good fails the job with the cause.
    async fn succeed(
        &self,
        cert: Certificate,
        seconds: f64,
        held_until: Instant,
    ) -> store::Result<bool> {
        let (shared, id) = (self.shared, self.id);
        let rec = match record(id, cert) {
            Ok(rec) => rec,
            Err(e) => {
                tracing::error!(job = %id, error = %e, "cannot serialize the certificate");
                let why = "internal error while storing the certificate (see the server log)";
                return self
                    .finish(JobStatus::Failed, why, seconds, held_until)
                    .await;
            }
        };
        let r = with_retry(shared, id, held_until, || {
            shared.store.succeed(self.owner, &rec)
        })
        .await;
        match r {
            Ok(Outcome::Succeeded) => {
                shared.metrics.job_finished("succeeded", seconds);
                tracing::info!(job = %id, certificate = %rec.id, bound = rec.bound, seconds, "job succeeded");
                Ok(true)
            }
            Ok(Outcome::Cancelled) => {
                shared.metrics.job_finished("cancelled", seconds);
                tracing::info!(job = %id, seconds, "job finished as cancelled: its cancel was accepted before the result was stored");
                Ok(true)
            }
            Ok(Outcome::LeaseLost) => Ok(false),
            // A full disk (the database's or the data directory's) is no fault of the job:
            // the error goes up, the lease expires and the job is run again once space is
            // freed, as for a claim or heartbeat the database could not record.
            Err(e) if !e.is_transient() && !e.is_storage_full() => {
                // Deterministic (a constraint, a non-finite number): running it again would
                // fail again, so fail it with the cause; a database's own message (its files,
                // its source lines) stays in the log.
                shared.metrics.lifecycle.add(Event::WriteFailed, 1);
                tracing::error!(job = %id, error = %e, "cannot store the certificate; failing the job");
                let why = match e {
                    store::StoreError::Database(_) | store::StoreError::Migrate(_) => {
                        "the certificate could not be stored: the database refused it (see the server log)".to_string()
                    }
                    e => format!("the certificate could not be stored: {e}"),
                };
                self.finish(JobStatus::Failed, &why, seconds, held_until)
                    .await
            }
            Err(e) => Err(e),
        }
    }

    /// Ends the job with `status` and `error` (its cause, shown to the submitter).
    pub(super) async fn finish(
        &self,
        status: JobStatus,
        error: &str,
        seconds: f64,
        held_until: Instant,
    ) -> store::Result<bool> {
        let (shared, id) = (self.shared, self.id);
        let r = with_retry(shared, id, held_until, || {
            shared.store.finish(id, self.owner, status, Some(error))
        })
        .await;
        if matches!(r, Ok(true)) {
            shared.metrics.job_finished(status.as_str(), seconds);
            tracing::info!(job = %id, status = %status, error, seconds, "job finished");
        }
        r
    }
}

/// Run `op` again after each transient error, waiting 50 ms, 100 ms, … (at most 2 s) while
/// the next try still starts before `held_until` (past it the lease may belong to another
/// worker, whose compare-and-set makes any late write a no-op anyway).
async fn with_retry<T, E, F, Fut>(
    shared: &Shared,
    id: &str,
    held_until: Instant,
    op: F,
) -> Result<T, E>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, E>>,
    E: Transient + std::fmt::Display,
{
    retry_transient(held_until, op, |e: &E| {
        shared.metrics.lifecycle.add(Event::WriteRetried, 1);
        tracing::warn!(job = %id, error = %e, "transient error writing the outcome; retrying");
    })
    .await
}

/// The PAC-Bayes chains a certificate reports statement by statement, each once, by name
/// (`recursive`, `nr-i`, `nr-ni`): every candidate chain of a selection (the chosen one or
/// not), and the headline's chain when it was not selected among candidates. The fixed
/// predictors (`holdout`, `constant`) make one test-set statement and have no portions.
fn fitted_chains(
    cert: &Certificate,
) -> impl Iterator<Item = (String, &[crate::certify::value::PortionReport])> {
    let vr = &cert.value_risk;
    let headline = vr.method.to_string();
    let candidates = vr
        .candidates
        .iter()
        .filter(|c| !c.portions.is_empty())
        .map(|c| (c.method.to_string(), c.portions.as_slice()));
    let unselected = !vr.portions.is_empty() && !vr.candidates.iter().any(|c| c.method == headline);
    let headline = unselected.then_some((headline, vr.portions.as_slice()));
    candidates.chain(headline)
}

/// The stored form of a finished certificate: ids set, per-portion rows extracted, and one
/// `created_at` for the document and its row (the time it is stored), so that the listing
/// and the document agree (dashboard probe: they differed by 1–7 ms for half of them).
fn record(job_id: &str, mut cert: Certificate) -> Result<CertificateRecord, serde_json::Error> {
    let id = store::new_id();
    cert.id = Some(id.clone());
    cert.job_id = Some(job_id.to_string());
    let created_at = store::now_ms();
    cert.created_at = store::rfc3339(created_at);
    let meta = |k: &str| store::metadata_label(&cert.input.metadata, k);
    let method = cert.value_risk.method.to_string();
    let portions = fitted_chains(&cert)
        .flat_map(|(chain, portions)| {
            portions.iter().map(move |p| PortionRow {
                chain: chain.clone(),
                index: p.index as i64,
                episodes: [p.episodes[0] as i64, p.episodes[1] as i64],
                n_train: p.n_train as i64,
                n_bound: p.n_bound as i64,
                kl: p.kl,
                epsilon: p.epsilon,
                e_t: p.e_t,
                b_t: p.b_t,
                train_loss: Some(p.train_loss).filter(|v| v.is_finite()),
                seconds: Some(p.seconds),
            })
        })
        .collect();
    Ok(CertificateRecord {
        id,
        job_id: job_id.to_string(),
        created_at,
        policy_id: meta("policy_id"),
        env_id: meta("env_id"),
        method,
        bound: cert.value_risk.bound,
        bound_raw: cert.value_risk.bound_raw,
        body: serde_json::to_string(&cert)?,
        portions,
    })
}
