//! The JSON and JSONL episode decoder: streaming serde visitors decode episode objects
//! straight into the column buffers of a [`Builder`] (no `serde_json::Value` or per-episode `Vec<Vec<f64>>`), checking
//! dimensions, finiteness and lengths as values arrive.
//!
//! Visitors cannot return an [`IngestError`] through serde, so a validation failure is
//! parked in [`Builder::pending`] and a placeholder serde error aborts the parse; the caller
//! turns the serde error back into the parked error (or, for syntax and type errors, into
//! one that names [`Builder::loc`]), see [`Builder::error_from_json`].

use std::fmt;

use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Value};

use super::columns::{Builder, Cursor};
use super::error::{IngestError, Location};
use crate::rollout::LARGEST_OBSERVATION;
use crate::strict_json::UniqueKeys;

/// The most values (objects, arrays and scalars) the run metadata may hold, counted as it is
/// read: its compact JSON may take at most 64 KiB where it is stored, and each value takes at
/// least two bytes of it (`0,`). A value in memory costs far more than its text (a nested
/// object is a map of its own: 8 MB of `{"a":{"a":…}}` took 2 GB before the size check).
pub const MAX_METADATA_VALUES: usize = 32 << 10;

impl Builder {
    /// Parks `err` and returns the placeholder serde error that aborts the parse.
    fn fail<E: de::Error>(&mut self, err: IngestError) -> E {
        self.pending = Some(err);
        E::custom("riskcert ingest: validation failed")
    }

    /// Turns a serde_json error from parsing one slice into an [`IngestError`].
    ///
    /// `line_base` is the 1-based upload line of the slice's first line; a JSONL line is
    /// parsed on its own, so its errors are at serde line 1.
    pub fn error_from_json(&mut self, e: serde_json::Error, line_base: usize) -> IngestError {
        let line = e.line() + line_base - 1;
        if let Some(mut err) = self.pending.take() {
            // The placeholder error carries the position where the visitor stopped.
            if let Some(at) = err.location_mut() {
                at.line = at.line.or(Some(line));
            }
            return err;
        }
        let full = e.to_string();
        let message = match full.rfind(" at line ") {
            Some(i) => full[..i].to_string(),
            None => full,
        };
        // serde names Rust types; the user wrote JSON (a seed is the only integer field).
        let message = message
            .replace(
                "expected i64",
                "expected a whole number from -2^63 to 2^63 - 1",
            )
            .replace("expected f64", "expected a number");
        let cur = self.cur;
        match e.classify() {
            serde_json::error::Category::Data => match cur.field {
                Some(field) => IngestError::WrongType {
                    at: Location {
                        line: cur.at.line.or(Some(line)),
                        ..cur.at
                    },
                    field,
                    message,
                },
                None => IngestError::Structure {
                    at: Location {
                        line: cur.at.line.or(Some(line)),
                        ..cur.at
                    },
                    message,
                },
            },
            serde_json::error::Category::Io => IngestError::Read {
                source: std::io::Error::from(e),
            },
            _ if message.starts_with("number out of range") && cur.field.is_some() => {
                IngestError::NonFinite {
                    at: Location {
                        line: cur.at.line.or(Some(line)),
                        ..cur.at
                    },
                    field: cur.field.unwrap_or("?"),
                    index: cur.index,
                    detail: format!(
                        "holds a number too large for f64 (like 1e999) at column {}",
                        e.column()
                    ),
                }
            }
            category => IngestError::Syntax {
                line,
                column: e.column(),
                message: if category == serde_json::error::Category::Eof {
                    format!("{message} (the line or the upload ends before the value is complete)")
                } else {
                    message
                },
                at: cur.at,
                field: cur.field,
            },
        }
    }
}

/// Keys of episode objects and of the top-level document.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Key {
    Observations,
    Actions,
    Rewards,
    Terminated,
    Truncated,
    Seed,
    Episode,
    Metadata,
    Episodes,
    Other,
}

impl<'de> de::Deserialize<'de> for Key {
    fn deserialize<D: de::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct KeyVisitor;
        impl Visitor<'_> for KeyVisitor {
            type Value = Key;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a field name")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Key, E> {
                Ok(match v {
                    "observations" => Key::Observations,
                    "actions" => Key::Actions,
                    "rewards" => Key::Rewards,
                    "terminated" => Key::Terminated,
                    "truncated" => Key::Truncated,
                    "seed" => Key::Seed,
                    "episode" => Key::Episode,
                    "metadata" => Key::Metadata,
                    "episodes" => Key::Episodes,
                    _ => Key::Other,
                })
            }
        }
        d.deserialize_identifier(KeyVisitor)
    }
}

/// Fields of one episode seen so far.
#[derive(Debug, Default)]
pub(crate) struct Episode {
    obs_rows: Option<usize>,
    act_rows: Option<usize>,
    rewards: Option<usize>,
    terminated: Option<bool>,
    truncated: Option<bool>,
    seed: Option<Option<i64>>,
    index: bool,
}

/// Which matrix column a row goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Matrix {
    Observations,
    Actions,
}

impl Matrix {
    fn field(self) -> &'static str {
        match self {
            Matrix::Observations => "observations",
            Matrix::Actions => "actions",
        }
    }
}

/// Reads the value of episode key `key` from `map` into `b` and `ep`.
pub(crate) fn episode_entry<'de, A: MapAccess<'de>>(
    b: &mut Builder,
    ep: &mut Episode,
    key: Key,
    map: &mut A,
) -> Result<(), A::Error> {
    let field = match key {
        Key::Observations => "observations",
        Key::Actions => "actions",
        Key::Rewards => "rewards",
        Key::Terminated => "terminated",
        Key::Truncated => "truncated",
        Key::Seed => "seed",
        Key::Episode => "episode",
        Key::Metadata | Key::Episodes | Key::Other => {
            map.next_value::<IgnoredAny>()?;
            return Ok(());
        }
    };
    let seen = match key {
        Key::Observations => ep.obs_rows.is_some(),
        Key::Actions => ep.act_rows.is_some(),
        Key::Rewards => ep.rewards.is_some(),
        Key::Terminated => ep.terminated.is_some(),
        Key::Truncated => ep.truncated.is_some(),
        Key::Seed => ep.seed.is_some(),
        _ => ep.index,
    };
    if seen {
        let at = b.cur.at;
        return Err(b.fail(IngestError::DuplicateField { at, field }));
    }
    b.cur.field = Some(field);
    match key {
        Key::Observations => {
            ep.obs_rows = Some(map.next_value_seed(MatrixSeed {
                b,
                which: Matrix::Observations,
            })?)
        }
        Key::Actions => {
            ep.act_rows = Some(map.next_value_seed(MatrixSeed {
                b,
                which: Matrix::Actions,
            })?)
        }
        Key::Rewards => ep.rewards = Some(map.next_value_seed(RewardsSeed { b })?),
        Key::Terminated => ep.terminated = Some(map.next_value::<bool>()?),
        Key::Truncated => ep.truncated = Some(map.next_value::<bool>()?),
        Key::Seed => ep.seed = Some(map.next_value::<super::whole::Seed>()?.0),
        // An index a writer may add, not read: a whole number ≥ 0, also written as a float
        // (`3.0`, from a writer that writes every number so), as counts are elsewhere.
        _ => {
            if let Some(i) = map.next_value::<Option<f64>>()?
                && (i < 0.0 || i.fract() != 0.0)
            {
                return Err(de::Error::custom(format!(
                    "invalid value: {i}, expected a whole number ≥ 0"
                )));
            }
            ep.index = true;
        }
    }
    b.cur.field = None;
    b.cur.at.step = None;
    Ok(())
}

/// Checks a completed episode and appends its offsets, flags and seed.
pub(crate) fn finish_episode(b: &mut Builder, ep: Episode) -> Result<(), IngestError> {
    let at = b.cur.at;
    let missing = |field| IngestError::MissingField { at, field };
    let t = ep.obs_rows.ok_or_else(|| missing("observations"))?;
    if t == 0 {
        return Err(IngestError::EmptyEpisode { at });
    }
    let act = ep.act_rows.ok_or_else(|| missing("actions"))?;
    let rew = ep.rewards.ok_or_else(|| missing("rewards"))?;
    let terminated = ep.terminated.ok_or_else(|| missing("terminated"))?;
    let truncated = ep.truncated.ok_or_else(|| missing("truncated"))?;
    for (field, len) in [("actions", act), ("rewards", rew)] {
        if len != t {
            return Err(IngestError::LengthMismatch {
                at,
                field,
                len,
                expected: t,
            });
        }
    }
    if terminated && truncated {
        return Err(IngestError::BothFlags { at });
    }
    let end = b.offsets.last().copied().unwrap_or(0) + t;
    b.check_counts(end)?;
    b.offsets.push(end);
    b.terminated.push(terminated);
    b.truncated.push(truncated);
    b.seeds.push(ep.seed.flatten());
    b.digest_episode(end - t, end);
    Ok(())
}

/// `[[…], …]` → rows appended to one matrix column; yields the number of rows.
struct MatrixSeed<'b> {
    b: &'b mut Builder,
    which: Matrix,
}

impl<'de> DeserializeSeed<'de> for MatrixSeed<'_> {
    type Value = usize;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<usize, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for MatrixSeed<'_> {
    type Value = usize;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of steps, each an array of numbers")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<usize, A::Error> {
        let mut t = 0;
        loop {
            self.b.cur.at.step = Some(t);
            let row = RowSeed {
                b: &mut *self.b,
                which: self.which,
            };
            match seq.next_element_seed(row)? {
                Some(()) => t += 1,
                None => break,
            }
        }
        self.b.cur.at.step = None;
        Ok(t)
    }
}

/// `[x, …]` → one row appended to a matrix column, checked against its dimension.
struct RowSeed<'b> {
    b: &'b mut Builder,
    which: Matrix,
}

impl<'de> DeserializeSeed<'de> for RowSeed<'_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for RowSeed<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of numbers (one step)")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let b = self.b;
        let (out, dim) = match self.which {
            Matrix::Observations => (&mut b.observations, b.obs_dim),
            Matrix::Actions => (&mut b.actions, b.act_dim),
        };
        if let Some(d) = dim {
            out.reserve(d);
        }
        let start = out.len();
        loop {
            let x = match seq.next_element::<f64>() {
                Ok(Some(x)) => x,
                Ok(None) => break,
                Err(e) => {
                    b.cur.index = Some(out.len() - start);
                    return Err(e);
                }
            };
            let y = x as f32;
            if !y.is_finite() {
                let index = Some(out.len() - start);
                let (at, field) = (b.cur.at, self.which.field());
                let detail = format!("is {x:e}, which overflows f32 (largest ±3.4028235e38)");
                return Err(b.fail(IngestError::NonFinite {
                    at,
                    field,
                    index,
                    detail,
                }));
            }
            if self.which == Matrix::Observations && y.abs() > LARGEST_OBSERVATION {
                let (at, field) = (b.cur.at, self.which.field());
                let index = out.len() - start;
                return Err(b.fail(IngestError::ObservationTooLarge {
                    at,
                    field,
                    index,
                    value: y,
                }));
            }
            out.push(y);
        }
        let got = out.len() - start;
        if let Some(h) = b.hasher.as_mut() {
            match self.which {
                Matrix::Observations => h.observation(&out[start..]),
                Matrix::Actions => h.action(&out[start..]),
            }
        }
        if !b.keep_steps {
            // Checked as it arrived; only its length matters from here on.
            out.truncate(start);
        }
        let at = b.cur.at;
        match (dim, self.which) {
            (Some(expected), _) if expected != got => {
                let field = self.which.field();
                Err(b.fail(IngestError::Dimension {
                    at,
                    field,
                    got,
                    expected,
                }))
            }
            (Some(_), _) => Ok(()),
            (None, Matrix::Observations) if got == 0 => Err(b.fail(IngestError::ZeroObsDim {
                at,
                field: "observations",
            })),
            (None, Matrix::Observations) => {
                b.obs_dim = Some(got);
                Ok(())
            }
            (None, Matrix::Actions) => {
                b.act_dim = Some(got);
                Ok(())
            }
        }
    }
}

/// `[r, …]` → rewards appended to the reward column; yields the count.
struct RewardsSeed<'b> {
    b: &'b mut Builder,
}

impl<'de> DeserializeSeed<'de> for RewardsSeed<'_> {
    type Value = usize;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<usize, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for RewardsSeed<'_> {
    type Value = usize;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of numbers (one reward per step)")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<usize, A::Error> {
        let b = self.b;
        let start = b.rewards.len();
        loop {
            let t = b.rewards.len() - start;
            let x = match seq.next_element::<f64>() {
                Ok(Some(x)) => x,
                Ok(None) => break,
                Err(e) => {
                    b.cur.at.step = Some(t);
                    return Err(e);
                }
            };
            if !x.is_finite() {
                let at = b.cur.at.with_step(t);
                return Err(b.fail(IngestError::NonFinite {
                    at,
                    field: "rewards",
                    index: None,
                    detail: format!("is {x}"),
                }));
            }
            b.rewards.push(x);
        }
        Ok(b.rewards.len() - start)
    }
}

/// One episode object (a JSONL line after the first, or an element of `episodes`).
pub(crate) struct EpisodeSeed<'b> {
    pub b: &'b mut Builder,
    /// JSONL: a `metadata` key here is [`IngestError::MetadataNotFirst`].
    pub jsonl: bool,
}

impl<'de> DeserializeSeed<'de> for EpisodeSeed<'_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for EpisodeSeed<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an episode object {\"observations\": …, \"actions\": …, \"rewards\": …, \"terminated\": …, \"truncated\": …}")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let b = self.b;
        let mut ep = Episode::default();
        while let Some(key) = map.next_key::<Key>()? {
            if key == Key::Metadata && self.jsonl {
                let line = b.cur.at.line.unwrap_or(0);
                return Err(b.fail(IngestError::MetadataNotFirst { line }));
            }
            episode_entry(b, &mut ep, key, &mut map)?;
        }
        finish_episode(b, ep).map_err(|err| b.fail(err))
    }
}

/// The `episodes` array of a JSON document.
struct EpisodesSeed<'b> {
    b: &'b mut Builder,
}

impl<'de> DeserializeSeed<'de> for EpisodesSeed<'_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for EpisodesSeed<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of episode objects")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let b = self.b;
        loop {
            b.cur = Cursor {
                at: Location {
                    episode: Some(b.episodes()),
                    line: None,
                    step: None,
                },
                ..Cursor::default()
            };
            let ep = EpisodeSeed {
                b: &mut *b,
                jsonl: false,
            };
            if seq.next_element_seed(ep)?.is_none() {
                break;
            }
        }
        Ok(())
    }
}

/// What the first object of an upload turned out to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum First {
    /// `{"metadata": …, "episodes": […]}`: a JSON document, fully read.
    Document,
    /// `{"metadata": …}` alone: the JSONL metadata line.
    Metadata,
    /// An episode object: JSONL episode 0, already appended.
    Episode,
}

/// The first object of an upload: a JSON document, a JSONL metadata line, or JSONL episode 0.
pub(crate) struct FirstSeed<'b> {
    pub b: &'b mut Builder,
    /// The object spans several lines, so it must be a JSON document.
    pub whole_document: bool,
}

impl<'de> DeserializeSeed<'de> for FirstSeed<'_> {
    type Value = First;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<First, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for FirstSeed<'_> {
    type Value = First;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(
            "a JSON object: {\"metadata\": …, \"episodes\": […]}, or JSONL with one episode object per line",
        )
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<First, A::Error> {
        let b = self.b;
        let mut ep = Episode::default();
        let (mut saw_metadata, mut saw_episodes, mut saw_fields) = (false, false, false);
        let top = b.cur;
        while let Some(key) = map.next_key::<Key>()? {
            match key {
                Key::Metadata => {
                    if saw_metadata {
                        let at = top.at;
                        return Err(b.fail(IngestError::DuplicateField {
                            at,
                            field: "metadata",
                        }));
                    }
                    if saw_fields {
                        return Err(b.fail(mixed_metadata(top.at)));
                    }
                    saw_metadata = true;
                    b.cur.field = Some("metadata");
                    let seed = UniqueKeys::at("metadata").within(MAX_METADATA_VALUES);
                    let v = match map.next_value_seed(seed) {
                        Ok(v) => v.0,
                        Err(e) => {
                            // Not a wrong type: a key given twice, named by its path, or
                            // more values than metadata may hold.
                            let Some(message) = crate::strict_json::refusal(&e) else {
                                return Err(e);
                            };
                            return Err(b.fail(IngestError::Structure {
                                at: top.at,
                                message,
                            }));
                        }
                    };
                    b.metadata = Some(
                        serde_json::from_value::<Map<String, Value>>(v)
                            .map_err(de::Error::custom)?,
                    );
                    b.cur = top;
                }
                Key::Episodes => {
                    if saw_episodes {
                        let at = top.at;
                        return Err(b.fail(IngestError::DuplicateField {
                            at,
                            field: "episodes",
                        }));
                    }
                    if saw_fields {
                        return Err(b.fail(mixed_episodes(top.at)));
                    }
                    saw_episodes = true;
                    b.cur.field = Some("episodes");
                    map.next_value_seed(EpisodesSeed { b: &mut *b })?;
                    b.cur = top;
                }
                Key::Other => {
                    map.next_value::<IgnoredAny>()?;
                }
                _ => {
                    if saw_episodes {
                        return Err(b.fail(mixed_episodes(top.at)));
                    }
                    if saw_metadata {
                        return Err(b.fail(mixed_metadata(top.at)));
                    }
                    if !saw_fields {
                        saw_fields = true;
                        b.cur.at.episode = Some(0);
                    }
                    episode_entry(b, &mut ep, key, &mut map)?;
                }
            }
        }
        if self.whole_document && !saw_episodes {
            return Err(b.fail(IngestError::Structure {
                at: top.at,
                message: "the first object spans several lines but has no `episodes` key: a JSON \
                          document is {\"metadata\": {…}, \"episodes\": [{…}, …]} and JSONL has \
                          exactly one object per line"
                    .to_string(),
            }));
        }
        if saw_episodes {
            Ok(First::Document)
        } else if saw_metadata {
            Ok(First::Metadata)
        } else {
            // An episode line (an empty `{}` fails here on its missing fields).
            b.cur.at.episode = Some(0);
            finish_episode(b, ep).map_err(|err| b.fail(err))?;
            Ok(First::Episode)
        }
    }
}

fn mixed_metadata(at: Location) -> IngestError {
    IngestError::Structure {
        at,
        message:
            "the object mixes `metadata` with episode fields; put {\"metadata\": {…}} alone on \
                  the first line of a JSONL upload"
                .to_string(),
    }
}

fn mixed_episodes(at: Location) -> IngestError {
    IngestError::Structure {
        at,
        message: "the object mixes `episodes` with episode fields; a JSON document is \
                  {\"metadata\": {…}, \"episodes\": [{…}, …]}"
            .to_string(),
    }
}
