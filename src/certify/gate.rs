//! Deployment gates: does a statement of a certificate meet its target, with the trust the
//! operator asks for?
//!
//! A gate names a **statement** of the certificate by its dot path and a target: an upper
//! bound (`value_risk.bound`, `policy.failure_rate_upper_bound`, …) against a maximum
//! (`value <= max` passes), a lower bound (`policy.return_lower_bound`, …) against a minimum
//! (`value >= min` passes). [`STATEMENTS`] lists what can be gated; anything else — an
//! estimate (`value_risk.test`, `…train`, `…empirical`), a setting, an unknown path, a lower
//! bound under a maximum — is refused when the gate is made ([`Gate::new`]), before any
//! certificate is read: a gate on a number that is not a bound certifies nothing.
//!
//! A gate carries [`Requirements`]: the statement's confidence must be at least
//! `min_confidence` (default 0.95), the certificate may assume only `iid_episodes` and what
//! the gate allows (`allow=iid_transitions`), and required settings of its resolved `config`
//! must have the given values (`require=loss.clip:500000`). A certificate that does not meet
//! a requirement is `inconclusive` with the reason, never `pass`: the submitter chooses δ,
//! the clip and the sample unit, the gate's operator decides which choices it trusts.
//! Operators can name gates in a file ([`GatePolicies`], `riskcert serve --gate-policies`).
//!
//! The answer is a [`GateVerdict`], the `Verdict` JSON of the service's `/gate` routes and of
//! `riskcert gate --json`: `pass`, `fail`, or `inconclusive`, with the statement's confidence,
//! the certificate's assumptions and each requirement's result. Anything that prevents a
//! comparison — a statement absent from this certificate, a job without a certificate — is
//! inconclusive, and inconclusive never passes.
//!
//! Everything here is synchronous and does no I/O: the service, the `certify --gate` option
//! and the `gate` subcommand's client share it; the client also checks a received pass
//! against what it asked ([`trust`]).

pub mod policies;
pub mod request;
pub mod requirements;
pub mod trust;

use std::fmt;

use serde::{Deserialize, Serialize};
use serde_json::Value;

pub use policies::{GatePolicies, GatePolicy};
pub use request::{GateRequest, GateSpec, parse_condition, parse_gate};
pub use requirements::{RequirementResult, Requirements};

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

/// The Verdict JSON: the outcome, the numbers compared, the trust behind them, and a
/// sentence saying why.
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
    /// `null` when there was no comparison (no value, or a requirement not met).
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
    /// The probability with which the statement holds, as the certificate states it
    /// (`value_risk.confidence`, a statement's `confidence`, else 1 − its `delta`); `null`
    /// without a certificate or when it states none.
    #[serde(default)]
    pub confidence: Option<f64>,
    /// The certificate's `assumes` (empty without a certificate).
    #[serde(default)]
    pub assumptions: Vec<String>,
    /// Each requirement of the gate checked against the certificate (empty without one).
    #[serde(default)]
    pub requirements: Vec<RequirementResult>,
    /// The named gate policy that supplied metric, target and requirements, if any.
    #[serde(default)]
    pub policy: Option<String>,
}

impl GateVerdict {
    /// The CLI's one-line answer: `VERDICT: reason`, the reason [`printable`] (it may come
    /// from a server).
    pub fn line(&self) -> String {
        format!("{}: {}", self.verdict, printable(&self.reason))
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
            confidence: None,
            assumptions: Vec::new(),
            requirements: Vec::new(),
            policy: None,
        }
    }
}

/// Which side of its quantity a statement bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// An upper bound: gated with `max`.
    Upper,
    /// A lower bound: gated with `min`.
    Lower,
}

impl Side {
    /// `"upper"` or `"lower"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Side::Upper => "upper",
            Side::Lower => "lower",
        }
    }

    /// The target parameter that goes with this side: `max` for an upper bound.
    pub fn comparison(self) -> &'static str {
        match self {
            Side::Upper => "max",
            Side::Lower => "min",
        }
    }
}

/// Where the confidence of a statement is stated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfidenceFrom {
    /// A number at this dot path of the certificate (`value_risk.confidence` = 1 − δ − δ_mc).
    Path(&'static str),
    /// The statement object's own `confidence`, else 1 − its `delta`.
    Own,
}

/// A statement of the certificate that a gate may compare with a target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Statement {
    /// Its dot path (a number, or an object with a numeric `value`).
    pub metric: &'static str,
    /// Upper or lower bound.
    pub side: Side,
    /// Where its confidence is read.
    pub confidence: ConfidenceFrom,
}

const VALUE_RISK_CONFIDENCE: ConfidenceFrom = ConfidenceFrom::Path("value_risk.confidence");

/// Every gateable statement. `value_risk.bound` is B_T on the clip-normalized \[0,1\] scale
/// and `bound_raw` = B_T·C; both hold with probability ≥ `value_risk.confidence`. The policy
/// and comparison statements are objects `{value, delta, confidence?, …}`, each holding with
/// probability ≥ `confidence` (1 − `delta` where the certificate predates `confidence`).
pub const STATEMENTS: &[Statement] = &[
    Statement {
        metric: "value_risk.bound",
        side: Side::Upper,
        confidence: VALUE_RISK_CONFIDENCE,
    },
    Statement {
        metric: "value_risk.bound_raw",
        side: Side::Upper,
        confidence: VALUE_RISK_CONFIDENCE,
    },
    Statement {
        metric: "policy.failure_rate_upper_bound",
        side: Side::Upper,
        confidence: ConfidenceFrom::Own,
    },
    Statement {
        metric: "policy.cvar_upper_bound",
        side: Side::Upper,
        confidence: ConfidenceFrom::Own,
    },
    Statement {
        metric: "policy.return_lower_bound",
        side: Side::Lower,
        confidence: ConfidenceFrom::Own,
    },
    Statement {
        metric: "policy.return_upper_bound",
        side: Side::Upper,
        confidence: ConfidenceFrom::Own,
    },
    Statement {
        metric: "comparison.return_difference_lower_bound",
        side: Side::Lower,
        confidence: ConfidenceFrom::Own,
    },
    Statement {
        metric: "comparison.failure_rate_difference_upper_bound",
        side: Side::Upper,
        confidence: ConfidenceFrom::Own,
    },
];

/// The statement a metric names: its path as in [`STATEMENTS`], or an object statement's
/// path followed by `.value`.
pub fn statement(metric: &str) -> Option<&'static Statement> {
    let find = |m: &str| STATEMENTS.iter().find(|s| s.metric == m);
    find(metric).or_else(|| {
        metric
            .strip_suffix(".value")
            .and_then(find)
            .filter(|s| s.confidence == ConfidenceFrom::Own)
    })
}

/// Check that `metric` is a statement that `target` can be compared with: an upper bound
/// with `max`, a lower bound with `min`. The error names the metric and says what to use.
pub fn check_metric(metric: &str, target: Target) -> Result<&'static Statement, String> {
    let Some(s) = statement(metric) else {
        let list: Vec<String> = STATEMENTS
            .iter()
            .map(|s| format!("{} ({})", s.metric, s.side.comparison()))
            .collect();
        return Err(format!(
            "metric `{metric}` is not a statement of the certificate (a gate compares a bound \
             that holds with a stated confidence, not an estimate or a setting); gateable \
             statements: {}",
            list.join(", ")
        ));
    };
    match (s.side, target) {
        (Side::Upper, Target::Max(_)) | (Side::Lower, Target::Min(_)) => Ok(s),
        (side, _) => {
            let (article, beyond) = match side {
                Side::Upper => ("an upper", "above a minimum"),
                Side::Lower => ("a lower", "under a maximum"),
            };
            Err(format!(
                "metric `{metric}` is {article} bound: gate it with `{}`, not `{}` ({article} \
                 bound {beyond} says nothing about the quantity)",
                side.comparison(),
                target.comparison(),
            ))
        }
    }
}

/// A checked gate: a statement, a target and the requirements on the certificate.
#[derive(Debug, Clone, PartialEq)]
pub struct Gate {
    /// The metric as asked (a [`STATEMENTS`] path, possibly with `.value`).
    pub metric: String,
    /// The statement it names.
    pub statement: &'static Statement,
    /// The target.
    pub target: Target,
    /// What the certificate must meet besides the target.
    pub requirements: Requirements,
    /// The named policy it comes from, if any.
    pub policy: Option<String>,
    /// The `env_id` whose override of that policy it is, if any.
    pub policy_env: Option<String>,
}

impl Gate {
    /// A gate on `metric` (checked by [`check_metric`]) with a finite `target`.
    pub fn new(metric: &str, target: Target, requirements: Requirements) -> Result<Gate, String> {
        if !target.value().is_finite() {
            return Err(format!(
                "`{}` must be a finite number, got {}",
                target.comparison(),
                target.value()
            ));
        }
        let statement = check_metric(metric, target)?;
        Ok(Gate {
            metric: metric.to_string(),
            statement,
            target,
            requirements,
            policy: None,
            policy_env: None,
        })
    }

    /// Compare the certificate's statement with the target, under the requirements.
    ///
    /// Pass iff every requirement is met and the value is `<= max` (resp. `>= min`),
    /// equality included. A requirement not met is inconclusive (the value is reported, the
    /// margin is not); so is a statement that is absent, null or not a finite number, with
    /// a reason naming it (and the certificate's note about it, when `notes` or
    /// `policy.notes` has one). `certificate_id` and `job_id` are the certificate's `id`
    /// and `job_id`, when present.
    pub fn evaluate(&self, certificate: &Value) -> GateVerdict {
        let mut verdict = self.blank(String::new());
        verdict.certificate_id = string_field(certificate, "id");
        verdict.job_id = string_field(certificate, "job_id");
        verdict.assumptions = requirements::assumptions_of(certificate).unwrap_or_default();
        verdict.confidence = confidence_of(certificate, self.statement);
        verdict.requirements =
            self.requirements
                .check(certificate, &self.metric, verdict.confidence);
        let unmet: Vec<&str> = verdict
            .requirements
            .iter()
            .filter(|r| !r.met)
            .map(|r| r.detail.as_str())
            .collect();
        let metric = &self.metric;
        let value = match read_metric(certificate, metric) {
            Ok(v) => v,
            Err(why) => {
                let mut reason =
                    format!("{metric} {why}; a statement that cannot be read never passes");
                if let Some(note) = note_about(certificate, metric) {
                    reason.push_str(&format!(" (the certificate notes: {note})"));
                }
                verdict.reason = self.with_policy(reason);
                return verdict;
            }
        };
        verdict.value = Some(value);
        let v_text = fmt_pair(value, self.target.value()).0;
        if !unmet.is_empty() {
            verdict.reason = self.with_policy(format!(
                "{metric} = {v_text}, but the certificate does not meet the gate's \
                 requirements: {}; a certificate that does not meet them never passes",
                unmet.join("; ")
            ));
            return verdict;
        }
        let margin = self.target.margin(value);
        let pass = self.target.passes(value);
        verdict.verdict = if pass { Verdict::Pass } else { Verdict::Fail };
        verdict.margin = Some(margin);
        let (v_text, t_text) = fmt_pair(value, self.target.value());
        let compared = match (self.target, pass) {
            (Target::Max(_), true) => format!("{v_text} ≤ {t_text} (margin {})", fmt_num(margin)),
            (Target::Min(_), true) => format!("{v_text} ≥ {t_text} (margin {})", fmt_num(margin)),
            (Target::Max(_), false) => format!(
                "{v_text} > {t_text}: over the maximum by {}",
                fmt_num(-margin)
            ),
            (Target::Min(_), false) => format!(
                "{v_text} < {t_text}: under the minimum by {}",
                fmt_num(-margin)
            ),
        };
        let trust = format!(
            "with confidence {}, assuming {}",
            verdict.confidence.map_or_else(|| "?".into(), fmt_at_most),
            verdict.assumptions.join(" and ")
        );
        verdict.reason = self.with_policy(format!("{metric} = {compared}, {trust}"));
        verdict
    }

    /// The verdict for a job that has no certificate to read: inconclusive, never pass.
    ///
    /// `job_status` is the job's status (`queued`, `running`, `failed`, `cancelled`, …) and
    /// `error` the job's error message, if any.
    pub fn not_finished(&self, job_id: &str, job_status: &str, error: Option<&str>) -> GateVerdict {
        let tail = "a certificate that does not exist yet never passes";
        let reason = match (job_status, error) {
            ("queued", _) => format!("job {job_id} is queued; {tail}"),
            ("running", _) => format!("job {job_id} is running; {tail}"),
            ("failed", Some(e)) => {
                format!("job {job_id} failed ({e}); it has no certificate to pass")
            }
            ("failed", None) => format!("job {job_id} failed; it has no certificate to pass"),
            ("cancelled", _) => {
                format!("job {job_id} was cancelled; it has no certificate to pass")
            }
            ("succeeded", _) => format!("job {job_id} succeeded but has no certificate; {tail}"),
            (other, Some(e)) => format!("job {job_id} is {other} ({e}); {tail}"),
            (other, None) => format!("job {job_id} is {other}; {tail}"),
        };
        let mut verdict = self.blank(self.with_policy(reason));
        verdict.job_id = Some(job_id.to_string());
        verdict.job_status = Some(job_status.to_string());
        verdict
    }

    /// An inconclusive verdict of this gate with `reason` (e.g. an unknown certificate).
    pub fn blank(&self, reason: String) -> GateVerdict {
        let mut verdict = GateVerdict::inconclusive(&self.metric, self.target, reason);
        verdict.policy = self.policy.clone();
        verdict
    }

    fn with_policy(&self, reason: String) -> String {
        match (&self.policy, &self.policy_env) {
            (Some(p), Some(env)) => format!("{reason} (gate policy {p}, env_id {env})"),
            (Some(p), None) => format!("{reason} (gate policy {p})"),
            _ => reason,
        }
    }
}

/// [`Gate::evaluate`] with the default requirements (confidence ≥ 0.95, i.i.d. episodes
/// only, no required settings). A metric that [`check_metric`] refuses, or a non-finite
/// target, gives an inconclusive verdict with the refusal as its reason (never a pass).
pub fn evaluate(certificate: &Value, metric: &str, target: Target) -> GateVerdict {
    match Gate::new(metric, target, Requirements::default()) {
        Ok(gate) => gate.evaluate(certificate),
        Err(why) => {
            let mut v = GateVerdict::inconclusive(metric, target, why);
            v.certificate_id = string_field(certificate, "id");
            v.job_id = string_field(certificate, "job_id");
            v
        }
    }
}

fn string_field(v: &Value, key: &str) -> Option<String> {
    v.get(key).and_then(Value::as_str).map(str::to_string)
}

/// The statement's confidence as the certificate states it, when it is a number in \[0, 1\].
fn confidence_of(certificate: &Value, statement: &Statement) -> Option<f64> {
    let c = match statement.confidence {
        ConfidenceFrom::Path(p) => walk(certificate, p).ok()?.as_f64()?,
        ConfidenceFrom::Own => {
            let object = walk(certificate, statement.metric).ok()?;
            match object.get("confidence").and_then(Value::as_f64) {
                Some(c) => c,
                None => 1.0 - object.get("delta")?.as_f64()?,
            }
        }
    };
    (0.0..=1.0).contains(&c).then_some(c)
}

/// The value at a dot path (object keys, array indices), or a phrase saying where the path
/// stops, to follow the path's name.
pub(crate) fn walk<'a>(root: &'a Value, path: &str) -> Result<&'a Value, String> {
    if path.is_empty() || path.split('.').any(str::is_empty) {
        return Err("is not a valid dot path (e.g. value_risk.bound)".to_string());
    }
    let mut current = root;
    let mut walked = Vec::new();
    for segment in path.split('.') {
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
    Ok(current)
}

/// The metric's number, or a phrase saying why there is none ("is absent from the
/// certificate", "is null", …), to follow the metric's name. An object is read through its
/// `value`.
fn read_metric(certificate: &Value, metric: &str) -> Result<f64, String> {
    let mut current = walk(certificate, metric)?;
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

impl fmt::Display for Target {
    /// `≤ X` or `≥ X`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.describe())
    }
}

/// `text` with every control character escaped (`\u{1b}`, `\n`), so what a server sends
/// cannot move the cursor, clear a terminal or start a line of its own in a CI log.
pub fn printable(text: &str) -> String {
    text.chars()
        .map(|c| match c.is_control() {
            true => c.escape_default().to_string(),
            false => c.to_string(),
        })
        .collect()
}

/// A number for a sentence: six significant digits, trailing zeros dropped, exponent notation
/// outside [1e-4, 1e9).
pub(crate) fn fmt_num(x: f64) -> String {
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

/// A confidence for a sentence: [`fmt_num`]'s short form where it reads as `x` or less (to
/// the gates' `CONFIDENCE_SLACK`, so that 0.05 − 2.5e-17
/// reads 0.05), else `x`'s shortest exact digits, so that a sentence never states more
/// confidence than the certificate (re-probe: 0.999999876544 read "with confidence 1").
pub(crate) fn fmt_at_most(x: f64) -> String {
    let s = fmt_num(x);
    if s.parse::<f64>()
        .is_ok_and(|v| v <= x + requirements::CONFIDENCE_SLACK)
    {
        return s;
    }
    crate::certify::show::shortest(x)
}

/// A setting for a sentence as given: [`fmt_num`]'s short form where it reads as `x`, else
/// `x`'s shortest exact digits (re-probe: min_confidence 0.9999999 read "1").
pub(crate) fn fmt_exact(x: f64) -> String {
    let s = fmt_num(x);
    if s.parse::<f64>().is_ok_and(|v| v == x) {
        s
    } else {
        crate::certify::show::shortest(x)
    }
}

/// Value and target for a sentence; in full when the short forms would look equal.
pub(crate) fn fmt_pair(value: f64, target: f64) -> (String, String) {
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
        // A confidence never reads higher than it is; a setting reads as given.
        assert_eq!(fmt_at_most(0.999999876544), "0.999999876544");
        assert_eq!(fmt_at_most(0.05 - 2.5e-17), "0.05");
        assert_eq!(fmt_at_most(0.965), "0.965");
        assert_eq!(fmt_at_most(0.9999996), "0.9999996");
        assert_eq!(fmt_exact(0.9999999), "0.9999999");
        assert_eq!(fmt_exact(0.95), "0.95");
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
