"""The inference server's wire format: msgpack messages with numpy arrays as raw bytes, in length-prefixed frames.

Sans-I/O: `packb` / `unpackb` turn messages into bytes and back, `encode_frame` / `FrameDecoder` cut a byte
stream into frames; `send_message` / `recv_message` are the thin socket shell the server and client share.

* An array travels as msgpack ext type `ARRAY_EXT` (1) holding ``[dtype.str, shape, raw C-order bytes]``:
  the dtype string carries the byte order (``'<f4'``), so both ends agree without pickle, which would let a
  peer run arbitrary code. Only plain numeric dtypes (bool, integers, floats, complex) are accepted; object,
  string and structured arrays are refused on both sides. Decoded arrays are in this machine's byte order
  (a ``'>f4'`` array arrives as ``'<f4'`` on x86: torch.from_numpy refuses non-native arrays), and a header
  whose element count × itemsize exceeds `max_frame` is refused before anything is allocated.
* numpy scalars become Python numbers (timing fields); tuples become lists (msgpack has no tuple).
* A frame is a 4-byte big-endian length followed by that many bytes of msgpack; a frame longer than
  `max_frame` (default `MAX_FRAME`, 64 MiB) is refused before it is read, so a bad peer cannot exhaust memory.
* `send_message` / `recv_message` take an optional `deadline` (a time.monotonic() instant) for the whole
  message, not for each recv: a peer that trickles a byte at a time still times out.

See docs/inference-server.md for the messages.
"""

from __future__ import annotations

import functools
import math
import socket
import struct
import time
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from polyumi.host.errors import InferenceError
from polyumi.learning.data.features import RawObservation

__all__ = [
    "ARRAY_EXT",
    "MAX_FRAME",
    "WIRE_VERSION",
    "FrameDecoder",
    "encode_frame",
    "obs_from_dict",
    "obs_to_dict",
    "packb",
    "recv_message",
    "send_message",
    "unpackb",
]

#: Bump with any incompatible change of the messages or the encoding; `health` reports it.
WIRE_VERSION = 1
ARRAY_EXT = 1
MAX_FRAME = 64 * 1024 * 1024
_HEADER = struct.Struct(">I")
#: numpy's own limit is 64; no message here needs more than a handful.
MAX_DIMS = 32
#: numpy dtype kinds that travel: bool, signed / unsigned integers, floats, complex (never object 'O',
#: strings 'S'/'U', structured 'V', datetimes 'M'/'m').
_KINDS = frozenset("biufc")


def _check_dtype(dtype: np.dtype[Any], where: str) -> None:
    if dtype.kind not in _KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise InferenceError(f"{where}: arrays of dtype {dtype.str!r} ({dtype}) cannot travel; expected bool, "
                             "integer, float or complex")


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "encode")
        payload = msgpack.packb([obj.dtype.str, list(obj.shape), np.ascontiguousarray(obj).tobytes()])
        return msgpack.ExtType(ARRAY_EXT, payload)
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "encode")
        return obj.item()
    raise InferenceError(f"encode: cannot send a {type(obj).__name__} (expected dicts, lists, numbers, strings, "
                         "bytes, None and numeric numpy arrays)")


def _ext_hook(code: int, data: bytes, max_bytes: int = MAX_FRAME) -> Any:
    if code != ARRAY_EXT:
        raise InferenceError(f"decode: unknown msgpack ext type {code} (expected {ARRAY_EXT}, a numpy array)")
    try:
        dtype_str, shape, raw = msgpack.unpackb(data, use_list=True, raw=False)
        dtype = np.dtype(dtype_str)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise InferenceError(f"decode: malformed array header ({exc})") from exc
    _check_dtype(dtype, "decode")
    if (not isinstance(shape, list) or len(shape) > MAX_DIMS
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
            or not isinstance(raw, bytes)):
        raise InferenceError(f"decode: malformed array (shape {shape!r}, payload {type(raw).__name__})")
    expected = math.prod(shape) * dtype.itemsize  # Python ints: a 2**40 x 2**40 header cannot wrap around
    if expected > max_bytes:
        raise InferenceError(f"decode: array {dtype.str}{tuple(shape)} would need {expected} bytes, over the "
                             f"limit of {max_bytes}")
    if len(raw) != expected:
        raise InferenceError(f"decode: array {dtype.str}{tuple(shape)} needs {expected} bytes, got {len(raw)}")
    array = np.frombuffer(raw, dtype=dtype).reshape(shape)
    # a copy either way: frombuffer is read-only and would keep the whole frame alive
    return array.copy() if dtype.isnative else array.astype(dtype.newbyteorder("="))


def packb(message: Any) -> bytes:
    """One message as msgpack bytes (arrays as `ARRAY_EXT`); InferenceError for anything that cannot travel."""
    try:
        out: bytes = msgpack.packb(message, default=_default, use_bin_type=True, strict_types=False)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InferenceError(f"encode: {exc}") from exc
    return out


def unpackb(data: bytes, max_frame: int = MAX_FRAME) -> Any:
    """The message in msgpack bytes; InferenceError when they are malformed or hold a refused array (or one
    larger than `max_frame` bytes)."""
    hook = functools.partial(_ext_hook, max_bytes=max_frame)
    try:
        return msgpack.unpackb(data, ext_hook=hook, raw=False, use_list=True, strict_map_key=True)
    except InferenceError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException, msgpack.ExtraData) as exc:
        raise InferenceError(f"decode: malformed message ({type(exc).__name__}: {exc})") from exc


def encode_frame(payload: bytes, max_frame: int = MAX_FRAME) -> bytes:
    """The length-prefixed frame of one payload."""
    if len(payload) > max_frame:
        raise InferenceError(f"frame of {len(payload)} bytes exceeds the limit of {max_frame}")
    return _HEADER.pack(len(payload)) + payload


class FrameDecoder:
    """Cuts a byte stream into frames: `feed(bytes)` returns the payloads completed by those bytes, in order."""

    def __init__(self, max_frame: int = MAX_FRAME) -> None:
        self.max_frame = max_frame
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        frames: list[bytes] = []
        while len(self._buf) >= _HEADER.size:
            (n,) = _HEADER.unpack_from(self._buf)
            if n > self.max_frame:
                raise InferenceError(f"peer announced a frame of {n} bytes, over the limit of {self.max_frame}")
            if len(self._buf) < _HEADER.size + n:
                break
            frames.append(bytes(self._buf[_HEADER.size:_HEADER.size + n]))
            del self._buf[:_HEADER.size + n]
        return frames

    @property
    def pending(self) -> int:
        """Bytes received that do not yet form a whole frame."""
        return len(self._buf)


def _remaining(sock: socket.socket, deadline: float | None) -> None:
    """Bound the next socket call by what is left until `deadline`; TimeoutError when nothing is."""
    if deadline is None:
        return
    left = deadline - time.monotonic()
    if left <= 0:
        raise TimeoutError("the message's deadline passed")
    sock.settimeout(left)


def send_message(sock: socket.socket, message: Any, max_frame: int = MAX_FRAME, *,
                 deadline: float | None = None) -> int:
    """Encode and send one message; returns the frame's size in bytes. OSError when the connection breaks,
    TimeoutError when `deadline` (time.monotonic()) passes first (sendall's timeout bounds the whole send)."""
    frame = encode_frame(packb(message), max_frame)
    _remaining(sock, deadline)
    sock.sendall(frame)
    return len(frame)


def _recv_exactly(sock: socket.socket, n: int, deadline: float | None) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        _remaining(sock, deadline)
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            if buf:
                raise ConnectionError(f"connection closed in the middle of a frame ({len(buf)} of {n} bytes)")
            return None
        buf += chunk
    return bytes(buf)


def recv_message(sock: socket.socket, max_frame: int = MAX_FRAME, *, deadline: float | None = None,
                 frame_timeout_s: float | None = None) -> Any:
    """The next message, or None when the peer closed the connection cleanly between messages.

    ConnectionError when it closed mid-frame, TimeoutError when `deadline` (time.monotonic()) passed before
    the whole message arrived, or `frame_timeout_s` after its header (so a server may wait for a request
    forever, but not for the rest of one), or (with neither) when one recv outlasted the socket's own
    timeout; InferenceError for an oversized frame or malformed bytes.
    """
    header = _recv_exactly(sock, _HEADER.size, deadline)
    if header is None:
        return None
    (n,) = _HEADER.unpack(header)
    if n > max_frame:
        raise InferenceError(f"peer announced a frame of {n} bytes, over the limit of {max_frame}")
    if frame_timeout_s is not None:
        frame_deadline = time.monotonic() + frame_timeout_s
        deadline = frame_deadline if deadline is None else min(deadline, frame_deadline)
    payload = _recv_exactly(sock, n, deadline) if n else b""
    if payload is None:
        raise ConnectionError("connection closed after a frame header")
    return unpackb(payload, max_frame)


_OBS_KEYS = ("wrist", "tactile", "audio", "poses", "widths", "start_pose")


def obs_to_dict(obs: RawObservation) -> dict[str, Any]:
    """A RawObservation as a message body: each history frame an array, widths as floats."""
    return {
        "wrist": [np.asarray(f) for f in obs.wrist],
        "tactile": [np.asarray(f) for f in obs.tactile],
        "audio": np.asarray(obs.audio, dtype=np.float32),
        "poses": [np.asarray(p, dtype=np.float64) for p in obs.poses],
        "widths": [float(w) for w in obs.widths],
        "start_pose": np.asarray(obs.start_pose, dtype=np.float64),
    }


def _arrays(body: Mapping[str, Any], key: str) -> list[np.ndarray]:
    value = body[key]
    if not isinstance(value, list) or not all(isinstance(v, np.ndarray) for v in value):
        raise InferenceError(f"observation: {key!r} must be a list of arrays, got {type(value).__name__}")
    return list(value)


def obs_from_dict(body: Any) -> RawObservation:
    """The RawObservation of a message body (the inverse of obs_to_dict); InferenceError when malformed."""
    if not isinstance(body, dict):
        raise InferenceError(f"observation: expected a map, got {type(body).__name__}")
    missing = [k for k in _OBS_KEYS if k not in body]
    if missing:
        raise InferenceError(f"observation: missing {', '.join(missing)}")
    audio, start = body["audio"], body["start_pose"]
    if not isinstance(audio, np.ndarray) or not isinstance(start, np.ndarray):
        raise InferenceError("observation: 'audio' and 'start_pose' must be arrays")
    widths = body["widths"]
    if not isinstance(widths, list) or not all(isinstance(w, int | float) for w in widths):
        raise InferenceError("observation: 'widths' must be a list of numbers")
    return RawObservation(wrist=_arrays(body, "wrist"), tactile=_arrays(body, "tactile"), audio=audio,
                          poses=_arrays(body, "poses"), widths=[float(w) for w in widths], start_pose=start)
