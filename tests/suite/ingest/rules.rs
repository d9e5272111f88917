//! Ingest's rule violations: each malformed episode, step or field is a typed error whose
//! message names the episode, step, field and line.

use riskcert::ingest::{IngestError, Location};

use serde_json::json;

use super::{episode_line, lines, small_episodes};
use crate::support::ingest::{assert_mentions, err, gzip};

/// Invalid JSON at line k is `Syntax` naming line k (JSONL, plain and gzip, and a
/// pretty-printed JSON document), with the episode being read.
#[test]
fn invalid_json_names_line() {
    let good = episode_line("[[1, 2]]", "[[3]]", "[4]");
    let bytes = lines(&[
        &good,
        &good,
        r#"{"observations": [[1, 2]], "actions": [[3]] "rewards": [4]}"#,
    ]);
    for b in [bytes.clone(), gzip(&bytes)] {
        let e = err(&b);
        match &e {
            IngestError::Syntax {
                line, column, at, ..
            } => {
                assert_eq!(*line, 4);
                assert_eq!(*column, 45);
                assert_eq!(at.episode, Some(2));
            }
            other => panic!("{other:?}"),
        }
        assert_mentions(&e, &["invalid JSON at line 4, column 45", "episode 2"]);
    }
    // JSONL whose newlines a client dropped (`curl -d`) says so; so does a file that starts
    // with no JSON value.
    let joined = format!("{good}{good}");
    assert_mentions(
        &err(joined.as_bytes()),
        &[
            "trailing characters",
            "one episode object per line",
            "--data-binary",
        ],
    );
    assert_mentions(
        &err(b"\x01\x02 not rollouts"),
        &["line 1, column 1", "starts with no JSON value", "MCAP"],
    );
    // Pretty-printed document: the line is counted in the whole document.
    let mut doc = serde_json::to_string_pretty(&json!({"episodes": small_episodes()})).unwrap();
    let pos = doc.find("-3.75").unwrap();
    doc.replace_range(pos..pos + 5, "-3.75.1");
    let want_line = doc[..pos].matches('\n').count() + 1;
    let e = err(doc.as_bytes());
    assert!(
        matches!(&e, IngestError::Syntax { line, .. } if *line == want_line),
        "{e:?} (want line {want_line})"
    );
    assert_mentions(&e, &["episode 1", "field `rewards`"]);
    // Data after a one-line document.
    let mut one = serde_json::to_string(&json!({"episodes": small_episodes()})).unwrap();
    one += "\n\n  x\n";
    let e = err(one.as_bytes());
    assert!(
        matches!(
            &e,
            IngestError::Syntax {
                line: 3,
                column: 3,
                ..
            }
        ),
        "{e:?}"
    );
}

/// An episode with zero steps is `EmptyEpisode` naming the episode and line.
#[test]
fn zero_step_episode() {
    let good = episode_line("[[1, 2]]", "[[3]]", "[4]");
    let e = err(&lines(&[&good, &episode_line("[]", "[]", "[]")]));
    assert!(
        matches!(
            e,
            IngestError::EmptyEpisode {
                at: Location {
                    episode: Some(1),
                    line: Some(3),
                    ..
                }
            }
        ),
        "{e:?}"
    );
    assert_mentions(&e, &["episode 1 (line 3)", "zero steps"]);
}

/// Ragged observation dimensions, within an episode and across episodes, are `Dimension`
/// naming episode, line, step and field, with both counts and where the dimension came from.
#[test]
fn ragged_observation_dimensions() {
    let good = episode_line("[[1, 2, 3], [1, 2, 3]]", "[[0], [0]]", "[0, 0]");
    let within = episode_line(
        "[[1, 2, 3], [1, 2, 3], [1, 2]]",
        "[[0], [0], [0]]",
        "[0, 0, 0]",
    );
    let e = err(&lines(&[&good, &within]));
    match &e {
        IngestError::Dimension {
            at,
            field,
            got,
            expected,
        } => {
            assert_eq!(
                *at,
                Location {
                    episode: Some(1),
                    line: Some(3),
                    step: Some(2)
                }
            );
            assert_eq!((*field, *got, *expected), ("observations", 2, 3));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        e.to_string(),
        "episode 1 (line 3), step 2: field `observations` has 2 values, expected 3 (the \
         dimension of episode 0, step 0)"
    );
    let across = episode_line("[[1, 2, 3, 4]]", "[[0]]", "[0]");
    let e = err(&lines(&[&good, &good, &across]));
    assert!(
        matches!(
            e,
            IngestError::Dimension {
                got: 4,
                expected: 3,
                ..
            }
        ),
        "{e:?}"
    );
    assert_mentions(&e, &["episode 2 (line 4), step 0", "`observations`"]);
    // The same in a JSON document names the episode, the step and the line.
    let doc = format!("{{\"episodes\": [\n{good},\n{within}\n]}}");
    let e = err(doc.as_bytes());
    assert_mentions(
        &e,
        &["episode 1 (line 3), step 2: field `observations` has 2 values"],
    );
    // Actions too.
    let e = err(&lines(&[
        &good,
        &episode_line("[[1, 2, 3]]", "[[0, 1]]", "[0]"),
    ]));
    assert!(matches!(
        e,
        IngestError::Dimension {
            field: "actions",
            got: 2,
            expected: 1,
            ..
        }
    ));
    // An observation needs at least one value.
    let e = err(&lines(&[&episode_line("[[]]", "[[0]]", "[0]")]));
    assert!(matches!(e, IngestError::ZeroObsDim { .. }), "{e:?}");
    assert_mentions(&e, &["field `observations` has 0 values"]);
}

/// `NaN`/`Infinity` tokens in observations, actions and rewards are invalid JSON naming
/// the line, episode, step and field.
#[test]
fn nan_and_infinity_tokens() {
    let cases = [
        (episode_line("[[1, NaN]]", "[[0]]", "[0]"), "observations"),
        (episode_line("[[1, 2]]", "[[Infinity]]", "[0]"), "actions"),
        (episode_line("[[1, 2]]", "[[0]]", "[-Infinity]"), "rewards"),
    ];
    for (line, field) in cases {
        let e = err(&lines(&[&line]));
        assert!(matches!(&e, IngestError::Syntax { line: 2, .. }), "{e:?}");
        assert_mentions(
            &e,
            &["line 2", "episode 0", "step 0", &format!("field `{field}`")],
        );
    }
}

/// An observation finite in f32 but beyond ±1.8e19, whose square the value network's f32
/// arithmetic cannot hold, is `ObservationTooLarge` naming episode, line, step and index, in
/// a JSONL line and in a JSON document, in the check-only mode too (the service's check
/// before `202`); 1.8e19 itself and actions of any finite size are taken.
#[test]
fn observations_too_large_for_the_network() {
    let good = episode_line("[[1, 2]]", "[[0]]", "[0]");
    let dir = crate::support::tmp::TempDir::new("obs-too-large");
    let file = dir.join("rollouts.jsonl");
    for x in ["1e20", "-3.4e38", "1.9e19"] {
        let bad = episode_line(&format!("[[1, 2], [3, {x}]]"), "[[0], [0]]", "[0, 0]");
        std::fs::write(&file, lines(&[&good, &bad])).unwrap();
        for e in [
            err(&lines(&[&good, &bad])),
            riskcert::ingest::check_path(&file, &Default::default()).unwrap_err(),
        ] {
            match &e {
                IngestError::ObservationTooLarge {
                    at, field, index, ..
                } => {
                    assert_eq!(at.episode, Some(1), "{x}");
                    assert_eq!(at.step, Some(1), "{x}");
                    assert_eq!((*field, *index), ("observations", 1), "{x}");
                }
                other => panic!("{x}: {other:?}"),
            }
            assert_mentions(
                &e,
                &["episode 1 (line 3), step 1", "1.8e19", "squares its inputs"],
            );
        }
        let doc = format!(
            r#"{{"episodes": [{{"observations": [[{x}]], "actions": [[0]], "rewards": [0], "terminated": true, "truncated": false}}]}}"#
        );
        assert!(
            matches!(err(doc.as_bytes()), IngestError::ObservationTooLarge { .. }),
            "{x}"
        );
    }
    for fine in [
        episode_line("[[1.8e19, -1.8e19]]", "[[0]]", "[0]"),
        episode_line("[[1, 2]]", "[[3e38]]", "[0]"),
    ] {
        riskcert::ingest::read_bytes(&lines(&[&good, &fine])).unwrap();
    }
}

/// Numbers that overflow (1e999 in f64; 1e39 in the f32 observation/action columns) are
/// `NonFinite` naming episode, line, step, field and the value's index in the row.
#[test]
fn overflowing_numbers() {
    let good = episode_line("[[1, 2]]", "[[0]]", "[0]");
    let cases = [
        (
            episode_line("[[1, 2], [3, 1e999]]", "[[0], [0]]", "[0, 0]"),
            "observations",
            1,
            Some(1),
        ),
        (
            episode_line("[[1, 2], [3, 4]]", "[[0], [-1e999]]", "[0, 0]"),
            "actions",
            1,
            Some(0),
        ),
        (
            episode_line("[[1, 2], [3, 4]]", "[[0], [0]]", "[0, 1e999]"),
            "rewards",
            1,
            None,
        ),
        (
            episode_line("[[1e39, 2]]", "[[0]]", "[0]"),
            "observations",
            0,
            Some(0),
        ),
        (
            episode_line("[[1, 2]]", "[[-4e38]]", "[0]"),
            "actions",
            0,
            Some(0),
        ),
    ];
    for (bad, want_field, want_step, want_index) in cases {
        let e = err(&lines(&[&good, &bad]));
        match &e {
            IngestError::NonFinite {
                at, field, index, ..
            } => {
                assert_eq!(
                    *at,
                    Location {
                        episode: Some(1),
                        line: Some(3),
                        step: Some(want_step)
                    }
                );
                assert_eq!((*field, *index), (want_field, want_index));
            }
            other => panic!("{bad}: {other:?}"),
        }
        let step = format!("episode 1 (line 3), step {want_step}: field `{want_field}`");
        assert_mentions(&e, &[&step, "finite"]);
    }
}

/// `terminated` and `truncated` both true is `BothFlags` naming the episode and line.
#[test]
fn both_flags_true() {
    let bad = r#"{"observations": [[1]], "actions": [[1]], "rewards": [1], "terminated": true, "truncated": true}"#;
    let e = err(&lines(&[bad]));
    assert!(matches!(
        e,
        IngestError::BothFlags {
            at: Location {
                episode: Some(0),
                line: Some(2),
                ..
            }
        }
    ));
    assert_mentions(
        &e,
        &[
            "episode 0 (line 2)",
            "`terminated` and `truncated` are both true",
        ],
    );
}

/// A reward array shorter than the actions (and observations) is `LengthMismatch` naming
/// `rewards`, both lengths, and saying which is shorter; longer actions likewise.
#[test]
fn rewards_shorter_than_actions() {
    let e = err(&lines(&[&episode_line(
        "[[1], [2], [3]]",
        "[[1], [2], [3]]",
        "[1, 2]",
    )]));
    assert!(
        matches!(
            e,
            IngestError::LengthMismatch {
                field: "rewards",
                len: 2,
                expected: 3,
                ..
            }
        ),
        "{e:?}"
    );
    assert_mentions(
        &e,
        &[
            "episode 0 (line 2)",
            "`rewards` has length 2",
            "3 steps",
            "`rewards` is shorter by 1",
        ],
    );
    let e = err(&lines(&[&episode_line("[[1]]", "[[1], [2]]", "[1]")]));
    assert!(matches!(
        e,
        IngestError::LengthMismatch {
            field: "actions",
            len: 2,
            expected: 1,
            ..
        }
    ));
    assert_mentions(&e, &["`actions` is longer by 1"]);
}

/// A metadata line after the first line is `MetadataNotFirst` naming its line.
#[test]
fn metadata_line_not_first() {
    let good = episode_line("[[1]]", "[[1]]", "[1]");
    let bytes = format!("{good}\n{{\"metadata\": {{}}}}\n");
    let e = err(bytes.as_bytes());
    assert!(
        matches!(e, IngestError::MetadataNotFirst { line: 2 }),
        "{e:?}"
    );
    assert_mentions(&e, &["line 2", "first line"]);
}

/// A missing required field (`actions`, `terminated`, …) is `MissingField` naming it;
/// a repeated one is `DuplicateField`.
#[test]
fn missing_and_duplicate_fields() {
    let e = err(&lines(&[
        r#"{"observations": [[1]], "rewards": [1], "terminated": false, "truncated": false}"#,
    ]));
    assert!(
        matches!(
            e,
            IngestError::MissingField {
                field: "actions",
                ..
            }
        ),
        "{e:?}"
    );
    assert_mentions(&e, &["episode 0 (line 2)", "`actions` is missing"]);
    let e = err(&lines(&[
        r#"{"observations": [[1]], "actions": [[1]], "rewards": [1], "truncated": false}"#,
    ]));
    assert!(
        matches!(
            e,
            IngestError::MissingField {
                field: "terminated",
                ..
            }
        ),
        "{e:?}"
    );
    let e = err(&lines(&[
        r#"{"observations": [[1]], "actions": [[1]], "rewards": [1], "rewards": [1], "terminated": false, "truncated": false}"#,
    ]));
    assert!(
        matches!(
            e,
            IngestError::DuplicateField {
                field: "rewards",
                ..
            }
        ),
        "{e:?}"
    );
}

/// A value of the wrong JSON type is `WrongType` naming the field (and step for rows).
#[test]
fn wrong_types() {
    let base = r#"{"observations": [[1]], "actions": [[1]], "rewards": [1], "terminated": false, "truncated": false}"#;
    let cases = [
        (
            base.replace(r#""terminated": false"#, r#""terminated": "no""#),
            "terminated",
        ),
        (
            base.replace(r#""rewards": [1]"#, r#""rewards": 1"#),
            "rewards",
        ),
        (
            base.replace(r#""observations": [[1]]"#, r#""observations": [["1"]]"#),
            "observations",
        ),
        (
            format!("{}, \"seed\": 1.5}}", base.trim_end_matches('}')),
            "seed",
        ),
        (
            format!(
                "{}, \"seed\": 18446744073709551615}}",
                base.trim_end_matches('}')
            ),
            "seed",
        ),
        (
            format!("{}, \"episode\": 1.5}}", base.trim_end_matches('}')),
            "episode",
        ),
        (
            format!("{}, \"episode\": -1}}", base.trim_end_matches('}')),
            "episode",
        ),
        (
            format!("{}, \"episode\": \"0\"}}", base.trim_end_matches('}')),
            "episode",
        ),
    ];
    // The writer's own index, not read, may be a whole number written as a float (it was
    // refused, probe), as counts may elsewhere.
    for index in ["0", "0.0", "3e0", "null"] {
        let line = format!("{}, \"episode\": {index}}}", base.trim_end_matches('}'));
        riskcert::ingest::read_bytes(&lines(&[&line])).unwrap_or_else(|e| panic!("{index}: {e}"));
    }
    // So may a seed (pandas writes an integer column with a null as floats): it was refused
    // as "not a whole number" (ingest probe).
    let line = format!("{}, \"seed\": 5.0}}", base.trim_end_matches('}'));
    let set = riskcert::ingest::read_bytes(&lines(&[&line])).unwrap();
    assert_eq!(set.seeds, [Some(5)]);
    for (line, field) in cases {
        let e = err(&lines(&[&line]));
        assert!(
            matches!(&e, IngestError::WrongType { field: f, .. } if *f == field),
            "{line}: {e:?}"
        );
        assert_mentions(&e, &["episode 0 (line 2)", &format!("field `{field}`")]);
        if field == "observations" {
            assert_mentions(&e, &["expected a number"]);
        }
        if field == "seed" {
            // In JSON's words, not Rust's (`i64`).
            assert_mentions(&e, &["a whole number from -2^63 to 2^63 - 1"]);
        }
    }
    let e = err(b"{\"metadata\": [1]}\n");
    assert!(
        matches!(
            e,
            IngestError::WrongType {
                field: "metadata",
                ..
            }
        ),
        "{e:?}"
    );
    let e = err(b"{\"episodes\": {}}");
    assert!(
        matches!(
            e,
            IngestError::WrongType {
                field: "episodes",
                ..
            }
        ),
        "{e:?}"
    );
    let e = err(&lines(&["[1, 2]"]));
    assert!(matches!(e, IngestError::Structure { .. }), "{e:?}");
    assert_mentions(&e, &["line 2"]);
}
