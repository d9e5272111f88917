//! deploy/k8s: the Kubernetes manifests.

use super::*;

/// Every manifest under deploy/k8s, by kind and name.
fn manifests() -> BTreeMap<(String, String), Value> {
    let dir = deploy().join("k8s");
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_str().unwrap().to_string();
        if name == "kustomization.yaml" {
            continue;
        }
        for d in yaml_docs(&std::fs::read_to_string(&p).unwrap(), &name) {
            let kind = d["kind"]
                .as_str()
                .unwrap_or_else(|| panic!("{name}: no kind"))
                .to_string();
            let n = d["metadata"]["name"].as_str().unwrap().to_string();
            assert!(
                out.insert((kind.clone(), n.clone()), d).is_none(),
                "{kind}/{n} twice"
            );
        }
    }
    out
}

fn labels_match(selector: &Value, labels: &Value) -> bool {
    let sel = selector["matchLabels"]
        .as_object()
        .or(selector.as_object())
        .unwrap();
    !sel.is_empty() && sel.iter().all(|(k, v)| &labels[k] == v)
}

/// The effective environment of a container: its envFrom ConfigMaps, then `env` (values,
/// or `secret:NAME/KEY` for a secretKeyRef).
fn container_env(c: &Value, all: &BTreeMap<(String, String), Value>) -> BTreeMap<String, String> {
    let mut env = BTreeMap::new();
    for from in c["envFrom"].as_array().into_iter().flatten() {
        let cm = from["configMapRef"]["name"].as_str().unwrap();
        let data = &all[&("ConfigMap".to_string(), cm.to_string())]["data"];
        for (k, v) in data.as_object().unwrap() {
            assert!(
                cli().known_var(k),
                "ConfigMap {cm}: {k} is no riskcert variable"
            );
            env.insert(k.clone(), v.as_str().unwrap().to_string());
        }
    }
    for e in c["env"].as_array().into_iter().flatten() {
        let k = e["name"].as_str().unwrap().to_string();
        let v = match e["value"].as_str() {
            Some(v) => v.to_string(),
            None => {
                let r = &e["valueFrom"]["secretKeyRef"];
                let (s, key) = (r["name"].as_str().unwrap(), r["key"].as_str().unwrap());
                let secret = &all[&("Secret".to_string(), s.to_string())];
                assert!(
                    secret["stringData"][key].is_string(),
                    "Secret {s} has no key {key}"
                );
                format!("secret:{s}/{key}")
            }
        };
        env.insert(k, v);
    }
    env
}

/// The seconds a `preStop` hook waits (`sleep N`).
fn pre_stop_seconds(c: &Value) -> f64 {
    let hook = &c["lifecycle"]["preStop"];
    if let Some(s) = hook["sleep"]["seconds"].as_f64() {
        return s;
    }
    let cmd = strings(&hook["exec"]["command"]);
    assert_eq!(
        cmd.first().map(String::as_str),
        Some("sleep"),
        "preStop: {cmd:?}"
    );
    cmd[1].parse().unwrap()
}

/// deploy/k8s: the objects of issue 14 (listed in kustomization.yaml), each Deployment's
/// commands, flags and variables known, probes on public routes at declared ports, grace
/// periods covering preStop + drain (+ shutdown grace), non-root pods, the ReadWriteMany
/// PVC mounted at the data directory by every pod, the token Secret mounted where the token
/// file points, and Service, PDB and ServiceMonitor selectors that select something.
#[test]
fn kubernetes_manifests_are_consistent() {
    let all = manifests();
    let kust = yaml_docs(&read("k8s/kustomization.yaml"), "kustomization.yaml").remove(0);
    let listed: BTreeSet<String> = strings(&kust["resources"]).into_iter().collect();
    let files: BTreeSet<String> = std::fs::read_dir(deploy().join("k8s"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n != "kustomization.yaml")
        .collect();
    assert_eq!(listed, files, "kustomization.yaml lists every manifest");
    let get = |kind: &str, name: &str| {
        all.get(&(kind.to_string(), name.to_string()))
            .unwrap_or_else(|| {
                panic!(
                    "no {kind}/{name}; have {:?}",
                    all.keys().collect::<Vec<_>>()
                )
            })
    };
    for kind in [
        "Deployment",
        "Service",
        "Secret",
        "PersistentVolumeClaim",
        "PodDisruptionBudget",
        "ServiceMonitor",
    ] {
        assert!(all.keys().any(|(k, _)| k == kind), "no {kind}");
    }
    let pvc = get("PersistentVolumeClaim", "riskcert-uploads");
    assert!(strings(&pvc["spec"]["accessModes"]).contains(&"ReadWriteMany".to_string()));

    let example: Value = serde_json::from_str(&read("gate-policies.example.json")).unwrap();
    let cm = get("ConfigMap", "riskcert-gate-policies");
    let policies: Value =
        serde_json::from_str(cm["data"]["gate-policies.json"].as_str().unwrap()).unwrap();
    // The same policies, every one of them (a subset would make `policy=prod` a 400 on a
    // cluster while it passes everywhere else).
    assert_eq!(
        policies, example,
        "the ConfigMap's gate policies differ from deploy/gate-policies.example.json"
    );

    let mut pod_labels = Vec::new();
    for (name, sub) in [("riskcert-api", "serve"), ("riskcert-worker", "worker")] {
        let d = get("Deployment", name);
        let pod = &d["spec"]["template"];
        assert!(
            labels_match(&d["spec"]["selector"], &pod["metadata"]["labels"]),
            "{name}: selector"
        );
        pod_labels.push(pod["metadata"]["labels"].clone());
        let spec = &pod["spec"];
        let c = &spec["containers"][0];
        let args = strings(&c["args"]);
        assert_eq!(args[0], sub, "{name}: {args:?}");
        let accepts = cli().of(sub);
        accepts.check_flags(name, &args);
        let explicit: Vec<String> = c["env"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["name"].as_str().unwrap().to_string())
            .collect();
        accepts.check_vars(name, &explicit);
        let env = container_env(c, &all);
        assert!(
            env["RISKCERT_DATABASE_URL"].starts_with("secret:"),
            "{name}: the database URL comes from the Secret"
        );

        let sc = &spec["securityContext"];
        assert_eq!(sc["runAsNonRoot"], true, "{name}");
        assert!(sc["runAsUser"].as_i64().unwrap() > 0, "{name}");
        assert_eq!(
            c["securityContext"]["allowPrivilegeEscalation"], false,
            "{name}"
        );

        // The shared volume at the data directory.
        let data_dir = &env["RISKCERT_DATA_DIR"];
        let mount = c["volumeMounts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|m| m["mountPath"] == data_dir.as_str())
            .unwrap_or_else(|| panic!("{name}: nothing at {data_dir}"));
        let vol = spec["volumes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|v| v["name"] == mount["name"])
            .unwrap();
        assert_eq!(
            vol["persistentVolumeClaim"]["claimName"], "riskcert-uploads",
            "{name}"
        );

        // Probes: public routes on a declared port, the one the process listens on.
        let ports: BTreeMap<String, i64> = c["ports"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                (
                    p["name"].as_str().unwrap().to_string(),
                    p["containerPort"].as_i64().unwrap(),
                )
            })
            .collect();
        let listen = match sub {
            "serve" => port_of(&env["RISKCERT_BIND"]),
            _ => port_of(&env["RISKCERT_WORKER_LISTEN"]),
        };
        for (probe, path) in [("livenessProbe", "/livez"), ("readinessProbe", "/readyz")] {
            let p = &c[probe]["httpGet"];
            assert_eq!(
                public_path(name, p["path"].as_str().unwrap()),
                path,
                "{name} {probe}"
            );
            let port = p["port"]
                .as_str()
                .map_or_else(|| p["port"].as_i64().unwrap(), |n| ports[n]);
            assert_eq!(
                port,
                i64::from(listen),
                "{name} {probe}: not the port the process listens on"
            );
        }
        let drain = seconds(
            &env.get("RISKCERT_DRAIN")
                .cloned()
                .or_else(|| accepts.default_of("--drain"))
                .unwrap_or_else(|| panic!("{name}: no drain")),
        );
        let grace = spec["terminationGracePeriodSeconds"].as_f64().unwrap();
        let needed = match sub {
            "serve" => {
                let shutdown = env
                    .get("RISKCERT_SHUTDOWN_GRACE")
                    .cloned()
                    .or_else(|| accepts.default_of("--shutdown-grace"))
                    .unwrap();
                pre_stop_seconds(c) + drain + seconds(&shutdown)
            }
            _ => drain,
        };
        assert!(
            grace > needed,
            "{name}: terminationGracePeriodSeconds {grace} ≤ {needed}"
        );
        if sub == "serve" {
            assert_eq!(
                args.windows(2)
                    .find(|w| w[0] == "--workers")
                    .map(|w| w[1].as_str()),
                Some("0"),
                "the API runs no fits"
            );
            // The token file is the Secret's `tokens`, mounted where RISKCERT_TOKEN_FILE points.
            let file = Path::new(&env["RISKCERT_TOKEN_FILE"]);
            let m = c["volumeMounts"]
                .as_array()
                .unwrap()
                .iter()
                .find(|m| Path::new(m["mountPath"].as_str().unwrap()) == file.parent().unwrap())
                .expect("the token file's directory is mounted");
            let v = spec["volumes"]
                .as_array()
                .unwrap()
                .iter()
                .find(|v| v["name"] == m["name"])
                .unwrap();
            let item = &v["secret"]["items"][0];
            assert_eq!(item["path"].as_str(), file.file_name().unwrap().to_str());
            let secret = get("Secret", v["secret"]["secretName"].as_str().unwrap());
            let tokens = secret["stringData"][item["key"].as_str().unwrap()]
                .as_str()
                .unwrap();
            for t in tokens.lines().filter(|l| !l.trim().is_empty()) {
                let (secret, scope) = t.rsplit_once(':').unwrap_or((t, "write"));
                assert!(
                    secret.len() >= 16 && ["write", "read", "metrics"].contains(&scope),
                    "token line `{t}`"
                );
            }
            let gp = args
                .windows(2)
                .find(|w| w[0] == "--gate-policies")
                .map(|w| w[1].clone())
                .unwrap();
            assert!(
                c["volumeMounts"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|m| gp.starts_with(m["mountPath"].as_str().unwrap())),
                "{gp} is mounted"
            );
        }
    }
    // Services select pods; PDBs select pods; the ServiceMonitor selects Services by a
    // port name they have, at a public path.
    let services: Vec<&Value> = all
        .iter()
        .filter(|((k, _), _)| k == "Service")
        .map(|(_, v)| v)
        .collect();
    for s in &services {
        assert!(
            pod_labels
                .iter()
                .any(|l| labels_match(&s["spec"]["selector"], l)),
            "Service {} selects no pod",
            s["metadata"]["name"]
        );
    }
    for ((k, n), pdb) in all.iter().filter(|((k, _), _)| k == "PodDisruptionBudget") {
        assert!(
            pod_labels
                .iter()
                .any(|l| labels_match(&pdb["spec"]["selector"], l)),
            "{k}/{n} selects no pod"
        );
    }
    let sm = get("ServiceMonitor", "riskcert");
    let selected: Vec<&&Value> = services
        .iter()
        .filter(|s| labels_match(&sm["spec"]["selector"], &s["metadata"]["labels"]))
        .collect();
    assert!(
        selected.len() >= 2,
        "the ServiceMonitor selects the API and worker Services"
    );
    for ep in sm["spec"]["endpoints"].as_array().unwrap() {
        assert_eq!(
            public_path("ServiceMonitor", ep["path"].as_str().unwrap()),
            "/metrics"
        );
        let port = ep["port"].as_str().unwrap();
        assert!(
            selected.iter().any(|s| s["spec"]["ports"]
                .as_array()
                .unwrap()
                .iter()
                .any(|p| p["name"] == port)),
            "no selected Service has a port named {port}"
        );
    }
}
