//! Hashing: the SHA-256 of the raw upload (a reader adapter) and the container-independent
//! [`content_sha256`] of decoded columns.

use std::io::{self, Read};

use sha2::{Digest, Sha256};

use crate::rollout::RolloutSet;

/// The SHA-256 of the file at `path` (lowercase hex): what a stored upload's name must be.
pub fn file_sha256(path: &std::path::Path) -> io::Result<String> {
    let mut r = HashingReader::new(std::fs::File::open(path)?);
    io::copy(&mut r, &mut io::sink())?;
    Ok(r.finish().0)
}

/// Reader adapter that feeds every byte read through it into a SHA-256 and counts them.
pub(crate) struct HashingReader<R> {
    inner: R,
    hasher: Sha256,
    bytes: u64,
}

impl<R: Read> HashingReader<R> {
    pub fn new(inner: R) -> Self {
        HashingReader {
            inner,
            hasher: Sha256::new(),
            bytes: 0,
        }
    }

    /// Lowercase hex digest and byte count of everything read so far.
    pub fn finish(self) -> (String, u64) {
        (hex(&self.hasher.finalize()), self.bytes)
    }
}

impl<R: Read> Read for HashingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
}

/// Lowercase hexadecimal.
pub(crate) fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for &b in bytes {
        s.push(DIGITS[usize::from(b >> 4)] as char);
        s.push(DIGITS[usize::from(b & 15)] as char);
    }
    s
}

/// Domain-separation tag that starts the [`content_sha256`] input.
pub const CONTENT_DIGEST_TAG: &[u8] = b"riskcert.rolloutset.content.v1\0";

/// SHA-256 of the decoded columns of `set`, lowercase hex: the same episodes give the same
/// digest whatever container, compression or whitespace they came in.
///
/// The hashed byte string is, in order (all integers unsigned 64-bit little-endian,
/// `E` = episodes, `N` = steps):
///
/// 1. the 31 bytes of [`CONTENT_DIGEST_TAG`], `riskcert.rolloutset.content.v1` and a NUL byte;
/// 2. `obs_dim`, `act_dim`, `E`, `N` (4 × u64);
/// 3. the `E + 1` episode offsets (u64 each);
/// 4. the `N × obs_dim` observations, row-major, each the 4 little-endian bytes of its f32;
/// 5. the `N × act_dim` actions, the same way;
/// 6. the `N` rewards, each the 8 little-endian bytes of its f64;
/// 7. `terminated`, one byte per episode (0 or 1);
/// 8. `truncated`, one byte per episode (0 or 1).
///
/// Floats are hashed bit for bit (so `-0.0` and `0.0` differ). Seeds, metadata and
/// [`Source`](crate::rollout::Source) are not hashed: seeds are optional and MCAP step
/// messages carry none, so they would make the digest depend on the container.
pub fn content_sha256(set: &RolloutSet) -> String {
    let mut h = Sha256::new();
    h.update(CONTENT_DIGEST_TAG);
    for n in [set.obs_dim, set.act_dim, set.episodes(), set.steps()] {
        h.update((n as u64).to_le_bytes());
    }
    let mut w = Chunked {
        h,
        buf: Vec::with_capacity(CHUNK),
    };
    for &o in &set.episode_offsets {
        w.put(&(o as u64).to_le_bytes());
    }
    for &x in set.observations.iter().chain(&set.actions) {
        w.put(&x.to_le_bytes());
    }
    for &r in &set.rewards {
        w.put(&r.to_le_bytes());
    }
    for &f in set.terminated.iter().chain(&set.truncated) {
        w.put(&[u8::from(f)]);
    }
    let mut h = w.h;
    h.update(&w.buf);
    hex(&h.finalize())
}

const CHUNK: usize = 1 << 16;

/// Batches small writes into the hasher.
struct Chunked {
    h: Sha256,
    buf: Vec<u8>,
}

impl Chunked {
    #[inline]
    fn put(&mut self, bytes: &[u8]) {
        if self.buf.len() + bytes.len() > CHUNK {
            self.h.update(&self.buf);
            self.buf.clear();
        }
        self.buf.extend_from_slice(bytes);
    }
}
