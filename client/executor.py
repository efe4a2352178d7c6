"""`ChunkExecutor`: the receding-horizon schedule, with optional prefetch and a watchdog.

Schedule. A chunk asked at step r holds ``actions[i]`` for step r + i. With ``prefetch`` k
(0 <= k < n_action_steps) the executor asks for the next chunk k steps before the current one
runs out, and uses that chunk for steps [r + k, r + k + n_action_steps) (within its horizon).
Every action is looked up by ``step - r``: a chunk that arrives late has its past steps dropped,
so an executed step is never replayed. k = 0 is the plain loop: ask, run n_action_steps, ask.

Safety. A chunk with any NaN/inf is rejected whole. Each action is clipped to [low, high]. When no
valid chunk covers the current step after waiting ``timeout`` seconds in this step, the watchdog returns the last
executed action (the hold action; ``safe_action`` before the first) and counts a hold; the request
keeps running in the background and its chunk is used, aligned, when it arrives.
"""

from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from .chunk import Chunk, ChunkSource

log = logging.getLogger("koopmanflow.client")


@dataclass
class ExecutorStats:
    steps: int = 0
    chunks: int = 0
    holds: int = 0
    clipped: int = 0  # actions that needed clipping
    rejected: int = 0  # chunks refused for NaN/inf
    failures: int = 0  # requests that raised (timeouts, refusals)
    retries: int = 0
    failovers: int = 0
    dropped_steps: int = 0  # chunk steps skipped because the chunk arrived late
    rtt_ms: list[float] = field(default_factory=list)
    infer_ms: list[float] = field(default_factory=list)
    last_error: str = ""


class ChunkExecutor:
    """Turns a ChunkSource into one safe action per env step (call :meth:`act` every step)."""

    def __init__(self, source: ChunkSource, low: np.ndarray | None = None, high: np.ndarray | None = None, *,
                 n_action_steps: int | None = None, prefetch: int = 0, timeout: float = 1.0,
                 safe_action: np.ndarray | None = None, nfe: int | None = None, seed: int | None = None,
                 recording: str | None = None):
        md = source.metadata
        self.source = source
        self.horizon = md.horizon
        self.n_action_steps = int(n_action_steps or md.n_action_steps)
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps {self.n_action_steps} must be in [1, horizon={self.horizon}]")
        if not 0 <= prefetch < self.n_action_steps:
            raise ValueError(f"prefetch {prefetch} must be in [0, n_action_steps={self.n_action_steps})")
        self.prefetch = int(prefetch)
        self.timeout = float(timeout)
        A = md.action_dim
        self.low = np.full(A, -np.inf, np.float32) if low is None else np.asarray(low, np.float32).reshape(A)
        self.high = np.full(A, np.inf, np.float32) if high is None else np.asarray(high, np.float32).reshape(A)
        if safe_action is None:
            safe_action = np.clip(np.zeros(A, np.float32), self.low, self.high)
        self.safe_action = np.asarray(safe_action, np.float32).reshape(A)
        self.nfe, self.seed, self.recording = nfe, seed, recording
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kf-request")
        self.stats = ExecutorStats()
        self.reset()

    def reset(self, episode: int | str | None = None, seed: int | None = None) -> None:
        """Forget the plan and any pending request (its reply will be ignored) for a new episode."""
        self.episode = episode
        if seed is not None:
            self.seed = seed
        self._plan: Chunk | None = None
        self._plan_until = 0  # first step the plan does not cover
        self._pending: tuple[Future, int, int] | None = None  # (future, asked at step, lead)
        self._hold = self.safe_action.copy()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ the one call per step
    def act(self, obs: Mapping[str, np.ndarray], step: int) -> tuple[np.ndarray, bool]:
        """(action for this step, held). ``obs`` is the stacked observation at ``step``."""
        self.stats.steps += 1
        # 1. a prefetch is due: ask k steps before the plan runs out
        if (self.prefetch and self._plan is not None and self._pending is None
                and self._plan_until - self.prefetch <= step < self._plan_until):
            self._ask(obs, step, lead=self._plan_until - step)
        # 2. the plan does not cover this step: take the pending chunk, or ask now
        if self._plan is None or step >= self._plan_until:
            if self._pending is None:
                self._ask(obs, step)
            self._collect(step)
        if self._plan is None or step >= self._plan_until:
            self.stats.holds += 1
            return self._hold.copy(), True
        a = self._plan.actions[step - self._plan.step]
        clipped = np.clip(a, self.low, self.high)
        if not np.array_equal(clipped, a):
            self.stats.clipped += 1
        self._hold = clipped.astype(np.float32, copy=True)
        return self._hold.copy(), False

    # ------------------------------------------------------------------ internals
    def _ask(self, obs: Mapping[str, np.ndarray], step: int, lead: int = 0) -> None:
        snapshot = {k: np.array(v, copy=True) for k, v in obs.items()}  # the caller may reuse its buffers
        fut = self._pool.submit(self.source.act, snapshot, episode=self.episode, step=step, nfe=self.nfe,
                                seed=self.seed, recording=self.recording)
        self._pending = (fut, step, lead)

    def _collect(self, step: int) -> None:
        """Wait up to `timeout` s for the pending chunk; install it (it may cover `step` or be stale)."""
        if self._pending is not None:
            fut, asked, lead = self._pending
            try:
                chunk = fut.result(timeout=self.timeout)
            except TimeoutError:
                return  # still running: hold this step, look again next step
            except Exception as e:  # PolicyTimeout, PolicyError, ...
                self._pending = None
                self.stats.failures += 1
                self.stats.last_error = f"{type(e).__name__}: {e}"
                log.warning("no chunk for step %d: %s", asked, e)
                return
            self._pending = None
            self._install(chunk, asked, lead)
            if self._plan is not None and step >= self._plan_until:  # valid but already stale
                self._plan = None
            return

    def _install(self, chunk: Chunk, asked: int, lead: int) -> None:
        self.stats.rtt_ms.append(chunk.rtt_ms)
        self.stats.infer_ms.append(chunk.infer_ms)
        self.stats.retries += chunk.attempts - 1
        self.stats.failovers += chunk.failovers
        a = np.asarray(chunk.actions, dtype=np.float32)
        if a.shape != (self.horizon, self.low.shape[0]) or not np.isfinite(a).all():
            self.stats.rejected += 1
            self.stats.last_error = f"chunk rejected: shape {a.shape} or non-finite values"
            log.warning("rejected a chunk for step %d: shape %s, finite %s", asked, a.shape, bool(np.isfinite(a).all()))
            return
        chunk.actions, chunk.step = a, asked
        # a prefetched chunk starts where the current plan ends (lead steps after it was asked)
        start = asked + lead
        until = min(asked + self.horizon, start + self.n_action_steps)
        self.stats.chunks += 1
        self._plan, self._plan_until = chunk, until
