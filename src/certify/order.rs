//! The order in which the bounds read a policy's episodes (`episode_order`).
//!
//! Several statements read the episodes in an order: the portions of the value-risk chains
//! (a prior block first, its bound sample after), the betting part of the return bounds (a
//! sequential test), and the comparison's index pairing. Each is valid for episodes in an
//! order that does not depend on their outcomes. The file's order is the submitter's: sorted
//! by return, highest first, it put the example's return "lower bound" at 2,895.81 above its
//! mean 2,854.55 (gate probe); a vectorized recorder that writes episodes as they end puts
//! the short ones first. So by default (`shuffled`) the episodes are read in an order fixed
//! by their contents alone: with d_e the content digest of episode e
//! ([`RolloutSet::episode_digest`]) and K = SHA-256 of the sorted digests, episode e's rank
//! is SHA-256(K ‖ d_e), ties (identical episodes) kept in file order. A reordered file holds
//! the same multiset of episodes, so it gives the same order and the same certificate. The
//! order is a pseudo-random permutation that looks at no return, as the bounds need; it is
//! a function of the data, so no seed can be shopped for. `given` reads the file's order
//! and makes the certificate assume it (`given_order`, which a gate must allow): the
//! paper's recipe, on data whose order is known to be the collection order.

use sha2::{Digest, Sha256};

use super::config::EpisodeOrder;
use crate::rollout::RolloutSet;

/// The file's indices of `set`'s episodes in the order the bounds read them.
pub fn episode_order(set: &RolloutSet, order: EpisodeOrder) -> Vec<usize> {
    let n = set.episodes();
    if order == EpisodeOrder::Given {
        return (0..n).collect();
    }
    let digests: Vec<[u8; 32]> = (0..n).map(|e| content(set, e)).collect();
    let mut sorted = digests.clone();
    sorted.sort_unstable();
    let mut key = Sha256::new();
    for d in &sorted {
        key.update(d);
    }
    let key = key.finalize();
    let mut ranked: Vec<([u8; 32], usize)> = digests
        .iter()
        .enumerate()
        .map(|(e, d)| {
            (
                Sha256::new()
                    .chain_update(key)
                    .chain_update(d)
                    .finalize()
                    .into(),
                e,
            )
        })
        .collect();
    ranked.sort_unstable();
    ranked.into_iter().map(|(_, e)| e).collect()
}

/// Episode `e`'s content digest: [`RolloutSet::episode_digest`] where the set has it, else
/// one of what every set keeps (its rewards, in their bits, and its end flags).
fn content(set: &RolloutSet, e: usize) -> [u8; 32] {
    if let Some(d) = set.episode_digest(e) {
        return d;
    }
    let mut h = Sha256::new();
    for r in &set.rewards[set.episode_range(e)] {
        h.update(r.to_le_bytes());
    }
    h.update([u8::from(set.terminated[e]), u8::from(set.truncated[e])]);
    h.finalize().into()
}

/// `values` (one per episode, in file order) in the order `order` reads the episodes.
pub fn in_order<T: Copy>(values: &[T], order: &[usize]) -> Vec<T> {
    order.iter().map(|&e| values[e]).collect()
}

/// How a certificate's notes say the episodes were read.
pub fn described(order: EpisodeOrder) -> &'static str {
    match order {
        EpisodeOrder::Shuffled => {
            "in an order fixed by their contents (episode_order=shuffled), so no order of the file changes a bound"
        }
        EpisodeOrder::Given => {
            "in the file's order (episode_order=given), taken for the collection order: the certificate assumes given_order"
        }
    }
}
