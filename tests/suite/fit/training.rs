//! Tests for `fit`'s trainer: loss decreasing under each objective, the step limit, the
//! variance shortcut, both backends, cancellation, early stopping, the Adam state across
//! stages and named argument errors.

use super::*;
use riskcert::fit::{EarlyStopping, TrainReport};

fn gibbs_fit(backend: Backend) -> (f64, TrainReport, f64, f64) {
    let spec = NetworkSpec::plain(2, vec![16]);
    let (x, y) = synthetic(512, 2, 3);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -9.0, 1, backend).unwrap();
    let opts = TrainOptions {
        train_log_var: false,
        ..small_options(30, 2, backend)
    };
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: None,
    };
    let before = mean_loss(&prior, &x, &y, 1, 100.0);
    let mse = |p: &Posterior| {
        let f = p.predict_mean(&x).unwrap();
        f.iter()
            .zip(&y)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            / y.len() as f64
    };
    let mse_before = mse(&prior);
    let mut tr = Trainer::new(opts).unwrap();
    let (post, rep) = tr
        .train(&prior, &prior, None, &data, &Objective::Gibbs, &mut never)
        .unwrap();
    // Frozen log-variances stay at their start value.
    assert!(post.parameters().layers.iter().all(|l| {
        l.weight_log_var
            .iter()
            .chain(&l.bias_log_var)
            .all(|&v| v == -9.0)
    }));
    (before, rep, mse_before, mse(&post))
}

/// Training decreases the Gibbs loss on y = 3·x0 − x1 + noise: the mean clipped loss of the
/// trained posterior is far below the start's, and so is the mean predictor's squared error.
#[test]
fn gibbs_training_decreases_loss() {
    let (before, rep, mse_before, mse_after) = gibbs_fit(Backend::Flex);
    assert_eq!(rep.epochs_run, 30);
    assert_eq!(rep.best_epoch, 30);
    assert!(
        rep.final_train_loss < 0.2 * before,
        "{} vs {before}",
        rep.final_train_loss
    );
    assert!(
        mse_after < 0.2 * mse_before && mse_after < 0.5,
        "{mse_after} vs {mse_before}"
    );
}

/// `max_steps` = S cuts a fit of n points in batches of b to min(epochs, max(1, ⌈S/B⌉))
/// epochs, B = ⌈n/b⌉, whatever the data: 500 points in batches of 32 are 16 steps an epoch,
/// so S = 40 runs 3 epochs (48 steps, counted by the progress callback), S = 1 one epoch and
/// S = 10⁹ the 7 asked for; the same limit on other targets runs the same epochs; S = 0 is
/// refused by name.
#[test]
fn max_steps_cuts_the_epochs_from_n_alone() {
    let spec = NetworkSpec::plain(2, vec![8]);
    let (x, y) = synthetic(500, 2, 4);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -9.0, 1, Backend::Flex).unwrap();
    let run = |max_steps: Option<usize>, y: &[f32]| {
        let opts = TrainOptions {
            max_steps,
            ..small_options(7, 2, Backend::Flex)
        };
        assert_eq!(
            opts.epoch_limit(500),
            match max_steps {
                Some(40) => 3,
                Some(1) => 1,
                _ => 7,
            }
        );
        let data = TrainData {
            x: &x,
            y,
            holdout: None,
        };
        let mut steps = 0usize;
        let (_, rep) = Trainer::new(opts)
            .unwrap()
            .train(&prior, &prior, None, &data, &Objective::Gibbs, &mut |_| {
                steps += 1;
                Control::Continue
            })
            .unwrap();
        (rep.epochs_run, steps)
    };
    assert_eq!(run(Some(40), &y), (3, 48));
    assert_eq!(run(Some(1), &y), (1, 16));
    assert_eq!(run(Some(1_000_000_000), &y), (7, 112));
    assert_eq!(run(None, &y), (7, 112));
    let shifted: Vec<f32> = y.iter().map(|v| v * 5.0 + 3.0).collect();
    assert_eq!(run(Some(40), &shifted), (3, 48));
    match Trainer::new(TrainOptions {
        max_steps: Some(0),
        ..TrainOptions::default()
    }) {
        Err(FitError::InvalidArgument { name, .. }) => assert_eq!(name, "options.max_steps"),
        other => panic!("max_steps 0 accepted: {:?}", other.map(|_| ())),
    }
}

/// A layer whose weight variances are all one value takes the row-sum shortcut
/// σ² Σ_i h_i² for h² σ_W²; nudging one weight's log-variance per layer by 10⁻⁶ (enough to
/// take the matrix product, far too little to move a draw beyond rounding) gives the same draws from the same seed up to rounding: the shortcut computes the same function.
#[test]
fn uniform_variance_shortcut_matches_the_matrix_product() {
    let spec = NetworkSpec::plain(5, vec![32, 16]);
    let p = Posterior::init(&spec, MeanInit::KaimingUniform, -2.0, 3, Backend::Flex).unwrap();
    let mut params = p.parameters();
    for l in &mut params.layers {
        l.weight_log_var[0] += 1e-6;
    }
    let q = Posterior::from_parameters(&params, Backend::Flex).unwrap();
    let (x, _) = synthetic(300, 5, 9);
    let a = p.sample_outputs(&x, 4, 11).unwrap();
    let b = q.sample_outputs(&x, 4, 11).unwrap();
    assert_eq!(a.len(), 1200);
    let scale = a.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
    let worst = a
        .iter()
        .zip(&b)
        .map(|(u, v)| (u - v).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= 1e-4 * scale,
        "largest difference {worst} at scale {scale}"
    );
    // The draws are not all equal to the mean: the variance path is exercised.
    let mean = p.predict_mean(&x).unwrap();
    let spread = a
        .iter()
        .zip(mean.iter().cycle())
        .map(|(u, m)| (u - m).abs())
        .fold(0.0f32, f32::max);
    assert!(spread > 100.0 * worst.max(1e-6), "spread {spread}");
}

/// The ndarray backend produces a working fit too (the Gibbs loss decreases).
#[cfg(feature = "ndarray")]
#[test]
fn ndarray_backend_fits() {
    let (before, rep, mse_before, mse_after) = gibbs_fit(Backend::NdArray);
    assert!(
        rep.final_train_loss < 0.2 * before,
        "{} vs {before}",
        rep.final_train_loss
    );
    assert!(mse_after < 0.2 * mse_before, "{mse_after} vs {mse_before}");
}

/// Without the `ndarray` feature, asking for that backend is an error, not a panic.
#[cfg(not(feature = "ndarray"))]
#[test]
fn ndarray_backend_absent_is_an_error() {
    let spec = NetworkSpec::plain(2, vec![4]);
    assert_eq!(
        Posterior::init(&spec, MeanInit::Zero, -3.0, 0, Backend::NdArray).unwrap_err(),
        FitError::BackendUnavailable("ndarray")
    );
}

/// The bound-shaped objectives run and reduce their own value (C = 10, n = 8192): J(ρ) computed independently
/// (mean loss over many LRT draws, the closed-form KL, the McAllester / kl⁻¹⁺ formulas) is
/// lower after training from the prior than at the prior (KL = 0 there).
#[test]
fn mcallester_and_kl_inverse_reduce_the_objective() {
    let spec = NetworkSpec::plain(2, vec![16]);
    let (x, y) = synthetic(512, 2, 9);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 3, Backend::Flex).unwrap();
    let (n, delta) = (8192usize, 0.025);
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: None,
    };
    let value = |obj: &Objective, p: &Posterior| {
        let l = mean_loss(p, &x, &y, 20, 10.0);
        let kl = p.kl(&prior).unwrap();
        let c = (2.0 * (n as f64).sqrt() / delta).ln();
        match obj {
            Objective::McAllester { .. } => l + ((kl + c) / (2.0 * n as f64)).sqrt(),
            _ => kl_inv_upper(l, (kl + c) / n as f64),
        }
    };
    for obj in [
        Objective::McAllester { n_bound: n, delta },
        Objective::KlInverse { n_bound: n, delta },
    ] {
        let mut tr = Trainer::new(TrainOptions {
            loss_clip: 10.0,
            ..small_options(20, 4, Backend::Flex)
        })
        .unwrap();
        let (post, rep) = tr
            .train(&prior, &prior, None, &data, &obj, &mut never)
            .unwrap();
        let (j0, j1) = (value(&obj, &prior), value(&obj, &post));
        assert!(j1 < 0.7 * j0, "{obj:?}: J {j0} → {j1}");
        assert!(post.kl(&prior).unwrap() > 0.0);
        assert!(rep.final_train_loss.is_finite());
    }
}

/// The split-kl objectives (excess loss against a reference ρ_{t−1}) run, need the reference,
/// and lower the excess loss of the trained posterior below that of the reference.
#[test]
fn split_kl_objectives_train_against_a_reference() {
    let spec = NetworkSpec::plain(2, vec![16]);
    let (x, y) = synthetic(512, 2, 21);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 5, Backend::Flex).unwrap();
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: None,
    };
    let gamma = 0.5;
    for obj in [
        Objective::SplitKlPinsker {
            gamma,
            n_bound: 8192,
            delta: 0.025,
        },
        Objective::SplitKlInverse {
            gamma,
            n_bound: 8192,
            delta: 0.025,
        },
    ] {
        let mut tr = Trainer::new(TrainOptions {
            loss_clip: 10.0,
            ..small_options(10, 6, Backend::Flex)
        })
        .unwrap();
        let err = tr
            .train(&prior, &prior, None, &data, &obj, &mut never)
            .unwrap_err();
        assert!(
            matches!(
                err,
                FitError::InvalidArgument {
                    name: "reference",
                    ..
                }
            ),
            "{err:?}"
        );
        let (post, _) = tr
            .train(&prior, &prior, Some(&prior), &data, &obj, &mut never)
            .unwrap();
        let (l_ref, l_post) = (
            mean_loss(&prior, &x, &y, 10, 10.0),
            mean_loss(&post, &x, &y, 10, 10.0),
        );
        assert!(
            l_post - gamma * l_ref < (1.0 - gamma) * l_ref * 0.5,
            "{obj:?}: {l_post} vs {l_ref}"
        );
    }
}

/// A control that answers Cancel at minibatch 3 ends training with `FitError::Cancelled`
/// after exactly 3 minibatches.
#[test]
fn cancel_at_batch_three() {
    let spec = NetworkSpec::plain(2, vec![8]);
    let (x, y) = synthetic(320, 2, 1);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 0, Backend::Flex).unwrap();
    let mut tr = Trainer::new(small_options(5, 0, Backend::Flex)).unwrap();
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: None,
    };
    let mut seen = Vec::new();
    let mut control = |p: &riskcert::fit::Progress| {
        seen.push((p.epoch, p.batch, p.batches));
        if p.batch == 3 {
            Control::Cancel
        } else {
            Control::Continue
        }
    };
    let err = tr
        .train(&prior, &prior, None, &data, &Objective::Gibbs, &mut control)
        .unwrap_err();
    assert_eq!(err, FitError::Cancelled);
    assert_eq!(seen, vec![(1, 1, 10), (1, 2, 10), (1, 3, 10)]);
}

/// Early stopping keeps the best holdout epoch, the start counting as epoch 0: with an
/// improvement threshold no epoch can meet, training stops after `patience` epochs and
/// returns the start unchanged.
#[test]
fn early_stopping_returns_the_best_epoch() {
    let spec = NetworkSpec::plain(2, vec![8]);
    let (x, y) = synthetic(256, 2, 2);
    let (hx, hy) = synthetic(128, 2, 3);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 0, Backend::Flex).unwrap();
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: Some((&hx, &hy)),
    };
    let stop = |min_delta| TrainOptions {
        early_stopping: Some(EarlyStopping {
            patience: 2,
            min_delta,
        }),
        ..small_options(40, 1, Backend::Flex)
    };
    let mut tr = Trainer::new(stop(10.0)).unwrap();
    let (post, rep) = tr
        .train(&prior, &prior, None, &data, &Objective::Gibbs, &mut never)
        .unwrap();
    assert_eq!((rep.epochs_run, rep.best_epoch), (2, 0));
    assert_eq!(bits(&post), bits(&prior));
    // With min_delta 0 training improves the holdout loss and keeps a later epoch.
    let mut tr = Trainer::new(stop(0.0)).unwrap();
    let (post, rep) = tr
        .train(&prior, &prior, None, &data, &Objective::Gibbs, &mut never)
        .unwrap();
    assert!(rep.best_epoch > 0 && rep.best_epoch <= rep.epochs_run);
    assert!(mean_loss(&post, &hx, &hy, 5, 100.0) < mean_loss(&prior, &hx, &hy, 5, 100.0));
    // Early stopping without a holdout is refused.
    let no_holdout = TrainData {
        holdout: None,
        ..data
    };
    let err = Trainer::new(stop(0.0))
        .unwrap()
        .train(
            &prior,
            &prior,
            None,
            &no_holdout,
            &Objective::Gibbs,
            &mut never,
        )
        .unwrap_err();
    assert!(
        matches!(
            err,
            FitError::InvalidArgument {
                name: "data.holdout",
                ..
            }
        ),
        "{err:?}"
    );
}

/// The Adam state persists across calls (one state across stages) and must match the network.
#[test]
fn adam_state_persists_across_stages() {
    let (x, y) = synthetic(64, 2, 4);
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: None,
    };
    let small = Posterior::init(
        &NetworkSpec::plain(2, vec![4]),
        MeanInit::KaimingUniform,
        -4.6,
        0,
        Backend::Flex,
    )
    .unwrap();
    let big = Posterior::init(
        &NetworkSpec::plain(2, vec![5]),
        MeanInit::KaimingUniform,
        -4.6,
        0,
        Backend::Flex,
    )
    .unwrap();
    let mut tr = Trainer::new(small_options(1, 0, Backend::Flex)).unwrap();
    let (s1, _) = tr
        .train(&small, &small, None, &data, &Objective::Gibbs, &mut never)
        .unwrap();
    // Continuing with the same trainer differs from a fresh trainer started at s1.
    let (cont, _) = tr
        .clone()
        .train(&s1, &small, None, &data, &Objective::Gibbs, &mut never)
        .unwrap();
    let mut fresh = tr.clone();
    fresh.reset_optimizer();
    let (restart, _) = fresh
        .train(&s1, &small, None, &data, &Objective::Gibbs, &mut never)
        .unwrap();
    assert_ne!(bits(&cont), bits(&restart));
    let err = tr
        .train(&big, &big, None, &data, &Objective::Gibbs, &mut never)
        .unwrap_err();
    assert!(matches!(err, FitError::Mismatch(_)), "{err:?}");
}

/// Bad arguments are errors naming the argument, never panics: dimension mismatches, empty
/// data, non-finite values, zero batch size, bad constants, mismatched specs.
#[test]
fn bad_arguments_are_named_errors() {
    let spec = NetworkSpec::plain(3, vec![4]);
    let p = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 0, Backend::Flex).unwrap();
    let name = |e: FitError| match e {
        FitError::InvalidArgument { name, .. } => name,
        other => panic!("expected InvalidArgument, got {other:?}"),
    };
    assert_eq!(name(p.predict_mean(&[1.0, 2.0]).unwrap_err()), "x");
    assert_eq!(
        name(p.sample_outputs(&[1.0, f32::NAN, 0.0], 2, 0).unwrap_err()),
        "x"
    );
    assert_eq!(p.predict_mean(&[]).unwrap(), Vec::<f32>::new());
    assert_eq!(
        name(
            Trainer::new(TrainOptions {
                batch_size: 0,
                ..TrainOptions::default()
            })
            .unwrap_err()
        ),
        "options.batch_size"
    );
    assert_eq!(
        name(
            Trainer::new(TrainOptions {
                lr: -1.0,
                ..TrainOptions::default()
            })
            .unwrap_err()
        ),
        "options.lr"
    );
    assert_eq!(
        name(
            Trainer::new(TrainOptions {
                loss_clip: 0.0,
                ..TrainOptions::default()
            })
            .unwrap_err()
        ),
        "options.loss_clip"
    );
    assert_eq!(
        name(Posterior::init(&spec, MeanInit::Zero, f64::NAN, 0, Backend::Flex).unwrap_err()),
        "log_var"
    );
    assert_eq!(
        name(
            Posterior::init(
                &NetworkSpec::plain(0, vec![]),
                MeanInit::Zero,
                0.0,
                0,
                Backend::Flex
            )
            .unwrap_err()
        ),
        "spec.input_dim"
    );
    let mut bad = spec.clone();
    bad.input_scale[1] = 0.0;
    assert_eq!(
        name(Posterior::init(&bad, MeanInit::Zero, 0.0, 0, Backend::Flex).unwrap_err()),
        "spec.input_scale"
    );
    let mut tr = Trainer::new(TrainOptions::default()).unwrap();
    let mut go = |x: &[f32], y: &[f32], obj: Objective| {
        tr.train(
            &p,
            &p,
            None,
            &TrainData {
                x,
                y,
                holdout: None,
            },
            &obj,
            &mut never,
        )
        .unwrap_err()
    };
    assert_eq!(name(go(&[1.0; 4], &[1.0], Objective::Gibbs)), "data.x");
    assert_eq!(name(go(&[], &[], Objective::Gibbs)), "data.x");
    assert_eq!(name(go(&[1.0; 6], &[1.0], Objective::Gibbs)), "data.y");
    assert_eq!(
        name(go(&[1.0; 3], &[f32::INFINITY], Objective::Gibbs)),
        "data.y"
    );
    assert_eq!(
        name(go(
            &[1.0; 3],
            &[1.0],
            Objective::McAllester {
                n_bound: 0,
                delta: 0.1
            }
        )),
        "objective.n_bound"
    );
    assert_eq!(
        name(go(
            &[1.0; 3],
            &[1.0],
            Objective::KlInverse {
                n_bound: 5,
                delta: 1.5
            }
        )),
        "objective.delta"
    );
    assert_eq!(
        name(go(
            &[1.0; 3],
            &[1.0],
            Objective::SplitKlInverse {
                gamma: 0.0,
                n_bound: 5,
                delta: 0.1
            }
        )),
        "objective.gamma"
    );
    let q = Posterior::init(
        &NetworkSpec::plain(3, vec![5]),
        MeanInit::Zero,
        -4.6,
        0,
        Backend::Flex,
    )
    .unwrap();
    let err = Trainer::new(TrainOptions::default())
        .unwrap()
        .train(
            &p,
            &q,
            None,
            &TrainData {
                x: &[1.0; 3],
                y: &[1.0],
                holdout: None,
            },
            &Objective::Gibbs,
            &mut never,
        )
        .unwrap_err();
    assert!(matches!(err, FitError::Mismatch(_)), "{err:?}");
}
