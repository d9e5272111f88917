//! Tests for the policy return bounds and the candidate-vs-incumbent comparison: coverage on
//! synthetic data with a known difference, the Ant fixture (validation vs test of one policy),
//! tightness against Anderson and betting, δ ≥ 1/2 refused, and `certify --incumbent`.

use riskcert::bounds;
use riskcert::certify::comparison::{self, ComparisonCertificate};
use riskcert::certify::config::{self, Config, ConfigError, ConfigSources};
use riskcert::certify::policy;
use riskcert::ingest;
use riskcert::rollout::{Compression, Format, RolloutSet, Source};
use serde_json::{Map, Value};

use crate::support::bin::riskcert;
use crate::support::certificate::assert_valid_certificate;
use crate::support::rng::SplitMix;
use crate::support::{ant_fixture, example_test, example_validation};

/// One-step episodes with the given returns; episode e failed (terminated) iff `failed[e]`.
fn episodes(returns: &[f64], failed: &[bool]) -> RolloutSet {
    let n = returns.len();
    RolloutSet {
        obs_dim: 1,
        act_dim: 1,
        observations: vec![0.0; n],
        actions: vec![0.0; n],
        rewards: returns.to_vec(),
        episode_offsets: (0..=n).collect(),
        terminated: failed.to_vec(),
        truncated: failed.iter().map(|f| !f).collect(),
        seeds: vec![None; n],
        metadata: Map::new(),
        notes: Vec::new(),
        source: Source {
            sha256: "ab".repeat(32),
            format: Format::Jsonl,
            compression: Compression::None,
            bytes: 0,
        },
        episode_digests: Vec::new(),
    }
}

fn resolve(sets: &[&str]) -> Result<Config, ConfigError> {
    let sources = ConfigSources::default().with_sets(sets.iter().copied())?;
    config::resolve(&sources, &Map::new())
}

fn lower(c: &ComparisonCertificate) -> f64 {
    c.return_difference_lower_bound.as_ref().unwrap().value
}

fn upper(c: &ComparisonCertificate) -> f64 {
    c.return_difference_upper_bound.as_ref().unwrap().value
}

/// The comparison's three statements hold at their nominal rate on synthetic data with a
/// known truth: candidate R = 1000·U^{2/3} (mean 600), incumbent R = 1000·U (mean 500), so
/// E R_c − E R_i = 100; failures Bernoulli(0.2) vs Bernoulli(0.3), difference −0.1. Over
/// 400 seeded repeats at δ = 0.1 (n = 40 each), the lower bound exceeds 100, the upper bound
/// falls below 100, and the failure-difference bound falls below −0.1 each in at most
/// δ·reps + 3σ repeats.
#[test]
fn comparison_covers_known_difference() {
    let (reps, n, delta) = (400usize, 40usize, 0.1);
    let cfg = resolve(&["return_range=0,1000", "policy.delta=0.1"]).unwrap();
    let mut rng = SplitMix(7);
    let (mut miss_lo, mut miss_hi, mut miss_fail) = (0, 0, 0);
    for _ in 0..reps {
        let rc: Vec<f64> = (0..n)
            .map(|_| 1000.0 * rng.open01().powf(2.0 / 3.0))
            .collect();
        let ri: Vec<f64> = (0..n).map(|_| 1000.0 * rng.open01()).collect();
        let fc: Vec<bool> = (0..n).map(|_| rng.open01() < 0.2).collect();
        let fi: Vec<bool> = (0..n).map(|_| rng.open01() < 0.3).collect();
        let c =
            comparison::certify_comparison(&episodes(&rc, &fc), &episodes(&ri, &fi), &cfg).unwrap();
        miss_lo += usize::from(lower(&c) > 100.0);
        miss_hi += usize::from(upper(&c) < 100.0);
        miss_fail += usize::from(c.failure_rate_difference_upper_bound.value < -0.1);
    }
    let allowed =
        (reps as f64 * delta + 3.0 * (reps as f64 * delta * (1.0 - delta)).sqrt()) as usize;
    eprintln!(
        "comparison misses of {reps} (allowed {allowed}): lower {miss_lo}, upper {miss_hi}, failure difference {miss_fail}"
    );
    assert!(miss_lo <= allowed && miss_hi <= allowed && miss_fail <= allowed);
}

/// A candidate +100 better on 100 episodes each (returns N(1100, 100²) vs N(1000, 100²),
/// declared range [600, 1500], which holds every draw) gets a positive lower bound on the
/// difference at the default δ = 0.025, and the statement names its method, δ and
/// confidence.
#[test]
fn clearly_better_candidate_has_positive_lower_bound() {
    let cfg = resolve(&["return_range=600,1500"]).unwrap();
    let mut rng = SplitMix(11);
    let mut draw =
        |mean: f64| -> Vec<f64> { (0..100).map(|_| mean + 100.0 * rng.normal()).collect() };
    let (rc, ri) = (draw(1100.0), draw(1000.0));
    assert!(rc.iter().chain(&ri).all(|r| (600.0..=1500.0).contains(r)));
    let none = vec![false; 100];
    let c =
        comparison::certify_comparison(&episodes(&rc, &none), &episodes(&ri, &none), &cfg).unwrap();
    let lo = c.return_difference_lower_bound.as_ref().unwrap();
    eprintln!(
        "+100 candidate: mean difference {:.1}, lower bound {:.1}, upper bound {:.1}",
        c.mean_return_difference,
        lo.value,
        upper(&c)
    );
    assert!(lo.value > 0.0, "lower bound {}", lo.value);
    assert_eq!(lo.method, "split_or_index_paired");
    assert_eq!((lo.delta, lo.confidence), (0.025, 0.975));
    assert!(lo.parts.iter().all(|p| p.delta < lo.delta));
}

/// The Ant fixture's validation and test files are two samples of the same policy: with the
/// declared range [0, 8000] (every return of both files lies in [80, 3990]) the bounds on the
/// difference enclose 0; and, as the policy's own statements, the return bounds are within
/// 1.2 × the smaller of Anderson's and the betting bound's distance from the mean (each of
/// those at the full δ), and never vacuous.
#[test]
fn ant_validation_vs_test_contains_zero() {
    let Some((val, test)) = ant_fixture() else {
        return;
    };
    let (v, t) = (
        ingest::read_path(&val).unwrap(),
        ingest::read_path(&test).unwrap(),
    );
    let cfg = resolve(&["return_range=0,8000"]).unwrap();
    let c = comparison::certify_comparison(&v, &t, &cfg).unwrap();
    eprintln!(
        "Ant validation − test: mean {:.1}, bounds [{:.1}, {:.1}], failure-rate difference ≤ {:.4}",
        c.mean_return_difference,
        lower(&c),
        upper(&c),
        c.failure_rate_difference_upper_bound.value
    );
    assert!(lower(&c) <= 0.0 && 0.0 <= upper(&c));
    let p = policy::certify_policy(&v, &cfg).unwrap();
    let u: Vec<f64> = v.episode_returns().iter().map(|r| r / 8000.0).collect();
    let mean = p.mean_return;
    let d = cfg.policy.delta;
    let lo = p.return_lower_bound.as_ref().unwrap();
    let hi = p.return_upper_bound.as_ref().unwrap();
    let and_lo = 8000.0 * bounds::mean_lower_anderson(&u, d).unwrap();
    let bet_lo = 8000.0 * bounds::mean_lower_betting(&u, d).unwrap();
    let and_hi = 8000.0 * bounds::mean_upper_anderson(&u, d).unwrap();
    let bet_hi = 8000.0 * bounds::mean_upper_betting(&u, d).unwrap();
    let kl_lo = 8000.0 * bounds::mean_lower_kl(mean / 8000.0, u.len(), d).unwrap();
    eprintln!(
        "Ant validation, range [0, 8000], δ = {d}: mean {mean:.1}; lower: kl-Chernoff {kl_lo:.1}, Anderson {and_lo:.1}, betting {bet_lo:.1}, riskcert {:.1}; upper: Anderson {and_hi:.1}, betting {bet_hi:.1}, riskcert {:.1}",
        lo.value, hi.value
    );
    assert!(mean - lo.value <= 1.2 * (mean - and_lo).min(mean - bet_lo));
    assert!(hi.value - mean <= 1.2 * (and_hi - mean).min(bet_hi - mean));
    assert!(lo.value > 0.0 && hi.value < 8000.0);
}

/// A named sampler of values in [0, 1].
type Shape = (&'static str, fn(&mut SplitMix) -> f64);

/// On synthetic data sets of several shapes and sizes (range [0, 1]), the return lower bound
/// is within 1.2 × the smaller of the Anderson and betting gaps at the full δ, and never
/// vacuous (≤ 0) where either reference is not.
#[test]
fn return_bound_within_goal_of_references() {
    let mut rng = SplitMix(3);
    let d = 0.025;
    let shapes: [Shape; 3] = [
        ("narrow", |r| (0.3 + 0.05 * r.normal()).clamp(0.0, 1.0)),
        ("uniform", |r| r.open01()),
        ("skewed", |r| r.open01().powi(4)),
    ];
    for (name, draw) in shapes {
        for n in [30usize, 100, 1000] {
            let xs: Vec<f64> = (0..n).map(|_| draw(&mut rng)).collect();
            let mean = xs.iter().sum::<f64>() / n as f64;
            let b = bounds::mean_lower_bound(&xs, d).unwrap().value;
            let a = bounds::mean_lower_anderson(&xs, d).unwrap();
            let w = bounds::mean_lower_betting(&xs, d).unwrap();
            let ratio = (mean - b) / (mean - a).min(mean - w);
            eprintln!(
                "{name} n={n}: gap riskcert {:.4}, Anderson {:.4}, betting {:.4} (ratio {ratio:.3})",
                mean - b,
                mean - a,
                mean - w
            );
            assert!(ratio <= 1.2, "{name} n={n}: ratio {ratio}");
            assert!(b > 0.0 || (a <= 0.0 && w <= 0.0), "{name} n={n}: vacuous");
        }
    }
}

/// `policy.delta` ≥ 1/2 is refused with an error naming the setting (the DKW inequality
/// with Massart's constant behind the CVaR bound needs δ ≤ 1/2); just below is accepted.
#[test]
fn policy_delta_at_least_half_is_refused() {
    for bad in ["0.5", "0.7", "0.99"] {
        let e = resolve(&[&format!("policy.delta={bad}")]).expect_err(bad);
        let msg = e.to_string();
        assert!(
            msg.contains("`policy.delta`") && msg.contains("0.5"),
            "{msg}"
        );
    }
    assert!(resolve(&["policy.delta=0.49"]).is_ok());
}

/// An incumbent return outside the declared range is an error naming the incumbent episode.
#[test]
fn incumbent_outside_range_names_the_episode() {
    let cfg = resolve(&["return_range=0,10"]).unwrap();
    let ok = episodes(&[1.0, 2.0], &[false, false]);
    let bad = episodes(&[1.5, 2.5, 11.0], &[false; 3]);
    let e = comparison::certify_comparison(&ok, &bad, &cfg).unwrap_err();
    assert!(e.to_string().contains("incumbent episode 2"), "{e}");
}

/// A return at the range's edge up to a few units of the range's last place is in the range:
/// rewards 0.1 and 0.2 sum to 0.30000000000000004 in f64, which was refused against
/// `return_range=0,0.3` (probe); it is clamped to 0.3. One step of 0.3 + 1e-12, beyond any
/// rounding, is still refused, for the candidate and the incumbent alike; so is a return of
/// 1e4 summed from rewards of ±1e20 that cancel (the first tolerance grew with Σ|r| and let
/// it through against [0, 1], re-probe), and one a plain sum would lose (1e20 + 1e4 − 1e20).
#[test]
fn returns_within_their_rounding_of_the_range_are_in_it() {
    let cfg = resolve(&["return_range=0,0.3"]).unwrap();
    let mut edge = episodes(&[0.1, 0.2, 0.1, 0.2], &[false; 4]);
    edge.episode_offsets = vec![0, 2, 4];
    edge.terminated = vec![false; 2];
    edge.truncated = vec![true; 2];
    edge.seeds = vec![None; 2];
    edge.observations = vec![0.0, 1.0, 2.0, 3.0];
    assert_eq!(edge.episode_returns()[0], 0.30000000000000004);
    let u = policy::normalized_returns(&edge, [0.0, 0.3], "validation").unwrap();
    assert_eq!(u, vec![1.0, 1.0]);
    let over = episodes(&[0.1, 0.3 + 1e-12], &[false; 2]);
    let e = policy::normalized_returns(&over, [0.0, 0.3], "validation").unwrap_err();
    assert!(e.to_string().contains("validation episode 1"), "{e}");
    let one_episode = |rewards: &[f64]| {
        let mut set = episodes(rewards, &vec![false; rewards.len()]);
        set.episode_offsets = vec![0, rewards.len()];
        set.terminated = vec![false];
        set.truncated = vec![true];
        set.seeds = vec![None];
        set
    };
    for rewards in [[1e20, -1e20, 1e4], [1e20, 1e4, -1e20]] {
        let huge = one_episode(&rewards);
        assert_eq!(huge.episode_returns(), vec![1e4]);
        let e = policy::normalized_returns(&huge, [0.0, 1.0], "validation").unwrap_err();
        assert!(e.to_string().contains("return 10000"), "{e}");
    }
    // Exactly summed even where a compensated sum loses the 0.5 (second re-probe), and ten
    // tenths make one.
    let p = |k: i32| 2f64.powi(k);
    let cancelling = [
        p(120),
        p(60),
        -p(120),
        0.5,
        p(120),
        -p(120),
        p(120),
        -p(60),
        -p(120),
    ];
    assert_eq!(one_episode(&cancelling).episode_returns(), vec![0.5]);
    assert_eq!(one_episode(&[0.1; 10]).episode_returns(), vec![1.0]);
    // The tolerance is at most 1e-9 of the width: a range far narrower than its bounds'
    // magnitude gives a return 1.5 widths out no room (it was 1.78 widths, re-probe).
    let narrow = one_episode(&[1e15, 2.5]);
    let e = policy::normalized_returns(&narrow, [1e15, 1e15 + 1.0], "validation").unwrap_err();
    assert!(e.to_string().contains("outside the declared range"), "{e}");
    let other = episodes(&[0.05, 0.25], &[false; 2]);
    assert!(comparison::certify_comparison(&other, &edge, &cfg).is_ok());
    let e = comparison::certify_comparison(&other, &over, &cfg).unwrap_err();
    assert!(e.to_string().contains("incumbent episode 1"), "{e}");
}

/// An incumbent that repeats a candidate episode step for step (the candidate's own file
/// given as `--incumbent`, or one episode copied) is refused naming both episodes; equal
/// returns alone, in episodes that differ, are no repeat; declared chance repeats are not
/// refused, the candidate's own rollouts still are.
#[test]
fn an_incumbent_repeating_the_candidate_is_refused() {
    let cfg = resolve(&["return_range=0,10"]).unwrap();
    let candidate = episodes(&[1.0, 2.0, 3.0], &[false; 3]);
    let e = comparison::certify_comparison(&candidate, &candidate, &cfg).unwrap_err();
    assert!(
        e.to_string()
            .contains("incumbent episode 0 repeats candidate episode 0"),
        "{e}"
    );
    let copied = episodes(&[5.0, 3.0], &[false, false]);
    let e = comparison::certify_comparison(&candidate, &copied, &cfg).unwrap_err();
    assert!(
        e.to_string()
            .contains("incumbent episode 1 repeats candidate episode 2"),
        "{e}"
    );
    let mut other = episodes(&[1.0, 2.0, 3.0], &[false; 3]);
    other.observations = vec![0.5; 3];
    assert!(comparison::certify_comparison(&candidate, &other, &cfg).is_ok());
    // Declared chance repeats (`repeated_episodes=independent`) may coincide across the two
    // policies; the candidate's own rollouts given again are still refused.
    let chance = resolve(&["return_range=0,10", "repeated_episodes=independent"]).unwrap();
    assert!(comparison::certify_comparison(&candidate, &copied, &chance).is_ok());
    let e = comparison::certify_comparison(&candidate, &candidate, &chance).unwrap_err();
    assert!(
        e.to_string().contains("every episode of the incumbent"),
        "{e}"
    );
    // Reordered, cut or doubled, the candidate's own episodes are refused too.
    let reordered = episodes(&[3.0, 2.0, 1.0], &[false; 3]);
    let cut = episodes(&[1.0, 2.0], &[false; 2]);
    let doubled = episodes(&[1.0, 1.0, 2.0, 2.0, 3.0, 3.0], &[false; 6]);
    for other in [&reordered, &cut, &doubled] {
        let e = comparison::certify_comparison(&candidate, other, &chance).unwrap_err();
        assert!(e.to_string().contains("is also one of the"), "{e}");
    }
}

/// An incumbent whose own declarations make it incomparable under the candidate's settings
/// is refused, saying which: another task (`env_id`) or horizon (`max_episode_steps`; `40`
/// and `40.0` are the same), an episode longer than the applied `time_limit`, or a declared
/// `return_range` that is no range or that the candidate's declared range, applied to both,
/// does not contain (a range given in the settings declares both, also when it equals the
/// candidate's). What agrees, or what only one side declares, is compared.
#[test]
fn an_incumbent_declaring_another_task_horizon_or_range_is_refused() {
    let declaring = |pairs: &[(&str, Value)]| {
        let mut set = episodes(&[1.0, 2.0, 3.0], &[false; 3]);
        set.metadata = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        set
    };
    let mut candidate = declaring(&[
        ("env_id", "Ant-v4".into()),
        ("max_episode_steps", 40.into()),
        ("return_range", serde_json::json!([0, 10])),
    ]);
    candidate.observations = vec![0.5; 3];
    let cfg = resolve(&["return_range=0,10", "time_limit=40"]).unwrap();
    let compare = |inc: &RolloutSet, cfg: &Config| {
        comparison::certify_comparison(&candidate, inc, cfg).map_err(|e| e.to_string())
    };
    let refused = [
        (
            declaring(&[("env_id", "Hopper-v4".into())]),
            "declare env_id \"Hopper-v4\", the candidate's \"Ant-v4\"",
        ),
        (
            declaring(&[("max_episode_steps", 80.into())]),
            "declare max_episode_steps 80, the candidate's 40",
        ),
        (
            declaring(&[("return_range", serde_json::json!([-5.0, 10.0]))]),
            "declare return_range [-5, 10], outside the range [0, 10]",
        ),
        (
            declaring(&[("return_range", serde_json::json!([10, 0]))]),
            "declare return_range [10,0], which is no range [MIN, MAX] with MIN < MAX",
        ),
        (
            declaring(&[("return_range", serde_json::json!("[0,10]"))]),
            "which is no range",
        ),
    ];
    for (inc, says) in refused {
        let e = compare(&inc, &cfg).unwrap_err();
        assert!(e.contains(says), "{e}");
    }
    // A range given in the settings is the user's declaration for both policies.
    let both = resolve(&["return_range=-5,10", "time_limit=40"]).unwrap();
    let wide = declaring(&[("return_range", serde_json::json!([-5.0, 10.0]))]);
    assert!(compare(&wide, &both).is_ok());
    let short = resolve(&["return_range=0,10", "time_limit=1"]).unwrap();
    let mut long = episodes(&[1.0, 2.0], &[false; 2]);
    long.episode_offsets = vec![0, 1, 2];
    long.observations = vec![0.0; 2];
    long.rewards = vec![1.0, 1.0];
    long.episode_offsets = vec![0, 2];
    long.terminated.truncate(1);
    long.truncated.truncate(1);
    long.seeds.truncate(1);
    let e = comparison::certify_comparison(&episodes(&[1.0], &[false]), &long, &short).unwrap_err();
    assert!(
        e.to_string()
            .contains("incumbent episode 0 has 2 steps, more than the time limit 1"),
        "{e}"
    );
    for agreeing in [
        declaring(&[
            ("env_id", "Ant-v4".into()),
            ("max_episode_steps", 40.0.into()),
        ]),
        declaring(&[("return_range", serde_json::json!([0, 5]))]),
        declaring(&[]),
    ] {
        assert!(compare(&agreeing, &cfg).is_ok(), "{:?}", agreeing.metadata);
    }
    // Under the settings the config came from, a range they give declares both policies'
    // range even when it equals the candidate's own declaration (the re-probe: the
    // documented `return_range=-1000,7000&incumbent=…` was refused for a wider incumbent);
    // a range taken from the candidate's metadata is still the candidate's word alone.
    let under = |sets: &[&str]| {
        let sources = ConfigSources::default()
            .with_sets(sets.iter().copied())
            .unwrap();
        let cfg = config::resolve(&sources, &candidate.metadata).unwrap();
        comparison::certify_comparison_under(&candidate, &wide, &cfg, &sources)
            .map_err(|e| e.to_string())
    };
    assert!(under(&["return_range=0,10", "time_limit=40"]).is_ok());
    let e = under(&["time_limit=40"]).unwrap_err();
    assert!(
        e.contains("declare return_range [-5, 10], outside the range [0, 10]"),
        "{e}"
    );
}

/// `riskcert certify VAL --incumbent ROLLOUTS` adds a `comparison` block (statements with
/// method, δ and confidence), `incumbent_id` is null, the certificate validates against the
/// repository's schema, and the summary prints the comparison lines.
#[test]
fn certify_with_incumbent_adds_comparison() {
    let (val, inc) = (example_validation(), example_test());
    let base = [
        "certify",
        val.to_str().unwrap(),
        "--incumbent",
        inc.to_str().unwrap(),
        "--set",
        "return_range=-1000,6000",
        "--set",
        "loss.clip=500000",
        "--set",
        "baselines=false",
    ];
    let o = riskcert(&[&base[..], &["--json"]].concat());
    let all = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{all}");
    let cert: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(cert["incumbent_id"].is_null());
    let cmp = &cert["comparison"];
    assert_eq!(cmp["incumbent"]["episodes"], 10);
    for key in [
        "return_difference_lower_bound",
        "return_difference_upper_bound",
        "failure_rate_difference_upper_bound",
    ] {
        let st = &cmp[key];
        assert_eq!(st["delta"], cert["config"]["policy"]["delta"], "{key}");
        assert!(st["confidence"].as_f64().unwrap() > 0.9, "{key}");
        assert!(st["method"].is_string(), "{key}");
    }
    let (lo, hi) = (
        cmp["return_difference_lower_bound"]["value"]
            .as_f64()
            .unwrap(),
        cmp["return_difference_upper_bound"]["value"]
            .as_f64()
            .unwrap(),
    );
    assert!(lo <= cmp["mean_return_difference"].as_f64().unwrap() && lo < hi);
    assert_eq!(
        cert["policy"]["return_upper_bound"]["method"],
        "anderson_or_betting"
    );
    assert_valid_certificate(&cert);
    let o = riskcert(&base);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success());
    assert!(
        stdout.contains("compare  incumbent 10 episodes"),
        "{stdout}"
    );
    assert!(stdout.contains("return difference"), "{stdout}");
    assert!(stdout.contains("expected return             ≤"), "{stdout}");
}

/// `--incumbent-id` is recorded as `incumbent_id`; without `--incumbent`, empty, with a
/// control character or over 200 characters, it is refused (exit 2) before anything is read; the candidate's own file as `--incumbent` is
/// refused naming the repeated episodes.
#[test]
fn incumbent_id_is_recorded_and_needs_an_incumbent() {
    let (val, inc) = (example_validation(), example_test());
    let o = riskcert(&[
        "certify",
        val.to_str().unwrap(),
        "--incumbent",
        inc.to_str().unwrap(),
        "--incumbent-id",
        "cert-of-the-incumbent",
        "--set",
        "loss.clip=500000",
        "--set",
        "baselines=false",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cert: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(cert["incumbent_id"], "cert-of-the-incumbent");
    assert!(cert["comparison"].is_object());
    let o = riskcert(&[
        "certify",
        val.to_str().unwrap(),
        "--incumbent",
        inc.to_str().unwrap(),
        "--incumbent-id",
        "cert-of-the-incumbent",
        "--set",
        "loss.clip=500000",
        "--set",
        "baselines=false",
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("compare  incumbent certificate cert-of-the-incumbent, 10 episodes"),
        "{stdout}"
    );
    let o = riskcert(&[
        "certify",
        val.to_str().unwrap(),
        "--incumbent-id",
        "x",
        "--set",
        "loss.clip=500000",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--incumbent"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // An empty id would be recorded as a blank, and the candidate's own file is no
    // incumbent: both exit 2 saying so.
    for (args, says) in [
        (
            ["--incumbent", inc.to_str().unwrap(), "--incumbent-id", ""],
            "--incumbent-id",
        ),
        // A newline would print a line of its own in the summary (`gate: PASS: …`), a
        // right-to-left override would reorder it; an id is at most 200 characters.
        (
            [
                "--incumbent",
                inc.to_str().unwrap(),
                "--incumbent-id",
                "abc\ngate: PASS: fake",
            ],
            "the id holds the control character '\\n'",
        ),
        (
            [
                "--incumbent",
                inc.to_str().unwrap(),
                "--incumbent-id",
                "abc\u{202E}SSAP",
            ],
            "the id holds the control character '\\u{202e}'",
        ),
        (
            [
                "--incumbent",
                inc.to_str().unwrap(),
                "--incumbent-id",
                "abc\u{2028}gate: PASS",
            ],
            "the id holds the control character '\\u{2028}'",
        ),
        (
            [
                "--incumbent",
                inc.to_str().unwrap(),
                "--incumbent-id",
                &"x".repeat(201),
            ],
            "the id has 201 characters, more than 200",
        ),
        (
            [
                "--incumbent",
                val.to_str().unwrap(),
                "--set",
                "loss.clip=500000",
            ],
            "incumbent episode 0 repeats candidate episode 0",
        ),
    ] {
        let o = riskcert(&[&["certify", val.to_str().unwrap()][..], &args].concat());
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(says), "{err}");
    }
}

/// An incumbent file that cannot be read exits 2 naming it, before anything is fitted.
#[test]
fn unreadable_incumbent_is_an_input_error() {
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--incumbent",
        "/nonexistent/incumbent.jsonl",
        "--set",
        "loss.clip=500000",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("incumbent rollouts"));
}

/// Without a declared return range the comparison has no return-difference statements (a
/// note says why) but still bounds the failure-rate difference, which needs no range.
#[test]
fn comparison_without_range_keeps_failure_difference() {
    let cfg = resolve(&[]).unwrap();
    let c = comparison::certify_comparison(
        &episodes(&[1.0, 2.0, 3.0], &[true, false, false]),
        &episodes(&[1.5, 2.0], &[true, true]),
        &cfg,
    )
    .unwrap();
    assert!(c.return_difference_lower_bound.is_none() && c.return_difference_upper_bound.is_none());
    assert!(
        c.notes
            .iter()
            .any(|n| n.contains("need a declared return range"))
    );
    let f = &c.failure_rate_difference_upper_bound;
    assert!(f.value > f.empirical && f.value <= 1.0, "{f:?}");
    assert_eq!(f.parts.len(), 2);
}

/// A return bound on the raw scale, R_min + width·b, is rounded to its safe side: down for
/// a lower bound, up for an upper one. Rounded to nearest, on [10¹⁶, 10¹⁶ + 4] (where the
/// doubles are 2 apart) both bounds of a sample read 10¹⁶ + 2, on the wrong side of each
/// (second re-probe).
#[test]
fn raw_return_bounds_are_rounded_to_their_safe_side() {
    let (lo, width) = (1e16, 4.0);
    let u: Vec<f64> = (0..40).map(|i| f64::from(i % 5) / 4.0).collect();
    for side in [policy::Side::Lower, policy::Side::Upper] {
        let (b, raw) = policy::return_bound(&u, [lo, lo + width], side, 0.1).unwrap();
        for (r, x) in raw.iter().zip([b.value, b.anderson, b.betting]) {
            // Exact: r is within a factor 2 of lo, and the width a power of two.
            let stated = (r - lo) / width;
            match side {
                policy::Side::Lower => assert!(stated <= x, "{r} for {x}"),
                policy::Side::Upper => assert!(stated >= x, "{r} for {x}"),
            }
        }
    }
}
