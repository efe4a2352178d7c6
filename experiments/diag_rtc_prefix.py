"""Does an RTC-trained policy (``model.rtc_max_delay``) use the prefix it is given? (a script)

    python experiments/diag_rtc_prefix.py --ckpt runs/rtc/bucket-rtc-seed0 --data data/dexart-bucket-val.zarr \\
        --out results/experiments/diag_rtc_prefix_bucket.json

On 256 held-out windows (fixed draws, seed 0) the one-step chunk is sampled from the same noise with
a prefix of d = 0, 1, 2 steps held at flow time 1 (policy/sampling.py, as kf-serve does for
``--blend rtc``), and scored by its MSE against the demonstration on the steps after the prefix
(normalised action space), beside the same steps of the chunk sampled without a prefix. Two
prefixes: the demonstration's own first d actions (what training gives), and the policy's own
prediction for those steps from the no-prefix chunk (an estimate that carries the policy's error, as
the chunk executing on a robot does).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--data", required=True, help="held-out demonstrations (a kf-collect zarr)")
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from koopmanflow.evaluate import write_json
    from koopmanflow.policy.checkpoint import code_revision, load_checkpoint
    from koopmanflow.policy.dataset import SequenceSampler, load_replay_buffer
    from koopmanflow.policy.normalizer import Normalizer
    from koopmanflow.policy.sampling import sample

    torch.set_num_threads(1)
    model, cfg = load_checkpoint(a.ckpt)
    K = cfg["model"].get("rtc_max_delay", 0)
    if K < 1:
        raise SystemExit(f"{a.ckpt} was trained without model.rtc_max_delay: it takes no prefix")
    norm = Normalizer.from_dict(cfg["normalizer"])
    buf = load_replay_buffer(a.data, keys=[*cfg["obs_spec"], "action"])
    sampler = SequenceSampler(buf, np.arange(buf.n_episodes), cfg["n_obs_steps"], cfg["horizon"])
    rows = np.random.default_rng(0).integers(0, len(sampler), min(a.windows, len(sampler)))
    batch = sampler.get(rows)
    obs = {k: norm.normalize(k, torch.from_numpy(v)) for k, v in batch.items() if k != "action"}
    x1 = norm.normalize("action", torch.from_numpy(batch["action"]))
    noise = torch.randn(x1.shape, generator=torch.Generator().manual_seed(0))
    cells = []
    with torch.no_grad():
        base = sample(model, obs, noise, 1)["actions"]
        for d in range(0, K + 1):
            mask = torch.zeros(x1.shape[:2], dtype=torch.bool)
            mask[:, :d] = True
            plain = float(((base - x1) ** 2)[:, d:].mean())
            for name, pre in (("demonstration", x1), ("own prediction", base)):
                out = sample(model, obs, noise, 1, prefix=pre, prefix_mask=mask)["actions"]
                cells.append({"d": d, "prefix": name, "mse_after_prefix": float(((out - x1) ** 2)[:, d:].mean()),
                              "mse_after_prefix_without_it": plain})
                print(f"d = {d}, prefix {name:15s}: MSE after it {cells[-1]['mse_after_prefix']:.5f} "
                      f"(the chunk without a prefix: {plain:.5f})")
    res = {"ckpt": a.ckpt, "data": a.data, "windows": int(len(rows)), "window_seed": 0, "noise_seed": 0,
           "rtc_max_delay": K, "training": cfg.get("training", {}), "code_revision": code_revision(),
           "command": " ".join(["python", "experiments/diag_rtc_prefix.py", *(argv if argv is not None else sys.argv[1:])]),
           "cells": cells}
    write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
