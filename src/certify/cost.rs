//! What a job costs, decided before it is accepted: absolute [`caps`] on every setting that
//! scales work or memory (checked when the settings resolve), and one [`estimate`] per job
//! of its floating-point operations and peak memory from the resolved settings and the
//! upload's counts, checked against a [`Budget`] by [`check`].
//!
//! # The estimate
//!
//! With E episodes, S steps, stride s and episode lengths L_e, the kept pairs are
//! n = Σ_e ⌈L_e / s⌉; the input dimension is d = obs_dim (+ 1 with the time feature); the
//! network has layer dims d, h_1, …, h_k, 1, so W = Σ_i dim_i·dim_{i+1} weights and
//! P = W + Σ_i dim_{i+1} Gaussian parameters (a mean and a log-variance each).
//!
//! A minibatch row costs about 13·W FLOPs in training (local reparameterization: two matrix
//! products forward, μ·x and σ²·x², 2 FLOPs a multiply-add, the backward pass twice the
//! forward, plus the early-stopping holdout), and 4·W in a sampling pass; every optimizer
//! step touches each parameter about 20 times. Per chain c with training rows R_c (pairs ×
//! epochs, prior-building fits included), minibatches B_c and bound rows U_c (Σ over its
//! stating stages of the pairs it bounds on):
//!
//! FLOPs = Σ_c [13·W·R_c + 20·P·B_c + 4·W·mc_draws·U_c] + 4·W·(n + n_test)·chains.
//!
//! The chains are the headline's (R-I; NR-NI; NR-I; R-I and NR-I for `best`) and, with
//! `baselines`, NR-NI and NR-I.
//!
//! Peak bytes are the process itself (64 MiB), the parsed rollouts (4 bytes a value, 8 a
//! reward, ~26 an episode) and the learning problem (4·d + 8 bytes a pair, twice for the
//! copies a stage restricts to, and 8 bytes a step of returns), and then, for each fit or
//! bound pass that can run at once, 96 bytes a parameter (the posterior, its gradients and
//! Adam moments, early stopping's best, the prior and the reference, and the chain's
//! posteriors awaiting their bound pass: [`FIT_BYTES_PER_PARAM`]), the activations of a
//! minibatch (12 f32 per unit and row) and of a sampling pass (per unit and chunk row, 4
//! f32 a chunk of noise in each of two windows of [`noise_window`](crate::fit::noise_window)
//! chunks, and 16 for a chunk's layer buffers) and the bound pass's draws, 28 bytes per
//! (draw, pair): the f32 outputs, the f64 losses of this stage and the previous one, and the
//! unit values. What can run at once is the chains' trainings and, beside each chain that
//! states more than one stage, the bound pass of its previous stage, at most one per thread:
//!
//! bytes = 64 MiB + rollouts + problem + min(threads, tasks) · (96·P + activations + draws).
//!
//! It is an estimate, not a measurement: its use is to refuse before the `202` the jobs that
//! would take days or more memory than the machine has, and to say what they would cost.
//! It counts every epoch, so with early stopping it is an upper estimate of the work; the
//! memory is an upper estimate too, counting every task that could run at once as a whole
//! fit. Measured (`/usr/bin/time`, one epoch, the cartpole and Ant examples, memory probe
//! of 2026-12-25), the estimate over the peak RSS is 1.08 on one thread and 1.19 on two at
//! `model.hidden=16384`, 1.19 at 32,768 and 1.13 at 65,536 on two, 1.30–1.44 with
//! minibatches of 4,096, 1.6–1.8 at width 2,048, and 2.1–2.9 for the default network, where
//! the process's own 64 MiB dominates; no run peaked above it. (Before the noise windows
//! were capped and counted, 65,536 units on two threads peaked at 3.9 GiB against an
//! estimate of 2.4.) Measured earlier with `riskcert bench scaling`: 1.35–1.72 for a single
//! chain (`method=recursive`, `nr-i`, `nr-ni`), 1.37 for 1,120 episodes and a 16-unit
//! network on two threads (parsing dominates). The shipped example
//! as it then was (24 episodes, 20 601 steps, one core): `preset=paper` is estimated
//! at 2.4·10¹⁰ FLOPs and took 2.9 s of fit and bounds (≈ 8 GFLOP/s); the tight defaults are
//! estimated at 6.6·10¹¹ FLOPs and took 8 s (early stopping).

use std::fmt;

use serde::Serialize;

use super::CertifyError;
use super::config::{Config, ConfigError, Method, bad};
use crate::rollout::RolloutSet;

/// Absolute upper bounds of the settings that scale work or memory, whatever the data: no
/// value a user can type makes a single allocation overflow or exceed a few GiB by itself.
/// (What a setting costs *on the data* is [`estimate`]d below and checked by the service
/// against its [`Budget`].)
pub mod caps {
    /// Most hidden layers.
    pub const MAX_DEPTH: usize = 16;
    /// Widest hidden layer.
    pub const MAX_WIDTH: usize = 65_536;
    /// Most weights between hidden layers, Σ h_i·h_{i+1} (2³⁰: 4 GiB per f32 copy).
    pub const MAX_HIDDEN_WEIGHTS: usize = 1 << 30;
    /// Most posterior draws per unit in the bound pass.
    pub const MAX_MC_DRAWS: usize = 100_000;
    /// Most epochs of a stage (`train.epochs`, `train.prior_epochs`).
    pub const MAX_EPOCHS: usize = 1_000_000;
    /// Most portions T.
    pub const MAX_STAGES: usize = 64;
    /// Most split-kl segments K.
    pub const MAX_EXCESS_SEGMENTS: usize = 64;
    /// Largest minibatch.
    pub const MAX_BATCH_SIZE: usize = 1 << 20;
    /// The range of `init_log_var` and `prior_log_var`: σ² from e^−40 ≈ 4·10^−18 to
    /// e^20 ≈ 5·10^8. Within ±80, where σ² and 1/σ² are finite in f32, the fit still
    /// diverged on the example at 40 (draws that large overflow the network's f32 sums) and
    /// at −60 to −80 (1/σ² overflows the KL's gradient); −40 to 20 fitted under every method.
    pub const LOG_VAR_RANGE: (f64, f64) = (-40.0, 20.0);

    /// The whole numbers a count setting takes, `(least, most)`: where it refuses 0, and its
    /// cap above, so that a value beyond 64 bits is answered with the setting's own range
    /// rather than its type's (`stages=1e20` said "from 0 to 18446744073709551615").
    /// `bound_start` is also at most `stages`, `model.hidden` is per layer.
    pub fn count_range(key: &str) -> Option<(u64, u64)> {
        let most = |x: usize| x as u64;
        Some(match key {
            "stages" | "bound_start" => (1, most(MAX_STAGES)),
            "mc_draws" => (1, most(MAX_MC_DRAWS)),
            "excess_segments" => (1, most(MAX_EXCESS_SEGMENTS)),
            "train.epochs" => (1, most(MAX_EPOCHS)),
            "train.prior_epochs" => (0, most(MAX_EPOCHS)),
            "train.batch_size" => (1, most(MAX_BATCH_SIZE)),
            "model.hidden" => (1, most(MAX_WIDTH)),
            "stride"
            | "time_limit"
            | "train.patience"
            | "train.statement_patience"
            | "train.max_steps" => (1, u64::MAX),
            _ => return None,
        })
    }
}

fn at_most(key: &str, v: usize, max: usize) -> Result<(), ConfigError> {
    if v > max {
        return Err(bad(key, format!("{v} is over the maximum {max}")));
    }
    Ok(())
}

/// The absolute caps of [`caps`].
pub(super) fn check_caps(c: &Config) -> Result<(), ConfigError> {
    at_most("stages", c.stages, caps::MAX_STAGES)?;
    at_most("mc_draws", c.mc_draws, caps::MAX_MC_DRAWS)?;
    at_most(
        "excess_segments",
        c.excess_segments,
        caps::MAX_EXCESS_SEGMENTS,
    )?;
    at_most("train.epochs", c.train.epochs, caps::MAX_EPOCHS)?;
    at_most("train.prior_epochs", c.train.prior_epochs, caps::MAX_EPOCHS)?;
    at_most("train.batch_size", c.train.batch_size, caps::MAX_BATCH_SIZE)?;
    let h = &c.model.hidden;
    if h.len() > caps::MAX_DEPTH {
        return Err(bad(
            "model.hidden",
            format!("{} layers is over the maximum {}", h.len(), caps::MAX_DEPTH),
        ));
    }
    if let Some(&w) = h.iter().find(|&&w| w > caps::MAX_WIDTH) {
        return Err(bad(
            "model.hidden",
            format!("width {w} is over the maximum {}", caps::MAX_WIDTH),
        ));
    }
    let weights: usize = h.windows(2).map(|p| p[0] * p[1]).sum();
    if weights > caps::MAX_HIDDEN_WEIGHTS {
        return Err(bad(
            "model.hidden",
            format!(
                "{h:?} has {weights} weights between hidden layers, over the maximum {}",
                caps::MAX_HIDDEN_WEIGHTS
            ),
        ));
    }
    for (key, lv) in [
        ("model.init_log_var", c.model.init_log_var),
        ("train.prior_log_var", c.train.prior_log_var),
    ] {
        let (lo, hi) = caps::LOG_VAR_RANGE;
        if !(lv.is_finite() && (lo..=hi).contains(&lv)) {
            return Err(bad(
                key,
                format!(
                    "{}: a log-variance must be from {lo} to {hi} (σ² from e^{lo} to e^{hi}; \
                     beyond, the network's f32 sums or the KL's gradient overflow)",
                    super::show::shortest(lv)
                ),
            ));
        }
    }
    Ok(())
}

/// f32 values a training step holds per unit and minibatch row: burn's autodiff graph keeps
/// each layer's input and its square, the pre-activation's mean, variance, root and noise,
/// the activation, and the gradients of these (measured: ≈ 10 at width 16,384 on one
/// thread, where a step's activations dominate).
const TRAIN_F32_PER_UNIT_ROW: f64 = 12.0;

/// Bytes of the activations a fit or bound pass holds at once on a pool of `threads`, for a
/// network of `units` = Σ fan_out and input dimension `d`: a training minibatch of `batch`
/// rows ([`TRAIN_F32_PER_UNIT_ROW`]), and a sampling pass's chunks of `chunk` rows: two
/// windows of noise ([`crate::fit::noise_window`] chunks each: the one evaluated and the
/// next, drawn beside it) and the four per-thread buffers of a chunk's layers.
fn activation_bytes(units: f64, d: f64, batch: f64, chunk: f64, threads: usize) -> f64 {
    let window = crate::fit::noise_window(units as usize, threads) as f64;
    let noise = 2.0 * window * chunk * units;
    4.0 * ((units + d) * (TRAIN_F32_PER_UNIT_ROW * batch + 4.0 * chunk) + noise)
}

/// The counts of an upload that the cost depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    /// Validation episodes E.
    pub episodes: usize,
    /// Validation steps S.
    pub steps: usize,
    /// Kept validation pairs n = Σ_e ⌈L_e / stride⌉.
    pub pairs: usize,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Test steps (0 without test rollouts).
    pub test_steps: usize,
    /// Kept test pairs.
    pub test_pairs: usize,
    /// Test episodes.
    pub test_episodes: usize,
}

fn kept_pairs(set: &RolloutSet, stride: usize) -> usize {
    let s = stride.max(1);
    (0..set.episodes())
        .map(|e| set.episode_len(e).div_ceil(s))
        .sum()
}

impl Counts {
    /// The counts of validation rollouts `v` (and test rollouts `t`) at `stride`.
    pub fn of(v: &RolloutSet, t: Option<&RolloutSet>, stride: usize) -> Counts {
        Counts {
            episodes: v.episodes(),
            steps: v.steps(),
            pairs: kept_pairs(v, stride),
            obs_dim: v.obs_dim,
            act_dim: v.act_dim,
            test_steps: t.map_or(0, RolloutSet::steps),
            test_pairs: t.map_or(0, |t| kept_pairs(t, stride)),
            test_episodes: t.map_or(0, RolloutSet::episodes),
        }
    }
}

/// What a job would cost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Cost {
    /// Floating-point operations.
    pub flops: f64,
    /// Peak bytes of memory.
    pub bytes: f64,
    /// Fits and bound passes counted as running at once: the job's, at most its threads.
    pub at_once: usize,
}

/// What one job may cost (the service's `--max-job-cost` and `--max-job-memory`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Budget {
    /// Most floating-point operations.
    pub max_flops: f64,
    /// Most peak bytes.
    pub max_bytes: f64,
}

/// Default [`Budget::max_flops`]: 10¹⁵, about a day of one core at 10 GFLOP/s.
pub const DEFAULT_MAX_FLOPS: f64 = 1e15;
/// Default [`Budget::max_bytes`]: 4 GiB.
pub const DEFAULT_MAX_BYTES: f64 = (4u64 << 30) as f64;

impl Default for Budget {
    fn default() -> Self {
        Budget {
            max_flops: DEFAULT_MAX_FLOPS,
            max_bytes: DEFAULT_MAX_BYTES,
        }
    }
}

/// Which part of the budget a job is over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resource {
    /// [`Budget::max_flops`].
    Compute,
    /// [`Budget::max_bytes`].
    Memory,
}

impl Resource {
    /// The budget's name, for messages and the service's flag mapping.
    pub fn name(self) -> &'static str {
        match self {
            Resource::Compute => "job cost",
            Resource::Memory => "job memory",
        }
    }
}

/// A chain to fit: its training rows, minibatches and bound rows per draw, and how many of
/// its parts can run at once: its training, and beside it the bound pass of its previous
/// stage when it states more than one stage.
#[derive(Debug, Clone, Copy)]
struct Chain {
    train_rows: f64,
    batches: f64,
    bound_rows: f64,
    tasks: usize,
}

/// Training rows and minibatches of `pairs` trained for at most `epochs` in batches of
/// `batch` by `fits` fits, each cut to `max_steps` steps by the trainer's own rule
/// ([`TrainOptions::epoch_limit`](crate::fit::TrainOptions::epoch_limit)), bounded above by
/// treating the pairs as one fit of `fits`·`max_steps` steps.
fn fit_rows(
    pairs: f64,
    epochs: f64,
    batch: f64,
    max_steps: Option<usize>,
    fits: f64,
) -> (f64, f64) {
    let batches = (pairs / batch).ceil();
    let options = crate::fit::TrainOptions {
        batch_size: batch as usize,
        epochs: epochs as usize,
        max_steps: max_steps.map(|s| (fits * s as f64).ceil() as usize),
        ..Default::default()
    };
    let epochs = options.epoch_limit(pairs.ceil() as usize) as f64;
    (pairs * epochs, batches * epochs)
}

fn chain(config: &Config, method: Method, n: f64) -> Chain {
    let t = &config.train;
    let (b, ep, pep) = (t.batch_size as f64, t.epochs as f64, t.prior_epochs as f64);
    let (prior_pairs, stage_pairs, bound_rows, stating_fits) = match method {
        Method::NrNi => (0.0, n, n, 1.0),
        Method::NrI => {
            let f = config.split.unwrap_or(0.5);
            (n * f, n * (1.0 - f), n * (1.0 - f), 1.0)
        }
        Method::Recursive | Method::Best | Method::Select => {
            let f = &config.portions;
            let s = config.bound_start.clamp(1, f.len().max(1));
            let start = |i: usize| if i == 0 { 0.0 } else { f[i - 1] };
            let prior = start(s - 1);
            let bound: f64 = (s - 1..f.len()).map(|i| 1.0 - start(i)).sum();
            let fits = (f.len() + 1).saturating_sub(s) as f64;
            (prior * n, (1.0 - prior) * n, bound * n, fits)
        }
    };
    let (pr, pb) = fit_rows(prior_pairs, pep, b, t.max_steps, 1.0);
    let (sr, sb) = fit_rows(stage_pairs, ep, b, t.max_steps, stating_fits);
    Chain {
        train_rows: pr + sr,
        batches: pb + sb,
        bound_rows,
        tasks: if stating_fits > 1.0 { 2 } else { 1 },
    }
}

/// Bytes a running fit holds per Gaussian parameter (f32 values), counted from the code:
/// the trainer's μ, log σ² and σ² (12), the gradients of μ and σ² (8), Adam's two moments of
/// each (16), early stopping's best μ and log σ² (8), the prior's μ, log σ² and 1/σ² (12)
/// and the reference posterior's sampler (8); the chain's prior for the next stage, the
/// stage's posterior awaiting its bound pass, the block prior and the bound pass's sampler
/// (8 each). Measured: 92–97 bytes a parameter on one thread at widths 2048 and 4096.
pub const FIT_BYTES_PER_PARAM: f64 = 96.0;

/// The process besides its data and fits: the executable, the thread stacks, the parser's
/// buffers and what the allocator's per-thread arenas keep (18 MB measured with an 8-unit
/// network on the shipped example; up to 40 MB more than the other terms on two threads
/// with 1,120 episodes and a 16-unit network, where parsing dominates).
pub const PROCESS_BYTES: f64 = (64u64 << 20) as f64;

/// The estimated FLOPs and peak bytes of certifying an upload with `counts` under `config`
/// on `threads` threads (see the module docs for the formula).
pub fn estimate(config: &Config, counts: &Counts, threads: usize) -> Cost {
    let n = counts.pairs as f64;
    let d = (counts.obs_dim + usize::from(config.time_feature)) as f64;
    let mut dims = vec![d];
    dims.extend(config.model.hidden.iter().map(|&h| h as f64));
    dims.push(1.0);
    let w: f64 = dims.windows(2).map(|p| p[0] * p[1]).sum();
    let units: f64 = dims[1..].iter().sum();
    let p = w + units;
    let m = config.mc_draws as f64;
    // The chains `value_risk` fits under `config`.
    let methods = super::value::chains(config);
    let (mut flops, mut tasks) = (0.0, 0);
    for &method in &methods {
        let c = chain(config, method, n);
        flops += 13.0 * w * c.train_rows + 20.0 * p * c.batches + 4.0 * w * m * c.bound_rows;
        tasks += c.tasks;
    }
    let n_test = counts.test_pairs as f64;
    flops += 4.0 * w * (n + n_test) * methods.len() as f64;

    let values = (counts.obs_dim + counts.act_dim) as f64;
    let set_bytes = |steps: usize, episodes: usize| {
        steps as f64 * (4.0 * values + 8.0) + 26.0 * episodes as f64
    };
    let rollouts = set_bytes(counts.steps, counts.episodes)
        + set_bytes(counts.test_steps, counts.test_episodes);
    let problem =
        2.0 * (n + n_test) * (4.0 * d + 8.0) + 8.0 * (counts.steps + counts.test_steps) as f64;
    // A minibatch holds at most the pairs there are, a sampling chunk at most a pass's rows.
    let batch = (config.train.batch_size as f64).min(n.max(1.0));
    let chunk = (crate::fit::SAMPLE_CHUNK as f64).min((n.max(n_test) * m).max(1.0));
    let activations = activation_bytes(units, d, batch, chunk, threads);
    let draws = 28.0 * m * n.max(n_test);
    let at_once = tasks.clamp(1, threads.max(1));
    let fits = at_once as f64 * (FIT_BYTES_PER_PARAM * p + activations + draws);
    Cost {
        flops,
        bytes: PROCESS_BYTES + rollouts + problem + fits,
        at_once,
    }
}

/// `value` FLOPs as `2.3e15 FLOPs`.
fn show_flops(v: f64) -> String {
    format!("{v:.2e} FLOPs")
}

/// `value` bytes in binary units: `16.1 GiB`.
pub fn show_bytes(v: f64) -> String {
    let units = ["bytes", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut x = v;
    let mut i = 0;
    while x >= 1024.0 && i + 1 < units.len() {
        x /= 1024.0;
        i += 1;
    }
    if i == 0 {
        format!("{x:.0} bytes")
    } else {
        format!("{x:.1} {}", units[i])
    }
}

/// Why a job is over its budget: what it would cost and the limit.
#[derive(Debug, Clone, PartialEq)]
pub struct OverBudget {
    /// Which limit.
    pub resource: Resource,
    /// The estimate.
    pub cost: Cost,
    /// The limit's value.
    pub limit: f64,
    /// The settings and counts that drive the estimate.
    pub drivers: String,
}

impl fmt::Display for OverBudget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (needed, limit) = match self.resource {
            Resource::Compute => (
                format!(
                    "{} ({} of memory)",
                    show_flops(self.cost.flops),
                    show_bytes(self.cost.bytes)
                ),
                show_flops(self.limit),
            ),
            Resource::Memory => (
                format!(
                    "{} of memory ({})",
                    show_bytes(self.cost.bytes),
                    show_flops(self.cost.flops)
                ),
                show_bytes(self.limit),
            ),
        };
        // What moves this resource: epochs and stages add work, not memory.
        let levers = match self.resource {
            Resource::Compute => {
                "lower model.hidden, mc_draws, train.epochs, train.prior_epochs or stages, turn baselines off, or send fewer episodes"
            }
            Resource::Memory => {
                "lower model.hidden, mc_draws or train.batch_size, turn baselines off, run on fewer threads, or send fewer episodes"
            }
        };
        write!(
            f,
            "this job would cost about {needed}, over the {} limit of {limit}; estimated from {}: {levers}",
            self.resource.name(),
            self.drivers
        )
    }
}

/// Checks `cost` against `budget`; memory first (the limit a job cannot outwait).
pub fn check(
    config: &Config,
    counts: &Counts,
    cost: Cost,
    budget: &Budget,
) -> Result<(), CertifyError> {
    let over = if cost.bytes > budget.max_bytes {
        Some((Resource::Memory, budget.max_bytes))
    } else if cost.flops > budget.max_flops {
        Some((Resource::Compute, budget.max_flops))
    } else {
        None
    };
    match over {
        None => Ok(()),
        Some((resource, limit)) => Err(CertifyError::OverBudget(OverBudget {
            resource,
            cost,
            limit,
            drivers: format!(
                "{} kept pairs of {} episodes (obs_dim {}), model.hidden {:?}, mc_draws {}, train.epochs {}, train.prior_epochs {}, stages {}, train.batch_size {}, baselines {}, {} fit(s) at once",
                counts.pairs,
                counts.episodes,
                counts.obs_dim,
                config.model.hidden,
                config.mc_draws,
                config.train.epochs,
                config.train.prior_epochs,
                config.stages,
                config.train.batch_size,
                config.baselines,
                cost.at_once
            ),
        })),
    }
}
