"""Success against inference delay, per chunk-join strategy: the figures behind docs/deploy.md's advice.

    python bench/latency_sweep.py --ckpt dexart-bucket=checkpoints/dexart-bucket-small \\
        [--rtc-ckpt dexart-bucket=runs/bucket-rtc] [--delays 0 1 2 3] \\
        [--strategies replace weighted_average temporal_ensemble rtc] [--episodes 50] [--workers 2] \\
        [--wallclock-ms 0 50 100 --control-hz 20] [--out results/bench/latency_sweep.json]

Cells, each kf-eval's own run (koopmanflow/evaluate.py) on 50 episodes from seed 100000:
- deterministic delays (``--delay-steps d``, the Kinetix protocol: the chunk asked at step t is usable
  at t + d while the old one runs): every task x d x strategy;
- wall clock (``--realtime`` at ``--control-hz``) against a kf-serve with ``--inject-delay-ms MS``
  (a test aid that slows every inference by MS): every task x MS x strategy, ``--workers`` clients
  at once against the one server, each on its own clock (recorded in the cell).
A cell is keyed ``task|T<horizon>|mode|delay|strategy``, the horizon read from the checkpoint, so
one task may be swept at T = 4 and T = 16 in one file.
``rtc`` runs the task's ``--rtc-ckpt`` (a policy trained with ``model.rtc_max_delay``), the others
its ``--ckpt``; a task without an RTC checkpoint gets no rtc cells. Each cell records success, mean
time to success, holds, the seam ratio (mean |delta a| at seams over inside chunks) and the largest
jump. The results file is rewritten after every cell, and a cell already in it is not run again, so
an interrupted sweep resumes. ``--png`` plots success against delay, one line per strategy and task;
the tables (success %, the seam ratio in brackets) are printed at the end.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
from koopmanflow.client.executor import BLENDS  # noqa: E402
from koopmanflow.procs import stop  # noqa: E402
from koopmanflow.protocol.transport import free_port  # noqa: E402


def _pairs(items: list[str], flag: str) -> dict[str, str]:
    out = {}
    for it in items or []:
        task, sep, path = it.partition("=")
        if not sep:
            raise SystemExit(f"{flag} takes TASK=CHECKPOINT, got {it!r}")
        out[task] = path
    return out


def _cell_record(r: dict) -> dict:
    ex = r["execution"]
    return {"success_rate": r["success_rate"], "successes": r["successes"], "episodes": r["episodes"],
            "mean_time_to_success": ex["mean_time_to_success"], "holds": r["holds"], "seam_ratio": ex["seam_ratio"],
            "max_jump": ex["max_jump"], "late_steps": ex["late_steps"], "dropped_steps": ex["dropped_steps"],
            "realtime": ex.get("realtime"), "latency_ms": r["latency_ms"], "wall_s": r["wall_s"],
            "checkpoint": r["checkpoint"].get("name"), "code_revision": r["checkpoint"].get("code_revision")}


def _serve(ckpt: str, delay_ms: float):
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [str(Path(sys.executable).parent / "kf-serve"), "--ckpt", ckpt, "--listen", ep, "--threads", "1"]
    if delay_ms > 0:
        cmd += ["--inject-delay-ms", f"{delay_ms:g}:{delay_ms / 10:g}"]
    env = {**os.environ, "RERUN_ANALYTICS": "false", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    for line in proc.stdout:
        if line.startswith("kf-serve: serving"):
            break
    else:
        raise SystemExit(f"kf-serve exited ({proc.wait()}) before serving")
    import threading

    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    return proc, ep


def _horizon(ckpt: str) -> int:
    from koopmanflow.policy.checkpoint import read_config

    return int(read_config(ckpt)["horizon"])


def _migrate(res: dict) -> None:
    """Cells from before the horizon was in the key (task|mode|delay|strategy): read it from their
    checkpoint and re-key them."""
    for key in [k for k in res["cells"] if k.count("|") == 3]:
        c = res["cells"].pop(key)
        c.setdefault("horizon", _horizon(c["ckpt"]))
        task, rest = key.split("|", 1)
        res["cells"][f"{task}|T{c['horizon']}|{rest}"] = c
    for stale in ("ckpts", "rtc_ckpts", "command"):  # the last command's alone; each cell has its ckpt and command
        res.pop(stale, None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", action="append", required=True, metavar="TASK=CKPT")
    ap.add_argument("--rtc-ckpt", action="append", default=[], metavar="TASK=CKPT")
    ap.add_argument("--delays", type=int, nargs="*", default=[0, 1, 2, 3])  # none: wall-clock cells only
    ap.add_argument("--strategies", nargs="+", default=["replace", "weighted_average", "temporal_ensemble", "rtc"])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--wallclock-ms", type=float, nargs="*", default=[])
    ap.add_argument("--control-hz", type=float, default=20.0)
    ap.add_argument("--n-action-steps", type=int, default=None,
                    help="execute N of each chunk (default: the checkpoint's); its cells are keyed '|nN'")
    ap.add_argument("--out", default="results/bench/latency_sweep.json")
    ap.add_argument("--png", default=None)
    a = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("RERUN_ANALYTICS", "false")
    from koopmanflow.evaluate import evaluate, write_json

    ckpts, rtc = _pairs(a.ckpt, "--ckpt"), _pairs(a.rtc_ckpt, "--rtc-ckpt")
    out = Path(a.out)
    res = json.loads(out.read_text()) if out.exists() else {"cells": {}}
    _migrate(res)
    command = " ".join(["python", "bench/latency_sweep.py", *(argv if argv is not None else sys.argv[1:])])

    def save(key: str) -> None:
        """Add this cell to the file as it is now (another sweep may be writing it too), under a lock."""
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(out.with_name(f".{out.name}.lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            cur = json.loads(out.read_text()) if out.exists() else {"cells": {}}
            _migrate(cur)
            cur["cells"][key] = res["cells"][key]
            if command not in cur.get("commands", []):
                cur["commands"] = [*cur.get("commands", []), command]
            cur["episodes"] = a.episodes
            write_json(out, cur)
            res.update(cur)

    def plan():
        for task, ck in ckpts.items():
            for s in a.strategies:
                if s == "rtc" and task not in rtc:
                    continue
                path = rtc[task] if s == "rtc" else ck
                T = _horizon(path)
                n = {} if a.n_action_steps is None else {"n_action_steps": a.n_action_steps}
                tail = "" if a.n_action_steps is None else f"|n{a.n_action_steps}"
                for d in a.delays:
                    yield f"{task}|T{T}|steps|{d}|{s}{tail}", task, path, s, {"horizon": T, "delay_steps": d, **n}
                for ms in a.wallclock_ms:
                    yield (f"{task}|T{T}|wallclock|{ms:g}|{s}{tail}", task, path, s,
                           {"horizon": T, "wallclock_ms": ms, "workers": a.workers, **n})

    for key, task, path, strategy, how in plan():
        if out.exists() and key in json.loads(out.read_text())["cells"] | res["cells"]:
            continue  # done, here or by another sweep
        t0 = time.time()
        inst = "seen" if task.startswith("dexart-") else None
        if "delay_steps" in how:
            r = evaluate(path, task, episodes=a.episodes, instances=inst, delay_steps=how["delay_steps"],
                         blend=strategy, workers=a.workers, progress=False, n_action_steps=a.n_action_steps)
        else:
            proc, ep = _serve(path, how["wallclock_ms"])
            try:
                r = evaluate(None, task, episodes=a.episodes, instances=inst, blend=strategy, realtime=True,
                             control_hz=a.control_hz, workers=a.workers, connect=[ep], progress=False,
                             n_action_steps=a.n_action_steps)
            finally:
                stop(proc, sig=signal.SIGINT)
        res["cells"][key] = {"task": task, "ckpt": path, "strategy": strategy, **how, **_cell_record(r),
                             "command": command}
        save(key)
        print(f"{key}: {r['successes']}/{r['episodes']} ({time.time() - t0:.0f} s)", flush=True)
    if a.png:
        plot(res, Path(a.png))
    print(markdown(res))
    return 0


def _label(cell: dict) -> str:
    """A table row's name: the strategy, and the executed steps where the sweep set them."""
    n = cell.get("n_action_steps")
    return cell["strategy"] if n is None else f"{cell['strategy']}, {n} executed"


def markdown(res: dict) -> str:
    """One table per task and timing mode: a row per strategy, a column per delay (steps, or injected
    ms), each cell success % with the seam ratio in brackets."""
    out = []
    for task, T in sorted({(c["task"], c["horizon"]) for c in res["cells"].values()}):
        for mode, key, unit in (("steps", "delay_steps", "d = {:g}"), ("wallclock", "wallclock_ms", "{:g} ms")):
            cells = [c for c in res["cells"].values() if (c["task"], c["horizon"]) == (task, T) and key in c]
            if not cells:
                continue
            cols = sorted({c[key] for c in cells})
            out += [f"{task}, T = {T}, {'--delay-steps' if mode == 'steps' else '--realtime, --inject-delay-ms'}:", "",
                    "| strategy | " + " | ".join(unit.format(v) for v in cols) + " |", "| --- |" + " --- |" * len(cols)]
            for st in sorted({_label(c) for c in cells}):
                by = {c[key]: c for c in cells if _label(c) == st}
                out.append(f"| {st} | " + " | ".join(
                    f"{100 * by[v]['success_rate']:g} ({by[v]['seam_ratio']:.2f})" if v in by else "" for v in cols) + " |")
            out.append("")
    return "\n".join(out)


def plot(res: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({(c["task"], c["horizon"]) for c in res["cells"].values() if "delay_steps" in c})
    names, horizons = sorted({t for t, _ in tasks}), sorted({T for _, T in tasks})  # a row per horizon
    fig, axes = plt.subplots(len(horizons), len(names), figsize=(4.2 * len(names), 3.4 * len(horizons)), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    for task, T in tasks:
        ax = axes[horizons.index(T)][names.index(task)]
        ax.set_visible(True)
        cells = [c for c in res["cells"].values() if (c["task"], c["horizon"]) == (task, T) and "delay_steps" in c]
        for s in sorted({_label(c) for c in cells}):
            pts = sorted((c["delay_steps"], 100 * c["success_rate"]) for c in cells if _label(c) == s)
            base = s.split(",")[0]  # one colour per join in every panel; dashed where fewer steps ran
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=s, ls="--" if "," in s else "-",
                    color=f"C{BLENDS.index(base) if base in BLENDS else 9}")
        ax.set_title(f"{task}, T = {T}", fontsize=9)
        ax.set_xlabel("delay d (steps)")
        ax.set_ylabel("success % (50 episodes)")
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
