//! Writing the test files: the episodes the tests use, MCAP files of them in every form
//! (through the `mcap` writer), JSONL of the same episodes, and raw records for files the
//! writer refuses to produce.

use std::collections::BTreeMap;
use std::io::Cursor;

use mcap::records::{MessageHeader, Metadata, op};
use mcap::{WriteOptions, Writer};
use prost::Message as _;
use riskcert::ingest::mcap::{self as rmcap, proto};
use serde_json::{Value, json};

/// One episode as the tests write it.
#[derive(Debug, Clone)]
pub struct Ep {
    pub id: u64,
    pub obs: Vec<Vec<f32>>,
    pub act: Vec<Vec<f32>>,
    pub rew: Vec<f64>,
    pub terminated: bool,
    pub truncated: bool,
    pub seed: Option<i64>,
}

/// Three small episodes (obs_dim 3, act_dim 2), ids not in order, values that are exact in f32.
pub fn small() -> Vec<Ep> {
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

pub fn small_metadata() -> Vec<(&'static str, &'static str)> {
    vec![
        ("env_id", "Toy-v0"),
        ("discount", "0.99"),
        ("return_range", "[-10, 10]"),
        ("max_episode_steps", "1000"),
    ]
}

pub fn small_metadata_json() -> Value {
    json!({"env_id": "Toy-v0", "discount": 0.99, "return_range": [-10, 10], "max_episode_steps": 1000})
}

/// The episodes as JSONL (with the metadata line).
pub fn jsonl(eps: &[Ep], metadata: &Value) -> Vec<u8> {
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
pub fn steps_of(eps: &[Ep]) -> Vec<proto::Step> {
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
pub enum Enc {
    /// `json`, schema encoding `jsonschema`.
    Json,
    /// `json` without a schema.
    JsonNoSchema,
    /// `protobuf` with the FileDescriptorSet.
    Protobuf,
}

/// How a test file is written.
#[derive(Debug, Clone, Copy)]
pub struct Cfg {
    pub enc: Enc,
    pub compression: Option<mcap::Compression>,
    pub chunked: bool,
    pub summary: bool,
    pub chunk_size: Option<u64>,
    /// Also write `/rollout/episode` summaries.
    pub episodes: bool,
    /// Also write an unrelated topic between the steps.
    pub noise: bool,
}

impl Cfg {
    pub fn new(enc: Enc, compression: Option<mcap::Compression>) -> Self {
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

pub fn options(cfg: &Cfg) -> WriteOptions {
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

pub fn json_step(s: &proto::Step) -> Vec<u8> {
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
pub fn write_steps(
    cfg: &Cfg,
    steps: &[proto::Step],
    eps: &[Ep],
    metadata: &[(&str, &str)],
) -> Vec<u8> {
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

pub fn write(cfg: &Cfg, eps: &[Ep]) -> Vec<u8> {
    write_steps(cfg, &steps_of(eps), eps, &small_metadata())
}

/// Top-level records of a file: (opcode, offset of the opcode, body length).
pub fn top_records(bytes: &[u8]) -> Vec<(u8, usize, usize)> {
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

pub fn first(bytes: &[u8], opcode: u8) -> (usize, usize) {
    top_records(bytes)
        .into_iter()
        .find(|r| r.0 == opcode)
        .map(|r| (r.1, r.2))
        .unwrap_or_else(|| panic!("no record with opcode {opcode:#x}"))
}

// Raw writing, for files the mcap writer refuses to produce.

pub fn mstr(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

pub fn record(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
    out.push(opcode);
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
}

pub fn schema_body(id: u16, name: &str, encoding: &str, data: &[u8]) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    mstr(&mut b, name);
    mstr(&mut b, encoding);
    b.extend_from_slice(&(data.len() as u32).to_le_bytes());
    b.extend_from_slice(data);
    b
}

pub fn channel_body(id: u16, schema_id: u16, topic: &str, encoding: &str) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend_from_slice(&schema_id.to_le_bytes());
    mstr(&mut b, topic);
    mstr(&mut b, encoding);
    b.extend_from_slice(&0u32.to_le_bytes());
    b
}

pub fn message_body(channel_id: u16, data: &[u8]) -> Vec<u8> {
    let mut b = channel_id.to_le_bytes().to_vec();
    b.extend_from_slice(&0u32.to_le_bytes());
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(data);
    b
}

/// An unchunked file: magic, Header, the given records, Data End, Footer, magic (CRCs 0).
pub fn raw_file(records: &[(u8, Vec<u8>)]) -> Vec<u8> {
    let mut all = vec![header_record()];
    all.extend_from_slice(records);
    bare_file(&all)
}

/// A Header record (profile "", library `riskcert-test`).
pub fn header_record() -> (u8, Vec<u8>) {
    let mut header = Vec::new();
    mstr(&mut header, "");
    mstr(&mut header, "riskcert-test");
    (op::HEADER, header)
}

/// Magic, the given records (no Header added), Data End, Footer, magic (CRCs 0).
pub fn bare_file(records: &[(u8, Vec<u8>)]) -> Vec<u8> {
    let mut out = mcap::MAGIC.to_vec();
    out.extend_from_slice(&records_bytes(records));
    record(&mut out, op::DATA_END, &0u32.to_le_bytes());
    record(&mut out, op::FOOTER, &[0u8; 20]);
    out.extend_from_slice(mcap::MAGIC);
    out
}

/// Records back to back, as in a file or inside a chunk.
pub fn records_bytes(records: &[(u8, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    for (opcode, body) in records {
        record(&mut out, *opcode, body);
    }
    out
}

/// A Chunk record whose (compressed) records are `data`, declaring `uncompressed` bytes of
/// records; CRC 0, so that it is not checked.
pub fn raw_chunk(compression: &str, uncompressed: u64, data: &[u8]) -> (u8, Vec<u8>) {
    let mut b = Vec::new();
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(&uncompressed.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    mstr(&mut b, compression);
    b.extend_from_slice(&(data.len() as u64).to_le_bytes());
    b.extend_from_slice(data);
    (op::CHUNK, b)
}

/// An uncompressed Chunk record holding `records`.
pub fn plain_chunk(records: &[(u8, Vec<u8>)]) -> (u8, Vec<u8>) {
    let data = records_bytes(records);
    raw_chunk("", data.len() as u64, &data)
}

/// The SCHEMA record of the riskcert protobuf descriptor with id `id` for message `name`
/// (`proto::STEP_NAME` or `proto::EPISODE_NAME`).
pub fn proto_schema(id: u16, name: &str) -> (u8, Vec<u8>) {
    (
        op::SCHEMA,
        schema_body(id, name, "protobuf", &proto::file_descriptor_set_bytes()),
    )
}

/// The CHANNEL record of a protobuf channel `id` on `topic`, using schema `id`.
pub fn proto_channel(id: u16, topic: &str) -> (u8, Vec<u8>) {
    (op::CHANNEL, channel_body(id, id, topic, "protobuf"))
}

/// A raw protobuf file with the given step messages.
pub fn raw_steps(steps: &[proto::Step]) -> Vec<u8> {
    let mut recs = vec![
        proto_schema(1, proto::STEP_NAME),
        proto_channel(1, rmcap::STEP_TOPIC),
    ];
    recs.extend(step_messages(steps));
    raw_file(&recs)
}

/// The MESSAGE records of `steps` on channel 1 (protobuf, as [`raw_steps`] declares it).
pub fn step_messages(steps: &[proto::Step]) -> Vec<(u8, Vec<u8>)> {
    steps
        .iter()
        .map(|s| (op::MESSAGE, message_body(1, &s.encode_to_vec())))
        .collect()
}

pub fn step(episode: u64, t: u64, obs: &[f32]) -> proto::Step {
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
