//! Duplicate episodes break the i.i.d. premise every bound rests on (validity review F11):
//! an episode repeated across a prior block and a bound sample is data the prior has seen,
//! and one repeated between validation and test makes the test risk no audit at all. Found
//! here by content (each episode's digest, `RolloutSet::episode_digest`, also for a set
//! checked without its step columns) and by declared seed. A content repeat is refused
//! unless the submitter declared that independent episodes repeat by chance
//! (`repeated_episodes=independent`: small discrete environments); then it is counted. A
//! repeated declared seed is refused either way.

use std::collections::HashMap;

use super::CertifyError;
use super::config::RepeatedEpisodes;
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
#[derive(Debug)]
pub(super) struct Seen {
    by_digest: HashMap<[u8; 32], Place>,
    by_seed: HashMap<i64, Place>,
    policy: RepeatedEpisodes,
    /// Episodes kept that repeat an earlier one step for step (under `independent` only).
    pub(super) repeats: usize,
}

impl Seen {
    /// The validation set's episodes, refused if two of them are the same (unless `policy`
    /// declares chance repeats) or declare the same seed.
    /// `digests` are the set's [`super::order::episode_digests`].
    pub(super) fn of_validation(
        validation: &RolloutSet,
        digests: &[Option<[u8; 32]>],
        policy: RepeatedEpisodes,
    ) -> Result<Seen, CertifyError> {
        let mut seen = Seen {
            by_digest: HashMap::new(),
            by_seed: HashMap::new(),
            policy,
            repeats: 0,
        };
        seen.add(validation, digests, Place::Validation)?;
        Ok(seen)
    }

    /// Adds the test set's episodes, refused if one repeats any episode seen so far. Digested
    /// on the calling thread: a test set read beside the fits is checked on a thread of its
    /// own, and handing its digests to the rayon pool would queue them behind the fits'
    /// work (a refused test set then stopped the fits only after most of them).
    pub(super) fn add_test(&mut self, test: &RolloutSet) -> Result<(), CertifyError> {
        let digests: Vec<_> = (0..test.episodes())
            .map(|e| test.episode_digest(e))
            .collect();
        self.add(test, &digests, Place::Test)
    }

    fn add(
        &mut self,
        set: &RolloutSet,
        digests: &[Option<[u8; 32]>],
        place: fn(usize) -> Place,
    ) -> Result<(), CertifyError> {
        for (e, digest) in digests.iter().enumerate() {
            let here = place(e);
            if let Some(digest) = *digest {
                match self.by_digest.get(&digest) {
                    Some(&first) if self.policy == RepeatedEpisodes::Refuse => {
                        return Err(CertifyError::Data(format!(
                            "{here} repeats {first} step for step: the bounds assume independent episodes, and a copy counted twice makes them too tight. If the file holds a copy, remove the copy; if independent episodes of this environment can coincide (discrete states, short episodes), declare repeated_episodes=independent (the certificate then assumes independent_repeats, which a gate must allow)"
                        )));
                    }
                    Some(_) => self.repeats += 1,
                    None => {
                        self.by_digest.insert(digest, here);
                    }
                }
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
