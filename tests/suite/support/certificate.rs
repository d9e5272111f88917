//! The certificate contract: a certificate must validate against
//! `schemas/certificate.schema.json`; and its numbers, without the wall-clock fields, for
//! comparing two runs.

use std::path::Path;

use serde_json::Value;

/// Validate a certificate against the JSON Schema at `schema_path`, listing every violation.
pub fn assert_valid(schema_path: &Path, cert: &Value) {
    let schema: Value = serde_json::from_slice(&std::fs::read(schema_path).unwrap()).unwrap();
    let errors = super::json_schema::violations(&schema, cert);
    assert!(
        errors.is_empty(),
        "certificate violates the schema:\n{}",
        errors.join("\n")
    );
}

/// Validate a certificate against the repository's schema.
pub fn assert_valid_certificate(cert: &Value) {
    assert_valid(&super::paths::certificate_schema(), cert);
}

/// Removes every wall-clock `seconds` field, at any depth, from a certificate's JSON: what
/// is left of two runs of the same inputs must be equal.
pub fn strip_seconds(v: &mut Value) {
    match v {
        Value::Object(m) => {
            m.remove("seconds");
            m.values_mut().for_each(strip_seconds);
        }
        Value::Array(a) => a.iter_mut().for_each(strip_seconds),
        _ => {}
    }
}
