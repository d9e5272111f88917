//! Duplicate episodes break the i.i.d. premise every bound rests on (validity review F11):
//! an episode repeated across a prior block and a bound sample is data the prior has seen,
//! and one repeated between validation and test makes the test risk no audit at all. Found
//! here by content (each episode's digest, `RolloutSet::episode_digest`, also for a set
//! checked without its step columns) and by declared seed.

use std::collections::HashMap;

use super::CertifyError;
use crate::rollout::RolloutSet;

/// Where an episode comes from, for the error message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Place {
    Validation(usize),
    Test(usize),
}

impl std::fmt::Display for Place {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Place::Validation(e) => write!(f, "validation episode {e}"),
            Place::Test(e) => write!(f, "test episode {e}"),
        }
    }
}

/// The episodes seen so far, by content digest and by declared seed: built from the
/// validation set once, then extended by a test set (possibly read later, on another
/// thread), so that no validation episode is digested twice.
#[derive(Debug, Default)]
pub(super) struct Seen {
    by_digest: HashMap<[u8; 32], Place>,
    by_seed: HashMap<i64, Place>,
}

impl Seen {
    /// The validation set's episodes, refused if two of them are the same.
    pub(super) fn of_validation(validation: &RolloutSet) -> Result<Seen, CertifyError> {
        let mut seen = Seen::default();
        seen.add(validation, Place::Validation)?;
        Ok(seen)
    }

    /// Adds the test set's episodes, refused if one repeats any episode seen so far.
    pub(super) fn add_test(&mut self, test: &RolloutSet) -> Result<(), CertifyError> {
        self.add(test, Place::Test)
    }

    fn add(&mut self, set: &RolloutSet, place: fn(usize) -> Place) -> Result<(), CertifyError> {
        for e in 0..set.episodes() {
            let here = place(e);
            if let Some(digest) = set.episode_digest(e)
                && let Some(first) = self.by_digest.insert(digest, here)
            {
                return Err(CertifyError::Data(format!(
                    "{here} repeats {first} step for step: the bounds assume independent episodes, so every episode must appear once (remove the duplicate)"
                )));
            }
            if let Some(Some(seed)) = set.seeds.get(e)
                && let Some(first) = self.by_seed.insert(*seed, here)
            {
                return Err(CertifyError::Data(format!(
                    "{here} declares seed {seed}, as {first} does: episodes must be collected with independent seeds (remove the duplicate or fix the seeds)"
                )));
            }
        }
        Ok(())
    }
}
