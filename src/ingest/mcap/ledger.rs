//! The summary section's account of the data section, checked against what was read.
//!
//! A reader that follows the data section front to back skips a record it does not know.
//! Where the data-section CRC is zero (the default of the recorder and of the `mcap` Python
//! writer: the CRC is optional), one flipped bit in a Chunk's opcode (0x06 → 0x07, a
//! Message Index) made the reader skip that chunk with every step in it, and a certificate
//! was issued on 144 of the example's 160 episodes (ingest probe). A file with a summary
//! says what its data section holds: each Chunk Index names a chunk's offset, and the
//! Statistics record counts the messages and chunks. So where they are present:
//! - every Chunk Index's `chunk_start_offset` must be the offset of a Chunk record read;
//! - Statistics' `message_count` must equal the Message records read (in chunks or not), and
//!   its `chunk_count` the Chunk records read.
//!
//! A file without a summary has nothing to check against; its data-section CRC (or the
//! chunks' CRCs) is then the only guard.

use mcap::records::op;

use super::{IngestError, RecordAt};

/// What the data section held, as read, for the summary's records to be checked against.
#[derive(Debug, Default)]
pub(super) struct Ledger {
    /// Offsets of the top-level Chunk records read, in file order (so sorted).
    chunks: Vec<u64>,
    /// Message records read, inside chunks or not.
    messages: u64,
}

impl Ledger {
    /// A top-level Chunk record starts at `offset`.
    pub(super) fn chunk(&mut self, offset: u64) {
        self.chunks.push(offset);
    }

    /// A record the reader handed over (`at`: the top-level record it is in): counted if a
    /// Message, checked if a Chunk Index or Statistics record of the summary.
    pub(super) fn record(
        &mut self,
        opcode: u8,
        data: &[u8],
        at: Option<RecordAt>,
    ) -> Result<(), IngestError> {
        let invalid = |detail: String| IngestError::McapInvalid { at, detail };
        match opcode {
            op::MESSAGE => self.messages += 1,
            op::CHUNK_INDEX => {
                let offset = le_u64(data, 16).ok_or_else(|| {
                    invalid("the Chunk Index record is shorter than its fixed fields".into())
                })?;
                if self.chunks.binary_search(&offset).is_err() {
                    return Err(invalid(format!(
                        "the summary's Chunk Index names a chunk at byte {offset}, but no Chunk \
                         record starts there in the data section: a damaged record there \
                         (a changed opcode) would have dropped the chunk's messages; the file \
                         is corrupt"
                    )));
                }
            }
            op::STATISTICS => {
                // message_count u64, schema_count u16, channel_count u32, attachment_count
                // u32, metadata_count u32, chunk_count u32, …
                let (Some(messages), Some(chunks)) = (le_u64(data, 0), le_u32(data, 22)) else {
                    return Err(invalid(
                        "the Statistics record is shorter than its fixed fields".into(),
                    ));
                };
                if messages != self.messages || u64::from(chunks) != self.chunks.len() as u64 {
                    return Err(invalid(format!(
                        "the summary's Statistics record counts {messages} messages in {chunks} \
                         chunks, but the data section holds {} messages in {} chunks: records \
                         were lost or damaged; the file is corrupt",
                        self.messages,
                        self.chunks.len()
                    )));
                }
            }
            _ => {}
        }
        Ok(())
    }
}

fn le_u64(data: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(data.get(at..at + 8)?.try_into().ok()?))
}

fn le_u32(data: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(data.get(at..at + 4)?.try_into().ok()?))
}
