//! Size caps on what a job stores besides its upload: the filterable labels, the run
//! metadata and the settings. Every listing row and every heartbeat carries them, so an
//! unbounded label multiplies into pages of megabytes (review F7). Over a cap is a
//! [`StoreError::TooLarge`] naming the field; the API answers 422.

use serde_json::{Map, Value};

use super::records::JobRequest;
use super::{Result, StoreError};

/// Largest `metadata.policy_id` / `metadata.env_id` (bytes of the stored label).
pub const MAX_LABEL_BYTES: usize = 256;
/// Largest run-metadata object (bytes of its JSON).
pub const MAX_METADATA_BYTES: usize = 64 << 10;
/// Largest settings of one job: the `config` object plus every `key=value` (bytes of JSON).
pub const MAX_SETTINGS_BYTES: usize = 64 << 10;

fn cap(field: &str, bytes: usize, limit: usize) -> Result<()> {
    if bytes > limit {
        return Err(StoreError::TooLarge {
            field: field.to_string(),
            bytes,
            limit,
        });
    }
    Ok(())
}

/// Check the labels a job row stores (`policy_id`, `env_id`): their size, and that a
/// policy id can be a path step of its own (its page is `/ui/policies/{policy_id}`, and
/// `GET /certificates?policy_id=` filters by it).
pub fn check_labels(policy_id: Option<&str>, env_id: Option<&str>) -> Result<()> {
    for (field, label) in [
        ("metadata.policy_id", policy_id),
        ("metadata.env_id", env_id),
    ] {
        if label.is_some_and(|l| l.contains('\0')) {
            return Err(StoreError::NulInLabel(field));
        }
    }
    // A blank id (spaces only) heads its page with nothing (dashboard probe).
    if let Some(id) = policy_id.filter(|id| matches!(id.trim(), "" | "." | "..")) {
        return Err(StoreError::UnaddressablePolicy(escaped(id)));
    }
    for (field, label) in [
        ("metadata.policy_id", policy_id),
        ("metadata.env_id", env_id),
    ] {
        if let Some(why) = label.and_then(unreadable) {
            return Err(StoreError::UnreadableLabel {
                field,
                label: escaped(label.unwrap_or_default()),
                why,
            });
        }
    }
    cap(
        "metadata.policy_id",
        policy_id.map_or(0, str::len),
        MAX_LABEL_BYTES,
    )?;
    cap(
        "metadata.env_id",
        env_id.map_or(0, str::len),
        MAX_LABEL_BYTES,
    )
}

/// Why `label` cannot be told apart from another on a page, or `None`: a control character
/// (a line break, U+0001, U+007F) shows as a box or a space; an id of spaces and
/// characters that show as nothing (U+200B, U+FEFF, a soft hyphen: the Unicode
/// Default_Ignorable_Code_Point set, [`shows_as_nothing`]) heads its page with nothing; a
/// space or such a character before or after it ([`unseen_at_an_end`]) shows as the id
/// without it, which is another policy (re-probe: each was stored, and its rows could not be
/// told apart).
fn unreadable(label: &str) -> Option<&'static str> {
    if label
        .chars()
        .any(|c| c.is_control() || matches!(c, '\u{2028}' | '\u{2029}'))
    {
        return Some(
            "holds a control character or a line separator (a line break, a tab, U+0001, U+2028 …), which no page shows as itself",
        );
    }
    if label
        .chars()
        .all(|c| c.is_whitespace() || shows_as_nothing(c))
    {
        return Some(
            "shows as nothing: it is spaces and characters without a glyph (U+200B, U+FEFF, U+00AD …)",
        );
    }
    let unseen_first = |c: char| c.is_whitespace() || shows_as_nothing(c);
    if label.starts_with(unseen_first) || label.ends_with(unseen_at_an_end) {
        return Some(
            "begins or ends with a space or a character without a glyph, which no page shows: it would read as the id without it, another id",
        );
    }
    None
}

/// `label` for a message: every character a page would not show as itself (a control
/// character, a space other than U+0020, one drawn as nothing) as `\u{…}`, a quote and a
/// backslash escaped, the rest as it is.
fn escaped(label: &str) -> String {
    label
        .chars()
        .map(|c| match c {
            '"' | '\\' => format!("\\{c}"),
            ' ' => " ".to_string(),
            c if c.is_control() || c.is_whitespace() || shows_as_nothing(c) => {
                format!("\\u{{{:x}}}", c as u32)
            }
            c => c.to_string(),
        })
        .collect()
}

/// Whether `c` at the end of a label shows as nothing there: a space, or a character without
/// a glyph ("policy" and U+200B read as "policy"), but not a variation selector or a tag
/// character, which end emoji ("❤️", a subdivision flag) after a visible base. (At the start
/// every such character shows as nothing: there is no base before it.)
fn unseen_at_an_end(c: char) -> bool {
    c.is_whitespace()
        || (shows_as_nothing(c)
            && !matches!(c, '\u{FE00}'..='\u{FE0F}' | '\u{E0000}'..='\u{E0FFF}'))
}

/// Whether `c` is drawn as nothing: a Default_Ignorable_Code_Point (Unicode 15,
/// DerivedCoreProperties.txt), or the blank Braille pattern U+2800, a letter whose glyph is
/// empty (re-probe: an id of it alone drew as a blank).
fn shows_as_nothing(c: char) -> bool {
    matches!(
        c,
        '\u{00AD}'
            | '\u{034F}'
            | '\u{061C}'
            | '\u{115F}'..='\u{1160}'
            | '\u{17B4}'..='\u{17B5}'
            | '\u{180B}'..='\u{180F}'
            | '\u{200B}'..='\u{200F}'
            | '\u{202A}'..='\u{202E}'
            | '\u{2060}'..='\u{206F}'
            | '\u{2800}'
            | '\u{3164}'
            | '\u{FE00}'..='\u{FE0F}'
            | '\u{FEFF}'
            | '\u{FFA0}'
            | '\u{FFF0}'..='\u{FFF8}'
            | '\u{1BCA0}'..='\u{1BCA3}'
            | '\u{1D173}'..='\u{1D17A}'
            | '\u{E0000}'..='\u{E0FFF}'
    )
}

/// Check the settings a job row stores.
pub fn check_settings(request: &JobRequest) -> Result<()> {
    let config = request.config.as_ref().map_or(0, |c| c.to_string().len());
    cap("config", config, MAX_SETTINGS_BYTES)?;
    let sets: usize = request
        .sets
        .iter()
        .map(|(k, v)| k.len() + v.len() + 6)
        .sum();
    cap(
        "settings (query parameters)",
        sets + config,
        MAX_SETTINGS_BYTES,
    )
}

/// Everything a submission stores besides its bytes: the run metadata object of the
/// upload (whole, and its labels as [`super::metadata_label`] extracts them) and the
/// settings. Call before the 202.
pub fn check_submission(metadata: &Map<String, Value>, request: &JobRequest) -> Result<()> {
    let meta = |k: &str| super::metadata_label(metadata, k);
    check_labels(meta("policy_id").as_deref(), meta("env_id").as_deref())?;
    let bytes = serde_json::to_string(metadata).map_or(usize::MAX, |s| s.len());
    cap("metadata", bytes, MAX_METADATA_BYTES)?;
    check_settings(request)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// Ids that read as themselves pass, whatever their script or bidirectional controls
    /// inside (the page isolates them); one no page can show as itself does not.
    #[test]
    fn labels_must_read_as_themselves() {
        for ok in [
            "redq-ant-100k-seed01",
            "SAC v2 / seed 3",
            "政策-7",
            "🙂",
            "team-a\u{202E}xyz",
            "a\u{200B}b",
            "e\u{301}",
            "policy ❤\u{FE0F}",
            "👨\u{200D}👩\u{200D}👧",
            "🏴\u{E0067}\u{E0062}\u{E0073}\u{E0063}\u{E0074}\u{E007F}",
            "می\u{200C}خواهم",
        ] {
            assert_eq!(unreadable(ok), None, "{ok:?}");
        }
        for (bad, why) in [
            ("\u{200B}", "shows as nothing"),
            ("\u{2060}\u{180E}\u{034F}", "shows as nothing"),
            ("\u{E0041}\u{FE0F}", "shows as nothing"),
            ("\u{3000}\u{FEFF}", "shows as nothing"),
            ("a\tb", "control character"),
            ("x\u{85}", "control character"),
            (" lead", "begins or ends"),
            ("trail\u{A0}", "begins or ends"),
            ("\u{200B}policy", "begins or ends"),
            ("policy\u{FEFF}", "begins or ends"),
            ("\u{202E}abc", "begins or ends"),
            ("\u{FE0F}policy", "begins or ends"),
            ("\u{E0001}policy", "begins or ends"),
            ("policy\u{3164}", "begins or ends"),
            ("\u{2800}", "shows as nothing"),
            ("a\u{2028}b", "line separator"),
        ] {
            assert!(
                unreadable(bad).is_some_and(|w| w.contains(why)),
                "{bad:?}: {:?}",
                unreadable(bad)
            );
        }
    }

    /// A label in a message shows what a page would hide.
    #[test]
    fn labels_are_escaped_in_messages() {
        assert_eq!(escaped("a b"), "a b");
        assert_eq!(
            escaped("\u{3000}x\u{200B}\n\"\\"),
            "\\u{3000}x\\u{200b}\\u{a}\\\"\\\\"
        );
        assert_eq!(escaped("政策 🙂"), "政策 🙂");
    }

    /// Each cap names its field and both sizes; at the cap is allowed, one byte over is not.
    #[test]
    fn caps_name_the_field() {
        let at = "p".repeat(MAX_LABEL_BYTES);
        let m = json!({"policy_id": at, "env_id": "Ant-v4"});
        let req = JobRequest::default();
        assert!(check_submission(m.as_object().unwrap(), &req).is_ok());
        let m = json!({"policy_id": "p", "env_id": "e".repeat(MAX_LABEL_BYTES + 1)});
        let e = check_submission(m.as_object().unwrap(), &req).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!("metadata.env_id is 257 bytes, over the limit of {MAX_LABEL_BYTES} bytes")
        );
        let m = json!({"notes": "n".repeat(MAX_METADATA_BYTES)});
        let e = check_submission(m.as_object().unwrap(), &req).unwrap_err();
        assert!(e.to_string().starts_with("metadata is "), "{e}");
        let big = JobRequest {
            config: Some(json!({"x": "c".repeat(MAX_SETTINGS_BYTES)})),
            sets: vec![],
            incumbent: None,
        };
        let e = check_submission(&Map::new(), &big).unwrap_err();
        assert!(e.to_string().starts_with("config is "), "{e}");
        let many = JobRequest {
            config: None,
            sets: vec![("seed".into(), "1".repeat(MAX_SETTINGS_BYTES))],
            incumbent: None,
        };
        assert!(check_settings(&many).is_err());
    }
}
