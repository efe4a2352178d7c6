"""A small synthetic demonstration set for tests and the demo: smooth low-frequency motion plus
event-triggered transients that depend on the observation.

Each episode draws a frequency w, amplitude r and phase p. The 2-D action follows a smooth circle
a(k) = r (cos(w k + p), sin(w k + p)). At a random event step k_e a transient starts:
a(k) += c * b * exp(-(k - k_e) / 3) * (1, -1) for k >= k_e, whose sign c in {-1, +1} is shown in the
observation at and after the event, so the policy must look at it. agent_pos (6) =
(cos, sin of the phase at k, w, r, event flag e_k, c * e_k), and a point cloud of 32 points around the
current position (so the point-cloud encoder is exercised). Written in the DP3/ManiFlow zarr layout.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np


def make_episodes(n_episodes: int = 40, length: int = 60, n_points: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    states, actions, clouds, ends = [], [], [], []
    total = 0
    for _ in range(n_episodes):
        w = rng.uniform(0.08, 0.2)
        r = rng.uniform(0.5, 1.0)
        p = rng.uniform(0, 2 * np.pi)
        k_e = int(rng.integers(10, length - 10))
        c = float(rng.choice([-1.0, 1.0]))
        b = 0.6
        k = np.arange(length)
        ph = w * k + p
        a = r * np.stack([np.cos(ph), np.sin(ph)], axis=1)
        decay = np.where(k >= k_e, np.exp(-(k - k_e) / 3.0), 0.0)
        a = a + (c * b * decay)[:, None] * np.array([1.0, -1.0])[None]
        e = (k >= k_e).astype(np.float64) * (decay > 0.05)
        s = np.stack([np.cos(ph), np.sin(ph), np.full(length, w * 10), np.full(length, r), e, c * e], axis=1)
        pos = np.concatenate([a, np.zeros((length, 1))], axis=1)
        pc = pos[:, None, :] + 0.05 * rng.standard_normal((length, n_points, 3))
        states.append(s)
        actions.append(a)
        clouds.append(pc)
        total += length
        ends.append(total)
    return {"state": np.concatenate(states).astype(np.float32), "action": np.concatenate(actions).astype(np.float32),
            "point_cloud": np.concatenate(clouds).astype(np.float32), "episode_ends": np.asarray(ends, dtype=np.int64)}


def write_zarr(path: str | Path, arrays: dict[str, np.ndarray], attrs: dict | None = None) -> Path:
    """Atomic write of the DP3 layout (zarr format 2): data/<key>, meta/episode_ends."""
    import zarr

    path = Path(path)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    path.parent.mkdir(parents=True, exist_ok=True)
    root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
    data = root.create_group("data")
    for k, v in arrays.items():
        if k == "episode_ends":
            continue
        data.create_array(k, data=v, chunks=(min(len(v), 1000), *v.shape[1:]))
    root.create_group("meta").create_array("episode_ends", data=arrays["episode_ends"])
    root.attrs.update(attrs or {"created_by": "koopmanflow.policy.synthetic"})
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


def make_synthetic_zarr(path: str | Path, n_episodes: int = 40, length: int = 60, seed: int = 0) -> Path:
    return write_zarr(path, make_episodes(n_episodes, length, seed=seed))
