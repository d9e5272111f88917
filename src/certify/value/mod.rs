//! The value-risk certificate: which chains to fit, the baselines, the candidates of the
//! headline at their shares of δ, and the planning block. Submodules: `plan` (stage plans),
//! `chain` (fitting a chain), `measure` (bound-pass measurements), `report` (what the
//! certificate holds), `headline` (a predictor's statements), `select` (budgets and the
//! choice), `planning` (what would move the bound), `baselines` (the constant).
//!
//! Validity invariant, kept by construction: a chain is a *prior block* (episodes
//! `0..prior_end`) followed by stating stages whose bound samples U_t lie in
//! `prior_end..E`. Everything the first prior contains — the input/target standardization
//! and the prior-building fits — is computed by `build_prior` from
//! `problem.restrict(0..prior_end)` alone, a copy that holds no other episode; the prior of
//! a later stage t is ρ_{t−1}, trained only on S_{t−1} (disjoint from U_t).

use std::ops::Range;
use std::sync::Mutex;
use std::time::Instant;

use rayon::prelude::*;

use serde::Serialize;

use super::CertifyError;
use super::arriving::TestProblem;
use super::config::{Config, Method, SampleUnit, Standardize};
use super::problem::Problem;
use crate::fit::{self, Control};

use chain::{ChainFit, first_prior, fit_chain};
use headline::{ChainEval, Ctx, Fixed, Headline, chain_headline, evaluate_chain, fixed_headline};
use plan::{ChainPlan, plan_nr_i, plan_nr_ni, plan_recursive};
use planning::PlanInputs;
pub use planning::Planning;
pub use report::{
    Baseline, Baselines, ByUnit, LastPortion, PortionReport, ValueOutcome, ValueRisk,
};
use report::{excess_segments, method_name};
use select::Budget;
pub use select::{Candidate, CandidateKind};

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

impl Progress {
    /// The progress of stage `stage` of `stages` in chain `chain`, at the trainer's `p`.
    fn of_fit(chain: &'static str, stage: usize, stages: usize, p: &fit::Progress) -> Progress {
        Progress {
            chain,
            stage,
            stages,
            epoch: p.epoch,
            batch: p.batch,
            batches: p.batches,
            loss: p.loss,
        }
    }
}

mod baselines;
mod chain;
mod headline;
mod measure;
mod plan;
mod planning;
mod report;
mod select;

use crate::fit::derive_seed;

/// Label of the draws of π₀'s means (index: the chain).
const SEED_INIT: u64 = 1;
/// Label of a stage's training draws: shuffles and ε (index: [`stage_stream`]).
const SEED_TRAIN: u64 = 2;
/// Label of a stage's bound-pass Monte-Carlo draws (index: [`stage_stream`]).
const SEED_BOUND: u64 = 3;
/// Label of the reference (prior) draws of a stage's excess loss (index: [`stage_stream`]).
const SEED_REF: u64 = 4;
/// Label of the draws that evaluate the headline on test data (index 0).
const SEED_EVAL: u64 = 5;

/// Stage indices per chain in the index of a derived seed: chain c, stage t has index
/// c·1000 + t, distinct for every (c, t) because t < 1000.
const STAGES_PER_CHAIN: u64 = 1000;
const _: () = assert!((super::cost::caps::MAX_STAGES as u64) < STAGES_PER_CHAIN);

/// The `method` label of the constant-predictor headline and baseline (not a [`Method`]: the
/// constant is a baseline every method is compared with, and a candidate of `select`).
const CONSTANT_METHOD: &str = "constant";

/// The share of the zero predictor's training loss at or above which a learned headline's
/// training loss earns the note "does no better than predicting zero": within 10 % of it.
const ZERO_PREDICTOR_SHARE: f64 = 0.9;

/// The index of stage `stage` of chain `chain` in [`derive_seed`]: c·1000 + t.
fn stage_stream(chain: u64, stage: usize) -> u64 {
    chain * STAGES_PER_CHAIN + stage as u64
}

pub(crate) fn loss_clip(config: &Config) -> Result<f64, CertifyError> {
    config.loss.clip.ok_or_else(|| {
        CertifyError::Config(super::config::ConfigError::Missing {
        key: "loss.clip".into(),
        why: "the value-risk bound needs a declared loss clip C (ℓ = min((f(x) − G)², C)/C), e.g. \
              loss.clip=500000 for Ant (paper: Walker2d 3e5, HalfCheetah 9e5, else 3e5): \
              `--set loss.clip=500000` in the CLI, `?loss.clip=500000` in the service; \
              it is never derived from the data being bounded"
            .into(),
    })
    })
}

fn fit_err(e: fit::FitError) -> CertifyError {
    match e {
        fit::FitError::Cancelled => CertifyError::Cancelled,
        fit::FitError::NonFinite(what) => CertifyError::Diverged(what),
        other => CertifyError::Data(format!("fit: {other}")),
    }
}

/// The share of the validation episodes that builds the prior of NR-I, the holdout network
/// and the constant when `split` is null. At the episode unit under `select`, the bound's
/// floor ≈ ln(1/δ)/n is what limits the certificate, so the bound sample gets as many
/// episodes as a prior can spare: f = clamp(10/E, 1/4, 1/2) (25 of 100 episodes build the
/// prior, 75 make the bound; 10 of 24). Elsewhere (the transition unit, where n counts
/// steps, and every other method) the first half, as method.md's baselines.
pub fn auto_split(episodes: usize, unit: SampleUnit, method: Method) -> f64 {
    if method == Method::Select && unit == SampleUnit::Episode {
        (10.0 / episodes.max(1) as f64).clamp(0.25, 0.5)
    } else {
        0.5
    }
}

/// Write the episode-count-dependent defaults into `config` (so the certificate records
/// the values used): `split` when null, and `selection.recursive = 0` when the portions need
/// more episodes than there are.
pub fn resolve_for_episodes(config: &mut Config, episodes: usize) {
    if config.split.is_none() {
        config.split = Some(auto_split(episodes, config.sample_unit, config.method));
    }
    // Under `select`, too few episodes for the portion schedule drop the recursive
    // candidate (its share of δ goes unused) instead of refusing the upload: the count
    // is known before any bound is computed, so the choice stays data-free.
    if config.method == Method::Select
        && config.selection.recursive > 0.0
        && config.selection.holdout + config.selection.nr_i + config.selection.constant > 0.0
        && chain_portions(episodes, config).is_err()
    {
        config.selection.recursive = 0.0;
    }
}

/// The recursive chain's portions of `episodes` under `config`
/// ([`super::problem::cut_portions`]), each of at least 2 episodes under early stopping:
/// every portion is trained on, and early stopping holds out part of it (one episode to fit
/// on, one held out). A 1-episode first portion failed its fit after the service's `202`
/// (re-probe: `portions=0.04,1` on 20 episodes).
pub(crate) fn chain_portions(
    episodes: usize,
    config: &Config,
) -> Result<Vec<Range<usize>>, CertifyError> {
    let portions = super::problem::cut_portions(episodes, &config.portions)?;
    if !config.train.early_stopping {
        return Ok(portions);
    }
    match portions.iter().position(|p| p.len() < 2) {
        None => Ok(portions),
        Some(i) => Err(CertifyError::Setting {
            key: "portions".into(),
            reason: format!(
                "portion {} of {} holds {} of the {episodes} validation episodes, and early \
                 stopping holds out part of every portion it trains on, so each needs at least \
                 2 (one to fit on, one held out): give larger portions, more episodes, or \
                 train.early_stopping=false",
                i + 1,
                portions.len(),
                portions[i].len()
            ),
        }),
    }
}

/// The end h of the prior block: ⌊split·E⌋ clamped to 1..E−1.
fn split_end(config: &Config, episodes: usize) -> usize {
    let f = config
        .split
        .unwrap_or_else(|| auto_split(episodes, config.sample_unit, config.method));
    ((f * episodes as f64).floor() as usize).clamp(1, episodes.saturating_sub(1).max(1))
}

/// The chains a run under `config` fits (R-I, NR-I, NR-NI), for cost estimates.
pub(crate) fn chains(config: &Config) -> Vec<Method> {
    chains_to_fit(config, &Budget::of(config))
}

/// Whether the run cuts the episodes into `portions` (only the recursive chain does).
pub(crate) fn uses_portions(config: &Config) -> bool {
    Budget::of(config).recursive.is_some()
}

/// The run-time setting guards of [`value_risk`], for checks before any fit.
pub(crate) fn check_run_settings(config: &Config, episodes: usize) -> Result<(), CertifyError> {
    check_settings(config, &Budget::of(config), episodes)
}

/// Which chains the run fits: those the headline's candidates need, and the network
/// baselines unless turned off. The holdout network is the NR-I chain's prior.
fn chains_to_fit(config: &Config, budget: &Budget) -> Vec<Method> {
    let mut wanted = Vec::new();
    if budget.recursive.is_some() {
        wanted.push(Method::Recursive);
    }
    if budget.nr_i.is_some() || budget.holdout.is_some() || config.baselines {
        wanted.push(Method::NrI);
    }
    if config.method == Method::NrNi || config.baselines {
        wanted.push(Method::NrNi);
    }
    wanted
}

/// Settings the run cannot honour, found before any fit.
fn check_settings(config: &Config, budget: &Budget, episodes: usize) -> Result<(), CertifyError> {
    if config.model.standardize == Standardize::FirstPortion
        && config.bound_start < 2
        && budget.recursive.is_some()
    {
        // bound_start ranges over 1..=T: with T = 1 only the standardization can change.
        let fix = match config.stages {
            1 => "with one portion (T = 1) set model.standardize=none, or give more portions",
            _ => "set bound_start ≥ 2 or model.standardize=none",
        };
        return Err(CertifyError::Setting {
            key: "bound_start".into(),
            reason: format!(
                "model.standardize=first_portion computes the standardization from S_1, so the \
                 recursive bounds must exclude S_1: {fix}"
            ),
        });
    }
    if episodes < 2 {
        return Err(CertifyError::Setting {
            key: "method".into(),
            reason: format!(
                "{episodes} validation episode(s): the baselines need at least 2 (a prior block and a bound sample)"
            ),
        });
    }
    let h = split_end(config, episodes);
    if config.train.early_stopping && chains_to_fit(config, budget).contains(&Method::NrI) {
        check_early_stopping_blocks(h, episodes)?;
    }
    let f = config
        .split
        .unwrap_or_else(|| auto_split(episodes, config.sample_unit, config.method));
    let prior = (f * episodes as f64).floor();
    if prior < 1.0 || prior > (episodes - 1) as f64 {
        // `split_end` would clamp it, and the certificate record a split it did not use.
        return Err(CertifyError::Setting {
            key: "split".into(),
            reason: format!(
                "{} of {episodes} validation episodes puts {prior} in the prior block, which \
                 needs from 1 to {} of them (the rest is the bound sample): give a split from \
                 1/{episodes} to {}/{episodes}",
                super::show::shortest(f),
                episodes - 1,
                episodes - 1
            ),
        });
    }
    Ok(())
}

/// Early stopping holds out part of each block it trains on, so the NR-I chain's prior block
/// (`h` episodes) and bound sample (`episodes − h`) need at least 2 episodes each.
fn check_early_stopping_blocks(h: usize, episodes: usize) -> Result<(), CertifyError> {
    let fix = "train.early_stopping=false, or more episodes";
    let (key, reason) = if episodes < 4 {
        (
            "train.early_stopping",
            format!(
                "{episodes} validation episodes: early stopping holds out part of the prior \
                 block and of the bound sample, so each needs at least 2 (4 episodes); give {fix}"
            ),
        )
    } else if h < 2 || episodes - h < 2 {
        let (block, size) = match h < 2 {
            true => ("the prior block", h),
            false => ("the bound sample", episodes - h),
        };
        (
            "split",
            format!(
                "{block} is {size} of the {episodes} validation episodes, and early stopping \
                 holds out part of it, so it needs at least 2 (one to fit on, one held out): \
                 give a split between 2/{episodes} and {}/{episodes}, {fix}",
                episodes - 2
            ),
        )
    } else {
        return Ok(());
    };
    Err(CertifyError::Setting {
        key: key.into(),
        reason,
    })
}

/// The value-risk certificate and its baselines for `problem` (validation) under `config`.
pub(super) fn value_risk(
    config: &Config,
    problem: &Problem,
    test: TestProblem<'_>,
    portions: &[Range<usize>],
    progress: &mut (dyn FnMut(&Progress) -> Control + Send),
) -> Result<ValueOutcome, CertifyError> {
    let clip = loss_clip(config)?;
    let e = problem.episodes();
    let budget = Budget::of(config);
    check_settings(config, &budget, e)?;
    let h = split_end(config, e);

    let ctx = Ctx {
        config,
        problem,
        test,
        clip,
        segments: excess_segments(config)?,
        eval_seed: derive_seed(config.seed, SEED_EVAL, 0),
    };
    let t_chains = Instant::now();
    let (fits, evals): (Vec<ChainFit>, Vec<ChainEval>) =
        fit_chains(&ctx, portions, &budget, h, progress)?
            .into_iter()
            .unzip();
    let (fit_seconds, mut bound_seconds) = wall_split(t_chains.elapsed().as_secs_f64(), &fits);

    let t_b = Instant::now();
    let fitted = Fitted { fits, evals };
    let c = baselines::best_constant(problem.y_of(0..h), clip);
    let baselines = fitted.baselines(&ctx, c, h)?;
    let heads = fitted.candidates(&ctx, &budget, c, h)?;
    let multi = matches!(config.method, Method::Select | Method::Best);
    let (head, candidates) = choose(heads, multi, clip)?;
    let planning = planning::plan(PlanInputs {
        recipe: &head.recipe,
        bound: head.bound,
        empirical: head.empirical,
        n: head.n,
        episodes: e,
        clip,
        target_raw: config.planning.target,
        train_sq_errors: head.train_sq_errors.clone(),
    })?;
    bound_seconds += t_b.elapsed().as_secs_f64();

    let notes = notes_for(config, &head, &baselines, &planning, &candidates, problem);
    let union = union_text(config, &candidates, &head);
    let test_unit = head.test.map(|t| t.at(config.sample_unit));
    let (d, dm) = (config.delta, config.delta_mc);
    let value_risk = ValueRisk {
        method: head.method,
        bound: head.bound,
        bound_raw: head.bound * clip,
        confidence: 1.0 - d - dm,
        delta: d,
        delta_mc: dm,
        union,
        empirical: head.empirical,
        train: head.train,
        test: test_unit,
        test_raw: test_unit.map(|t| t * clip),
        test_by_unit: head.test,
        last_portion_bound: head.last_portion.as_ref().map(|l| l.bound),
        last_portion: head.last_portion,
        portions: head.portions,
        by_unit: head.by_unit,
        candidates,
        planning,
    };
    Ok(ValueOutcome {
        value_risk,
        baselines,
        fit_seconds,
        bound_seconds,
        notes,
    })
}

/// The fitted chains with their evaluations, in [`chains_to_fit`]'s order.
struct Fitted {
    fits: Vec<ChainFit>,
    evals: Vec<ChainEval>,
}

impl Fitted {
    fn chain(&self, m: Method) -> Result<(&ChainFit, &ChainEval), CertifyError> {
        let i = self
            .fits
            .iter()
            .position(|f| f.method == m)
            .ok_or_else(|| CertifyError::Data(format!("internal: chain {m:?} was not fitted")))?;
        Ok((&self.fits[i], &self.evals[i]))
    }

    /// The headline of chain `m` stated at (δ, δ_mc) = (`d`, `dm`).
    fn headline(
        &self,
        ctx: &Ctx<'_>,
        name: &'static str,
        m: Method,
        d: f64,
        dm: f64,
    ) -> Result<Headline, CertifyError> {
        let (fit, eval) = self.chain(m)?;
        chain_headline(ctx, name, fit, eval, d, dm)
    }

    /// The baselines, each a separate statement at the run's δ (and δ_mc): the constant `c`
    /// fitted on episodes `0..h`, and with `baselines` set NR-NI and NR-I.
    fn baselines(&self, ctx: &Ctx<'_>, c: f64, h: usize) -> Result<Baselines, CertifyError> {
        let (config, clip, e) = (ctx.config, ctx.clip, ctx.problem.episodes());
        let (d, dm) = (config.delta, config.delta_mc);
        let constant = fixed_headline(ctx, CONSTANT_METHOD, Fixed::Constant(c), h, d)?.baseline(
            clip,
            format!(
                "constant prediction {c:.3} fitted on episodes 0..{h}; test-set kl bound kl⁻¹⁺(L̂, ln(1/δ)/n) on episodes {h}..{e}"
            ),
        );
        if !config.baselines {
            return Ok(Baselines {
                constant,
                nr_ni: None,
                nr_i: None,
            });
        }
        Ok(Baselines {
            constant,
            nr_ni: Some(self.headline(ctx, "nr-ni", Method::NrNi, d, dm)?.baseline(
                clip,
                "one posterior trained on all validation episodes against the data-free prior π_0; PAC-Bayes-kl on all of them".into(),
            )),
            nr_i: Some(self.headline(ctx, "nr-i", Method::NrI, d, dm)?.baseline(
                clip,
                format!("prior trained on episodes 0..{h}, posterior trained on episodes {h}..{e}; PAC-Bayes-kl on those"),
            )),
        })
    }

    /// The headline's candidates, in a fixed order (holdout network, NR-I, constant,
    /// recursive; NR-NI alone when it is the method), each at its share of `budget`.
    fn candidates(
        &self,
        ctx: &Ctx<'_>,
        budget: &Budget,
        c: f64,
        h: usize,
    ) -> Result<Vec<Headline>, CertifyError> {
        let config = ctx.config;
        let mut heads = Vec::new();
        if let Some((dk, _)) = budget.holdout {
            let prior = self
                .chain(Method::NrI)?
                .0
                .block_prior
                .as_ref()
                .ok_or_else(|| CertifyError::Data("internal: NR-I has no prior block".into()))?;
            heads.push(fixed_headline(
                ctx,
                "holdout",
                Fixed::Network(prior),
                h,
                dk,
            )?);
        }
        if let Some((dk, dmk)) = budget.nr_i {
            heads.push(self.headline(ctx, "nr-i", Method::NrI, dk, dmk)?);
        }
        if let Some((dk, _)) = budget.constant {
            heads.push(fixed_headline(
                ctx,
                CONSTANT_METHOD,
                Fixed::Constant(c),
                h,
                dk,
            )?);
        }
        if let Some((dk, dmk)) = budget.recursive {
            heads.push(self.headline(ctx, "recursive", Method::Recursive, dk, dmk)?);
        }
        if config.method == Method::NrNi {
            let (d, dm) = (config.delta, config.delta_mc);
            heads.push(self.headline(ctx, "nr-ni", Method::NrNi, d, dm)?);
        }
        Ok(heads)
    }
}

/// The chosen headline ([`select::choose_index`]) and, when the method selects among
/// several (`multi`), every candidate as reported, the chosen one marked.
fn choose(
    mut heads: Vec<Headline>,
    multi: bool,
    clip: f64,
) -> Result<(Headline, Vec<Candidate>), CertifyError> {
    let mut candidates: Vec<Candidate> = if multi {
        heads.iter().map(|x| x.candidate(clip)).collect()
    } else {
        Vec::new()
    };
    let chosen = select::choose_index(&heads.iter().map(|x| x.bound).collect::<Vec<_>>())
        .ok_or_else(|| CertifyError::Data("internal: no headline candidate".into()))?;
    if let Some(cand) = candidates.get_mut(chosen) {
        cand.chosen = true;
    }
    Ok((heads.swap_remove(chosen), candidates))
}

/// Fit the run's chains (R-I, NR-I, NR-NI as [`chains_to_fit`] lists them) concurrently on
/// the current rayon pool, and evaluate each one ([`evaluate_chain`]: its train and test
/// risks) as soon as it is fitted, so the evaluations fill the time a thread would wait for
/// another chain. Each chain reads only the problem, its plan and seeds derived from its
/// index, so running them at once changes no number; the fits come back in list order and
/// the first error in that order is returned. `progress` is called from whichever chain
/// reports, one call at a time; after it answered [`Control::Cancel`] once, every chain gets
/// `Cancel` without a further call.
fn fit_chains(
    ctx: &Ctx<'_>,
    portions: &[Range<usize>],
    budget: &Budget,
    h: usize,
    progress: &mut (dyn FnMut(&Progress) -> Control + Send),
) -> Result<Vec<(ChainFit, ChainEval)>, CertifyError> {
    let (config, problem) = (ctx.config, ctx.problem);
    let progress = OneAtATime::new(progress);
    let report = |p: &Progress| progress.report(p);
    let setups = chain_setups(config, budget, portions, problem.episodes(), h);
    type Fitted = Result<(ChainFit, ChainEval), CertifyError>;
    let fit = |i: usize, block_prior: Option<&fit::Posterior>| -> Fitted {
        let (method, cfg, plan) = &setups[i];
        let train_delta = budget.train_delta(*method, config);
        let mut chain = fit_chain(
            cfg,
            problem,
            plan,
            chain_id(i),
            train_delta,
            block_prior,
            &mut |p| report(p),
        )?;
        let t = Instant::now();
        let eval = evaluate_chain(ctx, &chain)?;
        chain.bound_seconds += t.elapsed().as_secs_f64();
        Ok((chain, eval))
    };
    let Some((owner, sharers)) = shared_prior_block(&setups) else {
        let results: Vec<_> = (0..setups.len())
            .into_par_iter()
            .map(|i| fit(i, None))
            .collect();
        return results.into_iter().collect();
    };
    // The block prior is fitted once, as its owner's (with that chain's seed), on this thread
    // while the chains that do not start from it are spawned for the others; then the chains
    // that do, which an idle thread takes up without waiting for the spawned chains to end.
    let (cfg, plan) = (&setups[owner].1, &setups[owner].2);
    let stage = plan.stages.first().map_or(1, |s| s.index);
    let stages = plan.stages.last().map_or(1, |s| s.index);
    let name = report::method_name(setups[owner].0);
    let others = Mutex::new(Vec::new());
    let mut results: Vec<(usize, Fitted)> = Vec::new();
    rayon::scope(|s| {
        for i in (0..setups.len()).filter(|i| !sharers.contains(i)) {
            let (fit, others) = (&fit, &others);
            s.spawn(move |_| {
                let r = fit(i, None);
                if let Ok(mut o) = others.lock() {
                    o.push((i, r));
                }
            });
        }
        let prior = first_prior(cfg, problem, plan, chain_id(owner), None, &mut |p| {
            report(&Progress::of_fit(name, stage, stages, p))
        });
        results = match prior {
            Ok(prior) => sharers
                .par_iter()
                .map(|&i| (i, fit(i, Some(&prior))))
                .collect(),
            Err(e) => vec![(owner, Err(e))],
        };
    });
    let others = others
        .into_inner()
        .map_err(|_| CertifyError::Data("internal: a chain fit panicked".into()))?;
    results.extend(others);
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, r)| r).collect()
}

/// The chains a run fits, each with its settings and plan, in [`chains_to_fit`]'s order:
/// R-I on `portions`, NR-I with its prior on episodes `0..h`, NR-NI on all `e` episodes.
fn chain_setups(
    config: &Config,
    budget: &Budget,
    portions: &[Range<usize>],
    e: usize,
    h: usize,
) -> Vec<(Method, Config, ChainPlan)> {
    chains_to_fit(config, budget)
        .into_iter()
        .map(|method| match method {
            Method::Recursive => (
                method,
                config.clone(),
                plan_recursive(portions, config.bound_start),
            ),
            Method::NrI => (method, config.clone(), plan_nr_i(e, h)),
            // NR-NI never standardizes from data: its bound sample is all of it.
            _ => {
                let mut c = config.clone();
                c.model.standardize = Standardize::None;
                (method, c, plan_nr_ni(e))
            }
        })
        .collect()
}

/// A progress callback shared by concurrent chains: called one report at a time; after it
/// answered [`Control::Cancel`] once, every later report gets `Cancel` without a call.
struct OneAtATime<'p> {
    /// The callback, and whether it has answered `Cancel`.
    state: Mutex<(&'p mut Callback<'p>, bool)>,
}

/// A run's progress callback.
type Callback<'p> = dyn FnMut(&Progress) -> Control + Send + 'p;

impl<'p> OneAtATime<'p> {
    fn new(callback: &'p mut Callback<'p>) -> Self {
        OneAtATime {
            state: Mutex::new((callback, false)),
        }
    }

    fn report(&self, p: &Progress) -> Control {
        let Ok(mut guard) = self.state.lock() else {
            return Control::Cancel;
        };
        let (callback, cancelled) = &mut *guard;
        if *cancelled {
            return Control::Cancel;
        }
        let answer = callback(p);
        *cancelled = answer == Control::Cancel;
        answer
    }
}

/// The seed index of the `i`-th chain fitted.
fn chain_id(i: usize) -> u64 {
    i as u64 + 1
}

/// The chains that fit their first prior on one block under the same settings: R-I's
/// `0..portions[bound_start − 1].end` and NR-I's `0..h` coincide when `split` falls on that
/// portion edge (the default at the episode unit). Returns the owner (NR-I, whose prior is
/// also the holdout network) and every chain that starts from it. Sharing is valid because
/// the prior reads only the block, which neither chain's bounds use.
fn shared_prior_block(setups: &[(Method, Config, ChainPlan)]) -> Option<(usize, Vec<usize>)> {
    let find = |m: Method| setups.iter().position(|s| s.0 == m);
    let (r, n) = (find(Method::Recursive)?, find(Method::NrI)?);
    let same = setups[r].2.prior_end == setups[n].2.prior_end
        && setups[n].2.prior_end > 0
        && setups[r].1 == setups[n].1;
    same.then(|| (n, vec![r, n]))
}

/// The wall-clock time `wall` of the concurrent chain fits split into (training, bound
/// passes) in proportion to the chains' summed time in each phase (with one chain, or one
/// thread, that is each phase's own wall-clock time).
fn wall_split(wall: f64, fits: &[ChainFit]) -> (f64, f64) {
    let fit: f64 = fits.iter().map(|f| f.fit_seconds).sum();
    let bound: f64 = fits.iter().map(|f| f.bound_seconds).sum();
    if fit + bound <= 0.0 {
        return (wall, 0.0);
    }
    (wall * fit / (fit + bound), wall * bound / (fit + bound))
}

/// Which statements share the headline's budget, in words (validity review F7/F8).
fn union_text(config: &Config, candidates: &[Candidate], head: &Headline) -> String {
    let (d, dm) = (config.delta, config.delta_mc);
    let (ds, dms) = (super::show::shortest(d), super::show::shortest(dm));
    if candidates.is_empty() {
        return format!(
            "one chain ({}): its {} statement(s) share δ = {ds} and δ_mc = {dms} evenly; every other number of the certificate (by_unit, last_portion, baselines, policy) is a separate statement at its own δ",
            head.method,
            head.portions.len().max(1)
        );
    }
    let parts: Vec<String> = candidates
        .iter()
        .map(|c| {
            let up = |d| super::show::sci_up(d, 3);
            format!("{} (δ {}, δ_mc {})", c.method, up(c.delta), up(c.delta_mc))
        })
        .collect();
    format!(
        "the headline is the smallest of {} candidates stated at shares of the budget fixed before any bound data was seen: {}; together they use at most δ = {ds} and δ_mc = {dms}, so all hold at once with probability ≥ {}. by_unit, last_portion and the baselines are separate statements at their own δ",
        candidates.len(),
        parts.join(", "),
        super::show::lower(1.0 - d - dm, 4)
    )
}

/// Remarks a reader needs about the headline.
fn notes_for(
    config: &Config,
    head: &Headline,
    baselines: &Baselines,
    planning: &Planning,
    candidates: &[Candidate],
    problem: &Problem,
) -> Vec<String> {
    let clip = config.loss.clip.unwrap_or(1.0);
    let mut notes = Vec::new();
    if !candidates.is_empty() {
        notes.push(format!(
            "method={} chose {} ({}) among {}",
            method_label(config.method),
            head.method,
            super::show::upper(head.bound, 4),
            candidates
                .iter()
                .map(|c| format!("{} {}", c.method, super::show::upper(c.bound, 4)))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if config.method == Method::Select
        && config.selection.recursive == 0.0
        && let Err(e) = chain_portions(problem.episodes(), config)
    {
        // resolve_for_episodes dropped it (or the config gave it no share).
        notes.push(format!(
            "no recursive candidate: {e}; its share of δ, if any, goes unused"
        ));
    }
    let constant = &baselines.constant;
    if head.method != CONSTANT_METHOD && head.bound >= constant.bound {
        notes.push(format!(
            "the value-risk bound {} is no better than the constant-predictor baseline {}{}",
            super::show::upper(head.bound, 4),
            super::show::upper(constant.bound, 4),
            match planning.advice.first() {
                Some(a) => format!("; what would move it: {a}"),
                None => String::new(),
            }
        ));
    }
    let zero_loss = measure::mean(
        &problem
            .y
            .iter()
            .map(|&g| measure::loss01(0.0, g, clip))
            .collect::<Vec<_>>(),
    );
    if head.method != CONSTANT_METHOD
        && head
            .train
            .is_some_and(|t| t >= ZERO_PREDICTOR_SHARE * zero_loss)
    {
        let train = head.train.unwrap_or(f64::NAN);
        let how = if train > zero_loss {
            "is above the loss of predicting zero"
        } else {
            "is within 10 % of the loss of predicting zero"
        };
        notes.push(format!(
            "the headline predictor's training loss {train:.4} {how} ({zero_loss:.4}): this recipe does no better than predicting zero"
        ));
    }
    notes
}

fn method_label(m: Method) -> &'static str {
    match m {
        Method::Select => "select",
        Method::Best => "best",
        other => method_name(other),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The seed of every use `certify` makes of the configured seed (π₀, a stage's training,
    /// bound pass and reference draws, the test evaluation), pinned to literal values computed
    /// once for seed 42. A certificate records only `config.seed`, so relabelling a use or
    /// changing the chain/stage index would change every recorded certificate's numbers; the
    /// generator's own streams are pinned in `fit`'s `seeded_streams_are_pinned`.
    #[test]
    fn derived_seeds_are_pinned() {
        let seed = 42;
        let got = [
            derive_seed(seed, SEED_INIT, 0),
            derive_seed(seed, SEED_TRAIN, stage_stream(0, 2)),
            derive_seed(seed, SEED_BOUND, stage_stream(1, 2)),
            derive_seed(seed, SEED_REF, stage_stream(1, 2)),
            derive_seed(seed, SEED_EVAL, 0),
        ];
        let pinned = [
            0xBDD7_3226_2FEB_6E95,
            0x7140_9107_E66A_2555,
            0x86AD_1BA3_53C6_4C64,
            0xD357_C856_DC75_7685,
            0x3A37_9037_1A46_687B,
        ];
        assert_eq!(got, pinned);
    }
}
