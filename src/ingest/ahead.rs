//! Reading ahead: a reader run on a second thread while the calling thread parses, joined by
//! a bounded queue of byte pieces, so inflating gzip (or reading and hashing an MCAP file's
//! raw bytes) overlaps with parsing.
//!
//! At most [`QUEUE`] pieces of [`PIECE`] bytes wait between the two threads: memory stays
//! bounded whatever the stream, and a decoded-size limit enforced by the source (a
//! `Counted` under it) still stops a bomb at the limit plus that much. Everything the source
//! returns reaches the parser in order, errors included (the same `io::Error`, at the byte
//! where it happened), so parsing sees exactly the bytes and failures of a direct read.

use std::io::{self, Read};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

/// Bytes read from the source per piece.
const PIECE: usize = 256 * 1024;
/// Pieces that may wait for the parser (≈ 1 MiB ahead).
const QUEUE: usize = 4;

/// Runs `parse` on the bytes of `source`, which is read on a scoped second thread at most
/// [`QUEUE`] pieces ahead. When `parse` returns before the end (an error, a limit), the
/// reading thread stops at its next piece; this returns once it has.
pub(crate) fn read_ahead<S, T>(source: S, parse: impl FnOnce(&mut Ahead) -> T) -> T
where
    S: Read + Send,
{
    std::thread::scope(|scope| {
        let (tx, rx) = sync_channel(QUEUE);
        scope.spawn(move || produce(source, tx));
        let mut ahead = Ahead {
            rx,
            piece: Vec::new(),
            at: 0,
            ended: false,
        };
        let out = parse(&mut ahead);
        // Dropping the receiver fails the producer's next send, which ends it.
        drop(ahead);
        out
    })
}

/// Reads `source` piece by piece into the queue until its end, its first error (sent after
/// the bytes before it), or a closed queue (the parser is done).
fn produce<S: Read>(mut source: S, tx: SyncSender<io::Result<Vec<u8>>>) {
    loop {
        let mut piece = vec![0u8; PIECE];
        let (n, error) = fill(&mut source, &mut piece);
        piece.truncate(n);
        if n > 0 && tx.send(Ok(piece)).is_err() {
            return;
        }
        match error {
            Some(e) => {
                let _ = tx.send(Err(e));
                return;
            }
            None if n == 0 => return,
            None => {}
        }
    }
}

/// Reads until `buf` is full, the source ends or it fails (retrying interrupted reads): the
/// bytes read, and the error that stopped it, if one did. Also reads an upload's magic bytes.
pub(super) fn fill<S: Read>(source: &mut S, buf: &mut [u8]) -> (usize, Option<io::Error>) {
    let mut n = 0;
    while n < buf.len() {
        match source.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return (n, Some(e)),
        }
    }
    (n, None)
}

/// The parser's end of the queue: a `Read` over the pieces, in order, then the source's
/// error or its end.
pub(crate) struct Ahead {
    rx: Receiver<io::Result<Vec<u8>>>,
    piece: Vec<u8>,
    at: usize,
    ended: bool,
}

impl Read for Ahead {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        while self.at == self.piece.len() {
            if self.ended || out.is_empty() {
                return Ok(0);
            }
            match self.rx.recv() {
                Ok(Ok(piece)) => (self.piece, self.at) = (piece, 0),
                Ok(Err(e)) => {
                    self.ended = true;
                    return Err(e);
                }
                // The producer ended without an error: the end of the stream.
                Err(_) => self.ended = true,
            }
        }
        let n = out.len().min(self.piece.len() - self.at);
        out[..n].copy_from_slice(&self.piece[self.at..self.at + n]);
        self.at += n;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A source that yields `good` bytes (in odd-sized reads) and then fails.
    struct Failing {
        left: usize,
        next: u8,
    }

    impl Read for Failing {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            if self.left == 0 {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    "corrupt at the end",
                ));
            }
            let n = buf.len().min(self.left).min(7919);
            for b in &mut buf[..n] {
                *b = self.next;
                self.next = self.next.wrapping_add(1);
            }
            self.left -= n;
            Ok(n)
        }
    }

    /// Every byte arrives in order across piece boundaries, then the source's own error.
    #[test]
    fn bytes_then_the_error_arrive_in_order() {
        let good = 3 * PIECE + 12_345;
        let (bytes, err) = read_ahead(
            Failing {
                left: good,
                next: 0,
            },
            |r| {
                let mut v = Vec::new();
                let e = r.read_to_end(&mut v).unwrap_err();
                (v, e)
            },
        );
        assert_eq!(bytes.len(), good);
        assert!(bytes.iter().enumerate().all(|(i, &b)| b == i as u8));
        assert_eq!(err.kind(), io::ErrorKind::InvalidData);
        assert_eq!(err.to_string(), "corrupt at the end");
    }

    /// A parser that stops early ends the reading thread: an endless source is read at most
    /// the queue ahead, and `read_ahead` returns.
    #[test]
    fn an_early_stop_ends_an_endless_source() {
        let read = std::sync::atomic::AtomicUsize::new(0);
        struct Endless<'a>(&'a std::sync::atomic::AtomicUsize);
        impl Read for Endless<'_> {
            fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
                self.0
                    .fetch_add(buf.len(), std::sync::atomic::Ordering::Relaxed);
                Ok(buf.len())
            }
        }
        let first = read_ahead(Endless(&read), |r| {
            let mut b = [0u8; 10];
            r.read_exact(&mut b).map(|_| b.len())
        });
        assert_eq!(first.unwrap(), 10);
        let total = read.load(std::sync::atomic::Ordering::Relaxed);
        assert!(total <= (QUEUE + 3) * PIECE, "read {total} bytes ahead");
    }
}
