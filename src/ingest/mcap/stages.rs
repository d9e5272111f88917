//! The MCAP reader's two threads and what passes between them: the `mcap` crate's
//! `LinearReader` (framing, decompression, CRCs) on the calling thread, decoding the records
//! into columns on a scoped second one, joined by a bounded queue of record batches.

use std::io::Read;
use std::sync::mpsc::{Receiver, Sender, SyncSender, channel, sync_channel};

use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::frame::Framer;
use super::{Decoder, IngestError, McapLimits, READ_PIECE, RecordAt, read_some};
use crate::ingest::columns::Builder;
use crate::rollout::Compression;

/// Record bytes gathered per [`Batch`] before it is handed to the decoding thread.
const BATCH_BYTES: usize = 256 * 1024;
/// Batches that may wait for the decoding thread (≈ 1 MiB of records behind the reader).
const BATCHES: usize = 4;

/// Records as the `LinearReader` gave them (decompressed, their chunk's CRC checked), in
/// order, for the decoding thread: their bytes back to back, and per record its opcode, the
/// end of its bytes and where it is in the file.
#[derive(Default)]
struct Batch {
    bytes: Vec<u8>,
    records: Vec<(u8, usize, Option<RecordAt>)>,
}

impl Batch {
    fn push(&mut self, opcode: u8, data: &[u8], at: Option<RecordAt>) {
        self.bytes.extend_from_slice(data);
        self.records.push((opcode, self.bytes.len(), at));
    }

    fn clear(&mut self) {
        self.bytes.clear();
        self.records.clear();
    }
}

/// Decodes the whole stream: the columns and the chunk compression.
///
/// Reading (the `LinearReader`: framing, decompression, CRCs) runs on this thread and
/// decoding the records into columns on a scoped second one, at most [`BATCHES`] batches
/// behind; used batches come back to be refilled. Errors are those of one thread doing
/// both: a reader error is returned as soon as it happens, and the first content error
/// only once the whole file has been read, so that an integrity error wins over it.
pub(super) fn decode<R: Read>(
    mut src: R,
    limits: &McapLimits,
    b: Builder,
) -> Result<(Builder, Compression), IngestError> {
    let record_limit = usize::try_from(limits.max_record_bytes).unwrap_or(usize::MAX);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_check_finishes_after_end_magic(true)
            .with_record_length_limit(record_limit),
    );
    let mut framer = Framer::new(*limits);
    let (to_decoder, batches) = sync_channel::<Batch>(BATCHES);
    let (to_reader, used) = channel::<Batch>();
    std::thread::scope(|scope| {
        let decoding = scope.spawn(move || decode_batches(Decoder::new(b), batches, to_reader));
        let read = read_records(&mut reader, &mut framer, &mut src, &to_decoder, &used);
        // Closing the queue ends the decoding thread once it has taken what is in it.
        drop(to_decoder);
        let (dec, failed) = match decoding.join() {
            Ok(done) => done,
            Err(panic) => std::panic::resume_unwind(panic),
        };
        read?;
        if let Some(e) = failed {
            return Err(e);
        }
        let compression = framer.compression();
        Ok((dec.finish()?, compression))
    })
}

/// Feeds `src` to `reader` and sends its records to the decoding thread in batches, until
/// the end of the file or the first reader error (mapped by `framer`).
fn read_records<R: Read>(
    reader: &mut LinearReader,
    framer: &mut Framer,
    src: &mut R,
    to_decoder: &SyncSender<Batch>,
    used: &Receiver<Batch>,
) -> Result<(), IngestError> {
    let mut batch = Batch::default();
    while let Some(event) = reader.next_event() {
        match event {
            Err(e) => return Err(framer.map_error(e)),
            Ok(LinearReadEvent::ReadRequest(n)) => {
                let buf = reader.insert(n.min(READ_PIECE));
                let k = read_some(src, buf)?;
                framer.observe(&buf[..k])?;
                reader.notify_read(k);
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                framer.check_placement(opcode)?;
                framer.account(opcode, data)?;
                batch.push(opcode, data, framer.record());
                if batch.bytes.len() >= BATCH_BYTES {
                    let mut next = used.try_recv().unwrap_or_default();
                    next.clear();
                    // A closed queue means the decoding thread is gone; its join says why.
                    if to_decoder
                        .send(std::mem::replace(&mut batch, next))
                        .is_err()
                    {
                        return Ok(());
                    }
                }
            }
        }
    }
    if !batch.records.is_empty() {
        let _ = to_decoder.send(batch);
    }
    Ok(())
}

/// The decoding thread: every record of every batch into `dec`, in order, until the queue
/// closes; after the first content error the records are no longer decoded (the reader
/// still reads the rest of the file for integrity errors). Returns the decoder and that
/// error.
fn decode_batches(
    mut dec: Decoder,
    batches: Receiver<Batch>,
    to_reader: Sender<Batch>,
) -> (Decoder, Option<IngestError>) {
    let mut failed: Option<IngestError> = None;
    for batch in batches {
        if failed.is_none() {
            let mut start = 0;
            for &(opcode, end, at) in &batch.records {
                if let Err(e) = dec.record(opcode, &batch.bytes[start..end], at) {
                    failed = Some(e);
                    break;
                }
                start = end;
            }
        }
        // The reader may have finished; then the batch is simply dropped.
        let _ = to_reader.send(batch);
    }
    (dec, failed)
}
