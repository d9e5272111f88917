//! The certificate's configuration: presets, every default written out, `--set key=value`
//! dot paths and JSON config files, each bad key or value an error that names it.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use thiserror::Error;

/// A configuration error: always names the key (dot path) and what was wrong.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    /// The key is not a configuration setting.
    #[error("unknown config key `{key}` (known keys: {known})")]
    UnknownKey {
        /// The dot path given.
        key: String,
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

/// Named hyper-parameter sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Tight, valid certificates (the default): prior built on the first portion, bounds
    /// from `bound_start`, stages trained to convergence against their own bound.
    Tight,
    /// The official hyper-parameters of Tasdighi et al. with valid accounting.
    Paper,
}

/// Which posterior the headline bound is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Method {
    /// Recursive PAC-Bayes with informed priors (R-I).
    #[serde(rename = "recursive")]
    Recursive,
    /// Non-recursive, non-informed prior (one posterior against π_0 on all data).
    #[serde(rename = "nr-ni")]
    NrNi,
    /// Non-recursive, informed prior (prior on the first half, bound on the second).
    #[serde(rename = "nr-i")]
    NrI,
    /// NR-I, R-I and the constant baseline each at δ/3, δ_mc/3; the smallest is reported.
    #[serde(rename = "best")]
    Best,
    /// The default of `preset=tight`: every candidate of `selection` (the fixed network of the
    /// prior block, NR-I, the constant, R-I) stated at its declared share of δ (and of δ_mc);
    /// the smallest is the headline. Valid by the union bound: the shares are fixed before any
    /// bound data is seen and sum to at most δ and δ_mc.
    #[serde(rename = "select")]
    Select,
}

/// The i.i.d. unit the bound rests on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleUnit {
    /// One unit per episode (its loss the mean over its kept steps): valid as stated.
    Episode,
    /// One unit per kept step, as in the paper: assumes i.i.d. transitions.
    Transition,
}

/// How the validation episodes are cut into portions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// Cumulative 0.03, 0.07, 0.13, 0.25, 0.5, 1.0 for T = 6; halves for T = 2.
    Paper,
    /// The last portion 1/2, the one before 1/4, …, the first two share the rest.
    Geometric,
    /// T equal portions.
    Uniform,
    /// The cumulative fractions given in `portions`.
    Explicit,
}

/// The bounded loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// `clipped_squared`: ℓ = min((f(x) − G)², C)/C.
    pub kind: String,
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
    pub mean_init: String,
    /// Initial log σ² of every parameter of π_0 and of the first posterior.
    pub init_log_var: f64,
    /// Input/target standardization: `none`, or `first_portion`: the statistics of the prior
    /// block (the portions before `bound_start`; the first half for NR-I), which no bound of
    /// that chain uses (needs `bound_start` ≥ 2 for the recursive chain; NR-NI never
    /// standardizes from data).
    pub standardize: String,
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
    pub failure: String,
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
    pub backend: String,
    /// Seed of every random draw.
    pub seed: u64,
    /// Also fit the NR-NI and NR-I baselines (the constant baseline is always reported).
    pub baselines: bool,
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

const PAPER_T6: [f64; 6] = [0.03, 0.07, 0.13, 0.25, 0.5, 1.0];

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
                kind: "clipped_squared".into(),
                clip: None,
            },
            return_range: None,
            time_feature: false,
            time_limit: None,
            mc_draws: if paper { 1 } else { 10 },
            bound_start: if paper { 1 } else { 5 },
            backend: "flex".into(),
            seed: 0,
            baselines: true,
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
                mean_init: "kaiming_uniform".into(),
                init_log_var: if paper { -4.6 } else { -9.0 },
                standardize: if paper { "none" } else { "first_portion" }.into(),
            },
            train: TrainConfig {
                lr: if paper { 0.02 } else { 1e-3 },
                batch_size: if paper { 32 } else { 256 },
                epochs: if paper { 1 } else { 50 },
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
                failure: "terminated".into(),
            },
        }
    }
}

/// Where settings come from, lowest precedence first: preset defaults, upload metadata
/// (`return_range`, `max_episode_steps` → `time_limit`, `env_id` → `stride`; a `discount` in
/// the metadata is recorded with it but not applied: set it explicitly), a JSON config file,
/// `--set` pairs.
#[derive(Debug, Clone, Default)]
pub struct ConfigSources {
    /// Contents of a JSON config file (an object with the keys of [`Config`], nested).
    pub file: Option<Value>,
    /// `key=value` pairs in order; later ones win.
    pub sets: Vec<(String, String)>,
}

impl ConfigSources {
    /// Parse `key=value` arguments.
    pub fn with_sets<I: IntoIterator<Item = S>, S: AsRef<str>>(mut self, sets: I) -> Result<Self> {
        for s in sets {
            let s = s.as_ref();
            let (k, v) = s
                .split_once('=')
                .ok_or_else(|| ConfigError::Syntax(s.to_string()))?;
            self.sets.push((k.trim().to_string(), v.trim().to_string()));
        }
        Ok(self)
    }
}

/// Keys whose `--set` value is a comma-separated list of numbers.
const LIST_KEYS: &[&str] = &["portions", "return_range", "model.hidden"];

fn known_keys(tree: &Value, prefix: &str, out: &mut Vec<String>) {
    if let Value::Object(m) = tree {
        for (k, v) in m {
            let path = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            if v.is_object() {
                known_keys(v, &path, out);
            } else {
                out.push(path);
            }
        }
    }
}

fn slot<'a>(tree: &'a mut Value, key: &str) -> Option<&'a mut Value> {
    let mut cur = tree;
    for part in key.split('.') {
        cur = cur.as_object_mut()?.get_mut(part)?;
    }
    (!cur.is_object()).then_some(cur)
}

/// Parse a `--set` value: JSON literals (`true`, `5`, `null`, `[1,2]`, `"x"`), comma lists
/// for list keys, anything else a string.
fn parse_set_value(key: &str, raw: &str) -> Value {
    if LIST_KEYS.contains(&key) && !raw.starts_with('[') && raw.contains(',') {
        let parts: Vec<Value> = raw
            .split(',')
            .map(|p| serde_json::from_str::<Value>(p.trim()).unwrap_or(Value::String(p.into())))
            .collect();
        return Value::Array(parts);
    }
    serde_json::from_str::<Value>(raw).unwrap_or_else(|_| Value::String(raw.to_string()))
}

fn flatten(v: &Value, prefix: &str, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Object(m) if !m.is_empty() || prefix.is_empty() => {
            for (k, x) in m {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(x, &p, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

/// Builder of a resolved [`Config`]: applies sources in order and checks every value.
struct Resolver {
    tree: Value,
    known: Vec<String>,
    /// Keys the user gave explicitly (metadata never overrides those).
    explicit: Vec<String>,
}

impl Resolver {
    fn new(preset: Preset) -> Self {
        let tree = serde_json::to_value(Config::preset(preset)).expect("config serializes");
        let mut known = Vec::new();
        known_keys(&tree, "", &mut known);
        Self {
            tree,
            known,
            explicit: Vec::new(),
        }
    }

    fn apply(&mut self, key: &str, value: Value) -> Result<()> {
        // `portions` takes a schedule name or a list of cumulative fractions.
        let (key, value) = match (key, &value) {
            ("portions", Value::String(s)) => ("portion_schedule", Value::String(s.clone())),
            ("portions", Value::Array(_)) => {
                self.set_raw("portion_schedule", Value::String("explicit".into()))?;
                ("portions", value)
            }
            ("portions", Value::Number(_)) => {
                self.set_raw("portion_schedule", Value::String("explicit".into()))?;
                ("portions", Value::Array(vec![value.clone()]))
            }
            _ => (key, value),
        };
        self.set_raw(key, value)?;
        self.explicit.push(key.to_string());
        Ok(())
    }

    fn set_raw(&mut self, key: &str, value: Value) -> Result<()> {
        let unknown = || ConfigError::UnknownKey {
            key: key.to_string(),
            known: self.known.join(", "),
        };
        if !self.known.iter().any(|k| k == key) {
            return Err(unknown());
        }
        let before = slot(&mut self.tree, key).ok_or_else(unknown)?;
        let old = std::mem::replace(before, value.clone());
        if let Err(e) = serde_json::from_value::<Config>(self.tree.clone()) {
            *slot(&mut self.tree, key).expect("slot exists") = old;
            return Err(ConfigError::BadValue {
                key: key.to_string(),
                reason: format!("{value}: {e}"),
            });
        }
        Ok(())
    }

    fn is_explicit(&self, key: &str) -> bool {
        self.explicit.iter().any(|k| k == key)
    }

    fn config(&self) -> Config {
        serde_json::from_value(self.tree.clone()).expect("checked on every set")
    }
}

fn find_preset(sources: &ConfigSources) -> Result<Preset> {
    let mut preset = Preset::Tight;
    let mut consider = |v: &Value| -> Result<()> {
        preset = serde_json::from_value(v.clone()).map_err(|_| ConfigError::BadValue {
            key: "preset".into(),
            reason: format!("{v}: expected `tight` or `paper`"),
        })?;
        Ok(())
    };
    if let Some(v) = sources.file.as_ref().and_then(|f| f.get("preset")) {
        consider(v)?;
    }
    for (k, v) in &sources.sets {
        if k == "preset" {
            consider(&parse_set_value(k, v))?;
        }
    }
    Ok(preset)
}

/// Resolve every setting: preset defaults, then the upload's metadata, then the config file,
/// then `--set`s, then derived settings (portions from the schedule, time feature, stride),
/// then range checks. The result has every default written out.
pub fn resolve(sources: &ConfigSources, metadata: &Map<String, Value>) -> Result<Config> {
    let preset = find_preset(sources)?;
    let mut r = Resolver::new(preset);
    if let Some(file) = &sources.file {
        if !file.is_object() {
            return Err(ConfigError::BadValue {
                key: "(config file)".into(),
                reason: "the config file must hold a JSON object".into(),
            });
        }
        let mut pairs = Vec::new();
        flatten(file, "", &mut pairs);
        for (k, v) in pairs {
            r.apply(&k, v)?;
        }
    }
    for (k, v) in &sources.sets {
        let value = parse_set_value(k, v);
        r.apply(k, value)?;
    }
    // Declared facts from the upload's metadata fill what the user left unset.
    let meta_keys = [
        ("return_range", "return_range"),
        ("time_limit", "max_episode_steps"),
    ];
    for (key, meta) in meta_keys {
        if !r.is_explicit(key)
            && let Some(v) = metadata.get(meta)
            && !v.is_null()
        {
            r.set_raw(key, v.clone()).map_err(|e| match e {
                ConfigError::BadValue { reason, .. } => ConfigError::BadValue {
                    key: format!("{key} (from the upload's metadata `{meta}`)"),
                    reason,
                },
                other => other,
            })?;
        }
    }
    if !r.is_explicit("stride")
        && let Some(env) = metadata.get("env_id").and_then(Value::as_str)
    {
        // The paper's strides: 5 for Ant and HalfCheetah, 3 otherwise.
        let s = if env.starts_with("Ant") || env.starts_with("HalfCheetah") {
            5
        } else {
            3
        };
        r.set_raw("stride", Value::from(s))?;
    }
    let mut c = r.config();
    if !r.is_explicit("time_feature") && c.preset == Preset::Tight {
        c.time_feature = c.time_limit.is_some();
    }
    if c.portion_schedule == Schedule::Explicit {
        c.stages = c.portions.len();
    } else {
        c.portions = schedule_fractions(c.portion_schedule, c.stages).map_err(|reason| {
            ConfigError::BadValue {
                key: "portions".into(),
                reason,
            }
        })?;
    }
    if c.preset == Preset::Paper && !r.is_explicit("bound_start") {
        c.bound_start = 1;
    }
    if c.preset == Preset::Tight && !r.is_explicit("bound_start") {
        // Prior on the first portions, statements on the last two (the reference design).
        c.bound_start = c.stages.saturating_sub(1).max(2).min(c.stages.max(1));
    }
    validate(&c)?;
    Ok(c)
}

/// Cumulative fractions of a named schedule for T portions.
pub fn schedule_fractions(s: Schedule, t: usize) -> std::result::Result<Vec<f64>, String> {
    if t == 0 {
        return Err("T = 0 portions: `stages` must be ≥ 1".into());
    }
    if t > super::cost::caps::MAX_STAGES {
        return Err(format!(
            "stages = {t} is over the maximum {}",
            super::cost::caps::MAX_STAGES
        ));
    }
    Ok(match s {
        Schedule::Paper => match t {
            6 => PAPER_T6.to_vec(),
            1 => vec![1.0],
            2 => vec![0.5, 1.0],
            _ => {
                return Err(format!(
                    "the paper schedule exists for T = 1, 2, 6; got stages = {t} (use geometric or uniform)"
                ));
            }
        },
        Schedule::Uniform => (1..=t).map(|i| i as f64 / t as f64).collect(),
        Schedule::Geometric => {
            if t == 1 {
                vec![1.0]
            } else {
                // sizes: last 1/2, then 1/4, …; the first two share the remaining 2^{-(T-1)}.
                let mut sizes = vec![0.0; t];
                for (i, s) in sizes.iter_mut().enumerate().skip(1) {
                    *s = 0.5f64.powi((t - i) as i32);
                }
                sizes[0] = sizes[1];
                let mut acc = 0.0;
                sizes
                    .iter()
                    .map(|s| {
                        acc += s;
                        acc
                    })
                    .collect::<Vec<_>>()
                    .into_iter()
                    .enumerate()
                    .map(|(i, v)| if i + 1 == t { 1.0 } else { v })
                    .collect()
            }
        }
        Schedule::Explicit => return Err("explicit portions need a list of fractions".into()),
    })
}

pub(super) fn bad(key: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::BadValue {
        key: key.into(),
        reason: reason.into(),
    }
}

fn in_open_unit(key: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 && v < 1.0 {
        Ok(())
    } else {
        Err(bad(key, format!("{v} is not in (0, 1)")))
    }
}

fn validate(c: &Config) -> Result<()> {
    validate_selection(c)?;
    in_open_unit("delta", c.delta)?;
    in_open_unit("delta_mc", c.delta_mc)?;
    if c.delta + c.delta_mc >= 1.0 {
        return Err(bad(
            "delta",
            format!("delta + delta_mc = {} must be < 1", c.delta + c.delta_mc),
        ));
    }
    in_open_unit("excess_gamma", c.excess_gamma)?;
    in_open_unit("policy.delta", c.policy.delta)?;
    if c.policy.delta >= 0.5 {
        return Err(bad(
            "policy.delta",
            format!(
                "{} must be < 0.5: the Anderson and CVaR bounds use the DKW inequality with \
                 Massart's constant, proved only for δ ≤ 1/2",
                c.policy.delta
            ),
        ));
    }
    if !(c.policy.cvar_alpha > 0.0 && c.policy.cvar_alpha <= 1.0) {
        return Err(bad(
            "policy.cvar_alpha",
            format!("{} is not in (0, 1]", c.policy.cvar_alpha),
        ));
    }
    if !["terminated", "terminated_or_truncated"].contains(&c.policy.failure.as_str()) {
        return Err(bad(
            "policy.failure",
            format!(
                "`{}`: expected terminated or terminated_or_truncated",
                c.policy.failure
            ),
        ));
    }
    if !(c.discount.is_finite() && c.discount > 0.0 && c.discount <= 1.0) {
        return Err(bad("discount", format!("{} is not in (0, 1]", c.discount)));
    }
    if c.stages == 0 {
        return Err(bad("stages", "T = 0: at least one portion is needed"));
    }
    super::cost::check_caps(c)?;
    if c.stride == 0 {
        return Err(bad("stride", "must be ≥ 1"));
    }
    if c.mc_draws == 0 {
        return Err(bad("mc_draws", "must be ≥ 1"));
    }
    if c.excess_segments == 0 {
        return Err(bad("excess_segments", "must be ≥ 1"));
    }
    if c.bound_start == 0 || c.bound_start > c.stages {
        return Err(bad(
            "bound_start",
            format!(
                "{} is outside 1..={} (the stages T)",
                c.bound_start, c.stages
            ),
        ));
    }
    let p = &c.portions;
    if p.is_empty() || p.iter().any(|f| !f.is_finite()) || p.windows(2).any(|w| w[1] <= w[0]) {
        return Err(bad(
            "portions",
            format!("{p:?}: cumulative fractions must increase strictly"),
        ));
    }
    if p[0] <= 0.0 || (p[p.len() - 1] - 1.0).abs() > 1e-12 {
        return Err(bad(
            "portions",
            format!("{p:?}: fractions must lie in (0, 1] and end at 1.0"),
        ));
    }
    if c.loss.kind != "clipped_squared" {
        return Err(bad(
            "loss.kind",
            format!("`{}`: the only loss is clipped_squared", c.loss.kind),
        ));
    }
    if let Some(clip) = c.loss.clip
        && !(clip.is_finite() && clip > 0.0)
    {
        return Err(bad(
            "loss.clip",
            format!("{clip}: the clip C must be a finite number > 0"),
        ));
    }
    if let Some([lo, hi]) = c.return_range
        && !(lo.is_finite() && hi.is_finite() && hi > lo)
    {
        return Err(bad(
            "return_range",
            format!("[{lo}, {hi}]: need finite R_min < R_max"),
        ));
    }
    if c.time_feature && c.time_limit.is_none() {
        return Err(ConfigError::Missing {
            key: "time_limit".into(),
            why: "time_feature needs the episode time limit; declare it with --set time_limit=N \
                  or the upload's metadata max_episode_steps (it is never inferred from the data)"
                .into(),
        });
    }
    if c.time_limit == Some(0) {
        return Err(bad("time_limit", "must be ≥ 1"));
    }
    if !["flex", "ndarray"].contains(&c.backend.as_str()) {
        return Err(bad(
            "backend",
            format!("`{}`: expected flex or ndarray", c.backend),
        ));
    }
    if c.model.hidden.is_empty() || c.model.hidden.contains(&0) {
        return Err(bad(
            "model.hidden",
            format!("{:?}: need ≥ 1 layer, each width ≥ 1", c.model.hidden),
        ));
    }
    if !["kaiming_uniform", "zero"].contains(&c.model.mean_init.as_str()) {
        return Err(bad(
            "model.mean_init",
            format!("`{}`: expected kaiming_uniform or zero", c.model.mean_init),
        ));
    }
    if !["none", "first_portion"].contains(&c.model.standardize.as_str()) {
        return Err(bad(
            "model.standardize",
            format!("`{}`: expected none or first_portion", c.model.standardize),
        ));
    }
    if !(c.train.lr.is_finite() && c.train.lr > 0.0) {
        return Err(bad("train.lr", format!("{} must be > 0", c.train.lr)));
    }
    if !(c.train.prior_lr.is_finite() && c.train.prior_lr > 0.0) {
        return Err(bad(
            "train.prior_lr",
            format!("{} must be > 0", c.train.prior_lr),
        ));
    }
    if c.train.batch_size == 0 {
        return Err(bad("train.batch_size", "must be ≥ 1"));
    }
    if c.train.patience == 0 || c.train.statement_patience == 0 {
        return Err(bad(
            "train.patience",
            "patience and statement_patience must be ≥ 1",
        ));
    }
    if c.train.epochs == 0 {
        return Err(bad("train.epochs", "must be ≥ 1"));
    }
    if !(c.train.holdout_fraction > 0.0 && c.train.holdout_fraction < 1.0) {
        return Err(bad(
            "train.holdout_fraction",
            format!("{} is not in (0, 1)", c.train.holdout_fraction),
        ));
    }
    if let Some(g) = c.train.grad_clip
        && !(g.is_finite() && g > 0.0)
    {
        return Err(bad(
            "train.grad_clip",
            format!("{g} must be > 0 (or null for none)"),
        ));
    }
    Ok(())
}

/// `split` in (0, 1), selection weights in [0, 1] summing to at most 1 with at least one
/// positive, a positive finite planning target.
fn validate_selection(c: &Config) -> Result<()> {
    if let Some(f) = c.split {
        in_open_unit("split", f)?;
    }
    let w = &c.selection;
    let weights = [
        ("selection.holdout", w.holdout),
        ("selection.nr_i", w.nr_i),
        ("selection.constant", w.constant),
        ("selection.recursive", w.recursive),
    ];
    for (key, v) in weights {
        if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
            return Err(bad(key, format!("{v} is not in [0, 1]")));
        }
    }
    let sum: f64 = weights.iter().map(|(_, v)| v).sum();
    if sum > 1.0 + 1e-9 || sum <= 0.0 {
        return Err(bad(
            "selection",
            format!(
                "the shares of δ sum to {sum}: they must be positive and sum to at most 1 (the union bound over the candidates)"
            ),
        ));
    }
    if let Some(t) = c.planning.target
        && !(t.is_finite() && t > 0.0)
    {
        return Err(bad(
            "planning.target",
            format!("{t} is not a positive number"),
        ));
    }
    Ok(())
}
