//! The default headline (`method=select`): its candidates at declared shares of δ, the
//! holdout network's test-set statement recomputed from the JSON alone, coverage of the
//! holdout candidate and of the selection over seeded repeats, the planning block, the
//! data-free n of the stage objectives (validity review F1) and duplicate episodes (F11).

use riskcert::certify::Certificate;
use riskcert::rollout::RolloutSet;
use serde_json::Value;

use crate::support::synthetic::{
    SMALL, certify_sets, f, linear_reward, make_set, my_kl_inv_upper, run, simple_set, u,
    validity_reward,
};

/// Settings of a small select run at the episode unit (the default method and unit): the
/// shared small settings of `value::SMALL` with `method=select` (later settings win).
fn select() -> Vec<&'static str> {
    let mut sets = SMALL.to_vec();
    sets.extend_from_slice(&["method=select", "seed=3"]);
    sets
}

fn json(c: &Certificate) -> Value {
    serde_json::to_value(c).unwrap()
}

/// The default method of `preset=tight` is `select`; its candidates carry shares of δ and
/// δ_mc that sum to at most δ and δ_mc, exactly one is chosen and it is the smallest; the
/// headline equals it; a test-set candidate's bound is kl⁻¹⁺(L̂, ln(1/δ_k)/n) recomputed
/// with an independent kl inverse from its JSON fields alone; `split` is written out; every
/// candidate's confidence is 1 − δ_k − δ_mc,k; the headline's `union` names the candidates.
#[test]
fn select_headline_is_the_smallest_candidate_and_recomputes() {
    let v = simple_set(40, 12, 21);
    let cert = run(&v, None, &select(), &[]).unwrap();
    let j = json(&cert);
    assert_eq!(j["config"]["method"], "select");
    assert_eq!(f(&j["config"]["split"]), 0.25, "auto split for 40 episodes");
    let vr = &j["value_risk"];
    let cands = vr["candidates"].as_array().expect("candidates");
    let names: Vec<&str> = cands
        .iter()
        .map(|c| c["method"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["holdout", "nr-i", "constant", "recursive"]);
    let (d, dm) = (f(&j["config"]["delta"]), f(&j["config"]["delta_mc"]));
    let sum_d: f64 = cands.iter().map(|c| f(&c["delta"])).sum();
    let sum_dm: f64 = cands.iter().map(|c| f(&c["delta_mc"])).sum();
    assert!(sum_d <= d * (1.0 + 1e-12) && sum_dm <= dm * (1.0 + 1e-12));
    assert!((f(&vr["confidence"]) - (1.0 - d - dm)).abs() < 1e-12);
    let chosen: Vec<&Value> = cands.iter().filter(|c| c["chosen"] == true).collect();
    assert_eq!(chosen.len(), 1);
    let min = cands
        .iter()
        .map(|c| f(&c["bound"]))
        .fold(f64::INFINITY, f64::min);
    assert_eq!(f(&chosen[0]["bound"]), min);
    assert_eq!(f(&vr["bound"]), min);
    assert_eq!(vr["method"], chosen[0]["method"]);
    for c in cands {
        assert!((f(&c["confidence"]) - (1.0 - f(&c["delta"]) - f(&c["delta_mc"]))).abs() < 1e-12);
        assert!(
            vr["union"]
                .as_str()
                .unwrap()
                .contains(c["method"].as_str().unwrap())
        );
        if c["kind"] == "test_set" {
            assert_eq!(
                f(&c["delta_mc"]),
                0.0,
                "a fixed predictor needs no MC correction"
            );
            let n = u(&c["n"]);
            assert_eq!(n, 30, "episodes 10..40 at the episode unit");
            let eps = (1.0 / f(&c["delta"])).ln() / n as f64;
            let mine = my_kl_inv_upper(f(&c["empirical"]), eps);
            assert!(
                (mine - f(&c["bound"])).abs() <= 1e-9 * mine.max(1e-12),
                "{}: recomputed {mine}, printed {}",
                c["method"],
                c["bound"]
            );
        }
    }
    assert!((f(&vr["bound_raw"]) - f(&vr["bound"]) * 20.0).abs() < 1e-9);
}

/// The planning block: the floor (a perfect predictor at the same n and δ) is at most the
/// bound, for a test-set headline it equals 1 − δ_k^{1/n}; the default target is half the
/// headline; the episodes needed to reach it are more than today's, and at that count the
/// same recipe would reach the target; every advice line names its lever.
#[test]
fn planning_block_is_consistent() {
    let v = simple_set(40, 12, 22);
    let cert = run(
        &v,
        None,
        &select(),
        &[
            "selection.holdout=1",
            "selection.nr_i=0",
            "selection.constant=0",
            "selection.recursive=0",
        ],
    )
    .unwrap();
    let j = json(&cert);
    let vr = &j["value_risk"];
    assert_eq!(vr["method"], "holdout");
    let pl = &vr["planning"];
    let (bound, floor) = (f(&vr["bound"]), f(&pl["floor"]));
    let n = u(&pl["n"]);
    let dk = f(&vr["candidates"][0]["delta"]);
    assert!(
        (floor - (1.0 - dk.powf(1.0 / n as f64))).abs() < 1e-9,
        "floor {floor}"
    );
    assert!(floor <= bound);
    assert!((f(&pl["target_raw"]) - 0.5 * f(&vr["bound_raw"])).abs() < 1e-9);
    let needed = pl["episodes_needed"]
        .as_u64()
        .expect("reachable: the loss is small") as usize;
    assert!(needed > 40, "{needed}");
    // At the planned size, the test-set bound at the measured loss reaches the target.
    let n_needed = (n as f64 * needed as f64 / 40.0).round();
    let at = my_kl_inv_upper(f(&vr["empirical"]), (1.0 / dk).ln() / n_needed);
    assert!(at * 20.0 <= f(&pl["target_raw"]) * 1.01, "{at}");
    let levers = pl["levers"].as_array().unwrap();
    assert_eq!(levers.len(), pl["advice"].as_array().unwrap().len());
    assert!(!levers.is_empty());
}

/// Coverage over seeded repeats at the episode unit (δ + δ_mc = 0.3, so an invalid bound
/// would show): the fraction of repeats whose headline lies below its predictor's true risk
/// — estimated by `value_risk.test` on 250 fresh episodes, at the episode unit — stays within
/// δ (+ 3σ) for the holdout candidate alone (deterministic: no δ_mc), and within δ + δ_mc
/// (+ 3σ) for the default selection. Prints the counts.
#[test]
fn holdout_and_selection_cover() {
    let experiments: [(&str, &[&str], f64); 2] = [
        (
            "holdout",
            &[
                "selection.holdout=1",
                "selection.nr_i=0",
                "selection.constant=0",
                "selection.recursive=0",
                "delta=0.3",
                "delta_mc=0.1",
            ],
            0.3,
        ),
        ("select", &["delta=0.2", "delta_mc=0.1"], 0.3),
    ];
    let reps = 24;
    for (name, extra, p) in experiments {
        let mut violations = 0;
        let mut bounds = Vec::new();
        for r in 0..reps {
            let gen_seed = 5000 + r as u64;
            let v = make_set(30, 15, 2, |_| gen_seed, validity_reward);
            let t = make_set(250, 15, 2, |_| gen_seed + 9_000_000, validity_reward);
            let seed = format!("seed={}", 7 * r + 1);
            let mut sets: Vec<&str> = select();
            sets.extend_from_slice(extra);
            sets.extend_from_slice(&["discount=0.0001", "loss.clip=10", &seed]);
            let cert = certify_sets(&v, Some(&t), &sets);
            let vr = &cert.value_risk;
            let test = vr.test.expect("test risk at the unit");
            if vr.bound < test {
                violations += 1;
            }
            bounds.push(vr.bound);
        }
        bounds.sort_by(f64::total_cmp);
        let slack = 3.0 * (p * (1.0 - p) / reps as f64).sqrt();
        eprintln!(
            "coverage [{name}]: {violations}/{reps} repeats with bound < test risk (allowed rate ≤ {:.3}); median bound {:.4}",
            p + slack,
            bounds[reps / 2]
        );
        assert!(
            violations as f64 / reps as f64 <= p + slack,
            "[{name}] {violations}/{reps}"
        );
        assert!(
            bounds[reps / 2] < 0.9,
            "[{name}] vacuous: the test would prove nothing"
        );
    }
}

/// A set whose episode e keeps only its first `lens[e]` steps.
fn with_lengths(set: &RolloutSet, lens: &[usize]) -> RolloutSet {
    let mut out = set.clone();
    out.observations.clear();
    out.actions.clear();
    out.rewards.clear();
    out.episode_offsets = vec![0];
    for (e, &len) in lens.iter().enumerate() {
        let r = set.episode_range(e);
        push_episode(&mut out, set, r.start..r.start + len.min(r.len()));
    }
    out
}

/// Append the steps `r` of `set` to `out` as one more episode (its end flags and seed are
/// the caller's to push).
fn push_episode(out: &mut RolloutSet, set: &RolloutSet, r: std::ops::Range<usize>) {
    out.observations
        .extend_from_slice(&set.observations[r.start * set.obs_dim..r.end * set.obs_dim]);
    out.actions
        .extend_from_slice(&set.actions[r.start * set.act_dim..r.end * set.act_dim]);
    out.rewards.extend_from_slice(&set.rewards[r]);
    out.episode_offsets.push(out.rewards.len());
}

/// Validity review F1: the first statement's posterior ρ_2 (trained on S_2 with a real
/// learning rate) is the prior of stage 3, so its training objective must not read U_3. At
/// the transition unit the objective's n used to be the step count of U_2 = S_2 ∪ S_3,
/// which depends on S_3's episode lengths. Two sets equal on S_1 ∪ S_2 whose S_3 episodes
/// have other lengths now give a bit-identical ρ_2, seen through the stage-2 KL against the
/// (shared) prior; a set that differs inside S_2 changes it (the check is sensitive).
#[test]
fn stage_objective_n_reads_no_later_episode() {
    let base = make_set(30, 20, 2, |_| 77, linear_reward);
    let mut short = vec![20; 30];
    for l in short.iter_mut().skip(20) {
        *l = 6;
    }
    let a = base.clone();
    let b = with_lengths(&base, &short);
    let mut in_s2 = vec![20; 30];
    in_s2[15] = 6;
    let c = with_lengths(&base, &in_s2);
    // The chain's own reads, in the file's order (`certify::order` reads a shuffled order,
    // which depends on every episode; its test is `order::`).
    let sets = [
        "episode_order=given",
        "method=recursive",
        "portions=uniform",
        "stages=3",
        "bound_start=2",
        "sample_unit=transition",
        "train.statement_patience=50",
        "train.early_stopping=false",
    ];
    let kl = |s: &RolloutSet| -> f64 {
        let cert = run(s, None, SMALL, &sets).unwrap();
        cert.value_risk.portions[0].kl
    };
    let (ka, kb, kc) = (kl(&a), kl(&b), kl(&c));
    assert!(
        ka > 0.0,
        "the stage must move for the test to mean anything"
    );
    assert_eq!(
        ka.to_bits(),
        kb.to_bits(),
        "ρ_2 depends on S_3's lengths: {ka} vs {kb}"
    );
    assert_ne!(ka.to_bits(), kc.to_bits(), "a change inside S_2 must show");
}

/// Validity review F11: an episode repeated step for step (within the validation set, or
/// between validation and test) and a repeated declared seed are errors naming both
/// episodes; the message does not tell the submitter to drop one of two chance repeats,
/// but names `repeated_episodes=independent`. Under that declaration (small discrete
/// environments, where independent episodes coincide by nature) the repeats are kept and
/// counted, the certificate assumes `independent_repeats`, and a gate passes it only where
/// it allows that; a repeated seed is still refused.
///
/// A copy whose zeros have the other sign (`-0.0` for `0.0`, in an observation, an action
/// and a reward) is the same episode to the fit and the bounds, and is refused alike.
#[test]
fn duplicate_episodes_are_refused() {
    let v = simple_set(12, 8, 31);
    let dup = with_copy_of(&v, 2);
    let e = run(&dup, None, &select(), &[]).unwrap_err().to_string();
    assert!(
        e.contains("validation episode 12 repeats validation episode 2")
            && e.contains("repeated_episodes=independent"),
        "{e}"
    );
    let mut zeroed = v.clone();
    let r = v.episode_range(2);
    zeroed.observations[r.start * v.obs_dim + 1] = 0.0;
    zeroed.actions[(r.end - 1) * v.act_dim] = 0.0;
    zeroed.rewards[r.start] = 0.0;
    let mut signed = with_copy_of(&zeroed, 2);
    let c = signed.episode_range(12);
    signed.observations[c.start * v.obs_dim + 1] = -0.0;
    signed.actions[(c.end - 1) * v.act_dim] = -0.0;
    signed.rewards[c.start] = -0.0;
    assert!(signed.rewards[c.start].is_sign_negative());
    let e = run(&signed, None, &select(), &[]).unwrap_err().to_string();
    assert!(
        e.contains("validation episode 12 repeats validation episode 2"),
        "a copy differing only in the sign of its zeros: {e}"
    );
    let independent = ["repeated_episodes=independent"];
    // Test episodes repeating validation ones, without seeds (a repeated seed is refused).
    let mut unseeded = v.clone();
    unseeded.seeds = vec![None; v.episodes()];
    let cert = json(&run(&dup, Some(&unseeded), &select(), &independent).unwrap());
    assert_eq!(cert["config"]["repeated_episodes"], "independent");
    assert_eq!(
        cert["assumes"],
        serde_json::json!(["iid_episodes", "independent_repeats"])
    );
    assert!(
        cert["notes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n.as_str().unwrap().starts_with(
                "repeated_episodes=independent: 1 validation and 12 test episode(s) repeat"
            )),
        "{}",
        cert["notes"]
    );
    use riskcert::certify::gate::{Verdict, parse_gate};
    let gate = |g: &str| parse_gate(g).unwrap().evaluate(&cert).verdict;
    assert_eq!(gate("value_risk.bound<=1"), Verdict::Inconclusive);
    assert_eq!(
        gate("value_risk.bound<=1 allow=independent_repeats"),
        Verdict::Pass
    );
    // Without the declaration nothing changes: refused, and the default is written out.
    let plain = json(&run(&v, None, &select(), &[]).unwrap());
    assert_eq!(plain["config"]["repeated_episodes"], "refuse");
    assert_eq!(plain["assumes"], serde_json::json!(["iid_episodes"]));

    let t = v.clone();
    let e = run(&v, Some(&t), &select(), &[]).unwrap_err().to_string();
    assert!(
        e.contains("test episode 0 repeats validation episode 0"),
        "{e}"
    );

    let mut seeded = v.clone();
    seeded.seeds[7] = seeded.seeds[3];
    for sets in [&[][..], &independent[..]] {
        let e = run(&seeded, None, &select(), sets).unwrap_err().to_string();
        assert!(
            e.contains("validation episode 7 declares seed") && e.contains("validation episode 3"),
            "{sets:?}: {e}"
        );
    }
}

/// An observation beyond ±1.8e19 (finite in f32, but its square is not, and the network
/// squares its inputs) is refused before any fit, naming the set, episode, step and value,
/// in the validation and in the test rollouts; ±1e15 is fitted (the fit diverged with a
/// "gradient norm NaN" that named none of them).
#[test]
fn observations_the_network_cannot_square_are_refused() {
    let v = simple_set(12, 8, 31);
    let at = |set: &RolloutSet, x: f32| {
        let mut set = set.clone();
        let i = set.episode_range(4).start + 2;
        set.observations[i * set.obs_dim + 1] = x;
        set
    };
    for x in [1e20_f32, -3.4e38] {
        let e = run(&at(&v, x), None, &select(), &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("validation episode 4, step 2: observation value 1 is")
                && e.contains("1.8e19"),
            "{x}: {e}"
        );
        let t = simple_set(6, 8, 77);
        let e = run(&v, Some(&at(&t, x)), &select(), &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("test episode 4, step 2: observation value 1"),
            "{x}: {e}"
        );
    }
    assert!(run(&at(&v, 1e15), None, &select(), &[]).is_ok());
    // Values ingest takes one by one but whose sums overflow: every value of one step near
    // the limit, or one value without standardization. The fit diverges; the error names
    // the largest input and its episode (it named neither).
    let example = riskcert::ingest::read_path(&crate::support::example_validation()).unwrap();
    let mut wide = example.clone();
    let i = wide.episode_range(4).start + 5; // a kept step (stride 5)
    wide.observations[i * wide.obs_dim..(i + 1) * wide.obs_dim].fill(1.7e19);
    let mut one = example.clone();
    one.observations[i * one.obs_dim + 3] = 1.7e19;
    // Episode 4 in the file's order, so that it is in the prior block.
    let quick = [
        "loss.clip=500000",
        "train.epochs=1",
        "train.prior_epochs=1",
        "episode_order=given",
    ];
    for (set, extra) in [(&wide, None), (&one, Some("model.standardize=none"))] {
        let extra: Vec<&str> = extra.into_iter().collect();
        let e = run(set, None, &quick, &extra).unwrap_err().to_string();
        assert!(
            e.contains("training diverged")
                && e.contains("the largest input is 1.7e19 (validation episode 4"),
            "{extra:?}: {e}"
        );
    }
}

/// `set` with a copy of its episode `e` appended (no seed declared for the copy).
fn with_copy_of(set: &RolloutSet, e: usize) -> RolloutSet {
    let mut out = set.clone();
    push_episode(&mut out, set, set.episode_range(e));
    out.terminated.push(set.terminated[e]);
    out.truncated.push(set.truncated[e]);
    out.seeds.push(None);
    out
}

fn certify_files(v: &std::path::Path, t: Option<&std::path::Path>, sets: &[&str]) -> Certificate {
    let vs = riskcert::ingest::read_path(v).unwrap();
    let ts = t.map(|t| riskcert::ingest::read_path(t).unwrap());
    certify_sets(&vs, ts.as_ref(), sets)
}

/// Issue 11 item 4: the shipped example with README command 1's settings is a certificate
/// worth having. It declares `return_range`, so there is a return lower bound; the headline
/// is the smallest candidate and lies below the constant-predictor baseline the same
/// certificate reports (each at δ = 0.025), so the summary does not say the network adds
/// nothing; and the planning block still names more episodes among the levers, since on
/// n = 42 bound episodes a perfect predictor's floor is most of the bound.
#[test]
fn example_certificate_reads_well() {
    let ex = crate::support::example_validation();
    let cert = certify_files(
        &ex,
        Some(&crate::support::example_test()),
        &["loss.clip=500000"],
    );
    assert!(
        cert.policy.return_lower_bound.is_some(),
        "the example declares return_range"
    );
    let vr = &cert.value_risk;
    let min = vr
        .candidates
        .iter()
        .map(|c| c.bound)
        .fold(f64::INFINITY, f64::min);
    assert_eq!(vr.bound, min);
    let constant = cert.baselines.constant.bound_raw;
    assert!(
        vr.bound_raw < constant,
        "example headline {} raw is not below the constant baseline {constant} raw",
        vr.bound_raw
    );
    assert!(
        !cert
            .notes
            .iter()
            .any(|l| l.contains("no better than the constant")),
        "{:?}",
        cert.notes
    );
    assert!(vr.planning.floor >= 0.5 * vr.bound, "{:?}", vr.planning);
    assert!(
        vr.planning.levers.contains(&"more_episodes"),
        "{:?}",
        vr.planning
    );
    assert!(vr.test.is_some() && vr.test_by_unit.is_some());
}

/// Issue 11's goal on the Ant fixture (100 validation episodes, `loss.clip=500000`, every
/// other setting default: the episode unit): the headline is below the constant baseline
/// the same certificate reports and at most 65,000 raw (v0.1: 165,029). Skips without
/// `../shared`.
#[test]
fn ant_fixture_headline_beats_the_constant() {
    let Some((v, _)) = crate::support::ant_fixture() else {
        return;
    };
    let cert = certify_files(&v, None, &["loss.clip=500000", "baselines=false"]);
    let vr = &cert.value_risk;
    let constant = cert.baselines.constant.bound_raw;
    eprintln!(
        "ant fixture: headline {} {:.0} raw, constant {constant:.0} raw",
        vr.method, vr.bound_raw
    );
    assert!(
        vr.bound_raw < constant,
        "{} ≥ constant {constant}",
        vr.bound_raw
    );
    assert!(vr.bound_raw <= 65_000.0, "{}", vr.bound_raw);
}

/// Issue 11's goal on a real data set where the network is far better than a constant: the
/// shipped CartPole-v1 rollouts of a linear policy (160 validation episodes, half of them
/// falling; 100 test episodes; `clients/python/examples/record_cartpole.py`), certified with
/// the clip declared from the environment alone ((1 − 0.99⁵⁰⁰)/0.01 = 99.343, squared). The
/// network's test risk at the episode unit is at least 10× below the constant's, and then the
/// headline is at most 0.75 × the constant baseline's bound (measured: 157× and 0.23).
#[test]
fn cartpole_headline_is_well_below_the_constant() {
    let v = crate::support::repo_path("examples/cartpole-linear-validation.mcap");
    let t = crate::support::repo_path("examples/cartpole-linear-test.mcap");
    let cert = certify_files(&v, Some(&t), &["loss.clip=9869.0221"]);
    let vr = &cert.value_risk;
    let constant = &cert.baselines.constant;
    let net_test = vr.test_by_unit.expect("a test file was given").episode;
    let const_test = constant
        .test_by_unit
        .expect("the constant's test risk")
        .episode;
    eprintln!(
        "cartpole: headline {} {:.1} raw, constant {:.1} raw; test {net_test:.3e} vs {const_test:.3e}",
        vr.method, vr.bound_raw, constant.bound_raw
    );
    assert!(
        const_test >= 10.0 * net_test,
        "test risks {net_test} (network) and {const_test} (constant)"
    );
    assert!(
        vr.bound_raw <= 0.75 * constant.bound_raw,
        "headline {} raw against the constant's {} raw",
        vr.bound_raw,
        constant.bound_raw
    );
}

/// Too few episodes for the portion schedule (10 < the 22 the paper's T = 6 needs) drop the
/// recursive candidate under `select` — written into `config`, its share of δ unused, a note
/// saying why — rather than refusing the upload; the other candidates still make the headline.
#[test]
fn few_episodes_drop_the_recursive_candidate() {
    let v = simple_set(10, 12, 23);
    let sets: Vec<&str> = select()
        .into_iter()
        .filter(|s| {
            !s.starts_with("portions") && !s.starts_with("stages") && !s.starts_with("bound_start")
        })
        .collect();
    let cert = run(&v, None, &sets, &[]).unwrap();
    assert_eq!(cert.config.selection.recursive, 0.0);
    let names: Vec<&str> = cert
        .value_risk
        .candidates
        .iter()
        .map(|c| c.method)
        .collect();
    assert_eq!(names, ["holdout", "nr-i", "constant"]);
    let used: f64 = cert.value_risk.candidates.iter().map(|c| c.delta).sum();
    assert!(used < cert.config.delta);
    // The certificate says why, with the episodes the portions need.
    let why = cert
        .notes
        .iter()
        .find(|n| n.starts_with("no recursive candidate"))
        .unwrap_or_else(|| panic!("no note on the dropped candidate: {:?}", cert.notes));
    assert!(
        why.contains("out of 10") && why.contains("goes unused"),
        "{why}"
    );
}

/// R-I and NR-I fit their first prior on one block when `split` falls on R-I's portion edge
/// (40 episodes, uniform portions of 10, `bound_start=2`, split 1/4: both 0..10), and it is
/// fitted once, as NR-I's, with NR-I's seed: the holdout and NR-I candidates are bit-identical
/// to a run where R-I's block differs (`bound_start=3`: 0..20, nothing shared), so sharing
/// changes nothing of the chain that owns the prior.
#[test]
fn a_shared_prior_block_leaves_its_owner_unchanged() {
    let v = simple_set(40, 12, 21);
    let shared = run(&v, None, &select(), &[]).unwrap();
    let mut sets = select();
    sets.push("bound_start=3");
    let apart = run(&v, None, &sets, &[]).unwrap();
    let get = |c: &Certificate, m: &str| {
        let k = c
            .value_risk
            .candidates
            .iter()
            .find(|k| k.method == m)
            .unwrap();
        (k.bound.to_bits(), k.empirical.to_bits(), k.n)
    };
    for m in ["holdout", "nr-i"] {
        assert_eq!(get(&shared, m), get(&apart, m), "{m}");
    }
    assert_ne!(get(&shared, "recursive"), get(&apart, "recursive"));
}

/// The selection settings are checked where they are resolved, each error naming its key:
/// a share outside [0, 1], shares summing past 1 (the union bound would not hold), a `split`
/// outside (0, 1), and a non-positive planning target.
#[test]
fn selection_settings_are_checked() {
    let v = simple_set(12, 8, 41);
    for (bad, key) in [
        ("selection.holdout=1.5", "selection.holdout"),
        ("selection.nr_i=-0.1", "selection.nr_i"),
        ("selection.constant=0.5", "selection"),
        ("split=1", "split"),
        ("split=0", "split"),
        ("planning.target=-3", "planning.target"),
    ] {
        let e = run(&v, None, &select(), &[bad]).unwrap_err().to_string();
        assert!(e.contains(&format!("config key `{key}`")), "{bad}: {e}");
    }
}

/// A setting the run cannot honour is refused with advice that can be followed: with one
/// portion (T = 1), `bound_start` cannot exceed 1, so the advice is the standardization.
#[test]
fn standardization_advice_fits_the_portion_count() {
    let v = simple_set(12, 10, 3);
    let advice = |extra: &[&str]| run(&v, None, SMALL, extra).unwrap_err().to_string();
    let one = advice(&[
        "method=recursive",
        "stages=1",
        "portions=1",
        "bound_start=1",
        "model.standardize=first_portion",
    ]);
    assert!(
        one.contains("`bound_start`") && one.contains("T = 1"),
        "{one}"
    );
    assert!(!one.contains("bound_start ≥ 2"), "{one}");
    let six = advice(&[
        "method=recursive",
        "bound_start=1",
        "model.standardize=first_portion",
    ]);
    assert!(six.contains("set bound_start ≥ 2"), "{six}");
}

/// Early stopping holds out part of every block it trains on: a prior block or bound sample
/// of one episode (a split near 0 or 1, or under 4 episodes) is refused before any fit,
/// naming the setting to change, where it used to fail inside the fit naming an internal
/// argument; blocks of 2 and 2 still certify.
#[test]
fn early_stopping_needs_two_episodes_per_block() {
    for (n, extra, key) in [
        (20, &["split=0.01"][..], "`split`"),
        (20, &["split=0.99"][..], "`split`"),
        (3, &[][..], "`train.early_stopping`"),
    ] {
        let v = simple_set(n, 6, 5);
        let mut sets = vec!["method=nr-i", "train.early_stopping=true"];
        sets.extend_from_slice(extra);
        let e = run(&v, None, SMALL, &sets).unwrap_err().to_string();
        assert!(
            e.contains(key) && e.contains("at least 2"),
            "{n} {extra:?}: {e}"
        );
        assert!(!e.contains("data.holdout"), "{e}");
    }
    let v = simple_set(4, 6, 5);
    let sets = ["method=nr-i", "train.early_stopping=true", "split=0.5"];
    run(&v, None, SMALL, &sets).expect("2 + 2 episodes certify with early stopping");
}
