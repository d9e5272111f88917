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
    /// A container this build cannot read (MCAP for now, zstd-compressed uploads).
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
        "invalid JSON at line {line}, column {column}{}: {message}",
        syntax_context(at, field)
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
    #[error("{at}: field `observations` has 0 values; observations need at least one dimension")]
    ZeroObsDim {
        /// Where (step included).
        at: Location,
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
            | ZeroObsDim { at }
            | Dimension { at, .. }
            | NonFinite { at, .. }
            | LengthMismatch { at, .. }
            | BothFlags { at } => Some(*at),
            MetadataNotFirst { line } => Some(Location {
                line: Some(*line),
                ..Location::default()
            }),
            _ => None,
        }
    }

    /// The location of a content error, to fill in what the visitor could not know.
    pub(crate) fn location_mut(&mut self) -> Option<&mut Location> {
        use IngestError::*;
        match self {
            Structure { at, .. }
            | MissingField { at, .. }
            | DuplicateField { at, .. }
            | WrongType { at, .. }
            | EmptyEpisode { at }
            | ZeroObsDim { at }
            | Dimension { at, .. }
            | NonFinite { at, .. }
            | LengthMismatch { at, .. }
            | BothFlags { at } => Some(at),
            _ => None,
        }
    }
}
