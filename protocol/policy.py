"""The small `Policy` interface the server serves, and the metadata that describes a policy.

As in openpi, the server does not care what is behind the interface: a `LocalPolicy` over a
checkpoint, a test double, a wrapper that records. Unlike openpi, `infer` is batched (a leading
batch axis B on every array), because the server batches queries from many clients into one call.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from .codec import ALLOWED_DTYPES


@dataclass(frozen=True)
class ArraySpec:
    """Shape and dtype of one observation entry, for ONE time step (no batch or time axis)."""

    shape: tuple[int, ...]
    dtype: str = "float32"
    np_dtype: np.dtype = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "shape", tuple(int(d) for d in self.shape))
        if any(d < 0 for d in self.shape):
            raise ValueError(f"ArraySpec shape must be non-negative, got {self.shape}")
        if self.dtype not in ALLOWED_DTYPES:
            raise ValueError(f"ArraySpec dtype {self.dtype!r} is not one of {ALLOWED_DTYPES}")
        object.__setattr__(self, "np_dtype", np.dtype(self.dtype))  # compared on the hot path
    def to_wire(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> "ArraySpec":
        return cls(shape=tuple(d["shape"]), dtype=str(d.get("dtype", "float32")))


@dataclass(frozen=True)
class PolicyMetadata:
    """What a client needs to talk to a policy: observation spec, chunk geometry, defaults.

    ``horizon`` (T) is the chunk length the policy returns; the client executes ``n_action_steps``
    of each chunk and stacks ``n_obs_steps`` observations per request.
    """

    name: str
    obs_spec: Mapping[str, ArraySpec]
    action_dim: int
    horizon: int
    n_obs_steps: int = 1
    n_action_steps: int = 1
    default_nfe: int = 1
    num_params: int = 0
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if not self.obs_spec:
            raise ValueError("PolicyMetadata.obs_spec is empty; a policy needs at least one observation entry")
        for v, name in ((self.action_dim, "action_dim"), (self.horizon, "horizon"), (self.n_obs_steps, "n_obs_steps"),
                        (self.n_action_steps, "n_action_steps"), (self.default_nfe, "default_nfe")):
            if int(v) < 1:
                raise ValueError(f"PolicyMetadata.{name} must be >= 1, got {v}")
        if self.n_action_steps > self.horizon:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) > horizon ({self.horizon})")
        for b, name in ((self.action_low, "action_low"), (self.action_high, "action_high")):
            if b is not None and len(b) != self.action_dim:
                raise ValueError(f"PolicyMetadata.{name} has {len(b)} entries, action_dim is {self.action_dim}")

    def to_wire(self) -> dict:
        return {
            "name": self.name,
            "obs_spec": {k: s.to_wire() for k, s in self.obs_spec.items()},
            "action_dim": int(self.action_dim),
            "horizon": int(self.horizon),
            "n_obs_steps": int(self.n_obs_steps),
            "n_action_steps": int(self.n_action_steps),
            "default_nfe": int(self.default_nfe),
            "num_params": int(self.num_params),
            "action_low": None if self.action_low is None else [float(x) for x in self.action_low],
            "action_high": None if self.action_high is None else [float(x) for x in self.action_high],
            "extra": dict(self.extra),
        }

    @classmethod
    def from_wire(cls, d: Mapping[str, Any]) -> "PolicyMetadata":
        low, high = d.get("action_low"), d.get("action_high")
        return cls(
            name=str(d["name"]),
            obs_spec={str(k): ArraySpec.from_wire(v) for k, v in d["obs_spec"].items()},
            action_dim=int(d["action_dim"]),
            horizon=int(d["horizon"]),
            n_obs_steps=int(d.get("n_obs_steps", 1)),
            n_action_steps=int(d.get("n_action_steps", 1)),
            default_nfe=int(d.get("default_nfe", 1)),
            num_params=int(d.get("num_params", 0)),
            action_low=None if low is None else tuple(float(x) for x in low),
            action_high=None if high is None else tuple(float(x) for x in high),
            extra=dict(d.get("extra") or {}),
        )


REQUEST_SLACK_BYTES = 64 * 1024
"""what an act request may carry beyond its observation arrays: header, id, recording name, strings."""


def request_limit(meta: PolicyMetadata) -> int:
    """The default ``max_message_bytes`` of a server of this policy: twice the bytes of the observation
    arrays of one request (n_obs_steps steps of every obs_spec entry) plus 64 KiB for the rest. A dexart
    request (512 x 3 point cloud + 30-d state, two steps) is 13 kB; its limit is 90,592 bytes."""
    arrays = sum(meta.n_obs_steps * int(np.prod(s.shape, dtype=np.int64)) * np.dtype(s.dtype).itemsize
                 for s in meta.obs_spec.values())
    return int(2 * arrays + REQUEST_SLACK_BYTES)


@runtime_checkable
class Policy(Protocol):
    """What the server serves.

    ``infer(obs)``: ``obs[k]`` has shape ``(B, n_obs_steps, *obs_spec[k].shape)`` and the spec's
    dtype (the server validated it). Returns a mapping with ``actions`` float32 ``(B, T, A)`` in env
    units and ``energy_inv`` / ``energy_var`` float32 ``(B, T)``. ``nfe`` None means the policy's
    default; ``seeds`` is None or one optional int per batch row (reproducible sampling).
    ``reset()`` forgets any per-episode state (KoopmanFlow has none; a wrapper may).

    Optional: a policy with ``accepts_prefix`` true also takes ``infer(..., prefixes=[...])``, one
    (k, A) array in env units or None per row (the committed actions of real-time chunking, protocol 2),
    and returns ``prefix_used`` (B,) bool beside the chunk. The server passes prefixes only to such a policy.
    """

    @property
    def metadata(self) -> PolicyMetadata: ...

    def infer(
        self, obs: Mapping[str, np.ndarray], *, nfe: int | None = None, seeds: Sequence[int | None] | None = None
    ) -> Mapping[str, np.ndarray]: ...

    def reset(self) -> None: ...
