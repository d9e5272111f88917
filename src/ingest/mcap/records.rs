//! Bounds-checked parsers for the few MCAP records the reader interprets (Schema, Channel,
//! Message, Metadata).
//!
//! `mcap::parse_record` is not used on upload bytes: its string and byte-array fields
//! reserve the length the file declares before checking it against the record, so a
//! 30-byte record could ask for 4 GiB. Here every length is checked against the bytes left
//! in the record first, and strings and payloads are borrowed, not copied.

use std::collections::HashSet;

/// A cursor over one record body.
struct Cur<'a> {
    buf: &'a [u8],
    pos: usize,
    record: &'static str,
}

impl<'a> Cur<'a> {
    fn new(buf: &'a [u8], record: &'static str) -> Self {
        Cur {
            buf,
            pos: 0,
            record,
        }
    }

    fn left(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn bytes(&mut self, n: usize, field: &str) -> Result<&'a [u8], String> {
        if n > self.left() {
            return Err(format!(
                "the {} record's `{field}` needs {n} bytes but only {} are left in the record",
                self.record,
                self.left()
            ));
        }
        let out = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    fn array<const N: usize>(&mut self, field: &str) -> Result<[u8; N], String> {
        let b = self.bytes(N, field)?;
        let mut out = [0u8; N];
        out.copy_from_slice(b);
        Ok(out)
    }

    fn u16(&mut self, field: &str) -> Result<u16, String> {
        self.array::<2>(field).map(u16::from_le_bytes)
    }

    fn u32(&mut self, field: &str) -> Result<u32, String> {
        self.array::<4>(field).map(u32::from_le_bytes)
    }

    fn u64(&mut self, field: &str) -> Result<u64, String> {
        self.array::<8>(field).map(u64::from_le_bytes)
    }

    /// A `uint32` length followed by that many bytes.
    fn prefixed(&mut self, field: &str) -> Result<&'a [u8], String> {
        let n = self.u32(field)? as usize;
        self.bytes(n, field)
    }

    /// A `uint32`-length-prefixed UTF-8 string.
    fn string(&mut self, field: &str) -> Result<&'a str, String> {
        let b = self.prefixed(field)?;
        std::str::from_utf8(b)
            .map_err(|e| format!("the {} record's `{field}` is not UTF-8 ({e})", self.record))
    }

    /// A `Map<string, string>`: a `uint32` byte length, then key/value strings, in file
    /// order; a key given twice is an error. (Repeats are found with a hash set: comparing
    /// each key with those before it took 63 s for an 8 MB map of short keys.)
    fn string_map(&mut self, field: &str) -> Result<Vec<(&'a str, &'a str)>, String> {
        let body = self.prefixed(field)?;
        let mut inner = Cur::new(body, self.record);
        let mut out: Vec<(&'a str, &'a str)> = Vec::new();
        let mut seen: HashSet<&'a str> = HashSet::new();
        while inner.left() > 0 {
            let k = inner.string(field)?;
            let v = inner.string(field)?;
            if !seen.insert(k) {
                return Err(format!(
                    "the {} record's `{field}` has the key `{}` twice",
                    self.record,
                    k.chars().take(64).collect::<String>()
                ));
            }
            out.push((k, v));
        }
        Ok(out)
    }
}

/// A Schema record.
pub(crate) struct SchemaRec<'a> {
    pub id: u16,
    pub name: &'a str,
    pub encoding: &'a str,
    pub data: &'a [u8],
}

/// Parses a Schema record body.
pub(crate) fn schema(body: &[u8]) -> Result<SchemaRec<'_>, String> {
    let mut c = Cur::new(body, "Schema");
    Ok(SchemaRec {
        id: c.u16("id")?,
        name: c.string("name")?,
        encoding: c.string("encoding")?,
        data: c.prefixed("data")?,
    })
}

/// A Channel record (its metadata map is checked but not kept).
pub(crate) struct ChannelRec<'a> {
    pub id: u16,
    pub schema_id: u16,
    pub topic: &'a str,
    pub message_encoding: &'a str,
}

/// Parses a Channel record body.
pub(crate) fn channel(body: &[u8]) -> Result<ChannelRec<'_>, String> {
    let mut c = Cur::new(body, "Channel");
    let rec = ChannelRec {
        id: c.u16("id")?,
        schema_id: c.u16("schema_id")?,
        topic: c.string("topic")?,
        message_encoding: c.string("message_encoding")?,
    };
    c.string_map("metadata")?;
    Ok(rec)
}

/// A Message record: the header fields the reader uses and the payload.
pub(crate) struct MessageRec<'a> {
    pub channel_id: u16,
    pub data: &'a [u8],
}

/// Parses a Message record body (`channel_id`, `sequence`, `log_time`, `publish_time`, data).
pub(crate) fn message(body: &[u8]) -> Result<MessageRec<'_>, String> {
    let mut c = Cur::new(body, "Message");
    let channel_id = c.u16("channel_id")?;
    c.u32("sequence")?;
    c.u64("log_time")?;
    c.u64("publish_time")?;
    Ok(MessageRec {
        channel_id,
        data: &body[c.pos..],
    })
}

/// A Metadata record.
pub(crate) struct MetadataRec<'a> {
    pub name: &'a str,
    pub entries: Vec<(&'a str, &'a str)>,
}

/// Parses a Metadata record body.
pub(crate) fn metadata(body: &[u8]) -> Result<MetadataRec<'_>, String> {
    let mut c = Cur::new(body, "Metadata");
    Ok(MetadataRec {
        name: c.string("name")?,
        entries: c.string_map("metadata")?,
    })
}
