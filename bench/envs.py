"""Env speed and expert success with the default observation (one depth camera, 512 points, no image).

For each env (every dexart task whose module imports, one MetaWorld task, adroit-door) the
scripted expert runs a few seeded episodes; the bench times ``env.step`` alone (physics +
rendering + point cloud) and the whole loop (expert included), and counts successes.
``--smoke-metaworld`` also builds every one of the 50 MetaWorld ids, resets it and steps its
expert 20 times (what tests/envs/test_registry.py leaves out for time).

    python bench/envs.py [--episodes 3] [--smoke-metaworld] [--out results/bench/envs.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from tqdm import tqdm  # noqa: E402

from koopmanflow.envs import make_env  # noqa: E402
from koopmanflow.envs.experts import make_expert  # noqa: E402
from koopmanflow.envs.registry import DEXART_TASKS, METAWORLD_TASKS  # noqa: E402


def bench_env(env_id: str, episodes: int, seed: int = 0) -> dict:
    """Run the expert for ``episodes`` episodes; steps/s of env.step and of the whole loop."""
    t_build = time.perf_counter()
    env = make_env(env_id)
    build_s = time.perf_counter() - t_build
    try:
        expert = make_expert(env_id, env, seed)
        steps = successes = 0
        step_s = loop_s = 0.0
        for ep in tqdm(range(episodes), desc=env_id, unit="ep", file=sys.stderr, leave=False):
            obs, _ = env.reset(seed=seed + ep)
            expert.reset()
            t_loop = time.perf_counter()
            while True:
                action = expert.act(obs)
                t0 = time.perf_counter()
                obs, _, term, trunc, info = env.step(action)
                step_s += time.perf_counter() - t0
                steps += 1
                if term or trunc:
                    break
            loop_s += time.perf_counter() - t_loop
            successes += bool(info["success"])
        space = env.observation_space
        return {
            "env_id": env_id,
            "episodes": episodes,
            "steps": steps,
            "env_steps_per_s": steps / step_s,
            "loop_steps_per_s": steps / loop_s,
            "expert_success_rate": successes / episodes,
            "build_s": build_s,
            "obs": {k: list(v.shape) for k, v in space.spaces.items()},
            "action_dim": int(env.action_space.shape[0]),
        }
    finally:
        env.close()


def smoke_metaworld(seed: int = 0) -> list[dict]:
    """Build, reset and step (20 expert steps) every MetaWorld id."""
    out = []
    for task in tqdm(METAWORLD_TASKS, desc="metaworld smoke", file=sys.stderr):
        env_id = f"metaworld-{task}"
        row: dict = {"env_id": env_id}
        try:
            env = make_env(env_id)
            try:
                expert = make_expert(env_id, env, seed)
                obs, _ = env.reset(seed=seed)
                expert.reset()
                t0 = time.perf_counter()
                for _ in range(20):
                    obs, _, term, trunc, info = env.step(expert.act(obs))
                    if term or trunc:
                        break
                row.update(ok=bool(env.observation_space.contains(obs)), steps_per_s=20 / (time.perf_counter() - t0))
            finally:
                env.close()
        except Exception as e:  # noqa: BLE001 - the smoke run reports every failure, then goes on
            row.update(ok=False, error=f"{type(e).__name__}: {e}")
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=3, help="expert episodes per env (default 3)")
    p.add_argument("--smoke-metaworld", action="store_true", help="also build and step all 50 MetaWorld ids")
    p.add_argument("--out", default="results/bench/envs.json")
    a = p.parse_args(argv)

    ids = []
    try:
        import koopmanflow.envs.dexart_env  # noqa: F401

        ids += [f"dexart-{t}" for t in DEXART_TASKS]
    except Exception as e:  # noqa: BLE001
        print(f"bench/envs.py: dexart envs skipped ({e})", file=sys.stderr)
    ids += ["metaworld-assembly", "adroit-door"]
    rows = []
    for env_id in tqdm(ids, desc="envs", file=sys.stderr):
        rows.append(bench_env(env_id, a.episodes))
        r = rows[-1]
        print(f"{env_id:22s} env {r['env_steps_per_s']:7.1f} steps/s  loop {r['loop_steps_per_s']:7.1f} steps/s  "
              f"expert success {r['expert_success_rate']:.2f} ({r['episodes']} ep)", file=sys.stderr)
    result = {
        "bench": "envs",
        "observation": "default: one depth camera 84x84, 512 points (fpsample), no image",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "omp_num_threads": os.environ.get("OMP_NUM_THREADS")},
        "envs": rows,
    }
    if a.smoke_metaworld:
        result["metaworld_smoke"] = smoke_metaworld()
        bad = [r["env_id"] for r in result["metaworld_smoke"] if not r["ok"]]
        print(f"metaworld smoke: {50 - len(bad)}/50 ok{'; failed: ' + ', '.join(bad) if bad else ''}", file=sys.stderr)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
