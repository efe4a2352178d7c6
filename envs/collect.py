"""Collect scripted-expert demonstrations into a zarr replay buffer (``kf-collect``).

Why: training needs demonstrations. As in DP3, only successful episodes are kept: the expert
runs attempt after attempt (attempt k resets with seed ``seed + k``) until ``episodes`` successes
are stored or ``max_attempts`` (default ``2 * episodes + 10``) is reached, which is reported.
An episode counts as a success when ``info["success"]`` holds at its last step (the env ends
episodes at its horizon, or at the first success for envs that terminate on success).

Each stored step pairs the observation seen with the action the expert took from it. The file is
written atomically (see envs/replay_buffer.py).

``--action-noise SIGMA`` (DART, Laskey et al. 2017): the env executes the expert's action plus
Gaussian noise of SIGMA times each dimension's half range (clipped to the action space), while the
stored label stays the expert's clean action. The states drift off the expert's path the way a
learned policy's do, and the labels say how the expert gets back: demonstrations of recovery, which
plain demos lack (a policy trained on them compounds its small errors in closed loop). The noise is
seeded by the attempt's seed. Default 0 (plain demos). ``--noise-dims A:B`` perturbs only action
dimensions A..B-1 (dexart-bucket: ``0:3``, the base slides; noise on the curled fingers loosens the
hook: the expert solved 10/12 with 0.01 on every dimension, 11/12 with 0.03 on the base, 1/15 with
0.04 on every dimension).

    kf-collect --env dexart-bucket --episodes 100 --out data/bucket.zarr [--seed 0]
               [--instances seen|unseen] [--image] [--max-attempts N] [--overwrite]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from koopmanflow.envs.registry import check_env_id, family


@dataclass
class CollectSummary:
    """What a collection run did (printed as JSON by kf-collect, stored in the zarr attrs too)."""

    env_id: str
    out: str
    episodes: int  # successful episodes stored
    episodes_requested: int
    attempts: int
    max_attempts: int
    reached_cap: bool
    expert_success_rate: float  # successes / attempts
    steps_stored: int
    steps_total: int  # every env step, failed attempts included
    steps_per_s: float  # env + expert steps per wall-clock second
    seconds: float
    seed: int
    instances: str | None
    image: bool
    action_noise: float = 0.0  # DART: executed = expert + noise * half range; stored = expert
    noise_dims: str | None = None  # "A:B": only these action dimensions are perturbed (default all)


def env_kwargs(env_id: str, instances: str = "seen", image: bool = False) -> dict[str, Any]:
    """Constructor kwargs for ``env_id``: ``instances`` only applies to dexart-* tasks."""
    kwargs: dict[str, Any] = {"image": bool(image)}
    if family(env_id) == "dexart":
        if instances not in ("seen", "unseen"):
            raise ValueError(f"instances must be 'seen' or 'unseen'; got {instances!r}")
        kwargs["instances"] = instances
    elif instances != "seen":
        raise ValueError(
            f"--instances applies to dexart-* tasks only (they have seen/unseen object sets); {env_id} has none"
        )
    return kwargs


def parse_dims(spec: str | None, n: int) -> slice:
    """'A:B' -> slice(A, B) over n action dimensions (None: all), with a clear error otherwise."""
    if spec is None:
        return slice(0, n)
    try:
        a, b = (int(x) for x in spec.split(":"))
    except ValueError:
        raise ValueError(f"noise dims must be 'A:B' (e.g. 0:3), got {spec!r}") from None
    if not 0 <= a < b <= n:
        raise ValueError(f"noise dims {spec!r} must satisfy 0 <= A < B <= {n} (the action dimension)")
    return slice(a, b)


def run_episode(env, expert, seed: int, image: bool, action_noise: float = 0.0,
                noise_dims: str | None = None) -> tuple[dict[str, np.ndarray], bool]:
    """One expert episode from ``reset(seed=seed)``; returns the step arrays and its success.
    With ``action_noise`` > 0 the env executes a perturbed action and the clean one is stored (DART)."""
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    scale = np.zeros_like(low)
    dims = parse_dims(noise_dims, len(low))
    scale[dims] = np.float32(action_noise) * (high[dims] - low[dims]) / 2
    obs, info = env.reset(seed=seed)
    expert.reset()
    keys = {"state": "agent_pos", "point_cloud": "point_cloud"}
    if image:
        keys["img"] = "image"
    rows: dict[str, list[np.ndarray]] = {k: [] for k in [*keys, "action"]}
    success = False
    while True:
        action = np.asarray(expert.act(obs), dtype=np.float32)
        for zname, okey in keys.items():
            rows[zname].append(obs[okey])
        rows["action"].append(action)
        if action_noise > 0:
            action = np.clip(action + scale * rng.standard_normal(action.shape).astype(np.float32), low, high)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            success = bool(info.get("success", False))
            break
    return {k: np.stack(v) for k, v in rows.items()}, success


class _ParallelAttempts:
    """Attempts run ahead by ``workers`` kf-collect processes (``--worker W``: attempts W, W + N, ...),
    each with its own env and an expert that ``skip``s to attempt k's generator state, so attempt k is
    the one a single process makes. Each attempt comes back as two files in a private folder: the
    episode's arrays (``attempt-K.npz``, numpy only, read without pickle) and then ``attempt-K.json``
    (its success); ``get(k)`` waits for them, in attempt order."""

    def __init__(self, argv: list[str], cap: int, workers: int):
        import subprocess
        import tempfile

        self.dir = Path(tempfile.mkdtemp(prefix="kf-collect-"))
        self.procs = [subprocess.Popen([sys.executable, "-m", "koopmanflow.envs.collect", *argv, "--worker", str(w),
                                        "--workers", str(workers), "--part-dir", str(self.dir), "--max-attempts",
                                        str(cap), "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                       text=True)
                      for w in range(workers)]
        self.workers = workers

    def get(self, k: int) -> tuple[dict[str, np.ndarray], bool]:
        status = self.dir / f"attempt-{k}.json"
        proc = self.procs[k % self.workers]
        while not status.exists():
            if proc.poll() is not None and not status.exists():
                err = proc.stderr.read() if proc.stderr else ""
                raise RuntimeError(f"kf-collect worker {k % self.workers} exited ({proc.returncode}) before attempt {k}: "
                                   f"{err.strip().splitlines()[-1] if err.strip() else 'no message'}")
            time.sleep(0.02)
        ok = bool(json.loads(status.read_text())["ok"])
        part = self.dir / f"attempt-{k}.npz"
        with np.load(part, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        part.unlink()
        status.unlink()
        return arrays, ok

    def close(self) -> None:
        import shutil

        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except Exception:
                p.kill()
        shutil.rmtree(self.dir, ignore_errors=True)


def _worker(env_id: str, kwargs: dict, seed: int, cap: int, w: int, workers: int, out_dir: Path, image: bool,
            action_noise: float, noise_dims: str | None) -> None:
    """kf-collect --worker W: attempts W, W + N, ... < cap, each written as ``_ParallelAttempts`` reads it."""
    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env

    env = make_env(env_id, **kwargs)
    try:
        expert = make_expert(env_id, env, seed)
        done = 0  # resets the expert's generator has seen
        for k in range(w, cap, workers):
            expert.skip(k - done)
            arrays, ok = run_episode(env, expert, seed + k, image, action_noise, noise_dims)
            done = k + 1
            tmp = out_dir / f".attempt-{k}.npz"
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, out_dir / f"attempt-{k}.npz")
            tmp = out_dir / f".attempt-{k}.json"
            tmp.write_text(json.dumps({"ok": bool(ok), "steps": int(len(arrays["action"]))}))
            os.replace(tmp, out_dir / f"attempt-{k}.json")  # last: the arrays are whole when this appears
    finally:
        env.close()


def collect(
    env_id: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    instances: str = "seen",
    image: bool = False,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    env_options: dict[str, Any] | None = None,
    action_noise: float = 0.0,
    noise_dims: str | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Roll the expert of ``env_id`` until ``episodes`` successes are stored in ``out`` (zarr).

    Returns the :class:`CollectSummary` as a dict. If the attempt cap is hit first, the
    successes so far are still written (with ``reached_cap`` true in the summary and the attrs);
    if there are none, nothing is written and a RuntimeError says so. ``env_options`` are extra
    constructor kwargs for the env (e.g. ``{"horizon": 100}``).
    ``workers`` > 1: the attempts run in that many processes (``_ParallelAttempts``); the same attempts
    are kept in the same order, so the dataset is the one a single process writes, array for array.
    """
    from tqdm import tqdm

    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env
    from koopmanflow.envs.replay_buffer import ZarrDemoWriter

    check_env_id(env_id)
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1; got {episodes}")
    if not 0.0 <= float(action_noise) < 1.0:
        raise ValueError(f"action_noise must be in [0, 1) (a fraction of each action's half range); got {action_noise}")
    cap = int(max_attempts) if max_attempts is not None else 2 * int(episodes) + 10
    if cap < episodes:
        raise ValueError(f"max_attempts ({cap}) must be >= episodes ({episodes})")
    kwargs = env_kwargs(env_id, instances, image)
    kwargs.update(env_options or {})
    out = Path(out)
    if out.exists() and not overwrite:  # fail before minutes of work, not after
        raise FileExistsError(f"{out} already exists; pass --overwrite or choose another --out")

    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    if int(workers) > 1 and env_options:
        raise ValueError("env_options are not passed to --workers processes; collect with workers=1")
    env = make_env(env_id, **kwargs)
    parallel = None
    try:
        parse_dims(noise_dims, env.action_space.shape[0])  # a bad --noise-dims fails before any episode
        expert = make_expert(env_id, env, seed)
        space = env.observation_space
        writer = ZarrDemoWriter(
            out,
            state_dim=space["agent_pos"].shape[0],
            action_dim=env.action_space.shape[0],
            num_points=space["point_cloud"].shape[0],
            image=image,
            overwrite=overwrite,
        )
        with writer:
            attempts = successes = steps_total = 0
            t0 = time.perf_counter()
            bar = tqdm(total=episodes, desc=f"kf-collect {env_id}", unit="ep", disable=not progress, file=sys.stderr)
            if int(workers) > 1:
                argv = ["--env", env_id, "--episodes", str(episodes), "--out", str(out), "--seed", str(seed),
                        "--instances", instances, "--action-noise", str(float(action_noise))]
                argv += (["--image"] if image else []) + (["--noise-dims", noise_dims] if noise_dims else [])
                parallel = _ParallelAttempts(argv, cap, int(workers))
            while successes < episodes and attempts < cap:
                if parallel is not None:
                    arrays, ok = parallel.get(attempts)
                else:
                    arrays, ok = run_episode(env, expert, seed + attempts, image, float(action_noise), noise_dims)
                attempts += 1
                steps_total += len(arrays["action"])
                if ok:
                    writer.add_episode(**arrays)
                    successes += 1
                    bar.update(1)
                elapsed = time.perf_counter() - t0
                bar.set_postfix(attempts=attempts, success=f"{successes / attempts:.2f}",
                                steps_s=f"{steps_total / max(elapsed, 1e-9):.0f}")
            bar.close()
            seconds = time.perf_counter() - t0
            summary = CollectSummary(
                env_id=env_id, out=str(out), episodes=successes, episodes_requested=int(episodes),
                attempts=attempts, max_attempts=cap, reached_cap=successes < episodes,
                expert_success_rate=successes / max(attempts, 1), steps_stored=writer.n_steps,
                steps_total=steps_total, steps_per_s=steps_total / max(seconds, 1e-9), seconds=seconds,
                seed=int(seed), instances=kwargs.get("instances"), image=bool(image),
                action_noise=float(action_noise), noise_dims=noise_dims,
            )
            if successes == 0:
                raise RuntimeError(
                    f"the {env_id} expert succeeded in none of {attempts} attempts; nothing was written to {out}"
                )
            attrs = {k: v for k, v in asdict(summary).items() if v is not None}
            attrs.pop("out")
            spec = getattr(env.unwrapped, "translation_spec", None)
            if spec is not None:  # for train.shift_aug (policy/dataset.py: shift_batch)
                attrs["translation"] = spec()
            writer.commit(attrs)
    finally:
        if parallel is not None:
            parallel.close()
        env.close()
    return asdict(summary)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="kf-collect",
        description="Collect successful scripted-expert episodes into a DP3/ManiFlow zarr replay buffer.",
    )
    p.add_argument("--env", required=True, help="env id, e.g. dexart-bucket, metaworld-assembly, adroit-door")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes to keep")
    p.add_argument("--out", required=True, help="output folder, e.g. data/bucket.zarr")
    p.add_argument("--seed", type=int, default=0, help="attempt k resets with seed + k (default 0)")
    p.add_argument("--instances", choices=["seen", "unseen"], default="seen", help="dexart object set")
    p.add_argument("--image", action="store_true", help="also record 84x84 RGB images (data/img)")
    p.add_argument("--max-attempts", type=int, default=None, help="attempt cap (default 2 * episodes + 10)")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA",
                   help="DART: execute the expert's action plus Gaussian noise of SIGMA x each dimension's half "
                        "range, store the clean action (demonstrations of recovery); default 0")
    p.add_argument("--noise-dims", default=None, metavar="A:B",
                   help="with --action-noise: perturb only action dimensions A..B-1 (default all)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="run the attempts in N processes; the dataset is the one one process writes (default 1)")
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)  # a --workers process: its index
    p.add_argument("--part-dir", default=None, help=argparse.SUPPRESS)  # a --workers process: where attempts go
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.worker is not None:
        _worker(a.env, env_kwargs(a.env, a.instances, a.image), a.seed, int(a.max_attempts), a.worker, a.workers,
                Path(a.part_dir), a.image, a.action_noise, a.noise_dims)
        return 0
    try:
        summary = collect(
            a.env, a.episodes, a.out, seed=a.seed, instances=a.instances, image=a.image,
            max_attempts=a.max_attempts, overwrite=a.overwrite, progress=not a.no_progress,
            action_noise=a.action_noise, noise_dims=a.noise_dims, workers=a.workers,
        )
    except (ValueError, FileExistsError, NotImplementedError, RuntimeError) as e:
        print(f"kf-collect: error: {e}", file=sys.stderr)
        return 2
    print(
        f"kf-collect: {summary['episodes']}/{summary['episodes_requested']} episodes in {summary['attempts']} "
        f"attempts (cap {summary['max_attempts']}), expert success rate {summary['expert_success_rate']:.3f}, "
        f"{summary['steps_per_s']:.1f} steps/s, {summary['seconds']:.1f} s -> {summary['out']}",
        file=sys.stderr,
    )
    print(json.dumps(summary))
    if summary["reached_cap"]:
        print(f"kf-collect: attempt cap {summary['max_attempts']} reached before {summary['episodes_requested']} "
              "successes; raise --max-attempts to collect more", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
