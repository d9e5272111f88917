//! A verdict received from a server, checked before it is believed: `riskcert gate` exits 0
//! only on a `pass` that agrees with its own numbers and with the gate it asked, so a proxy
//! that rewrites answers, a cache that serves another query's, or a server that is broken
//! cannot pass a deployment gate.

use serde_json::Value;

use super::requirements::CONFIDENCE_SLACK;
use super::{Gate, GateVerdict, RequirementResult, Verdict, fmt_at_most, fmt_exact, fmt_num};

/// The gate a verdict was asked for.
#[derive(Debug, Clone, Copy)]
pub enum Asked<'a> {
    /// A gate given in full: metric, target and requirements.
    Gate(&'a Gate),
    /// A named policy of the server, which resolves it.
    Policy(&'a str),
}

/// What a verdict was asked about.
#[derive(Debug, Clone, Copy)]
pub enum About<'a> {
    /// A stored certificate, by its id.
    Certificate(&'a str),
    /// A job's certificate, by the job's id.
    Job(&'a str),
}

/// Why a received `pass` cannot be trusted, each a phrase; empty when the verdict is not a
/// pass or is consistent. A pass must state a finite value on the passing side of its target
/// (value ≤ max, value ≥ min), a confidence, every requirement met; it must be about what
/// was asked (the same certificate id, or the same job, `succeeded`, with a certificate);
/// and it must answer what was asked: the same metric and target, a confidence of at least
/// the asked `min_confidence`, no assumption beyond `iid_episodes` and the allowed ones,
/// every required setting and trusted incumbent reported met; or, for a policy, the same
/// policy, a gateable statement on its side, and the confidence, assumption (and, for a
/// comparison, incumbent) requirements reported and met.
pub fn pass_doubts(verdict: &GateVerdict, asked: Asked, about: About) -> Vec<String> {
    if verdict.verdict != Verdict::Pass {
        return Vec::new();
    }
    let mut doubts = own_doubts(verdict);
    doubts.extend(subject_doubts(verdict, about));
    match asked {
        Asked::Gate(gate) => doubts.extend(answer_doubts(verdict, gate)),
        Asked::Policy(name) => doubts.extend(policy_doubts(verdict, name)),
    }
    doubts
}

/// A pass's agreement with the certificate or job asked about.
fn subject_doubts(v: &GateVerdict, about: About) -> Vec<String> {
    let shown = |id: &Option<String>| {
        id.as_deref()
            .map_or("none".to_string(), |i| format!("`{}`", super::printable(i)))
    };
    let mut doubts = Vec::new();
    match about {
        About::Certificate(id) if v.certificate_id.as_deref() != Some(id) => doubts.push(format!(
            "it is about certificate {}, not the `{}` asked",
            shown(&v.certificate_id),
            super::printable(id)
        )),
        About::Certificate(_) => {}
        About::Job(id) => {
            if v.job_id.as_deref() != Some(id) {
                doubts.push(format!(
                    "it is about job {}, not the `{}` asked",
                    shown(&v.job_id),
                    super::printable(id)
                ));
            }
            if v.job_status.as_deref() != Some("succeeded") {
                let status = v.job_status.as_deref().unwrap_or("not stated");
                doubts.push(format!("the job's status is `{status}`, not `succeeded`"));
            }
            if v.certificate_id.is_none() {
                doubts.push("it names no certificate of the job".to_string());
            }
        }
    }
    doubts
}

/// A pass's agreement with a named policy, which the server resolves: the same name, a
/// gateable statement compared on its side, and the requirements every gate has reported
/// and met, the confidence and assumptions within them.
fn policy_doubts(v: &GateVerdict, name: &str) -> Vec<String> {
    let mut doubts = Vec::new();
    if v.policy.as_deref() != Some(name) {
        doubts.push(format!(
            "it answers policy {}, not the `{name}` asked",
            v.policy
                .as_deref()
                .map_or("none".into(), |p| format!("`{}`", super::printable(p)))
        ));
    }
    match super::statement(&v.metric) {
        None => doubts.push(format!(
            "it answers `{}`, which is not a gateable statement",
            super::printable(&v.metric)
        )),
        Some(s) if s.side.comparison() != v.comparison => doubts.push(format!(
            "it compares `{}` with a {}, but it is a {} bound",
            v.metric,
            super::printable(&v.comparison),
            if s.side.comparison() == "max" {
                "upper"
            } else {
                "lower"
            }
        )),
        Some(_) => {}
    }
    match met(v, "min_confidence").and_then(|r| r.required.as_f64()) {
        None => doubts.push("it reports no met `min_confidence` requirement".to_string()),
        Some(min) => {
            if let Some(c) = v
                .confidence
                .filter(|c| c.is_nan() || *c < min - CONFIDENCE_SLACK)
            {
                doubts.push(format!(
                    "its confidence {} is under its min_confidence {}",
                    fmt_at_most(c),
                    fmt_exact(min)
                ));
            }
        }
    }
    match met(v, "assumptions").and_then(|r| r.required.as_array()) {
        None => doubts.push("it reports no met `assumptions` requirement".to_string()),
        Some(allowed) => {
            for a in &v.assumptions {
                if !allowed.contains(&Value::from(a.as_str())) {
                    doubts.push(format!(
                        "it assumes `{}`, which its own requirement does not allow",
                        super::printable(a)
                    ));
                }
            }
        }
    }
    if v.metric.starts_with("comparison.") && met(v, "incumbent").is_none() {
        doubts.push("it reports no met `incumbent` requirement for a comparison".to_string());
    }
    doubts
}

/// The requirement called `name` that the verdict reports met, if any.
fn met<'a>(v: &'a GateVerdict, name: &str) -> Option<&'a RequirementResult> {
    v.requirements
        .iter()
        .find(|r| r.requirement == name && r.met)
}

/// A pass's consistency with itself: a value on the passing side, a confidence, every
/// requirement it reports met.
fn own_doubts(v: &GateVerdict) -> Vec<String> {
    let mut doubts = Vec::new();
    let target = fmt_num(v.target);
    match (v.value.filter(|x| x.is_finite()), v.comparison.as_str()) {
        (None, _) => doubts.push("it states no value".to_string()),
        (Some(x), "max") if x > v.target => doubts.push(format!(
            "its value {} is above its target max {target}",
            fmt_num(x)
        )),
        (Some(x), "min") if x < v.target => doubts.push(format!(
            "its value {} is below its target min {target}",
            fmt_num(x)
        )),
        (Some(_), "max" | "min") => {}
        (Some(_), other) => doubts.push(format!("its comparison `{other}` is neither max nor min")),
    }
    if v.confidence.is_none() {
        doubts.push("it states no confidence".to_string());
    }
    for r in v.requirements.iter().filter(|r| !r.met) {
        doubts.push(format!(
            "its requirement `{}` is not met ({})",
            r.requirement, r.detail
        ));
    }
    doubts
}

/// A pass's agreement with the gate asked.
fn answer_doubts(v: &GateVerdict, gate: &Gate) -> Vec<String> {
    let mut doubts = Vec::new();
    if v.metric != gate.metric {
        doubts.push(format!(
            "it answers `{}`, not the `{}` asked",
            v.metric, gate.metric
        ));
    }
    let (side, target) = (gate.target.comparison(), gate.target.value());
    if v.comparison != side || v.target != target {
        doubts.push(format!(
            "it answers {} {}, not the {side} {} asked",
            v.comparison,
            fmt_num(v.target),
            fmt_num(target)
        ));
    }
    let min = gate.requirements.min_confidence;
    if let Some(c) = v
        .confidence
        .filter(|c| c.is_nan() || *c < min - CONFIDENCE_SLACK)
    {
        doubts.push(format!(
            "its confidence {} is under the min_confidence {} asked",
            fmt_at_most(c),
            fmt_exact(min)
        ));
    }
    let allowed = gate.requirements.allowed();
    for a in v.assumptions.iter().filter(|a| !allowed.contains(a)) {
        doubts.push(format!("it assumes `{a}`, which the gate does not allow"));
    }
    for s in &gate.requirements.settings {
        let name = format!("config.{}", s.key);
        if met(v, &name).is_none() {
            doubts.push(format!("it reports no met requirement `{name}`"));
        }
    }
    let trusted = &gate.requirements.incumbents;
    if !trusted.is_empty() {
        let actual = met(v, "incumbent").and_then(|r| r.actual.as_str());
        if !actual.is_some_and(|id| trusted.contains(id)) {
            doubts.push("it reports no met `incumbent` requirement on a trusted incumbent".into());
        }
    }
    doubts
}
