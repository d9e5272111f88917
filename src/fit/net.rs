//! The burn side of the network: devices, uploading parameters and inputs as tensors, the
//! local-reparameterization forward pass (training and sampling), the mean forward pass,
//! and reading values and gradients back. Forward-only passes always run on a device
//! without autodiff (an autodiff graph that never sees `backward()` is never freed — see
//! tracel-ai/burn#4970), and tensors are created from CPU buffers in one `TensorData` each.

use burn::tensor::{Device, Gradients, Tensor, TensorData, activation::relu};
use rayon::prelude::*;

use super::lrt;
use super::rng::Rng;
use super::{Backend, FitError, NetworkSpec};

/// Rows per forward-only chunk: 512 rows keep a layer's activations (512 × 256 f32 = 512 KiB)
/// cache-resident; measured on the paper network (27 → 256 → 256 → 1, one core): 105k
/// points/s at 256–512 rows vs 79k at 4096 and 73k at 8192.
pub const CHUNK: usize = 512;

/// Per-layer `(fan_in, fan_out, offset into the flat parameter vector)`.
#[derive(Debug, Clone)]
pub(crate) struct NetShape {
    pub layers: Vec<(usize, usize, usize)>,
    pub input_dim: usize,
}

impl NetShape {
    pub(crate) fn of(spec: &NetworkSpec) -> NetShape {
        let mut off = 0;
        let layers = spec
            .layer_shapes()
            .into_iter()
            .map(|(i, o)| {
                let l = (i, o, off);
                off += i * o + o;
                l
            })
            .collect();
        NetShape {
            layers,
            input_dim: spec.input_dim,
        }
    }
}

/// The burn device of `backend`, with or without autodiff.
pub(crate) fn device(backend: Backend, autodiff: bool) -> Result<Device, FitError> {
    let d = match backend {
        Backend::Flex => Device::flex(),
        #[cfg(feature = "ndarray")]
        #[allow(deprecated)]
        Backend::NdArray => Device::ndarray(),
        #[cfg(not(feature = "ndarray"))]
        Backend::NdArray => return Err(FitError::BackendUnavailable("ndarray")),
    };
    Ok(if autodiff { d.autodiff() } else { d })
}

/// x' = (x − shift) / scale, row-major n × d.
pub(crate) fn standardize(spec: &NetworkSpec, x: &[f32]) -> Vec<f32> {
    let d = spec.input_dim;
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks_exact(d) {
        push_row(&mut out, row, Some(spec));
    }
    out
}

/// Appends one input row to `out`: standardized, x' = (x − shift) / scale, under `spec`;
/// as it is (already standardized) under `None`.
pub(crate) fn push_row(out: &mut Vec<f32>, row: &[f32], spec: Option<&NetworkSpec>) {
    match spec {
        Some(spec) => out.extend(
            row.iter()
                .zip(&spec.input_shift)
                .zip(&spec.input_scale)
                .map(|((v, s), c)| (v - s) / c),
        ),
        None => out.extend_from_slice(row),
    }
}

/// σ² = e^{ln σ²} for every parameter, by [`variance`].
pub(crate) fn variances(log_var: &[f32]) -> Vec<f32> {
    log_var.iter().map(|&v| variance(v)).collect()
}

/// [`variances`] into an existing buffer.
pub(crate) fn variances_into(log_var: &[f32], var: &mut [f32]) {
    for (s, &l) in var.iter_mut().zip(log_var) {
        *s = variance(l);
    }
}

/// σ² = e^{ln σ²} in f32 (`f32::exp`), the variance every forward pass samples with,
/// floored at the smallest normal f32 so that √ of a pre-activation variance is never taken
/// at 0.
#[inline]
pub(crate) fn variance(log_var: f32) -> f32 {
    log_var.exp().max(f32::MIN_POSITIVE)
}

/// Σ_c x[r, c] for every row r of the row-major `rows × cols` matrix `x`, by burn-flex's own
/// last-dimension sum (`sum_dim(1)`, a SIMD kernel whose order of additions only it defines):
/// the row sums of burn's uniform-variance shortcut, for [`lrt`]'s passes.
pub(crate) fn row_sums(x: &[f32], rows: usize, cols: usize) -> Result<Vec<f32>, FitError> {
    let dev = Device::flex();
    download(upload(x[..rows * cols].to_vec(), rows, cols, &dev).sum_dim(1))
}

/// A 2-D tensor from a CPU buffer.
pub(crate) fn upload(v: Vec<f32>, rows: usize, cols: usize, dev: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, [rows, cols]), dev)
}

/// Reads a tensor back (without consuming it) as a flat f32 vector.
pub(crate) fn download_ref<const D: usize>(t: &Tensor<D>) -> Result<Vec<f32>, FitError> {
    t.try_to_data()
        .map_err(|e| FitError::Backend(format!("reading a tensor: {e:?}")))?
        .try_into_vec::<f32>()
        .map_err(|e| FitError::Backend(format!("reading a tensor: {e:?}")))
}

/// Reads a tensor back as a flat f32 vector.
pub(crate) fn download<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, FitError> {
    t.try_into_data()
        .map_err(|e| FitError::Backend(format!("reading a tensor: {e:?}")))?
        .try_into_vec::<f32>()
        .map_err(|e| FitError::Backend(format!("reading a tensor: {e:?}")))
}

struct LayerT {
    w_mu: Tensor<2>,
    b_mu: Tensor<2>,
    w_var: Option<Tensor<2>>,
    b_var: Option<Tensor<2>>,
    /// σ² when every weight variance of the layer is that one value and not trained: then
    /// h² σ_W² = σ² Σ_i h_i² (a row sum instead of a matrix product).
    w_var_uniform: Option<f32>,
}

/// The one value of a layer's weight variances where the local-reparameterization pass takes
/// its uniform-variance shortcut, h² σ_W² = σ² Σ_i h_i²: σ² not `trained` and every weight
/// variance of the layer `(fan_in, fan_out, offset)` equal. The one rule of burn's pass
/// ([`NetT::upload`]) and of `lrt`'s.
pub(crate) fn uniform_shortcut(
    var: &[f32],
    (i, o, off): (usize, usize, usize),
    trained: bool,
) -> Option<f32> {
    (!trained)
        .then(|| uniform(&var[off..off + i * o]))
        .flatten()
}

/// The one value of `v`, if every element is that value (and `v` is not empty).
fn uniform(v: &[f32]) -> Option<f32> {
    let first = *v.first()?;
    v.iter().all(|&x| x == first).then_some(first)
}

/// A network's parameters as tensors on one device.
pub(crate) struct NetT {
    layers: Vec<LayerT>,
}

impl NetT {
    /// Uploads means (and variances, if given). On an autodiff device, `grad_mu` /
    /// `grad_var` mark the leaves whose gradients are wanted.
    pub(crate) fn upload(
        shape: &NetShape,
        mu: &[f32],
        var: Option<&[f32]>,
        dev: &Device,
        grad_mu: bool,
        grad_var: bool,
    ) -> NetT {
        let leaf = |t: Tensor<2>, g: bool| if g { t.require_grad() } else { t };
        let layers = shape
            .layers
            .iter()
            .map(|&(i, o, off)| {
                let w = off..off + i * o;
                let b = off + i * o..off + i * o + o;
                LayerT {
                    w_mu: leaf(upload(mu[w.clone()].to_vec(), i, o, dev), grad_mu),
                    b_mu: leaf(upload(mu[b.clone()].to_vec(), 1, o, dev), grad_mu),
                    w_var_uniform: var.and_then(|v| uniform_shortcut(v, (i, o, off), grad_var)),
                    w_var: var.map(|v| leaf(upload(v[w].to_vec(), i, o, dev), grad_var)),
                    b_var: var.map(|v| leaf(upload(v[b].to_vec(), 1, o, dev), grad_var)),
                }
            })
            .collect();
        NetT { layers }
    }

    /// The local-reparameterization forward pass g(x') for a batch: at every layer
    /// a = (h μ_W + μ_b) + √(h² σ_W² + σ_b²) ⊙ ε, then ReLU except after the last layer.
    /// Where a layer's weight variances are one untrained value σ², h² σ_W² is computed as
    /// σ² Σ_i h_i² (the same number up to the order of the sum, at a fraction of the cost).
    /// `eps[l]` is batch × fan_out(l): ε itself, or ½ε when `train` (the autodiff form).
    /// Requires variances.
    pub(crate) fn forward_sample(
        &self,
        x: Tensor<2>,
        xsq: Tensor<2>,
        eps: Vec<Tensor<2>>,
        train: bool,
    ) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut h = x;
        let mut hsq = xsq;
        let mut out = None;
        for (l, (layer, e)) in self.layers.iter().zip(eps).enumerate() {
            let (Some(wv), Some(bv)) = (&layer.w_var, &layer.b_var) else {
                unreachable!("forward_sample needs variances")
            };
            let m = h.matmul(layer.w_mu.clone()) + layer.b_mu.clone();
            let v = match layer.w_var_uniform {
                Some(s) => hsq.sum_dim(1).mul_scalar(s) + bv.clone(),
                None => hsq.matmul(wv.clone()) + bv.clone(),
            };
            let a = if train {
                // e = ½ε here. With s₀ = √v held constant: v·(½ε/s₀) + ½ε·s₀ = ε√v in value,
                // and its derivative in v is ½ε/√v, that of ε√v. This avoids burn's √
                // backward, which evaluates v^(−½) with powf per element.
                let s0 = v.clone().detach().sqrt();
                let q1 = e.clone() / s0.clone();
                let q2 = e * s0;
                m + (v * q1 + q2)
            } else {
                m + v.sqrt() * e
            };
            if l == last {
                out = Some(a);
                break;
            }
            h = relu(a);
            hsq = h.clone().square();
        }
        out.expect("at least one layer")
    }

    /// [`NetT::forward_sample`] on CPU buffers uploaded to `dev`: the rows `x` (b × d), their
    /// squares `xsq` and the noise `eps` (one b × fan_out buffer per layer).
    pub(crate) fn forward_sample_from(
        &self,
        shape: &NetShape,
        (x, xsq): (Vec<f32>, Vec<f32>),
        eps: Vec<Vec<f32>>,
        train: bool,
        dev: &Device,
    ) -> Tensor<2> {
        let d = shape.input_dim;
        let b = x.len() / d;
        let eps = eps
            .into_iter()
            .zip(&shape.layers)
            .map(|(e, &(_, o, _))| upload(e, b, o, dev))
            .collect();
        self.forward_sample(upload(x, b, d, dev), upload(xsq, b, d, dev), eps, train)
    }

    /// The mean forward pass g_μ(x').
    pub(crate) fn forward_mean(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (l, layer) in self.layers.iter().enumerate() {
            let a = h.matmul(layer.w_mu.clone()) + layer.b_mu.clone();
            if l == last {
                return a;
            }
            h = relu(a);
        }
        unreachable!("at least one layer")
    }

    /// Writes the gradients of the means into `g_mu` and, if `g_var` is given, of the
    /// variances σ² into `g_var` (flat layouts of [`NetShape`]).
    pub(crate) fn gradients(
        &self,
        shape: &NetShape,
        grads: &mut Gradients,
        g_mu: &mut [f32],
        mut g_var: Option<&mut [f32]>,
    ) -> Result<(), FitError> {
        let missing = || FitError::Backend("a parameter has no gradient".into());
        for (layer, &(i, o, off)) in self.layers.iter().zip(&shape.layers) {
            let w = off..off + i * o;
            let b = off + i * o..off + i * o + o;
            let mut take = |t: &Tensor<2>, out: &mut [f32]| -> Result<(), FitError> {
                // grad_remove leaves the gradient uniquely owned: reading it back is zero-copy.
                out.copy_from_slice(&download(t.grad_remove(grads).ok_or_else(missing)?)?);
                Ok(())
            };
            take(&layer.w_mu, &mut g_mu[w.clone()])?;
            take(&layer.b_mu, &mut g_mu[b.clone()])?;
            if let Some(gv) = g_var.as_deref_mut() {
                let (Some(wv), Some(bv)) = (&layer.w_var, &layer.b_var) else {
                    return Err(missing());
                };
                take(wv, &mut gv[w])?;
                take(bv, &mut gv[b])?;
            }
        }
        Ok(())
    }
}

/// Draws ε for a batch of `b` points: one buffer per layer, b × fan_out, in layer order,
/// each value multiplied by `scale` (1, or ½ for the training form of the forward pass).
pub(crate) fn draw_eps(shape: &NetShape, b: usize, rng: &mut Rng, scale: f32) -> Vec<Vec<f32>> {
    shape
        .layers
        .iter()
        .map(|&(_, o, _)| {
            let mut e = vec![0.0f32; b * o];
            rng.fill_normal_f32(&mut e);
            if scale != 1.0 {
                e.iter_mut().for_each(|v| *v *= scale);
            }
            e
        })
        .collect()
}

/// Elementwise square of a buffer.
pub(crate) fn squared(x: &[f32]) -> Vec<f32> {
    x.iter().map(|v| v * v).collect()
}

/// A network ready for forward-only local-reparameterization draws: its own buffers, drawn
/// through [`lrt::sample`] (on burn-flex, with the same bits as burn-flex), or uploaded to
/// another backend's device.
pub(crate) enum Sampler<'a> {
    Buffers { mu: &'a [f32], var: &'a [f32] },
    Burn { net: NetT, dev: Device },
}

impl<'a> Sampler<'a> {
    /// The sampler of (μ, σ²) on `backend`.
    pub(crate) fn new(
        backend: Backend,
        shape: &NetShape,
        mu: &'a [f32],
        var: &'a [f32],
    ) -> Result<Sampler<'a>, FitError> {
        if backend == Backend::Flex {
            return Ok(Sampler::Buffers { mu, var });
        }
        let dev = device(backend, false)?;
        let net = NetT::upload(shape, mu, Some(var), &dev, false, false);
        Ok(Sampler::Burn { net, dev })
    }

    /// One local-reparameterization draw of g for the standardized rows `xb`, ε drawn from
    /// `rng` ([`draw_eps`], scale 1).
    pub(crate) fn draw(
        &self,
        shape: &NetShape,
        xb: Vec<f32>,
        rng: &mut Rng,
    ) -> Result<Vec<f32>, FitError> {
        let eps = draw_eps(shape, xb.len() / shape.input_dim, rng, 1.0);
        self.with_eps(shape, xb, eps)
    }

    /// g for the standardized rows `xb` with the noise `eps` (one rows × fan_out buffer per
    /// layer, as [`draw_eps`] with scale 1 returns it).
    fn with_eps(
        &self,
        shape: &NetShape,
        xb: Vec<f32>,
        eps: Vec<Vec<f32>>,
    ) -> Result<Vec<f32>, FitError> {
        let xsq = squared(&xb);
        match self {
            Sampler::Buffers { mu, var } => lrt::sample(shape, (mu, var), (&xb, &xsq), &eps),
            Sampler::Burn { net, dev } => {
                download(net.forward_sample_from(shape, (xb, xsq), eps, false, dev))
            }
        }
    }
}

/// Chunks of a sampling pass whose noise is drawn ahead of their evaluation, per thread of
/// the current pool: the noise of the next window is drawn (in order, from the one generator)
/// while the chunks of the current window are evaluated in parallel. A window of 2 chunks per
/// thread holds 2 × 512 × Σ fan_out f32 of noise per thread (≈ 2 MiB for the 256-256 network).
/// The window only shapes memory and scheduling, never the draws.
const WINDOW_PER_THREAD: usize = 2;

/// Most bytes of noise one window holds ([`noise_window`]): a pass holds two windows (the
/// one evaluated and the next, being drawn), so at most 128 MiB of noise whatever the
/// thread count. Uncapped, a 65,536-unit layer on 2 threads held 4 chunks of 134 MB each
/// per window and pass, and a pass on 16 threads would hold 64.
const WINDOW_BYTES: usize = 64 << 20;

/// Chunks per window of a sampling pass over a network with `units` = Σ fan_out on a pool
/// of `threads`: 2 per thread, but no more than 64 MiB of noise (4·[`CHUNK`]·units bytes a
/// chunk), and at least one chunk.
pub fn noise_window(units: usize, threads: usize) -> usize {
    let chunk_bytes = (4 * CHUNK).saturating_mul(units).max(1);
    (WINDOW_PER_THREAD * threads.max(1)).min((WINDOW_BYTES / chunk_bytes).max(1))
}

/// `draws` × n local-reparameterization draws of g over the rows `xs` (standardized under
/// `standardize` as each chunk gathers them, so no standardized copy of all n rows is
/// kept; already standardized under `None`), processing the flat (draw, point) index space
/// in chunks of [`CHUNK`] rows.
///
/// Each chunk's noise is drawn from `rng` in chunk order (so the draws are those of a serial
/// pass), the chunks are evaluated on the current rayon pool, and their outputs are
/// concatenated in chunk order: the result does not depend on the number of threads.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sample_outputs(
    backend: Backend,
    shape: &NetShape,
    mu: &[f32],
    var: &[f32],
    xs: &[f32],
    standardize: Option<&NetworkSpec>,
    n: usize,
    draws: usize,
    rng: &mut Rng,
) -> Result<Vec<f32>, FitError> {
    let total = n * draws;
    let mut out = Vec::with_capacity(total);
    if total == 0 {
        return Ok(out);
    }
    let sampler = Sampler::new(backend, shape, mu, var)?;
    let d = shape.input_dim;
    let starts: Vec<usize> = (0..total).step_by(CHUNK).collect();
    let units = shape.layers.iter().map(|&(_, o, _)| o).sum();
    let window = noise_window(units, rayon::current_num_threads());
    let windows: Vec<&[usize]> = starts.chunks(window).collect();
    let rows = |start: usize| CHUNK.min(total - start);
    let draw = |window: &[usize], rng: &mut Rng| -> Vec<Vec<Vec<f32>>> {
        window
            .iter()
            .map(|&s| draw_eps(shape, rows(s), rng, 1.0))
            .collect()
    };
    let chunk = |start: usize, eps: Vec<Vec<f32>>| -> Result<Vec<f32>, FitError> {
        let b = rows(start);
        let mut xb = Vec::with_capacity(b * d);
        for flat in start..start + b {
            let i = flat % n;
            push_row(&mut xb, &xs[i * d..(i + 1) * d], standardize);
        }
        sampler.with_eps(shape, xb, eps)
    };
    let mut next = draw(windows[0], rng);
    for (k, window) in windows.iter().enumerate() {
        let eps = std::mem::take(&mut next);
        let (drawn, outs) = rayon::join(
            || windows.get(k + 1).map(|w| draw(w, rng)),
            || {
                eps.into_par_iter()
                    .zip(window.par_iter())
                    .map(|(e, &s)| chunk(s, e))
                    .collect::<Result<Vec<_>, _>>()
            },
        );
        next = drawn.unwrap_or_default();
        for o in outs? {
            out.extend(o);
        }
    }
    Ok(out)
}

/// g_μ over the standardized rows `xs`, chunks of [`CHUNK`] rows evaluated on the current
/// rayon pool and concatenated in order, non-autodiff.
pub(crate) fn mean_outputs(
    backend: Backend,
    shape: &NetShape,
    mu: &[f32],
    xs: &[f32],
    n: usize,
) -> Result<Vec<f32>, FitError> {
    let mut out = Vec::with_capacity(n);
    if n == 0 {
        return Ok(out);
    }
    let dev = device(backend, false)?;
    let net = NetT::upload(shape, mu, None, &dev, false, false);
    let d = shape.input_dim;
    let outs = xs
        .par_chunks(CHUNK * d)
        .map(|chunk| {
            let b = chunk.len() / d;
            download(net.forward_mean(upload(chunk.to_vec(), b, d, &dev)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    for o in outs {
        out.extend(o);
    }
    Ok(out)
}
