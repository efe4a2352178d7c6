"""`InProcessSource`: a `Policy` driven directly, no network (kf-eval and tests use it).

Same ChunkSource interface as PolicyClient, so the executor and runner are the same code whether
the policy is local or served: offline and served numbers match by construction.
"""

from __future__ import annotations

import time
from typing import Mapping

import numpy as np

from koopmanflow.protocol import ActRequest, Policy, PolicyMetadata, ProtocolError
from koopmanflow.protocol.validate import validate_obs

from .chunk import Chunk, PolicyError


class InProcessSource:
    def __init__(self, policy: Policy):
        self.policy = policy
        self._meta = policy.metadata

    @property
    def metadata(self) -> PolicyMetadata:
        return self._meta

    def _checked(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        # the same checks the server makes, so a bad observation fails here as it would over the wire
        try:
            return validate_obs(ActRequest(id=0, obs=dict(obs)), self._meta)
        except ProtocolError as e:
            raise PolicyError.from_protocol(e) from None

    def act(self, obs: Mapping[str, np.ndarray], *, episode=None, step: int = 0, nfe: int | None = None,
            seed: int | None = None, recording: str | None = None, rec_step: int | None = None,
            prefix: np.ndarray | None = None) -> Chunk:
        """ChunkSource.act; ``episode``, ``recording`` and ``rec_step`` are for a server's logs and unused here.
        ``prefix``: the committed actions, for a policy that ``accepts_prefix`` (ignored by any other)."""
        checked = self._checked(obs)
        t0 = time.perf_counter()
        kw = {}
        if prefix is not None and len(prefix) and getattr(self.policy, "accepts_prefix", False):
            kw["prefixes"] = [np.asarray(prefix, np.float32)]
        out = self.policy.infer({k: v[None] for k, v in checked.items()}, nfe=nfe or self._meta.default_nfe,
                                seeds=[seed], **kw)
        return _row(out, 0, step, (time.perf_counter() - t0) * 1e3, 1)

    def act_samples(self, obs: Mapping[str, np.ndarray], seeds: list[int | None], *, episode=None, step: int = 0,
                    nfe: int | None = None) -> list[Chunk]:
        """One chunk per noise seed for one observation, in one batched call (the executor's ``bid``):
        row i equals ``act(obs, seed=seeds[i])``."""
        checked = self._checked(obs)
        n = len(seeds)
        t0 = time.perf_counter()
        out = self.policy.infer({k: np.repeat(v[None], n, axis=0) for k, v in checked.items()},
                                nfe=nfe or self._meta.default_nfe, seeds=list(seeds))
        ms = (time.perf_counter() - t0) * 1e3
        return [_row(out, i, step, ms, n) for i in range(n)]


def _row(out: Mapping[str, np.ndarray], i: int, step: int, ms: float, batch: int) -> Chunk:
    """Row i of a batched ``infer`` as the Chunk a server's reply would give (its time: the whole call's)."""
    return Chunk(actions=np.asarray(out["actions"][i], np.float32), energy_inv=np.asarray(out["energy_inv"][i]),
                 energy_var=np.asarray(out["energy_var"][i]), step=step, rtt_ms=ms, infer_ms=ms, total_ms=ms,
                 replica="local", batch=batch)
