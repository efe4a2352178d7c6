"""Exact rearrangements of the network's computation (training and serving), picked by policy/shortcuts.py.

Each class here is a variant of a plain module of dit.py or encoders.py: it adds no parameter, buffer
or submodule and only computes forward differently, to the same values and gradients up to float
rounding (tests/policy/test_train_speed.py, tests/policy/test_shortcuts.py). ``use`` gives a module
one of them where the model is set up (KoopmanFlowNet.set_shortcuts); its parameters, state_dict keys
and optimizer state stay as they are.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, TypeVar

import torch
import torch.nn as nn
import torch.nn.functional as F

from .dit import Attention
from .encoders import ObsEncoder, PointCloudEncoder

M = TypeVar("M", bound=nn.Module)
_PLAIN = (Attention, PointCloudEncoder, ObsEncoder)


def use(mod: M, cls: type) -> M:
    """``mod`` computes with ``cls`` from now on: ``cls`` is its plain class or a variant of it here.
    The instance's class is swapped in place (as torch.nn.utils.parametrize does), so the module keeps
    its parameters, buffers, submodules and place in the model."""
    plain = next((b for b in _PLAIN if isinstance(mod, b)), None)
    if plain is None or not issubclass(cls, plain):
        raise TypeError(f"{cls.__name__} is not a variant of {type(mod).__name__}'s plain class")
    mod.__class__ = cls
    return mod


# ---- attention ----

class FactoredTokens(NamedTuple):
    """Observation tokens with the point tokens left unprojected (``FoldedObsEncoder``): the tokens are
    ``dense`` (B, Ld, D) (or None) followed by feat W^T + b, with the point features feat (B, Lp, C) and
    the point encoder's linear token projection W (D, C), b (D). ``FoldedCrossAttention``, linear in
    its context up to the softmax, folds W and b into its own key and value maps; cross-attention has
    no position along its keys, so the order of the tokens does not matter."""
    dense: torch.Tensor | None
    feat: torch.Tensor
    weight: torch.Tensor
    bias: torch.Tensor

    def materialize(self) -> torch.Tensor:
        """The tokens as one (B, L, D) tensor, as the plain encoder returns them (up to their order)."""
        pts = F.linear(self.feat, self.weight, self.bias)
        return pts if self.dense is None else torch.cat([self.dense, pts], dim=1)

    def repeat(self, k: int) -> "FactoredTokens":
        """k copies stacked along the batch (the teacher's batched evaluations)."""
        return FactoredTokens(None if self.dense is None else torch.cat([self.dense] * k), torch.cat([self.feat] * k),
                              self.weight, self.bias)


def repeat_tokens(tok: "torch.Tensor | FactoredTokens", k: int) -> "torch.Tensor | FactoredTokens":
    """k copies of a model's observation tokens stacked along the batch, of either kind."""
    return tok.repeat(k) if isinstance(tok, FactoredTokens) else torch.cat([tok] * k)


class ExplicitSelfAttention(Attention):
    """Self-attention with softmax(q k^T / sqrt(hd)) v written out instead of the fused kernel
    (``Shortcuts.explicit_self``). In training, over the T = horizon action tokens, the (T x T) logits
    are tiny and the compiled step fuses them with the ops around them; the fused kernel's forward and
    backward took ~8% of a ``small`` step on 2 CPU cores (148 against 136 ms at batch 128, one process)."""

    @staticmethod
    def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return (q @ k.transpose(-1, -2) * q.shape[-1] ** -0.5).softmax(dim=-1) @ v


class ValueLastCrossAttention(Attention):
    """The cross-attention rearranged for a large batch of T action tokens attending to L >> T
    observation tokens (``Shortcuts.value_last_cross``; training, where the L x D x 2D key / value
    projection and the key norm on it were the largest cost of a step):
    - values after the weights: A_h (C W_vh^T + b_vh) = (A_h C) W_vh^T + b_vh (rows of A_h sum to 1),
      so H * T rows are projected instead of L;
    - the key norm as a scale on the logits: q.(k r_k g) = r_k (q g).k with r_k = 1/rms(k), so no
      normalised copy of the L keys is made."""

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        return self._value_last(x, ctx, None)

    def _value_last(self, x: torch.Tensor, dense: torch.Tensor | None, pts: FactoredTokens | None) -> torch.Tensor:
        """Over the keys of ``dense`` (B, Ld, D) tokens and of ``pts``' point features (either may be absent)."""
        B, T, D = x.shape
        H, hd = self.h, self.hd
        wk, bk, wv, bv = self.kv.weight[:D], self.kv.bias[:D], self.kv.weight[D:], self.kv.bias[D:]
        q = self.q_norm(self.q(x).view(B, T, H, hd).transpose(1, 2)) * (self.k_norm.weight * hd ** -0.5)
        ks = [] if dense is None else [F.linear(dense, wk, bk)]  # (B, Ld, D): heads side by side
        if pts is not None:
            ks.append(F.linear(pts.feat, wk @ pts.weight, wk @ pts.bias + bk))  # (B, Lp, D)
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
        if pts is not None:
            ap = a[..., Ld:]
            C = pts.feat.shape[-1]
            af = torch.bmm(ap.reshape(B, H * T, L - Ld), pts.feat).view(B, H, T, C)
            y = y + torch.einsum("bhtc,hec->bthe", af, (wv @ pts.weight).view(H, hd, C))
            y = y + ap.sum(-1).transpose(1, 2).unsqueeze(-1) * (wv @ pts.bias).view(H, hd)
        return self.out(y.reshape(B, T, D))

    @staticmethod
    def _head_eye(H: int, like: torch.Tensor) -> torch.Tensor:
        return torch.eye(H, dtype=like.dtype, device=like.device).view(1, H, 1, H, 1)


class FoldedCrossAttention(ValueLastCrossAttention):
    """The value-last cross-attention over ``FactoredTokens`` (``Shortcuts.folded_point_tokens``): the
    encoder's point-token projection c = W f + b folded into the key and value maps,
    W_k c + b_k = (W_k W) f + (W_k b + b_k) and A (C W_v^T) = (A F)(W_v W)^T + (A 1)(W_v b)^T, so the point
    tokens are never projected to D and their keys cost C instead of D multiply-adds per output."""

    def forward(self, x: torch.Tensor, ctx: FactoredTokens) -> torch.Tensor:
        return self._value_last(x, ctx.dense, ctx)


# ---- point-cloud encoder ----

CHUNK_POINTS = 16384
"""points per chunk of the autograd-free passes (ours: the (points x 64) float activations of a
chunk, 4 MiB, stay in cache; on 2 CPU cores the all-points pass at batch 128 ran 2.5x faster)."""


def chunked(mlp: nn.Module, pc: torch.Tensor, reduce: Callable, chunk_points: int | None) -> tuple[torch.Tensor, ...]:
    """``reduce(mlp(pc))`` over chunks of the batch of about ``chunk_points`` points (None: one pass);
    the MLP acts on each point alone, so the result is the one of a single pass."""
    per = pc.shape[0] if chunk_points is None else max(1, chunk_points // max(1, pc.shape[1] * pc.shape[2]))
    if pc.shape[0] <= per:
        return reduce(mlp(pc))
    parts = [reduce(mlp(c)) for c in pc.split(per)]
    return tuple(torch.cat(p) for p in zip(*parts))


class ChunkedPointCloudEncoder(PointCloudEncoder):
    """The pass over all points in cache-sized chunks of the batch (``Shortcuts.chunked_point_pass``;
    serving and the EMA teacher, without autograd)."""

    chunk_points: int | None = CHUNK_POINTS

    def features(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        idx = self._token_index(pc.shape[2], pc.device)
        return chunked(self.mlp, pc, lambda f: (f.amax(dim=2), f[:, :, idx]), self.chunk_points)


class SelectedPointCloudEncoder(PointCloudEncoder):
    """Training's pass (``Shortcuts.selected_point_backward``), the same values and gradients: the
    max-pool passes gradient only to the point that wins each channel, and the token projection only to
    the K token points, so the per-point MLP runs once over all N points without autograd (to find the
    winners; in chunks of ``chunk_points``, None: one pass) and again, with autograd, over the C + K
    points that receive gradient (C = output channels; 96 of 512 at ``small``). The MLP acts on each
    point alone, so the recomputed features of those points are the features of the full pass."""

    chunk_points: int | None = CHUNK_POINTS

    def features(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        idx = self._token_index(pc.shape[2], pc.device)
        C = self.token_proj.in_features
        with torch.no_grad():  # the point that wins each channel, (B, S, C)
            win = chunked(self.mlp, pc, lambda f: (f.argmax(dim=2),), self.chunk_points)[0]
        sel = torch.cat([win, idx.expand(*win.shape[:2], -1)], dim=2)  # (B, S, C + K)
        pts = torch.gather(pc, 2, sel.unsqueeze(-1).expand(-1, -1, -1, 3))
        f = self.mlp(pts)  # (B, S, C + K, C), with autograd
        return f[:, :, :C].diagonal(dim1=2, dim2=3), f[:, :, C:]  # channel c of the point that wins c; the tokens'


class FoldedObsEncoder(ObsEncoder):
    """The observation encoder with the point tokens left unprojected (``Shortcuts.folded_point_tokens``):
    the tokens come back as ``FactoredTokens`` (the other keys' tokens dense, the point features
    (B, S * K, C) and token_proj), for ``FoldedCrossAttention``; no (S * K) x C x D projection is made."""

    def _point_cloud(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pooled, tok_f = self.pc.features(pc)
        return self.pc.global_proj(pooled), tok_f.flatten(1, 2)

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, FactoredTokens]:
        parts = self._parts(obs)
        dense = [t for key, (_, t) in parts.items() if key != "point_cloud"]
        tok = FactoredTokens(torch.cat(dense, dim=1) if dense else None, parts["point_cloud"][1],
                             self.pc.token_proj.weight, self.pc.token_proj.bias)
        return self._c_obs(parts), tok
