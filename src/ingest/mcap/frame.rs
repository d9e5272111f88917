//! Top-level framing of an MCAP byte stream, followed byte by byte as the bytes are handed
//! to the `mcap` crate's `LinearReader`.
//!
//! The reader is fed no more than the bytes it asks for, so the [`Framer`] always knows which
//! top-level record the reader is in: errors name that record and its offset, a truncated
//! file is described by where it ends, and each chunk header is checked against the
//! [`McapLimits`] (and for a known compression) as soon as its bytes arrive, before the
//! reader allocates anything for the chunk's content.

use mcap::McapError;
use mcap::records::op;

use super::ledger::Ledger;

use super::McapLimits;
use crate::ingest::error::{IngestError, RecordAt};
use crate::rollout::Compression;

/// Length of the MCAP magic.
const MAGIC_LEN: usize = 8;
/// Opcode (1) + record length (8).
const RECORD_HEADER_LEN: usize = 9;

/// Opcode and little-endian u64 length of a record header (`RECORD_HEADER_LEN` bytes).
fn record_header(buf: &[u8]) -> (u8, u64) {
    let mut len = [0u8; 8];
    len.copy_from_slice(&buf[1..RECORD_HEADER_LEN]);
    (buf[0], u64::from_le_bytes(len))
}
/// The fixed part of a chunk header: start and end time, uncompressed size and CRC, the
/// compression string's length (its bytes follow), then the compressed size.
const CHUNK_FIXED_LEN: usize = 8 + 8 + 8 + 4 + 4 + 8;
/// Longest chunk `compression` string read for an error message.
const MAX_COMPRESSION_NAME: usize = 255;

/// The name of a record kind.
pub(crate) fn kind(opcode: u8) -> &'static str {
    match opcode {
        op::HEADER => "Header",
        op::FOOTER => "Footer",
        op::SCHEMA => "Schema",
        op::CHANNEL => "Channel",
        op::MESSAGE => "Message",
        op::CHUNK => "Chunk",
        op::MESSAGE_INDEX => "Message Index",
        op::CHUNK_INDEX => "Chunk Index",
        op::ATTACHMENT => "Attachment",
        op::ATTACHMENT_INDEX => "Attachment Index",
        op::STATISTICS => "Statistics",
        op::METADATA => "Metadata",
        op::METADATA_INDEX => "Metadata Index",
        op::SUMMARY_OFFSET => "Summary Offset",
        op::DATA_END => "Data End",
        0x80..=0xff => "private",
        _ => "unknown",
    }
}

#[derive(Debug)]
enum State {
    /// The opening magic.
    Magic { have: usize },
    /// Opcode and length of the next top-level record.
    Header {
        buf: [u8; RECORD_HEADER_LEN],
        have: usize,
    },
    /// The header of a chunk, up to and including its compressed size.
    ChunkHeader { buf: Vec<u8>, need: usize },
    /// The records of an uncompressed chunk, followed here too: the `mcap` reader does not
    /// check that each record ends inside the chunk (a record that runs past it underflows
    /// the reader's remaining count), so the framer does, before the reader sees it.
    ChunkRecords {
        /// Bytes of the chunk's records not yet seen.
        left: u64,
        /// The opcode and length of the record being read.
        buf: [u8; RECORD_HEADER_LEN],
        have: usize,
        /// Body bytes of the current record still to skip.
        skip: u64,
        /// Bytes after the records, up to the end of the chunk record.
        padding: u64,
    },
    /// The rest of a record's body.
    Body { remaining: u64 },
    /// The closing magic after the Footer.
    EndMagic { have: usize },
    /// After the closing magic (any byte here is an error the reader reports).
    After,
}

/// The record being read: where it starts and how long it says it is.
#[derive(Debug, Clone, Copy)]
struct Current {
    at: RecordAt,
    opcode: u8,
    /// Declared body length.
    len: u64,
}

/// Follows the top-level records of an MCAP stream; see the module docs.
#[derive(Debug)]
pub(crate) struct Framer {
    limits: McapLimits,
    /// Bytes seen so far.
    pos: u64,
    state: State,
    current: Option<Current>,
    /// The last chunk started, with its compression.
    last_chunk: Option<(RecordAt, &'static str)>,
    /// Decompressed chunk contents plus records outside chunks, so far.
    decoded: u64,
    /// Chunks seen per compression: uncompressed, zstd, lz4.
    chunks: [u64; 3],
    /// Whether the reader has handed over the Header record.
    header_seen: bool,
    /// What the data section held, for the summary to be checked against.
    ledger: Ledger,
}

impl Framer {
    pub fn new(limits: McapLimits) -> Self {
        Framer {
            limits,
            pos: 0,
            state: State::Magic { have: 0 },
            current: None,
            last_chunk: None,
            decoded: 0,
            chunks: [0; 3],
            header_seen: false,
            ledger: Ledger::default(),
        }
    }

    /// Checks that a record the reader hands over is where MCAP allows it: the Header first
    /// and once, and inside a chunk only Schema, Channel and Message records (unknown and
    /// private opcodes aside, which readers skip). Anything else there is a broken writer's
    /// work, and skipping it could lose data silently: the records of a Chunk nested in a
    /// chunk are never decompressed.
    pub fn check_placement(&mut self, opcode: u8) -> Result<(), IngestError> {
        let at = self.record();
        let invalid = |detail: String| IngestError::McapInvalid { at, detail };
        let in_chunk = self.within_chunk();
        if !self.header_seen && (opcode != op::HEADER || in_chunk) {
            return Err(invalid(format!(
                "the file's first record is not a Header record but {}{} {} record; an MCAP \
                 file starts with its Header",
                if in_chunk { "a Chunk holding " } else { "" },
                article(kind(opcode)),
                kind(opcode)
            )));
        }
        let allowed = matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE)
            || matches!(kind(opcode), "unknown" | "private");
        if in_chunk && !allowed {
            return Err(invalid(format!(
                "{} {} record inside the chunk; MCAP chunks hold only Schema, Channel and \
                 Message records (write it outside the chunks)",
                article(kind(opcode)),
                kind(opcode)
            )));
        }
        if opcode == op::HEADER && self.header_seen {
            return Err(invalid(
                "a second Header record; an MCAP file has one, right after the opening magic"
                    .to_string(),
            ));
        }
        self.header_seen = true;
        Ok(())
    }

    /// Counts a record the reader hands over, and checks a summary record against what the
    /// data section held ([`Ledger`]).
    pub fn account(&mut self, opcode: u8, data: &[u8]) -> Result<(), IngestError> {
        let at = self.record();
        self.ledger.record(opcode, data, at)
    }

    /// The top-level record the reader is in (or has just finished).
    pub fn record(&self) -> Option<RecordAt> {
        self.current.map(|c| c.at)
    }

    /// The compression of the upload: that of all its chunks, `Mixed` when they differ,
    /// `None` without chunks.
    pub fn compression(&self) -> Compression {
        match self.chunks {
            [_, 0, 0] => Compression::None,
            [0, _, 0] => Compression::Zstd,
            [0, 0, _] => Compression::Lz4,
            _ => Compression::Mixed,
        }
    }

    /// Follows `bytes`, the next bytes of the stream; fails on a limit or an unknown
    /// compression before the reader sees these bytes.
    pub fn observe(&mut self, mut bytes: &[u8]) -> Result<(), IngestError> {
        while !bytes.is_empty() {
            let taken = match &mut self.state {
                State::Magic { have } => {
                    let n = (MAGIC_LEN - *have).min(bytes.len());
                    *have += n;
                    if *have == MAGIC_LEN {
                        self.state = header_state();
                    }
                    n
                }
                State::Header { buf, have } => {
                    let n = (RECORD_HEADER_LEN - *have).min(bytes.len());
                    buf[*have..*have + n].copy_from_slice(&bytes[..n]);
                    *have += n;
                    if *have == RECORD_HEADER_LEN {
                        let (opcode, len) = record_header(&buf[..]);
                        let start = self.pos + n as u64 - RECORD_HEADER_LEN as u64;
                        self.start_record(opcode, len, start)?;
                    }
                    n
                }
                State::ChunkHeader { buf, need } => {
                    let n = (*need - buf.len()).min(bytes.len());
                    buf.extend_from_slice(&bytes[..n]);
                    if buf.len() == *need {
                        let header = std::mem::take(buf);
                        self.chunk_header(&header)?;
                    }
                    n
                }
                State::ChunkRecords { .. } => self.chunk_records(bytes)?,
                State::Body { remaining } => {
                    let n = (*remaining).min(bytes.len() as u64);
                    *remaining -= n;
                    if *remaining == 0 {
                        self.end_record();
                    }
                    n as usize
                }
                State::EndMagic { have } => {
                    let n = (MAGIC_LEN - *have).min(bytes.len());
                    *have += n;
                    if *have == MAGIC_LEN {
                        self.state = State::After;
                    }
                    n
                }
                State::After => bytes.len(),
            };
            if let State::ChunkRecords {
                left: 0,
                skip: 0,
                have: 0,
                padding,
                ..
            } = self.state
            {
                // The chunk's records are complete; what is left of the record is padding.
                self.state = State::Body { remaining: padding };
                if padding == 0 {
                    self.end_record();
                }
            }
            self.pos += taken as u64;
            bytes = &bytes[taken..];
        }
        Ok(())
    }

    /// Follows the bytes of a chunk's records: skips the body of the record in progress, or
    /// reads the next record's 9-byte opcode and length and checks the length against what is
    /// left of the chunk and the record-size limit. Returns how many of `bytes` it took.
    fn chunk_records(&mut self, bytes: &[u8]) -> Result<usize, IngestError> {
        let State::ChunkRecords {
            left,
            buf,
            have,
            skip,
            padding: _,
        } = &mut self.state
        else {
            unreachable!("called in the ChunkRecords state");
        };
        if *skip > 0 {
            let n = (*skip).min(bytes.len() as u64);
            *skip -= n;
            *left -= n;
            return Ok(n as usize);
        }
        if *have == 0 && *left < RECORD_HEADER_LEN as u64 {
            let left = *left;
            return Err(self.chunk_record_error(format!(
                "the chunk's records end {left} bytes after byte {}, inside the 9-byte opcode \
                 and length of a record",
                self.pos
            )));
        }
        let n = (RECORD_HEADER_LEN - *have).min(bytes.len());
        buf[*have..*have + n].copy_from_slice(&bytes[..n]);
        *have += n;
        *left -= n as u64;
        if *have < RECORD_HEADER_LEN {
            return Ok(n);
        }
        *have = 0;
        let (opcode, len) = record_header(&buf[..]);
        if len > *left {
            let start = self.pos + n as u64 - RECORD_HEADER_LEN as u64;
            let end = self.pos + n as u64 + *left;
            return Err(self.chunk_record_error(format!(
                "the {} record at byte {start} inside the chunk declares {len} bytes, past the \
                 end of the chunk's records at byte {end}",
                kind(opcode)
            )));
        }
        if len > self.limits.max_record_bytes {
            return Err(IngestError::McapTooLarge {
                what: record_in_chunk(opcode),
                at: self.record(),
                size: len,
                limit: self.limits.max_record_bytes,
            });
        }
        *skip = len;
        Ok(n)
    }

    fn start_record(&mut self, opcode: u8, len: u64, start: u64) -> Result<(), IngestError> {
        let at = RecordAt {
            kind: kind(opcode),
            offset: start,
        };
        self.current = Some(Current { at, opcode, len });
        if opcode == op::CHUNK {
            self.ledger.chunk(start);
            if len < CHUNK_FIXED_LEN as u64 {
                return Err(IngestError::McapInvalid {
                    at: Some(at),
                    detail: format!(
                        "the record declares {len} bytes, fewer than the {CHUNK_FIXED_LEN} bytes \
                         of a chunk header"
                    ),
                });
            }
            // First the fixed fields up to the compression string's length.
            self.state = State::ChunkHeader {
                buf: Vec::with_capacity(CHUNK_FIXED_LEN + 16),
                need: CHUNK_FIXED_LEN - 8,
            };
            return Ok(());
        }
        if len > self.limits.max_record_bytes {
            return Err(IngestError::McapTooLarge {
                what: "record",
                at: Some(at),
                size: len,
                limit: self.limits.max_record_bytes,
            });
        }
        self.add_decoded(len, Some(at))?;
        self.state = State::Body { remaining: len };
        if len == 0 {
            self.end_record();
        }
        Ok(())
    }

    fn chunk_header(&mut self, buf: &[u8]) -> Result<(), IngestError> {
        let Some(cur) = self.current else {
            return Ok(());
        };
        let at = cur.at;
        let u64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&buf[i..i + 8]);
            u64::from_le_bytes(b)
        };
        let name_len = {
            let mut b = [0u8; 4];
            b.copy_from_slice(&buf[28..32]);
            u32::from_le_bytes(b) as usize
        };
        if buf.len() == CHUNK_FIXED_LEN - 8 {
            // Now the compression string and the compressed size.
            return self.wait_for_compression_name(cur, buf, name_len);
        }
        let uncompressed = u64_at(16);
        let name = &buf[32..32 + name_len];
        let compressed = u64_at(32 + name_len);
        let header_len = buf.len() as u64;
        let (slot, compression) = match name {
            b"" => (0, ""),
            b"zstd" => (1, "zstd"),
            b"lz4" => (2, "lz4"),
            other => {
                return Err(IngestError::McapCompression {
                    at,
                    compression: String::from_utf8_lossy(other).into_owned(),
                });
            }
        };
        let body = cur.len - header_len;
        self.check_chunk_sizes(at, compression, compressed, uncompressed, body)?;
        self.add_decoded(uncompressed, Some(at))?;
        self.chunks[slot] += 1;
        self.last_chunk = Some((at, compression));
        if compression.is_empty() {
            self.state = State::ChunkRecords {
                left: compressed,
                buf: [0; RECORD_HEADER_LEN],
                have: 0,
                skip: 0,
                padding: body - compressed,
            };
            return Ok(());
        }
        self.state = State::Body { remaining: body };
        if body == 0 {
            self.end_record();
        }
        Ok(())
    }

    /// The chunk header's fixed part is read (`buf`): check its compression name's length
    /// `name_len` against the limit and the record, then wait for the name and the
    /// compressed size.
    fn wait_for_compression_name(
        &mut self,
        cur: Current,
        buf: &[u8],
        name_len: usize,
    ) -> Result<(), IngestError> {
        let at = cur.at;
        if name_len > MAX_COMPRESSION_NAME {
            return Err(IngestError::McapCompression {
                at,
                compression: format!("<a {name_len}-byte name>"),
            });
        }
        let need = CHUNK_FIXED_LEN + name_len;
        if need as u64 > cur.len {
            return Err(IngestError::McapInvalid {
                at: Some(at),
                detail: format!(
                    "the chunk header needs {need} bytes but the record declares only {}",
                    cur.len
                ),
            });
        }
        let mut next = Vec::with_capacity(need);
        next.extend_from_slice(buf);
        self.state = State::ChunkHeader { buf: next, need };
        Ok(())
    }

    /// A chunk's declared sizes against its record and the limits: the compressed bytes fit
    /// the `body` after the header, neither size is over its limit, and an uncompressed
    /// chunk's two sizes agree.
    fn check_chunk_sizes(
        &self,
        at: RecordAt,
        compression: &str,
        compressed: u64,
        uncompressed: u64,
        body: u64,
    ) -> Result<(), IngestError> {
        if compressed > body {
            return Err(IngestError::McapInvalid {
                at: Some(at),
                detail: format!(
                    "the chunk declares {compressed} compressed bytes but the record holds only \
                     {body} after its header"
                ),
            });
        }
        if body > self.limits.max_chunk_compressed_bytes {
            return Err(IngestError::McapTooLarge {
                what: "chunk (compressed)",
                at: Some(at),
                size: body,
                limit: self.limits.max_chunk_compressed_bytes,
            });
        }
        if uncompressed > self.limits.max_chunk_decompressed_bytes {
            return Err(IngestError::McapTooLarge {
                what: "chunk (decompressed)",
                at: Some(at),
                size: uncompressed,
                limit: self.limits.max_chunk_decompressed_bytes,
            });
        }
        if compression.is_empty() && compressed != uncompressed {
            return Err(IngestError::McapInvalid {
                at: Some(at),
                detail: format!(
                    "the uncompressed chunk declares {compressed} bytes of records but an \
                     uncompressed size of {uncompressed}"
                ),
            });
        }
        Ok(())
    }

    fn chunk_record_error(&self, detail: String) -> IngestError {
        IngestError::McapInvalid {
            at: self.record(),
            detail,
        }
    }

    fn add_decoded(&mut self, n: u64, at: Option<RecordAt>) -> Result<(), IngestError> {
        self.decoded = self.decoded.saturating_add(n);
        if self.decoded > self.limits.max_decoded_bytes {
            return Err(IngestError::McapTooLarge {
                what: "upload (decoded)",
                at,
                size: self.decoded,
                limit: self.limits.max_decoded_bytes,
            });
        }
        Ok(())
    }

    fn end_record(&mut self) {
        self.state = match self.current {
            Some(Current {
                opcode: op::FOOTER, ..
            }) => State::EndMagic { have: 0 },
            _ => header_state(),
        };
    }

    /// Where the stream ended, for a truncated file: `inside the Chunk record at byte 4096
    /// (declared 1048576 bytes, so it would end at byte 1052681)`.
    fn describe_end(&self) -> String {
        match (&self.state, self.current) {
            (State::Magic { .. }, _) => "inside the opening MCAP magic".to_string(),
            (State::Header { have: 0, .. }, Some(c)) => {
                format!("right after the complete {}, with no Footer record", c.at)
            }
            (State::Header { have: 0, .. }, None) => {
                "right after the opening magic, with no records".to_string()
            }
            (State::Header { have, .. }, _) => format!(
                "inside the opcode and length of a record starting at byte {} ({have} of 9 bytes)",
                self.pos - *have as u64
            ),
            (
                State::ChunkHeader { .. } | State::ChunkRecords { .. } | State::Body { .. },
                Some(c),
            ) => {
                let end =
                    c.at.offset
                        .saturating_add(RECORD_HEADER_LEN as u64)
                        .saturating_add(c.len);
                format!(
                    "inside the {} (declared {} bytes long, so it would end at byte {end})",
                    c.at, c.len
                )
            }
            (State::ChunkHeader { .. } | State::ChunkRecords { .. } | State::Body { .. }, None) => {
                "inside a record".to_string()
            }
            (State::EndMagic { .. }, _) => {
                "inside the closing MCAP magic after the Footer record".to_string()
            }
            (State::After, _) => "after the closing magic".to_string(),
        }
    }

    /// The upload error for an error of the `mcap` reader, naming the record it was in.
    pub fn map_error(&self, e: McapError) -> IngestError {
        let at = self.record();
        let invalid = |detail: String| IngestError::McapInvalid { at, detail };
        match e {
            McapError::UnexpectedEof => IngestError::McapTruncated {
                size: self.pos,
                context: self.describe_end(),
            },
            McapError::BadMagic => match self.state {
                State::EndMagic { .. } | State::After => IngestError::McapInvalid {
                    at,
                    detail: "the 8 bytes after the Footer record are not the closing MCAP magic"
                        .to_string(),
                },
                _ => IngestError::McapInvalid {
                    at: None,
                    detail: "the upload does not start with the MCAP magic \\x89MCAP0\\r\\n"
                        .to_string(),
                },
            },
            McapError::BadChunkCrc { saved, calculated } => IngestError::McapCrc {
                what: "chunk",
                at: self.last_chunk.map(|(at, _)| at).or(at),
                saved,
                calculated,
            },
            McapError::BadDataCrc { saved, calculated } => IngestError::McapCrc {
                what: "data section",
                at,
                saved,
                calculated,
            },
            McapError::BadSummaryCrc { saved, calculated } => IngestError::McapCrc {
                what: "summary section",
                at,
                saved,
                calculated,
            },
            McapError::UnsupportedCompression(compression) => IngestError::McapCompression {
                at: at.unwrap_or(RecordAt {
                    kind: "Chunk",
                    offset: self.pos,
                }),
                compression,
            },
            McapError::RecordTooLarge { opcode, len } => IngestError::McapTooLarge {
                what: if self.in_chunk() {
                    record_in_chunk(opcode)
                } else {
                    "record"
                },
                at,
                size: len,
                limit: self.limits.max_record_bytes,
            },
            McapError::ChunkTooLarge(len) => IngestError::McapTooLarge {
                what: "chunk part",
                at,
                size: len,
                limit: self.limits.max_record_bytes,
            },
            McapError::DecompressionError(detail) => {
                let compression = self.last_chunk.map(|(_, c)| c).unwrap_or("chunk");
                invalid(format!(
                    "the {compression} data does not decompress ({detail})"
                ))
            }
            McapError::UnexpectedEoc => invalid(
                "a record inside the chunk runs past the end of the chunk's records".to_string(),
            ),
            McapError::BytesAfterEndMagic => IngestError::McapInvalid {
                at: None,
                detail: format!(
                    "bytes follow the closing MCAP magic (the file should end at byte {}); send \
                     only the MCAP file",
                    self.end_of_magic().unwrap_or(self.pos)
                ),
            },
            McapError::Parse(e) => invalid(format!("a record does not parse ({e})")),
            // The lz4 decoder reports corrupt data as an I/O error.
            McapError::Io(e) if self.within_chunk() => {
                let compression = self.last_chunk.map(|(_, c)| c).unwrap_or("chunk");
                invalid(format!("the {compression} data does not decompress ({e})"))
            }
            other => invalid(other.to_string()),
        }
    }

    /// Whether the top-level record the reader is in (or has just finished) is a chunk: a
    /// record it hands over now comes from that chunk.
    fn within_chunk(&self) -> bool {
        matches!(
            self.current,
            Some(Current {
                opcode: op::CHUNK,
                ..
            })
        )
    }

    /// Inside a chunk's body (its records or padding), not between records.
    fn in_chunk(&self) -> bool {
        self.within_chunk() && matches!(self.state, State::Body { .. })
    }

    /// Offset just after the closing magic, once the Footer has been seen.
    fn end_of_magic(&self) -> Option<u64> {
        let c = self.current?;
        (c.opcode == op::FOOTER).then(|| c.at.offset + RECORD_HEADER_LEN as u64 + c.len + 8)
    }
}

/// `a` or `an` before a record kind.
fn article(kind: &str) -> &'static str {
    if kind.starts_with(['A', 'E', 'I', 'O', 'U', 'a', 'e', 'i', 'o', 'u']) {
        "an"
    } else {
        "a"
    }
}

fn record_in_chunk(opcode: u8) -> &'static str {
    match opcode {
        op::MESSAGE => "Message record inside the chunk",
        op::SCHEMA => "Schema record inside the chunk",
        op::CHANNEL => "Channel record inside the chunk",
        _ => "record inside the chunk",
    }
}

fn header_state() -> State {
    State::Header {
        buf: [0; RECORD_HEADER_LEN],
        have: 0,
    }
}
