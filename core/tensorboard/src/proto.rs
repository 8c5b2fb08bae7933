//! The little of the protobuf wire format that TensorBoard's `Event` messages need: writing
//! varint, fixed64, fixed32 and length-delimited fields, and reading them back field by field.

/// Wire type of varint fields (`int32`, `int64`).
const VARINT: u8 = 0;
/// Wire type of 8-byte fields (`double`).
const FIXED64: u8 = 1;
/// Wire type of length-delimited fields (`string`, `bytes`, embedded messages).
const LEN: u8 = 2;
/// Wire type of 4-byte fields (`float`).
const FIXED32: u8 = 5;

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8 & 0x7f) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_key(out: &mut Vec<u8>, field: u32, wire: u8) {
    put_varint(out, (u64::from(field) << 3) | u64::from(wire));
}

/// An `int32` / `int64` field. Negative numbers take ten bytes, as protobuf encodes them.
pub fn varint_field(out: &mut Vec<u8>, field: u32, v: i64) {
    put_key(out, field, VARINT);
    put_varint(out, v as u64);
}

/// A `double` field.
pub fn double_field(out: &mut Vec<u8>, field: u32, v: f64) {
    put_key(out, field, FIXED64);
    out.extend_from_slice(&v.to_le_bytes());
}

/// A `float` field.
pub fn float_field(out: &mut Vec<u8>, field: u32, v: f32) {
    put_key(out, field, FIXED32);
    out.extend_from_slice(&v.to_le_bytes());
}

/// A `string`, `bytes` or embedded-message field.
pub fn bytes_field(out: &mut Vec<u8>, field: u32, v: &[u8]) {
    put_key(out, field, LEN);
    put_varint(out, v.len() as u64);
    out.extend_from_slice(v);
}

/// The value of one field as read from the wire.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Wire<'a> {
    /// A varint (`int32`, `int64`, `bool`, enums).
    Varint(u64),
    /// Eight little-endian bytes (`double`, `fixed64`).
    Fixed64([u8; 8]),
    /// Length-delimited bytes (`string`, `bytes`, messages).
    Bytes(&'a [u8]),
    /// Four little-endian bytes (`float`, `fixed32`).
    Fixed32([u8; 4]),
}

/// Reads the fields of one message in order.
pub struct Fields<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    /// The fields of the encoded message `buf`.
    pub fn new(buf: &'a [u8]) -> Self {
        Fields { buf, pos: 0 }
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for i in 0..10 {
            let Some(&b) = self.buf.get(self.pos) else {
                return Err(format!("a varint runs past the end of the message (byte {})", self.pos));
            };
            self.pos += 1;
            v |= u64::from(b & 0x7f) << (7 * i);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!("a varint longer than 10 bytes ends at byte {}", self.pos))
    }

    fn take(&mut self, n: u64) -> Result<&'a [u8], String> {
        let left = self.buf.len() - self.pos;
        if n > left as u64 {
            return Err(format!(
                "a field of {n} bytes at byte {} runs past the end of the message ({left} bytes left)",
                self.pos
            ));
        }
        let s = &self.buf[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    /// The next field's number and value, or `None` at the end of the message.
    pub fn next_field(&mut self) -> Result<Option<(u64, Wire<'a>)>, String> {
        if self.pos == self.buf.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let field = key >> 3;
        let value = match (key & 7) as u8 {
            VARINT => Wire::Varint(self.varint()?),
            FIXED64 => Wire::Fixed64(self.take(8)?.try_into().expect("8 bytes")),
            LEN => {
                let n = self.varint()?;
                Wire::Bytes(self.take(n)?)
            }
            FIXED32 => Wire::Fixed32(self.take(4)?.try_into().expect("4 bytes")),
            w => return Err(format!("field {field} has wire type {w}, which event files do not use")),
        };
        if field == 0 {
            return Err("a field numbered 0".into());
        }
        Ok(Some((field, value)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encodes_as_the_protobuf_spec_says() {
        let mut b = Vec::new();
        varint_field(&mut b, 1, 150);
        assert_eq!(b, [0x08, 0x96, 0x01]);
        b.clear();
        bytes_field(&mut b, 2, b"testing");
        assert_eq!(b, [0x12, 0x07, b't', b'e', b's', b't', b'i', b'n', b'g']);
        b.clear();
        float_field(&mut b, 2, 1.0);
        assert_eq!(b, [0x15, 0x00, 0x00, 0x80, 0x3f]);
        b.clear();
        double_field(&mut b, 1, 1.0);
        assert_eq!(b, [0x09, 0, 0, 0, 0, 0, 0, 0xf0, 0x3f]);
        b.clear();
        varint_field(&mut b, 2, -1);
        assert_eq!(b, [0x10, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01]);
    }

    #[test]
    fn reads_back_what_it_writes_and_refuses_cut_messages() {
        let mut b = Vec::new();
        varint_field(&mut b, 2, i64::MIN);
        bytes_field(&mut b, 300, b"xyz");
        float_field(&mut b, 7, -2.5);
        let mut f = Fields::new(&b);
        assert_eq!(f.next_field().unwrap(), Some((2, Wire::Varint(i64::MIN as u64))));
        assert_eq!(f.next_field().unwrap(), Some((300, Wire::Bytes(b"xyz"))));
        assert_eq!(
            f.next_field().unwrap(),
            Some((7, Wire::Fixed32((-2.5f32).to_le_bytes())))
        );
        assert_eq!(f.next_field().unwrap(), None);
        for cut in 1..b.len() {
            let mut f = Fields::new(&b[..cut]);
            let mut result = Ok(Some((0, Wire::Varint(0))));
            while let Ok(Some(_)) = result {
                result = f.next_field();
            }
            // Every cut lands inside a field except the ones between fields.
            let between = [11, 17].contains(&cut);
            assert_eq!(result.is_err(), !between, "cut at {cut}: {result:?}");
        }
    }
}
