//! The Python recorder (`clients/python/`): it embeds the current descriptor, its output
//! ingests, and its own unit tests pass.

use riskcert::ingest::mcap::proto;
use riskcert::ingest::{self, content_sha256};
use riskcert::rollout::{Compression, Format};
use serde_json::json;

use crate::support::tmp::TempDir;

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Runs `python3 ARGS…`; `None` (after printing why) where python3 cannot be started.
fn python3<I, S>(args: I) -> Option<std::process::Output>
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    match std::process::Command::new("python3").args(args).output() {
        Ok(out) => Some(out),
        Err(e) => {
            eprintln!("SKIP: python3 not runnable ({e})");
            None
        }
    }
}

/// The Python recorder embeds the FileDescriptorSet (it has no protoc); it must be this one.
#[test]
fn python_recorder_embeds_the_current_descriptor() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/clients/python/riskcert_recorder.py"
    );
    let text = std::fs::read_to_string(path).unwrap();
    let start = text.find("FILE_DESCRIPTOR_SET_HEX = (").expect("constant") + 27;
    let end = start + text[start..].find(')').unwrap();
    let embedded: String = text[start..end].split('"').skip(1).step_by(2).collect();
    let expected = hex(&proto::file_descriptor_set_bytes());
    if embedded != expected {
        let lines: Vec<String> = expected
            .as_bytes()
            .chunks(80)
            .map(|c| format!("    \"{}\"", std::str::from_utf8(c).unwrap()))
            .collect();
        panic!(
            "clients/python/riskcert_recorder.py is stale; set\nFILE_DESCRIPTOR_SET_HEX = (\n{}\n)",
            lines.join("\n")
        );
    }
}

/// The Python recorder's files (Gymnasium Pendulum-v1, json and protobuf, zstd) ingest to
/// the same episodes. Skips without python3, gymnasium or mcap (`pip install mcap gymnasium`).
#[test]
fn python_recorder_output_ingests() {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/clients/python/examples/record_pendulum.py"
    );
    let dir = TempDir::new("pyrec");
    let args: [&std::ffi::OsStr; 4] = [script.as_ref(), dir.as_ref(), "3".as_ref(), "20".as_ref()];
    let Some(out) = python3(args) else {
        return;
    };
    if out.status.code() == Some(77) {
        eprintln!("SKIP: {}", String::from_utf8_lossy(&out.stderr).trim());
        return;
    }
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = ingest::read_path(&dir.join("pendulum-json.mcap")).unwrap();
    let pb = ingest::read_path(&dir.join("pendulum-protobuf.mcap")).unwrap();
    for set in [&json, &pb] {
        assert_eq!(set.source.format, Format::Mcap);
        assert_eq!(set.source.compression, Compression::Zstd);
        assert_eq!(
            (set.episodes(), set.steps(), set.obs_dim, set.act_dim),
            (3, 60, 3, 1)
        );
        assert_eq!(set.truncated, vec![true; 3]);
        assert_eq!(set.terminated, vec![false; 3]);
        assert_eq!(set.seeds, vec![Some(100), Some(101), Some(102)]);
        assert_eq!(set.metadata["env_id"], json!("Pendulum-v1"));
        assert_eq!(set.metadata["max_episode_steps"], json!(20));
        assert_eq!(set.metadata["discount"], json!(0.99));
        assert_eq!(set.metadata["policy_id"], json!("sine-policy"));
    }
    assert_eq!(content_sha256(&json), content_sha256(&pb));
}

/// The Python recorder's own unit tests pass (`python3 -m unittest discover -s
/// clients/python/tests`; among them a Gymnasium step that is terminated and truncated at
/// once, recorded as terminated only). Skips without python3; without gymnasium or mcap the
/// Python suite skips itself and reports OK.
#[test]
fn python_recorder_unit_tests_pass() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/clients/python/tests");
    let Some(out) = python3(["-m", "unittest", "discover", "-s", dir]) else {
        return;
    };
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    if stderr.contains("skipped") {
        eprintln!("SKIP (python side): {}", stderr.trim());
    }
}
