//! Black-box tests of the value-risk certificate (`certify` on in-memory rollouts):
//! recomputation of every B_t from the JSON alone, statistical validity on a generator with a
//! known risk, the structural validity invariant, bad inputs, determinism, progress and
//! cancellation, `method=best` and the sample units, and the ndarray backend.

use riskcert::certify::{
    Certificate, CertifyError, Control, Inputs, Progress, certify_with_progress,
};
use serde_json::Value;

use crate::support::synthetic::{
    SMALL, certify_sets, f, fs, linear_reward, make_set, my_kl_inv_upper, run, simple_set, sources,
    u, validity_reward,
};

/// Maurer's ξ(n) = Σ_k C(n,k) (k/n)^k (1−k/n)^(n−k), by the term ratio
/// t_{k+1}/t_k = (1 + 1/k)^k (1 − 1/(n−k))^(n−k−1) from t_0 = 1 (deliberately not the
/// library's Stirling-remainder evaluation; relative error ~1e-14 for the n used here).
fn my_xi(n: usize) -> f64 {
    let (mut log_t, mut sum) = (0.0f64, 1.0f64);
    for k in 0..n {
        let (kf, m) = (k as f64, (n - k) as f64);
        let up = if k == 0 { 0.0 } else { kf * (1.0 / kf).ln_1p() };
        let down = if n - k == 1 {
            0.0
        } else {
            (m - 1.0) * (-1.0 / m).ln_1p()
        };
        log_t += up + down;
        sum += log_t.exp();
    }
    sum
}

#[track_caller]
fn assert_close(what: &str, mine: f64, printed: f64) {
    let tol = 1e-9 * mine.abs().max(printed.abs()) + 1e-15;
    assert!(
        (mine - printed).abs() <= tol,
        "{what}: recomputed {mine:.17e}, printed {printed:.17e} (diff {:.3e})",
        (mine - printed).abs()
    );
}

/// The MC correction of a mean `mean` of `draws` values at δ `d` from what the JSON records
/// of it (`empirical.mc[j]`): the kl-Chernoff bound without pairs; with pairs the smaller of
/// the kl bound at d/2 and the empirical Bernstein bound of its pairs (d/4 each for the
/// variance bound and the inequality), written out here from the formulas.
fn my_mc_upper(mean: f64, draws: usize, mc: &Value, d: f64) -> f64 {
    let n = draws as f64;
    let pairs = u(&mc["pairs"]);
    if pairs == 0 {
        return my_kl_inv_upper(mean, (1.0 / d).ln() / n);
    }
    let kl = my_kl_inv_upper(mean, (2.0 / d).ln() / n);
    let l = (4.0 / d).ln();
    let v = 0.5 * my_kl_inv_upper(2.0 * f(&mc["mean_half_sq_diff"]), l / pairs as f64);
    let a = l / (3.0 * n);
    kl.min((mean + a + (a * a + 2.0 * v * l / n).sqrt()).min(1.0))
}

/// Recompute every statement of `cert` from its JSON; returns the number of statements.
fn recompute_from_json(cert: &Value) -> usize {
    let cfg = &cert["config"];
    let vr = &cert["value_risk"];
    let gamma = f(&cfg["excess_gamma"]);
    let clip = f(&cfg["loss"]["clip"]);
    let portions = vr["portions"].as_array().expect("value_risk.portions");
    assert!(!portions.is_empty());
    let (mut sum_delta, mut sum_delta_mc) = (0.0, 0.0);
    let mut prev_b: Option<f64> = None;
    let mut last_b = f64::NAN;
    for (i, p) in portions.iter().enumerate() {
        let n = u(&p["n_bound"]);
        let draws = u(&p["mc_evaluations"]);
        let kl = f(&p["kl"]);
        let delta = f(&p["delta"]);
        let delta_mc = f(&p["delta_mc"]);
        sum_delta += delta;
        sum_delta_mc += delta_mc;
        assert!(n >= 1 && draws >= n && kl >= 0.0, "portion {i}: {p}");
        assert_eq!(
            draws,
            n * u(&cfg["mc_draws"]),
            "portion {i}: mc_evaluations = n_bound · mc_draws"
        );
        let nf = n as f64;
        let emp = &p["empirical"];
        for c in emp["mc"].as_array().expect("empirical.mc") {
            assert_eq!(
                u(&c["pairs"]),
                n * (u(&cfg["mc_draws"]) / 2),
                "portion {i}: pairs = n_bound · ⌊mc_draws/2⌋"
            );
        }
        let b_t = f(&p["b_t"]);
        match prev_b {
            None => {
                // First statement: PAC-Bayes-kl with the MC correction.
                assert!(p["e_t"].is_null(), "first statement has no E_t: {p}");
                let loss = f(&emp["loss"]);
                let mc = my_mc_upper(loss, draws, &emp["mc"][0], delta_mc);
                assert_close(
                    &format!("portion {i} loss_mc_upper"),
                    mc,
                    f(&emp["loss_mc_upper"]),
                );
                let eps = (kl + (my_xi(n) / delta).ln()) / nf;
                assert_close(&format!("portion {i} epsilon"), eps, f(&p["epsilon"]));
                let b = my_kl_inv_upper(mc, eps);
                assert_close(&format!("portion {i} b_t"), b, b_t);
                prev_b = Some(b);
                last_b = b;
            }
            Some(prev) => {
                // Later statement: split-kl of the excess loss, δ_mc split over K segments.
                let comps = fs(&emp["components"]);
                let edges = fs(&emp["edges"]);
                let k = comps.len();
                assert_eq!(edges.len(), k + 1, "portion {i}: edges b_0..b_K");
                assert_eq!(k, u(&cfg["excess_segments"]), "portion {i}: K");
                assert_close("b_0 = −γ", -gamma, edges[0]);
                assert_close("b_K = 1", 1.0, edges[k]);
                let printed_mc = fs(&emp["components_mc_upper"]);
                assert_eq!(printed_mc.len(), k);
                let mc: Vec<f64> = (0..k)
                    .map(|j| my_mc_upper(comps[j], draws, &emp["mc"][j], delta_mc / k as f64))
                    .collect();
                for j in 0..k {
                    assert_close(
                        &format!("portion {i} components_mc_upper[{j}]"),
                        mc[j],
                        printed_mc[j],
                    );
                }
                let eps = (kl + (k as f64 * my_xi(n) / delta).ln()) / nf;
                assert_close(&format!("portion {i} epsilon"), eps, f(&p["epsilon"]));
                let e_t = edges[0]
                    + (0..k)
                        .map(|j| (edges[j + 1] - edges[j]) * my_kl_inv_upper(mc[j], eps))
                        .sum::<f64>();
                assert_close(&format!("portion {i} e_t"), e_t, f(&p["e_t"]));
                let b = e_t + gamma * prev;
                assert_close(&format!("portion {i} b_t"), b, b_t);
                prev_b = Some(b);
                last_b = b;
            }
        }
    }
    let t = portions.len() as f64;
    assert_close("Σ δ_t = delta", sum_delta, f(&cfg["delta"]));
    assert_close("Σ δ_mc,t = delta_mc", sum_delta_mc, f(&cfg["delta_mc"]));
    for p in portions {
        assert_close("δ_t = δ/T'", f(&cfg["delta"]) / t, f(&p["delta"]));
    }
    let bound = f(&vr["bound"]);
    assert_close("value_risk.bound", last_b.clamp(0.0, 1.0), bound);
    assert_close("value_risk.bound_raw", bound * clip, f(&vr["bound_raw"]));
    assert_close(
        "confidence",
        1.0 - f(&cfg["delta"]) - f(&cfg["delta_mc"]),
        f(&vr["confidence"]),
    );
    portions.len()
}

// ---------------------------------------------------------------------------------------------
// 1. Recompute from the JSON.
// ---------------------------------------------------------------------------------------------

/// Every number of the bound chain can be recomputed from the certificate's JSON alone, with
/// an independent implementation of kl and kl⁻¹⁺: for each statement the MC-corrected
/// empirical terms (kl⁻¹⁺(x, ln(1/δ_mc,t)/(n·m)), and ln(K/δ_mc,t) per split-kl segment), ε
/// ((KL + ln(ξ(n)/δ_t))/n with Maurer's ξ, resp. ln(K ξ(n)/δ_t)), E_t = b_0 + Σ α_j kl⁻¹⁺(ĉ_j, ε) and
/// B_t = E_t + γ B_{t−1} match the printed values to 1e-9 relative; the statements' δ_t and
/// δ_mc,t sum to `delta` and `delta_mc`; `bound` is the last B_t clamped to [0,1] and
/// `bound_raw` = bound · C. Checked under both sample units.
#[test]
fn recompute_every_bt_from_json() {
    let v = simple_set(40, 10, 11);
    for unit in ["transition", "episode"] {
        let cert = run(&v, None, SMALL, &[&format!("sample_unit={unit}")]).unwrap();
        let json = serde_json::to_value(&cert).unwrap();
        assert_eq!(json["config"]["sample_unit"], unit);
        let stmts = recompute_from_json(&json);
        // T = 4, bound_start = 2: statements at stages 2, 3, 4.
        assert_eq!(stmts, 3, "{unit}");
        let idx: Vec<usize> = json["value_risk"]["portions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| u(&p["index"]))
            .collect();
        assert_eq!(idx, vec![2, 3, 4]);
        let n0 = u(&json["value_risk"]["portions"][0]["n_bound"]);
        // U_2 = episodes 10..40 → 30 episodes, 300 transitions.
        assert_eq!(n0, if unit == "episode" { 30 } else { 300 }, "{unit}");
        // The by_unit entry of the headline unit is the headline bound.
        assert_eq!(
            json["value_risk"]["by_unit"][unit], json["value_risk"]["bound"],
            "{unit}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 2. Statistical validity.
// ---------------------------------------------------------------------------------------------

/// Validity settings: δ + δ_mc = 0.3 so that an invalid bound would be caught.
fn validity_sets(preset: &str, seed: u64) -> Vec<String> {
    let mut s: Vec<String> = [
        "method=recursive",
        "portions=uniform",
        "stages=3",
        "bound_start=2",
        "sample_unit=transition",
        "stride=1",
        // G_t = r_t + 1e-4 r_{t+1} + … ≈ r_t: the (x_t, G_t) pairs are (up to a 1e-4 term)
        // independent across steps, so the i.i.d.-transition assumption holds.
        "discount=0.0001",
        "loss.clip=10",
        "delta=0.2",
        "delta_mc=0.1",
        "model.hidden=[8]",
        "baselines=false",
        "time_feature=false",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    s.push(format!("preset={preset}"));
    if preset == "tight" {
        // Enough training that the network learns r ≈ s[0] (test risk ≈ 0.025, the noise
        // floor 0.25/C), so the bound is tested where it is informative.
        s.extend(
            [
                "train.epochs=20",
                "train.lr=0.003",
                "train.prior_epochs=40",
                "train.prior_lr=0.01",
                "train.batch_size=64",
                "mc_draws=2",
            ]
            .map(String::from),
        );
    }
    s.push(format!("seed={seed}"));
    s
}

/// Runs `reps` independent certifications per preset (fresh generator seed and certify seed
/// each), prints the counts and checks the violation rate and non-vacuity.
fn validity_experiment(presets: &[(&str, usize)]) {
    let (delta, delta_mc) = (0.2, 0.1);
    for &(preset, reps) in presets {
        let mut violations = 0usize;
        let mut bounds = Vec::with_capacity(reps);
        let mut gaps = Vec::with_capacity(reps);
        for r in 0..reps {
            let gen_seed = 1000 + r as u64;
            let v = make_set(60, 20, 2, |_| gen_seed, validity_reward);
            // A large fresh sample of the same generator: value_risk.test estimates the final
            // posterior's true risk under the transition unit.
            let t = make_set(250, 20, 2, |_| gen_seed + 7_000_000, validity_reward);
            let sets = validity_sets(preset, 31 * r as u64 + 5);
            let cert = certify_sets(&v, Some(&t), &sets);
            let vr = &cert.value_risk;
            let test = vr.test.expect("test risk");
            assert!((0.0..=1.0).contains(&vr.bound) && (0.0..=1.0).contains(&test));
            if vr.bound < test {
                violations += 1;
            }
            bounds.push(vr.bound);
            gaps.push(vr.bound - test);
        }
        bounds.sort_by(f64::total_cmp);
        gaps.sort_by(f64::total_cmp);
        let median = bounds[reps / 2];
        let p = delta + delta_mc;
        let slack = 3.0 * (p * (1.0 - p) / reps as f64).sqrt();
        let rate = violations as f64 / reps as f64;
        eprintln!(
            "validity [{preset}]: {violations}/{reps} violations (bound < test risk), allowed rate ≤ {:.3}; \
             median bound {median:.4}, bounds [{:.4}, {:.4}], min gap bound − test {:.4}, median gap {:.4}",
            p + slack,
            bounds[0],
            bounds[reps - 1],
            gaps[0],
            gaps[reps / 2]
        );
        assert!(
            rate <= p + slack,
            "[{preset}] {violations}/{reps} violations exceed δ + δ_mc + 3σ = {:.3}",
            p + slack
        );
        assert!(
            median < 0.9,
            "[{preset}] median bound {median} is (nearly) vacuous: the validity test would prove nothing"
        );
    }
}

/// Validity (statistical): on a generator with i.i.d. steps (s_t ~ N(0, I₂), r_t = s_t[0] +
/// N(0, 0.25), discount 1e-4 so G_t ≈ r_t and the pairs are independent across steps), the
/// fraction of independent repeats whose certified bound lies below the final posterior's
/// true risk (estimated on a fresh sample of 5,000 transitions through `value_risk.test`) is
/// at most δ + δ_mc (+ 3σ binomial slack), with δ + δ_mc = 0.3, under the tight and paper
/// presets; and the bounds are not vacuous (median < 0.9). Short CI version (24 tight, 12
/// paper repeats). The i.i.d. assumption holds up to the 1e-4 discount term, so the
/// transition unit is the right one here.
#[test]
fn validity_statistical() {
    validity_experiment(&[("tight", 24), ("paper", 12)]);
}

/// The long version of [`validity_statistical`]: 200 repeats per preset.
#[test]
#[ignore = "long: 200 repeats per preset (cargo test --test suite value:: -- --ignored)"]
fn validity_statistical_long() {
    validity_experiment(&[("tight", 200), ("paper", 200)]);
}

// ---------------------------------------------------------------------------------------------
// 3. Structural validity invariant.
// ---------------------------------------------------------------------------------------------

/// Validity invariant (structural): the prior of the first statement (stage s = 3 of T = 4)
/// depends only on the episodes of S_1 ∪ S_2. Two validation sets agree on episodes 0..20
/// (S_1, S_2) and differ in every later episode. With `train.lr=1e-12` the stating stages
/// cannot move their parameters (an Adam step of 1e-12 is below f32 resolution), so each
/// stating posterior — and the final posterior — equals the first statement's prior, which
/// KL = 0 at stage 3 confirms. The final posterior's loss on one shared test set is then a
/// function of the prior alone, including the input/target standardization baked into the
/// network and the prior-building fit. It being bit-identical across the two runs shows that
/// neither the standardization nor the prior fit read U_3 (any read of the differing episodes
/// would change the means, scales or fitted weights and hence the test loss), while the bound
/// statements themselves, which must read U_3, do differ. A control set that differs only in
/// episode 19 (inside the prior block) does change the test loss, so the check is sensitive.
#[test]
fn prior_does_not_read_bound_data() {
    let shared = 40;
    let a = make_set(40, 10, 2, |_| shared, linear_reward);
    // Same episodes 0..20; episodes 20..40 from another seed and with another reward scale.
    let b = make_set(
        40,
        10,
        2,
        |e| if e < 20 { shared } else { 999 },
        |e, s, rng| {
            if e < 20 {
                linear_reward(e, s, rng)
            } else {
                // A different reward law as well, so the later data differ in distribution.
                3.0 * s[1] as f64 - 1.0 + 0.3 * rng.normal()
            }
        },
    );
    let ab_prefix = a.episode_offsets[20];
    assert_eq!(
        a.observations[..ab_prefix * 2],
        b.observations[..ab_prefix * 2]
    );
    assert_eq!(a.rewards[..ab_prefix], b.rewards[..ab_prefix]);
    assert_ne!(a.rewards[ab_prefix..], b.rewards[ab_prefix..]);
    let test = simple_set(30, 10, 77);
    // In the file's order, where episodes 0..20 are the prior's (`order::` tests the order).
    let extra = [
        "episode_order=given",
        "bound_start=3",
        "seed=7",
        "train.epochs=1",
        "train.lr=1e-12",
    ];
    let ca = run(&a, Some(&test), SMALL, &extra).unwrap();
    let cb = run(&b, Some(&test), SMALL, &extra).unwrap();
    for c in [&ca, &cb] {
        let p0 = &c.value_risk.portions[0];
        assert_eq!(p0.index, 3);
        assert_eq!(p0.episodes, [20, 40]);
        assert!(p0.kl.abs() <= 1e-9, "stating posterior moved: KL {}", p0.kl);
    }
    let (ta, tb) = (ca.value_risk.test.unwrap(), cb.value_risk.test.unwrap());
    assert_eq!(
        ta.to_bits(),
        tb.to_bits(),
        "final posterior (= prior built on episodes 0..20) differs: test loss {ta} vs {tb}"
    );
    // Control: the same experiment is sensitive to the prior's data. A set that differs from
    // `a` only in episode 19 (inside S_2, i.e. in the prior block) changes the test loss.
    let c = make_set(
        40,
        10,
        2,
        |e| if e == 19 { 12345 } else { shared },
        linear_reward,
    );
    let cc = run(&c, Some(&test), SMALL, &extra).unwrap();
    assert_ne!(
        cc.value_risk.test.unwrap().to_bits(),
        ta.to_bits(),
        "changing an episode of the prior block must change the prior (else this test proves nothing)"
    );
    // The bound statements read U_3, which differs: they must differ.
    assert_ne!(
        ca.value_risk.portions[0].empirical.loss, cb.value_risk.portions[0].empirical.loss,
        "the later episodes differ, so the statements on U_3 should too"
    );
}

// ---------------------------------------------------------------------------------------------
// 4. Bad input.
// ---------------------------------------------------------------------------------------------

#[track_caller]
fn assert_err_mentions(r: Result<Certificate, CertifyError>, needles: &[&str]) {
    let e = match r {
        Ok(_) => panic!("expected an error mentioning {needles:?}, got a certificate"),
        Err(e) => e,
    };
    let msg = e.to_string();
    for n in needles {
        assert!(msg.contains(n), "error `{msg}` does not mention `{n}`");
    }
}

/// Bad inputs are `Err`s whose message names the setting and the numbers: too few episodes
/// for the portions (10 episodes, paper T = 6), a missing, zero or negative `loss.clip`, δ
/// and δ_mc outside (0, 1), `stages=0`, and a test set of another observation dimension.
#[test]
fn bad_inputs_are_named_errors() {
    let v = simple_set(10, 5, 3);
    // Too few episodes for the paper schedule.
    assert_err_mentions(
        run(
            &v,
            None,
            SMALL,
            &["portions=paper", "stages=6", "bound_start=5"],
        ),
        &["portions", "out of 10", "at least 22"],
    );
    // loss.clip missing, 0, −1.
    let no_clip: Vec<&str> = SMALL
        .iter()
        .copied()
        .filter(|s| !s.starts_with("loss.clip"))
        .collect();
    assert_err_mentions(run(&v, None, &no_clip, &[]), &["loss.clip"]);
    assert_err_mentions(
        run(&v, None, SMALL, &["loss.clip=0"]),
        &["`loss.clip`", "0"],
    );
    assert_err_mentions(
        run(&v, None, SMALL, &["loss.clip=-1"]),
        &["`loss.clip`", "-1"],
    );
    // δ, δ_mc outside (0, 1).
    for d in ["0", "1", "1.5", "-0.1"] {
        assert_err_mentions(
            run(&v, None, SMALL, &[&format!("delta={d}")]),
            &["`delta`", d],
        );
        assert_err_mentions(
            run(&v, None, SMALL, &[&format!("delta_mc={d}")]),
            &["`delta_mc`", d],
        );
    }
    // stages = 0.
    assert_err_mentions(run(&v, None, SMALL, &["stages=0"]), &["stages"]);
    // A test set with another observation dimension.
    let t3 = make_set(5, 5, 3, |_| 4, linear_reward);
    assert_err_mentions(run(&v, Some(&t3), SMALL, &[]), &["obs_dim", "3", "2"]);
}

// ---------------------------------------------------------------------------------------------
// 5. Determinism.
// ---------------------------------------------------------------------------------------------

/// `value_risk` and `baselines` as JSON, without wall-clock fields.
fn comparable(c: &Certificate) -> Value {
    let mut v = serde_json::json!({
        "value_risk": serde_json::to_value(&c.value_risk).unwrap(),
        "baselines": serde_json::to_value(&c.baselines).unwrap(),
    });
    for p in v["value_risk"]["portions"].as_array_mut().unwrap() {
        p.as_object_mut().unwrap().remove("seconds");
    }
    v
}

/// Determinism: the same inputs, configuration and seed give identical `value_risk` and
/// `baselines` (every number bit for bit, wall-clock fields aside); another seed gives a
/// different certificate.
#[test]
fn same_seed_same_certificate() {
    let v = simple_set(24, 8, 5);
    let t = simple_set(8, 8, 6);
    let base = ["stages=3", "baselines=true"];
    let a = run(&v, Some(&t), SMALL, &base).unwrap();
    let b = run(&v, Some(&t), SMALL, &base).unwrap();
    assert_eq!(comparable(&a), comparable(&b));
    assert_eq!(a.config, b.config);
    let c = run(
        &v,
        Some(&t),
        SMALL,
        &["stages=3", "baselines=true", "seed=2"],
    )
    .unwrap();
    assert_ne!(comparable(&a)["value_risk"], comparable(&c)["value_risk"]);
}

// ---------------------------------------------------------------------------------------------
// 6. Progress and cancellation.
// ---------------------------------------------------------------------------------------------

/// Progress: `certify_with_progress` reports every minibatch with a known chain name,
/// 1 ≤ stage ≤ stages ≤ config.stages, epoch ≥ 1 and 1 ≤ batch ≤ batches, and every chain of
/// the run (recursive, nr-ni, nr-i) reports. Cancellation: answering `Control::Cancel` on
/// the 3rd call ends the run with `CertifyError::Cancelled` and no further call.
#[test]
fn progress_and_cancellation() {
    let v = simple_set(24, 8, 9);
    let src = sources(SMALL, &["stages=3", "baselines=true"]);
    let inputs = Inputs {
        validation: &v,
        test: None,
        parse_seconds: 0.0,
    };
    let mut seen: Vec<Progress> = Vec::new();
    let cert = certify_with_progress(inputs, &src, &mut |p| {
        seen.push(p.clone());
        Control::Continue
    })
    .unwrap();
    assert!(!seen.is_empty());
    for p in &seen {
        assert!(
            ["recursive", "nr-ni", "nr-i"].contains(&p.chain),
            "chain {}",
            p.chain
        );
        assert!(
            p.stage >= 1 && p.stage <= p.stages && p.stages <= cert.config.stages,
            "{p:?}"
        );
        assert!(p.epoch >= 1, "{p:?}");
        assert!(p.batch >= 1 && p.batch <= p.batches, "{p:?}");
        assert!(p.loss.is_finite(), "{p:?}");
    }
    for chain in ["recursive", "nr-ni", "nr-i"] {
        assert!(
            seen.iter().any(|p| p.chain == chain),
            "{chain} never reported"
        );
    }
    // The recursive chain reports a stage after its prior block (a stating stage).
    assert!(seen.iter().any(|p| p.chain == "recursive" && p.stage > 1));

    let mut calls = 0usize;
    let r = certify_with_progress(inputs, &src, &mut |_| {
        calls += 1;
        if calls == 3 {
            Control::Cancel
        } else {
            Control::Continue
        }
    });
    assert!(matches!(r, Err(CertifyError::Cancelled)), "{r:?}");
    assert_eq!(calls, 3, "no progress call after Cancel");
}

// ---------------------------------------------------------------------------------------------
// 7. Baselines and units.
// ---------------------------------------------------------------------------------------------

/// `method=best`: `value_risk.candidates` lists nr-i, constant and recursive (each a bound in
/// [0,1]) and the headline bound is the smallest candidate, with the headline method its
/// name; `by_unit` holds both units' bounds in [0,1]. For a single PAC-Bayes-kl statement on
/// episodes of equal length (method=nr-i), the transition-unit bound is ≤ the episode-unit
/// bound: the empirical loss is the same, and n (and the MC draws) are L times larger, so ε
/// and the MC term are smaller and kl⁻¹⁺ is increasing in both arguments.
#[test]
fn best_method_and_units() {
    let v = simple_set(40, 10, 21);
    let cert = run(
        &v,
        None,
        SMALL,
        &[
            "method=best",
            "stages=3",
            "baselines=true",
            "sample_unit=transition",
        ],
    )
    .unwrap();
    let vr = &cert.value_risk;
    let names: Vec<&str> = vr.candidates.iter().map(|c| c.method).collect();
    assert_eq!(names, vec!["nr-i", "constant", "recursive"], "{vr:?}");
    let best = vr
        .candidates
        .iter()
        .min_by(|a, b| a.bound.total_cmp(&b.bound))
        .unwrap();
    for c in &vr.candidates {
        assert!((0.0..=1.0).contains(&c.bound));
        assert_eq!(c.delta, cert.config.delta / 3.0, "best states each at δ/3");
        assert_eq!(c.chosen, std::ptr::eq(c, best));
    }
    eprintln!(
        "best: candidates {:?}, headline {} {}",
        vr.candidates, vr.method, vr.bound
    );
    assert_eq!(vr.bound, best.bound, "headline is the smallest candidate");
    assert_eq!(vr.method, best.method);
    // Under method=best every statement pays δ/3.
    if !vr.portions.is_empty() {
        let s: f64 = vr.portions.iter().map(|p| p.delta).sum();
        assert!((s - cert.config.delta / 3.0).abs() < 1e-12, "Σ δ_t = {s}");
    }
    for b in [vr.by_unit.episode, vr.by_unit.transition] {
        assert!((0.0..=1.0).contains(&b), "{:?}", vr.by_unit);
    }
    assert!(cert.baselines.nr_ni.is_some() && cert.baselines.nr_i.is_some());

    // One kl statement, equal-length episodes: transition ≤ episode is a theorem.
    for unit in ["episode", "transition"] {
        let c = run(
            &v,
            None,
            SMALL,
            &["method=nr-i", &format!("sample_unit={unit}")],
        )
        .unwrap();
        let bu = &c.value_risk.by_unit;
        eprintln!("nr-i [{unit}]: by_unit {bu:?}");
        assert!(
            bu.transition <= bu.episode,
            "[{unit}] transition {} > episode {}",
            bu.transition,
            bu.episode
        );
        assert!((0.0..=1.0).contains(&bu.transition) && (0.0..=1.0).contains(&bu.episode));
        let b = &c.baselines.constant;
        assert!((0.0..=1.0).contains(&b.bound));
    }
}

// ---------------------------------------------------------------------------------------------
// 8. ndarray backend.
// ---------------------------------------------------------------------------------------------

/// `backend=ndarray` (compiled in by the default `ndarray` feature) produces a certificate
/// whose bound lies in [0, 1] and which records the backend.
#[test]
fn ndarray_backend_certifies() {
    let v = simple_set(24, 8, 13);
    let cert = run(&v, None, SMALL, &["backend=ndarray", "stages=3"]).unwrap();
    assert_eq!(cert.config.backend, riskcert::fit::Backend::NdArray);
    let b = cert.value_risk.bound;
    assert!((0.0..=1.0).contains(&b), "bound {b}");
    assert!(!cert.value_risk.portions.is_empty());
    let json = serde_json::to_value(&cert).unwrap();
    recompute_from_json(&json);
}
