//! Training: the minibatch loop, Adam with global gradient-norm clipping, early stopping and
//! the progress/cancel protocol. The Adam state lives in the [`Trainer`] so that it persists
//! across stages (the paper's "one Adam state across stages").
//!
//! One step's J and gradient are [`super::step`]'s; clipping and Adam are applied here.
//!
//! Minibatches: the training indices are shuffled at the start of every epoch (Fisher–Yates
//! with the trainer's seeded generator) and cut into chunks of `batch_size`; the last partial
//! chunk is kept.

use std::time::Instant;

use burn::tensor::Device;

use super::adam::{Adam, Params};
use super::lrt::LrtStep;
use super::net::{self, NetShape};
use super::objective;
use super::posterior::{check_backend, kl_flat, rows};
use super::rng::Rng;
use super::step::{Ctx, StepPath, minibatch_gradient, surrogate_kl};
use super::{
    Control, FitError, Objective, Posterior, Progress, TrainData, TrainOptions, TrainReport,
};

/// RNG stream of a trainer.
pub(super) const STREAM_TRAIN: u64 = 0x7EA1;

/// Trains posteriors; holds the options, the Adam state (persisting across calls) and the
/// random generator (seeded once from `options.seed`; each call to [`Trainer::train`] splits
/// off fresh streams, so a sequence of calls is deterministic).
#[derive(Debug, Clone)]
pub struct Trainer {
    options: TrainOptions,
    final_loss_pass: bool,
    rng: Rng,
    adam: Option<Adam>,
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
        if let Some(c) = options.grad_clip_norm
            && !(c.is_finite() && c > 0.0)
        {
            return bad("options.grad_clip_norm", "must be finite and > 0");
        }
        if !(options.loss_clip.is_finite() && options.loss_clip > 0.0) {
            return bad("options.loss_clip", "must be finite and > 0");
        }
        if options.max_steps == Some(0) {
            return bad("options.max_steps", "must be ≥ 1 (or none)");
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
            final_loss_pass: true,
            adam: None,
        })
    }

    /// Chooses how [`TrainReport::final_train_loss`] is obtained: `true` (the default) = a
    /// forward-only pass over the training data with the returned posterior, one LRT draw per
    /// point (costs about a third of a training epoch); `false` = the mean minibatch loss of the
    /// returned epoch (free, but each point's loss is under the parameters of its own step; a
    /// pass is still made when the start, epoch 0, is returned).
    pub fn with_final_loss_pass(mut self, pass: bool) -> Trainer {
        self.final_loss_pass = pass;
        self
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
    /// over to the next call (it must then have the same number of parameters); after an error
    /// other than [`FitError::Cancelled`] it is reset.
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
            Some(a) if a.num_params() == p => a,
            Some(a) => {
                let had = a.num_params();
                self.adam = Some(a);
                return Err(FitError::Mismatch(format!(
                    "the trainer's Adam state has {had} parameters, the network {p}"
                )));
            }
            None => Adam::new(p),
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

    /// The epochs of one call: shuffle, a [`Stepper::epoch`] of minibatch steps, and under
    /// early stopping the holdout value after each epoch ([`Best`]); then the kept
    /// parameters and their training loss. The generators are split off `call_rng` in a
    /// fixed order (shuffle, ε, reference, holdout, final pass).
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
        adam: Adam,
        call_rng: &mut Rng,
    ) -> Result<(Posterior, TrainReport), FitError> {
        let spec = &start.spec;
        let n = data.y.len();
        let mut shuffle_rng = call_rng.split();
        let eps_rng = call_rng.split();
        let ref_rng = call_rng.split();
        let mut eval_rng = call_rng.split();
        let mut final_rng = call_rng.split();
        let setting = Setting::new(o, start, prior, reference, holdout, objective);
        let xs = net::standardize(spec, data.x);
        let mut stepper = Stepper::new(&setting, start, adam, eps_rng, ref_rng)?;
        let mut best = match o.early_stopping {
            Some(_) => Some(Best::new(
                setting.holdout_value(&stepper.params, &mut eval_rng)?,
                &stepper.params,
            )),
            None => None,
        };
        let mut order: Vec<usize> = (0..n).collect();
        let mut epochs_run = 0;
        // Mean minibatch loss of each epoch run (index 0: unused).
        let mut epoch_means = vec![f64::NAN];
        for epoch in 1..=o.epoch_limit(n) {
            shuffle_rng.shuffle(&mut order);
            let epoch_loss = match stepper.epoch(&setting, (&xs, data.y), &order, epoch, control) {
                Ok(loss) => loss,
                Err(e) => {
                    if matches!(e, FitError::Cancelled) {
                        self.adam = Some(stepper.adam);
                    }
                    return Err(e);
                }
            };
            epochs_run = epoch;
            epoch_means.push(epoch_loss / n as f64);
            if let (Some(es), Some(best)) = (o.early_stopping, best.as_mut()) {
                let value = setting.holdout_value(&stepper.params, &mut eval_rng)?;
                if best.stop_after(value, &stepper.params, epoch, es) {
                    break;
                }
            }
        }
        self.adam = Some(stepper.adam);
        let mut params = stepper.params;
        let mut best_epoch = epochs_run;
        if let Some(best) = best {
            if best.epoch != epochs_run {
                params = Params::new(best.mu, best.log_var);
            }
            best_epoch = best.epoch;
        }
        let final_train_loss = if self.final_loss_pass || best_epoch == 0 {
            let ctx = &setting.ctx;
            let l = ctx.losses(
                o.backend,
                &params.mu,
                &params.var,
                &xs,
                data.y,
                &mut final_rng,
            )?;
            l.iter().sum::<f64>() / n as f64
        } else {
            epoch_means[best_epoch]
        };
        Ok((
            Posterior {
                spec: spec.clone(),
                mu: params.mu,
                log_var: params.log_var,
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

/// The fixed inputs of one call's steps and holdout evaluations.
struct Setting<'a> {
    o: &'a TrainOptions,
    ctx: Ctx<'a>,
    objective: &'a Objective,
    prior: &'a Posterior,
    /// ρ_{t−1} and its variances (the split objectives).
    reference: Option<(&'a Posterior, Vec<f32>)>,
    /// Standardized holdout inputs and targets (early stopping).
    holdout: Option<(&'a [f32], &'a [f32])>,
    uses_kl: bool,
}

impl<'a> Setting<'a> {
    fn new(
        o: &'a TrainOptions,
        start: &Posterior,
        prior: &'a Posterior,
        reference: Option<&'a Posterior>,
        holdout: Option<(&'a [f32], &'a [f32])>,
        objective: &'a Objective,
    ) -> Self {
        let spec = &start.spec;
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
        Setting {
            o,
            ctx,
            objective,
            prior,
            reference: reference.map(|r| (r, net::variances(&r.log_var))),
            holdout,
            uses_kl: objective.uses_kl(),
        }
    }

    /// J on the holdout set of one forward-only draw of `params` (and of the reference).
    fn holdout_value(&self, params: &Params, rng: &mut Rng) -> Result<f64, FitError> {
        let (hx, hy) = self.holdout.expect("checked");
        let backend = self.o.backend;
        let l = self
            .ctx
            .losses(backend, &params.mu, &params.var, hx, hy, rng)?;
        let rl = match &self.reference {
            Some((r, rv)) => Some(self.ctx.losses(backend, &r.mu, rv, hx, hy, rng)?),
            None => None,
        };
        let kl = if self.uses_kl {
            let p = self.prior;
            kl_flat(&params.mu, &params.log_var, &p.mu, &p.log_var)
        } else {
            0.0
        };
        Ok(objective::evaluate(self.objective, &l, rl.as_deref(), kl, None).value)
    }
}

/// What the minibatch steps change: the parameters, the Adam state and the surrogate KL,
/// with the step's buffers, devices and generators (ε, the reference's draws).
struct Stepper<'s> {
    params: Params,
    adam: Adam,
    kl: f64,
    grads: (Vec<f32>, Vec<f32>),
    /// The minibatch: standardized inputs, their squares, targets.
    batch: (Vec<f32>, Vec<f32>, Vec<f32>),
    /// On burn-flex the hand-written step computes the same bits as burn's graph; another
    /// backend keeps the graph.
    lrt: Option<LrtStep>,
    ref_net: Option<net::Sampler<'s>>,
    devices: (Device, Device),
    eps_rng: Rng,
    ref_rng: Rng,
}

impl<'s> Stepper<'s> {
    fn new(
        s: &'s Setting<'_>,
        start: &Posterior,
        adam: Adam,
        eps_rng: Rng,
        ref_rng: Rng,
    ) -> Result<Self, FitError> {
        let (o, ctx) = (s.o, &s.ctx);
        let devices = (
            net::device(o.backend, true)?,
            net::device(o.backend, false)?,
        );
        let params = Params::new(start.mu.clone(), start.log_var.clone());
        let ref_net = match &s.reference {
            Some((r, rv)) => Some(net::Sampler::new(o.backend, &ctx.shape, &r.mu, rv)?),
            None => None,
        };
        let kl = if s.uses_kl {
            kl_flat(&params.mu, &params.log_var, ctx.prior_mu, ctx.prior_lv)
        } else {
            0.0
        };
        let (p, bs, d) = (start.num_params(), o.batch_size, ctx.shape.input_dim);
        Ok(Stepper {
            params,
            adam,
            kl,
            grads: (vec![0.0; p], vec![0.0; p]),
            batch: (
                Vec::with_capacity(bs * d),
                Vec::with_capacity(bs * d),
                Vec::with_capacity(bs),
            ),
            lrt: (o.backend == super::Backend::Flex).then(|| LrtStep::new(&ctx.shape)),
            ref_net,
            devices,
            eps_rng,
            ref_rng,
        })
    }

    /// One epoch over the minibatches of `order` (cut into `batch_size` pieces): a step
    /// each, clipped, then Adam; `control` after each. Returns Σ ℓ_i over the epoch.
    fn epoch(
        &mut self,
        s: &Setting,
        (xs, y): (&[f32], &[f32]),
        order: &[usize],
        epoch: usize,
        control: &mut dyn FnMut(&Progress) -> Control,
    ) -> Result<f64, FitError> {
        let o = s.o;
        let batches = order.len().div_ceil(o.batch_size);
        let mut epoch_loss = 0.0f64;
        for (bi, idx) in order.chunks(o.batch_size).enumerate() {
            self.gather(idx, xs, y, s.ctx.shape.input_dim);
            let step = self.step(s)?;
            epoch_loss += step.loss_sum;
            let (value, norm) = (step.value, step.norm);
            if !value.is_finite() || !norm.is_finite() {
                return Err(FitError::NonFinite(format!(
                    "objective {value}, gradient norm {norm} at epoch {epoch}, minibatch {}",
                    bi + 1
                )));
            }
            let scale = match o.grad_clip_norm {
                Some(c) if norm > c => (c / (norm + 1e-6)) as f32,
                _ => 1.0,
            };
            let (g_mu, g_var) = (&self.grads.0, &self.grads.1);
            let train_lv = o.train_log_var;
            self.adam
                .step(&mut self.params, (g_mu, g_var), scale, o.lr, train_lv);
            if s.uses_kl {
                self.kl = surrogate_kl(&s.ctx, &self.params);
            }
            let progress = Progress {
                epoch,
                batch: bi + 1,
                batches,
                loss: value,
            };
            if control(&progress) == Control::Cancel {
                return Err(FitError::Cancelled);
            }
        }
        Ok(epoch_loss)
    }

    /// The rows `idx` of `xs` (d columns each) and `y`, and the inputs' squares, into the
    /// minibatch buffers.
    fn gather(&mut self, idx: &[usize], xs: &[f32], y: &[f32], d: usize) {
        let (xb, xsqb, yb) = &mut self.batch;
        xb.clear();
        xsqb.clear();
        yb.clear();
        for &i in idx {
            xb.extend_from_slice(&xs[i * d..(i + 1) * d]);
            yb.push(y[i]);
        }
        xsqb.extend(xb.iter().map(|v| v * v));
    }

    /// J and its gradient (into `grads`) on the gathered minibatch.
    fn step(&mut self, s: &Setting) -> Result<super::step::Step, FitError> {
        let ctx = &s.ctx;
        let (xb, xsqb, yb) = (&self.batch.0, &self.batch.1, &self.batch.2);
        let b = yb.len();
        let (ref_net, ref_rng) = (&self.ref_net, &mut self.ref_rng);
        // The reference's losses (its own generator) are computed while the step's noise is
        // drawn and its forward pass runs.
        let ref_losses = || -> Result<Option<Vec<f64>>, FitError> {
            let Some(rn) = ref_net else {
                return Ok(None);
            };
            let gr = rn.draw(&ctx.shape, xb.clone(), ref_rng)?;
            Ok(Some(
                gr.iter().zip(yb).map(|(&g, &y)| ctx.loss(g, y).0).collect(),
            ))
        };
        let path = match self.lrt.as_mut() {
            Some(step) => StepPath::Lrt(step),
            None => StepPath::Burn(&self.devices.0, &self.devices.1),
        };
        let eps_rng = &mut self.eps_rng;
        let (g_mu, g_var) = (&mut self.grads.0, &mut self.grads.1);
        minibatch_gradient(
            ctx,
            s.objective,
            path,
            (&self.params.mu, &self.params.var),
            self.kl,
            (xb, xsqb, yb),
            || net::draw_eps(&ctx.shape, b, eps_rng, 0.5),
            ref_losses,
            (g_mu, g_var),
            s.uses_kl,
            s.o.train_log_var,
        )
    }
}

/// Early stopping's best holdout value so far, with its parameters and epoch (0: the start).
struct Best {
    value: f64,
    mu: Vec<f32>,
    log_var: Vec<f32>,
    epoch: usize,
    /// Epochs since the last improvement.
    bad_epochs: usize,
}

impl Best {
    fn new(value: f64, params: &Params) -> Self {
        Best {
            value,
            mu: params.mu.clone(),
            log_var: params.log_var.clone(),
            epoch: 0,
            bad_epochs: 0,
        }
    }

    /// Takes epoch `epoch`'s holdout `value`: kept when it improves on the best by more than
    /// `min_delta`; returns whether `patience` epochs in a row have not.
    fn stop_after(
        &mut self,
        value: f64,
        params: &Params,
        epoch: usize,
        es: super::EarlyStopping,
    ) -> bool {
        if value < self.value - es.min_delta {
            *self = Best {
                epoch,
                ..Best::new(value, params)
            };
            return false;
        }
        self.bad_epochs += 1;
        self.bad_epochs >= es.patience
    }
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
