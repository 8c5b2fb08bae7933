"""The wmrun zenoh protocol, version 1, in Python with numpy alone (docs/PROTOCOL.md).

A message is a 24-byte header (magic b"WMZN", version u16, kind u16, seq u64, agent u64) and a
body laid out as in LAYOUTS. Little-endian throughout. A str is u32 length + UTF-8; json is a
str holding a JSON object; a tensor is dtype u8 (0 u8, 1 f32, 2 i64), ndim u8, ndim x u32,
then the raw elements.
"""

import json
import struct

import numpy as np

MAGIC = b"WMZN"
VERSION = 1
HEADER = struct.Struct("<4sHHQQ")
MAX_NDIM = 8
DEFAULT_MAX_BYTES = 64 << 20

KINDS = {
    "spec_request": 1, "spec": 2, "open": 3, "ok": 4, "reset": 5, "reset_reply": 6,
    "step": 7, "step_reply": 8, "render": 9, "frame": 10, "close": 11, "error": 15,
    "stream_obs": 20, "stream_action": 21,
}
KIND_NAMES = {v: k for k, v in KINDS.items()}
# Request kind sent to each key chunk wmrun/<sim>/<op>.
OPS = {"spec": "spec_request", "open": "open", "reset": "reset", "step": "step",
       "render": "render", "close": "close"}
ERRORS = {"malformed": 1, "version": 2, "busy": 3, "not_open": 4, "env": 5, "needs_reset": 6,
          "unsupported": 7, "shape": 8, "stale": 9, "invalid_value": 10}
DTYPES = {0: np.dtype("<u1"), 1: np.dtype("<f4"), 2: np.dtype("<i8")}
DTYPE_NAMES = {0: "u8", 1: "f32", 2: "i64"}

LAYOUTS = {
    "spec_request": [], "ok": [], "render": [], "close": [],
    "spec": [("info", "json")],
    "open": [("name", "str")],
    "reset": [("has_seed", "bool"), ("seed", "u64"), ("options", "json")],
    "reset_reply": [("episode", "u64"), ("obs", "tensor"), ("info", "json")],
    "step": [("episode", "u64"), ("action", "tensor")],
    "step_reply": [("reward", "f64"), ("terminated", "bool"), ("truncated", "bool"),
                   ("obs", "tensor"), ("info", "json")],
    "frame": [("frame", "tensor")],
    "error": [("code", "u16"), ("message", "str")],
    "stream_obs": [("episode", "u64"), ("step", "u64"), ("action_seq", "u64"), ("reward", "f64"),
                   ("terminated", "bool"), ("truncated", "bool"), ("obs", "tensor"), ("info", "json")],
    "stream_action": [("action", "tensor")],
}
SCALARS = {"bool": "<B", "u16": "<H", "u64": "<Q", "f64": "<d"}


class ProtocolError(Exception):
    """A rejected message; reason is truncated, oversized, version or malformed."""

    def __init__(self, reason, message):
        super().__init__(message)
        self.reason = reason


def dtype_code(dtype):
    d = np.dtype(dtype)
    for code, dt in DTYPES.items():
        if (d.kind, d.itemsize) == (dt.kind, dt.itemsize):
            return code
    raise ValueError(f"dtype {d} has no wire code (use uint8, float32 or int64)")


def _plain(v):
    """JSON for numpy values in info dicts; anything else becomes its repr."""
    return v.tolist() if isinstance(v, (np.ndarray, np.generic)) else repr(v)


def encode(kind, seq, agent, **fields):
    """The bytes of a message of `kind` (a key of KINDS) with the body `fields`."""
    out = [HEADER.pack(MAGIC, VERSION, KINDS[kind], seq, agent)]
    for name, typ in LAYOUTS[kind]:
        v = fields[name]
        if typ in SCALARS:
            out.append(struct.pack(SCALARS[typ], int(v) if typ != "f64" else float(v)))
        elif typ in ("str", "json"):
            b = (json.dumps(v, default=_plain) if typ == "json" else v).encode()
            out += [struct.pack("<I", len(b)), b]
        else:
            code = dtype_code(np.asarray(v).dtype)
            a = np.ascontiguousarray(v, dtype=DTYPES[code])
            out += [struct.pack("<BB", code, a.ndim), struct.pack(f"<{a.ndim}I", *a.shape), a.tobytes()]
    return b"".join(out)


class _Reader:
    def __init__(self, buf, max_bytes):
        self.buf, self.pos, self.max = memoryview(buf), 0, max_bytes

    def take(self, n, what):
        have = len(self.buf) - self.pos
        if n > have:
            raise ProtocolError("truncated", f"truncated message: {what} needs {n} bytes, {have} left")
        self.pos += n
        return self.buf[self.pos - n:self.pos]

    def scalar(self, typ, what):
        v = struct.unpack(SCALARS[typ], self.take(struct.calcsize(SCALARS[typ]), what))[0]
        if typ == "bool" and v > 1:
            raise ProtocolError("malformed", f"malformed message: {what} is {v}, expected 0 or 1")
        return bool(v) if typ == "bool" else v

    def str(self, what):
        n = struct.unpack("<I", self.take(4, what))[0]
        if n > self.max:
            raise ProtocolError("oversized", f"oversized message: {n} bytes, the limit is {self.max}")
        try:
            return bytes(self.take(n, what)).decode()
        except UnicodeDecodeError as e:
            raise ProtocolError("malformed", f"malformed message: {what} is not UTF-8: {e}") from None

    def json(self, what):
        try:
            v = json.loads(self.str(what))
        except json.JSONDecodeError as e:
            raise ProtocolError("malformed", f"malformed message: {what}: {e}") from None
        if not isinstance(v, dict):
            raise ProtocolError("malformed", f"malformed message: {what} is not a JSON object")
        return v

    def tensor(self, what):
        code, ndim = struct.unpack("<BB", self.take(2, what))
        if code not in DTYPES:
            raise ProtocolError("malformed", f"malformed message: {what} has dtype code {code}")
        if ndim > MAX_NDIM:
            raise ProtocolError("malformed", f"malformed message: {what} has {ndim} dimensions")
        shape = struct.unpack(f"<{ndim}I", self.take(4 * ndim, what))
        nbytes = int(np.prod(shape, dtype=object)) * DTYPES[code].itemsize
        if nbytes > self.max:
            raise ProtocolError("oversized", f"oversized message: a {nbytes}-byte tensor, the limit is {self.max}")
        return np.frombuffer(self.take(nbytes, what), dtype=DTYPES[code]).reshape(shape)


def decode(buf, max_bytes=DEFAULT_MAX_BYTES):
    """(kind, seq, agent, fields) of a message; raises ProtocolError for anything wrong."""
    if len(buf) > max_bytes:
        raise ProtocolError("oversized", f"oversized message: {len(buf)} bytes, the limit is {max_bytes}")
    r = _Reader(buf, max_bytes)
    magic, version, code, seq, agent = HEADER.unpack(r.take(HEADER.size, "the header"))
    if magic != MAGIC:
        raise ProtocolError("malformed", f"malformed message: bad magic bytes {magic!r}")
    if version != VERSION:
        raise ProtocolError("version", f"protocol version mismatch: the peer speaks wmrun zenoh protocol "
                                       f"version {version}, this side speaks version {VERSION}")
    kind = KIND_NAMES.get(code)
    if kind is None:
        raise ProtocolError("malformed", f"malformed message: unknown message kind {code}")
    fields = {}
    for name, typ in LAYOUTS[kind]:
        what = f"the {name}"
        fields[name] = getattr(r, typ)(what) if typ in ("str", "json", "tensor") else r.scalar(typ, what)
    if r.pos != len(r.buf):
        raise ProtocolError("malformed", f"malformed message: {len(r.buf) - r.pos} trailing bytes")
    return kind, seq, agent, fields


def header_ids(buf):
    """(seq, agent) of a message too broken to decode, or (0, 0)."""
    if len(buf) >= HEADER.size:
        return struct.unpack_from("<QQ", buf, 8)
    return 0, 0


def key(sim, op):
    return f"wmrun/{sim}/{op}"
