//! The wire primitives both of wmrun's zenoh protocols share (the simulator protocol of
//! `wm-env-zenoh` and the learner protocol of `wm-workers`; docs/PROTOCOL.md): tensors and
//! strings, the checked [`Reader`] every decoder reads with, the [`Limits`] it enforces, the
//! [`DecodeError`]s and the counted [`Reason`]s of a rejected message.
//!
//! ```text
//! str:    len u32 | UTF-8 bytes                      (JSON objects travel as str)
//! tensor: dtype u8 (0 u8, 1 f32, 2 i64) | ndim u8 | ndim x dim u32 | raw element bytes
//! kind:   the top bit (SEALED) marks a message that ends with a 16-byte session tag
//! ```
//!
//! Decoding never panics and never trusts a length: every declared size is checked against
//! the bytes that are really there and against [`Limits`].

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use wm_core::tensor::{DataRef, numel};
use wm_core::{DType, Error, Result, Tensor, TensorView, TensorViewMut};

/// The bit of a message's `kind` field that marks a sealed message.
pub const SEALED: u16 = 0x8000;
/// Most dimensions a tensor may have.
pub const MAX_NDIM: usize = 8;
/// Default largest message accepted (64 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;

/// A tensor on the wire: a dtype, a shape and the raw little-endian element bytes.
#[derive(Clone, Copy, Debug)]
pub enum WireTensor<'a> {
    /// A decoded tensor, borrowing the message's bytes.
    Raw {
        /// Element type.
        dtype: DType,
        /// Shape (at most [`MAX_NDIM`] dimensions; only the first `ndim` are used).
        shape: [usize; MAX_NDIM],
        /// Number of dimensions.
        ndim: usize,
        /// `numel * dtype.size()` little-endian bytes.
        bytes: &'a [u8],
    },
    /// A tensor to encode, borrowing the caller's data.
    View(TensorView<'a>),
}

impl<'a> WireTensor<'a> {
    /// Element type.
    pub fn dtype(&self) -> DType {
        match self {
            WireTensor::Raw { dtype, .. } => *dtype,
            WireTensor::View(v) => v.dtype(),
        }
    }

    /// Shape.
    pub fn shape(&self) -> &[usize] {
        match self {
            WireTensor::Raw { shape, ndim, .. } => &shape[..*ndim],
            WireTensor::View(v) => v.shape(),
        }
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(self.shape())
    }

    fn append_bytes(&self, out: &mut Vec<u8>) {
        match self {
            WireTensor::Raw { bytes, .. } => out.extend_from_slice(bytes),
            WireTensor::View(v) => match v.data() {
                DataRef::U8(d) => out.extend_from_slice(d),
                DataRef::F32(d) => {
                    out.reserve(d.len() * 4);
                    d.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
                }
                DataRef::I64(d) => {
                    out.reserve(d.len() * 8);
                    d.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
                }
            },
        }
    }

    /// Writes the elements into `dst`, which must have the same dtype and shape; a mismatch is
    /// an [`Error::Shape`] naming both.
    pub fn write_into(&self, dst: &mut TensorViewMut<'_>) -> Result<()> {
        if dst.dtype() != self.dtype() || dst.shape() != self.shape() {
            return Err(Error::Shape(format!(
                "received a {} {:?} tensor where a {} {:?} one was expected",
                self.dtype(),
                self.shape(),
                dst.dtype(),
                dst.shape()
            )));
        }
        match self {
            WireTensor::View(v) => dst.copy_from(*v),
            WireTensor::Raw { bytes, .. } => {
                if let Some(d) = dst.as_u8_mut() {
                    d.copy_from_slice(bytes);
                } else if let Some(d) = dst.as_f32_mut() {
                    for (x, c) in d.iter_mut().zip(bytes.chunks_exact(4)) {
                        *x = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    }
                } else if let Some(d) = dst.as_i64_mut() {
                    for (x, c) in d.iter_mut().zip(bytes.chunks_exact(8)) {
                        *x = i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
                    }
                }
                Ok(())
            }
        }
    }

    /// An owned copy.
    pub fn to_tensor(&self) -> Tensor {
        let mut t = Tensor::zeros(self.dtype(), self.shape());
        self.write_into(&mut t.view_mut())
            .expect("a tensor of the same dtype and shape");
        t
    }

    /// True when both hold the same dtype, shape and element bytes.
    pub fn same_as(&self, other: &WireTensor<'_>) -> bool {
        let (mut a, mut b) = (Vec::new(), Vec::new());
        self.append_bytes(&mut a);
        other.append_bytes(&mut b);
        self.dtype() == other.dtype() && self.shape() == other.shape() && a == b
    }
}

/// Writes `s` as `len u32 | UTF-8 bytes`.
pub fn put_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// Writes `t` as `dtype u8 | ndim u8 | ndim x dim u32 | raw element bytes`.
pub fn put_tensor(out: &mut Vec<u8>, t: &WireTensor<'_>) {
    out.push(t.dtype().code() as u8);
    out.push(t.shape().len() as u8);
    for &d in t.shape() {
        out.extend_from_slice(&(d as u32).to_le_bytes());
    }
    t.append_bytes(out);
}

/// Limits a decoder enforces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Largest message accepted, in bytes.
    pub max_message_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
        }
    }
}

/// The categories rejected messages are counted under.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Reason {
    /// Shorter than its header or its declared sizes.
    Truncated,
    /// Larger than [`Limits::max_message_bytes`].
    Oversized,
    /// Another protocol version.
    Version,
    /// Anything else: bad magic, unknown kind or dtype, bad UTF-8 or JSON, trailing bytes.
    Malformed,
    /// Well formed, but not what was asked for (wrong kind or sequence number, wrong key).
    Unexpected,
    /// Not sealed with the session's key, a replayed request number, or a handshake proof
    /// made without the deployment's secret.
    Unauthenticated,
}

impl Reason {
    /// Every reason, in counter order.
    pub const ALL: [Reason; 6] = [
        Reason::Truncated,
        Reason::Oversized,
        Reason::Version,
        Reason::Malformed,
        Reason::Unexpected,
        Reason::Unauthenticated,
    ];

    /// The lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Reason::Truncated => "truncated",
            Reason::Oversized => "oversized",
            Reason::Version => "wrong version",
            Reason::Malformed => "malformed",
            Reason::Unexpected => "unexpected",
            Reason::Unauthenticated => "unauthenticated",
        }
    }
}

/// Why a message was rejected.
#[derive(Clone, Debug, PartialEq)]
pub enum DecodeError {
    /// The message ends before `what` (which needs `need` more bytes, `have` are left).
    Truncated {
        /// The field that did not fit.
        what: &'static str,
        /// Bytes it needs.
        need: usize,
        /// Bytes left.
        have: usize,
    },
    /// The message (or a size it declares) exceeds the limit.
    Oversized {
        /// The size.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The message has protocol version `got`; this side speaks `want` of `protocol`.
    Version {
        /// The version in the message.
        got: u16,
        /// The version this side speaks.
        want: u16,
        /// Which protocol (for the message).
        protocol: &'static str,
    },
    /// Anything else.
    Malformed(String),
}

impl DecodeError {
    /// The counted category.
    pub fn reason(&self) -> Reason {
        match self {
            DecodeError::Truncated { .. } => Reason::Truncated,
            DecodeError::Oversized { .. } => Reason::Oversized,
            DecodeError::Version { .. } => Reason::Version,
            DecodeError::Malformed(_) => Reason::Malformed,
        }
    }
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::Truncated { what, need, have } => {
                write!(f, "truncated message: {what} needs {need} bytes, {have} left")
            }
            DecodeError::Oversized { len, max } => {
                write!(f, "oversized message: {len} bytes, the limit is {max}")
            }
            DecodeError::Version { got, want, protocol } => write!(
                f,
                "protocol version mismatch: the peer speaks {protocol} version {got}, this side speaks version \
                 {want}; run matching versions of wmrun on both sides (docs/PROTOCOL.md)"
            ),
            DecodeError::Malformed(m) => write!(f, "malformed message: {m}"),
        }
    }
}

impl std::error::Error for DecodeError {}

/// A checked reader of a message: every read says what it reads, and a read past the end or
/// over [`Limits`] is a [`DecodeError`], never a panic.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    limits: Limits,
}

impl<'a> Reader<'a> {
    /// A reader of `buf` from its start.
    pub fn new(buf: &'a [u8], limits: Limits) -> Self {
        Reader { buf, pos: 0, limits }
    }

    /// A reader of `buf` from byte `pos` (a body after a header read elsewhere).
    pub fn new_at(buf: &'a [u8], pos: usize, limits: Limits) -> Self {
        Reader {
            buf,
            pos: pos.min(buf.len()),
            limits,
        }
    }

    /// Bytes read so far.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// The next `n` bytes.
    pub fn take(&mut self, n: usize, what: &'static str) -> std::result::Result<&'a [u8], DecodeError> {
        let have = self.buf.len() - self.pos;
        if n > have {
            return Err(DecodeError::Truncated { what, need: n, have });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    /// A `u8`.
    pub fn u8(&mut self, what: &'static str) -> std::result::Result<u8, DecodeError> {
        Ok(self.take(1, what)?[0])
    }

    /// A `u8` that must be 0 or 1.
    pub fn bool(&mut self, what: &'static str) -> std::result::Result<bool, DecodeError> {
        match self.u8(what)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(DecodeError::Malformed(format!("{what} is {v}, expected 0 or 1"))),
        }
    }

    /// A little-endian `u16`.
    pub fn u16(&mut self, what: &'static str) -> std::result::Result<u16, DecodeError> {
        let b = self.take(2, what)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    /// A little-endian `u32`.
    pub fn u32(&mut self, what: &'static str) -> std::result::Result<u32, DecodeError> {
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    /// A little-endian `u64`.
    pub fn u64(&mut self, what: &'static str) -> std::result::Result<u64, DecodeError> {
        let b = self.take(8, what)?;
        Ok(u64::from_le_bytes(b.try_into().expect("8 bytes")))
    }

    /// `N` bytes.
    pub fn array<const N: usize>(&mut self, what: &'static str) -> std::result::Result<[u8; N], DecodeError> {
        Ok(self.take(N, what)?.try_into().expect("N bytes"))
    }

    /// A little-endian `f64`.
    pub fn f64(&mut self, what: &'static str) -> std::result::Result<f64, DecodeError> {
        Ok(f64::from_bits(self.u64(what)?))
    }

    /// A `len u32 | UTF-8` string, its length checked against the limit first.
    pub fn str(&mut self, what: &'static str) -> std::result::Result<&'a str, DecodeError> {
        let n = self.u32(what)? as usize;
        if n > self.limits.max_message_bytes {
            return Err(DecodeError::Oversized {
                len: n,
                max: self.limits.max_message_bytes,
            });
        }
        let b = self.take(n, what)?;
        std::str::from_utf8(b).map_err(|e| DecodeError::Malformed(format!("{what} is not UTF-8: {e}")))
    }

    /// A string holding JSON, decoded as `T`.
    pub fn json<T: serde::de::DeserializeOwned>(&mut self, what: &'static str) -> std::result::Result<T, DecodeError> {
        let s = self.str(what)?;
        serde_json::from_str(s).map_err(|e| DecodeError::Malformed(format!("{what}: {e}")))
    }

    /// A tensor (see [`put_tensor`]), every size checked before anything is taken.
    pub fn tensor(&mut self, what: &'static str) -> std::result::Result<WireTensor<'a>, DecodeError> {
        let code = self.u8(what)?;
        let dtype = DType::from_code(code as u32)
            .map_err(|_| DecodeError::Malformed(format!("{what} has dtype code {code} (0=u8, 1=f32, 2=i64)")))?;
        let ndim = self.u8(what)? as usize;
        if ndim > MAX_NDIM {
            return Err(DecodeError::Malformed(format!(
                "{what} has {ndim} dimensions, at most {MAX_NDIM} are allowed"
            )));
        }
        let mut shape = [0usize; MAX_NDIM];
        let mut bytes: usize = dtype.size();
        for d in shape.iter_mut().take(ndim) {
            *d = self.u32(what)? as usize;
            bytes = bytes.checked_mul(*d).ok_or(DecodeError::Oversized {
                len: usize::MAX,
                max: self.limits.max_message_bytes,
            })?;
        }
        if bytes > self.limits.max_message_bytes {
            return Err(DecodeError::Oversized {
                len: bytes,
                max: self.limits.max_message_bytes,
            });
        }
        let bytes = self.take(bytes, what)?;
        Ok(WireTensor::Raw {
            dtype,
            shape,
            ndim,
            bytes,
        })
    }
}

/// Counters of rejected messages, by [`Reason`]. Shared between threads.
#[derive(Debug, Default)]
pub struct Rejections {
    counts: [AtomicU64; 6],
}

impl Rejections {
    /// Counts one rejection and returns the new total.
    pub fn count(&self, reason: Reason) -> u64 {
        let i = Reason::ALL.iter().position(|r| *r == reason).expect("listed");
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.total()
    }

    /// Rejections under `reason`.
    pub fn get(&self, reason: Reason) -> u64 {
        let i = Reason::ALL.iter().position(|r| *r == reason).expect("listed");
        self.counts[i].load(Ordering::Relaxed)
    }

    /// All rejections.
    pub fn total(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    /// `truncated 1, malformed 2` (only the non-zero counters), or `none`.
    pub fn summary(&self) -> String {
        let parts: Vec<String> = Reason::ALL
            .iter()
            .filter(|r| self.get(**r) > 0)
            .map(|r| format!("{} {}", r.name(), self.get(*r)))
            .collect();
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join(", ")
        }
    }
}
