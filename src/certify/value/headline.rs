//! A possible headline evaluated at a budget (δ, δ_mc): a predictor fixed before its bound
//! sample (the network means of a prior block, or a constant) by the kl-Chernoff test-set
//! bound, or a fitted chain by its PAC-Bayes statements; with everything the certificate
//! reports about that predictor (bounds under both units, train and test risks at the unit).

use std::ops::Range;

use super::super::CertifyError;
use super::super::arriving::TestProblem;
use super::super::config::{Config, SampleUnit};
use super::super::problem::Problem;
use super::chain::ChainFit;
use super::fit_err;
use super::measure::{loss_draws, mean, squared_error, unit_values};
use super::report::{
    Baseline, ByUnit, LastPortion, PortionReport, bound_statements, final_bound, stage_inputs,
};
use super::select::{Candidate, CandidateKind, Recipe};
use crate::bounds::{self, Segments, StageMeasure};
use crate::fit::{Posterior, clipped_loss};

/// What every evaluation shares.
pub(super) struct Ctx<'a> {
    pub(super) config: &'a Config,
    pub(super) problem: &'a Problem,
    /// The test problem (possibly still arriving: see `certify::arriving`).
    pub(super) test: TestProblem<'a>,
    pub(super) clip: f64,
    pub(super) segments: Segments,
    /// Seed of the single-draw train/test evaluations of posteriors.
    pub(super) eval_seed: u64,
}

/// One possible headline and what the certificate says about it.
pub(super) struct Headline {
    pub(super) method: &'static str,
    pub(super) kind: CandidateKind,
    pub(super) unit: SampleUnit,
    pub(super) bound: f64,
    pub(super) by_unit: ByUnit,
    pub(super) empirical: f64,
    pub(super) n: usize,
    pub(super) episodes: Range<usize>,
    pub(super) train: Option<f64>,
    pub(super) test: Option<ByUnit>,
    pub(super) portions: Vec<PortionReport>,
    pub(super) last_portion: Option<LastPortion>,
    pub(super) delta: f64,
    pub(super) delta_mc: f64,
    pub(super) recipe: Recipe,
    /// Raw squared errors on the predictor's prior block (planning's clip advice).
    pub(super) train_sq_errors: Option<Vec<f64>>,
}

impl Headline {
    /// This headline as a candidate of a selection.
    pub(super) fn candidate(&self, clip: f64) -> Candidate {
        Candidate {
            method: self.method,
            kind: self.kind,
            delta: self.delta,
            delta_mc: self.delta_mc,
            confidence: 1.0 - self.delta - self.delta_mc,
            bound: self.bound,
            bound_raw: self.bound * clip,
            n: self.n,
            empirical: self.empirical,
            episodes: [self.episodes.start, self.episodes.end],
            chosen: false,
            portions: self.portions.clone(),
        }
    }

    /// This headline as a baseline statement.
    pub(super) fn baseline(&self, clip: f64, description: String) -> Baseline {
        Baseline {
            bound: self.bound,
            bound_raw: self.bound * clip,
            empirical: self.empirical,
            test: self.test.map(|t| t.at(self.unit)),
            test_by_unit: self.test,
            delta: self.delta,
            delta_mc: self.delta_mc,
            confidence: 1.0 - self.delta - self.delta_mc,
            description,
        }
    }
}

/// A predictor fixed before its bound sample.
pub(super) enum Fixed<'a> {
    /// The posterior means of a prior fitted on the prior block (deterministic).
    Network(&'a Posterior),
    /// A constant.
    Constant(f64),
}

impl Fixed<'_> {
    fn predictions(&self, problem: &Problem, eps: Range<usize>) -> Result<Vec<f32>, CertifyError> {
        match self {
            Fixed::Network(p) => p.predict_mean(problem.x_of(eps)).map_err(fit_err),
            Fixed::Constant(c) => Ok(vec![*c as f32; problem.pair_range(eps).len()]),
        }
    }

    /// Raw squared errors (f − G)² on the kept steps of `eps`.
    fn sq_errors(&self, problem: &Problem, eps: Range<usize>) -> Result<Vec<f64>, CertifyError> {
        let pred = self.predictions(problem, eps.clone())?;
        Ok(squared_errors(&pred, problem.y_of(eps)))
    }

    /// Per-point \[0,1\] losses min((f − G)², C)/C on the kept steps of `eps`.
    fn losses(
        &self,
        problem: &Problem,
        eps: Range<usize>,
        clip: f64,
    ) -> Result<Vec<f64>, CertifyError> {
        Ok(clipped(&self.sq_errors(problem, eps)?, clip))
    }
}

/// (f − G)² per point, by `measure::squared_error` (the one `loss01` clips).
fn squared_errors(pred: &[f32], y: &[f64]) -> Vec<f64> {
    pred.iter()
        .zip(y)
        .map(|(&p, &g)| squared_error(p, g))
        .collect()
}

/// min(e², C)/C per point ([`clipped_loss`]): the \[0,1\] loss of squared errors `sq`.
fn clipped(sq: &[f64], clip: f64) -> Vec<f64> {
    sq.iter().map(|&e2| clipped_loss(e2, clip)).collect()
}

/// Means of per-point values `v` on `eps` under both units.
fn unit_means(v: &[f64], problem: &Problem, eps: Range<usize>) -> ByUnit {
    ByUnit {
        episode: mean(&unit_values(v, problem, eps.clone(), SampleUnit::Episode)),
        transition: mean(&unit_values(v, problem, eps, SampleUnit::Transition)),
    }
}

/// A fixed predictor's test-set statement on episodes `prior_end..E` at δ: with
/// probability ≥ 1 − δ, L ≤ kl⁻¹⁺(L̂, ln(1/δ)/n), L̂ the mean of the n unit losses (the
/// predictor was chosen from episodes `0..prior_end` only, so the n units are i.i.d. given
/// it). No MC correction: the predictor is deterministic.
pub(super) fn fixed_headline(
    ctx: &Ctx<'_>,
    method: &'static str,
    predictor: Fixed<'_>,
    prior_end: usize,
    delta: f64,
) -> Result<Headline, CertifyError> {
    let (problem, clip, unit) = (ctx.problem, ctx.clip, ctx.config.sample_unit);
    let eps = prior_end..problem.episodes();
    let losses = predictor.losses(problem, eps.clone(), clip)?;
    let bound_at = |u: SampleUnit| -> Result<(f64, f64, usize), CertifyError> {
        let values = unit_values(&losses, problem, eps.clone(), u);
        let q = mean(&values).clamp(0.0, 1.0);
        Ok((
            q,
            bounds::mean_upper_kl(q, values.len(), delta)?,
            values.len(),
        ))
    };
    let (q, bound, n) = bound_at(unit)?;
    let by_unit = ByUnit {
        episode: bound_at(SampleUnit::Episode)?.1,
        transition: bound_at(SampleUnit::Transition)?.1,
    };
    let train_sq_errors = predictor.sq_errors(problem, 0..prior_end)?;
    let train_losses = clipped(&train_sq_errors, clip);
    let train = unit_means(&train_losses, problem, 0..prior_end).at(unit);
    let test = ctx
        .test
        .problem()?
        .map(|t| -> Result<ByUnit, CertifyError> {
            let l = predictor.losses(t, 0..t.episodes(), clip)?;
            Ok(unit_means(&l, t, 0..t.episodes()))
        })
        .transpose()?;
    Ok(Headline {
        method,
        kind: CandidateKind::TestSet,
        unit,
        bound,
        by_unit,
        empirical: q,
        n,
        episodes: eps,
        train: Some(train),
        test,
        portions: Vec::new(),
        last_portion: None,
        delta,
        delta_mc: 0.0,
        recipe: Recipe::TestSet { loss: q, n, delta },
        train_sq_errors: Some(train_sq_errors),
    })
}

/// What the certificate reports about a fitted chain's final posterior whatever δ it is
/// stated at: its risks at both units on all validation episodes and on the test rollouts
/// (one draw per point), and the squared errors of its means on the chain's prior block.
pub(super) struct ChainEval {
    train: ByUnit,
    test: Option<ByUnit>,
    train_sq_errors: Option<Vec<f64>>,
}

/// Evaluate `fit`'s final posterior once (shared by its baseline and candidate statements).
pub(super) fn evaluate_chain(ctx: &Ctx<'_>, fit: &ChainFit) -> Result<ChainEval, CertifyError> {
    let (problem, clip) = (ctx.problem, ctx.clip);
    let post = &fit.final_posterior;
    let all = 0..problem.episodes();
    let train_draws = loss_draws(post, problem, all.clone(), 1, ctx.eval_seed, clip)?;
    let test = ctx
        .test
        .problem()?
        .map(|t| -> Result<ByUnit, CertifyError> {
            let l = loss_draws(post, t, 0..t.episodes(), 1, ctx.eval_seed, clip)?;
            Ok(unit_means(&l, t, 0..t.episodes()))
        })
        .transpose()?;
    let train_sq_errors = match &fit.block_prior {
        Some(_) if fit.prior_end > 0 => {
            let pred = post
                .predict_mean(problem.x_of(0..fit.prior_end))
                .map_err(fit_err)?;
            Some(squared_errors(&pred, problem.y_of(0..fit.prior_end)))
        }
        _ => None,
    };
    Ok(ChainEval {
        train: unit_means(&train_draws, problem, all),
        test,
        train_sq_errors,
    })
}

/// A fitted chain's statements at (δ, δ_mc) (split evenly over its statements); `method` is
/// the chain's name.
pub(super) fn chain_headline(
    ctx: &Ctx<'_>,
    method: &'static str,
    fit: &ChainFit,
    eval: &ChainEval,
    delta: f64,
    delta_mc: f64,
) -> Result<Headline, CertifyError> {
    let config = ctx.config;
    let (unit, gamma) = (config.sample_unit, config.excess_gamma);
    let other = match unit {
        SampleUnit::Episode => SampleUnit::Transition,
        SampleUnit::Transition => SampleUnit::Episode,
    };
    let portions = bound_statements(fit, unit, gamma, &ctx.segments, delta, delta_mc)?;
    let bound = final_bound(&portions);
    let other_bound = final_bound(&bound_statements(
        fit,
        other,
        gamma,
        &ctx.segments,
        delta,
        delta_mc,
    )?);
    let by_unit = match unit {
        SampleUnit::Episode => ByUnit {
            episode: bound,
            transition: other_bound,
        },
        SampleUnit::Transition => ByUnit {
            episode: other_bound,
            transition: bound,
        },
    };
    let last = portions.last();
    let last_portion = last_portion_bound(fit, unit, delta, delta_mc)?;
    Ok(Headline {
        method,
        kind: CandidateKind::PacBayes,
        unit,
        bound,
        by_unit,
        empirical: fit.final_empirical[usize::from(unit == SampleUnit::Transition)],
        n: last.map_or(0, |p| p.n_bound),
        episodes: last.map_or(0..0, |p| p.episodes[0]..p.episodes[1]),
        train: Some(eval.train.at(unit)),
        test: eval.test,
        recipe: Recipe::Chain {
            inputs: stage_inputs(fit, unit),
            gamma,
            segments: ctx.segments.clone(),
            delta,
            delta_mc,
        },
        portions,
        last_portion,
        delta,
        delta_mc,
        train_sq_errors: eval.train_sq_errors.clone(),
    })
}

/// The last-portion bound of `fit` under `unit` (ρ_T against ρ_{T−1} on S_T alone, a
/// separate PAC-Bayes-kl statement at its own δ and δ_mc), when the chain has one.
fn last_portion_bound(
    fit: &ChainFit,
    unit: SampleUnit,
    delta: f64,
    delta_mc: f64,
) -> Result<Option<LastPortion>, CertifyError> {
    let Some((kl, ep, tr)) = &fit.last_portion else {
        return Ok(None);
    };
    let u = if unit == SampleUnit::Episode { ep } else { tr };
    let StageMeasure::Loss { loss, pairs } = u.measure else {
        return Ok(None);
    };
    let bound = bounds::kl_statement((loss, pairs), *kl, u.n, u.draws, delta, Some(delta_mc))?;
    Ok(Some(LastPortion {
        bound: bound.bound,
        delta,
        delta_mc,
        confidence: 1.0 - delta - delta_mc,
    }))
}
