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
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F


class FactoredTokens(NamedTuple):
    """Observation tokens with the point tokens left unprojected (training; the point-cloud encoder's
    ``factored``): the tokens are ``dense`` (B, Ld, D) (or None) followed by feat W^T + b, with the point
    features feat (B, Lp, C) and the encoder's linear token projection W (D, C), b (D). The
    cross-attention, linear in its context up to the softmax, folds W and b into its own key and value
    maps (``Attention._cross_value_last``); cross-attention has no position along its keys, so the
    order of the tokens does not matter."""
    dense: torch.Tensor | None
    feat: torch.Tensor
    weight: torch.Tensor
    bias: torch.Tensor

    def materialize(self) -> torch.Tensor:
        """The tokens as one (B, L, D) tensor, as the unfactored encoder returns them."""
        pts = F.linear(self.feat, self.weight, self.bias)
        return pts if self.dense is None else torch.cat([self.dense, pts], dim=1)

    def repeat(self, k: int) -> "FactoredTokens":
        """k copies stacked along the batch (the teacher's batched evaluations)."""
        return FactoredTokens(None if self.dense is None else torch.cat([self.dense] * k), torch.cat([self.feat] * k),
                              self.weight, self.bias)


def repeat_tokens(tok: "torch.Tensor | FactoredTokens", k: int) -> "torch.Tensor | FactoredTokens":
    return tok.repeat(k) if isinstance(tok, FactoredTokens) else torch.cat([tok] * k)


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
    """Multi-head attention; self (RoPE on q, k) or cross (to observation tokens), with QK-Norm."""

    def __init__(self, D: int, heads: int, cross: bool):
        super().__init__()
        self.h, self.hd, self.cross = heads, D // heads, cross
        self.q = nn.Linear(D, D)
        self.kv = nn.Linear(D, 2 * D)
        self.q_norm = QKNorm(self.hd)
        self.k_norm = QKNorm(self.hd)
        self.out = nn.Linear(D, D)
        self.value_last = True  # training: the rearranged cross-attention (see _cross_value_last)
        self.value_last_eval = False  # also in eval mode (the EMA teacher in training; not inference)
        self.explicit_self = True  # training: self-attention over the T action tokens written out (_self_explicit)

    def forward(self, x: torch.Tensor, ctx: "torch.Tensor | FactoredTokens | None" = None) -> torch.Tensor:
        B, T, D = x.shape
        if self.cross:
            factored = isinstance(ctx, FactoredTokens)
            if self.value_last and (self.training or self.value_last_eval) and (factored or ctx.shape[1] > T):
                return self._cross_value_last(x, ctx)
            if factored:
                ctx = ctx.materialize()
        src = ctx if self.cross else x
        q = self.q(x).view(B, T, self.h, self.hd).transpose(1, 2)
        k, v = self.kv(src).view(B, src.shape[1], 2, self.h, self.hd).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if not self.cross:
            q, k = rope(q), rope(k)
            if self.explicit_self and self.value_last and (self.training or self.value_last_eval):
                return self.out(self._self_explicit(q, k, v).transpose(1, 2).reshape(B, T, D))
        y = F.scaled_dot_product_attention(q, k, v)
        return self.out(y.transpose(1, 2).reshape(B, T, D))

    @staticmethod
    def _self_explicit(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """softmax(q k^T / sqrt(hd)) v written out: the function of scaled_dot_product_attention. In
        training, over the T = horizon action tokens, the (T x T) logits are tiny and the compiled step
        fuses them with the ops around them; the fused kernel's forward and backward took ~8% of a
        ``small`` step on 2 CPU cores (148 against 136 ms at batch 128, measured in one process)."""
        return (q @ k.transpose(-1, -2) * q.shape[-1] ** -0.5).softmax(dim=-1) @ v

    def _cross_value_last(self, x: torch.Tensor, ctx: "torch.Tensor | FactoredTokens") -> torch.Tensor:
        """The same cross-attention, rearranged for a large batch of T action tokens attending to
        L >> T observation tokens (training, where the L x D x 2D key / value projection and the key
        norm on it were the largest cost of a step):
        - values after the weights: A_h (C W_vh^T + b_vh) = (A_h C) W_vh^T + b_vh (rows of A_h sum
          to 1), so H * T rows are projected instead of L;
        - the key norm as a scale on the logits: q.(k r_k g) = r_k (q g).k with r_k = 1/rms(k), so
          no normalised copy of the L keys is made;
        - with ``FactoredTokens`` (point tokens c = W f + b from features f of C < D channels), the
          encoder's projection folded into the key and value maps: W_k c + b_k = (W_k W) f + (W_k b + b_k)
          and A (C W_v^T) = (A F)(W_v W)^T + (A 1)(W_v b)^T, so the point tokens are never projected to D
          and their keys cost C instead of D multiply-adds per output."""
        B, T, D = x.shape
        H, hd = self.h, self.hd
        wk, bk, wv, bv = self.kv.weight[:D], self.kv.bias[:D], self.kv.weight[D:], self.kv.bias[D:]
        q = self.q_norm(self.q(x).view(B, T, H, hd).transpose(1, 2)) * (self.k_norm.weight * hd ** -0.5)
        factored = isinstance(ctx, FactoredTokens)
        dense = ctx.dense if factored else ctx
        ks = [] if dense is None else [F.linear(dense, wk, bk)]  # (B, Ld, D): heads side by side
        if factored:
            ks.append(F.linear(ctx.feat, wk @ ctx.weight, wk @ ctx.bias + bk))  # (B, Lp, D)
        # every head's logits from one matmul against the keys as they lie: q block-diagonal over heads;
        # the key norm's 1 / rms per key and head as a scale on them (each group of keys on its own: no
        # concatenated copy of the keys)
        qb = (q.unsqueeze(3) * self._head_eye(H, q)).reshape(B, H * T, D)  # (B, H*T, H*hd)
        logits = []
        for k in ks:
            Lk = k.shape[1]
            r = torch.rsqrt(k.view(B, Lk, H, hd).square().mean(dim=-1) + self.k_norm.eps)  # (B, Lk, H)
            logits.append(torch.bmm(qb, k.transpose(1, 2)).view(B, H, T, Lk) * r.transpose(1, 2).unsqueeze(2))
        a = (torch.cat(logits, dim=-1) if len(logits) > 1 else logits[0]).softmax(dim=-1)
        L = a.shape[-1]
        y = bv.view(H, hd)
        Ld = 0 if dense is None else dense.shape[1]
        if dense is not None:  # attention-weighted observation tokens, then their values
            ac = torch.bmm(a[..., :Ld].reshape(B, H * T, Ld), dense).view(B, H, T, D)
            y = y + torch.einsum("bhtd,hed->bthe", ac, wv.view(H, hd, D))
        if factored:
            ap = a[..., Ld:]
            C = ctx.feat.shape[-1]
            af = torch.bmm(ap.reshape(B, H * T, L - Ld), ctx.feat).view(B, H, T, C)
            y = y + torch.einsum("bhtc,hec->bthe", af, (wv @ ctx.weight).view(H, hd, C))
            y = y + ap.sum(-1).transpose(1, 2).unsqueeze(-1) * (wv @ ctx.bias).view(H, hd)
        return self.out(y.reshape(B, T, D))

    @staticmethod
    def _head_eye(H: int, like: torch.Tensor) -> torch.Tensor:
        return torch.eye(H, dtype=like.dtype, device=like.device).view(1, H, 1, H, 1)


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
