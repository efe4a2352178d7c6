"""The episode runner: N episodes of a PolicyEnv, and the summary kf-client prints and writes.

Success of an episode: ``info["success"]`` at its last step (terminated or truncated): each env
decides when success is judged (MetaWorld terminates at its first success; a dexart task runs its
fixed horizon and judges the final state, as DexArt does). With ``stop_on_success`` an episode ends at
the first step that reports success (quicker, but a transient success then counts). Latency percentiles are the client's round trips.
"""

from __future__ import annotations

import hashlib
import logging
import math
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
    first_success_step: int | None = None  # the first step the criterion held (time to success), None if never
    seams: int = 0  # steps that executed a new chunk's first action
    seam_jump: float = 0.0  # mean |delta a| at those steps (action-range units, see seam_stats)
    within_jump: float = 0.0  # mean |delta a| at the other executed steps
    within_steps: int = 0  # how many steps within_jump averages
    max_jump: float = 0.0  # the largest |delta a| of the episode
    analysis: dict | None = None  # koopmanflow.telemetry.analysis.episode_stats of the episode (with analysis_alpha)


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
    seam_ratio: float | None = None
    """mean |delta a| at chunk seams / mean |delta a| within chunks, pooled over the episodes (seam_stats)"""
    max_jump: float = 0.0
    """the largest |delta a| of any executed step (action-range units)"""
    mean_time_to_success: float | None = None
    """mean first step at which the criterion held, over the episodes where it did"""
    late_steps: int = 0
    dropped_steps: int = 0
    bid_switches: int = 0
    """--blend bid: chunks for which a sample other than the first was the most coherent"""
    sample_failures: int = 0
    """--blend bid: samples that failed or came back unusable (the chunk was picked among the others)"""
    analysis: dict | None = None
    """koopmanflow.telemetry.analysis.pool_stats over the episodes: v_var's correlation with the env's events, the naive
    high-pass's, v_inv's Event/Away ratio (with analysis_alpha)"""
    realtime: dict | None = None
    """with --realtime: the control rate, steps that overran their period, the lead the requests left with"""
    rtt_samples: list[float] = field(default_factory=list, repr=False)  # raw round trips (merging; not in to_dict)
    infer_samples: list[float] = field(default_factory=list, repr=False)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("rtt_samples")
        d.pop("infer_samples")
        return d

    def to_text(self) -> str:
        lat = self.latency_ms
        return (f"{self.env} with {self.policy}: success {self.success_rate:.0%} over {self.episodes} episode(s) "
                f"(at some step: {self.ever_success_rate:.0%}), "
                f"length mean {self.mean_length:.1f}; latency p50 {lat['p50']:.2f} ms, p90 {lat['p90']:.2f} ms, "
                f"p99 {lat['p99']:.2f} ms over {self.chunks} chunk(s); holds {self.holds}, retries {self.retries}, "
                f"failovers {self.failovers}, clipped {self.clipped}, rejected {self.rejected_chunks}")


def seam_stats(actions: np.ndarray, seams: np.ndarray, held: np.ndarray, scale: np.ndarray) -> dict[str, float]:
    """Jumps of one episode's executed actions (L, A): |delta a|_t = mean over dims of |a_t - a_{t-1}| / scale
    (scale: the action space's range, so that every dimension counts alike), split into the seam steps
    (a new chunk's first action) and the others; steps held by the watchdog (and the one after a hold)
    are left out of both. Returns sums and counts, so that episodes pool (``pool_seams``)."""
    a = np.asarray(actions, np.float64)
    if len(a) < 2:
        return {"seam_sum": 0.0, "seam_n": 0, "within_sum": 0.0, "within_n": 0, "max_jump": 0.0}
    d = (np.abs(np.diff(a, axis=0)) / scale).mean(axis=1)  # delta at steps 1..L-1
    ok = ~(np.asarray(held[1:], bool) | np.asarray(held[:-1], bool))
    sm = np.asarray(seams[1:], bool) & ok
    wm = ~np.asarray(seams[1:], bool) & ok
    return {"seam_sum": float(d[sm].sum()), "seam_n": int(sm.sum()), "within_sum": float(d[wm].sum()),
            "within_n": int(wm.sum()), "max_jump": float(d[ok].max()) if ok.any() else 0.0}


def pool_seams(stats: list[dict]) -> float | None:
    """The seam ratio over episodes: (seam sum / seam count) / (within sum / within count)."""
    sn, wn = sum(s["seam_n"] for s in stats), sum(s["within_n"] for s in stats)
    ss, ws = sum(s["seam_sum"] for s in stats), sum(s["within_sum"] for s in stats)
    if not sn or not wn or ws <= 0:
        return None
    return (ss / sn) / (ws / wn)


def _save_gif(frames: list[np.ndarray], path: Path, fps: int = 20) -> str | None:
    try:
        import imageio.v2 as imageio
    except ImportError:
        log.warning("--video needs imageio (pip install imageio pillow); no video written")
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [np.asarray(f, np.uint8) for f in frames], duration=1.0 / fps, loop=0)
    return str(path)


def control_period(env, control_hz: float | None = None) -> float:
    """Seconds per control step: 1 / ``control_hz`` when given, else the env's own ``dt`` (MuJoCo's
    timestep times its frame skip; the koopmanflow envs and Gymnasium's MuJoCo envs have one)."""
    if control_hz is not None:
        if not control_hz > 0:
            raise ValueError(f"--control-hz must be > 0, got {control_hz}")
        return 1.0 / float(control_hz)
    e = env
    while e is not None:
        dt = getattr(e, "dt", None)
        if isinstance(dt, (int, float)) and dt > 0:
            return float(dt)
        e = getattr(e, "env", None)
    raise ValueError(f"{type(env).__name__} has no control period (dt): give --control-hz")


class RealtimeClock:
    """The client's control clock: step k is due at t0 + k * period. ``remaining()`` is what is left of
    the current step's period (what the executor may wait for a chunk); ``tick()`` sleeps to the next
    step, or counts an overrun when the step took longer than its period (the clock then re-anchors, so
    one slow step does not make the next ones rush)."""

    def __init__(self, period: float):
        self.period, self.overruns = float(period), 0
        self.start()

    def start(self) -> None:
        self._next = time.monotonic() + self.period

    def remaining(self) -> float:
        return max(0.0, self._next - time.monotonic())

    def tick(self) -> None:
        now = time.monotonic()
        if now < self._next:
            time.sleep(self._next - now)
            self._next += self.period
        else:
            self.overruns += 1
            self._next = now + self.period


def delay_lead(rtt_ms: list[float], period: float, window: int = 20, skip: int = 1) -> int:
    """Steps a request must leave ahead of its chunk's first use: ceil(p90 of the recent round trips /
    period), over the last ``window`` round trips after the first ``skip`` (the warm-up: the first call
    of a session compiles and allocates, and is not the delay the arm will see)."""
    xs = [x for x in rtt_ms[skip:] if x == x][-window:]
    if not xs:
        return 0
    return int(math.ceil(float(np.percentile(xs, 90)) / (period * 1e3)))


def run_episodes(env, source: ChunkSource, *, episodes: int = 1, seed: int = 0, max_steps: int | None = None,
                 prefetch: int = 0, timeout: float = 1.0, nfe: int | None = None, stop_on_success: bool = False,
                 video_dir: str | Path | None = None, env_id: str = "", progress: bool = False,
                 recording: str | None = None, telemetry=None, delay_steps: int = 0,
                 blend: str = "replace", realtime: bool = False, control_hz: float | None = None,
                 analysis_alpha: float | None = None, seeds: list[int] | None = None,
                 n_action_steps: int | None = None) -> RunSummary:
    """Run ``episodes`` episodes (seeds seed, seed+1, ...) and summarise them.

    telemetry: an optional ClientTelemetry (koopmanflow/telemetry/client.py) that logs every step to Rerun.
    delay_steps, blend, n_action_steps: the executor's (client/executor.py; n_action_steps None: the
    checkpoint's).
    realtime: the env steps at a fixed rate on the client's clock (``control_hz``, default the env's own
    dt) whether or not a chunk has arrived; each request leaves early enough for the measured delay
    (``delay_lead``), and a late chunk is aligned by step index. The first chunk of an episode is
    waited for (the arm starts from rest), and the clock starts when it is there.
    analysis_alpha: also the decomposition's analysis numbers (koopmanflow/telemetry/analysis.py) from every
    executed step's energies, the env's events and the executed actions, the naive high-pass dropping
    this share of the energy (the policy's alpha).
    seeds: the episodes' seeds, in order (default seed, seed + 1, ...; ``episodes`` is then len(seeds)).
    """
    seed_of = list(seeds) if seeds is not None else [seed + i for i in range(episodes)]
    episodes = len(seed_of)
    if realtime and delay_steps:
        raise ValueError("--realtime and --delay-steps exclude each other: the delay is either measured on the "
                         "wall clock or fixed in steps")
    period = control_period(env, control_hz) if realtime else None
    penv = env if isinstance(env, PolicyEnv) else PolicyEnv(env, source, prefetch=prefetch, timeout=timeout, nfe=nfe,
                                                            recording=recording, telemetry=telemetry,
                                                            delay_steps=delay_steps, blend=blend, realtime=realtime,
                                                            n_action_steps=n_action_steps)
    cap = max_steps or 100_000  # envs truncate themselves at their horizon; this is only a safety net
    ex = penv.executor
    space = penv.action_space
    rng = np.asarray(space.high, np.float64) - np.asarray(space.low, np.float64)
    scale = np.where(np.isfinite(rng) & (rng > 0), rng, 1.0)
    results: list[EpisodeResult] = []
    seam_parts: list[dict] = []
    overruns, leads = 0, []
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
        obs, info = penv.reset(seed=seed_of[i])
        frames = [penv.render()] if video_dir else []
        success, reward, steps = bool(info.get("success", False)), 0.0, 0
        ever = success
        first = 0 if success else None
        digest = hashlib.sha1()
        acts, seams, held = [], [], []
        trace_steps, trace_inv, trace_var, event_steps = [], [], [], []
        clock = None
        while steps < cap:
            if realtime:
                ex.set_lead(max(prefetch, delay_lead(ex.stats.rtt_ms, period)))
                if clock is None and steps > 0:
                    clock = RealtimeClock(period)  # the first chunk is in: the arm moves from here on
            obs, r, terminated, truncated, info = penv.step(wait=clock.remaining() if clock is not None else None)
            if clock is not None:
                clock.tick()
                leads.append(ex.lead)
            pol = info["policy"]
            digest.update(np.asarray(pol["action"], np.float32).tobytes())
            acts.append(np.asarray(pol["action"], np.float32))
            seams.append(bool(pol.get("seam", False)))
            held.append(bool(pol["held"]))
            if analysis_alpha is not None and pol.get("energy") is not None:
                trace_steps.append(steps)
                trace_inv.append(pol["energy"][0])
                trace_var.append(pol["energy"][1])
            if info.get("events"):
                event_steps.append(steps)
            steps += 1
            reward += float(r)
            success = bool(info.get("success", False))  # judged at the last step
            if success and first is None:
                first = steps
            ever = ever or success
            if video_dir:
                frames.append(penv.render())
            if terminated or truncated or (success and stop_on_success):
                break
        if clock is not None:
            overruns += clock.overruns
        video = None
        if video_dir and frames and frames[0] is not None:
            video = _save_gif(frames, Path(video_dir) / f"{env_id or 'env'}_ep{i:03d}_seed{seed_of[i]}.gif")
        sj = seam_stats(np.stack(acts) if acts else np.zeros((0, 1)), np.array(seams), np.array(held), scale)
        stats = None
        if analysis_alpha is not None:
            from koopmanflow.telemetry.analysis import episode_stats

            ts = np.array(trace_steps, np.int64)
            stats = episode_stats(np.array(trace_inv), np.array(trace_var),
                                  np.stack([acts[k] for k in ts]) if len(ts) else np.zeros((0, 1)), event_steps,
                                  float(analysis_alpha), steps=ts)
        seam_parts.append(sj)
        results.append(EpisodeResult(index=i, seed=seed_of[i], success=success, steps=steps, reward=reward,
                                     holds=ex.stats.holds - holds0, wall_s=time.perf_counter() - t0, video=video,
                                     ever_success=ever, actions_sha1=digest.hexdigest(), first_success_step=first,
                                     seams=sj["seam_n"], seam_jump=sj["seam_sum"] / max(1, sj["seam_n"]),
                                     within_jump=sj["within_sum"] / max(1, sj["within_n"]), max_jump=sj["max_jump"],
                                     within_steps=sj["within_n"], analysis=stats))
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
        seam_ratio=pool_seams(seam_parts), max_jump=max((p["max_jump"] for p in seam_parts), default=0.0),
        mean_time_to_success=(float(np.mean([r.first_success_step for r in results if r.first_success_step is not None]))
                              if any(r.first_success_step is not None for r in results) else None),
        late_steps=s.late_steps, dropped_steps=s.dropped_steps, bid_switches=s.bid_switches,
        sample_failures=s.sample_failures,
        realtime={"control_hz": 1.0 / period, "overruns": overruns, "lead_steps_sum": int(sum(leads)),
                  "lead_steps_n": len(leads), "mean_lead_steps": float(np.mean(leads)) if leads else 0.0,
                  "max_lead_steps": int(max(leads)) if leads else 0} if realtime else None,
        rtt_samples=list(s.rtt_ms), infer_samples=list(s.infer_ms),
        analysis=_pool_analysis(results),
    )


def _pool_analysis(results: list[EpisodeResult]) -> dict | None:
    stats = [r.analysis for r in results if r.analysis is not None]
    if not stats:
        return None
    from koopmanflow.telemetry.analysis import pool_stats

    return pool_stats(stats)


def merge_summaries(parts: list[dict], episodes: list[EpisodeResult], env_id: str) -> RunSummary:
    """One RunSummary from the per-episode runs of kf-eval --workers (``parts``: each episode's summary
    dict, its raw round trips and server times), with ``episodes`` in seed order: the counts summed, the
    percentiles over every round trip, the seam ratio pooled over the episodes' seam and in-chunk steps."""
    sums = {k: sum(p["summary"][k] for p in parts) for k in ("steps", "chunks", "holds", "retries", "failovers",
                                                             "failures", "clipped", "rejected_chunks", "late_steps",
                                                             "dropped_steps", "bid_switches", "sample_failures")}
    rtt = [x for p in parts for x in p["rtt_ms"]]
    inf = [x for p in parts for x in p["infer_ms"]]
    lengths = [e.steps for e in episodes]
    firsts = [e.first_success_step for e in episodes if e.first_success_step is not None]
    seam = [{"seam_sum": e.seam_jump * e.seams, "seam_n": e.seams, "within_sum": e.within_jump * e.within_steps,
             "within_n": e.within_steps} for e in episodes]
    rts = [p["summary"]["realtime"] for p in parts if p["summary"].get("realtime")]
    realtime = None
    if rts:
        n = sum(r["lead_steps_n"] for r in rts)
        realtime = {"control_hz": rts[0]["control_hz"], "overruns": sum(r["overruns"] for r in rts),
                    "lead_steps_sum": sum(r["lead_steps_sum"] for r in rts), "lead_steps_n": n,
                    "mean_lead_steps": sum(r["lead_steps_sum"] for r in rts) / n if n else 0.0,
                    "max_lead_steps": max(r["max_lead_steps"] for r in rts)}
    return RunSummary(
        env=env_id, policy=parts[0]["summary"]["policy"], episodes=len(episodes),
        success_rate=float(np.mean([e.success for e in episodes])),
        ever_success_rate=float(np.mean([e.ever_success for e in episodes])),
        episode_lengths=lengths, mean_length=float(np.mean(lengths)), latency_ms=_pct(rtt), server_infer_ms=_pct(inf),
        wall_s=sum(p["summary"]["wall_s"] for p in parts), per_episode=episodes,
        last_error=next((p["summary"]["last_error"] for p in reversed(parts) if p["summary"]["last_error"]), ""),
        seam_ratio=pool_seams(seam), max_jump=max((e.max_jump for e in episodes), default=0.0),
        mean_time_to_success=float(np.mean(firsts)) if firsts else None, realtime=realtime,
        rtt_samples=rtt, infer_samples=inf, analysis=_pool_analysis(episodes), **sums)

