//! Tests for `riskcert bench`: what each benchmark measures and says, the flags it refuses,
//! the memory estimate against the measured peak, and `bench scaling`'s scratch files.

use std::path::Path;

use crate::support::bin::{riskcert, text};
use crate::support::tmp::TempDir;
use crate::support::{example_test, example_validation};

/// The memory estimate that `certify` checks against the machine and the service against
/// `--max-job-memory` is an upper estimate of the measured peak, and not a loose one: on
/// one and two threads, for a network whose parameters dominate the memory (1024 × 1024,
/// about a million Gaussian parameters), `bench scaling`'s peak RSS of the whole run is
/// at most the estimate and at least half of it.
#[test]
fn the_memory_estimate_bounds_the_measured_peak() {
    for threads in ["1", "2"] {
        let o = riskcert(&[
            "bench",
            "scaling",
            "--file",
            example_validation().to_str().unwrap(),
            "--episodes",
            "56",
            "--threads",
            threads,
            "--set",
            "stride=20",
            "--set",
            "train.epochs=2",
            "--set",
            "train.prior_epochs=2",
            "--set",
            "model.hidden=1024,1024",
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let out = text(&o);
        let header: Vec<&str> = out
            .lines()
            .find(|l| l.trim_start().starts_with("episodes"))
            .unwrap()
            .split_whitespace()
            .collect();
        let row: Vec<f64> = out
            .lines()
            .find(|l| l.trim_start().starts_with("56 "))
            .unwrap()
            .split_whitespace()
            .map(|v| v.parse().unwrap_or(f64::NAN))
            .collect();
        let col = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
        let (rss, est) = (col("rss_MiB"), col("est_MiB"));
        eprintln!("{threads} thread(s): peak {rss} MiB, estimate {est} MiB");
        assert!(rss <= est && est <= 2.0 * rss, "{threads} thread(s): {out}");
    }
}

/// `bench certify` labels each row with the preset, method, portions and seed it ran, so a
/// `--set` of one of those is refused (it would make every label false); zero repeats or
/// seeds are refused rather than run once; bad benchmark inputs exit 2 like certify's.
#[test]
fn bench_refuses_settings_that_would_mislabel_its_rows() {
    let example = example_validation();
    let file = example.to_str().unwrap();
    for set in ["method=nr-ni", "preset=paper", "portions=0.5,1", "seed=3"] {
        let o = riskcert(&["bench", "certify", "--file", file, "--set", set]);
        assert_eq!(o.status.code(), Some(2), "{set}: {}", text(&o));
        let key = set.split('=').next().unwrap();
        assert!(
            text(&o).contains(&format!("`{key}`")),
            "{set}: {}",
            text(&o)
        );
        assert!(
            !text(&o).contains("R-I T=6"),
            "{set}: ran rows: {}",
            text(&o)
        );
    }
    for args in [["ingest", "--repeat"], ["certify", "--seeds"]] {
        let o = riskcert(&["bench", args[0], "--file", file, args[1], "0"]);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
    }
    let o = riskcert(&["bench", "ingest", "--file", "/nonexistent/rollouts.jsonl"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
}

/// `bench ingest` says what its rate is of: decompressed JSON for gzip, the stored bytes
/// for MCAP, and no gzip thread for either MCAP or plain JSON.
#[test]
fn bench_ingest_names_what_it_measured() {
    let mcap = example_validation().with_file_name("cartpole-linear-validation.mcap");
    for (file, says, not) in [
        (example_validation(), "MB/s of decompressed JSON", "MCAP"),
        (mcap, "MB/s of MCAP as stored", "gzip"),
    ] {
        let o = riskcert(&[
            "bench",
            "ingest",
            "--file",
            file.to_str().unwrap(),
            "--repeat",
            "1",
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let t = text(&o);
        assert!(
            t.contains(says) && !t.contains(not),
            "{}: {t}",
            file.display()
        );
    }
}

/// `bench scaling` repeats JSONL rollouts whatever their form: the shipped example (gzip,
/// with a metadata line, the default input of a checkout without the fixture) and the same
/// file uncompressed both run past their 56 episodes, and the table's row says so; an MCAP
/// file is refused saying what the benchmark reads.
#[test]
fn bench_scaling_repeats_the_shipped_example() {
    let dir = TempDir::new("scaling");
    let example = example_validation();
    let plain = dir.join("plain.jsonl");
    let bytes = std::fs::read(&example).unwrap();
    let mut jsonl = String::new();
    std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(&bytes[..]), &mut jsonl)
        .unwrap();
    std::fs::write(&plain, jsonl).unwrap();
    let test = example_test();
    for file in [example.as_path(), plain.as_path()] {
        let o = riskcert(&[
            "bench",
            "scaling",
            "--file",
            file.to_str().unwrap(),
            "--test",
            test.to_str().unwrap(),
            "--episodes",
            "60",
            "--set",
            "train.epochs=1",
        ]);
        assert_eq!(o.status.code(), Some(0), "{}: {}", file.display(), text(&o));
        assert!(
            text(&o).lines().any(|l| l.trim_start().starts_with("60 ")),
            "{}",
            text(&o)
        );
    }
    let mcap =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/cartpole-linear-validation.mcap");
    let o = riskcert(&[
        "bench",
        "scaling",
        "--file",
        mcap.to_str().unwrap(),
        "--episodes",
        "60",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("JSONL"), "{}", text(&o));
    // A `--test` that does not exist is an error, not "no test set"; an episode count of 0
    // or over 10,000 (which would write gigabytes before the fit) is refused at once.
    let file = example.to_str().unwrap();
    for (kind, extra, says) in [
        (
            "scaling",
            ["--test", "/nonexistent/test.jsonl.gz"],
            "no such file",
        ),
        (
            "certify",
            ["--test", "/nonexistent/test.jsonl.gz"],
            "no such file",
        ),
        ("scaling", ["--episodes", "0"], "--episodes"),
        ("scaling", ["--episodes", "100000"], "--episodes"),
    ] {
        let mut args = vec!["bench", kind, "--file", file];
        args.extend(extra);
        let o = riskcert(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        assert!(text(&o).contains(says), "{args:?}: {}", text(&o));
        assert!(
            !text(&o).contains("episodes    steps"),
            "{args:?} began: {}",
            text(&o)
        );
    }
}

/// `bench scaling` writes its repeated files into a new private directory of its own under
/// `TMPDIR` (never one at a name it could predict, which another user might have made) and
/// removes it on success, on every error and on Ctrl-C or SIGTERM (exit 130, 143). Its
/// copies differ even where a 10⁻³ shift would vanish in f32 (a first observation of 10⁵)
/// and where episodes declare seeds; a line that is not an episode object, a bad `--set` and
/// a flag the benchmark does not read are refused before anything is written.
#[test]
fn bench_scaling_keeps_its_scratch_files_private_and_removes_them() {
    let dir = TempDir::new("scaling-scratch");
    let tmp = dir.join("tmp");
    std::fs::create_dir(&tmp).unwrap();
    let leftovers = || std::fs::read_dir(&tmp).unwrap().count();
    let bench = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .arg("bench")
            .args(args)
            .env("TMPDIR", &tmp)
            .output()
            .unwrap()
    };
    // Eight of the example's episodes, seeded, with a first observation of 10⁵ + i.
    let bytes = std::fs::read(example_validation()).unwrap();
    let mut jsonl = String::new();
    std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(&bytes[..]), &mut jsonl)
        .unwrap();
    let mut lines = jsonl.lines();
    let mut out = format!("{}\n", lines.next().unwrap());
    for (i, line) in lines.take(8).enumerate() {
        let mut ep: serde_json::Value = serde_json::from_str(line).unwrap();
        ep["seed"] = (1000 + i).into();
        ep["observations"][0][0] = (1e5 + i as f64).into();
        out += &format!("{ep}\n");
    }
    let seeded = dir.join("seeded.jsonl");
    std::fs::write(&seeded, out).unwrap();
    let file = seeded.to_str().unwrap();
    let o = bench(&[
        "scaling",
        "--file",
        file,
        "--episodes",
        "24",
        "--set",
        "train.epochs=1",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).lines().any(|l| l.trim_start().starts_with("24 ")));
    assert_eq!(leftovers(), 0, "after a run");
    // The shipped example's test file is found beside it (`NAME-test.jsonl.gz`).
    let example = example_validation();
    let o = bench(&[
        "scaling",
        "--file",
        example.to_str().unwrap(),
        "--episodes",
        "56",
        "--set",
        "train.epochs=1",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(
        text(&o).contains("test ") && text(&o).contains("ant-redq-100k-test.jsonl.gz"),
        "{}",
        text(&o)
    );

    let array = dir.join("array.jsonl");
    std::fs::write(&array, "[1, 2]\n").unwrap();
    for (args, says) in [
        (
            vec![
                "scaling",
                "--file",
                array.to_str().unwrap(),
                "--episodes",
                "5",
            ],
            "JSONL",
        ),
        (
            vec![
                "scaling",
                "--file",
                file,
                "--episodes",
                "5000",
                "--set",
                "bogus=1",
            ],
            "`bogus`",
        ),
        // Checked as certify checks an upload, on the source, before writing 5,000 copies.
        (
            vec![
                "scaling",
                "--file",
                file,
                "--episodes",
                "5000",
                "--set",
                "time_limit=10",
            ],
            "time limit",
        ),
        (
            vec!["ingest", "--file", file, "--episodes", "5"],
            "does not read --episodes",
        ),
        (
            vec!["certify", "--file", file, "--repeat", "2"],
            "does not read --repeat",
        ),
        (
            vec!["ingest", "--file", file, "--repeat", "1000000"],
            "--repeat",
        ),
    ] {
        let o = bench(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        assert!(text(&o).contains(says), "{args:?}: {}", text(&o));
        assert!(!text(&o).contains("panicked"), "{args:?}: {}", text(&o));
        assert_eq!(leftovers(), 0, "{args:?}");
    }

    for (signal, code) in [("-TERM", 143), ("-INT", 130), ("-HUP", 129), ("-QUIT", 131)] {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_riskcert"))
            .args(["bench", "scaling", "--file", file, "--episodes", "10000"])
            .env("TMPDIR", &tmp)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let t = std::time::Instant::now();
        while leftovers() == 0 {
            assert!(t.elapsed().as_secs() < 60, "no scratch directory appeared");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let scratch = std::fs::read_dir(&tmp).unwrap().next().unwrap().unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = scratch.metadata().unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o700, "{}", scratch.path().display());
        }
        // Let it begin writing, then stop it.
        std::thread::sleep(std::time::Duration::from_millis(300));
        let killed = std::process::Command::new("kill")
            .args([signal, &child.id().to_string()])
            .status()
            .unwrap();
        assert!(killed.success());
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(code), "{signal}: {status:?}");
        assert_eq!(leftovers(), 0, "after {signal}");
    }
}
