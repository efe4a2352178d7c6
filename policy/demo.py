"""The model alone (``make demo-policy``): make a small synthetic demonstration set,
train ``tiny`` on it with the fused co-training objective, load the checkpoint as the server would,
and sample one chunk at NFE 1, printing the v_inv / v_var energies along the chunk.

    python -m koopmanflow.policy.demo --out runs/demo [--steps 300]
Writes runs/demo/demo.json (the chunk, energies, timings). Re-running resumes / reuses the run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .dataset import SequenceSampler, load_replay_buffer, split_episodes
from .runtime import PolicyRuntime
from .synthetic import make_synthetic_zarr
from .train import train


def run(out: str | Path, steps: int = 300, config: str = "tiny") -> dict:
    out = Path(out)
    data = out / "synthetic.zarr"
    if not data.exists():
        make_synthetic_zarr(data, n_episodes=40, length=60, seed=0)
    t0 = time.time()
    train(data, config, out / "run", steps=steps, obs_keys=["agent_pos", "point_cloud"])
    train_s = time.time() - t0
    rt = PolicyRuntime.load(out / "run")
    rt.warmup()
    buf = load_replay_buffer(data, list(rt.obs_spec))
    _, val = split_episodes(buf.n_episodes, 0.05, 0)
    s = SequenceSampler(buf, val, rt.n_obs_steps, rt.horizon)
    # the step where a transient starts in the first held-out episode: the variant branch's moment
    flags = buf.data["agent_pos"][s.index, 4]
    row = int(np.argmax(flags > 0)) if (flags > 0).any() else 0
    obs = {k: v for k, v in s.get(np.array([row])).items() if k != "action"}
    t1 = time.perf_counter()
    res = rt.predict(obs, nfe=1, seeds=[0])
    infer_ms = (time.perf_counter() - t1) * 1e3
    report = {
        "checkpoint": str(out / "run" / "ckpt"), "config": config, "num_params": rt.num_params, "train_s": round(train_s, 1),
        "nfe": 1, "infer_ms": round(infer_ms, 2), "frequency_mask": rt.freq_mask,
        "actions": res["actions"][0].round(4).tolist(), "energy_inv": res["energy_inv"][0].round(6).tolist(),
        "energy_var": res["energy_var"][0].round(6).tolist(),
    }
    (out / "demo.json").write_text(json.dumps(report, indent=1))
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="koopmanflow.policy.demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/demo")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--config", default="tiny")
    a = ap.parse_args(argv)
    r = run(a.out, a.steps, a.config)
    print(f"\ntrained {r['config']} ({r['num_params']:,} parameters) in {r['train_s']} s; checkpoint {r['checkpoint']}")
    print(f"one chunk at NFE 1 in {r['infer_ms']} ms; frequency mask kept in X_inv: {r['frequency_mask']}")
    print(" tau   |v_inv|^2    |v_var|^2   action")
    for tau, (ei, ev, a_) in enumerate(zip(r["energy_inv"], r["energy_var"], r["actions"])):
        print(f" {tau:3d}  {ei:10.5f}  {ev:10.5f}   {np.round(a_, 3).tolist()}")
    print(f"wrote {Path(a.out) / 'demo.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
