//! The certificate's configuration: presets, every default written out, `--set key=value`
//! dot paths and JSON config files, each bad key or value an error that names it.
//!
//! - `mod.rs`: the [`Config`] sections and each preset's defaults;
//! - [`choices`]: the settings with a closed set of values (enums, named as configs spell them);
//! - `keys.rs`: the sources (file, metadata, `--set`) and [`resolve`];
//! - `validate.rs`: the range checks of a resolved config;
//! - `schedule.rs`: the named portion schedules ([`schedule_fractions`]).

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub mod choices;
mod keys;
mod schedule;
mod validate;

pub use choices::{
    Backend, EpisodeOrder, FailureEvent, LossKind, MeanInit, Method, Preset, RepeatedEpisodes,
    SampleUnit, Schedule, Standardize,
};
pub use keys::{
    ConfigSources, check_file, check_set_keys, check_setting, resolve, sets_explicitly,
    setting_pair,
};
pub use schedule::schedule_fractions;
pub(super) use validate::bad;

use schedule::PAPER_T6;

/// A configuration error: always names the key (dot path) and what was wrong.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    /// The key is not a configuration setting.
    #[error("unknown config key `{key}`{} (known keys: {known})", did_you_mean(.suggestion))]
    UnknownKey {
        /// The dot path given.
        key: String,
        /// The known dot path closest to it, if one is close.
        suggestion: Option<String>,
        /// Every known dot path, comma separated.
        known: String,
    },
    /// The value cannot be used for this key.
    #[error("bad value for config key `{key}`: {reason}")]
    BadValue {
        /// The dot path.
        key: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A config file that holds something other than a JSON object.
    #[error(
        "the config file must hold a JSON object of settings, e.g. {{\"loss\": {{\"clip\": 500000}}}}, not {0}"
    )]
    NotAnObject(&'static str),
    /// Two settings of one source that contradict each other (`portions=0.5,1` with
    /// `portion_schedule=geometric`): neither is dropped in silence.
    #[error("`{key}` contradicts `{other}` in {source_name}: {reason}; give one of them")]
    Contradiction {
        /// The setting named first.
        key: String,
        /// The setting it contradicts.
        other: String,
        /// Where both were given (`the config file`, `the --set arguments`).
        source_name: &'static str,
        /// How they disagree.
        reason: String,
    },
    /// A `--set` argument without `=`.
    #[error("`--set {0}`: expected key=value")]
    Syntax(String),
    /// A required setting has no value.
    #[error("config key `{key}` is required: {why}")]
    Missing {
        /// The dot path.
        key: String,
        /// Why it is needed and how to give it.
        why: String,
    },
}

type Result<T> = std::result::Result<T, ConfigError>;

/// "; did you mean `k`?" for a suggested key or value `k`, else nothing.
fn did_you_mean(suggestion: &Option<String>) -> String {
    suggestion
        .as_ref()
        .map_or_else(String::new, |k| format!("; did you mean `{k}`?"))
}

/// The candidate a mistyped `word` most likely meant: one equal to it up to case and `_`
/// for `-` (`NR_I` → `nr-i`), else the most similar by Jaro–Winkler similarity (on lower
/// case) when that is at least [`SUGGEST_SIMILARITY`]; `None` when none is close.
pub(crate) fn closest(word: &str, candidates: &[String]) -> Option<String> {
    let normal = |w: &str| w.to_lowercase().replace('_', "-");
    let word = normal(word);
    if let Some(c) = candidates.iter().find(|c| normal(c) == word) {
        return Some(c.clone());
    }
    candidates
        .iter()
        .map(|c| (strsim::jaro_winkler(&word, &normal(c)), c))
        .filter(|(similarity, _)| *similarity >= SUGGEST_SIMILARITY)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| c.clone())
}

/// The Jaro–Winkler similarity from which a mistyped key or value is offered a known one.
const SUGGEST_SIMILARITY: f64 = 0.85;

/// The bounded loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// `clipped_squared`: ℓ = min((f(x) − G)², C)/C.
    pub kind: LossKind,
    /// C, declared (never derived from the bounded data); required for a value-risk bound.
    pub clip: Option<f64>,
}

/// The Bayesian value network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Hidden layer widths (ReLU).
    pub hidden: Vec<usize>,
    /// Initialization of the prior's means: `kaiming_uniform` (PyTorch default) or `zero`.
    pub mean_init: MeanInit,
    /// Initial log σ² of every parameter of π_0 and of the first posterior.
    pub init_log_var: f64,
    /// Input/target standardization: `none`, or `first_portion`: the statistics of the prior
    /// block (the portions before `bound_start`; the first half for NR-I), which no bound of
    /// that chain uses (needs `bound_start` ≥ 2 for the recursive chain; NR-NI never
    /// standardizes from data).
    pub standardize: Standardize,
}

/// Stage training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Adam learning rate.
    pub lr: f64,
    /// Minibatch size.
    pub batch_size: usize,
    /// Epochs per stage (maximum, with early stopping).
    pub epochs: usize,
    /// Most minibatch steps of one stage or prior fit (null: no limit). A fit on n training
    /// points runs at most min(epochs, max(1, ⌈max_steps / ⌈n / batch_size⌉⌉)) epochs: its
    /// cost stops growing with n once an epoch is long, and the limit reads n only.
    pub max_steps: Option<usize>,
    /// Global gradient-norm clip (null: none).
    pub grad_clip: Option<f64>,
    /// One Adam state carried across stages (paper) instead of a fresh one per stage.
    pub shared_optimizer: bool,
    /// Early stopping on the last `holdout_fraction` of each stage's own episodes.
    pub early_stopping: bool,
    /// Epochs without improvement before stopping (prior-building fits).
    pub patience: usize,
    /// Epochs without improvement before stopping a stating stage (its own bound on its
    /// holdout; these stages rarely move from their prior, so they stop early).
    pub statement_patience: usize,
    /// Fraction of a stage's episodes held out for early stopping.
    pub holdout_fraction: f64,
    /// Prior-building stages (before `bound_start`): epochs of plain loss training.
    pub prior_epochs: usize,
    /// Learning rate of the prior-building stages.
    pub prior_lr: f64,
    /// log σ² at which prior-building stages fit their means (variances frozen).
    pub prior_log_var: f64,
}

/// The candidates of `method = select` and their shares w_k of δ, with Σ_k w_k ≤ 1. Candidate
/// k is stated at δ_k = w_k·δ; the stochastic candidates (NR-I, R-I) share δ_mc in proportion
/// to their weights. A weight of 0 drops the candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelectionConfig {
    /// The deterministic network (the means of the prior fitted on episodes 0..⌈split·E⌉),
    /// bounded by the kl-Chernoff test-set bound kl⁻¹⁺(L̂, ln(1/δ_k)/n) on the rest.
    pub holdout: f64,
    /// NR-I: posterior trained on the rest against that prior, PAC-Bayes-kl on the rest.
    pub nr_i: f64,
    /// The best constant on the same prior block, test-set bound on the rest.
    pub constant: f64,
    /// R-I: the recursive chain of `portions` from `bound_start`.
    pub recursive: f64,
}

/// What-if planning for the headline (`value_risk.planning`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanningConfig {
    /// Raw target for the headline bound (units of the clipped squared error); null: half of
    /// the headline's raw bound.
    pub target: Option<f64>,
}

/// Policy-level statements (no learning).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// δ of each policy-level statement (each is a separate statement).
    pub delta: f64,
    /// α of the CVaR_α bound on the normalized loss 1 − normalized return.
    pub cvar_alpha: f64,
    /// What counts as a failure: `terminated` or `terminated_or_truncated`.
    pub failure: FailureEvent,
}

/// Every resolved setting of a certificate (what `config` in the certificate records).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Preset the defaults came from.
    pub preset: Preset,
    /// Headline method.
    pub method: Method,
    /// Number of portions T.
    pub stages: usize,
    /// How `portions` was made.
    pub portion_schedule: Schedule,
    /// Cumulative fractions, last = 1.0.
    pub portions: Vec<f64>,
    /// i.i.d. unit of the headline bound.
    pub sample_unit: SampleUnit,
    /// Keep every stride-th step.
    pub stride: usize,
    /// γ of the return-to-go target.
    pub discount: f64,
    /// γ of the excess loss (training and bound alike).
    pub excess_gamma: f64,
    /// Split-kl segments K of the excess loss on [−γ, 1].
    pub excess_segments: usize,
    /// δ of the value-risk statement(s).
    pub delta: f64,
    /// δ of the Monte-Carlo correction(s).
    pub delta_mc: f64,
    /// The bounded loss.
    pub loss: LossConfig,
    /// Declared range [R_min, R_max] of episode returns (config or upload metadata).
    pub return_range: Option<[f64; 2]>,
    /// Add the normalized time remaining (L_max − t)/L_max as an input.
    pub time_feature: bool,
    /// Episode time limit L_max (config or metadata `max_episode_steps`).
    pub time_limit: Option<usize>,
    /// Posterior draws per unit in the bound pass.
    pub mc_draws: usize,
    /// First stage that makes a statement.
    pub bound_start: usize,
    /// burn backend: `flex` or `ndarray`.
    pub backend: Backend,
    /// Seed of every random draw.
    pub seed: u64,
    /// Also fit the NR-NI and NR-I baselines (the constant baseline is always reported).
    pub baselines: bool,
    /// What an episode that repeats another step for step is taken for: a copy, refused
    /// (`refuse`, the default), or a declared chance repeat of independent draws
    /// (`independent`, which the certificate then assumes).
    #[serde(default)]
    pub repeated_episodes: RepeatedEpisodes,
    /// The order in which the bounds read the episodes: one drawn from their contents under
    /// `order_key` (`shuffled`, the default: no order of the file changes a bound), or the file's
    /// (`given`, the paper's, which the certificate then assumes). See `certify::order`.
    #[serde(default)]
    pub episode_order: EpisodeOrder,
    /// The key K the `shuffled` order is drawn under, 64 hex digits (see `certify::order`).
    /// null: K is derived from the episodes (under the service, with a secret of its own);
    /// the certificate records the K used. Given, it reproduces a recorded certificate's
    /// order; the service refuses it (a submitter's key would choose the order).
    #[serde(default)]
    pub order_key: Option<String>,
    /// Fraction of the validation episodes, from the start, that build the prior of NR-I,
    /// the fixed (holdout) network and the constant; the rest is their bound sample. null
    /// resolves from the episode count and the unit (see `value_risk::auto_split`); the
    /// certificate records the value used.
    pub split: Option<f64>,
    /// Candidates of `method = select` and their shares of δ.
    pub selection: SelectionConfig,
    /// What-if planning for the headline.
    pub planning: PlanningConfig,
    /// The network.
    pub model: ModelConfig,
    /// Stage training.
    pub train: TrainConfig,
    /// Policy-level statements.
    pub policy: PolicyConfig,
}

impl Config {
    /// The defaults of a preset, before any metadata-dependent resolution.
    pub fn preset(preset: Preset) -> Config {
        let paper = preset == Preset::Paper;
        Config {
            preset,
            method: if paper {
                Method::Recursive
            } else {
                Method::Select
            },
            stages: 6,
            portion_schedule: Schedule::Paper,
            portions: PAPER_T6.to_vec(),
            sample_unit: SampleUnit::Episode,
            stride: 5,
            discount: 0.99,
            excess_gamma: 0.5,
            excess_segments: 2,
            delta: 0.025,
            delta_mc: 0.01,
            loss: LossConfig {
                kind: LossKind::ClippedSquared,
                clip: None,
            },
            return_range: None,
            time_feature: false,
            time_limit: None,
            mc_draws: if paper { 1 } else { 10 },
            bound_start: if paper { 1 } else { 5 },
            backend: Backend::Flex,
            seed: 0,
            baselines: true,
            repeated_episodes: RepeatedEpisodes::Refuse,
            episode_order: if paper {
                EpisodeOrder::Given
            } else {
                EpisodeOrder::Shuffled
            },
            order_key: None,
            split: None,
            // The holdout network is the expected winner wherever the floor ln(1/δ)/n matters
            // (episode units, few episodes); the others insure against it failing to learn.
            selection: SelectionConfig {
                holdout: 0.85,
                nr_i: 0.05,
                constant: 0.05,
                recursive: 0.05,
            },
            planning: PlanningConfig { target: None },
            model: ModelConfig {
                hidden: vec![256, 256],
                mean_init: MeanInit::KaimingUniform,
                init_log_var: if paper { -4.6 } else { -9.0 },
                standardize: if paper {
                    Standardize::None
                } else {
                    Standardize::FirstPortion
                },
            },
            train: TrainConfig {
                lr: if paper { 0.02 } else { 1e-3 },
                batch_size: if paper { 32 } else { 256 },
                epochs: if paper { 1 } else { 50 },
                max_steps: if paper { None } else { Some(4000) },
                grad_clip: Some(1.0),
                shared_optimizer: paper,
                early_stopping: !paper,
                patience: 5,
                statement_patience: 2,
                holdout_fraction: 0.2,
                prior_epochs: if paper { 1 } else { 60 },
                prior_lr: if paper { 0.02 } else { 1e-3 },
                prior_log_var: if paper { -4.6 } else { -9.0 },
            },
            policy: PolicyConfig {
                delta: 0.025,
                cvar_alpha: 0.1,
                failure: FailureEvent::Terminated,
            },
        }
    }
}
