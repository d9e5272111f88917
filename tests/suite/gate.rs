//! Gates: `certify::gate::evaluate` on hand-made certificates, condition parsing, and the
//! exit codes of `riskcert certify --gate` and `riskcert gate`'s argument errors.

use std::process::{Command, Output};

use riskcert::certify::gate::{self, GateVerdict, Target, Verdict};
use serde_json::{Value, json};

use crate::common::example_validation;

fn cert() -> Value {
    json!({
        "schema": "riskcert.certificate/v1",
        "id": "cert-1",
        "job_id": "job-1",
        "value_risk": {"bound": 0.0312, "bound_raw": 15600.0, "test": null, "method": "recursive",
                       "portions": [{"b_t": 0.2}, {"b_t": 0.04}]},
        "policy": {
            "failure_rate_upper_bound": {"value": 0.25, "delta": 0.025},
            "mean_return": 2979.8,
            "weird": {"value": "high"},
            "notes": [
                "policy statements assume the episodes are i.i.d.",
                "return_lower_bound and cvar_upper_bound are absent: they need a declared return range"
            ]
        },
        "notes": ["the value-risk bound 0.8160 is no better than the constant-predictor baseline"]
    })
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn max_pass_with_positive_margin() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.05));
    assert_eq!(v.verdict, Verdict::Pass);
    assert_eq!(v.value, Some(0.0312));
    assert_eq!(v.target, 0.05);
    assert_eq!(v.comparison, "max");
    assert!(close(v.margin.unwrap(), 0.05 - 0.0312));
    assert_eq!(v.reason, "value_risk.bound = 0.0312 ≤ 0.05 (margin 0.0188)");
    assert_eq!(v.certificate_id.as_deref(), Some("cert-1"));
    assert_eq!(v.job_id.as_deref(), Some("job-1"));
    assert_eq!(v.job_status, None);
    assert_eq!(
        v.line(),
        "PASS: value_risk.bound = 0.0312 ≤ 0.05 (margin 0.0188)"
    );
}

#[test]
fn max_fail_with_negative_margin() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.01));
    assert_eq!(v.verdict, Verdict::Fail);
    assert!(v.margin.unwrap() < 0.0);
    assert!(close(v.margin.unwrap(), 0.01 - 0.0312));
    assert!(v.reason.contains("0.0312 > 0.01"), "{}", v.reason);
    assert!(v.line().starts_with("FAIL: "));
}

#[test]
fn boundary_equal_passes_both_ways() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.0312));
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    assert_eq!(v.margin, Some(0.0));
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Min(0.0312));
    assert_eq!(v.verdict, Verdict::Pass, "{}", v.reason);
    assert_eq!(v.margin, Some(0.0));
}

#[test]
fn min_comparisons() {
    let v = gate::evaluate(&cert(), "policy.mean_return", Target::Min(2000.0));
    assert_eq!(v.verdict, Verdict::Pass);
    assert_eq!(v.comparison, "min");
    assert!(close(v.margin.unwrap(), 979.8));
    assert!(v.reason.contains("≥ 2000"), "{}", v.reason);
    let v = gate::evaluate(&cert(), "policy.mean_return", Target::Min(3000.0));
    assert_eq!(v.verdict, Verdict::Fail);
    assert!(v.margin.unwrap() < 0.0);
    assert!(v.reason.contains("< 3000"), "{}", v.reason);
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Min(-1.0));
    assert_eq!(v.verdict, Verdict::Pass);
}

#[test]
fn object_with_value_is_read_through_value() {
    let v = gate::evaluate(&cert(), "policy.failure_rate_upper_bound", Target::Max(0.3));
    assert_eq!(v.verdict, Verdict::Pass);
    assert_eq!(v.value, Some(0.25));
    // Naming `.value` explicitly reads the same number.
    let w = gate::evaluate(
        &cert(),
        "policy.failure_rate_upper_bound.value",
        Target::Max(0.3),
    );
    assert_eq!(w.value, Some(0.25));
    let v = gate::evaluate(&cert(), "policy.failure_rate_upper_bound", Target::Max(0.2));
    assert_eq!(v.verdict, Verdict::Fail);
    // An object whose `value` is not a number, or that has none, is inconclusive.
    let v = gate::evaluate(&cert(), "policy.weird", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    let v = gate::evaluate(&cert(), "policy", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert_eq!(v.value, None);
}

#[test]
fn array_index_segments() {
    let v = gate::evaluate(&cert(), "value_risk.portions.1.b_t", Target::Max(0.05));
    assert_eq!(v.verdict, Verdict::Pass);
    assert_eq!(v.value, Some(0.04));
    let v = gate::evaluate(&cert(), "value_risk.portions.7.b_t", Target::Max(0.05));
    assert_eq!(v.verdict, Verdict::Inconclusive);
}

#[test]
fn missing_metric_is_inconclusive_never_pass() {
    for metric in [
        "nonexistent.metric",
        "value_risk.nope",
        "",
        "value_risk..bound",
    ] {
        // A target every number would meet: still never a pass.
        let v = gate::evaluate(&cert(), metric, Target::Max(f64::MAX));
        assert_eq!(v.verdict, Verdict::Inconclusive, "{metric}");
        assert_eq!(v.value, None);
        assert_eq!(v.margin, None);
        assert!(v.reason.contains(metric), "{}", v.reason);
        assert_eq!(v.certificate_id.as_deref(), Some("cert-1"));
    }
    let v = gate::evaluate(&cert(), "value_risk.nope", Target::Max(1.0));
    assert!(
        v.reason.contains("value_risk has no `nope`"),
        "{}",
        v.reason
    );
}

#[test]
fn missing_metric_quotes_the_certificates_note() {
    let v = gate::evaluate(&cert(), "policy.return_lower_bound", Target::Min(0.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(
        v.reason.contains("policy.return_lower_bound"),
        "{}",
        v.reason
    );
    assert!(v.reason.contains("declared return range"), "{}", v.reason);
    let v = gate::evaluate(&cert(), "policy.cvar_upper_bound.value", Target::Max(0.5));
    assert!(v.reason.contains("declared return range"), "{}", v.reason);
    // No note mentions this one.
    let v = gate::evaluate(&cert(), "nonexistent.metric", Target::Max(1.0));
    assert!(!v.reason.contains("notes"), "{}", v.reason);
}

#[test]
fn null_and_non_numeric_are_inconclusive() {
    let v = gate::evaluate(&cert(), "value_risk.test", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(v.reason.contains("value_risk.test"), "{}", v.reason);
    assert!(v.reason.contains("null"), "{}", v.reason);
    let v = gate::evaluate(&cert(), "value_risk.method", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    let v = gate::evaluate(&cert(), "value_risk.portions", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    // NaN in a certificate serializes as null.
    let nan = json!({"value_risk": {"bound": f64::NAN}});
    let v = gate::evaluate(&nan, "value_risk.bound", Target::Max(1.0));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert_eq!(v.certificate_id, None);
    // A non-finite target (library callers) never passes either.
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(f64::INFINITY));
    assert_eq!(v.verdict, Verdict::Inconclusive);
}

#[test]
fn not_finished_is_inconclusive() {
    for status in ["queued", "running"] {
        let v = gate::not_finished("value_risk.bound", Target::Max(0.05), "j9", status, None);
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
    let v = gate::not_finished("m", Target::Min(1.0), "j9", "failed", Some("bad rollouts"));
    assert_eq!(v.verdict, Verdict::Inconclusive);
    assert!(v.reason.contains("bad rollouts"), "{}", v.reason);
    let v = gate::not_finished("m", Target::Min(1.0), "j9", "cancelled", None);
    assert!(v.reason.contains("cancelled"), "{}", v.reason);
}

#[test]
fn verdict_json_matches_the_contract() {
    let v = gate::evaluate(&cert(), "value_risk.bound", Target::Max(0.05));
    let j = serde_json::to_value(&v).unwrap();
    assert_eq!(j["verdict"], "pass");
    assert_eq!(j["comparison"], "max");
    assert_eq!(j["metric"], "value_risk.bound");
    assert_eq!(j["certificate_id"], "cert-1");
    assert!(j["job_status"].is_null());
    let mut keys: Vec<&str> = j.as_object().unwrap().keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "certificate_id",
            "comparison",
            "job_id",
            "job_status",
            "margin",
            "metric",
            "reason",
            "target",
            "value",
            "verdict"
        ]
    );
    let back: GateVerdict = serde_json::from_value(j).unwrap();
    assert_eq!(back, v);
    let pending = gate::not_finished("m", Target::Max(1.0), "j", "running", None);
    let j = serde_json::to_value(&pending).unwrap();
    assert_eq!(j["verdict"], "inconclusive");
    assert!(j["value"].is_null() && j["margin"].is_null());
    assert_eq!(Verdict::Pass.exit_code(), 0);
    assert_eq!(Verdict::Fail.exit_code(), 1);
    assert_eq!(Verdict::Inconclusive.exit_code(), 2);
}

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

fn riskcert(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(args)
        .output()
        .expect("runs the binary")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn certify_gate(condition: &str) -> Output {
    riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "loss.clip=500000",
        "--set",
        "baselines=false",
        "--gate",
        condition,
    ])
}

/// `certify --gate` exits by verdict: 0 pass, 1 fail, 2 inconclusive.
#[test]
fn certify_gate_exit_codes() {
    let o = certify_gate("value_risk.bound<=1");
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(
        text(&o).contains("gate: PASS: value_risk.bound = "),
        "{}",
        text(&o)
    );
    let o = certify_gate("value_risk.bound<=0.000001");
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("gate: FAIL: "), "{}", text(&o));
    let o = certify_gate("nonexistent.metric<=1");
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("gate: INCONCLUSIVE: nonexistent.metric"),
        "{}",
        text(&o)
    );
}

/// A bad condition exits 2 before certifying (no summary, no certificate written).
#[test]
fn certify_bad_gate_exits_2_first() {
    let out = std::env::temp_dir().join(format!("riskcert-gate-{}.json", std::process::id()));
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--gate",
        "value_risk.bound<0.05",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("<="), "{}", text(&o));
    assert!(!text(&o).contains("failure rate"), "{}", text(&o));
    assert!(!out.exists());
}

/// `riskcert gate`: argument errors and an unreachable server exit 2, and the message says
/// what was wrong (`""` = any message).
#[test]
fn gate_command_errors_exit_2() {
    const LOCAL: &str = "http://127.0.0.1:9"; // nothing listens on discard: connection refused
    let cases: &[(&str, &[&str], &str)] = &[
        (
            "both --max and --min",
            &[LOCAL, "--job", "j", "--max", "1", "--min", "0"],
            "",
        ),
        (
            "neither --certificate nor --job",
            &[LOCAL, "--max", "1"],
            "",
        ),
        (
            "--wait only makes sense for a job",
            &[LOCAL, "--certificate", "c", "--max", "1", "--wait", "1s"],
            "",
        ),
        (
            "not a number",
            &[LOCAL, "--certificate", "c", "--max", "abc"],
            "abc",
        ),
        (
            "no TLS in this client",
            &["https://127.0.0.1:9", "--certificate", "c", "--max", "1"],
            "https is not supported",
        ),
        (
            "unreachable server",
            &[LOCAL, "--certificate", "c", "--max", "-1"],
            "127.0.0.1:9",
        ),
    ];
    for (what, args, says) in cases {
        let mut argv = vec!["gate", "--metric", "m", "--url"];
        argv.extend_from_slice(args);
        let o = riskcert(&argv);
        assert_eq!(o.status.code(), Some(2), "{what}: {}", text(&o));
        assert!(text(&o).contains(says), "{what}: {}", text(&o));
    }
}
