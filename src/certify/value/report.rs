//! What the certificate's `value_risk` and `baselines` sections hold, and the recursion's
//! statements computed from a fitted chain's measurements.

use serde::Serialize;

use super::super::CertifyError;
use super::super::config::{Config, Method, SampleUnit};
use super::chain::ChainFit;
use super::planning::Planning;
use super::select::Candidate;
use crate::bounds::{self, Segments, StageInput};

/// The measured ingredients of a portion's statement, on the \[0,1\] scale.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Empirical {
    /// Stage 1: MC estimate of the posterior's loss on U_t.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// Stage 1: after the MC correction.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loss_mc_upper: Option<f64>,
    /// Stage t ≥ 2: segment means of the excess loss.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub components: Option<Vec<f64>>,
    /// Stage t ≥ 2: after the MC correction.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub components_mc_upper: Option<Vec<f64>>,
    /// Segment edges b_0..b_K.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub edges: Option<Vec<f64>>,
    /// How each MC correction was made (`loss_mc_upper`, or each of `components_mc_upper`
    /// in order): see [`McReport`].
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub mc: Vec<McReport>,
}

/// One MC correction (`bounds::mc::mc_upper_paired`): with one draw per unit the kl-Chernoff
/// bound at the statement's δ_mc (for a segment, δ_mc/K); with paired draws the smaller of
/// the kl bound at half of it and an empirical Bernstein bound whose variance bound comes
/// from the pairs (a quarter each).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct McReport {
    /// Independent pairs of draws of one unit, n·⌊m/2⌋ (0 with one draw per unit).
    pub pairs: usize,
    /// Mean of (X_a − X_b)²/2 over the pairs (null without pairs).
    pub mean_half_sq_diff: Option<f64>,
    /// The kl-Chernoff bound.
    pub kl: f64,
    /// The empirical Bernstein bound (null without pairs).
    pub bernstein: Option<f64>,
    /// The bound on the draws' mean variance it used (null without pairs).
    pub variance_upper: Option<f64>,
}

impl McReport {
    fn of(c: &bounds::mc::McUpper, pairs: Option<bounds::mc::DrawPairs>) -> McReport {
        McReport {
            pairs: pairs.map_or(0, |p| p.pairs),
            mean_half_sq_diff: pairs.map(|p| p.mean_half_sq_diff),
            kl: c.kl,
            bernstein: c.bernstein,
            variance_upper: c.variance_upper,
        }
    }
}

/// One statement of the chain, with everything needed to recompute B_t.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PortionReport {
    /// Stage index t (1-based, over all portions).
    pub index: usize,
    /// Episodes [from, to) of the bound sample U_t.
    pub episodes: [usize; 2],
    /// Kept steps of S_t used to train (the early-stopping holdout, which only picks the
    /// epoch, included).
    pub n_train: usize,
    /// Units of U_t in the bound.
    pub n_bound: usize,
    /// Independent MC evaluations (n_bound · mc_draws).
    pub mc_evaluations: usize,
    /// KL(ρ_t‖prior).
    pub kl: f64,
    /// δ of this statement.
    pub delta: f64,
    /// δ_mc of this statement (split over the K segments inside).
    pub delta_mc: f64,
    /// (KL + ln(2√n/δ_t))/n, or (KL + ln(2K√n/δ_t))/n for split-kl.
    pub epsilon: f64,
    /// Measured ingredients.
    pub empirical: Empirical,
    /// E_t (null for the first statement).
    pub e_t: Option<f64>,
    /// B_t.
    pub b_t: f64,
    /// Mean training loss of ρ_t on S_t (from the bound pass).
    pub train_loss: f64,
    /// Epochs trained.
    pub epochs_run: usize,
    /// Epoch whose parameters were kept (0 = the starting point, under early stopping).
    pub best_epoch: usize,
    /// Seconds spent training the stage.
    pub seconds: f64,
}

/// The recursion's inputs of a fitted chain under `unit`: per statement its measured
/// loss or excess components, KL, n and MC evaluations.
pub(super) fn stage_inputs(fit: &ChainFit, unit: SampleUnit) -> Vec<StageInput> {
    fit.statements
        .iter()
        .map(|s| {
            let u = if unit == SampleUnit::Episode {
                &s.episode
            } else {
                &s.transition
            };
            StageInput {
                measure: u.measure.clone(),
                kl: s.kl,
                n: u.n,
                draws: u.draws,
            }
        })
        .collect()
}

/// The chain's statements under `unit` at (δ, δ_mc), split evenly over its statements.
pub(super) fn bound_statements(
    fit: &ChainFit,
    unit: SampleUnit,
    gamma: f64,
    segments: &Segments,
    delta: f64,
    delta_mc: f64,
) -> Result<Vec<PortionReport>, CertifyError> {
    let inputs = stage_inputs(fit, unit);
    let bs = bounds::recursive(&inputs, gamma, segments, delta, Some(delta_mc))?;
    let t = inputs.len() as f64;
    Ok(fit
        .statements
        .iter()
        .zip(inputs.iter().zip(bs))
        .map(|(s, (inp, b))| {
            let (empirical, epsilon) = match (&b.kl_statement, &b.split_statement) {
                (Some(k), _) => (
                    Empirical {
                        loss: Some(k.loss),
                        loss_mc_upper: Some(k.loss_mc_upper),
                        components: None,
                        components_mc_upper: None,
                        edges: None,
                        mc: k
                            .mc
                            .iter()
                            .map(|c| McReport::of(c, loss_pairs(inp)))
                            .collect(),
                    },
                    k.epsilon,
                ),
                (_, Some(sp)) => (
                    Empirical {
                        loss: None,
                        loss_mc_upper: None,
                        components: Some(sp.components.clone()),
                        components_mc_upper: Some(sp.components_mc_upper.clone()),
                        edges: Some(sp.edges.clone()),
                        mc: sp
                            .components_mc
                            .iter()
                            .enumerate()
                            .map(|(j, c)| McReport::of(c, component_pairs(inp, j)))
                            .collect(),
                    },
                    sp.epsilon,
                ),
                _ => unreachable!("every stage has one kind of statement"),
            };
            PortionReport {
                index: s.index,
                episodes: [s.episodes.start, s.episodes.end],
                n_train: s.n_train,
                n_bound: inp.n,
                mc_evaluations: inp.draws,
                kl: s.kl,
                delta: delta / t,
                delta_mc: delta_mc / t,
                epsilon,
                empirical,
                e_t: b.e_t,
                b_t: b.b_t,
                train_loss: s.train_loss,
                epochs_run: s.epochs_run,
                best_epoch: s.best_epoch,
                seconds: s.seconds,
            }
        })
        .collect())
}

/// A baseline's statement: separate from the headline (not union-bounded with it).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Baseline {
    /// Upper bound on the \[0,1\] risk.
    pub bound: f64,
    /// The same times C.
    pub bound_raw: f64,
    /// The measured loss behind it, at the bound's unit.
    pub empirical: f64,
    /// Test risk at the bound's unit (mean of per-episode means at the episode unit), when
    /// test rollouts are given.
    pub test: Option<f64>,
    /// Test risk under both units.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub test_by_unit: Option<ByUnit>,
    /// δ of this statement.
    pub delta: f64,
    /// δ_mc of its Monte-Carlo correction (0 for a deterministic predictor).
    pub delta_mc: f64,
    /// 1 − δ − δ_mc: the confidence of this statement on its own.
    pub confidence: f64,
    /// What it is.
    pub description: String,
}

/// The baselines every certificate reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Baselines {
    /// NR-NI: one posterior on all data against π_0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nr_ni: Option<Baseline>,
    /// NR-I: prior on the prior block (`split`), bound on the rest.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nr_i: Option<Baseline>,
    /// The best constant on the prior block, test-set bound on the rest.
    pub constant: Baseline,
}

/// One number under each sample unit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ByUnit {
    /// Under i.i.d. episodes (per-episode means).
    pub episode: f64,
    /// Under i.i.d. transitions (per-step values).
    pub transition: f64,
}

impl ByUnit {
    /// The number under `unit`.
    pub fn at(&self, unit: SampleUnit) -> f64 {
        match unit {
            SampleUnit::Episode => self.episode,
            SampleUnit::Transition => self.transition,
        }
    }
}

/// A separate statement about ρ_T alone (not part of the headline's union).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LastPortion {
    /// PAC-Bayes-kl bound of ρ_T against ρ_{T−1} on S_T.
    pub bound: f64,
    /// Its δ.
    pub delta: f64,
    /// Its δ_mc.
    pub delta_mc: f64,
    /// 1 − δ − δ_mc.
    pub confidence: f64,
}

/// The certificate's `value_risk` section. Every field describes the headline's predictor
/// (the chosen candidate under `select`/`best`); a field that does not apply to it is null.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ValueRisk {
    /// The method of the headline bound: `holdout`, `nr-i`, `constant`, `recursive`, `nr-ni`.
    pub method: &'static str,
    /// With probability ≥ `confidence`, the headline predictor's risk (\[0,1\] scale, at
    /// `sample_unit`) is at most `bound`.
    pub bound: f64,
    /// bound × C.
    pub bound_raw: f64,
    /// 1 − δ − δ_mc, the budget of the whole headline (all candidates together).
    pub confidence: f64,
    /// δ of the headline (split over the candidates and statements it is made of).
    pub delta: f64,
    /// δ_mc of the headline.
    pub delta_mc: f64,
    /// Which statements share the headline's budget, in words.
    pub union: String,
    /// The measured loss behind the bound on its bound sample, at `sample_unit`.
    pub empirical: f64,
    /// The predictor's loss on the validation episodes it was trained on (the prior block
    /// for `holdout`/`constant`, all of them for a chain), at `sample_unit`.
    pub train: Option<f64>,
    /// The predictor's loss on the test rollouts at `sample_unit` (mean of per-episode means
    /// at the episode unit), when given: an audit of `bound`.
    pub test: Option<f64>,
    /// test × C.
    pub test_raw: Option<f64>,
    /// Test risk under both units.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub test_by_unit: Option<ByUnit>,
    /// ρ_T against ρ_{T−1} on S_T only (R-I only): `last_portion.bound`.
    pub last_portion_bound: Option<f64>,
    /// That separate statement with its own δ and δ_mc.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_portion: Option<LastPortion>,
    /// PAC-Bayes statements of the headline chain, in order (empty for a fixed predictor).
    pub portions: Vec<PortionReport>,
    /// The headline predictor bounded under each unit at the headline's δ (separate
    /// statements).
    pub by_unit: ByUnit,
    /// Under `select`/`best`: every candidate at its share of the budget.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub candidates: Vec<Candidate>,
    /// What would move the bound.
    pub planning: Planning,
}

/// What `value_risk` returns.
pub struct ValueOutcome {
    /// The headline section.
    pub value_risk: ValueRisk,
    /// The baselines.
    pub baselines: Baselines,
    /// Seconds training.
    pub fit_seconds: f64,
    /// Seconds in bound passes.
    pub bound_seconds: f64,
    /// Remarks for the reader.
    pub notes: Vec<String>,
}

/// The split-kl grid of the excess loss: (−γ, 0, 1) for K = 2 (method.md), K equal
/// segments of [−γ, 1] otherwise.
pub(super) fn excess_segments(config: &Config) -> Result<Segments, CertifyError> {
    Ok(match config.excess_segments {
        2 => Segments::excess(config.excess_gamma)?,
        k => Segments::excess_uniform(config.excess_gamma, k)?,
    })
}

pub(super) fn method_name(m: Method) -> &'static str {
    match m {
        Method::Recursive | Method::Best | Method::Select => "recursive",
        Method::NrNi => "nr-ni",
        Method::NrI => "nr-i",
    }
}

pub(super) fn final_bound(statements: &[PortionReport]) -> f64 {
    statements.last().map_or(1.0, |s| s.b_t).clamp(0.0, 1.0)
}

/// The draw pairs behind a first statement's loss.
fn loss_pairs(input: &StageInput) -> Option<bounds::mc::DrawPairs> {
    match &input.measure {
        bounds::StageMeasure::Loss { pairs, .. } => *pairs,
        bounds::StageMeasure::Excess { .. } => None,
    }
}

/// The draw pairs behind segment `j` of a later statement.
fn component_pairs(input: &StageInput, j: usize) -> Option<bounds::mc::DrawPairs> {
    match &input.measure {
        bounds::StageMeasure::Excess { pairs, .. } => {
            pairs.as_ref().and_then(|p| p.get(j).copied())
        }
        bounds::StageMeasure::Loss { .. } => None,
    }
}
