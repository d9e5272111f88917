//! Hostile input: truncated files, trailing bytes, bad CRCs, unknown compression, schemas that
//! do not decode, steps out of order, bad values: each a precise error naming where.

use mcap::records::op;
use prost::Message as _;
use riskcert::ingest::mcap::{self as rmcap, RecordAt, SchemaProblem, StepOrder, proto};
use riskcert::ingest::{self, IngestError, Location};

use crate::support::ingest::{assert_mentions, err, ok};
use crate::support::mcap_files::*;

#[test]
fn truncated_file_is_rejected_with_where_it_ends() {
    let bytes = write(
        &Cfg::new(Enc::Protobuf, Some(mcap::Compression::Zstd)),
        &small(),
    );
    let recs = top_records(&bytes);
    let (_, chunk_at, chunk_len) = recs.iter().copied().find(|r| r.0 == op::CHUNK).unwrap();
    // Inside the first chunk.
    let cut = chunk_at + 60;
    let e = err(&bytes[..cut]);
    match &e {
        IngestError::McapTruncated { size, .. } => assert_eq!(*size, cut as u64),
        other => panic!("expected McapTruncated, got {other:?}"),
    }
    assert_mentions(
        &e,
        &[
            "truncated",
            &format!("ends at byte {cut}"),
            &format!("inside the Chunk record at byte {chunk_at}"),
            &format!("declared {chunk_len} bytes long"),
        ],
    );
    // Right after the Data End record: no summary, no footer.
    let (de_at, de_len) = first(&bytes, op::DATA_END);
    let cut = de_at + 9 + de_len;
    let e = err(&bytes[..cut]);
    assert_mentions(
        &e,
        &[
            &format!("ends at byte {cut}"),
            &format!("right after the complete Data End record at byte {de_at}"),
            "no Footer record",
        ],
    );
    // Inside a record header, inside the footer, inside the closing magic.
    let e = err(&bytes[..de_at + 4]);
    assert_mentions(
        &e,
        &[&format!("record starting at byte {de_at} (4 of 9 bytes)")],
    );
    let (f_at, _) = first(&bytes, op::FOOTER);
    assert_mentions(&err(&bytes[..f_at + 12]), &["inside the Footer record"]);
    assert_mentions(
        &err(&bytes[..bytes.len() - 3]),
        &["inside the closing MCAP magic"],
    );
    // Every cut point is an error, never a panic or a success.
    for cut in 8..bytes.len() {
        assert!(
            ingest::read_bytes(&bytes[..cut]).is_err(),
            "a file cut at {cut} of {} bytes was accepted",
            bytes.len()
        );
    }
}

#[test]
fn bytes_after_the_closing_magic_are_rejected() {
    let mut bytes = write(&Cfg::new(Enc::Protobuf, None), &small());
    let end = bytes.len();
    bytes.extend_from_slice(b"junk");
    let e = err(&bytes);
    assert_mentions(
        &e,
        &[
            "bytes follow the closing MCAP magic",
            &format!("end at byte {end}"),
        ],
    );
}

/// Finds `needle` in `hay` (once).
fn find(hay: &[u8], needle: &[u8]) -> usize {
    let hits: Vec<usize> = hay
        .windows(needle.len())
        .enumerate()
        .filter(|(_, w)| *w == needle)
        .map(|(i, _)| i)
        .collect();
    assert_eq!(hits.len(), 1, "needle found {} times", hits.len());
    hits[0]
}

#[test]
fn bad_crcs_are_rejected() {
    let eps = small();
    // A reward's bytes inside an uncompressed chunk: the message still decodes, the chunk
    // CRC does not match.
    let bytes = write(&Cfg::new(Enc::Protobuf, None), &eps);
    let at = find(&bytes, &1234567.891f64.to_le_bytes());
    let mut bad = bytes.clone();
    bad[at] ^= 1;
    let e = err(&bad);
    match &e {
        IngestError::McapCrc {
            what: "chunk",
            at:
                Some(RecordAt {
                    kind: "Chunk",
                    offset,
                }),
            ..
        } => {
            assert!((*offset as usize) < at);
        }
        other => panic!("expected a chunk CRC error, got {other:?}"),
    }
    assert_mentions(
        &e,
        &[
            "chunk CRC does not match",
            "Chunk record at byte",
            "corrupt",
        ],
    );

    // The data section CRC (in the Data End record).
    let (de_at, _) = first(&bytes, op::DATA_END);
    let mut bad = bytes.clone();
    bad[de_at + 9] ^= 0xff;
    let e = err(&bad);
    assert!(
        matches!(
            e,
            IngestError::McapCrc {
                what: "data section",
                ..
            }
        ),
        "{e:?}"
    );

    // The summary section CRC (in the Footer).
    let (f_at, _) = first(&bytes, op::FOOTER);
    let mut bad = bytes.clone();
    bad[f_at + 9 + 16] ^= 0xff;
    let e = err(&bad);
    assert!(
        matches!(
            e,
            IngestError::McapCrc {
                what: "summary section",
                ..
            }
        ),
        "{e:?}"
    );

    // A flipped byte inside compressed data: a CRC or decompression error naming the chunk.
    for c in [mcap::Compression::Zstd, mcap::Compression::Lz4] {
        let cfg = Cfg {
            chunk_size: Some(1 << 20),
            ..Cfg::new(Enc::Protobuf, Some(c))
        };
        let bytes = write(&cfg, &eps);
        let (at, len) = first(&bytes, op::CHUNK);
        for k in [len / 2, len - 8, len - 20] {
            let mut bad = bytes.clone();
            bad[at + 9 + k] ^= 0x10;
            match ingest::read_bytes(&bad) {
                Err(IngestError::McapCrc { .. } | IngestError::McapInvalid { .. }) => {}
                Err(e) => {
                    // A flip that still decompresses may produce a different step; only the
                    // CRC may report it.
                    panic!("{c:?} flip at {k}: {e:?}")
                }
                Ok(_) => panic!("{c:?} flip at {k} was accepted"),
            }
        }
    }
}

#[test]
fn unknown_compression_is_rejected() {
    let cfg = Cfg {
        chunk_size: Some(1 << 20),
        ..Cfg::new(Enc::Protobuf, Some(mcap::Compression::Lz4))
    };
    let mut bytes = write(&cfg, &small());
    let (at, _) = first(&bytes, op::CHUNK);
    // The compression string starts after opcode+length (9) and 32 header bytes.
    assert_eq!(&bytes[at + 9 + 32..at + 9 + 35], b"lz4");
    bytes[at + 9 + 34] = b'x';
    let e = err(&bytes);
    match &e {
        IngestError::McapCompression { compression, at: r } => {
            assert_eq!(compression, "lzx");
            assert_eq!(r.offset, at as u64);
        }
        other => panic!("expected McapCompression, got {other:?}"),
    }
    assert_mentions(
        &e,
        &[
            "compression `lzx`",
            &format!("Chunk record at byte {at}"),
            "`zstd`",
            "`lz4`",
        ],
    );
}

fn schema_problem(e: &IngestError) -> &SchemaProblem {
    match e {
        IngestError::McapSchema { problem, .. } => problem,
        other => panic!("expected McapSchema, got {other:?}"),
    }
}

#[test]
fn schemas_that_do_not_decode_or_differ_are_rejected() {
    let msg = message_body(1, &step(0, 0, &[1.0]).encode_to_vec());
    let file = |schema: Vec<u8>, encoding: &str| {
        raw_file(&[
            (op::SCHEMA, schema),
            (op::CHANNEL, channel_body(1, 1, rmcap::STEP_TOPIC, encoding)),
            (op::MESSAGE, msg.clone()),
        ])
    };
    // Not a FileDescriptorSet.
    let e = err(&file(
        schema_body(1, proto::STEP_NAME, "protobuf", b"\xff\xff\xff garbage"),
        "protobuf",
    ));
    assert!(
        matches!(schema_problem(&e), SchemaProblem::Schema { .. }),
        "{e:?}"
    );
    assert_mentions(
        &e,
        &[
            "channel 1 on `/rollout/step`",
            "does not decode as a protobuf FileDescriptorSet",
        ],
    );
    // Another message's name.
    let e = err(&file(
        schema_body(
            1,
            "foxglove.PointCloud",
            "protobuf",
            &proto::file_descriptor_set_bytes(),
        ),
        "protobuf",
    ));
    assert_eq!(
        schema_problem(&e),
        &SchemaProblem::SchemaName {
            expected: proto::STEP_NAME,
            found: "foxglove.PointCloud".into()
        }
    );
    // The right name, a different Step: field 3 is a double.
    let mut set = proto::file_descriptor_set();
    set.file[0].message_type[0].field[2].r#type =
        Some(prost_types::field_descriptor_proto::Type::Double as i32);
    let e = err(&file(
        schema_body(1, proto::STEP_NAME, "protobuf", &set.encode_to_vec()),
        "protobuf",
    ));
    assert_mentions(
        &e,
        &[
            "field 3 of `riskcert.rollout.v1.Step`",
            "`repeated double observation`",
            "expected `repeated float observation`",
        ],
    );
    // A descriptor without the message.
    let mut set = proto::file_descriptor_set();
    set.file[0].package = Some("other".into());
    let e = err(&file(
        schema_body(1, proto::STEP_NAME, "protobuf", &set.encode_to_vec()),
        "protobuf",
    ));
    assert_mentions(&e, &["defines no message `riskcert.rollout.v1.Step`"]);
    // A missing field.
    let mut set = proto::file_descriptor_set();
    set.file[0].message_type[0].field.pop();
    let e = err(&file(
        schema_body(1, proto::STEP_NAME, "protobuf", &set.encode_to_vec()),
        "protobuf",
    ));
    assert_mentions(&e, &["no field number 7 (`truncated`)"]);
    // A jsonschema that is not JSON.
    let json_msg = message_body(1, &json_step(&step(0, 0, &[1.0])));
    let e = err(&raw_file(&[
        (
            op::SCHEMA,
            schema_body(1, proto::STEP_NAME, "jsonschema", b"{not json"),
        ),
        (op::CHANNEL, channel_body(1, 1, rmcap::STEP_TOPIC, "json")),
        (op::MESSAGE, json_msg.clone()),
    ]));
    assert_mentions(&e, &["jsonschema schema is not a JSON object"]);
    // A schema encoding that does not fit the messages.
    let e = err(&file(
        schema_body(1, proto::STEP_NAME, "ros2msg", b"float32 x"),
        "protobuf",
    ));
    assert!(
        matches!(schema_problem(&e), SchemaProblem::SchemaEncoding { .. }),
        "{e:?}"
    );
    // An unsupported message encoding.
    let e = err(&file(schema_body(1, "x", "ros2msg", b""), "cdr"));
    assert_eq!(
        schema_problem(&e),
        &SchemaProblem::MessageEncoding {
            encoding: "cdr".into()
        }
    );
    // A broken schema on a channel nobody reads is fine.
    let ok_file = raw_file(&[
        (op::SCHEMA, schema_body(1, "x", "protobuf", b"\xff")),
        (op::CHANNEL, channel_body(1, 1, "/other", "protobuf")),
        (op::MESSAGE, msg.clone()),
        proto_schema(2, proto::STEP_NAME),
        proto_channel(2, rmcap::STEP_TOPIC),
        (
            op::MESSAGE,
            message_body(2, &step(0, 0, &[1.0]).encode_to_vec()),
        ),
    ]);
    assert_eq!(ok(&ok_file).episodes(), 1);
}

#[test]
fn step_messages_without_a_schema_are_rejected() {
    let msg = message_body(1, &step(0, 0, &[1.0]).encode_to_vec());
    // protobuf without a schema.
    let e = err(&raw_file(&[
        (
            op::CHANNEL,
            channel_body(1, 0, rmcap::STEP_TOPIC, "protobuf"),
        ),
        (op::MESSAGE, msg.clone()),
    ]));
    assert_eq!(
        schema_problem(&e),
        &SchemaProblem::NoSchema {
            expected: proto::STEP_NAME
        }
    );
    assert_mentions(&e, &["`/rollout/step`", "has no schema (schema id 0)"]);
    // A schema id that no Schema record defines.
    let e = err(&raw_file(&[
        (
            op::CHANNEL,
            channel_body(1, 4, rmcap::STEP_TOPIC, "protobuf"),
        ),
        (op::MESSAGE, msg.clone()),
    ]));
    assert_eq!(schema_problem(&e), &SchemaProblem::UnknownSchema { id: 4 });
    // A message on a channel that no Channel record defines.
    let e = err(&raw_file(&[(op::MESSAGE, msg.clone())]));
    assert!(matches!(e, IngestError::McapInvalid { .. }), "{e:?}");
    assert_mentions(&e, &["names channel 1", "no Channel record"]);
    // json without a schema is fine (the MCAP spec allows schemaless json).
    let ok_file = raw_file(&[
        (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
        (
            op::MESSAGE,
            message_body(1, &json_step(&step(0, 0, &[1.0]))),
        ),
    ]);
    assert_eq!(ok(&ok_file).steps(), 1);
}

fn order_problem(e: &IngestError) -> (&StepOrder, Location) {
    match e {
        IngestError::McapStepOrder { problem, at, .. } => (problem, *at),
        other => panic!("expected McapStepOrder, got {other:?}"),
    }
}

fn at(episode: usize, step: usize) -> Location {
    Location {
        episode: Some(episode),
        line: None,
        step: Some(step),
    }
}

#[test]
fn steps_must_be_contiguous_and_counted_from_zero() {
    let s = |e, t| step(e, t, &[1.0, 2.0]);
    // Duplicate t.
    let e = err(&raw_steps(&[s(5, 0), s(5, 1), s(5, 1)]));
    assert_eq!(
        order_problem(&e),
        (&StepOrder::Duplicate { t: 1, expected: 2 }, at(0, 2))
    );
    // `step` is the message's place in its episode (the third), not its `t`.
    assert_mentions(
        &e,
        &["episode 0, step 2", "episode id 5", "t = 1 appears again"],
    );
    // Missing t.
    let e = err(&raw_steps(&[s(5, 0), s(5, 1), s(5, 4)]));
    assert_eq!(
        order_problem(&e),
        (
            &StepOrder::Gap {
                expected: 2,
                got: 4
            },
            at(0, 2)
        )
    );
    assert_mentions(
        &e,
        &[
            "episode 0, step 2",
            "t jumps to 4 after 1",
            "t = 2..4 are missing",
        ],
    );
    // An episode that does not start at 0.
    let e = err(&raw_steps(&[s(5, 0), s(6, 1)]));
    assert_eq!(
        order_problem(&e),
        (&StepOrder::FirstNotZero { t: 1 }, at(1, 0))
    );
    // Steps of episode 5 after episode 6 began.
    let e = err(&raw_steps(&[s(5, 0), s(6, 0), s(5, 1)]));
    assert_eq!(
        order_problem(&e),
        (&StepOrder::NotContiguous { interrupted_by: 1 }, at(0, 1))
    );
    assert_mentions(&e, &["continues after episode 1 began", "contiguous"]);
    // A step after the terminal step.
    let mut end = s(5, 1);
    end.terminated = true;
    let e = err(&raw_steps(&[s(5, 0), end.clone(), s(5, 2)]));
    assert_eq!(
        order_problem(&e),
        (
            &StepOrder::AfterEnd {
                end: 1,
                flag: "terminated"
            },
            at(0, 2)
        )
    );
    // Both flags.
    let mut both = end.clone();
    both.truncated = true;
    let e = err(&raw_steps(&[s(5, 0), both]));
    assert!(
        matches!(e, IngestError::BothFlags { at: l } if l == at(0, 1)),
        "{e:?}"
    );
}

/// Records are decoded on a second thread, a few batches of ≈ 256 KiB behind the reader: a
/// step-order error deep in a 1.3 MB file is still the one at its step, and an integrity
/// error after it (here the file cut short) is still the one reported, since the first
/// content error is only returned once the whole file has been read.
#[test]
fn a_late_content_error_is_located_and_loses_to_a_later_truncation() {
    let obs = [0.25f32; 64];
    let steps: Vec<proto::Step> = (0..4_000u64)
        .filter(|&t| t != 3_000)
        .map(|t| step(7, t, &obs))
        .collect();
    let bytes = raw_steps(&steps);
    assert!(bytes.len() > 1_000_000, "{} bytes", bytes.len());
    let e = err(&bytes);
    assert_eq!(
        order_problem(&e),
        (
            &StepOrder::Gap {
                expected: 3_000,
                got: 3_001
            },
            at(0, 3_000)
        )
    );
    let cut = bytes.len() - 100;
    match err(&bytes[..cut]) {
        IngestError::McapTruncated { size, .. } => assert_eq!(size, cut as u64),
        other => panic!("expected McapTruncated, got {other:?}"),
    }
    // Without the gap the same file reads, every step in order.
    let whole: Vec<proto::Step> = (0..4_000u64).map(|t| step(7, t, &obs)).collect();
    let set = ok(&raw_steps(&whole));
    assert_eq!(set.steps(), 4_000);
    assert_eq!(set.observations.len(), 4_000 * 64);
}

#[test]
fn episodes_are_ordered_by_first_appearance() {
    let s = |e, t, x: f32| step(e, t, &[x, x]);
    let mut last = s(1, 1, 4.0);
    last.truncated = true;
    let set = ok(&raw_steps(&[
        s(9, 0, 1.0),
        s(9, 1, 2.0),
        s(1, 0, 3.0),
        last,
        s(4, 0, 5.0),
    ]));
    assert_eq!(set.episode_offsets, vec![0, 2, 4, 5]);
    assert_eq!(set.truncated, vec![false, true, false]);
    assert_eq!(set.terminated, vec![false, false, false]);
    assert_eq!(
        set.observations,
        vec![1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 5.0, 5.0]
    );
    assert_eq!((set.obs_dim, set.act_dim), (2, 1));
}

#[test]
fn dimension_changes_and_bad_values_are_located() {
    // The observation dimension changes mid-episode.
    let e = err(&raw_steps(&[
        step(0, 0, &[1.0, 2.0, 3.0]),
        step(0, 1, &[1.0, 2.0, 3.0]),
        step(0, 2, &[1.0, 2.0]),
    ]));
    match &e {
        IngestError::Dimension {
            at: l,
            field,
            got,
            expected,
        } => {
            assert_eq!(
                (*l, *field, *got, *expected),
                (at(0, 2), "observation", 2, 3)
            );
        }
        other => panic!("expected Dimension, got {other:?}"),
    }
    assert_mentions(
        &e,
        &[
            "episode 0, step 2",
            "`observation` has 2 values, expected 3",
        ],
    );
    // The action dimension changes in a later episode.
    let mut b = step(1, 0, &[1.0]);
    b.action = vec![];
    let e = err(&raw_steps(&[step(0, 0, &[1.0]), b]));
    assert!(
        matches!(
            e,
            IngestError::Dimension {
                field: "action",
                got: 0,
                expected: 1,
                ..
            }
        ),
        "{e:?}"
    );
    // An empty observation.
    let e = err(&raw_steps(&[step(0, 0, &[])]));
    assert!(matches!(e, IngestError::ZeroObsDim { .. }), "{e:?}");
    // Named as the MCAP message names it (the JSON field is `observations`).
    assert_mentions(&e, &["field `observation` has 0 values"]);
    // NaN and infinities.
    let e = err(&raw_steps(&[step(0, 0, &[1.0]), step(0, 1, &[f32::NAN])]));
    assert!(
        matches!(
            e,
            IngestError::NonFinite {
                field: "observation",
                index: Some(0),
                ..
            }
        ),
        "{e:?}"
    );
    let mut r = step(0, 0, &[1.0]);
    r.reward = f64::INFINITY;
    let e = err(&raw_steps(&[r]));
    assert!(
        matches!(
            e,
            IngestError::NonFinite {
                field: "reward",
                ..
            }
        ),
        "{e:?}"
    );
    // A JSON number beyond f32.
    let json = br#"{"episode":0,"t":0,"observation":[1e39],"action":[],"reward":0,"terminated":false,"truncated":false}"#;
    let e = err(&raw_file(&[
        (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
        (op::MESSAGE, message_body(1, json)),
    ]));
    assert_mentions(&e, &["`observation` value 0 is 1e39, which overflows f32"]);
    // Finite in f32, but beyond what the value network can square.
    let e = err(&raw_steps(&[step(0, 0, &[1.0]), step(0, 1, &[2e19])]));
    assert!(
        matches!(
            e,
            IngestError::ObservationTooLarge {
                field: "observation",
                index: 0,
                ..
            }
        ),
        "{e:?}"
    );
    assert_mentions(&e, &["step 1", "1.8e19"]);
}

#[test]
fn messages_that_do_not_decode_are_located() {
    let json = |m: &[u8]| {
        raw_file(&[
            (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
            (
                op::MESSAGE,
                message_body(1, &json_step(&step(0, 0, &[1.0]))),
            ),
            (op::MESSAGE, message_body(1, m)),
        ])
    };
    let e = err(&json(
        br#"{"episode":0,"t":1,"observation":[1],"action":[0.5],"reward":1}"#,
    ));
    match &e {
        IngestError::McapMessage {
            index,
            topic,
            encoding,
            ..
        } => {
            assert_eq!((*index, *topic, *encoding), (1, "/rollout/step", "json"));
        }
        other => panic!("expected McapMessage, got {other:?}"),
    }
    assert_mentions(
        &e,
        &[
            "message 1 on `/rollout/step` (json)",
            "Message record at byte",
            "missing field `terminated`",
        ],
    );
    let e = err(&json(b"{\"episode\": \"zero\"}"));
    assert_mentions(&e, &["invalid type"]);
    // protobuf garbage.
    let mut recs = vec![
        proto_schema(1, proto::STEP_NAME),
        proto_channel(1, rmcap::STEP_TOPIC),
    ];
    recs.push((op::MESSAGE, message_body(1, b"\x1a\xff\xff\xff\xff\x0f")));
    let e = err(&raw_file(&recs));
    assert!(
        matches!(
            e,
            IngestError::McapMessage {
                index: 0,
                encoding: "protobuf",
                ..
            }
        ),
        "{e:?}"
    );
}

/// JSON step messages are objects read by name: a positional array (which serde's derive
/// also reads) is refused naming the message, where a writer's other field order had its
/// end flags swapped without a word (ingest probe); `episode` and `t` written as whole
/// floats read as the integers they are, as counts do in JSONL, and a fraction is refused.
#[test]
fn json_steps_are_objects_with_whole_ids() {
    let json = |msgs: &[&[u8]]| {
        let mut recs = vec![(op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json"))];
        recs.extend(msgs.iter().map(|m| (op::MESSAGE, message_body(1, m))));
        raw_file(&recs)
    };
    let array: &[u8] = br#" [0, 0, [1.0], [0.5], 1.0, true, false]"#;
    assert_mentions(
        &err(&json(&[array])),
        &[
            "message 0 on `/rollout/step` (json)",
            "must be an object",
            "read by name",
        ],
    );
    let first: &[u8] = br#"{"episode": 0.0, "t": 0.0, "observation": [1], "action": [0.5], "reward": 1, "terminated": false, "truncated": false}"#;
    let last: &[u8] = br#"{"episode": 0.0, "t": 1.0, "observation": [2], "action": [0.5], "reward": 1, "terminated": true, "truncated": false}"#;
    let set = ok(&json(&[first, last]));
    assert_eq!(
        (set.episodes(), set.steps(), set.terminated[0]),
        (1, 2, true)
    );
    let half: &[u8] = br#"{"episode": 0, "t": 0.5, "observation": [1], "action": [0.5], "reward": 1, "terminated": false, "truncated": false}"#;
    assert_mentions(&err(&json(&[half])), &["expected a whole number ≥ 0"]);
}

#[test]
fn files_without_steps_are_rejected() {
    let e = err(&raw_file(&[(
        op::CHANNEL,
        channel_body(1, 0, "/camera", "cdr"),
    )]));
    assert!(matches!(e, IngestError::McapNoSteps { .. }), "{e:?}");
    assert_mentions(
        &e,
        &["no messages on `/rollout/step`", "its topics: /camera"],
    );
    let e = err(&raw_file(&[]));
    assert_mentions(&e, &["its topics: none"]);
    // gzip around MCAP is not read.
    use std::io::Write;
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(&write(&Cfg::new(Enc::Protobuf, None), &small()))
        .unwrap();
    let e = err(&gz.finish().unwrap());
    assert!(matches!(e, IngestError::UnsupportedFormat { .. }), "{e:?}");
    assert_mentions(
        &e,
        &["gzip-compressed MCAP", "upload the .mcap file itself"],
    );
}

/// A schema is checked once however many channels name it: one 2 MB jsonschema schema named
/// by 2,000 `/rollout/episode` channels (each with a summary) reads in one pass, where each
/// channel's first message parsed the whole schema again (4 GB of JSON for a 2 MB file;
/// over a minute at 4 MB, fuzzing probe). And summary channels of another shape are named in
/// the notes eight at a time, the rest counted: 65,536 channels made as many notes.
#[test]
fn schemas_are_checked_once_and_ignored_channels_are_counted() {
    let big = format!(r#"{{"a": [{}]}}"#, vec!["0"; 1 << 20].join(","));
    let mut records = vec![
        (
            op::SCHEMA,
            schema_body(1, proto::EPISODE_NAME, "jsonschema", big.as_bytes()),
        ),
        // A schema a JSON channel cannot use: its summaries are ignored, with a note.
        (
            op::SCHEMA,
            schema_body(2, proto::EPISODE_NAME, "protobuf", b""),
        ),
        (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
        (
            op::MESSAGE,
            message_body(1, &json_step(&step(0, 0, &[1.0]))),
        ),
    ];
    for c in 2..2_002u16 {
        records.push((
            op::CHANNEL,
            channel_body(c, 1, rmcap::EPISODE_TOPIC, "json"),
        ));
        // Not a usable summary (no `episode`): counted in a note, never matched twice.
        records.push((op::MESSAGE, message_body(c, br#"{"note": 1}"#)));
    }
    for c in 3_000..3_020u16 {
        records.push((
            op::CHANNEL,
            channel_body(c, 2, rmcap::EPISODE_TOPIC, "json"),
        ));
        records.push((op::MESSAGE, message_body(c, br#"{"episode": 0}"#)));
    }
    let set = ok(&raw_file(&records));
    assert_eq!(set.episodes(), 1);
    let named = set
        .notes
        .iter()
        .filter(|n| n.contains("its summaries were ignored"))
        .count();
    assert_eq!(named, 8, "{:#?}", set.notes);
    assert!(
        set.notes
            .iter()
            .any(|n| n.contains("12 more channels were ignored likewise")),
        "{:#?}",
        set.notes
    );
}

/// A string map (a Metadata record's, of any name, or a Channel's) of 150,000 short keys
/// reads in one pass: each key was compared with every key before it (8 s for 2 MB, 63 s for
/// 8 MB; re-probe). A key given twice is still refused, named in at most 64 characters.
#[test]
fn large_string_maps_are_read_in_one_pass() {
    let map = |keys: &[String]| {
        let mut body = Vec::new();
        for k in keys {
            mstr(&mut body, k);
            mstr(&mut body, "x");
        }
        let mut out = (body.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(&body);
        out
    };
    let keys: Vec<String> = (0..150_000).map(|i| format!("k{i}")).collect();
    let metadata = |keys: &[String]| {
        let mut b = Vec::new();
        mstr(&mut b, "other");
        b.extend_from_slice(&map(keys));
        b
    };
    let mut ignored = channel_body(2, 0, "/ignored", "json");
    ignored.truncate(ignored.len() - 4);
    ignored.extend_from_slice(&map(&keys));
    let file = |extra: (u8, Vec<u8>)| {
        raw_file(&[
            (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
            (
                op::MESSAGE,
                message_body(1, &json_step(&step(0, 0, &[1.0]))),
            ),
            extra,
        ])
    };
    assert_eq!(ok(&file((op::METADATA, metadata(&keys)))).episodes(), 1);
    assert_eq!(ok(&file((op::CHANNEL, ignored))).episodes(), 1);
    let mut twice = keys.clone();
    twice.push("k".repeat(10_000));
    twice.push("k".repeat(10_000));
    let e = err(&file((op::METADATA, metadata(&twice)))).to_string();
    assert!(e.contains("twice") && e.len() < 1_000, "{}", &e[..200]);
}

/// The `rollout` Metadata record's values are bounded as a JSON upload's metadata is: at
/// most 32,768 JSON values in all (a value of nested objects cost ~110× its size in memory
/// before the 64 KiB check), and a JSON value with a key given twice is refused, naming it;
/// a value that is not JSON stays a string.
#[test]
fn run_metadata_values_are_bounded_while_they_parse() {
    let file = |entries: &[(&str, String)]| {
        let mut map = Vec::new();
        for (k, v) in entries {
            mstr(&mut map, k);
            mstr(&mut map, v);
        }
        let mut body = Vec::new();
        mstr(&mut body, rmcap::METADATA_NAME);
        body.extend_from_slice(&(map.len() as u32).to_le_bytes());
        body.extend_from_slice(&map);
        raw_file(&[
            (op::METADATA, body),
            (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
            (
                op::MESSAGE,
                message_body(1, &json_step(&step(0, 0, &[1.0]))),
            ),
        ])
    };
    let zeros = |n: usize| format!("[{}]", vec!["0"; n].join(","));
    let set = ok(&file(&[
        ("env_id", "Ant-v4".into()),
        ("x", zeros(30_000)),
        ("note", "{not json".into()),
        // A short git hash of digits and one `e`, and one of digits only: strings, not a
        // refused upload ("number out of range") or a rounded float (ingest probe).
        ("commit", "12e3456".into()),
        ("build", "12345678901234567890123".into()),
        ("max_episode_steps", "1000".into()),
    ]));
    let m = &set.metadata;
    assert_eq!(m["x"].as_array().unwrap().len(), 30_000);
    assert_eq!(m["note"], "{not json");
    assert_eq!(m["commit"], "12e3456");
    assert_eq!(m["build"], "12345678901234567890123");
    assert_eq!(m["max_episode_steps"], 1000);
    let e = err(&file(&[("x", zeros(30_000)), ("y", zeros(3_000))])).to_string();
    assert!(e.contains("the value of `y`: more than"), "{e}");
    let e = err(&file(&[("w", r#"{"a": 1, "a": 2}"#.into())])).to_string();
    assert!(
        e.contains("the value of `w`: the key `a` appears twice"),
        "{e}"
    );
    // Entries that are not JSON count too (each was kept as a string whatever the count).
    let keys: Vec<String> = (0..40_000).map(|i| format!("k{i}")).collect();
    let many: Vec<(&str, String)> = keys.iter().map(|k| (k.as_str(), "x".into())).collect();
    let e = err(&file(&many)).to_string();
    assert!(e.contains("more than 32768 values"), "{e}");
}

/// A JSON `/rollout/episode` summary is counted while it parses: one of more than 4,096
/// values is no summary of ours and is ignored with a note (16 MB of nested objects in
/// summaries took 1.8 GB), and a jsonschema schema is only checked to be an object, not
/// built (a schema of nested objects cost 110× its size).
#[test]
fn summaries_and_json_schemas_are_not_built_whole() {
    let info = vec![r#"{"a":{"a":1}}"#; 2_000].join(",");
    let schema = format!(r#"{{"x": [{info}]}}"#);
    let summary = format!(r#"{{"episode": 0, "steps": 1, "info": [{info}]}}"#);
    let set = ok(&raw_file(&[
        (
            op::SCHEMA,
            schema_body(1, proto::EPISODE_NAME, "jsonschema", schema.as_bytes()),
        ),
        (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
        (
            op::CHANNEL,
            channel_body(2, 1, rmcap::EPISODE_TOPIC, "json"),
        ),
        (
            op::MESSAGE,
            message_body(1, &json_step(&step(0, 0, &[1.0]))),
        ),
        (op::MESSAGE, message_body(2, summary.as_bytes())),
    ]));
    assert_eq!(set.episodes(), 1);
    let ignored = "1 summaries have no unsigned-integer `episode` field (or are no JSON object of at most 4096 values, each key once)";
    assert!(
        set.notes.iter().any(|n| n.contains(ignored)),
        "{:#?}",
        set.notes
    );
    // A schema that is JSON but no object is still refused.
    let e = err(&raw_file(&[
        (
            op::SCHEMA,
            schema_body(1, proto::STEP_NAME, "jsonschema", b"  [1, 2]"),
        ),
        (op::CHANNEL, channel_body(1, 1, rmcap::STEP_TOPIC, "json")),
        (
            op::MESSAGE,
            message_body(1, &json_step(&step(0, 0, &[1.0]))),
        ),
    ]));
    assert_mentions(&e, &["jsonschema schema is not a JSON object"]);
}
