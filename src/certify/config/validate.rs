//! Range checks of a resolved [`Config`]: every value a certificate can be computed from,
//! each refusal a [`ConfigError::BadValue`] naming the key. Closed sets of values (the enums
//! of [`super::choices`]) are checked when they are parsed, not here.

use super::{Config, ConfigError, Result};
use crate::certify::show::shortest;

pub(in crate::certify) fn bad(key: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::BadValue {
        key: key.into(),
        reason: reason.into(),
    }
}

fn in_open_unit(key: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 && v < 1.0 {
        Ok(())
    } else {
        Err(bad(key, format!("{} is not in (0, 1)", shortest(v))))
    }
}

/// Every range check of a resolved config, in the order the keys are documented.
pub(super) fn validate(c: &Config) -> Result<()> {
    validate_selection(c)?;
    validate_confidence(c)?;
    validate_shares(c)?;
    validate_schedule(c)?;
    validate_declared(c)?;
    validate_order_key(c)?;
    validate_model(c)
}

/// The smallest δ, δ_mc or policy δ accepted: the confidence 1 − δ (− δ_mc) a certificate
/// states must be below 1 in double precision, where steps below 1 are 1.1e-16 (re-probe: at
/// δ = δ_mc = 1e-300 every confidence read 1, "with probability ≥ 1", and two certificates
/// at 1e-300 and 5e-300 stated one confidence), and far below any confidence that says more
/// than the trivial bound. The budgets' shares over candidates, stages and statements stay
/// far above the point where they underflow.
const MIN_DELTA: f64 = 1e-15;

/// The smallest share of δ or δ_mc a candidate may get (`selection.*` × δ): its own splits
/// (over stages and halves, a factor of a few hundred at most) stay normal floats, above
/// f64's 2.2e-308.
const MIN_SHARE: f64 = 1e-304;

/// The largest learning rate (`train.lr`, `train.prior_lr`): 10 fitted the example, 1000
/// diverged after the service's `202`.
const MAX_LR: f64 = 10.0;

/// The smallest learning rate: the network trains in f32, where 5e-324 is 0 and anything
/// below ≈ 1.2e-38 is subnormal, so a certificate recorded a positive rate that moved
/// nothing (re-probe). 1e-30 is far below any rate that trains and far above f32's floor.
const MIN_LR: f64 = 1e-30;

fn a_delta(key: &str, v: f64) -> Result<()> {
    in_open_unit(key, v)?;
    if v < MIN_DELTA {
        return Err(bad(
            key,
            format!(
                "{} is below {}: the confidence 1 − δ would read 1 in double precision, a \
                 certainty no bound states (and the bound at such a confidence is the trivial \
                 one)",
                shortest(v),
                shortest(MIN_DELTA)
            ),
        ));
    }
    Ok(())
}

/// Each candidate's part of δ and δ_mc (its `selection.*` share times them) stays above
/// [`MIN_SHARE`]; checked once δ and δ_mc are known to be valid.
fn validate_shares(c: &Config) -> Result<()> {
    let weights = selection_shares(c);
    // A share is a candidate's part of δ (and, for a network, of δ_mc): one so small that
    // it underflows made the bound's ε infinite after the fits (probe: 1e-320).
    for (key, v) in weights.iter().filter(|(_, v)| *v > 0.0) {
        let smallest = c.delta.min(c.delta_mc);
        if v * smallest < MIN_SHARE {
            return Err(bad(
                key,
                format!(
                    "a share of {} times min(δ, δ_mc) = {} is {}, below {}, where shares \
                     underflow: give 0 (no such candidate) or at least {}",
                    shortest(*v),
                    shortest(smallest),
                    shortest(v * smallest),
                    shortest(MIN_SHARE),
                    shortest(least_share(smallest))
                ),
            ));
        }
    }
    Ok(())
}

/// The least share s with s·`smallest` ≥ [`MIN_SHARE`] in floating point: MIN_SHARE/smallest
/// rounded, stepped up while the product rounds below (re-probe: for about 0.1 % of δ the
/// suggested `1e-304/δ` was itself refused).
fn least_share(smallest: f64) -> f64 {
    let mut s = MIN_SHARE / smallest;
    while s * smallest < MIN_SHARE {
        s = s.next_up();
    }
    s
}

/// δ, δ_mc, γ, the policy statements' δ and α, the discount.
fn validate_confidence(c: &Config) -> Result<()> {
    a_delta("delta", c.delta)?;
    a_delta("delta_mc", c.delta_mc)?;
    if c.delta + c.delta_mc >= 1.0 {
        return Err(bad(
            "delta",
            format!("delta + delta_mc = {} must be < 1", c.delta + c.delta_mc),
        ));
    }
    in_open_unit("excess_gamma", c.excess_gamma)?;
    a_delta("policy.delta", c.policy.delta)?;
    if c.policy.delta >= 0.5 {
        return Err(bad(
            "policy.delta",
            format!(
                "{} is not below 1/2 (0.5): the Anderson and CVaR bounds use the DKW \
                 inequality with Massart's constant, proved for δ ≤ 1/2, and the boundary \
                 itself is refused too",
                shortest(c.policy.delta)
            ),
        ));
    }
    if !(c.policy.cvar_alpha > 0.0 && c.policy.cvar_alpha <= 1.0) {
        return Err(bad(
            "policy.cvar_alpha",
            format!("{} is not in (0, 1]", shortest(c.policy.cvar_alpha)),
        ));
    }
    if !(c.discount.is_finite() && c.discount > 0.0 && c.discount <= 1.0) {
        return Err(bad(
            "discount",
            format!("{} is not in (0, 1]", shortest(c.discount)),
        ));
    }
    Ok(())
}

/// `order_key`: 64 hex digits, and only where the order is drawn (`shuffled`).
fn validate_order_key(c: &Config) -> Result<()> {
    let Some(key) = &c.order_key else {
        return Ok(());
    };
    if crate::certify::order::parse_key(key).is_none() {
        return Err(bad(
            "order_key",
            format!(
                "`{}` is not 64 hexadecimal digits (a certificate's config.order_key)",
                key.chars().take(80).collect::<String>()
            ),
        ));
    }
    if c.episode_order == super::EpisodeOrder::Given {
        return Err(bad(
            "order_key",
            "a key draws the shuffled order; with episode_order=given the file's order is read",
        ));
    }
    Ok(())
}

/// The stages, the work caps, stride, draws, segments, `bound_start` and the portions.
fn validate_schedule(c: &Config) -> Result<()> {
    if c.stages == 0 {
        return Err(bad("stages", "T = 0: at least one portion is needed"));
    }
    crate::certify::cost::check_caps(c)?;
    if c.stride == 0 {
        return Err(bad("stride", "must be ≥ 1"));
    }
    if c.mc_draws == 0 {
        return Err(bad("mc_draws", "must be ≥ 1"));
    }
    if c.excess_segments == 0 {
        return Err(bad("excess_segments", "must be ≥ 1"));
    }
    if c.bound_start == 0 || c.bound_start > c.stages {
        return Err(bad(
            "bound_start",
            format!(
                "{} is outside 1..={} (the stages T)",
                c.bound_start, c.stages
            ),
        ));
    }
    let p = &c.portions;
    if p.is_empty() || p.iter().any(|f| !f.is_finite()) || p.windows(2).any(|w| w[1] <= w[0]) {
        return Err(bad(
            "portions",
            format!("{p:?}: cumulative fractions must increase strictly"),
        ));
    }
    if p[0] <= 0.0 || (p[p.len() - 1] - 1.0).abs() > 1e-12 {
        return Err(bad(
            "portions",
            format!("{p:?}: fractions must lie in (0, 1] and end at 1.0"),
        ));
    }
    Ok(())
}

/// The declared facts: the clip C, the return range, the time limit (and the time feature
/// that needs it).
fn validate_declared(c: &Config) -> Result<()> {
    if let Some(clip) = c.loss.clip
        && !(clip.is_finite() && clip > 0.0)
    {
        return Err(bad(
            "loss.clip",
            format!("{}: the clip C must be a finite number > 0", shortest(clip)),
        ));
    }
    if let Some([lo, hi]) = c.return_range
        && !(lo.is_finite() && hi.is_finite() && hi > lo && (hi - lo).is_finite())
    {
        return Err(bad(
            "return_range",
            format!(
                "[{}, {}]: need finite R_min < R_max with a finite width R_max − R_min",
                shortest(lo),
                shortest(hi)
            ),
        ));
    }
    if c.time_feature && c.time_limit.is_none() {
        return Err(ConfigError::Missing {
            key: "time_limit".into(),
            why: "time_feature needs the episode time limit; declare it with --set time_limit=N \
                  or the upload's metadata max_episode_steps (it is never inferred from the data)"
                .into(),
        });
    }
    if c.time_limit == Some(0) {
        return Err(bad("time_limit", "must be ≥ 1"));
    }
    Ok(())
}

/// The network's layers and the training settings.
fn validate_model(c: &Config) -> Result<()> {
    if c.model.hidden.is_empty() || c.model.hidden.contains(&0) {
        return Err(bad(
            "model.hidden",
            format!("{:?}: need ≥ 1 layer, each width ≥ 1", c.model.hidden),
        ));
    }
    for (key, lr) in [
        ("train.lr", c.train.lr),
        ("train.prior_lr", c.train.prior_lr),
    ] {
        if !(lr.is_finite() && (MIN_LR..=MAX_LR).contains(&lr)) {
            return Err(bad(
                key,
                format!(
                    "{} is not from {MIN_LR:e} to {MAX_LR}: Adam moves each parameter by about \
                     lr per step, beyond {MAX_LR} the fit diverges (1000 did on the example), and \
                     below {MIN_LR:e} the network's f32 arithmetic moves nothing",
                    shortest(lr)
                ),
            ));
        }
    }
    if c.train.batch_size == 0 {
        return Err(bad("train.batch_size", "must be ≥ 1"));
    }
    if c.train.patience == 0 {
        return Err(bad("train.patience", "must be ≥ 1"));
    }
    if c.train.statement_patience == 0 {
        return Err(bad("train.statement_patience", "must be ≥ 1"));
    }
    if c.train.epochs == 0 {
        return Err(bad("train.epochs", "must be ≥ 1"));
    }
    if c.train.max_steps == Some(0) {
        return Err(bad("train.max_steps", "must be ≥ 1 (or null for no limit)"));
    }
    if !(c.train.holdout_fraction > 0.0 && c.train.holdout_fraction < 1.0) {
        return Err(bad(
            "train.holdout_fraction",
            format!("{} is not in (0, 1)", shortest(c.train.holdout_fraction)),
        ));
    }
    if let Some(g) = c.train.grad_clip
        && !(g.is_finite() && g > 0.0)
    {
        return Err(bad(
            "train.grad_clip",
            format!("{} must be > 0 (or null for none)", shortest(g)),
        ));
    }
    Ok(())
}

/// The `selection.*` shares of δ, by key.
fn selection_shares(c: &Config) -> [(&'static str, f64); 4] {
    let w = &c.selection;
    [
        ("selection.holdout", w.holdout),
        ("selection.nr_i", w.nr_i),
        ("selection.constant", w.constant),
        ("selection.recursive", w.recursive),
    ]
}

/// `split` in (0, 1), selection weights in [0, 1] summing to at most 1 with at least one
/// positive, a positive finite planning target.
fn validate_selection(c: &Config) -> Result<()> {
    if let Some(f) = c.split {
        in_open_unit("split", f)?;
    }
    let weights = selection_shares(c);
    for (key, v) in weights {
        if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
            return Err(bad(key, format!("{} is not in [0, 1]", shortest(v))));
        }
    }
    let sum: f64 = weights.iter().map(|(_, v)| v).sum();
    if sum > 1.0 + 1e-9 || sum <= 0.0 {
        return Err(bad(
            "selection",
            format!(
                "the shares of δ sum to {sum}: they must be positive and sum to at most 1 (the union bound over the candidates)"
            ),
        ));
    }
    if let Some(t) = c.planning.target
        && !(t.is_finite() && t > 0.0)
    {
        return Err(bad(
            "planning.target",
            format!("{} is not a positive number", shortest(t)),
        ));
    }
    Ok(())
}
