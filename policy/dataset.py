"""Zarr replay buffers in the DP3/ManiFlow layout and a sequence sampler padded at episode edges.

Layout: ``data/state`` (stored name of the observation ``agent_pos``, as DP3), ``data/action``,
``data/point_cloud``, ``data/img`` (observation ``image``), optional ``data/lang``, and
``meta/episode_ends`` (cumulative, exclusive end index of each episode).

A sample at step i of an episode [s, e) holds the observation history i-n_obs+1 .. i and the action
chunk i .. i+T-1; indices outside the episode are clamped to its first / last step (explicit
padding by repetition, as Diffusion Policy does). The policy executes chunk[0 : n_action_steps].
"""

from __future__ import annotations

from koopmanflow import KoopmanflowError

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# zarr array name -> observation key
OBS_KEYS = {"state": "agent_pos", "point_cloud": "point_cloud", "img": "image", "lang": "lang"}


class DatasetError(KoopmanflowError, ValueError):
    pass


@dataclass
class ReplayBuffer:
    data: dict[str, np.ndarray]  # "action" and observation keys, all (N_steps, ...)
    episode_ends: np.ndarray
    translation: dict | None = None  # how the arrays move when the scene moves (see shift_batch), or None

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    def episode_bounds(self, ep: int) -> tuple[int, int]:
        s = int(self.episode_ends[ep - 1]) if ep > 0 else 0
        return s, int(self.episode_ends[ep])

    def obs_spec(self) -> dict[str, dict]:
        spec = {}
        for k, a in self.data.items():
            if k == "action":
                continue
            spec[k] = {"shape": list(a.shape[1:]), "dtype": "uint8" if k == "image" else "float32"}
        return spec

    @property
    def action_dim(self) -> int:
        return int(self.data["action"].shape[1])


def check_translation(spec, where: str = "translation") -> dict:
    """Validate a translation spec (see :func:`shift_batch`) and return it as plain lists."""
    if not isinstance(spec, dict) or "point_cloud" not in spec:
        raise DatasetError(f"{where}: expected a dict with 'point_cloud' (the cloud's x, y, z columns) and optional "
                           f"'agent_pos' / 'action' lists of [dim, axis, coef]; got {spec!r}")
    out = {"point_cloud": [int(c) for c in spec["point_cloud"]]}
    if sorted(out["point_cloud"]) != [0, 1, 2]:
        raise DatasetError(f"{where}: 'point_cloud' must list the columns 0, 1, 2 (x, y, z); got {spec['point_cloud']}")
    for k in ("agent_pos", "action"):
        rows = spec.get(k, [])
        try:
            out[k] = [[int(d), int(ax), float(c)] for d, ax, c in rows]
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: {k!r} must be a list of [dim, axis, coef]; got {rows!r}") from None
        if any(not 0 <= ax <= 2 for _, ax, _ in out[k]):
            raise DatasetError(f"{where}: {k!r} axes must be 0, 1 or 2 (x, y, z); got {rows!r}")
    return out


def shift_batch(batch: dict[str, np.ndarray], spec: dict, shift: np.ndarray) -> dict[str, np.ndarray]:
    """The batch as it would be with the whole scene moved by ``shift`` (B, 3) metres, per sample: every
    point of the cloud moves by it, and each listed state / action dimension by ``coef * shift[axis]``
    (``spec``: {"point_cloud": [x, y, z columns], "agent_pos": [[dim, axis, coef], ...], "action": [...]},
    the env's ``translation_spec()``, stored by kf-collect in the dataset's attrs). The same shift for a
    sample's whole observation history and action chunk. Returns new arrays; the input is not changed."""
    B = len(batch["action"])
    shift = np.asarray(shift, np.float32).reshape(B, 3)
    out = dict(batch)
    if "point_cloud" in batch:
        cols = spec["point_cloud"]
        pc = batch["point_cloud"].copy()  # (B, n_obs, N, 3)
        pc[..., cols] += shift[:, None, None, :]
        out["point_cloud"] = pc
    for k in ("agent_pos", "action"):
        if k in batch and spec.get(k):
            a = batch[k].copy()  # (B, L, D)
            for d, ax, c in spec[k]:
                a[..., d] += np.float32(c) * shift[:, None, ax]
            out[k] = a
    return out


def load_replay_buffer(path: str | Path, keys: list[str] | None = None) -> ReplayBuffer:
    """Read a zarr replay buffer into memory. keys: observation keys to load (default: all present)."""
    import zarr

    p = Path(path)
    if not p.exists():
        raise DatasetError(f"no dataset at {p}: make one with kf-collect (or check the path)")
    try:
        root = zarr.open_group(str(p), mode="r")
    except Exception as e:  # noqa: BLE001 - zarr raises several types for a bad store
        raise DatasetError(f"{p} is not a readable zarr group ({e}); expected the DP3 layout data/*, meta/episode_ends") from e
    if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
        raise DatasetError(f"{p} lacks data/ or meta/episode_ends: expected the DP3/ManiFlow replay-buffer layout")
    dg = root["data"]
    if "action" not in dg:
        raise DatasetError(f"{p} has no data/action array")
    ends = np.asarray(root["meta"]["episode_ends"][:], dtype=np.int64)
    out = {"action": np.asarray(dg["action"][:], dtype=np.float32)}
    for zname, key in OBS_KEYS.items():
        if zname in dg and (keys is None or key in keys):
            a = np.asarray(dg[zname][:])
            out[key] = a if key == "image" else a.astype(np.float32)
    if keys is not None:
        missing = set(keys) - set(out)
        if missing:
            raise DatasetError(f"{p} lacks observation(s) {sorted(missing)}; it has {sorted(set(out) - {'action'})}")
    n = len(out["action"])
    if len(ends) == 0 or ends[-1] != n or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise DatasetError(f"{p}: meta/episode_ends must be increasing and end at the number of steps ({n}), got {ends[:5]}...")
    for k, a in out.items():
        if len(a) != n:
            raise DatasetError(f"{p}: data/{k} has {len(a)} steps but data/action has {n}")
    if "image" in out and out["image"].shape[-1] != 3 and out["image"].shape[1] == 3:
        out["image"] = np.moveaxis(out["image"], 1, -1)  # CHW (some DP3 sets) -> HWC
    spec = root.attrs.get("translation")
    return ReplayBuffer(out, ends, check_translation(spec, f"{p} attrs 'translation'") if spec is not None else None)


def load_replay_buffers(paths, keys: list[str] | None = None) -> ReplayBuffer:
    """One buffer of the episodes of several zarr replay buffers, in order (e.g. plain demos and
    DART demos of the same task). Every file must hold the same arrays with the same per-step shapes."""
    if isinstance(paths, (str, Path)):
        return load_replay_buffer(paths, keys)
    paths = list(paths)
    if not paths:
        raise DatasetError("no dataset given")
    bufs = [load_replay_buffer(p, keys) for p in paths]
    first = bufs[0]
    for p, b in zip(paths[1:], bufs[1:]):
        have = {k: a.shape[1:] for k, a in b.data.items()}
        want = {k: a.shape[1:] for k, a in first.data.items()}
        if have != want:
            raise DatasetError(f"{p} holds {have}, {paths[0]} holds {want}: datasets to combine need the same arrays and shapes")
    data = {k: np.concatenate([b.data[k] for b in bufs]) for k in first.data}
    offsets = np.cumsum([0] + [b.n_steps for b in bufs[:-1]])
    ends = np.concatenate([b.episode_ends + o for b, o in zip(bufs, offsets)])
    specs = [b.translation for b in bufs]
    if None in specs:  # a file without one: none for the whole (training with train.shift_aug then says so)
        return ReplayBuffer(data, ends, None)
    if any(sp != specs[0] for sp in specs):
        raise DatasetError(f"{[str(p) for p in paths]} hold different translation specs in their attrs: datasets "
                           "to combine must come from the same env")
    return ReplayBuffer(data, ends, specs[0])


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices for training and validation (at least one of each when n >= 2)."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    n_val = 0 if n < 2 else max(1, int(round(n * val_fraction)))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class SequenceSampler:
    """Random (obs history, action chunk) batches from the steps of the given episodes."""

    def __init__(self, buf: ReplayBuffer, episodes: np.ndarray, n_obs_steps: int, horizon: int):
        self.buf, self.n_obs, self.T = buf, n_obs_steps, horizon
        idx, lo, hi = [], [], []
        for ep in episodes:
            s, e = buf.episode_bounds(int(ep))
            idx.append(np.arange(s, e))
            lo.append(np.full(e - s, s))
            hi.append(np.full(e - s, e - 1))
        self.index = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        self.lo = np.concatenate(lo) if lo else self.index
        self.hi = np.concatenate(hi) if hi else self.index
        if len(self.index) == 0:
            raise DatasetError("no steps to sample from: the split holds no episodes")

    def __len__(self) -> int:
        return len(self.index)

    def get(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """rows: positions in [0, len). Returns obs keys (B, n_obs, ...) and 'action' (B, T, A)."""
        g, lo, hi = self.index[rows], self.lo[rows], self.hi[rows]
        oi = np.clip(g[:, None] + np.arange(-self.n_obs + 1, 1)[None], lo[:, None], hi[:, None])
        ai = np.clip(g[:, None] + np.arange(self.T)[None], lo[:, None], hi[:, None])
        out = {k: a[oi] for k, a in self.buf.data.items() if k != "action"}
        out["action"] = self.buf.data["action"][ai]
        return out

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        return self.get(rng.integers(0, len(self), batch_size))
