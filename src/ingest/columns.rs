//! The column builder shared by every input format (JSON, JSONL, MCAP): the `RolloutSet`
//! under construction, column by column, with the episode and step limits and the cursor
//! that says what the next error should name.

use serde_json::{Map, Value};

use super::error::{IngestError, Location};
use super::limits::{IngestLimits, Limit};
use crate::rollout::EpisodeHasher;

/// Where the parser is: what the next error should name.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Cursor {
    /// Episode, JSONL line and step.
    pub at: Location,
    /// The field whose value is being read.
    pub field: Option<&'static str>,
    /// Index of the value inside the current row, set only when a number fails to parse.
    pub index: Option<usize>,
}

/// Column buffers of the `RolloutSet` under construction, plus the parse cursor.
#[derive(Debug, Default)]
pub(crate) struct Builder {
    pub obs_dim: Option<usize>,
    pub act_dim: Option<usize>,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f64>,
    /// Offsets of completed episodes (starts as `[0]`).
    pub offsets: Vec<usize>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub seeds: Vec<Option<i64>>,
    pub metadata: Option<Map<String, Value>>,
    pub cur: Cursor,
    /// A validation error raised inside a visitor.
    pub pending: Option<IngestError>,
    /// Episode and step limits (the byte limits are the reader's).
    pub limits: IngestLimits,
    /// Keep the observation and action columns (false: check every row, keep none; the
    /// set then has `obs_dim`/`act_dim` but empty `observations`/`actions`).
    pub keep_steps: bool,
    /// Remarks on what was read but not used (become `input.notes`).
    pub notes: Vec<String>,
    /// Without the step columns: the open episode's rows, hashed as they arrive …
    pub hasher: Option<EpisodeHasher>,
    /// … and each completed episode's content digest (`RolloutSet::episode_digests`).
    pub digests: Vec<[u8; 32]>,
}

impl Builder {
    pub fn new() -> Self {
        Builder::with(IngestLimits::default(), true)
    }

    /// An empty builder under `limits`, keeping the step columns or not.
    pub fn with(limits: IngestLimits, keep_steps: bool) -> Self {
        Builder {
            offsets: vec![0],
            limits,
            keep_steps,
            hasher: (!keep_steps).then(EpisodeHasher::default),
            ..Builder::default()
        }
    }

    /// Without the step columns: records the content digest of the episode just completed,
    /// steps `start..end` (its rows were hashed as they arrived).
    pub fn digest_episode(&mut self, start: usize, end: usize) {
        if let Some(h) = self.hasher.as_mut() {
            let e = self.terminated.len() - 1;
            let digest = h.finish(
                &self.rewards[start..end],
                self.terminated[e],
                self.truncated[e],
            );
            self.digests.push(digest);
        }
    }

    /// Checks that one more episode, ending at step `end` (exclusive, counted over the
    /// whole upload), stays within the limits.
    pub fn check_counts(&self, end: usize) -> Result<(), IngestError> {
        let line = self.cur.at.line;
        if self.episodes() as u64 >= self.limits.max_episodes {
            return Err(IngestError::LimitExceeded {
                limit: Limit::Episodes,
                value: self.limits.max_episodes,
                line,
            });
        }
        if end as u64 > self.limits.max_steps {
            return Err(IngestError::LimitExceeded {
                limit: Limit::Steps,
                value: self.limits.max_steps,
                line,
            });
        }
        Ok(())
    }

    /// Number of completed episodes.
    pub fn episodes(&self) -> usize {
        self.offsets.len() - 1
    }
}
