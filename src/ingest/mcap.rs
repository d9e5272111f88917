//! MCAP uploads → the same [`RolloutSet`] as JSON, streaming, with bounded memory.
//!
//! # Convention
//!
//! - One message per environment step on topic **`/rollout/step`** with the fields of
//!   `riskcert.rollout.v1.Step` (`proto/rollout.proto`): `episode`, `t`, `observation`,
//!   `action`, `reward`, `terminated`, `truncated`.
//! - Message encoding **`json`** (schema encoding `jsonschema`, e.g. [`proto::STEP_JSON_SCHEMA`],
//!   or no schema) or **`protobuf`** (schema encoding `protobuf`, schema name
//!   `riskcert.rollout.v1.Step`, schema data the FileDescriptorSet of
//!   [`proto::file_descriptor_set_bytes`]). A protobuf schema for any other message, or one
//!   whose `Step` has other field numbers or types, is an error: the reader does not guess.
//! - Chunks uncompressed, `zstd` or `lz4`; with or without summary section and indexes (the
//!   file is read front to back, in file order; log times are not used). Where there is a
//!   summary, its Chunk Indexes and Statistics must agree with the data section read
//!   (`ledger`): a chunk skipped for a damaged opcode would otherwise drop its steps.
//! - JSON step messages are objects read by name; `episode` and `t` may be whole floats.
//! - Run metadata in a **Metadata record named `rollout`**. MCAP metadata values are
//!   strings; each one that parses as JSON becomes that JSON value (`"[0, 3000]"` → array,
//!   `"1000"` → number, `"true"` → bool), anything else stays a string (`"Ant-v4"`). To keep
//!   a value that looks like JSON a string, JSON-quote it (`"\"1000\""`).
//! - Optional per-episode summaries on **`/rollout/episode`** (`riskcert.rollout.v1.Episode`:
//!   `episode`, `steps`, `terminated`, `truncated`, optional `seed`) are cross-checked against
//!   the steps (length and end flags); their seeds become [`RolloutSet::seeds`].
//! - Every other topic is ignored, and so are attachments and unknown records.
//! - Records where the MCAP specification puts them: the Header first and once, and inside
//!   a chunk only Schema, Channel and Message records (and unknown opcodes, skipped). A
//!   Chunk nested in a chunk would otherwise be skipped with its steps, so any other
//!   record inside a chunk is an error naming the chunk.
//!
//! Episodes are ordered by the first appearance of their id. The steps of an episode are
//! contiguous with `t` = 0, 1, 2, …; an episode ends at its first step with `terminated` or
//! `truncated` (its flags become the episode's), or at its last step with both false. The
//! rules of the JSON formats apply too (same dimensions everywhere, finite values, not
//! both flags).
//!
//! # Hostile files
//!
//! The bytes go through the `mcap` crate's sans-io
//! [`LinearReader`](mcap::sans_io::LinearReader), fed no more than it asks for, while a
//! framer follows the same bytes through the top-level records, so that errors name the
//! record (and its offset) the reader was in. Before anything of a
//! declared size is allocated it is checked against [`McapLimits`]: each record's length
//! (outside chunks here, inside chunks by the reader's record limit), each chunk's
//! compressed and decompressed size, and the running total of decoded bytes. Chunk,
//! data-section and summary CRCs are verified; the file must end with the Footer record
//! and the closing magic, with nothing after it (a truncated file is an error naming where
//! it ends). When a message breaks a rule, the rest of the file is still read (not decoded)
//! so that a CRC error or a truncation, the likelier cause, is reported instead.
//!
//! Peak memory is the decoded columns (at most a small multiple of the decoded bytes:
//! protobuf floats take 4 bytes on the wire and in the columns, JSON numbers at least 2 on
//! the wire) plus one record, the reader's input buffer, the decompressor state and the
//! records waiting for the decoding thread (at most six batches of ≈ 256 KiB). Bytes
//! are handed to the reader in pieces of at most 256 KiB, so a record outside chunks costs
//! memory only as its bytes arrive. One allocation does not wait for bytes: the `mcap`
//! reader reserves the declared length of a record inside a compressed chunk before
//! decompressing it, so a small hostile file can cost up to
//! [`McapLimits::max_record_bytes`] (64 MiB by default) once.

mod frame;
mod ledger;
pub mod proto;
mod records;
mod stages;
mod steps;
mod wire;

use std::collections::HashMap;
use std::io::{self, Read};

use mcap::records::op;
use prost::Message as _;
use serde::Deserialize;
use serde_json::{Map, Value};

pub use super::error::{RecordAt, SchemaProblem, StepOrder};

use super::IngestError;
use super::columns::Builder;
use super::digest::HashingReader;
use super::json::MAX_METADATA_VALUES;
use crate::rollout::{Format, RolloutSet, Source};
use steps::{StepIn, Steps, SummaryIn};

/// The topic of step messages.
pub const STEP_TOPIC: &str = "/rollout/step";
/// The topic of the optional per-episode summaries.
pub const EPISODE_TOPIC: &str = "/rollout/episode";
/// The name of the Metadata record holding the run metadata.
pub const METADATA_NAME: &str = "rollout";

/// Default [`McapLimits::max_record_bytes`]: 64 MiB.
pub const MAX_RECORD_BYTES: u64 = 64 << 20;
/// Default [`McapLimits::max_chunk_compressed_bytes`] and
/// [`McapLimits::max_chunk_decompressed_bytes`]: 256 MiB.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;
/// Default [`McapLimits::max_decoded_bytes`]: 1 GiB.
pub const MAX_DECODED_BYTES: u64 = 1 << 30;

/// Most bytes handed to the MCAP reader at once: a record declaring a large length gets
/// its buffer grown as its bytes arrive, not allocated up front.
const READ_PIECE: usize = 256 * 1024;

/// Size limits of the MCAP reader. Each is checked against the size a file *declares*,
/// before memory of that size is allocated; a file over a limit is
/// [`IngestError::McapTooLarge`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct McapLimits {
    /// Largest record: outside chunks (schemas, channels, metadata, attachments, unchunked
    /// messages) and inside a chunk after decompression (one message).
    pub max_record_bytes: u64,
    /// Largest chunk on disk (compressed records plus padding).
    pub max_chunk_compressed_bytes: u64,
    /// Largest chunk after decompression (its declared uncompressed size).
    pub max_chunk_decompressed_bytes: u64,
    /// Largest total of decompressed chunk contents and records outside chunks.
    pub max_decoded_bytes: u64,
}

impl Default for McapLimits {
    fn default() -> Self {
        McapLimits {
            max_record_bytes: MAX_RECORD_BYTES,
            max_chunk_compressed_bytes: MAX_CHUNK_BYTES,
            max_chunk_decompressed_bytes: MAX_CHUNK_BYTES,
            max_decoded_bytes: MAX_DECODED_BYTES,
        }
    }
}

/// Reads and validates an MCAP upload from `reader` with the given limits (the ingest
/// entry points [`read_reader_with`](super::read_reader_with) etc. use
/// [`IngestLimits::mcap`](super::IngestLimits::mcap) for MCAP uploads).
/// [`Source::sha256`] covers every byte read.
pub fn read_reader_with_limits<R: Read + Send>(
    reader: R,
    limits: &McapLimits,
) -> Result<RolloutSet, IngestError> {
    read_hashed(&[], HashingReader::new(reader), limits, Builder::new())
}

/// [`read_reader_with_limits`] for an upload held in memory.
pub fn read_bytes_with_limits(
    bytes: &[u8],
    limits: &McapLimits,
) -> Result<RolloutSet, IngestError> {
    read_reader_with_limits(bytes, limits)
}

/// Reads an MCAP upload whose first bytes `head` were already taken from `hashing`, into
/// the empty builder `b` (which carries the episode/step limits and the column mode).
pub(super) fn read_hashed<R: Read + Send>(
    head: &[u8],
    mut hashing: HashingReader<R>,
    limits: &McapLimits,
    b: Builder,
) -> Result<RolloutSet, IngestError> {
    // Reading and hashing the raw bytes runs on a second thread, a bounded queue ahead of
    // the decompressing and decoding on this one.
    let (builder, compression) =
        super::ahead::read_ahead(head.chain(&mut hashing), |r| stages::decode(r, limits, b))?;
    io::copy(&mut hashing, &mut io::sink()).map_err(|source| IngestError::Read { source })?;
    let (sha256, bytes) = hashing.finish();
    Ok(super::finish(
        builder,
        Source {
            sha256,
            format: Format::Mcap,
            compression,
            bytes,
        },
    ))
}

/// Reads up to `buf.len()` bytes (fewer only at the end), retrying interrupted reads.
fn read_some<R: Read>(r: &mut R, buf: &mut [u8]) -> Result<usize, IngestError> {
    loop {
        match r.read(buf) {
            Ok(n) => return Ok(n),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(source) => return Err(IngestError::Read { source }),
        }
    }
}

/// Which rollout role a channel plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Role {
    Step,
    Episode,
    Other,
}

/// How the messages of a rollout channel decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Codec {
    Protobuf,
    Json,
}

impl Codec {
    fn name(self) -> &'static str {
        match self {
            Codec::Protobuf => "protobuf",
            Codec::Json => "json",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct SchemaInfo {
    name: String,
    encoding: String,
    data: Vec<u8>,
}

#[derive(Debug)]
struct ChannelInfo {
    schema_id: u16,
    topic: String,
    message_encoding: String,
    role: Role,
    /// Resolved on the channel's first message.
    codec: Option<Codec>,
}

/// A JSON step message: an object (see [`json_object`]); `episode` and `t` whole numbers,
/// also written as floats ([`super::whole`]).
#[derive(Deserialize)]
struct JsonStep {
    #[serde(deserialize_with = "super::whole::unsigned")]
    episode: u64,
    #[serde(deserialize_with = "super::whole::unsigned")]
    t: u64,
    observation: Vec<f64>,
    action: Vec<f64>,
    reward: f64,
    terminated: bool,
    truncated: bool,
}

/// The fields of a `/rollout/episode` summary that are cross-checked.
const SUMMARY_FIELDS: [&str; 5] = ["episode", "steps", "terminated", "truncated", "seed"];

/// The most JSON values a JSON `/rollout/episode` summary may hold (ours hold five).
const MAX_SUMMARY_VALUES: usize = 4_096;

/// What was left out of the `/rollout/episode` cross-check, reported in the notes.
#[derive(Debug, Default)]
struct SummaryNotes {
    /// Episode channels whose schema is not `riskcert.rollout.v1.Episode`, the first
    /// [`IGNORED_CHANNELS_NAMED`] by name.
    ignored_channels: Vec<String>,
    /// Further such channels, counted.
    more_ignored_channels: u64,
    /// Field names outside [`SUMMARY_FIELDS`].
    unrecognised: std::collections::BTreeSet<String>,
    /// Recognised fields absent (or of another type) in some summaries, with counts.
    missing: std::collections::BTreeMap<&'static str, u64>,
    /// Summaries without a usable `episode` field.
    unusable: u64,
}

/// How many ignored summary channels the notes name; a file may hold 65,536 channels, and a
/// note for each would make the certificate megabytes long.
const IGNORED_CHANNELS_NAMED: usize = 8;

impl SummaryNotes {
    fn ignore_channel(&mut self, note: String) {
        if self.ignored_channels.len() < IGNORED_CHANNELS_NAMED {
            self.ignored_channels.push(note);
        } else {
            self.more_ignored_channels += 1;
        }
    }

    fn notes(&self) -> Vec<String> {
        let mut out: Vec<String> = self.ignored_channels.clone();
        if self.more_ignored_channels > 0 {
            out.push(format!(
                "MCAP `{EPISODE_TOPIC}`: {} more channels were ignored likewise",
                self.more_ignored_channels
            ));
        }
        if self.unusable > 0 {
            out.push(format!(
                "MCAP `{EPISODE_TOPIC}`: {} summaries have no unsigned-integer `episode` field (or are no JSON object of at most {MAX_SUMMARY_VALUES} values, each key once) and were ignored",
                self.unusable
            ));
        }
        if !self.unrecognised.is_empty() {
            let names: Vec<&str> = self.unrecognised.iter().map(String::as_str).collect();
            out.push(format!(
                "MCAP `{EPISODE_TOPIC}`: fields not recognised and ignored: {} (recognised: {})",
                names.join(", "),
                SUMMARY_FIELDS.join(", ")
            ));
        }
        for (field, n) in &self.missing {
            out.push(format!(
                "MCAP `{EPISODE_TOPIC}`: {n} summaries lack a usable `{field}`; it was not cross-checked for them"
            ));
        }
        out
    }

    /// A JSON summary: the recognised fields of the right type; `None` (and a count) when
    /// it has no usable `episode`.
    fn json(&mut self, data: &[u8]) -> Option<SummaryIn> {
        // Counted while it parses: a summary of nested objects costs far more memory than its
        // text (16 MB of them took 1.8 GB), and one of more values is no summary of ours.
        let Ok(Value::Object(m)) = crate::strict_json::from_slice_within(data, MAX_SUMMARY_VALUES)
        else {
            self.unusable += 1;
            return None;
        };
        for k in m.keys() {
            if !SUMMARY_FIELDS.contains(&k.as_str()) && self.unrecognised.len() < 16 {
                self.unrecognised.insert(k.chars().take(64).collect());
            }
        }
        let Some(episode) = m.get("episode").and_then(Value::as_u64) else {
            self.unusable += 1;
            return None;
        };
        let mut field = |name: &'static str, ok: bool| {
            if !ok {
                *self.missing.entry(name).or_default() += 1;
            }
        };
        let steps = m.get("steps").and_then(Value::as_u64);
        field("steps", steps.is_some());
        let terminated = m.get("terminated").and_then(Value::as_bool);
        field("terminated", terminated.is_some());
        let truncated = m.get("truncated").and_then(Value::as_bool);
        field("truncated", truncated.is_some());
        // A seed is data (the duplicate-seed check reads it), not only a cross-check: one
        // that cannot be read is an error, as in JSONL, not a field left out.
        let seed = m.get("seed").and_then(Value::as_i64);
        let unreadable_seed = m
            .get("seed")
            .filter(|v| !v.is_null() && !v.is_i64())
            .map(|v| v.to_string().chars().take(40).collect());
        Some(SummaryIn {
            episode,
            steps,
            terminated,
            truncated,
            seed,
            unreadable_seed,
        })
    }
}

/// Record-level state: schemas, channels, metadata, and the episodes being assembled.
struct Decoder {
    schemas: HashMap<u16, SchemaInfo>,
    channels: HashMap<u16, ChannelInfo>,
    steps: Steps,
    metadata_at: Option<RecordAt>,
    step_messages: u64,
    episode_messages: u64,
    after_data_end: bool,
    /// Topics seen, for the "no steps" message.
    topics: Vec<String>,
    /// The channel of the last step message and its codec.
    last_step_channel: Option<(u16, Codec)>,
    proto_step: wire::WireStep,
    obs: Vec<f32>,
    act: Vec<f32>,
    /// What the `/rollout/episode` cross-check left out.
    summary_notes: SummaryNotes,
    /// [`resolve`]'s answer for each (schema id, message encoding, role) met so far: a
    /// schema is checked once, not once per channel that names it (a 4 MB file of one large
    /// schema and thousands of channels parsed the schema for each, over a minute).
    resolved: HashMap<(u16, String, Role), Result<Codec, SchemaProblem>>,
}

impl Decoder {
    fn new(b: Builder) -> Self {
        Decoder {
            schemas: HashMap::new(),
            channels: HashMap::new(),
            steps: Steps::new(b),
            metadata_at: None,
            step_messages: 0,
            episode_messages: 0,
            after_data_end: false,
            topics: Vec::new(),
            last_step_channel: None,
            proto_step: wire::WireStep::default(),
            obs: Vec::new(),
            act: Vec::new(),
            summary_notes: SummaryNotes::default(),
            resolved: HashMap::new(),
        }
    }

    fn record(&mut self, opcode: u8, data: &[u8], at: Option<RecordAt>) -> Result<(), IngestError> {
        let invalid = |detail: String| IngestError::McapInvalid { at, detail };
        match opcode {
            op::SCHEMA => self.schema(records::schema(data).map_err(invalid)?, at)?,
            op::CHANNEL => self.channel(records::channel(data).map_err(invalid)?, at)?,
            op::MESSAGE => {
                let m = records::message(data).map_err(invalid)?;
                if self.after_data_end {
                    return Err(invalid(
                        "a Message record follows the Data End record (inside the summary \
                         section)"
                            .into(),
                    ));
                }
                self.message(m.channel_id, m.data, at)?;
            }
            op::METADATA => self.metadata(records::metadata(data).map_err(invalid)?, at)?,
            op::DATA_END => self.after_data_end = true,
            // Header, Footer, Chunk (read through by the reader), indexes, statistics,
            // attachments and unknown records carry nothing the certificate uses.
            _ => {}
        }
        Ok(())
    }

    /// A Schema record: id 0 is reserved, and an id seen before must carry the same schema.
    fn schema(
        &mut self,
        s: records::SchemaRec<'_>,
        at: Option<RecordAt>,
    ) -> Result<(), IngestError> {
        let invalid = |detail: String| IngestError::McapInvalid { at, detail };
        if s.id == 0 {
            return Err(invalid(
                "a Schema record has id 0, which is reserved".into(),
            ));
        }
        let info = SchemaInfo {
            name: s.name.to_string(),
            encoding: s.encoding.to_string(),
            data: s.data.to_vec(),
        };
        match self.schemas.get(&s.id) {
            Some(old) if *old != info => {
                return Err(invalid(format!(
                    "two different Schema records have id {}",
                    s.id
                )));
            }
            Some(_) => {}
            None => {
                self.schemas.insert(s.id, info);
            }
        }
        Ok(())
    }

    /// A Channel record: an id seen before must carry the same channel; a new one gets its
    /// role from its topic.
    fn channel(
        &mut self,
        c: records::ChannelRec<'_>,
        at: Option<RecordAt>,
    ) -> Result<(), IngestError> {
        let invalid = |detail: String| IngestError::McapInvalid { at, detail };
        if let Some(old) = self.channels.get(&c.id) {
            if old.topic != c.topic
                || old.schema_id != c.schema_id
                || old.message_encoding != c.message_encoding
            {
                return Err(invalid(format!(
                    "two different Channel records have id {}",
                    c.id
                )));
            }
            return Ok(());
        }
        let role = match c.topic {
            STEP_TOPIC => Role::Step,
            EPISODE_TOPIC => Role::Episode,
            _ => Role::Other,
        };
        if !self.topics.iter().any(|t| t == c.topic) && self.topics.len() < 8 {
            self.topics.push(c.topic.to_string());
        }
        self.channels.insert(
            c.id,
            ChannelInfo {
                schema_id: c.schema_id,
                topic: c.topic.to_string(),
                message_encoding: c.message_encoding.to_string(),
                role,
                codec: None,
            },
        );
        Ok(())
    }

    /// A Metadata record: the one named [`METADATA_NAME`] (at most once) is the run's
    /// metadata; others are ignored.
    fn metadata(
        &mut self,
        m: records::MetadataRec<'_>,
        at: Option<RecordAt>,
    ) -> Result<(), IngestError> {
        if m.name == METADATA_NAME {
            let here = at.unwrap_or(RecordAt {
                kind: "Metadata",
                offset: 0,
            });
            if let Some(first) = self.metadata_at {
                return Err(IngestError::McapMetadata {
                    at: here,
                    detail: format!(
                        "a second Metadata record named `{METADATA_NAME}` (the first is \
                         the {first}); write the run metadata once"
                    ),
                });
            }
            self.metadata_at = Some(here);
            let values = metadata_values(&m.entries)
                .map_err(|detail| IngestError::McapMetadata { at: here, detail })?;
            self.steps.b.metadata = Some(values);
        }
        Ok(())
    }

    fn message(
        &mut self,
        channel_id: u16,
        data: &[u8],
        at: Option<RecordAt>,
    ) -> Result<(), IngestError> {
        if let Some((id, codec)) = self.last_step_channel
            && id == channel_id
        {
            // The common case: another step on the channel of the previous one.
            let index = self.step_messages;
            self.step_messages += 1;
            return self.step(codec, data, index, at);
        }
        let Some((role, codec)) = self.channel_codec(channel_id, at)? else {
            return Ok(());
        };
        match role {
            Role::Step => {
                self.last_step_channel = Some((channel_id, codec));
                let index = self.step_messages;
                self.step_messages += 1;
                self.step(codec, data, index, at)
            }
            _ => self.summary(codec, data, at),
        }
    }

    /// The role and codec of a Message's channel `channel_id` (its schema resolved on first
    /// use); `None` for a channel whose messages are ignored (another topic, or summaries in
    /// another shape, which are optional and noted).
    fn channel_codec(
        &mut self,
        channel_id: u16,
        at: Option<RecordAt>,
    ) -> Result<Option<(Role, Codec)>, IngestError> {
        let Some(channel) = self.channels.get_mut(&channel_id) else {
            return Err(IngestError::McapInvalid {
                at,
                detail: format!(
                    "a Message names channel {channel_id}, but no Channel record with that id \
                     comes before it"
                ),
            });
        };
        let role = channel.role;
        if role == Role::Other {
            return Ok(None);
        }
        let codec = match channel.codec {
            Some(codec) => codec,
            None => {
                let expected = if role == Role::Step {
                    (proto::STEP_NAME, proto::STEP_FIELDS)
                } else {
                    (proto::EPISODE_NAME, proto::EPISODE_FIELDS)
                };
                let key = (channel.schema_id, channel.message_encoding.clone(), role);
                let resolved = match self.resolved.get(&key) {
                    Some(r) => r.clone(),
                    None => {
                        let r = resolve(channel, &self.schemas, expected);
                        // A schema not read yet may still come: only a known one is final.
                        if key.0 == 0 || self.schemas.contains_key(&key.0) {
                            self.resolved.insert(key, r.clone());
                        }
                        r
                    }
                };
                let codec = match resolved {
                    Ok(codec) => codec,
                    Err(problem) if role == Role::Episode => {
                        // Summaries are optional: one in another shape is not an error.
                        self.summary_notes.ignore_channel(format!(
                            "MCAP channel {channel_id} on `{EPISODE_TOPIC}`: {problem}; its summaries were ignored"
                        ));
                        channel.role = Role::Other;
                        return Ok(None);
                    }
                    Err(problem) => {
                        return Err(IngestError::McapSchema {
                            topic: channel.topic.clone(),
                            channel: channel_id,
                            problem,
                        });
                    }
                };
                channel.codec = Some(codec);
                codec
            }
        };
        Ok(Some((role, codec)))
    }

    /// A `/rollout/episode` summary message, checked later against the episode it names.
    fn summary(
        &mut self,
        codec: Codec,
        data: &[u8],
        at: Option<RecordAt>,
    ) -> Result<(), IngestError> {
        let index = self.episode_messages;
        self.episode_messages += 1;
        let bad = |detail: String| IngestError::McapMessage {
            topic: EPISODE_TOPIC,
            index,
            encoding: codec.name(),
            at,
            detail,
        };
        let s = match codec {
            Codec::Protobuf => {
                let e = proto::Episode::decode(data).map_err(|e| bad(e.to_string()))?;
                SummaryIn {
                    episode: e.episode,
                    steps: Some(e.steps),
                    terminated: Some(e.terminated),
                    truncated: Some(e.truncated),
                    seed: e.seed,
                    unreadable_seed: None,
                }
            }
            Codec::Json => match self.summary_notes.json(data) {
                Some(s) => s,
                None => return Ok(()),
            },
        };
        self.steps.summary(s);
        Ok(())
    }

    fn step(
        &mut self,
        codec: Codec,
        data: &[u8],
        index: u64,
        at: Option<RecordAt>,
    ) -> Result<(), IngestError> {
        let bad = |detail: String| IngestError::McapMessage {
            topic: STEP_TOPIC,
            index,
            encoding: codec.name(),
            at,
            detail,
        };
        match codec {
            Codec::Protobuf => {
                let s = &mut self.proto_step;
                s.decode(data).map_err(bad)?;
                self.steps.push(&StepIn {
                    episode: s.episode,
                    t: s.t,
                    observation: &s.observation,
                    action: &s.action,
                    reward: s.reward,
                    terminated: s.terminated,
                    truncated: s.truncated,
                    wide: None,
                })
            }
            Codec::Json => {
                json_object(data).map_err(&bad)?;
                // In the file's words: serde names the Rust type and its types.
                let s: JsonStep = serde_json::from_slice(data).map_err(|e| {
                    bad(e
                        .to_string()
                        .replace("struct JsonStep", "a step object")
                        .replace("expected f64", "expected a number"))
                })?;
                self.obs.clear();
                self.obs.extend(s.observation.iter().map(|&x| x as f32));
                self.act.clear();
                self.act.extend(s.action.iter().map(|&x| x as f32));
                self.steps.push(&StepIn {
                    episode: s.episode,
                    t: s.t,
                    observation: &self.obs,
                    action: &self.act,
                    reward: s.reward,
                    terminated: s.terminated,
                    truncated: s.truncated,
                    wide: Some((&s.observation, &s.action)),
                })
            }
        }
    }

    fn finish(mut self) -> Result<Builder, IngestError> {
        self.steps.b.notes.extend(self.summary_notes.notes());
        if self.step_messages == 0 {
            return Err(IngestError::McapNoSteps {
                topics: if self.topics.is_empty() {
                    "none".to_string()
                } else {
                    self.topics.join(", ")
                },
            });
        }
        self.steps.finish()
    }
}

/// How a rollout channel's messages decode, after checking its encoding and schema.
fn resolve(
    channel: &ChannelInfo,
    schemas: &HashMap<u16, SchemaInfo>,
    (name, fields): (&'static str, &[proto::FieldSpec]),
) -> Result<Codec, SchemaProblem> {
    let schema = match channel.schema_id {
        0 => None,
        id => Some(
            schemas
                .get(&id)
                .ok_or(SchemaProblem::UnknownSchema { id })?,
        ),
    };
    match channel.message_encoding.as_str() {
        "protobuf" => {
            let schema = schema.ok_or(SchemaProblem::NoSchema { expected: name })?;
            if schema.encoding != "protobuf" {
                return Err(SchemaProblem::SchemaEncoding {
                    message_encoding: channel.message_encoding.clone(),
                    schema_encoding: schema.encoding.clone(),
                    expected: "protobuf",
                    schema_id: channel.schema_id,
                });
            }
            if schema.name.trim_start_matches('.') != name {
                return Err(SchemaProblem::SchemaName {
                    expected: name,
                    found: schema.name.clone(),
                });
            }
            proto::check_schema(&schema.data, name, fields)
                .map_err(|detail| SchemaProblem::Schema { detail })?;
            Ok(Codec::Protobuf)
        }
        "json" => {
            if let Some(schema) = schema {
                if schema.encoding != "jsonschema" {
                    return Err(SchemaProblem::SchemaEncoding {
                        message_encoding: channel.message_encoding.clone(),
                        schema_encoding: schema.encoding.clone(),
                        expected: "jsonschema (or no schema)",
                        schema_id: channel.schema_id,
                    });
                }
                // Only its being an object is checked: skipped, not built (a schema of
                // nested objects cost 110× its size in memory).
                let object = schema.data.trim_ascii_start().first() == Some(&b'{');
                serde_json::from_slice::<serde::de::IgnoredAny>(&schema.data)
                    .map_err(|e| e.to_string())
                    .and_then(|_| {
                        if object {
                            Ok(())
                        } else {
                            Err("another JSON value".to_string())
                        }
                    })
                    .map_err(|e| SchemaProblem::Schema {
                        detail: format!("the jsonschema schema is not a JSON object ({e})"),
                    })?;
            }
            Ok(Codec::Json)
        }
        other => Err(SchemaProblem::MessageEncoding {
            encoding: other.to_string(),
        }),
    }
}

/// A JSON message is an object, its fields read by name: serde's derive also takes a
/// positional array (`[episode, t, observation, action, reward, terminated, truncated]`),
/// and a writer with another order had its end flags swapped without a word (ingest probe).
fn json_object(data: &[u8]) -> Result<(), String> {
    match data.iter().find(|b| !b.is_ascii_whitespace()) {
        Some(b'{') => Ok(()),
        _ => Err(
            "a JSON step message must be an object with the fields episode, t, observation, \
             action, reward, terminated and truncated, read by name (this one is not an object)"
                .into(),
        ),
    }
}

/// The `rollout` Metadata record as JSON: each value parsed as JSON where it parses, else
/// kept as a string; at most [`MAX_METADATA_VALUES`] JSON values in all, as in a JSON
/// upload's metadata (a value of nested objects costs far more memory than its text).
fn metadata_values(entries: &[(&str, &str)]) -> Result<Map<String, Value>, String> {
    let mut left = MAX_METADATA_VALUES;
    let mut out = Map::new();
    for &(k, v) in entries {
        // Every entry costs a value at least, JSON or not, as a key and its value do in a
        // JSON upload's metadata.
        if left == 0 {
            return Err(format!(
                "more than {MAX_METADATA_VALUES} values (entries, and the JSON values within them); the run metadata is kept small"
            ));
        }
        let value = match crate::strict_json::from_slice_within(v.as_bytes(), left) {
            // An integer beyond 64 bits would be kept as a rounded float (a git hash of
            // digits, `12345678901234567890123`): kept as the string it is.
            Ok(Value::Number(n)) if n.is_f64() && !v.contains(['.', 'e', 'E']) => {
                Value::String(v.to_string())
            }
            Ok(value) => value,
            // JSON, but refused: a key given twice, or too many values.
            Err(e) if let Some(why) = crate::strict_json::refusal(&e) => {
                return Err(format!(
                    "the value of `{}`: {why}",
                    k.chars().take(64).collect::<String>()
                ));
            }
            // Not JSON, or a number out of range (`12e3456`, a short hash): a string.
            Err(_) => Value::String(v.to_string()),
        };
        left = left.saturating_sub(count_values(&value));
        out.insert(k.to_string(), value);
    }
    Ok(out)
}

/// How many JSON values `v` is (itself and everything in it).
fn count_values(v: &Value) -> usize {
    1 + match v {
        Value::Array(a) => a.iter().map(count_values).sum(),
        Value::Object(m) => m.values().map(count_values).sum(),
        _ => 0,
    }
}
