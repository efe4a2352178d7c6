"""Measure each dexart expert's success rate over seeded episodes and the env's steps/s.

Writes results/experiments/dexart_experts.json (one entry per task and instance split, merged into what the
file already holds). Usage:
    MUJOCO_GL=egl python experiments/dexart_experts.py [--episodes 30] [--tasks bucket laptop ...]
                                                 [--instances seen|unseen] [--seed 0]
Episode k resets with seed ``seed + k`` and one expert (seeded ``seed``) runs them all, as
kf-collect does. ``env_steps_per_s`` is the env's own rate with the default observation (one depth
camera, 512 points, no image), the expert's time excluded; ``loop_steps_per_s`` includes it. The
machine is shared, so the 1-minute load average before and after is recorded with each entry.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from tqdm import tqdm  # noqa: E402

from koopmanflow.envs.dexart_env import HORIZON, SUCCESS_CRITERIA, DexArtEnv  # noqa: E402
from koopmanflow.envs.dexart_experts import make_dexart_expert  # noqa: E402
from koopmanflow.envs.dexart_objects import TASKS  # noqa: E402


def measure(task: str, episodes: int, seed: int = 0, instances: str = "seen") -> dict:
    """Roll the expert of ``task`` for ``episodes`` seeded episodes; success rate and speed."""
    load_before = os.getloadavg()[0]
    env = DexArtEnv(task, instances=instances)
    expert = make_dexart_expert(env, seed)
    wins, steps, env_time, loop_time = 0, 0, 0.0, 0.0
    failed, per_instance = [], {}
    try:
        for ep in tqdm(range(episodes), desc=f"{task} ({instances})"):
            obs, _ = env.reset(seed=seed + ep)
            expert.reset()
            t_loop = time.perf_counter()
            for _ in range(env.horizon):
                a = expert.act(obs)
                t0 = time.perf_counter()
                obs, _, _, trunc, info = env.step(a)
                env_time += time.perf_counter() - t0
                steps += 1
            loop_time += time.perf_counter() - t_loop
            ok = bool(info["success"])
            wins += ok
            k = str(info["instance"])
            n_ok, n = per_instance.get(k, (0, 0))
            per_instance[k] = (n_ok + ok, n + 1)
            if not ok:
                failed.append({"seed": seed + ep, "instance": info["instance"], "progress": round(info["progress"], 3)})
    finally:
        env.close()
    return {
        "task": task, "instances": instances, "episodes": episodes, "seed": seed,
        "success_rate": wins / episodes, "criterion": SUCCESS_CRITERIA[task], "horizon": HORIZON[task],
        "per_instance": {k: f"{a}/{b}" for k, (a, b) in sorted(per_instance.items())}, "failed": failed,
        "env_steps_per_s": steps / env_time, "loop_steps_per_s": steps / loop_time,
        "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--instances", choices=["seen", "unseen"], default="seen")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/experiments/dexart_experts.json"))
    args = ap.parse_args()
    rows = [measure(t, args.episodes, args.seed, args.instances) for t in args.tasks]
    for r in rows:
        print(f"{r['task']:8s} {r['instances']:6s} success {r['success_rate']:.2f} over {r['episodes']}  "
              f"env {r['env_steps_per_s']:.0f} steps/s (with expert {r['loop_steps_per_s']:.0f})  load {r['load_avg_1min']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    old = json.loads(args.out.read_text()) if args.out.exists() else {}
    old = {k: v for k, v in old.items() if "/" in k}  # entries are keyed "task/instances"
    old.update({f"{r['task']}/{r['instances']}": r for r in rows})
    args.out.write_text(json.dumps(old, indent=2) + "\n")


if __name__ == "__main__":
    main()
