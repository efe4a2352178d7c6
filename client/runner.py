"""The episode runner: N episodes of a PolicyEnv, and the summary kf-client prints and writes.

Success of an episode: ``info["success"]`` at its last step (terminated or truncated): each env
decides when success is judged (MetaWorld terminates at its first success; a dexart task runs its
fixed horizon and judges the final state, as DexArt does). With ``stop_on_success`` an episode ends at
the first step that reports success (quicker, but a transient success then counts). Latency percentiles are the client's round trips.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .chunk import ChunkSource
from .gym_wrapper import PolicyEnv


def make_env(env_id: str, instances: str | None = None, render: bool = False, image: bool = False):
    """Build an env from koopmanflow.envs (imported only here: the base install has no MuJoCo)."""
    try:
        from koopmanflow.envs import make_env as _make
    except ImportError as e:
        raise SystemExit(f"--env needs the simulated envs: pip install 'koopmanflow[envs]' ({e})") from None
    kw = {}
    if instances is not None:
        kw["instances"] = instances
    if render:
        kw["render_mode"] = "rgb_array"
    if image:
        kw["image"] = True
    return _make(env_id, **kw)


log = logging.getLogger("koopmanflow.client")


def _pct(xs) -> dict[str, float]:
    xs = [x for x in xs if x == x]  # drop NaN
    if not xs:
        return {"p50": float("nan"), "p90": float("nan"), "p99": float("nan")}
    p = np.percentile(np.asarray(xs, np.float64), [50, 90, 99])
    return {"p50": float(p[0]), "p90": float(p[1]), "p99": float(p[2])}


@dataclass
class EpisodeResult:
    index: int
    seed: int
    success: bool
    steps: int
    reward: float
    holds: int
    wall_s: float
    video: str | None = None
    ever_success: bool = False  # the criterion held at some step (a transient success counts here)
    actions_sha1: str = ""  # digest of the executed actions (float32): equal digests, equal episodes


@dataclass
class RunSummary:
    env: str
    policy: str
    episodes: int
    success_rate: float
    episode_lengths: list[int]
    mean_length: float
    latency_ms: dict[str, float]
    server_infer_ms: dict[str, float]
    steps: int
    chunks: int
    holds: int
    retries: int
    failovers: int
    failures: int
    clipped: int
    rejected_chunks: int
    wall_s: float
    per_episode: list[EpisodeResult] = field(default_factory=list)
    last_error: str = ""
    ever_success_rate: float = 0.0
    """share of episodes in which the success criterion held at some step (success_rate: at the last step)"""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_text(self) -> str:
        lat = self.latency_ms
        return (f"{self.env} with {self.policy}: success {self.success_rate:.0%} over {self.episodes} episode(s) "
                f"(at some step: {self.ever_success_rate:.0%}), "
                f"length mean {self.mean_length:.1f}; latency p50 {lat['p50']:.2f} ms, p90 {lat['p90']:.2f} ms, "
                f"p99 {lat['p99']:.2f} ms over {self.chunks} chunk(s); holds {self.holds}, retries {self.retries}, "
                f"failovers {self.failovers}, clipped {self.clipped}, rejected {self.rejected_chunks}")


def _save_gif(frames: list[np.ndarray], path: Path, fps: int = 20) -> str | None:
    try:
        import imageio.v2 as imageio
    except ImportError:
        log.warning("--video needs imageio (pip install imageio pillow); no video written")
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [np.asarray(f, np.uint8) for f in frames], duration=1.0 / fps, loop=0)
    return str(path)


def run_episodes(env, source: ChunkSource, *, episodes: int = 1, seed: int = 0, max_steps: int | None = None,
                 prefetch: int = 0, timeout: float = 1.0, nfe: int | None = None, stop_on_success: bool = False,
                 video_dir: str | Path | None = None, env_id: str = "", progress: bool = False,
                 recording: str | None = None, telemetry=None) -> RunSummary:
    """Run ``episodes`` episodes (seeds seed, seed+1, ...) and summarise them.

    telemetry: an optional ClientTelemetry (client/telemetry.py) that logs every step to Rerun.
    """
    penv = env if isinstance(env, PolicyEnv) else PolicyEnv(env, source, prefetch=prefetch, timeout=timeout, nfe=nfe,
                                                            recording=recording, telemetry=telemetry)
    cap = max_steps or 100_000  # envs truncate themselves at their horizon; this is only a safety net
    ex = penv.executor
    results: list[EpisodeResult] = []
    t_run = time.perf_counter()
    bar = None
    if progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=episodes, desc=env_id or "episodes", unit="ep")
        except ImportError:
            pass
    for i in range(episodes):
        t0, holds0 = time.perf_counter(), ex.stats.holds
        obs, info = penv.reset(seed=seed + i)
        frames = [penv.render()] if video_dir else []
        success, reward, steps = bool(info.get("success", False)), 0.0, 0
        ever = success
        digest = hashlib.sha1()
        while steps < cap:
            obs, r, terminated, truncated, info = penv.step()
            digest.update(np.asarray(info["policy"]["action"], np.float32).tobytes())
            steps += 1
            reward += float(r)
            success = bool(info.get("success", False))  # judged at the last step
            ever = ever or success
            if video_dir:
                frames.append(penv.render())
            if terminated or truncated or (success and stop_on_success):
                break
        video = None
        if video_dir and frames and frames[0] is not None:
            video = _save_gif(frames, Path(video_dir) / f"{env_id or 'env'}_ep{i:03d}_seed{seed + i}.gif")
        results.append(EpisodeResult(index=i, seed=seed + i, success=success, steps=steps, reward=reward,
                                     holds=ex.stats.holds - holds0, wall_s=time.perf_counter() - t0, video=video,
                                     ever_success=ever, actions_sha1=digest.hexdigest()))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{np.mean([r.success for r in results]):.0%}")
    if bar is not None:
        bar.close()
    s = ex.stats
    lengths = [r.steps for r in results]
    return RunSummary(
        env=env_id, policy=source.metadata.name, episodes=episodes,
        success_rate=float(np.mean([r.success for r in results])) if results else 0.0,
        ever_success_rate=float(np.mean([r.ever_success for r in results])) if results else 0.0,
        episode_lengths=lengths, mean_length=float(np.mean(lengths)) if lengths else 0.0,
        latency_ms=_pct(s.rtt_ms), server_infer_ms=_pct(s.infer_ms), steps=s.steps, chunks=s.chunks,
        holds=s.holds, retries=s.retries, failovers=s.failovers, failures=s.failures, clipped=s.clipped,
        rejected_chunks=s.rejected, wall_s=time.perf_counter() - t_run, per_episode=results, last_error=s.last_error,
    )

