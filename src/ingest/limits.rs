//! Size limits of an upload ([`IngestLimits`]), decided before anything of that size is
//! allocated, and the counting reader that enforces the decoded-bytes limit on a
//! (decompressed) stream.
//!
//! A gzip member can expand about 1000:1, so the size of the bytes on the wire says little
//! about the work a reader does: every limit here is on what the reader *produces* —
//! decoded bytes, the longest piece held whole in memory (a JSONL line, or a JSON
//! document), episodes and steps. Hitting one is [`IngestError::LimitExceeded`] naming the
//! limit and its value.

use std::fmt;
use std::io::{self, Read};

use super::IngestError;
use super::mcap::McapLimits;

/// Default [`IngestLimits::max_decoded_bytes`] of the library and `riskcert certify`: 64 GiB.
pub const DEFAULT_MAX_DECODED_BYTES: u64 = 64 << 30;
/// Default [`IngestLimits::max_line_bytes`]: 1 GiB.
pub const DEFAULT_MAX_LINE_BYTES: u64 = 1 << 30;
/// Default [`IngestLimits::max_episodes`]: 10⁸.
pub const DEFAULT_MAX_EPISODES: u64 = 100_000_000;
/// Default [`IngestLimits::max_steps`]: 10¹⁰.
pub const DEFAULT_MAX_STEPS: u64 = 10_000_000_000;

/// Limits on what reading one upload may produce. The defaults are generous (a user's own
/// files on their own machine); `riskcert serve` sets tighter ones from its flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IngestLimits {
    /// Most bytes after decompression (gzip JSON/JSONL: the decompressed stream; plain
    /// JSON/JSONL: the upload; MCAP: decompressed chunks plus records outside chunks).
    pub max_decoded_bytes: u64,
    /// Longest piece parsed from memory: one JSONL line, or a whole JSON document (which is
    /// held in memory while it is parsed; send JSONL for larger uploads). MCAP records have
    /// their own limit ([`McapLimits::max_record_bytes`]).
    pub max_line_bytes: u64,
    /// Most episodes in one upload.
    pub max_episodes: u64,
    /// Most steps in one upload, all episodes together.
    pub max_steps: u64,
}

impl Default for IngestLimits {
    fn default() -> Self {
        IngestLimits {
            max_decoded_bytes: DEFAULT_MAX_DECODED_BYTES,
            max_line_bytes: DEFAULT_MAX_LINE_BYTES,
            max_episodes: DEFAULT_MAX_EPISODES,
            max_steps: DEFAULT_MAX_STEPS,
        }
    }
}

impl IngestLimits {
    /// The MCAP reader's limits under these: the decoded total is
    /// [`max_decoded_bytes`](Self::max_decoded_bytes) (a chunk at most that too); records
    /// and compressed chunks keep the MCAP defaults.
    pub fn mcap(&self) -> McapLimits {
        let d = McapLimits::default();
        McapLimits {
            max_record_bytes: d.max_record_bytes,
            max_chunk_compressed_bytes: d.max_chunk_compressed_bytes,
            max_chunk_decompressed_bytes: d
                .max_chunk_decompressed_bytes
                .min(self.max_decoded_bytes),
            max_decoded_bytes: self.max_decoded_bytes,
        }
    }
}

/// Which limit of [`IngestLimits`] an upload hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    /// [`IngestLimits::max_decoded_bytes`].
    DecodedBytes,
    /// [`IngestLimits::max_line_bytes`] for a JSONL line.
    LineBytes,
    /// [`IngestLimits::max_line_bytes`] for a JSON document held in memory.
    DocumentBytes,
    /// [`IngestLimits::max_episodes`].
    Episodes,
    /// [`IngestLimits::max_steps`].
    Steps,
}

impl Limit {
    /// The field of [`IngestLimits`] that sets it.
    pub fn setting(self) -> &'static str {
        match self {
            Limit::DecodedBytes => "max_decoded_bytes",
            Limit::LineBytes | Limit::DocumentBytes => "max_line_bytes",
            Limit::Episodes => "max_episodes",
            Limit::Steps => "max_steps",
        }
    }

    /// What was counted, for the message.
    fn what(self) -> &'static str {
        match self {
            Limit::DecodedBytes => "decoded (decompressed) size",
            Limit::LineBytes => "longest line",
            Limit::DocumentBytes => "JSON document (held whole in memory while parsed)",
            Limit::Episodes => "number of episodes",
            Limit::Steps => "number of steps",
        }
    }

    fn unit(self) -> &'static str {
        match self {
            Limit::Episodes => "episodes",
            Limit::Steps => "steps",
            _ => "bytes",
        }
    }

    /// What the sender can do about it.
    fn hint(self) -> &'static str {
        match self {
            Limit::DecodedBytes => "split the rollouts into smaller uploads",
            Limit::LineBytes => "one JSONL line holds one episode: split long episodes",
            Limit::DocumentBytes => {
                "send JSONL (one episode per line) instead of one JSON document"
            }
            Limit::Episodes | Limit::Steps => "certify fewer episodes per upload",
        }
    }
}

impl fmt::Display for Limit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.setting())
    }
}

/// The message of [`IngestError::LimitExceeded`].
pub(crate) fn describe(limit: Limit, value: u64, line: Option<usize>) -> String {
    let at = line.map_or(String::new(), |l| format!(" (at line {l})"));
    format!(
        "the upload's {} is over the limit {} = {value} {}{at}: reading stopped there; {}",
        limit.what(),
        limit.setting(),
        limit.unit(),
        limit.hint()
    )
}

/// Marker error inside an `io::Error` of [`Counted`]: the decoded-bytes limit was hit.
#[derive(Debug)]
pub(crate) struct DecodedLimitHit(pub u64);

impl fmt::Display for DecodedLimitHit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "over the decoded-bytes limit of {} bytes", self.0)
    }
}

impl std::error::Error for DecodedLimitHit {}

/// The `IngestError` of an `io::Error` raised by [`Counted`], if it is one.
pub(crate) fn limit_error(e: &io::Error) -> Option<IngestError> {
    let hit = e.get_ref()?.downcast_ref::<DecodedLimitHit>()?;
    Some(IngestError::LimitExceeded {
        limit: Limit::DecodedBytes,
        value: hit.0,
        line: None,
    })
}

/// A reader that fails with [`DecodedLimitHit`] once more than `max` bytes came through
/// (it reads at most `max + 1`, so the caller's buffers never grow past the limit).
pub(crate) struct Counted<R> {
    inner: R,
    read: u64,
    max: u64,
}

impl<R: Read> Counted<R> {
    pub(crate) fn new(inner: R, max: u64) -> Self {
        Counted {
            inner,
            read: 0,
            max,
        }
    }
}

impl<R: Read> Read for Counted<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.read > self.max {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                DecodedLimitHit(self.max),
            ));
        }
        let room = (self.max - self.read).saturating_add(1);
        let want = buf.len().min(usize::try_from(room).unwrap_or(usize::MAX));
        let n = self.inner.read(&mut buf[..want])?;
        self.read += n as u64;
        if self.read > self.max {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                DecodedLimitHit(self.max),
            ));
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The counting reader passes exactly `max` bytes and fails on the next one.
    #[test]
    fn counted_stops_one_byte_over() {
        let data = [7u8; 100];
        let mut ok = Vec::new();
        Counted::new(&data[..], 100).read_to_end(&mut ok).unwrap();
        assert_eq!(ok.len(), 100);
        let mut out = Vec::new();
        let e = Counted::new(&data[..], 99)
            .read_to_end(&mut out)
            .unwrap_err();
        assert!(limit_error(&e).is_some(), "{e}");
        assert!(out.len() <= 100);
    }
}
