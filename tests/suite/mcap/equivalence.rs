//! Every MCAP form of the same episodes (json or protobuf, uncompressed, zstd or lz4 chunks,
//! with or without summary and indexes, unchunked) decodes to the same `RolloutSet` as JSONL,
//! and episode summaries of another shape are ignored with a note.

use std::collections::BTreeMap;
use std::io::Cursor;

use mcap::records::{MessageHeader, Metadata, op};
use prost::Message as _;
use riskcert::ingest::mcap::{self as rmcap, proto};
use riskcert::ingest::{self, IngestError, content_sha256};
use riskcert::rollout::{Compression, Format, RolloutSet};
use serde_json::{Value, json};

use crate::support::ingest::{assert_mentions, err, ok};
use crate::support::mcap_files::*;
use crate::support::tmp::TempDir;

fn assert_same(mcap: &RolloutSet, json: &RolloutSet, what: &str) {
    assert_eq!(content_sha256(mcap), content_sha256(json), "{what}");
    assert_eq!(mcap.observations, json.observations, "{what}");
    assert_eq!(mcap.actions, json.actions, "{what}");
    assert_eq!(mcap.rewards, json.rewards, "{what}");
    assert_eq!(mcap.episode_offsets, json.episode_offsets, "{what}");
    assert_eq!(mcap.terminated, json.terminated, "{what}");
    assert_eq!(mcap.truncated, json.truncated, "{what}");
    assert_eq!(
        (mcap.obs_dim, mcap.act_dim),
        (json.obs_dim, json.act_dim),
        "{what}"
    );
    assert_eq!(mcap.metadata, json.metadata, "{what}");
}

#[test]
fn every_mcap_form_decodes_like_jsonl() {
    let eps = small();
    let reference = ok(&jsonl(&eps, &small_metadata_json()));
    let compressions = [
        (None, Compression::None),
        (Some(mcap::Compression::Zstd), Compression::Zstd),
        (Some(mcap::Compression::Lz4), Compression::Lz4),
    ];
    let mut n = 0;
    for enc in [Enc::Json, Enc::JsonNoSchema, Enc::Protobuf] {
        for (compression, expected) in compressions {
            for summary in [true, false] {
                for chunk_size in [Some(64), Some(1 << 20)] {
                    let cfg = Cfg {
                        summary,
                        chunk_size,
                        ..Cfg::new(enc, compression)
                    };
                    let what = format!("{cfg:?}");
                    let bytes = write(&cfg, &eps);
                    let set = ok(&bytes);
                    assert_same(&set, &reference, &what);
                    assert_eq!(set.source.format, Format::Mcap, "{what}");
                    assert_eq!(set.source.compression, expected, "{what}");
                    assert_eq!(set.source.bytes, bytes.len() as u64, "{what}");
                    n += 1;
                }
            }
        }
        // Unchunked.
        let cfg = Cfg {
            chunked: false,
            ..Cfg::new(enc, None)
        };
        let set = ok(&write(&cfg, &eps));
        assert_same(&set, &reference, &format!("{cfg:?}"));
        assert_eq!(set.source.compression, Compression::None);
        n += 1;
    }
    assert_eq!(n, 39);
}

#[test]
fn sha256_covers_the_mcap_bytes() {
    use sha2::{Digest, Sha256};
    let bytes = write(
        &Cfg::new(Enc::Protobuf, Some(mcap::Compression::Zstd)),
        &small(),
    );
    let set = ok(&bytes);
    let hex: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(set.source.sha256, hex);
    // The same through a reader and from a file.
    let set2 = ingest::read_reader(&bytes[..]).unwrap();
    assert_eq!(set2.source, set.source);
    let dir = TempDir::new("mcap");
    let path = dir.join("small.mcap");
    std::fs::write(&path, &bytes).unwrap();
    let set3 = ingest::read_path(&path).unwrap();
    assert_eq!(set3.source, set.source);
}

#[test]
fn metadata_values_parse_as_json_where_they_parse() {
    let meta = [
        ("env_id", "Ant-v4"),
        ("return_range", "[0,3000]"),
        ("max_episode_steps", "1000"),
        ("discount", " 0.99 "),
        ("deterministic", "true"),
        ("policy_id", "\"1234\""),
        ("note", "not { json"),
        ("extra", "{\"a\": [1, null]}"),
    ];
    let bytes = write_steps(
        &Cfg::new(Enc::Protobuf, None),
        &steps_of(&small()),
        &[],
        &meta,
    );
    let set = ok(&bytes);
    let expected = json!({"env_id": "Ant-v4", "return_range": [0, 3000], "max_episode_steps": 1000,
        "discount": 0.99, "deterministic": true, "policy_id": "1234", "note": "not { json",
        "extra": {"a": [1, null]}});
    assert_eq!(Value::Object(set.metadata), expected);
    // Without the record the metadata is empty.
    let set = ok(&write_steps(
        &Cfg::new(Enc::Protobuf, None),
        &steps_of(&small()),
        &[],
        &[],
    ));
    assert!(set.metadata.is_empty());
}

#[test]
fn a_second_rollout_metadata_record_is_rejected() {
    let mut w = options(&Cfg::new(Enc::JsonNoSchema, None))
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let ch = w
        .add_channel(0, rmcap::STEP_TOPIC, "json", &BTreeMap::new())
        .unwrap();
    for _ in 0..2 {
        w.write_metadata(&Metadata {
            name: "rollout".into(),
            metadata: BTreeMap::from([("env_id".to_string(), "X".to_string())]),
        })
        .unwrap();
    }
    // Other names are ignored.
    w.write_metadata(&Metadata {
        name: "calibration".into(),
        metadata: BTreeMap::new(),
    })
    .unwrap();
    let header = MessageHeader {
        channel_id: ch,
        sequence: 0,
        log_time: 0,
        publish_time: 0,
    };
    w.write_to_known_channel(&header, &json_step(&step(0, 0, &[1.0])))
        .unwrap();
    w.finish().unwrap();
    let e = err(&w.into_inner().into_inner());
    assert!(matches!(e, IngestError::McapMetadata { .. }), "{e:?}");
    assert_mentions(
        &e,
        &[
            "second Metadata record named `rollout`",
            "Metadata record at byte",
        ],
    );
}

#[test]
fn other_topics_are_ignored_and_episode_summaries_give_seeds() {
    let eps = small();
    let reference = ok(&jsonl(&eps, &small_metadata_json()));
    for enc in [Enc::Json, Enc::Protobuf] {
        let cfg = Cfg {
            noise: true,
            episodes: true,
            ..Cfg::new(enc, Some(mcap::Compression::Lz4))
        };
        let set = ok(&write(&cfg, &eps));
        assert_same(&set, &reference, &format!("{cfg:?}"));
        assert_eq!(set.seeds, vec![Some(11), None, Some(-3)]);
    }
    // Without summaries there are no seeds.
    let set = ok(&write(&Cfg::new(Enc::Protobuf, None), &eps));
    assert_eq!(set.seeds, vec![None, None, None]);
}

#[test]
fn episode_summaries_are_cross_checked() {
    let eps = small();
    let steps = steps_of(&eps);
    let cfg = Cfg {
        episodes: true,
        ..Cfg::new(Enc::Protobuf, None)
    };
    // Wrong length.
    let mut bad = eps.clone();
    bad[1].obs.push(vec![0.0; 3]);
    let e = err(&write_steps(&cfg, &steps, &bad, &[]));
    assert!(
        matches!(e, IngestError::McapEpisodeSummary { episode_id: 3, .. }),
        "{e:?}"
    );
    assert_eq!(e.location().unwrap().episode, Some(1));
    assert_mentions(
        &e,
        &[
            "episode 1",
            "episode id 3",
            "says 2 steps, but the episode has 1",
        ],
    );
    // Wrong flags.
    let mut bad = eps.clone();
    bad[0].terminated = false;
    bad[0].truncated = true;
    let e = err(&write_steps(&cfg, &steps, &bad, &[]));
    assert_mentions(
        &e,
        &[
            "episode 0",
            "says terminated = false, truncated = true",
            "terminated = true, truncated = false",
        ],
    );
    // A summary for an episode without steps.
    let mut bad = eps.clone();
    bad.push(Ep {
        id: 99,
        seed: Some(11),
        ..eps[1].clone()
    });
    let mut steps_plus = steps.clone();
    steps_plus.push(proto::Step {
        episode: 99,
        t: 0,
        truncated: true,
        ..steps[2].clone()
    });
    let ok_set = ok(&write_steps(&cfg, &steps_plus, &bad, &[]));
    assert_eq!(ok_set.episodes(), 4);
    assert_eq!(ok_set.seeds[3], Some(11));
    // (the writer above only emits a summary after its episode's steps; write one by hand)
    let mut recs = vec![
        proto_schema(1, proto::STEP_NAME),
        proto_schema(2, proto::EPISODE_NAME),
        proto_channel(1, rmcap::STEP_TOPIC),
        proto_channel(2, rmcap::EPISODE_TOPIC),
        (
            op::MESSAGE,
            message_body(1, &step(0, 0, &[1.0]).encode_to_vec()),
        ),
    ];
    let ghost = proto::Episode {
        episode: 5,
        steps: 1,
        ..Default::default()
    };
    recs.push((op::MESSAGE, message_body(2, &ghost.encode_to_vec())));
    let e = err(&raw_file(&recs));
    assert!(
        matches!(e, IngestError::McapEpisodeSummary { episode_id: 5, .. }),
        "{e:?}"
    );
    assert_mentions(&e, &["no steps on `/rollout/step`"]);
    // Two summaries for one episode.
    recs.pop();
    let one = proto::Episode {
        episode: 0,
        steps: 1,
        ..Default::default()
    };
    recs.push((op::MESSAGE, message_body(2, &one.encode_to_vec())));
    assert_eq!(ok(&raw_file(&recs)).episodes(), 1);
    recs.push((op::MESSAGE, message_body(2, &one.encode_to_vec())));
    assert_mentions(&err(&raw_file(&recs)), &["appears more than once"]);
}

#[test]
fn mixed_chunk_compressions() {
    let eps = small();
    let reference = ok(&jsonl(&eps, &small_metadata_json()));
    // Episode 0 in a zstd file, episodes 1 and 2 in an lz4 file with the same schema and
    // channel ids; splice their chunks into one file.
    let one_chunk = |c, part: &[Ep]| {
        let cfg = Cfg {
            chunk_size: Some(1 << 20),
            ..Cfg::new(Enc::Protobuf, Some(c))
        };
        write_steps(&cfg, &steps_of(part), &[], &[])
    };
    let a = one_chunk(mcap::Compression::Zstd, &eps[..1]);
    let b = one_chunk(mcap::Compression::Lz4, &eps[1..]);
    let chunk = |f: &[u8]| {
        let (at, len) = first(f, op::CHUNK);
        f[at..at + 9 + len].to_vec()
    };
    let (h_at, h_len) = first(&a, op::HEADER);
    let mut out = a[..h_at + 9 + h_len].to_vec();
    out.extend(chunk(&a));
    out.extend(chunk(&b));
    record(&mut out, op::DATA_END, &0u32.to_le_bytes());
    record(&mut out, op::FOOTER, &[0u8; 20]);
    out.extend_from_slice(mcap::MAGIC);
    let set = ok(&out);
    assert_eq!(set.source.compression, Compression::Mixed);
    assert_eq!(content_sha256(&set), content_sha256(&reference));
}

/// Item 7: `/rollout/episode` summaries in another shape (other field names such as
/// `length`, extra fields, a foreign protobuf schema) do not make a file unreadable: the
/// recognised fields are cross-checked, the rest is ignored and said in the set's notes
/// (the certificate's `input.notes`); a recognised field that disagrees is still an error,
/// and so is a `seed` that is not a whole number in the i64 range.
#[test]
fn episode_summaries_of_another_shape_are_ignored_with_a_note() {
    let file = |summary: &[u8]| {
        raw_file(&[
            (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
            (
                op::CHANNEL,
                channel_body(2, 0, rmcap::EPISODE_TOPIC, "json"),
            ),
            (
                op::MESSAGE,
                message_body(1, &json_step(&step(0, 0, &[1.0]))),
            ),
            (op::MESSAGE, message_body(2, summary)),
        ])
    };
    let set = ok(&file(
        br#"{"episode": 0, "length": 1, "return": 2.5, "seed": 7}"#,
    ));
    assert_eq!(set.seeds, vec![Some(7)]);
    let notes = set.notes.join("\n");
    assert!(
        notes.contains("`length`") || notes.contains("length"),
        "{notes}"
    );
    assert!(notes.contains("lack a usable `steps`"), "{notes}");
    let set = ok(&file(br#"{"id": "ep-0", "length": 1}"#));
    assert!(
        set.notes
            .join("\n")
            .contains("no unsigned-integer `episode`"),
        "{:?}",
        set.notes
    );
    let set = ok(&file(b"not json"));
    assert_eq!(set.episodes(), 1);
    assert!(!set.notes.is_empty());
    // Recognised and wrong: still refused.
    let e = err(&file(br#"{"episode": 0, "steps": 5, "extra": true}"#));
    assert_mentions(&e, &["says 5 steps"]);
    // A seed is data (the duplicate-seed check reads it): one that cannot be read is
    // refused as in JSONL, not dropped with a note.
    for seed in [
        "18446744073709551619",
        "9223372036854775808",
        "\"abc\"",
        "1.5",
        "true",
    ] {
        let summary = format!(r#"{{"episode": 0, "steps": 1, "seed": {seed}}}"#);
        let e = err(&file(summary.as_bytes()));
        assert_mentions(
            &e,
            &["episode 0", "declares `seed`", "whole number from -2^63"],
        );
    }
    assert_eq!(
        ok(&file(br#"{"episode": 0, "seed": null}"#)).seeds,
        vec![None]
    );
    // A protobuf summary channel with a foreign schema: ignored with a note.
    let set = ok(&raw_file(&[
        proto_schema(1, proto::STEP_NAME),
        (
            op::SCHEMA,
            schema_body(
                2,
                "other.EpisodeInfo",
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        proto_channel(1, rmcap::STEP_TOPIC),
        proto_channel(2, rmcap::EPISODE_TOPIC),
        (
            op::MESSAGE,
            message_body(1, &step(0, 0, &[1.0]).encode_to_vec()),
        ),
        (op::MESSAGE, message_body(2, b"\x08\x00\x10\x05")),
    ]));
    assert_eq!(set.episodes(), 1);
    let notes = set.notes.join("\n");
    assert!(
        notes.contains("channel 2") && notes.contains("ignored"),
        "{notes}"
    );
}
