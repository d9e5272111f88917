//! The diagonal-Gaussian distribution over the network's parameters ([`Posterior`]; the same
//! type serves as prior), its closed-form KL divergence and its forward passes.
//!
//! Storage: two flat f32 vectors, the means μ and the log-variances ln σ², laid out layer by
//! layer as `W (fan_in × fan_out, row-major: W[i·fan_out + j] maps input i to output j)` then
//! `b (fan_out)`. The values live on the CPU; forward passes upload them to a non-autodiff
//! device once per call.

use std::fmt;

use serde::{Deserialize, Serialize};

use super::net::{self, NetShape};
use super::rng::Rng;
use super::{Backend, FitError, MeanInit, NetworkSpec};

/// RNG stream of [`Posterior::init`] (the seed is the caller's).
pub(super) const STREAM_INIT: u64 = 0x1417;
/// RNG stream of [`Posterior::sample_outputs`].
pub(super) const STREAM_SAMPLE: u64 = 0x5A3F;

/// A diagonal Gaussian N(μ, diag σ²) over every weight and bias of a [`NetworkSpec`] network,
/// with each variance parametrized by its logarithm ln σ².
#[derive(Clone, PartialEq)]
pub struct Posterior {
    pub(crate) spec: NetworkSpec,
    pub(crate) mu: Vec<f32>,
    pub(crate) log_var: Vec<f32>,
    pub(crate) backend: Backend,
}

impl fmt::Debug for Posterior {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.log_var.len().max(1) as f64;
        let mean_lv = self.log_var.iter().map(|&v| v as f64).sum::<f64>() / n;
        f.debug_struct("Posterior")
            .field("spec", &self.spec)
            .field("num_params", &self.mu.len())
            .field("mean_log_var", &mean_lv)
            .field("backend", &self.backend)
            .finish_non_exhaustive()
    }
}

/// One layer's parameters as plain vectors (for tests and serialization).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerParams {
    /// Inputs of the layer.
    pub fan_in: usize,
    /// Outputs of the layer.
    pub fan_out: usize,
    /// Weight means, fan_in × fan_out row-major (`[i·fan_out + j]`: input i → output j).
    pub weight_mean: Vec<f32>,
    /// Weight log-variances ln σ², same layout.
    pub weight_log_var: Vec<f32>,
    /// Bias means (fan_out).
    pub bias_mean: Vec<f32>,
    /// Bias log-variances (fan_out).
    pub bias_log_var: Vec<f32>,
}

/// All parameters of a [`Posterior`] with its spec, burn-free and serializable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PosteriorParams {
    /// The network spec.
    pub spec: NetworkSpec,
    /// Layers from input to output.
    pub layers: Vec<LayerParams>,
}

/// Checks that a backend is compiled in.
pub(crate) fn check_backend(backend: Backend) -> Result<(), FitError> {
    match backend {
        Backend::Flex => Ok(()),
        #[cfg(feature = "ndarray")]
        Backend::NdArray => Ok(()),
        #[cfg(not(feature = "ndarray"))]
        Backend::NdArray => Err(FitError::BackendUnavailable("ndarray")),
    }
}

/// Validates x (n × d, finite) and returns n.
pub(crate) fn rows(x: &[f32], d: usize, name: &'static str) -> Result<usize, FitError> {
    if !x.len().is_multiple_of(d) {
        return Err(FitError::InvalidArgument {
            name,
            reason: format!("length {} is not a multiple of input_dim {d}", x.len()),
        });
    }
    if let Some(k) = x.iter().position(|v| !v.is_finite()) {
        return Err(FitError::InvalidArgument {
            name,
            reason: format!("value {k} (row {}) is not finite", k / d),
        });
    }
    Ok(x.len() / d)
}

impl Posterior {
    /// The data-free prior π₀: means drawn per `mean_init` from a generator seeded by `seed`
    /// (layer by layer, weights row-major then biases), every ln σ² = `log_var`.
    pub fn init(
        spec: &NetworkSpec,
        mean_init: MeanInit,
        log_var: f64,
        seed: u64,
        backend: Backend,
    ) -> Result<Posterior, FitError> {
        spec.validate()?;
        check_backend(backend)?;
        let log_var = check_log_var(log_var)?;
        let p = spec.num_params();
        let mut mu = Vec::with_capacity(p);
        let mut rng = Rng::new(seed, STREAM_INIT);
        for (fan_in, fan_out) in spec.layer_shapes() {
            let count = fan_in * fan_out + fan_out;
            match mean_init {
                MeanInit::Zero => mu.extend(std::iter::repeat_n(0.0f32, count)),
                MeanInit::KaimingUniform => {
                    let bound = 1.0 / (fan_in as f64).sqrt();
                    for _ in 0..count {
                        mu.push(((2.0 * rng.open01() - 1.0) * bound) as f32);
                    }
                }
            }
        }
        Ok(Posterior {
            spec: spec.clone(),
            mu,
            log_var: vec![log_var; p],
            backend,
        })
    }

    /// Rebuilds a posterior from plain parameters (the inverse of [`Posterior::parameters`]).
    pub fn from_parameters(
        params: &PosteriorParams,
        backend: Backend,
    ) -> Result<Posterior, FitError> {
        params.spec.validate()?;
        check_backend(backend)?;
        let shapes = params.spec.layer_shapes();
        if shapes.len() != params.layers.len() {
            return Err(FitError::InvalidArgument {
                name: "params.layers",
                reason: format!(
                    "{} layers, the spec has {}",
                    params.layers.len(),
                    shapes.len()
                ),
            });
        }
        let p = params.spec.num_params();
        let (mut mu, mut lv) = (Vec::with_capacity(p), Vec::with_capacity(p));
        for (l, (layer, &(i, o))) in params.layers.iter().zip(&shapes).enumerate() {
            let ok = layer.fan_in == i
                && layer.fan_out == o
                && layer.weight_mean.len() == i * o
                && layer.weight_log_var.len() == i * o
                && layer.bias_mean.len() == o
                && layer.bias_log_var.len() == o;
            if !ok {
                return Err(FitError::InvalidArgument {
                    name: "params.layers",
                    reason: format!("layer {l} does not have shape {i}×{o}"),
                });
            }
            mu.extend_from_slice(&layer.weight_mean);
            mu.extend_from_slice(&layer.bias_mean);
            lv.extend_from_slice(&layer.weight_log_var);
            lv.extend_from_slice(&layer.bias_log_var);
        }
        if mu.iter().chain(&lv).any(|v| !v.is_finite()) {
            return Err(FitError::InvalidArgument {
                name: "params.layers",
                reason: "a mean or log-variance is not finite".into(),
            });
        }
        Ok(Posterior {
            spec: params.spec.clone(),
            mu,
            log_var: lv,
            backend,
        })
    }

    /// The plain parameters, per layer.
    pub fn parameters(&self) -> PosteriorParams {
        let mut layers = Vec::new();
        let mut off = 0;
        for (i, o) in self.spec.layer_shapes() {
            let w = off..off + i * o;
            let b = off + i * o..off + i * o + o;
            layers.push(LayerParams {
                fan_in: i,
                fan_out: o,
                weight_mean: self.mu[w.clone()].to_vec(),
                weight_log_var: self.log_var[w].to_vec(),
                bias_mean: self.mu[b.clone()].to_vec(),
                bias_log_var: self.log_var[b].to_vec(),
            });
            off += i * o + o;
        }
        PosteriorParams {
            spec: self.spec.clone(),
            layers,
        }
    }

    /// The network spec.
    pub fn spec(&self) -> &NetworkSpec {
        &self.spec
    }

    /// The backend its forward passes run on.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The same distribution, run on another backend.
    pub fn with_backend(&self, backend: Backend) -> Result<Posterior, FitError> {
        check_backend(backend)?;
        Ok(Posterior {
            backend,
            ..self.clone()
        })
    }

    /// The number of Gaussian parameters Σ_layers (fan_in·fan_out + fan_out); each has a
    /// mean and a log-variance (so 2× this many trained scalars).
    pub fn num_params(&self) -> usize {
        self.mu.len()
    }

    /// The same means with every ln σ² reset to `log_var`.
    pub fn with_log_var(&self, log_var: f64) -> Result<Posterior, FitError> {
        let lv = check_log_var(log_var)?;
        Ok(Posterior {
            log_var: vec![lv; self.mu.len()],
            ..self.clone()
        })
    }

    /// Checks that `other` has the same spec (architecture and standardization constants).
    pub(crate) fn check_same_spec(&self, other: &Posterior, what: &str) -> Result<(), FitError> {
        if self.spec != other.spec {
            return Err(FitError::Mismatch(format!(
                "{what}: spec {:?} ≠ {:?}",
                other.spec, self.spec
            )));
        }
        Ok(())
    }

    /// KL(ρ‖π) between diagonal Gaussians, ρ = `self`, π = `prior`, summed over every parameter:
    ///
    /// KL = ½ Σ_k [ln σ_π,k² − ln σ_ρ,k² + (σ_ρ,k² + (μ_π,k − μ_ρ,k)²)/σ_π,k² − 1],
    ///
    /// computed in f64 from the stored f32 values as ½ Σ [expm1(d) − d + (Δμ)² e^{−ln σ_π²}],
    /// d = ln σ_ρ² − ln σ_π² (the same quantity, without the cancellation of 1 − 1 when
    /// ρ ≈ π). Exactly 0 for ρ = π. Errors if the specs differ.
    pub fn kl(&self, prior: &Posterior) -> Result<f64, FitError> {
        self.check_same_spec(prior, "kl prior")?;
        Ok(kl_flat(&self.mu, &self.log_var, &prior.mu, &prior.log_var))
    }

    /// Deterministic predictions with the means only: f_μ(x) = output_shift +
    /// output_scale · g_μ(x') for each of the n rows of `x` (n × input_dim, row-major).
    /// Forward-only on a non-autodiff device, 512 rows at a time.
    pub fn predict_mean(&self, x: &[f32]) -> Result<Vec<f32>, FitError> {
        let n = rows(x, self.spec.input_dim, "x")?;
        let xs = net::standardize(&self.spec, x);
        let shape = NetShape::of(&self.spec);
        let g = net::mean_outputs(self.backend, &shape, &self.mu, &xs, n)?;
        Ok(self.map_output(g))
    }

    /// `draws` independent local-reparameterization draws of f_w(x) for each of the n rows of
    /// `x`: a flat `draws × n` vector, row d = draw d. Every (draw, point) pair gets its own
    /// noise: at every layer the pre-activation is a ~ N(h μ_W + μ_b, h² σ_W² + σ_b²)
    /// (h the layer's input, squares elementwise), i.e. a = h μ_W + μ_b + √(h² σ_W² + σ_b²) ⊙ ε
    /// with ε ~ N(0, I) from the generator seeded by `seed`. The (draw, point) pairs are
    /// processed in chunks of 512 rows, forward-only on a non-autodiff device.
    pub fn sample_outputs(&self, x: &[f32], draws: usize, seed: u64) -> Result<Vec<f32>, FitError> {
        let n = rows(x, self.spec.input_dim, "x")?;
        let shape = NetShape::of(&self.spec);
        let var = net::variances(&self.log_var);
        let mut rng = Rng::new(seed, STREAM_SAMPLE);
        let g = net::sample_outputs(
            self.backend,
            &shape,
            &self.mu,
            &var,
            x,
            Some(&self.spec),
            n,
            draws,
            &mut rng,
        )?;
        Ok(self.map_output(g))
    }

    /// y = output_shift + output_scale · g.
    pub(crate) fn map_output(&self, mut g: Vec<f32>) -> Vec<f32> {
        let (s, c) = (self.spec.output_shift, self.spec.output_scale);
        for v in &mut g {
            *v = s + c * *v;
        }
        g
    }
}

/// The KL sum of [`Posterior::kl`] over flat parameter vectors of equal length.
pub(crate) fn kl_flat(mu: &[f32], log_var: &[f32], prior_mu: &[f32], prior_log_var: &[f32]) -> f64 {
    let mut s = 0.0f64;
    for k in 0..mu.len() {
        let d = log_var[k] as f64 - prior_log_var[k] as f64;
        let dm = prior_mu[k] as f64 - mu[k] as f64;
        s += d.exp_m1() - d + dm * dm * (-(prior_log_var[k] as f64)).exp();
    }
    0.5 * s
}

fn check_log_var(log_var: f64) -> Result<f32, FitError> {
    let lv = log_var as f32;
    if !lv.is_finite() || !lv.exp().is_finite() || lv.exp() <= 0.0 {
        return Err(FitError::InvalidArgument {
            name: "log_var",
            reason: format!(
                "{log_var} is not a finite log-variance with finite, positive exp in f32"
            ),
        });
    }
    Ok(lv)
}
