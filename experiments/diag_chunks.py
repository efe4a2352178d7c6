"""Where does a policy's chatter come from? Chunk-to-chunk disagreement vs jaggedness within a chunk (a script).

    python experiments/diag_chunks.py --ckpt runs/x --env dexart-bucket [--episodes 5] --out results/experiments/diag_chunks_bucket.json

Runs closed-loop episodes in process (the kf-client executor: each chunk of T actions is asked at step s
and its first n_action_steps are executed) and keeps every chunk. In action units (the env's [-1, 1]):
- within: the mean |second difference along tau| of each chunk (a jagged chunk is large here), and the
  amplitude of its Nyquist component (a0 - a1 + a2 - ...) / T: the alternating part, which a T = 4 HKFFN
  at alpha 0.8 hands to its variant branch;
- between: consecutive chunks both predict the action of step s + n_action_steps (the old chunk's entry
  n_action_steps, never executed, and the new chunk's entry 0): their mean |difference| is how much a
  replan changes its mind;
- the same two figures for the demonstrations' own actions (within: their second difference along time;
  between: the one-step change), the scale to read them against;
- the executed actions' one-step change and how often they sit at the bounds.
Grouped by action dimensions: base (0:3), base rotation (3:6), hand (6:) for dexart's 30-d action.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


class RecordingSource:
    """A ChunkSource that passes every call on and keeps (step, actions) of each chunk."""

    def __init__(self, inner):
        self.inner, self.chunks = inner, []

    @property
    def metadata(self):
        return self.inner.metadata

    def act(self, obs, **kw):
        c = self.inner.act(obs, **kw)
        self.chunks.append((kw.get("step", 0), np.array(c.actions, np.float64)))
        return c


GROUPS = {"base": slice(0, 3), "rotation": slice(3, 6), "hand": slice(6, None)}


def _grouped(x: np.ndarray) -> dict[str, float]:
    """x (..., A): mean |x| per group of action dimensions."""
    return {g: float(np.abs(x[..., s]).mean()) for g, s in GROUPS.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", required=True)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--data", default=None, help="the demonstrations (for their own scale)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from koopmanflow.client.gym_wrapper import PolicyEnv
    from koopmanflow.client.inprocess import InProcessSource
    from koopmanflow.envs import make_env
    from koopmanflow.server.local_policy import LocalPolicy

    pol = LocalPolicy.load(a.ckpt, threads=1)
    pol.warmup()
    md = pol.metadata
    k = md.n_action_steps
    env = make_env(a.env)
    lo, hi = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    within, between, executed, at_bound, nyquist = [], [], [], [], []
    try:
        for ep in range(a.episodes):
            src = RecordingSource(InProcessSource(pol))
            penv = PolicyEnv(env, src)
            penv.reset(seed=a.seed + ep)
            acts = []
            while True:
                _, _, term, trunc, info = penv.step()
                acts.append(np.asarray(info["policy"]["action"], np.float64))
                if term or trunc:
                    break
            penv.executor.close()
            ch = [c for _, c in src.chunks]
            within += [np.diff(c, 2, axis=0) for c in ch]
            if md.horizon % 2 == 0:  # the chunk's Nyquist component along tau: (a0 - a1 + a2 - ...) / T
                sign = (-1.0) ** np.arange(md.horizon)
                nyquist += [(sign[:, None] * c).mean(0) for c in ch]
            between += [ch[i - 1][k] - ch[i][0] for i in range(1, len(ch)) if k < md.horizon]
            acts = np.array(acts)
            executed.append(np.diff(acts, axis=0))
            at_bound.append(np.isclose(acts, lo) | np.isclose(acts, hi))
    finally:
        env.close()
    res = {"ckpt": a.ckpt, "env": a.env, "episodes": a.episodes, "horizon": md.horizon, "n_action_steps": k,
           "policy": {"within_chunk_second_diff": _grouped(np.concatenate(within)),
                      "between_chunks_disagreement": _grouped(np.array(between)),
                      "within_chunk_nyquist_amplitude": _grouped(np.array(nyquist)) if nyquist else None,
                      "executed_step_change": _grouped(np.concatenate(executed)),
                      "share_at_bounds": _grouped(np.concatenate(at_bound).astype(np.float64))}}
    if a.data:
        from koopmanflow.policy.dataset import load_replay_buffer

        buf = load_replay_buffer(a.data)
        d2, d1 = [], []
        for e in range(buf.n_episodes):
            s, t = buf.episode_bounds(e)
            act = buf.data["action"][s:t].astype(np.float64)
            d2.append(np.diff(act, 2, axis=0))
            d1.append(np.diff(act, axis=0))
        res["demos"] = {"second_diff": _grouped(np.concatenate(d2)), "step_change": _grouped(np.concatenate(d1))}
    res["date"] = time.strftime("%Y-%m-%d %H:%M")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps({k2: v for k2, v in res.items() if k2 in ("policy", "demos")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
