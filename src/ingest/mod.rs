//! Upload bytes → validated `RolloutSet` (JSON, JSONL, gzip, MCAP), hashing while reading.
//!
//! The container is detected from content, never from a file name: gzip by its magic
//! `1f 8b` (multi-member streams allowed), MCAP by `\x89MCAP0\r\n` (read by [`mcap`]), and,
//! after decompression, a first object with an `episodes` key is a JSON document
//! `{"metadata": {…}, "episodes": […]}`; anything else is JSONL, one episode object per line
//! with an optional first line `{"metadata": {…}}`. Blank lines are skipped.
//!
//! Numbers stream straight into the column buffers (see `json`); every rule of the
//! design's "Formats" section is checked as values arrive, and a violation is an
//! [`IngestError`] naming the episode, step, field and line.
//!
//! JSONL is read line by line; a JSON document is one value, so it is held in memory
//! (decompressed) while it is parsed. What reading may produce is bounded by
//! [`IngestLimits`]: decoded bytes (a counting reader under the parser), the longest line
//! or document, episodes and steps; [`check_path`] validates without keeping the step
//! columns, for admission checks that must not hold a whole upload in memory. A gzip stream
//! is inflated on a second thread, a bounded queue ahead of the parser (`ahead`).

mod ahead;
mod columns;
mod digest;
mod error;
mod json;
mod limits;
pub mod mcap;
mod whole;

use std::fs::File;
use std::io::{self, BufRead, BufReader, Read};
use std::path::Path;

use serde::de::DeserializeSeed;

pub(crate) use digest::hex;
pub use digest::{CONTENT_DIGEST_TAG, content_sha256, file_sha256};
pub use error::{IngestError, Location};
pub use limits::{
    DEFAULT_MAX_DECODED_BYTES, DEFAULT_MAX_EPISODES, DEFAULT_MAX_LINE_BYTES, DEFAULT_MAX_STEPS,
    IngestLimits, Limit,
};

use crate::rollout::{Compression, Format, RolloutSet, Source};
use columns::{Builder, Cursor};
use digest::HashingReader;
use json::{EpisodeSeed, First, FirstSeed};
use limits::Counted;

/// Capacity of the read buffers (raw and decompressed).
const BUF_CAPACITY: usize = 256 * 1024;
/// MCAP file magic.
const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// zstd frame magic.
const ZSTD_MAGIC: &[u8; 4] = &[0x28, 0xb5, 0x2f, 0xfd];
/// gzip member magic.
const GZIP_MAGIC: &[u8; 2] = &[0x1f, 0x8b];

/// Whether `head` (a file's or a body's first bytes) starts a gzip member.
pub fn is_gzip(head: &[u8]) -> bool {
    head.starts_with(GZIP_MAGIC)
}

/// Reads and validates an upload from `reader`, streaming, under the default
/// [`IngestLimits`].
///
/// Every raw byte (as uploaded, before decompression) goes through a SHA-256 that becomes
/// [`Source::sha256`]; on success the whole input has been read, including anything after
/// the gzip stream (which must be another gzip member) and after the JSON document (which
/// must be whitespace).
pub fn read_reader<R: Read + Send>(reader: R) -> Result<RolloutSet, IngestError> {
    read_reader_with(reader, &IngestLimits::default())
}

/// [`read_reader`] under `limits`.
pub fn read_reader_with<R: Read + Send>(
    reader: R,
    limits: &IngestLimits,
) -> Result<RolloutSet, IngestError> {
    read_any(reader, Builder::with(*limits, true))
}

/// Reads `reader` into the empty builder `b` (limits and column mode).
fn read_any<R: Read + Send>(reader: R, b: Builder) -> Result<RolloutSet, IngestError> {
    let limits = b.limits;
    let mut hashing = HashingReader::new(reader);
    let mut head = [0u8; 8];
    let (n, failed) = ahead::fill(&mut hashing, &mut head);
    if let Some(source) = failed {
        return Err(IngestError::Read { source });
    }
    let head = &head[..n];
    if n == 0 {
        return Err(IngestError::Empty { detail: "0 bytes" });
    }
    // A file shorter than the magic but a prefix of it is a truncated MCAP file, not JSON.
    if head.starts_with(MCAP_MAGIC) || (n < MCAP_MAGIC.len() && MCAP_MAGIC.starts_with(head)) {
        return mcap::read_hashed(head, hashing, &limits.mcap(), b);
    }
    check_magic(head)?;
    let compression = if is_gzip(head) {
        Compression::Gzip
    } else {
        Compression::None
    };
    let max = limits.max_decoded_bytes;
    let (builder, format) = match compression {
        Compression::Gzip => {
            // Inflating (and hashing the raw bytes) runs on a second thread while this one
            // parses: the two cost about the same, so the read takes about half as long.
            let raw = BufReader::with_capacity(BUF_CAPACITY, head.chain(&mut hashing));
            let decoded = Counted::new(GzipMembers::new(raw), max);
            ahead::read_ahead(decoded, |r| {
                parse_content(BufReader::with_capacity(BUF_CAPACITY, r), compression, b)
            })?
        }
        _ => {
            let plain = Counted::new(head.chain(&mut hashing), max);
            parse_content(
                BufReader::with_capacity(BUF_CAPACITY, plain),
                compression,
                b,
            )?
        }
    };
    // Parsing reads to the end; this only makes sure the digest covers every byte.
    io::copy(&mut hashing, &mut io::sink()).map_err(|source| IngestError::Read { source })?;
    let (sha256, bytes) = hashing.finish();
    Ok(finish(
        builder,
        Source {
            sha256,
            format,
            compression,
            bytes,
        },
    ))
}

/// Reads and validates an upload held in memory (see [`read_reader`]).
pub fn read_bytes(bytes: &[u8]) -> Result<RolloutSet, IngestError> {
    read_reader(bytes)
}

/// [`read_bytes`] under `limits`.
pub fn read_bytes_with(bytes: &[u8], limits: &IngestLimits) -> Result<RolloutSet, IngestError> {
    read_reader_with(bytes, limits)
}

/// Reads and validates the upload stored at `path` (see [`read_reader`]); an I/O error is
/// [`IngestError::Io`] naming the path.
pub fn read_path(path: &Path) -> Result<RolloutSet, IngestError> {
    read_path_with(path, &IngestLimits::default())
}

/// [`read_path`] under `limits`.
pub fn read_path_with(path: &Path, limits: &IngestLimits) -> Result<RolloutSet, IngestError> {
    path_into(path, Builder::with(*limits, true))
}

/// Validates the upload at `path` exactly as [`read_path_with`] does (same checks, same
/// errors, same digest) but keeps no observation or action values: the result has
/// `obs_dim`, `act_dim`, rewards, episode offsets, flags, seeds and metadata, and empty
/// `observations`/`actions`. Its memory is one line (or document) plus 8 bytes per step
/// and about 26 per episode, whatever the observation dimension.
pub fn check_path(path: &Path, limits: &IngestLimits) -> Result<RolloutSet, IngestError> {
    path_into(path, Builder::with(*limits, false))
}

/// A stored upload at `path`, read by `read` ([`read_path`] or [`check_path`]) and held to
/// the SHA-256 `sha256` it is stored under: [`IngestError::Changed`] when its bytes hash to
/// anything else, also when they no longer parse (the file is hashed then, so that a cut or
/// a damaged gzip reads as a change, not as the sender's error); else `read`'s own result.
pub fn stored(
    path: &Path,
    sha256: &str,
    read: impl FnOnce(&Path) -> Result<RolloutSet, IngestError>,
) -> Result<RolloutSet, IngestError> {
    match read(path) {
        Ok(set) if set.source.sha256 == sha256 => Ok(set),
        Ok(set) => Err(IngestError::Changed {
            now: set.source.sha256,
        }),
        Err(e) => Err(match file_sha256(path) {
            Ok(now) if now != sha256 => IngestError::Changed { now },
            _ => e,
        }),
    }
}

fn path_into(path: &Path, b: Builder) -> Result<RolloutSet, IngestError> {
    let io_err = |source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io_err)?;
    read_any(file, b).map_err(|e| match e {
        IngestError::Read { source } => io_err(source),
        other => other,
    })
}

/// Rejects containers this build cannot read, and JSON text that starts with a UTF-8
/// byte-order mark (which JSON forbids: RFC 8259 §8.1; serde_json would say only "expected
/// value at line 1, column 1").
fn check_magic(head: &[u8]) -> Result<(), IngestError> {
    if head.starts_with(&[0xEF, 0xBB, 0xBF]) {
        return Err(IngestError::UnsupportedFormat {
            format: "UTF-8 text with a byte-order mark (EF BB BF)",
            hint: "save the file as UTF-8 without the BOM (JSON text must not start with one)",
        });
    }
    if head.starts_with(MCAP_MAGIC) {
        // Only reached inside gzip: plain MCAP is read before this check.
        return Err(IngestError::UnsupportedFormat {
            format: "gzip-compressed MCAP",
            hint: "upload the .mcap file itself (MCAP compresses its chunks with zstd or lz4)",
        });
    }
    if head.starts_with(ZSTD_MAGIC) {
        return Err(IngestError::UnsupportedFormat {
            format: "zstd-compressed",
            hint: "compress with gzip or upload plain JSON/JSONL",
        });
    }
    Ok(())
}

/// Maps a read error of the (possibly decompressed) stream.
fn stream_error(source: io::Error, compression: Compression) -> IngestError {
    if let Some(e) = limits::limit_error(&source) {
        return e;
    }
    match (compression, source.kind()) {
        (Compression::Gzip, io::ErrorKind::UnexpectedEof) => IngestError::GzipTruncated { source },
        (Compression::Gzip, io::ErrorKind::InvalidData)
            if source
                .get_ref()
                .is_some_and(|e| e.is::<TrailingAfterGzip>()) =>
        {
            IngestError::GzipTrailingData
        }
        (Compression::Gzip, io::ErrorKind::InvalidInput | io::ErrorKind::InvalidData) => {
            IngestError::GzipCorrupt { source }
        }
        _ => IngestError::Read { source },
    }
}

/// Marker error: bytes after a gzip member that do not start another member.
#[derive(Debug)]
struct TrailingAfterGzip;

impl std::fmt::Display for TrailingAfterGzip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("data after the gzip stream is not another gzip member")
    }
}

impl std::error::Error for TrailingAfterGzip {}

/// A multi-member gzip decoder (like `flate2::bufread::MultiGzDecoder`) that, after each
/// member, starts another only on the gzip magic and otherwise fails with
/// [`TrailingAfterGzip`], so that trailing garbage is named as such (a short tail would
/// otherwise read as a truncated header).
struct GzipMembers<B: BufRead> {
    decoder: Option<flate2::bufread::GzDecoder<B>>,
}

impl<B: BufRead> GzipMembers<B> {
    fn new(inner: B) -> Self {
        GzipMembers {
            decoder: Some(flate2::bufread::GzDecoder::new(inner)),
        }
    }
}

impl<B: BufRead> Read for GzipMembers<B> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        loop {
            let Some(decoder) = self.decoder.as_mut() else {
                return Ok(0);
            };
            let n = decoder.read(buf)?;
            if n > 0 || buf.is_empty() {
                return Ok(n);
            }
            // The member ended with a valid checksum; what follows?
            let Some(decoder) = self.decoder.take() else {
                return Ok(0);
            };
            let mut inner = decoder.into_inner();
            let rest = inner.fill_buf()?;
            match rest {
                [] => return Ok(0),
                [0x1f] | [0x1f, 0x8b, ..] => {
                    self.decoder = Some(flate2::bufread::GzDecoder::new(inner));
                }
                _ => {
                    return Err(io::Error::new(
                        io::ErrorKind::InvalidData,
                        TrailingAfterGzip,
                    ));
                }
            }
        }
    }
}

fn is_blank(line: &[u8]) -> bool {
    line.iter().all(u8::is_ascii_whitespace)
}

/// The line without its `\n` terminator, and whether it had one.
fn strip_newline(line: &[u8]) -> (&[u8], bool) {
    match line.split_last() {
        Some((b'\n', rest)) => (rest, true),
        _ => (line, false),
    }
}

/// Reads one line, its `\n` included, into `buf` (cleared first); 0 at the end of the
/// stream. A line longer than `max` bytes (without its `\n`) is
/// [`IngestError::LimitExceeded`]: at most `max + 1` bytes are ever held.
fn read_line<B: BufRead>(
    r: &mut B,
    buf: &mut Vec<u8>,
    max: u64,
    line: usize,
    compression: Compression,
) -> Result<usize, IngestError> {
    buf.clear();
    let n = r
        .by_ref()
        .take(max.saturating_add(1))
        .read_until(b'\n', buf)
        .map_err(|e| stream_error(e, compression))?;
    if n as u64 > max && buf.last() != Some(&b'\n') {
        return Err(IngestError::LimitExceeded {
            limit: Limit::LineBytes,
            value: max,
            line: Some(line),
        });
    }
    Ok(n)
}

/// Skips whole blank lines in bulk (a stream of newlines costs no per-line work): while
/// the buffered bytes start with whitespace, consumes them up to and including the last
/// `\n` of that run, so what follows still starts a line. Returns the lines skipped.
fn skip_blank_lines<B: BufRead>(r: &mut B, compression: Compression) -> Result<usize, IngestError> {
    let mut lines = 0;
    loop {
        let buf = r.fill_buf().map_err(|e| stream_error(e, compression))?;
        let run = buf
            .iter()
            .position(|c| !c.is_ascii_whitespace())
            .unwrap_or(buf.len());
        let Some(last) = buf[..run].iter().rposition(|&c| c == b'\n') else {
            return Ok(lines);
        };
        lines += buf[..=last].iter().filter(|&&c| c == b'\n').count();
        r.consume(last + 1);
    }
}

/// Parses the decompressed stream to its end into the empty builder `b`.
fn parse_content<B: BufRead>(
    mut r: B,
    compression: Compression,
    mut b: Builder,
) -> Result<(Builder, Format), IngestError> {
    let max_line = b.limits.max_line_bytes;
    let mut buf: Vec<u8> = Vec::with_capacity(BUF_CAPACITY);
    let first_line = first_nonblank_line(&mut r, &mut buf, max_line, compression)?;
    check_magic(buf.trim_ascii_start())?;
    b.cur = line_cursor(first_line, None);
    let (text, had_newline) = strip_newline(&buf);
    let mut de = serde_json::Deserializer::from_slice(text);
    let first = FirstSeed {
        b: &mut b,
        whole_document: false,
    }
    .deserialize(&mut de)
    .and_then(|first| de.end().map(|()| first));
    let first = match first {
        Ok(first) => first,
        Err(e)
            if had_newline
                && b.pending.is_none()
                && e.classify() == serde_json::error::Category::Eof =>
        {
            // The first object continues on the next line: a (pretty-printed) JSON
            // document, held whole (at most `max_line_bytes`) while it is parsed.
            let doc = whole_document(
                r,
                std::mem::take(&mut buf),
                first_line,
                max_line,
                compression,
            )?;
            let (limits, keep) = (b.limits, b.keep_steps);
            return parse_document(&doc, first_line, Builder::with(limits, keep));
        }
        Err(e) => return Err(b.error_from_json(e, first_line)),
    };
    if first == First::Document {
        only_whitespace_follows(&mut r, &mut buf, first_line, max_line, compression)?;
        return finish_check(b, Format::Json);
    }
    jsonl_episodes(&mut r, &mut buf, first_line, compression, &mut b)?;
    finish_check(b, Format::Jsonl)
}

/// Reads up to and including the first line that is not blank into `buf` and returns its
/// 1-based number; an upload with none is `Empty`.
fn first_nonblank_line<B: BufRead>(
    r: &mut B,
    buf: &mut Vec<u8>,
    max_line: u64,
    compression: Compression,
) -> Result<usize, IngestError> {
    let mut line = 0usize;
    let mut any = false;
    loop {
        let skipped = skip_blank_lines(r, compression)?;
        line += skipped;
        any |= skipped > 0;
        if read_line(r, buf, max_line, line + 1, compression)? == 0 {
            return Err(IngestError::Empty {
                detail: if any || compression == Compression::None {
                    "whitespace only"
                } else {
                    "the gzip stream decompresses to 0 bytes"
                },
            });
        }
        any = true;
        line += 1;
        if !is_blank(buf) {
            return Ok(line);
        }
    }
}

/// The rest of the stream appended to `doc` (the document's first line, number
/// `first_line`): the whole document, refused past `max_line` bytes.
fn whole_document<B: BufRead>(
    mut r: B,
    mut doc: Vec<u8>,
    first_line: usize,
    max_line: u64,
    compression: Compression,
) -> Result<Vec<u8>, IngestError> {
    let room = max_line.saturating_add(1).saturating_sub(doc.len() as u64);
    r.by_ref()
        .take(room)
        .read_to_end(&mut doc)
        .map_err(|e| stream_error(e, compression))?;
    if doc.len() as u64 > max_line {
        return Err(IngestError::LimitExceeded {
            limit: Limit::DocumentBytes,
            value: max_line,
            line: Some(first_line),
        });
    }
    Ok(doc)
}

/// After a one-line JSON document (line `line`), only whitespace may follow.
fn only_whitespace_follows<B: BufRead>(
    r: &mut B,
    buf: &mut Vec<u8>,
    mut line: usize,
    max_line: u64,
    compression: Compression,
) -> Result<(), IngestError> {
    while read_line(r, buf, max_line, line + 1, compression)? != 0 {
        line += 1;
        if let Some(col) = buf.iter().position(|c| !c.is_ascii_whitespace()) {
            return Err(trailing(line, col + 1));
        }
    }
    Ok(())
}

/// JSONL after its first line (number `line`): one episode per non-blank line, into `b`.
fn jsonl_episodes<B: BufRead>(
    r: &mut B,
    buf: &mut Vec<u8>,
    mut line: usize,
    compression: Compression,
    b: &mut Builder,
) -> Result<(), IngestError> {
    let max_line = b.limits.max_line_bytes;
    loop {
        line += skip_blank_lines(r, compression)?;
        if read_line(r, buf, max_line, line + 1, compression)? == 0 {
            return Ok(());
        }
        line += 1;
        if is_blank(buf) {
            continue;
        }
        b.cur = line_cursor(line, Some(b.episodes()));
        let (text, _) = strip_newline(buf);
        let mut de = serde_json::Deserializer::from_slice(text);
        EpisodeSeed { b, jsonl: true }
            .deserialize(&mut de)
            .and_then(|()| de.end())
            .map_err(|e| b.error_from_json(e, line))?;
    }
}

/// Parses a whole JSON document whose first line is upload line `first_line`.
fn parse_document(
    doc: &[u8],
    first_line: usize,
    mut b: Builder,
) -> Result<(Builder, Format), IngestError> {
    let mut de = serde_json::Deserializer::from_slice(doc);
    FirstSeed {
        b: &mut b,
        whole_document: true,
    }
    .deserialize(&mut de)
    .and_then(|_| de.end())
    .map_err(|e| b.error_from_json(e, first_line))?;
    finish_check(b, Format::Json)
}

fn line_cursor(line: usize, episode: Option<usize>) -> Cursor {
    Cursor {
        at: Location {
            episode,
            line: Some(line),
            step: None,
        },
        ..Cursor::default()
    }
}

fn trailing(line: usize, column: usize) -> IngestError {
    IngestError::Syntax {
        line,
        column,
        message: "unexpected data after the end of the JSON document; send one document"
            .to_string(),
        at: Location::default(),
        field: None,
    }
}

fn finish_check(b: Builder, format: Format) -> Result<(Builder, Format), IngestError> {
    if b.episodes() == 0 {
        return Err(IngestError::NoEpisodes);
    }
    Ok((b, format))
}

fn finish(b: Builder, source: Source) -> RolloutSet {
    RolloutSet {
        obs_dim: b.obs_dim.unwrap_or(0),
        act_dim: b.act_dim.unwrap_or(0),
        observations: b.observations,
        actions: b.actions,
        rewards: b.rewards,
        episode_offsets: b.offsets,
        terminated: b.terminated,
        truncated: b.truncated,
        seeds: b.seeds,
        metadata: b.metadata.unwrap_or_default(),
        notes: b.notes,
        source,
        episode_digests: b.digests,
    }
}
