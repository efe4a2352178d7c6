"""Counters and latency percentiles of one server replica (what the stats queryable answers)."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque

import numpy as np

from koopmanflow.protocol import ERROR_CODES


def percentiles(xs, qs=(50, 90, 99)) -> dict[str, float]:
    """{'p50': ..} of xs in the same unit; NaN when empty."""
    if len(xs) == 0:
        return {f"p{q}": float("nan") for q in qs}
    v = np.percentile(np.asarray(xs, dtype=np.float64), qs)
    return {f"p{q}": float(x) for q, x in zip(qs, v)}


class ServerStats:
    """Thread-safe: the Zenoh callback counts arrivals and refusals, the worker counts the rest."""

    def __init__(self, window: int = 4096):
        self._lock = threading.Lock()
        self.started = time.time()
        self.received = 0
        self.ok = 0
        self.errors: Counter[str] = Counter({c: 0 for c in ERROR_CODES})
        self.batches = 0
        self.batch_rows = 0
        self.max_batch_seen = 0
        self._total = deque(maxlen=window)
        self._infer = deque(maxlen=window)
        self._queue = deque(maxlen=window)

    def arrived(self) -> None:
        with self._lock:
            self.received += 1

    def error(self, code: str) -> None:
        with self._lock:
            self.errors[code] += 1

    def batch(self, rows: int, infer_ms: float) -> None:
        with self._lock:
            self.batches += 1
            self.batch_rows += rows
            self.max_batch_seen = max(self.max_batch_seen, rows)
            self._infer.append(infer_ms)

    def replied(self, queue_ms: float, total_ms: float) -> None:
        with self._lock:
            self.ok += 1
            self._queue.append(queue_ms)
            self._total.append(total_ms)

    def unreplied(self) -> None:
        """A reply counted by ``replied`` that could not be sent after all (the querier was gone)."""
        with self._lock:
            self.ok -= 1

    def snapshot(self) -> dict:
        with self._lock:
            return {
                "uptime_s": time.time() - self.started,
                "received": self.received,
                "ok": self.ok,
                "errors": dict(self.errors),
                "batches": self.batches,
                "mean_batch": self.batch_rows / self.batches if self.batches else 0.0,
                "max_batch_seen": self.max_batch_seen,
                "total_ms": percentiles(self._total),
                "infer_ms": percentiles(self._infer),
                "queue_ms": percentiles(self._queue),
            }
