"""Does a dexart-bucket policy find the bucket? (a diagnostic script, not a test)

For each seed, the scripted expert and the policy (in process, NFE 1, the same executor as kf-client)
each run the first ``--steps`` control steps from the same reset; the hand's base position at that
step (agent_pos[:3]: ARTx, ARTy, ARTz) is where the approach ended. Across seeds the expert's end
point follows the bucket; a policy that reads the bucket's position from the point cloud follows it
too (correlation near 1, small error); one that does not lands near an average point. Also runs the
closed-loop success of each checkpoint on the same seeds.

    python experiments/diag_bucket_localization.py --ckpt checkpoints/dexart-bucket-small [--ckpt runs/x/ckpt] \
        [--seeds 10] [--steps 70] [--episodes 20] --out results/experiments/diag_bucket_localization.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def approach_end(make_env, seeds, steps, policy=None, env_id="dexart-bucket"):
    """Base position (agent_pos[:3]) after ``steps`` control steps from each seed's reset, driven by
    the scripted expert (policy None) or by the policy through the same executor as kf-client."""
    from koopmanflow.client.gym_wrapper import PolicyEnv
    from koopmanflow.client.inprocess import InProcessSource
    from koopmanflow.envs.experts import make_expert

    env = make_env(env_id, instances="seen")
    penv = None if policy is None else PolicyEnv(env, InProcessSource(policy))
    out = []
    for seed in seeds:
        if penv is None:
            obs, _ = env.reset(seed=seed)
            ex = make_expert(env_id, env, seed)
            ex.reset()
            step = lambda obs: env.step(ex.act(obs))  # noqa: E731
        else:
            obs, _ = penv.reset(seed=seed)
            step = lambda obs: penv.step()  # noqa: E731
        for _ in range(steps):
            obs, *_ = step(obs)
        out.append(obs["agent_pos"][:3].copy())
    env.close()
    return np.array(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", action="append", required=True)
    ap.add_argument("--env", default="dexart-bucket", help="a dexart task (the script is named for its first use)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=70, help="control steps of the approach (the expert's ends at 38-52)")
    ap.add_argument("--episodes", type=int, default=20, help="closed-loop episodes per checkpoint (0: skip)")
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from koopmanflow.client.inprocess import InProcessSource
    from koopmanflow.client.runner import run_episodes
    from koopmanflow.envs.registry import make_env
    from koopmanflow.server.local_policy import LocalPolicy

    seeds = list(range(a.seed, a.seed + a.seeds))
    expert = approach_end(make_env, seeds, a.steps, env_id=a.env)
    res = {"env": a.env, "seeds": seeds, "steps": a.steps, "expert_base_std_m": expert.std(0).round(4).tolist(), "checkpoints": {}}
    for ck in a.ckpt:
        t = time.time()
        pol = LocalPolicy.load(ck, threads=1)
        pol.warmup()
        P = approach_end(make_env, seeds, a.steps, pol, env_id=a.env)
        r = {"base_rmse_m": np.sqrt(((P - expert) ** 2).mean(0)).round(4).tolist(),
             "corr_with_expert": [round(float(np.corrcoef(P[:, d], expert[:, d])[0, 1]), 3) for d in range(3)],
             "policy_base_std_m": P.std(0).round(4).tolist()}
        if a.episodes:
            env = make_env(a.env, instances="seen")
            try:
                s = run_episodes(env, InProcessSource(pol), episodes=a.episodes, seed=a.seed, env_id=a.env)
            finally:
                env.close()
            r.update(success_rate=s.success_rate, ever_success_rate=s.ever_success_rate, episodes=a.episodes)
        r["seconds"] = round(time.time() - t, 1)
        res["checkpoints"][ck] = r
        print(ck, json.dumps(r), flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
