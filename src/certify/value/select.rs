//! Headline selection: the candidates of `method = select` (and `best`), each stated at a
//! share of δ and δ_mc fixed before any bound data is seen; the headline is the smallest.
//!
//! Validity: candidate k's statement fails with probability ≤ δ_k + δ_mc,k. With
//! Σ_k δ_k ≤ δ and Σ_k δ_mc,k ≤ δ_mc, all candidates hold at once with probability
//! ≥ 1 − δ − δ_mc (union bound), so in particular the smallest does, whichever it is.

use serde::Serialize;

use super::super::CertifyError;
use super::super::config::{Config, Method};
use super::report::PortionReport;
use crate::bounds::mc::DrawPairs;
use crate::bounds::{self, Segments, StageInput, StageMeasure};

/// The kinds of headline candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum CandidateKind {
    /// A predictor fixed before its bound sample (network means or a constant): kl-Chernoff
    /// test-set bound kl⁻¹⁺(L̂, ln(1/δ_k)/n).
    #[serde(rename = "test_set")]
    TestSet,
    /// A PAC-Bayes chain (one statement for NR-I, several for R-I).
    #[serde(rename = "pac_bayes")]
    PacBayes,
}

/// One candidate's statement at its share of the budget.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    /// `holdout`, `nr-i`, `constant` or `recursive`.
    pub method: &'static str,
    /// How it is bounded.
    pub kind: CandidateKind,
    /// Its δ_k = w_k·δ.
    pub delta: f64,
    /// Its δ_mc,k (0 for deterministic predictors).
    pub delta_mc: f64,
    /// 1 − δ_k − δ_mc,k: the confidence of this statement on its own.
    pub confidence: f64,
    /// Bound on the \[0,1\] scale.
    pub bound: f64,
    /// bound × C.
    pub bound_raw: f64,
    /// Units n of its (last) bound sample.
    pub n: usize,
    /// Measured loss behind it at the bound's unit (the last statement's, for a chain).
    pub empirical: f64,
    /// Episodes [from, to) of its (last) bound sample.
    pub episodes: [usize; 2],
    /// Whether it is the headline.
    pub chosen: bool,
    /// The chain's statements (PAC-Bayes candidates), to recompute `bound` from.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub portions: Vec<PortionReport>,
}

/// The budget of each candidate: (δ_k, δ_mc,k), or `None` when it is not a candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Budget {
    pub(super) holdout: Option<(f64, f64)>,
    pub(super) nr_i: Option<(f64, f64)>,
    pub(super) constant: Option<(f64, f64)>,
    pub(super) recursive: Option<(f64, f64)>,
}

impl Budget {
    /// The split of δ and δ_mc that `config.method` declares:
    /// - `select`: δ_k = w_k·δ; the stochastic candidates (NR-I, R-I) share δ_mc in
    ///   proportion to their weights, the deterministic ones need none;
    /// - `best`: NR-I, R-I and the constant at δ/3 and δ_mc/3 each (method.md);
    /// - a single method: all of δ and δ_mc for it.
    pub(super) fn of(config: &Config) -> Budget {
        let (d, dm) = (config.delta, config.delta_mc);
        let none = Budget {
            holdout: None,
            nr_i: None,
            constant: None,
            recursive: None,
        };
        match config.method {
            Method::Select => {
                let w = &config.selection;
                let stochastic = w.nr_i + w.recursive;
                let mc = |wk: f64| {
                    if stochastic > 0.0 {
                        dm * wk / stochastic
                    } else {
                        0.0
                    }
                };
                let some = |wk: f64, mck: f64| (wk > 0.0).then_some((wk * d, mck));
                Budget {
                    holdout: some(w.holdout, 0.0),
                    nr_i: some(w.nr_i, mc(w.nr_i)),
                    constant: some(w.constant, 0.0),
                    recursive: some(w.recursive, mc(w.recursive)),
                }
            }
            Method::Best => {
                let third = Some((d / 3.0, dm / 3.0));
                Budget {
                    nr_i: third,
                    constant: third,
                    recursive: third,
                    ..none
                }
            }
            Method::Recursive => Budget {
                recursive: Some((d, dm)),
                ..none
            },
            Method::NrI => Budget {
                nr_i: Some((d, dm)),
                ..none
            },
            Method::NrNi => none,
        }
    }

    /// The δ a chain of `method` is trained against: the δ it will be stated at.
    pub(super) fn train_delta(&self, method: Method, config: &Config) -> f64 {
        let share = match method {
            Method::Recursive => self.recursive,
            Method::NrI => self.nr_i,
            _ => None,
        };
        share.map_or(config.delta, |(d, _)| d)
    }
}

/// Largest sample size per statement that planning evaluates a chain at.
pub(super) const PLANNING_MAX_UNITS: f64 = 5e4;

/// How a candidate's bound is computed from its ingredients, so that it can be recomputed
/// at other sample sizes (planning) or for a perfect predictor (the floor).
#[derive(Debug, Clone)]
pub(super) enum Recipe {
    /// kl⁻¹⁺(loss, ln(1/δ)/n).
    TestSet { loss: f64, n: usize, delta: f64 },
    /// The recursion of `bounds::recursive` over the chain's statements.
    Chain {
        inputs: Vec<StageInput>,
        gamma: f64,
        segments: Segments,
        delta: f64,
        delta_mc: f64,
    },
}

impl Recipe {
    /// The bound with every sample size multiplied by `scale` (the measured losses and KLs
    /// held fixed); with `perfect`, for a predictor whose losses are all 0 at KL 0 (the
    /// floor: what no predictor can beat at this n and δ).
    pub(super) fn bound(&self, scale: f64, perfect: bool) -> Result<f64, CertifyError> {
        self.bound_with(scale, if perfect { 0.0 } else { 1.0 })
    }

    /// The bound at sample sizes × `scale` with every measured loss × `loss_factor`
    /// (clamped to 1; the excess terms of later statements kept); `loss_factor = 0` is the
    /// perfect predictor (losses and excess losses 0, KL 0).
    pub(super) fn bound_with(&self, scale: f64, loss_factor: f64) -> Result<f64, CertifyError> {
        let scaled = |n: usize| ((n as f64 * scale).round() as usize).max(1);
        let perfect = loss_factor == 0.0;
        let factor = |q: f64| (q * loss_factor).clamp(0.0, 1.0);
        Ok(match self {
            Recipe::TestSet { loss, n, delta } => {
                bounds::mean_upper_kl(factor(*loss), scaled(*n), *delta)?
            }
            Recipe::Chain {
                inputs,
                gamma,
                segments,
                delta,
                delta_mc,
            } => {
                let zero_excess: Vec<f64> = segments.decompose(0.0).collect();
                let inputs: Vec<StageInput> = inputs
                    .iter()
                    .map(|s| StageInput {
                        measure: match (&s.measure, perfect) {
                            (StageMeasure::Loss { loss, pairs }, _) => StageMeasure::Loss {
                                loss: factor(*loss),
                                pairs: pairs.map(|p| scale_pairs(p, loss_factor, scaled)),
                            },
                            (StageMeasure::Excess { pairs, .. }, true) => StageMeasure::Excess {
                                components: zero_excess.clone(),
                                pairs: pairs.as_ref().map(|v| {
                                    v.iter().map(|&p| scale_pairs(p, 0.0, scaled)).collect()
                                }),
                            },
                            (StageMeasure::Excess { components, pairs }, false) => {
                                StageMeasure::Excess {
                                    components: components.clone(),
                                    pairs: pairs.as_ref().map(|v| {
                                        v.iter().map(|&p| scale_pairs(p, 1.0, scaled)).collect()
                                    }),
                                }
                            }
                        },
                        kl: if perfect { 0.0 } else { s.kl },
                        n: scaled(s.n),
                        draws: scaled(s.draws),
                    })
                    .collect();
                let b = bounds::recursive(&inputs, *gamma, segments, *delta, Some(*delta_mc))?;
                b.last().map_or(1.0, |s| s.b_t)
            }
        }
        .clamp(0.0, 1.0))
    }

    /// The largest scale planning considers: 10⁶ for a test-set statement; for a chain, so
    /// far that no statement exceeds [`PLANNING_MAX_UNITS`] units (the PAC-Bayes constant
    /// ξ(n) costs O(n) to compute).
    pub(super) fn max_scale(&self) -> f64 {
        match self {
            Recipe::TestSet { .. } => 1e6,
            Recipe::Chain { inputs, .. } => {
                let n = inputs.iter().map(|s| s.n).max().unwrap_or(1).max(1) as f64;
                (PLANNING_MAX_UNITS / n).clamp(1.0, 1e6)
            }
        }
    }

    /// The smallest scale s ≥ 1 at which the bound reaches `target` (on the \[0,1\]
    /// scale), by bisection on s; `None` when even [`Recipe::max_scale`] does not (for a
    /// test-set statement: the measured loss itself is above the target).
    pub(super) fn scale_for(&self, target: f64) -> Result<Option<f64>, CertifyError> {
        if self.bound(1.0, false)? <= target {
            return Ok(Some(1.0));
        }
        let (mut lo, mut hi) = (1.0_f64, self.max_scale());
        if self.bound(hi, false)? > target {
            return Ok(None);
        }
        for _ in 0..60 {
            let mid = (lo * hi).sqrt();
            if self.bound(mid, false)? <= target {
                hi = mid;
            } else {
                lo = mid;
            }
            if hi / lo < 1.0 + 1e-3 {
                break;
            }
        }
        Ok(Some(hi))
    }
}

/// The headline: the index of the smallest bound (the first on ties, in the fixed order
/// holdout, nr-i, constant, recursive).
pub(super) fn choose_index(bounds: &[f64]) -> Option<usize> {
    bounds
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| i)
}

/// The draw pairs of a what-if statement: `scaled` pairs, whose spread scales with the square
/// of the loss factor (losses c·X spread c² as much).
fn scale_pairs(p: DrawPairs, loss_factor: f64, scaled: impl Fn(usize) -> usize) -> DrawPairs {
    DrawPairs {
        mean_half_sq_diff: (p.mean_half_sq_diff * loss_factor * loss_factor).clamp(0.0, 0.5),
        pairs: scaled(p.pairs),
    }
}
