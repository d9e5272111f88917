//! Tests for the `riskcert` binary: exit codes, summaries, and nothing written on failure.

use std::path::Path;

use crate::support::bin::{riskcert, text};
use crate::support::certificate::assert_valid_certificate;
use crate::support::tmp::TempDir;
use crate::support::{example_test, example_validation};

mod bench;

fn tmp(name: &str) -> TempDir {
    TempDir::new(&format!("cli-{name}"))
}

/// The summary never states more than the certificate: every bound it prints, the parts
/// of a combined statement and the numbers in the notes included, lies on the bound's safe
/// side of the JSON value (an upper bound at or above it, a lower bound at or below it),
/// and so does the confidence.
#[test]
fn the_summary_rounds_every_bound_toward_its_safe_side() {
    let file = example_validation();
    let args = |json: bool| {
        let mut a = vec![
            "certify",
            file.to_str().unwrap(),
            "--set",
            "loss.clip=500000",
            "--set",
            "train.epochs=2",
        ];
        if json {
            a.push("--json");
        }
        riskcert(&a)
    };
    let (o, j) = (args(false), args(true));
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let cert: serde_json::Value = serde_json::from_slice(&j.stdout).unwrap();
    let summary = String::from_utf8_lossy(&o.stdout).to_string();
    let number = |t: &str| -> f64 {
        t.trim_matches(|c: char| !c.is_ascii_digit() && c != '-' && c != '.')
            .parse()
            .unwrap_or_else(|_| panic!("not a number: {t}"))
    };
    // The return bounds and their parts: `≥ V (…; anderson X at δ D; betting Y at δ D)`.
    for (side, key) in [("≥", "return_lower_bound"), ("≤", "return_upper_bound")] {
        let st = &cert["policy"][key];
        let line = summary
            .lines()
            .find(|l| {
                l.trim_start()
                    .starts_with(&format!("expected return             {side}"))
            })
            .unwrap_or_else(|| panic!("no {key} line: {summary}"));
        let mut shown = vec![(
            number(line.split_whitespace().nth(3).unwrap()),
            st["value"].as_f64().unwrap(),
        )];
        for p in st["parts"].as_array().unwrap() {
            let label = p["method"].as_str().unwrap();
            let at = line
                .find(&format!("; {label} "))
                .unwrap_or_else(|| panic!("{label}: {line}"));
            let text = line[at + label.len() + 3..]
                .split_whitespace()
                .next()
                .unwrap();
            shown.push((number(text), p["value"].as_f64().unwrap()));
        }
        for (s, v) in shown {
            let safe = if side == "≥" { s <= v } else { s >= v };
            assert!(safe, "{key}: shown {s}, value {v}: {line}");
        }
    }
    // The selection note: `method=select chose holdout (X) among holdout X, nr-i Y, …`.
    let note = cert["notes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n.as_str())
        .find(|n| n.starts_with("method=select chose"))
        .unwrap();
    for c in cert["value_risk"]["candidates"].as_array().unwrap() {
        let name = c["method"].as_str().unwrap();
        let at = note.rfind(&format!("{name} ")).unwrap();
        let shown = number(
            note[at + name.len() + 1..]
                .split([',', ' '])
                .next()
                .unwrap(),
        );
        assert!(shown >= c["bound"].as_f64().unwrap(), "{name}: {note}");
    }
    let v = summary
        .lines()
        .find(|l| l.starts_with("value    L(ρ) ≤"))
        .unwrap();
    let conf = v
        .split("with probability ≥ ")
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap();
    assert!(
        number(conf) <= cert["value_risk"]["confidence"].as_f64().unwrap(),
        "{v}"
    );
    let bound = number(v.split_whitespace().nth(3).unwrap());
    assert!(
        bound >= cert["value_risk"]["bound"].as_f64().unwrap(),
        "{v}"
    );
}

/// A planning target the headline already meets (1e9 raw at a clip of 5e5) is said to be
/// met, on the planning line and in the "more episodes" advice, instead of "≈ 56 episodes
/// would reach 1.000e9 raw" (today's count, as if work were needed).
#[test]
fn a_planning_target_already_met_is_said_to_be() {
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "loss.clip=500000",
        "--set",
        "planning.target=1e9",
        "--set",
        "train.epochs=1",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(out.contains("target 1.000e9 raw is met already"), "{out}");
    assert!(!out.contains("would reach"), "{out}");
}

/// `-` reads rollouts from standard input: the validation set piped in gives the same
/// certificate (bounds, digests, config) as the file, and the summary names standard
/// input; two inputs on one stream, or `--config -`, are refused naming them.
#[test]
fn certify_reads_rollouts_from_standard_input() {
    use std::io::Write;
    let file = example_validation();
    let test = example_test();
    let args = |validation: &str| {
        vec![
            "certify".to_string(),
            validation.to_string(),
            "--test".into(),
            test.to_str().unwrap().into(),
            "--set".into(),
            "loss.clip=500000".into(),
            "--set".into(),
            "train.epochs=2".into(),
            "--json".into(),
        ]
    };
    let run = |args: &[String], stdin: Option<&[u8]>| {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(args)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut pipe = child.stdin.take().unwrap();
        // A refusal exits before reading: its closed pipe is not this test's failure.
        if let Some(bytes) = stdin {
            let _ = pipe.write_all(bytes);
        }
        drop(pipe);
        child.wait_with_output().unwrap()
    };
    let bytes = std::fs::read(&file).unwrap();
    let piped = run(&args("-"), Some(&bytes));
    assert_eq!(piped.status.code(), Some(0), "{}", text(&piped));
    let from_file = run(&args(file.to_str().unwrap()), None);
    assert_eq!(from_file.status.code(), Some(0), "{}", text(&from_file));
    let (a, b): (serde_json::Value, serde_json::Value) = (
        serde_json::from_slice(&piped.stdout).unwrap(),
        serde_json::from_slice(&from_file.stdout).unwrap(),
    );
    for key in ["input", "config", "value_risk", "policy", "baselines"] {
        let (mut x, mut y) = (a[key].clone(), b[key].clone());
        for v in [&mut x, &mut y] {
            strip_seconds(v);
        }
        assert_eq!(x, y, "{key} differs between stdin and the file");
    }
    let mut summary = args("-");
    summary.pop();
    let o = run(&summary, Some(&bytes));
    assert!(
        text(&o).contains("input    (standard input):"),
        "{}",
        text(&o)
    );

    for (extra, says) in [
        (
            vec!["--incumbent", "-"],
            "only one input can be read from standard input",
        ),
        (vec!["--config", "-"], "--config -"),
        (vec!["--out", "-"], "use --json"),
    ] {
        let mut a = args("-");
        a.extend(extra.iter().map(|s| s.to_string()));
        let o = run(&a, Some(&bytes));
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", text(&o));
        assert!(text(&o).contains(says), "{extra:?}: {}", text(&o));
    }
}

/// Removes every `seconds` field (timings differ between two runs of the same input).
fn strip_seconds(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.remove("seconds");
            m.values_mut().for_each(strip_seconds);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(strip_seconds),
        _ => {}
    }
}

/// The README's first command, run as the README writes it (from the crate root, its own
/// arguments, only `--out` moved into a scratch folder), exits 0, writes a certificate that
/// validates against the schema, and prints the summary the README shows, line for line,
/// apart from the `timing` line (wall-clock times) and the `written` line (the path). Its
/// numbers may differ by 0.5 % (another CPU's SIMD kernels may sum in another order); every
/// other word is as printed.
#[test]
fn certify_example_writes_valid_certificate() {
    let dir = tmp("example");
    let out = dir.join("cert.json");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let command = readme
        .lines()
        .find_map(|l| l.strip_prefix("cargo run -- "))
        .expect("README command 1");
    let mut args: Vec<&str> = command.split_whitespace().collect();
    let at = args.iter().position(|a| *a == "--out").expect("--out") + 1;
    args[at] = out.to_str().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(&args)
        .current_dir(root)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let sample = readme
        .split("Command 1 writes the certificate")
        .nth(1)
        .and_then(|r| r.split("```\n").nth(1))
        .expect("the README's sample summary");
    let varying = |l: &&str| !l.starts_with("timing ") && !l.starts_with("written ");
    let shown: Vec<&str> = sample.lines().filter(varying).collect();
    let printed: Vec<&str> = stdout.lines().filter(varying).collect();
    assert_eq!(
        shown.len(),
        printed.len(),
        "README sample against:\n{stdout}"
    );
    for (s, p) in shown.iter().zip(&printed) {
        assert!(
            same_summary_line(s, p),
            "README shows\n{s}\nthe binary prints\n{p}"
        );
    }
    let cert: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(cert["input"]["episodes"], 56);
    assert!(cert["value_risk"]["bound"].as_f64().unwrap() <= 1.0);
    assert_eq!(cert["input"]["test"]["episodes"], 10);
    assert_valid_certificate(&cert);
}

/// Two summary lines say the same: the same words in the same places, and numbers within
/// 0.5 % of each other.
fn same_summary_line(shown: &str, printed: &str) -> bool {
    let words = |l: &str| {
        l.split_whitespace()
            .map(|w| w.trim_matches(|c: char| "()[],;:≈".contains(c)).to_string())
            .collect::<Vec<_>>()
    };
    let (a, b) = (words(shown), words(printed));
    a.len() == b.len()
        && a.iter()
            .zip(&b)
            .all(|(x, y)| match (x.parse::<f64>(), y.parse::<f64>()) {
                (Ok(x), Ok(y)) => (x - y).abs() <= 5e-3 * x.abs().max(y.abs()),
                _ => x == y,
            })
}

/// An unknown config key exits 2, names the key, and writes no certificate.
#[test]
fn unknown_key_exits_2_and_writes_nothing() {
    let dir = tmp("unknown");
    let out = dir.join("cert.json");
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "loss.clipp=5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("loss.clipp"), "{}", text(&o));
    assert!(!out.exists());
}

/// An `--out` that cannot be written is an input error found before the fit (exit 2, which
/// under `--gate` is "inconclusive", never the gate's "fail" 1), naming `--out`; a run that
/// fails after `--out` was opened leaves neither the certificate nor its partial file.
#[test]
fn an_unwritable_out_exits_2_before_the_fit() {
    let dir = tmp("unwritable-out");
    let example = example_validation();
    let example = example.to_str().unwrap();
    let missing_dir = dir.join("no-such-dir").join("cert.json");
    for out in [missing_dir.as_path(), &dir] {
        let o = riskcert(&[
            "certify",
            example,
            "--out",
            out.to_str().unwrap(),
            "--gate",
            "value_risk.bound<=1",
        ]);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        assert!(text(&o).contains("--out"), "{}", text(&o));
        assert!(!text(&o).contains("gate:"), "{}", text(&o));
    }
    let out = dir.join("cert.json");
    let o = riskcert(&[
        "certify",
        dir.join("missing.jsonl").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("missing.jsonl"), "{}", text(&o));
    let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert!(left.is_empty(), "a failed run left {left:?}");
}

/// A `--gate` that could only be inconclusive is refused (exit 2) before anything is read or
/// fitted: a comparison statement without `--incumbent`, a required setting no
/// certificate has (with the closest one), a requirement word given twice. The validation
/// path does not exist, so an error naming the gate shows it came first.
#[test]
fn a_gate_that_cannot_be_judged_exits_2_before_the_fit() {
    let missing = tmp("gate-first").join("missing.jsonl");
    for (gate, says) in [
        (
            "comparison.return_difference_lower_bound>=0",
            "a comparison statement needs --incumbent ROLLOUTS",
        ),
        (
            "value_risk.bound<=1 require=Loss.Clip:100",
            "did you mean `loss.clip`?",
        ),
        (
            "value_risk.bound<=1 allow=iid_episodes allow=iid_transitions",
            "`allow` is given twice",
        ),
    ] {
        let o = riskcert(&["certify", missing.to_str().unwrap(), "--gate", gate]);
        assert_eq!(o.status.code(), Some(2), "{gate}: {}", text(&o));
        assert!(text(&o).contains(says), "{gate}: {}", text(&o));
        assert!(!text(&o).contains("missing.jsonl"), "{gate}: {}", text(&o));
    }
}

/// A run estimated to take over ten minutes says so on stderr before its fit (the CLI has
/// no cost cap, so a typo such as `train.epochs=100000` would otherwise run for a day
/// without a word); the process is killed once it has said it. The defaults say nothing.
#[test]
fn a_run_estimated_to_take_hours_says_so_before_the_fit() {
    use std::io::{BufRead, BufReader};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(["certify", example_validation().to_str().unwrap()])
        .args(["--set", "loss.clip=500000", "--set", "train.epochs=100000"])
        .args([
            "--set",
            "train.early_stopping=false",
            "--set",
            "train.max_steps=null",
        ])
        .args(["--threads", "1"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let first = BufReader::new(child.stderr.take().unwrap())
        .lines()
        .next()
        .and_then(Result::ok)
        .unwrap_or_default();
    let _ = child.kill();
    let _ = child.wait();
    assert!(
        first.starts_with("note: these settings are estimated at up to ")
            && first.contains(" h on 1 thread(s)")
            && first.ends_with("; Ctrl-C stops it"),
        "{first}"
    );
    let quick = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "loss.clip=500000",
        "--set",
        "baselines=false",
    ]);
    assert!(quick.status.success(), "{}", text(&quick));
    assert!(
        !String::from_utf8_lossy(&quick.stderr).contains("estimated at"),
        "{}",
        text(&quick)
    );
    // Without network baselines the summary's baseline line speaks of the constant alone.
    let summary = String::from_utf8_lossy(&quick.stdout);
    let line = summary.lines().find(|l| l.starts_with("baseline")).unwrap();
    assert!(
        line.ends_with("(a separate statement at δ = 0.025)") && !line.contains("NR-I"),
        "{line}"
    );
}

/// A huge clip (a reward scale of 10³⁰⁰) and tiny δs give a readable summary: raw values
/// and δs, in the summary and in the certificate's texts (advice, meanings, the union of
/// statements, notes, a comparison's), print in scientific notation instead of hundreds of
/// digits (re-probe: `union` wrote δ = 1e-300 in 300 digits).
#[test]
fn a_huge_clip_prints_short_lines() {
    let dir = tmp("huge-clip");
    let out = dir.join("cert.json");
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--incumbent",
        example_test().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--set",
        "return_range=-1000,7000",
        "--set",
        "loss.clip=1e300",
        "--set",
        "delta=1e-15",
        "--set",
        "delta_mc=1e-15",
        "--set",
        "policy.delta=1e-15",
        "--set",
        "preset=paper",
        "--set",
        "stages=2",
        "--set",
        "train.epochs=2",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("clip C = 1e300"), "{stdout}");
    // What a gate must allow is in the summary (`preset=paper` reads the file's order).
    assert!(
        stdout
            .lines()
            .any(|l| l.starts_with("assumes  ") && l.contains("given_order")),
        "{stdout}"
    );
    let mut run = 0;
    let longest_digits = stdout.chars().fold(0, |most, c| {
        run = if c.is_ascii_digit() { run + 1 } else { 0 };
        most.max(run)
    });
    assert!(
        longest_digits < 20,
        "a number of {longest_digits} digits: {stdout}"
    );
    // Every text of the certificate, wherever it is.
    fn texts<'v>(v: &'v serde_json::Value, all: &mut Vec<&'v str>) {
        match v {
            serde_json::Value::String(s) => all.push(s),
            serde_json::Value::Array(a) => a.iter().for_each(|x| texts(x, all)),
            serde_json::Value::Object(m) => m.values().for_each(|x| texts(x, all)),
            _ => {}
        }
    }
    let cert: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let mut all = Vec::new();
    texts(&cert, &mut all);
    assert!(all.iter().any(|t| t.contains("1e-15")), "no δ in the texts");
    for t in all {
        let digits = t
            .split(|c: char| !c.is_ascii_digit())
            .map(str::len)
            .max()
            .unwrap_or(0);
        assert!(digits < 20, "a number of {digits} digits: {t}");
        // δ = 1e-15 written out: "0.000000000000001".
        assert!(!t.contains("0.0000000"), "a tiny number in decimals: {t}");
    }
}

/// A certificate's own `config` block, given back as a `--config` file, certifies the same
/// input to the same headline: it was refused, since it writes the schedule's `portions`
/// list beside the schedule's name (`paper`), which read as a contradiction (re-probe). The
/// list is read under the schedule's name, so the whole `config` comes back the same (it
/// came back `explicit`, reproducibility probe).
#[test]
fn a_certificates_config_reads_back_as_a_config_file() {
    let dir = tmp("config-back");
    let config = dir.join("config.json");
    let first = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "loss.clip=500000",
        "--set",
        "planning.target=30000",
        "--json",
    ]);
    assert!(first.status.success(), "{}", text(&first));
    let first: serde_json::Value = serde_json::from_slice(&first.stdout).unwrap();
    assert_eq!(first["config"]["portion_schedule"], "paper");
    std::fs::write(&config, first["config"].to_string()).unwrap();
    let again = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--json",
    ]);
    assert!(again.status.success(), "{}", text(&again));
    let again: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(again["value_risk"]["bound"], first["value_risk"]["bound"]);
    assert_eq!(again["config"], first["config"]);
    // A list that is not the named schedule's is still a contradiction.
    let said = config_refused(
        &config,
        r#"{"loss": {"clip": 500000}, "portion_schedule": "paper", "portions": [0.25, 1]}"#,
    );
    assert!(said.contains("contradicts `portion_schedule`"), "{said}");
}

/// Certifies the example with `content` as its `--config` file, which must exit 2; what it
/// said.
fn config_refused(config: &std::path::Path, content: &str) -> String {
    std::fs::write(config, content).unwrap();
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    text(&o)
}

/// A `--config` file that gives a key twice exits 2 naming the key and writes nothing,
/// instead of certifying with the last of the two values; its unknown keys and values of
/// the wrong kind exit 2 naming the file.
#[test]
fn config_file_with_a_repeated_key_exits_2() {
    let dir = tmp("dup-config");
    let (config, out) = (dir.join("config.json"), dir.join("cert.json"));
    std::fs::write(
        &config,
        r#"{"loss": {"clip": 500000}, "stages": 2, "stages": 6}"#,
    )
    .unwrap();
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("the key `stages` appears twice"),
        "{}",
        text(&o)
    );
    assert!(!out.exists());
    // The same setting as a dotted key and inside its object is given twice too.
    let said = config_refused(&config, r#"{"loss.clip": 1000, "loss": {"clip": 500000}}"#);
    assert!(
        said.contains("`loss.clip`") && said.contains("twice"),
        "{said}"
    );
    // An unknown key or a value of the wrong kind in the file names the file.
    for (content, says) in [
        (
            r#"{"loss": {"clip": 500000}, "nope": 1}"#,
            "unknown config key `nope`",
        ),
        (
            r#"{"loss": {"clip": 500000}, "stride": -2}"#,
            "`stride`: -2 is negative",
        ),
    ] {
        let said = config_refused(&config, content);
        let named = format!("config file {}: ", config.display());
        assert!(said.contains(&named) && said.contains(says), "{said}");
    }
}

/// A bad value exits 2 and names the key and the value.
#[test]
fn bad_value_exits_2_naming_key() {
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "delta=1.5",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("`delta`"), "{}", text(&o));
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "stride=abc",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("`stride`"), "{}", text(&o));
}

/// A value outside a setting's closed set exits 2, names the key and lists the allowed values.
#[test]
fn bad_choice_exits_2_listing_the_allowed_values() {
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "backend=gpu",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("`backend`") && t.contains("`gpu`") && t.contains("`flex`, `ndarray`"),
        "{t}"
    );
}

/// A corrupt upload (truncated gzip) exits 2 with a message about the file, and no
/// certificate is written.
#[test]
fn truncated_input_exits_2_and_writes_nothing() {
    let dir = tmp("truncated");
    let bytes = std::fs::read(example_validation()).unwrap();
    let cut = dir.join("cut.jsonl.gz");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = dir.join("cert.json");
    let o = riskcert(&[
        "certify",
        cut.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("cut.jsonl.gz"), "{}", text(&o));
    assert!(!out.exists());
}

/// `--set return_range=MIN,MAX` turns on the expected-return and CVaR statements.
#[test]
fn return_range_enables_return_statements() {
    let o = riskcert(&[
        "certify",
        example_validation().to_str().unwrap(),
        "--set",
        "return_range=-1000,6000",
        "--set",
        "loss.clip=500000",
        "--set",
        "baselines=false",
        "--json",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let cert: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let lb = cert["policy"]["return_lower_bound"]["value"]
        .as_f64()
        .unwrap();
    let mean = cert["policy"]["mean_return"].as_f64().unwrap();
    assert!(lb < mean && lb > -1000.0, "lower bound {lb}, mean {mean}");
    assert_eq!(
        cert["config"]["return_range"],
        serde_json::json!([-1000.0, 6000.0])
    );
    assert!(
        cert["policy"]["cvar_upper_bound"]["value"]
            .as_f64()
            .unwrap()
            <= 1.0
    );
}

/// A network too large for this machine (`model.hidden=32768,32768`, the 2³⁰ weights the
/// setting allows, about 65 GiB by the cost estimate) is an exit-2 error naming the setting
/// and the memory available, before anything is fitted, instead of an allocation abort
/// with a backtrace. Skipped where that much memory is available or it cannot be read.
#[test]
fn a_network_larger_than_the_memory_is_refused() {
    let available_gib = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            let line = m
                .lines()
                .find(|l| l.starts_with("MemAvailable:"))?
                .to_string();
            line.split_whitespace().nth(1)?.parse::<f64>().ok()
        })
        .map(|kib| kib / (1024.0 * 1024.0));
    match available_gib {
        None => return eprintln!("skipped: no MemAvailable in /proc/meminfo"),
        Some(g) if g >= 60.0 => {
            return eprintln!("skipped: {g:.0} GiB available, enough for the network");
        }
        Some(_) => {}
    }
    let v = example_validation();
    let o = riskcert(&[
        "certify",
        v.to_str().unwrap(),
        "--set",
        "loss.clip=500000",
        "--set",
        "model.hidden=32768,32768",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("model.hidden") && t.contains("available"), "{t}");
    assert!(
        !t.contains("backtrace") && !t.contains("memory allocation"),
        "{t}"
    );
}

/// Under an address-space limit (`prlimit --as`, `ulimit -v`) a network the machine has the
/// memory for but the process may not map (`model.hidden=4096,4096`, about 1.6 GB by the
/// estimate, under 1 GiB) is refused before the fit, naming the limit (settings probe: the
/// check read only the machine's available memory, and the run was an allocation abort with
/// a backtrace). Skipped where `prlimit` is missing.
#[test]
fn a_network_larger_than_the_address_space_is_refused() {
    let limit = 1u64 << 30;
    let v = example_validation();
    let run = std::process::Command::new("prlimit")
        .arg(format!("--as={limit}:{limit}"))
        .arg("--")
        .arg(env!("CARGO_BIN_EXE_riskcert"))
        .args(["certify", v.to_str().unwrap()])
        .args([
            "--set",
            "loss.clip=500000",
            "--set",
            "model.hidden=4096,4096",
        ])
        .output();
    let Ok(o) = run else {
        return eprintln!("SKIP a_network_larger_than_the_address_space_is_refused: no prlimit");
    };
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(
        t.contains("model.hidden") && t.contains("address-space limit"),
        "{t}"
    );
    assert!(!t.contains("memory allocation"), "{t}");
}

/// An address-space limit too tight for the allocator's arenas is refused before any data is
/// read, saying so (memory probe: under `prlimit --as=172000000` on 2 threads an allocation
/// failed while the input was read, exit 134, and at 30 MB on one thread spawning a reader
/// panicked, exit 101, both before the estimate was checked).
#[test]
fn an_address_space_too_small_to_start_is_refused_first() {
    let v = example_validation();
    for (limit, threads) in [(172_000_000u64, "2"), (40_000_000, "1"), (30_000_000, "1")] {
        let run = std::process::Command::new("prlimit")
            .arg(format!("--as={limit}:{limit}"))
            .arg("--")
            .arg(env!("CARGO_BIN_EXE_riskcert"))
            .args(["certify", v.to_str().unwrap(), "--threads", threads])
            .args(["--set", "loss.clip=500000"])
            .output();
        let Ok(o) = run else {
            return eprintln!(
                "SKIP an_address_space_too_small_to_start_is_refused_first: no prlimit"
            );
        };
        let t = text(&o);
        assert_eq!(
            o.status.code(),
            Some(2),
            "--as={limit}, {threads} thread(s): {t}"
        );
        assert!(
            t.contains("address-space limit") && t.contains("arena") && t.contains("--threads"),
            "{t}"
        );
    }
}

/// Settings that make a fit of the example quick.
const QUICK_FIT: [&str; 8] = [
    "--set",
    "loss.clip=500000",
    "--set",
    "train.epochs=2",
    "--set",
    "train.prior_epochs=2",
    "--set",
    "baselines=false",
];

/// `--out` naming one of the run's own inputs (also through a symlink or a hard link) is
/// refused before the fit, and the input is left as it was: the certificate used to
/// replace the rollouts it was computed from.
#[test]
fn an_out_that_is_an_input_is_refused_and_the_input_kept() {
    let dir = tmp("out-is-input");
    let validation = dir.join("validation.jsonl.gz");
    std::fs::copy(example_validation(), &validation).unwrap();
    let config = dir.join("config.json");
    std::fs::write(&config, br#"{"seed": 3}"#).unwrap();
    let link = dir.join("link.json");
    std::os::unix::fs::symlink(&validation, &link).unwrap();
    let hard = dir.join("hard.json");
    std::fs::hard_link(&config, &hard).unwrap();
    let before = std::fs::read(&validation).unwrap();
    for out in [&validation, &link, &config, &hard] {
        let v = validation.to_str().unwrap();
        let mut args = vec!["certify", v, "--config", config.to_str().unwrap()];
        args.extend(QUICK_FIT);
        args.extend(["--out", out.to_str().unwrap()]);
        let o = riskcert(&args);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        assert!(text(&o).contains("is the run's input"), "{}", text(&o));
    }
    assert_eq!(std::fs::read(&validation).unwrap(), before);
    assert_eq!(std::fs::read(&config).unwrap(), br#"{"seed": 3}"#);
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
}

/// `--out` through a symlink writes the file it points to and keeps the link; to something
/// that is not a regular file (`/dev/full` behind a link) it writes through, so the error is
/// the device's (no space left), and the link is not replaced by a file.
#[test]
fn an_out_through_a_link_or_to_a_device_is_written_through() {
    let dir = tmp("out-through");
    let file = dir.join("real.json");
    let link = dir.join("link.json");
    std::os::unix::fs::symlink(&file, &link).unwrap();
    let example = example_validation();
    let mut args = vec!["certify", example.to_str().unwrap()];
    args.extend(QUICK_FIT);
    let run = |out: &Path| {
        let mut a = args.clone();
        a.extend(["--out", out.to_str().unwrap()]);
        riskcert(&a)
    };
    let o = run(&link);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    let cert: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(cert["input"]["episodes"], 56);

    let full = dir.join("full");
    std::os::unix::fs::symlink("/dev/full", &full).unwrap();
    let o = run(&full);
    assert_ne!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("No space left"), "{}", text(&o));
    assert!(
        std::fs::symlink_metadata(&full)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.iter().any(|n| n.contains("partial")), "{names:?}");
}

/// A run killed during the fit (SIGTERM), and a run whose stdout fails after the fit, leave
/// no file: not the certificate, not a temporary one.
#[test]
fn a_killed_or_failed_run_leaves_no_file() {
    let dir = tmp("out-killed");
    let out = dir.join("cert.json");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .arg("certify")
        .arg(example_validation())
        .args(["--set", "loss.clip=500000", "--set", "train.epochs=400"])
        .args(["--set", "train.early_stopping=false", "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(3));
    std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let status = child.wait().unwrap();
    assert!(
        !status.success(),
        "the fit ended within 3 s: make it longer"
    );
    let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert!(left.is_empty(), "a killed run left {left:?}");

    let example = example_validation();
    let mut args = vec!["certify", example.to_str().unwrap(), "--json"];
    args.extend(QUICK_FIT);
    args.extend(["--out", out.to_str().unwrap()]);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
        .args(&args)
        .stdout(
            std::fs::OpenOptions::new()
                .write(true)
                .open("/dev/full")
                .unwrap(),
        )
        .output()
        .unwrap();
    // 1: nothing is wrong with the input (2 is for bad input; under a gate, 2 as well).
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert!(left.is_empty(), "a run whose stdout failed left {left:?}");
}

/// A thread count far over the cores (`--threads 10000` started 10,000 threads and stalled
/// the machine for half an hour) is refused at once, exit 2, saying how many are allowed.
#[test]
fn thread_counts_far_over_the_cores_are_refused() {
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let over = (cores * 8 + 1).to_string();
    let example = example_validation();
    let example = example.to_str().unwrap();
    for args in [
        vec!["certify", example, "--threads", &over],
        vec!["bench", "scaling", "--file", example, "--threads", &over],
        vec!["serve", "--threads-per-fit", &over],
    ] {
        let o = riskcert(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        assert!(
            text(&o).contains(&format!("at most {}", cores * 8)),
            "{}",
            text(&o)
        );
    }
}

/// A token or a database password given as a flag is readable by every local user in
/// `/proc/<pid>/cmdline`: `riskcert gate --token` and `riskcert worker --database-url` with a
/// password warn so, naming the flag and never the secret (secrets probe); a URL without a
/// password does not.
#[test]
fn secrets_on_the_command_line_are_warned_about() {
    let token = "cmdline-token-0123456789";
    let o = riskcert(&[
        "gate",
        "--url",
        "http://127.0.0.1:9",
        "--job",
        "j",
        "--metric",
        "value_risk.bound",
        "--max",
        "1",
        "--token",
        token,
    ]);
    let t = text(&o);
    assert!(t.contains("warning: --token on the command line"), "{t}");
    assert!(!t.contains(token), "{t}");
    let worker = |url: &str| {
        let dir = TempDir::new("cmdline-secrets");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args([
                "worker",
                "--listen",
                "127.0.0.1:0",
                "--database-url",
                url,
                "--data-dir",
            ])
            .arg(&*dir)
            .env("PGCONNECT_TIMEOUT", "2")
            .output()
            .unwrap();
        text(&o)
    };
    let t = worker("postgres://riskcert:hunter2-password@127.0.0.1:9/riskcert");
    assert!(
        t.contains("warning: --database-url on the command line holds a password"),
        "{t}"
    );
    assert!(!t.contains("hunter2-password"), "{t}");
    let t = worker("postgres://riskcert@127.0.0.1:9/riskcert");
    assert!(!t.contains("holds a password"), "{t}");
}
