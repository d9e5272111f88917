//! The settings with a closed set of values, as enums whose serde names are the spellings
//! configs and certificates use, the table that lets an error list the allowed values, and
//! the words an error uses for a value of the wrong kind.

use serde::{Deserialize, Serialize};

use crate::shown::clipped;

pub use crate::fit::{Backend, MeanInit};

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

/// What an episode that repeats another step for step is taken for
/// (`repeated_episodes`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RepeatedEpisodes {
    /// A copy (the default): refused, naming both, since a copy counted twice makes every
    /// bound too tight.
    #[default]
    Refuse,
    /// Declared independent draws that coincided (small discrete environments, short
    /// episodes, where independent episodes repeat by nature): kept, and the certificate
    /// assumes it (`independent_repeats`, which a gate must allow). A repeated declared
    /// seed is still refused.
    Independent,
}

/// The order in which the bounds read the episodes (`episode_order`; see `certify::order`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpisodeOrder {
    /// An order drawn from the episodes' contents under a key (`order_key`; the default): no
    /// order of the file changes a bound.
    #[default]
    Shuffled,
    /// The file's order, taken for the collection order: the certificate assumes it
    /// (`given_order`, which a gate must allow). The paper's recipe.
    Given,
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

/// The bounded loss (`loss.kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    /// ℓ = min((f(x) − G)², C)/C ∈ \[0, 1\], C the declared `loss.clip`.
    ClippedSquared,
}

/// Input/target standardization of the network (`model.standardize`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Standardize {
    /// Raw inputs and targets.
    None,
    /// The statistics of the prior block (the portions before `bound_start`; the first half
    /// for NR-I), which no bound of that chain uses.
    FirstPortion,
}

/// What counts as a failed episode (`policy.failure`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureEvent {
    /// The episode ended in a terminal state (`terminated = true`).
    Terminated,
    /// The episode ended by termination or by truncation (time limit).
    TerminatedOrTruncated,
}

impl FailureEvent {
    /// Whether an episode with these end flags is a failure.
    pub fn is_failure(self, terminated: bool, truncated: bool) -> bool {
        match self {
            FailureEvent::Terminated => terminated,
            FailureEvent::TerminatedOrTruncated => terminated || truncated,
        }
    }

    /// The definition written into the certificate.
    pub fn definition(self) -> &'static str {
        match self {
            FailureEvent::Terminated => "episode ended in a terminal state (terminated = true)",
            FailureEvent::TerminatedOrTruncated => "episode ended by termination or truncation",
        }
    }
}

/// A setting with a closed set of values: every value, so that an error can list them.
pub trait Choice: Serialize + Sized + 'static {
    /// Every value, in the order an error lists them.
    const ALL: &'static [Self];
}

impl Choice for Preset {
    const ALL: &'static [Self] = &[Preset::Tight, Preset::Paper];
}
impl Choice for Method {
    const ALL: &'static [Self] = &[
        Method::Recursive,
        Method::NrNi,
        Method::NrI,
        Method::Best,
        Method::Select,
    ];
}
impl Choice for SampleUnit {
    const ALL: &'static [Self] = &[SampleUnit::Episode, SampleUnit::Transition];
}
impl Choice for RepeatedEpisodes {
    const ALL: &'static [Self] = &[RepeatedEpisodes::Refuse, RepeatedEpisodes::Independent];
}
impl Choice for EpisodeOrder {
    const ALL: &'static [Self] = &[EpisodeOrder::Shuffled, EpisodeOrder::Given];
}
impl Choice for Schedule {
    const ALL: &'static [Self] = &[
        Schedule::Paper,
        Schedule::Geometric,
        Schedule::Uniform,
        Schedule::Explicit,
    ];
}
impl Choice for LossKind {
    const ALL: &'static [Self] = &[LossKind::ClippedSquared];
}
impl Choice for Standardize {
    const ALL: &'static [Self] = &[Standardize::None, Standardize::FirstPortion];
}
impl Choice for FailureEvent {
    const ALL: &'static [Self] = &[
        FailureEvent::Terminated,
        FailureEvent::TerminatedOrTruncated,
    ];
}
impl Choice for Backend {
    const ALL: &'static [Self] = &[Backend::Flex, Backend::NdArray];
}
impl Choice for MeanInit {
    const ALL: &'static [Self] = &[MeanInit::KaimingUniform, MeanInit::Zero];
}

/// The spellings of every value of `T`, as configs and certificates write them.
pub fn spellings<T: Choice>() -> Vec<String> {
    T::ALL
        .iter()
        .map(|v| match serde_json::to_value(v) {
            Ok(serde_json::Value::String(s)) => s,
            other => unreachable!("a choice serializes to a string, got {other:?}"),
        })
        .collect()
}

/// The config keys (dot paths) that take a closed set of values, and those values.
pub fn allowed(key: &str) -> Option<Vec<String>> {
    Some(match key {
        "preset" => spellings::<Preset>(),
        "method" => spellings::<Method>(),
        "sample_unit" => spellings::<SampleUnit>(),
        "repeated_episodes" => spellings::<RepeatedEpisodes>(),
        "episode_order" => spellings::<EpisodeOrder>(),
        "portion_schedule" => spellings::<Schedule>(),
        "loss.kind" => spellings::<LossKind>(),
        "backend" => spellings::<Backend>(),
        "model.mean_init" => spellings::<MeanInit>(),
        "model.standardize" => spellings::<Standardize>(),
        "policy.failure" => spellings::<FailureEvent>(),
        _ => return None,
    })
}

/// The reason given for a value outside a closed set: the value, every allowed one, and the
/// [`closest`](super::closest) of them when one is close.
pub(super) fn not_one_of(value: &serde_json::Value, allowed: &[String]) -> String {
    not_one_of_or(value, allowed, "")
}

/// [`not_one_of`] with `or` (" nor …", another accepted form) after the list.
pub(super) fn not_one_of_or(value: &serde_json::Value, allowed: &[String], or: &str) -> String {
    let suggestion = match value {
        serde_json::Value::String(s) if s.len() <= super::keys::MAX_SUGGESTED_LEN => {
            super::closest(s, allowed)
        }
        _ => None,
    };
    let shown = shown(value);
    let list: Vec<String> = allowed.iter().map(|a| format!("`{a}`")).collect();
    format!(
        "{shown} is not one of {}{or}{}",
        list.join(", "),
        super::did_you_mean(&suggestion)
    )
}

/// The reason given for a value of the wrong kind, in the setting's words rather than
/// serde's (`e`, "invalid type: string \"abc\", expected usize"): a negative count, a
/// fraction where a count goes, a count too large for 64 bits, a number too large for a
/// float (`1e999`, which reaches here as the string the user typed), text where a number
/// goes. A count out of range is given `key`'s own range
/// ([`crate::certify::cost::caps::count_range`]). Anything else keeps serde's message after
/// the value.
pub(super) fn wrong_type(key: &str, value: &serde_json::Value, e: &str) -> String {
    use serde_json::Value;
    let expected = e.rsplit_once("expected ").map(|(_, t)| t.trim());
    let max = match expected {
        Some("usize" | "u64") => Some(u64::MAX),
        Some("u32") => Some(u32::MAX.into()),
        Some("u16") => Some(u16::MAX.into()),
        Some("u8") => Some(u8::MAX.into()),
        _ => None,
    };
    let unsigned = max.is_some();
    let float = matches!(expected, Some("f64" | "f32"));
    let whole = |n: &serde_json::Number| n.as_f64().is_some_and(|x| x.fract() == 0.0);
    let (least, most) = crate::certify::cost::caps::count_range(key)
        .map_or((0, max.unwrap_or(u64::MAX)), |(l, m)| {
            (l, m.min(max.unwrap_or(u64::MAX)))
        });
    let range = if max.is_some_and(|m| most < m) {
        format!("from {least} to {most}")
    } else {
        format!("≥ {least}")
    };
    match value {
        Value::Number(n) if unsigned && n.as_i64().is_some_and(|x| x < 0) => {
            format!("{n} is negative: give a whole number {range}")
        }
        Value::Number(n) if unsigned && whole(n) => format!(
            "{} is too large: give a whole number from {least} to {most}",
            super::super::show::shortest(n.as_f64().unwrap_or(f64::INFINITY)),
        ),
        Value::Number(n) if unsigned => format!("{n} is not a whole number"),
        Value::String(s) if float && s.trim().parse::<f64>().is_ok_and(f64::is_infinite) => {
            format!(
                "{} is too large for a number (the largest is about 1.8e308)",
                clipped(s, SHOWN_CHARS)
            )
        }
        Value::Array(items) if unsigned || float => {
            let fits = |x: &&Value| if unsigned { x.is_u64() } else { x.is_number() };
            match items.iter().find(|x| !fits(x)) {
                Some(item) => format!("{}: {}", shown(value), wrong_type(key, item, e)),
                None => format!("{}: {}", shown(value), serde_said(e)),
            }
        }
        _ if expected == Some("a boolean") => format!("{} is not true or false", shown(value)),
        Value::String(_) | Value::Bool(_) | Value::Object(_) if unsigned || float => {
            let kind = if unsigned {
                format!("a whole number {range}")
            } else {
                "a number".to_string()
            };
            match value {
                // A number in quotes (a metadata value written as a string): shown with its
                // quotes, or the message would read "`4` is not a whole number".
                Value::String(s) if s.trim().parse::<f64>().is_ok() => format!(
                    "the string \"{}\" is not {kind}: write the number without quotes",
                    clipped(s, SHOWN_CHARS)
                ),
                _ => format!("{} is not {kind}", shown(value)),
            }
        }
        _ => format!("{}: {}", shown(value), serde_said(e)),
    }
}

/// serde's message `e` with what it quotes of the value clipped, and what it expected kept.
fn serde_said(e: &str) -> String {
    match e.rsplit_once(", expected ") {
        Some((head, expected)) => format!(
            "{}, expected {}",
            clipped(head, SHOWN_CHARS),
            clipped(expected, SHOWN_CHARS)
        ),
        None => clipped(e, 2 * SHOWN_CHARS),
    }
}

/// How many characters of a refused value a message quotes: a `422` and its log line must
/// not take the size of the setting (up to 64 KiB).
const SHOWN_CHARS: usize = 100;

/// A value as the user wrote it, in at most [`SHOWN_CHARS`] characters with `…` where cut:
/// a string in backticks without JSON quotes, anything else as JSON.
pub(super) fn shown(value: &serde_json::Value) -> String {
    match value {
        serde_json::Value::String(s) => format!("`{}`", clipped(s, SHOWN_CHARS)),
        other => clipped(&other.to_string(), SHOWN_CHARS),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::de::DeserializeOwned;

    /// The values serde accepts for `T`, read from its "unknown variant" message.
    fn serde_spellings<T: DeserializeOwned + std::fmt::Debug>() -> Vec<String> {
        let e = serde_json::from_value::<T>(serde_json::json!("\u{1}no such value"))
            .expect_err("a bogus value is refused")
            .to_string();
        let expected = e
            .split_once("expected")
            .expect("serde lists the variants")
            .1;
        expected
            .split('`')
            .skip(1)
            .step_by(2)
            .map(str::to_string)
            .collect()
    }

    /// Each `Choice::ALL` lists every variant serde accepts, in declaration order, so an error
    /// built from it names all allowed values (a variant added to an enum but not to `ALL`
    /// fails here).
    #[test]
    fn every_choice_lists_all_its_variants() {
        assert_eq!(spellings::<Preset>(), serde_spellings::<Preset>());
        assert_eq!(spellings::<Method>(), serde_spellings::<Method>());
        assert_eq!(spellings::<SampleUnit>(), serde_spellings::<SampleUnit>());
        assert_eq!(
            spellings::<RepeatedEpisodes>(),
            serde_spellings::<RepeatedEpisodes>()
        );
        assert_eq!(spellings::<Schedule>(), serde_spellings::<Schedule>());
        assert_eq!(
            spellings::<EpisodeOrder>(),
            serde_spellings::<EpisodeOrder>()
        );
        assert_eq!(spellings::<LossKind>(), serde_spellings::<LossKind>());
        assert_eq!(spellings::<Standardize>(), serde_spellings::<Standardize>());
        assert_eq!(
            spellings::<FailureEvent>(),
            serde_spellings::<FailureEvent>()
        );
        assert_eq!(spellings::<Backend>(), serde_spellings::<Backend>());
        assert_eq!(spellings::<MeanInit>(), serde_spellings::<MeanInit>());
    }

    /// The spellings are the ones configs and certificates have always used.
    #[test]
    fn spellings_are_the_recorded_ones() {
        assert_eq!(spellings::<Backend>(), ["flex", "ndarray"]);
        assert_eq!(spellings::<MeanInit>(), ["kaiming_uniform", "zero"]);
        assert_eq!(spellings::<Standardize>(), ["none", "first_portion"]);
        assert_eq!(
            spellings::<FailureEvent>(),
            ["terminated", "terminated_or_truncated"]
        );
        assert_eq!(spellings::<LossKind>(), ["clipped_squared"]);
        assert_eq!(
            spellings::<Method>(),
            ["recursive", "nr-ni", "nr-i", "best", "select"]
        );
    }
}
