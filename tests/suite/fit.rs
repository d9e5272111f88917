//! Tests for `fit`: the Bayesian value network (KL, parameter count, determinism, training,
//! cancellation, sampling, memory), plus an ignored throughput benchmark.

use std::time::Instant;

use riskcert::fit::{
    Backend, Control, MeanInit, NetworkSpec, Objective, Posterior, TrainData, TrainOptions, Trainer,
};

/// A deterministic synthetic regression: x ~ U(−1,1)^d, y = 3·x0 − x1 + noise.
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

/// Benchmark (ignored): training steps/s at batch 32 and 256 for the paper network
/// 27 → 256 → 256 → 1 on flex, and forward-only sampling throughput.
/// Run: `RAYON_NUM_THREADS=1 cargo test --test suite fit::bench_throughput -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_throughput() {
    let d = 27;
    let spec = NetworkSpec::plain(d, vec![256, 256]);
    let (x, y) = synthetic(16_640, d, 1);
    let prior = Posterior::init(&spec, MeanInit::KaimingUniform, -4.6, 0, Backend::Flex).unwrap();
    let flop_per_point = 6.0 * (27.0 * 256.0 + 256.0 * 256.0 + 256.0) * 2.0;
    for &bs in &[32usize, 256] {
        let mut tr = Trainer::new(TrainOptions {
            batch_size: bs,
            epochs: 1,
            ..TrainOptions::default()
        })
        .unwrap();
        let data = TrainData {
            x: &x,
            y: &y,
            holdout: None,
        };
        let obj = Objective::McAllester {
            n_bound: 16_640,
            delta: 0.025,
        };
        let t = Instant::now();
        let mut steps = 0usize;
        let (_, rep) = tr
            .train(&prior, &prior, None, &data, &obj, &mut |_| {
                steps += 1;
                Control::Continue
            })
            .unwrap();
        let secs = t.elapsed().as_secs_f64();
        eprintln!(
            "batch {bs}: {steps} steps in {secs:.3} s (train() {:.3} s incl. final pass) = {:.0} steps/s, {:.2} GFLOP/s",
            rep.seconds,
            steps as f64 / secs,
            steps as f64 * bs as f64 * flop_per_point / secs / 1e9
        );
    }
    let t = Instant::now();
    let out = prior.sample_outputs(&x, 1, 7).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let fwd = 4.0 * (27.0 * 256.0 + 256.0 * 256.0 + 256.0);
    eprintln!(
        "sample_outputs: {} points in {secs:.3} s = {:.0} points/s, {:.2} GFLOP/s",
        out.len(),
        out.len() as f64 / secs,
        out.len() as f64 * fwd / secs / 1e9
    );
}
