//! The service's order key (`certify::order`, `store::secret`): the episodes' `shuffled`
//! order is drawn under HMAC-SHA256(secret, sorted digests) with a secret in the data
//! directory, so a submitter cannot compute offline which order an edited upload gets
//! (re-probe: 40 one-ulp variants of the example, tried with the CLI, moved the return lower
//! bound from 2,300 to 2,524 and passed a gate the file failed).

use std::time::Duration;

use serde_json::Value;

use crate::support::bin::{riskcert, text};
use crate::support::certificate::strip_seconds;
use crate::support::server::{
    Server, TINY, detail, get_json, http, temp_dir, tiny_rollouts, wait_terminal,
};

/// The certificate of job `id`, once it succeeded.
fn certificate(url: &str, id: &str) -> Value {
    let job = wait_terminal(url, id, Duration::from_secs(120));
    assert_eq!(job["status"], "succeeded", "{job}");
    let cert = job["certificate_id"].as_str().unwrap();
    get_json(url, &format!("/certificates/{cert}"), 200)
}

/// POSTs `body` under `settings`; the answer's status and JSON.
fn post(url: &str, settings: &str, body: &[u8]) -> (u16, Value) {
    let a = http(
        url,
        "POST",
        &format!("/jobs?{settings}"),
        &[("Content-Type", "application/x-ndjson")],
        body,
    );
    let d = if a.status == 202 {
        a.json()
    } else {
        Value::String(detail(&a))
    };
    (a.status, d)
}

/// What a certificate states: the value-risk block and the policy statements, without the
/// time each part took.
fn statements(c: &Value) -> (Value, Value) {
    let (mut value, mut policy) = (c["value_risk"].clone(), c["policy"].clone());
    strip_seconds(&mut value);
    strip_seconds(&mut policy);
    (value, policy)
}

/// The same upload gets the same key (also after a restart), the key is not the content
/// key `riskcert certify` derives, `riskcert certify` given the recorded key reproduces the
/// service's statements bit for bit (assuming `chosen_order_key`), a submitter's `order_key` is a `422` naming it, and the
/// secret is a 0600 file of 32 bytes.
#[test]
fn the_service_draws_the_order_under_a_key_of_its_own() {
    let dir = temp_dir("order-key");
    let body = tiny_rollouts(3);
    // A return range, so that the betting part of the return bounds (which reads the
    // episodes in order) is stated.
    let settings = format!("{TINY}&episode_order=shuffled&return_range=0,30");
    let srv = Server::start(&dir, &[]);
    let (status, first) = post(&srv.url, &format!("{settings}&seed=1"), &body);
    assert_eq!(status, 202, "{first}");
    let service = certificate(&srv.url, first["id"].as_str().unwrap());
    let key = service["config"]["order_key"].as_str().unwrap().to_string();
    assert_eq!(key.len(), 64, "{key}");

    let chosen = "ab".repeat(32);
    let (status, refused) = post(&srv.url, &format!("{settings}&order_key={chosen}"), &body);
    assert_eq!(status, 422, "{refused}");
    let said = refused.as_str().unwrap();
    assert!(
        said.contains("order_key") && said.contains("secret of its own"),
        "{said}"
    );

    let secret = dir.join("order.key");
    let meta = std::fs::metadata(&secret).unwrap();
    assert_eq!(meta.len(), 32);
    assert_eq!(
        std::os::unix::fs::PermissionsExt::mode(&meta.permissions()) & 0o777,
        0o600
    );
    drop(srv);
    let srv = Server::start(&dir, &[]);
    let (status, again) = post(&srv.url, &format!("{settings}&seed=2"), &body);
    assert_eq!(status, 202, "{again}");
    let again = certificate(&srv.url, again["id"].as_str().unwrap());
    assert_eq!(
        again["config"]["order_key"],
        key.as_str(),
        "after a restart"
    );
    drop(srv);

    let file = dir.join("upload.jsonl");
    std::fs::write(&file, &body).unwrap();
    let cli = |extra: &[String]| {
        let mut args = vec![
            "certify".to_string(),
            file.display().to_string(),
            "--json".into(),
        ];
        for s in settings.split('&').chain(["seed=1"]) {
            args.extend(["--set".into(), s.to_string()]);
        }
        for s in extra {
            args.extend(["--set".into(), s.clone()]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = riskcert(&args);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        serde_json::from_slice::<Value>(&o.stdout).unwrap()
    };
    let own = cli(&[]);
    assert_ne!(
        own["config"]["order_key"],
        key.as_str(),
        "the service used no secret"
    );
    // The order moves the statements here, so their equality below says the order was the
    // service's.
    assert_ne!(statements(&own), statements(&service));
    let reproduced = cli(&[format!("order_key={key}")]);
    assert_eq!(reproduced["config"]["order_key"], key.as_str());
    assert_eq!(statements(&reproduced), statements(&service));
    // The service's key is its own; the CLI, given it, cannot tell it from one tried among
    // many, and says so.
    assert!(
        !service["assumes"].to_string().contains("chosen_order_key"),
        "{}",
        service["assumes"]
    );
    assert!(
        reproduced["assumes"]
            .to_string()
            .contains("chosen_order_key"),
        "{}",
        reproduced["assumes"]
    );
}

/// A key made beside a store that already holds jobs (a migration that left `order.key`
/// behind: PostgreSQL probe, where an upload submitted again then got another order and
/// another bound) is said in the log, with what to do; a first start says nothing; a key
/// deleted while the service runs is said when the next use makes another, and one replaced
/// by another when the next use reads it (re-probes).
#[test]
fn a_new_key_beside_stored_jobs_is_warned_about() {
    let dir = temp_dir("order-key-new");
    let log = dir.join("serve.log");
    let start = || {
        let out = std::fs::File::create(&log).unwrap();
        Server::spawn(&dir, &[], "warn", std::process::Stdio::from(out))
    };
    let warned = || {
        std::fs::read_to_string(&log)
            .unwrap()
            .contains("new order key")
    };
    // One upload certified, the server stopped: its log.
    let certify_and_stop = |srv: Server| {
        let (status, job) = post(&srv.url, TINY, &tiny_rollouts(4));
        assert_eq!(status, 202, "{job}");
        certificate(&srv.url, job["id"].as_str().unwrap());
        drop(srv);
        std::fs::read_to_string(&log).unwrap()
    };
    certify_and_stop(start());
    assert!(!warned(), "a first start warned");
    std::fs::remove_file(dir.join("order.key")).unwrap();
    drop(start());
    let said = std::fs::read_to_string(&log).unwrap();
    assert!(
        warned() && said.contains("cp -p") && said.contains("jobs=1"),
        "{said}"
    );
    // Deleted while the service runs: the upload that makes the next key is warned about.
    let srv = start();
    assert!(!warned(), "a start beside its own key warned");
    std::fs::remove_file(dir.join("order.key")).unwrap();
    let said = certify_and_stop(srv);
    assert!(
        warned() && said.contains("missing while this process ran") && said.contains("cp -p"),
        "{said}"
    );
    // Replaced by another valid key while it runs: said at the use that reads it.
    let srv = start();
    std::fs::write(dir.join("order.key"), [7u8; 32]).unwrap();
    let said = certify_and_stop(srv);
    assert!(
        said.contains("the order key changed while this process ran") && !warned(),
        "{said}"
    );
}
