"""Measure the ``adroit-door`` scripted expert's success rate over seeded episodes.

Writes results/experiments/adroit_door_expert.json. Usage:
    MUJOCO_GL=egl python experiments/adroit_door_expert.py [--episodes 50] [--seed 0]

Episode k resets with seed ``seed + k`` and one expert (seeded ``seed``) runs them all, as
kf-collect does, in the registered env (default observation, 200-step horizon, the episode ends
at the first success). Success is gymnasium-robotics' AdroitHandDoor-v1 criterion, the door
hinge opened past 1.35 rad. Recorded: success rate, the mean final and mean largest door angle,
the steps a successful episode took, the failed seeds with their final phase, and steps/s (the
machine is shared, so the 1-minute load average before and after is recorded too).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from koopmanflow.envs import make_env  # noqa: E402
from koopmanflow.envs.experts import make_expert  # noqa: E402

ENV_ID = "adroit-door"
CRITERION = "door hinge opened past 1.35 rad (gymnasium-robotics AdroitHandDoor-v1)"


def measure(episodes: int, seed: int = 0) -> dict:
    """Roll the door expert for ``episodes`` seeded episodes; success rate, door angles, speed."""
    load_before = os.getloadavg()[0]
    env = make_env(ENV_ID)
    expert = make_expert(ENV_ID, env, seed)
    wins, steps, t_total = 0, 0, 0.0
    final, peak, success_steps, failed = [], [], [], []
    try:
        for ep in tqdm(range(episodes), desc=ENV_ID):
            obs, _ = env.reset(seed=seed + ep)
            expert.reset()
            t0 = time.perf_counter()
            done, n, best = False, 0, 0.0
            while not done:
                obs, _, term, trunc, info = env.step(expert.act(obs))
                n += 1
                best = max(best, expert.hinge())
                done = term or trunc
            t_total += time.perf_counter() - t0
            steps += n
            final.append(expert.hinge())
            peak.append(best)
            if info["success"]:
                wins += 1
                success_steps.append(n)
            else:
                failed.append({"seed": seed + ep, "phase": expert.phase, "final_angle": round(final[-1], 3),
                               "max_angle": round(best, 3)})
    finally:
        env.close()
    return {
        "env_id": ENV_ID, "episodes": episodes, "seed": seed, "criterion": CRITERION,
        "horizon": env.unwrapped.max_episode_steps,
        "success_rate": wins / episodes, "successes": wins,
        "mean_final_door_angle": float(np.mean(final)), "mean_max_door_angle": float(np.mean(peak)),
        "steps_to_success": {"mean": float(np.mean(success_steps)) if success_steps else None,
                             "max": int(max(success_steps)) if success_steps else None},
        "failed": failed,
        "loop_steps_per_s": steps / t_total,
        "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/experiments/adroit_door_expert.json"))
    args = ap.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1; got {args.episodes}")
    r = measure(args.episodes, args.seed)
    print(f"{ENV_ID}: success {r['success_rate']:.2f} ({r['successes']}/{r['episodes']}), mean final door angle "
          f"{r['mean_final_door_angle']:.2f} rad, steps to success mean {r['steps_to_success']['mean']}, "
          f"{r['loop_steps_per_s']:.0f} steps/s (env + expert), load {r['load_avg_1min']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(r, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
