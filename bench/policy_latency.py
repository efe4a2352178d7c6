"""Batch-1 CPU latency of KoopmanFlow against its baselines, and the DMD Gram form against a naive solve.

    python bench/policy_latency.py [--configs small paper] [--reps 60 60 4] [--threads 1 1 2] [--runs 3]

Per config, in one run (round-robin over the variants, medians, so machine noise hits every variant
alike; in each round a variant gets one untimed call, then timed ones, so it runs warm as a server would):
  koopmanflow NFE 1, the same backbone without HKFFN (cfm) at NFE 1, fm at NFE 10;
  localized DMD over the chunk in the push-through Gram form vs. the naive d x d closed form.
Writes results/bench/policy.json with hkffn_overhead_ratio, speedup_vs_fm10, dmd_gram_speedup per config.
With --runs N the whole measurement repeats N times back to back: every run is kept (with the machine's
load average before and after it, since this VM is shared), and the headline figures are the run with the
median speedup_vs_fm10.
Targets (issue 2): hkffn_overhead_ratio <= 1.25, speedup_vs_fm10 >= 6.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from koopmanflow.policy.config import get_preset
from koopmanflow.policy.dmd import k_loc_naive, localized_dmd, window_starts
from koopmanflow.policy.model import KoopmanFlowNet
from koopmanflow.policy.sampling import sample

SPEC = {"agent_pos": {"shape": [32], "dtype": "float32"}, "point_cloud": {"shape": [512, 3], "dtype": "float32"}}
ACTION_DIM = 26


def _timer(fn, reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def bench_config(name: str, reps: int) -> dict:
    variants = {"koopmanflow_nfe1": (name, 1), "no_hkffn_nfe1": (f"{name}:cfm", 1), "fm_nfe10": (f"{name}:fm", 10)}
    fns = {}
    torch.manual_seed(0)
    params = {}
    for key, (cfg, nfe) in variants.items():
        p = get_preset(cfg)
        m = KoopmanFlowNet(p.model, SPEC, ACTION_DIM).fold_for_inference()  # as the runtime serves it
        params[key] = m.num_params()
        T, S = p.model.horizon, p.model.n_obs_steps
        obs = {"agent_pos": torch.randn(1, S, 32), "point_cloud": torch.randn(1, S, 512, 3)}
        x0 = torch.randn(1, T, ACTION_DIM)
        fns[key] = (lambda m=m, obs=obs, x0=x0, nfe=nfe: sample(m, obs, x0, nfe))
    # the DMD step alone, on the variant branch's latents of this config
    p = get_preset(name)
    T, d, w = p.model.horizon, p.model.dynamic_dim, p.model.window
    Z = torch.randn(1, T, d)
    st = window_starts(T, w)

    def dmd_gram():  # what the model runs: push-through form, one m x m solve per window
        return localized_dmd(Z, w, p.model.dmd_lambda)

    def dmd_naive():  # Eq. 4 verbatim: a d x d solve per window, then the one-step readout K_loc Z_{tau-1}
        Zd = Z.double()
        win = Zd.unfold(1, w, 1)
        K = k_loc_naive(win[..., :-1], win[..., 1:], p.model.dmd_lambda)  # (1, n_win, d, d)
        prev = torch.cat([Zd[:, :1], Zd[:, :-1]], dim=1)
        out = (K[:, st] @ prev.unsqueeze(-1)).squeeze(-1)
        return torch.cat([Zd[:, :1], out[:, 1:]], dim=1)

    assert torch.allclose(dmd_gram().double(), dmd_naive(), rtol=1e-3, atol=1e-4)
    fns["dmd_gram"], fns["dmd_naive"] = dmd_gram, dmd_naive
    with torch.inference_mode():
        for f in fns.values():  # warm-up
            for _ in range(3):
                f()
        times = {k: [] for k in fns}
        for _ in range(reps):  # round-robin over variants so machine drift hits all alike; within a round,
            for k, f in fns.items():  # one untimed call first, so each is timed warm, as a server runs it
                f()
                times[k] += _timer(f, 10 if k.startswith("dmd") else 3)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "params": params,
        "median_ms": {k: round(v, 4) for k, v in med.items()},
        "p90_ms": {k: round(sorted(v)[int(0.9 * (len(v) - 1))], 4) for k, v in times.items()},
        "p10_ms": {k: round(sorted(v)[int(0.1 * (len(v) - 1))], 4) for k, v in times.items()},
        "hkffn_overhead_ratio": round(med["koopmanflow_nfe1"] / med["no_hkffn_nfe1"], 3),
        "speedup_vs_fm10": round(med["fm_nfe10"] / med["koopmanflow_nfe1"], 3),
        "dmd_gram_speedup": round(med["dmd_naive"] / med["dmd_gram"], 3),
        "horizon": T, "dynamic_dim": d, "tau_w": w,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["small", "small-h16", "paper"])
    ap.add_argument("--reps", type=int, nargs="+", default=[30], help="rounds: one number, or one per config")
    ap.add_argument("--threads", type=int, nargs="+", default=[2],
                    help="torch threads: one number for every config, or one per config")
    ap.add_argument("--runs", type=int, default=1, help="repeat the whole measurement, keep every run")
    ap.add_argument("--out", default="results/bench/policy.json")
    a = ap.parse_args()
    def per_config(flag: str, vals: list[int]) -> dict[str, int]:
        if len(vals) not in (1, len(a.configs)):
            ap.error(f"{flag} takes one number or one per config ({len(a.configs)}), got {len(vals)}")
        return dict(zip(a.configs, vals * len(a.configs) if len(vals) == 1 else vals))

    threads, reps = per_config("--threads", a.threads), per_config("--reps", a.reps)
    res = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "threads": threads,
                       "reps": reps, "torch": torch.__version__}, "configs": {}}
    for c in a.configs:
        torch.set_num_threads(threads[c])
        runs = []
        for i in range(a.runs):
            print(f"[bench_policy] {c} run {i + 1}/{a.runs} ...", flush=True)
            load0 = os.getloadavg()
            r = bench_config(c, reps[c])
            r["loadavg_1min"] = [round(load0[0], 2), round(os.getloadavg()[0], 2)]  # before, after
            runs.append(r)
            print(f"  {json.dumps({k: r[k] for k in ('hkffn_overhead_ratio', 'speedup_vs_fm10', 'dmd_gram_speedup')})} "
                  f"median ms {r['median_ms']} load {r['loadavg_1min']}", flush=True)
        order = sorted(range(len(runs)), key=lambda j: runs[j]["speedup_vs_fm10"])
        head = dict(runs[order[len(order) // 2]])
        if len(runs) > 1:
            head["runs"] = [{k: r[k] for k in ("hkffn_overhead_ratio", "speedup_vs_fm10", "dmd_gram_speedup",
                                                "median_ms", "loadavg_1min")} for r in runs]
        res["configs"][c] = head
    res["targets"] = {"hkffn_overhead_ratio": "<= 1.25", "speedup_vs_fm10": ">= 6"}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
