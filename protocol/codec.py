"""The array codec: msgpack with numpy arrays as one extension type. Never pickle.

An array travels as msgpack ext type 1 whose data is a small fixed header and the raw bytes:

    byte 0      dtype code (DTYPE_CODES below)
    byte 1      ndim (0..MAX_NDIM)
    4*ndim      shape, uint32 little-endian each
    rest        the elements, C order, little-endian; exactly prod(shape) * itemsize bytes

Only the dtypes in the allow-list can be written or read, so nothing can fall back to pickle and
object arrays are refused at the source. The encoder calls one Python hook per array (msgpack's
``default``), the decoder one per array (``ext_hook``); there is no per-map hook, which is what made
the naive codecs slow. Decoded arrays are read-only views on the message buffer (zero copy).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from .errors import BAD_REQUEST, TOO_LARGE, ProtocolError

EXT_NDARRAY = 1
MAX_NDIM = 8

# code -> numpy dtype (little-endian). The table is part of the wire; append only.
DTYPE_CODES: dict[int, np.dtype] = {
    0: np.dtype("|b1"),
    1: np.dtype("|u1"),
    2: np.dtype("|i1"),
    3: np.dtype("<u2"),
    4: np.dtype("<i2"),
    5: np.dtype("<u4"),
    6: np.dtype("<i4"),
    7: np.dtype("<u8"),
    8: np.dtype("<i8"),
    9: np.dtype("<f2"),
    10: np.dtype("<f4"),
    11: np.dtype("<f8"),
}
_CODE_OF: dict[np.dtype, int] = {dt: code for code, dt in DTYPE_CODES.items()}  # keyed by dtype: fast lookup
ALLOWED_DTYPES = tuple(dt.name for dt in DTYPE_CODES.values())
_HEADERS = [struct.Struct(f"<BB{n}I") for n in range(MAX_NDIM + 1)]
if not np.little_endian:  # pragma: no cover
    raise ImportError("koopmanflow.protocol assumes a little-endian machine (x86, ARM)")


@dataclass(frozen=True)
class Limits:
    """Size limits a decoder enforces before it allocates anything."""

    max_message_bytes: int = 64 * 1024 * 1024  # bounds every string, bin, array and map inside it too

    def __post_init__(self):
        if self.max_message_bytes <= 0:
            raise ValueError(f"max_message_bytes must be > 0, got {self.max_message_bytes}")


DEFAULT_LIMITS = Limits()


def _default(obj: Any) -> Any:
    """msgpack hook for what msgpack cannot write itself: numpy arrays and scalars."""
    if isinstance(obj, np.ndarray):
        code = _CODE_OF.get(obj.dtype)
        if code is None and obj.dtype.byteorder == ">":  # big-endian: sent as little-endian
            code = _CODE_OF.get(obj.dtype.newbyteorder("<"))
            if code is not None:
                obj = obj.astype(DTYPE_CODES[code])
        if code is None:
            raise ProtocolError(
                BAD_REQUEST,
                f"cannot send an array of dtype {obj.dtype}; allowed dtypes: {', '.join(ALLOWED_DTYPES)} "
                "(convert it with .astype(...) first; object and string arrays are never sent)",
            )
        if obj.ndim > MAX_NDIM:
            raise ProtocolError(TOO_LARGE, f"array has {obj.ndim} dimensions, at most {MAX_NDIM} are allowed")
        header = _HEADERS[obj.ndim].pack(code, obj.ndim, *obj.shape)
        # tobytes() is C order whatever the memory layout; one copy.
        return msgpack.ExtType(EXT_NDARRAY, header + obj.tobytes())
    if isinstance(obj, np.generic):
        if isinstance(obj, (np.bool_, np.integer, np.floating)):
            return obj.item()
    raise ProtocolError(
        BAD_REQUEST,
        f"cannot encode a value of type {type(obj).__name__}; send numbers, strings, bytes, lists, "
        "dicts and numpy arrays of an allowed dtype",
    )


def _ext_hook(code: int, data: bytes) -> np.ndarray:
    """msgpack hook that turns ext type 1 back into a read-only numpy array (zero copy)."""
    if code != EXT_NDARRAY:
        raise ProtocolError(BAD_REQUEST, f"unknown msgpack extension type {code}; only {EXT_NDARRAY} (ndarray) is used")
    if len(data) < 2:
        raise ProtocolError(BAD_REQUEST, "ndarray extension shorter than its 2-byte header")
    dcode, ndim = data[0], data[1]
    dtype = DTYPE_CODES.get(dcode)
    if dtype is None:
        raise ProtocolError(
            BAD_REQUEST, f"ndarray dtype code {dcode} is not in the allow-list {sorted(DTYPE_CODES)}"
        )
    if ndim > MAX_NDIM:
        raise ProtocolError(TOO_LARGE, f"ndarray has {ndim} dimensions, at most {MAX_NDIM} are allowed")
    hs = _HEADERS[ndim]
    if len(data) < hs.size:
        raise ProtocolError(BAD_REQUEST, f"ndarray header truncated: {len(data)} bytes, need {hs.size}")
    shape = hs.unpack_from(data)[2:]
    n = 1
    for d in shape:
        n *= d
    if n * dtype.itemsize != len(data) - hs.size:
        raise ProtocolError(
            BAD_REQUEST,
            f"ndarray of shape {list(shape)} and dtype {dtype.name} needs {n * dtype.itemsize} bytes, "
            f"the message carries {len(data) - hs.size}",
        )
    return np.frombuffer(data, dtype=dtype, count=n, offset=hs.size).reshape(shape)


def packb(obj: Any) -> bytes:
    """Encode a message (dicts, lists, scalars, str, bytes, numpy arrays) to bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


_EMPTY_EXT = msgpack.ExtType(EXT_NDARRAY, b"")  # packs as 3 bytes (ext8, length 0)


def _ext_bytes(n: int) -> int:
    """Bytes msgpack writes for an extension of an n-byte payload (fixext, ext8, ext16, ext32)."""
    return n + (2 if n in (1, 2, 4, 8, 16) else 3 if n < 256 else 4 if n < 65536 else 6)


def encoded_size(obj: Any) -> int:
    """``len(packb(obj))``, computed without copying any array's data: the size a message would have on
    the wire, for a message that never was bytes (a request from another front end)."""
    extra = 0

    def default(o: Any) -> Any:
        nonlocal extra
        if isinstance(o, np.ndarray):
            extra += _ext_bytes(2 + 4 * o.ndim + o.nbytes) - 3
            return _EMPTY_EXT
        return _default(o)

    return len(msgpack.packb(obj, default=default, use_bin_type=True)) + extra


def unpackb(buf: bytes | bytearray | memoryview, limits: Limits = DEFAULT_LIMITS) -> Any:
    """Decode bytes from :func:`packb`; raises :class:`ProtocolError` (bad_request / too_large) on bad input."""
    if len(buf) > limits.max_message_bytes:
        raise ProtocolError(
            TOO_LARGE,
            f"message is {len(buf)} bytes, the limit is {limits.max_message_bytes}; "
            "send smaller observations or raise the limit on both sides",
        )
    try:
        return msgpack.unpackb(
            buf,
            ext_hook=_ext_hook,
            raw=False,
            use_list=True,
            strict_map_key=True,
        )
    except ProtocolError:
        raise
    except msgpack.ExtraData as e:
        raise ProtocolError(BAD_REQUEST, f"trailing bytes after the message ({e}); send exactly one msgpack object") from None
    except Exception as e:  # OutOfData, FormatError, StackError, ValueError, TypeError (unhashable key), ...
        raise ProtocolError(
            BAD_REQUEST, f"not a valid msgpack message ({type(e).__name__}: {e}); is the peer speaking this protocol?"
        ) from None
