//! Gates: `certify::gate` on hand-made certificates (statements only, requirements, named
//! policies, policy files) and the parsing of gate conditions and requests. The black-box
//! tests through the binary (`riskcert serve`, `riskcert gate`, `certify --gate`) are in
//! `gate_service`.

use riskcert::certify::gate::{
    self, Gate, GatePolicies, GateRequest, GateSpec, GateVerdict, Requirements, Target, Verdict,
};
use serde_json::{Value, json};

fn cert() -> Value {
    json!({
        "schema": "riskcert.certificate/v1",
        "id": "cert-1",
        "job_id": "job-1",
        "input": {"metadata": {"env_id": "Ant-v4"}},
        "config": {"loss": {"kind": "clipped_squared", "clip": 500000.0}, "sample_unit": "episode",
                   "delta": 0.025, "delta_mc": 0.01, "return_range": [0.0, 4000.0], "seed": 0},
        "assumes": ["iid_episodes"],
        "value_risk": {"bound": 0.0312, "bound_raw": 15600.0, "confidence": 0.965, "test": null,
                       "train": 0.01, "empirical": 0.02, "method": "recursive",
                       "portions": [{"b_t": 0.2}, {"b_t": 0.04}]},
        "policy": {
            "failure_rate_upper_bound": {"value": 0.25, "delta": 0.025},
            "return_lower_bound": {"value": 2500.0, "delta": 0.025, "confidence": 0.975},
            "mean_return": 2979.8,
            "notes": [
                "policy statements assume the episodes are i.i.d.",
                "cvar_upper_bound is absent: it needs a declared return range"
            ]
        },
        "notes": ["the value-risk bound 0.8160 is no better than the constant-predictor baseline"]
    })
}

/// The certificate of the F10 game: sample_unit=transition, δ = 0.9, δ_mc = 0.05, clip 1e15.
fn gamed() -> Value {
    let mut c = cert();
    c["assumes"] = json!(["iid_episodes", "iid_transitions"]);
    c["config"]["sample_unit"] = json!("transition");
    c["config"]["loss"]["clip"] = json!(1e15);
    c["value_risk"]["bound"] = json!(0.00497);
    c["value_risk"]["confidence"] = json!(1.0 - 0.9 - 0.05);
    c
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

fn gate_of(metric: &str, target: Target) -> Gate {
    Gate::new(metric, target, Requirements::default()).unwrap()
}

/// An upper bound under its maximum passes, with the margin, the confidence, the assumptions
/// and both default requirements (met) in the verdict.
#[test]
fn max_pass_with_positive_margin() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.05));
    assert_eq!(v.verdict, Verdict::Pass);
    assert_eq!(v.value, Some(0.0312));
    assert_eq!(v.target, 0.05);
    assert_eq!(v.comparison, "max");
    assert!(close(v.margin.unwrap(), 0.05 - 0.0312));
    assert_eq!(
        v.reason,
        "value_risk.bound = 0.0312 ≤ 0.05 (margin 0.0188), with confidence 0.965, assuming iid_episodes"
    );
    assert_eq!(v.certificate_id.as_deref(), Some("cert-1"));
    assert_eq!(v.job_id.as_deref(), Some("job-1"));
    assert_eq!(v.job_status, None);
    assert_eq!(v.confidence, Some(0.965));
    assert_eq!(v.assumptions, ["iid_episodes"]);
    assert!(
        v.line()
            .starts_with("PASS: value_risk.bound = 0.0312 ≤ 0.05")
    );
    // Both default requirements were checked, and met.
    let names: Vec<&str> = v
        .requirements
        .iter()
        .map(|r| r.requirement.as_str())
        .collect();
    assert_eq!(names, ["min_confidence", "assumptions"]);
    assert!(v.requirements.iter().all(|r| r.met), "{:?}", v.requirements);
}

/// An upper bound over its maximum fails, with a negative margin.
#[test]
fn max_fail_with_negative_margin() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.01));
    assert_eq!(v.verdict, Verdict::Fail);
    assert!(close(v.margin.unwrap(), 0.01 - 0.0312));
    assert!(v.reason.contains("0.0312 > 0.01"), "{}", v.reason);
    assert!(v.line().starts_with("FAIL: "));
}

/// Equality meets the target, on both sides.
#[test]
fn boundary_equal_passes() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.0312));
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    assert_eq!(v.margin, Some(0.0));
    let v = gate::evaluate(&cert(), "policy.return_lower_bound", Target::Min(2500.0));
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    assert_eq!(v.margin, Some(0.0));
}

/// A lower bound is gated with `min`; its confidence is the statement's own `confidence`.
#[test]
fn min_on_a_lower_bound() {
    let v = gate::evaluate(&cert(), "policy.return_lower_bound", Target::Min(2000.0));
    assert_eq!(v.verdict, Verdict::Pass);
    assert_eq!(v.comparison, "min");
    assert!(close(v.margin.unwrap(), 500.0));
    assert_eq!(v.confidence, Some(0.975));
    assert!(v.reason.contains("≥ 2000"), "{}", v.reason);
    let v = gate::evaluate(&cert(), "policy.return_lower_bound", Target::Min(3000.0));
    assert_eq!(v.verdict, Verdict::Fail);
    assert!(v.reason.contains("< 3000"), "{}", v.reason);
}

/// A policy statement without `confidence` has confidence 1 − δ; `.value` reads the same.
#[test]
fn statement_objects_read_through_value() {
    let v = gate::evaluate(&cert(), "policy.failure_rate_upper_bound", Target::Max(0.3));
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    assert_eq!(v.value, Some(0.25));
    assert!(close(v.confidence.unwrap(), 0.975));
    let w = gate::evaluate(
        &cert(),
        "policy.failure_rate_upper_bound.value",
        Target::Max(0.3),
    );
    assert_eq!(w.value, Some(0.25));
    assert_eq!(w.verdict, Verdict::Pass);
    let v = gate::evaluate(&cert(), "policy.failure_rate_upper_bound", Target::Max(0.2));
    assert_eq!(v.verdict, Verdict::Fail);
    // F10's second game: `policy.delta=0.99` (confidence 0.01) is inconclusive by default.
    let mut c = cert();
    c["policy"]["failure_rate_upper_bound"] = json!({"value": 0.01, "delta": 0.99});
    let v = gate::evaluate(&c, "policy.failure_rate_upper_bound", Target::Max(0.3));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(
        v.reason.contains("confidence 0.01 < min_confidence 0.95"),
        "{}",
        v.reason
    );
}

/// Estimates, settings, unknown paths and bounds on the wrong side are refused when the gate
/// is made, naming the metric; through `evaluate` they are inconclusive, never a pass.
#[test]
fn only_statements_can_be_gated() {
    for metric in [
        "value_risk.test",
        "value_risk.train",
        "value_risk.empirical",
        "value_risk.confidence",
        "value_risk.portions.1.b_t",
        "policy.mean_return",
        "policy",
        "config.loss.clip",
        "nonexistent.metric",
        "value_risk.bound.value",
        "",
        "value_risk..bound",
    ] {
        let e = Gate::new(metric, Target::Max(f64::MAX), Requirements::default()).unwrap_err();
        assert!(
            e.contains(&format!("`{metric}`")) && e.contains("not a statement"),
            "{metric}: {e}"
        );
        let v = gate::evaluate(&cert(), metric, Target::Max(f64::MAX));
        assert_eq!(v.verdict, Verdict::Inconclusive, "{metric}");
        assert_eq!(v.value, None);
        assert!(v.reason.contains("not a statement"), "{}", v.reason);
    }
    for (metric, target, wants) in [
        ("policy.return_lower_bound", Target::Max(1.0), "`min`"),
        (
            "comparison.return_difference_lower_bound",
            Target::Max(1.0),
            "`min`",
        ),
        ("value_risk.bound", Target::Min(-1.0), "`max`"),
        ("policy.failure_rate_upper_bound", Target::Min(0.0), "`max`"),
        ("policy.return_upper_bound", Target::Min(0.0), "`max`"),
    ] {
        let e = Gate::new(metric, target, Requirements::default()).unwrap_err();
        assert!(e.contains(metric) && e.contains(wants), "{metric}: {e}");
    }
    // Every statement of the table can be gated on its side.
    for s in gate::STATEMENTS {
        let target = match s.side {
            gate::Side::Upper => Target::Max(1.0),
            gate::Side::Lower => Target::Min(1.0),
        };
        Gate::new(s.metric, target, Requirements::default()).unwrap();
    }
    let e = Gate::new(
        "value_risk.bound",
        Target::Max(f64::INFINITY),
        Requirements::default(),
    )
    .unwrap_err();
    assert!(e.contains("finite"), "{e}");
}

/// A statement of the table that this certificate lacks is inconclusive, quoting the
/// certificate's note about it when there is one.
#[test]
fn absent_statement_is_inconclusive_and_quotes_the_note() {
    let v = gate::evaluate(&cert(), "policy.cvar_upper_bound", Target::Max(0.5));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(v.reason.contains("policy.cvar_upper_bound"), "{}", v.reason);
    assert!(v.reason.contains("declared return range"), "{}", v.reason);
    let v = gate::evaluate(
        &cert(),
        "comparison.failure_rate_difference_upper_bound",
        Target::Max(0.5),
    );
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(v.reason.contains("absent"), "{}", v.reason);
    assert!(!v.reason.contains("notes"), "{}", v.reason);
    // NaN in a certificate serializes as null: never a pass.
    let mut nan = cert();
    nan["value_risk"]["bound"] = json!(f64::NAN);
    let v = gate::evaluate(&nan, "value_risk.bound", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(v.reason.contains("null"), "{}", v.reason);
}

/// A confidence just under `min_confidence` is written in full on both sides, never as
/// "0.965 < 0.965".
#[test]
fn a_confidence_just_short_is_written_in_full() {
    let g = gate::parse_gate("value_risk.bound<=1 min_confidence=0.9650000001").unwrap();
    let mut c = cert();
    c["value_risk"]["confidence"] = json!(0.965);
    let v = g.evaluate(&c);
    assert_eq!(v.verdict, Verdict::Inconclusive, "{}", v.reason);
    assert!(
        v.reason
            .contains("confidence 0.965 < min_confidence 0.9650000001"),
        "{}",
        v.reason
    );
}

/// The F10 game (δ = 0.9, δ_mc = 0.05, i.i.d. transitions, clip 1e15) is inconclusive under
/// the default requirements, naming the confidence and the assumption; it passes only for a
/// gate that explicitly accepts both, and a required clip refuses it again.
#[test]
fn gamed_certificate_is_inconclusive_with_the_reasons() {
    let v = gate::evaluate(&gamed(), "value_risk.bound", Target::Max(0.05));
    assert_eq!(v.verdict, Verdict::Inconclusive, "{}", v.reason);
    assert_eq!(v.value, Some(0.00497));
    assert_eq!(v.margin, None);
    assert!(close(v.confidence.unwrap(), 0.05));
    assert_eq!(v.assumptions, ["iid_episodes", "iid_transitions"]);
    assert!(
        v.reason.contains("confidence 0.05 < min_confidence 0.95"),
        "{}",
        v.reason
    );
    assert!(
        v.reason
            .contains("assumes iid_transitions, which the gate does not allow"),
        "{}",
        v.reason
    );
    assert!(v.reason.contains("never passes"), "{}", v.reason);
    let unmet: Vec<&str> = v
        .requirements
        .iter()
        .filter(|r| !r.met)
        .map(|r| r.requirement.as_str())
        .collect();
    assert_eq!(unmet, ["min_confidence", "assumptions"]);

    let mut lax = Requirements::default();
    lax.set_min_confidence("0.04").unwrap();
    lax.add_allowed("iid_transitions").unwrap();
    let g = Gate::new("value_risk.bound", Target::Max(0.05), lax.clone()).unwrap();
    assert_eq!(g.evaluate(&gamed()).verdict, Verdict::Pass);
    lax.add_required("loss.clip:500000").unwrap();
    let g = Gate::new("value_risk.bound", Target::Max(0.05), lax).unwrap();
    let v = g.evaluate(&gamed());
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(
        v.reason
            .contains("config.loss.clip = 1e15, required 500000"),
        "{}",
        v.reason
    );
}

/// Required settings are compared with the resolved `config`, numbers as numbers; a missing
/// setting is not met; `min_confidence` is a floor with rounding slack only.
#[test]
fn required_settings_and_confidence_floor() {
    let with = |f: &dyn Fn(&mut Requirements)| {
        let mut r = Requirements::default();
        f(&mut r);
        Gate::new("value_risk.bound", Target::Max(1.0), r)
            .unwrap()
            .evaluate(&cert())
    };
    let v = with(&|r| r.add_required("loss.clip:5e5,sample_unit:episode").unwrap());
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    assert_eq!(v.requirements.len(), 4);
    let v = with(&|r| r.add_required("return_range:[0,4000]").unwrap());
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    let v = with(&|r| r.add_required("sample_unit:transition").unwrap());
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(
        v.reason
            .contains("config.sample_unit = episode, required transition"),
        "{}",
        v.reason
    );
    // A string against a number (or values equal once rounded) would read as equal:
    // such a pair is shown in full, with its types.
    let v = with(&|r| {
        r.require_one("loss.clip", serde_json::json!("500000"))
            .unwrap()
    });
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(
        v.reason
            .contains("(a number), required \"500000\" (a string)"),
        "{}",
        v.reason
    );
    let v = with(&|r| r.add_required("train.epochs:2").unwrap());
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(
        v.reason.contains("has no setting config.train.epochs"),
        "{}",
        v.reason
    );
    // 1 − 0.025 − 0.01 meets 0.965 exactly; 0.966 is not met.
    let mut c = cert();
    c["value_risk"]["confidence"] = json!(1.0 - 0.025 - 0.01);
    let g = |min: &str| {
        let mut r = Requirements::default();
        r.set_min_confidence(min).unwrap();
        Gate::new("value_risk.bound", Target::Max(1.0), r).unwrap()
    };
    assert_eq!(g("0.965").evaluate(&c).verdict, Verdict::Pass);
    assert_eq!(g("0.966").evaluate(&c).verdict, Verdict::Inconclusive);
    // A certificate that states no confidence or no assumptions never passes.
    let mut bare = cert();
    bare["value_risk"]
        .as_object_mut()
        .unwrap()
        .remove("confidence");
    bare.as_object_mut().unwrap().remove("assumes");
    let v = gate::evaluate(&bare, "value_risk.bound", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(v.reason.contains("states no confidence"), "{}", v.reason);
    assert!(v.reason.contains("states no assumptions"), "{}", v.reason);
    for bad in ["1.5", "-0.1", "abc", "nan"] {
        let e = Requirements::default().set_min_confidence(bad).unwrap_err();
        assert!(e.contains("min_confidence"), "{bad}: {e}");
    }
    let e = Requirements::default()
        .add_allowed("iid transitions")
        .unwrap_err();
    assert!(e.contains("allow"), "{e}");
}

/// A job without a certificate is inconclusive, naming its status (and error).
#[test]
fn not_finished_is_inconclusive() {
    let g = gate_of("value_risk.bound", Target::Max(0.05));
    for status in ["queued", "running"] {
        let v = g.not_finished("j9", status, None);
        assert_eq!(v.verdict, Verdict::Inconclusive);
        assert_eq!(v.job_id.as_deref(), Some("j9"));
        assert_eq!(v.job_status.as_deref(), Some(status));
        assert_eq!(v.value, None);
        assert_eq!(v.target, 0.05);
        assert_eq!(v.comparison, "max");
        assert!(
            v.reason.contains(&format!("job j9 is {status}")),
            "{}",
            v.reason
        );
        assert!(v.reason.contains("never passes"), "{}", v.reason);
    }
    let g = gate_of("policy.return_lower_bound", Target::Min(1.0));
    let v = g.not_finished("j9", "failed", Some("bad rollouts"));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(v.reason.contains("bad rollouts"), "{}", v.reason);
    let v = g.not_finished("j9", "cancelled", None);
    assert!(v.reason.contains("cancelled"), "{}", v.reason);
}

/// The Verdict JSON has exactly the fields of openapi.yaml's `Verdict`, reads back, and a
/// verdict of an older server (without the new fields) still reads.
#[test]
fn verdict_json_matches_the_contract() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.05));
    let j = serde_json::to_value(&v).unwrap();
    assert_eq!(j["verdict"], "pass");
    assert_eq!(j["comparison"], "max");
    assert_eq!(j["metric"], "value_risk.bound");
    assert_eq!(j["certificate_id"], "cert-1");
    assert_eq!(j["confidence"], 0.965);
    assert_eq!(j["assumptions"], json!(["iid_episodes"]));
    assert_eq!(j["requirements"][0]["requirement"], "min_confidence");
    assert_eq!(j["requirements"][0]["required"], 0.95);
    assert_eq!(j["requirements"][0]["actual"], 0.965);
    assert_eq!(j["requirements"][0]["met"], true);
    assert!(j["job_status"].is_null() && j["policy"].is_null());
    let mut keys: Vec<&str> = j.as_object().unwrap().keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "assumptions",
            "certificate_id",
            "comparison",
            "confidence",
            "job_id",
            "job_status",
            "margin",
            "metric",
            "policy",
            "reason",
            "requirements",
            "target",
            "value",
            "verdict"
        ]
    );
    let back: GateVerdict = serde_json::from_value(j).unwrap();
    assert_eq!(back, v);
    // A verdict of an older server (without the new fields) still reads.
    let old = json!({"verdict": "fail", "metric": "m", "value": 1.0, "target": 0.5,
        "comparison": "max", "margin": -0.5, "reason": "r", "certificate_id": null,
        "job_id": null, "job_status": null});
    let old: GateVerdict = serde_json::from_value(old).unwrap();
    assert!(old.requirements.is_empty() && old.confidence.is_none());
    assert_eq!(Verdict::Pass.exit_code(), 0);
    assert_eq!(Verdict::Fail.exit_code(), 1);
    assert_eq!(Verdict::Inconclusive.exit_code(), 2);
}

/// A request with `policy` takes nothing else; without it, a metric and a target; every
/// error names the parameter.
#[test]
fn gate_requests_resolve_or_name_the_problem() {
    let policies = GatePolicies::parse(&example_policies()).unwrap();
    let req = |f: &dyn Fn(&mut GateRequest)| {
        let mut r = GateRequest::default();
        f(&mut r);
        r.resolve(&policies)
    };
    let spec = req(&|r| r.policy = Some("prod".into())).unwrap();
    assert!(matches!(spec, GateSpec::Named(_)));
    let e = req(&|r| {
        r.policy = Some("prod".into());
        r.max = Some("1".into());
    })
    .unwrap_err();
    assert!(e.contains("drop `max`"), "{e}");
    let e = req(&|r| r.policy = Some("staging".into())).unwrap_err();
    assert!(e.contains("`staging`") && e.contains("prod"), "{e}");
    let e = GateRequest {
        policy: Some("prod".into()),
        ..GateRequest::default()
    }
    .resolve(&GatePolicies::default())
    .unwrap_err();
    assert!(e.contains("`prod`") && e.contains("--gate-policies"), "{e}");
    let e = req(&|r| r.max = Some("1".into())).unwrap_err();
    assert!(e.contains("`metric` is required"), "{e}");
    let e = req(&|r| {
        r.metric = Some("value_risk.bound".into());
        r.max = Some("1".into());
        r.require = vec!["loss.clip".into()];
    })
    .unwrap_err();
    assert!(e.contains("`require`") && e.contains("loss.clip"), "{e}");
    let spec = req(&|r| {
        r.metric = Some("value_risk.bound".into());
        r.max = Some("1".into());
        r.min_confidence = Some("0.99".into());
        r.allow = vec!["iid_transitions".into()];
        r.require = vec!["loss.clip:500000,sample_unit:episode".into()];
    })
    .unwrap();
    let GateSpec::Explicit(g) = spec else {
        panic!("explicit")
    };
    assert_eq!(g.requirements.min_confidence, 0.99);
    assert_eq!(g.requirements.settings.len(), 2);
    assert_eq!(
        g.requirements.allowed(),
        ["iid_episodes", "iid_transitions"]
    );
}

/// A comparison gate names the incumbents it trusts (the submitter names a job's incumbent,
/// and a made-up one passed `no-regression`, gate probe): without one it is refused when
/// it is made, `incumbent` on another statement is refused, a policy that fixes its
/// incumbents refuses the request's, and one that does not takes them. A comparison against
/// an incumbent the gate does not trust is inconclusive, naming both; against a trusted one
/// it is judged on its number.
#[test]
fn a_comparison_gate_names_the_incumbents_it_trusts() {
    let file = r#"{"policies": {
        "open": {"metric": "comparison.return_difference_lower_bound", "min": -25},
        "pinned": {"metric": "comparison.return_difference_lower_bound", "min": -25,
                   "incumbent": ["inc-1"]},
        "value": {"metric": "value_risk.bound", "max": 0.05}}}"#;
    let policies = GatePolicies::parse(file).unwrap();
    let req = |f: &dyn Fn(&mut GateRequest)| {
        let mut r = GateRequest::default();
        f(&mut r);
        r.resolve(&policies)
    };
    let explicit = |r: &mut GateRequest| {
        r.metric = Some("comparison.return_difference_lower_bound".into());
        r.min = Some("-25".into());
    };
    let e = req(&|r| explicit(r)).unwrap_err();
    assert!(e.contains("names the incumbent it trusts"), "{e}");
    let e = req(&|r| r.policy = Some("open".into())).unwrap_err();
    assert!(e.contains("`open`") && e.contains("incumbent"), "{e}");
    let e = req(&|r| {
        r.policy = Some("pinned".into());
        r.incumbent = vec!["inc-2".into()];
    })
    .unwrap_err();
    assert!(e.contains("drop `incumbent`"), "{e}");
    let e = req(&|r| {
        r.policy = Some("value".into());
        r.incumbent = vec!["inc-1".into()];
    })
    .unwrap_err();
    assert!(e.contains("comparison statements only"), "{e}");
    let e = req(&|r| {
        explicit(r);
        r.incumbent = vec!["a b".into()];
    })
    .unwrap_err();
    assert!(e.contains("not a certificate id"), "{e}");

    let mut c = cert();
    c["incumbent_id"] = json!("inc-1");
    c["comparison"] = json!({"return_difference_lower_bound":
        {"value": -10.0, "delta": 0.025, "confidence": 0.975}});
    let verdict_of = |spec: GateSpec, c: &Value| spec.for_certificate(c).evaluate(c);
    let trusted = [
        req(&|r| r.policy = Some("pinned".into())).unwrap(),
        req(&|r| {
            r.policy = Some("open".into());
            r.incumbent = vec!["inc-9,inc-1".into()];
        })
        .unwrap(),
        req(&|r| {
            explicit(r);
            r.incumbent = vec!["inc-1".into()];
        })
        .unwrap(),
    ];
    for spec in trusted {
        let v = verdict_of(spec, &c);
        assert_eq!(v.verdict, Verdict::Pass, "{v:?}");
        let r = v.requirements.iter().find(|r| r.requirement == "incumbent");
        assert!(
            r.is_some_and(|r| r.met && r.actual == json!("inc-1")),
            "{v:?}"
        );
    }
    let v = verdict_of(
        req(&|r| {
            explicit(r);
            r.incumbent = vec!["inc-2".into()];
        })
        .unwrap(),
        &c,
    );
    assert_eq!(v.verdict, Verdict::Inconclusive, "{v:?}");
    assert!(
        v.reason.contains("inc-1") && v.reason.contains("inc-2"),
        "{}",
        v.reason
    );
    c["incumbent_id"] = Value::Null;
    let v = verdict_of(req(&|r| r.policy = Some("pinned".into())).unwrap(), &c);
    assert_eq!(v.verdict, Verdict::Inconclusive, "{v:?}");
    assert!(v.reason.contains("names no incumbent"), "{}", v.reason);
    for (bad, says) in [
        (
            r#"{"policies": {"p": {"metric": "comparison.return_difference_lower_bound", "min": 0, "incumbent": []}}}"#,
            "empty list",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "incumbent": ["x"]}}}"#,
            "comparison statements only",
        ),
    ] {
        let e = GatePolicies::parse(bad).unwrap_err();
        assert!(e.contains(says), "{e}");
    }
}

fn spec_of(policies: &GatePolicies, name: &str) -> GateSpec {
    GateSpec::Named(policies.get(name).unwrap().clone())
}

fn example_policies() -> String {
    std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/gate-policies.example.json"),
    )
    .unwrap()
}

/// The shipped example policy file loads; `prod` has an `Ant-v4` override that is stricter
/// (target 0.04, the same requirements: any submitter can label an upload `Ant-v4`, so an
/// override never loosens its policy) and applies its own gate to any other environment;
/// Ant's looser target is a policy of its own name (`prod-ant`); a nested `require` is read
/// as its dot paths.
#[test]
fn example_policy_file_loads_with_env_overrides() {
    let policies = GatePolicies::parse(&example_policies()).unwrap();
    assert_eq!(
        policies.names(),
        ["failures", "no-regression", "prod", "prod-ant"]
    );
    let prod = policies.get("prod").unwrap();
    let spec = GateSpec::Named(prod.clone());
    let ant = spec.for_certificate(&cert());
    assert_eq!(ant.target, Target::Max(0.04));
    assert_eq!(ant.policy_env.as_deref(), Some("Ant-v4"));
    assert_eq!(ant.requirements.settings.len(), 2);
    let mut other = cert();
    other["input"]["metadata"]["env_id"] = json!("Hopper-v4");
    let hopper = spec.for_certificate(&other);
    assert_eq!(hopper.target, Target::Max(0.05));
    assert_eq!(hopper.policy_env, None);
    // No override is looser than its policy: the label a submitter writes cannot loosen it.
    for policy in policies.names() {
        let p = policies.get(policy).unwrap();
        for (env, g) in &p.by_env {
            match (g.target, p.gate.target) {
                (Target::Max(o), Target::Max(b)) => assert!(o <= b, "{policy}/{env}"),
                (Target::Min(o), Target::Min(b)) => assert!(o >= b, "{policy}/{env}"),
                other => panic!("{policy}/{env}: {other:?}"),
            }
        }
    }
    let prod_ant = spec_of(&policies, "prod-ant").for_certificate(&other);
    assert_eq!(prod_ant.target, Target::Max(0.9));
    // The named policy's verdict says which policy decided.
    let v = ant.evaluate(&cert());
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    assert_eq!(v.policy.as_deref(), Some("prod"));
    assert!(
        v.reason.contains("(gate policy prod, env_id Ant-v4)"),
        "{}",
        v.reason
    );
    let v = ant.evaluate(&gamed());
    assert_eq!(v.verdict, Verdict::Inconclusive);
    for says in [
        "config.loss.clip",
        "config.sample_unit",
        "min_confidence",
        "iid_transitions",
    ] {
        assert!(v.reason.contains(says), "{says}: {}", v.reason);
    }
    assert_eq!(
        policies.get("no-regression").unwrap().gate.target,
        Target::Min(-25.0)
    );
    // A nested `require` reads as its dot paths: it passes and fails as the dotted one does.
    let nested = GatePolicies::parse(
        r#"{"policies": {"n": {"metric": "value_risk.bound", "max": 0.9, "require": {"loss": {"clip": 500000}}}}}"#,
    )
    .unwrap();
    let n = GateSpec::Named(nested.get("n").unwrap().clone()).for_certificate(&cert());
    assert_eq!(n.requirements.settings[0].key, "loss.clip");
    assert_eq!(n.evaluate(&cert()).verdict, Verdict::Pass);
    assert_eq!(n.evaluate(&gamed()).verdict, Verdict::Inconclusive);
}

/// A `require` of one long unknown key over many leaves is refused at its first leaf, in a
/// short message: every leaf's full path was formatted before any was checked (1.8 GB of
/// memory for a 302 kB file, re-probe), and the message quoted the whole key.
#[test]
fn a_long_unknown_required_key_is_refused_at_once() {
    let leaves: serde_json::Map<String, serde_json::Value> =
        (0..20_000).map(|i| (format!("a{i}"), 1.into())).collect();
    let doc = serde_json::json!({"policies": {"p": {
        "metric": "value_risk.bound", "max": 0.1,
        "require": {"k".repeat(150_000): leaves},
    }}});
    let e = GatePolicies::parse(&doc.to_string()).unwrap_err();
    assert!(
        e.contains("unknown config key `kkkk") && e.contains("…`"),
        "{}",
        &e[..200]
    );
    assert!(e.len() < 4_000, "a message of {} bytes", e.len());
}

/// Malformed policy files are refused with the policy and the problem named.
#[test]
fn bad_policy_files_name_the_problem() {
    let cases: &[(&str, &str)] = &[
        ("{", "line 1"),
        ("[]", "not a gate policy file"),
        (r#"{"policies": {}}"#, "defines no gate policy"),
        (r#"{"policy": {}}"#, "unknown field `policy`"),
        (
            r#"{"policies": {"p": {"metric": "value_risk.test", "max": 1}}}"#,
            "gate policy `p`: metric `value_risk.test` is not a statement",
        ),
        (
            r#"{"policies": {"p": {"metric": "policy.return_lower_bound", "max": 1}}}"#,
            "gate it with `min`",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound"}}}"#,
            "`max` and `min`",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "min": 0}}}"#,
            "not both",
        ),
        (r#"{"policies": {"p": {"max": 1}}}"#, "`metric` is missing"),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "maxx": 1}}}"#,
            "unknown field `maxx`",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "min_confidence": 2}}}"#,
            "min_confidence",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "allow": ["a b"]}}}"#,
            "allow",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "require": {"loss..clip": 1}}}}"#,
            "require",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "require": {"loss.clip": null}}}}"#,
            "null",
        ),
        // A setting no certificate has would make the policy inconclusive for good.
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "require": {"loss.clp": 5}}}}"#,
            "did you mean `loss.clip`",
        ),
        (
            r#"{"policies": {"p q": {"metric": "value_risk.bound", "max": 1}}}"#,
            "policy name",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "env_id": {"Ant-v4": {"min": 0}}}}}"#,
            "gate policy `p`, env_id `Ant-v4`: metric `value_risk.bound` is an upper bound",
        ),
        // A repeated key would keep its last value; a reviewer reading the first would
        // approve a different gate than the one applied.
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 0.01}, "p": {"metric": "value_risk.bound", "max": 100}}}"#,
            "the key `policies.p` appears twice",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "require": {"delta": 0.01, "delta": 0.2}}}}"#,
            "the key `policies.p.require.delta` appears twice",
        ),
        // Nested and dotted name one setting: two values for it are refused, not two
        // requirements of which one compares a whole object.
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "require": {"loss": {"clip": 500000}, "loss.clip": 1e15}}}}"#,
            "config.loss.clip is required twice",
        ),
        (
            r#"{"policies": {"p": {"metric": "value_risk.bound", "max": 1, "require": {"loss": {}}}}}"#,
            "`loss` is an empty object",
        ),
    ];
    for (text, says) in cases {
        let e = GatePolicies::parse(text).unwrap_err();
        assert!(e.contains(says), "{text}: {e}");
    }
}

/// `METRIC<=X` and `METRIC>=X`, spaces allowed.
#[test]
fn parse_condition_accepts_le_and_ge() {
    assert_eq!(
        gate::parse_condition("value_risk.bound<=0.05").unwrap(),
        ("value_risk.bound".to_string(), Target::Max(0.05))
    );
    assert_eq!(
        gate::parse_condition("policy.mean_return >= -12.5").unwrap(),
        ("policy.mean_return".to_string(), Target::Min(-12.5))
    );
    assert_eq!(
        gate::parse_condition("value_risk.bound<=1e-3").unwrap().1,
        Target::Max(0.001)
    );
}

/// Every other comparison or form is an error that shows the accepted syntax.
#[test]
fn parse_condition_rejects_the_rest() {
    for bad in [
        "value_risk.bound<0.05",
        "value_risk.bound>0.05",
        "value_risk.bound=0.05",
        "value_risk.bound==0.05",
        "value_risk.bound",
        "<=0.05",
        "value_risk.bound<=",
        "value_risk.bound<=abc",
        "value_risk.bound<=nan",
        "value_risk.bound<=inf",
        "value risk<=1",
        "a..b<=1",
        "",
    ] {
        let e = gate::parse_condition(bad).unwrap_err();
        assert!(e.contains("<="), "{bad}: {e}");
    }
    let e = gate::parse_condition("value_risk.bound<0.05").unwrap_err();
    assert!(e.contains("only comparisons"), "{e}");
}

/// `certify --gate`'s syntax: the condition, then requirement words.
#[test]
fn parse_gate_reads_requirements() {
    let g = gate::parse_gate(
        "value_risk.bound <= 0.05 min_confidence=0.99 allow=iid_transitions require=loss.clip:500000,sample_unit=episode",
    )
    .unwrap();
    assert_eq!(g.metric, "value_risk.bound");
    assert_eq!(g.target, Target::Max(0.05));
    assert_eq!(g.requirements.min_confidence, 0.99);
    assert_eq!(
        g.requirements.allowed(),
        ["iid_episodes", "iid_transitions"]
    );
    assert_eq!(g.requirements.settings.len(), 2);
    let g = gate::parse_gate("policy.return_lower_bound>=100").unwrap();
    assert_eq!(g.requirements, Requirements::default());
    // A list value may hold spaces inside its brackets, as in the query and `gate --require`.
    for text in [
        "value_risk.bound<=1 require=model.hidden:[64,64]",
        "value_risk.bound <= 1  require=model.hidden:[64, 64]",
    ] {
        let g = gate::parse_gate(text).unwrap();
        assert_eq!(
            g.requirements.settings[0].value,
            serde_json::json!([64, 64])
        );
    }
    assert_eq!(
        gate::parse_gate("value_risk.bound <=-0.5").unwrap().target,
        Target::Max(-0.5)
    );
    for (bad, says) in [
        ("value_risk.test<=1", "not a statement"),
        ("value_risk.bound>=0", "`max`"),
        ("value_risk.bound<=1 strict=true", "strict=true"),
        ("value_risk.bound<=1 min_confidence=2", "min_confidence"),
        ("value_risk.bound<=1 require=loss.clip", "KEY:VALUE"),
        ("min_confidence=0.9", "<="),
        // An unknown requirement word is named as one, not read as part of the number.
        ("value_risk.bound<=1 foo=1", "got \"foo=1\""),
        ("value_risk.bound<=2 bogus", "got \"bogus\""),
        (
            "value_risk.bound <= 2 min_confidence = 0.9",
            "(no spaces around `=`); got \"min_confidence\"",
        ),
        // What would otherwise keep the last of two values, or allow nothing, is refused.
        (
            "value_risk.bound<=1 min_confidence=0.9 min_confidence=0.99",
            "`min_confidence` is given twice",
        ),
        (
            "value_risk.bound<=1 require=loss.clip:1,config.loss.clip:2",
            "config.loss.clip is required twice",
        ),
        (
            "value_risk.bound<=1 require=loss.clip:1 require=seed:2",
            "`require` is given twice; give it once (a list separated by commas)",
        ),
        (
            "value_risk.bound<=1 allow=iid_episodes allow=iid_transitions",
            "`allow` is given twice",
        ),
        // A setting no certificate has is named before anything is fitted.
        (
            "value_risk.bound<=1 require=Loss.Clip:100",
            "unknown config key `Loss.Clip`; did you mean `loss.clip`?",
        ),
        (
            "value_risk.bound<=1 require=bogus.key:5",
            "unknown config key `bogus.key`",
        ),
        (
            "value_risk.bound<=1 require=",
            "`require=` has nothing after it",
        ),
        (
            "value_risk.bound<=1 allow=",
            "`allow=` has nothing after it",
        ),
        (
            "value_risk.bound<=1 allow=iid_transition",
            "did you mean `iid_transitions`?",
        ),
        (
            "value_risk.bound<=1 allow=foo",
            "known: iid_episodes, iid_transitions",
        ),
        (
            "value_risk.bound<=1 require=model.hidden:64,64",
            "goes in brackets, model.hidden:[64,64]",
        ),
    ] {
        let e = gate::parse_gate(bad).unwrap_err();
        assert!(e.contains(says), "{bad}: {e}");
    }
}

/// `max` / `min`: exactly one, a finite number; errors name the parameter.
#[test]
fn parse_query_needs_exactly_one_finite_number() {
    assert_eq!(
        Target::parse_query(Some("0.05"), None).unwrap(),
        Target::Max(0.05)
    );
    assert_eq!(
        Target::parse_query(None, Some("-3")).unwrap(),
        Target::Min(-3.0)
    );
    let e = Target::parse_query(Some("1"), Some("2")).unwrap_err();
    assert!(e.contains("max") && e.contains("min"), "{e}");
    let e = Target::parse_query(None, None).unwrap_err();
    assert!(e.contains("max") && e.contains("min"), "{e}");
    let e = Target::parse_query(Some("abc"), None).unwrap_err();
    assert!(e.contains("`max`") && e.contains("abc"), "{e}");
    let e = Target::parse_query(None, Some("NaN")).unwrap_err();
    assert!(e.contains("`min`"), "{e}");
    let e = Target::parse_query(Some(""), None).unwrap_err();
    assert!(e.contains("`max`"), "{e}");
}
