"""`ServerTelemetry`: the decomposition of every served chunk, logged to Rerun off the inference thread.

One ``RecordingStream`` per recording id (the id each client sends with its requests, so several
clients never mix; requests without one go to ``kf-serve-<replica>``), made lazily on the first
chunk of that id and flushed and closed by :meth:`close`. At most ``max_recordings`` (64) are open: a
new one beyond that closes the least recently logged one (counted in ``evicted_recordings``, printed
by kf-serve at exit), so no client can use up the server's recordings. On the ``step`` timeline, for a chunk
asked at (recording) step s:

- ``energy/v_inv``, ``energy/v_var``: T samples each, action step tau at step s + tau;
- ``query/energy_inv_total``, ``query/energy_var_total`` (sums over the chunk), ``query/nfe``,
  ``query/batch``, ``query/latency/{queue,infer,total}_ms`` and ``query/freq_mask`` (one 0/1 value per
  RFFT bin, 1 = kept by the invariant branch) at step s;
- static ``policy``: the served policy's metadata as JSON (kf-analyze reads alpha from it), and
  ``policy/freq_mask`` as a bar chart.

The inference worker only calls :meth:`chunk` (a queue put; a full queue drops the record and counts
it). The logger thread wakes every ``interval`` (0.1) s and sends what queued up as a few ``send_columns``
per recording: a Rerun call costs 50-400 us of Python, so one call per value would compete with the
inference worker for the GIL.
"""

from __future__ import annotations

import json
import logging
from collections import OrderedDict

import numpy as np

from koopmanflow.telemetry.rerun_io import (DEFAULT_WEB_PORT, TIMELINE, LogWorker, RerunMode, RerunOutput,
                                          default_blueprint, parse_rerun_mode)
from koopmanflow.protocol import PolicyMetadata

log = logging.getLogger("koopmanflow.telemetry.server")


def policy_info(meta: PolicyMetadata) -> dict:
    """What the recording says about the policy (JSON-able)."""
    model = dict(meta.extra.get("model") or {})
    return {"name": meta.name, "horizon": meta.horizon, "action_dim": meta.action_dim,
            "n_obs_steps": meta.n_obs_steps, "n_action_steps": meta.n_action_steps,
            "default_nfe": meta.default_nfe, "num_params": meta.num_params,
            "obs_spec": {k: list(s.shape) for k, s in meta.obs_spec.items()},
            "alpha": model.get("alpha"), "freq_mask": [bool(b) for b in meta.extra.get("freq_mask") or []],
            "model": model}


class ServerTelemetry:
    """Log served chunks into per-client Rerun recordings (see the module docstring)."""

    def __init__(self, mode: RerunMode | str, meta: PolicyMetadata, *, web_port: int = DEFAULT_WEB_PORT,
                 maxsize: int = 4096, max_recordings: int = 64, interval: float = 0.1):
        self.mode = parse_rerun_mode(mode) if isinstance(mode, str) else mode
        self.meta = meta
        self.info = policy_info(meta)
        self.output = RerunOutput(self.mode, web_port=web_port, per_recording_files=True)
        self.where = self.output.start()
        self.max_recordings = int(max_recordings)
        self.blueprint = default_blueprint()
        self.worker = LogWorker("kf-rerun-server", maxsize, interval=interval, handler=self._log_batch)
        self._streams: OrderedDict[str, object] = OrderedDict()  # least recently logged first
        self._mask = np.asarray(self.info["freq_mask"], np.float32)
        self.evicted_recordings = 0
        self._closed = False

    @property
    def dropped(self) -> int:
        return self.worker.dropped

    @property
    def recordings(self) -> list[str]:
        return list(self._streams)

    # ------------------------------------------------------------------ the worker's one call
    def chunk(self, recording: str | None, replica: str, step: int, energy_inv: np.ndarray, energy_var: np.ndarray,
              nfe: int, batch: int, queue_ms: float, infer_ms: float, total_ms: float) -> None:
        """Queue one served chunk (asked at timeline step ``step``); never blocks."""
        if not self._closed:
            self.worker.submit(recording or f"kf-serve-{replica}", step, energy_inv, energy_var, nfe, batch,
                               queue_ms, infer_ms, total_ms)

    def close(self) -> dict:
        """Log what is queued, flush and close every recording, stop a served viewer; returns counts."""
        if not self._closed:
            self._closed = True
            self.worker.close()
            for rec in self._streams.values():
                try:
                    RerunOutput.close_stream(rec)
                except Exception as e:
                    log.warning("closing a Rerun recording failed: %s", e)
            self.output.close()
        return {"mode": str(self.mode), "where": self.where, "recordings": len(self._streams) + self.evicted_recordings,
                "files": list(self.output.files), "logged": self.worker.done, "dropped": self.worker.dropped,
                "errors": self.worker.errors, "evicted_recordings": self.evicted_recordings}

    # ------------------------------------------------------------------ on the logger thread
    def _stream(self, recording: str):
        rec = self._streams.get(recording)
        if rec is not None:
            self._streams.move_to_end(recording)
        else:
            while len(self._streams) >= self.max_recordings:  # close the least recently logged one
                old, stream = self._streams.popitem(last=False)
                RerunOutput.close_stream(stream)
                self.evicted_recordings += 1
                log.warning("more than %d Rerun recordings open: closed %s, the least recently logged (%d closed "
                            "so far); if it logs again it opens a new recording", self.max_recordings, old,
                            self.evicted_recordings)
            rr = self.output.rr
            rec = self.output.open(recording, self.blueprint)
            rec.log("policy", rr.TextDocument(json.dumps(self.info, indent=1)), static=True)
            if self._mask.size:
                rec.log("policy/freq_mask", rr.BarChart(self._mask), static=True)
            self._streams[recording] = rec
        return rec

    def _log_batch(self, items: list) -> None:
        """Everything queued since the last burst: a few ``send_columns`` per recording, not a call per value."""
        by_rec: dict[str, list] = {}
        for it in items:
            by_rec.setdefault(it[0], []).append(it[1:])
        for recording, rows in by_rec.items():
            rec = self._stream(recording)
            if rec is not None:
                self._send(rec, rows)

    def _send(self, rec, rows: list) -> None:
        rr = self.output.rr
        steps = np.array([r[0] for r in rows], np.int64)
        e_inv = [np.asarray(r[1], np.float64).reshape(-1) for r in rows]
        e_var = [np.asarray(r[2], np.float64).reshape(-1) for r in rows]
        # action step tau of a chunk asked at step s lands at s + tau
        tau_steps = np.concatenate([s + np.arange(len(e), dtype=np.int64) for s, e in zip(steps, e_inv)])
        at_tau = [rr.TimeColumn(TIMELINE, sequence=tau_steps)]
        rec.send_columns("energy/v_inv", indexes=at_tau, columns=rr.Scalars.columns(scalars=np.concatenate(e_inv)))
        rec.send_columns("energy/v_var", indexes=at_tau, columns=rr.Scalars.columns(scalars=np.concatenate(e_var)))
        at_s = [rr.TimeColumn(TIMELINE, sequence=steps)]
        per_query = {"query/energy_inv_total": [e.sum() for e in e_inv], "query/energy_var_total": [e.sum() for e in e_var],
                     "query/nfe": [r[3] for r in rows], "query/batch": [r[4] for r in rows],
                     "query/latency/queue_ms": [r[5] for r in rows], "query/latency/infer_ms": [r[6] for r in rows],
                     "query/latency/total_ms": [r[7] for r in rows]}
        for path, values in per_query.items():
            rec.send_columns(path, indexes=at_s, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
        if self._mask.size:
            k = self._mask.size
            rec.send_columns("query/freq_mask", indexes=at_s,
                             columns=rr.Scalars.columns(scalars=np.tile(self._mask, len(rows))).partition([k] * len(rows)))
