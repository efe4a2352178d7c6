"""Min-max normaliser to [-1, 1], fitted on the training split and saved inside the checkpoint.

Per-dimension for ``action`` and ``agent_pos``; per-axis (x, y, z over all points) for
``point_cloud``; images are mapped from uint8 to [0, 1] with no fitting; ``lang`` passes through.
A dimension with (almost) no range (e.g. an actuator the demonstrations never move) maps to 0, and
back to exactly its constant value whatever the network says there: an action dimension held still
in every demonstration is held still by the policy too (the network's residual error on it, 0.05-0.2 of
the actuator's half range after training, used to pass straight into the command).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

_FITTED = ("action", "agent_pos", "point_cloud")


class Normalizer:
    def __init__(self, stats: dict[str, dict[str, list[float]]] | None = None):
        self.stats = stats or {}
        self._t: dict[tuple[str, str], tuple[torch.Tensor, torch.Tensor]] = {}

    @classmethod
    def fit(cls, arrays: dict[str, np.ndarray]) -> "Normalizer":
        """arrays: key -> (N, ...) samples; point_cloud (N, P, 3)."""
        stats = {}
        for k, a in arrays.items():
            if k not in _FITTED:
                continue
            a = np.asarray(a, dtype=np.float64)
            flat = a.reshape(-1, a.shape[-1])
            if not np.isfinite(flat).all():
                raise ValueError(f"training data {k!r} holds NaN or inf values: clean the dataset first")
            stats[k] = {"min": flat.min(0).tolist(), "max": flat.max(0).tolist()}
        return cls(stats)

    def _tables(self, key: str, device) -> tuple[torch.Tensor, ...]:
        """float32 (scale, offset) of x -> x * scale + offset and (inv, base) of y -> y * inv + base,
        computed once per key and device in float64."""
        ck = (key, str(device))
        if ck not in self._t:
            lo = torch.tensor(self.stats[key]["min"], dtype=torch.float64)
            hi = torch.tensor(self.stats[key]["max"], dtype=torch.float64)
            rng = hi - lo
            ok = rng > 1e-6
            scale = torch.where(ok, 2.0 / torch.where(ok, rng, torch.ones_like(rng)), torch.ones_like(rng))
            offset = torch.where(ok, -1.0 - lo * scale, -lo)
            inv = torch.where(ok, 1.0 / scale, torch.zeros_like(rng))  # a constant dimension ignores y
            base = torch.where(ok, -offset / scale, lo)
            self._t[ck] = tuple(t.to(device=device, dtype=torch.float32) for t in (scale, offset, inv, base))
        return self._t[ck]

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        if key == "image":
            return x.float() / 255.0
        if key not in self.stats:
            return x.float()
        s, o = self._tables(key, x.device)[:2]
        return x.float() * s + o

    def unnormalize(self, key: str, y: torch.Tensor) -> torch.Tensor:
        if key not in self.stats:
            return y
        inv, base = self._tables(key, y.device)[2:]
        return y * inv + base

    def normalize_obs(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k: self.normalize(k, v) for k, v in obs.items()}

    def to_dict(self) -> dict[str, Any]:
        return {k: {"min": list(v["min"]), "max": list(v["max"])} for k, v in self.stats.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Normalizer":
        for k, v in d.items():
            if set(v) != {"min", "max"} or len(v["min"]) != len(v["max"]):
                raise ValueError(f"normaliser entry {k!r} must hold equal-length 'min' and 'max' lists")
        return cls({k: {"min": list(map(float, v["min"])), "max": list(map(float, v["max"]))} for k, v in d.items()})
