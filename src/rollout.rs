//! The `RolloutSet`: one policy's episodes in collection order, stored column-wise.

use serde::Serialize;
use serde_json::{Map, Value};
use sha2::{Digest, Sha256};

/// Container format of an upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// One JSON document `{metadata, episodes: [...]}`.
    Json,
    /// One episode object per line, optional leading `{"metadata": {...}}` line.
    Jsonl,
    /// MCAP log (topic `/rollout/step`).
    Mcap,
}

/// Compression of an upload, detected from its magic bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// Plain bytes.
    None,
    /// gzip (RFC 1952), possibly multi-member.
    Gzip,
    /// zstd chunks (MCAP).
    Zstd,
    /// lz4 chunks (MCAP).
    Lz4,
    /// More than one chunk compression in one MCAP file.
    Mixed,
}

/// Where a `RolloutSet` came from: what the certificate's `input` records.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Source {
    /// SHA-256 of the uploaded bytes (as uploaded, before decompression), lowercase hex.
    pub sha256: String,
    /// Container format.
    pub format: Format,
    /// Compression detected from the magic bytes.
    pub compression: Compression,
    /// Size of the uploaded bytes.
    pub bytes: u64,
}

/// Episodes of one policy, in collection order, column-wise.
///
/// Step `i` of the whole set has observation `observations[i*obs_dim..(i+1)*obs_dim]`,
/// action `actions[i*act_dim..(i+1)*act_dim]` and reward `rewards[i]`. Episode `e` owns
/// steps `episode_offsets[e]..episode_offsets[e+1]`; `episode_offsets[0] == 0` and the last
/// offset equals the number of steps. Every episode holds at least one step, every value is
/// finite, and `terminated[e] && truncated[e]` never holds (ingest checks all of it).
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutSet {
    /// Observation dimension (same for every step).
    pub obs_dim: usize,
    /// Action dimension (same for every step; may be 0).
    pub act_dim: usize,
    /// Row-major `steps × obs_dim` observations s_t.
    pub observations: Vec<f32>,
    /// Row-major `steps × act_dim` actions a_t.
    pub actions: Vec<f32>,
    /// Rewards r_t as f64 (parsed exactly, so return targets are reproducible bit for bit).
    pub rewards: Vec<f64>,
    /// `episodes + 1` offsets into the step columns.
    pub episode_offsets: Vec<usize>,
    /// Whether episode `e` ended in a terminal state.
    pub terminated: Vec<bool>,
    /// Whether episode `e` ended by a time limit.
    pub truncated: Vec<bool>,
    /// Optional per-episode environment seeds.
    pub seeds: Vec<Option<i64>>,
    /// Run metadata from the upload (env_id, policy_id, return_range, max_episode_steps, ...).
    pub metadata: Map<String, Value>,
    /// Remarks of the reader on what the upload held but the set does not use (e.g. MCAP
    /// episode summaries in another shape); the certificate's `input.notes`.
    pub notes: Vec<String>,
    /// Provenance of the bytes.
    pub source: Source,
    /// Each episode's content digest ([`EpisodeHasher`]), computed while an upload is
    /// checked without keeping its step columns (`ingest::check_path`); empty when the
    /// columns are kept, which [`RolloutSet::episode_digest`] then reads.
    pub episode_digests: Vec<[u8; 32]>,
}

impl RolloutSet {
    /// Number of episodes.
    pub fn episodes(&self) -> usize {
        self.episode_offsets.len().saturating_sub(1)
    }

    /// Total number of steps over all episodes.
    pub fn steps(&self) -> usize {
        self.rewards.len()
    }

    /// Step range `[from, to)` of episode `e`.
    pub fn episode_range(&self, e: usize) -> std::ops::Range<usize> {
        self.episode_offsets[e]..self.episode_offsets[e + 1]
    }

    /// Length of episode `e` in steps.
    pub fn episode_len(&self, e: usize) -> usize {
        self.episode_offsets[e + 1] - self.episode_offsets[e]
    }

    /// A copy of everything but the step columns: `observations` and `actions` are empty and
    /// each episode's digest is kept instead, as in a set that `ingest::check_path`
    /// validated. It is what a run still needs of its validation set once the network's
    /// inputs are built, at 8 bytes per step (the rewards) instead of 4·(obs_dim + act_dim) + 8.
    pub fn without_step_columns(&self) -> RolloutSet {
        let digests: Vec<_> = (0..self.episodes())
            .map(|e| self.episode_digest(e))
            .collect();
        self.without_step_columns_digested(&digests)
    }

    /// [`RolloutSet::without_step_columns`] with the episodes' digests already taken
    /// (`digests[e]` = [`RolloutSet::episode_digest`]`(e)`), so the columns are not read again.
    pub fn without_step_columns_digested(&self, digests: &[Option<[u8; 32]>]) -> RolloutSet {
        RolloutSet {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            observations: Vec::new(),
            actions: Vec::new(),
            rewards: self.rewards.clone(),
            episode_offsets: self.episode_offsets.clone(),
            terminated: self.terminated.clone(),
            truncated: self.truncated.clone(),
            seeds: self.seeds.clone(),
            metadata: self.metadata.clone(),
            notes: self.notes.clone(),
            source: self.source.clone(),
            episode_digests: digests.iter().flatten().copied().collect(),
        }
    }

    /// Episode `e`'s content digest ([`EpisodeHasher`]): from its step columns when the set
    /// has them, else the one computed while it was checked; `None` when neither is there.
    pub fn episode_digest(&self, e: usize) -> Option<[u8; 32]> {
        let r = self.episode_range(e);
        let has_columns = self.observations.len() == self.steps() * self.obs_dim
            && self.actions.len() == self.steps() * self.act_dim;
        if !has_columns {
            return self.episode_digests.get(e).copied();
        }
        let mut h = EpisodeHasher::default();
        for i in r.clone() {
            h.observation(&self.observations[i * self.obs_dim..(i + 1) * self.obs_dim]);
            h.action(&self.actions[i * self.act_dim..(i + 1) * self.act_dim]);
        }
        Some(h.finish(&self.rewards[r], self.terminated[e], self.truncated[e]))
    }

    /// Observation of global step `i`.
    pub fn observation(&self, i: usize) -> &[f32] {
        &self.observations[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    /// Undiscounted return Σ_t r_t of every episode.
    pub fn episode_returns(&self) -> Vec<f64> {
        (0..self.episodes())
            .map(|e| exact_sum(&self.rewards[self.episode_range(e)]))
            .collect()
    }

    /// Discounted return-to-go G_t = Σ_{k≥t} γ^{k−t} r_k of every step, computed backwards
    /// inside each episode in f64 (no bootstrap at truncation).
    pub fn returns_to_go(&self, discount: f64) -> Vec<f64> {
        let mut out = vec![0.0; self.steps()];
        for e in 0..self.episodes() {
            let mut g = 0.0;
            for i in self.episode_range(e).rev() {
                g = self.rewards[i] + discount * g;
                out[i] = g;
            }
        }
        out
    }
}

/// Σ x of doubles, correctly rounded: Shewchuk's exact partial sums (as Python's
/// `math.fsum`), where a plain sum can lose a term entirely (1e20 + 1e4 − 1e20 sums to 0)
/// and even a compensated one can under heavy cancellation (2¹²⁰ + 2⁶⁰ − 2¹²⁰ + 0.5 + …,
/// re-probe). The partials x₁, …, x_k never overlap and sum exactly to the terms so far;
/// they are few (at most about 40 for doubles, typically one or two).
pub fn exact_sum(xs: &[f64]) -> f64 {
    let mut partials: Vec<f64> = Vec::new();
    for &term in xs {
        let mut x = term;
        let mut kept = 0;
        for j in 0..partials.len() {
            let mut y = partials[j];
            if x.abs() < y.abs() {
                std::mem::swap(&mut x, &mut y);
            }
            let hi = x + y;
            let lo = y - (hi - x);
            if lo != 0.0 {
                partials[kept] = lo;
                kept += 1;
            }
            x = hi;
        }
        partials.truncate(kept);
        partials.push(x);
    }
    round_partials(&partials)
}

/// The sum of non-overlapping `partials` (increasing in magnitude), rounded once to nearest
/// (ties to even), as `math.fsum` ends.
fn round_partials(partials: &[f64]) -> f64 {
    let Some((&top, rest)) = partials.split_last() else {
        return 0.0;
    };
    let (mut hi, mut lo) = (top, 0.0);
    let mut n = rest.len();
    while n > 0 {
        let x = hi;
        n -= 1;
        let y = rest[n];
        hi = x + y;
        lo = y - (hi - x);
        if lo != 0.0 {
            break;
        }
    }
    // Half-way between two doubles: the partials below decide which way.
    if n > 0 && ((lo < 0.0 && rest[n - 1] < 0.0) || (lo > 0.0 && rest[n - 1] > 0.0)) {
        let y = lo * 2.0;
        let x = hi + y;
        if y == x - hi {
            hi = x;
        }
    }
    hi
}

/// The largest observation magnitude riskcert takes: the value network squares its inputs
/// (the local reparameterization's variance h²·σ², in f32), and (1.8 × 10¹⁹)² is about the
/// largest f32 (3.4 × 10³⁸). A larger observation, though finite in f32, overflows there, and
/// the fit diverges (or a test risk is NaN) far from the value that caused it.
pub const LARGEST_OBSERVATION: f32 = 1.8e19;

/// Why an observation beyond [`LARGEST_OBSERVATION`] is refused, and what to do: the end of
/// every such refusal (ingest's, and certify's for a set built in memory).
pub const OBSERVATION_TOO_LARGE: &str = "beyond ±1.8e19: the value network squares its inputs in f32 (largest 3.4e38), where this overflows; rescale the observations (or check the recorder)";

/// The content digest of one episode, fed step by step as an upload streams (observation and
/// action rows in step order, in any interleaving of the two):
/// SHA-256(T ‖ SHA-256(observation bits) ‖ SHA-256(action bits) ‖ reward bits ‖ flags), with
/// T the step count as u64 and every value's IEEE bits little-endian, with −0.0 taken as 0.0
/// (x + 0.0 in IEEE arithmetic): the fit and the bounds cannot tell the two zeros apart, so
/// an episode that differs from another only in the sign of a zero (one recorder writes
/// `-0.0` where another writes `0.0`) is the same episode to every statement. Two episodes
/// have the same digest exactly when they are the same step for step, zeros of either sign
/// equal (up to SHA-256 collisions).
#[derive(Debug, Clone, Default)]
pub struct EpisodeHasher {
    observations: Sha256,
    actions: Sha256,
    bytes: Vec<u8>,
}

impl EpisodeHasher {
    /// The next step's observation row.
    pub fn observation(&mut self, row: &[f32]) {
        Self::feed(&mut self.observations, &mut self.bytes, row);
    }

    /// The next step's action row.
    pub fn action(&mut self, row: &[f32]) {
        Self::feed(&mut self.actions, &mut self.bytes, row);
    }

    fn feed(h: &mut Sha256, bytes: &mut Vec<u8>, row: &[f32]) {
        bytes.clear();
        bytes.extend(row.iter().flat_map(|x| (x + 0.0).to_bits().to_le_bytes()));
        h.update(&bytes[..]);
    }

    /// The digest of the episode fed so far, with its rewards and end flags; the hasher is
    /// left empty for the next episode.
    pub fn finish(&mut self, rewards: &[f64], terminated: bool, truncated: bool) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update((rewards.len() as u64).to_le_bytes());
        h.update(std::mem::take(&mut self.observations).finalize());
        h.update(std::mem::take(&mut self.actions).finalize());
        for r in rewards {
            h.update((r + 0.0).to_bits().to_le_bytes());
        }
        h.update([u8::from(terminated), u8::from(truncated)]);
        h.finalize().into()
    }
}
