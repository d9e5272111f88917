//! Bound-pass measurements: per-point loss draws of a posterior, their unit values
//! (per episode or per step), and the ingredients of a PAC-Bayes-kl or split-kl statement
//! (the MC means and the spread of paired draws behind them).

use std::ops::Range;

use super::super::CertifyError;
use super::super::config::SampleUnit;
use super::super::problem::Problem;
use super::fit_err;
use crate::bounds::mc::draw_pairs;
use crate::bounds::{Segments, StageMeasure};
use crate::fit::{Posterior, clipped_loss};

/// What the bound pass measured for one statement under one sample unit.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct UnitMeasure {
    /// Units n in U_t.
    pub(super) n: usize,
    /// Independent evaluations n·m behind the MC means.
    pub(super) draws: usize,
    /// Stage `First`: MC mean loss; stage `Excess`: segment means of Δ.
    pub(super) measure: StageMeasure,
}

/// The squared error (f − G)² of a prediction f (f32) and a target G, in f64.
pub(super) fn squared_error(pred: f32, target: f64) -> f64 {
    let e = pred as f64 - target;
    e * e
}

/// Clipped squared loss on the \[0,1\] scale, in f64: [`clipped_loss`] of
/// [`squared_error`].
pub(super) fn loss01(pred: f32, target: f64, clip: f64) -> f64 {
    clipped_loss(squared_error(pred, target), clip)
}

/// Units of a sample: the number of episodes or of kept steps in `eps`.
pub(super) fn units(problem: &Problem, eps: Range<usize>, unit: SampleUnit) -> usize {
    match unit {
        SampleUnit::Episode => eps.len(),
        SampleUnit::Transition => problem.pair_range(eps).len(),
    }
}

/// Per-point loss draws ℓ_{d,i} of `post` on the pairs of `eps` (m draws, row = draw).
pub(super) fn loss_draws(
    post: &Posterior,
    problem: &Problem,
    eps: Range<usize>,
    m: usize,
    seed: u64,
    clip: f64,
) -> Result<Vec<f64>, CertifyError> {
    let out = post
        .sample_outputs(problem.x_of(eps.clone()), m, seed)
        .map_err(fit_err)?;
    let y = problem.y_of(eps);
    let n = y.len();
    Ok(out
        .iter()
        .enumerate()
        .map(|(k, &p)| loss01(p, y[k % n], clip))
        .collect())
}

/// Unit values of per-point draws `v` (m × n_pairs, row = draw) under `unit`: every (draw,
/// step) value for `transition`; per (draw, episode) the mean over the episode's kept steps
/// for `episode`.
pub(super) fn unit_values(
    v: &[f64],
    problem: &Problem,
    eps: Range<usize>,
    unit: SampleUnit,
) -> Vec<f64> {
    match unit {
        SampleUnit::Transition => v.to_vec(),
        SampleUnit::Episode => {
            let base = problem.pair_offsets[eps.start];
            let n = problem.pair_range(eps.clone()).len();
            let m = v.len() / n.max(1);
            let mut out = Vec::with_capacity(m * eps.len());
            for d in 0..m {
                let row = &v[d * n..(d + 1) * n];
                for e in eps.clone() {
                    let r = problem.pair_range(e..e + 1);
                    let s = &row[r.start - base..r.end - base];
                    out.push(s.iter().sum::<f64>() / s.len() as f64);
                }
            }
            out
        }
    }
}

pub(super) fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

pub(super) fn measure_loss(
    v: &[f64],
    problem: &Problem,
    eps: Range<usize>,
    unit: SampleUnit,
) -> UnitMeasure {
    let u = unit_values(v, problem, eps.clone(), unit);
    let n = units(problem, eps, unit);
    UnitMeasure {
        n,
        draws: u.len(),
        measure: StageMeasure::Loss {
            loss: mean(&u).clamp(0.0, 1.0),
            pairs: draw_pairs(&u, n),
        },
    }
}

/// Split-kl ingredients of the excess loss Δ on U_t under `unit`.
///
/// The segment values are taken per step, Z_j(Δ_s) = clip((Δ_s − b_{j−1})/α_j, 0, 1), and
/// then averaged within the unit: V_j = mean_s Z_j(Δ_s) ∈ \[0,1\]. Since Δ_s = b_0 + Σ_j α_j
/// Z_j(Δ_s) exactly, the unit's excess loss is b_0 + Σ_j α_j V_j, which is all split-kl
/// needs; and V_j is linear in the per-step values, so per-step independent posterior draws
/// (local reparameterization) estimate E_{ρ_t×ρ_{t−1}} V_j without bias also for episode
/// units (clipping the episode mean of independently drawn steps would not).
pub(super) fn measure_excess(
    delta: &[f64],
    problem: &Problem,
    eps: Range<usize>,
    unit: SampleUnit,
    segments: &Segments,
) -> UnitMeasure {
    let k = segments.k();
    let n = units(problem, eps.clone(), unit);
    let mut components = Vec::with_capacity(k);
    let mut pairs = Some(Vec::with_capacity(k));
    let mut draws = 0;
    for j in 0..k {
        let z: Vec<f64> = delta
            .iter()
            .map(|&d| segments.decompose(d).nth(j).unwrap_or(0.0))
            .collect();
        let u = unit_values(&z, problem, eps.clone(), unit);
        draws = u.len();
        components.push(mean(&u).clamp(0.0, 1.0));
        pairs = pairs.zip(draw_pairs(&u, n)).map(|(mut v, p)| {
            v.push(p);
            v
        });
    }
    UnitMeasure {
        n,
        draws,
        measure: StageMeasure::Excess { components, pairs },
    }
}
