//! Records where MCAP puts them: the Header first and once, and inside a chunk only Schema,
//! Channel and Message records. A file that breaks this is refused, naming the record,
//! instead of read with records skipped: the records of a Chunk nested in a chunk are never
//! decompressed, so its steps would vanish from a certificate that still issues.

use mcap::records::op;
use riskcert::ingest::mcap::proto;
use riskcert::ingest::{self, IngestError};

use crate::support::ingest::{assert_mentions, err, ok};
use crate::support::mcap_files::*;

/// Six steps of one episode.
fn six_steps() -> Vec<proto::Step> {
    (0..6).map(|t| step(0, t, &[t as f32])).collect()
}

/// Schema and channel for the step messages.
fn prelude() -> Vec<(u8, Vec<u8>)> {
    vec![
        proto_schema(1, proto::STEP_NAME),
        proto_channel(1, riskcert::ingest::mcap::STEP_TOPIC),
    ]
}

/// A file of Header, then one uncompressed chunk holding the prelude, `inside` and the six
/// steps' messages.
fn chunk_with(inside: (u8, Vec<u8>)) -> Vec<u8> {
    let mut recs = prelude();
    recs.push(inside);
    recs.extend(step_messages(&six_steps()));
    bare_file(&[header_record(), plain_chunk(&recs)])
}

#[test]
fn a_chunk_inside_a_chunk_is_refused_not_skipped() {
    let steps = six_steps();
    // The steps in one chunk read as six steps: the file below differs only by nesting.
    let mut flat = prelude();
    flat.extend(step_messages(&steps));
    let whole = bare_file(&[header_record(), plain_chunk(&flat)]);
    assert_eq!(ok(&whole).steps(), 6);

    let mut outer = prelude();
    outer.extend(step_messages(&steps[..3]));
    outer.push(plain_chunk(&step_messages(&steps[3..])));
    let nested = bare_file(&[header_record(), plain_chunk(&outer)]);
    let (chunk_at, _) = first(&nested, op::CHUNK);
    let e = err(&nested);
    assert!(matches!(e, IngestError::McapInvalid { .. }), "{e:?}");
    assert_mentions(
        &e,
        &[
            "a Chunk record inside the chunk",
            "only Schema, Channel and Message records",
            &format!("Chunk record at byte {chunk_at}"),
        ],
    );
    // With every step in the nested chunk, the same error, not "no messages on the topic".
    let mut outer = prelude();
    outer.push(plain_chunk(&step_messages(&steps)));
    let e = err(&bare_file(&[header_record(), plain_chunk(&outer)]));
    assert_mentions(&e, &["a Chunk record inside the chunk"]);
}

#[test]
fn only_schema_channel_and_message_records_live_in_chunks() {
    let mut metadata = Vec::new();
    mstr(&mut metadata, "rollout");
    metadata.extend_from_slice(&0u32.to_le_bytes());
    for (record, kind) in [
        ((op::METADATA, metadata), "a Metadata"),
        (header_record(), "a Header"),
        ((op::DATA_END, 0u32.to_le_bytes().to_vec()), "a Data End"),
        ((op::FOOTER, vec![0u8; 20]), "a Footer"),
        ((op::ATTACHMENT, vec![0u8; 40]), "an Attachment"),
        ((op::STATISTICS, vec![0u8; 46]), "a Statistics"),
    ] {
        let e = err(&chunk_with(record));
        assert!(
            matches!(e, IngestError::McapInvalid { .. }),
            "{kind}: {e:?}"
        );
        assert_mentions(
            &e,
            &[
                &format!("{kind} record inside the chunk"),
                "write it outside the chunks",
                "Chunk record at byte",
            ],
        );
    }
    // Unknown and private opcodes are skipped, inside chunks as outside: all six steps.
    for opcode in [0x42, 0x80, 0xff] {
        assert_eq!(ok(&chunk_with((opcode, vec![1, 2, 3]))).steps(), 6);
    }
}

#[test]
fn the_header_comes_first_and_once() {
    let mut recs = prelude();
    recs.extend(step_messages(&six_steps()));
    assert_eq!(ok(&raw_file(&recs)).steps(), 6);

    // No Header: the first record is the schema, or a chunk holding it.
    let e = err(&bare_file(&recs));
    assert_mentions(
        &e,
        &[
            "first record is not a Header record but a Schema record",
            "Schema record at byte 8",
        ],
    );
    let e = err(&bare_file(&[plain_chunk(&recs)]));
    assert_mentions(
        &e,
        &["not a Header record but a Chunk holding a Schema record"],
    );
    // Two Headers.
    let mut twice = vec![header_record()];
    twice.extend(recs.iter().cloned());
    let e = err(&raw_file(&twice));
    let second = top_records(&raw_file(&twice))[1].1;
    assert_mentions(
        &e,
        &[
            "a second Header record",
            &format!("Header record at byte {second}"),
        ],
    );
}

/// A file cut inside the opening magic is a truncated MCAP file, not invalid JSON.
#[test]
fn a_file_cut_inside_the_magic_is_a_truncated_mcap_file() {
    for n in 1..mcap::MAGIC.len() {
        let e = err(&mcap::MAGIC[..n]);
        assert!(
            matches!(e, IngestError::McapTruncated { size, .. } if size == n as u64),
            "{n} bytes: {e:?}"
        );
        assert_mentions(&e, &["inside the opening MCAP magic"]);
    }
    // A first byte of the magic followed by something else is not MCAP: the JSON reader
    // answers, as for any other binary.
    let e = err(b"\x89PNG\r\n");
    assert!(!matches!(e, IngestError::McapTruncated { .. }), "{e:?}");
}

/// Corrupt lz4 data is reported as such (the decoder gives an I/O error).
#[test]
fn corrupt_lz4_data_is_named() {
    let mut data = vec![0x04, 0x22, 0x4d, 0x18];
    data.extend_from_slice(&[0xff; 100]);
    let mut recs = vec![header_record()];
    recs.push(raw_chunk("lz4", 1000, &data));
    let file = bare_file(&recs);
    let e = ingest::read_bytes(&file).unwrap_err();
    assert!(matches!(e, IngestError::McapInvalid { .. }), "{e:?}");
    assert_mentions(
        &e,
        &["the lz4 data does not decompress", "Chunk record at byte"],
    );
}

/// `bytes` with the data-section and summary CRCs set to 0 ("not computed", as the recorder
/// and the `mcap` Python writer leave the first by default), so that edits reach the reader.
fn without_section_crcs(mut bytes: Vec<u8>) -> Vec<u8> {
    let (data_end, _) = first(&bytes, op::DATA_END);
    bytes[data_end + 9..data_end + 13].fill(0);
    let (footer, _) = first(&bytes, op::FOOTER);
    bytes[footer + 9 + 16..footer + 9 + 20].fill(0);
    bytes
}

/// A file whose summary says what its data section holds is refused where what was read
/// disagrees, naming the offset or the counts (ingest probe: one flipped bit turned a
/// Chunk's opcode into a Message Index's, the reader skipped the chunk with its steps, and a
/// certificate was issued on 144 of 160 episodes). Without the section CRCs the summary is
/// the only guard: a Chunk Index naming an offset where no chunk was read, a Statistics
/// record counting other messages or chunks.
#[test]
fn a_summary_that_disagrees_with_the_data_section_is_refused() {
    let mut cfg = Cfg::new(Enc::Protobuf, None);
    cfg.chunk_size = Some(256);
    let eps = small();
    let good = without_section_crcs(write(&cfg, &eps));
    assert_eq!(ok(&good).steps(), steps_of(&eps).len());
    let chunks: Vec<usize> = top_records(&good)
        .into_iter()
        .filter(|r| r.0 == op::CHUNK)
        .map(|r| r.1)
        .collect();
    assert!(chunks.len() >= 2, "{} chunks", chunks.len());
    let last = *chunks.last().unwrap();
    let (stats, _) = first(&good, op::STATISTICS);
    // The Statistics record comes first in the summary: made a private record (which
    // readers skip), it leaves the Chunk Indexes to catch the lost chunk.
    let mut indexes_only = good.clone();
    indexes_only[stats] = 0x80;
    assert_eq!(ok(&indexes_only).steps(), steps_of(&eps).len());
    // A Message Index (0x06 → 0x07: one bit), or an opcode no reader knows.
    for opcode in [op::MESSAGE_INDEX, 0x86, 0x16] {
        let mut bad = indexes_only.clone();
        bad[last] = opcode;
        assert_mentions(
            &err(&bad),
            &[
                &format!("Chunk Index names a chunk at byte {last}"),
                "no Chunk record starts there",
            ],
        );
        let mut bad = good.clone();
        bad[last] = opcode;
        assert_mentions(
            &err(&bad),
            &[
                &format!("messages in {} chunks: records were lost", chunks.len() - 1),
                "the file is corrupt",
            ],
        );
    }
    let count = stats + 9;
    let messages = u64::from_le_bytes(good[count..count + 8].try_into().unwrap());
    let mut bad = good.clone();
    bad[count..count + 8].copy_from_slice(&(messages + 1).to_le_bytes());
    assert_mentions(
        &err(&bad),
        &[
            &format!(
                "counts {} messages in {} chunks",
                messages + 1,
                chunks.len()
            ),
            &format!("holds {messages} messages in {} chunks", chunks.len()),
        ],
    );
    let mut bad = good.clone();
    let chunk_count = stats + 9 + 22;
    bad[chunk_count..chunk_count + 4].copy_from_slice(&(chunks.len() as u32 - 1).to_le_bytes());
    assert_mentions(
        &err(&bad),
        &["Statistics record counts", "records were lost or damaged"],
    );
}
