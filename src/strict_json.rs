//! JSON values whose objects name each key once: the reader for every JSON text whose keys
//! decide a result (run metadata, a job's config, a gate policy file), so that a repeated
//! key is an error naming it instead of a silent "the last one wins".
//!
//! RFC 8259 §4 leaves repeated names to the implementation; `serde_json` keeps the last.
//! For settings that is a trap: `{"delta": 0.001, …, "delta": 0.2}` reads as 0.001 to a
//! reviewer who stops at the first and as 0.2 to the program.

use std::fmt;

use serde::Deserializer;
use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Number, Value};

/// The end of the error that names a repeated key (after the key).
const REPEATED: &str = "appears twice; give each key once";

/// The message of `e` when it is a repeated key's (`the key \`a.b\` appears twice; …`),
/// without serde_json's position, for a reader that reports positions its own way.
pub fn repeated_key(e: &impl fmt::Display) -> Option<String> {
    let text = e.to_string();
    let end = text.find(REPEATED)? + REPEATED.len();
    Some(text[..end].to_string())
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

/// [`from_slice`] of a string.
pub fn from_str(text: &str) -> serde_json::Result<Value> {
    from_slice(text.as_bytes())
}

/// The seed that reads a value at `path` (the dot path of its object keys and `[i]` of its
/// array indices, empty at the top).
#[derive(Debug, Clone, Default)]
pub struct UniqueKeys {
    path: String,
}

impl UniqueKeys {
    /// The seed of a value at dot path `path` of a larger document (`metadata`).
    pub fn at(path: &str) -> UniqueKeys {
        UniqueKeys {
            path: path.to_string(),
        }
    }

    fn child(&self, step: &str) -> UniqueKeys {
        let path = match (self.path.is_empty(), step.starts_with('[')) {
            (true, _) | (false, true) => format!("{}{step}", self.path),
            (false, false) => format!("{}.{step}", self.path),
        };
        UniqueKeys { path }
    }
}

impl<'de> DeserializeSeed<'de> for UniqueKeys {
    type Value = UniqueValue;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<UniqueValue, D::Error> {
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
        while let Some(v) = seq.next_element_seed(self.child(&format!("[{}]", out.len())))? {
            out.push(v.0);
        }
        Ok(UniqueValue(Value::Array(out)))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<UniqueValue, A::Error> {
        let mut out = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            let seed = self.child(&key);
            if out.contains_key(&key) {
                return Err(de::Error::custom(format!(
                    "the key `{}` {REPEATED}",
                    seed.path
                )));
            }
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
    }
}
