//! Named gate policies: an operator's file of gates that callers reference by name
//! (`…/gate?policy=prod`, `riskcert gate --policy prod`, Flagger metadata `policy: prod`), so
//! the trust a gate asks for is the operator's, not the submitter's.
//!
//! The file (`riskcert serve --gate-policies FILE`) is JSON:
//!
//! ```json
//! {"policies": {
//!   "prod": {
//!     "description": "what it is for (optional)",
//!     "metric": "value_risk.bound", "max": 0.05,
//!     "min_confidence": 0.95,
//!     "allow": [],
//!     "require": {"loss.clip": 500000, "sample_unit": "episode"},
//!     "env_id": {"Ant-v4": {"max": 0.9}}
//!   },
//!   "no-regression": {
//!     "metric": "comparison.return_difference_lower_bound", "min": -25,
//!     "incumbent": ["CERTIFICATE_ID"]
//!   }
//! }}
//! ```
//!
//! `metric` and exactly one of `max`/`min` are required; `min_confidence` defaults to 0.95,
//! `allow` to none (only `iid_episodes`), `require` to none, `incumbent` (comparison statements only) to the incumbents the request
//! names. An `env_id` entry overrides the
//! fields it gives for certificates of that environment (a field it gives replaces the
//! policy's; `max` or `min` replaces the target). Unknown fields are errors, so a typo cannot
//! silently loosen a gate.

use std::collections::BTreeMap;

use serde::Deserialize;
use serde_json::Value;

use super::requirements::Requirements;
use super::{Gate, Target};

/// The policies of one file, by name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GatePolicies {
    by_name: BTreeMap<String, GatePolicy>,
}

/// One named policy: its gate, and per-`env_id` overrides.
#[derive(Debug, Clone, PartialEq)]
pub struct GatePolicy {
    /// The policy's name.
    pub name: String,
    /// What it is for, if the file says.
    pub description: Option<String>,
    /// The gate for certificates of any other environment.
    pub gate: Gate,
    /// The gate for certificates of these environments.
    pub by_env: BTreeMap<String, Gate>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDoc {
    policies: BTreeMap<String, PolicyDoc>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct PolicyDoc {
    description: Option<String>,
    metric: Option<String>,
    max: Option<f64>,
    min: Option<f64>,
    min_confidence: Option<f64>,
    allow: Option<Vec<String>>,
    require: Option<BTreeMap<String, Value>>,
    incumbent: Option<Vec<String>>,
    #[serde(default)]
    env_id: BTreeMap<String, PolicyDoc>,
}

impl PolicyDoc {
    /// This document with `over`'s fields replacing its own.
    fn overridden_by(&self, over: &PolicyDoc) -> PolicyDoc {
        let target_given = over.max.is_some() || over.min.is_some();
        PolicyDoc {
            description: over
                .description
                .clone()
                .or_else(|| self.description.clone()),
            metric: over.metric.clone().or_else(|| self.metric.clone()),
            max: if target_given { over.max } else { self.max },
            min: if target_given { over.min } else { self.min },
            min_confidence: over.min_confidence.or(self.min_confidence),
            allow: over.allow.clone().or_else(|| self.allow.clone()),
            require: over.require.clone().or_else(|| self.require.clone()),
            incumbent: over.incumbent.clone().or_else(|| self.incumbent.clone()),
            env_id: BTreeMap::new(),
        }
    }

    fn gate(&self) -> Result<Gate, String> {
        let metric = self
            .metric
            .as_deref()
            .ok_or("`metric` is missing (e.g. \"metric\": \"value_risk.bound\")")?;
        let target = match (self.max, self.min) {
            (Some(x), None) => Target::Max(x),
            (None, Some(x)) => Target::Min(x),
            (Some(_), Some(_)) => {
                return Err("give exactly one of `max` and `min`, not both".into());
            }
            (None, None) => return Err("give exactly one of `max` and `min` (a number)".into()),
        };
        let mut requirements = Requirements::default();
        if let Some(c) = self.min_confidence {
            requirements.set_min_confidence_value(c)?;
        }
        for a in self.allow.iter().flatten() {
            requirements.allow_one(a)?;
        }
        for (key, value) in self.require.iter().flatten() {
            require_leaves(key, value, &mut requirements)?;
        }
        if let Some(ids) = &self.incumbent {
            if ids.is_empty() {
                return Err("`incumbent` is an empty list; name the certificate ids it trusts, or leave it out for the request to name them".into());
            }
            for id in ids {
                requirements.trust_incumbent(id)?;
            }
            requirements.incumbent_rule(metric)?;
        }
        Gate::new(metric, target, requirements)
    }
}

/// A `require` entry as dot paths to values, the way the certificate's `config` is read:
/// `{"loss": {"clip": 500000}}` is `loss.clip = 500000`, so it and `{"loss.clip": …}` are
/// one setting (required twice, which `require_one` refuses), not an object to compare
/// whole. An empty object requires nothing and is an error. Each leaf is required as it is
/// found, so the first unknown setting ends the walk (collecting every leaf's path first cost
/// memory quadratic in a long key over many leaves: 1.8 GB for a 302 kB file).
fn require_leaves(key: &str, value: &Value, requirements: &mut Requirements) -> Result<(), String> {
    match value {
        Value::Object(m) if m.is_empty() => Err(format!(
            "`require`: `{key}` is an empty object; require its settings by name (e.g. {key}.clip)"
        )),
        Value::Object(m) => m
            .iter()
            .try_for_each(|(k, v)| require_leaves(&format!("{key}.{k}"), v, requirements)),
        leaf => requirements.require_one(key, leaf.clone()),
    }
}

/// Whether `name` can name a policy: 1 to 64 of letters, digits, `_`, `-`, `.`.
fn valid_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

impl GatePolicies {
    /// Parse and check a policy file's text. The error names the policy (and `env_id`) and
    /// the problem, or the line and column of a JSON syntax error.
    pub fn parse(text: &str) -> Result<GatePolicies, String> {
        let doc: FileDoc = serde_json::from_str(text).map_err(|e| {
            format!(
                "not a gate policy file ({{\"policies\": {{NAME: {{\"metric\", \"max\" | \"min\", …}}}}}}): {e}"
            )
        })?;
        // A policy, env_id or requirement given twice would otherwise keep its last value.
        crate::strict_json::from_str(text).map_err(|e| format!("gate policy file: {e}"))?;
        if doc.policies.is_empty() {
            return Err("`policies` is empty: the file defines no gate policy".into());
        }
        let mut by_name = BTreeMap::new();
        for (name, p) in &doc.policies {
            if !valid_name(name) {
                return Err(format!(
                    "policy name {name:?}: use 1 to 64 letters, digits, `_`, `-` or `.`"
                ));
            }
            let mut gate = p.gate().map_err(|e| format!("gate policy `{name}`: {e}"))?;
            gate.policy = Some(name.clone());
            let mut by_env = BTreeMap::new();
            for (env, over) in &p.env_id {
                let fail = |e: String| format!("gate policy `{name}`, env_id `{env}`: {e}");
                if env.is_empty() {
                    return Err(fail("the env_id is empty".into()));
                }
                if !over.env_id.is_empty() {
                    return Err(fail(
                        "an env_id override cannot have env_id overrides".into(),
                    ));
                }
                let mut g = p.overridden_by(over).gate().map_err(fail)?;
                g.policy = Some(name.clone());
                g.policy_env = Some(env.clone());
                by_env.insert(env.clone(), g);
            }
            by_name.insert(
                name.clone(),
                GatePolicy {
                    name: name.clone(),
                    description: p.description.clone(),
                    gate,
                    by_env,
                },
            );
        }
        Ok(GatePolicies { by_name })
    }

    /// The policy called `name`; the error names it and lists the defined ones.
    pub fn get(&self, name: &str) -> Result<&GatePolicy, String> {
        self.by_name.get(name).ok_or_else(|| {
            if self.by_name.is_empty() {
                format!(
                    "no gate policy `{name}`: this server defines no gate policies (start it \
                     with --gate-policies FILE)"
                )
            } else {
                let names: Vec<&str> = self.by_name.keys().map(String::as_str).collect();
                format!(
                    "no gate policy `{name}`; this server defines: {}",
                    names.join(", ")
                )
            }
        })
    }

    /// The names of the policies, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.by_name.keys().map(String::as_str).collect()
    }

    /// Whether the file defined no policy (the value without `--gate-policies`).
    pub fn is_empty(&self) -> bool {
        self.by_name.is_empty()
    }
}

impl GatePolicy {
    /// Every gate of the policy: its own and its overrides'.
    fn gates_mut(&mut self) -> impl Iterator<Item = &mut Gate> {
        std::iter::once(&mut self.gate).chain(self.by_env.values_mut())
    }

    /// Whether the policy (or one of its overrides) names the incumbents it trusts.
    pub fn names_incumbents(&self) -> bool {
        std::iter::once(&self.gate)
            .chain(self.by_env.values())
            .any(|g| !g.requirements.incumbents.is_empty())
    }

    /// Trust the incumbents of a comma-separated list of certificate ids, as a request
    /// names them for a policy that names none.
    pub fn trust_incumbents(&mut self, list: &str) -> Result<(), String> {
        self.gates_mut()
            .try_for_each(|g| g.requirements.add_incumbents(list))
    }

    /// [`Requirements::incumbent_rule`] for each of the policy's gates.
    pub fn incumbent_rule(&self) -> Result<(), String> {
        std::iter::once(&self.gate)
            .chain(self.by_env.values())
            .try_for_each(|g| g.requirements.incumbent_rule(&g.metric))
    }

    /// The gate for a certificate of `env_id`: its override if the policy has one.
    pub fn gate_for(&self, env_id: Option<&str>) -> Gate {
        env_id
            .and_then(|e| self.by_env.get(e))
            .unwrap_or(&self.gate)
            .clone()
    }
}
