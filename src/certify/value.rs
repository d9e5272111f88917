//! The value-risk certificate: stage plans (R-I, NR-NI, NR-I), the stage loop that fits
//! posteriors with `fit`, the bound passes, and the constant baseline.
//!
//! Validity invariant, kept by construction: a chain is a *prior block* (episodes
//! `0..prior_end`) followed by stating stages whose bound samples U_t lie in
//! `prior_end..E`. Everything the first prior contains — the input/target standardization
//! and the prior-building fits — is computed by `build_prior` from
//! `problem.restrict(0..prior_end)` alone, a copy that holds no other episode; the prior of
//! a later stage t is ρ_{t−1}, trained only on S_{t−1} (disjoint from U_t).

use std::ops::Range;
use std::time::Instant;

use serde::Serialize;

use super::CertifyError;
use super::config::{Config, Method, Preset, SampleUnit};
use super::problem::Problem;
use crate::bounds::{self, Segments, StageInput, StageMeasure};
use crate::fit::{
    self, Backend, Control, EarlyStopping, MeanInit, NetworkSpec, Objective, Posterior, TrainData,
    TrainOptions, Trainer,
};

/// Progress of a certification run, reported between minibatches.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Progress {
    /// Which fit: `recursive`, `nr-ni`, `nr-i`.
    pub chain: &'static str,
    /// Stage t (1-based) of the chain.
    pub stage: usize,
    /// Stages T of the chain.
    pub stages: usize,
    /// Epoch (1-based).
    pub epoch: usize,
    /// Minibatch within the epoch.
    pub batch: usize,
    /// Minibatches per epoch.
    pub batches: usize,
    /// Current training objective.
    pub loss: f64,
}

/// The role of a stage in a chain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    /// Builds the prior; makes no statement.
    Prior,
    /// The first statement: PAC-Bayes-kl of the loss against the prior.
    First,
    /// A later statement: split-kl of the excess loss against ρ_{t−1}.
    Excess,
}

/// One stage of a chain: trained on `train` episodes, bounded on `bound` episodes.
#[derive(Debug, Clone)]
struct StagePlan {
    index: usize,
    role: Role,
    train: Range<usize>,
    bound: Range<usize>,
}

/// A chain of stages: a prior block, then statements.
#[derive(Debug, Clone)]
struct ChainPlan {
    method: Method,
    /// Episodes `0..prior_end` build the prior (standardization included).
    prior_end: usize,
    stages: Vec<StagePlan>,
}

impl ChainPlan {
    fn statements(&self) -> usize {
        self.stages.iter().filter(|s| s.role != Role::Prior).count()
    }
}

fn plan_recursive(portions: &[Range<usize>], bound_start: usize) -> ChainPlan {
    let e = portions.last().map_or(0, |p| p.end);
    let s = bound_start.max(1);
    let prior_end = if s > 1 { portions[s - 2].end } else { 0 };
    let mut stages = Vec::new();
    if s > 1 {
        stages.push(StagePlan {
            index: s - 1,
            role: Role::Prior,
            train: 0..prior_end,
            bound: 0..0,
        });
    }
    for (i, p) in portions.iter().enumerate().skip(s - 1) {
        let role = if i + 1 == s {
            Role::First
        } else {
            Role::Excess
        };
        stages.push(StagePlan {
            index: i + 1,
            role,
            train: p.clone(),
            bound: p.start..e,
        });
    }
    ChainPlan {
        method: Method::Recursive,
        prior_end,
        stages,
    }
}

fn plan_nr_ni(episodes: usize) -> ChainPlan {
    ChainPlan {
        method: Method::NrNi,
        prior_end: 0,
        stages: vec![StagePlan {
            index: 1,
            role: Role::First,
            train: 0..episodes,
            bound: 0..episodes,
        }],
    }
}

fn plan_nr_i(episodes: usize) -> ChainPlan {
    let half = episodes / 2;
    ChainPlan {
        method: Method::NrI,
        prior_end: half,
        stages: vec![
            StagePlan {
                index: 1,
                role: Role::Prior,
                train: 0..half,
                bound: 0..0,
            },
            StagePlan {
                index: 2,
                role: Role::First,
                train: half..episodes,
                bound: half..episodes,
            },
        ],
    }
}

/// What the bound pass measured for one statement under one sample unit.
#[derive(Debug, Clone, PartialEq)]
struct UnitMeasure {
    /// Units n in U_t.
    n: usize,
    /// Independent evaluations n·m behind the MC means.
    draws: usize,
    /// Stage `First`: MC mean loss; stage `Excess`: segment means of Δ.
    measure: StageMeasure,
}

/// The measured ingredients of one statement (before any δ is chosen).
#[derive(Debug, Clone)]
struct StatementData {
    index: usize,
    episodes: Range<usize>,
    n_train: usize,
    kl: f64,
    train_loss: f64,
    epochs_run: usize,
    best_epoch: usize,
    seconds: f64,
    episode: UnitMeasure,
    transition: UnitMeasure,
}

/// A fitted chain: its statements' ingredients and the final posterior.
struct ChainFit {
    method: Method,
    statements: Vec<StatementData>,
    final_posterior: Posterior,
    /// MC loss of ρ_T on its bound sample, [episode unit, transition unit].
    final_empirical: [f64; 2],
    /// KL(ρ_T‖ρ_{T−1}) and the MC loss of ρ_T on S_T (for `last_portion_bound`).
    last_portion: Option<(f64, UnitMeasure, UnitMeasure)>,
    fit_seconds: f64,
    bound_seconds: f64,
}

/// Seeds of independent uses, derived from the configured seed (SplitMix64 finalizer).
fn derive_seed(seed: u64, label: u64, index: u64) -> u64 {
    let mut z = seed
        ^ label.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

const SEED_INIT: u64 = 1;
const SEED_TRAIN: u64 = 2;
const SEED_BOUND: u64 = 3;
const SEED_REF: u64 = 4;
const SEED_EVAL: u64 = 5;

fn backend(config: &Config) -> Backend {
    if config.backend == "ndarray" {
        Backend::NdArray
    } else {
        Backend::Flex
    }
}

pub(crate) fn loss_clip(config: &Config) -> Result<f64, CertifyError> {
    config.loss.clip.ok_or_else(|| {
        CertifyError::Config(super::config::ConfigError::Missing {
        key: "loss.clip".into(),
        why: "the value-risk bound needs a declared loss clip C (ℓ = min((f(x) − G)², C)/C), e.g. \
              --set loss.clip=500000 for Ant (paper: Walker2d 3e5, HalfCheetah 9e5, else 3e5); \
              it is never derived from the data being bounded"
            .into(),
    })
    })
}

fn fit_err(e: fit::FitError) -> CertifyError {
    match e {
        fit::FitError::Cancelled => CertifyError::Cancelled,
        other => CertifyError::Data(format!("fit: {other}")),
    }
}

/// Clipped squared loss on the \[0,1\] scale, in f64.
fn loss01(pred: f32, target: f64, clip: f64) -> f64 {
    let e = pred as f64 - target;
    (e * e).min(clip) / clip
}

/// Units of a sample: the number of episodes or of kept steps in `eps`.
fn units(problem: &Problem, eps: Range<usize>, unit: SampleUnit) -> usize {
    match unit {
        SampleUnit::Episode => eps.len(),
        SampleUnit::Transition => problem.pair_range(eps).len(),
    }
}

/// The network spec of a chain: standardization from the prior block only.
fn network_spec(config: &Config, prior_block: &Problem) -> NetworkSpec {
    let mut spec = NetworkSpec::plain(prior_block.input_dim, config.model.hidden.clone());
    if config.model.standardize == "first_portion" && prior_block.pairs() > 0 {
        let (xm, xs, ym, ys) = prior_block.standardization(0..prior_block.episodes());
        spec.input_shift = xm;
        spec.input_scale = xs;
        spec.output_shift = ym;
        spec.output_scale = ys;
    }
    spec
}

/// Split `eps` into (train, holdout) for early stopping: the last `fraction` of the episodes
/// (at least one) is held out when there are at least two episodes.
fn holdout_split(eps: Range<usize>, fraction: f64) -> (Range<usize>, Option<Range<usize>>) {
    if eps.len() < 2 {
        return (eps, None);
    }
    let h = ((eps.len() as f64 * fraction).round() as usize).clamp(1, eps.len() - 1);
    let cut = eps.end - h;
    (eps.start..cut, Some(cut..eps.end))
}

struct StageTrainer<'a> {
    config: &'a Config,
    clip: f64,
}

impl StageTrainer<'_> {
    fn options(&self, prior_stage: bool, stage: usize, chain: u64) -> TrainOptions {
        let t = &self.config.train;
        let tight = self.config.preset == Preset::Tight;
        TrainOptions {
            lr: if prior_stage { t.prior_lr } else { t.lr },
            batch_size: t.batch_size,
            epochs: if prior_stage {
                t.prior_epochs
            } else {
                t.epochs
            },
            grad_clip_norm: t.grad_clip,
            loss_clip: self.clip,
            seed: derive_seed(self.config.seed, SEED_TRAIN, chain * 1000 + stage as u64),
            train_log_var: !(prior_stage && tight),
            early_stopping: t.early_stopping.then_some(EarlyStopping {
                patience: if prior_stage {
                    t.patience
                } else {
                    t.statement_patience
                },
                min_delta: 0.0,
            }),
            backend: backend(self.config),
        }
    }

    /// Train one stage on `eps` (with the early-stopping holdout carved from its end).
    #[allow(clippy::too_many_arguments)]
    fn train(
        &self,
        trainer: &mut Trainer,
        start: &Posterior,
        prior: &Posterior,
        reference: Option<&Posterior>,
        problem: &Problem,
        eps: Range<usize>,
        objective: &Objective,
        progress: &mut dyn FnMut(&fit::Progress) -> Control,
    ) -> Result<(Posterior, fit::TrainReport), CertifyError> {
        let (fit_eps, hold) = if self.config.train.early_stopping {
            holdout_split(eps.clone(), self.config.train.holdout_fraction)
        } else {
            (eps.clone(), None)
        };
        let y = problem.y32_of(fit_eps.clone());
        let hy = hold.clone().map(|h| problem.y32_of(h));
        let data = TrainData {
            x: problem.x_of(fit_eps),
            y: &y,
            holdout: match (&hold, &hy) {
                (Some(h), Some(hy)) => Some((problem.x_of(h.clone()), hy.as_slice())),
                _ => None,
            },
        };
        trainer
            .train(start, prior, reference, &data, objective, progress)
            .map_err(fit_err)
    }
}

/// The first prior of a chain: the data-free π_0 when the prior block is empty; otherwise
/// π_0 with the block's standardization, then fitted on the block. Reads nothing but
/// `prior_block` (a problem restricted to episodes `0..prior_end`), which is what makes the
/// validity invariant structural.
fn build_prior(
    config: &Config,
    prior_block: &Problem,
    chain: u64,
    progress: &mut dyn FnMut(&fit::Progress) -> Control,
) -> Result<(Posterior, NetworkSpec, Option<fit::TrainReport>), CertifyError> {
    let clip = loss_clip(config)?;
    let spec = network_spec(config, prior_block);
    let mean_init = if config.model.mean_init == "zero" {
        MeanInit::Zero
    } else {
        MeanInit::KaimingUniform
    };
    let pi0 = Posterior::init(
        &spec,
        mean_init,
        config.model.init_log_var,
        derive_seed(config.seed, SEED_INIT, chain),
        backend(config),
    )
    .map_err(fit_err)?;
    if prior_block.episodes() == 0 {
        return Ok((pi0, spec, None));
    }
    let st = StageTrainer { config, clip };
    let mut trainer = Trainer::new(st.options(true, 0, chain))
        .map_err(fit_err)?
        .with_final_loss_pass(false);
    let all = 0..prior_block.episodes();
    let (objective, start) = match config.preset {
        // Paper: the prior is itself a posterior trained against π_0 with the McAllester bound.
        Preset::Paper => (
            Objective::McAllester {
                n_bound: units(prior_block, all.clone(), config.sample_unit),
                delta: config.delta,
            },
            pi0.clone(),
        ),
        // Tight: fit the means by plain loss training at a small declared variance.
        Preset::Tight => (
            Objective::Gibbs,
            pi0.with_log_var(config.train.prior_log_var)
                .map_err(fit_err)?,
        ),
    };
    let (prior, report) = st.train(
        &mut trainer,
        &start,
        &pi0,
        None,
        prior_block,
        all,
        &objective,
        progress,
    )?;
    Ok((prior, spec, Some(report)))
}

/// Per-point loss draws ℓ_{d,i} of `post` on the pairs of `eps` (m draws, row = draw).
fn loss_draws(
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
fn unit_values(v: &[f64], problem: &Problem, eps: Range<usize>, unit: SampleUnit) -> Vec<f64> {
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

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn measure_loss(v: &[f64], problem: &Problem, eps: Range<usize>, unit: SampleUnit) -> UnitMeasure {
    let u = unit_values(v, problem, eps.clone(), unit);
    UnitMeasure {
        n: units(problem, eps, unit),
        draws: u.len(),
        measure: StageMeasure::Loss {
            loss: mean(&u).clamp(0.0, 1.0),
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
fn measure_excess(
    delta: &[f64],
    problem: &Problem,
    eps: Range<usize>,
    unit: SampleUnit,
    segments: &Segments,
) -> UnitMeasure {
    let k = segments.k();
    let mut components = Vec::with_capacity(k);
    let mut draws = 0;
    for j in 0..k {
        let z: Vec<f64> = delta
            .iter()
            .map(|&d| segments.decompose(d).nth(j).unwrap_or(0.0))
            .collect();
        let u = unit_values(&z, problem, eps.clone(), unit);
        draws = u.len();
        components.push(mean(&u).clamp(0.0, 1.0));
    }
    UnitMeasure {
        n: units(problem, eps, unit),
        draws,
        measure: StageMeasure::Excess { components },
    }
}

/// Fit a chain and measure every statement's ingredients under both sample units.
fn fit_chain(
    config: &Config,
    problem: &Problem,
    plan: &ChainPlan,
    chain: u64,
    progress: &mut dyn FnMut(&Progress) -> Control,
) -> Result<ChainFit, CertifyError> {
    let clip = loss_clip(config)?;
    let gamma = config.excess_gamma;
    let segments = excess_segments(config)?;
    let name = method_name(plan.method);
    let total = plan.stages.len();
    let last_index = plan.stages.last().map_or(1, |s| s.index);
    let statements = plan.statements().max(1);
    // Under `best` every candidate is stated at δ/3; train against the δ it will be bounded at.
    let delta = if config.method == Method::Best {
        config.delta / 3.0
    } else {
        config.delta
    };
    let d_stmt = delta / statements as f64;
    let m = config.mc_draws;
    let t_fit = Instant::now();
    let mut fit_seconds = 0.0;
    let mut bound_seconds = 0.0;

    // The prior block: a restricted copy of the problem, so nothing else can leak in.
    let prior_block = problem.restrict(0..plan.prior_end);
    let mut stage_progress = |stage: usize, p: &fit::Progress| {
        progress(&Progress {
            chain: name,
            stage,
            stages: last_index,
            epoch: p.epoch,
            batch: p.batch,
            batches: p.batches,
            loss: p.loss,
        })
    };
    let (mut prior, _spec, _report) = build_prior(config, &prior_block, chain, &mut |p| {
        stage_progress(plan.stages.first().map_or(1, |s| s.index), p)
    })?;
    fit_seconds += t_fit.elapsed().as_secs_f64();

    let st = StageTrainer { config, clip };
    // The training loss of ρ_t on S_t ⊂ U_t comes from the bound pass: no extra pass.
    let mut shared = Trainer::new(st.options(false, 0, chain))
        .map_err(fit_err)?
        .with_final_loss_pass(false);
    let mut out = Vec::new();
    let mut last_portion = None;
    let mut previous: Option<(usize, Vec<f64>)> = None;
    let mut final_empirical = [f64::NAN; 2];
    for (k, stage) in plan.stages.iter().enumerate() {
        if stage.role == Role::Prior {
            continue;
        }
        let t0 = Instant::now();
        let n_units = units(problem, stage.bound.clone(), config.sample_unit);
        let objective = match (config.preset, stage.role) {
            // The official code trains every stage, the first included, on the split-kl
            // surrogate of the excess loss against its prior (π_0 for stage 1).
            (Preset::Paper, Role::First) => Objective::SplitKlPinsker {
                gamma,
                n_bound: n_units,
                delta: d_stmt,
            },
            (Preset::Paper, _) => Objective::SplitKlPinsker {
                gamma,
                n_bound: n_units,
                delta: d_stmt,
            },
            (Preset::Tight, Role::First) => Objective::KlInverse {
                n_bound: n_units,
                delta: d_stmt,
            },
            (Preset::Tight, _) => Objective::SplitKlInverse {
                gamma,
                n_bound: n_units,
                delta: d_stmt,
            },
        };
        let mut own;
        let trainer = if config.train.shared_optimizer {
            &mut shared
        } else {
            own = Trainer::new(st.options(false, k + 1, chain))
                .map_err(fit_err)?
                .with_final_loss_pass(false);
            &mut own
        };
        let reference = objective.needs_reference().then_some(&prior);
        let (post, report) = st.train(
            trainer,
            &prior,
            &prior,
            reference,
            problem,
            stage.train.clone(),
            &objective,
            &mut |p| stage_progress(stage.index, p),
        )?;
        let trained = t0.elapsed().as_secs_f64();
        fit_seconds += trained;

        // Bound pass on U_t: m draws per unit, posteriors drawn independently.
        let t1 = Instant::now();
        let kl = post.kl(&prior).map_err(fit_err)?;
        let seed = derive_seed(config.seed, SEED_BOUND, chain * 1000 + stage.index as u64);
        let lt = loss_draws(&post, problem, stage.bound.clone(), m, seed, clip)?;
        let (episode, transition) = match stage.role {
            Role::First => (
                measure_loss(&lt, problem, stage.bound.clone(), SampleUnit::Episode),
                measure_loss(&lt, problem, stage.bound.clone(), SampleUnit::Transition),
            ),
            _ => {
                // ρ_{t−1}'s draws on U_{t−1} ⊇ U_t from the previous statement are independent
                // draws of the prior, independent of ρ_t's draws: reuse their U_t columns.
                let lp = match previous.take() {
                    Some((start, prev)) => {
                        let r = problem.pair_range(stage.bound.clone());
                        let n_prev = prev.len() / m;
                        (0..m)
                            .flat_map(|d| {
                                prev[d * n_prev + r.start - start..d * n_prev + r.end - start]
                                    .iter()
                                    .copied()
                            })
                            .collect::<Vec<f64>>()
                    }
                    None => {
                        let rseed =
                            derive_seed(config.seed, SEED_REF, chain * 1000 + stage.index as u64);
                        loss_draws(&prior, problem, stage.bound.clone(), m, rseed, clip)?
                    }
                };
                let delta: Vec<f64> = lt.iter().zip(&lp).map(|(a, b)| a - gamma * b).collect();
                (
                    measure_excess(
                        &delta,
                        problem,
                        stage.bound.clone(),
                        SampleUnit::Episode,
                        &segments,
                    ),
                    measure_excess(
                        &delta,
                        problem,
                        stage.bound.clone(),
                        SampleUnit::Transition,
                        &segments,
                    ),
                )
            }
        };
        if k + 1 == total && stage.role == Role::Excess {
            // ρ_T against ρ_{T−1} on S_T alone: the last-portion bound (a separate statement).
            let r = problem.pair_range(stage.train.clone());
            let base = problem.pair_range(stage.bound.clone()).start;
            let n_all = problem.pair_range(stage.bound.clone()).len();
            let sub: Vec<f64> = (0..m)
                .flat_map(|d| {
                    lt[d * n_all + r.start - base..d * n_all + r.end - base]
                        .iter()
                        .copied()
                })
                .collect();
            last_portion = Some((
                kl,
                measure_loss(&sub, problem, stage.train.clone(), SampleUnit::Episode),
                measure_loss(&sub, problem, stage.train.clone(), SampleUnit::Transition),
            ));
        }
        let train_loss = {
            let base = problem.pair_range(stage.bound.clone()).start;
            let n_all = problem.pair_range(stage.bound.clone()).len();
            let r = problem.pair_range(stage.train.clone());
            let sum: f64 = (0..m)
                .map(|d| {
                    lt[d * n_all + r.start - base..d * n_all + r.end - base]
                        .iter()
                        .sum::<f64>()
                })
                .sum();
            sum / (m * r.len()).max(1) as f64
        };
        final_empirical = [
            mean(&unit_values(
                &lt,
                problem,
                stage.bound.clone(),
                SampleUnit::Episode,
            )),
            mean(&unit_values(
                &lt,
                problem,
                stage.bound.clone(),
                SampleUnit::Transition,
            )),
        ];
        previous = Some((problem.pair_range(stage.bound.clone()).start, lt));
        bound_seconds += t1.elapsed().as_secs_f64();
        out.push(StatementData {
            index: stage.index,
            episodes: stage.bound.clone(),
            n_train: problem.pair_range(stage.train.clone()).len(),
            kl,
            train_loss,
            epochs_run: report.epochs_run,
            best_epoch: report.best_epoch,
            seconds: trained,
            episode,
            transition,
        });
        prior = post;
    }
    Ok(ChainFit {
        method: plan.method,
        statements: out,
        final_posterior: prior,
        final_empirical,
        last_portion,
        fit_seconds,
        bound_seconds,
    })
}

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
}

/// One statement of the chain, with everything needed to recompute B_t.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PortionReport {
    /// Stage index t (1-based, over all portions).
    pub index: usize,
    /// Episodes [from, to) of the bound sample U_t.
    pub episodes: [usize; 2],
    /// Kept steps of S_t used to train.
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

fn bound_statements(
    fit: &ChainFit,
    unit: SampleUnit,
    gamma: f64,
    segments: &Segments,
    delta: f64,
    delta_mc: f64,
) -> Result<Vec<PortionReport>, CertifyError> {
    let inputs: Vec<StageInput> = fit
        .statements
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
        .collect();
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

/// A baseline's statement.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Baseline {
    /// Upper bound on the \[0,1\] risk.
    pub bound: f64,
    /// The same times C.
    pub bound_raw: f64,
    /// The measured loss behind it.
    pub empirical: f64,
    /// Test risk when test rollouts are given.
    pub test: Option<f64>,
    /// δ of this statement.
    pub delta: f64,
    /// What it is.
    pub description: String,
}

/// The baselines every certificate reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Baselines {
    /// NR-NI: one posterior on all data against π_0.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nr_ni: Option<Baseline>,
    /// NR-I: prior on the first half, bound on the second.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nr_i: Option<Baseline>,
    /// The best constant on the first half, test-set bound on the second.
    pub constant: Baseline,
}

/// Both units' bounds from the same posteriors.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ByUnit {
    /// Under i.i.d. episodes.
    pub episode: f64,
    /// Under i.i.d. transitions.
    pub transition: f64,
}

/// The certificate's `value_risk` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ValueRisk {
    /// The method of the headline bound.
    pub method: &'static str,
    /// B_T on the \[0,1\] scale: with probability ≥ `confidence`, L(ρ_T) ≤ bound.
    pub bound: f64,
    /// bound × C.
    pub bound_raw: f64,
    /// 1 − δ − δ_mc.
    pub confidence: f64,
    /// MC estimate of the final posterior's loss on its bound sample.
    pub empirical: f64,
    /// Final posterior's loss on all validation pairs.
    pub train: f64,
    /// Final posterior's loss on the test pairs.
    pub test: Option<f64>,
    /// test × C.
    pub test_raw: Option<f64>,
    /// ρ_T against ρ_{T−1} on S_T only (a separate statement at δ, no union over stages).
    pub last_portion_bound: Option<f64>,
    /// Statements, in order.
    pub portions: Vec<PortionReport>,
    /// The same posteriors bounded under each unit (separate statements).
    pub by_unit: ByUnit,
    /// For `method = best`: every candidate's bound at δ/3, δ_mc/3.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub candidates: Vec<(String, f64)>,
}

/// What [`value_risk`] returns.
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
fn excess_segments(config: &Config) -> Result<Segments, CertifyError> {
    Ok(match config.excess_segments {
        2 => Segments::excess(config.excess_gamma)?,
        k => Segments::excess_uniform(config.excess_gamma, k)?,
    })
}

fn method_name(m: Method) -> &'static str {
    match m {
        Method::Recursive | Method::Best => "recursive",
        Method::NrNi => "nr-ni",
        Method::NrI => "nr-i",
    }
}

fn final_bound(statements: &[PortionReport]) -> f64 {
    statements.last().map_or(1.0, |s| s.b_t).clamp(0.0, 1.0)
}

/// Mean loss of `post` on all pairs of `problem` (m draws).
fn eval_loss(
    post: &Posterior,
    problem: &Problem,
    m: usize,
    seed: u64,
    clip: f64,
) -> Result<f64, CertifyError> {
    Ok(mean(&loss_draws(
        post,
        problem,
        0..problem.episodes(),
        m,
        seed,
        clip,
    )?))
}

/// The best constant predictor on `fit` targets: argmin_c mean min((c − G)², C)/C, found
/// on a grid over the target range and refined around the best grid point.
fn best_constant(y: &[f64], clip: f64) -> f64 {
    let risk = |c: f64| y.iter().map(|&g| ((c - g).powi(2)).min(clip)).sum::<f64>();
    let (lo, hi) = y
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if !(lo.is_finite() && hi.is_finite()) {
        return 0.0;
    }
    let mut best = mean(y);
    let mut best_r = risk(best);
    let (mut a, mut b) = (lo, hi);
    for _ in 0..4 {
        let step = (b - a) / 200.0;
        if step <= 0.0 {
            break;
        }
        let mut c = a;
        while c <= b {
            let r = risk(c);
            if r < best_r {
                best_r = r;
                best = c;
            }
            c += step;
        }
        a = best - step;
        b = best + step;
    }
    best
}

fn constant_baseline(
    problem: &Problem,
    test: Option<&Problem>,
    unit: SampleUnit,
    clip: f64,
    delta: f64,
) -> Result<(Baseline, f64, f64), CertifyError> {
    let e = problem.episodes();
    let half = e / 2;
    let c = best_constant(problem.y_of(0..half), clip);
    let second = half..e;
    let losses: Vec<f64> = problem
        .y_of(second.clone())
        .iter()
        .map(|&g| loss01(c as f32, g, clip))
        .collect();
    let bound_for = |unit| -> Result<f64, CertifyError> {
        let u = unit_values(&losses, problem, second.clone(), unit);
        Ok(bounds::mean_upper_kl(
            mean(&u).clamp(0.0, 1.0),
            u.len(),
            delta,
        )?)
    };
    let bound = bound_for(unit)?;
    let (be, bt) = (
        bound_for(SampleUnit::Episode)?,
        bound_for(SampleUnit::Transition)?,
    );
    let test_loss = test.map(|t| {
        mean(
            &t.y.iter()
                .map(|&g| loss01(c as f32, g, clip))
                .collect::<Vec<_>>(),
        )
    });
    Ok((
        Baseline {
            bound,
            bound_raw: bound * clip,
            empirical: mean(&losses),
            test: test_loss,
            delta,
            description: format!(
                "constant prediction {c:.3} fitted on episodes 0..{half}; test-set kl bound kl⁻¹⁺(L̂, ln(1/δ)/n) on episodes {half}..{e}"
            ),
        },
        be,
        bt,
    ))
}

/// The value-risk certificate and its baselines for `problem` (validation) under `config`.
pub fn value_risk(
    config: &Config,
    problem: &Problem,
    test: Option<&Problem>,
    portions: &[Range<usize>],
    progress: &mut dyn FnMut(&Progress) -> Control,
) -> Result<ValueOutcome, CertifyError> {
    let clip = loss_clip(config)?;
    let gamma = config.excess_gamma;
    let segments = excess_segments(config)?;
    let e = problem.episodes();
    let unit = config.sample_unit;
    let best = config.method == Method::Best;
    let (dh, dmh) = if best {
        (config.delta / 3.0, config.delta_mc / 3.0)
    } else {
        (config.delta, config.delta_mc)
    };
    let mut notes = Vec::new();
    if config.model.standardize == "first_portion"
        && config.bound_start < 2
        && matches!(config.method, Method::Recursive | Method::Best)
    {
        return Err(CertifyError::Setting {
            key: "bound_start".into(),
            reason: "model.standardize=first_portion computes the standardization from S_1, so the \
                     recursive bounds must exclude S_1: set bound_start ≥ 2 or model.standardize=none"
                .into(),
        });
    }
    if e < 2 {
        return Err(CertifyError::Setting {
            key: "method".into(),
            reason: format!(
                "{e} validation episode(s): the baselines need at least 2 (a prior half and a bound half)"
            ),
        });
    }

    // Fit the chains the headline needs, and the network baselines unless turned off.
    let mut wanted: Vec<Method> = match config.method {
        Method::Best => vec![Method::Recursive, Method::NrI],
        m => vec![m],
    };
    if config.baselines {
        for m in [Method::NrNi, Method::NrI] {
            if !wanted.contains(&m) {
                wanted.push(m);
            }
        }
    }
    let mut fits: Vec<ChainFit> = Vec::new();
    for (i, &method) in wanted.iter().enumerate() {
        let (cfg, plan) = match method {
            Method::Recursive => (config.clone(), plan_recursive(portions, config.bound_start)),
            Method::NrI => (config.clone(), plan_nr_i(e)),
            // NR-NI never standardizes from data: its bound sample is all of it.
            _ => {
                let mut c = config.clone();
                c.model.standardize = "none".into();
                (c, plan_nr_ni(e))
            }
        };
        fits.push(fit_chain(&cfg, problem, &plan, i as u64 + 1, progress)?);
    }
    let fit_of = |m: Method| fits.iter().find(|f| f.method == m);
    let mut fit_seconds = 0.0;
    let mut bound_seconds = 0.0;
    for f in &fits {
        fit_seconds += f.fit_seconds;
        bound_seconds += f.bound_seconds;
    }
    let t_b = Instant::now();
    let (constant, _, _) = constant_baseline(problem, test, unit, clip, config.delta)?;
    let eval_seed = derive_seed(config.seed, SEED_EVAL, 0);
    let test_of = |p: &Posterior| -> Result<Option<f64>, CertifyError> {
        test.map(|t| eval_loss(p, t, 1, eval_seed, clip))
            .transpose()
    };
    let baseline_of = |f: &ChainFit, description: &str| -> Result<Baseline, CertifyError> {
        let st = bound_statements(f, unit, gamma, &segments, config.delta, config.delta_mc)?;
        let b = final_bound(&st);
        let emp = f.final_empirical[usize::from(unit == SampleUnit::Transition)];
        Ok(Baseline {
            bound: b,
            bound_raw: b * clip,
            empirical: emp,
            test: test_of(&f.final_posterior)?,
            delta: config.delta,
            description: description.into(),
        })
    };
    let nr_ni = fit_of(Method::NrNi)
        .filter(|_| config.baselines)
        .map(|f| baseline_of(f, "one posterior trained on all validation episodes against the data-free prior π_0; PAC-Bayes-kl on all of them"))
        .transpose()?;
    let nr_i = fit_of(Method::NrI)
        .filter(|_| config.baselines)
        .map(|f| baseline_of(f, "prior trained on the first half of the episodes, posterior trained on the second half; PAC-Bayes-kl on the second half"))
        .transpose()?;

    // The headline.
    let mut candidates = Vec::new();
    let mut chosen_constant = None;
    let chosen = if best {
        let mut best_val = f64::INFINITY;
        let mut chosen = &fits[0];
        for f in fits
            .iter()
            .filter(|f| matches!(f.method, Method::Recursive | Method::NrI))
            .take(2)
        {
            let b = final_bound(&bound_statements(f, unit, gamma, &segments, dh, dmh)?);
            candidates.push((method_name(f.method).to_string(), b));
            if b < best_val {
                best_val = b;
                chosen = f;
            }
        }
        let c = constant_baseline(problem, test, unit, clip, dh)?;
        candidates.push(("constant".to_string(), c.0.bound));
        if c.0.bound < best_val {
            chosen_constant = Some(c);
        }
        chosen
    } else {
        fit_of(config.method).expect("the headline chain was fitted")
    };
    let statements = bound_statements(chosen, unit, gamma, &segments, dh, dmh)?;
    let other = if unit == SampleUnit::Episode {
        SampleUnit::Transition
    } else {
        SampleUnit::Episode
    };
    let other_b = final_bound(&bound_statements(chosen, other, gamma, &segments, dh, dmh)?);
    let bound = final_bound(&statements);
    let by_unit = if unit == SampleUnit::Episode {
        ByUnit {
            episode: bound,
            transition: other_b,
        }
    } else {
        ByUnit {
            episode: other_b,
            transition: bound,
        }
    };
    let final_post = &chosen.final_posterior;
    let empirical = chosen.final_empirical[usize::from(unit == SampleUnit::Transition)];
    let train = eval_loss(final_post, problem, 1, eval_seed, clip)?;
    let test_loss = test_of(final_post)?;
    let last_portion_bound = match &chosen.last_portion {
        Some((kl, ep, tr)) => {
            let u = if unit == SampleUnit::Episode { ep } else { tr };
            match u.measure {
                StageMeasure::Loss { loss } => {
                    Some(bounds::kl_statement(loss, *kl, u.n, u.draws, dh, Some(dmh))?.bound)
                }
                _ => None,
            }
        }
        None => None,
    };
    bound_seconds += t_b.elapsed().as_secs_f64();

    let mut vr = ValueRisk {
        method: method_name(chosen.method),
        bound,
        bound_raw: bound * clip,
        confidence: 1.0 - config.delta - config.delta_mc,
        empirical,
        train,
        test: test_loss,
        test_raw: test_loss.map(|t| t * clip),
        last_portion_bound,
        portions: statements,
        by_unit,
        candidates,
    };
    if let Some((cb, ce, ct)) = chosen_constant {
        vr.method = "constant";
        vr.bound = cb.bound;
        vr.bound_raw = cb.bound * clip;
        vr.empirical = cb.empirical;
        vr.test = cb.test;
        vr.test_raw = cb.test.map(|t| t * clip);
        vr.portions.clear();
        vr.by_unit = ByUnit {
            episode: ce,
            transition: ct,
        };
        notes.push("method=best chose the constant predictor: no network posterior beat it".into());
    }
    // A reader must see when learning bought nothing.
    let zero_loss = mean(
        &problem
            .y
            .iter()
            .map(|&g| loss01(0.0, g, clip))
            .collect::<Vec<_>>(),
    );
    if vr.method != "constant" && vr.bound >= constant.bound {
        notes.push(format!(
            "the value-risk bound {:.4} is no better than the constant-predictor baseline {:.4}: on this data the network adds nothing the bound can certify",
            vr.bound, constant.bound
        ));
    }
    if vr.method != "constant" && vr.train >= 0.9 * zero_loss {
        notes.push(format!(
            "the final posterior's training loss {:.4} is within 10 % of predicting zero ({zero_loss:.4}): this recipe does no better than predicting zero",
            vr.train
        ));
    }
    Ok(ValueOutcome {
        value_risk: vr,
        baselines: Baselines {
            nr_ni,
            nr_i,
            constant,
        },
        fit_seconds,
        bound_seconds,
        notes,
    })
}
