"""What does v_var's energy measure at NFE 1: the scene, or the noise the one step starts from? (a script)

    python experiments/diag_vvar_source.py --ckpt checkpoints/dexart-bucket-small --env dexart-bucket \\
        --data data/dexart-bucket-val.zarr --episodes 50 --out results/experiments/diag_vvar_source_bucket.json

At NFE 1 the field carries the noise X_0 to the chunk X_1 in one step, v = X_1 - X_0, so in the
variant bins of the frozen mask (P_var: the projection onto them along tau, policy/hkffn.py) the
field must cancel the noise: P_var v = P_var X_1 - P_var X_0. Which share of that v_var carries is
measured, not assumed (its lift has a GELU and the DMD mixes steps, so v_var is not confined to the
variant bins).

1. Held-out windows (256 fixed draws, seed 0) x 16 noise draws: the per-step energy of v_var against
   that of P_var X_0 (Pearson r, and the mean levels, beside the demonstrations' own P_var X_1);
   the share of v_var's energy in the variant bins and of v_inv's there; and the variance of a
   chunk's mean v_var energy between noise draws for one observation against between observations
   (the latter unbiased: the noise's share of the noise-averaged means taken out).
2. Closed loop (kf-eval's runner and analysis, koopmanflow/telemetry/analysis.py, the checkpoint's
   alpha): v_var's event correlation, and the same episodes with energy_var replaced by the
   chunk's own variant-band energy |P_var X_1|^2 (normalised action units, no noise in it): does
   the part of the chunk in the variant bins follow contact?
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
    e_var, e_noise, share_var, share_inv = [], [], [], []
    B = x1.shape[0]
    with torch.no_grad():
        c, tok = rt.model.encode_obs(obs)
        for i in range(a.noises):
            noise = torch.randn(x1.shape, generator=torch.Generator().manual_seed(i))
            out = rt.model.velocity(noise, torch.zeros(B), torch.ones(B), c, tok)  # the NFE-1 step (policy/sampling.py)
            e_var.append(out.v_var.double().pow(2).sum(-1).numpy())
            e_noise.append(_band(noise, bins).pow(2).sum(-1).numpy())
            share_var.append(float(_band(out.v_var, bins).pow(2).sum() / out.v_var.double().pow(2).sum()))
            share_inv.append(float(_band(out.v_inv, bins).pow(2).sum() / out.v_inv.double().pow(2).sum()))
        check = sample(rt.model, obs, noise, 1)["energy_var"].double().numpy()
        assert np.allclose(check, e_var[-1], rtol=1e-4, atol=1e-6), "the direct step differs from sample()"
    E, N = np.stack(e_var), np.stack(e_noise)  # (noise draw, window, tau)
    chunk = E.mean(2)  # (noise draw, window): a chunk's mean v_var energy
    within = float(chunk.var(0, ddof=1).mean())  # between noise draws, one observation
    between = float(chunk.mean(0).var(ddof=1) - within / a.noises)  # between observations, noise share removed
    offline = {"windows": int(len(rows)), "window_seed": 0, "noise_draws": a.noises,
               "r_v_var_vs_noise_band": float(np.corrcoef(E.ravel(), N.ravel())[0, 1]),
               "mean_energy_v_var": float(E.mean()), "mean_energy_noise_band": float(N.mean()),
               "mean_energy_demo_band": float(_band(x1, bins).pow(2).sum(-1).mean()),
               "share_of_v_var_energy_in_variant_bins": float(np.mean(share_var)),
               "share_of_v_inv_energy_in_variant_bins": float(np.mean(share_inv)),
               "chunk_v_var_variance_between_noises": within,
               "chunk_v_var_variance_between_observations": between}
    print(f"v_var energy against the noise's variant band: r = {offline['r_v_var_vs_noise_band']:.3f}; levels "
          f"{offline['mean_energy_v_var']:.3g} / {offline['mean_energy_noise_band']:.3g} (the demonstrations' band: "
          f"{offline['mean_energy_demo_band']:.3g}); in the variant bins: {offline['share_of_v_var_energy_in_variant_bins']:.3f} "
          f"of v_var's energy, {offline['share_of_v_inv_energy_in_variant_bins']:.3f} of v_inv's; a chunk's mean varies "
          f"{within:.3g} between noises, {between:.3g} between observations")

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

    closed = {}
    env = make_env(a.env) if a.episodes > 0 else None
    for name, p in (("v_var", pol), ("chunk_band", ChunkBand(pol))) if env is not None else ():
        s = run_episodes(env, InProcessSource(p), episodes=a.episodes, seed=100000, env_id=a.env, analysis_alpha=alpha)
        an = s.analysis or {}
        closed[name] = {"success_rate": s.success_rate, **{k: v for k, v in an.items() if k.startswith("corr")}}
        print(f"{name}: success {s.success_rate:.2f}, event correlation {an.get('corr_v_var')}, within "
              f"{an.get('corr_v_var_within')}, change {an.get('corr_v_var_change')} (naive high-pass "
              f"{an.get('corr_naive_highpass')})")
    if env is not None:
        env.close()
    res = {"ckpt": a.ckpt, "env": a.env, "data": a.data, "horizon": rt.horizon, "bins_variant": bins, "alpha": alpha,
           "episodes": a.episodes, "episode_seed": 100000, "offline": offline, "closed_loop": closed,
           "code_revision": code_revision(),
           "command": " ".join(["python", "experiments/diag_vvar_source.py", *(argv if argv is not None else sys.argv[1:])])}
    write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
