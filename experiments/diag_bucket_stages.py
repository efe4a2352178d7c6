"""Where does a dexart-bucket episode fail? (a diagnostic script, not a test)

The bucket is solved in stages: the hook reaches the bail lying on the rim and touches it, swings it
up (bail progress, 0 lying .. 1 upright), then lifts the bucket by it (base height above its start).
For each seed this runs one episode of each checkpoint (in process, NFE 1, the same executor as
kf-client) and of the scripted expert, records per step the bail progress, the lift and how many
finger parts touch the bail, and sorts the episode into the first stage it did not reach:

- ``no_touch``: no finger part ever touched the bail;
- ``no_swing``: touched it, but the bail never passed progress 0.3;
- ``no_upright``: swung it past 0.3, never past the success threshold 0.7;
- ``no_lift``: the bail was up (> 0.7) but the bucket never rose 0.15 m;
- ``dropped``: success held at some step, not at the last one;
- ``success``: success at the last step (the env's criterion).

Seeds default to 200000.., apart from kf-collect's (1000..) and kf-eval's (100000..): diagnostics
never look at evaluation episodes.

    python experiments/diag_bucket_stages.py --ckpt checkpoints/dexart-bucket-small --episodes 30 \
        --out results/experiments/diag_bucket_stages.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from koopmanflow.envs.dexart_experts import BucketExpert
from episodes import first_stages, start_episode  # experiments/episodes.py

STAGES = ("no_touch", "no_swing", "no_upright", "no_lift", "dropped", "success")


def classify(progress: np.ndarray, lift: np.ndarray, touch: np.ndarray, success: np.ndarray) -> str:
    """The first stage an episode did not reach (see the module docstring)."""
    if (first := first_stages(touch, success)) is not None:
        return first
    if progress.max() <= 0.3:
        return "no_swing"
    if progress.max() <= 0.7:
        return "no_upright"
    return "no_lift" if lift.max() <= 0.15 else "dropped"


def hook_offset(geo) -> list[float]:
    """Where the hook's hollow (the palm point the expert puts the wire in) is relative to the bail's
    grasp point lying on the rim, in the bucket's frame at this step: (outward, along the bar, up) [m].
    The expert comes down 4.5-5.5 cm outward of the wire (3-4 cm before) and 8 mm below it, then pulls in."""
    geo.freeze()
    lying, out = geo.lying_and_outward()
    bar = geo.frame[1][:, 0]
    v = geo.env.data.body("palm").xpos + geo.HOLLOW - lying
    return [round(float(v @ out), 4), round(float(v @ bar), 4), round(float(v[2]), 4)]


def run_episode(env, seed: int, policy_env=None, expert_factory=None) -> dict:
    """One episode; per-step bail progress, lift, finger parts on the bail, success."""
    obs, step = start_episode(env, seed, policy_env, expert_factory)
    raw = env.unwrapped
    geo = BucketExpert(raw, seed)  # geometry only: where the bail lies and where the hook's hollow is
    geo.reset()
    prog, lift, touch, succ = [], [], [], []
    offset_at_touch = None
    done = False
    while not done:
        obs, _, term, trunc, info = step(obs)
        done = term or trunc
        prog.append(raw.progress())
        lift.append(raw.lift_height())
        touch.append(raw.contacts()[1])
        succ.append(bool(info["success"]))
        if offset_at_touch is None and touch[-1] > 0:
            offset_at_touch = hook_offset(geo)
    prog, lift, touch, succ = map(np.asarray, (prog, lift, touch, succ))
    first_touch = int(np.argmax(touch > 0)) if (touch > 0).any() else None
    return {"seed": seed, "stage": classify(prog, lift, touch > 0, succ), "hook_offset_at_first_touch_m": offset_at_touch, "max_progress": round(float(prog.max()), 3),
            "final_progress": round(float(prog[-1]), 3), "max_lift_m": round(float(lift.max()), 3),
            "first_bail_touch_step": first_touch, "max_parts_on_bail": int(touch.max()), "length": len(prog)}


def summarize(eps: list[dict]) -> dict:
    c = Counter(e["stage"] for e in eps)
    n = len(eps)
    touched = [e["first_bail_touch_step"] for e in eps if e["first_bail_touch_step"] is not None]
    offs = {}
    for st in STAGES:
        o = [e["hook_offset_at_first_touch_m"] for e in eps if e["stage"] == st and e["hook_offset_at_first_touch_m"]]
        if o:
            offs[st] = np.round(np.median(np.array(o), 0), 4).tolist()
    return {"episodes": n, "stages": {s: round(c.get(s, 0) / n, 3) for s in STAGES},
            "median_hook_offset_at_first_touch_m": offs,
            "median_first_bail_touch_step": float(np.median(touched)) if touched else None,
            "mean_max_progress": round(float(np.mean([e["max_progress"] for e in eps])), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", action="append", default=[], help="checkpoint or run directory (repeatable)")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=200000)
    ap.add_argument("--instances", default="seen", choices=("seen", "unseen"))
    ap.add_argument("--no-expert", action="store_true", help="skip the scripted expert's reference episodes")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from koopmanflow.client.gym_wrapper import PolicyEnv
    from koopmanflow.client.inprocess import InProcessSource
    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env
    from koopmanflow.server.local_policy import LocalPolicy

    seeds = list(range(a.seed, a.seed + a.episodes))
    res = {"env": "dexart-bucket", "instances": a.instances, "seeds": [seeds[0], seeds[-1]], "runs": {}}
    runs = ([] if a.no_expert else [("expert", None)]) + [(ck, ck) for ck in a.ckpt]
    for name, ck in runs:
        t = time.time()
        env = make_env("dexart-bucket", instances=a.instances)
        try:
            if ck is None:
                eps = [run_episode(env, s, expert_factory=lambda e, s: make_expert("dexart-bucket", e, s)) for s in seeds]
            else:
                pol = LocalPolicy.load(ck, threads=1)
                pol.warmup()
                penv = PolicyEnv(env, InProcessSource(pol))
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
