"""A koopmanflow client written from docs/protocol.md alone: zenoh + msgpack + numpy, nothing of this package.

It is what the reliability suite (tests/reliability/fuzz.py, tests/reliability/soak.py, tests/server/test_fuzz.py) talks to
kf-serve with, so the document is checked by code that cannot lean on the package's own codec:

    from tests.reliability.wire_client import WireClient
    with WireClient("tcp/127.0.0.1:7447") as c:
        meta = c.meta("kf/dexart-bucket")[0]
        reply = c.act(meta["replica"], "kf/dexart-bucket", obs, step=0)   # a dict: act_reply or error

Send raw bytes with :meth:`WireClient.query` to see what the server answers to anything at all.
"""

from __future__ import annotations

import json
import struct

import msgpack
import numpy as np
import zenoh

VERSION = 1
EXT_NDARRAY = 1
# docs/protocol.md, "Encoding": dtype codes 0..11 in this order
DTYPES = ["bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float16", "float32",
          "float64"]
CODE = {np.dtype(n): i for i, n in enumerate(DTYPES)}


def _default(obj):
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
        head = struct.pack(f"<BB{a.ndim}I", CODE[np.dtype(a.dtype.name)], a.ndim, *a.shape)
        return msgpack.ExtType(EXT_NDARRAY, head + a.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext(code: int, data: bytes):
    if code != EXT_NDARRAY:
        return msgpack.ExtType(code, data)
    dt, ndim = np.dtype(DTYPES[data[0]]).newbyteorder("<"), data[1]
    shape = struct.unpack_from(f"<{ndim}I", data, 2)
    return np.frombuffer(data, dtype=dt, offset=2 + 4 * ndim).reshape(shape)


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(buf: bytes):
    return msgpack.unpackb(buf, ext_hook=_ext, raw=False)


def client_config(endpoint: str) -> zenoh.Config:
    """docs/protocol.md, "Zenoh settings a client needs"."""
    cfg = zenoh.Config()
    for key, value in (("mode", "peer"), ("connect/endpoints", [endpoint]), ("listen/endpoints", []),
                       ("scouting/multicast/enabled", False), ("transport/shared_memory/enabled", False)):
        cfg.insert_json5(key, json.dumps(value))
    return cfg


class WireClient:
    """One Zenoh session to a server; every call is one query and returns what came back."""

    def __init__(self, endpoint: str):
        self.session = zenoh.open(client_config(endpoint))

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> "WireClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def meta(self, base: str, timeout: float = 5.0) -> list[dict]:
        """Every replica's meta message of policy ``base`` ('<prefix>/<policy>'), or of all with '<prefix>/*'."""
        out = []
        for r in self.session.get(f"{base}/meta", timeout=timeout,
                                  consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is not None:
                out.append(unpack(r.ok.payload.to_bytes()))
        return out

    def query(self, key: str, payload: bytes, timeout: float = 5.0) -> list[tuple[str, object]]:
        """Send raw bytes; one entry per reply: ('ok', message), ('error', message), ('zenoh', text) for
        Zenoh's own error reply (its payload is not msgpack: 'Timeout') or ('undecodable', bytes)."""
        out = []
        for r in self.session.get(key, payload=payload, timeout=timeout):
            kind, sample = ("ok", r.ok) if r.ok is not None else ("error", r.err)
            raw = sample.payload.to_bytes()
            try:
                out.append((kind, unpack(raw)))
            except Exception:
                out.append(("zenoh", raw.decode("utf-8", "replace")) if kind == "error" else ("undecodable", raw))
        return out

    def act(self, replica: str, base: str, obs: dict, *, step: int, rid=1, timeout: float = 5.0, **fields) -> dict:
        """One act request to one replica; returns the decoded reply (act_reply or error message)."""
        msg = {"v": VERSION, "type": "act", "id": rid, "obs": obs, "step": step, **fields}
        replies = self.query(f"{base}/act/{replica}", pack(msg), timeout)
        if len(replies) != 1:
            raise RuntimeError(f"expected one reply, got {replies!r}")
        kind, body = replies[0]
        if kind not in ("ok", "error"):
            raise RuntimeError(f"not a protocol reply: {kind} {body!r}")
        return body
