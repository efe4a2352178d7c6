"""The client's Rerun recording: what kf-client sees and does, step by step (ClientTelemetry).

The ``--rerun MODE`` flag, outputs and the logger thread it uses are shared with the server
(koopmanflow/telemetry/rerun_io.py). rerun is imported lazily: the base install of the client has no rerun.
"""

from __future__ import annotations

import logging
import uuid
from typing import Any, Mapping

import numpy as np

from koopmanflow.telemetry.rerun_io import (DEFAULT_WEB_PORT, TIMELINE, LogWorker, RerunMode, RerunOutput, default_blueprint,
                                  parse_rerun_mode)

log = logging.getLogger("koopmanflow.telemetry")


# blue (low) -> teal -> yellow (high): the table-top scene reads as layers of height
_RAMP = np.array([[40, 60, 160], [30, 160, 150], [250, 220, 60]], dtype=np.float64)


def height_colors(points: np.ndarray) -> np.ndarray:
    """RGB (N, 3) uint8 per point from its height within this cloud (z, lowest blue, highest yellow):
    one colour for every point hides the scene's shape in a 3D view."""
    z = np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, 2]
    span = float(z.max() - z.min()) if len(z) else 0.0
    t = (z - z.min()) / span if span > 1e-9 else np.zeros_like(z)
    seg = np.minimum((t * 2).astype(int), 1)  # which half of the ramp
    w = (t * 2 - seg)[:, None]
    return np.round((1 - w) * _RAMP[seg] + w * _RAMP[seg + 1]).astype(np.uint8)


class ClientTelemetry:
    """One Rerun recording for one client session: what the client sees and does, on the ``step`` timeline.

    ``step`` is the session-wide control step (episode e's step t is ``offset_e + t``; the server
    logs this client's chunks at the same steps). Entities: ``camera/image`` (if the obs has one),
    ``world/point_cloud``, ``state/agent_pos``, ``action/executed``, ``policy/held``,
    ``client/rtt_ms`` (when a chunk arrives), ``episode/start`` / ``episode/end`` (text),
    ``episode/success`` (0/1), ``events`` (the env's ``info["events"]``, text).
    """

    def __init__(self, mode: RerunMode | str, *, recording_id: str | None = None, name: str | None = None,
                 web_port: int = DEFAULT_WEB_PORT, maxsize: int = 2048):
        self.mode = parse_rerun_mode(mode) if isinstance(mode, str) else mode
        self.recording_id = recording_id or uuid.uuid4().hex
        self.output = RerunOutput(self.mode, web_port=web_port)
        self.where = self.output.start()
        self.rec = self.output.open(self.recording_id, default_blueprint())
        self.worker = LogWorker("kf-rerun-client", maxsize)
        self._closed = False
        self.worker.submit(self._static, name)

    @property
    def dropped(self) -> int:
        return self.worker.dropped

    # ------------------------------------------------------------------ called from the control loop
    def episode_start(self, step: int, index: int, seed: int | None) -> None:
        self.worker.submit(self._episode_start, int(step), int(index), seed)

    def record_step(self, step: int, obs: Mapping[str, np.ndarray], action: np.ndarray, held: bool,
                    info: Mapping[str, Any], done: bool, rtt_ms: float | None = None) -> None:
        """One executed control step: the observation the policy acted on, the action, what the env said."""
        snap = {k: np.array(obs[k], copy=True) for k in ("image", "point_cloud", "agent_pos") if k in obs}
        events = [str(e) for e in (info.get("events") or [])]
        self.worker.submit(self._step, int(step), snap, np.array(action, np.float32, copy=True), bool(held),
                           bool(info.get("success", False)), events, bool(done), rtt_ms)

    def close(self) -> dict:
        """Log what is queued, flush and close the recording; returns counts."""
        if not self._closed:
            self._closed = True
            self.worker.close()
            try:
                RerunOutput.close_stream(self.rec)
            finally:
                self.output.close()
        return {"recording": self.recording_id, "mode": str(self.mode), "where": self.where,
                "logged": self.worker.done, "dropped": self.worker.dropped, "errors": self.worker.errors}

    # ------------------------------------------------------------------ on the logger thread
    def _static(self, name: str | None) -> None:
        rr, rec = self.output.rr, self.rec
        if name:
            rec.send_recording_name(name)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _episode_start(self, step: int, index: int, seed) -> None:
        rr, rec = self.output.rr, self.rec
        rec.set_time(TIMELINE, sequence=step)
        rec.log("episode/start", rr.TextLog(f"episode {index} (seed {seed})", level="INFO"))
        rec.log("episode/index", rr.Scalars(float(index)))

    def _step(self, step, obs, action, held, success, events, done, rtt_ms) -> None:
        rr, rec = self.output.rr, self.rec
        rec.set_time(TIMELINE, sequence=step)
        if "image" in obs:
            rec.log("camera/image", rr.Image(obs["image"]))
        if "point_cloud" in obs:
            pc = obs["point_cloud"].reshape(-1, 3)
            rec.log("world/point_cloud", rr.Points3D(pc, radii=0.004, colors=height_colors(pc)))
        if "agent_pos" in obs:
            rec.log("state/agent_pos", rr.Scalars(obs["agent_pos"].reshape(-1)))
        rec.log("action/executed", rr.Scalars(action.reshape(-1)))
        rec.log("policy/held", rr.Scalars(float(held)))
        rec.log("episode/success", rr.Scalars(float(success)))
        if rtt_ms is not None:
            rec.log("client/rtt_ms", rr.Scalars(float(rtt_ms)))
        if events:
            rec.log("events", rr.TextLog(", ".join(events), level="WARN"))
        if done:
            rec.log("episode/end", rr.TextLog(f"episode ends, success {success}", level="INFO"))
