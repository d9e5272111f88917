//! When this process last met a store failure that is no job's doing (the database
//! unreachable or busy, its disk full, the data directory unwritable), so that a lease that
//! expired during it is not held against the job.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::store::StoreError;

/// The last store outage this process saw.
#[derive(Debug, Default)]
pub(super) struct Outages {
    last: Mutex<Option<Instant>>,
}

impl Outages {
    /// Note `e` if it is an outage: transient (busy, a broken connection, no connection in
    /// time), a full disk or database, or an unwritable data directory. A failure of one
    /// job's own (a certificate that cannot be stored, a corrupt row) is not one: a job
    /// that makes every run end without an outcome must still be given up on.
    pub(super) fn note(&self, e: &StoreError) {
        if is_outage(e)
            && let Ok(mut last) = self.last.lock()
        {
            *last = Some(Instant::now());
        }
    }

    /// Whether an outage was seen in the last `within`.
    pub(super) fn seen_within(&self, within: Duration) -> bool {
        self.last
            .lock()
            .ok()
            .and_then(|last| *last)
            .is_some_and(|t| t.elapsed() <= within)
    }
}

/// Whether `e` is the store's failure rather than the job's.
fn is_outage(e: &StoreError) -> bool {
    e.is_transient() || e.is_storage_full() || e.is_unwritable()
}

/// How recent an outage must be for a lease expiry to be laid at its door: a lease taken
/// over expired at most `lease` after its last heartbeat, and is seen to have expired up to
/// a `lease` later (SQLite judges expiry by watching it for a lease) or after the longest
/// wait between claims that fail (`backoff`).
pub(super) fn window(lease: Duration, backoff: Duration) -> Duration {
    lease.saturating_mul(2).saturating_add(backoff)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Only failures of the store itself are noted, and they are forgotten after the
    /// window: a job's own failure (a non-finite certificate) never excuses its expiry.
    #[test]
    fn only_store_failures_count_and_only_for_the_window() {
        let o = Outages::default();
        assert!(!o.seen_within(Duration::from_secs(3600)));
        o.note(&StoreError::NonFinite {
            field: "x".into(),
            value: f64::NAN,
        });
        assert!(!o.seen_within(Duration::from_secs(3600)));
        let full = std::io::Error::from(std::io::ErrorKind::StorageFull);
        o.note(&StoreError::Io {
            action: "cannot write",
            path: "x".into(),
            source: full,
        });
        assert!(o.seen_within(Duration::from_secs(3600)));
        std::thread::sleep(Duration::from_millis(30));
        assert!(!o.seen_within(Duration::from_millis(10)));
        assert_eq!(
            window(Duration::from_secs(30), Duration::from_secs(30)),
            Duration::from_secs(90)
        );
    }
}
