"""The wire format of `vidar serve` and its client `policy=remote`: msgpack with numpy arrays, byte-compatible
with openpi-client (below both, so neither imports the other).

An array travels as the map `{"__ndarray__": True, "data": <raw bytes>, "dtype": "<f4", "shape": [..]}`
and a numpy scalar as `{"__npgeneric__": True, "data": <value>, "dtype": ".."}`, the encoding of
openpi's `msgpack_numpy` (keys as msgpack bytes; both bytes and str keys are read). Nothing is ever
unpickled: only boolean, integer and floating-point dtypes are accepted, and a declared shape must
match the bytes that come with it, so a message can neither run code nor make numpy read memory it
does not own.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import msgpack
import numpy as np

from vidar.errors import VidarError

DTYPE_KINDS = "biuf"  # bool, int, uint, float: what observations and actions are made of
MAX_CONTAINERS = 10_000
"""Maps and lists one message may hold (a request has a few dozen); a message of millions of empty maps fits
under any byte limit and would take seconds and GBs to decode."""
MAX_STR_BYTES = 2**20
"""The longest string one message may carry (prompts are capped far lower by the request reader)."""
NDARRAY, NPGENERIC, DATA, DTYPE, SHAPE = b"__ndarray__", b"__npgeneric__", b"data", b"dtype", b"shape"


class WireError(VidarError):
    """A message that cannot be decoded (not msgpack, a bad array, a refused dtype)."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in DTYPE_KINDS:
        raise WireError(f"cannot send a numpy array of dtype {obj.dtype} (only bool, int, uint and float travel)")
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        return {NDARRAY: True, DATA: array.tobytes(), DTYPE: array.dtype.str, SHAPE: list(array.shape)}
    if isinstance(obj, np.generic):
        return {NPGENERIC: True, DATA: obj.item(), DTYPE: obj.dtype.str}
    raise TypeError(f"cannot send an object of type {type(obj).__name__} over the wire")


def _field(obj: dict, key: bytes) -> Any:
    if key in obj:
        return obj[key]
    return obj.get(key.decode())


def _decode(obj: dict) -> Any:
    if _field(obj, NDARRAY):
        dtype = _dtype(_field(obj, DTYPE))
        shape = _field(obj, SHAPE)
        data = _field(obj, DATA)
        if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise WireError(f"an array's shape must be a list of non-negative integers, got {shape!r}")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise WireError(f"an array's data must be bytes, got {type(data).__name__}")
        expected = math.prod(shape) * dtype.itemsize
        if len(data) != expected:
            raise WireError(f"an array of shape {list(shape)} and dtype {dtype} needs {expected} bytes, "
                            f"the message carries {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # writable, owns its memory
    if _field(obj, NPGENERIC):
        dtype = _dtype(_field(obj, DTYPE))
        try:
            return dtype.type(_field(obj, DATA))
        except (TypeError, ValueError, OverflowError) as exc:
            raise WireError(f"a numpy scalar of dtype {dtype} cannot hold {_field(obj, DATA)!r}") from exc
    return obj


def _dtype(name: Any) -> np.dtype:
    if isinstance(name, bytes):
        name = name.decode(errors="replace")
    try:
        dtype = np.dtype(str(name))
    except TypeError as exc:
        raise WireError(f"unknown array dtype {name!r}") from exc
    if dtype.kind not in DTYPE_KINDS or dtype.hasobject or dtype.fields is not None:
        raise WireError(f"refused array dtype {name!r}: only bool, int, uint and float arrays are accepted "
                        "(object arrays would be unpickled)")
    return dtype


def pack(obj: Any) -> bytes:
    """`obj` (dicts, lists, numbers, strings, numpy arrays and scalars) as one msgpack message."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(message: bytes, max_bytes: int | None = None) -> Any:
    """The object in one msgpack message; WireError for anything but well-formed msgpack of accepted types."""
    if not isinstance(message, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary msgpack message, got {type(message).__name__}")
    if max_bytes is not None and len(message) > max_bytes:
        raise WireError(f"message of {len(message) / 2**20:.1f} MiB is over the server's limit of "
                        f"{max_bytes / 2**20:.1f} MiB (serve.max_message_mb); send smaller images")
    budget = [MAX_CONTAINERS]

    def counted(obj: Any) -> Any:
        budget[0] -= 1
        if budget[0] < 0:
            raise WireError(f"the message holds more than {MAX_CONTAINERS} maps and lists; a request needs a few dozen")
        return obj

    try:
        return msgpack.unpackb(message, object_hook=lambda obj: _decode(counted(obj)), list_hook=counted, raw=False,
                               max_str_len=MAX_STR_BYTES, max_array_len=MAX_CONTAINERS, max_map_len=MAX_CONTAINERS)
    except WireError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException, msgpack.StackError) as exc:
        raise WireError(f"not a valid msgpack message ({type(exc).__name__}: {exc})") from exc


class _HideCredentials(logging.Filter):
    """websockets logs every handshake header at DEBUG; the Authorization header's value must not reach a log."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and len(args) == 2 and str(args[0]).lower() == "authorization":
            record.args = (args[0], "[hidden]")
        return True


def hide_credentials() -> None:
    """Keep API keys out of websockets' own (client and server) debug logs; safe to call again."""
    for name in ("websockets.server", "websockets.client"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, _HideCredentials) for f in logger.filters):
            logger.addFilter(_HideCredentials())
