"""The wmrun zenoh protocol, version 2, in Python with numpy alone (docs/PROTOCOL.md).

A message is a 24-byte header (magic b"WMZN", version u16, kind u16, seq u64, agent u64) and a
body laid out as in LAYOUTS. Little-endian throughout. A str is u32 length + UTF-8; json is a
str holding a JSON object; a tensor is dtype u8 (0 u8, 1 f32, 2 i64), ndim u8, ndim x u32,
then the raw elements; bytes16 is 16 raw bytes (handshake nonces and proofs).

Sessions (docs/PROTOCOL.md, "Sessions"; envs/zenoh/transport/src/auth.rs is the Rust reference). Open
carries the agent's hello (nonce, proof) and Opened the simulator's accept; both sides then
hold a session key that never travels. Every later message of the session is sealed: the
kind's top bit (SEALED) set and a 16-byte tag after the body. mac(key, parts) is HMAC-SHA-256
over the parts, each prefixed by its u32 length; base is the deployment's shared secret, or
b"" without one; proofs and tags are the first 16 bytes of a mac:

    hello proof  = mac(base, ["hello",   LABEL, sim name, agent id u64, nonce_a])
    accept proof = mac(base, ["accept",  LABEL, sim name, agent id u64, nonce_a, nonce_s])
    session key  = mac(base, ["session", LABEL, sim name, agent id u64, nonce_a, nonce_s])  (32 bytes)
    tag          = mac(session key, [the message before the tag])
"""

import hashlib
import hmac
import json
import os
import struct

import numpy as np

MAGIC = b"WMZN"
VERSION = 2
SEALED = 0x8000
HEADER = struct.Struct("<4sHHQQ")
MAX_NDIM = 8
DEFAULT_MAX_BYTES = 64 << 20
TAG_LEN = NONCE_LEN = 16
LABEL = "wmrun-sim-2"  # the handshake label of the simulator protocol
SECRET_ENV = "WMRUN_ZENOH_SECRET"  # holds the shared secret when no secret file is given
MIN_SECRET_LEN = 16

KINDS = {
    "spec_request": 1, "spec": 2, "open": 3, "ok": 4, "reset": 5, "reset_reply": 6,
    "step": 7, "step_reply": 8, "render": 9, "frame": 10, "close": 11, "opened": 12, "error": 15,
    "stream_obs": 20, "stream_action": 21,
}
KIND_NAMES = {v: k for k, v in KINDS.items()}
# Request kind sent to each key chunk wmrun/<sim>/<op>.
OPS = {"spec": "spec_request", "open": "open", "reset": "reset", "step": "step",
       "render": "render", "close": "close"}
ERRORS = {"malformed": 1, "version": 2, "busy": 3, "not_open": 4, "env": 5, "needs_reset": 6,
          "unsupported": 7, "shape": 8, "stale": 9, "invalid_value": 10, "unauthenticated": 11}
DTYPES = {0: np.dtype("<u1"), 1: np.dtype("<f4"), 2: np.dtype("<i8")}
DTYPE_NAMES = {0: "u8", 1: "f32", 2: "i64"}

LAYOUTS = {
    "spec_request": [], "ok": [], "render": [], "close": [],
    "spec": [("info", "json")],
    "open": [("name", "str"), ("nonce", "bytes16"), ("proof", "bytes16")],
    "opened": [("nonce", "bytes16"), ("proof", "bytes16")],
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


def encode(kind, seq, agent, key=None, **fields):
    """The bytes of a message of `kind` (a key of KINDS) with the body `fields`; sealed with
    the session key `key` when one is given."""
    out = [HEADER.pack(MAGIC, VERSION, KINDS[kind] | (SEALED if key else 0), seq, agent)]
    for name, typ in LAYOUTS[kind]:
        v = fields[name]
        if typ in SCALARS:
            out.append(struct.pack(SCALARS[typ], int(v) if typ != "f64" else float(v)))
        elif typ in ("str", "json"):
            b = (json.dumps(v, default=_plain) if typ == "json" else v).encode()
            out += [struct.pack("<I", len(b)), b]
        elif typ == "bytes16":
            if len(v) != 16:
                raise ValueError(f"the {name} has {len(v)} bytes, not 16")
            out.append(bytes(v))
        else:
            code = dtype_code(np.asarray(v).dtype)
            a = np.ascontiguousarray(v, dtype=DTYPES[code])
            out += [struct.pack("<BB", code, a.ndim), struct.pack(f"<{a.ndim}I", *a.shape), a.tobytes()]
    msg = b"".join(out)
    return msg + tag(key, msg) if key else msg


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

    def bytes16(self, what):
        return bytes(self.take(16, what))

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
    """(kind, sealed, seq, agent, fields) of a message; raises ProtocolError for anything wrong.
    A sealed message's tag is not checked here (verify does that) nor part of the fields."""
    if len(buf) > max_bytes:
        raise ProtocolError("oversized", f"oversized message: {len(buf)} bytes, the limit is {max_bytes}")
    r = _Reader(buf, max_bytes)
    magic = bytes(r.take(4, "the magic bytes"))
    if magic != MAGIC:
        raise ProtocolError("malformed", f"malformed message: bad magic bytes {magic!r}: not a wmrun zenoh "
                                         f"message (expected {MAGIC!r})")
    version = r.scalar("u16", "the version")
    if version != VERSION:
        raise ProtocolError("version", f"protocol version mismatch: the peer speaks wmrun zenoh protocol "
                                       f"version {version}, this side speaks version {VERSION}; run matching "
                                       f"versions of wmrun and the simulator (docs/PROTOCOL.md)")
    code = r.scalar("u16", "the kind")
    sealed, code = bool(code & SEALED), code & ~SEALED
    kind = KIND_NAMES.get(code)
    if kind is None:
        raise ProtocolError("malformed", f"malformed message: unknown message kind {code}")
    seq, agent = r.scalar("u64", "the sequence number"), r.scalar("u64", "the agent id")
    if sealed:
        if len(r.buf) - r.pos < TAG_LEN:
            raise ProtocolError("truncated", f"truncated message: the tag of a sealed message needs {TAG_LEN} "
                                             f"bytes, {len(r.buf) - r.pos} left")
        r.buf = r.buf[:len(r.buf) - TAG_LEN]
    fields = {}
    for name, typ in LAYOUTS[kind]:
        what = f"the {name}"
        fields[name] = r.scalar(typ, what) if typ in SCALARS else getattr(r, typ)(what)
    if r.pos != len(r.buf):
        raise ProtocolError("malformed", f"malformed message: {len(r.buf) - r.pos} trailing bytes")
    return kind, sealed, seq, agent, fields


def header_ids(buf):
    """(seq, agent) of a message too broken to decode, or (0, 0)."""
    if len(buf) >= HEADER.size:
        return struct.unpack_from("<QQ", buf, 8)
    return 0, 0


def key(sim, op):
    return f"wmrun/{sim}/{op}"


# Sessions: the handshake, tags and request numbers.

def mac(key, parts):
    """HMAC-SHA-256 (32 bytes) under `key` of `parts`, each prefixed by its u32 length."""
    m = hmac.new(key, digestmod=hashlib.sha256)
    for p in parts:
        m.update(struct.pack("<I", len(p)))
        m.update(p)
    return m.digest()


def tag(session_key, message):
    """The 16-byte tag that seals `message` (the bytes before the tag)."""
    return mac(session_key, [message])[:TAG_LEN]


def verify(buf, session_key):
    """True when the last 16 bytes of `buf` are the tag of the rest under `session_key`."""
    buf = bytes(buf)
    return len(buf) >= TAG_LEN and hmac.compare_digest(tag(session_key, buf[:-TAG_LEN]), buf[-TAG_LEN:])


def _parts(what, sim, agent, *nonces):
    return [what.encode(), LABEL.encode(), sim.encode(), struct.pack("<Q", agent), *nonces]


def hello(secret, sim, agent, nonce=None):
    """An agent's (nonce, proof) for its Open to simulator `sim` (secret: bytes or None)."""
    nonce = os.urandom(NONCE_LEN) if nonce is None else nonce
    return nonce, mac(secret or b"", _parts("hello", sim, agent, nonce))[:TAG_LEN]


def check_hello(secret, sim, agent, nonce, proof):
    """The simulator's check of an Open: its proof was made with this side's secret (or both
    have none)."""
    return hmac.compare_digest(hello(secret, sim, agent, nonce)[1], proof)


def accept(secret, sim, agent, nonce_a):
    """The simulator's answer to a checked hello: (nonce, proof) for Opened, and the session key."""
    nonce_s, base = os.urandom(NONCE_LEN), secret or b""
    proof = mac(base, _parts("accept", sim, agent, nonce_a, nonce_s))[:TAG_LEN]
    return nonce_s, proof, mac(base, _parts("session", sim, agent, nonce_a, nonce_s))


def finish(secret, sim, agent, nonce_a, nonce_s, proof):
    """The agent's check of an Opened: the session key, or None when its proof does not verify."""
    base = secret or b""
    if not hmac.compare_digest(mac(base, _parts("accept", sim, agent, nonce_a, nonce_s))[:TAG_LEN], proof):
        return None
    return mac(base, _parts("session", sim, agent, nonce_a, nonce_s))


def make_secret(raw):
    """A shared secret from its bytes, surrounding ASCII whitespace removed; at least 16 bytes."""
    s = bytes(raw).strip(b" \t\n\r\x0c")
    if len(s) < MIN_SECRET_LEN:
        raise ValueError(f"the shared secret has {len(s)} bytes; use at least {MIN_SECRET_LEN} "
                         f"(for instance `openssl rand -hex 32 > secret`)")
    return s


def resolve_secret(path=None):
    """The deployment's secret: file `path`'s when given, else the WMRUN_ZENOH_SECRET variable's
    when set, else None. ValueError when it is unreadable or too short."""
    if path is not None:
        try:
            with open(path, "rb") as f:
                raw = f.read()
        except OSError as e:
            raise ValueError(f"cannot read the shared secret file {path}: {e}") from None
        return make_secret(raw)
    v = os.environ.get(SECRET_ENV)
    if not v:
        return None
    try:
        return make_secret(os.fsencode(v))
    except ValueError as e:
        raise ValueError(f"{SECRET_ENV}: {e}") from None


class ReplayWindow:
    """The request numbers a simulator took in one session: each once, and only above the
    highest seen or one of the WIDTH below it not seen yet (as ReplayWindow in auth.rs)."""
    WIDTH = 128

    def __init__(self):
        self.highest, self.seen = 0, 0  # bit i of seen: highest - i was taken

    def accept(self, seq):
        """Records `seq`; False when it was seen before or is too old."""
        if seq > self.highest:
            shift = seq - self.highest
            self.seen = 0 if shift >= 128 else (self.seen << shift) & ((1 << 128) - 1)
            self.seen |= 1
            self.highest = seq
            return True
        back = self.highest - seq
        if back >= self.WIDTH or self.seen >> back & 1:
            return False
        self.seen |= 1 << back
        return True
