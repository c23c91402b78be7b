"""msgpack with NumPy arrays, in the wire format of the `openpi-client` package.

openpi's clients and servers exchange msgpack maps whose numpy values are replaced by
small maps (the format below); speaking it byte for byte lets any openpi client drive a
driftjax policy. Unlike pickle-based schemes nothing here can execute code, and unlike
openpi's own decoder this one validates what it is sent, because the policy server
decodes bytes from the network:

  ndarray -> {b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": dtype.str, b"shape": [dims]}
  numpy scalar -> {b"__npgeneric__": True, b"data": <python scalar>, b"dtype": dtype.str}

Object, void (structured) and complex dtypes are refused both ways (openpi refuses them
when packing too).
"""

from __future__ import annotations

from typing import Any

import math

import msgpack
import numpy as np

# Kinds a payload may carry: bool, signed/unsigned int, float, and fixed-width strings.
_ALLOWED_KINDS = frozenset("biufUS")


class DecodeError(ValueError):
    """Bytes that are not a valid msgpack-numpy message."""


def _encode_default(obj: Any) -> Any:
    """msgpack's `default` hook: numpy arrays and scalars -> openpi's tagged maps."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in _ALLOWED_KINDS:
        raise TypeError(f"cannot encode numpy dtype {obj.dtype} (kind {obj.dtype.kind!r})")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _decode_dtype(tag: Any) -> np.dtype:
    if isinstance(tag, bytes):
        tag = tag.decode("ascii", "replace")
    if not isinstance(tag, str):
        raise DecodeError(f"array dtype tag must be a string, got {type(tag).__name__}")
    try:
        dtype = np.dtype(tag)
    except TypeError as err:
        raise DecodeError(f"unknown array dtype {tag!r}") from err
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise DecodeError(f"array dtype {tag!r} is not allowed (object, void, complex)")
    if dtype.itemsize == 0:
        raise DecodeError(f"array dtype {tag!r} has no size")
    return dtype


def _decode_hook(obj: dict) -> Any:
    """msgpack's `object_hook`: tagged maps -> numpy values, checked for consistency."""
    if b"__ndarray__" in obj:
        dtype = _decode_dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(d, int) and d >= 0 for d in shape):
            raise DecodeError(f"array shape must be a list of non-negative ints, got {shape!r}")
        if not isinstance(data, bytes):
            raise DecodeError(f"array data must be bytes, got {type(data).__name__}")
        expected = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
        if len(data) != expected:
            raise DecodeError(
                f"array of shape {tuple(shape)} and dtype {dtype.str} needs {expected} bytes, got {len(data)}"
            )
        # A copy: the message buffer is read-only and would pin the whole message in memory.
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if b"__npgeneric__" in obj:
        dtype = _decode_dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as err:
            raise DecodeError(f"bad numpy scalar {obj.get(b'data')!r} of dtype {dtype.str}") from err
    return obj


def packb(obj: Any) -> bytes:
    """Python/numpy object (dicts, lists, str, numbers, arrays) -> msgpack bytes."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """msgpack bytes -> Python object with numpy arrays restored.

    Raises:
      DecodeError: bytes that are not one complete msgpack value, or a malformed array.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    try:
        return msgpack.unpackb(bytes(data), object_hook=_decode_hook, raw=False)
    except DecodeError:
        raise
    except Exception as err:  # msgpack raises ExtraData, FormatError, StackError, ValueError, ...
        raise DecodeError(f"not a msgpack message: {type(err).__name__}: {err}") from err
