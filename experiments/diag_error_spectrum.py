"""Where along the chunk and in which action dimensions does a policy's one-step sample miss? (a script)

    python experiments/diag_error_spectrum.py --data data/laptop.zarr --ckpt runs/a runs/b ... --out results/experiments/diag_fit_gap.json

For each checkpoint: held-out chunks of the demonstrations (the validation episodes of its own
training split), one NFE-1 sample each from fixed noise, and the error (normalised action units):
its mean square, its power per RFFT bin along tau (bin 0 is the chunk's mean, the last the Nyquist
bin; summed over action dims, averaged over chunks) beside the demonstrations' own power per bin
around their chunk mean, and the five action dimensions with the largest error; the same MSE on
chunks of its training episodes (equal on both: the one-step map is fitted badly, not over-fitted);
for a KoopmanFlow model the power per bin of v_inv and v_var at the one-step query (t = 0, dt = 1),
which must cancel the noise X_0 there (power ~T per bin per action dim). For a run directory
also its settings that differ from its preset and its held-out NFE-1 MSE curve (losses.json). A sample whose error
power in the high bins is far above the data's own is jagged where the demonstrations are smooth.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from koopmanflow.policy.checkpoint import load_checkpoint
from koopmanflow.policy.config import get_preset
from koopmanflow.policy.dataset import SequenceSampler, load_replay_buffers, split_episodes
from koopmanflow.policy.normalizer import Normalizer
from koopmanflow.policy.sampling import sample


def spectrum(ckpt: str, data: str, n: int) -> dict:
    model, cfg = load_checkpoint(ckpt)
    model.fold_for_inference()
    norm = Normalizer.from_dict(cfg["normalizer"])
    seed = int((cfg.get("training") or {}).get("seed", 0))
    buf = load_replay_buffers(data, list(cfg["obs_spec"]))
    train, val = split_episodes(buf.n_episodes, 0.05, seed)

    def chunks(eps):
        sa = SequenceSampler(buf, eps, model.cfg.n_obs_steps, model.cfg.horizon)
        batch = sa.get(np.random.default_rng(0).integers(0, len(sa), min(n, len(sa))))
        obs = {k: norm.normalize(k, torch.from_numpy(v).float()) for k, v in batch.items() if k != "action"}
        x1 = norm.normalize("action", torch.from_numpy(batch["action"]).float())
        return obs, x1, torch.randn(x1.shape, generator=torch.Generator().manual_seed(0))

    obs, x1, x0 = chunks(val)
    out = sample(model, obs, x0, 1)
    err = out["actions"] - x1
    power = lambda x: torch.fft.rfft(x, dim=1).abs().pow(2).sum(-1).mean(0) / x.shape[1]  # noqa: E731
    branches = {}
    if model.has_hkffn:  # the one-step query's two sub-velocities
        with torch.no_grad():
            c, tok = model.encode_obs(obs)
            B = x0.shape[0]
            o = model.velocity(x0, torch.zeros(B), torch.ones(B), c, tok)
        branches = {"v_inv_power_per_bin": [round(float(v), 5) for v in power(o.v_inv)],
                    "v_var_power_per_bin": [round(float(v), 5) for v in power(o.v_var)],
                    "noise_power_per_bin": [round(float(v), 5) for v in power(x0)],
                    "frequency_mask": model.frequency_mask()}
    tobs, tx1, tx0 = chunks(train)
    train_mse = float((sample(model, tobs, tx0, 1)["actions"] - tx1).pow(2).mean())
    per_dim = err.pow(2).mean(dim=(0, 1))
    top = torch.topk(per_dim, 5)
    run = {}
    losses = Path(ckpt) / "losses.json"
    if losses.exists():  # a run directory: its settings that differ from the preset, its validation curve
        hist = json.loads(losses.read_text())
        rc = hist.get("run", {})
        base = get_preset(rc.get("config", "small"))
        changed = {f"train.{k}": v for k, v in rc.get("train", {}).items()
                   if k in vars(base.train) and getattr(base.train, k) != (tuple(v) if isinstance(v, list) else v)}
        changed.update({f"model.{k}": v for k, v in rc.get("model", {}).items()
                        if k in vars(base.model) and getattr(base.model, k) != (tuple(v) if isinstance(v, list) else v)})
        run = {"config": rc.get("config"), "set": changed,
               "val_mse_nfe1": [[v["step"], round(v["val_mse_nfe1"], 6)] for v in hist.get("val", [])]}
    return {"method": model.cfg.method, "steps": (cfg.get("training") or {}).get("steps"), **run,
            "mse": round(float(err.pow(2).mean()), 6), "train_mse": round(train_mse, 6),
            "error_power_per_bin": [round(float(v), 6) for v in power(err)],
            "data_power_per_bin": [round(float(v), 6) for v in power(x1 - x1.mean(1, keepdim=True))],
            "worst_dims": {int(i): round(float(v), 6) for v, i in zip(top.values, top.indices)}, **branches}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--ckpt", nargs="+", required=True)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--note", action="append", default=[], metavar="CKPT=TEXT",
                    help="a note kept beside a checkpoint's figures (e.g. what its run's code did differently)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    notes = dict(n.split("=", 1) for n in a.note)
    torch.set_num_threads(1)
    res = {"what": __doc__.split("\n")[0], "data": a.data, "chunks": a.n,
           "checkpoints": {c: {**spectrum(c, a.data, a.n), **({"note": notes[c]} if c in notes else {})} for c in a.ckpt}}
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
