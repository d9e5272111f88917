//! Where settings come from and how they are applied: `--set key=value` dot paths, JSON
//! config files, the upload's metadata, and the resolution of every default into a checked
//! [`Config`].

use serde_json::{Map, Value};

use super::choices::{allowed, not_one_of, not_one_of_or, shown, spellings, wrong_type};
use super::schedule::schedule_fractions;
use super::validate::validate;
use super::{Config, ConfigError, Preset, Result, Schedule, closest};

/// Where settings come from, lowest precedence first: preset defaults, upload metadata
/// (`return_range`, `max_episode_steps` → `time_limit`, `env_id` → `stride`, `discount` →
/// `discount`), a JSON config file, `--set` pairs.
#[derive(Debug, Clone, Default)]
pub struct ConfigSources {
    /// Contents of a JSON config file (an object with the keys of [`Config`], nested).
    pub file: Option<Value>,
    /// `key=value` pairs in order; later ones win.
    pub sets: Vec<(String, String)>,
    /// The service's secret for the episodes' order (`certify::order`): where present, the
    /// `shuffled` order's key is HMAC-SHA256(secret, …) and an `order_key` setting is
    /// refused. No setting: it comes from the store, never from a submitter.
    pub order_secret: Option<crate::certify::order::OrderSecret>,
}

impl ConfigSources {
    /// Parse `key=value` arguments.
    pub fn with_sets<I: IntoIterator<Item = S>, S: AsRef<str>>(mut self, sets: I) -> Result<Self> {
        for s in sets {
            let s = s.as_ref();
            let (k, v) = s
                .split_once('=')
                .ok_or_else(|| ConfigError::Syntax(s.to_string()))?;
            self.sets.push(setting_pair(k, v));
        }
        Ok(self)
    }
}

/// A `key=value` setting as every front end stores it: key and value without surrounding
/// whitespace, so `method= nr-i` from a shell and `method=%20nr-i` in a query are one setting.
pub fn setting_pair(key: &str, value: &str) -> (String, String) {
    (key.trim().to_string(), value.trim().to_string())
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

/// The known key an unknown `key` most likely meant: the one whose last segment is `key`
/// (`clip` → `loss.clip`), else the [`closest`] (a typo such as `modle.hidden`); `None` when
/// none is close.
fn closest_key(key: &str, known: &[String]) -> Option<String> {
    let segment = format!(".{key}");
    if let Some(k) = known.iter().find(|k| k.ends_with(&segment)) {
        return Some(k.clone());
    }
    closest(key, known)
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
    // Counted while it parses: no setting's value holds more than a few hundred values, and
    // a query's 60 kB of nested objects cost 11 MB as a tree.
    crate::strict_json::from_slice_within(raw.as_bytes(), MAX_SETTING_VALUES)
        .unwrap_or_else(|_| Value::String(raw.to_string()))
}

/// The most JSON values one `key=value` setting is read as; more is read as a string (and
/// refused as no value of the setting).
const MAX_SETTING_VALUES: usize = 4_096;

/// `value` with every number that is a whole number written as a float (`2.0`, `1e3`,
/// `40.0` from a writer that stores every number as a float) as that whole number, so that
/// a count accepts it; only below 2^53, from where a float no longer tells neighbouring
/// integers apart (`9007199254740993.0` is read as …992).
fn whole_numbers(value: Value) -> Value {
    match value {
        Value::Number(n) if n.is_f64() => match n.as_f64() {
            Some(x) if x.fract() == 0.0 && x.abs() < 9_007_199_254_740_992.0 => {
                Value::from(x as i64)
            }
            _ => Value::Number(n),
        },
        Value::Array(items) => Value::Array(items.into_iter().map(whole_numbers).collect()),
        other => other,
    }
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
    /// Every setting as the user wrote it, with the source it came from (0 the config
    /// file, 1 the `--set`s), for [`contradictions`].
    written: Vec<(String, usize, Value)>,
    /// The source being applied.
    layer: usize,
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
            written: Vec::new(),
            layer: 0,
        }
    }

    fn apply(&mut self, key: &str, value: Value) -> Result<()> {
        self.written
            .push((key.to_string(), self.layer, whole_numbers(value.clone())));
        // A list key given one number is the list of that number (`model.hidden=64`, a
        // single portion `portions=1`).
        let value = match value {
            Value::Number(_) if LIST_KEYS.contains(&key) => Value::Array(vec![value]),
            other => other,
        };
        // `portions` takes a schedule name or a list of cumulative fractions.
        let (key, value) = match (key, &value) {
            ("portions", Value::String(s)) => {
                // Named for what the user wrote: `portions`, a schedule name or a list.
                return self
                    .set_raw("portion_schedule", Value::String(s.clone()))
                    .map(|()| self.explicit.push("portion_schedule".into()))
                    .map_err(|_| ConfigError::BadValue {
                        key: "portions".into(),
                        reason: not_one_of_or(
                            &value,
                            &spellings::<Schedule>(),
                            " nor a list of cumulative fractions",
                        ),
                    });
            }
            ("portions", Value::Array(_)) => {
                match self.schedule_listed(&value) {
                    // The schedule keeps its name (and cuts as many portions as the list).
                    Some(len) => self.set_raw("stages", Value::from(len))?,
                    None => self.set_raw("portion_schedule", Value::String("explicit".into()))?,
                }
                ("portions", value)
            }
            _ => (key, value),
        };
        self.set_raw(key, value)?;
        self.explicit.push(key.to_string());
        Ok(())
    }

    /// The length of `list` when it is the fractions of the named schedule this source set
    /// before it: a certificate's `config` given back (`portion_schedule` sorts before
    /// `portions`) then records the schedule it recorded, not `explicit`.
    fn schedule_listed(&self, list: &Value) -> Option<usize> {
        let (_, _, schedule) = self
            .written
            .iter()
            .rev()
            .find(|(k, l, _)| k == "portion_schedule" && *l == self.layer)?;
        let schedule: Schedule = serde_json::from_value(schedule.clone()).ok()?;
        let list: Vec<f64> = serde_json::from_value(list.clone()).ok()?;
        (schedule != Schedule::Explicit
            && schedule_fractions(schedule, list.len()).is_ok_and(|f| f == list))
        .then_some(list.len())
    }

    fn set_raw(&mut self, key: &str, value: Value) -> Result<()> {
        let value = whole_numbers(value);
        let unknown = || unknown_key(key, &self.known);
        if !self.known.iter().any(|k| k == key) {
            return Err(unknown());
        }
        if value.is_object() {
            // Every setting is a leaf: an object (`seed={}`) is no value of any.
            return Err(ConfigError::BadValue {
                key: key.to_string(),
                reason: format!(
                    "{} is an object, not a value of this setting",
                    shown(&value)
                ),
            });
        }
        let before = slot(&mut self.tree, key).ok_or_else(unknown)?;
        let old = std::mem::replace(before, value.clone());
        if let Err(e) = serde_json::from_value::<Config>(self.tree.clone()) {
            *slot(&mut self.tree, key).expect("slot exists") = old;
            let reason = match allowed(key) {
                Some(values) => not_one_of(&value, &values),
                None => wrong_type(key, &value, &e.to_string()),
            };
            return Err(ConfigError::BadValue {
                key: key.to_string(),
                reason,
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

/// Whether `key` (a dot path, e.g. `loss.clip`) is a setting of the resolved config; else
/// the [`ConfigError::UnknownKey`] that names the closest known one.
pub fn check_setting(key: &str) -> Result<()> {
    // Every gate request checks its `require` keys: the known ones are listed once.
    static KNOWN: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    let known = KNOWN.get_or_init(|| Resolver::new(Preset::Tight).known);
    if known.iter().any(|k| k == key) {
        return Ok(());
    }
    Err(unknown_key(key, known))
}

/// Every key of `sets` names a setting (`preset` too); else the first unknown one's error.
/// What the service checks of a job's query settings before it reads the upload: a typo
/// (`loss.clpi=…`) must not wait for a gigabyte to stream and be validated.
pub fn check_set_keys(sets: &[(String, String)]) -> Result<()> {
    sets.iter()
        .filter(|(k, _)| k != "preset")
        .try_for_each(|(k, _)| check_setting(k))
}

/// The longest word (a key, or a value of a closed set) that gets a "did you mean": no
/// spelling is close to a longer one, and the edit distance costs its length.
pub(super) const MAX_SUGGESTED_LEN: usize = 128;

/// The error for `key`, which is none of `known`: the key in at most 64 characters (it is
/// the client's, and may be 60 kB long), and the closest known key unless `key` is far
/// longer than any (no suggestion could be close, and the edit distance costs its length).
fn unknown_key(key: &str, known: &[String]) -> ConfigError {
    ConfigError::UnknownKey {
        key: crate::shown::clipped(key, 64),
        suggestion: (key.len() <= MAX_SUGGESTED_LEN)
            .then(|| closest_key(key, known))
            .flatten(),
        known: known.join(", "),
    }
}

/// The config file's own mistakes, found without the other sources so that the caller can
/// name the file: not an object, an unknown key, a value of the wrong kind, a setting given
/// both as a dotted key and nested. What only the combination of sources decides (a range
/// check across keys) is left to [`resolve`].
pub fn check_file(file: &Value) -> Result<()> {
    let sources = ConfigSources {
        file: Some(file.clone()),
        sets: Vec::new(),
        ..Default::default()
    };
    let mut r = Resolver::new(find_preset(&sources)?);
    apply_file(&mut r, file)
}

fn apply_file(r: &mut Resolver, file: &Value) -> Result<()> {
    if !file.is_object() {
        return Err(ConfigError::NotAnObject(json_kind(file)));
    }
    let mut pairs = Vec::new();
    flatten(file, "", &mut pairs);
    let mut seen = std::collections::HashSet::new();
    for (k, v) in pairs {
        // An empty section (`"planning": {}`) sets nothing.
        let section = format!("{k}.");
        if v.as_object().is_some_and(Map::is_empty)
            && r.known.iter().any(|known| known.starts_with(&section))
        {
            continue;
        }
        if !seen.insert(k.clone()) {
            // `{"loss.clip": 1000, "loss": {"clip": 500000}}`: one setting, two values.
            return Err(ConfigError::BadValue {
                key: k,
                reason: "the config file gives it twice, as a dotted key and inside its \
                         object; give it once"
                    .into(),
            });
        }
        r.apply(&k, v)?;
    }
    Ok(())
}

/// What kind of JSON value `v` is, for messages ("an array").
fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn find_preset(sources: &ConfigSources) -> Result<Preset> {
    let mut preset = Preset::Tight;
    let mut consider = |v: &Value| -> Result<()> {
        preset = serde_json::from_value(v.clone()).map_err(|_| ConfigError::BadValue {
            key: "preset".into(),
            reason: not_one_of(v, &spellings::<Preset>()),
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
    let r = settings(sources)?;
    resolve_from(r, metadata)
}

/// Whether the settings themselves (the config file or a `--set`, not a preset or the
/// upload's metadata) give `key`.
pub fn sets_explicitly(sources: &ConfigSources, key: &str) -> Result<bool> {
    Ok(settings(sources)?.is_explicit(key))
}

/// The preset with the config file and the `--set`s applied, in that order.
fn settings(sources: &ConfigSources) -> Result<Resolver> {
    let preset = find_preset(sources)?;
    let mut r = Resolver::new(preset);
    if let Some(file) = &sources.file {
        apply_file(&mut r, file)?;
    }
    r.layer = 1;
    for (k, v) in &sources.sets {
        let value = parse_set_value(k, v);
        r.apply(k, value)?;
    }
    Ok(r)
}

/// The rest of [`resolve`]: contradictions, the metadata's facts, derived values, checks.
fn resolve_from(mut r: Resolver, metadata: &Map<String, Value>) -> Result<Config> {
    contradictions(&r.written)?;
    apply_metadata(&mut r, metadata)?;
    let mut c = r.config();
    derive(&r, &mut c)?;
    stages_against_list(&r.written, &c)?;
    // A range check of a value the metadata gave says where it came from.
    validate(&c).map_err(|e| match e {
        ConfigError::BadValue { key, reason } => match from_metadata(&key, metadata) {
            Some(meta) if !r.is_explicit(&key) => ConfigError::BadValue {
                reason: metadata_hint(&reason, meta, &key),
                key,
            },
            _ => ConfigError::BadValue { key, reason },
        },
        other => other,
    })?;
    Ok(c)
}

/// `reason` saying that the value came from the upload's metadata field `meta` and how to
/// override it with the setting `key`.
fn metadata_hint(reason: &str, meta: &str, key: &str) -> String {
    format!(
        "{reason} (the value is the upload's metadata `{meta}`; fix it there, or give `{key}` to override it)"
    )
}

/// Declared facts from the upload's metadata fill what the user left unset: `return_range`,
/// `time_limit` (from `max_episode_steps`), `discount` (the γ the critic was trained with,
/// as the recorder writes it) and the stride (from `env_id`).
fn apply_metadata(r: &mut Resolver, metadata: &Map<String, Value>) -> Result<()> {
    let meta_keys = [
        ("return_range", "return_range"),
        ("time_limit", "max_episode_steps"),
        ("discount", "discount"),
    ];
    for (key, meta) in meta_keys {
        if !r.is_explicit(key)
            && let Some(v) = metadata.get(meta)
            && !v.is_null()
        {
            r.set_raw(key, v.clone()).map_err(|e| match e {
                ConfigError::BadValue { key: bad, reason } => ConfigError::BadValue {
                    key: bad,
                    reason: metadata_hint(&reason, meta, key),
                },
                other => other,
            })?;
        }
    }
    let Some(env) = metadata.get("env_id").filter(|v| !v.is_null()) else {
        return Ok(());
    };
    if r.is_explicit("stride") {
        return Ok(());
    }
    let Some(env) = env.as_str() else {
        return Err(ConfigError::BadValue {
            key: "stride".into(),
            reason: format!(
                "the upload's metadata `env_id` is {}, not a string, and the stride is \
                 chosen from it; fix it there, or give `stride`",
                shown(env)
            ),
        });
    };
    // The paper's strides: 5 for Ant and HalfCheetah, 3 otherwise (in any case).
    let env = env.to_ascii_lowercase();
    let stride = if env.starts_with("ant") || env.starts_with("halfcheetah") {
        5
    } else {
        3
    };
    r.set_raw("stride", Value::from(stride))
}

/// The settings derived from others unless given: the time feature (on with a declared
/// time limit under `tight`), the portions of a named schedule (or the stages of a list),
/// and `bound_start` (1 under `paper`; the last two stages state under `tight`).
fn derive(r: &Resolver, c: &mut Config) -> Result<()> {
    if !r.is_explicit("time_feature") && c.preset == Preset::Tight {
        c.time_feature = c.time_limit.is_some();
    }
    if c.portion_schedule == Schedule::Explicit {
        // Named for what the user wrote: a list too long for the stages cap.
        let max = crate::certify::cost::caps::MAX_STAGES;
        if c.portions.len() > max {
            return Err(ConfigError::BadValue {
                key: "portions".into(),
                reason: format!(
                    "the list has {} cumulative fractions: at most {max} portions (stages)",
                    c.portions.len()
                ),
            });
        }
        c.stages = c.portions.len();
    } else {
        // A schedule that cannot cut T portions names `stages` when T was set (its value is
        // what is out of range, or what the paper schedule lacks), else the schedule.
        let key = if r.is_explicit("stages") {
            "stages"
        } else {
            "portions"
        };
        c.portions = schedule_fractions(c.portion_schedule, c.stages).map_err(|reason| {
            ConfigError::BadValue {
                key: key.into(),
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
    Ok(())
}

/// `stages` given with a list of `portions`, or in a later source than the list, must be
/// the list's length; a list given in a later source than `stages` sets the stages, as any
/// later source wins. The list is in force under the `explicit` schedule, and beside its
/// own schedule's name when no schedule is named after it (see `schedule_listed`).
fn stages_against_list(written: &[(String, usize, Value)], c: &Config) -> Result<()> {
    let last = |key: &str| written.iter().rposition(|(k, _, _)| k == key);
    let Some(at) = last("portions") else {
        return Ok(());
    };
    let (_, list_layer, list) = &written[at];
    let Some(listed) = list.as_array().map(Vec::len) else {
        return Ok(());
    };
    let in_force = c.portion_schedule == Schedule::Explicit
        || last("portion_schedule").is_none_or(|named| named < at);
    let stages_written = written.iter().rev().find(|(k, _, _)| k == "stages");
    if in_force
        && let Some((_, stages_layer, stages)) = stages_written
        && stages_layer >= list_layer
        && let Some(stages) = stages.as_u64()
        && stages != listed as u64
    {
        return Err(ConfigError::BadValue {
            key: "stages".into(),
            reason: format!(
                "{stages} stages, but `portions` lists {listed} cumulative fractions (with a \
                 list, the stages are its length); give one of them"
            ),
        });
    }
    Ok(())
}

/// The metadata field a setting takes its default from, when the upload declares it.
fn from_metadata(key: &str, metadata: &Map<String, Value>) -> Option<&'static str> {
    let meta = match key {
        "return_range" => "return_range",
        "time_limit" => "max_episode_steps",
        "discount" => "discount",
        _ => return None,
    };
    metadata.get(meta).filter(|v| !v.is_null()).map(|_| meta)
}

/// Settings of one source that contradict each other: `portions` (a list, or a schedule's
/// name) and `portion_schedule` naming another schedule. Across sources the later one
/// wins, as for any key (`--set portion_schedule=geometric` over a file's list); within
/// one, the one applied last would silently drop the other.
fn contradictions(written: &[(String, usize, Value)]) -> Result<()> {
    for layer in [0, 1] {
        let last = |key: &str| {
            written
                .iter()
                .enumerate()
                .rev()
                .find(|(_, (k, l, _))| k == key && *l == layer)
                .map(|(i, (_, _, v))| (i, v))
        };
        let (Some((list_at, portions)), Some((schedule_at, schedule))) =
            (last("portions"), last("portion_schedule"))
        else {
            continue;
        };
        let named = |v: &Value| serde_json::from_value::<Schedule>(v.clone()).ok();
        let implied = match portions {
            Value::String(_) => named(portions),
            _ => Some(Schedule::Explicit),
        };
        // A list applied after the schedule it equals (its own fractions for the list's
        // length) says the same thing twice, and the list is what counts: a certificate's
        // `config` writes both (`portion_schedule` sorts first), and must read back. Applied
        // before it, the schedule would cut its own T portions and drop the list.
        // A single number is the list of that number, as `apply` reads it.
        let list: Option<Vec<f64>> = match portions {
            Value::Number(_) => serde_json::from_value(Value::Array(vec![portions.clone()])),
            other => serde_json::from_value(other.clone()),
        }
        .ok();
        let same_list = match (named(schedule), list) {
            (Some(s), Some(list)) if s != Schedule::Explicit && list_at > schedule_at => {
                schedule_fractions(s, list.len()).is_ok_and(|f| f == list)
            }
            _ => false,
        };
        if implied != named(schedule) && !same_list {
            return Err(ConfigError::Contradiction {
                key: "portions".into(),
                other: "portion_schedule".into(),
                source_name: if layer == 0 {
                    "the config file"
                } else {
                    "the settings given one by one (`--set`, or the query of `POST /jobs`)"
                },
                reason: format!(
                    "`portions` is {portions} and `portion_schedule` is {schedule} (a list of \
                     portions is the `explicit` schedule)"
                ),
            });
        }
    }
    Ok(())
}
