//! A strict validator for the subset of JSON Schema (2020-12) that
//! `certificate.schema.json` uses.
//!
//! Why not the `jsonschema` crate: as a dev-dependency it changes the features of crates
//! that burn also uses (regex, ahash, getrandom), so `cargo build` and `cargo test` would
//! each compile burn — a second ~10-minute build on 2 cores. This validator implements
//! `type`, `required`, `properties`, `const`, `enum`, `minimum`, `maximum`, `items`,
//! `minItems`, `maxItems`, `pattern` (the one pattern the schema uses), `$ref` into `$defs`,
//! and treats annotations (`title`, `description`, `$id`, `$schema`) as such. Any other
//! keyword fails the test, so a schema change can never be silently ignored.

use serde_json::Value;

const ANNOTATIONS: &[&str] = &["$schema", "$id", "title", "description", "$defs"];

fn type_matches(t: &str, v: &Value) -> bool {
    match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        "number" => v.is_number(),
        "integer" => v.as_i64().is_some() || v.as_u64().is_some(),
        other => panic!("schema validator: unknown type {other}"),
    }
}

fn validate(root: &Value, schema: &Value, v: &Value, path: &str, errors: &mut Vec<String>) {
    let Some(obj) = schema.as_object() else {
        panic!("schema validator: schema at {path} is not an object");
    };
    for (key, s) in obj {
        match key.as_str() {
            k if ANNOTATIONS.contains(&k) => {}
            "$ref" => {
                let r = s.as_str().unwrap();
                let name = r
                    .strip_prefix("#/$defs/")
                    .unwrap_or_else(|| panic!("unsupported $ref {r}"));
                validate(root, &root["$defs"][name], v, path, errors);
            }
            "type" => {
                let ok = match s {
                    Value::String(t) => type_matches(t, v),
                    Value::Array(ts) => ts.iter().any(|t| type_matches(t.as_str().unwrap(), v)),
                    _ => panic!("bad type keyword"),
                };
                if !ok {
                    errors.push(format!("{path}: {v} is not of type {s}"));
                }
            }
            "required" => {
                if let Some(o) = v.as_object() {
                    for r in s.as_array().unwrap() {
                        let r = r.as_str().unwrap();
                        if !o.contains_key(r) {
                            errors.push(format!("{path}: missing required property `{r}`"));
                        }
                    }
                }
            }
            "properties" => {
                if let Some(o) = v.as_object() {
                    for (name, sub) in s.as_object().unwrap() {
                        if let Some(x) = o.get(name) {
                            validate(root, sub, x, &format!("{path}/{name}"), errors);
                        }
                    }
                }
            }
            "const" => {
                if v != s {
                    errors.push(format!("{path}: {v} is not the constant {s}"));
                }
            }
            "enum" => {
                if !s.as_array().unwrap().contains(v) {
                    errors.push(format!("{path}: {v} is not one of {s}"));
                }
            }
            "minimum" | "maximum" => {
                if let (Some(x), Some(lim)) = (v.as_f64(), s.as_f64()) {
                    let bad = if key == "minimum" { x < lim } else { x > lim };
                    if bad {
                        errors.push(format!("{path}: {x} violates {key} {lim}"));
                    }
                }
            }
            "items" => {
                if let Some(a) = v.as_array() {
                    for (i, x) in a.iter().enumerate() {
                        validate(root, s, x, &format!("{path}/{i}"), errors);
                    }
                }
            }
            "minItems" | "maxItems" => {
                if let Some(a) = v.as_array() {
                    let lim = s.as_u64().unwrap() as usize;
                    let bad = if key == "minItems" {
                        a.len() < lim
                    } else {
                        a.len() > lim
                    };
                    if bad {
                        errors.push(format!("{path}: {} items violate {key} {lim}", a.len()));
                    }
                }
            }
            "pattern" => {
                let p = s.as_str().unwrap();
                assert_eq!(
                    p, "^[0-9a-f]{64}$",
                    "schema validator: unsupported pattern {p}"
                );
                if let Some(x) = v.as_str()
                    && !(x.len() == 64
                        && x.bytes()
                            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)))
                {
                    errors.push(format!("{path}: {x} does not match {p}"));
                }
            }
            other => panic!("schema validator: keyword `{other}` at {path} is not implemented"),
        }
    }
}

/// Every violation of `schema` by `instance`, as "path: what" lines.
pub fn violations(schema: &Value, instance: &Value) -> Vec<String> {
    let mut errors = Vec::new();
    validate(schema, schema, instance, "", &mut errors);
    errors
}

/// The validator rejects what the schema forbids (a check that it is not vacuous).
#[test]
fn validator_rejects_violations() {
    let schema = serde_json::json!({
        "type": "object", "required": ["a", "h"],
        "properties": {
            "a": {"type": "integer", "minimum": 1},
            "e": {"enum": ["x", "y"]},
            "h": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
            "l": {"type": "array", "items": {"$ref": "#/$defs/n"}, "maxItems": 2}
        },
        "$defs": {"n": {"type": "number", "maximum": 1}}
    });
    let good = serde_json::json!({"a": 2, "h": "0".repeat(64), "l": [0.5]});
    assert!(violations(&schema, &good).is_empty());
    let bad = serde_json::json!({"a": 0, "e": "z", "h": "xyz", "l": [2.0, 0.1, 0.2]});
    assert_eq!(
        violations(&schema, &bad).len(),
        5,
        "{:?}",
        violations(&schema, &bad)
    );
    let missing = serde_json::json!({"a": 1.5});
    assert_eq!(violations(&schema, &missing).len(), 2);
}
