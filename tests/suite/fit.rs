//! Tests for `fit`: the Bayesian value network (KL, parameter count, determinism, training,
//! cancellation, sampling, memory, argument checks), plus an ignored throughput benchmark.

use std::time::Instant;

use riskcert::fit::{
    Backend, Control, EarlyStopping, FitError, MeanInit, NetworkSpec, Objective, Posterior,
    PosteriorParams, TrainData, TrainOptions, TrainReport, Trainer, clipped_squared_loss,
};

/// A deterministic synthetic regression: x ~ U(−1,1)^d, y = 3·x0 − x1 + 0.1·U(−1,1).
fn synthetic(n: usize, d: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut u = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let mut x = Vec::with_capacity(n * d);
    let mut y = Vec::with_capacity(n);
    for _ in 0..n {
        let row: Vec<f32> = (0..d).map(|_| u()).collect();
        y.push(3.0 * row[0] - row[1] + 0.1 * u());
        x.extend(row);
    }
    (x, y)
}

/// Options for the small tests: lr 0.01, batch 32, C = 100, no clipping of the gradient.
fn small_options(epochs: usize, seed: u64, backend: Backend) -> TrainOptions {
    TrainOptions {
        lr: 0.01,
        batch_size: 32,
        epochs,
        max_steps: None,
        grad_clip_norm: Some(10.0),
        loss_clip: 100.0,
        seed,
        train_log_var: true,
        early_stopping: None,
        backend,
    }
}

fn never(_: &riskcert::fit::Progress) -> Control {
    Control::Continue
}

/// The bits of every mean and log-variance, in order.
fn bits(p: &Posterior) -> Vec<u32> {
    let params = p.parameters();
    let mut out = Vec::new();
    for l in &params.layers {
        for v in l
            .weight_mean
            .iter()
            .chain(&l.bias_mean)
            .chain(&l.weight_log_var)
            .chain(&l.bias_log_var)
        {
            out.push(v.to_bits());
        }
    }
    out
}

/// Mean loss of `p` on (x, y) averaged over `draws` LRT draws.
fn mean_loss(p: &Posterior, x: &[f32], y: &[f32], draws: usize, clip: f64) -> f64 {
    let out = p.sample_outputs(x, draws, 12345).unwrap();
    let n = y.len();
    out.iter()
        .enumerate()
        .map(|(k, &o)| clipped_squared_loss(o, y[k % n], clip))
        .sum::<f64>()
        / out.len() as f64
}

/// kl(q‖p) and its upper inverse by bisection (test-side, independent of the crate).
fn kl_inv_upper(q: f64, eps: f64) -> f64 {
    let kl = |p: f64| {
        let a = if q > 0.0 { q * (q / p).ln() } else { 0.0 };
        let b = if q < 1.0 {
            (1.0 - q) * ((1.0 - q) / (1.0 - p)).ln()
        } else {
            0.0
        };
        a + b
    };
    let (mut lo, mut hi) = (q, 1.0 - 1e-15);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if kl(mid) > eps { hi = mid } else { lo = mid }
    }
    lo
}

/// KL(ρ‖π) between diagonal Gaussians is the hand-computed sum over every printed weight and
/// bias of ½[ln σ_π² − ln σ_ρ² + (σ_ρ² + (μ_π − μ_ρ)²)/σ_π² − 1]; KL(ρ‖ρ) = 0; KL ≥ 0 both
/// ways; networks with different specs are refused.
#[test]
fn kl_matches_hand_computation() {
    let spec = NetworkSpec::plain(2, vec![3]);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -2.0, 1, Backend::Flex).unwrap();
    let mut rho = Posterior::init(&spec, MeanInit::KaimingUniform, -3.0, 2, Backend::Flex).unwrap();
    // Give ρ non-uniform variances, through the serialization path.
    let mut params = rho.parameters();
    for (k, v) in params.layers[0].weight_log_var.iter_mut().enumerate() {
        *v = -3.0 + 0.25 * k as f32;
    }
    params.layers[1].bias_log_var[0] = -0.5;
    rho = Posterior::from_parameters(&params, Backend::Flex).unwrap();
    let (pr, po) = (prior.parameters(), rho.parameters());
    let mut hand = 0.0f64;
    let mut count = 0;
    for (lp, lr) in pr.layers.iter().zip(&po.layers) {
        let pairs = [
            (
                &lp.weight_mean,
                &lp.weight_log_var,
                &lr.weight_mean,
                &lr.weight_log_var,
            ),
            (
                &lp.bias_mean,
                &lp.bias_log_var,
                &lr.bias_mean,
                &lr.bias_log_var,
            ),
        ];
        for (pm, plv, rm, rlv) in pairs {
            for k in 0..pm.len() {
                let (sp, sr) = ((plv[k] as f64).exp(), (rlv[k] as f64).exp());
                let dm = pm[k] as f64 - rm[k] as f64;
                hand += 0.5 * (sp.ln() - sr.ln() + (sr + dm * dm) / sp - 1.0);
                count += 1;
            }
        }
    }
    assert_eq!(count, 2 * 3 + 3 + 3 + 1);
    let kl = rho.kl(&prior).unwrap();
    assert!(
        (kl - hand).abs() <= 1e-12 * hand.abs(),
        "kl {kl} vs hand {hand}"
    );
    assert_eq!(rho.kl(&rho).unwrap(), 0.0);
    assert_eq!(prior.kl(&prior).unwrap(), 0.0);
    assert!(kl > 0.0 && prior.kl(&rho).unwrap() > 0.0);
    let other = Posterior::init(
        &NetworkSpec::plain(2, vec![4]),
        MeanInit::Zero,
        -2.0,
        1,
        Backend::Flex,
    )
    .unwrap();
    assert!(matches!(rho.kl(&other), Err(FitError::Mismatch(_))));
}

/// A small KL (≈ 0.5) spread over ~70k parameters survives: it is summed in f64 from the
/// stored values, so KL(ρ‖π) of a tiny uniform shift of every mean equals the closed form
/// ½·P·δ²/σ² to 1e-9 relative.
#[test]
fn kl_is_precise_over_many_parameters() {
    let spec = NetworkSpec::plain(27, vec![256, 256]);
    let prior = Posterior::init(&spec, MeanInit::Zero, -4.6, 0, Backend::Flex).unwrap();
    let p = prior.num_params();
    let mut params = prior.parameters();
    let delta = 0.0004f32;
    for l in &mut params.layers {
        l.weight_mean.iter_mut().for_each(|v| *v = delta);
        l.bias_mean.iter_mut().for_each(|v| *v = delta);
    }
    let rho = Posterior::from_parameters(&params, Backend::Flex).unwrap();
    let want = 0.5 * p as f64 * (delta as f64).powi(2) / (-4.6f32 as f64).exp();
    let got = rho.kl(&prior).unwrap();
    assert!(want > 0.1 && want < 2.0, "want {want}");
    assert!((got - want).abs() <= 1e-9 * want, "{got} vs {want}");
}

/// Every parameter, weights and biases of every layer, is Gaussian with its own variance: the
/// count of Gaussian parameters is Σ_layers (fan_in·fan_out + fan_out), `parameters()` has a
/// mean and a log-variance for each, and the biases' variances act in the forward pass
/// (a linear net on x = 0 outputs σ_b·ε, on x = 1 outputs √(σ_W² + σ_b²)·ε).
#[test]
fn every_parameter_has_a_variance() {
    let spec = NetworkSpec::plain(5, vec![7, 3]);
    let post = Posterior::init(&spec, MeanInit::KaimingUniform, -3.0, 4, Backend::Flex).unwrap();
    let want = (5 * 7 + 7) + (7 * 3 + 3) + (3 + 1);
    assert_eq!(post.num_params(), want);
    assert_eq!(spec.num_params(), want);
    let params = post.parameters();
    assert_eq!(params.layers.len(), 3);
    let mut seen = 0;
    for (l, &(i, o)) in params.layers.iter().zip(&[(5, 7), (7, 3), (3, 1)]) {
        assert_eq!((l.fan_in, l.fan_out), (i, o));
        assert_eq!(l.weight_mean.len(), i * o);
        assert_eq!(l.weight_log_var.len(), i * o);
        assert_eq!(l.bias_mean.len(), o);
        assert_eq!(l.bias_log_var.len(), o);
        assert!(
            l.weight_log_var
                .iter()
                .chain(&l.bias_log_var)
                .all(|&v| v == -3.0)
        );
        seen += l.weight_mean.len() + l.bias_mean.len();
    }
    assert_eq!(seen, want);

    // Linear net d = 1: out = μ_W x + μ_b + √(x² σ_W² + σ_b²) ε with zero means.
    let lin = NetworkSpec::plain(1, vec![]);
    let mut p = Posterior::init(&lin, MeanInit::Zero, 0.0, 0, Backend::Flex)
        .unwrap()
        .parameters();
    p.layers[0].weight_log_var[0] = (0.3f32).ln();
    p.layers[0].bias_log_var[0] = (0.2f32).ln();
    let lin = Posterior::from_parameters(&p, Backend::Flex).unwrap();
    for (x, var) in [(0.0f32, 0.2f64), (1.0, 0.5), (2.0, 1.4)] {
        let out = lin.sample_outputs(&[x], 40_000, 3).unwrap();
        let m = out.iter().map(|&v| v as f64).sum::<f64>() / out.len() as f64;
        let v = out.iter().map(|&o| (o as f64 - m).powi(2)).sum::<f64>() / out.len() as f64;
        assert!(m.abs() < 0.02, "x={x}: mean {m}");
        assert!((v / var - 1.0).abs() < 0.03, "x={x}: variance {v} vs {var}");
    }
}

/// The noise is standard normal: 400k LRT draws of a linear net's output at x = 0 (= σ_b·ε,
/// σ_b = 1) have mean ≈ 0, variance ≈ 1, kurtosis ≈ 3 and fill the 20 equiprobable bins of
/// N(0,1) as a χ² test with 19 degrees of freedom accepts (statistic < 43.8, p = 0.001).
#[test]
fn noise_is_standard_normal() {
    let lin = NetworkSpec::plain(1, vec![]);
    let post = Posterior::init(&lin, MeanInit::Zero, 0.0, 0, Backend::Flex).unwrap();
    let n = 400_000;
    let z = post.sample_outputs(&[0.0], n, 11).unwrap();
    let m = z.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let v = z.iter().map(|&o| (o as f64 - m).powi(2)).sum::<f64>() / n as f64;
    let k = z.iter().map(|&o| (o as f64 - m).powi(4)).sum::<f64>() / n as f64 / (v * v);
    assert!(m.abs() < 0.006, "mean {m}");
    assert!((v - 1.0).abs() < 0.008, "variance {v}");
    assert!((k - 3.0).abs() < 0.05, "kurtosis {k}");
    // Quantiles of N(0,1) at 0.05, 0.10, …, 0.95.
    let q = [
        -1.644854, -1.281552, -1.036433, -0.841621, -0.674490, -0.524401, -0.385320, -0.253347,
        -0.125661, 0.0, 0.125661, 0.253347, 0.385320, 0.524401, 0.674490, 0.841621, 1.036433,
        1.281552, 1.644854,
    ];
    let mut counts = [0usize; 20];
    for &v in &z {
        counts[q.iter().filter(|&&c| (v as f64) > c).count()] += 1;
    }
    let e = n as f64 / 20.0;
    let chi2: f64 = counts.iter().map(|&c| (c as f64 - e).powi(2) / e).sum();
    assert!(chi2 < 43.8, "chi2 {chi2}, counts {counts:?}");
    // Tails beyond the ziggurat's base strip (|z| > 3.654) appear at the normal rate 2.58e-4.
    let tail = z.iter().filter(|v| v.abs() > 3.654_152_9).count() as f64 / n as f64;
    assert!((tail / 2.58e-4 - 1.0).abs() < 0.25, "tail rate {tail}");
}

fn fit_once(seed: u64) -> (Posterior, Vec<f32>) {
    let spec = NetworkSpec::plain(4, vec![8]);
    let (x, y) = synthetic(200, 4, 5);
    let prior =
        Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, seed, Backend::Flex).unwrap();
    let mut tr = Trainer::new(small_options(2, seed, Backend::Flex)).unwrap();
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: None,
    };
    let obj = Objective::McAllester {
        n_bound: 200,
        delta: 0.025,
    };
    let (post, _) = tr
        .train(&prior, &prior, None, &data, &obj, &mut never)
        .unwrap();
    let out = post.sample_outputs(&x[..40], 3, seed).unwrap();
    (post, out)
}

/// One seed and one input give bit-identical parameters and samples: two fits with the same
/// seed agree bit for bit, a different seed differs, and fits run in parallel threads give the
/// same bits as sequential ones (no global RNG, no thread-count dependence).
#[test]
fn fits_are_deterministic_across_threads() {
    let (a, sa) = fit_once(7);
    let (b, sb) = fit_once(7);
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(
        sa.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        sb.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    let (c, sc) = fit_once(8);
    assert_ne!(bits(&a), bits(&c));
    assert_ne!(sa, sc);
    let handles: Vec<_> = [7u64, 8, 7, 8]
        .into_iter()
        .map(|s| std::thread::spawn(move || fit_once(s)))
        .collect();
    let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    for (k, (p, s)) in results.iter().enumerate() {
        let (want_p, want_s) = if k % 2 == 0 { (&a, &sa) } else { (&c, &sc) };
        assert_eq!(&bits(p), &bits(want_p), "thread {k}");
        assert_eq!(s, want_s, "thread {k}");
    }
    // Sampling alone is deterministic too, and a different seed gives different draws.
    let x = [0.1f32, 0.2, 0.3, 0.4];
    assert_eq!(
        a.sample_outputs(&x, 5, 1).unwrap(),
        a.sample_outputs(&x, 5, 1).unwrap()
    );
    assert_ne!(
        a.sample_outputs(&x, 5, 1).unwrap(),
        a.sample_outputs(&x, 5, 2).unwrap()
    );
}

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

/// `sample_outputs` with m draws returns m × n values (row d = draw d); for a small variance
/// the mean over draws approaches `predict_mean`; the output map is applied; and the
/// parameters round-trip through `PosteriorParams` and JSON.
#[test]
fn sampling_shape_mean_and_round_trip() {
    let mut spec = NetworkSpec::plain(3, vec![8, 8]);
    spec.input_shift = vec![0.5, -0.5, 0.0];
    spec.input_scale = vec![2.0, 1.0, 0.5];
    spec.output_shift = 10.0;
    spec.output_scale = 3.0;
    let p = Posterior::init(&spec, MeanInit::KaimingUniform, -14.0, 3, Backend::Flex).unwrap();
    let (x, _) = synthetic(50, 3, 8);
    let m = 7;
    let out = p.sample_outputs(&x, m, 1).unwrap();
    assert_eq!(out.len(), m * 50);
    let mean = p.predict_mean(&x).unwrap();
    assert_eq!(mean.len(), 50);
    for i in 0..50 {
        let avg = (0..m).map(|d| out[d * 50 + i] as f64).sum::<f64>() / m as f64;
        assert!(
            (avg - mean[i] as f64).abs() < 5e-3,
            "point {i}: {avg} vs {}",
            mean[i]
        );
        assert!((mean[i] - 10.0).abs() < 30.0);
    }
    // Many draws of a wider posterior average to the mean prediction as well (f is
    // nonlinear, so only approximately: the variance is still small).
    let wide = p.with_log_var(-9.0).unwrap();
    let out = wide.sample_outputs(&x, 400, 2).unwrap();
    for i in 0..50 {
        let avg = (0..400).map(|d| out[d * 50 + i] as f64).sum::<f64>() / 400.0;
        assert!(
            (avg - mean[i] as f64).abs() < 0.05,
            "point {i}: {avg} vs {}",
            mean[i]
        );
    }
    // Round trips.
    let params = p.parameters();
    let json = serde_json::to_string(&params).unwrap();
    let back: PosteriorParams = serde_json::from_str(&json).unwrap();
    let q = Posterior::from_parameters(&back, Backend::Flex).unwrap();
    assert_eq!(bits(&p), bits(&q));
    assert_eq!(p.predict_mean(&x).unwrap(), q.predict_mean(&x).unwrap());
}

fn rss_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Repeated forward-only passes do not leak: over 20 calls of `sample_outputs` and
/// `predict_mean` on 5000 points the resident set grows by far less than the autodiff-graph
/// leak would (≈ 40 MB per call at this size, ≈ 400 MB between the two windows measured), i.e.
/// they run on a non-autodiff device.
#[test]
fn repeated_sampling_does_not_grow_memory() {
    let spec = NetworkSpec::plain(27, vec![128, 128]);
    let p = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 0, Backend::Flex).unwrap();
    let (x, _) = synthetic(5000, 27, 1);
    let mut rss = Vec::new();
    for call in 0..20 {
        let out = p.sample_outputs(&x, 1, call).unwrap();
        assert_eq!(out.len(), 5000);
        let _ = p.predict_mean(&x).unwrap();
        rss.push(rss_kb());
    }
    // Minima over windows filter out transient allocations of tests running in parallel.
    let min = |w: &[Option<u64>]| w.iter().flatten().min().copied();
    if let (Some(early), Some(late)) = (min(&rss[1..5]), min(&rss[15..20])) {
        let growth_mb = (late as f64 - early as f64) / 1024.0;
        assert!(
            growth_mb < 150.0,
            "RSS grew by {growth_mb:.0} MB between calls 2–5 and 16–20"
        );
    }
}

/// Benchmark (ignored): training steps/s at batch 32 and 256 for the paper network
/// 27 → 256 → 256 → 1 on flex (one epoch over 16,640 points, McAllester, paper options, no
/// final loss pass), and forward-only sampling throughput; best of `RISKCERT_BENCH_REPS`
/// (default 3) runs.
/// Run: `RAYON_NUM_THREADS=1 cargo test --test suite fit::bench_throughput -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_throughput() {
    let reps: usize = std::env::var("RISKCERT_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let d = 27;
    let spec = NetworkSpec::plain(d, vec![256, 256]);
    let (x, y) = synthetic(16_640, d, 1);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 0, Backend::Flex).unwrap();
    // A step: forward + backward ≈ 3 × forward, mean and variance paths, 2 FLOP per MAC.
    let flop_per_point = 6.0 * (27.0 * 256.0 + 256.0 * 256.0 + 256.0) * 2.0;
    let data = TrainData {
        x: &x,
        y: &y,
        holdout: None,
    };
    let obj = Objective::McAllester {
        n_bound: 16_640,
        delta: 0.025,
    };
    for &bs in &[32usize, 256] {
        let mut best = f64::INFINITY;
        let mut steps = 0usize;
        for _ in 0..reps {
            let mut tr = Trainer::new(TrainOptions {
                batch_size: bs,
                epochs: 1,
                ..TrainOptions::default()
            })
            .unwrap()
            .with_final_loss_pass(false);
            steps = 0;
            let t = Instant::now();
            tr.train(&prior, &prior, None, &data, &obj, &mut |_| {
                steps += 1;
                Control::Continue
            })
            .unwrap();
            best = best.min(t.elapsed().as_secs_f64());
        }
        eprintln!(
            "batch {bs}: {steps} steps in {best:.3} s = {:.0} steps/s, {:.1} GFLOP/s",
            steps as f64 / best,
            steps as f64 * bs as f64 * flop_per_point / best / 1e9
        );
    }
    let fwd = 4.0 * (27.0 * 256.0 + 256.0 * 256.0 + 256.0);
    let mut best = f64::INFINITY;
    for r in 0..reps {
        let t = Instant::now();
        let out = prior.sample_outputs(&x, 1, r as u64).unwrap();
        assert_eq!(out.len(), x.len() / d);
        best = best.min(t.elapsed().as_secs_f64());
    }
    eprintln!(
        "sample_outputs: 16640 points in {best:.3} s = {:.0} points/s, {:.1} GFLOP/s",
        16640.0 / best,
        16640.0 * fwd / best / 1e9
    );
}
