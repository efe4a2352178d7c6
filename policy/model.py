"""KoopmanFlowNet: observation encoders + DiT backbone + readout (HKFFN, linear or MLP).

The network predicts the flow velocity v(X_t, t, dt | obs) over a chunk of T action steps.
- koopmanflow: terminal HKFFN, v = v_inv + v_var (paper Eq. 3)
- fm, cfm: the same backbone with DiT's linear readout (monolithic v)
- mlp_readout: the ablation where the HKFFN is replaced by an MLP of similar size
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from . import fast
from .config import ModelConfig
from .dit import Attention, DiTBlock, FinalNorm, GaussianFourier, sinusoidal_embedding
from .encoders import ObsEncoder, PointCloudEncoder
from .hkffn import FourierFilter, HybridKoopmanFFN, VariantBranch, describe_mask
from .shortcuts import Shortcuts


@dataclass
class VelocityOut:
    v: torch.Tensor
    v_inv: torch.Tensor | None = None
    v_var: torch.Tensor | None = None
    recon: torch.Tensor | None = None


class KoopmanFlowNet(nn.Module):
    """``shortcuts``: the exact rearrangements it computes with (policy/shortcuts.py; default: the
    serving path); ``set_shortcuts`` changes them where a copy is set up for another use."""

    def __init__(self, cfg: ModelConfig, obs_spec: dict[str, dict], action_dim: int,
                 shortcuts: Shortcuts = Shortcuts()):
        super().__init__()
        cfg.validate()
        self.cfg, self.action_dim = cfg, action_dim
        D, T = cfg.d_model, cfg.horizon
        self.obs_encoder = ObsEncoder(cfg, obs_spec)
        self.action_in = nn.Linear(action_dim, D)
        if cfg.rtc_max_delay > 0:  # marks the committed prefix's tokens (training-time RTC; zero: a fresh model ignores it)
            self.prefix_embed = nn.Parameter(torch.zeros(D))
        self.t_mlp = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, D))
        self.dt_fourier = GaussianFourier(cfg.fourier_dim, cfg.fourier_scale)
        self.dt_mlp = nn.Sequential(nn.Linear(cfg.fourier_dim, D), nn.SiLU(), nn.Linear(D, D))

        def hk(out_dim: int, zero_init: bool) -> HybridKoopmanFFN:
            return HybridKoopmanFFN(D, out_dim, T, cfg.alpha, cfg.spectrum_momentum, cfg.koopman_dim,
                                    cfg.dynamic_dim, cfg.window, cfg.dmd_lambda, cfg.dmd_solver, zero_init,
                                    cfg.dmd_step, cfg.dmd_rank, cfg.dmd_max_radius, cfg.min_variant_bins)

        in_block_hk = cfg.has_hkffn and cfg.hkffn_blocks == "all"
        self.blocks = nn.ModuleList(
            DiTBlock(D, cfg.n_heads, cfg.mlp_ratio, ffn=hk(D, False) if in_block_hk else None)
            for _ in range(cfg.n_layers))
        self.final = FinalNorm(D)
        if cfg.has_hkffn:
            self.readout = hk(action_dim, True)
        elif cfg.method == "mlp_readout":
            h = int(D * cfg.mlp_ratio)
            self.readout = nn.Sequential(nn.Linear(D, h), nn.GELU(), nn.Linear(h, action_dim))
            nn.init.zeros_(self.readout[-1].weight)
            nn.init.zeros_(self.readout[-1].bias)
        else:
            self.readout = nn.Linear(D, action_dim)
            nn.init.zeros_(self.readout.weight)
            nn.init.zeros_(self.readout.bias)
        self.set_shortcuts(shortcuts)

    @property
    def has_hkffn(self) -> bool:
        return self.cfg.has_hkffn

    def encode_obs(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """c_obs (B, D) and the dense observation tokens (B, L, D); computed once per chunk."""
        return self.obs_encoder(obs)

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, dt: torch.Tensor, c_obs: torch.Tensor,
                 tokens: torch.Tensor, want_recon: bool = False, prefix_mask: torch.Tensor | None = None) -> VelocityOut:
        """v(X_t, t, dt) for X_t (B, T, A), t and dt (B,). ``prefix_mask`` (B, T), with ``rtc_max_delay``:
        the steps of X_t that hold the committed prefix (their true actions, at flow time 1)."""
        if self.cfg.method == "fm":
            dt = torch.zeros_like(dt)  # monolithic FM learns the instantaneous velocity only
        D = self.cfg.d_model
        cond = c_obs + self.t_mlp(sinusoidal_embedding(t, D)) + self.dt_mlp(self.dt_fourier(dt))
        x = self.action_in(x_t)
        if prefix_mask is not None and self.cfg.rtc_max_delay > 0:
            x = x + prefix_mask.to(x.dtype).unsqueeze(-1) * self.prefix_embed
        for blk in self.blocks:
            x = blk(x, cond, tokens)
        h_in = self.final(x, cond)  # h_in (B, T, D), the HKFFN's input
        if self.cfg.has_hkffn:
            v_inv, v_var, aux = self.readout(h_in, want_recon=want_recon)
            return VelocityOut(v_inv + v_var, v_inv, v_var, aux.get("recon"))
        return VelocityOut(self.readout(h_in))

    def forward(self, obs: dict[str, torch.Tensor], x_t: torch.Tensor, t: torch.Tensor, dt: torch.Tensor) -> VelocityOut:
        c, tok = self.encode_obs(obs)
        return self.velocity(x_t, t, dt, c, tok)

    def frequency_mask(self) -> list[bool] | None:
        """The terminal HKFFN's frozen frequency mask (True = bin kept in X_inv)."""
        if not self.cfg.has_hkffn:
            return None
        return [bool(b) for b in self.readout.filter.mask.tolist()]

    def frequency_masks(self) -> dict[str, dict]:
        """Every HKFFN's mask in words (hkffn.describe_mask), by module name: ``readout`` for the
        terminal one, ``blocks.<i>.ffn`` where ``hkffn_blocks=all``. Empty without an HKFFN."""
        return {name: describe_mask(mod.filter.mask) for name, mod in self.named_modules()
                if isinstance(mod, HybridKoopmanFFN)}

    def freeze_frequency_masks(self) -> list:
        """Freeze every HKFFN filter's frequency mask (the end of its warm-up); returns the filters."""
        filters = [m for m in self.modules() if hasattr(m, "freeze") and hasattr(m, "frozen")]
        for f in filters:
            f.freeze()
        return filters

    def set_shortcuts(self, sc: Shortcuts) -> "KoopmanFlowNet":
        """Compute with the rearrangements ``sc`` turns on (policy/shortcuts.py, the variants in
        policy/fast.py) and the plain computation elsewhere. Called once where the model is set up:
        at construction, by kf-train for its student and its EMA teacher, by the runtime for serving.
        The choice is made here, from the observation spec, never in a forward pass; parameters and
        state_dict keys stay as they are."""
        enc, T = self.obs_encoder, self.cfg.horizon
        folded = sc.folded_point_tokens and enc.pc is not None
        fast.use(enc, fast.FoldedObsEncoder if folded else ObsEncoder)
        if enc.pc is not None:
            C, K = enc.pc.token_proj.in_features, min(enc.pc.num_tokens, enc.n_points)
            if sc.selected_point_backward:  # N <= C + K would recompute every point: the plain pass then
                pc_cls = fast.SelectedPointCloudEncoder if enc.n_points > C + K else PointCloudEncoder
            else:
                pc_cls = fast.ChunkedPointCloudEncoder if sc.chunked_point_pass else PointCloudEncoder
            fast.use(enc.pc, pc_cls).chunk_points = fast.CHUNK_POINTS if sc.chunked_point_pass else None
        if folded:
            cross_cls = fast.FoldedCrossAttention
        else:
            cross_cls = fast.ValueLastCrossAttention if sc.value_last_cross and enc.num_tokens > T else Attention
        for blk in self.blocks:
            fast.use(blk.self_attn, fast.ExplicitSelfAttention if sc.explicit_self else Attention)
            fast.use(blk.cross_attn, cross_cls)
        for mod in self.modules():
            if isinstance(mod, VariantBranch):  # the DMD's small Cholesky solves written out (dmd.spd_solve)
                mod.unrolled_solve = sc.unrolled_solve
            elif isinstance(mod, FourierFilter):  # the frozen frequency mask's projector built once
                mod.cache_projector = sc.cache_projector
        self.shortcuts = sc
        return self

    def fold_for_inference(self) -> "KoopmanFlowNet":
        """Eval mode, and every HKFFN folded (policy/hkffn_fused.py) from the weights as they are now:
        the serving path, the same function up to float rounding. Call it once, after the weights are
        final (PolicyRuntime does); ``train()`` or ``load_state_dict`` drops the fold."""
        self.eval()
        for mod in self.modules():
            if isinstance(mod, HybridKoopmanFFN):
                mod.fold_for_inference()
        return self

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
