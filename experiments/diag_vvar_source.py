"""What does v_var's energy measure at NFE 1: the scene, or the noise the one step starts from? (a script)

    python experiments/diag_vvar_source.py --ckpt checkpoints/dexart-bucket-small --env dexart-bucket \\
        --data data/dexart-bucket-val.zarr --episodes 50 --out results/experiments/diag_vvar_source_bucket.json

At NFE 1 the field carries the noise X_0 to the chunk X_1 in one step, v = X_1 - X_0, so its variant
part v_var must also cancel X_0's share in the variant bins. The HKFFN's readouts act step by step,
so along tau v_var lies in the variant bins of the frozen mask (policy/hkffn.py), and the chunk's
own variant band is P_var X_1 = P_var X_0 + v_var: v_var with the noise taken out.

1. Held-out windows (256 fixed draws, seed 0) x 16 noise draws: the per-step energy of v_var against
   that of P_var X_0 (Pearson r, and the mean levels, beside the demonstrations' own P_var X_1); and
   the variance of a chunk's mean v_var energy between noise draws for one observation against
   between observations (noise averaged).
2. Closed loop (kf-eval's runner and analysis, koopmanflow/telemetry/analysis.py, the checkpoint's
   alpha): v_var's event correlation, and the same episodes with energy_var replaced by the
   chunk's own variant-band energy |P_var X_1|^2 (normalised action units): does the noise-free
   part follow contact?
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch


def _band(x: torch.Tensor, bins: list[int]) -> torch.Tensor:
    """The part of x (B, T, A) in the given RFFT bins along tau."""
    F = torch.fft.rfft(x.double(), dim=1)
    keep = torch.zeros(F.shape[1], dtype=torch.bool)
    keep[bins] = True
    F[:, ~keep] = 0
    return torch.fft.irfft(F, n=x.shape[1], dim=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", required=True)
    ap.add_argument("--data", required=True, help="held-out demonstrations (a kf-collect zarr)")
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--noises", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from koopmanflow.client import InProcessSource
    from koopmanflow.client.runner import run_episodes
    from koopmanflow.envs import make_env
    from koopmanflow.evaluate import write_json
    from koopmanflow.policy.checkpoint import code_revision
    from koopmanflow.policy.dataset import SequenceSampler, load_replay_buffer
    from koopmanflow.policy.sampling import sample
    from koopmanflow.server.local_policy import LocalPolicy

    torch.set_num_threads(1)
    pol = LocalPolicy.load(a.ckpt)
    rt = pol.runtime
    masks = rt.model.frequency_masks()
    if "readout" not in masks:
        raise SystemExit(f"{a.ckpt} has no HKFFN readout: no v_var to look at")
    bins = masks["readout"]["bins_variant"]
    if not bins:
        raise SystemExit(f"{a.ckpt} froze an empty variant branch: v_var is 0")
    alpha = float(rt.model.cfg.alpha)

    buf = load_replay_buffer(a.data, keys=[*rt.obs_spec, "action"])
    sampler = SequenceSampler(buf, np.arange(buf.n_episodes), rt.n_obs_steps, rt.horizon)
    rows = np.random.default_rng(0).integers(0, len(sampler), min(a.windows, len(sampler)))
    batch = sampler.get(rows)
    obs = {k: rt.normalizer.normalize(k, torch.from_numpy(v)) for k, v in batch.items() if k != "action"}
    x1 = rt.normalizer.normalize("action", torch.from_numpy(batch["action"]))
    e_var, e_noise = [], []
    with torch.no_grad():
        for i in range(a.noises):
            noise = torch.randn(x1.shape, generator=torch.Generator().manual_seed(i))
            e_var.append(sample(rt.model, obs, noise, 1)["energy_var"].double().numpy())
            e_noise.append(_band(noise, bins).pow(2).sum(-1).numpy())
    E, N = np.stack(e_var), np.stack(e_noise)  # (noise draw, window, tau)
    chunk = E.mean(2)
    offline = {"windows": int(len(rows)), "window_seed": 0, "noise_draws": a.noises,
               "r_v_var_vs_noise_band": float(np.corrcoef(E.ravel(), N.ravel())[0, 1]),
               "mean_energy_v_var": float(E.mean()), "mean_energy_noise_band": float(N.mean()),
               "mean_energy_demo_band": float(_band(x1, bins).pow(2).sum(-1).mean()),
               "chunk_v_var_variance_between_noises": float(chunk.var(0).mean()),
               "chunk_v_var_variance_between_observations": float(chunk.mean(0).var())}
    print(f"v_var energy against the noise's variant band: r = {offline['r_v_var_vs_noise_band']:.3f}; levels "
          f"{offline['mean_energy_v_var']:.3g} / {offline['mean_energy_noise_band']:.3g} (the demonstrations' band: "
          f"{offline['mean_energy_demo_band']:.3g}); a chunk's mean varies {offline['chunk_v_var_variance_between_noises']:.3g} "
          f"between noises, {offline['chunk_v_var_variance_between_observations']:.3g} between observations")

    class ChunkBand:
        """The same policy with energy_var := the chunk's own variant-band energy (normalised units)."""

        def __init__(self, p):
            self.p = p

        def __getattr__(self, k):
            return getattr(self.p, k)

        def infer(self, o, **kw):
            out = dict(self.p.infer(o, **kw))
            x = rt.normalizer.normalize("action", torch.from_numpy(np.asarray(out["actions"])))
            out["energy_var"] = _band(x, bins).pow(2).sum(-1).float().numpy()
            return out

    env = make_env(a.env)
    closed = {}
    for name, p in (("v_var", pol), ("chunk_band", ChunkBand(pol))):
        s = run_episodes(env, InProcessSource(p), episodes=a.episodes, seed=100000, env_id=a.env, analysis_alpha=alpha)
        an = s.analysis or {}
        closed[name] = {"success_rate": s.success_rate, **{k: v for k, v in an.items() if k.startswith("corr")}}
        print(f"{name}: success {s.success_rate:.2f}, event correlation {an.get('corr_v_var')}, within "
              f"{an.get('corr_v_var_within')}, change {an.get('corr_v_var_change')} (naive high-pass "
              f"{an.get('corr_naive_highpass')})")
    env.close()
    res = {"ckpt": a.ckpt, "env": a.env, "data": a.data, "horizon": rt.horizon, "bins_variant": bins, "alpha": alpha,
           "episodes": a.episodes, "episode_seed": 100000, "offline": offline, "closed_loop": closed,
           "code_revision": code_revision(),
           "command": " ".join(["python", "experiments/diag_vvar_source.py", *(argv if argv is not None else sys.argv[1:])])}
    write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
