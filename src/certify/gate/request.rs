//! A gate as its callers give it, in text: the `/gate` routes' query parameters, the Flagger
//! webhook's metadata, `riskcert gate`'s flags, and `riskcert certify --gate`'s condition.
//! [`GateRequest::resolve`] turns it into a checked [`Gate`] or a named policy
//! ([`GateSpec`]); every error names the parameter that is wrong.

use serde_json::Value;

use super::policies::{GatePolicies, GatePolicy};
use super::requirements::Requirements;
use super::{Gate, Target};

/// A gate in text, as a request carries it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GateRequest {
    /// A named gate policy of the server (excludes every other field).
    pub policy: Option<String>,
    /// The statement's dot path.
    pub metric: Option<String>,
    /// Pass when the statement is at most this (an upper bound).
    pub max: Option<String>,
    /// Pass when the statement is at least this (a lower bound).
    pub min: Option<String>,
    /// The statement's confidence must be at least this (default 0.95).
    pub min_confidence: Option<String>,
    /// Assumptions allowed besides `iid_episodes`, each a comma-separated list.
    pub allow: Vec<String>,
    /// Required settings, each a comma-separated list of `KEY:VALUE`.
    pub require: Vec<String>,
    /// The incumbents a comparison gate trusts, each a comma-separated list of certificate
    /// ids; also with `policy`, when the policy names none.
    pub incumbent: Vec<String>,
}

/// What a gate request resolves to: a gate, or a named policy whose gate depends on the
/// certificate's `env_id`.
#[derive(Debug, Clone, PartialEq)]
pub enum GateSpec {
    /// Metric, target and requirements given with the request.
    Explicit(Gate),
    /// A policy of the server's `--gate-policies` file.
    Named(GatePolicy),
}

impl GateRequest {
    /// The parameters given besides `policy`, by name.
    fn explicit_fields(&self) -> Vec<&'static str> {
        let mut given = Vec::new();
        for (name, set) in [
            ("metric", self.metric.is_some()),
            ("max", self.max.is_some()),
            ("min", self.min.is_some()),
            ("min_confidence", self.min_confidence.is_some()),
            ("allow", !self.allow.is_empty()),
            ("require", !self.require.is_empty()),
        ] {
            if set {
                given.push(name);
            }
        }
        given
    }

    /// Check the request: a named policy of `policies` (and nothing else), or a metric that
    /// is a gateable statement, exactly one finite target on its side, and well-formed
    /// requirements.
    pub fn resolve(&self, policies: &GatePolicies) -> Result<GateSpec, String> {
        if let Some(name) = &self.policy {
            let given = self.explicit_fields();
            if !given.is_empty() {
                return Err(format!(
                    "`policy` names a gate policy, which fixes the metric, the target and the \
                     requirements; drop `{}`",
                    given.join("`, `")
                ));
            }
            let mut policy = policies.get(name)?.clone();
            if !self.incumbent.is_empty() {
                if policy.names_incumbents() {
                    return Err(format!(
                        "gate policy `{name}` names the incumbents it trusts; drop `incumbent`"
                    ));
                }
                for list in &self.incumbent {
                    policy.trust_incumbents(list)?;
                }
            }
            policy
                .incumbent_rule()
                .map_err(|e| format!("gate policy `{name}`: {e}"))?;
            return Ok(GateSpec::Named(policy));
        }
        let metric = self
            .metric
            .as_deref()
            .map(str::trim)
            .filter(|m| !m.is_empty())
            .ok_or_else(|| {
                "`metric` is required (e.g. metric=value_risk.bound), or a named `policy`"
                    .to_string()
            })?;
        let target = Target::parse_query(self.max.as_deref(), self.min.as_deref())?;
        let mut requirements = Requirements::default();
        if let Some(c) = &self.min_confidence {
            requirements.set_min_confidence(c)?;
        }
        for list in &self.allow {
            requirements.add_allowed(list)?;
        }
        for list in &self.require {
            requirements.add_required(list)?;
        }
        for list in &self.incumbent {
            requirements.add_incumbents(list)?;
        }
        requirements.incumbent_rule(metric)?;
        Gate::new(metric, target, requirements).map(GateSpec::Explicit)
    }

    /// The query parameters of the `/gate` routes for this request, in a fixed order.
    pub fn query_pairs(&self) -> Vec<(&'static str, String)> {
        let mut pairs = Vec::new();
        let one = [
            ("policy", &self.policy),
            ("metric", &self.metric),
            ("max", &self.max),
            ("min", &self.min),
            ("min_confidence", &self.min_confidence),
        ];
        for (k, v) in one {
            if let Some(v) = v {
                pairs.push((k, v.clone()));
            }
        }
        pairs.extend(self.allow.iter().map(|a| ("allow", a.clone())));
        pairs.extend(self.require.iter().map(|r| ("require", r.clone())));
        pairs.extend(self.incumbent.iter().map(|r| ("incumbent", r.clone())));
        pairs
    }
}

impl GateSpec {
    /// The gate for a certificate of `env_id` (a policy's override for it, if it has one).
    pub fn for_env(&self, env_id: Option<&str>) -> Gate {
        match self {
            GateSpec::Explicit(gate) => gate.clone(),
            GateSpec::Named(policy) => policy.gate_for(env_id),
        }
    }

    /// The gate for `certificate`, by its `input.metadata.env_id`.
    pub fn for_certificate(&self, certificate: &Value) -> Gate {
        self.for_env(env_label(certificate).as_deref())
    }
}

/// The certificate's `input.metadata.env_id` as the service labels it: a string as it is, a
/// number or boolean as its JSON text, anything else none.
pub fn env_label(certificate: &Value) -> Option<String> {
    match certificate.get("input")?.get("metadata")?.get("env_id")? {
        Value::String(s) => Some(s.clone()),
        v @ (Value::Number(_) | Value::Bool(_)) => Some(v.to_string()),
        _ => None,
    }
}

/// `riskcert certify --gate`'s condition (through the number after its operator) and the
/// text after it; without an operator, the whole text (which [`parse_condition`] refuses).
fn split_condition(s: &str) -> (&str, &str) {
    let Some(at) = ["<=", ">="].iter().filter_map(|op| s.find(op)).min() else {
        return (s, "");
    };
    let after = &s[at + 2..];
    let lead = after.len() - after.trim_start().len();
    let end = after[lead..]
        .find(char::is_whitespace)
        .map_or(after.len(), |i| lead + i);
    s.split_at(at + 2 + end)
}

/// Parse `riskcert certify --gate`: a condition (`METRIC<=X` or `METRIC>=X`, see
/// [`parse_condition`]) followed by requirements, separated by spaces:
/// `value_risk.bound<=0.05 min_confidence=0.99 allow=iid_transitions require=loss.clip:500000`.
/// A comparison gate may name `incumbent=ID` (checked against `--incumbent-id`), and need
/// not: here the caller gave the incumbent's rollouts itself.
pub fn parse_gate(s: &str) -> Result<Gate, String> {
    let (condition, rest) = split_condition(s);
    let (metric, target) = parse_condition(condition.trim())?;
    let mut requirements = Requirements::default();
    let mut given = std::collections::BTreeSet::new();
    // Words split at whitespace outside brackets, so that a list value may hold spaces
    // (`require=model.hidden:[256, 256]`).
    for t in super::requirements::split_outside_brackets(rest, char::is_whitespace) {
        let done = match t.split_once('=') {
            Some((word @ ("min_confidence" | "allow" | "require" | "incumbent"), _))
                if !given.insert(word) =>
            {
                Err(format!(
                    "`{word}` is given twice; give it once (a list separated by commas)"
                ))
            }
            Some((word @ ("allow" | "require"), "")) => Err(format!(
                "`{word}=` has nothing after it; give {} or leave the word out",
                if word == "allow" {
                    "ASSUMPTION,…"
                } else {
                    "KEY:VALUE,…"
                }
            )),
            Some(("min_confidence", v)) => requirements.set_min_confidence(v),
            Some(("allow", v)) => requirements.add_allowed(v),
            Some(("require", v)) => requirements.add_required(v),
            Some(("incumbent", v)) => requirements.add_incumbents(v),
            _ => Err(format!(
                "after the condition come only min_confidence=C, allow=ASSUMPTION,…, \
                 require=KEY:VALUE,… and incumbent=CERTIFICATE_ID,… (no spaces around `=`); \
                 got {t:?}"
            )),
        };
        done.map_err(|e| format!("gate {s:?}: {e}"))?;
    }
    Gate::new(&metric, target, requirements).map_err(|e| format!("gate {s:?}: {e}"))
}

/// Parse a condition `METRIC<=X` or `METRIC>=X` (spaces around the operator allowed), as
/// given to `riskcert certify --gate`.
pub fn parse_condition(s: &str) -> Result<(String, Target), String> {
    let help = "expected METRIC<=NUMBER or METRIC>=NUMBER, e.g. value_risk.bound<=0.05";
    let (metric, op, number) = if let Some((m, x)) = s.split_once("<=") {
        (m, "<=", x)
    } else if let Some((m, x)) = s.split_once(">=") {
        (m, ">=", x)
    } else if s.contains(['<', '>', '=']) {
        return Err(format!(
            "gate condition {s:?}: the only comparisons are <= and >=; {help}"
        ));
    } else {
        return Err(format!("gate condition {s:?}: no comparison; {help}"));
    };
    let metric = metric.trim();
    let number = number.trim();
    if metric.is_empty() {
        return Err(format!(
            "gate condition {s:?}: the metric is missing; {help}"
        ));
    }
    if metric.split('.').any(str::is_empty)
        || metric
            .chars()
            .any(|c| c.is_whitespace() || matches!(c, '<' | '>' | '='))
    {
        return Err(format!(
            "gate condition {s:?}: {metric:?} is not a dot path; {help}"
        ));
    }
    let target = match number.parse::<f64>() {
        Ok(x) if x.is_finite() => x,
        _ => {
            return Err(format!(
                "gate condition {s:?}: {number:?} is not a finite number; {help}"
            ));
        }
    };
    let target = if op == "<=" {
        Target::Max(target)
    } else {
        Target::Min(target)
    };
    Ok((metric.to_string(), target))
}
