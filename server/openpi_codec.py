"""openpi's msgpack-numpy format, re-implemented (the openpi endpoint's codec; server/openpi_ws.py).

As openpi-client's ``msgpack_numpy`` writes it: an ndarray is a map ``{b"__ndarray__": True, b"data":
<raw bytes, C order>, b"dtype": <numpy dtype.str, e.g. "<f4">, b"shape": [dims]}``, a numpy scalar
``{b"__npgeneric__": True, b"data": <number>, b"dtype": ...}``. Only the dtypes of
``koopmanflow.protocol.ALLOWED_DTYPES`` are read or written (looked up in a table, never parsed); object,
void, string and complex arrays are refused, so nothing can reach pickle.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from koopmanflow.protocol import ALLOWED_DTYPES, BAD_REQUEST, TOO_LARGE, ProtocolError
from koopmanflow.protocol.codec import MAX_NDIM

_ND, _NPG = b"__ndarray__", b"__npgeneric__"
_DTYPE_OF: dict[str, np.dtype] = {np.dtype(n).str: np.dtype(n) for n in ALLOWED_DTYPES}
"""dtype.str as openpi writes it ('<f4', '|u1', '|b1', ...) -> dtype; the only dtypes read or written."""
_INT64_MAX = 2**63 - 1
DEFAULT_MAX_BYTES = 64 * 1024 * 1024


def _dtype(d: Any) -> np.dtype:
    if isinstance(d, bytes):
        d = d.decode("ascii", "replace")
    dt = _DTYPE_OF.get(d) if isinstance(d, str) else None
    if dt is None:
        shown = repr(d) if isinstance(d, (str, int, float, type(None))) else f"a {type(d).__name__}"
        raise ProtocolError(BAD_REQUEST, f"array dtype {shown} is not allowed; allowed: {', '.join(sorted(_DTYPE_OF))} "
                                         f"({', '.join(ALLOWED_DTYPES)}, little-endian); object, string, void and "
                                         "complex arrays are never read")
    return dt


def _decode_array(m: dict) -> np.ndarray:
    dt = _dtype(m.get(b"dtype"))
    data, shape = m.get(b"data"), m.get(b"shape")
    if not isinstance(data, bytes):
        raise ProtocolError(BAD_REQUEST, f"an ndarray's b'data' must be raw bytes, got {type(data).__name__}")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM or not all(
            isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= _INT64_MAX for d in shape):
        raise ProtocolError(BAD_REQUEST, f"an ndarray's b'shape' must be a list of at most {MAX_NDIM} non-negative "
                                         f"integers, got {shape!r}"[:300])
    n = math.prod(shape)
    if n * dt.itemsize != len(data):
        raise ProtocolError(BAD_REQUEST, f"ndarray of shape {shape} and dtype {dt.name} needs {n * dt.itemsize} bytes, "
                                         f"the message carries {len(data)}")
    if n == 0:
        return np.zeros(shape, dt)
    return np.frombuffer(data, dtype=dt).reshape(shape)  # read-only view on the message (zero copy)


def _decode_scalar(m: dict) -> np.generic:
    dt = _dtype(m.get(b"dtype"))
    x = m.get(b"data")
    if not isinstance(x, (bool, int, float)):
        raise ProtocolError(BAD_REQUEST, f"a numpy scalar's b'data' must be a number, got {type(x).__name__}")
    try:
        return dt.type(x)
    except (OverflowError, ValueError, TypeError) as e:
        raise ProtocolError(BAD_REQUEST, f"numpy scalar {x!r} does not fit dtype {dt.name}: {e}") from None


def _object_hook(m: dict) -> Any:
    if _ND in m:
        return _decode_array(m)
    if _NPG in m:
        return _decode_scalar(m)
    return m


def _ext_hook(code: int, data: bytes) -> Any:
    raise ProtocolError(BAD_REQUEST, f"msgpack extension type {code} in an openpi message; openpi's msgpack-numpy "
                                     "sends arrays as maps with b'__ndarray__', never as extension types")


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = obj if obj.dtype.byteorder != ">" else obj.astype(obj.dtype.newbyteorder("<"))
        if a.dtype.str not in _DTYPE_OF:
            raise ProtocolError(BAD_REQUEST, f"cannot send an array of dtype {obj.dtype}; allowed: {', '.join(ALLOWED_DTYPES)}")
        if a.ndim > MAX_NDIM:
            raise ProtocolError(TOO_LARGE, f"array has {a.ndim} dimensions, at most {MAX_NDIM} are allowed")
        return {_ND: True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, (np.bool_, np.integer, np.floating)) and obj.dtype.str in _DTYPE_OF:
        return {_NPG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise ProtocolError(BAD_REQUEST, f"cannot encode a value of type {type(obj).__name__} as msgpack-numpy")


def packb(obj: Any) -> bytes:
    """Bytes of ``obj`` in openpi's msgpack-numpy format (what ``openpi_client.msgpack_numpy.unpackb`` reads)."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpackb(buf: bytes | bytearray | memoryview, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Decode one msgpack-numpy message (as ``openpi_client.msgpack_numpy.packb`` writes it); raises
    ProtocolError (bad_request, too_large) on anything else, a refused dtype included."""
    if len(buf) > max_bytes:
        raise ProtocolError(TOO_LARGE, f"message is {len(buf)} bytes, this endpoint takes at most {max_bytes}")
    try:
        return msgpack.unpackb(buf, object_hook=_object_hook, ext_hook=_ext_hook, raw=False, use_list=True,
                               strict_map_key=True)
    except ProtocolError:
        raise
    except msgpack.ExtraData:
        raise ProtocolError(BAD_REQUEST, "trailing bytes after the message; send one msgpack map per frame") from None
    except Exception as e:  # OutOfData, FormatError, StackError, ValueError, TypeError (unhashable key), ...
        raise ProtocolError(BAD_REQUEST, f"not a msgpack-numpy message ({type(e).__name__}: {e}); send the "
                                         "observation dict packed with openpi_client.msgpack_numpy") from None


__all__ = ["packb", "unpackb"]
