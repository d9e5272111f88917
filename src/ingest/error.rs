//! The ingest layer's one error type, [`IngestError`], and the [`Location`] every
//! content error carries (episode, JSONL line, step).

use std::fmt;
use std::io;
use std::path::PathBuf;

use thiserror::Error;

/// Where in an upload a problem sits: the episode (0-based position in the upload), the
/// 1-based line of a JSONL upload, and the step `t` inside the episode, each when known.
///
/// Displays as `episode 3 (line 5), step 17`, `line 1`, or `the upload` when nothing is known.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Location {
    /// 0-based position of the episode in the upload.
    pub episode: Option<usize>,
    /// 1-based line number (JSONL uploads; JSON documents name line and column only in
    /// [`IngestError::Syntax`]).
    pub line: Option<usize>,
    /// 0-based step index `t` inside the episode.
    pub step: Option<usize>,
}

impl Location {
    /// The same location with step `t`.
    pub fn with_step(self, t: usize) -> Self {
        Location {
            step: Some(t),
            ..self
        }
    }

    /// Whether no part of the location is known.
    pub fn is_unknown(&self) -> bool {
        self.episode.is_none() && self.line.is_none() && self.step.is_none()
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.episode, self.line) {
            (Some(e), Some(l)) => write!(f, "episode {e} (line {l})")?,
            (Some(e), None) => write!(f, "episode {e}")?,
            (None, Some(l)) => write!(f, "line {l}")?,
            (None, None) if self.step.is_none() => return f.write_str("the upload"),
            (None, None) => {}
        }
        if let Some(t) = self.step {
            if self.episode.is_some() || self.line.is_some() {
                f.write_str(", ")?;
            }
            write!(f, "step {t}")?;
        }
        Ok(())
    }
}

/// Context appended to a JSON syntax error: ` (episode 3, step 17, field `observations`)`.
fn syntax_context(at: &Location, field: &Option<&'static str>) -> String {
    // The line is already named by the syntax error itself.
    let at = Location { line: None, ..*at };
    match (at.is_unknown(), field) {
        (true, None) => String::new(),
        (true, Some(f)) => format!(" (in field `{f}`)"),
        (false, None) => format!(" (in {at})"),
        (false, Some(f)) => format!(" (in {at}, field `{f}`)"),
    }
}

/// What the two commonest syntax errors of a first upload mean: two JSON values on one line
/// (JSONL whose newlines were dropped, as `curl -d` drops them), and a first byte that starts
/// no JSON value (a file of another kind).
fn syntax_hint(line: usize, column: usize, message: &str) -> &'static str {
    if message.starts_with("trailing characters") {
        "; JSONL holds one episode object per line (a client that drops newlines, such as \
         `curl -d`, joins them: send the file as it is, `curl --data-binary @FILE`)"
    } else if (line, column) == (1, 1) && message.starts_with("expected value") {
        "; the upload starts with no JSON value: riskcert reads JSON, JSONL (both optionally \
         gzip) and MCAP (docs/formats.md)"
    } else {
        ""
    }
}

fn fewer_or_more(field: &str, len: usize, expected: usize) -> String {
    if len < expected {
        format!("`{field}` is shorter by {}", expected - len)
    } else {
        format!("`{field}` is longer by {}", len - expected)
    }
}

/// Why an upload was rejected. Every content error names where (see [`Location`]) and,
/// where relevant, the field; the message says what to fix.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum IngestError {
    /// A stored upload whose bytes no longer hash to the SHA-256 it is stored under
    /// ([`stored`](super::stored)): it changed on disk, and its sender is not to blame.
    #[error("its bytes now hash to {now}")]
    Changed {
        /// What the file's bytes hash to now.
        now: String,
    },
    /// The file given to [`read_path`](super::read_path) could not be opened or read.
    #[error("cannot read `{}`: {source}", path.display())]
    Io {
        /// The path that failed.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// The reader given to [`read_reader`](super::read_reader) failed.
    #[error("reading the upload failed: {source}")]
    Read {
        /// The underlying error.
        source: io::Error,
    },
    /// The gzip stream ends before its end-of-stream marker and checksum.
    #[error(
        "the gzip stream ends early ({source}): the upload is truncated; send the complete .gz file"
    )]
    GzipTruncated {
        /// The decoder's error.
        source: io::Error,
    },
    /// The gzip data is corrupt (bad header, bad deflate data, checksum mismatch).
    #[error("the gzip data is corrupt ({source}); send an intact .gz file")]
    GzipCorrupt {
        /// The decoder's error.
        source: io::Error,
    },
    /// Bytes follow the last gzip member that are not another gzip member.
    #[error(
        "the upload continues after the end of the gzip stream with data that is not another \
         gzip member; send only the .gz file"
    )]
    GzipTrailingData,
    /// A container this build cannot read (zstd-compressed uploads, gzip-compressed MCAP).
    #[error("unsupported format: {format} uploads are not supported yet; {hint}")]
    UnsupportedFormat {
        /// What was detected.
        format: &'static str,
        /// What to send instead.
        hint: &'static str,
    },
    /// The upload has no content at all.
    #[error("the upload is empty ({detail}); send at least one episode")]
    Empty {
        /// What was empty (0 bytes, whitespace only, empty gzip stream).
        detail: &'static str,
    },
    /// The upload parses but holds no episode.
    #[error(
        "the upload contains no episodes (only metadata or an empty `episodes` array); send at least one episode"
    )]
    NoEpisodes,
    /// Invalid JSON (including `NaN`/`Infinity` tokens, which JSON does not allow).
    #[error(
        "invalid JSON at line {line}, column {column}{}: {message}{}",
        syntax_context(at, field),
        syntax_hint(*line, *column, message)
    )]
    Syntax {
        /// 1-based line of the upload (after decompression).
        line: usize,
        /// 1-based column (byte) in that line.
        column: usize,
        /// The parser's message, e.g. `expected value`.
        message: String,
        /// The episode and step being read, when known.
        at: Location,
        /// The field being read, when known.
        field: Option<&'static str>,
    },
    /// The upload is valid JSON but not shaped like a rollout upload.
    #[error("{at}: {message}")]
    Structure {
        /// Where.
        at: Location,
        /// What is wrong and what is expected.
        message: String,
    },
    /// A `{"metadata": …}` line appears after the first line of a JSONL upload.
    #[error(
        "line {line}: a `metadata` object may only appear on the first line of a JSONL upload; move it to line 1"
    )]
    MetadataNotFirst {
        /// 1-based line.
        line: usize,
    },
    /// A required episode field is absent.
    #[error("{at}: required field `{field}` is missing")]
    MissingField {
        /// Where.
        at: Location,
        /// The missing field.
        field: &'static str,
    },
    /// An episode field appears twice in one object.
    #[error("{at}: field `{field}` appears more than once; keep one")]
    DuplicateField {
        /// Where.
        at: Location,
        /// The repeated field.
        field: &'static str,
    },
    /// A field holds a value of the wrong JSON type (or an integer out of range).
    #[error("{at}: field `{field}` has the wrong type: {message}")]
    WrongType {
        /// Where.
        at: Location,
        /// The field.
        field: &'static str,
        /// The parser's message, e.g. `invalid type: string "x", expected a boolean`.
        message: String,
    },
    /// An episode has zero steps.
    #[error(
        "{at}: the episode has zero steps (`observations` is empty); every episode needs at least one step"
    )]
    EmptyEpisode {
        /// Where.
        at: Location,
    },
    /// The first observation has no values.
    #[error("{at}: field `{field}` has 0 values; observations need at least one dimension")]
    ZeroObsDim {
        /// Where (step included).
        at: Location,
        /// The field as the format names it (`observations` in JSON, `observation` in MCAP).
        field: &'static str,
    },
    /// A step's observation or action has a different number of values than the first step
    /// of the upload.
    #[error(
        "{at}: field `{field}` has {got} values, expected {expected} (the dimension of episode 0, step 0)"
    )]
    Dimension {
        /// Where (step included).
        at: Location,
        /// `observations` or `actions`.
        field: &'static str,
        /// Values in this step.
        got: usize,
        /// Values in the first step of the upload.
        expected: usize,
    },
    /// A number is not finite: it overflows f64 (like `1e999`) or, for observations and
    /// actions, overflows f32.
    #[error("{at}: field `{field}`{} {detail}; every value must be a finite number", index.map(|i| format!(" value {i}")).unwrap_or_default())]
    NonFinite {
        /// Where (step included).
        at: Location,
        /// `observations`, `actions` or `rewards`.
        field: &'static str,
        /// 0-based index of the value inside the step's row (observations, actions).
        index: Option<usize>,
        /// What overflowed.
        detail: String,
    },
    /// An observation beyond ±[`LARGEST_OBSERVATION`](crate::rollout::LARGEST_OBSERVATION):
    /// finite in f32, but the value network squares its inputs in f32, where it overflows.
    #[error(
        "{at}: field `{field}` value {index} is {value:e}, {}",
        crate::rollout::OBSERVATION_TOO_LARGE
    )]
    ObservationTooLarge {
        /// Where (step included).
        at: Location,
        /// `observations` (JSON) or `observation` (MCAP).
        field: &'static str,
        /// 0-based index of the value inside the step's row.
        index: usize,
        /// The value.
        value: f32,
    },
    /// `actions` or `rewards` has a different number of steps than `observations`.
    #[error(
        "{at}: field `{field}` has length {len} but `observations` has {expected} steps ({}); give exactly one per step",
        fewer_or_more(field, *len, *expected)
    )]
    LengthMismatch {
        /// Where.
        at: Location,
        /// `actions` or `rewards`.
        field: &'static str,
        /// Entries in the field.
        len: usize,
        /// Steps in `observations`.
        expected: usize,
    },
    /// `terminated` and `truncated` are both true.
    #[error(
        "{at}: `terminated` and `truncated` are both true; an episode ends either in a terminal state or by a time limit, not both"
    )]
    BothFlags {
        /// Where.
        at: Location,
    },
    /// The MCAP file ends before its Footer record and closing magic (an interrupted
    /// recording or a cut-off upload).
    #[error(
        "the MCAP file is truncated: it ends at byte {size} {context}, before the Footer record \
         and the closing magic; send the complete file (`mcap recover` can repair an \
         interrupted recording)"
    )]
    McapTruncated {
        /// Size of the upload in bytes (where it ends).
        size: u64,
        /// What was being read when it ended, e.g. `inside the Chunk record at byte 4096 (declared 1048576 bytes long)`.
        context: String,
    },
    /// The MCAP container is malformed: bad magic, a record that does not parse, a
    /// chunk that does not decompress, a message on an undefined channel, bytes after the
    /// closing magic, …
    #[error("invalid MCAP file{}: {detail}", in_record(at))]
    McapInvalid {
        /// The top-level record being read, when known.
        at: Option<RecordAt>,
        /// What is wrong.
        detail: String,
    },
    /// A CRC stored in the MCAP file does not match the bytes it covers.
    #[error(
        "the MCAP {what} CRC does not match{}: stored {saved:08x}, computed {calculated:08x}; \
         the file is corrupt",
        in_record(at)
    )]
    McapCrc {
        /// `chunk`, `data section` or `summary section`.
        what: &'static str,
        /// The record whose CRC failed (the chunk), when known.
        at: Option<RecordAt>,
        /// CRC stored in the file.
        saved: u32,
        /// CRC of the bytes read.
        calculated: u32,
    },
    /// An MCAP chunk uses a compression this build cannot read.
    #[error(
        "the MCAP {at} uses compression `{compression}`; riskcert reads uncompressed, `zstd` \
         and `lz4` chunks"
    )]
    McapCompression {
        /// The chunk.
        at: RecordAt,
        /// Its `compression` field.
        compression: String,
    },
    /// An MCAP record, chunk or the decoded total is over a size limit (see
    /// [`McapLimits`](super::mcap::McapLimits)); checked before anything of that size is
    /// allocated.
    #[error(
        "the MCAP {what}{} is {size} bytes, over the limit of {limit} bytes; split the \
         recording into smaller chunks or files",
        in_record(at)
    )]
    McapTooLarge {
        /// `record`, `chunk (compressed)`, `chunk (decompressed)` or `upload (decoded)`.
        what: &'static str,
        /// The record, when the limit applies to one.
        at: Option<RecordAt>,
        /// Declared or accumulated size.
        size: u64,
        /// The limit.
        limit: u64,
    },
    /// The channel of a `/rollout/step` or `/rollout/episode` message cannot be decoded.
    #[error("MCAP channel {channel} on `{topic}`: {problem}")]
    McapSchema {
        /// The channel's topic.
        topic: String,
        /// The channel id.
        channel: u16,
        /// What is wrong with its encoding or schema.
        problem: SchemaProblem,
    },
    /// A message on `/rollout/step` or `/rollout/episode` does not decode with its schema.
    #[error(
        "MCAP message {index} on `{topic}` ({encoding}){} does not decode: {detail}",
        in_record(at)
    )]
    McapMessage {
        /// The topic.
        topic: &'static str,
        /// 0-based position of the message among the messages on that topic.
        index: u64,
        /// `protobuf` or `json`.
        encoding: &'static str,
        /// The top-level record holding it (a chunk, or the message itself).
        at: Option<RecordAt>,
        /// The decoder's message.
        detail: String,
    },
    /// The steps of an MCAP upload are out of order: an episode must be contiguous with
    /// `t` = 0, 1, 2, … and end at its first terminated or truncated step.
    #[error("{at} (episode id {episode_id}): {problem}")]
    McapStepOrder {
        /// Episode (position in the upload) and the step's `t`.
        at: Location,
        /// The `episode` field of the step.
        episode_id: u64,
        /// What is out of order.
        problem: StepOrder,
    },
    /// A `/rollout/episode` summary disagrees with the steps of its episode.
    #[error("{at} (episode id {episode_id}): the `/rollout/episode` summary {detail}")]
    McapEpisodeSummary {
        /// The episode (position in the upload), when it has steps.
        at: Location,
        /// The summary's `episode` field.
        episode_id: u64,
        /// What disagrees.
        detail: String,
    },
    /// The MCAP file has no message on `/rollout/step`.
    #[error(
        "the MCAP file has no messages on `/rollout/step` (its topics: {topics}); riskcert reads \
         one message per environment step on `/rollout/step`"
    )]
    McapNoSteps {
        /// The topics of the file's channels (up to 8), comma-separated, or `none`.
        topics: String,
    },
    /// The `rollout` Metadata record cannot be used.
    #[error("MCAP {at}: {detail}")]
    McapMetadata {
        /// The Metadata record.
        at: RecordAt,
        /// What is wrong.
        detail: String,
    },
    /// The upload is over one of the [`IngestLimits`](super::IngestLimits): reading
    /// stopped when the limit was reached, before more memory was taken.
    #[error("{}", super::limits::describe(*limit, *value, *line))]
    LimitExceeded {
        /// Which limit.
        limit: super::Limit,
        /// Its value.
        value: u64,
        /// The upload line where it was hit (JSON/JSONL), when known.
        line: Option<usize>,
    },
}

/// A top-level MCAP record: its kind and the byte offset where it starts.
///
/// Displays as `Chunk record at byte 4096`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordAt {
    /// Record kind (`Chunk`, `Message`, `Schema`, …, or `record 0x42` for unknown opcodes).
    pub kind: &'static str,
    /// Byte offset of its opcode in the file.
    pub offset: u64,
}

impl fmt::Display for RecordAt {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} record at byte {}", self.kind, self.offset)
    }
}

fn in_record(at: &Option<RecordAt>) -> String {
    at.map(|r| format!(" (in the {r})")).unwrap_or_default()
}

/// Why an MCAP channel on a rollout topic cannot be decoded.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum SchemaProblem {
    /// A `protobuf` channel without a schema (schema id 0).
    #[error(
        "its messages are `protobuf` but the channel has no schema (schema id 0); write the \
         FileDescriptorSet of proto/rollout.proto as schema `{expected}`"
    )]
    NoSchema {
        /// The schema name expected.
        expected: &'static str,
    },
    /// The channel names a schema id that no earlier Schema record defines.
    #[error("the channel names schema id {id}, but no Schema record with that id comes before it")]
    UnknownSchema {
        /// The schema id.
        id: u16,
    },
    /// A message encoding other than `protobuf` or `json`.
    #[error("message encoding `{encoding}` is not supported; write `protobuf` or `json` messages")]
    MessageEncoding {
        /// The channel's message encoding.
        encoding: String,
    },
    /// The schema's encoding does not fit the message encoding.
    #[error(
        "`{message_encoding}` messages need schema encoding `{expected}`, but schema {schema_id} \
         has encoding `{schema_encoding}`"
    )]
    SchemaEncoding {
        /// The channel's message encoding.
        message_encoding: String,
        /// The schema's encoding.
        schema_encoding: String,
        /// What fits (`protobuf`, or `jsonschema` / no schema for json).
        expected: &'static str,
        /// The schema id.
        schema_id: u16,
    },
    /// A protobuf schema for a different message.
    #[error(
        "the schema is `{found}`, expected `{expected}` (proto/rollout.proto); riskcert does not \
         guess the meaning of other messages"
    )]
    SchemaName {
        /// The schema name expected.
        expected: &'static str,
        /// The schema's name.
        found: String,
    },
    /// The schema data does not decode (not a FileDescriptorSet, or not JSON for `jsonschema`),
    /// or declares the message with different fields.
    #[error("{detail}")]
    Schema {
        /// What is wrong.
        detail: String,
    },
}

/// How the steps of an MCAP episode are out of order.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum StepOrder {
    /// The first step of an episode has `t` > 0.
    #[error(
        "the episode starts at t = {t}; steps t = 0..{t} are missing (t counts 0, 1, 2, … in \
         every episode)"
    )]
    FirstNotZero {
        /// The first step's `t`.
        t: u64,
    },
    /// A `t` that the episode already had.
    #[error(
        "t = {t} appears again (the next step should have t = {expected}); every step needs its own t"
    )]
    Duplicate {
        /// The repeated `t`.
        t: u64,
        /// The `t` expected next.
        expected: u64,
    },
    /// A jump in `t`.
    #[error("t jumps to {got} after {}: steps t = {expected}..{got} are missing", expected.saturating_sub(1))]
    Gap {
        /// The `t` expected next.
        expected: u64,
        /// The `t` found.
        got: u64,
    },
    /// Steps of an episode after steps of a later episode.
    #[error(
        "the episode continues after episode {interrupted_by} began; the steps of one episode \
         must be contiguous in the file"
    )]
    NotContiguous {
        /// Position of the episode that came in between.
        interrupted_by: usize,
    },
    /// Steps after the step that ended the episode.
    #[error(
        "the episode already ended at t = {end} (`{flag}` was true) but has another step; an \
         episode ends at its first terminated or truncated step"
    )]
    AfterEnd {
        /// `t` of the ending step.
        end: u64,
        /// `terminated` or `truncated`.
        flag: &'static str,
    },
}

impl IngestError {
    /// The location an error names, if it names one.
    pub fn location(&self) -> Option<Location> {
        use IngestError::*;
        match self {
            Syntax { at, line, .. } => Some(Location {
                line: Some(*line),
                ..*at
            }),
            Structure { at, .. }
            | MissingField { at, .. }
            | DuplicateField { at, .. }
            | WrongType { at, .. }
            | EmptyEpisode { at }
            | ZeroObsDim { at, .. }
            | Dimension { at, .. }
            | NonFinite { at, .. }
            | LengthMismatch { at, .. }
            | BothFlags { at }
            | McapStepOrder { at, .. }
            | McapEpisodeSummary { at, .. } => Some(*at),
            MetadataNotFirst { line } => Some(Location {
                line: Some(*line),
                ..Location::default()
            }),
            _ => None,
        }
    }

    /// The location of a content error, to fill in what the visitor could not know.
    /// Whether the upload was refused for its size (an [`IngestLimits`](super::IngestLimits)
    /// or [`McapLimits`](super::mcap::McapLimits) limit), not for its content.
    pub fn is_size_limit(&self) -> bool {
        matches!(
            self,
            IngestError::LimitExceeded { .. } | IngestError::McapTooLarge { .. }
        )
    }

    pub(crate) fn location_mut(&mut self) -> Option<&mut Location> {
        use IngestError::*;
        match self {
            Structure { at, .. }
            | MissingField { at, .. }
            | DuplicateField { at, .. }
            | WrongType { at, .. }
            | EmptyEpisode { at }
            | ZeroObsDim { at, .. }
            | Dimension { at, .. }
            | NonFinite { at, .. }
            | LengthMismatch { at, .. }
            | BothFlags { at }
            | McapStepOrder { at, .. }
            | McapEpisodeSummary { at, .. } => Some(at),
            _ => None,
        }
    }
}
