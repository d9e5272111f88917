//! Fitting a chain: the prior block's prior, then each stating stage trained on S_t and
//! measured on U_t under both sample units.

use std::ops::Range;
use std::time::Instant;

use crate::bounds::Segments;

use super::super::CertifyError;
use super::super::config::{Config, Method, Preset, SampleUnit, Standardize};
use super::super::problem::Problem;
use super::measure::{
    UnitMeasure, loss_draws, mean, measure_excess, measure_loss, unit_values, units,
};
use super::plan::{ChainPlan, Role, StagePlan};
use super::report::{excess_segments, method_name};
use super::{
    Progress, SEED_BOUND, SEED_INIT, SEED_REF, SEED_TRAIN, derive_seed, fit_err, loss_clip,
    stage_stream,
};
use crate::fit::{
    self, Control, EarlyStopping, NetworkSpec, Objective, Posterior, TrainData, TrainOptions,
    Trainer,
};

/// The measured ingredients of one statement (before any δ is chosen).
#[derive(Debug, Clone)]
pub(super) struct StatementData {
    pub(super) index: usize,
    pub(super) episodes: Range<usize>,
    pub(super) n_train: usize,
    pub(super) kl: f64,
    pub(super) train_loss: f64,
    pub(super) epochs_run: usize,
    pub(super) best_epoch: usize,
    pub(super) seconds: f64,
    pub(super) episode: UnitMeasure,
    pub(super) transition: UnitMeasure,
}

/// A fitted chain: its statements' ingredients and the final posterior.
pub(super) struct ChainFit {
    pub(super) method: Method,
    /// Episodes `0..prior_end` built its first prior.
    pub(super) prior_end: usize,
    /// That prior (fitted on the prior block only), when the block is not empty.
    pub(super) block_prior: Option<Posterior>,
    pub(super) statements: Vec<StatementData>,
    pub(super) final_posterior: Posterior,
    /// MC loss of ρ_T on its bound sample, [episode unit, transition unit].
    pub(super) final_empirical: [f64; 2],
    /// KL(ρ_T‖ρ_{T−1}) and the MC loss of ρ_T on S_T (for `last_portion_bound`).
    pub(super) last_portion: Option<(f64, UnitMeasure, UnitMeasure)>,
    pub(super) fit_seconds: f64,
    pub(super) bound_seconds: f64,
}

/// The network spec of a chain: standardization from the prior block only.
pub(super) fn network_spec(config: &Config, prior_block: &Problem) -> NetworkSpec {
    let mut spec = NetworkSpec::plain(prior_block.input_dim, config.model.hidden.clone());
    if config.model.standardize == Standardize::FirstPortion && prior_block.pairs() > 0 {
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
pub(super) fn holdout_split(
    eps: Range<usize>,
    fraction: f64,
) -> (Range<usize>, Option<Range<usize>>) {
    if eps.len() < 2 {
        return (eps, None);
    }
    let h = ((eps.len() as f64 * fraction).round() as usize).clamp(1, eps.len() - 1);
    let cut = eps.end - h;
    (eps.start..cut, Some(cut..eps.end))
}

pub(super) struct StageTrainer<'a> {
    pub(super) config: &'a Config,
    pub(super) clip: f64,
}

impl StageTrainer<'_> {
    pub(super) fn options(&self, prior_stage: bool, stage: usize, chain: u64) -> TrainOptions {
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
            max_steps: t.max_steps,
            grad_clip_norm: t.grad_clip,
            loss_clip: self.clip,
            seed: derive_seed(self.config.seed, SEED_TRAIN, stage_stream(chain, stage)),
            train_log_var: !(prior_stage && tight),
            early_stopping: t.early_stopping.then_some(EarlyStopping {
                patience: if prior_stage {
                    t.patience
                } else {
                    t.statement_patience
                },
                min_delta: 0.0,
            }),
            backend: self.config.backend,
        }
    }

    /// Train one stage on `eps` (with the early-stopping holdout carved from its end).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn train(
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
pub(super) fn build_prior(
    config: &Config,
    prior_block: &Problem,
    chain: u64,
    progress: &mut dyn FnMut(&fit::Progress) -> Control,
) -> Result<(Posterior, NetworkSpec, Option<fit::TrainReport>), CertifyError> {
    let clip = loss_clip(config)?;
    let spec = network_spec(config, prior_block);
    let pi0 = Posterior::init(
        &spec,
        config.model.mean_init,
        config.model.init_log_var,
        derive_seed(config.seed, SEED_INIT, chain),
        config.backend,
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

/// The sample size n in a stating stage's training objective, computed without the bound
/// sample U_t's contents (validity review F1): the episode count |U_t| at the episode unit;
/// at the transition unit n_S·|U_t|/|S_t| with n_S the kept steps of S_t, the training data
/// itself. (|U_t| and |S_t| are episode counts fixed by the portions, so no length of an
/// episode in U_{t+1} reaches ρ_t, the prior of stage t+1.)
fn objective_n(problem: &Problem, stage: &StagePlan, unit: SampleUnit) -> usize {
    match unit {
        SampleUnit::Episode => stage.bound.len(),
        SampleUnit::Transition => {
            let n_s = problem.pair_range(stage.train.clone()).len();
            let ratio = stage.bound.len() as f64 / stage.train.len().max(1) as f64;
            ((n_s as f64 * ratio).round() as usize).max(1)
        }
    }
}

/// The training objective of a stating stage: the paper's Pinsker-relaxed split-kl for
/// every stage under `preset=paper` (the first against π_0, as the official code does); under
/// `tight` the stage's own bound: kl⁻¹⁺ for the first statement, split-kl of the excess loss
/// after it.
fn stage_objective(config: &Config, role: Role, n_bound: usize, delta: f64) -> Objective {
    let gamma = config.excess_gamma;
    match (config.preset, role) {
        (Preset::Paper, _) => Objective::SplitKlPinsker {
            gamma,
            n_bound,
            delta,
        },
        (Preset::Tight, Role::First) => Objective::KlInverse { n_bound, delta },
        (Preset::Tight, _) => Objective::SplitKlInverse {
            gamma,
            n_bound,
            delta,
        },
    }
}

/// The columns of per-point draws `v` (m rows over the kept steps of `eps`) that belong to
/// the kept steps of `sub` ⊆ `eps`, row by row.
fn columns(
    v: &[f64],
    m: usize,
    problem: &Problem,
    eps: Range<usize>,
    sub: Range<usize>,
) -> Vec<f64> {
    let base = problem.pair_range(eps.clone()).start;
    let n_all = problem.pair_range(eps).len();
    let r = problem.pair_range(sub);
    (0..m)
        .flat_map(|d| {
            v[d * n_all + r.start - base..d * n_all + r.end - base]
                .iter()
                .copied()
        })
        .collect()
}

/// Fit a chain and measure every statement's ingredients under both sample units.
/// `block_prior`: the chain's first prior when another chain has already fitted it on the
/// same block `0..plan.prior_end` under the same settings (else it is built here).
pub(super) fn fit_chain(
    config: &Config,
    problem: &Problem,
    plan: &ChainPlan,
    chain: u64,
    train_delta: f64,
    block_prior: Option<&Posterior>,
    progress: &mut (dyn FnMut(&Progress) -> Control + Send),
) -> Result<ChainFit, CertifyError> {
    let clip = loss_clip(config)?;
    let segments = excess_segments(config)?;
    let name = method_name(plan.method);
    let total = plan.stages.len();
    let last_index = plan.stages.last().map_or(1, |s| s.index);
    let statements = plan.statements().max(1);
    // Train against the δ each statement will be bounded at (the chain's share, split over
    // its statements).
    let d_stmt = train_delta / statements as f64;
    let t_fit = Instant::now();
    let mut fit_seconds = 0.0;

    let mut stage_progress =
        |stage: usize, p: &fit::Progress| progress(&Progress::of_fit(name, stage, last_index, p));
    let first = plan.stages.first().map_or(1, |s| s.index);
    let mut prior = first_prior(config, problem, plan, chain, block_prior, &mut |p| {
        stage_progress(first, p)
    })?;
    let block_prior = (plan.prior_end > 0).then(|| prior.clone());
    fit_seconds += t_fit.elapsed().as_secs_f64();

    let statements = Statements {
        st: StageTrainer { config, clip },
        problem,
        chain,
        d_stmt,
    };
    // The training loss of ρ_t on S_t ⊂ U_t comes from the bound pass: no extra pass.
    let mut shared = Trainer::new(statements.st.options(false, 0, chain))
        .map_err(fit_err)?
        .with_final_loss_pass(false);
    let pass = BoundPass {
        config,
        problem,
        chain,
        clip,
        segments: &segments,
        total,
    };
    let mut measured = Measured::default();
    // Stage t+1 trains from ρ_t alone while stage t's bound pass (which only reads ρ_t,
    // ρ_{t−1} and earlier draws) runs beside it: on two threads the passes hide behind the
    // training; on one they run in the same order as before.
    let mut pending: Option<Trained> = None;
    for (k, stage) in plan.stages.iter().enumerate() {
        if stage.role == Role::Prior {
            continue;
        }
        let (done, trained) = rayon::join(
            || {
                pending
                    .take()
                    .map(|t| measure_stage(&pass, t, &mut measured))
            },
            || {
                statements.train(&mut shared, k, stage, &prior, &mut |p| {
                    stage_progress(stage.index, p)
                })
            },
        );
        done.transpose()?;
        let trained = trained?;
        fit_seconds += trained.seconds;
        prior = trained.post.clone();
        pending = Some(trained);
    }
    if let Some(t) = pending {
        measure_stage(&pass, t, &mut measured)?;
    }
    Ok(ChainFit {
        method: plan.method,
        prior_end: plan.prior_end,
        block_prior,
        statements: measured.out,
        final_posterior: prior,
        final_empirical: measured.final_empirical,
        last_portion: measured.last_portion,
        fit_seconds,
        bound_seconds: measured.seconds,
    })
}

/// A chain's first prior: `block_prior` when another chain has fitted it, else built here
/// on the prior block `0..plan.prior_end` ([`build_prior`]).
pub(super) fn first_prior(
    config: &Config,
    problem: &Problem,
    plan: &ChainPlan,
    chain: u64,
    block_prior: Option<&Posterior>,
    progress: &mut dyn FnMut(&fit::Progress) -> Control,
) -> Result<Posterior, CertifyError> {
    if let Some(p) = block_prior {
        return Ok(p.clone());
    }
    // The prior block: a restricted copy of the problem, so nothing else can leak in (made
    // only here: a chain handed its block prior needs no copy).
    let prior_block = problem.restrict(0..plan.prior_end);
    Ok(build_prior(config, &prior_block, chain, progress)?.0)
}

/// What training a chain's statement stages reads besides the stage: the chain's trainer
/// settings, its seed index and the δ each statement is bounded at.
struct Statements<'a> {
    st: StageTrainer<'a>,
    problem: &'a Problem,
    chain: u64,
    d_stmt: f64,
}

impl Statements<'_> {
    /// Train statement stage `k` (`stage`) from `prior`, ρ_{t−1}, with its objective: on the
    /// chain's `shared` optimizer under `train.shared_optimizer`, else on a fresh one.
    fn train(
        &self,
        shared: &mut Trainer,
        k: usize,
        stage: &StagePlan,
        prior: &Posterior,
        progress: &mut dyn FnMut(&fit::Progress) -> Control,
    ) -> Result<Trained, CertifyError> {
        let (config, problem) = (self.st.config, self.problem);
        let t0 = Instant::now();
        let n_units = objective_n(problem, stage, config.sample_unit);
        let objective = stage_objective(config, stage.role, n_units, self.d_stmt);
        let mut own;
        let trainer = if config.train.shared_optimizer {
            shared
        } else {
            own = Trainer::new(self.st.options(false, k + 1, self.chain))
                .map_err(fit_err)?
                .with_final_loss_pass(false);
            &mut own
        };
        let reference = objective.needs_reference().then_some(prior);
        let (post, report) = self.st.train(
            trainer,
            prior,
            prior,
            reference,
            problem,
            stage.train.clone(),
            &objective,
            progress,
        )?;
        Ok(Trained {
            k,
            stage: stage.clone(),
            prior: prior.clone(),
            post,
            report,
            seconds: t0.elapsed().as_secs_f64(),
        })
    }
}

/// What a stage's bound pass reads besides the stage itself (`clip` and `segments` are
/// resolved from `config` once per chain).
struct BoundPass<'a> {
    config: &'a Config,
    problem: &'a Problem,
    chain: u64,
    clip: f64,
    segments: &'a Segments,
    /// Stages in the plan (the last one may also state the last-portion bound).
    total: usize,
}

/// A trained stage waiting for its bound pass: ρ_t (`post`) and the prior it started from.
struct Trained {
    k: usize,
    stage: StagePlan,
    prior: Posterior,
    post: Posterior,
    report: fit::TrainReport,
    seconds: f64,
}

/// The bound passes' results so far, in stage order.
struct Measured {
    out: Vec<StatementData>,
    /// ρ_{t−1}'s draws on U_{t−1}, reused as the reference draws of stage t.
    previous: Option<(Range<usize>, Vec<f64>)>,
    last_portion: Option<(f64, UnitMeasure, UnitMeasure)>,
    final_empirical: [f64; 2],
    seconds: f64,
}

impl Default for Measured {
    fn default() -> Self {
        Measured {
            out: Vec::new(),
            previous: None,
            last_portion: None,
            final_empirical: [f64::NAN; 2],
            seconds: 0.0,
        }
    }
}

/// The bound pass of one trained stage on U_t: m draws per unit, posteriors drawn
/// independently; appends its statement's ingredients to `measured`.
fn measure_stage(b: &BoundPass, t: Trained, measured: &mut Measured) -> Result<(), CertifyError> {
    let (config, problem, clip) = (b.config, b.problem, b.clip);
    let m = config.mc_draws;
    let (stage, post, prior) = (&t.stage, &t.post, &t.prior);
    let t1 = Instant::now();
    let kl = post.kl(prior).map_err(fit_err)?;
    let seed = derive_seed(config.seed, SEED_BOUND, stage_stream(b.chain, stage.index));
    let lt = loss_draws(post, problem, stage.bound.clone(), m, seed, clip)?;
    let (episode, transition) = match stage.role {
        Role::First => (
            measure_loss(&lt, problem, stage.bound.clone(), SampleUnit::Episode),
            measure_loss(&lt, problem, stage.bound.clone(), SampleUnit::Transition),
        ),
        _ => {
            // ρ_{t−1}'s draws on U_{t−1} ⊇ U_t from the previous statement are independent
            // draws of the prior, independent of ρ_t's draws: reuse their U_t columns.
            let lp = match measured.previous.take() {
                Some((prev_eps, prev)) => columns(&prev, m, problem, prev_eps, stage.bound.clone()),
                None => {
                    let rseed =
                        derive_seed(config.seed, SEED_REF, stage_stream(b.chain, stage.index));
                    loss_draws(prior, problem, stage.bound.clone(), m, rseed, clip)?
                }
            };
            let delta: Vec<f64> = lt
                .iter()
                .zip(&lp)
                .map(|(a, r)| a - config.excess_gamma * r)
                .collect();
            let excess =
                |unit| measure_excess(&delta, problem, stage.bound.clone(), unit, b.segments);
            (excess(SampleUnit::Episode), excess(SampleUnit::Transition))
        }
    };
    if t.k + 1 == b.total && stage.role == Role::Excess {
        // ρ_T against ρ_{T−1} on S_T alone: the last-portion bound (a separate statement).
        let sub = columns(&lt, m, problem, stage.bound.clone(), stage.train.clone());
        measured.last_portion = Some((
            kl,
            measure_loss(&sub, problem, stage.train.clone(), SampleUnit::Episode),
            measure_loss(&sub, problem, stage.train.clone(), SampleUnit::Transition),
        ));
    }
    let train_loss = mean(&columns(
        &lt,
        m,
        problem,
        stage.bound.clone(),
        stage.train.clone(),
    ));
    let final_of = |unit| mean(&unit_values(&lt, problem, stage.bound.clone(), unit));
    measured.final_empirical = [
        final_of(SampleUnit::Episode),
        final_of(SampleUnit::Transition),
    ];
    measured.previous = Some((stage.bound.clone(), lt));
    measured.seconds += t1.elapsed().as_secs_f64();
    measured.out.push(StatementData {
        index: stage.index,
        episodes: stage.bound.clone(),
        n_train: problem.pair_range(stage.train.clone()).len(),
        kl,
        train_loss,
        epochs_run: t.report.epochs_run,
        best_epoch: t.report.best_epoch,
        seconds: t.seconds,
        episode,
        transition,
    });
    Ok(())
}
