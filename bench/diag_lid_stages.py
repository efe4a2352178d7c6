"""Where does a dexart-laptop episode fail? (a diagnostic script, not a test)

The scripted expert (``LidExpert``) lowers straight fingertips in front of the lid's front edge to
9-12 mm above the base top, slides them 2-3 cm in under the edge, then sweeps them up along the
lid's arc. For each seed this runs one episode of each checkpoint (in process, the checkpoint's
NFE, the same executor as kf-client) and of the expert, and sorts it into the first stage it did
not reach:

- ``no_touch``: no finger part ever touched the lid;
- ``no_open``: touched it, but the lid never rose 0.1 rad above its start angle;
- ``no_finish``: raised it, never to the success angle;
- ``dropped``: success held at some step, not at the last one;
- ``success``: success at the last step (the env's criterion).

It also records where the middle fingertip was, in the object's frame, when it first came in
under the front edge's line (``tip_at_edge_m``: along the edge from the expert's centre line, how
far in past the edge, and how far below the lid's edge there), how much of each episode the tip
spent below the lid edge's height while in front of it, the closest the tip came to the edge, and
how far in past the edge it got before the lid rose 0.1 rad (``deepest_before_raise_m``; the
expert's 3.5-4.5 cm insertion, 2-3 cm before 2026-12-18).

Seeds default to 300000.., apart from kf-collect's (1000.., 5000..) and kf-eval's (100000..):
diagnostics never look at evaluation episodes.

    python bench/diag_lid_stages.py --ckpt runs/ladder/dexart-laptop-koopmanflow --episodes 30 \
        --out results/diag_laptop_stages.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

STAGES = ("no_touch", "no_open", "no_finish", "dropped", "success")
OPENED = 0.1  # rad above the start angle that counts as "raised"


def classify(q_rise: np.ndarray, touch: np.ndarray, success: np.ndarray) -> str:
    """The first stage an episode did not reach (see the module docstring)."""
    if success[-1]:
        return "success"
    if success.any():
        return "dropped"
    if not touch.any():
        return "no_touch"
    return "no_open" if q_rise.max() <= OPENED else "no_finish"


class LidFrame:
    """The laptop's geometry at the episode's start: the hinge, the object's frame with the lid
    closed, and the front edge's distance from the hinge."""

    def __init__(self, raw):
        d, inst = raw.data, raw._inst
        p = raw.params[raw.instance_index]
        lid = d.body("lid")
        q = float(d.qpos[inst.object_qadr])
        c, s = np.cos(q), np.sin(q)
        self.rot = lid.xmat.reshape(3, 3) @ np.array([[1, 0, 0], [0, c, s], [0, -s, c]]).T
        self.pivot = lid.xpos.copy()
        self.lid_d = p.depth + p.overhang
        self.raw = raw

    def tip(self) -> np.ndarray:
        """The middle fingertip in the object's frame: (along the edge, y towards the hinge from the
        front edge, z above the base top) [m]."""
        v = self.rot.T @ (self.raw.data.site("S_mftip").xpos - self.pivot)
        return np.array([v[0], v[1] + self.lid_d, v[2]])

    def edge_height(self) -> float:
        """The lid's front edge above the base top now [m]."""
        q = float(self.raw.data.qpos[self.raw._inst.object_qadr])
        return self.lid_d * np.sin(q)


def run_episode(env, seed: int, policy_env=None, expert_factory=None) -> dict:
    if policy_env is not None:
        obs, _ = policy_env.reset(seed=seed)
        step = lambda obs: policy_env.step()  # noqa: E731
    else:
        obs, _ = env.reset(seed=seed)
        ex = expert_factory(env, seed)
        ex.reset()
        step = lambda obs: env.step(ex.act(obs))  # noqa: E731
    raw = env.unwrapped
    geo = LidFrame(raw)
    q0 = raw.start_q
    rise, touch, succ, tips, edge_h = [], [], [], [], []
    done = False
    while not done:
        obs, _, term, trunc, info = step(obs)
        done = term or trunc
        rise.append(float(raw.data.qpos[raw._inst.object_qadr]) - q0)
        touch.append(raw._contacts()[1])
        succ.append(bool(info["success"]))
        tips.append(geo.tip())
        edge_h.append(geo.edge_height())
    rise, touch, succ, tips, edge_h = map(np.asarray, (rise, touch, succ, tips, edge_h))
    inside = np.flatnonzero(tips[:, 1] > 0)  # past the front edge's line
    at_edge = None
    if inside.size:
        k = int(inside[0])
        at_edge = [round(float(tips[k, 0]), 4), round(float(tips[k, 1]), 4), round(float(tips[k, 2] - edge_h[k]), 4),
                   k]
    before = rise < OPENED  # the steps before the lid is raised: how far in the fingertips got first
    depth = float(tips[before, 1].max()) if before.any() else None
    under = (tips[:, 1] > -0.03) & (tips[:, 1] < 0.0) & (tips[:, 2] < edge_h) & (tips[:, 2] > 0)
    dist = np.linalg.norm(tips[:, 1:] - np.stack([np.zeros_like(edge_h), edge_h], 1), axis=1)
    first_touch = int(np.argmax(touch > 0)) if (touch > 0).any() else None
    return {"seed": seed, "instance": int(raw.instance_index), "offset": np.round(raw.object_offset, 4).tolist(),
            "stage": classify(rise, touch > 0, succ),
            "tip_at_edge_m": at_edge, "deepest_before_raise_m": None if depth is None else round(depth, 4),
            "steps_in_front_below_edge": int(under.sum()),
            "closest_to_edge_m": round(float(dist.min()), 4), "first_lid_touch_step": first_touch,
            "max_rise_rad": round(float(rise.max()), 3), "final_rise_rad": round(float(rise[-1]), 3),
            "length": len(rise)}


def summarize(eps: list[dict]) -> dict:
    c = Counter(e["stage"] for e in eps)
    n = len(eps)
    at = {}
    for st in STAGES:
        o = [e["tip_at_edge_m"][:3] for e in eps if e["stage"] == st and e["tip_at_edge_m"]]
        if o:
            at[st] = {"median": np.round(np.median(np.array(o), 0), 4).tolist(), "count": len(o)}
    deep = {}
    for st in STAGES:
        v = [e["deepest_before_raise_m"] for e in eps if e["stage"] == st and e["deepest_before_raise_m"] is not None]
        if v:
            deep[st] = round(float(np.median(v)), 4)
    inst = {}
    for e in eps:
        s = inst.setdefault(str(e["instance"]), [0, 0])
        s[0] += e["stage"] == "success"
        s[1] += 1
    return {"episodes": n, "stages": {s: round(c.get(s, 0) / n, 3) for s in STAGES},
            "tip_at_edge_by_stage": at, "median_deepest_before_raise_m": deep, "success_by_instance": inst,
            "mean_closest_to_edge_m": round(float(np.mean([e["closest_to_edge_m"] for e in eps])), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", action="append", default=[], help="checkpoint or run directory (repeatable)")
    ap.add_argument("--env", default="dexart-laptop", choices=("dexart-laptop", "dexart-toilet"))
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=300000)
    ap.add_argument("--instances", default="seen", choices=("seen", "unseen"))
    ap.add_argument("--nfe", type=int, default=None, help="function evaluations per chunk (default: the checkpoint's)")
    ap.add_argument("--n-action-steps", type=int, default=None,
                    help="steps executed per chunk before the next query (default: the checkpoint's)")
    ap.add_argument("--no-expert", action="store_true", help="skip the scripted expert's reference episodes")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    if 100000 <= a.seed < 100000 + 10000:
        ap.error("seeds 100000.. are kf-eval's evaluation episodes; diagnostics use others (default 300000)")
    from koopmanflow.client.gym_wrapper import PolicyEnv
    from koopmanflow.client.inprocess import InProcessSource
    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env
    from koopmanflow.server.local_policy import LocalPolicy

    seeds = list(range(a.seed, a.seed + a.episodes))
    res = {"env": a.env, "instances": a.instances, "nfe": a.nfe, "n_action_steps": a.n_action_steps, "seeds": [seeds[0], seeds[-1]], "runs": {}}
    runs = ([] if a.no_expert else [("expert", None)]) + [(ck, ck) for ck in a.ckpt]
    for name, ck in runs:
        t = time.time()
        env = make_env(a.env, instances=a.instances)
        try:
            if ck is None:
                eps = [run_episode(env, s, expert_factory=lambda e, s: make_expert(a.env, e, s)) for s in seeds]
            else:
                pol = LocalPolicy.load(ck, threads=1)
                pol.warmup()
                penv = PolicyEnv(env, InProcessSource(pol), nfe=a.nfe)
                if a.n_action_steps:
                    if not 1 <= a.n_action_steps <= penv.executor.horizon:
                        ap.error(f"--n-action-steps must be in 1..{penv.executor.horizon}")
                    penv.executor.n_action_steps = a.n_action_steps
                eps = [run_episode(env, s, policy_env=penv) for s in seeds]
        finally:
            env.close()
        r = summarize(eps)
        r["seconds"] = round(time.time() - t, 1)
        print(name, json.dumps(r), flush=True)
        r["per_episode"] = eps
        res["runs"][name] = r
    res["command"] = "python " + " ".join(sys.argv)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(a.out).with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1) + "\n")
    tmp.replace(a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
