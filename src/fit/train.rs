//! Training: the minibatch loop, Adam with global gradient-norm clipping, early stopping and
//! the progress/cancel protocol. The Adam state lives in the [`Trainer`] so that it persists
//! across stages (the paper's "one Adam state across stages").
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
//!    ∂KL/∂μ = (μ − μ_π)/σ_π², ∂KL/∂ln σ² = ½(σ²/σ_π² − 1);
//! 4. global-norm clipping over all trained parameters (PyTorch `clip_grad_norm_`; burn's own
//!    `GradientClipping::Norm` clips each parameter tensor separately, which is not what the
//!    paper's code does), then Adam (PyTorch defaults β = (0.9, 0.999), ε = 1e-8).
//!
//! Minibatches: the training indices are shuffled at the start of every epoch (Fisher–Yates
//! with the trainer's seeded generator) and cut into chunks of `batch_size`; the last partial
//! chunk is kept.

use std::time::Instant;

use super::net::{self, NetShape, NetT};
use super::objective;
use super::posterior::{check_backend, kl_flat, rows};
use super::rng::Rng;
use super::{
    Control, FitError, Objective, Posterior, Progress, TrainData, TrainOptions, TrainReport,
};

const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;
const ADAM_EPS: f32 = 1e-8;
/// RNG stream of a trainer.
const STREAM_TRAIN: u64 = 0x7EA1;

/// Adam's moments over [means…, log-variances…] and the step counts of the two groups.
#[derive(Debug, Clone)]
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t_mu: i32,
    t_lv: i32,
}

/// Trains posteriors; holds the options, the Adam state (persisting across calls) and the
/// random generator (seeded once from `options.seed`; each call to [`Trainer::train`] splits
/// off fresh streams, so a sequence of calls is deterministic).
#[derive(Debug, Clone)]
pub struct Trainer {
    options: TrainOptions,
    rng: Rng,
    adam: Option<Adam>,
}

/// Per-call constants shared by the step, the holdout evaluation and the final pass.
struct Ctx<'a> {
    shape: NetShape,
    clip: f64,
    out_shift: f64,
    out_scale: f64,
    prior_mu: &'a [f32],
    prior_lv: &'a [f32],
    prior_inv_var32: Vec<f32>,
}

impl Ctx<'_> {
    /// ℓ and ∂ℓ/∂g of one point.
    #[inline]
    fn loss(&self, g: f32, y: f32) -> (f64, f64) {
        let e = self.out_shift + self.out_scale * g as f64 - y as f64;
        let e2 = e * e;
        if e2 < self.clip {
            (e2 / self.clip, 2.0 * e * self.out_scale / self.clip)
        } else {
            (1.0, 0.0)
        }
    }

    /// Losses of one LRT draw of (μ, σ²) over standardized rows `xs` (forward-only).
    fn losses(
        &self,
        backend: super::Backend,
        mu: &[f32],
        var: &[f32],
        xs: &[f32],
        y: &[f32],
        rng: &mut Rng,
    ) -> Result<Vec<f64>, FitError> {
        let g = net::sample_outputs(backend, &self.shape, mu, var, xs, y.len(), 1, rng)?;
        Ok(g.iter().zip(y).map(|(&g, &y)| self.loss(g, y).0).collect())
    }
}

impl Trainer {
    /// A trainer with fresh Adam state; validates the options (the error names the field).
    pub fn new(options: TrainOptions) -> Result<Trainer, FitError> {
        let bad = |name, reason: &str| {
            Err(FitError::InvalidArgument {
                name,
                reason: reason.into(),
            })
        };
        if !(options.lr.is_finite() && options.lr > 0.0) {
            return bad("options.lr", "must be finite and > 0");
        }
        if options.batch_size == 0 {
            return bad("options.batch_size", "must be ≥ 1");
        }
        if let Some(c) = options.grad_clip_norm {
            if !(c.is_finite() && c > 0.0) {
                return bad("options.grad_clip_norm", "must be finite and > 0");
            }
        }
        if !(options.loss_clip.is_finite() && options.loss_clip > 0.0) {
            return bad("options.loss_clip", "must be finite and > 0");
        }
        if let Some(es) = options.early_stopping {
            if es.patience == 0 {
                return bad("options.early_stopping.patience", "must be ≥ 1");
            }
            if !(es.min_delta.is_finite() && es.min_delta >= 0.0) {
                return bad("options.early_stopping.min_delta", "must be finite and ≥ 0");
            }
        }
        check_backend(options.backend)?;
        Ok(Trainer {
            rng: Rng::new(options.seed, STREAM_TRAIN),
            options,
            adam: None,
        })
    }

    /// The options.
    pub fn options(&self) -> &TrainOptions {
        &self.options
    }

    /// Forgets the Adam moments (the next call starts Adam afresh).
    pub fn reset_optimizer(&mut self) {
        self.adam = None;
    }

    /// Trains ρ from `start` against `prior` on `data` by minimizing `objective`; returns the
    /// trained posterior (the best holdout epoch under early stopping, else the last) and a
    /// report.
    ///
    /// `reference` (ρ_{t−1}) is required by the split-kl objectives. `start`, `prior` and
    /// `reference` must share one spec. `control` is called after every minibatch;
    /// [`Control::Cancel`] ends the call with [`FitError::Cancelled`]. The Adam state carries
    /// over to the next call (it must then have the same number of parameters).
    pub fn train(
        &mut self,
        start: &Posterior,
        prior: &Posterior,
        reference: Option<&Posterior>,
        data: &TrainData,
        objective: &Objective,
        control: &mut dyn FnMut(&Progress) -> Control,
    ) -> Result<(Posterior, TrainReport), FitError> {
        let t0 = Instant::now();
        let o = self.options.clone();
        objective::validate(objective)?;
        start.check_same_spec(prior, "prior")?;
        let reference = if objective.needs_reference() {
            let r = reference.ok_or_else(|| FitError::InvalidArgument {
                name: "reference",
                reason: "the split-kl objectives need the previous posterior".into(),
            })?;
            start.check_same_spec(r, "reference")?;
            Some(r)
        } else {
            None
        };
        let spec = &start.spec;
        let d = spec.input_dim;
        let n = rows(data.x, d, "data.x")?;
        if n == 0 {
            return Err(FitError::InvalidArgument {
                name: "data.x",
                reason: "no training rows".into(),
            });
        }
        check_targets(data.y, n, "data.y")?;
        let holdout = match data.holdout {
            Some((hx, hy)) => {
                let nh = rows(hx, d, "data.holdout.x")?;
                if nh == 0 {
                    return Err(FitError::InvalidArgument {
                        name: "data.holdout.x",
                        reason: "no holdout rows".into(),
                    });
                }
                check_targets(hy, nh, "data.holdout.y")?;
                Some((net::standardize(spec, hx), hy))
            }
            None => None,
        };
        if o.early_stopping.is_some() && holdout.is_none() {
            return Err(FitError::InvalidArgument {
                name: "data.holdout",
                reason: "early stopping needs a holdout set".into(),
            });
        }
        let p = start.num_params();
        let adam = match self.adam.take() {
            Some(a) if a.m.len() == 2 * p => a,
            Some(a) => {
                let had = a.m.len() / 2;
                self.adam = Some(a);
                return Err(FitError::Mismatch(format!(
                    "the trainer's Adam state has {had} parameters, the network {p}"
                )));
            }
            None => Adam {
                m: vec![0.0; 2 * p],
                v: vec![0.0; 2 * p],
                t_mu: 0,
                t_lv: 0,
            },
        };
        let mut call_rng = self.rng.split();
        let result = self.run(
            &o,
            start,
            prior,
            reference,
            data,
            holdout.as_ref().map(|(x, y)| (x.as_slice(), *y)),
            objective,
            control,
            adam,
            &mut call_rng,
        );
        let (post, mut report) = result?;
        report.seconds = t0.elapsed().as_secs_f64();
        Ok((post, report))
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        &mut self,
        o: &TrainOptions,
        start: &Posterior,
        prior: &Posterior,
        reference: Option<&Posterior>,
        data: &TrainData,
        holdout: Option<(&[f32], &[f32])>,
        objective: &Objective,
        control: &mut dyn FnMut(&Progress) -> Control,
        mut adam: Adam,
        call_rng: &mut Rng,
    ) -> Result<(Posterior, TrainReport), FitError> {
        let spec = &start.spec;
        let d = spec.input_dim;
        let n = data.y.len();
        let p = start.num_params();
        let mut shuffle_rng = call_rng.split();
        let mut eps_rng = call_rng.split();
        let mut ref_rng = call_rng.split();
        let mut eval_rng = call_rng.split();
        let mut final_rng = call_rng.split();

        let ctx = Ctx {
            shape: NetShape::of(spec),
            clip: o.loss_clip,
            out_shift: spec.output_shift as f64,
            out_scale: spec.output_scale as f64,
            prior_mu: &prior.mu,
            prior_lv: &prior.log_var,
            prior_inv_var32: prior
                .log_var
                .iter()
                .map(|&v| (-v).exp().min(f32::MAX))
                .collect(),
        };
        let uses_kl = objective.uses_kl();
        let train_lv = o.train_log_var;
        let ad = net::device(o.backend, true)?;
        let plain = net::device(o.backend, false)?;

        let xs = net::standardize(spec, data.x);
        let xsq = net::squared(&xs);
        let mut mu = start.mu.clone();
        let mut lv = start.log_var.clone();
        let mut var = net::variances(&lv);
        let ref_var = reference.map(|r| net::variances(&r.log_var));
        let ref_net = match (reference, &ref_var) {
            (Some(r), Some(rv)) => Some(NetT::upload(
                &ctx.shape,
                &r.mu,
                Some(rv),
                &plain,
                false,
                false,
            )),
            _ => None,
        };

        // Holdout value of the current parameters (forward-only).
        let holdout_value =
            |mu: &[f32], lv: &[f32], var: &[f32], rng: &mut Rng| -> Result<f64, FitError> {
                let (hx, hy) = holdout.expect("checked");
                let l = ctx.losses(o.backend, mu, var, hx, hy, rng)?;
                let rl = match (reference, &ref_var) {
                    (Some(r), Some(rv)) => Some(ctx.losses(o.backend, &r.mu, rv, hx, hy, rng)?),
                    _ => None,
                };
                let kl = if uses_kl {
                    kl_flat(mu, lv, &prior.mu, &prior.log_var)
                } else {
                    0.0
                };
                Ok(objective::evaluate(objective, &l, rl.as_deref(), kl, None).value)
            };

        let mut best = None;
        if o.early_stopping.is_some() {
            best = Some((
                holdout_value(&mu, &lv, &var, &mut eval_rng)?,
                mu.clone(),
                lv.clone(),
                0usize,
            ));
        }

        let bs = o.batch_size;
        let batches = n.div_ceil(bs);
        let mut order: Vec<usize> = (0..n).collect();
        let mut g_mu = vec![0.0f32; p];
        let mut g_var = vec![0.0f32; p];
        let mut kl = if uses_kl {
            kl_flat(&mu, &lv, ctx.prior_mu, ctx.prior_lv)
        } else {
            0.0
        };
        let mut epochs_run = 0;
        let mut bad_epochs = 0;
        let mut xb = Vec::with_capacity(bs * d);
        let mut xsqb = Vec::with_capacity(bs * d);
        let mut yb = Vec::with_capacity(bs);
        let mut losses = Vec::with_capacity(bs);
        let mut dloss_dg = Vec::with_capacity(bs);
        let mut dj = vec![0.0f64; bs];

        for epoch in 1..=o.epochs {
            shuffle_rng.shuffle(&mut order);
            for (bi, idx) in order.chunks(bs).enumerate() {
                let b = idx.len();
                xb.clear();
                xsqb.clear();
                yb.clear();
                for &i in idx {
                    xb.extend_from_slice(&xs[i * d..(i + 1) * d]);
                    xsqb.extend_from_slice(&xsq[i * d..(i + 1) * d]);
                    yb.push(data.y[i]);
                }
                // 1. forward with gradients.
                let netw = NetT::upload(&ctx.shape, &mu, Some(&var), &ad, true, train_lv);
                let eps = net::draw_eps(&ctx.shape, b, &mut eps_rng)
                    .into_iter()
                    .zip(&ctx.shape.layers)
                    .map(|(e, &(_, out, _))| net::upload(e, b, out, &plain))
                    .collect();
                let gt = netw.forward_sample(
                    net::upload(xb.clone(), b, d, &plain),
                    net::upload(xsqb.clone(), b, d, &plain),
                    eps,
                );
                let g = net::download_ref(&gt)?;
                // 2. losses and the objective on the CPU.
                losses.clear();
                dloss_dg.clear();
                for (&gi, &yi) in g.iter().zip(&yb) {
                    let (l, dl) = ctx.loss(gi, yi);
                    losses.push(l);
                    dloss_dg.push(dl);
                }
                let ref_losses = match &ref_net {
                    Some(rn) => {
                        let gr =
                            net::sample_batch(rn, &ctx.shape, xb.clone(), b, &mut ref_rng, &plain)?;
                        Some(
                            gr.iter()
                                .zip(&yb)
                                .map(|(&g, &y)| ctx.loss(g, y).0)
                                .collect::<Vec<_>>(),
                        )
                    }
                    None => None,
                };
                let ev = objective::evaluate(
                    objective,
                    &losses,
                    ref_losses.as_deref(),
                    kl,
                    Some(&mut dj[..b]),
                );
                if !ev.value.is_finite() {
                    return Err(FitError::NonFinite(format!(
                        "objective {} at epoch {epoch}, minibatch {}",
                        ev.value,
                        bi + 1
                    )));
                }
                // 3. backward of Σ c_i g_i.
                let coef: Vec<f32> = dj[..b]
                    .iter()
                    .zip(&dloss_dg)
                    .map(|(a, b)| (a * b) as f32)
                    .collect();
                let grads = (gt * net::upload(coef, b, 1, &plain)).backward();
                netw.gradients(
                    &ctx.shape,
                    &grads,
                    &mut g_mu,
                    train_lv.then_some(&mut g_var[..]),
                )?;
                drop(grads);
                // 4. full gradient (with the KL term), global-norm clip, Adam.
                let norm = full_gradient(
                    &ctx, &mu, &var, &mut g_mu, &mut g_var, ev.d_kl, uses_kl, train_lv,
                );
                if !norm.is_finite() {
                    return Err(FitError::NonFinite(format!(
                        "gradient norm at epoch {epoch}, minibatch {}",
                        bi + 1
                    )));
                }
                let scale = match o.grad_clip_norm {
                    Some(c) if norm > c => (c / (norm + 1e-6)) as f32,
                    _ => 1.0,
                };
                let new_kl = adam_step(
                    &ctx, &mut adam, o.lr, scale, &mut mu, &mut lv, &mut var, &g_mu, &g_var,
                    uses_kl, train_lv,
                );
                if uses_kl {
                    kl = new_kl;
                }
                let progress = Progress {
                    epoch,
                    batch: bi + 1,
                    batches,
                    loss: ev.value,
                };
                if control(&progress) == Control::Cancel {
                    self.adam = Some(adam);
                    return Err(FitError::Cancelled);
                }
            }
            epochs_run = epoch;
            if let (Some(es), Some(best)) = (o.early_stopping, best.as_mut()) {
                let v = holdout_value(&mu, &lv, &var, &mut eval_rng)?;
                if v < best.0 - es.min_delta {
                    *best = (v, mu.clone(), lv.clone(), epoch);
                    bad_epochs = 0;
                } else {
                    bad_epochs += 1;
                    if bad_epochs >= es.patience {
                        break;
                    }
                }
            }
        }
        self.adam = Some(adam);
        let mut best_epoch = epochs_run;
        if let Some((_, bmu, blv, be)) = best {
            if be != epochs_run {
                mu = bmu;
                lv = blv;
                var = net::variances(&lv);
            }
            best_epoch = be;
        }
        let final_losses = ctx.losses(o.backend, &mu, &var, &xs, data.y, &mut final_rng)?;
        let final_train_loss = final_losses.iter().sum::<f64>() / n as f64;
        Ok((
            Posterior {
                spec: spec.clone(),
                mu,
                log_var: lv,
                backend: o.backend,
            },
            TrainReport {
                epochs_run,
                best_epoch,
                final_train_loss,
                seconds: 0.0,
            },
        ))
    }
}

/// Lanes of the chunked loops below: independent accumulators (and SLP-vectorizable bodies),
/// so that the reductions do not form one serial chain of dependent additions.
const LANES: usize = 8;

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
    let dk = if uses_kl { d_kl as f32 } else { 0.0 };
    let half_dk = 0.5 * dk;
    let pmu = ctx.prior_mu;
    let pinv = &ctx.prior_inv_var32[..];
    let p = mu.len();
    let mut n2 = 0.0f64;
    let mut k = 0;
    while k < p {
        let e = (k + LANES).min(p);
        let mut acc = [0.0f32; LANES];
        for (a, j) in acc.iter_mut().zip(k..e) {
            let g = g_mu[j] + dk * (mu[j] - pmu[j]) * pinv[j];
            g_mu[j] = g;
            *a += g * g;
        }
        if train_lv {
            for (a, j) in acc.iter_mut().zip(k..e) {
                let g = g_var[j] * var[j] + half_dk * (var[j] * pinv[j] - 1.0);
                g_var[j] = g;
                *a += g * g;
            }
        }
        n2 += acc.iter().map(|&a| a as f64).sum::<f64>();
        k = e;
    }
    n2.sqrt()
}

/// One Adam step (PyTorch semantics: m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g²,
/// θ ← θ − (lr/(1−β₁ᵗ))·m/(√v/√(1−β₂ᵗ) + ε)) on the means and, if trained, the log-variances,
/// with gradient `scale·g`; refreshes σ² = e^{ln σ²} and returns the new surrogate KL
/// (computed in the same pass; 0 when `uses_kl` is false).
#[allow(clippy::too_many_arguments)]
fn adam_step(
    ctx: &Ctx,
    adam: &mut Adam,
    lr: f64,
    scale: f32,
    mu: &mut [f32],
    lv: &mut [f32],
    var: &mut [f32],
    g_mu: &[f32],
    g_var: &[f32],
    uses_kl: bool,
    train_lv: bool,
) -> f64 {
    let p = mu.len();
    let consts = |t: i32| {
        let bc1 = 1.0 - (BETA1 as f64).powi(t);
        let bc2 = 1.0 - (BETA2 as f64).powi(t);
        ((lr / bc1) as f32, (1.0 / bc2.sqrt()) as f32)
    };
    adam.t_mu += 1;
    let (step_mu, ib_mu) = consts(adam.t_mu);
    let (step_lv, ib_lv) = if train_lv {
        adam.t_lv += 1;
        consts(adam.t_lv)
    } else {
        (0.0, 0.0)
    };
    let (m_mu, m_lv) = adam.m.split_at_mut(p);
    let (v_mu, v_lv) = adam.v.split_at_mut(p);
    let (pmu, plv, pinv) = (ctx.prior_mu, ctx.prior_lv, &ctx.prior_inv_var32[..]);
    let mut kl = 0.0f64;
    let mut k = 0;
    while k < p {
        let e = (k + LANES).min(p);
        for j in k..e {
            let g = g_mu[j] * scale;
            let m = BETA1 * m_mu[j] + (1.0 - BETA1) * g;
            let v = BETA2 * v_mu[j] + (1.0 - BETA2) * g * g;
            m_mu[j] = m;
            v_mu[j] = v;
            mu[j] -= step_mu * m / (v.sqrt() * ib_mu + ADAM_EPS);
        }
        if train_lv {
            for j in k..e {
                let g = g_var[j] * scale;
                let m = BETA1 * m_lv[j] + (1.0 - BETA1) * g;
                let v = BETA2 * v_lv[j] + (1.0 - BETA2) * g * g;
                m_lv[j] = m;
                v_lv[j] = v;
                let l = lv[j] - step_lv * m / (v.sqrt() * ib_lv + ADAM_EPS);
                lv[j] = l;
                var[j] = net::variance(l);
            }
        }
        if uses_kl {
            // ½[(ln σ_π² − ln σ²) + σ²/σ_π² − 1 + (μ − μ_π)²/σ_π²], f32 terms, f64 sum.
            let mut acc = [0.0f32; LANES];
            for (a, j) in acc.iter_mut().zip(k..e) {
                let dm = mu[j] - pmu[j];
                *a += (plv[j] - lv[j]) + (var[j] * pinv[j] - 1.0) + dm * dm * pinv[j];
            }
            kl += acc.iter().map(|&a| a as f64).sum::<f64>();
        }
        k = e;
    }
    0.5 * kl
}

fn check_targets(y: &[f32], n: usize, name: &'static str) -> Result<(), FitError> {
    if y.len() != n {
        return Err(FitError::InvalidArgument {
            name,
            reason: format!("{} targets for {n} input rows", y.len()),
        });
    }
    if let Some(k) = y.iter().position(|v| !v.is_finite()) {
        return Err(FitError::InvalidArgument {
            name,
            reason: format!("target {k} is not finite"),
        });
    }
    Ok(())
}
