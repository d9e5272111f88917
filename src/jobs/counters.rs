//! Counters of the job life cycle in this process (lease losses, takeovers, graceful
//! releases, outcome-write retries and failures, timeouts, retries and upload deletions),
//! rendered into `/metrics` beside the HTTP metrics.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

/// One life-cycle event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A run found its lease taken over (it stops, its result is discarded).
    LeaseLost,
    /// A run was handed back to the queue at a graceful shutdown.
    Released,
    /// A transient error writing an outcome, retried.
    WriteRetried,
    /// An outcome write that failed for good.
    WriteFailed,
    /// A run stopped by `--job-timeout`.
    TimedOut,
    /// A job queued by `POST /jobs/{id}/retry`.
    Retried,
    /// A job's upload given up (`DELETE /jobs/{id}` or retention).
    UploadDeleted,
    /// A job claimed from a run whose lease had expired without an outcome.
    TakenOver,
}

const EVENTS: [(Event, &str, &str); 8] = [
    (
        Event::LeaseLost,
        "riskcert_lease_losses_total",
        "Runs in this process that found their lease taken over by another worker (a run \
         whose process died counts only in its job's lease_losses).",
    ),
    (
        Event::Released,
        "riskcert_lease_releases_total",
        "Runs handed back to the queue at a graceful shutdown.",
    ),
    (
        Event::WriteRetried,
        "riskcert_outcome_write_retries_total",
        "Transient errors writing a job's outcome, retried.",
    ),
    (
        Event::WriteFailed,
        "riskcert_outcome_write_failures_total",
        "Job outcomes that could not be written.",
    ),
    (
        Event::TimedOut,
        "riskcert_job_timeouts_total",
        "Runs stopped by --job-timeout.",
    ),
    (
        Event::Retried,
        "riskcert_jobs_retried_total",
        "Jobs queued by POST /jobs/{id}/retry.",
    ),
    (
        Event::TakenOver,
        "riskcert_jobs_taken_over_total",
        "Jobs this process claimed from a run whose lease had expired without an outcome (its \
         holder died, stalled or lost the database); each is one of the job's lease_losses.",
    ),
    (
        Event::UploadDeleted,
        "riskcert_uploads_deleted_total",
        "Job uploads deleted (DELETE /jobs/{id} or retention).",
    ),
];

/// The counters (all start at zero).
#[derive(Debug, Default)]
pub struct LifecycleCounters {
    counts: [AtomicU64; EVENTS.len()],
}

impl LifecycleCounters {
    /// Count `n` events.
    pub fn add(&self, event: Event, n: u64) {
        if let Some(i) = EVENTS.iter().position(|e| e.0 == event) {
            self.counts[i].fetch_add(n, Ordering::Relaxed);
        }
    }

    /// How many `event`s so far.
    pub fn get(&self, event: Event) -> u64 {
        EVENTS
            .iter()
            .position(|e| e.0 == event)
            .map_or(0, |i| self.counts[i].load(Ordering::Relaxed))
    }

    /// Append the Prometheus text of every counter.
    pub fn render(&self, out: &mut String) {
        for (i, (_, name, help)) in EVENTS.iter().enumerate() {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter");
            let _ = writeln!(out, "{name} {}", self.counts[i].load(Ordering::Relaxed));
        }
    }
}
