"""Render one frame of each dexart task to docs/dexart-<task>.png (a mid-episode frame of its expert).

Usage: MUJOCO_GL=egl python scripts/render_dexart.py [--out docs] [--step 150]
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import imageio.v2 as imageio  # noqa: E402

from koopmanflow.envs.dexart_env import DexArtEnv  # noqa: E402
from koopmanflow.envs.dexart_experts import make_dexart_expert  # noqa: E402
from koopmanflow.envs.dexart_objects import TASKS  # noqa: E402

# the frame to show: a moment where the hand works the object
FRAME = {"bucket": 240, "laptop": 150, "faucet": 120, "toilet": 170}


def render_task(task: str, out_dir: Path, seed: int = 0) -> Path:
    """Roll the task's expert from ``seed`` and save the frame at FRAME[task]."""
    env = DexArtEnv(task, render_mode="rgb_array")
    expert = make_dexart_expert(env, seed)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    for _ in range(min(FRAME[task], env.horizon)):
        obs, *_ = env.step(expert.act(obs))
    path = out_dir / f"dexart-{task}.png"
    imageio.imwrite(path, env.render())
    env.close()
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("docs"))
    ap.add_argument("--tasks", nargs="*", default=list(TASKS))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for task in args.tasks:
        print(render_task(task, args.out))


if __name__ == "__main__":
    main()
