//! Policy-level statements from per-episode values (no learning): expected-return lower
//! bound, failure-rate upper bound, CVaR upper bound of the normalized loss.

use serde::Serialize;

use super::CertifyError;
use super::config::Config;
use crate::bounds;
use crate::rollout::RolloutSet;

/// One high-probability statement: `value` holds with probability ≥ 1 − `delta`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Statement {
    /// The bound.
    pub value: f64,
    /// The empirical quantity it bounds.
    pub empirical: f64,
    /// Its own δ.
    pub delta: f64,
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
    /// What the statement says, in words.
    pub meaning: String,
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
    /// Exact Clopper–Pearson upper bound on the failure probability.
    pub failure_rate_upper_bound: Statement,
    /// CVaR_α upper bound of the normalized loss 1 − (R − R_min)/(R_max − R_min).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cvar_upper_bound: Option<Statement>,
    /// Why a statement is absent, and what each assumes.
    pub notes: Vec<String>,
}

/// Policy-level statements about the episodes of `set`, each at `config.policy.delta`.
///
/// With returns normalized by the declared range, u_e = (R_e − R_min)/(R_max − R_min) ∈ \[0,1\]:
/// E R ≥ R_min + (R_max − R_min)·kl⁻¹⁻(ū, ln(1/δ)/n); the failure rate is bounded by the exact
/// Clopper–Pearson bound; CVaR_α(1 − u) by Thomas & Learned-Miller's DKW construction.
pub fn certify_policy(
    set: &RolloutSet,
    config: &Config,
) -> Result<PolicyCertificate, CertifyError> {
    let n = set.episodes();
    let delta = config.policy.delta;
    let returns = set.episode_returns();
    let mean_return = returns.iter().sum::<f64>() / n as f64;
    let with_truncated = config.policy.failure == "terminated_or_truncated";
    let failures = (0..n)
        .filter(|&e| set.terminated[e] || (with_truncated && set.truncated[e]))
        .count();
    let failure_definition = if with_truncated {
        "episode ended by termination or truncation"
    } else {
        "episode ended in a terminal state (terminated = true)"
    }
    .to_string();
    let cp = bounds::clopper_pearson_upper(failures, n, delta)?;
    let failure_rate_upper_bound = Statement {
        value: cp,
        empirical: failures as f64 / n as f64,
        delta,
        n,
        alpha: None,
        unit: "probability",
        normalized: None,
        meaning: format!(
            "P(failure) ≤ {cp:.4} with probability ≥ {:.3} (exact Clopper–Pearson)",
            1.0 - delta
        ),
    };
    let mut notes = vec!["policy statements assume the episodes are i.i.d. draws (independent seeds) of the policy in its environment; each holds at its own δ".to_string()];
    let (return_lower_bound, cvar_upper_bound) = match config.return_range {
        None => {
            notes.push(
                "return_lower_bound and cvar_upper_bound are absent: they need a declared return range \
                 (--set return_range=MIN,MAX or metadata return_range); it is never inferred from the data"
                    .to_string(),
            );
            (None, None)
        }
        Some([lo, hi]) => {
            let width = hi - lo;
            let mut normalized = Vec::with_capacity(n);
            for (e, &r) in returns.iter().enumerate() {
                if !(lo..=hi).contains(&r) {
                    return Err(CertifyError::Setting {
                        key: "return_range".into(),
                        reason: format!(
                            "episode {e} has return {r}, outside the declared range [{lo}, {hi}]"
                        ),
                    });
                }
                normalized.push((r - lo) / width);
            }
            let mean_u = normalized.iter().sum::<f64>() / n as f64;
            let lower_u = bounds::mean_lower_kl(mean_u.clamp(0.0, 1.0), n, delta)?;
            let lower = lo + width * lower_u;
            let ret = Statement {
                value: lower,
                empirical: mean_return,
                delta,
                n,
                alpha: None,
                unit: "return",
                normalized: Some(lower_u),
                meaning: format!(
                    "E[return] ≥ {lower:.2} with probability ≥ {:.3} (kl-Chernoff on returns normalized by [{lo}, {hi}])",
                    1.0 - delta
                ),
            };
            let alpha = config.policy.cvar_alpha;
            let losses: Vec<f64> = normalized
                .iter()
                .map(|u| (1.0 - u).clamp(0.0, 1.0))
                .collect();
            let cvar = bounds::cvar_upper(&losses, alpha, 1.0, delta)?;
            let mut sorted = losses.clone();
            sorted.sort_by(|a, b| b.total_cmp(a));
            let k = ((alpha * n as f64).ceil() as usize).max(1);
            let emp_cvar = sorted[..k].iter().sum::<f64>() / k as f64;
            let cvar_st = Statement {
                value: cvar,
                empirical: emp_cvar,
                delta,
                n,
                alpha: Some(alpha),
                unit: "normalized_loss",
                normalized: None,
                meaning: format!(
                    "the mean of the worst {:.0} % of normalized losses is ≤ {cvar:.4} (mean return in that tail ≥ {:.2}) with probability ≥ {:.3}",
                    alpha * 100.0,
                    hi - width * cvar,
                    1.0 - delta
                ),
            };
            (Some(ret), Some(cvar_st))
        }
    };
    Ok(PolicyCertificate {
        episodes: n,
        mean_return,
        failures,
        failure_definition,
        return_lower_bound,
        failure_rate_upper_bound,
        cvar_upper_bound,
        notes,
    })
}
