//! The protobuf wire format of a `/rollout/step` message, decoded by hand into reused
//! buffers: packed floats are copied four bytes at a time instead of one `Buf` call per
//! value, and nothing is allocated per message. It accepts what a conforming proto3 parser
//! accepts for `riskcert.rollout.v1.Step` ([`super::proto::Step`], which stays the schema and
//! the encoder): fields in any order, the last of a repeated scalar winning, repeated floats
//! packed or not (and both, appended in order), unknown fields of every wire type skipped
//! (groups included, to a nesting depth of [`MAX_GROUP_DEPTH`]).

/// The decoded fields of one step; `observation` and `action` keep their capacity across
/// messages.
#[derive(Debug, Default, Clone, PartialEq)]
pub(crate) struct WireStep {
    pub episode: u64,
    pub t: u64,
    pub observation: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// How deep unknown groups may nest before the message is refused (prost's recursion
/// limit is 100).
const MAX_GROUP_DEPTH: usize = 100;

const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;
const START_GROUP: u8 = 3;
const END_GROUP: u8 = 4;
const FIXED32: u8 = 5;

/// A cursor over one message's bytes.
struct Cursor<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn done(&self) -> bool {
        self.at >= self.data.len()
    }

    /// A base-128 varint of at most 10 bytes (the 10th may only carry the top bit).
    fn varint(&mut self) -> Result<u64, String> {
        let mut value = 0u64;
        for i in 0..10 {
            let Some(&byte) = self.data.get(self.at) else {
                return Err(format!("a varint runs past the end at byte {}", self.at));
            };
            self.at += 1;
            if i == 9 && byte > 1 {
                return Err(format!(
                    "a varint overflows 64 bits at byte {}",
                    self.at - 1
                ));
            }
            value |= u64::from(byte & 0x7f) << (7 * i);
            if byte < 0x80 {
                return Ok(value);
            }
        }
        Err(format!(
            "a varint is longer than 10 bytes at byte {}",
            self.at
        ))
    }

    fn bytes(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                format!(
                    "a field of {n} bytes at byte {} runs past the end ({} bytes)",
                    self.at,
                    self.data.len()
                )
            })?;
        let out = &self.data[self.at..end];
        self.at = end;
        Ok(out)
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let b = self.bytes(N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(b);
        Ok(out)
    }

    fn length_delimited(&mut self) -> Result<&'a [u8], String> {
        let n = self.varint()?;
        let n = usize::try_from(n).map_err(|_| format!("a length of {n} bytes"))?;
        self.bytes(n)
    }

    /// A tag: (field number, wire type).
    fn tag(&mut self) -> Result<(u64, u8), String> {
        let key = self.varint()?;
        let (field, wire) = (key >> 3, (key & 7) as u8);
        if field == 0 || field > u64::from(u32::MAX >> 3) {
            return Err(format!("field number {field} is out of range"));
        }
        Ok((field, wire))
    }

    /// Skips the value of an unknown field of wire type `wire` (a group up to its end tag).
    fn skip(&mut self, field: u64, wire: u8, depth: usize) -> Result<(), String> {
        match wire {
            VARINT => self.varint().map(drop),
            FIXED64 => self.bytes(8).map(drop),
            LEN => self.length_delimited().map(drop),
            FIXED32 => self.bytes(4).map(drop),
            START_GROUP => {
                if depth >= MAX_GROUP_DEPTH {
                    return Err(format!("groups nest deeper than {MAX_GROUP_DEPTH}"));
                }
                loop {
                    if self.done() {
                        return Err(format!("group {field} has no end tag"));
                    }
                    let (f, w) = self.tag()?;
                    if w == END_GROUP {
                        return if f == field {
                            Ok(())
                        } else {
                            Err(format!("group {field} ends with the end tag of {f}"))
                        };
                    }
                    self.skip(f, w, depth + 1)?;
                }
            }
            END_GROUP => Err(format!(
                "an end-group tag for field {field} outside a group"
            )),
            other => Err(format!("invalid wire type {other} (field {field})")),
        }
    }
}

/// The error for a known field carried with the wrong wire type.
fn wrong_wire(field: u64, name: &str, wire: u8, expected: &str) -> String {
    format!("field {field} ({name}) has wire type {wire}, expected {expected}")
}

/// Appends a repeated float field's value: a packed run (wire type 2, a multiple of 4
/// bytes) or one unpacked value (wire type 5).
fn floats(
    c: &mut Cursor<'_>,
    out: &mut Vec<f32>,
    field: u64,
    name: &str,
    wire: u8,
) -> Result<(), String> {
    match wire {
        LEN => {
            let b = c.length_delimited()?;
            if b.len() % 4 != 0 {
                return Err(format!(
                    "field {field} ({name}): a packed run of {} bytes is not a whole number of floats",
                    b.len()
                ));
            }
            out.extend(
                b.chunks_exact(4)
                    .map(|w| f32::from_le_bytes([w[0], w[1], w[2], w[3]])),
            );
            Ok(())
        }
        FIXED32 => {
            out.push(f32::from_le_bytes(c.fixed::<4>()?));
            Ok(())
        }
        _ => Err(wrong_wire(field, name, wire, "2 (packed) or 5")),
    }
}

impl WireStep {
    /// Decodes `data` into `self`, replacing every field (the buffers keep their capacity).
    pub(crate) fn decode(&mut self, data: &[u8]) -> Result<(), String> {
        self.episode = 0;
        self.t = 0;
        self.observation.clear();
        self.action.clear();
        self.reward = 0.0;
        self.terminated = false;
        self.truncated = false;
        let mut c = Cursor { data, at: 0 };
        while !c.done() {
            let (field, wire) = c.tag()?;
            let varint = |c: &mut Cursor<'_>, name: &str| {
                if wire == VARINT {
                    c.varint()
                } else {
                    Err(wrong_wire(field, name, wire, "0 (varint)"))
                }
            };
            match field {
                1 => self.episode = varint(&mut c, "episode")?,
                2 => self.t = varint(&mut c, "t")?,
                3 => floats(&mut c, &mut self.observation, field, "observation", wire)?,
                4 => floats(&mut c, &mut self.action, field, "action", wire)?,
                5 => {
                    if wire != FIXED64 {
                        return Err(wrong_wire(field, "reward", wire, "1 (fixed64)"));
                    }
                    self.reward = f64::from_le_bytes(c.fixed::<8>()?);
                }
                6 => self.terminated = varint(&mut c, "terminated")? != 0,
                7 => self.truncated = varint(&mut c, "truncated")? != 0,
                _ => c.skip(field, wire, 0)?,
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::proto::Step;
    use super::*;
    use prost::Message;

    /// A deterministic step with `k` observation values (xorshift over `seed`).
    fn step(seed: u64, k: usize) -> Step {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        Step {
            episode: next() >> (next() % 64),
            t: next() % 100_000,
            observation: (0..k)
                .map(|_| f32::from_bits(next() as u32 & 0x7f7f_ffff))
                .collect(),
            action: (0..k % 9)
                .map(|_| (next() % 2000) as f32 / 1000.0 - 1.0)
                .collect(),
            reward: f64::from_bits(next() & 0x7fef_ffff_ffff_ffff)
                * if next() % 2 == 0 { 1.0 } else { -1.0 },
            terminated: next() % 3 == 0,
            truncated: next() % 3 == 1,
        }
    }

    fn same(a: &WireStep, b: &Step) {
        assert_eq!((a.episode, a.t), (b.episode, b.t));
        assert_eq!(a.observation, b.observation);
        assert_eq!(a.action, b.action);
        assert_eq!(a.reward.to_bits(), b.reward.to_bits());
        assert_eq!((a.terminated, a.truncated), (b.terminated, b.truncated));
    }

    /// What prost encodes (packed floats, default fields omitted), this decodes to the same
    /// values, bit for bit, message after message into one reused `WireStep`.
    #[test]
    fn decodes_what_prost_encodes() {
        let mut w = WireStep::default();
        for seed in 0..300 {
            let s = step(seed, (seed % 40) as usize);
            w.decode(&s.encode_to_vec()).unwrap();
            same(&w, &s);
            assert_eq!(Step::decode(&s.encode_to_vec()[..]).unwrap(), s);
        }
    }

    /// The same bytes that prost itself accepts in other valid forms: unpacked floats, both
    /// forms mixed, fields out of order and repeated (the last scalar wins), unknown fields of
    /// every wire type (a nested group included), non-canonical varints; both decoders agree.
    #[test]
    fn accepts_every_valid_form_as_prost_does() {
        let mut m = Vec::new();
        // field 4 (action) unpacked: two fixed32 values.
        m.extend([0x25]);
        m.extend(1.5f32.to_le_bytes());
        m.extend([0x25]);
        m.extend((-2.0f32).to_le_bytes());
        // field 3 (observation) packed, then one unpacked value appended.
        m.extend([0x1a, 8]);
        m.extend(0.25f32.to_le_bytes());
        m.extend(4.0f32.to_le_bytes());
        m.extend([0x1d]);
        m.extend(9.0f32.to_le_bytes());
        // field 1 twice (the last wins), the second as a non-canonical 3-byte varint of 5.
        m.extend([0x08, 0x07, 0x08, 0x85, 0x80, 0x00]);
        // unknown fields: 20 varint, 21 fixed64, 22 bytes, 23 fixed32, 24 a group holding a group.
        m.extend([0xa0, 0x01, 0x96, 0x01]);
        m.extend([0xa9, 0x01]);
        m.extend([0u8; 8]);
        m.extend([0xb2, 0x01, 3, 1, 2, 3]);
        m.extend([0xbd, 0x01, 0, 0, 0, 0]);
        m.extend([0xc3, 0x01, 0xcb, 0x01, 0xcc, 0x01, 0xc4, 0x01]);
        // reward, terminated as a varint 2 (true), t.
        m.extend([0x29]);
        m.extend(0.125f64.to_le_bytes());
        m.extend([0x30, 0x02, 0x10, 0x2a]);
        let mut w = WireStep::default();
        w.decode(&m).unwrap();
        let p = Step::decode(&m[..]).unwrap();
        same(&w, &p);
        assert_eq!(w.observation, [0.25, 4.0, 9.0]);
        assert_eq!(w.action, [1.5, -2.0]);
        assert_eq!(
            (w.episode, w.t, w.terminated, w.truncated),
            (5, 42, true, false)
        );
    }

    /// The group-nesting limit: unknown groups nested `MAX_GROUP_DEPTH` deep are skipped (the
    /// fields after them still decode), one level deeper is refused by name, and a message of
    /// a million open groups fails at the limit instead of exhausting the stack.
    #[test]
    fn group_nesting_stops_at_its_limit() {
        let nested = |depth: usize, close: bool| {
            let mut m = Vec::new();
            for _ in 0..depth {
                m.extend([0xc3, 0x01]); // start group 24
            }
            if close {
                for _ in 0..depth {
                    m.extend([0xc4, 0x01]); // end group 24
                }
            }
            m.extend([0x10, 0x07]); // t = 7
            m
        };
        let mut w = WireStep::default();
        w.decode(&nested(MAX_GROUP_DEPTH, true)).unwrap();
        assert_eq!(w.t, 7);
        let err = w.decode(&nested(MAX_GROUP_DEPTH + 1, true)).unwrap_err();
        assert!(err.contains("nest deeper than 100"), "{err}");
        let err = w.decode(&nested(1_000_000, false)).unwrap_err();
        assert!(err.contains("nest deeper than 100"), "{err}");
    }

    /// Malformed messages are refused, each saying where, and prost refuses them too: a
    /// truncated varint or field, a packed run that is not whole floats, a known field with
    /// the wrong wire type, wire types 6 and 7, field 0, a group without its end.
    #[test]
    fn refuses_what_prost_refuses() {
        let cases: &[(&[u8], &str)] = &[
            (&[0x08, 0x80], "runs past the end"),
            (&[0x29, 1, 2, 3], "runs past the end"),
            (&[0x1a, 3, 0, 0, 0], "not a whole number of floats"),
            (&[0x1a, 9, 0, 0], "runs past the end"),
            (&[0x0d, 0, 0, 0, 0], "wire type 5, expected 0"),
            (&[0x2a, 0], "expected 1 (fixed64)"),
            (&[0x18, 1], "expected 2 (packed) or 5"),
            (&[0xa6, 0x01], "invalid wire type 6"),
            (&[0xa7, 0x01], "invalid wire type 7"),
            (&[0x00, 0x01], "field number 0"),
            (&[0xc3, 0x01, 0x08, 0x01], "no end tag"),
            (&[0xc3, 0x01, 0xcc, 0x01], "ends with the end tag of 25"),
            (
                &[
                    0x08, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x02,
                ],
                "overflows",
            ),
        ];
        let mut w = WireStep::default();
        for (bytes, want) in cases {
            let err = w.decode(bytes).unwrap_err();
            assert!(err.contains(want), "{bytes:?}: {err}");
            assert!(Step::decode(*bytes).is_err(), "prost accepts {bytes:?}");
        }
    }
}
