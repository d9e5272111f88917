//! Duplicate episodes break the i.i.d. premise every bound rests on (validity review F11):
//! an episode repeated across a prior block and a bound sample is data the prior has seen,
//! and one repeated between validation and test makes the test risk no audit at all. Found
//! here by content (a digest of each episode's step columns) and by declared seed.

use std::collections::HashMap;

use sha2::{Digest, Sha256};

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

/// SHA-256 of episode `e`'s observations, actions, rewards (their bit patterns) and end
/// flags: equal exactly when the two episodes are the same step for step.
fn episode_digest(set: &RolloutSet, e: usize) -> [u8; 32] {
    let r = set.episode_range(e);
    let mut h = Sha256::new();
    h.update((r.len() as u64).to_le_bytes());
    for x in &set.observations[r.start * set.obs_dim..r.end * set.obs_dim] {
        h.update(x.to_bits().to_le_bytes());
    }
    for x in &set.actions[r.start * set.act_dim..r.end * set.act_dim] {
        h.update(x.to_bits().to_le_bytes());
    }
    for x in &set.rewards[r] {
        h.update(x.to_bits().to_le_bytes());
    }
    h.update([u8::from(set.terminated[e]), u8::from(set.truncated[e])]);
    h.finalize().into()
}

/// Whether `set` holds its step columns (a set validated by `ingest::check_path` keeps none:
/// its content is compared when the worker reads the upload in full).
fn has_columns(set: &RolloutSet) -> bool {
    set.observations.len() == set.steps() * set.obs_dim
        && set.actions.len() == set.steps() * set.act_dim
}

/// Every episode of `validation` and `test` is distinct from every other one: no two have
/// identical step columns, and no two declare the same seed. The error names both. Content
/// is compared only for sets that hold their step columns.
pub fn check_distinct_episodes(
    validation: &RolloutSet,
    test: Option<&RolloutSet>,
) -> Result<(), CertifyError> {
    let mut by_digest: HashMap<[u8; 32], Place> = HashMap::new();
    let mut by_seed: HashMap<i64, Place> = HashMap::new();
    let sets = std::iter::once((validation, true)).chain(test.map(|t| (t, false)));
    for (set, is_validation) in sets {
        for e in 0..set.episodes() {
            let here = if is_validation {
                Place::Validation(e)
            } else {
                Place::Test(e)
            };
            if has_columns(set)
                && let Some(first) = by_digest.insert(episode_digest(set, e), here)
            {
                return Err(CertifyError::Data(format!(
                    "{here} repeats {first} step for step: the bounds assume independent episodes, so every episode must appear once (remove the duplicate)"
                )));
            }
            if let Some(Some(seed)) = set.seeds.get(e)
                && let Some(first) = by_seed.insert(*seed, here)
            {
                return Err(CertifyError::Data(format!(
                    "{here} declares seed {seed}, as {first} does: episodes must be collected with independent seeds (remove the duplicate or fix the seeds)"
                )));
            }
        }
    }
    Ok(())
}
