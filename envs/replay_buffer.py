"""Write demonstrations as a zarr replay buffer in the DP3/ManiFlow layout, atomically.

Layout (zarr format 2, so DP3/ManiFlow tooling reads it too)::

    data/state        float32 (N_steps, S)          observation agent_pos
    data/action       float32 (N_steps, A)
    data/point_cloud  float32 (N_steps, P, 3)
    data/img          uint8   (N_steps, 84, 84, 3)  only when images are recorded
    meta/episode_ends int64   (N_episodes,)          cumulative, exclusive end of each episode
    root attrs        env_id, seed, expert_success_rate, attempts, created_by, koopmanflow version, ...

Why atomic: a collection run can take many minutes and be killed. Everything is written into
``PATH.tmp-<pid>`` (a name no reader mistakes for a dataset) and moved onto ``PATH`` with
``os.replace`` only after the last byte and ``meta/episode_ends`` are down, so a crash leaves either
the previous file or nothing at ``PATH``, never a half file. Temp folders of dead processes are
removed the next time something writes to the same path.

Chunks hold about 4 MiB of one array along the step axis (compressed with Blosc zstd), so a
reader sampling a window of steps touches one or two chunks.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

CHUNK_BYTES = 4 << 20


def _chunk_steps(step_shape: tuple[int, ...], itemsize: int) -> int:
    per_step = int(np.prod(step_shape, dtype=np.int64)) * itemsize
    return int(max(16, min(1 << 16, CHUNK_BYTES // max(per_step, 1))))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(path: Path) -> list[Path]:
    """Delete ``PATH.tmp-<pid>`` folders left by processes that no longer run; returns them."""
    removed = []
    for p in path.parent.glob(f"{path.name}.tmp-*"):
        pid = p.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


class ZarrDemoWriter:
    """Appends episodes to a temporary zarr group and publishes it with :meth:`commit`.

    Use as a context manager: leaving the block by an exception (or without ``commit``) deletes
    the temporary folder, so nothing is left at ``path``.

    Args:
        path: the final ``*.zarr`` folder.
        state_dim, action_dim, num_points: per-step shapes.
        image: also store ``data/img`` (84 x 84 x 3 uint8).
        overwrite: replace an existing ``path`` at commit (otherwise it is an error, raised here,
            before any work is done).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        state_dim: int,
        action_dim: int,
        num_points: int,
        image: bool = False,
        overwrite: bool = False,
    ) -> None:
        import numcodecs
        import zarr

        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(
                f"{self.path} already exists; pass overwrite=True (kf-collect --overwrite) or choose another --out"
            )
        self.overwrite = overwrite
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(self.path)
        self.tmp = self.path.parent / f"{self.path.name}.tmp-{os.getpid()}"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self._root = zarr.open_group(str(self.tmp), mode="w", zarr_format=2)
        data = self._root.create_group("data")
        self._root.create_group("meta")
        compressor = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
        shapes: dict[str, tuple[tuple[int, ...], str]] = {
            "state": ((int(state_dim),), "float32"),
            "action": ((int(action_dim),), "float32"),
            "point_cloud": ((int(num_points), 3), "float32"),
        }
        if image:
            shapes["img"] = ((84, 84, 3), "uint8")
        self._arrays = {}
        for name, (shape, dtype) in shapes.items():
            chunk = _chunk_steps(shape, np.dtype(dtype).itemsize)
            self._arrays[name] = data.create_array(
                name, shape=(0, *shape), chunks=(chunk, *shape), dtype=dtype, compressors=compressor
            )
        self._shapes = shapes
        self.episode_ends: list[int] = []
        self.n_steps = 0
        self._done = False

    def add_episode(self, **arrays: np.ndarray) -> None:
        """Append one episode: ``state``, ``action``, ``point_cloud`` (and ``img`` when recorded),
        each with the same number of steps (>= 1)."""
        if self._done:
            raise RuntimeError("add_episode() after commit() or abort(); make a new ZarrDemoWriter")
        if set(arrays) != set(self._shapes):
            raise ValueError(f"add_episode needs exactly {sorted(self._shapes)}; got {sorted(arrays)}")
        lengths = {k: len(v) for k, v in arrays.items()}
        n = lengths["action"]
        if n < 1 or any(v != n for v in lengths.values()):
            raise ValueError(f"every array of an episode needs the same number (>= 1) of steps; got {lengths}")
        checked = {}
        for name, a in arrays.items():
            shape, dtype = self._shapes[name]
            a = np.asarray(a)
            if a.shape[1:] != shape:
                raise ValueError(f"{name}: expected per-step shape {shape}, got {a.shape[1:]}")
            if dtype == "float32" and not np.all(np.isfinite(a)):
                raise ValueError(f"{name} holds NaN or inf; refusing to store it")
            checked[name] = a.astype(dtype, copy=False)
        for name, a in checked.items():
            self._arrays[name].append(a, axis=0)
        self.n_steps += n
        self.episode_ends.append(self.n_steps)

    def commit(self, attrs: dict[str, Any] | None = None) -> Path:
        """Write ``meta/episode_ends`` and the root attrs, then move the folder onto ``path``."""
        if self._done:
            raise RuntimeError("commit() called twice or after abort()")
        if not self.episode_ends:
            raise ValueError("no episodes were added; refusing to write an empty replay buffer")
        import koopmanflow

        ends = np.asarray(self.episode_ends, dtype=np.int64)
        self._root["meta"].create_array("episode_ends", shape=ends.shape, chunks=ends.shape, dtype="int64")[:] = ends
        meta = {"created_by": "kf-collect", "koopmanflow_version": koopmanflow.__version__,
                "n_episodes": len(ends), "n_steps": int(self.n_steps)}
        meta.update(attrs or {})
        self._root.attrs.update(meta)
        if self.path.exists():  # overwrite=True: move the old one aside, swap, then delete it
            old = self.path.parent / f"{self.path.name}.old-{os.getpid()}"
            os.replace(self.path, old)
            os.replace(self.tmp, self.path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.tmp, self.path)
        self._done = True
        return self.path

    def abort(self) -> None:
        """Delete the temporary folder; ``path`` is left as it was."""
        self._done = True
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> "ZarrDemoWriter":
        return self

    def __exit__(self, *exc) -> None:
        if not self._done:
            self.abort()
