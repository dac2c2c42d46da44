//! The hot path's MessagePack by hand: a batch reply written straight into the outgoing buffer
//! (the same bytes `rmp_serde::to_vec_named` gives, with the same compact markers), and a
//! `step` request read without serde's buffering of the untagged `actions` field.
//!
//! The reader is only a fast path: it accepts the plain shape every client sends (a map of
//! `cmd`, `v`, `id`, `handle` and `actions` as `bin`, each at most once, nothing after it) and
//! answers `None` for anything else, which then goes through the serde decoders and gets their
//! exact answers and error messages.

use bytes::BufMut;

/// `nil`
pub(crate) fn put_nil(out: &mut impl BufMut) {
    out.put_u8(0xc0);
}

pub(crate) fn put_bool(out: &mut impl BufMut, v: bool) {
    out.put_u8(if v { 0xc3 } else { 0xc2 });
}

/// An unsigned integer in its smallest encoding (as `rmp::encode::write_uint`).
pub(crate) fn put_uint(out: &mut impl BufMut, v: u64) {
    if v < 128 {
        out.put_u8(v as u8);
    } else if v < 256 {
        out.put_u8(0xcc);
        out.put_u8(v as u8);
    } else if v < 65_536 {
        out.put_u8(0xcd);
        out.put_u16(v as u16);
    } else if v < 4_294_967_296 {
        out.put_u8(0xce);
        out.put_u32(v as u32);
    } else {
        out.put_u8(0xcf);
        out.put_u64(v);
    }
}

pub(crate) fn put_opt_uint(out: &mut impl BufMut, v: Option<u64>) {
    match v {
        Some(v) => put_uint(out, v),
        None => put_nil(out),
    }
}

/// A length in its format's smallest form: inside the marker (`fix`: its base and the
/// lengths below which it applies), else an 8-bit (where the format has one), 16- or 32-bit
/// length after its marker.
fn put_len(out: &mut impl BufMut, len: usize, fix: Option<(u8, usize)>, m8: Option<u8>, m16: u8, m32: u8) {
    match (fix, m8) {
        (Some((base, below)), _) if len < below => out.put_u8(base | len as u8),
        (_, Some(m)) if len < 256 => {
            out.put_u8(m);
            out.put_u8(len as u8);
        }
        _ if len < 65_536 => {
            out.put_u8(m16);
            out.put_u16(len as u16);
        }
        _ => {
            out.put_u8(m32);
            out.put_u32(len as u32);
        }
    }
}

pub(crate) fn put_str(out: &mut impl BufMut, s: &str) {
    put_len(out, s.len(), Some((0xa0, 32)), Some(0xd9), 0xda, 0xdb);
    out.put_slice(s.as_bytes());
}

/// The marker and length of a `bin` of `len` bytes (the bytes follow).
pub(crate) fn put_bin_header(out: &mut impl BufMut, len: usize) {
    put_len(out, len, None, Some(0xc4), 0xc5, 0xc6);
}

pub(crate) fn put_array_len(out: &mut impl BufMut, len: usize) {
    put_len(out, len, Some((0x90, 16)), None, 0xdc, 0xdd);
}

pub(crate) fn put_map_len(out: &mut impl BufMut, len: usize) {
    put_len(out, len, Some((0x80, 16)), None, 0xde, 0xdf);
}

/// A `step` request in its plain shape (see the module docs).
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct StepRequest<'a> {
    pub(crate) v: Option<u32>,
    pub(crate) id: Option<u64>,
    pub(crate) handle: u64,
    /// The `bin` of int32 LE actions, as sent (its length is not checked here).
    pub(crate) actions: &'a [u8],
}

struct Reader<'a> {
    buf: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if self.buf.len() < n {
            return None;
        }
        let (head, rest) = self.buf.split_at(n);
        self.buf = rest;
        Some(head)
    }
    fn u8(&mut self) -> Option<u8> {
        Some(self.take(1)?[0])
    }
    fn be(&mut self, n: usize) -> Option<u64> {
        Some(self.take(n)?.iter().fold(0u64, |acc, &b| (acc << 8) | b as u64))
    }
    fn map_len(&mut self) -> Option<usize> {
        match self.u8()? {
            m @ 0x80..=0x8f => Some((m & 0x0f) as usize),
            0xde => Some(self.be(2)? as usize),
            0xdf => Some(self.be(4)? as usize),
            _ => None,
        }
    }
    fn str(&mut self) -> Option<&'a [u8]> {
        let len = match self.u8()? {
            m @ 0xa0..=0xbf => (m & 0x1f) as usize,
            0xd9 => self.be(1)? as usize,
            0xda => self.be(2)? as usize,
            0xdb => self.be(4)? as usize,
            _ => return None,
        };
        self.take(len)
    }
    fn bin(&mut self) -> Option<&'a [u8]> {
        let len = match self.u8()? {
            0xc4 => self.be(1)? as usize,
            0xc5 => self.be(2)? as usize,
            0xc6 => self.be(4)? as usize,
            _ => return None,
        };
        self.take(len)
    }
    /// An unsigned integer (unsigned markers only).
    fn uint(&mut self) -> Option<u64> {
        match self.u8()? {
            m @ 0x00..=0x7f => Some(m as u64),
            0xcc => self.be(1),
            0xcd => self.be(2),
            0xce => self.be(4),
            0xcf => self.be(8),
            _ => None,
        }
    }
    /// `nil` or an unsigned integer.
    fn opt_uint(&mut self) -> Option<Option<u64>> {
        if self.buf.first() == Some(&0xc0) {
            self.buf = &self.buf[1..];
            return Some(None);
        }
        self.uint().map(Some)
    }
}

/// Reads a `step` request in its plain shape; `None` for anything else (including requests
/// that are not `step`), which the serde path then answers.
pub(crate) fn read_step(payload: &[u8]) -> Option<StepRequest<'_>> {
    let mut r = Reader { buf: payload };
    let n = r.map_len()?;
    if n > 5 {
        return None;
    }
    let (mut cmd, mut v, mut id, mut handle, mut actions) = (false, None, None, None, None);
    for _ in 0..n {
        match r.str()? {
            b"cmd" if !cmd => {
                if r.str()? != b"step" {
                    return None;
                }
                cmd = true;
            }
            b"v" if v.is_none() => {
                let value = match r.opt_uint()? {
                    Some(x) => Some(u32::try_from(x).ok()?),
                    None => None,
                };
                v = Some(value);
            }
            b"id" if id.is_none() => id = Some(r.opt_uint()?),
            b"handle" if handle.is_none() => handle = Some(r.uint()?),
            b"actions" if actions.is_none() => actions = Some(r.bin()?),
            _ => return None,
        }
    }
    if !cmd || !r.buf.is_empty() {
        return None;
    }
    Some(StepRequest { v: v.flatten(), id: id.flatten(), handle: handle?, actions: actions? })
}

/// Why [`check_shape`] refused a request.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub(crate) enum ShapeError {
    #[error("a request is one MessagePack map with a string field 'cmd': {0}")]
    Malformed(&'static str),
    #[error("a request holds at most {max} MessagePack values (send actions as bin)")]
    TooManyValues { max: usize },
}

/// Walks a request's MessagePack without decoding it and refuses what serde would otherwise
/// accept or allocate for: map keys and `cmd` that are not `str` (bin, integers), more than
/// `max_values` values in all, nesting deeper than 16, a container announcing more elements than
/// bytes remain. After it, what decoding allocates is bounded by the message's size plus a
/// constant per value.
pub(crate) fn check_shape(payload: &[u8], max_values: usize) -> Result<(), ShapeError> {
    use ShapeError::Malformed;
    const MAX_DEPTH: usize = 16;
    struct Open {
        /// Values still to come in this container (a map's keys and values both count).
        left: usize,
        map: bool,
    }
    let mut r = Reader { buf: payload };
    if !matches!(payload.first(), Some(0x80..=0x8f | 0xde | 0xdf)) {
        return Err(Malformed("the payload is not a MessagePack map"));
    }
    let mut stack: Vec<Open> = Vec::with_capacity(MAX_DEPTH);
    let mut values = 0usize;
    // The next value is the top-level map's `cmd`.
    let mut cmd_next = false;
    loop {
        let (is_key, top_level) = match stack.last() {
            Some(o) => (o.map && o.left % 2 == 0, stack.len() == 1),
            None if values == 0 => (false, false),
            None => break,
        };
        if let Some(o) = stack.last_mut() {
            o.left -= 1;
        }
        values += 1;
        if values > max_values {
            return Err(ShapeError::TooManyValues { max: max_values });
        }
        let marker = r.u8().ok_or(Malformed("the message ends inside a value"))?;
        let is_str = matches!(marker, 0xa0..=0xbf | 0xd9..=0xdb);
        if is_key && !is_str {
            return Err(Malformed("map keys must be MessagePack str"));
        }
        if std::mem::take(&mut cmd_next) && !is_str {
            return Err(Malformed("'cmd' must be a MessagePack str"));
        }
        let len = |r: &mut Reader, n: usize| r.be(n).map(|v| v as usize).ok_or(Malformed("truncated length"));
        // (bytes to skip, elements of a container opened, is a map)
        let (skip, open): (usize, Option<(usize, bool)>) = match marker {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, None),
            0x80..=0x8f => (0, Some(((marker & 0x0f) as usize, true))),
            0x90..=0x9f => (0, Some(((marker & 0x0f) as usize, false))),
            0xa0..=0xbf => ((marker & 0x1f) as usize, None),
            0xc4 | 0xd9 => (len(&mut r, 1)?, None),
            0xc5 | 0xda => (len(&mut r, 2)?, None),
            0xc6 | 0xdb => (len(&mut r, 4)?, None),
            0xc7 => (len(&mut r, 1)? + 1, None),
            0xc8 => (len(&mut r, 2)? + 1, None),
            0xc9 => (len(&mut r, 4)? + 1, None),
            0xca => (4, None),
            0xcb => (8, None),
            0xcc | 0xd0 => (1, None),
            0xcd | 0xd1 => (2, None),
            0xce | 0xd2 => (4, None),
            0xcf | 0xd3 => (8, None),
            0xd4 => (2, None),
            0xd5 => (3, None),
            0xd6 => (5, None),
            0xd7 => (9, None),
            0xd8 => (17, None),
            0xdc => (0, Some((len(&mut r, 2)?, false))),
            0xdd => (0, Some((len(&mut r, 4)?, false))),
            0xde => (0, Some((len(&mut r, 2)?, true))),
            0xdf => (0, Some((len(&mut r, 4)?, true))),
            0xc1 => return Err(Malformed("0xc1 is not MessagePack")),
        };
        let bytes = r.take(skip).ok_or(Malformed("the message ends inside a value"))?;
        if is_key && top_level && bytes == b"cmd" {
            cmd_next = true;
        }
        if let Some((n, map)) = open {
            let elements = if map { n.checked_mul(2).ok_or(Malformed("a map too long"))? } else { n };
            // Every element takes at least one byte.
            if elements > r.buf.len() {
                return Err(Malformed("a container announces more elements than the message holds"));
            }
            if elements > 0 {
                if stack.len() == MAX_DEPTH {
                    return Err(Malformed("nested deeper than 16"));
                }
                stack.push(Open { left: elements, map });
            }
        }
        while stack.last().is_some_and(|o| o.left == 0) {
            stack.pop();
        }
        if stack.is_empty() {
            break;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use junction_protocol::{encode, Actions, Step};
    use serde_bytes::ByteBuf;

    fn step(v: Option<u32>, id: Option<u64>, handle: u64, actions: Actions) -> Vec<u8> {
        encode(&Step { cmd: "step".into(), v, id, handle, actions })
    }

    #[test]
    fn reads_what_clients_send() {
        for (v, id, handle) in [(None, None, 1), (Some(1), Some(7), 300), (Some(1), Some(1 << 40), u64::MAX)]
        {
            let raw = step(v, id, handle, Actions::Bytes(ByteBuf::from(vec![1, 0, 0, 0])));
            let got = read_step(&raw).expect("plain step");
            assert_eq!(got, StepRequest { v, id, handle, actions: &[1, 0, 0, 0] });
        }
        // As Python's msgpack writes it: only some fields, any order.
        let mut raw = vec![0x83];
        raw.extend_from_slice(b"\xa7actions\xc4\x00\xa6handle\x05\xa3cmd\xa4step");
        assert_eq!(read_step(&raw), Some(StepRequest { v: None, id: None, handle: 5, actions: &[] }));
    }

    #[test]
    fn leaves_everything_else_to_serde() {
        let list = step(None, None, 1, Actions::List(vec![0]));
        assert_eq!(read_step(&list), None);
        let mut trailing = step(None, None, 1, Actions::Bytes(ByteBuf::from(vec![0; 4])));
        trailing.push(0xc0);
        assert_eq!(read_step(&trailing), None);
        let hello = encode(&junction_protocol::Bare { cmd: "hello".into(), v: None, id: None });
        assert_eq!(read_step(&hello), None);
        // A duplicated key, an unknown key, a signed integer, a v beyond u32, a missing field.
        let dup = b"\x84\xa3cmd\xa4step\xa6handle\x01\xa6handle\x01\xa7actions\xc4\x00";
        let unknown = b"\x84\xa3cmd\xa4step\xa6handle\x01\xa1x\x01\xa7actions\xc4\x00";
        let signed = b"\x83\xa3cmd\xa4step\xa6handle\xd0\x01\xa7actions\xc4\x00";
        let big_v =
            b"\x84\xa3cmd\xa4step\xa1v\xcf\x00\x00\x00\x01\x00\x00\x00\x00\xa6handle\x01\xa7actions\xc4\x00";
        let missing = b"\x82\xa3cmd\xa4step\xa6handle\x01";
        let short = b"\x83\xa3cmd\xa4step\xa6handle\x01\xa7actions\xc4\x09";
        for raw in [&dup[..], unknown, signed, big_v, missing, short, b"", b"\x80"] {
            assert_eq!(read_step(raw), None, "{raw:?}");
        }
    }

    #[test]
    fn shape_checks_keys_counts_and_lengths() {
        let ok = encode(&junction_protocol::Bare { cmd: "hello".into(), v: Some(1), id: Some(3) });
        assert_eq!(check_shape(&ok, 100), Ok(()));
        let list = step(None, None, 1, Actions::List(vec![0; 50]));
        assert_eq!(check_shape(&list, 100), Ok(()));
        assert_eq!(check_shape(&list, 20), Err(ShapeError::TooManyValues { max: 20 }));
        // {b"cmd": "hello"}: a bin key; {"cmd": b"hello"}: a bin cmd.
        assert!(check_shape(b"\x81\xc4\x03cmd\xa5hello", 100).is_err());
        assert!(check_shape(b"\x81\xa3cmd\xc4\x05hello", 100).is_err());
        // An array announcing 2^32 - 1 elements in a few bytes; a map nested 17 deep.
        assert!(check_shape(b"\x81\xa3cmd\xdd\xff\xff\xff\xff\x00", 100).is_err());
        let mut deep = b"\x81\xa3cmd\xa4make\x00".to_vec();
        deep[0] = 0x82;
        deep.truncate(10);
        deep.extend_from_slice(b"\xa1x");
        for _ in 0..17 {
            deep.extend_from_slice(b"\x81\xa1x");
        }
        deep.push(0);
        assert!(check_shape(&deep, 1000).is_err());
        // Trailing bytes and truncation are left to the decoder / caught here.
        assert!(check_shape(b"\x81\xa3cmd\xa5hel", 100).is_err());
    }

    #[test]
    fn writes_what_rmp_serde_writes() {
        for v in [0u64, 1, 127, 128, 255, 256, 65_535, 65_536, u32::MAX as u64, 1 << 32, u64::MAX] {
            let mut out = Vec::new();
            put_uint(&mut out, v);
            assert_eq!(out, rmp_serde::to_vec(&v).unwrap(), "{v}");
        }
        for len in [0usize, 15, 16, 31, 32, 255, 256, 65_535, 65_536] {
            let s = "x".repeat(len);
            let mut out = Vec::new();
            put_str(&mut out, &s);
            assert_eq!(out, rmp_serde::to_vec(&s).unwrap(), "str {len}");
            let b = ByteBuf::from(vec![7u8; len]);
            let mut out = Vec::new();
            put_bin_header(&mut out, len);
            out.extend_from_slice(&b);
            assert_eq!(out, rmp_serde::to_vec(&b).unwrap(), "bin {len}");
            let a = vec![1u8; len];
            let mut out = Vec::new();
            put_array_len(&mut out, len);
            out.extend_from_slice(&a);
            assert_eq!(out, rmp_serde::to_vec(&a).unwrap(), "array {len}");
            let m: std::collections::BTreeMap<u32, u8> = (0..len as u32).map(|k| (k, 0)).collect();
            let mut out = Vec::new();
            put_map_len(&mut out, len);
            for k in 0..len as u64 {
                put_uint(&mut out, k);
                put_uint(&mut out, 0);
            }
            assert_eq!(out, rmp_serde::to_vec(&m).unwrap(), "map {len}");
        }
        let mut out = Vec::new();
        put_bool(&mut out, true);
        put_bool(&mut out, false);
        put_opt_uint(&mut out, None);
        assert_eq!(out, rmp_serde::to_vec(&(true, false, None::<u64>)).unwrap()[1..]);
    }
}
