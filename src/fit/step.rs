//! One training step: J on a minibatch and its gradient, through burn's autodiff graph or
//! the hand-written pass of [`LrtStep`], the KL term in closed form.
//!
//! One step on a minibatch B (|B| = b):
//! 1. forward on the autodiff device with leaves μ and σ² = e^{ln σ²} of every layer and the
//!    LRT noise ε drawn from the trainer's generator: g_i = g_w(x'_i), read back;
//! 2. on the CPU in f64: ℓ_i = min((y_i^pred − y_i)², C)/C with y^pred = out_shift + out_scale·g_i,
//!    ∂ℓ_i/∂g_i = 2(y_i^pred − y_i)·out_scale/C where (y^pred − y)² < C, else 0 (the clamp's
//!    gradient); J, ∂J/∂ℓ_i and ∂J/∂KL from `objective`; for the split objectives ℓ'_i of an
//!    independent draw of the reference (forward-only, no gradient);
//! 3. backward of Σ_i c_i g_i with c_i = (∂J/∂ℓ_i)(∂ℓ_i/∂g_i) gives ∂J/∂μ and ∂J/∂σ² of the data
//!    term; ∂J/∂ln σ² = σ² ∂J/∂σ²; the KL term adds (∂J/∂KL)·∇KL in closed form:
//!    ∂KL/∂μ = (μ − μ_π)/σ_π², ∂KL/∂ln σ² = ½(σ²/σ_π² − 1). The KL value inside J is the
//!    surrogate ½Σ[(ln σ_π² − ln σ²) + σ²/σ_π² − 1 + (μ − μ_π)²/σ_π²] from f32 terms summed in
//!    f64 (absolute error ≈ 1e-5 at 70k parameters, irrelevant for the optimizer); the KL a
//!    certificate reports is [`Posterior::kl`], exact in f64;
//! 4. global-norm clipping over all trained parameters (PyTorch `clip_grad_norm_`; burn's own
//!    `GradientClipping::Norm` clips each parameter tensor separately, which is not what the
//!    paper's code does), then one Adam step (`super::adam`, PyTorch defaults β = (0.9, 0.999), ε = 1e-8).

use burn::tensor::Device;

use super::adam::Params;
use super::lrt::LrtStep;
use super::net::{self, NetShape, NetT};
use super::objective;
use super::rng::Rng;
use super::{FitError, Objective, clipped_loss};

/// Per-call constants shared by the step, the holdout evaluation and the final pass.
pub(super) struct Ctx<'a> {
    pub(super) shape: NetShape,
    pub(super) clip: f64,
    pub(super) out_shift: f64,
    pub(super) out_scale: f64,
    pub(super) prior_mu: &'a [f32],
    pub(super) prior_lv: &'a [f32],
    pub(super) prior_inv_var32: Vec<f32>,
}

impl Ctx<'_> {
    /// ℓ = [`clipped_loss`]((y^pred − y)², C) and ∂ℓ/∂g of one point, y^pred = out_shift +
    /// out_scale·g: ∂ℓ/∂g = 2(y^pred − y)·out_scale/C where (y^pred − y)² < C, else 0.
    #[inline]
    pub(super) fn loss(&self, g: f32, y: f32) -> (f64, f64) {
        let e = self.out_shift + self.out_scale * g as f64 - y as f64;
        let e2 = e * e;
        let d = if e2 < self.clip {
            2.0 * e * self.out_scale / self.clip
        } else {
            0.0
        };
        (clipped_loss(e2, self.clip), d)
    }

    /// Losses of one LRT draw of (μ, σ²) over standardized rows `xs` (forward-only).
    pub(super) fn losses(
        &self,
        backend: super::Backend,
        mu: &[f32],
        var: &[f32],
        xs: &[f32],
        y: &[f32],
        rng: &mut Rng,
    ) -> Result<Vec<f64>, FitError> {
        let g = net::sample_outputs(backend, &self.shape, mu, var, xs, None, y.len(), 1, rng)?;
        Ok(g.iter().zip(y).map(|(&g, &y)| self.loss(g, y).0).collect())
    }
}

/// What [`minibatch_gradient`] returns besides the gradient.
pub(super) struct Step {
    /// J on the minibatch.
    pub(super) value: f64,
    /// ‖∇J‖₂ over the trained parameters.
    pub(super) norm: f64,
    /// Σ ℓ_i over the minibatch.
    pub(super) loss_sum: f64,
}

/// How a step differentiates the data term: through burn's autodiff graph (a device pair:
/// autodiff, plain), or through the hand-written pass of [`LrtStep`] with its kept buffers.
/// Both give the same bits on burn-flex, where the trainer takes the hand-written one.
pub(super) enum StepPath<'a> {
    Burn(&'a Device, &'a Device),
    Lrt(&'a mut LrtStep),
}

/// J on one minibatch and its full gradient (data term through `path`, KL term in closed
/// form), written into `grads` = (∇_μ J, ∇_{ln σ²} J; the latter only if `train_lv`).
///
/// `eps_half` draws ½ε per layer (the training form of [`NetT::forward_sample`]);
/// `ref_losses` computes the reference draw's losses for the split objectives (`None`
/// otherwise); the two run at once on the current rayon pool (each has its own generator);
/// `kl` is the surrogate KL of the current parameters.
#[allow(clippy::too_many_arguments)]
pub(super) fn minibatch_gradient(
    ctx: &Ctx,
    objective: &Objective,
    path: StepPath,
    (mu, var): (&[f32], &[f32]),
    kl: f64,
    (xb, xsqb, yb): (&[f32], &[f32], &[f32]),
    eps_half: impl FnOnce() -> Vec<Vec<f32>> + Send,
    ref_losses: impl FnOnce() -> Result<Option<Vec<f64>>, FitError> + Send,
    (g_mu, g_var): (&mut [f32], &mut [f32]),
    uses_kl: bool,
    train_lv: bool,
) -> Result<Step, FitError> {
    let b = yb.len();
    // 1. forward with gradients (and the reference's losses beside it).
    let (forward, ref_losses) = rayon::join(
        || -> Result<_, FitError> {
            let eps = eps_half();
            match path {
                StepPath::Lrt(step) => {
                    let g = step.forward((mu, var), (xb, xsqb), &eps, train_lv)?;
                    Ok((Backward::Lrt(step), g))
                }
                StepPath::Burn(ad, plain) => {
                    let netw = NetT::upload(&ctx.shape, mu, Some(var), ad, true, train_lv);
                    let x = (xb.to_vec(), xsqb.to_vec());
                    let gt = netw.forward_sample_from(&ctx.shape, x, eps, true, plain);
                    let g = net::download_ref(&gt)?;
                    Ok((Backward::Burn { netw, gt, plain }, g))
                }
            }
        },
        ref_losses,
    );
    let (backward, g) = forward?;
    let ref_losses = ref_losses?;
    let ref_losses = ref_losses.as_deref();
    // 2. losses and the objective on the CPU.
    let mut losses = Vec::with_capacity(b);
    let mut dloss_dg = Vec::with_capacity(b);
    for (&gi, &yi) in g.iter().zip(yb) {
        let (l, dl) = ctx.loss(gi, yi);
        losses.push(l);
        dloss_dg.push(dl);
    }
    let mut dj = vec![0.0f64; b];
    let ev = objective::evaluate(objective, &losses, ref_losses, kl, Some(&mut dj));
    // 3. backward of Σ c_i g_i, c_i = (∂J/∂ℓ_i)(∂ℓ_i/∂g_i).
    let coef: Vec<f32> = dj
        .iter()
        .zip(&dloss_dg)
        .map(|(a, b)| (a * b) as f32)
        .collect();
    match backward {
        Backward::Lrt(step) => step.backward(
            (mu, var),
            (xb, xsqb),
            &coef,
            (g_mu, train_lv.then_some(&mut *g_var)),
        )?,
        Backward::Burn { netw, gt, plain } => {
            let mut grads = (gt * net::upload(coef, b, 1, plain)).backward();
            netw.gradients(
                &ctx.shape,
                &mut grads,
                g_mu,
                train_lv.then_some(&mut *g_var),
            )?;
        }
    }
    // 4. the full gradient, with the KL term.
    let norm = full_gradient(ctx, mu, var, g_mu, g_var, ev.d_kl, uses_kl, train_lv);
    Ok(Step {
        value: ev.value,
        norm,
        loss_sum: losses.iter().sum(),
    })
}

/// What a step's forward pass leaves for its backward pass (one per step, on the stack: the
/// size of burn's variant costs nothing).
#[allow(clippy::large_enum_variant)]
enum Backward<'a> {
    Burn {
        netw: NetT,
        gt: burn::tensor::Tensor<2>,
        plain: &'a Device,
    },
    Lrt(&'a mut LrtStep),
}

/// Lanes of the reductions below: they run over `[f32; LANES]` blocks (`as_chunks`) with LANES
/// independent accumulators, so the sum is not one serial chain of dependent additions (and
/// vectorizes); the elementwise loops are plain `zip`s, which the compiler vectorizes.
const LANES: usize = 8;

/// Σ_k f(a_k, b_k, c_k) in f32 lanes, summed in f64 at the end.
#[inline]
fn lane_sum3(a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32) -> f64 {
    let (ac, at) = a.as_chunks::<LANES>();
    let (bc, bt) = b.as_chunks::<LANES>();
    let (cc, ct) = c.as_chunks::<LANES>();
    let mut acc = [0.0f32; LANES];
    for ((a, b), c) in ac.iter().zip(bc).zip(cc) {
        for l in 0..LANES {
            acc[l] += f(a[l], b[l], c[l]);
        }
    }
    let tail: f64 = at
        .iter()
        .zip(bt)
        .zip(ct)
        .map(|((&a, &b), &c)| f(a, b, c) as f64)
        .sum();
    acc.iter().map(|&v| v as f64).sum::<f64>() + tail
}

/// Σ_k g_k² (f32 lanes, f64 total).
fn sum_squares(g: &[f32]) -> f64 {
    lane_sum3(g, g, g, |a, _, _| a * a)
}

/// The full gradient of J in place: ∇_μ J = g_μ + (∂J/∂KL)(μ − μ_π)/σ_π² and (if the log-variances
/// are trained) ∇_{ln σ²} J = σ² g_{σ²} + (∂J/∂KL)·½(σ²/σ_π² − 1); returns its global L2 norm.
#[allow(clippy::too_many_arguments)]
fn full_gradient(
    ctx: &Ctx,
    mu: &[f32],
    var: &[f32],
    g_mu: &mut [f32],
    g_var: &mut [f32],
    d_kl: f64,
    uses_kl: bool,
    train_lv: bool,
) -> f64 {
    let dk = d_kl as f32;
    let half_dk = 0.5 * dk;
    let pinv = &ctx.prior_inv_var32[..];
    if uses_kl {
        for (((g, m), pm), pi) in g_mu.iter_mut().zip(mu).zip(ctx.prior_mu).zip(pinv) {
            *g += dk * (m - pm) * pi;
        }
    }
    let mut n2 = sum_squares(g_mu);
    if train_lv {
        if uses_kl {
            for ((g, s), pi) in g_var.iter_mut().zip(var).zip(pinv) {
                *g = *g * s + half_dk * (s * pi - 1.0);
            }
        } else {
            for (g, s) in g_var.iter_mut().zip(var) {
                *g *= s;
            }
        }
        n2 += sum_squares(g_var);
    }
    n2.sqrt()
}

/// The surrogate KL of the current parameters after a step,
/// ½Σ[(ln σ_π² − ln σ²) + σ²/σ_π² − 1 + (μ − μ_π)²/σ_π²] (f32 terms in lanes, f64 sum).
pub(super) fn surrogate_kl(ctx: &Ctx, params: &Params) -> f64 {
    let (mu, lv, var) = (&params.mu[..], &params.log_var[..], &params.var[..]);
    let pinv = &ctx.prior_inv_var32[..];
    let kl_mu = lane_sum3(mu, ctx.prior_mu, pinv, |m, pm, pi| (m - pm) * (m - pm) * pi);
    // (ln σ_π² − ln σ²) + σ²/σ_π² − 1, with σ_π² = 1/pinv: written over (ln σ², σ², 1/σ_π²)
    // and ln σ_π² read from the prior.
    let (lc, lt) = lv.as_chunks::<LANES>();
    let (sc, st) = var.as_chunks::<LANES>();
    let (plc, plt) = ctx.prior_lv.as_chunks::<LANES>();
    let (pic, pit) = pinv.as_chunks::<LANES>();
    let mut acc = [0.0f32; LANES];
    for (((l, s), pl), pi) in lc.iter().zip(sc).zip(plc).zip(pic) {
        for k in 0..LANES {
            acc[k] += (pl[k] - l[k]) + (s[k] * pi[k] - 1.0);
        }
    }
    let mut kl_lv: f64 = acc.iter().map(|&v| v as f64).sum();
    for (((l, s), pl), pi) in lt.iter().zip(st).zip(plt).zip(pit) {
        kl_lv += ((pl - l) + (s * pi - 1.0)) as f64;
    }
    0.5 * (kl_mu + kl_lv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::posterior::kl_flat;
    use crate::fit::{Backend, MeanInit, NetworkSpec, Posterior};

    /// g_w(x') in f64 on the CPU with the given ε per layer (the reference forward pass).
    fn cpu_forward(
        shape: &NetShape,
        mu: &[f64],
        lv: &[f64],
        xs: &[f32],
        eps: &[Vec<f32>],
    ) -> Vec<f64> {
        let b = xs.len() / shape.input_dim;
        let mut h: Vec<f64> = xs.iter().map(|&v| v as f64).collect();
        let last = shape.layers.len() - 1;
        for (l, &(i, o, off)) in shape.layers.iter().enumerate() {
            let mut a = vec![0.0; b * o];
            for p in 0..b {
                for j in 0..o {
                    let (mut m, mut v) = (mu[off + i * o + j], lv[off + i * o + j].exp());
                    for k in 0..i {
                        let x = h[p * i + k];
                        m += x * mu[off + k * o + j];
                        v += x * x * lv[off + k * o + j].exp();
                    }
                    let z = m + v.sqrt() * eps[l][p * o + j] as f64;
                    a[p * o + j] = if l == last { z } else { z.max(0.0) };
                }
            }
            h = a;
        }
        h
    }

    /// The trainer's gradient (the data term's backward pass through burn's graph and through
    /// `lrt`'s hand-written one, the √ trick, the σ² chain rule, the closed-form KL gradient,
    /// the implicit kl⁻¹⁺ gradients and the clamp) equals central finite differences of J
    /// computed independently in f64, along random directions, for every objective.
    #[test]
    fn gradient_matches_finite_differences() {
        let mut spec = NetworkSpec::plain(3, vec![5]);
        spec.input_shift = vec![0.1, -0.2, 0.3];
        spec.input_scale = vec![2.0, 0.5, 1.5];
        spec.output_shift = 0.3;
        spec.output_scale = 2.0;
        let prior =
            Posterior::init(&spec, MeanInit::KaimingUniform, -1.0, 1, Backend::Flex).unwrap();
        let rho = Posterior::init(&spec, MeanInit::KaimingUniform, -2.0, 2, Backend::Flex).unwrap();
        let shape = NetShape::of(&spec);
        let b = 16;
        let mut rng = Rng::new(9, 9);
        let x: Vec<f32> = (0..b * 3)
            .map(|_| (2.0 * rng.open01() - 1.0) as f32)
            .collect();
        let y: Vec<f32> = (0..b)
            .map(|_| (1.5 * (2.0 * rng.open01() - 1.0)) as f32)
            .collect();
        let refl: Vec<f64> = (0..b).map(|_| rng.open01()).collect();
        let xs = net::standardize(&spec, &x);
        let xsq = net::squared(&xs);
        let eps = net::draw_eps(&shape, b, &mut rng, 1.0);
        let eps_half: Vec<Vec<f32>> = eps
            .iter()
            .map(|e| e.iter().map(|v| 0.5 * v).collect())
            .collect();
        let ctx = Ctx {
            shape: shape.clone(),
            clip: 1.0,
            out_shift: 0.3,
            out_scale: 2.0,
            prior_mu: &prior.mu,
            prior_lv: &prior.log_var,
            prior_inv_var32: prior.log_var.iter().map(|&v| (-v).exp()).collect(),
        };
        let ad = net::device(Backend::Flex, true).unwrap();
        let plain = net::device(Backend::Flex, false).unwrap();
        let objectives = [
            Objective::Gibbs,
            Objective::McAllester {
                n_bound: 50,
                delta: 0.05,
            },
            Objective::KlInverse {
                n_bound: 50,
                delta: 0.05,
            },
            Objective::SplitKlPinsker {
                gamma: 0.5,
                n_bound: 50,
                delta: 0.05,
            },
            Objective::SplitKlInverse {
                gamma: 0.5,
                n_bound: 50,
                delta: 0.05,
            },
        ];
        let p = rho.num_params();
        let j_of = |obj: &Objective, mu: &[f64], lv: &[f64]| -> f64 {
            let g = cpu_forward(&shape, mu, lv, &xs, &eps);
            let l: Vec<f64> = g
                .iter()
                .zip(&y)
                .map(|(&g, &t)| {
                    let e = 0.3 + 2.0 * g - t as f64;
                    (e * e).min(1.0)
                })
                .collect();
            let mut kl = 0.0;
            for k in 0..p {
                let s2 = lv[k].exp();
                let sp = (prior.log_var[k] as f64).exp();
                let dm = mu[k] - prior.mu[k] as f64;
                kl += 0.5 * ((prior.log_var[k] as f64 - lv[k]) + (s2 + dm * dm) / sp - 1.0);
            }
            objective::evaluate(obj, &l, Some(&refl), kl, None).value
        };
        let mu0: Vec<f64> = rho.mu.iter().map(|&v| v as f64).collect();
        let lv0: Vec<f64> = rho.log_var.iter().map(|&v| v as f64).collect();
        let mut hand = LrtStep::new(&shape);
        for (obj, by_hand) in objectives.iter().flat_map(|o| [(o, false), (o, true)]) {
            let path = match by_hand {
                true => StepPath::Lrt(&mut hand),
                false => StepPath::Burn(&ad, &plain),
            };
            let var = net::variances(&rho.log_var);
            let kl = kl_flat(&rho.mu, &rho.log_var, &prior.mu, &prior.log_var);
            let (mut gm, mut gv) = (vec![0.0f32; p], vec![0.0f32; p]);
            let step = minibatch_gradient(
                &ctx,
                obj,
                path,
                (&rho.mu, &var),
                kl,
                (&xs, &xsq, &y),
                || eps_half.clone(),
                || Ok(Some(refl.clone())),
                (&mut gm, &mut gv),
                obj.uses_kl(),
                true,
            )
            .unwrap();
            let j0 = j_of(obj, &mu0, &lv0);
            assert!(
                (step.value - j0).abs() < 1e-4,
                "{obj:?} (by hand: {by_hand}): J {} vs {j0}",
                step.value
            );
            for trial in 0..4 {
                let mut r = Rng::new(100 + trial, 1);
                let dmu: Vec<f64> = (0..p).map(|_| 2.0 * r.open01() - 1.0).collect();
                let dlv: Vec<f64> = (0..p).map(|_| 2.0 * r.open01() - 1.0).collect();
                let h = 1e-4;
                let shift = |s: f64| -> (Vec<f64>, Vec<f64>) {
                    (
                        mu0.iter().zip(&dmu).map(|(a, d)| a + s * d).collect(),
                        lv0.iter().zip(&dlv).map(|(a, d)| a + s * d).collect(),
                    )
                };
                let (mp, lp) = shift(h);
                let (mm, lm) = shift(-h);
                let fd = (j_of(obj, &mp, &lp) - j_of(obj, &mm, &lm)) / (2.0 * h);
                let an: f64 = gm.iter().zip(&dmu).map(|(g, d)| *g as f64 * d).sum::<f64>()
                    + gv.iter().zip(&dlv).map(|(g, d)| *g as f64 * d).sum::<f64>();
                assert!(
                    (fd - an).abs() <= 2e-3 * (fd.abs() + 0.05),
                    "{obj:?} (by hand: {by_hand}) trial {trial}: finite difference {fd} vs gradient {an}"
                );
            }
        }
    }
}
