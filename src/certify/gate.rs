//! Deployment gates: does a certificate's metric meet its target?
//!
//! A gate names a metric of the certificate JSON by its dot path (`value_risk.bound`,
//! `policy.failure_rate_upper_bound`, `baselines.constant.bound`) and a target: a maximum
//! (`value <= max` passes) or a minimum (`value >= min` passes). A metric that resolves to an
//! object with a numeric `value` field (the policy statements) is read through `.value`; a
//! numeric array index is a path segment too (`value_risk.portions.0.b_t`).
//!
//! The answer is a [`GateVerdict`], the `Verdict` JSON of the service's `/gate` routes and of
//! `riskcert gate --json`: `pass`, `fail`, or `inconclusive`. Anything that prevents a
//! comparison — a missing, null or non-numeric metric, a job that has not produced a
//! certificate — is inconclusive, and inconclusive never passes.
//!
//! Everything here is synchronous and does no I/O: the service, the `certify --gate` option
//! and the `gate` subcommand's client share it.

use std::fmt;

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// What a metric is compared against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// Passes when `value <= max`.
    Max(f64),
    /// Passes when `value >= min`.
    Min(f64),
}

impl Target {
    /// The target from the `max` / `min` query parameters: exactly one of them, a finite
    /// number. Errors name the parameter that is wrong.
    pub fn parse_query(max: Option<&str>, min: Option<&str>) -> Result<Target, String> {
        match (max, min) {
            (Some(_), Some(_)) => Err("give exactly one of `max` and `min`, not both".to_string()),
            (None, None) => {
                Err("missing target: give exactly one of `max` and `min` (a number)".to_string())
            }
            (Some(s), None) => parse_number("max", s).map(Target::Max),
            (None, Some(s)) => parse_number("min", s).map(Target::Min),
        }
    }

    /// The target's number.
    pub fn value(self) -> f64 {
        match self {
            Target::Max(x) | Target::Min(x) => x,
        }
    }

    /// `"max"` or `"min"`: the Verdict's `comparison` field and the query parameter's name.
    pub fn comparison(self) -> &'static str {
        match self {
            Target::Max(_) => "max",
            Target::Min(_) => "min",
        }
    }

    /// Whether `value` meets the target (`value <= max`, resp. `value >= min`).
    pub fn passes(self, value: f64) -> bool {
        match self {
            Target::Max(t) => value <= t,
            Target::Min(t) => value >= t,
        }
    }

    /// Room left: `max − value`, resp. `value − min`; positive (or zero) means passing.
    pub fn margin(self, value: f64) -> f64 {
        match self {
            Target::Max(t) => t - value,
            Target::Min(t) => value - t,
        }
    }

    /// The condition as text, e.g. `≤ 0.05`.
    fn describe(self) -> String {
        match self {
            Target::Max(t) => format!("≤ {}", fmt_num(t)),
            Target::Min(t) => format!("≥ {}", fmt_num(t)),
        }
    }
}

fn parse_number(name: &str, s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        Ok(_) => Err(format!("`{name}` must be a finite number, got {s:?}")),
        Err(_) => Err(format!("`{name}` must be a number, got {s:?}")),
    }
}

/// The outcome of a gate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// The metric meets its target.
    Pass,
    /// The metric does not meet its target.
    Fail,
    /// No comparison was possible (missing metric, unfinished or failed job); never a pass.
    Inconclusive,
}

impl Verdict {
    /// `"pass"`, `"fail"` or `"inconclusive"`, as in the JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Pass => "pass",
            Verdict::Fail => "fail",
            Verdict::Inconclusive => "inconclusive",
        }
    }

    /// The exit code of `riskcert gate` and `riskcert certify --gate`: 0 pass, 1 fail,
    /// 2 inconclusive.
    pub fn exit_code(self) -> u8 {
        match self {
            Verdict::Pass => 0,
            Verdict::Fail => 1,
            Verdict::Inconclusive => 2,
        }
    }
}

impl fmt::Display for Verdict {
    /// Upper case (`PASS`, `FAIL`, `INCONCLUSIVE`), as in the CLI's one-line answer.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Verdict::Pass => "PASS",
            Verdict::Fail => "FAIL",
            Verdict::Inconclusive => "INCONCLUSIVE",
        })
    }
}

/// The Verdict JSON: the outcome, the numbers compared, and a sentence saying why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateVerdict {
    /// Pass, fail or inconclusive.
    pub verdict: Verdict,
    /// The metric's dot path, as asked.
    pub metric: String,
    /// The metric's value; `null` when it could not be read.
    pub value: Option<f64>,
    /// The target's number.
    pub target: f64,
    /// `"max"` or `"min"`.
    pub comparison: String,
    /// `target − value` for max, `value − target` for min (positive = passing with room);
    /// `null` without a value.
    pub margin: Option<f64>,
    /// A plain sentence saying why.
    pub reason: String,
    /// The certificate's id, when known.
    pub certificate_id: Option<String>,
    /// The job's id, when known.
    pub job_id: Option<String>,
    /// The job's status (`queued`, `running`, `succeeded`, `failed`, `cancelled`), when the
    /// gate was asked about a job.
    pub job_status: Option<String>,
}

impl GateVerdict {
    /// The CLI's one-line answer: `VERDICT: reason`.
    pub fn line(&self) -> String {
        format!("{}: {}", self.verdict, self.reason)
    }

    /// An inconclusive verdict with `reason` (never pass).
    pub fn inconclusive(metric: &str, target: Target, reason: String) -> Self {
        GateVerdict {
            verdict: Verdict::Inconclusive,
            metric: metric.to_string(),
            value: None,
            target: target.value(),
            comparison: target.comparison().to_string(),
            margin: None,
            reason,
            certificate_id: None,
            job_id: None,
            job_status: None,
        }
    }
}

/// Compare the certificate's `metric` (a dot path) with `target`.
///
/// Pass iff the value is `<= max` (resp. `>= min`), equality included. A missing, null,
/// non-numeric or non-finite metric is inconclusive, with a reason naming the metric (and the
/// certificate's note about it, when `notes` or `policy.notes` has one). `certificate_id` and
/// `job_id` are the certificate's `id` and `job_id`, when present.
pub fn evaluate(certificate: &Value, metric: &str, target: Target) -> GateVerdict {
    let mut verdict = evaluate_value(certificate, metric, target);
    verdict.certificate_id = string_field(certificate, "id");
    verdict.job_id = string_field(certificate, "job_id");
    verdict
}

fn string_field(v: &Value, key: &str) -> Option<String> {
    v.get(key).and_then(Value::as_str).map(str::to_string)
}

fn evaluate_value(certificate: &Value, metric: &str, target: Target) -> GateVerdict {
    if !target.value().is_finite() {
        return GateVerdict::inconclusive(
            metric,
            target,
            format!(
                "the target {} {} is not a finite number",
                target.comparison(),
                target.value()
            ),
        );
    }
    let value = match read_metric(certificate, metric) {
        Ok(v) => v,
        Err(why) => {
            let mut reason = format!("{metric} {why}; a metric that cannot be read never passes");
            if let Some(note) = note_about(certificate, metric) {
                reason.push_str(&format!(" (the certificate notes: {note})"));
            }
            return GateVerdict::inconclusive(metric, target, reason);
        }
    };
    let margin = target.margin(value);
    let pass = target.passes(value);
    let (v_text, t_text) = fmt_pair(value, target.value());
    let reason = match (target, pass) {
        (Target::Max(_), true) => format!(
            "{metric} = {v_text} ≤ {t_text} (margin {})",
            fmt_num(margin)
        ),
        (Target::Min(_), true) => format!(
            "{metric} = {v_text} ≥ {t_text} (margin {})",
            fmt_num(margin)
        ),
        (Target::Max(_), false) => format!(
            "{metric} = {v_text} > {t_text}: over the maximum by {}",
            fmt_num(-margin)
        ),
        (Target::Min(_), false) => format!(
            "{metric} = {v_text} < {t_text}: under the minimum by {}",
            fmt_num(-margin)
        ),
    };
    GateVerdict {
        verdict: if pass { Verdict::Pass } else { Verdict::Fail },
        metric: metric.to_string(),
        value: Some(value),
        target: target.value(),
        comparison: target.comparison().to_string(),
        margin: Some(margin),
        reason,
        certificate_id: None,
        job_id: None,
        job_status: None,
    }
}

/// The metric's number, or a phrase saying why there is none ("is absent from the
/// certificate", "is null", …), to follow the metric's name.
fn read_metric(certificate: &Value, metric: &str) -> Result<f64, String> {
    if metric.is_empty() || metric.split('.').any(str::is_empty) {
        return Err("is not a valid dot path (e.g. value_risk.bound)".to_string());
    }
    let mut current = certificate;
    let mut walked = Vec::new();
    for segment in metric.split('.') {
        let next = match current {
            Value::Object(map) => map.get(segment),
            Value::Array(items) => segment.parse::<usize>().ok().and_then(|i| items.get(i)),
            _ => None,
        };
        match next {
            Some(v) => current = v,
            None if walked.is_empty() => {
                return Err("is absent from the certificate".to_string());
            }
            None => {
                return Err(format!(
                    "is absent from the certificate ({} has no `{segment}`)",
                    walked.join(".")
                ));
            }
        }
        walked.push(segment);
    }
    if let Value::Object(map) = current {
        match map.get("value") {
            Some(v) => current = v,
            None => return Err("is an object without a numeric `value`".to_string()),
        }
    }
    match current {
        Value::Number(n) => match n.as_f64() {
            Some(x) if x.is_finite() => Ok(x),
            _ => Err(format!("is {n}, not a finite number")),
        },
        Value::Null => Err("is null (not computed for this certificate)".to_string()),
        Value::String(s) => Err(format!("is the string {s:?}, not a number")),
        Value::Bool(b) => Err(format!("is {b}, not a number")),
        Value::Array(_) => Err("is a list, not a number".to_string()),
        Value::Object(_) => Err("is an object, not a number".to_string()),
    }
}

/// The first note of `notes` or `policy.notes` about `metric`: one naming its full path, or
/// failing that its last segment (the one before a trailing `value`) as a whole word.
fn note_about<'a>(certificate: &'a Value, metric: &str) -> Option<&'a str> {
    let notes: Vec<&str> = [
        certificate.get("notes"),
        certificate.get("policy").and_then(|p| p.get("notes")),
    ]
    .into_iter()
    .flatten()
    .filter_map(Value::as_array)
    .flatten()
    .filter_map(Value::as_str)
    .collect();
    let segments: Vec<&str> = metric.split('.').filter(|s| !s.is_empty()).collect();
    let key = match segments.as_slice() {
        [.., key, "value"] => *key,
        [.., key] => *key,
        [] => return None,
    };
    notes
        .iter()
        .find(|n| contains_word(n, metric))
        .or_else(|| notes.iter().find(|n| contains_word(n, key)))
        .copied()
}

/// Whether `word` occurs in `text` not as part of a longer identifier.
fn contains_word(text: &str, word: &str) -> bool {
    if word.is_empty() {
        return false;
    }
    let ident = |c: char| c.is_alphanumeric() || c == '_';
    text.match_indices(word).any(|(i, _)| {
        let before = text[..i].chars().next_back();
        let after = text[i + word.len()..].chars().next();
        !before.is_some_and(ident) && !after.is_some_and(ident)
    })
}

/// The verdict for a job that has no certificate to read: inconclusive, never pass.
///
/// `job_status` is the job's status (`queued`, `running`, `failed`, `cancelled`, …) and
/// `error` the job's error message, if any.
pub fn not_finished(
    metric: &str,
    target: Target,
    job_id: &str,
    job_status: &str,
    error: Option<&str>,
) -> GateVerdict {
    let tail = "a certificate that does not exist yet never passes";
    let reason = match (job_status, error) {
        ("queued", _) => format!("job {job_id} is queued; {tail}"),
        ("running", _) => format!("job {job_id} is running; {tail}"),
        ("failed", Some(e)) => format!("job {job_id} failed ({e}); it has no certificate to pass"),
        ("failed", None) => format!("job {job_id} failed; it has no certificate to pass"),
        ("cancelled", _) => format!("job {job_id} was cancelled; it has no certificate to pass"),
        ("succeeded", _) => format!("job {job_id} succeeded but has no certificate; {tail}"),
        (other, Some(e)) => format!("job {job_id} is {other} ({e}); {tail}"),
        (other, None) => format!("job {job_id} is {other}; {tail}"),
    };
    let mut verdict = GateVerdict::inconclusive(metric, target, reason);
    verdict.job_id = Some(job_id.to_string());
    verdict.job_status = Some(job_status.to_string());
    verdict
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

impl fmt::Display for Target {
    /// `≤ X` or `≥ X`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.describe())
    }
}

/// A number for a sentence: six significant digits, trailing zeros dropped, exponent notation
/// outside [1e-4, 1e9).
fn fmt_num(x: f64) -> String {
    if x == 0.0 {
        return "0".to_string();
    }
    if !x.is_finite() {
        return x.to_string();
    }
    let exp = x.abs().log10().floor();
    if !(-4.0..9.0).contains(&exp) {
        let s = format!("{x:.5e}");
        return match s.split_once('e') {
            Some((mantissa, e)) if mantissa.contains('.') => {
                format!(
                    "{}e{e}",
                    mantissa.trim_end_matches('0').trim_end_matches('.')
                )
            }
            _ => s,
        };
    }
    let decimals = (5.0 - exp).max(0.0) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Value and target for a sentence; in full when the short forms would look equal.
fn fmt_pair(value: f64, target: f64) -> (String, String) {
    let (v, t) = (fmt_num(value), fmt_num(target));
    if v == t && value != target {
        (value.to_string(), target.to_string())
    } else {
        (v, t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_read_well() {
        assert_eq!(fmt_num(0.0312), "0.0312");
        assert_eq!(fmt_num(0.05 - 0.0312), "0.0188");
        assert_eq!(fmt_num(500000.0), "500000");
        assert_eq!(fmt_num(-2.5), "-2.5");
        assert_eq!(fmt_num(1e-6), "1e-6");
        assert_eq!(fmt_num(0.816008292044702), "0.816008");
        assert_eq!(fmt_pair(0.05000000001, 0.05).1, "0.05");
        assert_ne!(fmt_pair(0.05000000001, 0.05).0, "0.05");
    }

    #[test]
    fn words_are_whole() {
        assert!(contains_word(
            "x return_lower_bound and",
            "return_lower_bound"
        ));
        assert!(!contains_word("the bounds", "bound"));
        assert!(!contains_word("upper_bound", "bound"));
    }
}
