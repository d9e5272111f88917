//! The Bayesian value network: the only module of the crate that names burn.
//!
//! What it owns:
//! - the network spec ([`NetworkSpec`]): an MLP `input_dim → hidden… → 1` with ReLU, a fixed
//!   input standardization and a fixed output map (declared constants, never trained);
//! - the diagonal-Gaussian distribution over **every** parameter, weights and biases
//!   ([`Posterior`]), its closed-form KL divergence, and its forward passes (deterministic
//!   means, [`Posterior::predict_mean`]; local-reparameterization draws,
//!   [`Posterior::sample_outputs`]);
//! - training against a bound-shaped objective ([`Trainer`], [`Objective`]).
//!
//! Everything public is burn-free (`&[f32]`, `Vec<f32>`, `f64`, the structs below); burn
//! tensors exist only inside `net` and `train`. On burn-flex, `lrt` runs the
//! local-reparameterization passes (the training step with its backward pass, and the
//! forward-only draws) on kept CPU buffers instead, through the `gemm` crate burn-flex itself
//! calls, with the same bits: burn's graph costs more than the 27 → 256 → 256 → 1 network's
//! products at a batch of 32.
//!
//! # Threads and determinism
//! All randomness (mean initialization, minibatch order, the ε of every local-reparameterization
//! draw) comes from this module's own seeded generator (`rng`: SplitMix64-seeded xoshiro256++,
//! exact ziggurat normals), is drawn on the CPU and uploaded as tensor data; burn's global
//! device RNG is never used. One seed and one input therefore give bit-identical results,
//! including when several fits run in parallel threads.
//!
//! A job runs on a rayon pool of a chosen size ([`with_threads`]): burn-flex's matrix products
//! (gemm with `Parallelism::Rayon(0)` above 192³ multiply-adds) and this crate's parallel
//! passes ([`Posterior::sample_outputs`] and [`Posterior::predict_mean`] over fixed 512-row
//! chunks) share it. The thread count does not change results: gemm splits the output, not
//! the k-reduction, and a sampling pass draws each chunk's noise from the one generator in
//! chunk order before the chunks are evaluated (in any order, on any thread) and
//! concatenated in chunk order.

mod adam;
mod lrt;
mod net;
mod objective;
mod pool;
mod posterior;
mod rng;
mod step;
mod train;

pub use net::{CHUNK as SAMPLE_CHUNK, noise_window};
pub use pool::{available_threads, with_threads};
pub use posterior::{LayerParams, Posterior, PosteriorParams};
pub use rng::derive_seed;
pub use train::Trainer;

use serde::{Deserialize, Serialize};

/// The bounded loss of a squared error e²: ℓ = min(e², C) / C ∈ [0, 1], with C = `clip` > 0
/// the declared loss clip (e² ≥ C, and a NaN e², give exactly 1). The one definition of the
/// clipped loss: training, the bound pass and the fixed predictors all clip through it.
pub fn clipped_loss(squared_error: f64, clip: f64) -> f64 {
    squared_error.min(clip) / clip
}

/// The bounded loss ℓ = min((prediction − target)², C) / C ∈ [0, 1] (computed in f64), with
/// C = `clip` > 0 the declared loss clip; the loss every objective and [`TrainReport`] use
/// ([`clipped_loss`] of the squared error).
pub fn clipped_squared_loss(prediction: f32, target: f32, clip: f64) -> f64 {
    let e = prediction as f64 - target as f64;
    clipped_loss(e * e, clip)
}

/// Errors of the `fit` module.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// An argument is out of its domain (dimension mismatch, empty data, zero batch size,
    /// non-finite value, …); `name` is the argument.
    #[error("invalid argument `{name}`: {reason}")]
    InvalidArgument {
        /// The offending argument, e.g. `"data.x"` or `"options.batch_size"`.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Two networks that must share one architecture and one standardization do not.
    #[error("networks do not match: {0}")]
    Mismatch(String),
    /// The requested backend was not compiled into this build.
    #[error("backend `{0}` is not available in this build (compile with the `{0}` feature)")]
    BackendUnavailable(&'static str),
    /// Training produced a non-finite objective, loss or gradient.
    #[error("training diverged: {0}")]
    NonFinite(String),
    /// The tensor backend failed (reading a tensor back, a missing gradient).
    #[error("tensor backend error: {0}")]
    Backend(String),
    /// The progress callback asked to stop.
    #[error("training cancelled")]
    Cancelled,
}

/// Which burn backend runs the tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// burn-flex, the pure-Rust eager CPU backend (default).
    #[default]
    Flex,
    /// burn-ndarray (deprecated upstream); only when the crate's `ndarray` feature is compiled,
    /// otherwise every use returns [`FitError::BackendUnavailable`].
    NdArray,
}

impl Backend {
    /// The backend's name as written in configs: `"flex"` or `"ndarray"`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::NdArray => "ndarray",
        }
    }
}

/// The network architecture and its fixed input/output maps.
///
/// The function computed by a parameter vector w is
/// `f_w(x) = output_shift + output_scale · g_w(x')` with `x'_k = (x_k − input_shift_k) / input_scale_k`
/// and `g_w` the MLP `input_dim → hidden[0] → … → hidden[last] → 1` with ReLU between layers and
/// a linear output. The shifts and scales are declared constants shared by prior and posterior:
/// they are not parameters and carry no KL. Every layer has a weight matrix
/// (fan_in × fan_out) and a bias (fan_out), all Gaussian.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkSpec {
    /// Number of input features d.
    pub input_dim: usize,
    /// Hidden layer widths (may be empty: a linear model `d → 1`).
    pub hidden: Vec<usize>,
    /// Per-feature shift of the input standardization (length `input_dim`, finite).
    pub input_shift: Vec<f32>,
    /// Per-feature scale of the input standardization (length `input_dim`, finite, > 0).
    pub input_scale: Vec<f32>,
    /// Output shift (finite).
    pub output_shift: f32,
    /// Output scale (finite, ≠ 0).
    pub output_scale: f32,
}

impl NetworkSpec {
    /// The default hidden widths `[256, 256]`.
    pub const DEFAULT_HIDDEN: [usize; 2] = [256, 256];

    /// A spec with identity standardization (shift 0, scale 1, output shift 0, scale 1).
    pub fn plain(input_dim: usize, hidden: Vec<usize>) -> NetworkSpec {
        NetworkSpec {
            input_dim,
            hidden,
            input_shift: vec![0.0; input_dim],
            input_scale: vec![1.0; input_dim],
            output_shift: 0.0,
            output_scale: 1.0,
        }
    }

    /// Layer shapes `(fan_in, fan_out)` from input to output.
    pub fn layer_shapes(&self) -> Vec<(usize, usize)> {
        let mut dims = Vec::with_capacity(self.hidden.len() + 2);
        dims.push(self.input_dim);
        dims.extend_from_slice(&self.hidden);
        dims.push(1);
        dims.windows(2).map(|w| (w[0], w[1])).collect()
    }

    /// The number of Gaussian parameters, Σ_layers (fan_in·fan_out + fan_out); each has a
    /// mean and a log-variance.
    pub fn num_params(&self) -> usize {
        self.layer_shapes().iter().map(|&(i, o)| i * o + o).sum()
    }

    /// Checks every field; the error names the offending one.
    pub fn validate(&self) -> Result<(), FitError> {
        let bad = |name, reason: String| Err(FitError::InvalidArgument { name, reason });
        if self.input_dim == 0 {
            return bad("spec.input_dim", "must be ≥ 1".into());
        }
        if let Some(i) = self.hidden.iter().position(|&h| h == 0) {
            return bad("spec.hidden", format!("layer {i} has width 0"));
        }
        if self.input_shift.len() != self.input_dim {
            return bad(
                "spec.input_shift",
                format!(
                    "length {} ≠ input_dim {}",
                    self.input_shift.len(),
                    self.input_dim
                ),
            );
        }
        if self.input_scale.len() != self.input_dim {
            return bad(
                "spec.input_scale",
                format!(
                    "length {} ≠ input_dim {}",
                    self.input_scale.len(),
                    self.input_dim
                ),
            );
        }
        if let Some(k) = self.input_shift.iter().position(|v| !v.is_finite()) {
            return bad("spec.input_shift", format!("feature {k} is not finite"));
        }
        if let Some(k) = self
            .input_scale
            .iter()
            .position(|v| !(v.is_finite() && *v > 0.0))
        {
            return bad(
                "spec.input_scale",
                format!("feature {k} is not finite and > 0"),
            );
        }
        if !self.output_shift.is_finite() {
            return bad("spec.output_shift", "not finite".into());
        }
        if !(self.output_scale.is_finite() && self.output_scale != 0.0) {
            return bad("spec.output_scale", "must be finite and ≠ 0".into());
        }
        Ok(())
    }
}

/// How the means of the data-free prior π₀ are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MeanInit {
    /// PyTorch's `nn.Linear` default, used by the paper's code: every weight and bias of a
    /// layer with fan-in m is drawn i.i.d. from U(−1/√m, 1/√m).
    #[default]
    KaimingUniform,
    /// All means 0.
    Zero,
}

/// The training objective J, a differentiable surrogate of a stage's bound, minimized by Adam.
///
/// Notation: ℓ_i ∈ \[0,1\] is the clipped loss of point i under one local-reparameterization draw
/// of ρ; L̂ = mean_i ℓ_i over the minibatch (an unbiased estimate of the empirical Gibbs loss);
/// KL = KL(ρ‖prior) in closed form; n = `n_bound` is the number of units of the bound;
/// kl⁻¹⁺(q, ε) = max{p ∈ \[q,1\] : kl(q‖p) ≤ ε}. For the excess-loss objectives
/// Δ_i = ℓ_i(w) − γ ℓ_i(w'), w' an independent draw of `reference` (ρ_{t−1}) with no gradient.
/// Gradients through kl⁻¹⁺ use the implicit function theorem: p* solves kl(q‖p) = ε, so
/// ∂p*/∂q = −(∂kl/∂q)/(∂kl/∂p) and ∂p*/∂ε = 1/(∂kl/∂p), with
/// ∂kl/∂q = ln(q/p) − ln((1−q)/(1−p)) and ∂kl/∂p = (p−q)/(p(1−p)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// J = L̂ (no KL term): fits a prior's means, typically at a small fixed variance
    /// (`TrainOptions::train_log_var = false`).
    Gibbs,
    /// McAllester: J = L̂ + √((KL + ln(2√n/δ)) / (2n)).
    McAllester {
        /// n, the number of units the bound is computed on.
        n_bound: usize,
        /// δ ∈ (0, 1).
        delta: f64,
    },
    /// PAC-Bayes-kl: J = kl⁻¹⁺(L̂, (KL + ln(2√n/δ)) / n).
    KlInverse {
        /// n, the number of units the bound is computed on.
        n_bound: usize,
        /// δ ∈ (0, 1).
        delta: f64,
    },
    /// The paper's Pinsker-relaxed split-kl surrogate: with ẑ⁺ = mean max(Δ,0),
    /// ẑ⁻ = mean max(−Δ,0) and r = (KL + ln(4√n/δ)) / (2n),
    /// J = ẑ⁺ + √r − ẑ⁻ + γ√r (= the K = 2 split-kl bound below with kl⁻¹⁺(q,ε) ≤ q + √(ε/2)).
    SplitKlPinsker {
        /// γ ≥ 0, the excess-loss weight (`excess_gamma`).
        gamma: f64,
        /// n, the number of units the bound is computed on.
        n_bound: usize,
        /// δ ∈ (0, 1).
        delta: f64,
    },
    /// The split-kl bound itself, K = 2 segments with edges (−γ, 0, 1):
    /// J = −γ + γ·kl⁻¹⁺(Ẑ₁, ε) + kl⁻¹⁺(Ẑ₂, ε) with Ẑ₁ = mean clip((Δ+γ)/γ, 0, 1),
    /// Ẑ₂ = mean clip(Δ, 0, 1), ε = (KL + ln(2K√n/δ)) / n.
    SplitKlInverse {
        /// γ > 0, the excess-loss weight (`excess_gamma`).
        gamma: f64,
        /// n, the number of units the bound is computed on.
        n_bound: usize,
        /// δ ∈ (0, 1).
        delta: f64,
    },
}

impl Objective {
    /// Whether J contains the KL term (all but [`Objective::Gibbs`]).
    pub fn uses_kl(&self) -> bool {
        !matches!(self, Objective::Gibbs)
    }

    /// Whether J needs a `reference` posterior (the split-kl objectives).
    pub fn needs_reference(&self) -> bool {
        matches!(
            self,
            Objective::SplitKlPinsker { .. } | Objective::SplitKlInverse { .. }
        )
    }
}

/// Early stopping on a holdout set.
///
/// After every epoch the objective J (for [`Objective::Gibbs`]: the mean loss) is evaluated on
/// the holdout under one fresh draw (forward-only); the parameters with the lowest value are
/// kept, the start counting as epoch 0. Training stops after `patience` consecutive epochs
/// without an improvement of more than `min_delta`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EarlyStopping {
    /// Epochs without improvement before stopping (≥ 1).
    pub patience: usize,
    /// Minimum decrease of the holdout value that counts as an improvement (≥ 0).
    pub min_delta: f64,
}

/// Options of a [`Trainer`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Adam learning rate (> 0). Adam's other constants are PyTorch's defaults:
    /// β₁ = 0.9, β₂ = 0.999, ε = 1e-8, no weight decay.
    pub lr: f64,
    /// Minibatch size (≥ 1); the last partial minibatch of an epoch is kept.
    pub batch_size: usize,
    /// Maximum number of epochs (0 = no training: the start is returned).
    pub epochs: usize,
    /// Most minibatch steps of one call (`None`: no limit); see [`TrainOptions::epoch_limit`].
    #[serde(default)]
    pub max_steps: Option<usize>,
    /// Global gradient-norm clip (PyTorch `clip_grad_norm_`): if ‖g‖₂ over all trained
    /// parameters exceeds c, g ← g·c/(‖g‖₂ + 1e-6). `None` = no clipping.
    pub grad_clip_norm: Option<f64>,
    /// The loss clip C > 0: ℓ = min((f_w(x) − y)², C) / C ∈ [0, 1].
    pub loss_clip: f64,
    /// Seed of every random draw of the trainer (shuffles, ε).
    pub seed: u64,
    /// Whether the log-variances are trained (false: only the means move).
    pub train_log_var: bool,
    /// Early stopping on `TrainData::holdout` (required when set).
    pub early_stopping: Option<EarlyStopping>,
    /// Tensor backend.
    pub backend: Backend,
}

impl Default for TrainOptions {
    /// The paper preset: lr 0.02, batch 32, 1 epoch, global norm clip 1.0, C = 3e5,
    /// trained log-variances, no early stopping, flex.
    fn default() -> Self {
        TrainOptions {
            lr: 0.02,
            batch_size: 32,
            epochs: 1,
            max_steps: None,
            grad_clip_norm: Some(1.0),
            loss_clip: 3e5,
            seed: 0,
            train_log_var: true,
            early_stopping: None,
            backend: Backend::Flex,
        }
    }
}

impl TrainOptions {
    /// The epochs a call on `n` training points may run. An epoch is B = ⌈n/b⌉ minibatch
    /// steps (b = `batch_size`); with `max_steps` = S the limit is min(epochs, max(1, ⌈S/B⌉)),
    /// so a fit's work stops growing with n once `epochs`·B would pass S, and a larger n
    /// buys steps on fresh points instead of more passes over the same ones. It reads n
    /// only, never a value of the data.
    pub fn epoch_limit(&self, n: usize) -> usize {
        let batches = n.div_ceil(self.batch_size.max(1)).max(1);
        match self.max_steps {
            Some(s) => self.epochs.min(s.div_ceil(batches).max(1)),
            None => self.epochs,
        }
    }
}

/// Training data: `x` is n × input_dim row-major, `y` the n raw targets (the loss compares
/// f_w(x), including the output map, with y).
#[derive(Debug, Clone, Copy)]
pub struct TrainData<'a> {
    /// Inputs, n × input_dim, row-major.
    pub x: &'a [f32],
    /// Raw targets, length n.
    pub y: &'a [f32],
    /// Optional holdout `(x, y)` for early stopping, same layout.
    pub holdout: Option<(&'a [f32], &'a [f32])>,
}

/// Progress reported after every minibatch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// The current epoch, 1-based.
    pub epoch: usize,
    /// Minibatches completed in this epoch, 1..=batches.
    pub batch: usize,
    /// Minibatches per epoch.
    pub batches: usize,
    /// The objective J on the minibatch just used (for Gibbs: its mean loss).
    pub loss: f64,
}

/// The answer of a progress callback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Go on.
    Continue,
    /// Stop now: `train` returns [`FitError::Cancelled`].
    Cancel,
}

/// What a training run did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Epochs run (≤ `epochs`, fewer after early stopping).
    pub epochs_run: usize,
    /// The epoch whose parameters were returned (0 = the start); `epochs_run` without early
    /// stopping.
    pub best_epoch: usize,
    /// Mean ℓ over the training data under one local-reparameterization draw of the returned
    /// posterior (forward-only); see [`Trainer::with_final_loss_pass`] for the cheap variant.
    pub final_train_loss: f64,
    /// Wall-clock seconds of the whole call.
    pub seconds: f64,
}
