//! Synthetic data for `certify` tests: seeded rollout sets with known rewards, the small
//! shared settings, certify runs on them, JSON accessors and an independent kl inverse.

use riskcert::certify::config::ConfigSources;
use riskcert::certify::{Certificate, CertifyError, Inputs, certify};
use riskcert::rollout::{Compression, Format, RolloutSet, Source};
use serde_json::{Map, Value};

use crate::support::rng::SplitMix;

// ---------------------------------------------------------------------------------------------
// Generators (`support::rng`: SplitMix64 + Box–Muller, so the tests need no extra dependency).
// ---------------------------------------------------------------------------------------------

/// The generator of episode `seed`'s synthetic data.
pub fn seeded(seed: u64) -> SplitMix {
    SplitMix(seed ^ 0x5DEE_CE66_D1CE_4E5B)
}

/// Seed of episode `e` of a set with base seed `base` (episodes are generated independently,
/// so two sets can share a prefix exactly).
pub fn episode_seed(base: u64, e: usize) -> u64 {
    seeded(base.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ e as u64).next_u64()
}

/// Episodes `0..n` of length `len`: observations s_t ~ N(0, I_obs_dim) i.i.d. over steps and
/// episodes, one action (zero), reward r_t = reward(e, s_t, rng). Episode `e` is drawn from
/// `episode_seed(seed_of(e), e)`.
pub fn make_set(
    n: usize,
    len: usize,
    obs_dim: usize,
    seed_of: impl Fn(usize) -> u64,
    reward: impl Fn(usize, &[f32], &mut SplitMix) -> f64,
) -> RolloutSet {
    let mut observations = Vec::with_capacity(n * len * obs_dim);
    let mut rewards = Vec::with_capacity(n * len);
    let mut episode_offsets = vec![0];
    for e in 0..n {
        let mut rng = seeded(episode_seed(seed_of(e), e));
        for _ in 0..len {
            let s: Vec<f32> = (0..obs_dim).map(|_| rng.normal() as f32).collect();
            rewards.push(reward(e, &s, &mut rng));
            observations.extend_from_slice(&s);
        }
        episode_offsets.push(rewards.len());
    }
    let steps = rewards.len();
    RolloutSet {
        obs_dim,
        act_dim: 1,
        observations,
        actions: vec![0.0; steps],
        rewards,
        episode_offsets,
        terminated: vec![false; n],
        truncated: vec![true; n],
        seeds: (0..n)
            .map(|e| Some((episode_seed(seed_of(e), e) >> 1) as i64))
            .collect(),
        metadata: Map::new(),
        notes: Vec::new(),
        source: Source {
            sha256: "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef".into(),
            format: Format::Jsonl,
            compression: Compression::None,
            bytes: 0,
        },
        episode_digests: Vec::new(),
    }
}

/// The reward of the tests' "decent" generator: linear in the observation plus noise.
pub fn linear_reward(_e: usize, s: &[f32], rng: &mut SplitMix) -> f64 {
    s[0] as f64 + 0.5 * s[1] as f64 + 0.3 * rng.normal()
}

/// r_t = s_t[0] + N(0, 0.5²): the validity generator.
pub fn validity_reward(_e: usize, s: &[f32], rng: &mut SplitMix) -> f64 {
    s[0] as f64 + 0.5 * rng.normal()
}

pub fn simple_set(n: usize, len: usize, seed: u64) -> RolloutSet {
    make_set(n, len, 2, |_| seed, linear_reward)
}

// ---------------------------------------------------------------------------------------------
// Running certify.
// ---------------------------------------------------------------------------------------------

/// Small, fast settings shared by most tests; `extra` settings win.
pub const SMALL: &[&str] = &[
    "preset=tight",
    "method=recursive",
    "portions=uniform",
    "stages=4",
    "bound_start=2",
    "stride=1",
    "discount=0.5",
    "loss.clip=20",
    "mc_draws=2",
    "model.hidden=[8]",
    "train.epochs=5",
    "train.lr=0.003",
    "train.prior_epochs=20",
    "train.prior_lr=0.01",
    "train.batch_size=64",
    "baselines=false",
    "time_feature=false",
    "seed=1",
];

pub fn sources(base: &[&str], extra: &[&str]) -> ConfigSources {
    ConfigSources::default()
        .with_sets(base.iter().chain(extra).copied())
        .unwrap()
}

pub fn run(
    v: &RolloutSet,
    t: Option<&RolloutSet>,
    base: &[&str],
    extra: &[&str],
) -> Result<Certificate, CertifyError> {
    certify(
        Inputs {
            validation: v,
            test: t,
            parse_seconds: 0.0,
        },
        &sources(base, extra),
    )
}

/// Certify `v` (and test rollouts `t`) under `sets`, which must resolve and certify.
pub fn certify_sets<S: AsRef<str>>(
    v: &RolloutSet,
    t: Option<&RolloutSet>,
    sets: &[S],
) -> Certificate {
    certify(
        Inputs {
            validation: v,
            test: t,
            parse_seconds: 0.0,
        },
        &ConfigSources::default().with_sets(sets).unwrap(),
    )
    .unwrap()
}

pub fn f(v: &Value) -> f64 {
    v.as_f64()
        .unwrap_or_else(|| panic!("expected a number, got {v}"))
}

pub fn u(v: &Value) -> usize {
    v.as_u64()
        .unwrap_or_else(|| panic!("expected a count, got {v}")) as usize
}

pub fn fs(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("expected an array, got {v}"))
        .iter()
        .map(f)
        .collect()
}

// ---------------------------------------------------------------------------------------------
// An independent re-implementation of the bound arithmetic (method.md §3), for test 1.
// ---------------------------------------------------------------------------------------------

/// kl(q‖p) with 0 ln 0 = 0 (direct formula, deliberately not the library's).
pub fn my_kl(q: f64, p: f64) -> f64 {
    let term = |a: f64, b: f64| {
        if a == 0.0 {
            0.0
        } else if b == 0.0 {
            f64::INFINITY
        } else {
            a * (a / b).ln()
        }
    };
    term(q, p) + term(1.0 - q, 1.0 - p)
}

/// kl⁻¹⁺(q, ε) = max{p ∈ [q, 1] : kl(q‖p) ≤ ε} by plain bisection to the last bit.
pub fn my_kl_inv_upper(q: f64, eps: f64) -> f64 {
    assert!((0.0..=1.0).contains(&q) && eps >= 0.0, "q {q}, eps {eps}");
    if eps == 0.0 || q == 1.0 {
        return q;
    }
    let (mut lo, mut hi) = (q, 1.0);
    for _ in 0..2000 {
        let mid = 0.5 * (lo + hi);
        if mid == lo || mid == hi {
            break;
        }
        if my_kl(q, mid) <= eps {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}
