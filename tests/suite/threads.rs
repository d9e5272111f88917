//! Threads: a job runs on a pool of the size it is given, and the certificate does not depend
//! on that size (every parallel split is over fixed pieces combined in a fixed order).

use riskcert::certify::{Certificate, Inputs, certify};
use riskcert::fit::with_threads;

use serde_json::Value;

use crate::support::synthetic::{SMALL, simple_set, sources};

/// Settings large enough that every parallel path runs: the 256-256 network at batch 256
/// (above gemm's 192³ threshold, so its products split across threads), three chains fitted
/// at once (`select` with the baselines), and bound passes of several 512-row chunks and
/// more than one window of drawn-ahead noise.
const WIDE: &[&str] = &[
    "method=select",
    "baselines=true",
    "stages=4",
    "model.hidden=[256,256]",
    "train.batch_size=256",
    "train.epochs=2",
    "train.prior_epochs=2",
    "mc_draws=4",
];

/// The certificate's numbers: `value_risk`, `baselines` and `policy` with every wall-clock
/// `seconds` field (at any depth) removed.
fn numbers(c: &Certificate) -> Value {
    let mut v = serde_json::json!({
        "value_risk": serde_json::to_value(&c.value_risk).unwrap(),
        "baselines": serde_json::to_value(&c.baselines).unwrap(),
        "policy": serde_json::to_value(&c.policy).unwrap(),
    });
    crate::support::certificate::strip_seconds(&mut v);
    v
}

fn certify_on(threads: usize) -> Certificate {
    let v = simple_set(40, 64, 11);
    let t = simple_set(8, 64, 12);
    let src = sources(SMALL, WIDE);
    let inputs = Inputs {
        validation: &v,
        test: Some(&t),
        parse_seconds: 0.0,
    };
    with_threads(threads, || certify(inputs, &src))
        .unwrap()
        .unwrap()
}

/// The same certify run on a pool of 1 thread and of 2 threads gives the same certificate,
/// every number bit for bit (wall-clock fields aside), and the same resolved config.
#[test]
fn one_and_two_threads_give_the_same_certificate() {
    let one = certify_on(1);
    let two = certify_on(2);
    assert_eq!(numbers(&one), numbers(&two));
    assert_eq!(one.config, two.config);
    // The run fitted the three chains whose parallel paths this test is about.
    assert!(one.baselines.nr_ni.is_some() && one.baselines.nr_i.is_some());
    assert!(
        one.value_risk
            .candidates
            .iter()
            .any(|c| c.method == "recursive")
    );
}

/// `with_threads(n, f)` runs `f` on a pool of exactly n threads (so burn's matrix products,
/// which size their split by the current pool, use n), and at least one thread for n = 0.
#[test]
fn with_threads_sizes_the_pool() {
    for n in [1, 2, 3] {
        assert_eq!(with_threads(n, rayon::current_num_threads).unwrap(), n);
    }
    assert_eq!(with_threads(0, rayon::current_num_threads).unwrap(), 1);
}
