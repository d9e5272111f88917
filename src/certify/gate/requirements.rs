//! What a gate requires of a certificate besides its number: a minimum confidence of the
//! statement, the assumptions it may rest on, and settings it must have been made with.
//!
//! The submitter chooses every setting of a certificate (δ, the clip, the sample unit); the
//! requirements are how the operator of a gate says which choices it trusts. A certificate
//! that does not meet one is `inconclusive` with the reason, never `pass`.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::{fmt_at_most, fmt_exact, fmt_num};

/// The confidence a gate asks for unless told otherwise.
pub const DEFAULT_MIN_CONFIDENCE: f64 = 0.95;

/// The assumption every statement of a certificate rests on; every gate allows it.
pub const BASE_ASSUMPTION: &str = "iid_episodes";

/// Every assumption a certificate can rest on (its schema's `assumes` values): i.i.d.
/// episodes; i.i.d. transitions (`sample_unit=transition`); episodes that repeat another
/// step for step being independent draws that coincided, not copies
/// (`repeated_episodes=independent`); the file's episode order being the collection order,
/// chosen without looking at outcomes (`episode_order=given`); the key the order was drawn
/// under having been chosen without looking at outcomes (`order_key` given in the settings:
/// `riskcert certify` reproducing a certificate, or a key tried among others).
pub const ASSUMPTIONS: [&str; 5] = [
    BASE_ASSUMPTION,
    "iid_transitions",
    "independent_repeats",
    "given_order",
    "chosen_order_key",
];

/// A certificate id as the service stores it: a UUID in any spelling RFC 9562 allows (upper
/// case, without hyphens, braced, `urn:uuid:`) as its lowercase hyphenated form, anything
/// else trimmed. `POST /jobs?incumbent=`, the gate routes and `riskcert gate --incumbent`
/// read ids through it, so one id is one id everywhere (re-probe: an upper-case id was a 404
/// on one route and inconclusive on another).
pub fn certificate_id(raw: &str) -> String {
    let raw = raw.trim();
    match uuid::Uuid::try_parse(raw) {
        Ok(u) => u.hyphenated().to_string(),
        Err(_) => raw.to_string(),
    }
}

/// The most characters of a trusted incumbent's certificate id (a service id has 36).
const MAX_INCUMBENT_CHARS: usize = 200;

/// Slack for rounding when a confidence is compared with `min_confidence`: 1 − 0.025 − 0.01
/// is 0.965 up to one unit in the last place, and a gate asking for 0.965 means it.
pub(super) const CONFIDENCE_SLACK: f64 = 1e-12;

/// A gate's requirements on a certificate.
#[derive(Debug, Clone, PartialEq)]
pub struct Requirements {
    /// The statement's confidence must be at least this (default 0.95).
    pub min_confidence: f64,
    /// Assumptions allowed besides [`BASE_ASSUMPTION`] (default none, so a certificate that
    /// assumes `iid_transitions` is refused unless the gate allows it).
    pub allow: BTreeSet<String>,
    /// Settings of the certificate's resolved `config` that must have these values.
    pub settings: Vec<RequiredSetting>,
    /// Certificate ids one of which a comparison's incumbent (`incumbent_id`) must be: the
    /// submitter names the incumbent of a job, so a gate on a comparison says which
    /// incumbents it trusts (empty: the gate names none; see [`Requirements::incumbent_rule`]).
    pub incumbents: BTreeSet<String>,
}

impl Default for Requirements {
    fn default() -> Self {
        Requirements {
            min_confidence: DEFAULT_MIN_CONFIDENCE,
            allow: BTreeSet::new(),
            settings: Vec::new(),
            incumbents: BTreeSet::new(),
        }
    }
}

/// One required setting: `config.<key>` must equal `value` (numbers compared as numbers).
#[derive(Debug, Clone, PartialEq)]
pub struct RequiredSetting {
    /// Dot path inside `config`, without the `config.` prefix (e.g. `loss.clip`).
    pub key: String,
    /// The value it must have.
    pub value: Value,
}

/// One requirement checked against one certificate, as the Verdict JSON reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RequirementResult {
    /// `min_confidence`, `assumptions`, `config.<key>` for a required setting, or
    /// `incumbent`.
    pub requirement: String,
    /// What the gate asks for: the minimum confidence, the allowed assumptions, the value.
    pub required: Value,
    /// What the certificate has (`null` when it states nothing).
    pub actual: Value,
    /// Whether the certificate meets it.
    pub met: bool,
    /// A phrase saying so, e.g. `confidence 0.05 < min_confidence 0.95`.
    pub detail: String,
}

impl Requirements {
    /// Every assumption the gate allows, [`BASE_ASSUMPTION`] included, sorted.
    pub fn allowed(&self) -> Vec<String> {
        let mut all = self.allow.clone();
        all.insert(BASE_ASSUMPTION.to_string());
        all.into_iter().collect()
    }

    /// Set `min_confidence` from text: a number in \[0, 1).
    pub fn set_min_confidence(&mut self, text: &str) -> Result<(), String> {
        match text.trim().parse::<f64>() {
            Ok(c) => self.set_min_confidence_value(c),
            Err(_) => Err(format!(
                "`min_confidence` must be a number in [0, 1), got {text:?}"
            )),
        }
    }

    /// Set `min_confidence`: a number in \[0, 1). No statement holds with probability 1:
    /// at δ = 1e-300 a confidence 1 − δ is 1 in double precision, and a gate asking for 1
    /// passed it (re-probe), so 1 is refused.
    pub fn set_min_confidence_value(&mut self, c: f64) -> Result<(), String> {
        if !(0.0..1.0).contains(&c) {
            return Err(format!(
                "`min_confidence` must be a number in [0, 1), got {}: no statement holds with probability 1",
                crate::certify::show::shortest(c)
            ));
        }
        self.min_confidence = c;
        Ok(())
    }

    /// Allow the assumptions of a comma-separated list (`iid_transitions`).
    pub fn add_allowed(&mut self, list: &str) -> Result<(), String> {
        for name in split_list(list) {
            self.allow_one(name)?;
        }
        Ok(())
    }

    /// Allow one assumption, one of [`ASSUMPTIONS`]: a mistyped name would allow nothing
    /// and leave the gate inconclusive for a reason the operator did not mean.
    pub fn allow_one(&mut self, name: &str) -> Result<(), String> {
        let name = name.trim();
        if !ASSUMPTIONS.contains(&name) {
            let known: Vec<String> = ASSUMPTIONS.iter().map(|a| a.to_string()).collect();
            let hint = crate::certify::config::closest(name, &known)
                .map_or_else(String::new, |k| format!("; did you mean `{k}`?"));
            return Err(format!(
                "`allow`: {name:?} is not an assumption a certificate can rest on{hint} (known: {})",
                ASSUMPTIONS.join(", ")
            ));
        }
        self.allow.insert(name.to_string());
        Ok(())
    }

    /// Trust the incumbents of a comma-separated list of certificate ids: a comparison passes
    /// only against one of them.
    pub fn add_incumbents(&mut self, list: &str) -> Result<(), String> {
        let ids = split_list(list);
        if ids.is_empty() {
            return Err("`incumbent` names no certificate id".into());
        }
        for id in ids {
            self.trust_incumbent(id)?;
        }
        Ok(())
    }

    /// Trust one incumbent, by its certificate id: 1 to 200 characters, none of them a
    /// space, a comma or a control character.
    pub fn trust_incumbent(&mut self, id: &str) -> Result<(), String> {
        let id = id.trim();
        if id.is_empty()
            || id.chars().count() > MAX_INCUMBENT_CHARS
            || id
                .chars()
                .any(|c| c.is_whitespace() || c.is_control() || c == ',')
        {
            return Err(format!(
                "`incumbent`: {:?} is not a certificate id (1 to {MAX_INCUMBENT_CHARS} characters, \
                 no spaces, commas or control characters)",
                id.chars().take(MAX_INCUMBENT_CHARS).collect::<String>()
            ));
        }
        self.incumbents.insert(certificate_id(id));
        Ok(())
    }

    /// Whether these requirements suit a gate on `metric` as a server's gate: a comparison
    /// statement needs the incumbents it trusts (the submitter chooses a job's incumbent, and
    /// one made up to look worse, a copy with its rewards lowered, would pass any
    /// `no-regression` gate), and `incumbent` means nothing for any other statement.
    pub fn incumbent_rule(&self, metric: &str) -> Result<(), String> {
        let comparison = metric.starts_with("comparison.");
        if comparison && self.incumbents.is_empty() {
            return Err(format!(
                "a gate on `{metric}` names the incumbent it trusts: `incumbent` = the \
                 certificate id of the policy deployed now (a job's incumbent is the \
                 submitter's choice, so without it the candidate would be compared with \
                 whatever the submitter picked)"
            ));
        }
        if !comparison && !self.incumbents.is_empty() {
            return Err(format!(
                "`incumbent` applies to comparison statements only, not to `{metric}`"
            ));
        }
        Ok(())
    }

    /// Require the settings of a comma-separated list of `KEY:VALUE` (or `KEY=VALUE`), e.g.
    /// `loss.clip:500000,sample_unit:episode`. A value that reads as JSON is that JSON value
    /// (`500000`, `true`, `[0,4000]`), anything else a string (`episode`).
    pub fn add_required(&mut self, list: &str) -> Result<(), String> {
        for item in split_list(list) {
            let item = item.trim();
            let Some(at) = item.find([':', '=']) else {
                return Err(format!(
                    "`require`: {item:?} is not KEY:VALUE (e.g. loss.clip:500000; a list value \
                     goes in brackets, model.hidden:[64,64])"
                ));
            };
            let (key, text) = (&item[..at], item[at + 1..].trim());
            if text.is_empty() {
                return Err(format!("`require`: {item:?} has no value after the key"));
            }
            let value = serde_json::from_str::<Value>(text)
                .unwrap_or_else(|_| Value::String(text.to_string()));
            self.require_one(key, value)?;
        }
        Ok(())
    }

    /// Require `config.<key> = value`; `key` may start with `config.`, and must be a setting
    /// of the resolved config (a typo is an error naming the closest one).
    pub fn require_one(&mut self, key: &str, value: Value) -> Result<(), String> {
        let key = key.trim();
        let key = key.strip_prefix("config.").unwrap_or(key);
        let word =
            |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !key.split('.').all(word) {
            return Err(format!(
                "`require`: {key:?} is not a setting's dot path (e.g. loss.clip)"
            ));
        }
        if self.settings.iter().any(|s| s.key == key) {
            return Err(format!(
                "`require`: config.{key} is required twice; require each setting once"
            ));
        }
        // A certificate writes every setting out, so null is never a resolved value.
        if value.is_null() {
            return Err(format!(
                "`require`: `{key}` is null; give the value it must have"
            ));
        }
        // A setting no certificate has would leave every verdict inconclusive (a gate
        // policy, a CI step stuck for good): name it now, with the closest known one.
        crate::certify::config::check_setting(key).map_err(|e| format!("`require`: {e}"))?;
        self.settings.push(RequiredSetting {
            key: key.to_string(),
            value,
        });
        Ok(())
    }

    /// Check the certificate against every requirement, in order: confidence, assumptions,
    /// settings. `confidence` is the gated statement's confidence, if the certificate states
    /// one; `metric` names it in the detail.
    pub fn check(
        &self,
        certificate: &Value,
        metric: &str,
        confidence: Option<f64>,
    ) -> Vec<RequirementResult> {
        let mut out = vec![self.check_confidence(metric, confidence)];
        out.push(self.check_assumptions(certificate));
        for s in &self.settings {
            out.push(check_setting(certificate, s));
        }
        if !self.incumbents.is_empty() {
            out.push(self.check_incumbent(certificate));
        }
        out
    }

    fn check_incumbent(&self, certificate: &Value) -> RequirementResult {
        let actual = certificate
            .get("incumbent_id")
            .cloned()
            .unwrap_or(Value::Null);
        let trusted: Vec<&str> = self.incumbents.iter().map(String::as_str).collect();
        let (met, detail) = match actual.as_str() {
            Some(id) if self.incumbents.contains(id) => {
                (true, format!("incumbent {id}: one the gate trusts"))
            }
            Some(id) => (
                false,
                format!(
                    "the certificate's incumbent is {}, not one the gate trusts ({})",
                    super::printable(&id.chars().take(MAX_INCUMBENT_CHARS).collect::<String>()),
                    trusted.join(", ")
                ),
            ),
            None => (
                false,
                format!(
                    "the certificate names no incumbent certificate (`incumbent_id`); the gate \
                     trusts {}",
                    trusted.join(", ")
                ),
            ),
        };
        RequirementResult {
            requirement: "incumbent".into(),
            required: Value::from(trusted),
            actual,
            met,
            detail,
        }
    }

    fn check_confidence(&self, metric: &str, confidence: Option<f64>) -> RequirementResult {
        let min = self.min_confidence;
        let (met, detail) = match confidence {
            Some(c) if c >= min - CONFIDENCE_SLACK => (
                true,
                format!(
                    "confidence {} ≥ min_confidence {}",
                    fmt_at_most(c),
                    fmt_exact(min)
                ),
            ),
            Some(c) => (
                false,
                format!(
                    "confidence {} < min_confidence {}",
                    fmt_at_most(c),
                    fmt_exact(min)
                ),
            ),
            None => (
                false,
                format!(
                    "the certificate states no confidence for {metric} (min_confidence {})",
                    fmt_exact(min)
                ),
            ),
        };
        RequirementResult {
            requirement: "min_confidence".into(),
            required: number(min),
            actual: confidence.map_or(Value::Null, number),
            met,
            detail,
        }
    }

    fn check_assumptions(&self, certificate: &Value) -> RequirementResult {
        let allowed = self.allowed();
        let stated = assumptions_of(certificate);
        let (met, detail) = match &stated {
            None => (
                false,
                "the certificate states no assumptions (`assumes`)".to_string(),
            ),
            Some(list) => {
                let extra: Vec<&String> = list.iter().filter(|a| !allowed.contains(a)).collect();
                if extra.is_empty() {
                    (true, format!("assumes {}: allowed", words(list)))
                } else {
                    let names: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
                    (
                        false,
                        format!(
                            "the certificate assumes {}, which the gate does not allow (allow={} accepts it)",
                            words(&names),
                            names.join(",")
                        ),
                    )
                }
            }
        };
        RequirementResult {
            requirement: "assumptions".into(),
            required: Value::from(allowed),
            actual: stated.map_or(Value::Null, Value::from),
            met,
            detail,
        }
    }
}

fn check_setting(certificate: &Value, s: &RequiredSetting) -> RequirementResult {
    let actual = certificate
        .get("config")
        .and_then(|c| super::walk(c, &s.key).ok())
        .cloned();
    let required = show(&s.value);
    let (met, detail) = match &actual {
        None => (
            false,
            format!(
                "the certificate has no setting config.{} (required {required})",
                s.key
            ),
        ),
        Some(a) if same_setting(a, &s.value) => (true, format!("config.{} = {required}", s.key)),
        Some(a) => {
            let (mut has, mut wants) = (show(a), required.clone());
            if has == wants {
                // Rounding, or a string against a number, hides the difference: in full.
                has = format!("{a} ({})", kind(a));
                wants = format!("{} ({})", s.value, kind(&s.value));
            }
            (false, format!("config.{} = {has}, required {wants}", s.key))
        }
    };
    RequirementResult {
        requirement: format!("config.{}", s.key),
        required: s.value.clone(),
        actual: actual.unwrap_or(Value::Null),
        met,
        detail,
    }
}

/// The certificate's `assumes`, when it is a list of strings.
pub fn assumptions_of(certificate: &Value) -> Option<Vec<String>> {
    certificate
        .get("assumes")?
        .as_array()?
        .iter()
        .map(|a| a.as_str().map(str::to_string))
        .collect()
}

/// Whether a setting's value equals the required one: numbers as numbers (`5e5` = `500000`,
/// integers exactly), lists and objects element by element, anything else as JSON.
pub fn same_setting(actual: &Value, required: &Value) -> bool {
    match (actual, required) {
        (Value::Number(a), Value::Number(b)) => match (a.as_i64(), b.as_i64()) {
            (Some(x), Some(y)) => x == y,
            _ => match (a.as_u64(), b.as_u64()) {
                (Some(x), Some(y)) => x == y,
                _ => a.as_f64().zip(b.as_f64()).is_some_and(|(x, y)| x == y),
            },
        },
        (Value::Array(a), Value::Array(b)) => {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same_setting(x, y))
        }
        (Value::Object(a), Value::Object(b)) => {
            a.len() == b.len()
                && a.iter()
                    .all(|(k, x)| b.get(k).is_some_and(|y| same_setting(x, y)))
        }
        (a, b) => a == b,
    }
}

/// Split a comma-separated list, keeping commas inside `[…]` or `{…}` (a required list value
/// such as `return_range:[0,4000]`); empty items are dropped.
pub fn split_list(list: &str) -> Vec<&str> {
    split_outside_brackets(list, |c| c == ',')
}

/// Split `text` at the characters `separator` accepts outside `[…]` and `{…}`; items that
/// are empty or blank are dropped.
pub(super) fn split_outside_brackets(text: &str, separator: impl Fn(char) -> bool) -> Vec<&str> {
    let mut items = Vec::new();
    let (mut depth, mut start) = (0i32, 0usize);
    for (i, c) in text.char_indices() {
        match c {
            '[' | '{' => depth += 1,
            ']' | '}' => depth -= 1,
            c if depth <= 0 && separator(c) => {
                items.push(&text[start..i]);
                start = i + c.len_utf8();
            }
            _ => {}
        }
    }
    items.push(&text[start..]);
    items.into_iter().filter(|s| !s.trim().is_empty()).collect()
}

fn number(x: f64) -> Value {
    serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number)
}

/// A value for a sentence: numbers as [`fmt_num`] writes them, strings bare, the rest as JSON.
fn show(v: &Value) -> String {
    match v {
        Value::Number(n) if n.is_f64() => n.as_f64().map_or_else(|| n.to_string(), fmt_num),
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// What kind of JSON value `v` is, for a message.
fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

fn words(list: &[String]) -> String {
    if list.is_empty() {
        "nothing".to_string()
    } else {
        list.join(" and ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// One UUID is one certificate id in every spelling (upper case, without hyphens, braced,
    /// `urn:uuid:`, padded); anything else is kept as given, trimmed.
    #[test]
    fn certificate_ids_in_any_spelling_are_one_id() {
        let id = "01a2acf0-b3b3-72e9-8ef2-57701841ee6b";
        for spelling in [
            id.to_string(),
            id.to_uppercase(),
            id.replace('-', ""),
            format!("{{{id}}}"),
            format!("urn:uuid:{id}"),
            format!("  {id} "),
        ] {
            assert_eq!(certificate_id(&spelling), id, "{spelling}");
        }
        assert_eq!(certificate_id(" cli-cert-1 "), "cli-cert-1");
        let mut r = Requirements::default();
        r.add_incumbents(&id.to_uppercase()).unwrap();
        assert!(r.incumbents.contains(id));
    }

    /// A name that is no assumption is refused with the closest one where there is one, and
    /// the message reads as a sentence without it (re-probe: "rest on; (known: …").
    #[test]
    fn unknown_assumptions_are_refused_with_a_hint() {
        let mut r = Requirements::default();
        let near = r.allow_one("iid_transition").unwrap_err();
        assert!(
            near.contains("rest on; did you mean `iid_transitions`? (known: iid_episodes, "),
            "{near}"
        );
        let far = r.allow_one("zzzz").unwrap_err();
        assert!(far.contains("rest on (known: iid_episodes, "), "{far}");
        assert!(r.allow_one(" chosen_order_key ").is_ok());
    }

    /// `min_confidence` is a probability below 1: 1 would pass a certificate at δ = 1e-300,
    /// whose confidence 1 − δ is 1 in double precision, though it does not hold surely.
    #[test]
    fn no_gate_asks_for_certainty() {
        let mut r = Requirements::default();
        for ok in ["0", "0.95", " 0.9999999999 "] {
            assert!(r.set_min_confidence(ok).is_ok(), "{ok}");
        }
        for bad in ["1", "1.0", "1.5", "-0.1", "NaN", "x"] {
            let e = r.set_min_confidence(bad).unwrap_err();
            assert!(e.contains("[0, 1)"), "{bad}: {e}");
        }
        assert!(r.set_min_confidence_value(1.0).is_err());
    }

    #[test]
    fn lists_keep_bracketed_commas() {
        assert_eq!(
            split_list("loss.clip:500000, return_range:[0,4000],,x:{\"a\":1,\"b\":2}"),
            vec![
                "loss.clip:500000",
                " return_range:[0,4000]",
                "x:{\"a\":1,\"b\":2}"
            ]
        );
        assert!(split_list("").is_empty());
    }

    #[test]
    fn settings_compare_as_numbers() {
        assert!(same_setting(&json!(500000.0), &json!(500000)));
        assert!(same_setting(&json!(500000), &json!(5e5)));
        assert!(!same_setting(&json!(1e15), &json!(500000)));
        assert!(same_setting(&json!([0.0, 4000.0]), &json!([0, 4000])));
        assert!(!same_setting(&json!("500000"), &json!(500000)));
        assert!(same_setting(&json!(u64::MAX), &json!(u64::MAX)));
        assert!(!same_setting(&json!(u64::MAX), &json!(u64::MAX - 1)));
    }

    #[test]
    fn required_values_read_as_json_or_text() {
        let mut r = Requirements::default();
        r.add_required("config.loss.clip:500000,sample_unit=episode,return_range:[0,4000]")
            .unwrap();
        assert_eq!(r.settings[0].key, "loss.clip");
        assert_eq!(r.settings[0].value, json!(500000));
        assert_eq!(r.settings[1].value, json!("episode"));
        assert_eq!(r.settings[2].value, json!([0, 4000]));
        assert!(
            r.add_required("loss.clip")
                .unwrap_err()
                .contains("KEY:VALUE")
        );
        assert!(
            r.add_required("loss..clip:1")
                .unwrap_err()
                .contains("dot path")
        );
        assert!(
            r.add_required("loss.clip:")
                .unwrap_err()
                .contains("no value")
        );
        // A setting no certificate has is refused in every form that requires one (the
        // query of a gate, `riskcert gate --require`, a gate-policy file), naming the
        // closest: it would leave every verdict inconclusive.
        let typo = r.add_required("loss.clp:500000").unwrap_err();
        assert!(
            typo.contains("`loss.clp`") && typo.contains("`loss.clip`"),
            "{typo}"
        );
        let typo = r.require_one("train.epoch", json!(5)).unwrap_err();
        assert!(typo.contains("`train.epochs`"), "{typo}");
        // Null is no resolved value: refused in every form, as a policy file refuses it.
        let null = r.add_required("split:null").unwrap_err();
        assert!(null.contains("`split` is null"), "{null}");
    }
}
