//! deploy/compose.yaml.

use super::*;
use serde_json::json;

fn duration_field(v: &Value, what: &str) -> f64 {
    seconds(v.as_str().unwrap_or_else(|| panic!("{what}: no duration")))
}

/// A compose service's environment (a map or `KEY=VALUE` list) over its env file.
fn service_env(svc: &Value, env_file: &BTreeMap<String, String>) -> BTreeMap<String, String> {
    let mut env = env_file.clone();
    match &svc["environment"] {
        Value::Object(m) => {
            for (k, v) in m {
                let v = match v {
                    Value::String(s) => s.clone(),
                    other => other.to_string(),
                };
                env.insert(k.clone(), v);
            }
        }
        Value::Array(a) => {
            for kv in a {
                let (k, v) = kv.as_str().unwrap().split_once('=').unwrap();
                env.insert(k.to_string(), v.to_string());
            }
        }
        _ => {}
    }
    env
}

/// compose.yaml: PostgreSQL, one API (`serve --workers 0`) and two workers on one database
/// and one shared data volume, the env file's keys known, every flag and explicit variable
/// known to its command, healthchecks on public routes at each process's port, stop grace
/// periods longer than the drains, and a token file the API's user can read.
#[test]
fn compose_runs_postgres_one_api_and_two_workers_on_one_volume() {
    let doc = yaml_docs(&read("compose.yaml"), "compose.yaml").remove(0);
    let services = doc["services"].as_object().unwrap();
    assert!(
        services["postgres"]["image"]
            .as_str()
            .unwrap()
            .starts_with("postgres:")
    );
    assert!(services["postgres"]["healthcheck"].is_object());
    let api = &services["api"];
    let worker = &services["worker"];
    let volume = doc["volumes"].as_object().unwrap();
    let mut mounts = BTreeSet::new();
    for (name, svc, sub) in [("api", api, "serve"), ("worker", worker, "worker")] {
        let command = strings(&svc["command"]);
        assert_eq!(command[0], sub, "{name}: {command:?}");
        let accepts = cli().of(sub);
        accepts.check_flags(name, &command);
        let file = svc["env_file"].as_str().expect("an env_file");
        let from_file = env_file(&read(file));
        for k in from_file.keys() {
            assert!(cli().known_var(k), "{file}: {k} is no riskcert variable");
        }
        let explicit: Vec<String> = svc["environment"]
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect();
        accepts.check_vars(name, &explicit);
        let env = service_env(svc, &from_file);
        let data_dir = &env["RISKCERT_DATA_DIR"];
        let vol = strings(&svc["volumes"]);
        let mount = vol
            .iter()
            .find(|m| m.split(':').nth(1) == Some(data_dir.as_str()))
            .unwrap_or_else(|| {
                panic!("{name}: nothing mounted at its data dir {data_dir}: {vol:?}")
            });
        let source = mount.split(':').next().unwrap();
        assert!(
            volume.contains_key(source),
            "{name}: {source} is no named volume"
        );
        mounts.insert(mount.clone());
        let db = &env["RISKCERT_DATABASE_URL"];
        assert!(
            db.starts_with("postgres://") && db.contains("@postgres:5432/"),
            "{name}: {db}"
        );
        assert_eq!(
            svc["depends_on"]["postgres"]["condition"], "service_healthy",
            "{name}"
        );
        let port = match sub {
            "serve" => port_of(&env["RISKCERT_BIND"]),
            _ => port_of(&env["RISKCERT_WORKER_LISTEN"]),
        };
        let test = strings(&svc["healthcheck"]["test"]);
        let url = test
            .iter()
            .find(|a| a.starts_with("http://"))
            .unwrap_or_else(|| panic!("{name}: healthcheck {test:?}"));
        assert_eq!(public_path(name, url), "/livez");
        assert_eq!(
            port_of(url.trim_start_matches("http://").split('/').next().unwrap()),
            port,
            "{name}"
        );
        let drain = seconds(&env["RISKCERT_DRAIN"]);
        let grace = duration_field(&svc["stop_grace_period"], name);
        let needed = match sub {
            "serve" => {
                drain
                    + seconds(
                        env.get("RISKCERT_SHUTDOWN_GRACE")
                            .map_or("10s", |s| s.as_str()),
                    )
            }
            _ => drain,
        };
        assert!(
            grace > needed,
            "{name}: stop_grace_period {grace}s ≤ drain (+ grace) {needed}s"
        );
    }
    assert_eq!(
        mounts.len(),
        1,
        "API and workers share one volume at one path: {mounts:?}"
    );
    let cmd = strings(&api["command"]);
    assert!(
        cmd.windows(2).any(|w| w == ["--workers", "0"]),
        "the API runs no fits: {cmd:?}"
    );
    assert_eq!(worker["deploy"]["replicas"], 2);
    assert!(api["ports"].as_array().is_some_and(|p| !p.is_empty()));
    // The token file is readable by the image's user: a `file:` secret is a bind mount
    // keeping its host owner and mode (0600, another uid), which Compose cannot change, so
    // the secret comes from the environment, written for uid 10001 (the Dockerfile's USER).
    let token_file = &service_env(api, &BTreeMap::new())["RISKCERT_TOKEN_FILE"];
    let secret = &api["secrets"][0];
    let name = secret["source"].as_str().expect("the long secret syntax");
    assert_eq!(token_file, &format!("/run/secrets/{name}"));
    assert_eq!(
        (&secret["uid"], &secret["gid"]),
        (&json!("10001"), &json!("10001"))
    );
    assert_eq!(secret["mode"], json!(0o400));
    let source = doc["secrets"][name].as_object().unwrap();
    assert!(
        source.contains_key("environment") && !source.contains_key("file"),
        "{source:?}"
    );
}
