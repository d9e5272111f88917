//! A verdict received from a server, checked before it is believed: `riskcert gate` exits 0
//! only on a `pass` that agrees with its own numbers and with the gate it asked, so a proxy
//! that rewrites answers, a cache that serves another query's, or a server that is broken
//! cannot pass a deployment gate.

use super::requirements::CONFIDENCE_SLACK;
use super::{Gate, GateVerdict, Verdict, fmt_num};

/// The gate a verdict was asked for.
#[derive(Debug, Clone, Copy)]
pub enum Asked<'a> {
    /// A gate given in full: metric, target and requirements.
    Gate(&'a Gate),
    /// A named policy of the server, which resolves it.
    Policy(&'a str),
}

/// Why a received `pass` cannot be trusted, each a phrase; empty when the verdict is not a
/// pass or is consistent. A pass must state a finite value on the passing side of its target
/// (value ≤ max, value ≥ min), a confidence, every requirement met and, for a job, the job
/// `succeeded`; and it must answer what was asked: the same metric and target, a confidence
/// of at least the asked `min_confidence`, no assumption beyond `iid_episodes` and the
/// allowed ones, every required setting reported met, or the same policy.
pub fn pass_doubts(verdict: &GateVerdict, asked: Asked, about_a_job: bool) -> Vec<String> {
    if verdict.verdict != Verdict::Pass {
        return Vec::new();
    }
    let mut doubts = own_doubts(verdict);
    if about_a_job && verdict.job_status.as_deref() != Some("succeeded") {
        let status = verdict.job_status.as_deref().unwrap_or("not stated");
        doubts.push(format!("the job's status is `{status}`, not `succeeded`"));
    }
    match asked {
        Asked::Gate(gate) => doubts.extend(answer_doubts(verdict, gate)),
        Asked::Policy(name) if verdict.policy.as_deref() != Some(name) => doubts.push(format!(
            "it answers policy {}, not the `{name}` asked",
            verdict
                .policy
                .as_deref()
                .map_or("none".into(), |p| format!("`{p}`"))
        )),
        Asked::Policy(_) => {}
    }
    doubts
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
            fmt_num(c),
            fmt_num(min)
        ));
    }
    let allowed = gate.requirements.allowed();
    for a in v.assumptions.iter().filter(|a| !allowed.contains(a)) {
        doubts.push(format!("it assumes `{a}`, which the gate does not allow"));
    }
    for s in &gate.requirements.settings {
        let name = format!("config.{}", s.key);
        if !v
            .requirements
            .iter()
            .any(|r| r.requirement == name && r.met)
        {
            doubts.push(format!("it reports no met requirement `{name}`"));
        }
    }
    doubts
}
