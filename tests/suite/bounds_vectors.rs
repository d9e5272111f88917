//! Tests for `bounds`: every case of `../shared/vectors/bounds.json`, plus coverage checks.

use riskcert::bounds::{self, Segments, StageInput, StageMeasure};
use serde_json::Value;

use crate::common::shared_file;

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
        let got: Vec<f64> = match name {
            "kl" => vec![bounds::kl(f(c, "q"), f(c, "p")).unwrap()],
            "kl_inv_upper" => vec![bounds::kl_inv_upper(f(c, "q"), f(c, "eps")).unwrap()],
            "kl_inv_lower" => vec![bounds::kl_inv_lower(f(c, "q"), f(c, "eps")).unwrap()],
            "pac_bayes_kl" => {
                vec![
                    bounds::pac_bayes_kl(f(c, "emp"), f(c, "kl"), u(c, "n"), f(c, "delta"))
                        .unwrap(),
                ]
            }
            "mc_upper" => vec![bounds::mc_upper(f(c, "emp"), u(c, "m"), f(c, "delta")).unwrap()],
            "split_kl_excess" => {
                let seg = Segments::excess(f(c, "gamma")).unwrap();
                let comps = seg.components(&floats(&c["deltas"]));
                for (a, b) in comps.iter().zip(floats(&c["components"])) {
                    assert!(close(*a, b), "components {a} vs {b}");
                }
                vec![bounds::split_kl(&comps, &seg, f(c, "kl"), u(c, "n"), f(c, "delta")).unwrap()]
            }
            "recursive" => {
                let gamma = f(c, "gamma");
                let stages: Vec<StageInput> = c["stages"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|s| StageInput {
                        measure: match s.get("emp") {
                            Some(e) => StageMeasure::Loss {
                                loss: e.as_f64().unwrap(),
                            },
                            None => StageMeasure::Excess {
                                components: floats(&s["components"]),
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
            "mean_lower_kl" => {
                vec![bounds::mean_lower_kl(f(c, "mean"), u(c, "n"), f(c, "delta")).unwrap()]
            }
            "mean_lower_hoeffding" => {
                vec![bounds::mean_lower_hoeffding(f(c, "mean"), u(c, "n"), f(c, "delta")).unwrap()]
            }
            other => panic!("bounds.json has a case kind this test does not know: {other}"),
        };
        let want: Vec<f64> = match &c["expected"] {
            Value::Array(_) => floats(&c["expected"]),
            v => vec![v.as_f64().unwrap()],
        };
        assert_eq!(got.len(), want.len(), "{c}");
        for (g, w) in got.iter().zip(&want) {
            assert!(close(*g, *w), "{name}: got {g:e}, expected {w:e} in {c}");
        }
        checked += 1;
    }
    assert_eq!(checked, cases.len());
}

/// A tiny deterministic generator (SplitMix64) so the coverage tests need no extra crate.
struct SplitMix(u64);

impl SplitMix {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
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
        let xs: Vec<f64> = (0..n).map(|_| rng.next_f64().powf(2.0 / 3.0)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        if bounds::mean_lower_kl(mean, n, delta).unwrap() > mean_true {
            miss_mean += 1;
        }
        let k = (0..n).filter(|_| rng.next_f64() < p_true).count();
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
