"""Training throughput of kf-train (samples/s): the plain computation against kf-train's default, and where a step goes.

    python bench/train_speed.py [--config small] [--steps 20] [--rounds 3] [--threads 2]
                                [--quality-data data/laptop.zarr --quality-steps 300] [--out results/bench/train.json]

For each batch shape (dexart-bucket: 30-d state, 2 x 512 points, 30-d action; MetaWorld: 9-d state,
2 x 512 points, 4-d action; batch 128, `small`), one optimiser step is kf-train's own ``train_step``
(policy/train.py) on a synthetic replay buffer of that shape. Three variants, measured in one run,
round-robin (``--rounds`` rounds of ``--steps`` timed steps each, medians), so machine noise hits both:
- ``plain``: ``train.shortcuts=false``, the computation written out as the paper states it;
- ``shortcuts``: the exact rearrangements (the selected-point backward of the point-cloud encoder and
  its autograd-free pass in cache-sized chunks, the value-last cross-attention with the point tokens'
  projection folded into it and the self-attention over the T action tokens written out, in the
  student and the EMA teacher, the teacher's two evaluations in one call, fused AdamW and a one-pass
  EMA update), eager. The same values and gradients up to float rounding
  (tests/policy/test_train_speed.py);
- ``default``: what kf-train runs at ``small``: the shortcuts and ``train.compile`` (torch.compile of
  the encoders and the velocity field of student and teacher; its compile time is ``warmup_s``);
- ``bf16``: ``default`` with ``train.precision=bf16`` (the forward passes under autocast to bfloat16);
  ``speedup_bf16`` is its speed over ``default``, and the quality check adds its held-out MSE;
- ``filed``: ``plain`` with L_decoupled on, the step as it was when the 3x target was set (``small``
  has trained without L_decoupled since, for its fit); ``speedup_vs_filed`` mixes the
  rearrangements with one loss term fewer and is reported beside ``speedup``, not instead of it.
Every variant has its frequency masks frozen, as a run has after its warm-up (10% of the steps).
Each part's share of a step (data loading, encoders, student velocity, EMA teacher, backward,
optimiser, EMA update) comes from torch.profiler ranges (``kf/...``) over a separate profiled round.

Quality (``--quality-data``): kf-train runs on the same data and seed (filed, plain, default, bf16), for
``--quality-steps`` steps at batch 128; their held-out NFE-1 MSE (kf-train's own validation, the same
fixed draws) at equal samples seen is written beside the speeds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from koopmanflow.policy.checkpoint import code_revision
from koopmanflow.policy.config import get_preset
from koopmanflow.policy.dataset import ReplayBuffer, SequenceSampler
from koopmanflow.policy.ema import EMA
from koopmanflow.policy.model import KoopmanFlowNet
from koopmanflow.policy.normalizer import Normalizer
from koopmanflow.policy.shortcuts import Shortcuts
from koopmanflow.policy.train import LossModule, make_optimizer, train, train_step

SHAPES = {"dexart-bucket": (30, 30), "metaworld": (9, 4)}  # (state dim, action dim); 512 points each
PARTS = ("kf/data", "kf/encoders", "kf/student_velocity", "kf/teacher", "kf/backward", "kf/optimizer", "kf/ema_update")


def synthetic_buffer(state_dim: int, action_dim: int, episodes: int = 100, length: int = 200, seed: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    n = episodes * length
    t = np.linspace(0, 1, length, dtype=np.float32)
    data = {
        "agent_pos": (rng.normal(size=(episodes, 1, state_dim)) + np.sin(6 * t)[None, :, None]).reshape(n, state_dim),
        "point_cloud": rng.uniform(-0.3, 0.3, (n, 512, 3)),
        "action": np.tanh(rng.normal(size=(episodes, 1, action_dim)) + np.cos(4 * t)[None, :, None]).reshape(n, action_dim),
    }
    return ReplayBuffer({k: v.astype(np.float32) for k, v in data.items()}, np.arange(1, episodes + 1) * length)


# (shortcuts, compile, L_decoupled on, train.precision). "filed" is the step as it was when the speed target was set: the
# plain computation with L_decoupled (lambda_dec 0.5), which `small` then trained with; `small` has trained
# without it since (held-out MSE 0.00042 against 0.00092, results/experiments/diag_fit_gap.json), so the default's
# speed-up over it mixes the rearrangements with one loss term fewer, and is reported apart.
VARIANTS = {"filed": (False, False, True, "fp32"), "plain": (False, False, None, "fp32"),
            "shortcuts": (True, False, None, "fp32"), "default": (True, True, None, "fp32"),
            "bf16": (True, True, None, "bf16")}


class Variant:
    def __init__(self, config: str, buf: ReplayBuffer, shortcuts: bool, compiled: bool = False,
                 decoupled: bool | None = None, precision: str = "fp32", seed: int = 0):
        p = get_preset(config)
        self.tc, mc = p.train, p.model
        self.tc.shortcuts, self.tc.compile, self.tc.precision = shortcuts, compiled, precision
        if decoupled is not None:
            self.tc.use_decoupled = decoupled
        torch.manual_seed(seed)
        self.sampler = SequenceSampler(buf, np.arange(buf.n_episodes), mc.n_obs_steps, mc.horizon)
        self.norm = Normalizer.fit({k: v[::10] for k, v in buf.data.items()})
        self.model = KoopmanFlowNet(mc, buf.obs_spec(), buf.action_dim, shortcuts=Shortcuts.training(shortcuts)).train()
        self.model.freeze_frequency_masks()  # the steady state of a run: the mask frozen after its warm-up
        self.ema = EMA(self.model, self.tc.ema_max_decay, self.tc.ema_power, fused=shortcuts)
        self.ema.model.set_shortcuts(Shortcuts.teacher(shortcuts))  # as kf-train sets its teacher
        self.opt = make_optimizer(self.model, self.tc)
        self.loss_mod = LossModule(self.model, compiled=compiled)
        self.step = 0
        self.compile_s = 0.0

    def run(self, n: int) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            train_step(self.loss_mod, self.model, self.ema, self.opt, self.sampler, self.norm, self.tc, self.step)
            self.step += 1
        return (time.perf_counter() - t0) / n

    def shares(self, n: int) -> dict[str, float]:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            total = self.run(n) * n
        ms = {e.key: e.cpu_time_total / 1e3 / n for e in prof.key_averages() if e.key in PARTS}
        out = {k.removeprefix("kf/"): round(ms.get(k, 0.0), 2) for k in PARTS}
        out["step_ms_profiled"] = round(total / n * 1e3, 2)
        out["other_ms"] = round(out["step_ms_profiled"] - sum(out[k.removeprefix("kf/")] for k in PARTS), 2)
        return out


def bench_shape(name: str, config: str, steps: int, rounds: int) -> dict:
    S, A = SHAPES[name]
    buf = synthetic_buffer(S, A)
    variants = {k: Variant(config, buf, *v) for k, v in VARIANTS.items()}
    batch = variants["plain"].tc.batch_size
    for v in variants.values():
        t0 = time.perf_counter()
        v.run(3)  # warm-up (the compiled variant compiles here)
        v.compile_s = round(time.perf_counter() - t0, 1)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(rounds):
        for k, v in variants.items():
            times[k].append(v.run(steps))
    res = {"batch_size": batch, "params": variants["plain"].model.num_params()}
    for k, v in variants.items():
        med = statistics.median(times[k])
        res[k] = {"step_s_median": round(med, 4), "step_s_rounds": [round(x, 4) for x in times[k]],
                  "samples_per_s": round(batch / med, 1), "warmup_s": v.compile_s,
                  "parts_ms": v.shares(max(3, steps // 4))}
    res["speedup_shortcuts"] = round(res["shortcuts"]["samples_per_s"] / res["plain"]["samples_per_s"], 3)
    res["speedup"] = round(res["default"]["samples_per_s"] / res["plain"]["samples_per_s"], 3)
    res["speedup_vs_filed"] = round(res["default"]["samples_per_s"] / res["filed"]["samples_per_s"], 3)
    res["speedup_bf16"] = round(res["bf16"]["samples_per_s"] / res["default"]["samples_per_s"], 3)
    return res


def quality(data: str, config: str, steps: int, overrides: list[str]) -> dict:
    out = {"data": data, "config": config, "steps": steps, "overrides": overrides}
    with tempfile.TemporaryDirectory() as tmp:
        for k in ("filed", "plain", "default", "bf16"):
            sc, comp, dec, prec = VARIANTS[k]
            t0 = time.perf_counter()
            h = train(data, config, Path(tmp) / k, steps=steps, overrides=[
                *overrides, f"train.shortcuts={str(sc).lower()}", f"train.compile={str(comp).lower()}",
                f"train.ckpt_every={max(1, steps // 3)}", f"train.precision={prec}",
                *([f"train.use_decoupled={str(dec).lower()}"] if dec is not None else [])], progress=False)
            out[k] = {"val": h["val"], "wall_s": round(time.perf_counter() - t0, 1),
                      "final_train_loss": h["train"][-1]["loss"]}
    a, b = out["plain"]["val"][-1]["val_mse_nfe1"], out["default"]["val"][-1]["val_mse_nfe1"]
    out["val_mse_nfe1_ratio"] = round(b / a, 4)
    out["wall_speedup"] = round(out["plain"]["wall_s"] / out["default"]["wall_s"], 3)
    f = out["filed"]["val"][-1]["val_mse_nfe1"]
    out["val_mse_nfe1_ratio_vs_filed"] = round(b / f, 4)
    out["wall_speedup_vs_filed"] = round(out["filed"]["wall_s"] / out["default"]["wall_s"], 3)
    out["val_mse_nfe1_ratio_bf16"] = round(out["bf16"]["val"][-1]["val_mse_nfe1"] / b, 4)  # bf16 / default
    out["wall_speedup_bf16"] = round(out["default"]["wall_s"] / out["bf16"]["wall_s"], 3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="torch threads (kf-train's default: 2)")
    ap.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    ap.add_argument("--quality-data", default=None, help="a replay buffer for the quality check (e.g. data/laptop.zarr)")
    ap.add_argument("--quality-steps", type=int, default=300)
    ap.add_argument("--quality-set", action="append", default=["model.alpha=0.8"], metavar="KEY=VALUE")
    ap.add_argument("--out", default="results/bench/train.json")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    res = {"bench": "train_speed", "command": " ".join(["python", *sys.argv]), "config": a.config,
           "threads": a.threads, "torch": torch.__version__, "machine": platform.machine(),
           "cpus": os.cpu_count(), "load_avg_before": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d %H:%M"),
           "commit": code_revision(),
           "shapes": {}}
    for s in a.shapes:
        res["shapes"][s] = bench_shape(s, a.config, a.steps, a.rounds)
        r = res["shapes"][s]
        print(f"{s}: plain {r['plain']['samples_per_s']} samples/s, shortcuts {r['shortcuts']['samples_per_s']}, "
              f"default (shortcuts + compile) {r['default']['samples_per_s']}: x{r['speedup']}; as filed (plain, "
              f"with L_decoupled) {r['filed']['samples_per_s']}: x{r['speedup_vs_filed']}; bf16 "
              f"{r['bf16']['samples_per_s']}: x{r['speedup_bf16']} over default", flush=True)
    if a.quality_data:
        res["quality"] = quality(a.quality_data, a.config, a.quality_steps, a.quality_set)
        q = res["quality"]
        print(f"quality on {a.quality_data}, {a.quality_steps} steps: val NFE-1 MSE plain "
              f"{q['plain']['val'][-1]['val_mse_nfe1']:.5f}, default {q['default']['val'][-1]['val_mse_nfe1']:.5f} "
              f"(ratio {q['val_mse_nfe1_ratio']}); wall x{q['wall_speedup']}; bf16 / default MSE "
              f"{q['val_mse_nfe1_ratio_bf16']}, wall x{q['wall_speedup_bf16']}", flush=True)
    res["load_avg_after"] = os.getloadavg()[0]
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=1) + "\n")
    tmp.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
