"""Time to a working policy: one MetaWorld task from nothing (collect, train, evaluate), cold and warm.

    python bench/time_to_policy.py [--task metaworld-drawer-open] [--steps 1500] [--episodes 50]
                                   [--workers 2] [--train-threads 2] [--out results/bench/time_to_policy.json]

Each pass runs the three stages as a user types them, each a subprocess timed from outside:
- ``kf-collect --env TASK --episodes 10 --seed 1000`` (the ladder's demonstrations),
- ``kf-train --experiment ladder-metaworld-koopmanflow --steps STEPS`` (the ladder's recipe) on
  ``--train-threads`` threads,
- ``kf-eval --episodes EPISODES --workers WORKERS`` on the run's last checkpoint.
The first pass is cold: an empty compile cache (a new ``KF_COMPILE_CACHE`` root, and torch's own
default cache pointed at an empty folder too). The second pass repeats the loop with the cache the
first one left (a new run folder and new data: only the compile cache carries over); it also evaluates
once more on one worker, for the speed-up of ``--workers`` and whether the episodes are the same.
Each stage's seconds, the compile's share (kf-train's ``compile.first_step_s`` in losses.json:
seconds to the end of the first step), the success rate and the 1-minute load average before and
after go to ``--out``, with the command and the commit. Figures are for the machine as it was: run
it on an idle one (the load average says whether it was).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
from koopmanflow.policy.checkpoint import code_revision  # noqa: E402


def _stage(name: str, cmd: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    print(f"== {name}: {' '.join(cmd)}", flush=True)
    r = subprocess.run(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{name} failed ({r.returncode}):\n{r.stdout[-4000:]}")
    dt = time.perf_counter() - t0
    print(f"   {name}: {dt:.1f} s", flush=True)
    return dt


def one_pass(label: str, a, work: Path, cache: Path) -> dict:
    env = {**os.environ, "MUJOCO_GL": "egl", "RERUN_ANALYTICS": "false", "KF_COMPILE_CACHE": str(cache),
           "TORCHINDUCTOR_CACHE_DIR": str(cache / "torch-default"), "OMP_NUM_THREADS": str(a.train_threads)}
    data, run, ev = work / f"{label}.zarr", work / f"{label}-run", work / f"{label}-eval.json"
    out = {"pass": label, "load_avg_before": os.getloadavg()[0]}
    out["collect_s"] = _stage("collect", [str(BIN / "kf-collect"), "--env", a.task, "--episodes", str(a.demos),
                                          "--out", str(data), "--seed", "1000", "--no-progress"], env)
    train = [str(BIN / "kf-train"), "--data", str(data), "--experiment", a.experiment, "--steps", str(a.steps), "--set",
             f"train.num_threads={a.train_threads}", "--out", str(run), "--no-progress"]
    out["train_s"] = _stage("train", train, env)
    losses = json.loads((run / "losses.json").read_text())
    out["compile"] = losses.get("compile")
    out["first_step_s"] = (losses.get("compile") or {}).get("first_step_s")
    out["val_mse_nfe1"] = losses["val"][-1]["val_mse_nfe1"] if losses.get("val") else None
    out["eval_s"] = _stage("eval", [str(BIN / "kf-eval"), "--ckpt", str(run), "--env", a.task, "--episodes",
                                    str(a.episodes), "--workers", str(a.workers), "--json", str(ev), "--no-progress"],
                           {**env, "OMP_NUM_THREADS": "1"})
    r = json.loads(ev.read_text())
    out["success_rate"], out["successes"] = r["success_rate"], r["successes"]
    out["total_s"] = out["collect_s"] + out["train_s"] + out["eval_s"]
    if label == "warm" and a.workers > 1:  # the same evaluation on one worker: the speed-up and the same episodes
        one = work / f"{label}-eval-1.json"
        out["eval_1worker_s"] = _stage("eval, 1 worker", [str(BIN / "kf-eval"), "--ckpt", str(run), "--env", a.task,
                                                          "--episodes", str(a.episodes), "--workers", "1", "--json",
                                                          str(one), "--no-progress"], {**env, "OMP_NUM_THREADS": "1"})
        r1 = json.loads(one.read_text())
        out["eval_speedup"] = round(out["eval_1worker_s"] / out["eval_s"], 3)
        out["eval_same_episodes"] = ([e["actions_sha1"] for e in r["per_episode"]]
                                     == [e["actions_sha1"] for e in r1["per_episode"]])
    out["load_avg_after"] = os.getloadavg()[0]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="metaworld-drawer-open")
    ap.add_argument("--experiment", default="ladder-metaworld-koopmanflow", help="kf-train --experiment")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--train-threads", type=int, default=2)
    ap.add_argument("--out", default="results/bench/time_to_policy.json")
    a = ap.parse_args(argv)
    res = {"command": " ".join(["python", "bench/time_to_policy.py", *(argv if argv is not None else sys.argv[1:])]),
           "commit": code_revision(), "date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(),
           "task": a.task, "experiment": a.experiment, "steps": a.steps, "demos": a.demos, "episodes": a.episodes,
           "workers": a.workers, "train_threads": a.train_threads, "passes": []}
    with tempfile.TemporaryDirectory(prefix="kf-ttp-") as tmp:
        work, cache = Path(tmp), Path(tmp) / "compile-cache"
        for label in ("cold", "warm"):
            res["passes"].append(one_pass(label, a, work, cache))
    cold, warm = res["passes"]
    res["warm_total_s"], res["cold_total_s"] = warm["total_s"], cold["total_s"]
    res["target"] = {"warm_total_s_max": 300, "success_rate_min": 0.8, "warm_first_step_s_max": 20, "eval_speedup_min": 1.7}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(res, indent=1) + "\n")
    os.replace(tmp, out)
    print(json.dumps({k: res[k] for k in ("cold_total_s", "warm_total_s")}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
