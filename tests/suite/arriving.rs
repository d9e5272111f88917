//! The runs that own their validation set (issue 15): `certify_reading_test`, the test set
//! read beside the fits, gives the certificate the up-front path gives, and is refused for
//! exactly what the up-front checks refuse, whenever it arrives; a reader that fails or
//! panics fails the run instead of hanging it. `certify_validation`, without a test set,
//! gives the borrowed path's certificate too, though both drop the validation set's step
//! columns before the fits.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use riskcert::certify::{
    Certificate, CertifyError, Control, certify_reading_test, certify_validation,
    certify_with_progress,
};
use riskcert::rollout::RolloutSet;
use serde_json::Value;

use crate::support::certificate::strip_seconds;
use crate::support::synthetic::{SMALL, run, simple_set, sources};

/// The settings of these runs: every chain (recursive, NR-I, NR-NI) and the selection, so
/// that several evaluations may wait for the test set at once.
const EVERY_CHAIN: &[&str] = &["baselines=true", "method=select", "stages=3"];

fn beside(
    v: &RolloutSet,
    read: impl FnOnce() -> Result<RolloutSet, CertifyError> + Send,
    extra: &[&str],
) -> Result<Certificate, CertifyError> {
    let sets: Vec<&str> = EVERY_CHAIN.iter().chain(extra).copied().collect();
    certify_reading_test(v.clone(), 0.0, read, &sources(SMALL, &sets), &mut |_| {
        Control::Continue
    })
}

fn up_front(v: &RolloutSet, t: &RolloutSet, extra: &[&str]) -> Result<Certificate, CertifyError> {
    let sets: Vec<&str> = EVERY_CHAIN.iter().chain(extra).copied().collect();
    run(v, Some(t), SMALL, &sets)
}

/// A certificate's JSON without what differs between two runs of the same inputs (when it
/// was made and how long each phase and stage took).
fn comparable(c: &Certificate) -> Value {
    let mut j = serde_json::to_value(c).unwrap();
    let o = j.as_object_mut().unwrap();
    o.remove("timing");
    o.remove("created_at");
    strip_seconds(&mut j);
    j
}

/// The same inputs give the same certificate whether the test set is given up front, read
/// beside the fits at once, or arrives only after the fits have finished (a reader that
/// sleeps): every number, the test risks and `input.test` included.
#[test]
fn a_test_set_read_beside_the_fits_gives_the_same_certificate() {
    let v = simple_set(24, 8, 9);
    let t = simple_set(10, 8, 77);
    let expected = comparable(&up_front(&v, &t, &[]).unwrap());
    assert!(
        expected["value_risk"]["test"].is_number() && expected["input"]["test"].is_object(),
        "the up-front certificate reports test risks: {}",
        expected["value_risk"]
    );
    let now = comparable(&beside(&v, || Ok(t.clone()), &[]).unwrap());
    assert_eq!(now, expected);
    let late = comparable(
        &beside(
            &v,
            || {
                std::thread::sleep(Duration::from_millis(300));
                Ok(t.clone())
            },
            &[],
        )
        .unwrap(),
    );
    assert_eq!(late, expected);
    // Under declared chance repeats, a test set that repeats validation episodes is kept,
    // and both paths count its repeats in the note alike.
    let mut copies = v.clone();
    copies.seeds = vec![None; v.episodes()];
    let independent = ["repeated_episodes=independent"];
    let expected = comparable(&up_front(&v, &copies, &independent).unwrap());
    let note = expected["notes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .find(|n| n.starts_with("repeated_episodes=independent"))
        .unwrap()
        .to_string();
    assert!(
        note.contains("0 validation and 24 test episode(s) repeat"),
        "{note}"
    );
    let now = comparable(&beside(&v, || Ok(copies.clone()), &independent).unwrap());
    assert_eq!(now, expected);
}

/// Without a test set, a run that owns its validation set (and drops its observations and
/// actions once the network's inputs are built) gives the certificate of the run that
/// borrows it: every number, `input` (its content digest included) and the notes.
#[test]
fn a_run_owning_its_validation_set_gives_the_same_certificate() {
    let v = simple_set(24, 8, 9);
    let sets: Vec<&str> = EVERY_CHAIN.to_vec();
    let expected = comparable(&run(&v, None, SMALL, &sets).unwrap());
    assert!(
        expected["input"]["content_sha256"].is_string(),
        "{}",
        expected["input"]
    );
    let owned = certify_validation(v.clone(), 0.0, &sources(SMALL, &sets), &mut |_| {
        Control::Continue
    })
    .unwrap();
    assert_eq!(comparable(&owned), expected);
}

/// Every refusal of the up-front checks is made of a test set that arrives beside the fits,
/// with the same message: a test episode that repeats a validation episode step for step,
/// a repeated seed, other dimensions, an episode over the declared time limit.
#[test]
fn a_test_set_arriving_late_is_refused_as_up_front() {
    let v = simple_set(24, 8, 9);
    let mut repeat = simple_set(6, 8, 77);
    // Test episode 2 becomes validation episode 5, step for step (its seed is its own).
    let (a, b) = (v.episode_range(5), repeat.episode_range(2));
    repeat.observations[b.start * 2..b.end * 2]
        .copy_from_slice(&v.observations[a.start * 2..a.end * 2]);
    repeat.rewards[b.clone()].copy_from_slice(&v.rewards[a.clone()]);
    let mut seed_only = simple_set(6, 8, 77);
    seed_only.seeds[3] = v.seeds[0];
    let mut wide = simple_set(6, 8, 77);
    wide.obs_dim = 4;
    wide.observations = wide.observations.repeat(2);
    let long = simple_set(6, 12, 77);
    let limit: &[&str] = &["time_feature=true", "time_limit=10"];
    for (name, t, extra) in [
        ("a repeated episode", repeat, &[][..]),
        ("a repeated seed", seed_only, &[][..]),
        ("other dimensions", wide, &[][..]),
        ("an episode over the time limit", long, limit),
    ] {
        let want = up_front(&v, &t, extra).expect_err(name).to_string();
        let got = beside(
            &v,
            || {
                std::thread::sleep(Duration::from_millis(100));
                Ok(t.clone())
            },
            extra,
        )
        .expect_err(name)
        .to_string();
        assert_eq!(got, want, "{name}");
        assert!(
            !got.contains("were refused"),
            "{name}: the stand-in leaked: {got}"
        );
    }
}

/// A reader that fails gives its own error; one that panics gives an error at once rather
/// than leaving the evaluations waiting for a test set that never comes.
#[test]
fn a_failing_or_panicking_test_reader_fails_the_run() {
    let v = simple_set(24, 8, 9);
    let err = beside(
        &v,
        || {
            Err(CertifyError::Data(
                "test rollouts t.jsonl: line 3: bad JSON".into(),
            ))
        },
        &[],
    )
    .unwrap_err();
    assert_eq!(err.to_string(), "test rollouts t.jsonl: line 3: bad JSON");
    let err = beside(&v, || panic!("a reader bug"), &[]).unwrap_err();
    assert!(
        err.to_string()
            .contains("reading the test rollouts panicked"),
        "{err}"
    );
}

/// A test set refused while the chains are fitted stops them at their next progress report
/// (its error is the run's), rather than after every fit: once the reader has returned, the
/// callback hears of a few reports (those made while the set is checked), under a tenth of
/// a whole run's (1,173 of 1,460 before the fix).
#[test]
fn a_refused_test_set_stops_the_fits() {
    let v = simple_set(24, 8, 9);
    let t = simple_set(10, 8, 77);
    let mut wide = simple_set(6, 8, 77);
    wide.obs_dim = 4;
    wide.observations = wide.observations.repeat(2);
    let sets: Vec<&str> = EVERY_CHAIN
        .iter()
        .chain(&["train.epochs=200", "train.early_stopping=false"])
        .copied()
        .collect();
    let reports = |test: &RolloutSet| {
        let (returned, total, after) = (
            AtomicBool::new(false),
            AtomicUsize::new(0),
            AtomicUsize::new(0),
        );
        let r = certify_reading_test(
            v.clone(),
            0.0,
            || {
                returned.store(true, Ordering::SeqCst);
                Ok(test.clone())
            },
            &sources(SMALL, &sets),
            &mut |_| {
                total.fetch_add(1, Ordering::SeqCst);
                if returned.load(Ordering::SeqCst) {
                    after.fetch_add(1, Ordering::SeqCst);
                }
                Control::Continue
            },
        );
        (r, total.into_inner(), after.into_inner())
    };
    let (r, whole_run, _) = reports(&t);
    assert!(r.is_ok(), "{r:?}");
    assert!(whole_run >= 100, "a whole run reports {whole_run} times");
    let (r, _, after) = reports(&wide);
    let err = r.unwrap_err().to_string();
    assert!(err.contains("the test rollouts have obs_dim 4"), "{err}");
    assert!(
        after * 10 < whole_run,
        "{after} reports after the refusal (a whole run: {whole_run})"
    );
}

/// Cancelling a run whose test set is still being read returns `Cancelled` (not the test
/// set's fate), and returns once the reader is done: the reader is not left running.
#[test]
fn cancelling_while_the_test_set_is_read_returns_cancelled() {
    let v = simple_set(24, 8, 9);
    let t = simple_set(10, 8, 77);
    let read_done = AtomicBool::new(false);
    let sets: Vec<&str> = EVERY_CHAIN.to_vec();
    let r = certify_reading_test(
        v.clone(),
        0.0,
        || {
            std::thread::sleep(Duration::from_millis(200));
            read_done.store(true, Ordering::SeqCst);
            Ok(t.clone())
        },
        &sources(SMALL, &sets),
        &mut |_| Control::Cancel,
    );
    assert!(matches!(r, Err(CertifyError::Cancelled)), "{r:?}");
    assert!(read_done.load(Ordering::SeqCst));
    // And the up-front path cancels the same way.
    let inputs = riskcert::certify::Inputs {
        validation: &v,
        test: Some(&t),
        parse_seconds: 0.0,
    };
    let r = certify_with_progress(inputs, &sources(SMALL, &sets), &mut |_| Control::Cancel);
    assert!(matches!(r, Err(CertifyError::Cancelled)), "{r:?}");
}
