"""Where does a dexart-laptop episode fail? (a diagnostic script, not a test)

The scripted expert (``LidExpert``) lowers straight fingertips in front of the lid's front edge to
9-12 mm above the base top, slides them in under the edge (``LID_INSERT``: 3.5-4.5 cm for the
laptop since 2026-12-18, 2-3 cm before), then sweeps them up along the lid's arc. For each seed
this runs one episode of each checkpoint (in process, the checkpoint's NFE unless ``--nfe``, the
same executor as kf-client) and of the expert, and sorts it into the first stage it did not reach:

- ``no_touch``: no finger part ever touched the lid;
- ``no_open``: touched it, but the lid never rose 0.1 rad above its start angle;
- ``no_finish``: raised it, never to the success angle;
- ``dropped``: success held at some step, not at the last one;
- ``success``: success at the last step (the env's criterion).

Where the middle fingertip was, in the object's frame (x along the edge from the lid's centre, y
towards the hinge, z up from the base top), measured against the lid's front edge as it is at each
step (``lid_d (1 - cos q)`` in and ``lid_d sin q`` up from the closed lid's edge line):

- ``tip_at_edge_m``: at the first step it came in past the edge from in front of it, below the
  edge: (x, how far past the edge, how far below it, the step);
- ``deepest_before_raise_m``: how far past the edge it got before the lid first rose 0.1 rad;
- ``steps_in_front_below_edge``: steps within 3 cm in front of the edge, between the base top and
  the edge's height; ``closest_to_edge_m``: the closest it came to the edge (y, z).

``--expert-insert LO HI`` adds the expert with another insertion range (e.g. the earlier 0.02
0.03) as a reference. Seeds default to 300000.., apart from kf-collect's (1000.., 5000..) and
kf-eval's (100000..): diagnostics never look at evaluation episodes.

    python experiments/diag_lid_stages.py --ckpt runs/ladder/dexart-laptop-koopmanflow --episodes 30 \
        --expert-insert 0.02 0.03 --out results/experiments/diag_laptop_stages.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter

import numpy as np

from episodes import first_stages, start_episode  # experiments/episodes.py

STAGES = ("no_touch", "no_open", "no_finish", "dropped", "success")
OPENED = 0.1  # rad above the start angle that counts as "raised"


def classify(q_rise: np.ndarray, touch: np.ndarray, success: np.ndarray) -> str:
    """The first stage an episode did not reach (see the module docstring)."""
    if (first := first_stages(touch, success)) is not None:
        return first
    return "no_open" if q_rise.max() <= OPENED else "no_finish"


class LidFrame:
    """The laptop's geometry at the episode's start: the hinge, the object's frame with the lid
    closed, and the front edge's distance from the hinge."""

    def __init__(self, raw):
        d, inst = raw.data, raw.instance
        p = raw.params[raw.instance_index]
        lid = d.body("lid")
        q = float(d.qpos[inst.object_qadr])
        c, s = np.cos(q), np.sin(q)
        self.rot = lid.xmat.reshape(3, 3) @ np.array([[1, 0, 0], [0, c, s], [0, -s, c]]).T
        self.pivot = lid.xpos.copy()
        self.lid_d = p.depth + p.overhang
        self.raw = raw

    def tip(self) -> np.ndarray:
        """The middle fingertip in the object's frame: (along the edge from the lid's centre, y towards
        the hinge from the closed lid's front edge line, z above the base top) [m]."""
        v = self.rot.T @ (self.raw.data.site("S_mftip").xpos - self.pivot)
        return np.array([v[0], v[1] + self.lid_d, v[2]])

    def edge(self) -> np.ndarray:
        """The lid's front edge now, in the same (y, z) [m]."""
        q = float(self.raw.data.qpos[self.raw.instance.object_qadr])
        return np.array([self.lid_d * (1.0 - np.cos(q)), self.lid_d * np.sin(q)])


def run_episode(env, seed: int, policy_env=None, expert_factory=None) -> dict:
    obs, step = start_episode(env, seed, policy_env, expert_factory)
    raw = env.unwrapped
    geo = LidFrame(raw)
    q0 = raw.start_q
    rise, touch, succ, tips, edges = [], [], [], [], []
    done = False
    while not done:
        obs, _, term, trunc, info = step(obs)
        done = term or trunc
        rise.append(float(raw.data.qpos[raw.instance.object_qadr]) - q0)
        touch.append(raw.contacts()[1])
        succ.append(bool(info["success"]))
        tips.append(geo.tip())
        edges.append(geo.edge())
    rise, touch, succ, tips, edges = map(np.asarray, (rise, touch, succ, tips, edges))
    past = tips[:, 1] - edges[:, 0]  # > 0: in past the front edge
    below = tips[:, 2] - edges[:, 1]  # < 0: below it
    cross = np.flatnonzero((past[1:] > 0) & (past[:-1] <= 0) & (below[1:] < 0)) + 1
    at_edge = None
    if cross.size:
        k = int(cross[0])
        at_edge = [round(float(tips[k, 0]), 4), round(float(past[k]), 4), round(float(below[k]), 4), k]
    raised = np.flatnonzero(rise >= OPENED)
    first_raise = int(raised[0]) if raised.size else len(rise)
    depth = float(past[:first_raise].max()) if first_raise > 0 else None
    under = (past > -0.03) & (past < 0.0) & (below < 0) & (tips[:, 2] > 0)
    dist = np.linalg.norm(tips[:, 1:] - edges, axis=1)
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
    ap.add_argument("--expert-insert", nargs=2, type=float, metavar=("LO", "HI"), default=None,
                    help="also run the expert with fingertips LO..HI m under the edge (e.g. the earlier 0.02 0.03)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from koopmanflow.evaluate import DEFAULT_SEED, write_json

    if a.seed < DEFAULT_SEED + 10000 and a.seed + a.episodes > DEFAULT_SEED:
        ap.error(f"seeds {DEFAULT_SEED}..{DEFAULT_SEED + 9999} are kf-eval's evaluation episodes; "
                 "diagnostics use others (default 300000)")
    if a.n_action_steps is not None and a.n_action_steps < 1:
        ap.error("--n-action-steps must be at least 1")
    from koopmanflow.client.gym_wrapper import PolicyEnv
    from koopmanflow.client.inprocess import InProcessSource
    from koopmanflow.envs.dexart_experts import LID_INSERT
    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env
    from koopmanflow.server.local_policy import LocalPolicy

    seeds = list(range(a.seed, a.seed + a.episodes))
    task = a.env.removeprefix("dexart-")
    res = {"env": a.env, "instances": a.instances, "seeds": [seeds[0], seeds[-1]], "runs": {}}
    runs = [] if a.no_expert else [("expert", None, None)]
    if a.expert_insert:
        lo, hi = a.expert_insert
        runs.append((f"expert, insert {lo:g}-{hi:g} m", None, (lo, hi)))
    runs += [(ck, ck, None) for ck in a.ckpt]
    for name, ck, insert in runs:
        t = time.time()
        env = make_env(a.env, instances=a.instances)
        meta = {}
        try:
            if ck is None:
                today = LID_INSERT[task]
                LID_INSERT[task] = insert or today
                try:
                    eps = [run_episode(env, s, expert_factory=lambda e, s: make_expert(a.env, e, s)) for s in seeds]
                finally:
                    LID_INSERT[task] = today
                meta["insert_m"] = list(insert or today)
            else:
                pol = LocalPolicy.load(ck, threads=1)
                pol.warmup()
                penv = PolicyEnv(env, InProcessSource(pol), nfe=a.nfe)
                if a.n_action_steps:
                    if a.n_action_steps > penv.executor.horizon:
                        ap.error(f"--n-action-steps must be in 1..{penv.executor.horizon}")
                    penv.executor.n_action_steps = a.n_action_steps
                meta = {"nfe": a.nfe or pol.metadata.default_nfe, "n_action_steps": penv.executor.n_action_steps}
                eps = [run_episode(env, s, policy_env=penv) for s in seeds]
        finally:
            env.close()
        r = {**meta, **summarize(eps)}
        r["seconds"] = round(time.time() - t, 1)
        print(name, json.dumps(r), flush=True)
        r["per_episode"] = eps
        res["runs"][name] = r
    res["command"] = "python " + " ".join(sys.argv)
    write_json(a.out, res)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
