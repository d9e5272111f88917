//! Candidate vs incumbent: bounds on the difference of expected returns and of failure rates
//! of two policies, from two independent samples of episodes (no learning).

use serde::Serialize;

use super::config::{Config, RepeatedEpisodes};
use super::policy::{self, PartBound, Side, Statement};
use super::show::{self, Outward, Toward, lower};
use super::{CertifyError, order};
use crate::bounds;
use crate::rollout::RolloutSet;

/// The incumbent's episodes, as the comparison saw them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IncumbentSummary {
    /// SHA-256 of the incumbent upload's bytes.
    pub sha256: String,
    /// Episodes.
    pub episodes: usize,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// Episodes counted as failures (same definition as the candidate's).
    pub failures: usize,
}

/// The certificate's `comparison` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ComparisonCertificate {
    /// The incumbent's episodes.
    pub incumbent: IncumbentSummary,
    /// Mean return of the candidate minus that of the incumbent.
    pub mean_return_difference: f64,
    /// Lower bound on E\[return(candidate)\] − E\[return(incumbent)\] (needs `return_range`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub return_difference_lower_bound: Option<Statement>,
    /// Upper bound on E\[return(candidate)\] − E\[return(incumbent)\] (needs `return_range`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub return_difference_upper_bound: Option<Statement>,
    /// Upper bound on P(failure | candidate) − P(failure | incumbent).
    pub failure_rate_difference_upper_bound: Statement,
    /// What the statements assume.
    pub notes: Vec<String>,
}

/// Method name of the return-difference statements.
pub const DIFFERENCE_METHOD: &str = "split_or_index_paired";

/// Bound on `side` of E\[u_c\] − E\[u_i\] (normalized scale, in \[−1, 1\]) by the
/// index-paired betting bound: z_j = (u_c,j − u_i,j + 1)/2 for j < k = min(n_c, n_i) are i.i.d.
/// in \[0,1\] with mean (E u_c − E u_i + 1)/2, because the two samples are independent i.i.d.
/// samples and the pairing (first with first, each sample in its `episode_order`) does not
/// look at the values; the difference is then 2·W(z, δ) − 1 with W the one-sided betting bound.
fn index_paired(uc: &[f64], ui: &[f64], side: Side, delta: f64) -> Result<f64, CertifyError> {
    let z: Vec<f64> = uc
        .iter()
        .zip(ui)
        .map(|(c, i)| ((c - i + 1.0) / 2.0).clamp(0.0, 1.0))
        .collect();
    let w = match side {
        Side::Lower => bounds::mean_lower_betting(&z, delta)?,
        Side::Upper => bounds::mean_upper_betting(&z, delta)?,
    };
    Ok(2.0 * w - 1.0)
}

/// One side of the return difference at δ, the tighter of two constructions at δ/2 each:
/// (a) split: the candidate's Anderson-or-betting bound on `side` minus the incumbent's on the
/// other side, each at δ/4; (b) [`index_paired`] betting at δ/2. On the return scale.
fn return_difference(
    cand: &[f64],
    inc: &[f64],
    range: [f64; 2],
    side: Side,
    mean_difference: f64,
    delta: f64,
) -> Result<Statement, CertifyError> {
    let (half, quarter) = (delta / 2.0, delta / 4.0);
    let (half_s, quarter_s) = (show::shortest(half), show::shortest(quarter));
    let width = range[1] - range[0];
    let other = match side {
        Side::Lower => Side::Upper,
        Side::Upper => Side::Lower,
    };
    let (cb, c_raw) = policy::return_bound(cand, range, side, quarter)?;
    let (ib, i_raw) = policy::return_bound(inc, range, other, quarter)?;
    let split = c_raw[0] - i_raw[0];
    let paired = width * index_paired(cand, inc, side, half)?;
    let (value, rel, c_side, i_side, toward) = match side {
        Side::Lower => (split.max(paired), "≥", "lower", "upper", Toward::Down),
        Side::Upper => (split.min(paired), "≤", "upper", "lower", Toward::Up),
    };
    let other_way = match toward {
        Toward::Down => Toward::Up,
        Toward::Up => Toward::Down,
    };
    let mut parts = vec![
        PartBound {
            method: format!("candidate_{c_side}"),
            delta: quarter,
            value: c_raw[0],
            within: None,
        },
        PartBound {
            method: format!("incumbent_{i_side}"),
            delta: quarter,
            value: i_raw[0],
            within: None,
        },
        PartBound {
            method: "index_paired_betting".into(),
            delta: half,
            value: paired,
            within: None,
        },
    ];
    for (who, its_side, b, raw) in [
        ("candidate", c_side, &cb, c_raw),
        ("incumbent", i_side, &ib, i_raw),
    ] {
        for p in policy::return_parts(b, raw) {
            parts.push(PartBound {
                method: format!("{who}_{}", p.method),
                within: Some(format!("{who}_{its_side}")),
                ..p
            });
        }
    }
    Ok(Statement {
        value,
        empirical: mean_difference,
        delta,
        confidence: 1.0 - delta,
        n: cand.len() + inc.len(),
        alpha: None,
        unit: "return",
        normalized: Some(value / width),
        method: DIFFERENCE_METHOD.into(),
        parts,
        meaning: format!(
            "E[return(candidate)] − E[return(incumbent)] {rel} {} with probability ≥ {}: the tighter of \
             (a) the candidate's {c_side} bound ({}) minus the incumbent's {i_side} bound ({}), each at δ/4 = {quarter_s} \
             (Anderson or betting), and (b) the betting bound on the differences of the first {} episodes of each, \
             paired in the order the bounds read each side's episodes (config.episode_order; {}, at δ/2 = {half_s}); returns normalized by [{}, {}]; \
             the two samples are independent (not paired by seed)",
            Outward(value, 2, toward),
            lower(1.0 - delta, 4),
            Outward(c_raw[0], 2, toward),
            Outward(i_raw[0], 2, other_way),
            cand.len().min(inc.len()),
            Outward(paired, 2, toward),
            range[0],
            range[1]
        ),
    })
}

/// P(failure | candidate) − P(failure | incumbent) ≤ CP⁺(k_c, n_c, δ/2) − CP⁻(k_i, n_i, δ/2),
/// with the exact Clopper–Pearson upper and lower bounds.
fn failure_difference(
    (kc, nc): (usize, usize),
    (ki, ni): (usize, usize),
    delta: f64,
) -> Result<Statement, CertifyError> {
    let half = delta / 2.0;
    let upper = bounds::clopper_pearson_upper(kc, nc, half)?;
    let lower = bounds::clopper_pearson_lower(ki, ni, half)?;
    let value = upper - lower;
    Ok(Statement {
        value,
        empirical: kc as f64 / nc as f64 - ki as f64 / ni as f64,
        delta,
        confidence: 1.0 - delta,
        n: nc + ni,
        alpha: None,
        unit: "probability",
        normalized: None,
        method: "clopper_pearson_upper_minus_lower".into(),
        parts: vec![
            PartBound {
                method: "candidate_clopper_pearson_upper".into(),
                delta: half,
                value: upper,
                within: None,
            },
            PartBound {
                method: "incumbent_clopper_pearson_lower".into(),
                delta: half,
                value: lower,
                within: None,
            },
        ],
        meaning: format!(
            "P(failure | candidate) − P(failure | incumbent) ≤ {} with probability ≥ {} \
             (exact Clopper–Pearson: candidate upper {} minus incumbent lower {}, each at δ/2 = {})",
            show::upper(value, 4),
            show::lower(1.0 - delta, 4),
            show::upper(upper, 4),
            show::lower(lower, 4),
            show::shortest(half)
        ),
    })
}

/// Compare the candidate's episodes (`candidate`, the validation rollouts) with an
/// incumbent's (`incumbent`), each statement at `config.policy.delta`, under the candidate's
/// settings (return range, failure definition).
///
/// The two samples are independent i.i.d. samples of each policy. Then, for any δ_c + δ_i = δ',
/// P(E R_c < L_c or E R_i > U_i) ≤ δ_c + δ_i, so E R_c − E R_i ≥ L_c − U_i with probability
/// ≥ 1 − δ'. The return-difference lower bound is the larger of (a) L_c − U_i with
/// δ_c = δ_i = δ/4 (the Anderson-or-betting bounds of [`policy::return_bound`]) and (b) the
/// index-paired betting bound at δ/2 (`index_paired`); by the union bound it holds with
/// probability ≥ 1 − δ. The upper bound is built the same way. The failure-rate difference
/// is CP⁺(candidate, δ/2) − CP⁻(incumbent, δ/2). No pairing by seed is assumed or used.
pub fn certify_comparison(
    candidate: &RolloutSet,
    incumbent: &RolloutSet,
    config: &Config,
) -> Result<ComparisonCertificate, CertifyError> {
    comparison_with(candidate, incumbent, config, None)
}

/// [`certify_comparison`] under the settings `sources` that `config` was resolved from, so
/// that a `return_range` the settings give is known for one (it declares both policies'
/// range), even when it equals the candidate's own declaration.
pub fn certify_comparison_under(
    candidate: &RolloutSet,
    incumbent: &RolloutSet,
    config: &Config,
    sources: &super::config::ConfigSources,
) -> Result<ComparisonCertificate, CertifyError> {
    let from_settings = super::config::sets_explicitly(sources, "return_range")?;
    comparison_with(candidate, incumbent, config, Some(from_settings))
}

/// The comparison; `range_from_settings` says whether the settings gave the applied
/// `return_range` (`None`: not known, then a range equal to the candidate's declaration is
/// taken for it).
fn comparison_with(
    candidate: &RolloutSet,
    incumbent: &RolloutSet,
    config: &Config,
    range_from_settings: Option<bool>,
) -> Result<ComparisonCertificate, CertifyError> {
    let delta = config.policy.delta;
    let (nc, ni) = (candidate.episodes(), incumbent.episodes());
    let (rc, ri) = (candidate.episode_returns(), incumbent.episode_returns());
    let mean = |r: &[f64]| crate::rollout::exact_sum(r) / r.len() as f64;
    let (mc, mi) = (mean(&rc), mean(&ri));
    let (kc, ki) = (
        policy::failures(candidate, config),
        policy::failures(incumbent, config),
    );
    let mut notes = vec![format!(
        "comparison statements treat the candidate's and the incumbent's episodes as two independent i.i.d. samples \
         (no pairing by seed is used; the index-paired part matches episodes by position, each sample read {}, which is valid for independent samples \
         and drops the larger sample's extra episodes); each statement holds at its own δ = {}",
        order::described(config.episode_order),
        show::shortest(delta)
    )];
    check_same_dimensions(
        (candidate.obs_dim, candidate.act_dim),
        (incumbent.obs_dim, incumbent.act_dim),
    )?;
    // Declared chance repeats (small discrete environments) may coincide across the two
    // policies too; the service still refuses the candidate's own upload as incumbent.
    match config.repeated_episodes {
        RepeatedEpisodes::Refuse => check_independent(candidate, incumbent)?,
        RepeatedEpisodes::Independent => check_not_the_same_rollouts(candidate, incumbent)?,
    }
    check_declared_facts(candidate, incumbent, config, range_from_settings)?;
    let (lower, upper) = match config.return_range {
        None => {
            notes.push(
                "return_difference_lower_bound and return_difference_upper_bound are absent: they need a declared \
                 return range (--set return_range=MIN,MAX), applied to both policies"
                    .into(),
            );
            (None, None)
        }
        Some(range) => {
            // Each sample in its own order ([`paired_orders`]): the pairing looks at no
            // value, and no order of either file moves it.
            let (oc, oi) = paired_orders(candidate, incumbent, config);
            let in_order = |set: &RolloutSet, which: &str, o: &[usize]| {
                let u = policy::normalized_returns(set, range, which)?;
                Ok::<_, CertifyError>(order::in_order(&u, o))
            };
            let (uc, ui) = (
                in_order(candidate, "candidate", &oc)?,
                in_order(incumbent, "incumbent", &oi)?,
            );
            (
                Some(return_difference(
                    &uc,
                    &ui,
                    range,
                    Side::Lower,
                    mc - mi,
                    delta,
                )?),
                Some(return_difference(
                    &uc,
                    &ui,
                    range,
                    Side::Upper,
                    mc - mi,
                    delta,
                )?),
            )
        }
    };
    Ok(ComparisonCertificate {
        incumbent: IncumbentSummary {
            sha256: incumbent.source.sha256.clone(),
            episodes: ni,
            mean_return: mi,
            failures: ki,
        },
        mean_return_difference: mc - mi,
        return_difference_lower_bound: lower,
        return_difference_upper_bound: upper,
        failure_rate_difference_upper_bound: failure_difference((kc, nc), (ki, ni), delta)?,
        notes,
    })
}

/// Refuses an incumbent whose own declarations say it is not comparable with the candidate
/// under the candidate's settings: another `env_id` or `max_episode_steps` than the
/// candidate declares (returns of another task or horizon), an episode longer than the
/// time limit the comparison applies (`time_limit`), or a declared `return_range` that the
/// candidate's declared range, when that is the range applied to both, does not contain
/// (the incumbent says its returns may fall outside it, so normalizing them by it would not
/// be justified; a `return_range` given in the settings declares the range of both). A
/// fact only one side declares is not checked: the data are (episode lengths and returns,
/// against the settings).
/// The orders the index pairing reads the candidate's and the incumbent's episodes in: the
/// file's under `given`; under `shuffled`, the candidate's under its key K_c (the
/// certificate's `config.order_key`, drawn by the service; the key of its contents where the
/// settings were not checked), the incumbent's under HMAC(K_c, its sorted digests)
/// ([`order::incumbent_key`]), so one recorded key fixes both.
fn paired_orders(
    candidate: &RolloutSet,
    incumbent: &RolloutSet,
    config: &Config,
) -> (Vec<usize>, Vec<usize>) {
    if config.episode_order == super::config::EpisodeOrder::Given {
        return (
            (0..candidate.episodes()).collect(),
            (0..incumbent.episodes()).collect(),
        );
    }
    let contents = |set: &RolloutSet| order::contents(set, &order::episode_digests(set));
    let (cc, ci) = (contents(candidate), contents(incumbent));
    let kc = config
        .order_key
        .as_deref()
        .and_then(order::parse_key)
        .unwrap_or_else(|| order::validation_key(&cc, None));
    let ki = order::incumbent_key(&kc, &ci);
    (order::ranked(&cc, &kc), order::ranked(&ci, &ki))
}

fn check_declared_facts(
    candidate: &RolloutSet,
    incumbent: &RolloutSet,
    config: &Config,
    range_from_settings: Option<bool>,
) -> Result<(), CertifyError> {
    let declared = |set: &RolloutSet, key: &str| declared(&set.metadata, key);
    check_same_task(&candidate.metadata, &incumbent.metadata)?;
    if let Some(limit) = config.time_limit {
        let longest = (0..incumbent.episodes())
            .map(|e| (incumbent.episode_range(e).len(), e))
            .max();
        if let Some((len, e)) = longest.filter(|(len, _)| *len > limit) {
            return Err(CertifyError::Data(format!(
                "incumbent episode {e} has {len} steps, more than the time limit {limit} the comparison applies \
                 (time_limit): its return is over another horizon"
            )));
        }
    }
    let range = |set: &RolloutSet| {
        declared(set, "return_range").and_then(|v| serde_json::from_value::<[f64; 2]>(v).ok())
    };
    if let Some(v) = declared(incumbent, "return_range")
        && !range(incumbent).is_some_and(|[lo, hi]| lo < hi)
    {
        return Err(CertifyError::Data(format!(
            "the incumbent rollouts declare return_range {v}, which is no range [MIN, MAX] with \
             MIN < MAX: fix their metadata"
        )));
    }
    // A range given in the settings declares both policies' range (as it overrides the
    // candidate's metadata); one taken from the candidate's metadata is the candidate's word
    // alone, which the incumbent's own declaration must fit in.
    let applied_is_candidates = config.return_range.is_some()
        && match range_from_settings {
            Some(given) => !given,
            None => config.return_range == range(candidate),
        };
    if let (Some([lo, hi]), Some([a, b])) = (range(incumbent), config.return_range)
        && applied_is_candidates
        && (lo < a || hi > b)
    {
        let show = super::show::shortest;
        return Err(CertifyError::Data(format!(
            "the incumbent rollouts declare return_range [{}, {}], outside the range [{}, {}] the comparison \
             applies to both policies (the candidate's declaration): declare one that holds for both \
             (the setting return_range=MIN,MAX)",
            show(lo),
            show(hi),
            show(a),
            show(b)
        )));
    }
    Ok(())
}

/// Refuses an incumbent whose metadata declares another `env_id` or `max_episode_steps`
/// than the candidate's (returns of another task or horizon); a fact only one side
/// declares is not checked. Also what the service checks before its `202`, on the
/// metadata the incumbent's certificate recorded.
pub fn check_same_task(
    candidate: &serde_json::Map<String, serde_json::Value>,
    incumbent: &serde_json::Map<String, serde_json::Value>,
) -> Result<(), CertifyError> {
    for key in ["env_id", "max_episode_steps"] {
        if let (Some(c), Some(i)) = (declared(candidate, key), declared(incumbent, key))
            && !same_value(&c, &i)
        {
            return Err(CertifyError::Data(format!(
                "the incumbent rollouts declare {key} {i}, the candidate's {c}: a comparison needs two policies \
                 of the same task and horizon"
            )));
        }
    }
    Ok(())
}

/// Refuses an incumbent whose rollouts have other observation or action dimensions
/// (`(obs_dim, act_dim)`) than the candidate's: they come from another environment. Also
/// what the service checks before its `202`, on the dimensions the incumbent's
/// certificate recorded.
pub fn check_same_dimensions(
    candidate: (usize, usize),
    incumbent: (usize, usize),
) -> Result<(), CertifyError> {
    if candidate != incumbent {
        return Err(CertifyError::Data(format!(
            "the incumbent rollouts have obs_dim {} / act_dim {}, the candidate's {} / {}: they must come from the same environment",
            incumbent.0, incumbent.1, candidate.0, candidate.1
        )));
    }
    Ok(())
}

/// What `metadata` declares for `key` (absent or null: nothing).
fn declared(
    metadata: &serde_json::Map<String, serde_json::Value>,
    key: &str,
) -> Option<serde_json::Value> {
    metadata.get(key).filter(|v| !v.is_null()).cloned()
}

/// Two declared values are the same: equal numbers (`40` and `40.0`) or equal JSON.
fn same_value(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// Refuses an incumbent episode that repeats a candidate episode step for step (by content
/// digest, `RolloutSet::episode_digest`): the statements assume two independent samples,
/// and a repeat means the same rollouts were given twice (`--incumbent` naming the
/// candidate's own file, say), which would compare a policy with itself and call it another.
/// Declared seeds may repeat: evaluating both policies on the same seeds is common practice.
/// Not checked under `repeated_episodes=independent`, which declares coinciding episodes
/// independent draws.
fn check_independent(candidate: &RolloutSet, incumbent: &RolloutSet) -> Result<(), CertifyError> {
    let by_digest: std::collections::HashMap<[u8; 32], usize> = (0..candidate.episodes())
        .filter_map(|e| Some((candidate.episode_digest(e)?, e)))
        .collect();
    for e in 0..incumbent.episodes() {
        if let Some(c) = incumbent.episode_digest(e).and_then(|d| by_digest.get(&d)) {
            return Err(CertifyError::Data(format!(
                "incumbent episode {e} repeats candidate episode {c} step for step: the comparison needs \
                 the incumbent's own rollouts, independent of the candidate's (is the incumbent the candidate's own upload?)"
            )));
        }
    }
    Ok(())
}

/// Under declared chance repeats, refuses a sample whose episodes are all among the other's
/// (in any order, any number of times): the candidate's own rollouts given again, reordered,
/// doubled or cut. Chance does not repeat a whole sample, unless the environment has very
/// few distinct episodes, where a comparison shows nothing anyway.
fn check_not_the_same_rollouts(
    candidate: &RolloutSet,
    incumbent: &RolloutSet,
) -> Result<(), CertifyError> {
    let digests = |s: &RolloutSet| -> std::collections::HashSet<[u8; 32]> {
        (0..s.episodes())
            .filter_map(|e| s.episode_digest(e))
            .collect()
    };
    let (c, i) = (digests(candidate), digests(incumbent));
    if !c.is_empty() && !i.is_empty() && (i.is_subset(&c) || c.is_subset(&i)) {
        return Err(CertifyError::Data(format!(
            "every episode of the {} is also one of the {}'s (in some order): the comparison needs the incumbent's own rollouts, independent of the candidate's (is the incumbent the candidate's own upload, reordered or cut?)",
            if i.is_subset(&c) {
                "incumbent"
            } else {
                "candidate"
            },
            if i.is_subset(&c) {
                "candidate"
            } else {
                "incumbent"
            },
        )));
    }
    Ok(())
}

/// The comparison of a submission with its incumbent, under the settings the submission
/// resolves to (checked as [`super::check_submission`] checks them, before anything is
/// fitted): what `riskcert certify --incumbent` and a service job with `incumbent=` add to the
/// certificate.
pub fn compare_submission(
    validation: &RolloutSet,
    test: Option<&RolloutSet>,
    sources: &super::config::ConfigSources,
    incumbent: &RolloutSet,
) -> Result<ComparisonCertificate, CertifyError> {
    let config = super::check_submission(validation, test, sources)?;
    certify_comparison_under(validation, incumbent, &config, sources)
}
