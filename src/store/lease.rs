//! When a lease has expired, judged without comparing wall-clock times.
//!
//! Every claim and heartbeat bumps the job's `lease_seq`. An observer (one per
//! [`super::Store`], i.e. per process) remembers, for each running job, the `lease_seq` it
//! last saw and the **monotonic** instant at which it first saw that value. The lease has
//! expired once the same value has been seen for the holder's `lease_ms`:
//!
//! ```text
//! expired(job)  ⇔  seq(job) unchanged since t₀  ∧  now_mono − t₀ ≥ lease_ms(job)
//! ```
//!
//! A wall-clock step (NTP, a resumed VM) changes neither side, so it can neither expire nor
//! lengthen a lease; a new observer waits one full lease before it takes over, which is
//! the most a lease may last anyway. The rule needs no shared clock, so it holds across
//! processes on one SQLite file; a server database with its own clock (PostgreSQL's `now()`)
//! may instead compare `lease_expires_at` with the database's time in the claim statement,
//! behind the same [`super::Store::claim`].

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// One running job as the claim query sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct Sighting {
    /// Job id.
    pub id: String,
    /// Its `lease_seq`.
    pub seq: i64,
    /// The holder's lease length.
    pub lease: Duration,
}

/// Observations of running jobs' leases, on this process's monotonic clock.
#[derive(Debug, Default)]
pub(super) struct LeaseWatch {
    seen: HashMap<String, (i64, Instant)>,
}

impl LeaseWatch {
    /// Record `running` (every running job now, oldest first) at `now` and return those whose
    /// lease has expired, oldest first. Jobs no longer running are forgotten.
    pub fn expired(&mut self, running: &[Sighting], now: Instant) -> Vec<Sighting> {
        let mut keep = HashMap::with_capacity(running.len());
        let mut out = Vec::new();
        for s in running {
            let since = match self.seen.get(&s.id) {
                Some(&(seq, t)) if seq == s.seq => t,
                _ => now,
            };
            if now.saturating_duration_since(since) >= s.lease {
                out.push(s.clone());
            }
            keep.insert(s.id.clone(), (s.seq, since));
        }
        self.seen = keep;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(id: &str, seq: i64, ms: u64) -> Sighting {
        Sighting {
            id: id.into(),
            seq,
            lease: Duration::from_millis(ms),
        }
    }

    /// A lease expires only after its holder's lease length without a new sequence number,
    /// measured from the first sighting; a heartbeat (new seq) restarts the count.
    #[test]
    fn expiry_by_observation() {
        let mut w = LeaseWatch::default();
        let t0 = Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        assert!(w.expired(&[s("a", 1, 100)], t0).is_empty());
        assert!(w.expired(&[s("a", 1, 100)], ms(99)).is_empty());
        assert_eq!(w.expired(&[s("a", 1, 100)], ms(100)), vec![s("a", 1, 100)]);
        // A heartbeat: the count starts again.
        assert!(w.expired(&[s("a", 2, 100)], ms(150)).is_empty());
        assert!(w.expired(&[s("a", 2, 100)], ms(249)).is_empty());
        assert_eq!(w.expired(&[s("a", 2, 100)], ms(250)).len(), 1);
        // Gone from the running set: forgotten, so seen afresh if it runs again.
        assert!(w.expired(&[], ms(300)).is_empty());
        assert!(w.expired(&[s("a", 2, 100)], ms(301)).is_empty());
    }
}
