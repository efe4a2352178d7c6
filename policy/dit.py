"""DiT backbone over the action tokens (paper Sec. 3.1).

Each block (AdaLN-Zero; Peebles & Xie), modulated by cond = c_obs + emb(t) + GaussianFourier(dt):
    x = x + g1 * SelfAttn_RoPE(mod(LN(x), s1, b1))
    x = x + g2 * CrossAttn_QKNorm(mod(LN(x), s2, b2), obs_tokens)
    x = x + g3 * FFN(mod(LN(x), s3, b3))          (FFN -> HKFFN when hkffn_blocks == "all")
The modulation linear is zero-initialised, so every gate g is 0 and a fresh block is the identity.
QK-Norm (RMS-normalised queries and keys) bounds the attention logits (Sec. 3.1, appendix A.2).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Flow time t in [0, 1] (scaled by 1000, as DiT's integer steps) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    a = (t.float() * 1000.0)[:, None] * freqs[None]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)


class GaussianFourier(nn.Module):
    """Gaussian Fourier features of the event variable (ours: the consistency step size dt)."""

    def __init__(self, dim: int, scale: float):
        super().__init__()
        self.register_buffer("B", torch.randn(dim // 2) * scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = 2 * math.pi * x.float()[:, None] * self.B[None]
        return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)


_ROPE_CACHE: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _rope_tables(T: int, hd: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    if torch.compiler.is_compiling():
        # traced as part of the graph (a few constant ops): reading the dict would guard on it (a
        # recompile once it fills) and inference_mode(False) keeps AOTAutograd from caching the graph
        return _make_rope_tables(T, hd, dtype, device)
    key = (T, hd, dtype, str(device))
    tab = _ROPE_CACHE.get(key)
    if tab is None:
        with torch.inference_mode(False):  # normal tensors: the cache also serves training
            tab = _make_rope_tables(T, hd, dtype, device)
        _ROPE_CACHE[key] = tab
    return tab


def _make_rope_tables(T: int, hd: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    inv = 1.0 / (10000 ** (torch.arange(0, hd, 2, device=device, dtype=torch.float32) / hd))
    ang = torch.arange(T, device=device, dtype=torch.float32)[:, None] * inv[None]  # (T, hd/2)
    return ang.cos().to(dtype), ang.sin().to(dtype)


def rope(x: torch.Tensor) -> torch.Tensor:
    """Rotary position embedding along the token axis; x: (B, H, T, hd), hd even. Tables cached per (T, hd)."""
    cos, sin = _rope_tables(x.shape[-2], x.shape[-1], x.dtype, x.device)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
    return out.flatten(-2)


class QKNorm(nn.Module):
    """RMS normalisation of queries / keys with a learned gain (QK-Norm). Written out: on CPU at batch 1
    it is ~4x faster than nn.RMSNorm's fused kernel for these (B, H, T, head_dim) tensors."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class Attention(nn.Module):
    """Multi-head attention; self (RoPE on q, k) or cross (to observation tokens), with QK-Norm (Sec. 3.1):
    softmax(QKNorm(q) QKNorm(k)^T / sqrt(hd)) v per head, q from the action tokens, k and v from the
    action tokens (self) or the observation tokens (cross). This is the plain computation; policy/fast.py
    holds rearrangements of it (the same function of the same parameters) that a model takes where it
    is set up (policy/shortcuts.py)."""

    def __init__(self, D: int, heads: int, cross: bool):
        super().__init__()
        self.h, self.hd, self.cross = heads, D // heads, cross
        self.q = nn.Linear(D, D)
        self.kv = nn.Linear(D, 2 * D)
        self.q_norm = QKNorm(self.hd)
        self.k_norm = QKNorm(self.hd)
        self.out = nn.Linear(D, D)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, T, D) the action tokens; ctx (B, L, D) the observation tokens (cross only)."""
        B, T, D = x.shape
        src = ctx if self.cross else x
        q = self.q(x).view(B, T, self.h, self.hd).transpose(1, 2)
        k, v = self.kv(src).view(B, src.shape[1], 2, self.h, self.hd).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if not self.cross:
            q, k = rope(q), rope(k)
        return self.out(self.attend(q, k, v).transpose(1, 2).reshape(B, T, D))

    @staticmethod
    def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """softmax(q k^T / sqrt(hd)) v over (B, H, T, hd) heads, by the fused kernel."""
        return F.scaled_dot_product_attention(q, k, v)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class FFN(nn.Module):
    def __init__(self, D: int, ratio: float):
        super().__init__()
        h = int(D * ratio)
        self.net = nn.Sequential(nn.Linear(D, h), nn.GELU(approximate="tanh"), nn.Linear(h, D))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class DiTBlock(nn.Module):
    """One AdaLN-Zero block. ``ffn`` may be an HKFFN (then its v_inv + v_var is the FFN output)."""

    def __init__(self, D: int, heads: int, mlp_ratio: float, ffn: nn.Module | None = None):
        super().__init__()
        self.norm1 = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.norm3 = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(D, heads, cross=False)
        self.cross_attn = Attention(D, heads, cross=True)
        self.ffn = ffn if ffn is not None else FFN(D, mlp_ratio)
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(D, 9 * D))
        nn.init.zeros_(self.adaLN[1].weight)  # AdaLN-Zero: all shifts, scales and gates start at 0
        nn.init.zeros_(self.adaLN[1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = self.adaLN(cond).chunk(9, dim=-1)
        x = x + g1.unsqueeze(1) * self.self_attn(modulate(self.norm1(x), s1, b1))
        x = x + g2.unsqueeze(1) * self.cross_attn(modulate(self.norm2(x), s2, b2), ctx)
        f = self.ffn(modulate(self.norm3(x), s3, b3))
        if isinstance(f, tuple):  # an HKFFN inside the block: its velocity-like output v_inv + v_var
            f = f[0] + f[1]
        return x + g3.unsqueeze(1) * f


class FinalNorm(nn.Module):
    """DiT's final modulated LayerNorm producing h_in for the readout (HKFFN or linear)."""

    def __init__(self, D: int):
        super().__init__()
        self.norm = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(D, 2 * D))
        nn.init.zeros_(self.adaLN[1].weight)
        nn.init.zeros_(self.adaLN[1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN(cond).chunk(2, dim=-1)
        return modulate(self.norm(x), shift, scale)
