"""Versioned message types of the wire: meta, act request, act reply, error, stats.

Every message is one msgpack map with ``v`` (protocol version) and ``type``; see
docs/protocol.md for the field tables. Parsers check versions first, then types,
then each field, and raise :class:`ProtocolError` with the code a server replies with.

Versions: this side speaks 1 and 2 (``SUPPORTED_VERSIONS``). Version 2 adds to the act request the
observation's age (``obs_age_ms``) and the committed prefix (``prefix``, for real-time chunking),
and to the act reply the echo of the request's ``episode`` and ``step``, the observation's age when
the chunk went out and whether the prefix was used. An act reply or error answers in the request's
version, so a version-1 client is served as before. The meta message is written as version 1 (its
fields did not change) and lists ``versions``, from which a client picks the highest both speak.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from .codec import DEFAULT_LIMITS, Limits, packb, unpackb
from .errors import BAD_REQUEST, ERROR_CODES, NON_FINITE, VERSION, ProtocolError
from .policy import PolicyMetadata

PROTOCOL_VERSION = 2
SUPPORTED_VERSIONS: tuple[int, ...] = (1, 2)
BASE_VERSION = 1
"""The version of the messages whose fields version 2 left alone (meta, stats, reload), so that a
version-1 peer still reads them."""
MAX_NFE = 64
MAX_OBS_AGE_MS = 3.6e6
MAX_ID_CHARS = 128
_INT64_MAX = 2**63 - 1


def _header(msg: Any, expected: str | tuple[str, ...]) -> str:
    """Check a decoded message's version and type; return the type."""
    if not isinstance(msg, dict):
        raise ProtocolError(BAD_REQUEST, f"a message must be a msgpack map, got {type(msg).__name__}")
    v = msg.get("v")
    if v is None:
        raise ProtocolError(BAD_REQUEST, "message has no protocol version field 'v'")
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(BAD_REQUEST, f"field 'v' must be an integer (the protocol version, one of "
                                         f"{list(SUPPORTED_VERSIONS)}), got {type(v).__name__}", _safe_id(msg.get("id")))
    if v not in SUPPORTED_VERSIONS:
        raise ProtocolError(
            VERSION,
            f"message speaks protocol version {v!r}, this side speaks {list(SUPPORTED_VERSIONS)}; "
            "install matching koopmanflow versions on client and server",
            _safe_id(msg.get("id")),
        )
    t = msg.get("type")
    allowed = (expected,) if isinstance(expected, str) else expected
    if not isinstance(t, str) or t not in allowed:
        shown = repr(t) if isinstance(t, (str, int, float, type(None))) else f"a {type(t).__name__}"
        raise ProtocolError(BAD_REQUEST, f"message type {shown}, expected {' or '.join(allowed)}", _safe_id(msg.get("id")))
    return t


def _safe_id(x: Any) -> int | str | None:
    """The request id if it is a valid one, else None (so an error reply can still echo it)."""
    if isinstance(x, bool):
        return None
    if isinstance(x, int) and -_INT64_MAX - 1 <= x <= _INT64_MAX:
        return x
    if isinstance(x, str) and len(x) <= MAX_ID_CHARS:
        return x
    return None


def _optional(msg: Mapping, key: str, rid, ok: Callable[[Any], bool], expected: str):
    """``msg[key]``, or None when it is missing or nil; a BAD_REQUEST naming ``expected`` when ``ok`` fails."""
    x = msg.get(key)
    if x is None:
        return None
    if not ok(x):
        got = repr(x) if len(repr(x)) <= 60 else repr(x)[:57] + "..."  # a request's string may be long
        raise ProtocolError(BAD_REQUEST, f"field {key!r} must be {expected} or nil, got {got}", rid)
    return x


def _opt_int(msg: Mapping, key: str, lo: int, hi: int, rid) -> int | None:
    return _optional(msg, key, rid, lambda x: not isinstance(x, bool) and isinstance(x, int) and lo <= x <= hi,
                     f"an integer in [{lo}, {hi}]")


def _opt_str(msg: Mapping, key: str, rid) -> str | None:
    return _optional(msg, key, rid, lambda x: isinstance(x, str) and len(x) <= MAX_ID_CHARS,
                     f"a string of at most {MAX_ID_CHARS} chars")


def _opt_age(msg: Mapping, key: str, rid) -> float | None:
    x = _optional(msg, key, rid, lambda x: not isinstance(x, bool) and isinstance(x, (int, float)) and 0 <= x <= MAX_OBS_AGE_MS,
                  f"a number of milliseconds in [0, {MAX_OBS_AGE_MS:g}]")
    return None if x is None else float(x)


@dataclass
class ActRequest:
    """Ask for one action chunk. ``obs[k]``: ``(n_obs_steps, *spec.shape)`` in the spec's dtype.

    Version 2: ``obs_age_ms``, the observation's age when the request was sent (the client's clock);
    ``prefix`` (k, action_dim), the actions the client will still execute from its current chunk at
    steps ``step .. step + k - 1`` before this chunk is used (real-time chunking; docs/protocol.md)."""

    id: int | str
    obs: dict[str, np.ndarray]
    episode: int | str | None = None
    step: int = 0
    nfe: int | None = None
    seed: int | None = None
    recording: str | None = None
    rec_step: int | None = None  # the observation's step on the recording's `step` timeline (nil: `step`)
    obs_age_ms: float | None = None
    prefix: np.ndarray | None = None
    v: int = PROTOCOL_VERSION

    def to_wire(self) -> dict:
        msg = {
            "v": self.v, "type": "act", "id": self.id, "episode": self.episode, "step": self.step,
            "obs": self.obs, "nfe": self.nfe, "seed": self.seed, "recording": self.recording,
            "rec_step": self.rec_step,
        }
        if self.v >= 2:
            msg["obs_age_ms"], msg["prefix"] = self.obs_age_ms, self.prefix
        return msg

    @classmethod
    def from_wire(cls, msg: Any) -> "ActRequest":
        _header(msg, "act")
        rid = _safe_id(msg.get("id"))
        if rid is None:
            raise ProtocolError(
                BAD_REQUEST, f"field 'id' must be an int64 or a string of at most {MAX_ID_CHARS} chars, got {msg.get('id')!r}"
            )
        obs = msg.get("obs")
        if not isinstance(obs, dict) or not obs:
            raise ProtocolError(BAD_REQUEST, "field 'obs' must be a non-empty map of name -> ndarray", rid)
        for k, a in obs.items():
            if not isinstance(a, np.ndarray):
                raise ProtocolError(
                    BAD_REQUEST, f"obs[{k!r}] must be an ndarray (msgpack ext type 1), got {type(a).__name__}", rid
                )
        episode = msg.get("episode")
        if episode is not None and _safe_id(episode) is None:
            raise ProtocolError(BAD_REQUEST, f"field 'episode' must be an int64, a short string or nil, got {episode!r}", rid)
        step = _opt_int(msg, "step", 0, _INT64_MAX, rid)
        if step is None:
            raise ProtocolError(BAD_REQUEST, "field 'step' (the observation's step in its episode, an integer >= 0) "
                                             "is required", rid)
        prefix = msg.get("prefix")
        if prefix is not None:
            if not isinstance(prefix, np.ndarray) or prefix.ndim != 2 or prefix.dtype.kind != "f":
                raise ProtocolError(BAD_REQUEST, "field 'prefix' must be a 2-d float ndarray (k, action_dim) or nil, "
                                                 f"got {getattr(prefix, 'shape', type(prefix).__name__)}", rid)
            if not np.isfinite(prefix).all():
                raise ProtocolError(NON_FINITE, "field 'prefix' holds NaN or inf", rid)
        return cls(
            id=rid, obs=obs, episode=episode, step=step,
            nfe=_opt_int(msg, "nfe", 1, MAX_NFE, rid), seed=_opt_int(msg, "seed", 0, _INT64_MAX, rid),
            recording=_opt_str(msg, "recording", rid), rec_step=_opt_int(msg, "rec_step", 0, _INT64_MAX, rid),
            obs_age_ms=_opt_age(msg, "obs_age_ms", rid), prefix=prefix, v=int(msg["v"]),
        )


@dataclass
class ActReply:
    """One chunk: ``actions`` (T, A) float32, energies of v_inv / v_var (T,), timings in ms."""

    id: int | str
    actions: np.ndarray
    energy_inv: np.ndarray
    energy_var: np.ndarray
    queue_ms: float = 0.0
    infer_ms: float = 0.0
    total_ms: float = 0.0
    replica: str = ""
    batch: int = 1
    nfe: int = 1
    checkpoint: str = ""  # which checkpoint made the chunk: '<name>@<first 12 hex of its weights' SHA-256>'
    # version 2: the request's episode and step echoed, the observation's age when the chunk went out
    # (the request's obs_age_ms plus the server's time on it; nil when the request gave none), and
    # whether the policy conditioned on the request's prefix
    episode: int | str | None = None
    step: int | None = None
    obs_age_ms: float | None = None
    prefix_used: bool = False
    v: int = PROTOCOL_VERSION

    def to_wire(self) -> dict:
        msg = {
            "v": self.v, "type": "act_reply", "id": self.id, "actions": self.actions,
            "energy_inv": self.energy_inv, "energy_var": self.energy_var,
            "timing": {"queue_ms": self.queue_ms, "infer_ms": self.infer_ms, "total_ms": self.total_ms},
            "replica": self.replica, "batch": self.batch, "nfe": self.nfe, "checkpoint": self.checkpoint,
        }
        if self.v >= 2:
            msg.update(episode=self.episode, step=self.step, obs_age_ms=self.obs_age_ms, prefix_used=self.prefix_used)
        return msg

    @classmethod
    def from_wire(cls, msg: Mapping) -> "ActReply":
        try:
            t = msg.get("timing") or {}
            a = msg["actions"]
            if not isinstance(a, np.ndarray) or a.ndim != 2:
                raise ValueError(f"'actions' must be a 2-d ndarray, got {getattr(a, 'shape', type(a).__name__)}")
            return cls(
                id=msg["id"], actions=a, energy_inv=msg["energy_inv"], energy_var=msg["energy_var"],
                queue_ms=float(t.get("queue_ms", math.nan)), infer_ms=float(t.get("infer_ms", math.nan)),
                total_ms=float(t.get("total_ms", math.nan)), replica=str(msg.get("replica", "")),
                batch=int(msg.get("batch", 1)), nfe=int(msg.get("nfe", 0)),
                checkpoint=str(msg.get("checkpoint") or ""), episode=msg.get("episode"), step=msg.get("step"),
                obs_age_ms=None if msg.get("obs_age_ms") is None else float(msg["obs_age_ms"]),
                prefix_used=bool(msg.get("prefix_used", False)), v=int(msg.get("v", PROTOCOL_VERSION)),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ProtocolError(BAD_REQUEST, f"malformed act_reply: {e}") from None


@dataclass
class ErrorReply:
    """A refused or failed request: a code from ERROR_CODES and a message a person can act on."""

    code: str
    message: str
    id: int | str | None = None
    replica: str = ""
    v: int = PROTOCOL_VERSION

    def to_wire(self) -> dict:
        return {"v": self.v, "type": "error", "id": self.id, "code": self.code, "message": self.message,
                "replica": self.replica}

    @classmethod
    def from_wire(cls, msg: Mapping) -> "ErrorReply":
        code = msg.get("code")
        if code not in ERROR_CODES:
            raise ProtocolError(BAD_REQUEST, f"error reply with unknown code {code!r}")
        return cls(code=code, message=str(msg.get("message", "")), id=_safe_id(msg.get("id")),
                   replica=str(msg.get("replica", "")), v=int(msg.get("v", PROTOCOL_VERSION)))

    def to_exception(self) -> ProtocolError:
        return ProtocolError(self.code, self.message, self.id)


@dataclass
class Meta:
    """A replica's first word: who it is and what it serves (answered on ``<prefix>/<policy>/meta``)."""

    policy: PolicyMetadata
    replica: str
    max_batch: int = 1
    server_version: str = ""
    max_message_bytes: int = DEFAULT_LIMITS.max_message_bytes
    extra: dict = field(default_factory=dict)
    versions: tuple[int, ...] = SUPPORTED_VERSIONS  # the act versions the replica speaks ((1,): a version-1 server)

    def to_wire(self) -> dict:
        return {"v": BASE_VERSION, "type": "meta", "policy": self.policy.to_wire(), "replica": self.replica,
                "max_batch": self.max_batch, "server_version": self.server_version,
                "max_message_bytes": self.max_message_bytes, "extra": self.extra, "versions": list(self.versions)}

    def act_version(self) -> int:
        """The highest act version both this side and the replica speak."""
        both = set(SUPPORTED_VERSIONS) & set(self.versions)
        if not both:
            raise ProtocolError(VERSION, f"the replica speaks protocol versions {list(self.versions)}, this side "
                                         f"{list(SUPPORTED_VERSIONS)}; install matching koopmanflow versions")
        return max(both)

    @classmethod
    def from_wire(cls, msg: Any) -> "Meta":
        _header(msg, "meta")
        try:
            return cls(policy=PolicyMetadata.from_wire(msg["policy"]), replica=str(msg["replica"]),
                       max_batch=int(msg.get("max_batch", 1)), server_version=str(msg.get("server_version", "")),
                       max_message_bytes=int(msg.get("max_message_bytes", DEFAULT_LIMITS.max_message_bytes)),
                       extra=dict(msg.get("extra") or {}),
                       versions=tuple(int(x) for x in (msg.get("versions") or [msg["v"]])))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ProtocolError(BAD_REQUEST, f"malformed meta message: {type(e).__name__}: {e}") from None


@dataclass
class ReloadRequest:
    """Admin: swap the replica to another checkpoint (``ckpt`` None: the one it was started with, read
    again). Sent to ``<prefix>/<policy>/admin/<replica>``; ``token`` must equal the server's admin token."""

    token: str
    ckpt: str | None = None

    def to_wire(self) -> dict:
        return {"v": BASE_VERSION, "type": "reload", "token": self.token, "ckpt": self.ckpt}

    @classmethod
    def from_wire(cls, msg: Any) -> "ReloadRequest":
        _header(msg, "reload")
        token, ckpt = msg.get("token"), msg.get("ckpt")
        if not isinstance(token, str) or len(token) > 1024:
            raise ProtocolError(BAD_REQUEST, "field 'token' (the server's admin token) must be a string")
        if ckpt is not None and (not isinstance(ckpt, str) or len(ckpt) > 4096):
            raise ProtocolError(BAD_REQUEST, "field 'ckpt' must be a checkpoint directory path on the server, or nil")
        return cls(token=token, ckpt=ckpt)


@dataclass
class ReloadReply:
    """The replica now serves ``checkpoint`` (``previous`` before); ``load_s``: seconds to load and warm it."""

    checkpoint: str
    previous: str
    load_s: float = 0.0
    replica: str = ""

    def to_wire(self) -> dict:
        return {"v": BASE_VERSION, "type": "reload_reply", "checkpoint": self.checkpoint,
                "previous": self.previous, "load_s": self.load_s, "replica": self.replica}

    @classmethod
    def from_wire(cls, msg: Any) -> "ReloadReply":
        _header(msg, "reload_reply")
        return cls(checkpoint=str(msg.get("checkpoint", "")), previous=str(msg.get("previous", "")),
                   load_s=float(msg.get("load_s", 0.0)), replica=str(msg.get("replica", "")))


def encode(msg: ActRequest | ActReply | ErrorReply | Meta | ReloadRequest | ReloadReply) -> bytes:
    """Bytes of one message."""
    return packb(msg.to_wire())


def decode_request(buf: bytes | memoryview, limits: Limits = DEFAULT_LIMITS) -> ActRequest:
    """Parse an act request; raises ProtocolError with the code to reply with."""
    return ActRequest.from_wire(unpackb(buf, limits))


def decode_reply(buf: bytes | memoryview, limits: Limits = DEFAULT_LIMITS) -> ActReply | ErrorReply:
    """Parse what an act queryable answered: a chunk or an error."""
    msg = unpackb(buf, limits)
    t = _header(msg, ("act_reply", "error"))
    return ActReply.from_wire(msg) if t == "act_reply" else ErrorReply.from_wire(msg)


def decode_meta(buf: bytes | memoryview, limits: Limits = DEFAULT_LIMITS) -> Meta:
    return Meta.from_wire(unpackb(buf, limits))


def encode_stats(stats: Mapping[str, Any]) -> bytes:
    return packb({"v": BASE_VERSION, "type": "stats", **stats})


def decode_stats(buf: bytes | memoryview) -> dict:
    msg = unpackb(buf)
    _header(msg, "stats")
    return msg
