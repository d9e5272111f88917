//! Tests for ingest: the fixtures parse to the documented counts and statistics, every
//! container form of the same data decodes alike, and each rule violation is a typed error
//! whose message names the episode, step, field and line.

use riskcert::ingest::{self, IngestError, content_sha256};
use riskcert::rollout::{Compression, Format, RolloutSet};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use crate::support::ingest::{assert_mentions, err, gzip};
use crate::support::mcap_files::{header_record, record};
use crate::support::{ant_fixture, example_validation};

mod rules;

/// Three small episodes (obs_dim 3, act_dim 2) with exact decimals, seeds and extra keys.
fn small_episodes() -> Vec<Value> {
    vec![
        json!({"episode": 0, "seed": 7, "observations": [[0.1, 0.2, 0.3], [1.0, -2.5, 3e-3]],
               "actions": [[0.5, -0.5], [1, 2]], "rewards": [0.1, 1e-17],
               "terminated": true, "truncated": false,
               "final_observation": [9.0, 9.0, 9.0], "info": {"x": [1, {"y": null}]}}),
        json!({"episode": 1, "observations": [[4, 5, 6]], "actions": [[0.25, 0.125]],
               "rewards": [-3.75], "terminated": false, "truncated": true}),
        json!({"episode": 2, "seed": -3, "observations": [[1, 1, 1], [2, 2, 2], [3, 3, 3]],
               "actions": [[0, 0], [0, 0], [1e-30, -1e30]], "rewards": [1, 2, 1234567.891],
               "terminated": false, "truncated": false}),
    ]
}

fn small_metadata() -> Value {
    json!({"env_id": "Toy-v0", "discount": 0.99, "return_range": [-10, 10]})
}

fn jsonl(metadata: Option<&Value>, episodes: &[Value]) -> Vec<u8> {
    let mut s = String::new();
    if let Some(m) = metadata {
        s += &serde_json::to_string(&json!({ "metadata": m })).unwrap();
        s.push('\n');
    }
    for e in episodes {
        s += &serde_json::to_string(e).unwrap();
        s.push('\n');
    }
    s.into_bytes()
}

/// JSONL lines (after an optional metadata line) from hand-written episode lines.
fn lines(episode_lines: &[&str]) -> Vec<u8> {
    let mut s = String::from("{\"metadata\": {\"env_id\": \"Toy-v0\"}}\n");
    for l in episode_lines {
        s += l;
        s.push('\n');
    }
    s.into_bytes()
}

/// A valid one-step episode line with the given fields replaced.
fn episode_line(obs: &str, act: &str, rew: &str) -> String {
    format!(
        r#"{{"observations": {obs}, "actions": {act}, "rewards": {rew}, "terminated": false, "truncated": true}}"#
    )
}

/// The Ant validation fixture parses to 100 episodes, 82,914 steps, obs_dim 27, act_dim 8,
/// 30 terminated / 70 truncated, with the raw-file SHA-256; its stride-5 (state,
/// return-to-go, γ = 0.99) pairs number 16,592 with the reference target mean (1e-9
/// relative) and population variance (1e-6 relative). The cast of the f64 targets to f32
/// before the statistics is needed to reproduce the reference exactly: with it the mean
/// agrees to the last printed digit (checked to 1e-12); without it the mean is off by
/// 4.3e-10 relative (inside 1e-9, but not the reference's computation).
#[test]
fn ant_fixture_counts_hash_and_targets() {
    let Some((validation, _test)) = ant_fixture() else {
        return;
    };
    let set = ingest::read_path(&validation).unwrap();
    assert_eq!(set.episodes(), 100);
    assert_eq!(set.steps(), 82_914);
    assert_eq!((set.obs_dim, set.act_dim), (27, 8));
    assert_eq!(set.observations.len(), 82_914 * 27);
    assert_eq!(set.actions.len(), 82_914 * 8);
    assert_eq!(set.terminated.iter().filter(|&&t| t).count(), 30);
    assert_eq!(set.truncated.iter().filter(|&&t| t).count(), 70);
    assert_eq!(
        set.source.sha256,
        "77354b43cae41273d583e7afe9e15282267a2ae7f14013082c8a257969693ced"
    );
    assert_eq!(set.source.format, Format::Jsonl);
    assert_eq!(set.source.compression, Compression::Gzip);
    assert_eq!(
        set.source.bytes,
        std::fs::metadata(&validation).unwrap().len()
    );

    let rtg = set.returns_to_go(0.99);
    let stride = |cast: bool| -> Vec<f64> {
        let mut out = Vec::new();
        for e in 0..set.episodes() {
            for i in set.episode_range(e).step_by(5) {
                out.push(if cast { rtg[i] as f32 as f64 } else { rtg[i] });
            }
        }
        out
    };
    let stats = |v: &[f64]| {
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        (mean, var)
    };
    let rel = |got: f64, want: f64| ((got - want) / want).abs();
    let (mean_ref, var_ref) = (307.8740110650727, 9801.994453667434);
    let targets = stride(true);
    assert_eq!(targets.len(), 16_592);
    let (mean, var) = stats(&targets);
    assert!(rel(mean, mean_ref) < 1e-9, "mean {mean} vs {mean_ref}");
    assert!(rel(var, var_ref) < 1e-6, "variance {var} vs {var_ref}");
    let (mean64, var64) = stats(&stride(false));
    assert!(
        rel(mean64, mean_ref) < 1e-9,
        "f64 mean {mean64} vs {mean_ref}"
    );
    assert!(
        rel(var64, var_ref) < 1e-6,
        "f64 variance {var64} vs {var_ref}"
    );
}

/// The shipped example (gzip JSONL: a metadata line, then one episode per line) parses,
/// with one episode per remaining line, the Ant dimensions and env_id "Ant-v4".
#[test]
fn shipped_example_parses_with_metadata() {
    let set = ingest::read_path(&example_validation()).unwrap();
    let raw = std::fs::read(example_validation()).unwrap();
    let mut plain = String::new();
    std::io::Read::read_to_string(&mut flate2::read::MultiGzDecoder::new(&raw[..]), &mut plain)
        .unwrap();
    let episode_lines = plain.lines().filter(|l| !l.trim().is_empty()).count() - 1;
    assert!(
        episode_lines >= 20,
        "the example ships at least 20 episodes"
    );
    assert_eq!(set.episodes(), episode_lines);
    assert_eq!((set.obs_dim, set.act_dim), (27, 8));
    assert_eq!(set.metadata["env_id"], "Ant-v4");
    assert_eq!(set.source.format, Format::Jsonl);
    assert_eq!(set.source.compression, Compression::Gzip);
    let want = format!("{:x}", Sha256::digest(&raw));
    assert_eq!(set.source.sha256, want);
    assert_eq!(set.source.bytes, raw.len() as u64);
}

/// The same data as a JSON document (compact and pretty-printed), JSONL, and gzip of each
/// decodes to equal `RolloutSet`s apart from `source`, with equal `content_sha256`; values
/// are the f32 (observations, actions) and exact f64 (rewards) of the decimals.
#[test]
fn every_container_gives_the_same_set() {
    let eps = small_episodes();
    let meta = small_metadata();
    let doc = json!({"metadata": meta, "episodes": eps});
    let forms: Vec<(Vec<u8>, Format, Compression)> = vec![
        (jsonl(Some(&meta), &eps), Format::Jsonl, Compression::None),
        (
            serde_json::to_vec(&doc).unwrap(),
            Format::Json,
            Compression::None,
        ),
        (
            serde_json::to_vec_pretty(&doc).unwrap(),
            Format::Json,
            Compression::None,
        ),
        (
            gzip(&jsonl(Some(&meta), &eps)),
            Format::Jsonl,
            Compression::Gzip,
        ),
        (
            gzip(&serde_json::to_vec(&doc).unwrap()),
            Format::Json,
            Compression::Gzip,
        ),
        (
            gzip(&serde_json::to_vec_pretty(&doc).unwrap()),
            Format::Json,
            Compression::Gzip,
        ),
    ];
    let mut sets: Vec<RolloutSet> = Vec::new();
    for (bytes, format, compression) in &forms {
        let set = ingest::read_bytes(bytes).unwrap_or_else(|e| panic!("{format:?}: {e}"));
        assert_eq!(set.source.format, *format);
        assert_eq!(set.source.compression, *compression);
        assert_eq!(set.source.bytes, bytes.len() as u64);
        assert_eq!(set.source.sha256, format!("{:x}", Sha256::digest(bytes)));
        sets.push(set);
    }
    let first = &sets[0];
    assert_eq!((first.obs_dim, first.act_dim), (3, 2));
    assert_eq!(first.episode_offsets, vec![0, 2, 3, 6]);
    assert_eq!(first.observations[5], 3e-3_f32);
    assert_eq!(first.actions[11], -1e30_f32);
    assert_eq!(
        first.rewards,
        vec![0.1, 1e-17, -3.75, 1.0, 2.0, 1234567.891]
    );
    assert_eq!(first.terminated, vec![true, false, false]);
    assert_eq!(first.truncated, vec![false, true, false]);
    assert_eq!(first.seeds, vec![Some(7), None, Some(-3)]);
    assert_eq!(Value::Object(first.metadata.clone()), meta);
    let digest = content_sha256(first);
    for set in &sets[1..] {
        let mut same = set.clone();
        same.source = first.source.clone();
        assert_eq!(&same, first);
        assert_eq!(content_sha256(set), digest);
    }
    // Blank lines and CRLF endings change nothing but the raw hash.
    let crlf = String::from_utf8(jsonl(Some(&meta), &eps))
        .unwrap()
        .replace('\n', "\r\n\n");
    let mut set = ingest::read_bytes(crlf.as_bytes()).unwrap();
    set.source = first.source.clone();
    assert_eq!(&set, first);
}

/// An upload checked without its step columns (`check_path`, as the service does before its
/// `202`) digests each episode as it streams, to the very digest the full read computes from
/// the columns, whatever the container (JSONL, JSON document, gzip, MCAP): so a duplicate is
/// found at the door and by the worker alike. Distinct episodes get distinct digests.
#[test]
fn checked_uploads_digest_episodes_as_the_full_read_does() {
    let dir = crate::support::tmp::TempDir::new("digests");
    let eps = small_episodes();
    let meta = small_metadata();
    let doc = json!({"metadata": meta, "episodes": eps});
    let forms: Vec<(&str, Vec<u8>)> = vec![
        ("jsonl", jsonl(Some(&meta), &eps)),
        ("json", serde_json::to_vec_pretty(&doc).unwrap()),
        ("jsonl.gz", gzip(&jsonl(Some(&meta), &eps))),
        ("mcap", crate::support::mcap_files::generated_upload(6, 5)),
    ];
    let mut by_form = Vec::new();
    for (name, bytes) in &forms {
        let path = dir.join(format!("upload.{name}"));
        std::fs::write(&path, bytes).unwrap();
        let checked = ingest::check_path(&path, &Default::default()).unwrap();
        let full = ingest::read_path(&path).unwrap();
        assert!(checked.observations.is_empty() && full.episode_digests.is_empty());
        assert_eq!(checked.episode_digests.len(), full.episodes(), "{name}");
        let from_columns: Vec<[u8; 32]> = (0..full.episodes())
            .map(|e| full.episode_digest(e).unwrap())
            .collect();
        assert_eq!(checked.episode_digests, from_columns, "{name}");
        let mut distinct = from_columns.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), from_columns.len(), "{name}");
        by_form.push(from_columns);
    }
    assert!(by_form[..3].iter().all(|d| *d == by_form[0]));
}

/// `content_sha256` follows its documented byte layout exactly, and changes when one value
/// changes.
#[test]
fn content_digest_layout() {
    let set = ingest::read_bytes(&jsonl(None, &small_episodes())).unwrap();
    let mut h = Sha256::new();
    h.update(ingest::CONTENT_DIGEST_TAG);
    assert_eq!(ingest::CONTENT_DIGEST_TAG.len(), 31);
    for n in [3u64, 2, 3, 6] {
        h.update(n.to_le_bytes());
    }
    for o in &set.episode_offsets {
        h.update((*o as u64).to_le_bytes());
    }
    for x in set.observations.iter().chain(&set.actions) {
        h.update(x.to_le_bytes());
    }
    for r in &set.rewards {
        h.update(r.to_le_bytes());
    }
    for f in set.terminated.iter().chain(&set.truncated) {
        h.update([u8::from(*f)]);
    }
    assert_eq!(content_sha256(&set), format!("{:x}", h.finalize()));
    let mut other = set.clone();
    other.rewards[5] = 1234567.8910001;
    assert_ne!(content_sha256(&other), content_sha256(&set));
}

/// Extra keys (`final_observation`, `info`, `episode`) are skipped, keys may come in any
/// order, `act_dim` may be 0, and a JSONL upload needs no metadata line.
#[test]
fn extra_keys_any_order_and_zero_action_dim() {
    let bytes = lines(&[
        r#"{"info": {"a": [1, [2, "x"]]}, "truncated": false, "rewards": [1.5, 2.5], "actions": [[], []], "terminated": true, "observations": [[1], [2]], "final_observation": [3]}"#,
    ]);
    let set = ingest::read_bytes(&bytes).unwrap();
    assert_eq!((set.obs_dim, set.act_dim, set.steps()), (1, 0, 2));
    assert!(set.actions.is_empty());
    let bare = ingest::read_bytes(episode_line("[[1, 2]]", "[[3]]", "[4]").as_bytes()).unwrap();
    assert_eq!(bare.source.format, Format::Jsonl);
    assert!(bare.metadata.is_empty());
}

/// A multi-member gzip stream (concatenated .gz files) decodes as one upload.
#[test]
fn multi_member_gzip() {
    let eps = small_episodes();
    let mut bytes = gzip(&jsonl(Some(&small_metadata()), &eps[..1]));
    bytes.extend(gzip(&jsonl(None, &eps[1..])));
    let set = ingest::read_bytes(&bytes).unwrap();
    assert_eq!(set.episodes(), 3);
    assert_eq!(set.source.bytes, bytes.len() as u64);
}

/// A gzip stream cut in half (generated, and the shipped example) is `GzipTruncated`,
/// and the message says the stream ends early.
#[test]
fn truncated_gzip() {
    let full = gzip(&jsonl(Some(&small_metadata()), &small_episodes()));
    let e = err(&full[..full.len() / 2]);
    assert!(matches!(e, IngestError::GzipTruncated { .. }), "{e:?}");
    assert_mentions(&e, &["gzip stream ends early"]);
    // Missing only the 8-byte trailer (CRC and size) is also truncation.
    let e = err(&full[..full.len() - 4]);
    assert!(matches!(e, IngestError::GzipTruncated { .. }), "{e:?}");

    let example = std::fs::read(example_validation()).unwrap();
    let e = err(&example[..example.len() / 2]);
    assert!(matches!(e, IngestError::GzipTruncated { .. }), "{e:?}");
}

/// Bytes after the gzip stream that are not another gzip member are `GzipTrailingData`
/// (short or long); a corrupted deflate body is `GzipCorrupt`.
#[test]
fn garbage_after_gzip() {
    for tail in [&b"x"[..], b"garbage!", b"\n", &[0u8; 512]] {
        let mut bytes = gzip(&jsonl(None, &small_episodes()));
        bytes.extend_from_slice(tail);
        let e = err(&bytes);
        assert!(
            matches!(e, IngestError::GzipTrailingData),
            "{tail:?}: {e:?}"
        );
        assert_mentions(&e, &["after the end of the gzip stream"]);
    }
    let mut bytes = gzip(&jsonl(None, &small_episodes()));
    let n = bytes.len();
    bytes[n - 3] ^= 0xff; // the stored size no longer matches
    let e = err(&bytes);
    assert!(matches!(e, IngestError::GzipCorrupt { .. }), "{e:?}");
}

/// An empty upload (0 bytes, whitespace, an empty gzip stream, metadata only, an empty
/// `episodes` array) is rejected.
#[test]
fn empty_upload() {
    assert!(matches!(err(b""), IngestError::Empty { .. }));
    assert!(matches!(err(b"  \n\n\t"), IngestError::Empty { .. }));
    assert!(matches!(err(&gzip(b"")), IngestError::Empty { .. }));
    assert!(matches!(
        err(b"{\"metadata\": {\"env_id\": \"x\"}}\n\n"),
        IngestError::NoEpisodes
    ));
    assert!(matches!(
        err(b"{\"metadata\": {}, \"episodes\": []}"),
        IngestError::NoEpisodes
    ));
    assert_mentions(&err(b""), &["empty"]);
}

/// A UTF-8 byte-order mark before the JSON (an editor's "UTF-8 with BOM"), plain or inside
/// gzip, is refused saying so, where serde_json alone says "expected value at line 1,
/// column 1".
#[test]
fn a_byte_order_mark_is_named() {
    let mut bom = vec![0xEF, 0xBB, 0xBF];
    bom.extend(jsonl(Some(&small_metadata()), &small_episodes()));
    for bytes in [bom.clone(), gzip(&bom)] {
        assert_mentions(&err(&bytes), &["byte-order mark", "without the BOM"]);
    }
}

/// MCAP magic is read as MCAP (here: a Header, then a file cut off after seven empty
/// records); MCAP inside gzip is `UnsupportedFormat` (see tests/suite/mcap for MCAP itself).
#[test]
fn mcap_magic_is_read_as_mcap_and_gzipped_mcap_is_unsupported() {
    let mut mcap = b"\x89MCAP0\r\n".to_vec();
    let (opcode, header) = header_record();
    record(&mut mcap, opcode, &header);
    mcap.extend_from_slice(&[0u8; 64]);
    let e = err(&mcap);
    assert!(
        matches!(e, IngestError::McapTruncated { size, .. } if size == mcap.len() as u64),
        "{e:?}"
    );
    let e = err(&gzip(&mcap));
    assert!(
        matches!(
            e,
            IngestError::UnsupportedFormat {
                format: "gzip-compressed MCAP",
                ..
            }
        ),
        "{e:?}"
    );
    assert_mentions(&e, &["MCAP"]);
}

/// `read_path` on a missing file is `Io` naming the path.
#[test]
fn read_path_names_the_path() {
    let p = std::path::Path::new("/nonexistent/riskcert/rollouts.jsonl");
    let e = ingest::read_path(p).unwrap_err();
    assert!(matches!(e, IngestError::Io { .. }), "{e:?}");
    assert_mentions(&e, &["/nonexistent/riskcert/rollouts.jsonl"]);
}

/// Throughput on the Ant fixture (decompressed MB per second); run with
/// `cargo test --test suite ingest::throughput -- --ignored --nocapture`.
#[test]
#[ignore = "timing, not a check"]
fn throughput() {
    let Some((validation, _)) = ant_fixture() else {
        return;
    };
    let raw = std::fs::read(&validation).unwrap();
    let mut plain = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::MultiGzDecoder::new(&raw[..]), &mut plain)
        .unwrap();
    let mb = plain.len() as f64 / 1e6;
    for (name, bytes) in [("gzip", &raw), ("plain", &plain)] {
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            let t = std::time::Instant::now();
            let set = ingest::read_bytes(bytes).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            assert_eq!(set.steps(), 82_914);
        }
        eprintln!(
            "{name}: {mb:.1} MB decompressed in {best:.3} s = {:.0} MB/s",
            mb / best
        );
    }
}
