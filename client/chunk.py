"""What a chunk source returns, what the client raises, and the interface the executor drives."""

from __future__ import annotations

from koopmanflow import KoopmanflowError

from dataclasses import dataclass
from typing import Mapping, Protocol

import numpy as np

from koopmanflow.protocol import PolicyMetadata, ProtocolError


@dataclass
class Chunk:
    """An action chunk asked for at env step ``step``: ``actions[i]`` is meant for step ``step + i``.

    The wire's ActReply (protocol/messages.py) plus what the client measured (``step``, ``rtt_ms``,
    ``attempts``, ``failovers``); :meth:`from_reply` is the one place one becomes the other."""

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
    checkpoint: str = ""  # the checkpoint that made it ('<name>@<hash>'; '' in process or from an older server)

    @classmethod
    def from_reply(cls, rep, *, step: int, rtt_ms: float, attempts: int = 1, failovers: int = 0) -> "Chunk":
        """A Chunk from a protocol ActReply and the client's own measurements."""
        return cls(actions=rep.actions, energy_inv=rep.energy_inv, energy_var=rep.energy_var, step=step,
                   rtt_ms=rtt_ms, queue_ms=rep.queue_ms, infer_ms=rep.infer_ms, total_ms=rep.total_ms,
                   replica=rep.replica, batch=rep.batch, attempts=attempts, failovers=failovers,
                   checkpoint=rep.checkpoint)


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


class HandshakeError(KoopmanflowError):
    """The server could not be found, speaks another protocol version, or serves an incompatible spec."""


class ChunkSource(Protocol):
    """The client side's one interface: stacked observations in, a Chunk out. PolicyClient (served),
    InProcessSource (a protocol ``Policy`` in this process) and wrappers (gym_wrapper's timeline) take
    the same arguments; one that has no use for an argument ignores it (an in-process policy keeps no
    Rerun recording). The server side's interface is protocol.Policy (batched ``infer``)."""

    @property
    def metadata(self) -> PolicyMetadata: ...

    def act(self, obs: Mapping[str, np.ndarray], *, episode: int | str | None = None, step: int = 0,
            nfe: int | None = None, seed: int | None = None, recording: str | None = None,
            rec_step: int | None = None) -> Chunk: ...
