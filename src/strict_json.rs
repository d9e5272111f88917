//! JSON values whose objects name each key once: the reader for every JSON text whose keys
//! decide a result (run metadata, a job's config, a gate policy file), so that a repeated
//! key is an error naming it instead of a silent "the last one wins".
//!
//! RFC 8259 §4 leaves repeated names to the implementation; `serde_json` keeps the last.
//! For settings that is a trap: `{"delta": 0.001, …, "delta": 0.2}` reads as 0.001 to a
//! reviewer who stops at the first and as 0.2 to the program.

use std::cell::Cell;
use std::fmt;
use std::rc::Rc;

use serde::Deserializer;
use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Number, Value};

/// The end of the error that names a repeated key (after the key).
const REPEATED: &str = "appears twice; give each key once";

/// The end of the error that refuses a document over its budget of values.
const TOO_MANY: &str = "this document is kept small";

/// The message of `e` when it is a repeated key's (`the key \`a.b\` appears twice; …`),
/// without serde_json's position, for a reader that reports positions its own way.
pub fn repeated_key(e: &impl fmt::Display) -> Option<String> {
    let text = e.to_string();
    let end = text.find(REPEATED)? + REPEATED.len();
    Some(text[..end].to_string())
}

/// The message of `e` when it is one of this reader's own refusals (a repeated key, or more
/// values than [`UniqueKeys::within`] allows), without serde_json's position.
pub fn refusal(e: &impl fmt::Display) -> Option<String> {
    repeated_key(e).or_else(|| {
        let text = e.to_string();
        let end = text.find(TOO_MANY)? + TOO_MANY.len();
        Some(text[..end].to_string())
    })
}

/// A JSON value read by [`UniqueKeys`]: every object in it names each key once.
#[derive(Debug, Clone, PartialEq)]
pub struct UniqueValue(pub Value);

impl<'de> serde::Deserialize<'de> for UniqueValue {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        UniqueKeys::default().deserialize(d)
    }
}

/// Parses `text` as one JSON value, refusing an object that repeats a key; the error names
/// the key by its dot path (`train.epochs`, `policies.prod`) with serde_json's line and
/// column.
pub fn from_slice(text: &[u8]) -> serde_json::Result<Value> {
    serde_json::from_slice::<UniqueValue>(text).map(|v| v.0)
}

/// [`from_slice`], refusing a document of more than `max_values` values while it parses
/// (see [`UniqueKeys::within`]).
pub fn from_slice_within(text: &[u8], max_values: usize) -> serde_json::Result<Value> {
    let mut d = serde_json::Deserializer::from_slice(text);
    let v = UniqueKeys::default()
        .within(max_values)
        .deserialize(&mut d)?;
    d.end()?;
    Ok(v.0)
}

/// [`from_slice`] of a string.
pub fn from_str(text: &str) -> serde_json::Result<Value> {
    from_slice(text.as_bytes())
}

/// The seed that reads a value at a path (the dot path of its object keys and `[i]` of its
/// array indices, empty at the top). The path is a chain of steps shared with the parent,
/// spelled out only for an error: formatting it for every value cost O(depth · key length)
/// per value, so one 1 MB key over an array of a million elements took 15 s to read 3 MB
/// (fuzzing probe).
#[derive(Debug, Clone, Default)]
pub struct UniqueKeys {
    at: Option<Rc<Step>>,
    /// The values left to read, shared by the whole document ([`UniqueKeys::within`]).
    budget: Option<Rc<Budget>>,
}

/// How many more values a document may hold: every value, an object or array included,
/// costs one. A parsed value costs far more memory than its text (an object nested in an
/// object is a map of its own: 1 MiB of `{"a":{"a":…}}` took 550 MB), so a reader of a
/// client's document that only keeps a small one bounds it by count while it parses.
#[derive(Debug)]
struct Budget {
    left: Cell<usize>,
    max: usize,
}

/// One step of a path, with the steps before it.
#[derive(Debug)]
struct Step {
    parent: Option<Rc<Step>>,
    name: Name,
}

/// What a step names.
#[derive(Debug)]
enum Name {
    /// An object key (or the dot path a caller starts at).
    Key(String),
    /// An array index.
    Index(usize),
}

/// The most characters of a path an error spells out: a key is the client's, and may be a
/// megabyte long.
const MAX_PATH_SHOWN: usize = 300;

impl UniqueKeys {
    /// The seed of a value at dot path `path` of a larger document (`metadata`).
    pub fn at(path: &str) -> UniqueKeys {
        UniqueKeys {
            budget: None,
            at: (!path.is_empty()).then(|| {
                Rc::new(Step {
                    parent: None,
                    name: Name::Key(path.to_string()),
                })
            }),
        }
    }

    /// The same seed, refusing a document of more than `max_values` values (objects,
    /// arrays and scalars, at any depth) as soon as it meets one more.
    pub fn within(self, max_values: usize) -> UniqueKeys {
        UniqueKeys {
            budget: Some(Rc::new(Budget {
                left: Cell::new(max_values),
                max: max_values,
            })),
            ..self
        }
    }

    fn child(&self, name: Name) -> UniqueKeys {
        UniqueKeys {
            budget: self.budget.clone(),
            at: Some(Rc::new(Step {
                parent: self.at.clone(),
                name,
            })),
        }
    }

    /// The dot path (`policies.prod`, `a[2].b`), at most [`MAX_PATH_SHOWN`] characters
    /// (then `…`).
    fn path(&self) -> String {
        let mut steps = Vec::new();
        let mut at = self.at.as_deref();
        while let Some(step) = at {
            steps.push(&step.name);
            at = step.parent.as_deref();
        }
        let mut out = String::new();
        for name in steps.into_iter().rev() {
            match name {
                Name::Index(i) => out.push_str(&format!("[{i}]")),
                Name::Key(k) if out.is_empty() => out.push_str(k),
                Name::Key(k) => {
                    out.push('.');
                    out.push_str(k);
                }
            }
            if out.chars().count() > MAX_PATH_SHOWN {
                return crate::shown::clipped(&out, MAX_PATH_SHOWN);
            }
        }
        out
    }
}

impl<'de> DeserializeSeed<'de> for UniqueKeys {
    type Value = UniqueValue;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<UniqueValue, D::Error> {
        if let Some(b) = &self.budget {
            let Some(left) = b.left.get().checked_sub(1) else {
                return Err(de::Error::custom(format!(
                    "more than {} JSON values (objects, arrays and scalars) at `{}`; {TOO_MANY}",
                    b.max,
                    self.path()
                )));
            };
            b.left.set(left);
        }
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for UniqueKeys {
    type Value = UniqueValue;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a JSON value")
    }

    fn visit_bool<E>(self, v: bool) -> Result<UniqueValue, E> {
        Ok(UniqueValue(Value::Bool(v)))
    }

    fn visit_i64<E>(self, v: i64) -> Result<UniqueValue, E> {
        Ok(UniqueValue(Value::from(v)))
    }

    fn visit_u64<E>(self, v: u64) -> Result<UniqueValue, E> {
        Ok(UniqueValue(Value::from(v)))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<UniqueValue, E> {
        Number::from_f64(v)
            .map(|n| UniqueValue(Value::Number(n)))
            .ok_or_else(|| E::custom(format!("{v} is not a JSON number")))
    }

    fn visit_str<E>(self, v: &str) -> Result<UniqueValue, E> {
        Ok(UniqueValue(Value::String(v.to_string())))
    }

    fn visit_string<E>(self, v: String) -> Result<UniqueValue, E> {
        Ok(UniqueValue(Value::String(v)))
    }

    fn visit_unit<E>(self) -> Result<UniqueValue, E> {
        Ok(UniqueValue(Value::Null))
    }

    fn visit_none<E>(self) -> Result<UniqueValue, E> {
        Ok(UniqueValue(Value::Null))
    }

    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<UniqueValue, D::Error> {
        self.deserialize(d)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<UniqueValue, A::Error> {
        let mut out = Vec::new();
        while let Some(v) = seq.next_element_seed(self.child(Name::Index(out.len())))? {
            out.push(v.0);
        }
        Ok(UniqueValue(Value::Array(out)))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<UniqueValue, A::Error> {
        let mut out = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            if out.contains_key(&key) {
                return Err(de::Error::custom(format!(
                    "the key `{}` {REPEATED}",
                    self.child(Name::Key(key)).path()
                )));
            }
            let seed = self.child(Name::Key(key.clone()));
            let v = map.next_value_seed(seed)?;
            out.insert(key, v.0);
        }
        Ok(UniqueValue(Value::Object(out)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every value without repeated keys reads as serde_json reads it (numbers included).
    #[test]
    fn reads_what_serde_json_reads() {
        let text = r#"{"a": [1, -2, 3.5, 1e300, 18446744073709551615, null, true, "s"],
                       "b": {"c": {"d": []}}, "e": 0.1}"#;
        assert_eq!(
            from_str(text).unwrap(),
            serde_json::from_str::<Value>(text).unwrap()
        );
    }

    /// A repeated key is refused at any depth, named by its path, where serde_json keeps
    /// the last.
    #[test]
    fn a_repeated_key_is_named_by_its_path() {
        for (text, path) in [
            (r#"{"delta": 0.001, "delta": 0.2}"#, "`delta`"),
            (
                r#"{"train": {"epochs": 1, "lr": 2, "epochs": 3}}"#,
                "`train.epochs`",
            ),
            (r#"[{"a": 1}, {"b": {"x": 1, "x": 1}}]"#, "`[1].b.x`"),
        ] {
            let e = from_str(text).unwrap_err().to_string();
            assert!(e.contains(path) && e.contains("twice"), "{text}: {e}");
            assert!(e.contains("line 1"), "{text}: {e}");
            let bare = repeated_key(&from_str(text).unwrap_err()).unwrap();
            assert!(bare.ends_with("give each key once"), "{bare}");
        }
        // The same key in sibling objects is not a repeat.
        assert!(from_str(r#"{"a": {"x": 1}, "b": {"x": 2}}"#).is_ok());
        // Under a starting path, as ingest reads `metadata`.
        let mut d = serde_json::Deserializer::from_str(r#"{"k": [0, {"y": 1, "y": 2}]}"#);
        let e = UniqueKeys::at("metadata")
            .deserialize(&mut d)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`metadata.k[1].y`"), "{e}");
    }

    /// A budget of values counts every value, containers included, and refuses the first one
    /// over it, naming where; the document inside the budget reads as without one.
    #[test]
    fn a_budget_of_values_refuses_the_first_one_over_it() {
        // 1 object + 1 array + 3 numbers + 1 object + 1 string = 7 values.
        let text = br#"{"a": [1, 2, 3], "b": {"c": "x"}}"#;
        assert_eq!(
            from_slice_within(text, 7).unwrap(),
            from_slice(text).unwrap()
        );
        let e = from_slice_within(text, 6).unwrap_err().to_string();
        assert!(
            e.contains("more than 6 JSON values") && e.contains("at `b.c`"),
            "{e}"
        );
        assert!(refusal(&e).unwrap().ends_with(TOO_MANY), "{e}");
        let e = from_slice_within(text, 3).unwrap_err().to_string();
        assert!(e.contains("at `a[1]`"), "{e}");
        assert!(
            from_slice_within(b"{} x", 9).is_err(),
            "trailing characters"
        );
    }

    /// A document whose keys are the client's bulk: one 1 MB key over an array of a million
    /// elements (3 MB) reads in one pass (the path was formatted for every element, 10¹² bytes
    /// in all: 15 s on the release build), and a repeated 1 MB key is named in at most
    /// [`MAX_PATH_SHOWN`] characters.
    #[test]
    fn long_keys_cost_their_length_once() {
        let key = "k".repeat(1 << 20);
        let zeros = vec!["0"; 1 << 20].join(",");
        let text = format!(r#"{{"metadata": {{"{key}": [{zeros}]}}}}"#);
        let v = from_str(&text).unwrap();
        assert_eq!(v["metadata"][&key].as_array().unwrap().len(), 1 << 20);
        let twice = format!(r#"{{"a": [{{"{key}": 1, "{key}": 2}}]}}"#);
        let e = repeated_key(&from_str(&twice).unwrap_err()).unwrap();
        assert!(
            e.starts_with("the key `a[0].kkk") && e.contains("…`"),
            "{}",
            &e[..80]
        );
        assert!(e.len() < 2 * MAX_PATH_SHOWN, "{} bytes", e.len());
    }
}
