"""What do the consistency part's teacher terms ask of the student where NFE 1 samples? (a script)

    python experiments/diag_ct_targets.py --ckpt runs/x --data data/laptop.zarr --out results/experiments/diag_ct_targets.json

NFE-1 sampling evaluates the student at (X_0, t = 0, dt = 1), so t' = t + dt = 1. There the terms of
the CT slice want different things (paper Eqs. 7-10, appendix B):
- L_CT's target (Eq. 7) at t' = 1 is (X_1 - X_0) exactly: the factor (1 - t') removes the teacher;
- L_inv_cross and L_temp_diff / L_change_rate compare v_inv(X_t, t) with the teacher's raw velocity
  v_inv_ema(X_t', t'). At t' = 1, X_t' = X_1 carries no trace of X_0, so the flow's velocity there is
  E[X_1 - X_0 | X_1] = X_1 and not X_1 - X_0: the cross terms pull the one-step jump toward X_1 and
  leave a third of the noise in the sample when the two are balanced 1 : 0.5.
For held-out chunks this measures, with a checkpoint's EMA weights as both student and teacher, the
mean squared distance of the teacher's v_inv(X_t', t', 0) from (X_1 - X_0) and from X_1, for t' in a
few values up to 1; and the student's one-step error at (t = 0, dt = 1). Normalised action units.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from koopmanflow.policy.checkpoint import load_checkpoint
from koopmanflow.policy.dataset import SequenceSampler, load_replay_buffers, split_episodes
from koopmanflow.policy.losses import interpolate
from koopmanflow.policy.normalizer import Normalizer


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(2)
    model, cfg = load_checkpoint(a.ckpt)
    if not model.cfg.has_hkffn:
        raise SystemExit(f"{a.ckpt} is a {model.cfg.method} policy: it has no v_inv to measure")
    norm = Normalizer.from_dict(cfg["normalizer"])
    seed = int(cfg.get("training", {}).get("seed", 0))
    buf = load_replay_buffers(a.data, list(cfg["obs_spec"]))
    _, val_eps = split_episodes(buf.n_episodes, 0.05, seed)
    va = SequenceSampler(buf, val_eps, model.cfg.n_obs_steps, model.cfg.horizon)
    rng = np.random.default_rng(0)
    batch = va.get(rng.integers(0, len(va), min(a.n, len(va))))
    obs = {k: norm.normalize(k, torch.from_numpy(v).float()) for k, v in batch.items() if k != "action"}
    x1 = norm.normalize("action", torch.from_numpy(batch["action"]).float())
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(x1.shape, generator=g)
    B = x1.shape[0]
    rows: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        c, tok = model.encode_obs(obs)
        for t2 in (0.5, 0.9, 0.99, 1.0):
            tt = torch.full((B,), t2)
            out = model.velocity(interpolate(x0, x1, tt), tt, torch.zeros(B), c, tok)
            rows[f"{t2}"] = {"teacher_v_inv_vs_x1_minus_x0": float(((out.v_inv - (x1 - x0)) ** 2).mean()),
                             "teacher_v_inv_vs_x1": float(((out.v_inv - x1) ** 2).mean()),
                             "teacher_v_vs_x1_minus_x0": float(((out.v - (x1 - x0)) ** 2).mean())}
        one = model.velocity(x0, torch.zeros(B), torch.ones(B), c, tok)
        student = {"one_step_mse": float(((x0 + one.v - x1) ** 2).mean()),
                   "v_vs_x1_minus_x0": float(((one.v - (x1 - x0)) ** 2).mean()),
                   "v_vs_x1": float(((one.v - x1) ** 2).mean()),
                   "noise_left": float(((x0 + one.v - x1) * x0).mean() / (x0 * x0).mean())}
    res = {"what": __doc__.split("\n")[0], "ckpt": a.ckpt, "data": a.data, "n": B,
           "teacher_at_t2_dt0": rows, "student_t0_dt1": student,
           "reading": "noise_left is the regression coefficient of the one-step sample's error on X_0 "
                      "(0: the jump removes all the noise; 1/3: cross terms balanced against L_CT at t' = 1)"}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
