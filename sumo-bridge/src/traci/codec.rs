//! The pure byte layer: [`Writer`], [`Reader`], message framing and status parsing
//! (subscription blocks are in [`super::subscription`]). No sockets here (framing reads
//! from any [`Read`]), so everything is tested against byte fixtures.
//!
//! Wire facts (TRACI.md): a message is an `i32` total length (including those 4 bytes)
//! followed by commands; a command is `[u8 L][u8 id][content]` with L = content + 2, or,
//! when that does not fit a byte, `[00][i32 L][u8 id][content]` with L = content + 6.

use std::borrow::Cow;
use std::io::{self, Read};

use super::constants::{status, types};
use super::value::{Color, Value};
use super::{Result, TraciError};

/// Largest message we send or accept (64 MiB).
pub const MAX_MESSAGE_LEN: usize = 64 * 1024 * 1024;

/// Deepest COMPOUND nesting we decode (guards the stack against hostile input).
const MAX_DEPTH: usize = 16;

/// Appends big-endian TraCI data to a reusable buffer.
#[derive(Debug, Default, Clone)]
pub struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    /// An empty writer.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty writer with room for `capacity` bytes.
    pub fn with_capacity(capacity: usize) -> Self {
        Writer {
            buf: Vec::with_capacity(capacity),
        }
    }

    /// Forget the contents, keep the allocation.
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// The bytes written so far.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf
    }

    /// The bytes written so far, by value.
    pub fn into_bytes(self) -> Vec<u8> {
        self.buf
    }

    /// Number of bytes written.
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// True when nothing has been written.
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Raw bytes, as given.
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.buf.extend_from_slice(b);
        self
    }

    /// Raw u8.
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    /// Raw i8.
    pub fn i8(&mut self, v: i8) -> &mut Self {
        self.buf.extend_from_slice(&v.to_be_bytes());
        self
    }

    /// Raw big-endian i32.
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.buf.extend_from_slice(&v.to_be_bytes());
        self
    }

    /// Raw big-endian f64.
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.buf.extend_from_slice(&v.to_be_bytes());
        self
    }

    /// Raw length-prefixed string (no type byte).
    pub fn string(&mut self, s: &str) -> &mut Self {
        // A string too long for an i32 cannot fit a message; `finish_message` rejects it.
        self.i32(i32::try_from(s.len()).unwrap_or(i32::MAX));
        self.buf.extend_from_slice(s.as_bytes());
        self
    }

    /// Raw count-prefixed list of strings (no type byte).
    pub fn string_list<S: AsRef<str>>(&mut self, items: &[S]) -> &mut Self {
        self.i32(i32::try_from(items.len()).unwrap_or(i32::MAX));
        for s in items {
            self.string(s.as_ref());
        }
        self
    }

    /// Typed UBYTE.
    pub fn typed_u8(&mut self, v: u8) -> &mut Self {
        self.u8(types::UBYTE).u8(v)
    }

    /// Typed BYTE.
    pub fn typed_i8(&mut self, v: i8) -> &mut Self {
        self.u8(types::BYTE).i8(v)
    }

    /// Typed INTEGER.
    pub fn typed_i32(&mut self, v: i32) -> &mut Self {
        self.u8(types::INTEGER).i32(v)
    }

    /// Typed DOUBLE.
    pub fn typed_f64(&mut self, v: f64) -> &mut Self {
        self.u8(types::DOUBLE).f64(v)
    }

    /// Typed STRING.
    pub fn typed_string(&mut self, s: &str) -> &mut Self {
        self.u8(types::STRING).string(s)
    }

    /// Typed STRINGLIST.
    pub fn typed_string_list<S: AsRef<str>>(&mut self, items: &[S]) -> &mut Self {
        self.u8(types::STRINGLIST).string_list(items)
    }

    /// Typed COLOR.
    pub fn typed_color(&mut self, c: Color) -> &mut Self {
        self.u8(types::COLOR).u8(c.r).u8(c.g).u8(c.b).u8(c.a)
    }

    /// COMPOUND header: type byte and item count; the caller writes `count` typed items.
    pub fn compound(&mut self, count: i32) -> &mut Self {
        self.u8(types::COMPOUND).i32(count)
    }

    /// Any typed value.
    pub fn value(&mut self, v: &Value) -> &mut Self {
        match v {
            Value::Position2D(x, y) => self.u8(types::POSITION_2D).f64(*x).f64(*y),
            Value::Position3D(x, y, z) => self.u8(types::POSITION_3D).f64(*x).f64(*y).f64(*z),
            Value::UByte(b) => self.typed_u8(*b),
            Value::Byte(b) => self.typed_i8(*b),
            Value::Int(i) => self.typed_i32(*i),
            Value::Double(d) => self.typed_f64(*d),
            Value::String(s) => self.typed_string(s),
            Value::StringList(l) => self.typed_string_list(l),
            Value::Compound(items) => {
                self.compound(i32::try_from(items.len()).unwrap_or(i32::MAX));
                for item in items {
                    self.value(item);
                }
                self
            }
            Value::DoubleList(l) => {
                self.u8(types::DOUBLELIST)
                    .i32(i32::try_from(l.len()).unwrap_or(i32::MAX));
                for d in l {
                    self.f64(*d);
                }
                self
            }
            Value::Color(c) => self.typed_color(*c),
        }
    }

    /// One command: `body` writes the content; the header is short when content + 2
    /// fits a byte, else extended. No allocation beyond the buffer's growth.
    pub fn command(&mut self, id: u8, body: impl FnOnce(&mut Writer)) -> &mut Self {
        let start = self.buf.len();
        // Room for the extended header `[00][i32 L][id]`; shrunk to `[L][id]` if it fits.
        self.buf.extend_from_slice(&[0, 0, 0, 0, 0, id]);
        body(self);
        let content = self.buf.len() - start - 6;
        if content + 2 <= 255 {
            self.buf.copy_within(start + 6.., start + 2);
            self.buf.truncate(start + 2 + content);
            self.buf[start] = (content + 2) as u8;
            self.buf[start + 1] = id;
        } else {
            let total = i32::try_from(content + 6).unwrap_or(i32::MAX);
            self.buf[start + 1..start + 5].copy_from_slice(&total.to_be_bytes());
        }
        self
    }

    /// Start a message: writes a length placeholder; returns where it is.
    pub fn begin_message(&mut self) -> usize {
        let start = self.buf.len();
        self.buf.extend_from_slice(&[0; 4]);
        start
    }

    /// Finish the message begun at `start` by filling in its length.
    pub fn finish_message(&mut self, start: usize) -> Result<()> {
        let len = self.buf.len() - start;
        if len > MAX_MESSAGE_LEN {
            return Err(TraciError::Oversized {
                len: len as i64,
                max: MAX_MESSAGE_LEN,
            });
        }
        self.buf[start..start + 4].copy_from_slice(&(len as i32).to_be_bytes());
        Ok(())
    }
}

/// Frame commands, each given as (command id, content), into one message.
pub fn encode_message<'a>(commands: impl IntoIterator<Item = (u8, &'a [u8])>) -> Result<Vec<u8>> {
    let mut w = Writer::new();
    let start = w.begin_message();
    for (id, content) in commands {
        w.command(id, |w| {
            w.bytes(content);
        });
    }
    w.finish_message(start)?;
    Ok(w.into_bytes())
}

/// Read one message from `r` into `body` (cleared first; its allocation is reused):
/// the bytes after the 4-byte length. A length outside 4..=64 MiB is refused before
/// anything is allocated; a peer that closes mid-message gives `Truncated`, one that
/// closes before the first byte gives `Closed`.
pub fn read_message<R: Read + ?Sized>(r: &mut R, body: &mut Vec<u8>) -> Result<()> {
    body.clear();
    let mut len_bytes = [0u8; 4];
    let got = read_full(r, &mut len_bytes)?;
    if got == 0 {
        return Err(TraciError::Closed);
    }
    if got < 4 {
        return Err(TraciError::Truncated {
            needed: 4,
            available: got,
        });
    }
    let len = i32::from_be_bytes(len_bytes);
    let ulen = usize::try_from(len).unwrap_or(0);
    if !(4..=MAX_MESSAGE_LEN).contains(&ulen) {
        return Err(TraciError::Oversized {
            len: i64::from(len),
            max: MAX_MESSAGE_LEN,
        });
    }
    let want = ulen - 4;
    let res = r.take(want as u64).read_to_end(body);
    if let Err(e) = res {
        return Err(map_io(e, "reading a TraCI message"));
    }
    if body.len() < want {
        return Err(TraciError::Truncated {
            needed: ulen,
            available: 4 + body.len(),
        });
    }
    Ok(())
}

/// Fill `buf` as far as the peer allows; returns the bytes read (short only at EOF).
fn read_full<R: Read + ?Sized>(r: &mut R, buf: &mut [u8]) -> Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(map_io(e, "reading a TraCI message length")),
        }
    }
    Ok(filled)
}

/// Map a socket error: timeouts to `Timeout`, resets and broken pipes to `Closed`.
pub(crate) fn map_io(e: io::Error, context: &str) -> TraciError {
    match e.kind() {
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => TraciError::Timeout,
        io::ErrorKind::ConnectionReset
        | io::ErrorKind::ConnectionAborted
        | io::ErrorKind::BrokenPipe
        | io::ErrorKind::UnexpectedEof => TraciError::Closed,
        _ => TraciError::io(context, e),
    }
}

/// A command status: `[len][command id][u8 result][string description]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status<'a> {
    /// The command it answers.
    pub command: u8,
    /// 0x00 OK, 0x01 not implemented, 0xFF error.
    pub code: u8,
    /// SUMO's description (empty on success).
    pub description: Cow<'a, str>,
}

impl Status<'_> {
    /// Ok for an OK status answering `expected`; `Malformed` if it answers another
    /// command; `Status` (naming `object`) for a non-OK one.
    pub fn check(&self, expected: u8, object: &str) -> Result<()> {
        if self.command != expected {
            return Err(TraciError::Malformed(format!(
                "status answers command 0x{:02x}, expected 0x{expected:02x}",
                self.command
            )));
        }
        if self.code != status::OK {
            return Err(TraciError::Status {
                command: self.command,
                code: self.code,
                description: self.description.clone().into_owned(),
                object: object.to_owned(),
            });
        }
        Ok(())
    }
}

/// A bounds-checked cursor over received bytes. Every read returns `Result`.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// A reader at the start of `buf`.
    pub fn new(buf: &'a [u8]) -> Self {
        Reader { buf, pos: 0 }
    }

    /// Bytes left.
    pub fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }

    /// True when everything has been read.
    pub fn is_empty(&self) -> bool {
        self.remaining() == 0
    }

    /// Bytes consumed so far.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// The next `n` bytes.
    pub fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let available = self.remaining();
        let out = self
            .pos
            .checked_add(n)
            .and_then(|end| self.buf.get(self.pos..end))
            .ok_or(TraciError::Truncated {
                needed: n,
                available,
            })?;
        self.pos += n;
        Ok(out)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    /// Raw u8.
    pub fn u8(&mut self) -> Result<u8> {
        Ok(u8::from_be_bytes(self.array()?))
    }

    /// Raw i8.
    pub fn i8(&mut self) -> Result<i8> {
        Ok(i8::from_be_bytes(self.array()?))
    }

    /// Raw big-endian i32.
    pub fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_be_bytes(self.array()?))
    }

    /// Raw big-endian f64.
    pub fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_be_bytes(self.array()?))
    }

    /// An i32 count of items each at least `min_item` bytes long: refused when negative
    /// or when that many items cannot fit in what is left.
    pub fn count(&mut self, min_item: usize) -> Result<usize> {
        let n = self.i32()?;
        let max = self.remaining() / min_item.max(1);
        match usize::try_from(n) {
            Ok(u) if u <= max => Ok(u),
            _ => Err(TraciError::Oversized {
                len: i64::from(n),
                max,
            }),
        }
    }

    fn string_bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.count(1)?;
        self.take(n)
    }

    /// Raw length-prefixed UTF-8 string, borrowed.
    pub fn string(&mut self) -> Result<&'a str> {
        let bytes = self.string_bytes()?;
        std::str::from_utf8(bytes)
            .map_err(|e| TraciError::Malformed(format!("string is not UTF-8: {e}")))
    }

    /// Raw length-prefixed string, owned.
    pub fn string_owned(&mut self) -> Result<String> {
        self.string().map(str::to_owned)
    }

    /// Raw string list.
    pub fn string_list(&mut self) -> Result<Vec<String>> {
        let n = self.count(4)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            out.push(self.string_owned()?);
        }
        Ok(out)
    }

    /// A typed value: type byte, then the value.
    pub fn value(&mut self) -> Result<Value> {
        self.value_at(0)
    }

    /// A value whose type byte was already read.
    pub fn value_of(&mut self, type_id: u8) -> Result<Value> {
        self.value_of_at(type_id, 0)
    }

    fn value_at(&mut self, depth: usize) -> Result<Value> {
        let t = self.u8()?;
        self.value_of_at(t, depth)
    }

    fn value_of_at(&mut self, type_id: u8, depth: usize) -> Result<Value> {
        Ok(match type_id {
            types::POSITION_2D => Value::Position2D(self.f64()?, self.f64()?),
            types::POSITION_3D => Value::Position3D(self.f64()?, self.f64()?, self.f64()?),
            types::UBYTE => Value::UByte(self.u8()?),
            types::BYTE => Value::Byte(self.i8()?),
            types::INTEGER => Value::Int(self.i32()?),
            types::DOUBLE => Value::Double(self.f64()?),
            types::STRING => Value::String(self.string_owned()?),
            types::STRINGLIST => Value::StringList(self.string_list()?),
            types::COMPOUND => {
                if depth >= MAX_DEPTH {
                    return Err(TraciError::Malformed(format!(
                        "COMPOUND nested deeper than {MAX_DEPTH}"
                    )));
                }
                // Each item is at least a type byte and a one-byte value.
                let n = self.count(2)?;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.value_at(depth + 1)?);
                }
                Value::Compound(items)
            }
            types::DOUBLELIST => {
                let n = self.count(8)?;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.f64()?);
                }
                Value::DoubleList(items)
            }
            types::COLOR => {
                let [r, g, b, a] = self.array()?;
                Value::Color(Color { r, g, b, a })
            }
            other => {
                return Err(TraciError::Malformed(format!(
                    "unknown type id 0x{other:02x} at byte {}",
                    self.pos.saturating_sub(1)
                )))
            }
        })
    }

    /// A command: decodes the length ("u8; if 0 read i32"), reads the id, and returns
    /// it with a reader over exactly its content (this reader moves past it).
    pub fn command(&mut self) -> Result<(u8, Reader<'a>)> {
        let short = self.u8()?;
        let content = if short == 0 {
            let long = self.i32()?;
            match usize::try_from(long) {
                Ok(l) if l >= 6 => l - 6,
                _ => {
                    return Err(TraciError::Malformed(format!(
                        "extended command length {long} (must be at least 6)"
                    )))
                }
            }
        } else if short < 2 {
            return Err(TraciError::Malformed(format!(
                "command length {short} (must be at least 2)"
            )));
        } else {
            usize::from(short) - 2
        };
        let id = self.u8()?;
        Ok((id, Reader::new(self.take(content)?)))
    }

    /// A status, parsed by its string length rather than its length byte (SUMO writes
    /// the length as one byte whatever the description's size).
    pub fn status(&mut self) -> Result<Status<'a>> {
        if self.u8()? == 0 {
            self.i32()?;
        }
        let command = self.u8()?;
        let code = self.u8()?;
        let description = String::from_utf8_lossy(self.string_bytes()?);
        Ok(Status {
            command,
            code,
            description,
        })
    }
}

#[cfg(test)]
mod tests;
