//! Tests for `bounds`: every case of `../shared/vectors/bounds.json` and `bounds-v2.json`,
//! the repository's own `tests/vectors/policy-bounds.json`, plus coverage checks.

use riskcert::bounds::{self, Segments, StageInput, StageMeasure};
use serde_json::Value;

use crate::support::rng::SplitMix;
use crate::support::shared_file;

fn close(got: f64, want: f64) -> bool {
    (got - want).abs() <= 1e-12 || (got - want).abs() <= 1e-9 * want.abs()
}

fn f(case: &Value, key: &str) -> f64 {
    case[key]
        .as_f64()
        .unwrap_or_else(|| panic!("case lacks {key}: {case}"))
}

fn u(case: &Value, key: &str) -> usize {
    case[key]
        .as_u64()
        .unwrap_or_else(|| panic!("case lacks {key}: {case}")) as usize
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// Every reference case of bounds.json is reproduced to 1e-9 relative (1e-12 absolute),
/// and every function kind in the file is covered (an unknown kind fails the test).
///
/// The PAC-Bayes kinds (`pac_bayes_kl`, `split_kl_excess`, `recursive`) of that v0.1 file
/// were computed with ln(2√n/δ); since v0.2 uses Maurer's ln(ξ(n)/δ), for them this test
/// checks that the new value is never larger, and [`xi_recomputed_vectors`] checks the exact
/// new values (recomputed in Python from the same inputs).
#[test]
fn reference_vectors() {
    let Some(path) = shared_file("vectors/bounds.json") else {
        return;
    };
    let doc: Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let cases = doc["cases"].as_array().unwrap();
    assert!(cases.len() >= 40, "expected the full vector file");
    let mut checked = 0;
    for c in cases {
        let name = c["fn"].as_str().unwrap();
        let superseded = matches!(name, "pac_bayes_kl" | "split_kl_excess" | "recursive");
        let got: Vec<f64> = match name {
            "kl" => vec![bounds::kl(f(c, "q"), f(c, "p")).unwrap()],
            "kl_inv_upper" => vec![bounds::kl_inv_upper(f(c, "q"), f(c, "eps")).unwrap()],
            "kl_inv_lower" => vec![bounds::kl_inv_lower(f(c, "q"), f(c, "eps")).unwrap()],
            "pac_bayes_kl" => pac_bayes_case(c),
            "mc_upper" => vec![bounds::mc_upper(f(c, "emp"), u(c, "m"), f(c, "delta")).unwrap()],
            "split_kl_excess" => {
                let seg = Segments::excess(f(c, "gamma")).unwrap();
                let comps = seg.components(&floats(&c["deltas"]));
                for (a, b) in comps.iter().zip(floats(&c["components"])) {
                    assert!(close(*a, b), "components {a} vs {b}");
                }
                split_kl_case(c)
            }
            "recursive" => recursive_case(c),
            "mean_lower_kl" => {
                vec![bounds::mean_lower_kl(f(c, "mean"), u(c, "n"), f(c, "delta")).unwrap()]
            }
            "mean_lower_hoeffding" => {
                vec![bounds::mean_lower_hoeffding(f(c, "mean"), u(c, "n"), f(c, "delta")).unwrap()]
            }
            other => panic!("bounds.json has a case kind this test does not know: {other}"),
        };
        let want = expected(c);
        assert_eq!(got.len(), want.len(), "{c}");
        for (g, w) in got.iter().zip(&want) {
            if superseded {
                assert!(
                    *g <= *w + 1e-12,
                    "{name}: ξ(n) bound {g:e} above the 2√n one {w:e}"
                );
            } else {
                assert!(close(*g, *w), "{name}: got {g:e}, expected {w:e} in {c}");
            }
        }
        checked += 1;
    }
    assert_eq!(checked, cases.len());
}

fn pac_bayes_case(c: &Value) -> Vec<f64> {
    vec![bounds::pac_bayes_kl(f(c, "emp"), f(c, "kl"), u(c, "n"), f(c, "delta")).unwrap()]
}

fn split_kl_case(c: &Value) -> Vec<f64> {
    let seg = Segments::excess(f(c, "gamma")).unwrap();
    let comps = floats(&c["components"]);
    vec![bounds::split_kl(&comps, &seg, f(c, "kl"), u(c, "n"), f(c, "delta")).unwrap()]
}

fn recursive_case(c: &Value) -> Vec<f64> {
    let gamma = f(c, "gamma");
    let stages: Vec<StageInput> = c["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| StageInput {
            measure: match s.get("emp") {
                // The vectors' recursion has no MC correction (δ_mc = None): no draw pairs.
                Some(e) => StageMeasure::Loss {
                    loss: e.as_f64().unwrap(),
                    pairs: None,
                },
                None => StageMeasure::Excess {
                    components: floats(&s["components"]),
                    pairs: None,
                },
            },
            kl: f(s, "kl"),
            n: u(s, "n"),
            draws: u(s, "n"),
        })
        .collect();
    let seg = Segments::excess(gamma).unwrap();
    bounds::recursive(&stages, gamma, &seg, f(c, "delta"), None)
        .unwrap()
        .iter()
        .map(|s| s.b_t)
        .collect()
}

fn expected(c: &Value) -> Vec<f64> {
    match &c["expected"] {
        Value::Array(_) => floats(&c["expected"]),
        v => vec![v.as_f64().unwrap()],
    }
}

fn assert_all_close(name: &str, got: &[f64], c: &Value) {
    let want = expected(c);
    assert_eq!(got.len(), want.len(), "{c}");
    for (g, w) in got.iter().zip(&want) {
        assert!(close(*g, *w), "{name}: got {g:e}, expected {w:e} in {c}");
    }
}

/// Every case of bounds-v2.json (Maurer's ξ(n), PAC-Bayes-kl with ln(ξ(n)/δ), the kl-Chernoff
/// test-set bound, Anderson's lower bound) is reproduced to 1e-9 relative (1e-12 absolute);
/// every kind is covered (an unknown kind fails the test).
#[test]
fn reference_vectors_v2() {
    let Some(path) = shared_file("vectors/bounds-v2.json") else {
        return;
    };
    let doc: Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let cases = doc["cases"].as_array().unwrap();
    assert!(cases.len() >= 20, "expected the full vector file");
    for c in cases {
        let name = c["fn"].as_str().unwrap();
        let got = match name {
            "xi" => vec![bounds::xi(u(c, "n")).unwrap()],
            "pac_bayes_kl_xi" => pac_bayes_case(c),
            "mean_upper_chernoff" => {
                vec![bounds::mean_upper_chernoff(f(c, "emp"), u(c, "n"), f(c, "delta")).unwrap()]
            }
            "mean_lower_anderson" => {
                vec![bounds::mean_lower_anderson(&floats(&c["x"]), f(c, "delta")).unwrap()]
            }
            other => panic!("bounds-v2.json has a case kind this test does not know: {other}"),
        };
        assert_all_close(name, &got, c);
    }
}

/// The repository's own vectors (tests/vectors/policy-bounds.json, written by
/// tests/vectors/policy_bounds.py): the v0.1 PAC-Bayes cases recomputed with ln(ξ(n)/δ) are
/// reproduced to 1e-9 relative, and each is below its old 2√n value.
#[test]
fn xi_recomputed_vectors() {
    let doc = repo_vectors();
    let cases = doc["xi_cases"].as_array().unwrap();
    assert!(cases.len() >= 9, "expected the v0.1 PAC-Bayes cases");
    for c in cases {
        let name = c["fn"].as_str().unwrap();
        let got = match name {
            "pac_bayes_kl" => pac_bayes_case(c),
            "split_kl_excess" => split_kl_case(c),
            "recursive" => recursive_case(c),
            other => panic!("xi_cases has a case kind this test does not know: {other}"),
        };
        assert_all_close(name, &got, c);
        let old = match &c["v1_expected"] {
            Value::Array(_) => floats(&c["v1_expected"]),
            v => vec![v.as_f64().unwrap()],
        };
        for (g, o) in got.iter().zip(old) {
            assert!(*g < o, "{name}: {g} not below the 2√n value {o}");
        }
    }
}

/// tests/vectors/policy-bounds.json (always present: it is part of the repository).
fn repo_vectors() -> Value {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/vectors/policy-bounds.json");
    serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap()
}

/// The kl-Chernoff lower bound, Clopper–Pearson and the CVaR bound each hold with
/// frequency ≥ 1 − δ over 2,000 seeded repeats on Bernoulli/Beta-like data with known
/// truth (a 3-σ binomial slack is allowed for the finite number of repeats).
#[test]
fn policy_bounds_cover_at_nominal_rate() {
    let (reps, n, delta) = (2000usize, 40usize, 0.1);
    let mut rng = SplitMix(42);
    let (p_true, mean_true) = (0.3, 0.6);
    // X = U^{2/3} has mean 1/(1 + 2/3) = 0.6 on [0, 1].
    let (mut miss_mean, mut miss_cp, mut miss_cvar) = (0, 0, 0);
    // CVaR_0.2 of X = U^{2/3}: mean of the top 20 %: (1/0.2) ∫_{0.8}^1 u^{2/3} du.
    let cvar_true = (1.0 - 0.8f64.powf(5.0 / 3.0)) / (5.0 / 3.0) / 0.2;
    for _ in 0..reps {
        let xs: Vec<f64> = (0..n).map(|_| rng.unit().powf(2.0 / 3.0)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        if bounds::mean_lower_kl(mean, n, delta).unwrap() > mean_true {
            miss_mean += 1;
        }
        let k = (0..n).filter(|_| rng.unit() < p_true).count();
        if bounds::clopper_pearson_upper(k, n, delta).unwrap() < p_true {
            miss_cp += 1;
        }
        if bounds::cvar_upper(&xs, 0.2, 1.0, delta).unwrap() < cvar_true {
            miss_cvar += 1;
        }
    }
    let allowed =
        (reps as f64 * delta + 3.0 * (reps as f64 * delta * (1.0 - delta)).sqrt()) as usize;
    assert!(
        miss_mean <= allowed,
        "mean lower bound missed {miss_mean}/{reps}"
    );
    assert!(
        miss_cp <= allowed,
        "Clopper–Pearson missed {miss_cp}/{reps}"
    );
    assert!(miss_cvar <= allowed, "CVaR bound missed {miss_cvar}/{reps}");
    eprintln!(
        "misses out of {reps}: mean {miss_mean}, Clopper–Pearson {miss_cp}, CVaR {miss_cvar} (allowed {allowed})"
    );
    // Clopper–Pearson is exact, so it must miss sometimes (it is not valid by being trivial).
    assert!(
        miss_cp > 0,
        "Clopper–Pearson never misses: suspiciously loose"
    );
}

/// Every mean-bound case of tests/vectors/policy-bounds.json (Anderson's lower/upper bound,
/// the one-sided hedged-capital betting lower/upper bound, on seeded synthetic samples and on
/// the Ant fixture's returns normalized by [0, 8000]) and every exact Clopper–Pearson lower
/// bound is reproduced to 1e-9 relative (1e-12 absolute); the combined bounds are the
/// tighter of the two parts at δ/2.
#[test]
fn mean_bound_vectors() {
    let doc = repo_vectors();
    let cases = doc["mean_cases"].as_array().unwrap();
    assert!(cases.len() >= 10, "expected the mean cases");
    for c in cases {
        let (xs, delta) = (floats(&c["x"]), f(c, "delta"));
        let name = c["name"].as_str().unwrap();
        let got = [
            (
                "mean_lower_anderson",
                bounds::mean_lower_anderson(&xs, delta).unwrap(),
            ),
            (
                "mean_upper_anderson",
                bounds::mean_upper_anderson(&xs, delta).unwrap(),
            ),
            (
                "mean_lower_betting",
                bounds::mean_lower_betting(&xs, delta).unwrap(),
            ),
            (
                "mean_upper_betting",
                bounds::mean_upper_betting(&xs, delta).unwrap(),
            ),
        ];
        for (kind, g) in got {
            let w = f(c, kind);
            assert!(
                close(g, w),
                "{kind} on {name} at δ={delta}: got {g:e}, expected {w:e}"
            );
        }
        let lo = bounds::mean_lower_bound(&xs, delta).unwrap();
        let a = bounds::mean_lower_anderson(&xs, delta / 2.0).unwrap();
        let b = bounds::mean_lower_betting(&xs, delta / 2.0).unwrap();
        assert_eq!((lo.value, lo.anderson, lo.betting), (a.max(b), a, b));
        let hi = bounds::mean_upper_bound(&xs, delta).unwrap();
        assert!(hi.value == hi.anderson.min(hi.betting) && hi.value >= lo.value);
    }
    for c in doc["clopper_pearson_lower_cases"].as_array().unwrap() {
        let g = bounds::clopper_pearson_lower(u(c, "k"), u(c, "n"), f(c, "delta")).unwrap();
        assert!(
            close(g, f(c, "expected")),
            "Clopper–Pearson lower {g:e} in {c}"
        );
    }
}

/// Counts of misses of a lower and an upper bound over seeded repeats.
#[derive(Default, Debug)]
struct Misses {
    lower: usize,
    upper: usize,
}

/// A test distribution: name, true mean, and the map from a uniform draw to a sample.
type Dist = (&'static str, f64, fn(f64) -> f64);

/// Binomial allowance for `reps` repeats at miss probability ≤ δ: δ·reps + 3σ.
fn allowed(reps: usize, delta: f64) -> usize {
    (reps as f64 * delta + 3.0 * (reps as f64 * delta * (1.0 - delta)).sqrt()) as usize
}

/// Anderson's, the betting and the combined mean bounds (lower and upper) and the exact
/// Clopper–Pearson lower bound each miss the true mean (rate) in at most δ·reps + 3σ of 1,500
/// seeded repeats at δ = 0.1, on three distributions with known mean: X = U^{2/3} (mean 0.6),
/// X = U³ (mean 1/4, skewed) and Bernoulli(0.3). The betting bounds must miss at least once
/// on some distribution (a bound that never misses at δ = 0.1 would be suspiciously loose).
#[test]
fn mean_bounds_cover_at_nominal_rate() {
    let (reps, n, delta) = (1500usize, 40usize, 0.1);
    let dists: [Dist; 3] = [
        ("U^(2/3)", 0.6, |u| u.powf(2.0 / 3.0)),
        ("U^3", 0.25, |u| u.powi(3)),
        ("Bernoulli(0.3)", 0.3, |u| if u < 0.3 { 1.0 } else { 0.0 }),
    ];
    let limit = allowed(reps, delta);
    let mut betting_misses = 0;
    for (seed, (name, mean, draw)) in dists.iter().enumerate() {
        let mut rng = SplitMix(1000 + seed as u64);
        let (mut and, mut bet, mut comb) =
            (Misses::default(), Misses::default(), Misses::default());
        let mut cp_lower = 0;
        for _ in 0..reps {
            let xs: Vec<f64> = (0..n).map(|_| draw(rng.unit())).collect();
            let count = |m: &mut Misses, lo: f64, hi: f64| {
                m.lower += usize::from(lo > *mean);
                m.upper += usize::from(hi < *mean);
            };
            count(
                &mut and,
                bounds::mean_lower_anderson(&xs, delta).unwrap(),
                bounds::mean_upper_anderson(&xs, delta).unwrap(),
            );
            count(
                &mut bet,
                bounds::mean_lower_betting(&xs, delta).unwrap(),
                bounds::mean_upper_betting(&xs, delta).unwrap(),
            );
            count(
                &mut comb,
                bounds::mean_lower_bound(&xs, delta).unwrap().value,
                bounds::mean_upper_bound(&xs, delta).unwrap().value,
            );
            if *name == "Bernoulli(0.3)" {
                let k = xs.iter().filter(|&&x| x == 1.0).count();
                cp_lower += usize::from(bounds::clopper_pearson_lower(k, n, delta).unwrap() > 0.3);
            }
        }
        eprintln!(
            "{name}: misses of {reps} (allowed {limit}): anderson {and:?}, betting {bet:?}, combined {comb:?}, CP lower {cp_lower}"
        );
        for (what, m) in [("anderson", &and), ("betting", &bet), ("combined", &comb)] {
            assert!(
                m.lower <= limit && m.upper <= limit,
                "{what} on {name}: {m:?} > {limit}"
            );
        }
        assert!(
            cp_lower <= limit,
            "Clopper–Pearson lower on {name}: {cp_lower}"
        );
        betting_misses += bet.lower + bet.upper;
    }
    assert!(
        betting_misses > 0,
        "the betting bounds never miss: suspiciously loose"
    );
}

/// The paired MC correction (`bounds::mc::mc_upper_paired`) holds over 2,000 seeded repeats
/// of 2,000 units × 4 draws
/// at δ_mc = 0.2: its value, and its empirical Bernstein part alone (valid at δ_mc/2), miss
/// the exact mean of the unit means in at most δ·reps + 3σ of them, on independent but not
/// identically distributed draws (every unit has its own mean): spread draws X = 2μ_i·U,
/// near-constant draws X = μ_i + 0.001(U − ½), and rare spikes X = 1{U < μ_i}. Where the
/// draws barely differ, the correction must be well under the kl bound's (the Bernstein branch
/// is the one that works), so the coverage count is about that branch.
#[test]
fn paired_mc_correction_covers_at_nominal_rate() {
    use riskcert::bounds::mc::{draw_pairs, mc_upper_paired};
    let (reps, units, m, delta_mc) = (2000usize, 2000usize, 4usize, 0.2);
    type Draw = fn(f64, f64) -> f64;
    let cases: [(&str, Draw); 3] = [
        ("spread", |mu, u| 2.0 * mu * u),
        ("near-constant", |mu, u| mu + 0.001 * (u - 0.5)),
        ("spikes", |mu, u| if u < mu { 1.0 } else { 0.0 }),
    ];
    for (seed, (name, draw)) in cases.iter().enumerate() {
        let mut rng = SplitMix(7000 + seed as u64);
        let (mut misses, mut bernstein_misses) = (0, 0);
        let (mut slack, mut kl_slack) = (0.0, 0.0);
        for _ in 0..reps {
            let mu: Vec<f64> = (0..units).map(|_| 0.02 + 0.03 * rng.unit()).collect();
            let truth = mu.iter().sum::<f64>() / units as f64;
            // values[d·units + i]: draw d of unit i.
            let values: Vec<f64> = (0..m)
                .flat_map(|_| mu.clone())
                .map(|mu_i| draw(mu_i, rng.unit()))
                .collect();
            let mean = values.iter().sum::<f64>() / values.len() as f64;
            let pairs = draw_pairs(&values, units);
            assert_eq!(pairs.map(|p| p.pairs), Some(units * m / 2));
            let c = mc_upper_paired(mean, values.len(), pairs, delta_mc).unwrap();
            misses += usize::from(c.value < truth);
            bernstein_misses += usize::from(c.bernstein.unwrap() < truth);
            slack += c.value - mean;
            kl_slack += bounds::mc_upper(mean, values.len(), delta_mc).unwrap() - mean;
        }
        assert!(
            misses <= allowed(reps, delta_mc),
            "{name}: {misses} misses of {reps}"
        );
        assert!(
            bernstein_misses <= allowed(reps, delta_mc / 2.0),
            "{name}: Bernstein alone {bernstein_misses} misses of {reps}"
        );
        eprintln!(
            "{name}: {misses} misses ({bernstein_misses} of the Bernstein part) of {reps}; mean slack {:.2e} (kl alone {:.2e})",
            slack / reps as f64,
            kl_slack / reps as f64
        );
        if *name == "near-constant" {
            assert!(slack < 0.3 * kl_slack, "{name}: {slack} vs kl {kl_slack}");
        }
    }
}
