//! Bounded work per request (issue 9, items 1 and 7): ingest limits on what an upload
//! decodes to, the job cost estimate checked before the `202`, bounded validations, and
//! the setting guards of the fits checked up front. Black-box against `riskcert serve`
//! where the property is the service's, in-process where it is the library's.

use std::io::Write;
use std::time::{Duration, Instant};

use riskcert::certify::config::{self, ConfigSources};
use riskcert::certify::cost::{self, Budget, Counts};
use riskcert::ingest::{self, IngestError, IngestLimits, Limit};

use crate::support::server::{
    Answer, Server, TINY, assert_nothing_stored, detail, http, peak_rss_kib, temp_dir,
    tiny_rollouts, wait_terminal,
};
use crate::support::{ant_fixture, example_validation};

/// gzip members of `member_bytes` spaces (one member, repeated `members` times).
fn space_bomb(member_bytes: usize, members: usize) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    e.write_all(&vec![b' '; member_bytes]).unwrap();
    let m = e.finish().unwrap();
    m.repeat(members)
}

/// gzip of `data`.
fn gzip(data: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(data).unwrap();
    e.finish().unwrap()
}

fn post(url: &str, query: &str, body: &[u8]) -> Answer {
    http(
        url,
        "POST",
        &format!("/jobs?{query}"),
        &[("Content-Type", "application/x-ndjson")],
        body,
    )
}

fn limits() -> IngestLimits {
    IngestLimits::default()
}

fn limit_of(e: &IngestError) -> Option<(Limit, u64)> {
    match e {
        IngestError::LimitExceeded { limit, value, .. } => Some((*limit, *value)),
        _ => None,
    }
}

/// `n` one-step JSONL episodes.
fn one_step_episodes(n: usize) -> Vec<u8> {
    let line = "{\"observations\": [[0.5, 1.0]], \"actions\": [[0.0]], \"rewards\": [1.0], \"terminated\": true, \"truncated\": false}\n";
    line.repeat(n).into_bytes()
}

/// Each ingest limit stops reading with `LimitExceeded` naming it and its value: decoded
/// bytes of a gzip bomb (64 MiB of spaces), one long line, a pretty JSON document,
/// episodes, steps; below the limits the same bytes read.
#[test]
fn each_ingest_limit_names_itself() {
    let bomb = space_bomb(64 << 20, 1);
    let small = IngestLimits {
        max_decoded_bytes: 1 << 20,
        ..limits()
    };
    let e = ingest::read_bytes_with(&bomb, &small).unwrap_err();
    assert_eq!(limit_of(&e), Some((Limit::DecodedBytes, 1 << 20)), "{e}");
    assert!(e.to_string().contains("max_decoded_bytes = 1048576"), "{e}");
    assert!(e.is_size_limit());

    // One line of 2 MiB (no newline) against a 1 MiB line limit.
    let line = IngestLimits {
        max_line_bytes: 1 << 20,
        ..limits()
    };
    let e = ingest::read_bytes_with(&bomb, &line).unwrap_err();
    assert_eq!(limit_of(&e), Some((Limit::LineBytes, 1 << 20)), "{e}");
    assert!(e.to_string().contains("line 1"), "{e}");

    // A pretty-printed document over the line limit.
    let ep = r#"{"observations": [[0.5], [1.0]], "actions": [[0.0], [0.0]], "rewards": [1.0, 2.0], "terminated": true, "truncated": false}"#;
    let doc = format!(
        "{{\n\"episodes\": [\n{}\n]\n}}\n",
        vec![ep; 200].join(",\n")
    );
    let tight = IngestLimits {
        max_line_bytes: 4096,
        ..limits()
    };
    let e = ingest::read_bytes_with(doc.as_bytes(), &tight).unwrap_err();
    assert_eq!(limit_of(&e), Some((Limit::DocumentBytes, 4096)), "{e}");
    assert!(e.to_string().contains("JSONL"), "{e}");
    assert_eq!(
        ingest::read_bytes_with(doc.as_bytes(), &limits())
            .unwrap()
            .episodes(),
        200
    );

    let jsonl = one_step_episodes(50);
    let few = IngestLimits {
        max_episodes: 49,
        ..limits()
    };
    let e = ingest::read_bytes_with(&jsonl, &few).unwrap_err();
    assert_eq!(limit_of(&e), Some((Limit::Episodes, 49)), "{e}");
    assert!(e.to_string().contains("line 50"), "{e}");
    let short = IngestLimits {
        max_steps: 10,
        ..limits()
    };
    let e = ingest::read_bytes_with(&gzip(&jsonl), &short).unwrap_err();
    assert_eq!(limit_of(&e), Some((Limit::Steps, 10)), "{e}");
    let exact = IngestLimits {
        max_episodes: 50,
        max_steps: 50,
        max_line_bytes: 200,
        max_decoded_bytes: jsonl.len() as u64,
    };
    assert_eq!(
        ingest::read_bytes_with(&gzip(&jsonl), &exact)
            .unwrap()
            .episodes(),
        50
    );
}

/// Blank lines, skipped in bulk, still count: an error after blank lines (with spaces and
/// CRs) names the right line and column, and 1 MiB of newlines before an episode reads.
#[test]
fn blank_lines_are_skipped_and_counted() {
    let ep = "{\"observations\": [[0.5]], \"actions\": [[0.0]], \"rewards\": [1.0], \"terminated\": true, \"truncated\": false}\n";
    let bad = format!("{ep}\n \r\n\n  {{\"observations\": [[0.5]], oops}}\n");
    let e = ingest::read_bytes(bad.as_bytes()).unwrap_err();
    match &e {
        IngestError::Syntax { line, column, .. } => assert_eq!((*line, *column), (5, 29), "{e}"),
        other => panic!("expected a syntax error, got {other}"),
    }
    let mut many = vec![b'\n'; 1 << 20];
    many.extend_from_slice(ep.as_bytes());
    many.extend_from_slice(b"\n\n");
    many.extend_from_slice(ep.as_bytes());
    let set = ingest::read_bytes(&gzip(&many)).unwrap();
    assert_eq!(set.episodes(), 2);
}

/// `check_path` validates like `read_path` (same counts, digest, metadata and errors) but
/// keeps no observation or action values.
#[test]
fn check_path_keeps_no_step_columns() {
    let p = example_validation();
    let full = ingest::read_path(&p).unwrap();
    let lean = ingest::check_path(&p, &limits()).unwrap();
    assert_eq!(lean.episodes(), full.episodes());
    assert_eq!(lean.steps(), full.steps());
    assert_eq!(lean.obs_dim, full.obs_dim);
    assert_eq!(lean.rewards, full.rewards);
    assert_eq!(lean.source, full.source);
    assert_eq!(lean.metadata, full.metadata);
    assert!(lean.observations.is_empty() && lean.actions.is_empty());
    assert!(!full.observations.is_empty());
    // What a run keeps of its validation set once the network's inputs are built.
    assert_eq!(full.without_step_columns(), lean);
    let dir = temp_dir("lean");
    let bad = dir.join("bad.jsonl");
    std::fs::write(
        &bad,
        b"{\"observations\": [[0.0], [1.0, 2.0]], \"actions\": [[0.0], [0.0]], \"rewards\": [1.0, 1.0], \"terminated\": true, \"truncated\": false}\n",
    )
    .unwrap();
    let a = ingest::read_path(&bad).unwrap_err().to_string();
    let b = ingest::check_path(&bad, &limits()).unwrap_err().to_string();
    assert_eq!(a, b);
}

/// F1: a gzip bomb (64 MiB of spaces per member, 8 members, 0.5 MB on the wire) is a 413
/// naming `--max-decoded-bytes` and its value, and nothing is stored; a long line is a 413
/// naming `--max-line-bytes`, too many episodes one naming `--max-episodes`.
#[test]
fn gzip_bomb_is_413_naming_the_limit_and_nothing_is_stored() {
    let dir = temp_dir("bomb");
    let srv = Server::start(
        &dir,
        &[
            "--max-decoded-bytes",
            "8MiB",
            "--max-line-bytes",
            "1MiB",
            "--max-episodes",
            "20",
        ],
    );
    let bomb = space_bomb(64 << 20, 8);
    assert!(bomb.len() < 1 << 20);
    let newlines: Vec<u8> = gzip(&vec![b'\n'; 32 << 20]);
    let a = post(&srv.url, "loss.clip=10", &newlines);
    assert_eq!(a.status, 413, "{}", detail(&a));
    let d = detail(&a);
    assert!(
        d.contains("max_decoded_bytes = 8388608") && d.contains("--max-decoded-bytes"),
        "{d}"
    );
    assert_eq!(
        a.json()["type"],
        "urn:riskcert:problem:content-too-large",
        "{d}"
    );
    let a = post(&srv.url, "loss.clip=10", &bomb);
    assert_eq!(a.status, 413, "{}", detail(&a));
    assert!(detail(&a).contains("--max-line-bytes"), "{}", detail(&a));
    let a = post(&srv.url, "loss.clip=10", &tiny_rollouts(1));
    assert_eq!(a.status, 413, "{}", detail(&a));
    assert!(detail(&a).contains("--max-episodes"), "{}", detail(&a));
    assert_nothing_stored(&srv.url, &dir);
}

fn resolve(sets: &[&str], meta: &serde_json::Map<String, serde_json::Value>) -> config::Config {
    let src = ConfigSources::default().with_sets(sets).unwrap();
    config::resolve(&src, meta).unwrap()
}

/// The estimate grows as the work does: training FLOPs linearly in epochs, about 4× for a
/// network twice as wide (square layers), the bound pass's memory linearly in mc_draws and
/// in the pairs; turning the baselines off removes their two chains.
#[test]
fn cost_estimate_grows_with_the_work() {
    let meta = serde_json::Map::new();
    let counts = Counts {
        episodes: 100,
        steps: 100_000,
        pairs: 20_000,
        obs_dim: 27,
        act_dim: 8,
        ..Counts::default()
    };
    let at = |sets: &[&str]| cost::estimate(&resolve(sets, &meta), &counts, 1);
    let base = ["loss.clip=1", "train.early_stopping=false"];
    let with = |extra: &[&'static str]| -> Vec<&str> {
        base.iter().copied().chain(extra.iter().copied()).collect()
    };
    let e10 = at(&with(&["train.epochs=10", "train.prior_epochs=10"]));
    let e20 = at(&with(&["train.epochs=20", "train.prior_epochs=20"]));
    let ratio = e20.flops / e10.flops;
    assert!(ratio > 1.6 && ratio < 2.0, "epochs ×2 → flops ×{ratio}");
    // A step limit cuts the epochs as the trainer does: 20 epochs at most 10 steps a fit
    // cost less than 10 epochs without one, and a limit above the work changes nothing.
    let capped = at(&with(&[
        "train.epochs=20",
        "train.prior_epochs=20",
        "train.max_steps=10",
    ]));
    assert!(
        capped.flops < e10.flops,
        "{} vs {}",
        capped.flops,
        e10.flops
    );
    let loose = [
        "train.epochs=20",
        "train.prior_epochs=20",
        "train.max_steps=1000000",
    ];
    assert_eq!(
        at(&with(&loose)).flops,
        at(&with(&[
            "train.epochs=20",
            "train.prior_epochs=20",
            "train.max_steps=null"
        ]))
        .flops
    );
    let w = at(&with(&["model.hidden=256,256"]));
    let w2 = at(&with(&["model.hidden=512,512"]));
    let r = w2.flops / w.flops;
    assert!(r > 3.0 && r < 4.1, "width ×2 → flops ×{r}");
    let m1 = at(&with(&["mc_draws=100"]));
    let m2 = at(&with(&["mc_draws=1000"]));
    let extra = m2.bytes - m1.bytes;
    let per_draw_pair = extra / (900.0 * 20_000.0);
    assert!((per_draw_pair - 28.0).abs() < 1e-6, "{per_draw_pair}");
    let twice = Counts {
        pairs: 40_000,
        steps: 200_000,
        ..counts
    };
    let c = resolve(&with(&["train.max_steps=null"]), &meta);
    let r = cost::estimate(&c, &twice, 1).flops / cost::estimate(&c, &counts, 1).flops;
    assert!(r > 1.9 && r < 2.1, "pairs ×2 → flops ×{r}");
    // Under a step limit the fits stop growing (their epochs are cut), so twice the pairs
    // cost less than twice the work, but more than the same work (the bound passes still
    // read every pair).
    let c = resolve(&with(&["train.max_steps=100"]), &meta);
    let r = cost::estimate(&c, &twice, 1).flops / cost::estimate(&c, &counts, 1).flops;
    assert!(
        r > 1.05 && r < 1.6,
        "pairs ×2 under train.max_steps → flops ×{r}"
    );
    // Without the network baselines the recursive method fits one chain instead of three;
    // `select` still fits R-I and NR-I (its candidates) but no NR-NI.
    let nb = at(&with(&["baselines=false", "method=recursive"]));
    assert!(nb.flops < 0.6 * at(&with(&["method=recursive"])).flops);
    assert!(at(&with(&["baselines=false"])).flops < at(&with(&[])).flops);
    // Memory grows with the threads while there are fits and bound passes to run at once
    // (with the baselines, R-I's training and its pipelined bound pass, NR-I and NR-NI are
    // four; NR-NI alone is one), and beyond that only by each pass's noise windows, which
    // grow with the pool up to 2 × 64 MiB a pass (`fit::noise_window`).
    let on = |sets: &[&'static str], threads: usize| {
        cost::estimate(&resolve(&with(sets), &meta), &counts, threads).bytes
    };
    let windows = 2.0 * f64::from(64u32 << 20);
    assert!(on(&[], 2) > on(&[], 1));
    assert!(on(&[], 4) > on(&[], 3));
    assert!(on(&[], 64) >= on(&[], 4) && on(&[], 64) - on(&[], 4) <= 4.0 * windows);
    let alone = |threads| on(&["method=nr-ni", "baselines=false"], threads);
    assert!(alone(64) >= alone(1) && alone(64) - alone(1) <= windows);
}

/// The shipped example and the 100-episode Ant fixture fit the default budget under the
/// defaults and under `preset=paper` with at least 10× headroom; the F2 poison settings
/// (`model.hidden=20000,20000`, `mc_draws=40000`) are over it.
#[test]
fn defaults_fit_the_budget_and_poison_settings_do_not() {
    let mut files = vec![example_validation()];
    if let Some((v, _)) = ant_fixture() {
        files.push(v);
    }
    let budget = Budget::default();
    for f in files {
        let set = ingest::read_path(&f).unwrap();
        for sets in [
            &["loss.clip=500000"][..],
            &["loss.clip=500000", "preset=paper"],
        ] {
            let c = resolve(sets, &set.metadata);
            let est = cost::estimate(&c, &Counts::of(&set, None, c.stride), 1);
            eprintln!(
                "{}: {sets:?}: {:.2e} FLOPs, {}",
                f.display(),
                est.flops,
                cost::show_bytes(est.bytes)
            );
            assert!(est.flops * 10.0 < budget.max_flops, "{est:?}");
            assert!(est.bytes * 10.0 < budget.max_bytes, "{est:?}");
        }
        for poison in ["model.hidden=20000,20000", "mc_draws=40000"] {
            let c = resolve(&["loss.clip=500000", poison], &set.metadata);
            let counts = Counts::of(&set, None, c.stride);
            let est = cost::estimate(&c, &counts, 1);
            let e = cost::check(&c, &counts, est, &budget)
                .unwrap_err()
                .to_string();
            assert!(e.contains("over the job"), "{poison}: {e}");
        }
    }
}

/// Absolute caps: no setting value is accepted that would make one allocation absurd, in
/// `riskcert certify` as in the service (each error names the setting and the maximum).
#[test]
fn settings_have_absolute_maxima() {
    let meta = serde_json::Map::new();
    for (set, key) in [
        ("train.epochs=1000000000", "train.epochs"),
        ("train.epochs=1e9", "train.epochs"),
        ("train.prior_epochs=100000000", "train.prior_epochs"),
        ("mc_draws=1000000000", "mc_draws"),
        ("stages=1000000000000", "stages"),
        ("portions=uniform", "`stages`"),
        ("excess_segments=100000", "excess_segments"),
        ("train.batch_size=100000000", "train.batch_size"),
        ("model.hidden=100000", "model.hidden"),
        ("model.hidden=40000,40000", "model.hidden"),
        ("model.init_log_var=1000", "model.init_log_var"),
        ("train.prior_log_var=-1e300", "train.prior_log_var"),
        ("train.max_steps=0", "train.max_steps"),
        ("train.max_steps=-1", "train.max_steps"),
    ] {
        let mut sets = vec!["loss.clip=1", set];
        if set == "portions=uniform" {
            sets.push("stages=100");
        }
        let src = ConfigSources::default().with_sets(&sets).unwrap();
        let e = config::resolve(&src, &meta).unwrap_err().to_string();
        assert!(e.contains(key), "{set}: {e}");
    }
    // `train.objective` did nothing (the objective follows the preset): it is gone.
    let src = ConfigSources::default()
        .with_sets(["train.objective=pinsker"])
        .unwrap();
    assert!(matches!(
        config::resolve(&src, &meta),
        Err(config::ConfigError::UnknownKey { .. })
    ));
}

/// Settings inside their old ranges that made the fit fail after the service's `202`
/// (settings probe) are refused when they resolve, naming the key: a candidate's share of
/// δ that underflows (it made ε infinite), log-variances that overflow the network (40, −80
/// within the old ±80) and learning rates that diverge (1000, 1e308). The edges of the new
/// ranges resolve; a `split` that leaves the prior block empty is refused before any fit
/// (it was clamped, and the certificate recorded the split it did not use).
#[test]
fn settings_that_failed_after_the_202_are_refused() {
    let meta = serde_json::Map::new();
    for (sets, key) in [
        (&["selection.holdout=1e-320"][..], "selection.holdout"),
        (&["selection.nr_i=5e-324"], "selection.nr_i"),
        (
            &["delta=1e-15", "selection.constant=1e-290"],
            "selection.constant",
        ),
        (&["model.init_log_var=40"], "model.init_log_var"),
        (&["model.init_log_var=-80"], "model.init_log_var"),
        (&["train.prior_log_var=20.5"], "train.prior_log_var"),
        (&["train.prior_log_var=-40.5"], "train.prior_log_var"),
        (&["train.lr=1000"], "train.lr"),
        (&["train.lr=10.5"], "train.lr"),
        (&["train.prior_lr=1e308"], "train.prior_lr"),
        (&["train.lr=5e-324"], "train.lr"),
        (&["train.prior_lr=1e-31"], "train.prior_lr"),
    ] {
        let mut all = vec!["loss.clip=1"];
        all.extend_from_slice(sets);
        let src = ConfigSources::default().with_sets(&all).unwrap();
        let e = config::resolve(&src, &meta).unwrap_err().to_string();
        assert!(e.contains(key), "{sets:?}: {e}");
    }
    for edge in [
        "model.init_log_var=20",
        "model.init_log_var=-40",
        "train.prior_log_var=-40",
        "train.lr=10",
        "train.prior_lr=10",
        "train.lr=1e-30",
        "selection.holdout=1e-302",
    ] {
        let src = ConfigSources::default()
            .with_sets(["loss.clip=1", edge])
            .unwrap();
        assert!(config::resolve(&src, &meta).is_ok(), "{edge}");
    }
    // The least share a refusal suggests is accepted (re-probe: `1e-304/δ`, rounded, was
    // itself below the limit for about 0.1 % of δ, e.g. 0.0677).
    for delta in ["0.0677", "0.00211", "0.539", "0.05"] {
        let with = |share: &str| {
            let sets = [
                "loss.clip=1".to_string(),
                format!("delta={delta}"),
                format!("delta_mc={}", if delta == "0.539" { "0.3" } else { delta }),
                format!("selection.recursive={share}"),
            ];
            let src = ConfigSources::default().with_sets(&sets).unwrap();
            config::resolve(&src, &meta)
        };
        let e = with("1e-310").unwrap_err().to_string();
        let least = e.rsplit("at least ").next().unwrap().trim();
        assert!(with(least).is_ok(), "δ = {delta}: suggested {least}: {e}");
    }
    let v = riskcert::ingest::read_path(&crate::support::example_validation()).unwrap();
    for split in ["split=0.001", "split=0.017"] {
        let src = ConfigSources::default()
            .with_sets(["loss.clip=500000", split, "train.early_stopping=false"])
            .unwrap();
        let e = riskcert::certify::check_submission(&v, None, &src)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("setting `split`") && e.contains("1/56"),
            "{split}: {e}"
        );
    }
    // A 1-episode portion (0.01 of 56 rounds to 1) under early stopping: refused under
    // `recursive` naming `portions` (it failed its fit after the 202: re-probe), dropped from
    // `select` as a portion with no episode is; without early stopping it is fitted.
    let check = |sets: &[&str]| {
        let mut all = vec!["loss.clip=500000", "portions=0.01,1"];
        all.extend_from_slice(sets);
        let src = ConfigSources::default().with_sets(&all).unwrap();
        riskcert::certify::check_submission(&v, None, &src)
    };
    let e = check(&["method=recursive"]).unwrap_err().to_string();
    assert!(
        e.contains("setting `portions`") && e.contains("portion 1 of 2 holds 1 of the 56"),
        "{e}"
    );
    assert_eq!(check(&[]).unwrap().selection.recursive, 0.0);
    let kept = check(&["method=recursive", "train.early_stopping=false"]).unwrap();
    assert_eq!(kept.method, config::Method::Recursive);
}

/// F2: `model.hidden=20000,20000` on a 40 KB upload (202 and a crashed server before) is a
/// 422 that says what the job would cost and the limit; `mc_draws=40000` on the example
/// is too; nothing is stored. The same upload with sane settings is accepted.
#[test]
fn over_budget_jobs_are_422_with_the_cost_and_the_limit() {
    let dir = temp_dir("budget");
    let srv = Server::start(&dir, &[]);
    let tiny = tiny_rollouts(3);
    let q = "loss.clip=100&preset=paper&stages=2&train.epochs=1&model.hidden=20000,20000&baselines=false";
    let a = post(&srv.url, q, &tiny);
    assert_eq!(a.status, 422, "{}", detail(&a));
    let d = detail(&a);
    assert!(
        d.contains("would cost about") && d.contains("GiB") && d.contains("--max-job-memory"),
        "{d}"
    );
    let example = std::fs::read(example_validation()).unwrap();
    let a = post(&srv.url, "loss.clip=500000&mc_draws=40000", &example);
    assert_eq!(a.status, 422, "{}", detail(&a));
    assert!(detail(&a).contains("limit of"), "{}", detail(&a));
    let a = post(
        &srv.url,
        "loss.clip=500000&train.epochs=1000000000",
        &example,
    );
    assert_eq!(a.status, 422, "{}", detail(&a));
    assert!(detail(&a).contains("train.epochs"), "{}", detail(&a));
    assert_nothing_stored(&srv.url, &dir);
    let a = post(&srv.url, TINY, &tiny);
    assert_eq!(a.status, 202, "{}", detail(&a));
}

/// A value outside a setting's closed set is a 422 before the `202` whose detail names the key
/// and every allowed value, and nothing is stored.
#[test]
fn bad_choice_is_422_naming_the_key_and_the_allowed_values() {
    let dir = temp_dir("choice");
    let srv = Server::start(&dir, &[]);
    let a = post(
        &srv.url,
        "loss.clip=100&policy.failure=crashed",
        &tiny_rollouts(4),
    );
    assert_eq!(a.status, 422, "{}", detail(&a));
    let d = detail(&a);
    assert!(
        d.contains("`policy.failure`")
            && d.contains("`crashed`")
            && d.contains("`terminated`, `terminated_or_truncated`"),
        "{d}"
    );
    assert_nothing_stored(&srv.url, &dir);
}

/// Item 7: every guard the fit enforces at run time is a 422 before the `202` (none is a
/// failed job): first_portion standardization with bound_start 1, a single episode,
/// returns-to-go beyond f32; and `method=nr-ni`/`nr-i` are not refused because the
/// default portion schedule needs more episodes than the upload has — they succeed.
#[test]
fn run_time_guards_are_422_and_nr_methods_ignore_portions() {
    let dir = temp_dir("guards");
    let srv = Server::start(&dir, &[]);
    let tiny = tiny_rollouts(5);
    let a = post(
        &srv.url,
        "loss.clip=100&model.standardize=first_portion&bound_start=1&stages=2",
        &tiny,
    );
    assert_eq!(a.status, 422, "{}", detail(&a));
    assert!(detail(&a).contains("bound_start"), "{}", detail(&a));
    let one = one_step_episodes(1);
    let a = post(&srv.url, "loss.clip=100&method=nr-ni", &one);
    assert_eq!(a.status, 422, "{}", detail(&a));
    assert!(detail(&a).contains("method"), "{}", detail(&a));
    // Distinct episodes (a repeated one is refused first, as a duplicate).
    let huge: String = (0..24)
        .map(|e| format!("{{\"observations\": [[{e}], [1.0], [2.0]], \"actions\": [[0.0], [0.0], [0.0]], \"rewards\": [3e38, 3e38, 3e38], \"terminated\": true, \"truncated\": false}}\n"))
        .collect();
    let a = post(
        &srv.url,
        "loss.clip=100&preset=paper&stages=2",
        huge.as_bytes(),
    );
    assert_eq!(a.status, 422, "{}", detail(&a));
    // Named where the sum first leaves f32 counting from the end (3e38 + 0.99·3e38 at
    // step 1), not at step 0 where it merely stays out.
    assert!(
        detail(&a).contains("validation episode 0, step 1: the return-to-go"),
        "{}",
        detail(&a)
    );
    let a = post(&srv.url, "loss.clip=100&model.init_log_var=500", &tiny);
    assert_eq!(a.status, 422, "{}", detail(&a));
    assert_nothing_stored(&srv.url, &dir);

    // 6 episodes: the paper schedule (T = 6) needs more; NR-NI and NR-I do not use it.
    let six: Vec<u8> = String::from_utf8(tiny_rollouts(7))
        .unwrap()
        .lines()
        .take(6)
        .map(|l| format!("{l}\n"))
        .collect::<String>()
        .into_bytes();
    let quick = "loss.clip=100&preset=paper&train.epochs=1&model.hidden=8,8&baselines=false";
    let a = post(&srv.url, quick, &six);
    assert_eq!(
        a.status,
        422,
        "recursive needs the portions: {}",
        detail(&a)
    );
    for method in ["nr-ni", "nr-i"] {
        let a = post(&srv.url, &format!("{quick}&method={method}"), &six);
        assert_eq!(a.status, 202, "{method}: {}", detail(&a));
        let id = a.json()["id"].as_str().unwrap().to_string();
        let job = wait_terminal(&srv.url, &id, Duration::from_secs(60));
        assert_eq!(job["status"], "succeeded", "{method}: {job}");
    }
}

/// F1 at scale (ignored; run with `--ignored`): a gzip bomb of 1 GiB of spaces (16 members,
/// ~1 MB on the wire) and one of 2 GiB of newlines, against the server with its default
/// limits (the newline bomb with `--max-decoded-bytes 1GiB`): both 413, and the server's
/// peak RSS stays under 200 MiB. Prints the numbers.
#[test]
#[ignore = "large: 3 GiB decoded, reports peak RSS"]
fn gzip_bomb_1gib_peak_rss() {
    let dir = temp_dir("bomb-big");
    let srv = Server::start(&dir, &["--max-decoded-bytes", "1GiB"]);
    let base = peak_rss_kib(srv.pid()).unwrap_or(0);
    let spaces = space_bomb(64 << 20, 16);
    let t = Instant::now();
    let a = post(&srv.url, "loss.clip=10", &spaces);
    assert_eq!(a.status, 413, "{}", detail(&a));
    let after_spaces = peak_rss_kib(srv.pid()).unwrap();
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    e.write_all(&vec![b'\n'; 64 << 20]).unwrap();
    let newlines = e.finish().unwrap().repeat(32);
    let a = post(&srv.url, "loss.clip=10", &newlines);
    assert_eq!(a.status, 413, "{}", detail(&a));
    assert!(detail(&a).contains("--max-decoded-bytes"), "{}", detail(&a));
    let after = peak_rss_kib(srv.pid()).unwrap();
    eprintln!(
        "bomb: {} + {} bytes on the wire, 1 GiB + 2 GiB decoded, {:.1} s; server VmHWM {base} kB at start, {after_spaces} kB after the space bomb, {after} kB after both",
        spaces.len(),
        newlines.len(),
        t.elapsed().as_secs_f64()
    );
    assert!(after < 200 * 1024, "peak RSS {after} kB");
    assert_nothing_stored(&srv.url, &dir);
}

/// F4 at scale (ignored): 16 concurrent uploads of 200 000 one-step episodes each (gzip,
/// 21 MB decoded) against a server with 2 validation slots. Each is validated in full and
/// then refused for its settings (no `loss.clip`), so only validation costs memory: every
/// one is answered 422, and the server's peak RSS stays under 300 MiB — O(slots × limit),
/// not O(16 × upload). Prints the numbers.
#[test]
#[ignore = "large: 16 concurrent uploads, reports peak RSS"]
fn sixteen_concurrent_uploads_peak_rss() {
    let dir = temp_dir("concurrent");
    let srv = Server::start(&dir, &["--max-validations", "2"]);
    let body = gzip(&one_step_episodes(200_000));
    let base = peak_rss_kib(srv.pid()).unwrap_or(0);
    let t = Instant::now();
    let handles: Vec<_> = (0..16)
        .map(|i| {
            let url = srv.url.clone();
            let body = body.clone();
            std::thread::spawn(move || {
                let a = post(&url, &format!("preset=paper&seed={i}"), &body);
                (a.status, detail(&a))
            })
        })
        .collect();
    let answers: Vec<(u16, String)> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    let after = peak_rss_kib(srv.pid()).unwrap();
    let statuses: Vec<u16> = answers.iter().map(|a| a.0).collect();
    eprintln!(
        "16 concurrent uploads of {} bytes (200000 episodes each): statuses {statuses:?} in {:.1} s; server VmHWM {base} kB → {after} kB",
        body.len(),
        t.elapsed().as_secs_f64()
    );
    assert!(
        answers
            .iter()
            .all(|(s, d)| *s == 422 && d.contains("loss.clip")),
        "{answers:?}"
    );
    assert!(after < 300 * 1024, "peak RSS {after} kB");
    assert_nothing_stored(&srv.url, &dir);
}

/// A bad admission or connection setting stops `riskcert serve` at start-up with exit code
/// 2 and a message naming it (a decoded-bytes limit above what the workers re-read with,
/// zero validations, a non-positive job cost, a timeout under 1 s, a shutdown wait over
/// 1 h, more than 1,024 job runners, a data directory that is a file, a database URL that
/// names no database, a read-only or an in-memory one).
#[test]
fn bad_admission_flags_stop_start_up() {
    let dir = temp_dir("flags");
    for (bad, names) in [
        (["--max-decoded-bytes", "100GiB"], "--max-decoded-bytes"),
        (["--max-line-bytes", "2GiB"], "--max-line-bytes"),
        (["--max-validations", "0"], "--max-validations"),
        (["--max-job-cost", "0"], "max-job-cost"),
        (["--max-job-memory", "lots"], "max-job-memory"),
        // Timeouts under a second would time every client out; shutdown waits over an hour
        // and thousands of idle job runners are typos.
        (
            ["--idle-timeout", "1ns"],
            "--idle-timeout must be at least 1s",
        ),
        (
            ["--upload-timeout", "1ms"],
            "--upload-timeout must be at least 1s",
        ),
        (["--drain", "100000h"], "--drain is too long"),
        (
            ["--shutdown-grace", "2h"],
            "--shutdown-grace is too long (2h)",
        ),
        (
            ["--workers", "100000"],
            "--workers 100000 is over the maximum 1024",
        ),
    ] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(dir.join("data"))
            .args(bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {err}");
        assert!(err.contains(names), "{bad:?}: {err}");
    }
    // A data directory that is a file is named as such (no advice to chmod it), and a
    // database URL naming a file that is no database is named, its password hidden.
    let file = dir.join("a-file");
    std::fs::write(&file, b"not a database").unwrap();
    let serve = |extra: &[&str], data: &std::path::Path| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data)
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2));
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let err = serve(&[], &file);
    assert!(
        err.contains("is not a directory") && !err.contains("chmod"),
        "{err}"
    );
    let url = format!("sqlite://{}", file.display());
    let err = serve(&["--database-url", &url], &dir.join("data"));
    assert!(
        err.contains(&format!("cannot open the database {url}")),
        "{err}"
    );
    // A read-only SQLite URL is refused before anything is opened or created: a server on
    // it would start and then fail every job it accepted.
    let missing = dir.join("none.db");
    for (query, setting) in [
        ("mode=ro", "mode=ro"),
        ("mode=r%6F", "mode=ro"),
        ("cache=shared&immutable=1", "immutable"),
    ] {
        let url = format!("sqlite://{}?{query}", missing.display());
        let err = serve(&["--database-url", &url], &dir.join("data"));
        assert!(
            err.contains(&format!("asks for a read-only database (`{setting}`)")),
            "{err}"
        );
        assert!(!missing.exists(), "{query}: the database file was created");
    }
    // An in-memory database would forget every accepted job when the process exits (and no
    // `riskcert worker` could share it); every spelling is refused, none panics (sqlx's own
    // URL of `sqlite::memory:` is unparseable), and so is a path with a `:` in its host part.
    for url in [
        "sqlite::memory:",
        "sqlite://:memory:",
        "sqlite://?mode=memory",
        "sqlite://a.db?mode=memor%79&cache=shared",
        "SQLITE::memory:",
        "Sqlite://:memory:",
        "sqlite://%3Amemory%3A",
    ] {
        let err = serve(&["--database-url", url], &dir.join("data"));
        assert!(
            err.contains("an in-memory SQLite database") && !err.contains("panicked"),
            "{url}: {err}"
        );
    }
    // Nor a URL that names no plain file: an empty path (a temporary database for each
    // connection), a SQLite `file:` URI (its own `mode=memory`), another VFS (`memdb`).
    for (url, says) in [
        ("sqlite://", "names no file"),
        ("sqlite:", "names no file"),
        ("sqlite:file::memory:", "is a SQLite `file:` URI"),
        (
            "sqlite://file:x.db%3Fmode%3Dmemory",
            "is a SQLite `file:` URI",
        ),
        ("sqlite://m.db?vfs=memdb", "the SQLite VFS `memdb`"),
    ] {
        let err = serve(&["--database-url", url], &dir.join("data"));
        assert!(
            err.contains("cannot hold riskcert's store") && err.contains(says),
            "{url}: {err}"
        );
    }
    assert!(
        !std::path::Path::new("m.db").exists()
            && !std::path::Path::new("file:x.db?mode=memory").exists()
    );
    // A string with no scheme (a libpq one) is not a SQLite file of that name.
    let libpq = "host=127.0.0.1 password=Serve_PW_123 dbname=x";
    let err = serve(&["--database-url", libpq], &dir.join("data"));
    assert!(
        err.contains("has no scheme") && !err.contains("Serve_PW_123"),
        "{err}"
    );
    assert!(!std::path::Path::new(libpq).exists());
    // A PostgreSQL parameter the driver does not read (libpq's `sslpassword`) is refused
    // before any connection, naming the key, never the value: the driver would skip it
    // with a warning that logs the passphrase. A name that looks like none is not echoed.
    for (query, says) in [
        ("sslmode=disable&sslpassword=Key_PW_456", "`sslpassword`"),
        ("connect_timeout=5", "`connect_timeout`"),
        ("Key_PW_456", "(a name not shown"),
    ] {
        let url = format!("postgres://u:Url_PW_789@127.0.0.1:1/db?{query}");
        let err = serve(&["--database-url", &url], &dir.join("data"));
        assert!(
            err.contains("which riskcert's PostgreSQL driver does not read") && err.contains(says),
            "{query}: {err}"
        );
        assert!(
            !err.contains("Key_PW_456") && !err.contains("Url_PW_789"),
            "{query}: {err}"
        );
    }
    // A parameter given twice would be kept once, silently; the value of one the driver
    // does not read is hidden in the message (it may be a secret: `pwd`, `token`).
    let err = serve(
        &[
            "--database-url",
            "postgres://u@127.0.0.1:1/db?sslmode=disable&sslmode=require",
        ],
        &dir.join("data"),
    );
    assert!(err.contains("gives the parameter `sslmode` twice"), "{err}");
    let err = serve(
        &[
            "--database-url",
            "postgres://u@127.0.0.1:1/db?pwd=Pwd_PW_321",
        ],
        &dir.join("data"),
    );
    assert!(
        err.contains("`pwd`") && !err.contains("Pwd_PW_321"),
        "{err}"
    );
    let err = serve(
        &["--database-url", "sqlite://with:colon/r.db?mode=ro"],
        &dir.join("data"),
    );
    assert!(
        err.contains("asks for a read-only database (`mode=ro`)"),
        "{err}"
    );
}
