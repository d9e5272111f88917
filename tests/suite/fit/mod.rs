//! Tests for `fit`: the Bayesian value network (KL, parameter count, the noise,
//! determinism, sampling, memory), with the trainer's tests in `training`, plus an ignored
//! throughput benchmark.

use std::time::Instant;

use riskcert::fit::{
    Backend, Control, FitError, MeanInit, NetworkSpec, Objective, Posterior, PosteriorParams,
    TrainData, TrainOptions, Trainer, clipped_squared_loss,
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

mod training;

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
