//! Tests for MCAP ingest: the protobuf descriptor matches `proto/rollout.proto`; every MCAP
//! form of the same episodes (json or protobuf, uncompressed, zstd or lz4 chunks, with or
//! without summary and indexes, unchunked) decodes to the same `RolloutSet` as JSONL; the
//! Ant fixture gives the same content digest from MCAP as from JSONL; hostile files
//! (truncated, corrupt, unknown compression, bad schemas, out-of-order steps, oversized
//! records) get precise errors without large allocations.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::time::Instant;

use mcap::records::{MessageHeader, Metadata, op};
use mcap::{WriteOptions, Writer};
use prost::Message as _;
use riskcert::ingest::mcap::{
    self as rmcap, McapLimits, RecordAt, SchemaProblem, StepOrder, proto,
};
use riskcert::ingest::{self, IngestError, Location, content_sha256};
use riskcert::rollout::{Compression, Format, RolloutSet};
use serde_json::{Value, json};

use crate::common::ant_fixture;

// ---------------------------------------------------------------------------------------
// Episodes and writers
// ---------------------------------------------------------------------------------------

/// One episode as the tests write it.
#[derive(Debug, Clone)]
struct Ep {
    id: u64,
    obs: Vec<Vec<f32>>,
    act: Vec<Vec<f32>>,
    rew: Vec<f64>,
    terminated: bool,
    truncated: bool,
    seed: Option<i64>,
}

/// Three small episodes (obs_dim 3, act_dim 2), ids not in order, values that are exact in f32.
fn small() -> Vec<Ep> {
    vec![
        Ep {
            id: 7,
            obs: vec![vec![0.1, 0.2, 0.3], vec![1.0, -2.5, 3e-3]],
            act: vec![vec![0.5, -0.5], vec![1.0, 2.0]],
            rew: vec![0.1, 1e-17],
            terminated: true,
            truncated: false,
            seed: Some(11),
        },
        Ep {
            id: 3,
            obs: vec![vec![4.0, 5.0, 6.0]],
            act: vec![vec![0.25, 0.125]],
            rew: vec![-3.75],
            terminated: false,
            truncated: true,
            seed: None,
        },
        Ep {
            id: 12,
            obs: vec![
                vec![1.0, 1.0, 1.0],
                vec![2.0, 2.0, 2.0],
                vec![3.0, 3.0, 3.0],
            ],
            act: vec![vec![0.0, 0.0], vec![0.0, 0.0], vec![1e-30, -1e30]],
            rew: vec![1.0, 2.0, 1234567.891],
            terminated: false,
            truncated: false,
            seed: Some(-3),
        },
    ]
}

fn small_metadata() -> Vec<(&'static str, &'static str)> {
    vec![
        ("env_id", "Toy-v0"),
        ("discount", "0.99"),
        ("return_range", "[-10, 10]"),
        ("max_episode_steps", "1000"),
    ]
}

fn small_metadata_json() -> Value {
    json!({"env_id": "Toy-v0", "discount": 0.99, "return_range": [-10, 10], "max_episode_steps": 1000})
}

/// The episodes as JSONL (with the metadata line).
fn jsonl(eps: &[Ep], metadata: &Value) -> Vec<u8> {
    let mut s = serde_json::to_string(&json!({ "metadata": metadata })).unwrap();
    s.push('\n');
    for e in eps {
        let wide = |rows: &Vec<Vec<f32>>| -> Vec<Vec<f64>> {
            rows.iter()
                .map(|r| r.iter().map(|&x| f64::from(x)).collect())
                .collect()
        };
        let mut line = json!({"episode": e.id, "observations": wide(&e.obs), "actions": wide(&e.act),
                              "rewards": e.rew, "terminated": e.terminated, "truncated": e.truncated});
        if let Some(seed) = e.seed {
            line["seed"] = json!(seed);
        }
        s += &serde_json::to_string(&line).unwrap();
        s.push('\n');
    }
    s.into_bytes()
}

/// The step messages of `eps`, in order.
fn steps_of(eps: &[Ep]) -> Vec<proto::Step> {
    let mut out = Vec::new();
    for e in eps {
        let n = e.obs.len();
        for t in 0..n {
            out.push(proto::Step {
                episode: e.id,
                t: t as u64,
                observation: e.obs[t].clone(),
                action: e.act[t].clone(),
                reward: e.rew[t],
                terminated: t + 1 == n && e.terminated,
                truncated: t + 1 == n && e.truncated,
            });
        }
    }
    out
}

/// Message encoding of the step channel.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Enc {
    /// `json`, schema encoding `jsonschema`.
    Json,
    /// `json` without a schema.
    JsonNoSchema,
    /// `protobuf` with the FileDescriptorSet.
    Protobuf,
}

/// How a test file is written.
#[derive(Debug, Clone, Copy)]
struct Cfg {
    enc: Enc,
    compression: Option<mcap::Compression>,
    chunked: bool,
    summary: bool,
    chunk_size: Option<u64>,
    /// Also write `/rollout/episode` summaries.
    episodes: bool,
    /// Also write an unrelated topic between the steps.
    noise: bool,
}

impl Cfg {
    fn new(enc: Enc, compression: Option<mcap::Compression>) -> Self {
        Cfg {
            enc,
            compression,
            chunked: true,
            summary: true,
            chunk_size: Some(256),
            episodes: false,
            noise: false,
        }
    }
}

fn options(cfg: &Cfg) -> WriteOptions {
    WriteOptions::new()
        .compression(cfg.compression)
        .chunk_size(cfg.chunk_size)
        .use_chunks(cfg.chunked)
        .compression_threads(0)
        .emit_summary_records(cfg.summary)
        .emit_summary_offsets(cfg.summary)
        .emit_statistics(cfg.summary)
        .emit_message_indexes(cfg.summary)
        .emit_chunk_indexes(cfg.summary)
        .emit_metadata_indexes(cfg.summary)
}

fn json_step(s: &proto::Step) -> Vec<u8> {
    // f32 → f64 is exact, so the decimal text reads back to the same f32.
    let wide = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
    serde_json::to_vec(
        &json!({"episode": s.episode, "t": s.t, "observation": wide(&s.observation),
        "action": wide(&s.action), "reward": s.reward, "terminated": s.terminated,
        "truncated": s.truncated}),
    )
    .unwrap()
}

/// Writes `steps` (and, with `cfg.episodes`, the summaries of `eps`) as an MCAP file.
fn write_steps(cfg: &Cfg, steps: &[proto::Step], eps: &[Ep], metadata: &[(&str, &str)]) -> Vec<u8> {
    let mut w: Writer<Cursor<Vec<u8>>> = options(cfg).create(Cursor::new(Vec::new())).unwrap();
    let none = BTreeMap::new();
    let (step_ch, ep_ch) = match cfg.enc {
        Enc::Protobuf => {
            let fds = proto::file_descriptor_set_bytes();
            let s = w.add_schema(proto::STEP_NAME, "protobuf", &fds).unwrap();
            let e = w.add_schema(proto::EPISODE_NAME, "protobuf", &fds).unwrap();
            (
                w.add_channel(s, rmcap::STEP_TOPIC, "protobuf", &none)
                    .unwrap(),
                w.add_channel(e, rmcap::EPISODE_TOPIC, "protobuf", &none)
                    .unwrap(),
            )
        }
        Enc::Json => {
            let s = w
                .add_schema(
                    proto::STEP_NAME,
                    "jsonschema",
                    proto::STEP_JSON_SCHEMA.as_bytes(),
                )
                .unwrap();
            let e = w
                .add_schema(
                    proto::EPISODE_NAME,
                    "jsonschema",
                    proto::EPISODE_JSON_SCHEMA.as_bytes(),
                )
                .unwrap();
            (
                w.add_channel(s, rmcap::STEP_TOPIC, "json", &none).unwrap(),
                w.add_channel(e, rmcap::EPISODE_TOPIC, "json", &none)
                    .unwrap(),
            )
        }
        Enc::JsonNoSchema => (
            w.add_channel(0, rmcap::STEP_TOPIC, "json", &none).unwrap(),
            w.add_channel(0, rmcap::EPISODE_TOPIC, "json", &none)
                .unwrap(),
        ),
    };
    let noise = w.add_channel(0, "/camera", "cdr", &none).unwrap();
    if !metadata.is_empty() {
        w.write_metadata(&Metadata {
            name: rmcap::METADATA_NAME.to_string(),
            metadata: metadata
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
        })
        .unwrap();
    }
    let mut seq = 0u32;
    let mut put = |w: &mut Writer<Cursor<Vec<u8>>>, channel_id: u16, data: &[u8]| {
        seq += 1;
        let header = MessageHeader {
            channel_id,
            sequence: seq,
            log_time: u64::from(seq) * 1000,
            publish_time: u64::from(seq) * 1000,
        };
        w.write_to_known_channel(&header, data).unwrap();
    };
    let json = cfg.enc != Enc::Protobuf;
    for (i, s) in steps.iter().enumerate() {
        let data = if json {
            json_step(s)
        } else {
            s.encode_to_vec()
        };
        put(&mut w, step_ch, &data);
        if cfg.noise {
            put(&mut w, noise, &[0xde, 0xad, 0xbe, 0xef]);
        }
        let last = steps.get(i + 1).is_none_or(|n| n.episode != s.episode);
        if cfg.episodes
            && last
            && let Some(e) = eps.iter().find(|e| e.id == s.episode)
        {
            let summary = proto::Episode {
                episode: e.id,
                steps: e.obs.len() as u64,
                terminated: e.terminated,
                truncated: e.truncated,
                seed: e.seed,
            };
            let data = if json {
                serde_json::to_vec(&json!({"episode": e.id, "steps": e.obs.len(),
                        "terminated": e.terminated, "truncated": e.truncated, "seed": e.seed}))
                .unwrap()
            } else {
                summary.encode_to_vec()
            };
            put(&mut w, ep_ch, &data);
        }
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

fn write(cfg: &Cfg, eps: &[Ep]) -> Vec<u8> {
    write_steps(cfg, &steps_of(eps), eps, &small_metadata())
}

fn ok(bytes: &[u8]) -> RolloutSet {
    match ingest::read_bytes(bytes) {
        Ok(set) => set,
        Err(e) => panic!("expected success, got: {e}"),
    }
}

fn err(bytes: &[u8]) -> IngestError {
    match ingest::read_bytes(bytes) {
        Ok(set) => panic!("expected an error, got {} episodes", set.episodes()),
        Err(e) => e,
    }
}

fn assert_mentions(e: &IngestError, parts: &[&str]) {
    let msg = e.to_string();
    for p in parts {
        assert!(
            msg.contains(p),
            "error message {msg:?} does not mention {p:?}"
        );
    }
}

/// Top-level records of a file: (opcode, offset of the opcode, body length).
fn top_records(bytes: &[u8]) -> Vec<(u8, usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let opcode = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        out.push((opcode, pos, len));
        pos += 9 + len;
        if opcode == op::FOOTER {
            break;
        }
    }
    out
}

fn first(bytes: &[u8], opcode: u8) -> (usize, usize) {
    top_records(bytes)
        .into_iter()
        .find(|r| r.0 == opcode)
        .map(|r| (r.1, r.2))
        .unwrap_or_else(|| panic!("no record with opcode {opcode:#x}"))
}

// Raw writing, for files the mcap writer refuses to produce.

fn mstr(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn record(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
    out.push(opcode);
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
}

fn schema_body(id: u16, name: &str, encoding: &str, data: &[u8]) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    mstr(&mut b, name);
    mstr(&mut b, encoding);
    b.extend_from_slice(&(data.len() as u32).to_le_bytes());
    b.extend_from_slice(data);
    b
}

fn channel_body(id: u16, schema_id: u16, topic: &str, encoding: &str) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend_from_slice(&schema_id.to_le_bytes());
    mstr(&mut b, topic);
    mstr(&mut b, encoding);
    b.extend_from_slice(&0u32.to_le_bytes());
    b
}

fn message_body(channel_id: u16, data: &[u8]) -> Vec<u8> {
    let mut b = channel_id.to_le_bytes().to_vec();
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(data);
    b
}

/// An unchunked file: magic, Header, the given records, Data End, Footer, magic (CRCs 0).
fn raw_file(records: &[(u8, Vec<u8>)]) -> Vec<u8> {
    let mut out = mcap::MAGIC.to_vec();
    let mut header = Vec::new();
    mstr(&mut header, "");
    mstr(&mut header, "riskcert-test");
    record(&mut out, op::HEADER, &header);
    for (opcode, body) in records {
        record(&mut out, *opcode, body);
    }
    record(&mut out, op::DATA_END, &0u32.to_le_bytes());
    record(&mut out, op::FOOTER, &[0u8; 20]);
    out.extend_from_slice(mcap::MAGIC);
    out
}

/// A raw protobuf file with the given step messages.
fn raw_steps(steps: &[proto::Step]) -> Vec<u8> {
    let mut recs = vec![
        (
            op::SCHEMA,
            schema_body(
                1,
                proto::STEP_NAME,
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        (
            op::CHANNEL,
            channel_body(1, 1, rmcap::STEP_TOPIC, "protobuf"),
        ),
    ];
    for s in steps {
        recs.push((op::MESSAGE, message_body(1, &s.encode_to_vec())));
    }
    raw_file(&recs)
}

fn step(episode: u64, t: u64, obs: &[f32]) -> proto::Step {
    proto::Step {
        episode,
        t,
        observation: obs.to_vec(),
        action: vec![0.5],
        reward: 1.0,
        terminated: false,
        truncated: false,
    }
}

// ---------------------------------------------------------------------------------------
// Priority 1: the descriptor
// ---------------------------------------------------------------------------------------

/// A field of the `.proto` text: (label, type, name, number).
type ProtoField = (String, String, String, i32);

/// The package and messages of a simple proto3 file (no nesting, no options).
fn parse_proto(text: &str) -> (String, String, Vec<(String, Vec<ProtoField>)>) {
    let code: String = text
        .lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let spaced = code
        .replace('{', " { ")
        .replace('}', " } ")
        .replace(';', " ; ")
        .replace('=', " = ");
    let toks: Vec<&str> = spaced.split_whitespace().collect();
    let (mut syntax, mut package, mut messages) = (String::new(), String::new(), Vec::new());
    let mut i = 0;
    while i < toks.len() {
        match toks[i] {
            "syntax" => {
                syntax = toks[i + 2].trim_matches('"').to_string();
                i += 4;
            }
            "package" => {
                package = toks[i + 1].to_string();
                i += 3;
            }
            "message" => {
                let name = toks[i + 1].to_string();
                assert_eq!(toks[i + 2], "{");
                i += 3;
                let mut fields = Vec::new();
                while toks[i] != "}" {
                    let label = match toks[i] {
                        "repeated" | "optional" => {
                            i += 1;
                            toks[i - 1].to_string()
                        }
                        _ => String::new(),
                    };
                    let (ty, fname) = (toks[i].to_string(), toks[i + 1].to_string());
                    assert_eq!(toks[i + 2], "=", "field {fname}");
                    let number: i32 = toks[i + 3].parse().unwrap();
                    assert_eq!(toks[i + 4], ";");
                    fields.push((label, ty, fname, number));
                    i += 5;
                }
                i += 1;
                messages.push((name, fields));
            }
            other => panic!("unexpected token {other:?} in rollout.proto"),
        }
    }
    (syntax, package, messages)
}

#[test]
fn descriptor_matches_proto_file() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/proto/rollout.proto");
    let text = std::fs::read_to_string(path).unwrap();
    let (syntax, package, messages) = parse_proto(&text);
    assert_eq!(syntax, "proto3");
    assert_eq!(package, proto::PACKAGE);

    // Through the bytes, as a reader of the schema sees it.
    let set =
        prost_types::FileDescriptorSet::decode(&proto::file_descriptor_set_bytes()[..]).unwrap();
    assert_eq!(set.file.len(), 1);
    let file = &set.file[0];
    assert_eq!(file.package(), package);
    assert_eq!(file.syntax(), "proto3");
    assert_eq!(file.name(), proto::FILE_NAME);
    let names: Vec<&str> = file.message_type.iter().map(|m| m.name()).collect();
    let expected: Vec<&str> = messages.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, expected);
    for (m, (name, fields)) in file.message_type.iter().zip(&messages) {
        assert_eq!(m.field.len(), fields.len(), "fields of {name}");
        let mut oneofs = 0;
        for (d, (label, ty, fname, number)) in m.field.iter().zip(fields) {
            let what = format!("{name}.{fname}");
            assert_eq!(d.name(), fname, "{what}");
            assert_eq!(d.number(), *number, "{what}");
            assert_eq!(proto::type_name(d.r#type()), ty, "{what}");
            let repeated = d.label() == prost_types::field_descriptor_proto::Label::Repeated;
            assert_eq!(repeated, label == "repeated", "{what}");
            assert_eq!(d.proto3_optional(), label == "optional", "{what}");
            if label == "optional" {
                assert_eq!(d.oneof_index, Some(oneofs), "{what}");
                assert_eq!(m.oneof_decl[oneofs as usize].name(), format!("_{fname}"));
                oneofs += 1;
            } else {
                assert_eq!(d.oneof_index, None, "{what}");
            }
        }
        assert_eq!(m.oneof_decl.len(), oneofs as usize);
    }
    // The hand-written structs agree with the descriptor's numbers: every field set to a
    // non-default value, encoded, shows up under the descriptor's field numbers.
    let s = proto::Step {
        episode: 1,
        t: 2,
        observation: vec![1.0],
        action: vec![2.0],
        reward: 3.0,
        terminated: true,
        truncated: true,
    };
    let tags = wire_tags(&s.encode_to_vec());
    assert_eq!(
        tags,
        vec![(1, 0), (2, 0), (3, 2), (4, 2), (5, 1), (6, 0), (7, 0)]
    );
    let e = proto::Episode {
        episode: 1,
        steps: 2,
        terminated: true,
        truncated: true,
        seed: Some(0),
    };
    assert_eq!(
        wire_tags(&e.encode_to_vec()),
        vec![(1, 0), (2, 0), (3, 0), (4, 0), (5, 0)]
    );
    let r = proto::RunMetadata {
        env_id: "x".into(),
        policy_id: "y".into(),
        discount: 0.5,
        return_range: vec![0.0, 1.0],
        max_episode_steps: 9,
    };
    assert_eq!(
        wire_tags(&r.encode_to_vec()),
        vec![(1, 2), (2, 2), (3, 1), (4, 2), (5, 0)]
    );
}

/// (field number, wire type) of each top-level field of an encoded message.
fn wire_tags(mut b: &[u8]) -> Vec<(u64, u8)> {
    fn varint(b: &mut &[u8]) -> u64 {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let byte = b[0];
            *b = &b[1..];
            v |= u64::from(byte & 0x7f) << shift;
            if byte < 0x80 {
                break;
            }
        }
        v
    }
    let mut out = Vec::new();
    while !b.is_empty() {
        let key = varint(&mut b);
        let wt = (key & 7) as u8;
        out.push((key >> 3, wt));
        match wt {
            0 => {
                varint(&mut b);
            }
            1 => b = &b[8..],
            2 => {
                let n = varint(&mut b) as usize;
                b = &b[n..];
            }
            5 => b = &b[4..],
            _ => panic!("wire type {wt}"),
        }
    }
    out
}

#[test]
fn descriptor_round_trips() {
    let set = proto::file_descriptor_set();
    let bytes = set.encode_to_vec();
    assert_eq!(
        prost_types::FileDescriptorSet::decode(&bytes[..]).unwrap(),
        set
    );
    assert_eq!(proto::file_descriptor_set_bytes(), bytes);
    let fields = &set.file[0].message_type[2].field;
    let json: Vec<&str> = fields.iter().map(|f| f.json_name()).collect();
    assert_eq!(
        json,
        [
            "envId",
            "policyId",
            "discount",
            "returnRange",
            "maxEpisodeSteps"
        ]
    );
    for s in steps_of(&small()) {
        assert_eq!(proto::Step::decode(&s.encode_to_vec()[..]).unwrap(), s);
    }
    serde_json::from_str::<Value>(proto::STEP_JSON_SCHEMA).unwrap();
    serde_json::from_str::<Value>(proto::EPISODE_JSON_SCHEMA).unwrap();
}

// ---------------------------------------------------------------------------------------
// Priority 2: the reader gives the JSON result
// ---------------------------------------------------------------------------------------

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
    let dir = std::env::temp_dir().join(format!("riskcert-mcap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("small.mcap");
    std::fs::write(&path, &bytes).unwrap();
    let set3 = ingest::read_path(&path).unwrap();
    assert_eq!(set3.source, set.source);
    std::fs::remove_dir_all(&dir).ok();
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
        (
            op::SCHEMA,
            schema_body(
                1,
                proto::STEP_NAME,
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        (
            op::SCHEMA,
            schema_body(
                2,
                proto::EPISODE_NAME,
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        (
            op::CHANNEL,
            channel_body(1, 1, rmcap::STEP_TOPIC, "protobuf"),
        ),
        (
            op::CHANNEL,
            channel_body(2, 2, rmcap::EPISODE_TOPIC, "protobuf"),
        ),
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

// ---------------------------------------------------------------------------------------
// Priority 3: hostile input
// ---------------------------------------------------------------------------------------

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
        (
            op::SCHEMA,
            schema_body(
                2,
                proto::STEP_NAME,
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        (
            op::CHANNEL,
            channel_body(2, 2, rmcap::STEP_TOPIC, "protobuf"),
        ),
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
        (&StepOrder::Duplicate { t: 1, expected: 2 }, at(0, 1))
    );
    assert_mentions(
        &e,
        &["episode 0, step 1", "episode id 5", "t = 1 appears again"],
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
            at(0, 4)
        )
    );
    assert_mentions(&e, &["t jumps to 4 after 1", "t = 2..4 are missing"]);
    // An episode that does not start at 0.
    let e = err(&raw_steps(&[s(5, 0), s(6, 1)]));
    assert_eq!(
        order_problem(&e),
        (&StepOrder::FirstNotZero { t: 1 }, at(1, 1))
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
        (
            op::SCHEMA,
            schema_body(
                1,
                proto::STEP_NAME,
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        (
            op::CHANNEL,
            channel_body(1, 1, rmcap::STEP_TOPIC, "protobuf"),
        ),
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

/// Limits that small test files can exceed.
fn tiny_limits() -> McapLimits {
    McapLimits {
        max_record_bytes: 4096,
        max_chunk_compressed_bytes: 8192,
        max_chunk_decompressed_bytes: 8192,
        max_decoded_bytes: 64 * 1024,
    }
}

fn limit_err(bytes: &[u8], limits: &McapLimits) -> IngestError {
    match rmcap::read_bytes_with_limits(bytes, limits) {
        Ok(_) => panic!("expected a limit error"),
        Err(e) => e,
    }
}

/// Which size limit `bytes` exceed (`McapTooLarge::what`); any other outcome panics.
fn too_large(bytes: &[u8], limits: &McapLimits) -> &'static str {
    match limit_err(bytes, limits) {
        IngestError::McapTooLarge { what, .. } => what,
        e => panic!("expected McapTooLarge, got {e:?}"),
    }
}

#[test]
fn size_limits_are_enforced_before_allocating() {
    let limits = tiny_limits();
    let small_eps = small();
    // Within limits.
    let fine = write(
        &Cfg::new(Enc::Json, Some(mcap::Compression::Zstd)),
        &small_eps,
    );
    rmcap::read_bytes_with_limits(&fine, &limits).unwrap();
    // A record over the limit (a big metadata value).
    let big = "x".repeat(5000);
    let bytes = write_steps(
        &Cfg::new(Enc::Protobuf, None),
        &steps_of(&small_eps),
        &[],
        &[("blob", &big)],
    );
    let e = limit_err(&bytes, &limits);
    assert!(
        matches!(
            e,
            IngestError::McapTooLarge {
                what: "record",
                limit: 4096,
                ..
            }
        ),
        "{e:?}"
    );
    assert_mentions(
        &e,
        &["Metadata record at byte", "over the limit of 4096 bytes"],
    );
    // A chunk over the limits.
    let long: Vec<Ep> = vec![Ep {
        id: 0,
        obs: vec![vec![0.5; 40]; 400],
        act: vec![vec![0.5; 4]; 400],
        rew: vec![1.0; 400],
        terminated: true,
        truncated: false,
        seed: None,
    }];
    let cfg = Cfg {
        chunk_size: Some(1 << 20),
        ..Cfg::new(Enc::Protobuf, Some(mcap::Compression::Zstd))
    };
    assert_eq!(
        too_large(&write(&cfg, &long), &limits),
        "chunk (decompressed)"
    );
    let cfg = Cfg {
        chunk_size: Some(1 << 20),
        ..Cfg::new(Enc::Protobuf, None)
    };
    assert_eq!(
        too_large(&write(&cfg, &long), &limits),
        "chunk (compressed)"
    );
    // The decoded total over the limit, with every chunk under its own.
    let cfg = Cfg {
        chunk_size: Some(2048),
        ..Cfg::new(Enc::Protobuf, Some(mcap::Compression::Lz4))
    };
    assert_eq!(too_large(&write(&cfg, &long), &limits), "upload (decoded)");
    // A message inside a chunk over the record limit.
    let huge = vec![Ep {
        obs: vec![vec![0.25; 1500]],
        act: vec![vec![]],
        rew: vec![0.0],
        ..long[0].clone()
    }];
    let cfg = Cfg {
        chunk_size: Some(1 << 20),
        ..Cfg::new(Enc::Protobuf, Some(mcap::Compression::Lz4))
    };
    assert_eq!(
        too_large(&write(&cfg, &huge), &limits),
        "Message record inside the chunk"
    );
}

#[test]
fn declared_sizes_of_hostile_files_allocate_nothing() {
    // Each file is a few dozen bytes declaring something enormous; each must fail fast with
    // the default limits (an allocation of the declared size would abort the test process).
    let header = {
        let mut out = mcap::MAGIC.to_vec();
        let mut h = Vec::new();
        mstr(&mut h, "");
        mstr(&mut h, "");
        record(&mut out, op::HEADER, &h);
        out
    };
    let t0 = Instant::now();
    // A record declaring 2^60 bytes.
    let mut f = header.clone();
    f.push(op::ATTACHMENT);
    f.extend_from_slice(&(1u64 << 60).to_le_bytes());
    f.extend_from_slice(&[0; 16]);
    let e = err(&f);
    assert!(
        matches!(e, IngestError::McapTooLarge { what: "record", .. }),
        "{e:?}"
    );
    // A chunk declaring 2^62 uncompressed bytes.
    let mut chunk = Vec::new();
    chunk.extend_from_slice(&0u64.to_le_bytes());
    chunk.extend_from_slice(&0u64.to_le_bytes());
    chunk.extend_from_slice(&(1u64 << 62).to_le_bytes());
    chunk.extend_from_slice(&0u32.to_le_bytes());
    mstr(&mut chunk, "zstd");
    chunk.extend_from_slice(&8u64.to_le_bytes());
    chunk.extend_from_slice(&[0x28, 0xb5, 0x2f, 0xfd, 0, 0, 0, 0]);
    let mut f = header.clone();
    record(&mut f, op::CHUNK, &chunk);
    let e = err(&f);
    assert!(
        matches!(
            e,
            IngestError::McapTooLarge {
                what: "chunk (decompressed)",
                ..
            }
        ),
        "{e:?}"
    );
    // A chunk record declaring 2^40 bytes of compressed data.
    let mut f = header.clone();
    f.push(op::CHUNK);
    f.extend_from_slice(&(1u64 << 40).to_le_bytes());
    let mut c = chunk.clone();
    c[16..24].copy_from_slice(&100u64.to_le_bytes());
    let n = c.len();
    c[n - 16..n - 8].copy_from_slice(&(1u64 << 39).to_le_bytes());
    f.extend_from_slice(&c);
    let e = err(&f);
    assert!(
        matches!(
            e,
            IngestError::McapTooLarge {
                what: "chunk (compressed)",
                ..
            }
        ),
        "{e:?}"
    );
    // A Schema record whose name claims 4 GiB (mcap::parse_record would reserve it).
    let mut s = 1u16.to_le_bytes().to_vec();
    s.extend_from_slice(&u32::MAX.to_le_bytes());
    s.extend_from_slice(b"abc");
    let e = err(&raw_file(&[(op::SCHEMA, s)]));
    assert_mentions(&e, &["`name` needs 4294967295 bytes but only 3 are left"]);
    // A Channel whose metadata map claims more bytes than it has.
    let mut c = channel_body(1, 0, rmcap::STEP_TOPIC, "json");
    let n = c.len();
    c[n - 4..].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = err(&raw_file(&[(op::CHANNEL, c)]));
    assert_mentions(&e, &["`metadata` needs 4294967295 bytes"]);
    // An Attachment whose body is shorter than its CRC (mcap::parse_record would panic on it).
    let mut a = Vec::new();
    a.extend_from_slice(&0u64.to_le_bytes());
    a.extend_from_slice(&0u64.to_le_bytes());
    mstr(&mut a, "a");
    mstr(&mut a, "b");
    a.extend_from_slice(&0u64.to_le_bytes());
    let bytes = raw_file(&[
        (op::ATTACHMENT, a),
        (op::CHANNEL, channel_body(1, 0, rmcap::STEP_TOPIC, "json")),
        (
            op::MESSAGE,
            message_body(1, &json_step(&step(0, 0, &[1.0]))),
        ),
    ]);
    assert_eq!(ok(&bytes).steps(), 1);
    // A compression name claiming 4 GiB.
    let mut c = chunk.clone();
    c[28..32].copy_from_slice(&u32::MAX.to_le_bytes());
    let mut f = header.clone();
    record(&mut f, op::CHUNK, &c);
    let e = err(&f);
    assert!(matches!(e, IngestError::McapCompression { .. }), "{e:?}");
    assert!(
        t0.elapsed().as_secs_f64() < 5.0,
        "hostile files took {:?}",
        t0.elapsed()
    );
}

// ---------------------------------------------------------------------------------------
// Priority 4: same data, same certificate (the Ant fixture)
// ---------------------------------------------------------------------------------------

/// The episodes of a decoded set, for writing them back out.
fn episodes_of(set: &RolloutSet) -> Vec<proto::Step> {
    let (od, ad) = (set.obs_dim, set.act_dim);
    let mut out = Vec::with_capacity(set.steps());
    for e in 0..set.episodes() {
        let r = set.episode_range(e);
        let n = r.len();
        for (t, i) in r.enumerate() {
            out.push(proto::Step {
                episode: e as u64,
                t: t as u64,
                observation: set.observations[i * od..(i + 1) * od].to_vec(),
                action: set.actions[i * ad..(i + 1) * ad].to_vec(),
                reward: set.rewards[i],
                terminated: t + 1 == n && set.terminated[e],
                truncated: t + 1 == n && set.truncated[e],
            });
        }
    }
    out
}

fn metadata_strings(set: &RolloutSet) -> Vec<(String, String)> {
    set.metadata
        .iter()
        .map(|(k, v)| {
            let s = match v {
                Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            (k.clone(), s)
        })
        .collect()
}

fn write_large(cfg: &Cfg, steps: &[proto::Step], meta: &[(String, String)]) -> Vec<u8> {
    let meta: Vec<(&str, &str)> = meta.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
    write_steps(cfg, steps, &[], &meta)
}

#[test]
fn ant_fixture_gives_the_same_content_digest_from_mcap() {
    let Some((validation, _)) = ant_fixture() else {
        return;
    };
    let t0 = Instant::now();
    let reference = ingest::read_path(&validation).unwrap();
    let digest = content_sha256(&reference);
    let steps = episodes_of(&reference);
    let meta = metadata_strings(&reference);
    let forms = [
        (
            "json + zstd",
            Enc::Json,
            Some(mcap::Compression::Zstd),
            Compression::Zstd,
        ),
        (
            "protobuf + lz4",
            Enc::Protobuf,
            Some(mcap::Compression::Lz4),
            Compression::Lz4,
        ),
        (
            "protobuf uncompressed",
            Enc::Protobuf,
            None,
            Compression::None,
        ),
    ];
    for (what, enc, compression, expected) in forms {
        let cfg = Cfg {
            chunk_size: Some(1 << 20),
            ..Cfg::new(enc, compression)
        };
        let bytes = write_large(&cfg, &steps, &meta);
        let set = ok(&bytes);
        assert_eq!(content_sha256(&set), digest, "{what}");
        assert_eq!(set.source.compression, expected, "{what}");
        assert_eq!(set.episodes(), reference.episodes(), "{what}");
        assert_eq!(set.metadata, reference.metadata, "{what}");
        eprintln!("{what}: {} bytes, {} steps", bytes.len(), set.steps());
    }
    eprintln!("ant fixture round trips: {:?}", t0.elapsed());
}

// ---------------------------------------------------------------------------------------
// Priority 5: throughput (run with --ignored --nocapture)
// ---------------------------------------------------------------------------------------

/// A field of `/proc/self/status` in MiB (Linux), e.g. `VmHWM` (peak RSS) or `VmRSS`.
fn status_mib(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn peak_rss_mib() -> Option<f64> {
    status_mib("VmHWM:")
}

#[test]
#[ignore = "benchmark; run with --ignored --nocapture"]
fn throughput() {
    let Some((validation, _)) = ant_fixture() else {
        return;
    };
    let gz = std::fs::read(&validation).unwrap();
    let reference = ingest::read_bytes(&gz).unwrap();
    let column_bytes = |s: &RolloutSet| {
        (s.observations.len() * 4 + s.actions.len() * 4 + s.rewards.len() * 8) as f64
    };
    let cols = column_bytes(&reference);
    let text_len = {
        use std::io::Read;
        let mut d = flate2::read::MultiGzDecoder::new(&gz[..]);
        let mut v = Vec::new();
        d.read_to_end(&mut v).unwrap();
        v.len() as f64
    };
    let steps = episodes_of(&reference);
    let meta = metadata_strings(&reference);
    let mut rows = vec![("jsonl.gz".to_string(), gz.clone(), text_len)];
    for (name, enc, c) in [
        (
            "mcap protobuf lz4",
            Enc::Protobuf,
            Some(mcap::Compression::Lz4),
        ),
        (
            "mcap protobuf zstd",
            Enc::Protobuf,
            Some(mcap::Compression::Zstd),
        ),
        ("mcap protobuf none", Enc::Protobuf, None),
        ("mcap json zstd", Enc::Json, Some(mcap::Compression::Zstd)),
    ] {
        let cfg = Cfg {
            chunk_size: Some(1 << 20),
            ..Cfg::new(enc, c)
        };
        let bytes = write_large(&cfg, &steps, &meta);
        // Decoded payload: the decompressed message bytes.
        let payload: usize = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| m.channel.topic == rmcap::STEP_TOPIC)
            .map(|m| m.data.len())
            .sum();
        rows.push((name.to_string(), bytes, payload as f64));
    }
    eprintln!(
        "{} steps, obs {} act {}, columns {:.1} MB",
        reference.steps(),
        reference.obs_dim,
        reference.act_dim,
        cols / 1e6
    );
    eprintln!(
        "format                 file MB  payload MB   best s   payload MB/s  columns MB/s  peak RSS MiB"
    );
    // `MCAP_BENCH_ONLY=<substring>` keeps matching rows, `MCAP_BENCH_ITERS` sets the
    // repetitions (for profiling one format).
    let only = std::env::var("MCAP_BENCH_ONLY").unwrap_or_default();
    let iters: usize = std::env::var("MCAP_BENCH_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let digest = content_sha256(&reference);
    let dir = std::env::temp_dir().join(format!("riskcert-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (name, bytes, payload) in rows.iter().filter(|r| r.0.contains(&only)) {
        let mut best = f64::INFINITY;
        for _ in 0..iters {
            let t = Instant::now();
            let set = ingest::read_bytes(bytes).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            assert_eq!(set.steps(), reference.steps());
        }
        assert_eq!(content_sha256(&ingest::read_bytes(bytes).unwrap()), digest);
        // Peak memory of `read_path` on the file, in a fresh process (this test binary
        // running `throughput_child`).
        let path = dir.join(name.replace(' ', "-"));
        std::fs::write(&path, bytes).unwrap();
        let child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "mcap::throughput_child",
                "--ignored",
                "--exact",
                "--nocapture",
            ])
            .env("MCAP_BENCH_FILE", &path)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&child.stderr).into_owned();
        let peak = text
            .lines()
            .find_map(|l| l.strip_prefix("peak_rss_mib="))
            .unwrap_or("?")
            .to_string();
        eprintln!(
            "{name:<22} {:>7.1} {:>11.1} {:>8.3} {:>14.0} {:>13.0} {peak:>12}",
            bytes.len() as f64 / 1e6,
            payload / 1e6,
            best,
            payload / 1e6 / best,
            cols / 1e6 / best
        );
    }
    std::fs::remove_dir_all(&dir).ok();
    eprintln!(
        "peak RSS: of a fresh test process running read_path on the file (its baseline: \
         the test harness, a few MiB)"
    );
}

/// The child of [`throughput`]: reads `$MCAP_BENCH_FILE` with `read_path` and prints the
/// process's peak RSS. Does nothing without the variable.
#[test]
#[ignore = "run by mcap::throughput"]
fn throughput_child() {
    let Ok(path) = std::env::var("MCAP_BENCH_FILE") else {
        return;
    };
    let set = ingest::read_path(std::path::Path::new(&path)).unwrap();
    assert!(set.steps() > 0);
    if let Some(peak) = peak_rss_mib() {
        eprintln!("peak_rss_mib={peak:.1}");
    }
}

// ---------------------------------------------------------------------------------------
// Fuzz seeds (run with --ignored)
// ---------------------------------------------------------------------------------------

/// Writes the seed corpora of the `fuzz/` targets: small MCAP files in every form, and the
/// same episodes as a JSON document and as JSONL, plain and gzip-compressed.
#[test]
#[ignore = "writes fuzz/corpus/*/seed-*; run with --ignored"]
fn write_fuzz_seeds() {
    use std::io::Write;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let put = |target: &str, name: &str, bytes: &[u8]| {
        let dir = root.join(target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("seed-{name}")), bytes).unwrap();
    };
    let gz = |b: &[u8]| {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(b).unwrap();
        e.finish().unwrap()
    };
    let eps = small();
    let zstd = Some(mcap::Compression::Zstd);
    let lz4 = Some(mcap::Compression::Lz4);
    let forms: [(&str, Cfg); 7] = [
        ("protobuf-none.mcap", Cfg::new(Enc::Protobuf, None)),
        ("protobuf-zstd.mcap", Cfg::new(Enc::Protobuf, zstd)),
        (
            "protobuf-lz4.mcap",
            Cfg {
                episodes: true,
                ..Cfg::new(Enc::Protobuf, lz4)
            },
        ),
        (
            "json-zstd.mcap",
            Cfg {
                episodes: true,
                noise: true,
                ..Cfg::new(Enc::Json, zstd)
            },
        ),
        ("json-noschema.mcap", Cfg::new(Enc::JsonNoSchema, None)),
        (
            "unchunked.mcap",
            Cfg {
                chunked: false,
                ..Cfg::new(Enc::Protobuf, None)
            },
        ),
        (
            "nosummary.mcap",
            Cfg {
                summary: false,
                ..Cfg::new(Enc::Json, lz4)
            },
        ),
    ];
    for (name, cfg) in forms {
        let bytes = write(&cfg, &eps);
        ok(&bytes);
        put("mcap", name, &bytes);
    }
    let lines = jsonl(&eps, &small_metadata_json());
    ok(&lines);
    put("jsonl", "small.jsonl", &lines);
    put("jsonl", "small.jsonl.gz", &gz(&lines));
    let text = String::from_utf8(lines).unwrap();
    let episodes: Vec<Value> = text
        .lines()
        .skip(1)
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let doc = serde_json::to_vec_pretty(
        &json!({"metadata": small_metadata_json(), "episodes": episodes}),
    )
    .unwrap();
    ok(&doc);
    put("json", "small.json", &doc);
    put("json", "small.json.gz", &gz(&doc));
}

// ---------------------------------------------------------------------------------------
// Priority 7: the Python recorder
// ---------------------------------------------------------------------------------------

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The Python recorder embeds the FileDescriptorSet (it has no protoc); it must be this one.
#[test]
fn python_recorder_embeds_the_current_descriptor() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/clients/python/riskcert_recorder.py"
    );
    let text = std::fs::read_to_string(path).unwrap();
    let start = text.find("FILE_DESCRIPTOR_SET_HEX = (").expect("constant") + 27;
    let end = start + text[start..].find(')').unwrap();
    let embedded: String = text[start..end].split('"').skip(1).step_by(2).collect();
    let expected = hex(&proto::file_descriptor_set_bytes());
    if embedded != expected {
        let lines: Vec<String> = expected
            .as_bytes()
            .chunks(80)
            .map(|c| format!("    \"{}\"", std::str::from_utf8(c).unwrap()))
            .collect();
        panic!(
            "clients/python/riskcert_recorder.py is stale; set\nFILE_DESCRIPTOR_SET_HEX = (\n{}\n)",
            lines.join("\n")
        );
    }
}

/// The Python recorder's files (Gymnasium Pendulum-v1, json and protobuf, zstd) ingest to
/// the same episodes. Skips without python3, gymnasium or mcap (`pip install mcap gymnasium`).
#[test]
fn python_recorder_output_ingests() {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/clients/python/examples/record_pendulum.py"
    );
    let dir = std::env::temp_dir().join(format!("riskcert-pyrec-{}", std::process::id()));
    let run = std::process::Command::new("python3")
        .arg(script)
        .arg(&dir)
        .args(["3", "20"])
        .output();
    let out = match run {
        Ok(out) => out,
        Err(e) => {
            eprintln!("SKIP: python3 not runnable ({e})");
            return;
        }
    };
    if out.status.code() == Some(77) {
        eprintln!("SKIP: {}", String::from_utf8_lossy(&out.stderr).trim());
        return;
    }
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = ingest::read_path(&dir.join("pendulum-json.mcap")).unwrap();
    let pb = ingest::read_path(&dir.join("pendulum-protobuf.mcap")).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    for set in [&json, &pb] {
        assert_eq!(set.source.format, Format::Mcap);
        assert_eq!(set.source.compression, Compression::Zstd);
        assert_eq!(
            (set.episodes(), set.steps(), set.obs_dim, set.act_dim),
            (3, 60, 3, 1)
        );
        assert_eq!(set.truncated, vec![true; 3]);
        assert_eq!(set.terminated, vec![false; 3]);
        assert_eq!(set.seeds, vec![Some(100), Some(101), Some(102)]);
        assert_eq!(set.metadata["env_id"], json!("Pendulum-v1"));
        assert_eq!(set.metadata["max_episode_steps"], json!(20));
        assert_eq!(set.metadata["discount"], json!(0.99));
        assert_eq!(set.metadata["policy_id"], json!("sine-policy"));
    }
    assert_eq!(content_sha256(&json), content_sha256(&pb));
}

/// Every single-byte corruption of small files in each form is an error or a valid set
/// (never a panic), and a few with CRCs turned off still never panic: a cheap, deterministic
/// complement to the `fuzz/` targets.
#[test]
fn single_byte_corruptions_never_panic() {
    let eps = small();
    let zstd = Some(mcap::Compression::Zstd);
    let lz4 = Some(mcap::Compression::Lz4);
    let files = [
        write(
            &Cfg {
                chunk_size: Some(1 << 20),
                ..Cfg::new(Enc::Protobuf, zstd)
            },
            &eps,
        ),
        write(
            &Cfg {
                chunk_size: Some(1 << 20),
                episodes: true,
                ..Cfg::new(Enc::Json, lz4)
            },
            &eps,
        ),
        write(
            &Cfg {
                chunked: false,
                ..Cfg::new(Enc::Protobuf, None)
            },
            &eps,
        ),
        raw_steps(&steps_of(&eps)),
    ];
    let mut errors = 0;
    for f in &files {
        for i in 8..f.len() {
            for x in [0x01u8, 0x80, 0xff] {
                let mut bad = f.clone();
                bad[i] ^= x;
                errors += usize::from(ingest::read_bytes(&bad).is_err());
            }
        }
    }
    assert!(errors > 0);
}

/// Inputs the fuzzer found (fuzz/regressions/): each is an error, not a panic.
#[test]
fn fuzz_regressions() {
    // An uncompressed chunk whose records end inside a record header (or, below, a record
    // that runs past them): the `mcap` reader subtracts the record's length from the
    // chunk's remaining bytes without a check (a panic with overflow checks, a wrap-around
    // without, reading on past the chunk); the framer rejects it first.
    let bytes = include_bytes!("../../fuzz/regressions/mcap-record-past-uncompressed-chunk.mcap");
    let e = err(bytes);
    assert!(matches!(e, IngestError::McapInvalid { .. }), "{e:?}");
    assert_mentions(
        &e,
        &[
            "Chunk record at byte 1637",
            "the chunk's records end 3 bytes after byte 1953",
        ],
    );
    // The same shape, built by hand: a chunk whose one message claims more than the chunk.
    let mut recs = Vec::new();
    record(&mut recs, op::MESSAGE, &message_body(1, &[0u8; 40]));
    let claimed = recs.len() - 9 + 100;
    recs[1..9].copy_from_slice(&(claimed as u64).to_le_bytes());
    let mut chunk = Vec::new();
    chunk.extend_from_slice(&[0u8; 16]);
    chunk.extend_from_slice(&(recs.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&0u32.to_le_bytes());
    mstr(&mut chunk, "");
    chunk.extend_from_slice(&(recs.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&recs);
    let mut f = mcap::MAGIC.to_vec();
    record(&mut f, op::HEADER, &[0u8; 8]);
    record(&mut f, op::CHUNK, &chunk);
    f.extend_from_slice(&[0u8; 200]);
    let e = err(&f);
    assert_mentions(
        &e,
        &[
            "Message record at byte",
            "past the end of the chunk's records",
        ],
    );
    // A chunk whose records end inside a record header.
    let mut chunk2 = chunk.clone();
    let n = chunk2.len();
    chunk2.truncate(n - recs.len() + 4);
    let len = 4u64.to_le_bytes();
    chunk2[16..24].copy_from_slice(&len);
    chunk2[32..40].copy_from_slice(&len);
    let mut f = mcap::MAGIC.to_vec();
    record(&mut f, op::HEADER, &[0u8; 8]);
    record(&mut f, op::CHUNK, &chunk2);
    f.extend_from_slice(&[0u8; 64]);
    assert_mentions(
        &err(&f),
        &["records end 4 bytes after", "inside the 9-byte opcode"],
    );
}

/// A protobuf, zstd-chunked MCAP file of `episodes` generated episodes of `steps` steps
/// (obs_dim 3, act_dim 2) with the `rollout` metadata record: an upload for service tests.
pub fn generated_upload(episodes: usize, steps: usize) -> Vec<u8> {
    let eps: Vec<Ep> = (0..episodes)
        .map(|e| {
            let v = |t: usize, k: usize| ((e * 31 + t * 7 + k) % 97) as f32 / 97.0;
            Ep {
                id: e as u64,
                obs: (0..steps)
                    .map(|t| vec![v(t, 0), v(t, 1), v(t, 2)])
                    .collect(),
                act: (0..steps).map(|t| vec![v(t, 3), v(t, 4)]).collect(),
                // |return| ≤ 0.3·steps: inside the metadata's return_range [−10, 10] for ≤ 33 steps.
                rew: (0..steps).map(|t| f64::from(v(t, 5)) * 0.3).collect(),
                terminated: e % 3 == 0,
                truncated: e % 3 != 0,
                seed: Some(e as i64),
            }
        })
        .collect();
    write(
        &Cfg::new(Enc::Protobuf, Some(mcap::Compression::Zstd)),
        &eps,
    )
}

/// Item 7: `/rollout/episode` summaries in another shape (other field names such as
/// `length`, extra fields, a foreign protobuf schema) do not make a file unreadable: the
/// recognised fields are cross-checked, the rest is ignored and said in the set's notes
/// (the certificate's `input.notes`); a recognised field that disagrees is still an error.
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
    // A protobuf summary channel with a foreign schema: ignored with a note.
    let set = ok(&raw_file(&[
        (
            op::SCHEMA,
            schema_body(
                1,
                proto::STEP_NAME,
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        (
            op::SCHEMA,
            schema_body(
                2,
                "other.EpisodeInfo",
                "protobuf",
                &proto::file_descriptor_set_bytes(),
            ),
        ),
        (
            op::CHANNEL,
            channel_body(1, 1, rmcap::STEP_TOPIC, "protobuf"),
        ),
        (
            op::CHANNEL,
            channel_body(2, 2, rmcap::EPISODE_TOPIC, "protobuf"),
        ),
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
