//! What-if planning for the headline: the floor no predictor can beat at this n, the
//! number of episodes that would reach a target at the measured loss, and which lever —
//! more episodes, a smaller declared clip, a better network — would move the bound.

use serde::Serialize;

use super::super::CertifyError;
use super::select::Recipe;
use crate::certify::show::significant;

/// The certificate's `value_risk.planning` block (raw = \[0,1\] scale × C).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Planning {
    /// Validation episodes E behind the headline.
    pub episodes: usize,
    /// Units n of the headline's (last) bound sample.
    pub n: usize,
    /// The headline's bound for a perfect predictor (every loss 0, KL 0) at this n and δ:
    /// no predictor can be certified below it. For a test-set statement it is
    /// kl⁻¹⁺(0, ln(1/δ_k)/n) = 1 − δ_k^{1/n} ≈ ln(1/δ_k)/n.
    pub floor: f64,
    /// floor × C.
    pub floor_raw: f64,
    /// The measured loss behind the headline × C.
    pub empirical_raw: f64,
    /// The target the next fields plan for (`planning.target`, default half the headline).
    pub target_raw: f64,
    /// Validation episodes E′ at which the same recipe, at the same measured loss (and KL),
    /// would reach the target: every sample size scaled by E′/E. Null when the target is out
    /// of reach at the measured loss (for a test-set headline: the loss itself is above it, so
    /// the predictor must improve; for a chain: within 5·10⁴ units per statement).
    pub episodes_needed: Option<usize>,
    /// A smaller clip to declare for the next collection, from the squared errors of the
    /// headline predictor on its training episodes (never on the bound sample): their 99th
    /// percentile, when it is under C/4. Null otherwise.
    pub suggested_clip: Option<f64>,
    /// The levers that would move the bound by ≥ 10 % (the best one always), the largest
    /// gain first: `more_episodes`, `smaller_clip`, `better_network`.
    pub levers: Vec<&'static str>,
    /// The same in words.
    pub advice: Vec<String>,
}

/// What [`plan`] needs besides the recipe.
pub(super) struct PlanInputs<'a> {
    pub(super) recipe: &'a Recipe,
    pub(super) bound: f64,
    pub(super) empirical: f64,
    pub(super) n: usize,
    pub(super) episodes: usize,
    pub(super) clip: f64,
    pub(super) target_raw: Option<f64>,
    /// Squared errors (raw, unclipped) of the headline predictor on its training data.
    pub(super) train_sq_errors: Option<Vec<f64>>,
}

/// A clip is worth lowering when 99 % of the training squared errors lie below C/4.
const CLIP_HEADROOM: f64 = 4.0;
/// A lever is listed when it would lower the bound by at least this fraction.
const LEVER_MIN_GAIN: f64 = 0.1;

/// Plan the headline: floor, episodes needed for the target, and each lever's predicted
/// raw bound — twice the episodes (same measured loss), half the measured loss (same
/// episodes: a better network), the suggested clip C′ (same raw loss: its \[0,1\] loss
/// × C/C′, then × C′) — listed when it gains ≥ 10 %, the largest gain first.
pub(super) fn plan(p: PlanInputs<'_>) -> Result<Planning, CertifyError> {
    let floor = p.recipe.bound(1.0, true)?;
    let target_raw = p.target_raw.unwrap_or(0.5 * p.bound * p.clip);
    let target = (target_raw / p.clip).clamp(0.0, 1.0);
    let episodes_needed = p
        .recipe
        .scale_for(target)?
        .map(|s| (s * p.episodes as f64).ceil() as usize);
    let suggested_clip = p
        .train_sq_errors
        .as_deref()
        .and_then(|e| percentile(e, 0.99))
        .filter(|&q| q > 0.0 && q * CLIP_HEADROOM < p.clip)
        .map(round_up_2_significant);
    let goal = Goal {
        floor,
        target_raw,
        episodes_needed,
    };
    let options = lever_options(&p, &goal, suggested_clip)?;
    let best_raw = options.first().map_or(f64::INFINITY, |o| o.1);
    let now_raw = p.bound * p.clip;
    let (levers, mut advice) = kept_levers(options, now_raw, episodes_needed);
    if levers.is_empty() {
        advice.push(format!(
            "no lever moves the bound: twice the episodes, half the measured loss or a smaller clip each leave it at ≈ {} raw or more, against today's {} raw; even a perfect predictor's bound at n = {} is {} raw, so each statement has too few units: make fewer statements (fewer stages, or method=select) or collect many more episodes",
            significant(best_raw),
            significant(now_raw),
            p.n,
            significant(floor * p.clip)
        ));
    }
    Ok(Planning {
        episodes: p.episodes,
        n: p.n,
        floor,
        floor_raw: floor * p.clip,
        empirical_raw: p.empirical * p.clip,
        target_raw,
        episodes_needed,
        suggested_clip,
        levers,
        advice,
    })
}

/// What the levers are measured against: the floor at this n (\[0,1\] scale), the target
/// (raw) and the episodes that would reach it at the measured loss.
struct Goal {
    floor: f64,
    target_raw: f64,
    episodes_needed: Option<usize>,
}

/// A lever: its name, the bound (raw) it would give, and its advice in words.
type Lever = (&'static str, f64, String);

/// Every lever with the bound it would give, best first: twice the episodes, half the
/// measured loss, and (when the training errors suggest one) a smaller declared clip.
fn lever_options(
    p: &PlanInputs<'_>,
    goal: &Goal,
    suggested_clip: Option<f64>,
) -> Result<Vec<Lever>, CertifyError> {
    let (target_raw, episodes_needed) = (goal.target_raw, goal.episodes_needed);
    let mut options: Vec<Lever> = Vec::new();
    let more = p.recipe.bound_with(2.0, 1.0)? * p.clip;
    options.push((
        "more_episodes",
        more,
        format!(
            "more episodes: {} instead of {} would give ≈ {} raw (the floor of a perfect predictor at n = {} is {} raw){}",
            2 * p.episodes,
            p.episodes,
            significant(more),
            p.n,
            significant(goal.floor * p.clip),
            match episodes_needed {
                _ if target_raw >= p.bound * p.clip => format!(
                    "; the target {} raw is met already",
                    significant(target_raw)
                ),
                Some(e) => format!("; ≈ {e} episodes would reach {} raw", significant(target_raw)),
                None => String::new(),
            }
        ),
    ));
    let better = p.recipe.bound_with(1.0, 0.5)? * p.clip;
    options.push((
        "better_network",
        better,
        format!(
            "a better network: half the measured loss ({} instead of {} raw) would give ≈ {} raw{}",
            significant(0.5 * p.empirical * p.clip),
            significant(p.empirical * p.clip),
            significant(better),
            if episodes_needed.is_none() {
                format!(
                    "; the measured loss is above the target {} raw, which no number of episodes can fix",
                    significant(target_raw)
                )
            } else {
                String::new()
            }
        ),
    ));
    if let Some(c) = suggested_clip {
        let at = p.recipe.bound_with(1.0, p.clip / c)? * c;
        options.push((
            "smaller_clip",
            at,
            format!(
                "a smaller declared clip: 99 % of the predictor's squared errors on its training episodes are below {c:.2e} (C = {:.2e}); declared before collecting new rollouts, loss.clip = {c:.2e} would give ≈ {} raw at the same raw loss",
                p.clip,
                significant(at)
            ),
        ));
    }
    options.sort_by(|a, b| a.1.total_cmp(&b.1));
    Ok(options)
}

/// The levers worth naming, from `options` (best first) against today's bound `now_raw`: of
/// those that would lower it at all, the best one, every one that gains at least
/// [`LEVER_MIN_GAIN`], and a better network whenever no number of episodes reaches the
/// target. None when no lever lowers the bound (a chain on so few units that even its best
/// lever leaves it at the trivial 1·C, and no number of episodes reaches the target).
/// Returns their names and their advice.
fn kept_levers(
    options: Vec<Lever>,
    now_raw: f64,
    episodes_needed: Option<usize>,
) -> (Vec<&'static str>, Vec<String>) {
    let mut levers = Vec::new();
    let mut advice = Vec::new();
    for (i, (lever, raw, text)) in options.into_iter().enumerate() {
        let gain = (now_raw - raw) / now_raw.max(f64::MIN_POSITIVE);
        let named = i == 0
            || gain >= LEVER_MIN_GAIN
            || (lever == "better_network" && episodes_needed.is_none());
        // More episodes lower the bound whenever some number of them reaches the target,
        // though twice today's may not (a chain at its trivial bound).
        let lowers = gain > 0.0 || (lever == "more_episodes" && episodes_needed.is_some());
        if lowers && named {
            levers.push(lever);
            advice.push(text);
        }
    }
    (levers, advice)
}

/// The q-quantile of `v` (nearest rank), `None` when empty.
fn percentile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    let k = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1;
    s.get(k).copied()
}

/// x rounded up to two significant digits (a clip a person would write down).
fn round_up_2_significant(x: f64) -> f64 {
    let p = 10f64.powi(x.log10().floor() as i32 - 1);
    (x / p).ceil() * p
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lever is named only if it would lower the bound: at the trivial bound (every option
    /// predicting 1·C) none is, though the best one would otherwise always be named.
    #[test]
    fn only_levers_that_lower_the_bound_are_named() {
        let lever = |name, raw: f64| (name, raw, format!("{name} {raw}"));
        let stuck = vec![lever("more_episodes", 5e5), lever("better_network", 5e5)];
        assert_eq!(kept_levers(stuck.clone(), 5e5, None), (vec![], vec![]));
        // … unless some number of episodes reaches the target: then more episodes are named.
        assert_eq!(kept_levers(stuck, 5e5, Some(660)).0, ["more_episodes"]);
        let helps = vec![
            lever("more_episodes", 3e5),
            lever("smaller_clip", 4.8e5),
            lever("better_network", 4.9e5),
        ];
        let (named, advice) = kept_levers(helps, 5e5, None);
        assert_eq!(named, ["more_episodes", "better_network"]);
        assert_eq!(advice.len(), 2);
    }

    /// A perfect predictor's test-set floor is 1 − δ^{1/n}, and the episodes needed for a
    /// target shrink the floor to it (floor(s·n) at the returned scale ≤ target).
    #[test]
    fn floor_and_episodes_needed_are_consistent() {
        let r = Recipe::TestSet {
            loss: 0.004,
            n: 50,
            delta: 0.025,
        };
        let floor = r.bound(1.0, true).unwrap();
        assert!((floor - (1.0 - 0.025f64.powf(1.0 / 50.0))).abs() < 1e-9);
        let b = r.bound(1.0, false).unwrap();
        let s = r.scale_for(b / 2.0).unwrap().unwrap();
        assert!(s > 1.0);
        assert!(r.bound(s, false).unwrap() <= b / 2.0 + 1e-12);
        assert!(r.bound(s / 1.01, false).unwrap() > b / 2.0);
        // Below the measured loss no scale helps.
        assert_eq!(r.scale_for(0.003).unwrap(), None);
    }

    #[test]
    fn clips_round_up_and_quantiles_rank() {
        assert_eq!(round_up_2_significant(12_345.0), 13_000.0);
        assert_eq!(percentile(&[3.0, 1.0, 2.0, 4.0], 0.5), Some(2.0));
        assert_eq!(percentile(&[], 0.5), None);
    }
}
