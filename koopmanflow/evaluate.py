"""`kf-eval`: closed-loop success of a checkpoint on an env, in process or through kf-serve.

    kf-eval [--ckpt DIR] --env dexart-laptop [--episodes 50] [--nfe K] [--instances seen|unseen]
            [--seed S] [--json PATH] [--video DIR] [--serve]

The episodes run through the same code as kf-client: the runner (client/runner.py) and the
receding-horizon executor (client/executor.py: ask for a chunk, execute its first n_action_steps,
ask again). In process (the default) the executor talks to the checkpoint directly
(client/inprocess.py, the server's own LocalPolicy); with ``--serve`` kf-serve is started on a free
127.0.0.1 port and the same episodes go through Zenoh. Each episode's noise X_0 is seeded by its
env seed, so the same seeds give the same episodes both ways (tests/client/test_eval.py).

Success is the env's own criterion at the episode's last step; "at some step" (the criterion held at
any step) is reported beside it. Episode seeds are ``seed, seed + 1, ...``; the default first seed,
100000, is far from kf-collect's (0 and 1000 onwards, one per attempt), so no evaluation episode
repeats a demonstration's start. Without ``--ckpt`` the bundled checkpoint is evaluated.

The JSON holds the command line, the checkpoint (its path, name and training summary), the env,
instances, NFE, the success rates and one record per episode (seed, success, success at some step,
length, return, a digest of the executed actions).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from koopmanflow.telemetry.analysis import DEFAULT_ALPHA
from koopmanflow.cliargs import add_arguments, arg, build
from koopmanflow.client.executor import ExecutionArgs
from koopmanflow.protocol.transport import free_port

BUNDLED_CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "dexart-bucket-small"
"""The checkpoint kf-eval and `make demo` use when none is named (in the source tree)."""
DEFAULT_SEED = 100_000


def _check_instances(env_id: str, instances: str | None) -> None:
    from koopmanflow.envs.registry import check_env_id, family

    check_env_id(env_id)
    if instances is not None and family(env_id) != "dexart":
        raise ValueError(f"--instances applies to dexart-* tasks only (they have seen / unseen object sets); "
                         f"{env_id} has none")


def _training_summary(ckpt: Path) -> dict[str, Any]:
    try:
        cfg = json.loads((ckpt / "config.json").read_text())
    except (OSError, ValueError):
        return {}
    from koopmanflow.policy.checkpoint import masks_of

    model = cfg.get("model") or {}
    return {"name": cfg.get("name"), "training": cfg.get("training", {}), "method": model.get("method"),
            "horizon": cfg.get("horizon"), "n_action_steps": cfg.get("n_action_steps"),
            "readout": _readout(model), "frequency_masks": masks_of(cfg),
            "code_revision": cfg.get("code_revision")}


def _readout(model: dict[str, Any]) -> dict[str, Any] | None:
    """The HKFFN's variant-branch settings a cell is told apart by (None without an HKFFN)."""
    if model.get("method", "koopmanflow") != "koopmanflow":
        return None
    return {"dmd_step": model.get("dmd_step", "onestep"), "dmd_rank": model.get("dmd_rank", 0),
            "dmd_max_radius": model.get("dmd_max_radius", 1.0), "min_variant_bins": model.get("min_variant_bins", 0),
            "alpha": model.get("alpha"), "tau_w": model.get("tau_w", 0)}


def _start_server(ckpt: Path, nfe: int | None, threads: int, timeout: float = 120.0):
    """kf-serve on a free loopback port; returns (process, endpoint) once it prints that it serves."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [str(Path(sys.executable).parent / "kf-serve"), "--ckpt", str(ckpt), "--listen", ep,
           "--threads", str(threads)]
    if nfe:
        cmd += ["--nfe", str(nfe)]
    env = dict(os.environ, RERUN_ANALYTICS="false", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    t0, lines = time.monotonic(), []
    while True:
        line = proc.stdout.readline()
        if line:
            lines.append(line)
            if line.startswith("kf-serve: serving"):
                break
        elif proc.poll() is not None:
            raise RuntimeError(f"kf-serve exited ({proc.returncode}) before serving:\n{''.join(lines)}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise RuntimeError(f"kf-serve did not start serving in {timeout:.0f} s:\n{''.join(lines)}")
    # keep reading its output so it never blocks on a full pipe
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    return proc, ep


def _open_source(where: dict):
    """The chunk source of one evaluating process: the checkpoint in process, or a PolicyClient of a
    kf-serve / kf-router endpoint (``where``: {"ckpt", "nfe", "threads"} or {"connect", "key", "mode"})."""
    if "connect" in where:
        from koopmanflow.protocol import TransportSettings

        from koopmanflow.client.policy_client import PolicyClient

        return PolicyClient.connect(where.get("key"), settings=TransportSettings(
            mode=where.get("mode", "peer"), connect=list(where["connect"]), listen=[]), timeout=5.0,
            connect_timeout=60.0)
    from koopmanflow.server.local_policy import LocalPolicy

    from koopmanflow.client.inprocess import InProcessSource

    policy = LocalPolicy.load(where["ckpt"], nfe=where["nfe"], threads=where["threads"])
    policy.warmup()
    return InProcessSource(policy)


def _run_parallel(argv: list[str], seeds: list[int], workers: int, run_here=None):
    """The episodes in ``workers`` parts, each with its own env and source: every workers-th seed. Part 0
    runs here (``run_here(seeds, part_path)``, while the others start: a process's start-up is not
    paid twice on the critical path), the others in kf-eval processes (``argv``: the run's flags; each
    adds ``--part``). The part files are merged in seed order, so the summary is the sequential run's
    (the same seeds, the same per-episode digests). Parts are JSON files: nothing crosses between the
    processes but the command line and JSON."""
    import tempfile
    from types import SimpleNamespace

    from koopmanflow.client.runner import EpisodeResult, merge_summaries

    exe = str(Path(sys.executable).parent / "kf-eval")
    with tempfile.TemporaryDirectory(prefix="kf-eval-") as tmp:
        procs, paths = [], []
        for w in range(1 if run_here is not None else 0, workers):
            mine = seeds[w::workers]
            if not mine:
                continue
            path = Path(tmp) / f"part-{w}.json"
            cmd = [exe, *argv, "--workers", "1", "--seed-list", ",".join(map(str, mine)), "--part", str(path),
                   "--no-progress"]
            env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
            procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env))
            paths.append(path)
        if run_here is not None:
            path = Path(tmp) / "part-0.json"
            try:
                run_here(seeds[0::workers], path)
            except BaseException:
                for p in procs:  # never leave the other parts running behind a failed one
                    p.kill()
                    p.wait()
                raise
            paths.insert(0, path)
        errors = []
        for p in procs:
            _, err = p.communicate()
            if p.returncode != 0:
                errors.append(err.strip().splitlines()[-1] if err.strip() else f"exit {p.returncode}")
        if errors:
            raise RuntimeError(f"a --workers process failed: {errors[0]}")
        parts = [json.loads(path.read_text()) for path in paths]
    by_seed = sorted((e for part in parts for e in part["episodes"]), key=lambda e: seeds.index(e["seed"]))
    eps = [EpisodeResult(**{**e, "index": i}) for i, e in enumerate(by_seed)]
    summary = merge_summaries(parts, eps, parts[0]["env"])
    return summary, SimpleNamespace(**parts[0]["metadata"])


def _write_part(path: str, summary, md) -> None:
    """What a --workers process hands back (JSON): its episodes, its summary, the raw round trips."""
    from dataclasses import asdict

    write_json(path, {"env": summary.env, "episodes": [asdict(e) for e in summary.per_episode],
                      "summary": {k: v for k, v in summary.to_dict().items() if k != "per_episode"},
                      "rtt_ms": list(summary.rtt_samples), "infer_ms": list(summary.infer_samples),
                      "metadata": {"name": md.name, "default_nfe": md.default_nfe,
                                   "n_action_steps": md.n_action_steps}})


def evaluate(ckpt: str | Path | None, env_id: str, *, episodes: int = 50, nfe: int | None = None,
             instances: str | None = None, seed: int = DEFAULT_SEED, video: str | None = None, serve: bool = False,
             threads: int = 1, max_steps: int | None = None, progress: bool = True, delay_steps: int = 0,
             blend: str = "replace", realtime: bool = False, control_hz: float | None = None, workers: int = 1,
             connect: list[str] | None = None, key: str | None = None, mode: str = "peer",
             seed_list: list[int] | None = None, part: str | None = None,
             n_action_steps: int | None = None) -> dict[str, Any]:
    """Run the episodes and return the result record (what ``--json`` writes).

    workers > 1: the episodes run in that many processes, each with its own env and its own copy of the
    policy (in process), or each a client of one kf-serve (``serve``) or of ``connect`` (a kf-serve or a
    kf-router that many hosts share). Each episode is seeded by its env seed, so in process the result
    is the sequential one, episode for episode. ``connect``: evaluate what is served there (no ckpt)."""
    from koopmanflow.client.runner import make_env, run_episodes

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if nfe is not None and nfe < 1:
        raise ValueError(f"--nfe must be >= 1, got {nfe}")
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if workers > 1 and video:
        raise ValueError("--video writes one GIF per episode from one process: use --workers 1 with it")
    if connect and serve:
        raise ValueError("--connect evaluates a policy served elsewhere; --serve starts one here: pick one")
    _check_instances(env_id, instances)
    ckpt = Path(ckpt) if ckpt else BUNDLED_CKPT
    if not (ckpt / "config.json").exists() and (ckpt / "ckpt" / "config.json").exists():
        ckpt = ckpt / "ckpt"  # a kf-train run directory
    if not connect and not (ckpt / "config.json").exists():
        raise ValueError(f"no checkpoint at {ckpt} (expected a folder with config.json and model.safetensors, "
                         "as kf-train writes)")
    server = None
    remote = serve or bool(connect)
    alpha = None
    if not connect:
        try:
            alpha = (json.loads((ckpt / "config.json").read_text()).get("model") or {}).get("alpha")
        except (OSError, ValueError):
            alpha = None
    run_kw = dict(nfe=nfe, env_id=env_id, max_steps=max_steps, timeout=5.0 if remote else 60.0,
                  delay_steps=delay_steps, blend=blend, realtime=realtime, control_hz=control_hz,
                  n_action_steps=n_action_steps,
                  analysis_alpha=float(alpha) if alpha is not None else DEFAULT_ALPHA)
    t0 = time.perf_counter()
    try:
        if serve:
            server, ep = _start_server(ckpt, nfe, threads)
            where = {"connect": [ep], "key": None, "mode": "peer"}
        elif connect:
            where = {"connect": list(connect), "key": key, "mode": mode}
        else:
            where = {"ckpt": str(ckpt), "nfe": nfe, "threads": threads}
        seeds = list(seed_list) if seed_list else list(range(seed, seed + episodes))

        def run_in_process(mine: list[int], video_dir, show: bool):
            """These seeds' episodes in this process, on an env and a source of its own: (summary, metadata)."""
            env = make_env(env_id, instances, render=bool(video_dir))
            try:
                source = _open_source(where)
                try:
                    return run_episodes(env, source, seeds=mine, video_dir=video_dir, progress=show, **run_kw), source.metadata
                finally:
                    if remote:
                        source.close()
            finally:
                env.close()

        if workers > 1:
            argv = ["--env", env_id, "--threads", str(threads), "--delay-steps", str(delay_steps), "--blend", blend]
            argv += ["--connect", *where["connect"], "--mode", where["mode"]] if "connect" in where else ["--ckpt", str(ckpt)]
            if where.get("key"):
                argv += ["--key", where["key"]]
            for flag, val in (("--nfe", nfe), ("--instances", instances), ("--max-steps", max_steps),
                              ("--control-hz", control_hz), ("--n-action-steps", n_action_steps)):
                if val is not None:
                    argv += [flag, str(val)]
            if realtime:
                argv.append("--realtime")

            def run_here(mine: list[int], path: Path) -> None:  # part 0, in this process
                _write_part(str(path), *run_in_process(mine, None, False))

            summary, md = _run_parallel(argv, seeds, workers, run_here)
        else:
            summary, md = run_in_process(seeds, video, progress)
            if part:
                _write_part(part, summary, md)
                return {}
    finally:
        if server is not None:
            server.send_signal(signal.SIGINT)
            try:
                server.wait(30)
            except subprocess.TimeoutExpired:
                server.kill()
    per = [{"seed": r.seed, "success": r.success, "ever_success": r.ever_success, "length": r.steps,
            "return": r.reward, "actions_sha1": r.actions_sha1, "first_success_step": r.first_success_step,
            "holds": r.holds, "seams": r.seams, "seam_jump": r.seam_jump, "within_jump": r.within_jump,
            "max_jump": r.max_jump, "analysis": r.analysis} for r in summary.per_episode]
    n_ok = sum(p["success"] for p in per)
    return {
        "command": shlex.join(["kf-eval", *sys.argv[1:]]) if Path(sys.argv[0]).name == "kf-eval" else None,
        "ckpt": None if connect else str(ckpt), "checkpoint": {} if connect else _training_summary(ckpt),
        "policy": md.name, "env": env_id,
        "instances": instances or ("seen" if env_id.startswith("dexart-") else None),
        "nfe": int(nfe or md.default_nfe), "seed": seed, "episodes": episodes,
        "mode": "served" if serve else "remote" if connect else "in-process", "workers": workers,
        "success_rate": n_ok / len(per),
        "successes": n_ok, "ever_success_rate": summary.ever_success_rate,
        "mean_length": summary.mean_length, "max_steps": max_steps,
        "latency_ms": summary.latency_ms, "holds": summary.holds, "clipped": summary.clipped,
        "failures": summary.failures, "wall_s": round(time.perf_counter() - t0, 2),
        "execution": {"timing": "realtime" if realtime else "delay-steps" if delay_steps else "frozen",
                      "delay_steps": delay_steps, "realtime": summary.realtime,
                      "blend": blend, "n_action_steps": int(n_action_steps or md.n_action_steps), "seam_ratio": summary.seam_ratio,
                      "max_jump": summary.max_jump, "mean_time_to_success": summary.mean_time_to_success,
                      "late_steps": summary.late_steps, "dropped_steps": summary.dropped_steps,
                      "bid_switches": summary.bid_switches, "sample_failures": summary.sample_failures},
        "analysis": {**(summary.analysis or {}), "alpha": run_kw["analysis_alpha"], "window": 2,
                     "definitions": "koopmanflow/telemetry/analysis.py (the numbers kf-analyze reads from recordings)"},
        "per_episode": per,
    }


def summary_line(r: dict[str, Any]) -> str:
    inst = f" ({r['instances']})" if r.get("instances") else ""
    return (f"kf-eval: {r['env']}{inst} with {r['policy']} at NFE {r['nfe']}, {r['mode']}: success "
            f"{r['successes']}/{r['episodes']} = {r['success_rate']:.0%} (at some step {r['ever_success_rate']:.0%}), "
            f"length mean {r['mean_length']:.1f}, seeds {r['seed']}..{r['seed'] + r['episodes'] - 1}, "
            f"{r['wall_s']:.0f} s")


def write_json(path: str | Path, obj: Any) -> None:
    """Written to a temporary file and renamed: a file at ``path`` is always whole."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, p)


@dataclass
class EvalArgs:
    """Everything kf-eval takes (``kf-eval --help``): each ``arg`` field is its flag, declared once
    (koopmanflow/cliargs.py); how chunks are executed is the ExecutionArgs section kf-client shares."""

    env: str = arg(help="env id, e.g. dexart-bucket, dexart-laptop, metaworld-drawer-open")
    ckpt: str | None = arg(None, metavar="DIR",
                           help=f"checkpoint or kf-train run directory (default: the bundled {BUNDLED_CKPT.name})")
    episodes: int = arg(50, help="episodes to run")
    nfe: int | None = arg(None, help="function evaluations per chunk (default: the checkpoint's)")
    instances: str | None = arg(None, choices=("seen", "unseen"), help="dexart object instances (default: seen)")
    seed: int = arg(DEFAULT_SEED, help=f"seed of the first episode, then seed+1, ... (default {DEFAULT_SEED}, far "
                                       "from kf-collect's)")
    json: str | None = arg(None, metavar="PATH", help="write the result record here")
    video: str | None = arg(None, metavar="DIR", help="one GIF per episode")
    serve: bool = arg(False, help="start kf-serve on a free 127.0.0.1 port and run the episodes through Zenoh")
    threads: int = arg(1, help="torch CPU threads of the policy (default 1)")
    max_steps: int | None = arg(None, help="cut every episode after this many steps (quick checks; success is then "
                                           "judged there)")
    execution: ExecutionArgs = field(default_factory=ExecutionArgs)
    workers: int = arg(1, metavar="N", help="run the episodes in N processes, each with its own env and policy copy "
                                            "(or a client of --serve's kf-serve, or of --connect); the same episodes "
                                            "as one process (default 1)")
    connect: list[str] | None = arg(None, metavar="ENDPOINT",
                                    help="evaluate the policy served at this Zenoh endpoint (a kf-serve, or a "
                                         "kf-router that replicas on other hosts share) instead of a checkpoint here")
    key: str | None = arg(None, help="with --connect: '<prefix>/<policy>' (default: the one policy served)")
    mode: str = arg("peer", choices=("peer", "client"), help="with --connect: the Zenoh mode (client for a kf-router)")
    no_progress: bool = arg(False, help="no progress bar")


def build_parser(cls=None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kf-eval", description="Closed-loop success of a checkpoint on an env "
                                 "(the client's runner and executor, the policy in process or served).")
    add_arguments(ap, cls or EvalArgs)
    ap.add_argument("--seed-list", default=None, help=argparse.SUPPRESS)  # a --workers process: its seeds
    ap.add_argument("--part", default=None, help=argparse.SUPPRESS)  # a --workers process: where its results go
    return ap


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    a = build(EvalArgs, ns)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("RERUN_ANALYTICS", "false")
    try:
        r = evaluate(a.ckpt, a.env, episodes=a.episodes, nfe=a.nfe, instances=a.instances, seed=a.seed,
                     video=a.video, serve=a.serve, threads=a.threads, max_steps=a.max_steps,
                     progress=not a.no_progress, workers=a.workers, connect=a.connect, key=a.key, mode=a.mode,
                     part=ns.part, seed_list=[int(x) for x in ns.seed_list.split(",")] if ns.seed_list else None,
                     **dataclasses.asdict(a.execution))
        if ns.part:
            return 0
    except (ValueError, RuntimeError, KeyError) as e:
        print(f"kf-eval: error: {e}", file=sys.stderr)
        return 2
    if a.json:
        write_json(a.json, r)
    print(summary_line(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
