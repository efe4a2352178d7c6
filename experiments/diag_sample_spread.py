"""Could picking one of N sampled chunks smooth the seams? (bidirectional decoding's backward coherence; a script)

    python experiments/diag_sample_spread.py --ckpt runs/rtc/metaworld-dial-turn-ladder-metaworld-koopmanflow-seed0 \\
        --data data/dial-turn-val.zarr --out results/experiments/diag_sample_spread_dial_turn.json

Bidirectional decoding (Liu et al. 2024) samples N chunks and executes the one most coherent with the
chunk now running. It helps only where the samples differ by as much as the seams they are to hide.
On 256 held-out windows (fixed draws, seed 0) from the demonstrations' own observations this
measures, in env units:
- the spread of N NFE-1 chunks drawn with different noises for one observation (mean |a - mean a|);
- the motion inside a chunk, mean |a_(i+1) - a_i|;
- the seam when the chunk for step t + n (n executed) follows the chunk for step t, as kf-eval's
  seam ratio does: |first new action - last executed old action| over the motion inside, for one
  sample and for the most coherent of N (the smallest such seam: the best that picking can do).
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
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from koopmanflow.evaluate import write_json
    from koopmanflow.policy.checkpoint import code_revision
    from koopmanflow.policy.dataset import SequenceSampler, load_replay_buffer
    from koopmanflow.policy.runtime import PolicyRuntime

    torch.set_num_threads(1)
    rt = PolicyRuntime.load(a.ckpt)
    n = rt.n_action_steps
    buf = load_replay_buffer(a.data, keys=[*rt.obs_spec, "action"])
    sampler = SequenceSampler(buf, np.arange(buf.n_episodes), rt.n_obs_steps, rt.horizon)
    ok = np.flatnonzero(sampler.index + n <= sampler.hi)  # windows whose step t + n is in the same episode
    rows = np.sort(np.random.default_rng(0).choice(ok, min(a.windows, len(ok)), replace=False))
    now, nxt = sampler.get(rows), sampler.get(rows + n)

    def draws(batch: dict, base: int) -> np.ndarray:  # (N, B, T, A), one noise seed per sample and row
        obs = {k: batch[k] for k in rt.obs_spec}
        return np.stack([rt.predict(obs, seeds=[base + 100_000 * i + j for j in range(len(rows))])["actions"]
                         for i in range(a.samples)])

    with torch.no_grad():
        old, new = draws(now, 0), draws(nxt, 50_000)
    inside = float(np.abs(np.diff(old, axis=2)).mean())
    spread = float(np.abs(old - old.mean(0, keepdims=True)).mean())
    last = old[0][:, n - 1]  # the old chunk's last executed action, one sample
    seams = np.abs(new[:, :, 0] - last[None]).mean(-1)  # (N, B): each new sample's seam
    one, best = float(seams[0].mean()), float(seams.min(0).mean())
    res = {"ckpt": a.ckpt, "data": a.data, "windows": int(len(rows)), "window_seed": 0, "samples": a.samples,
           "horizon": rt.horizon, "n_action_steps": n, "sample_spread": spread, "motion_inside": inside,
           "seam_one_sample": one, "seam_best_of_n": best, "seam_ratio_one_sample": one / inside,
           "seam_ratio_best_of_n": best / inside, "code_revision": code_revision(),
           "command": " ".join(["python", "experiments/diag_sample_spread.py",
                                *(argv if argv is not None else sys.argv[1:])])}
    print(f"{a.ckpt}: spread {spread:.4f}, motion inside {inside:.4f}; seam ratio one sample {one / inside:.2f}, "
          f"best of {a.samples} {best / inside:.2f}")
    write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
