//! The order in which the bounds read the episodes (`certify::order`, `episode_order`): under
//! the default `shuffled` a file reordered any way (reversed, sorted by return) gives the
//! same certificate, bit for bit; under `given` the file's order is read, the certificate
//! assumes `given_order`, and a file sorted by return moves the bounds. Coverage over seeded
//! repeats: a sample sorted by return, highest first, breaks the betting lower bound's δ
//! under `given` and keeps it under `shuffled`. With them, the notes that say when a
//! statement's meaning moved with the data or a setting (early truncations, another
//! discount than the upload's).

use riskcert::certify::config::{self, ConfigSources};
use riskcert::certify::{Certificate, comparison, policy};
use riskcert::rollout::RolloutSet;
use serde_json::Map;

use crate::support::example_validation;
use crate::support::rng::SplitMix;
use crate::support::synthetic::certify_sets;

/// `set`'s episodes in `order` (file indices), every column and flag carried along.
fn reordered(set: &RolloutSet, order: &[usize]) -> RolloutSet {
    let mut out = set.clone();
    out.observations.clear();
    out.actions.clear();
    out.rewards.clear();
    out.episode_offsets = vec![0];
    out.terminated.clear();
    out.truncated.clear();
    out.seeds.clear();
    out.episode_digests.clear();
    for &e in order {
        let r = set.episode_range(e);
        let (o, a) = (set.obs_dim, set.act_dim);
        out.observations
            .extend_from_slice(&set.observations[r.start * o..r.end * o]);
        out.actions
            .extend_from_slice(&set.actions[r.start * a..r.end * a]);
        out.rewards.extend_from_slice(&set.rewards[r]);
        out.episode_offsets.push(out.rewards.len());
        out.terminated.push(set.terminated[e]);
        out.truncated.push(set.truncated[e]);
        out.seeds.push(set.seeds.get(e).copied().flatten());
    }
    out
}

/// The episodes of `set` by return, highest first.
fn by_return_descending(set: &RolloutSet) -> Vec<usize> {
    let returns = set.episode_returns();
    let mut order: Vec<usize> = (0..set.episodes()).collect();
    order.sort_by(|&a, &b| returns[b].total_cmp(&returns[a]));
    order
}

/// What a certificate states, as bits: every candidate's bound, the baselines, the policy
/// statements.
fn statements(c: &Certificate) -> Vec<u64> {
    let mut out: Vec<u64> = c
        .value_risk
        .candidates
        .iter()
        .map(|k| k.bound.to_bits())
        .collect();
    out.push(c.value_risk.bound.to_bits());
    out.push(c.baselines.constant.bound.to_bits());
    let p = &c.policy;
    out.push(p.mean_return.to_bits());
    out.push(p.failure_rate_upper_bound.value.to_bits());
    for s in [
        &p.return_lower_bound,
        &p.return_upper_bound,
        &p.cvar_upper_bound,
    ] {
        out.push(
            s.as_ref()
                .expect("the example declares return_range")
                .value
                .to_bits(),
        );
    }
    out
}

/// Under `shuffled` the example reversed and sorted by return certifies bit for bit as the
/// file does; under `given`, sorted by return highest first, its betting lower bound on the
/// expected return rises above the sample mean (2,895.81 against 2,854.55 in the gate
/// probe), which is what the default prevents, and the certificate assumes `given_order`.
#[test]
fn a_reordered_file_gives_the_same_certificate() {
    let v = riskcert::ingest::read_path(&example_validation()).unwrap();
    let n = v.episodes();
    let sorted = reordered(&v, &by_return_descending(&v));
    let reversed = reordered(&v, &(0..n).rev().collect::<Vec<_>>());
    let quick = ["loss.clip=500000", "train.epochs=2", "baselines=false"];
    let certify = |set: &RolloutSet, extra: &[&str]| {
        let sets: Vec<&str> = quick.iter().chain(extra).copied().collect();
        certify_sets(set, None, &sets)
    };
    let file = certify(&v, &[]);
    assert_eq!(file.config.episode_order, config::EpisodeOrder::Shuffled);
    assert_eq!(file.assumes, ["iid_episodes"]);
    for (what, set) in [("sorted by return", &sorted), ("reversed", &reversed)] {
        assert_eq!(statements(&certify(set, &[])), statements(&file), "{what}");
    }
    let given = |set: &RolloutSet| certify(set, &["episode_order=given"]);
    let (as_filed, as_sorted) = (given(&v), given(&sorted));
    assert_eq!(as_sorted.assumes, ["iid_episodes", "given_order"]);
    assert_ne!(statements(&as_filed), statements(&as_sorted));
    let lower = as_sorted.policy.return_lower_bound.as_ref().unwrap().value;
    assert!(
        lower > as_sorted.policy.mean_return,
        "sorted, given: lower bound {lower} against mean {}",
        as_sorted.policy.mean_return
    );
}

/// A key given in the settings other than the contents' own (`riskcert certify` reproducing
/// a certificate, or a key kept among many tried: comparison probe, a gate at −15 passed on
/// the 12th of 40 keys) makes the certificate assume `chosen_order_key`, which a gate
/// refuses unless it allows it; the contents' own key given back assumes nothing more.
#[test]
fn a_chosen_order_key_is_an_assumption_a_gate_must_allow() {
    use riskcert::certify::gate::{self, Gate, Requirements, Target, Verdict};
    let v = riskcert::ingest::read_path(&example_validation()).unwrap();
    let quick = ["loss.clip=500000", "train.epochs=1", "baselines=false"];
    let certify = |extra: &[&str]| {
        let sets: Vec<&str> = quick.iter().chain(extra).copied().collect();
        certify_sets(&v, None, &sets)
    };
    let own = certify(&[]);
    let own_key = own.config.order_key.clone().unwrap();
    let given_back = certify(&[&format!("order_key={own_key}")]);
    assert_eq!(given_back.assumes, ["iid_episodes"]);
    assert_eq!(statements(&given_back), statements(&own));
    let chosen = certify(&[&format!("order_key={}", "ab".repeat(32))]);
    assert_eq!(chosen.assumes, ["iid_episodes", "chosen_order_key"]);
    let json = serde_json::to_value(&chosen).unwrap();
    let lower = chosen.policy.return_lower_bound.as_ref().unwrap().value;
    let target = Target::Min(lower - 1.0);
    let refused = gate::evaluate(&json, "policy.return_lower_bound", target);
    assert_eq!(refused.verdict, Verdict::Inconclusive, "{}", refused.reason);
    assert!(
        refused.reason.contains("chosen_order_key"),
        "{}",
        refused.reason
    );
    let mut allowing = Requirements::default();
    allowing.add_allowed("chosen_order_key").unwrap();
    let allowed = Gate::new("policy.return_lower_bound", target, allowing)
        .unwrap()
        .evaluate(&json);
    assert_eq!(allowed.verdict, Verdict::Pass, "{}", allowed.reason);
}

/// The digests a run takes once (`order::episode_digests`, in parallel) order the episodes
/// as each step used to alone, on 1 and 2 threads alike, and the set without its step columns
/// (what the service checks before its `202`, from digests kept while reading) is ordered as
/// the full set the worker reads: the order the duplicate check, the policy statements and
/// the fit see is one order.
#[test]
fn the_digests_taken_once_give_one_order_everywhere() {
    use riskcert::certify::{order, with_threads};
    let v = riskcert::ingest::read_path(&example_validation()).unwrap();
    let shuffled = config::EpisodeOrder::Shuffled;
    let on = |threads| with_threads(threads, || order::episode_digests(&v)).unwrap();
    let digests = on(1);
    assert_eq!(digests, on(2));
    assert!(digests.iter().all(Option::is_some));
    let contents = order::contents(&v, &digests);
    let ordered = order::ranked(&contents, &order::validation_key(&contents, None));
    assert_ne!(ordered, (0..v.episodes()).collect::<Vec<_>>());
    assert_eq!(ordered, order::episode_order(&v, shuffled));
    let lean = v.without_step_columns_digested(&digests);
    assert_eq!(lean, v.without_step_columns());
    assert_eq!(order::episode_digests(&lean), digests);
    assert_eq!(order::episode_order(&lean, shuffled), ordered);
}

/// The order's keys and ranks against values computed independently (Python's `hmac` and
/// `hashlib`): K = SHA-256(sorted digests) without a secret, HMAC-SHA256(secret, sorted
/// digests) with one, the incumbent's HMAC-SHA256(K_c, its sorted digests), and the file
/// indices sorted by SHA-256(K ‖ d_e); a recorded key reads back as itself.
#[test]
fn order_keys_match_independent_values() {
    use riskcert::certify::order::{self, OrderSecret};
    let contents = [[2u8; 32], [1u8; 32]];
    let secret = OrderSecret([7u8; 32]);
    let plain = order::validation_key(&contents, None);
    assert_eq!(
        order::key_hex(&plain),
        "f818afd37a6dc3bc92fb44731011277006db4efa6e9023cd7468c02335d22a4d"
    );
    let keyed = order::validation_key(&contents, Some(&secret));
    assert_eq!(
        order::key_hex(&keyed),
        "34a5f5b64b22514a4f2252ab47c6fbf2cfbac249ce93bd4bc0ca87a93818ccb9"
    );
    assert_eq!(order::ranked(&contents, &keyed), [1, 0]);
    assert_eq!(
        order::key_hex(&order::incumbent_key(&keyed, &[[3u8; 32]])),
        "a79600c2618db38893c33158870470e2a1d01eab84ed5bbc20970d35d97f9d58"
    );
    assert_eq!(order::parse_key(&order::key_hex(&keyed)), Some(keyed));
    assert_eq!(order::parse_key(&"g".repeat(64)), None);
    assert_eq!(order::parse_key(&"a".repeat(63)), None);
    assert_eq!(format!("{secret:?}"), "OrderSecret(…)");
}

/// One-step episodes with the given returns and no failures.
fn returns_set(returns: &[f64]) -> RolloutSet {
    let n = returns.len();
    let mut set = riskcert::ingest::read_path(&example_validation()).unwrap();
    set.obs_dim = 1;
    set.act_dim = 1;
    set.observations = vec![0.0; n];
    set.actions = returns.iter().map(|r| *r as f32).collect();
    set.rewards = returns.to_vec();
    set.episode_offsets = (0..=n).collect();
    set.terminated = vec![false; n];
    set.truncated = vec![true; n];
    set.seeds = vec![None; n];
    set.episode_digests = Vec::new();
    set.metadata = Map::new();
    set
}

/// Coverage over 300 seeded repeats at δ = 0.2: returns R = 1000·U² (mean 1000/3, range
/// [0, 1000]) on 30 episodes, written sorted by return, highest first. Read in the file's
/// order (`given`) the return lower bound exceeds the true mean in far more than δ of the
/// repeats (the betting test sees the large returns first); read shuffled it misses at most
/// δ plus three binomial standard deviations. The comparison's lower bound on the difference
/// of two such policies (true difference 0), each sorted, behaves the same way.
#[test]
fn a_sample_sorted_by_return_keeps_its_coverage() {
    let (repeats, n, delta) = (300, 30, 0.2);
    let truth = 1000.0 / 3.0;
    let resolve = |order: &str| {
        let sources = ConfigSources::default()
            .with_sets([
                "return_range=0,1000",
                "policy.delta=0.2",
                &format!("episode_order={order}"),
            ])
            .unwrap();
        config::resolve(&sources, &Map::new()).unwrap()
    };
    let (given, shuffled) = (resolve("given"), resolve("shuffled"));
    let mut rng = SplitMix(0x0DE5_0DE5);
    let mut sample = || {
        let mut r: Vec<f64> = (0..n).map(|_| 1000.0 * rng.unit().powi(2)).collect();
        r.sort_by(|a, b| b.total_cmp(a));
        returns_set(&r)
    };
    let [mut given_misses, mut shuffled_misses] = [0usize; 2];
    let [mut given_cmp, mut shuffled_cmp] = [0usize; 2];
    for _ in 0..repeats {
        let (a, b) = (sample(), sample());
        let lower = |set: &RolloutSet, cfg| {
            let p = policy::certify_policy(set, cfg).unwrap();
            p.return_lower_bound.unwrap().value
        };
        given_misses += usize::from(lower(&a, &given) > truth);
        shuffled_misses += usize::from(lower(&a, &shuffled) > truth);
        let difference = |cfg| {
            let c = comparison::certify_comparison(&a, &b, cfg).unwrap();
            c.return_difference_lower_bound.unwrap().value
        };
        given_cmp += usize::from(difference(&given) > 0.0);
        shuffled_cmp += usize::from(difference(&shuffled) > 0.0);
    }
    let allowed =
        (delta * repeats as f64 + 3.0 * (delta * (1.0 - delta) * repeats as f64).sqrt()) as usize;
    eprintln!(
        "sorted samples, {repeats} repeats at δ = {delta}: lower bound misses given {given_misses}, shuffled {shuffled_misses}; comparison misses given {given_cmp}, shuffled {shuffled_cmp} (allowed {allowed})"
    );
    assert!(shuffled_misses <= allowed, "{shuffled_misses} > {allowed}");
    assert!(shuffled_cmp <= allowed, "{shuffled_cmp} > {allowed}");
    assert!(
        given_misses > 2 * allowed,
        "the test must see the order: {given_misses}"
    );
}

/// Notes that tell a reader (and a gate's operator) that a statement's meaning moved with
/// the data or a setting (gate probe): the example's 17 falls relabelled as truncations
/// long before the declared time limit 1000 (its failure-rate bound fell from 0.441 to
/// 0.064) are named with their count; a `discount` other than the upload's declared one
/// (0.9 for 0.99 passed a gate the critic's γ failed) is named with both. The example as
/// shipped gets neither note.
#[test]
fn notes_name_early_truncations_and_another_discount() {
    let v = riskcert::ingest::read_path(&example_validation()).unwrap();
    let quick = ["loss.clip=500000", "train.epochs=2", "baselines=false"];
    let notes = |c: &Certificate| {
        let mut all = c.notes.clone();
        all.extend(c.policy.notes.iter().cloned());
        all
    };
    let plain = notes(&certify_sets(&v, None, &quick));
    assert!(
        !plain
            .iter()
            .any(|n| n.contains("truncated before") || n.contains("declared discount")),
        "{plain:?}"
    );
    let mut relabelled = v.clone();
    let falls: Vec<usize> = (0..v.episodes()).filter(|&e| v.terminated[e]).collect();
    assert_eq!(falls.len(), 17);
    for &e in &falls {
        relabelled.terminated[e] = false;
        relabelled.truncated[e] = true;
    }
    let c = certify_sets(&relabelled, None, &quick);
    assert!(c.policy.failure_rate_upper_bound.value < 0.1);
    let n = notes(&c);
    assert!(
        n.iter()
            .any(|l| l
                .contains("17 of 56 episodes end truncated before the declared time limit 1000")),
        "{n:?}"
    );
    // Falls with their end flags lost (a damaged chunk cut the terminal step off): no
    // statement counts them, so the note says how many episodes were left unfinished.
    let mut cut = v.clone();
    for &e in &falls {
        cut.terminated[e] = false;
    }
    let n = notes(&certify_sets(&cut, None, &quick));
    assert!(
        n.iter().any(|l| l.contains(&format!(
            "17 of 56 episodes end neither terminated nor truncated before the declared time limit 1000 (the first is episode {}",
            falls[0]
        ))),
        "{n:?}"
    );
    assert!(!plain.iter().any(|l| l.contains("neither terminated")));
    let mut sets = quick.to_vec();
    sets.push("discount=0.9");
    let n = notes(&certify_sets(&v, None, &sets));
    assert!(
        n.iter()
            .any(|l| l.contains("discount 0.9 differs from the upload's declared discount 0.99")),
        "{n:?}"
    );
}
