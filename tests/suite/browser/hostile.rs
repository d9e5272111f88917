//! Strings a submitter chose stay in their place: a Unicode direction override (U+202E) in
//! a policy id cannot reorder the text after it on any page (each such string is isolated,
//! or alone in its block), and a long unbreakable one does not widen the page.

use super::wait_certificate;
use super::webdriver::{Driver, missing_browser};
use crate::support::example_validation;
use crate::support::server::{QUICK, Server, http, temp_dir};
use serde_json::json;

/// The offending text nodes: a U+202E not inside an inline bidi isolate, with text after it
/// in its block (where an override runs on to; blocks are isolates of their own); then
/// whether the page scrolls sideways.
const CHECK: &str = "\
    const out = []; \
    const w = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT); \
    while (w.nextNode()) { \
      const t = w.currentNode; \
      if (!t.data.includes('\\u202e')) continue; \
      let el = t.parentElement, isolated = false; \
      while (el && el !== document.body) { \
        const cs = getComputedStyle(el); \
        if (cs.display !== 'inline') break; \
        if (['isolate', 'isolate-override', 'plaintext'].includes(cs.unicodeBidi)) { isolated = true; break; } \
        el = el.parentElement; \
      } \
      const alone = el && el.textContent.trim().endsWith(t.data.trim()); \
      if (!isolated && !alone) out.push(el ? el.tagName + ': ' + el.textContent.slice(0, 80) : 'body'); \
    } \
    const e = document.documentElement; \
    return [out, e.scrollWidth > e.clientWidth + 1];";

/// The example's validation rollouts (JSONL) with `policy_id` set to `policy`.
fn with_policy_id(policy: &str) -> Vec<u8> {
    let mut text = String::new();
    std::io::Read::read_to_string(
        &mut flate2::read::MultiGzDecoder::new(std::fs::File::open(example_validation()).unwrap()),
        &mut text,
    )
    .unwrap();
    let (first, rest) = text.split_once('\n').unwrap();
    let mut meta: serde_json::Value = serde_json::from_str(first).unwrap();
    meta["metadata"]["policy_id"] = json!(policy);
    format!("{meta}\n{rest}").into_bytes()
}

#[test]
fn a_direction_override_in_a_policy_id_stays_in_its_place() {
    if let Some(why) = missing_browser() {
        eprintln!("{why}");
        return;
    }
    let dir = temp_dir("browser-hostile");
    let srv = Server::start(&dir, &[]);
    let url = srv.url.clone();
    // 209 bytes, under the 256-byte limit: an override, then 200 letters without a break.
    let policy = format!("team-a\u{202e}{}", "x".repeat(200));
    let body = with_policy_id(&policy);
    let certs: Vec<String> = (1..=2)
        .map(|seed| {
            let a = http(
                &url,
                "POST",
                &format!("/jobs?{QUICK}&seed={seed}"),
                &[("Content-Type", "application/x-ndjson")],
                &body,
            );
            assert_eq!(a.status, 202, "{}", String::from_utf8_lossy(&a.body));
            wait_certificate(&url, a.json()["id"].as_str().unwrap())
        })
        .collect();
    let policy = policy.replace('\u{202e}', "%E2%80%AE");
    let driver = Driver::start();
    let profile = temp_dir("browser-hostile-profile");
    let b = driver.session(&profile);
    let pages = [
        format!("/ui/certificates/{}", certs[0]),
        format!("/ui/compare?ids={},{}", certs[0], certs[1]),
        format!("/ui/policies/{policy}"),
        "/ui/policies".to_string(),
        "/ui/certificates".to_string(),
        "/ui/".to_string(),
    ];
    for page in &pages {
        assert_eq!(b.open(&format!("{url}{page}")), "ready", "{page}");
        let found = b.js(CHECK, json!([]));
        assert_eq!(
            found,
            json!([[], false]),
            "{page}: overrides not isolated, page wider than the window"
        );
        b.assert_clean_console(page);
    }
    b.screenshot("jobs-hostile-policy-id", 1280);
    let _ = std::fs::remove_dir_all(&profile);
}
