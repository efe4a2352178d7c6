"""`ChunkExecutor`: the receding-horizon schedule, delays, chunk joins, and a watchdog.

Schedule. A chunk asked at step r holds ``actions[i]`` for step r + i. The executor keeps a queue of
planned actions by step. Every chunk is asked with a *lead* L: the steps that will pass before it is
used (``prefetch`` k, or ``delay_steps`` d, or, in real time, the measured delay). A chunk asked at
r is used from step r + L, and the next one is asked ``s = min(n_action_steps, T - L)`` steps
later, so each chunk runs s steps (its indices L .. L + s - 1) and the next one starts where its
part ends: no gap, and an executed step is never replayed. L = 0 is the plain loop: ask, run
n_action_steps, ask. The first chunk of an episode (nothing queued yet) is used at once: the robot
waits at rest for it.

Delays. Until a new chunk is usable the old one runs on (its later steps are in the queue).
- ``delay_steps`` d (deterministic, for reproducible evaluation; the Kinetix protocol): the chunk
  asked at step t becomes usable at step t + d, never earlier, and the env waits for it there if
  the policy is slower than that.
- ``realtime``: the env keeps its own clock (client/runner.py); ``act`` never waits for a chunk
  while the queue has an action for this step, and otherwise at most ``wait`` seconds. A chunk that
  arrives late is aligned by step index: the steps it missed are dropped.
- Otherwise (the default, the env frozen while the server thinks) a chunk due at this step is
  waited for, up to ``timeout``.

Joins (``blend``), on the steps both the queue and a new chunk cover:
- ``replace``: the new chunk's actions (the default, and the only join before this option);
- ``weighted_average`` (0.3 old + 0.7 new), ``average`` (0.5 / 0.5), ``conservative`` (0.7 old +
  0.3 new): LeRobot's aggregate functions of async inference, folded chunk after chunk;
- ``temporal_ensemble``: ACT's temporal ensembling, every chunk's prediction for the step averaged
  with weights exp(-m i), i = 0 the oldest, m = 0.01;
- ``crossfade`` (ours): a linear ramp from the queued actions to the new chunk across the n steps
  both cover, the new chunk's weight (i + 1) / (n + 1) on the i-th of them, then the new chunk alone.
  A fixed mix (the aggregates) jumps by its new weight times the gap between the chunks at the
  first shared step; the ramp spreads that gap over the overlap, 1 / (n + 1) of it a step. It needs
  an overlap: T - n_action_steps - d > 0 steps (none at T = 4 with 3 executed and d >= 1);
- ``rtc``: real-time chunking for a policy trained for it (``model.rtc_max_delay``, training-time RTC):
  every request carries the committed prefix, the queued actions for the lead's steps, which the
  policy continues; the new chunk then replaces the queue from its first usable step. A policy that
  takes no prefix makes this ``replace``.
- ``bid``: bidirectional decoding's backward coherence (Liu et al. 2024, arXiv 2408.17355), without
  its forward contrast: every request draws ``BID_SAMPLES`` chunks (noise seeds seed + i * 2^31, or
  fresh noise; one batched call in process, concurrent requests that the server batches when served) and
  the one most coherent with what runs now replaces the queue from its first usable step. Coherence,
  on the n steps both cover: sum_i rho^i |new_i - queued_i|^2, rho = ``BID_DECAY``. Where they share
  no step (T = 4, 3 executed, d >= 1) it falls back on the seam itself, |first new action - last
  executed action|^2 (ours; so does rho's value: the paper tunes its own). The episode's first chunk
  is sample 0 (the first that answered, if it failed). A chunk's round trip is its slowest sample's.
  It works with any policy, and costs BID_SAMPLES times the inference.
A *seam* is the step at which a chunk's first action is executed; the runner measures the jumps
there against those inside chunks. Each queued action carries its chunk's v_inv / v_var energies at
that step (``energy`` after ``act``), mixed by a join with the same weights as the action.

Safety. A chunk with any NaN/inf is rejected whole. Each action is clipped to [low, high]. When no
action is queued for a step (no chunk yet, or requests failing), the watchdog returns the last
executed action (the hold action; ``safe_action`` before the first) and counts a hold; a request
keeps running in the background and its chunk is used, aligned, when it arrives. ``reset`` starts a
new generation: a chunk asked before it is never executed.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from koopmanflow.cliargs import arg

from .chunk import Chunk, ChunkSource

log = logging.getLogger("koopmanflow.client")

BLENDS: tuple[str, ...] = ("replace", "weighted_average", "average", "conservative", "temporal_ensemble", "crossfade",
                           "rtc", "bid")
AGGREGATE_WEIGHTS = {"weighted_average": (0.3, 0.7), "average": (0.5, 0.5), "conservative": (0.7, 0.3)}
"""(weight of the queued action, weight of the new chunk's) for LeRobot's aggregate functions."""
TEMPORAL_ENSEMBLE_M = 0.01
"""ACT's temporal ensembling constant: weights exp(-m i) over a step's predictions, oldest first."""
BID_SAMPLES = 8
"""Chunks drawn per request by ``bid``."""
BID_DECAY = 0.5
"""rho of ``bid``'s coherence: the weight of the i-th shared step is rho^i (ours)."""
BID_SEED_STRIDE = 2**31
"""``bid``'s sample i draws its noise from seed + i * stride, so that episodes seeded s, s + 1, ... share no sample."""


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
    bid_switches: int = 0  # bid: chunks for which a sample other than the first was the most coherent
    sample_failures: int = 0  # bid: samples that raised or came back non-finite / mis-shaped (the others were used)
    dropped_steps: int = 0  # chunk steps skipped because the chunk arrived after they were due
    late_steps: int = 0  # steps the old chunk ran because the new one, already due, had not arrived
    stale: int = 0  # chunks that arrived after every step they cover
    rtt_ms: list[float] = field(default_factory=list)
    infer_ms: list[float] = field(default_factory=list)
    last_error: str = ""


@dataclass
class _Request:
    future: Future
    asked: int  # the step whose observation it carries; actions[i] is for step asked + i
    usable_from: int  # the first step it may be executed at
    generation: int


class ChunkExecutor:
    """Turns a ChunkSource into one safe action per env step (call :meth:`act` every step)."""

    def __init__(self, source: ChunkSource, low: np.ndarray | None = None, high: np.ndarray | None = None, *,
                 n_action_steps: int | None = None, prefetch: int = 0, timeout: float = 1.0,
                 safe_action: np.ndarray | None = None, nfe: int | None = None, seed: int | None = None,
                 recording: str | None = None, delay_steps: int = 0, blend: str = "replace",
                 realtime: bool = False):
        md = source.metadata
        self.source = source
        self.horizon = md.horizon
        self.n_action_steps = int(n_action_steps or md.n_action_steps)
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps {self.n_action_steps} must be in [1, horizon={self.horizon}]")
        if not 0 <= prefetch < self.n_action_steps:
            raise ValueError(f"prefetch {prefetch} must be in [0, n_action_steps={self.n_action_steps})")
        if not 0 <= delay_steps < self.horizon:
            raise ValueError(f"delay_steps {delay_steps} must be in [0, horizon={self.horizon}): a chunk asked at "
                             f"step t covers t .. t + {self.horizon - 1}, so a larger delay leaves it nothing to run")
        if blend not in BLENDS:
            raise ValueError(f"blend {blend!r} is unknown; expected one of {', '.join(BLENDS)}")
        self.prefetch, self.delay_steps, self.blend, self.realtime = int(prefetch), int(delay_steps), blend, bool(realtime)
        self.lead = max(self.prefetch, self.delay_steps)
        self.timeout = float(timeout)
        A = md.action_dim
        self.low = np.full(A, -np.inf, np.float32) if low is None else np.asarray(low, np.float32).reshape(A)
        self.high = np.full(A, np.inf, np.float32) if high is None else np.asarray(high, np.float32).reshape(A)
        if safe_action is None:
            safe_action = np.clip(np.zeros(A, np.float32), self.low, self.high)
        self.safe_action = np.asarray(safe_action, np.float32).reshape(A)
        self.nfe, self.seed, self.recording = nfe, seed, recording
        # enough workers for every chunk in flight at the longest lead (T - 1 steps, one ask a step)
        self._pool = ThreadPoolExecutor(max_workers=self.horizon, thread_name_prefix="kf-request")
        # bid's sample requests, one pool level below the request that gathers them (no worker waits on its own pool)
        self._sample_pool = (ThreadPoolExecutor(max_workers=self.horizon * BID_SAMPLES, thread_name_prefix="kf-sample")
                             if blend == "bid" else None)
        self.stats = ExecutorStats()
        self.generation = 0
        self.seam = False  # whether the last act() executed a chunk's first action
        self.energy: tuple[float, float] | None = None  # (v_inv, v_var) energy of the last executed step
        self.reset()

    # ------------------------------------------------------------------ schedule
    @property
    def stride(self) -> int:
        """Steps between two requests: min(n_action_steps, T - lead)."""
        return max(1, min(self.n_action_steps, self.horizon - self.lead))

    def set_lead(self, lead: int) -> None:
        """Set the lead (real time: the measured delay in steps, from the runner); clipped to [0, T - 1]."""
        self.lead = int(min(max(lead, self.delay_steps), self.horizon - 1))

    def reset(self, episode: int | str | None = None, seed: int | None = None) -> None:
        """A new episode: forget the plan; a request still in flight belongs to the old generation and
        its chunk is never executed."""
        self.episode = episode
        if seed is not None:
            self.seed = seed
        self.generation += 1
        self._queue: dict[int, np.ndarray] = {}
        self._te: dict[int, tuple[np.ndarray, float, int]] = {}  # temporal ensembling: (sum, weight sum, count)
        self._seams: set[int] = set()
        self._inflight: list[_Request] = []
        self._next_ask: int | None = None  # None: ask when nothing is queued for the step
        self._hold = self.safe_action.copy()
        self._executed = False  # whether this episode has executed a chunk's action (bid's seam needs one)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self._sample_pool is not None:
            self._sample_pool.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ the one call per step
    def act(self, obs: Mapping[str, np.ndarray], step: int, wait: float | None = None) -> tuple[np.ndarray, bool]:
        """(action for this step, held). ``obs`` is the stacked observation at ``step``; ``wait`` caps
        the seconds spent waiting for a chunk in this call (default ``timeout``)."""
        self.stats.steps += 1
        wait = self.timeout if wait is None else float(wait)
        self._collect(step, wait)
        if (self._next_ask is not None and step >= self._next_ask) or (step not in self._queue and not self._inflight):
            self._ask(obs, step)
            self._collect(step, wait)
        for s in [s for s in self._queue if s < step]:  # steps that passed unexecuted (a caller that skipped)
            self._drop(s)
        self.seam = step in self._seams
        if step not in self._queue:
            self.stats.holds += 1
            self.energy = None
            return self._hold.copy(), True
        q = self._queue[step]
        A = self.low.shape[0]
        a, self.energy = q[:A], (float(q[A]), float(q[A + 1]))
        self._drop(step)
        clipped = np.clip(a, self.low, self.high)
        if not np.array_equal(clipped, a):
            self.stats.clipped += 1
        self._hold = clipped.astype(np.float32, copy=True)
        self._executed = True
        return self._hold.copy(), False

    def committed(self, start: int, n: int) -> np.ndarray:
        """The queued actions for steps start .. start + n - 1 (what will run before a chunk asked now
        is used), (k, A) for the first k <= n of them that are queued in a row."""
        out = []
        for s in range(start, start + n):
            if s not in self._queue:
                break
            out.append(self._queue[s][: self.low.shape[0]])
        return np.asarray(out, np.float32).reshape(len(out), self.low.shape[0])

    # ------------------------------------------------------------------ internals
    def _drop(self, s: int) -> None:
        self._queue.pop(s, None)
        self._te.pop(s, None)
        self._seams.discard(s)

    def _ask(self, obs: Mapping[str, np.ndarray], step: int) -> None:
        snapshot = {k: np.array(v, copy=True) for k, v in obs.items()}  # the caller may reuse its buffers
        if step in self._queue:  # the queue runs on meanwhile: the chunk is used after the lead
            usable, self._next_ask = step + self.lead, step + self.stride
        else:  # nothing to run: used at once; the next one is asked so that this one runs n_action_steps
            usable, self._next_ask = step, step + max(1, self.n_action_steps - self.lead)
        kw = {}
        if self.blend == "rtc" and usable > step:  # the steps the old chunk still runs before this one is used
            kw["prefix"] = self.committed(step, usable - step)
        if self.blend == "bid":
            fut = self._pool.submit(self._samples, snapshot, step, self.episode, self.seed)
        else:
            fut = self._pool.submit(self.source.act, snapshot, episode=self.episode, step=step, nfe=self.nfe,
                                    seed=self.seed, recording=self.recording, **kw)
        self._inflight.append(_Request(fut, step, usable, self.generation))

    def _samples(self, obs: Mapping[str, np.ndarray], step: int, episode, seed: int | None) -> list[Chunk]:
        """bid: BID_SAMPLES chunks for one observation (``episode`` and ``seed`` as at the ask); the ones
        that failed are left out and counted (all failed: the first error is raised). No recording: the
        server cannot know which sample runs."""
        seeds = [None if seed is None else seed + i * BID_SEED_STRIDE for i in range(BID_SAMPLES)]
        many = getattr(self.source, "act_samples", None)
        if many is not None:
            return many(obs, seeds, episode=episode, step=step, nfe=self.nfe)
        futs = [self._sample_pool.submit(self.source.act, obs, episode=episode, step=step, nfe=self.nfe, seed=s)
                for s in seeds]
        out, errors = [], []
        for f in futs:
            try:
                out.append(f.result())
            except Exception as e:  # noqa: BLE001 - the others may still answer
                errors.append(e)
        if errors:
            self.stats.sample_failures += len(errors)
            self.stats.last_error = f"{type(errors[0]).__name__}: {errors[0]}"
            log.warning("%d of %d bid samples for step %d failed: %s", len(errors), BID_SAMPLES, step, errors[0])
        if not out:
            raise errors[0]
        slowest = max(c.rtt_ms for c in out)  # the request waited for every sample
        for c in out:
            c.rtt_ms = slowest
        return out

    def _coherent(self, chunks: list[Chunk], req: _Request, start: int) -> Chunk:
        """bid: the chunk most coherent with what runs now (see the module's doc); sample 0 before the
        episode has executed anything."""
        A = self.low.shape[0]
        ok = [c for c in chunks if np.shape(c.actions) == (self.horizon, A) and np.isfinite(c.actions).all()]
        self.stats.sample_failures += len(chunks) - len(ok) if ok else 0
        if not ok or not self._executed or start >= req.asked + self.horizon:
            return (ok or chunks)[0]
        shared = [self._queue[s][:A] for s in range(start, start + self._shared(start, req.asked + self.horizon))]
        costs = []
        for c in ok:
            a = np.asarray(c.actions, np.float64)[start - req.asked:]
            if shared:
                d = a[: len(shared)] - np.asarray(shared, np.float64)
                costs.append(float(((d * d).sum(1) * BID_DECAY ** np.arange(len(shared))).sum()))
            else:
                costs.append(float(((a[0] - self._hold) ** 2).sum()))
        best = int(np.argmin(costs))
        self.stats.bid_switches += int(ok[best] is not chunks[0])
        return ok[best]

    def _collect(self, step: int, wait: float) -> None:
        """Install the chunks in flight that are usable at ``step`` and have arrived, oldest first;
        wait (up to ``wait`` s) for one that is due unless real time has an action queued."""
        for req in list(self._inflight):
            if req.usable_from > step:
                continue
            if not req.future.done() and (not self.realtime or step not in self._queue):
                try:
                    req.future.result(timeout=wait)
                except FutureTimeout:
                    pass
                except Exception:  # noqa: BLE001 - reported below from the done future
                    pass
            if not req.future.done():
                if step in self._queue:
                    self.stats.late_steps += 1
                return  # still running: the queue (or a hold) covers this step; look again next step
            self._inflight.remove(req)
            try:
                chunk = req.future.result()
            except Exception as e:  # PolicyTimeout, PolicyError, ...
                self.stats.failures += 1
                self.stats.last_error = f"{type(e).__name__}: {e}"
                log.warning("no chunk for step %d: %s", req.asked, e)
                self._next_ask = step + 1 if step in self._queue else None  # ask again (now, if nothing runs)
                continue
            self._install(chunk, req, step)

    def _shared(self, start: int, end: int) -> int:
        """How many steps from ``start`` on (before ``end``) the queue covers, contiguously: the steps a
        new chunk covering start .. end - 1 shares with it."""
        n = 0
        while start + n < end and start + n in self._queue:
            n += 1
        return n

    def _install(self, chunk: Chunk | list[Chunk], req: _Request, step: int) -> None:
        if isinstance(chunk, list):  # bid's samples: the most coherent one
            chunk = self._coherent(chunk, req, max(step, req.usable_from))
        self.stats.rtt_ms.append(chunk.rtt_ms)
        self.stats.infer_ms.append(chunk.infer_ms)
        self.stats.retries += chunk.attempts - 1
        self.stats.failovers += chunk.failovers
        a = np.asarray(chunk.actions, dtype=np.float32)
        if a.shape != (self.horizon, self.low.shape[0]) or not np.isfinite(a).all():
            self.stats.rejected += 1
            self.stats.last_error = f"chunk rejected: shape {a.shape} or non-finite values"
            log.warning("rejected a chunk for step %d: shape %s, finite %s", req.asked, a.shape,
                        bool(np.isfinite(a).all()) if a.size else None)
            self._next_ask = step + 1 if step in self._queue else None
            return
        if req.generation != self.generation:  # asked in an episode that has ended (reset drops these)
            return
        chunk.actions, chunk.step = a, req.asked
        start, end = max(step, req.usable_from), req.asked + self.horizon
        self.stats.dropped_steps += max(0, min(start, end) - req.usable_from)
        if start >= end:
            self.stats.stale += 1
            return
        self.stats.chunks += 1
        self._seams.add(start)
        energies = np.zeros((self.horizon, 2), np.float32)  # each step's (v_inv, v_var) energy rides with its action
        for j, e in enumerate((chunk.energy_inv, chunk.energy_var)):
            e = np.asarray(e, np.float32).reshape(-1) if e is not None else np.zeros(0, np.float32)
            if e.shape == (self.horizon,) and np.isfinite(e).all():
                energies[:, j] = e
        a = np.concatenate([a, energies], axis=1)  # (T, A + 2): a join mixes the energies as it mixes the actions
        shared = self._shared(start, end)  # crossfade's ramp length
        for s in range(start, end):
            new = a[s - req.asked]
            old = self._queue.get(s)
            if self.blend == "temporal_ensemble":
                tot, wsum, n = self._te.get(s, (np.zeros_like(new, dtype=np.float64), 0.0, 0))
                w = math.exp(-TEMPORAL_ENSEMBLE_M * n)
                tot, wsum = tot + w * new, wsum + w
                self._te[s] = (tot, wsum, n + 1)
                self._queue[s] = (tot / wsum).astype(np.float32)
            elif old is None or self.blend in ("replace", "rtc", "bid"):
                self._queue[s] = new
            elif self.blend == "crossfade":
                w = (s - start + 1) / (shared + 1) if s - start < shared else 1.0
                self._queue[s] = ((1.0 - w) * old + w * new).astype(np.float32)
            else:
                w_old, w_new = AGGREGATE_WEIGHTS[self.blend]
                self._queue[s] = (w_old * old + w_new * new).astype(np.float32)


@dataclass
class ExecutionArgs:
    """How chunks are executed: kf-client's and kf-eval's flags, declared once (koopmanflow/cliargs.py)."""

    delay_steps: int = arg(0, metavar="D",
                           help="deterministic inference delay: the chunk asked at step t is usable from step t + D, "
                                "and the old chunk runs meanwhile (reproducible evaluation under latency; default 0: "
                                "the env waits)")
    blend: str = arg("replace", choices=BLENDS,
                     help="how a new chunk joins the queued actions on the steps both cover: replace (default), "
                          "LeRobot's weighted_average (0.3 old / 0.7 new), average, conservative (0.7 / 0.3), "
                          "ACT's temporal_ensemble (weights exp(-0.01 i)), crossfade (a linear ramp from the queued "
                          "actions to the new chunk across the steps both cover), or rtc (the request carries the "
                          "committed actions, which a policy trained with model.rtc_max_delay continues), or bid (8 chunks drawn a "
                          "request, the one most coherent with the queued actions used: bidirectional decoding)")
    n_action_steps: int | None = arg(None, metavar="N",
                                     help="execute N actions of each chunk before the next is used (default: the "
                                          "checkpoint's); under a delay d, N <= T - 1 - d leaves steps that two "
                                          "chunks share, for a --blend to join")
    realtime: bool = arg(False, help="the env steps at a fixed rate on this machine's clock whether or not a chunk "
                                     "has arrived (the arm keeps moving while the server thinks); requests leave "
                                     "early by the measured delay")
    control_hz: float | None = arg(None, metavar="HZ", help="the control rate of --realtime (default: the env's own, "
                                                            "1 / dt)")
