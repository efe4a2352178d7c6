"""What a chunk source returns, what the client raises, and the interface the executor drives."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Protocol

import numpy as np

from koopmanflow.protocol import PolicyMetadata, ProtocolError


@dataclass
class Chunk:
    """An action chunk asked for at env step ``step``: ``actions[i]`` is meant for step ``step + i``."""

    actions: np.ndarray  # (T, A) float32, env units
    energy_inv: np.ndarray  # (T,)
    energy_var: np.ndarray  # (T,)
    step: int = 0
    rtt_ms: float = float("nan")  # client round trip (encode, network, server, decode)
    queue_ms: float = float("nan")
    infer_ms: float = float("nan")
    total_ms: float = float("nan")  # server-side, arrival to reply
    replica: str = ""
    batch: int = 1
    attempts: int = 1  # 1 + retries it took
    failovers: int = 0  # times it moved to another replica


class PolicyError(Exception):
    """The server refused or failed a request; ``code`` is one of the wire error codes."""

    def __init__(self, code: str, message: str, replica: str = ""):
        super().__init__(f"[{code}] {message}" + (f" (replica {replica})" if replica else ""))
        self.code, self.message, self.replica = code, message, replica

    @classmethod
    def from_protocol(cls, e: ProtocolError, replica: str = "") -> "PolicyError":
        return cls(e.code, e.message, replica)


class PolicyTimeout(Exception):
    """No live replica answered in time (after retries and failover)."""


class HandshakeError(Exception):
    """The server could not be found, speaks another protocol version, or serves an incompatible spec."""


class ChunkSource(Protocol):
    """Anything that turns stacked observations into a chunk: a PolicyClient, an in-process policy."""

    @property
    def metadata(self) -> PolicyMetadata: ...

    def act(self, obs: Mapping[str, np.ndarray], *, episode: int | str | None = None, step: int = 0,
            nfe: int | None = None, seed: int | None = None, recording: str | None = None) -> Chunk: ...
