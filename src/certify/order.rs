//! The order in which the bounds read a policy's episodes (`episode_order`).
//!
//! Several statements read the episodes in an order: the portions of the value-risk chains
//! (a prior block first, its bound sample after), the betting part of the return bounds (a
//! sequential test), and the comparison's index pairing. Each is valid for episodes in an
//! order that does not depend on their outcomes. The file's order is the submitter's: sorted
//! by return, highest first, it put the example's return "lower bound" at 2,895.81 above its
//! mean 2,854.55 (gate probe); a vectorized recorder that writes episodes as they end puts
//! the short ones first. So by default (`shuffled`) the episodes are read in an order drawn
//! under a key K: with d_e the content digest of episode e ([`RolloutSet::episode_digest`]),
//! episode e's rank is SHA-256(K ‖ d_e), ties (identical episodes) kept in file order. A
//! reordered file holds the same multiset of episodes, so it gives the same order and the
//! same certificate; the order is a pseudo-random permutation that looks at no return, as
//! the bounds need.
//!
//! K is a function of the multiset of digests, and so of every bit of the data: an edit
//! anywhere (one float by one ulp, in a step the stride drops) draws another permutation.
//! Were K computable by the submitter, such edits would let them try permutations offline
//! and keep the one that suits them (re-probe: over 40 one-ulp variants of the example the
//! return lower bound ranged 2,300–2,524 and a `≥ 2500` gate passed). So the service keys K
//! with a secret of its own ([`OrderSecret`], [`validation_key`]): K = HMAC-SHA256(secret,
//! sorted digests), unknown to the submitter until the certificate records it
//! (`config.order_key`), so every variant tried is a job on the record; the same upload
//! still gets the same order. Without a secret (`riskcert certify`) K = SHA-256(sorted
//! digests), and a recorded K may be given back (`order_key=…`) to reproduce a certificate.
//! `given` reads the file's order and makes the certificate assume it (`given_order`, which
//! a gate must allow): the paper's recipe, on data whose order is known to be the
//! collection order.

use hmac::{Hmac, Mac};
use sha2::{Digest, Sha256};

use super::CertifyError;
use super::config::{Config, EpisodeOrder, bad};
use crate::rollout::RolloutSet;

/// The key K an order is drawn under (a certificate's `config.order_key`, in hex).
pub type OrderKey = [u8; 32];

/// The service's secret for order keys (32 random bytes in its data directory, which the
/// store keeps): K = HMAC-SHA256(secret, sorted digests), so no submitter can compute the
/// order an upload will get before submitting it. Shown by `Debug` as no byte of it.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct OrderSecret(pub [u8; 32]);

impl std::fmt::Debug for OrderSecret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("OrderSecret(…)")
    }
}

/// The file's indices of `set`'s episodes in the order the bounds read them, under the key
/// of its contents alone (no secret: [`validation_key`] with `None`).
pub fn episode_order(set: &RolloutSet, order: EpisodeOrder) -> Vec<usize> {
    if order == EpisodeOrder::Given {
        return (0..set.episodes()).collect();
    }
    let contents = contents(set, &episode_digests(set));
    ranked(&contents, &validation_key(&contents, None))
}

/// Every episode's content digest ([`RolloutSet::episode_digest`]), in file order; `None`
/// for one the set has neither columns nor a kept digest of. One pass over the step
/// columns, episodes digested in parallel (each digest is a function of its episode alone,
/// so the thread count moves no bit). A run takes it once and hands it to the duplicate
/// check, the policy statements and the value-risk problem.
pub fn episode_digests(set: &RolloutSet) -> Vec<Option<[u8; 32]>> {
    use rayon::prelude::*;
    (0..set.episodes())
        .into_par_iter()
        .map(|e| set.episode_digest(e))
        .collect()
}

/// `digests` ([`episode_digests`]) with each missing one replaced by the digest of what
/// every set keeps of its episode (its rewards and end flags).
pub fn contents(set: &RolloutSet, digests: &[Option<[u8; 32]>]) -> Vec<[u8; 32]> {
    (0..set.episodes())
        .map(|e| digests[e].unwrap_or_else(|| content(set, e)))
        .collect()
}

/// The key of a validation set with episode digests `contents`: SHA-256 of the sorted
/// digests (a function of the multiset of episodes, so of no order of the file), or under
/// the service's `secret` HMAC-SHA256(secret, sorted digests).
pub fn validation_key(contents: &[[u8; 32]], secret: Option<&OrderSecret>) -> OrderKey {
    let sorted = sorted(contents);
    match secret {
        None => {
            let mut h = Sha256::new();
            sorted.iter().for_each(|d| h.update(d));
            h.finalize().into()
        }
        Some(secret) => keyed(&secret.0, &sorted),
    }
}

/// The incumbent's key in a comparison: HMAC-SHA256(K_c, sorted incumbent digests) with K_c
/// the candidate's key, so that the candidate's key (drawn by the service, recorded in the
/// certificate) fixes both orders.
pub fn incumbent_key(candidate: &OrderKey, contents: &[[u8; 32]]) -> OrderKey {
    keyed(candidate, &sorted(contents))
}

/// HMAC-SHA256(key, d_1 ‖ d_2 ‖ …).
fn keyed(key: &[u8; 32], digests: &[[u8; 32]]) -> OrderKey {
    let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes any key length");
    digests.iter().for_each(|d| mac.update(d));
    mac.finalize().into_bytes().into()
}

fn sorted(contents: &[[u8; 32]]) -> Vec<[u8; 32]> {
    let mut sorted = contents.to_vec();
    sorted.sort_unstable();
    sorted
}

/// The file's indices of the episodes with digests `contents` in the order of their ranks
/// SHA-256(K ‖ d_e), ties (identical episodes) in file order.
pub fn ranked(contents: &[[u8; 32]], key: &OrderKey) -> Vec<usize> {
    let mut ranked: Vec<([u8; 32], usize)> = contents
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

/// The order the bounds read a validation set's episodes in ([`drawn_order`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DrawnOrder {
    /// The file's index of each episode, in the order read.
    pub episodes: Vec<usize>,
    /// Whether it was drawn under a key the settings gave (`order_key`) other than the key
    /// of the contents: then the certificate assumes `chosen_order_key`, since whoever gave
    /// the key could have tried keys until the bounds suited them (comparison probe: over
    /// 40 keys one comparison's lower bound ranged −22.0 to −12.7 and a gate at −15 passed).
    pub key_chosen: bool,
}

/// The file's indices of the validation episodes (digests `digests`, [`episode_digests`]) in
/// the order the bounds read them under `config.episode_order`; under `shuffled` the key it
/// is drawn under is written into `config.order_key`, which the certificate records: the
/// one given there (`riskcert certify`, reproducing a certificate: [`DrawnOrder::key_chosen`]
/// unless it is the contents' key), else [`validation_key`] under the service's `secret`.
/// The service refuses a given key: it would let a submitter choose the order.
pub fn drawn_order(
    set: &RolloutSet,
    digests: &[Option<[u8; 32]>],
    config: &mut Config,
    secret: Option<&OrderSecret>,
) -> Result<DrawnOrder, CertifyError> {
    if config.episode_order == EpisodeOrder::Given {
        return Ok(DrawnOrder {
            episodes: (0..set.episodes()).collect(),
            key_chosen: false,
        });
    }
    let contents = contents(set, digests);
    let key = match (&config.order_key, secret) {
        (Some(_), Some(_)) => {
            return Err(bad(
                "order_key",
                "the service draws each upload's order key from a secret of its own (a key the \
                 submitter chose would choose the order); leave it out. To reproduce a \
                 certificate's order, give its config.order_key to `riskcert certify`",
            )
            .into());
        }
        (Some(given), None) => parse_key(given)
            .ok_or_else(|| CertifyError::from(bad("order_key", "not 64 hexadecimal digits")))?,
        (None, secret) => validation_key(&contents, secret),
    };
    let key_chosen = config.order_key.is_some() && key != validation_key(&contents, None);
    config.order_key = Some(key_hex(&key));
    Ok(DrawnOrder {
        episodes: ranked(&contents, &key),
        key_chosen,
    })
}

/// `key` as a certificate records it (64 lowercase hex digits).
pub fn key_hex(key: &OrderKey) -> String {
    crate::ingest::hex(key)
}

/// A recorded key read back; `None` unless 64 hex digits.
pub fn parse_key(hex: &str) -> Option<OrderKey> {
    if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let mut key = [0u8; 32];
    for (i, byte) in key.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(key)
}

/// Episode `e`'s content digest where the set has neither its columns nor its digest: one
/// of what every set keeps (its rewards, in their bits, and its end flags).
fn content(set: &RolloutSet, e: usize) -> [u8; 32] {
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
            "in an order drawn from their contents under config.order_key (episode_order=shuffled), so no order of the file changes a bound"
        }
        EpisodeOrder::Given => {
            "in the file's order (episode_order=given), taken for the collection order: the certificate assumes given_order"
        }
    }
}
