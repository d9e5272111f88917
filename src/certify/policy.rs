//! Policy-level statements from per-episode values (no learning): expected-return lower and
//! upper bounds, failure-rate upper bound, CVaR upper bound of the normalized loss.

use serde::Serialize;

use super::config::Config;
use super::show::{Outward, Toward, lower, upper};
use super::{CertifyError, order};
use crate::bounds::{self, MeanBound};
use crate::rollout::RolloutSet;

/// Method name of the return bounds, as printed in each statement.
pub const RETURN_METHOD: &str = "anderson_or_betting";

/// One high-probability statement: `value` holds with probability ≥ 1 − `delta`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Statement {
    /// The bound.
    pub value: f64,
    /// The empirical quantity it bounds.
    pub empirical: f64,
    /// Its own δ.
    pub delta: f64,
    /// 1 − δ, the probability with which `value` holds.
    pub confidence: f64,
    /// Sample size (episodes).
    pub n: usize,
    /// α of a CVaR statement.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    /// Unit of `value`: `return`, `probability` or `normalized_loss`.
    pub unit: &'static str,
    /// The same bound on the normalized \[0,1\] scale, where it differs from `value`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normalized: Option<f64>,
    /// The construction, by name (`anderson_or_betting`, `clopper_pearson`,
    /// `dkw_cvar`, or a comparison's combination of these).
    pub method: String,
    /// The bounds a statement combines under a union bound, each at its own δ (the δs sum
    /// to `delta`); empty for a single construction.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub parts: Vec<PartBound>,
    /// What the statement says, in words.
    pub meaning: String,
}

/// One ingredient of a [`Statement`] that combines several bounds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PartBound {
    /// `anderson`, `betting`, `clopper_pearson`, or the side of a comparison.
    pub method: String,
    /// Its δ.
    pub delta: f64,
    /// Its value, in the statement's unit.
    pub value: f64,
    /// The part this one is inside of, when it is one of the two bounds whose tighter that
    /// part is (`candidate_lower` is the larger of `candidate_anderson` and
    /// `candidate_betting`, each at half its δ); absent for a part the statement combines
    /// directly. The parts without `within` are those whose δ's add up to the statement's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub within: Option<String>,
}

/// The certificate's `policy` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PolicyCertificate {
    /// Episodes n.
    pub episodes: usize,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// Episodes counted as failures.
    pub failures: usize,
    /// Which episodes count as failures.
    pub failure_definition: String,
    /// Lower bound on the expected return (needs `return_range`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub return_lower_bound: Option<Statement>,
    /// Upper bound on the expected return (needs `return_range`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub return_upper_bound: Option<Statement>,
    /// Exact Clopper–Pearson upper bound on the failure probability.
    pub failure_rate_upper_bound: Statement,
    /// CVaR_α upper bound of the normalized loss 1 − (R − R_min)/(R_max − R_min).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cvar_upper_bound: Option<Statement>,
    /// Why a statement is absent, and what each assumes.
    pub notes: Vec<String>,
}

/// Which side of the mean a return bound is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// E R ≥ value.
    Lower,
    /// E R ≤ value.
    Upper,
}

/// Episodes of `set` that count as failures under `config.policy.failure`.
pub fn failures(set: &RolloutSet, config: &Config) -> usize {
    (0..set.episodes())
        .filter(|&e| {
            config
                .policy
                .failure
                .is_failure(set.terminated[e], set.truncated[e])
        })
        .count()
}

/// How many units of the range's last place a return may lie outside it (rounding).
pub const EDGE_ULPS: f64 = 8.0;

/// Returns u_e = (R_e − R_min)/(R_max − R_min) ∈ \[0,1\] of `set`'s episodes under the declared
/// range. A return (the sum of its rewards, rounded once: [`crate::rollout::exact_sum`]) outside the range
/// by more than [`EDGE_ULPS`] units of the range's own last place, 8·ε·max(|R_min|, |R_max|),
/// and at most 10⁻⁹ of its width, is an error naming `which` rollouts and the episode; one
/// within that is clamped: rewards 0.1 and 0.2 sum to 0.30000000000000004, above a declared
/// 0.3 by rounding alone, and the clamp moves a bound by less than 10⁻⁹ of the width.
pub fn normalized_returns(
    set: &RolloutSet,
    [lo, hi]: [f64; 2],
    which: &str,
) -> Result<Vec<f64>, CertifyError> {
    let width = hi - lo;
    let slack = (EDGE_ULPS * f64::EPSILON * lo.abs().max(hi.abs())).min(1e-9 * width);
    set.episode_returns()
        .iter()
        .enumerate()
        .map(|(e, &r)| {
            if (lo - slack..=hi + slack).contains(&r) {
                Ok(((r - lo) / width).clamp(0.0, 1.0))
            } else {
                Err(CertifyError::Setting {
                    key: "return_range".into(),
                    reason: format!(
                        "{which} episode {e} has return {r}, outside the declared range [{lo}, {hi}]"
                    ),
                })
            }
        })
        .collect()
}

/// A note when episodes end `truncated` before the declared time limit: that is no time
/// limit, so either the recorder cut them (its step budget ran out) or they ended for another
/// reason, a failure it did not mark terminal among them, which the failure rate under
/// `policy.failure=terminated` does not count (the gate probe relabelled the example's 17
/// falls so, and its failure-rate bound fell from 0.441 to 0.064).
fn early_truncations(set: &RolloutSet, config: &Config) -> Option<String> {
    let limit = config.time_limit?;
    let early: Vec<usize> = (0..set.episodes())
        .filter(|&e| set.truncated[e] && set.episode_range(e).len() < limit)
        .collect();
    let shortest = early.iter().map(|&e| set.episode_range(e).len()).min()?;
    Some(format!(
        "{} of {} episodes end truncated before the declared time limit {limit} (the shortest after {shortest} steps; the first is episode {}): not a time limit, so the recorder cut them or they ended for another reason; if that is a failure the recorder did not mark terminal, the failure rate ({}) does not count it, and policy.failure=terminated_or_truncated does",
        early.len(),
        set.episodes(),
        early[0],
        config.policy.failure.definition()
    ))
}

/// The note on episodes that end with neither `terminated` nor `truncated` (before the
/// declared time limit, where there is one): an episode cut off before it ended, whose fall,
/// if it came, no statement counts (re-probe: a damaged MCAP chunk left a failed episode
/// without its terminal step, and the failure rate counted no failure); `None` when every
/// episode ended.
fn unfinished(set: &RolloutSet, config: &Config) -> Option<String> {
    let open: Vec<usize> = (0..set.episodes())
        .filter(|&e| {
            !set.terminated[e]
                && !set.truncated[e]
                && config
                    .time_limit
                    .is_none_or(|limit| set.episode_range(e).len() < limit)
        })
        .collect();
    let first = *open.first()?;
    let before = match config.time_limit {
        Some(limit) => format!(" before the declared time limit {limit}"),
        None => String::new(),
    };
    Some(format!(
        "{} of {} episodes end neither terminated nor truncated{before} (the first is episode {first}, after {} steps): unfinished episodes, cut off by the recorder or lost at the file's end; a failure after the cut is counted by no statement",
        open.len(),
        set.episodes(),
        set.episode_range(first).len()
    ))
}

/// The Anderson-or-betting bound on E R at `delta` from normalized returns `u`, on the
/// return scale R_min + (R_max − R_min)·b, with both parts.
pub fn return_bound(
    u: &[f64],
    [lo, hi]: [f64; 2],
    side: Side,
    delta: f64,
) -> Result<(MeanBound, [f64; 3]), CertifyError> {
    let b = match side {
        Side::Lower => bounds::mean_lower_bound(u, delta)?,
        Side::Upper => bounds::mean_upper_bound(u, delta)?,
    };
    let scale = |x: f64| scaled(lo, hi - lo, x, side);
    Ok((b, [scale(b.value), scale(b.anderson), scale(b.betting)]))
}

/// R_min + (R_max − R_min)·x rounded towards `side`'s safe side (down for a lower bound, up
/// for an upper one) instead of to nearest, which lay up to half a unit of R_min's last
/// place on the wrong side: where the width is far below |R_min| (a range [10¹⁶, 10¹⁶ + 4])
/// that is a sizeable share of the width (re-probe). The error of the rounded v is
/// width·x + (R_min − v), computed with one rounding (`mul_add`) where R_min − v is exact;
/// where it is not, v is moved outward regardless.
fn scaled(lo: f64, width: f64, x: f64, side: Side) -> f64 {
    let v = lo + width * x;
    let s = lo - v;
    let err = width.mul_add(x, s);
    let exact = lo - s == v;
    match side {
        Side::Lower if err < 0.0 || !exact => v.next_down(),
        Side::Upper if err > 0.0 || !exact => v.next_up(),
        _ => v,
    }
}

/// The parts of an Anderson-or-betting statement.
pub fn return_parts(b: &MeanBound, raw: [f64; 3]) -> Vec<PartBound> {
    vec![
        PartBound {
            method: "anderson".into(),
            delta: b.part_delta,
            value: raw[1],
            within: None,
        },
        PartBound {
            method: "betting".into(),
            delta: b.part_delta,
            value: raw[2],
            within: None,
        },
    ]
}

fn return_statement(
    u: &[f64],
    range: [f64; 2],
    side: Side,
    mean_return: f64,
    delta: f64,
) -> Result<Statement, CertifyError> {
    let (b, raw) = return_bound(u, range, side, delta)?;
    let (rel, pick, toward) = match side {
        Side::Lower => ("≥", "larger", Toward::Down),
        Side::Upper => ("≤", "smaller", Toward::Up),
    };
    let shown = |x: f64| Outward(x, 2, toward);
    Ok(Statement {
        value: raw[0],
        empirical: mean_return,
        delta,
        confidence: 1.0 - delta,
        n: u.len(),
        alpha: None,
        unit: "return",
        normalized: Some(b.value),
        method: RETURN_METHOD.into(),
        parts: return_parts(&b, raw),
        meaning: format!(
            "E[return] {rel} {} with probability ≥ {}: the {pick} of Anderson's DKW bound ({}) \
             and the hedged-capital betting bound ({}), each at δ/2 = {}, on returns normalized by [{}, {}]",
            shown(raw[0]),
            lower(1.0 - delta, 4),
            shown(raw[1]),
            shown(raw[2]),
            super::show::shortest(b.part_delta),
            range[0],
            range[1]
        ),
    })
}

/// Exact Clopper–Pearson upper bound on the failure rate at `delta`.
fn failure_statement(failures: usize, n: usize, delta: f64) -> Result<Statement, CertifyError> {
    let cp = bounds::clopper_pearson_upper(failures, n, delta)?;
    Ok(Statement {
        value: cp,
        empirical: failures as f64 / n as f64,
        delta,
        confidence: 1.0 - delta,
        n,
        alpha: None,
        unit: "probability",
        normalized: None,
        method: "clopper_pearson".into(),
        parts: Vec::new(),
        meaning: format!(
            "P(failure) ≤ {} with probability ≥ {} (exact Clopper–Pearson)",
            upper(cp, 4),
            lower(1.0 - delta, 4)
        ),
    })
}

/// CVaR_α upper bound of the normalized losses 1 − u (Thomas & Learned-Miller's DKW
/// construction) at `delta`.
fn cvar_statement(
    u: &[f64],
    [_, hi]: [f64; 2],
    width: f64,
    alpha: f64,
    delta: f64,
) -> Result<Statement, CertifyError> {
    let n = u.len();
    let losses: Vec<f64> = u.iter().map(|u| (1.0 - u).clamp(0.0, 1.0)).collect();
    let cvar = bounds::cvar_upper(&losses, alpha, 1.0, delta)?;
    let mut sorted = losses.clone();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let k = ((alpha * n as f64).ceil() as usize).max(1);
    let emp_cvar = sorted[..k].iter().sum::<f64>() / k as f64;
    Ok(Statement {
        value: cvar,
        empirical: emp_cvar,
        delta,
        confidence: 1.0 - delta,
        n,
        alpha: Some(alpha),
        unit: "normalized_loss",
        normalized: None,
        method: "dkw_cvar".into(),
        parts: Vec::new(),
        meaning: format!(
            "the mean of the worst {:.0} % of normalized losses is ≤ {} (mean return in that tail ≥ {}) with probability ≥ {}",
            alpha * 100.0,
            upper(cvar, 4),
            lower(hi - width * cvar, 2),
            lower(1.0 - delta, 4)
        ),
    })
}

/// Policy-level statements about the episodes of `set`, each at `config.policy.delta`.
///
/// With returns normalized by the declared range, u_e = (R_e − R_min)/(R_max − R_min) ∈ \[0,1\]:
/// - E R ≥ R_min + (R_max − R_min)·max(A⁻, W⁻) with A⁻ Anderson's bound and W⁻ the one-sided
///   hedged-capital betting bound (Waudby-Smith & Ramdas 2024) of ū, each at δ/2 (union bound;
///   [`bounds::mean_lower_bound`]), and E R ≤ … min(A⁺, W⁺) likewise;
/// - the failure rate is bounded by the exact Clopper–Pearson bound;
/// - CVaR_α(1 − u) by Thomas & Learned-Miller's DKW construction (needs δ ≤ 1/2, which the
///   configuration enforces).
///
/// The betting parts read the episodes in `config.episode_order` ([`order::episode_order`]);
/// the mean is an exact sum, so no order of the file moves a digit of any statement.
pub fn certify_policy(
    set: &RolloutSet,
    config: &Config,
) -> Result<PolicyCertificate, CertifyError> {
    certify_policy_in_order(
        set,
        config,
        &order::episode_order(set, config.episode_order),
    )
}

/// [`certify_policy`] with the episodes' order already taken (`order`: the file's index of
/// each episode in the order the bounds read them, [`order::episode_order`]).
pub fn certify_policy_in_order(
    set: &RolloutSet,
    config: &Config,
    order: &[usize],
) -> Result<PolicyCertificate, CertifyError> {
    let n = set.episodes();
    let delta = config.policy.delta;
    let returns = set.episode_returns();
    let mean_return = crate::rollout::exact_sum(&returns) / n as f64;
    let failures = failures(set, config);
    let failure_definition = config.policy.failure.definition().to_string();
    let failure_rate_upper_bound = failure_statement(failures, n, delta)?;
    let mut notes = vec![format!(
        "policy statements assume the episodes are i.i.d. draws (independent seeds) of the policy in its environment; each holds at its own δ. The betting part of the return bounds reads the episodes {}",
        order::described(config.episode_order)
    )];
    let (return_lower_bound, return_upper_bound, cvar_upper_bound) = match config.return_range {
        None => {
            notes.push(
                "return_lower_bound, return_upper_bound and cvar_upper_bound are absent: they need a declared \
                 return range (--set return_range=MIN,MAX or metadata return_range); it is never inferred from the data"
                    .to_string(),
            );
            (None, None, None)
        }
        Some(range) => {
            let u = order::in_order(&normalized_returns(set, range, "validation")?, order);
            let lower = return_statement(&u, range, Side::Lower, mean_return, delta)?;
            let upper = return_statement(&u, range, Side::Upper, mean_return, delta)?;
            let width = range[1] - range[0];
            let cvar = cvar_statement(&u, range, width, config.policy.cvar_alpha, delta)?;
            (Some(lower), Some(upper), Some(cvar))
        }
    };
    notes.extend(early_truncations(set, config));
    notes.extend(unfinished(set, config));
    Ok(PolicyCertificate {
        episodes: n,
        mean_return,
        failures,
        failure_definition,
        return_lower_bound,
        return_upper_bound,
        failure_rate_upper_bound,
        cvar_upper_bound,
        notes,
    })
}
