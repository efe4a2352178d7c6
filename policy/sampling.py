"""Sampling: Euler integration of the learned velocity from noise X_0 (t = 0) to actions X_1 (t = 1).

NFE = 1 (the default, paper Alg. E.2): X_1 = X_0 + v(X_0, t=0, dt=1). NFE = k: k Euler steps of dt = 1/k.
Energies returned with every chunk, from the last Euler step (what Rerun shows):
    energy_inv[tau] = sum_a v_inv[tau, a]^2,  energy_var[tau] = sum_a v_var[tau, a]^2.
For models without an HKFFN (fm, cfm, mlp_readout) the whole |v|^2 is reported as energy_inv and
energy_var is 0 (ours: the monolithic field has no variant part).
"""

from __future__ import annotations

import torch

from .model import KoopmanFlowNet


@torch.no_grad()
def sample(model: KoopmanFlowNet, obs: dict[str, torch.Tensor], noise: torch.Tensor, nfe: int = 1,
           prefix: torch.Tensor | None = None, prefix_mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """obs: normalised tensors (B, n_obs, ...); noise X_0 (B, T, A). Returns normalised actions and energies.
    ``prefix`` (B, T, A, normalised) where ``prefix_mask`` (B, T) is true: the committed actions of
    training-time RTC (``model.rtc_max_delay``), held at their values through every Euler step and
    given to the model as such; the returned chunk holds them there."""
    if nfe < 1:
        raise ValueError(f"nfe must be >= 1, got {nfe}")
    c, tok = model.encode_obs(obs)
    x = noise
    B = x.shape[0]
    held = prefix is not None and prefix_mask is not None and model.cfg.rtc_max_delay > 0
    m = prefix_mask.unsqueeze(-1) if held else None
    if held:
        x = torch.where(m, prefix, x)
    dt = 1.0 / nfe
    out = None
    for i in range(nfe):
        t = torch.full((B,), i * dt, device=x.device)
        out = model.velocity(x, t, torch.full((B,), dt, device=x.device), c, tok,
                             prefix_mask=prefix_mask if held else None)
        x = x + dt * out.v  # Euler step
        if held:
            x = torch.where(m, prefix, x)
    if out.v_inv is not None:
        e_inv, e_var = out.v_inv.pow(2).sum(-1), out.v_var.pow(2).sum(-1)
    else:
        e_inv, e_var = out.v.pow(2).sum(-1), torch.zeros(x.shape[:2], device=x.device)
    return {"actions": x, "energy_inv": e_inv, "energy_var": e_var}
