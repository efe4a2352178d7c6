"""Observation encoders -> c_obs (global conditioning) and dense tokens (for cross-attention).

- state MLP on ``agent_pos``;
- point cloud in the DP3/ManiFlow style: a per-point MLP with LayerNorm, max-pooled to one global
  feature per step; per-point features are kept as tokens for cross-attention (ours: a strided subset
  of ``pc_num_tokens`` points per step, for CPU cost; FPS-ordered clouds make any subset well spread);
- a small image CNN trained from scratch (no pretrained weights can be downloaded here);
- an optional language embedding vector ``lang`` (given with the observation).
Each step of the n_obs_steps history is encoded; the global features of all steps are concatenated
and fused by an MLP into c_obs (D). Inputs are already normalised (see normalizer.py).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import ModelConfig
from .dit import FactoredTokens


class PointCloudEncoder(nn.Module):
    """DP3-style: per-point (Linear -> LayerNorm -> ReLU) stack, max-pool over points.

    Training takes a shortcut that changes no value and no gradient: the max-pool passes gradient
    only to the point that wins each channel, and the token projection only to the kept token points,
    so the per-point MLP runs once over all N points without autograd (to find the winners) and again,
    with autograd, over the <= C + K points that receive gradient (C = output channels, K = tokens;
    96 of 512 at ``small``). The MLP acts on each point alone, so the recomputed features of those
    points are the features of the full pass, and the autograd-free pass (as the teacher's and
    inference's whole pass) runs over cache-sized chunks of the batch. ``selected_backward = False``
    turns both off.

    With ``factored`` (training, set with the other shortcuts) the tokens come back unprojected,
    (B, S * K, C): token_proj is linear, so the cross-attention folds it into its own key and value
    projections (``FactoredTokens``, policy/dit.py) and no (S * K) x C x D projection is made.
    """

    def __init__(self, hidden: tuple[int, ...], out_dim: int, num_tokens: int):
        super().__init__()
        layers, i = [], 3
        for h in hidden:
            layers += [nn.Linear(i, h), nn.LayerNorm(h), nn.ReLU(inplace=True)]
            i = h
        self.mlp = nn.Sequential(*layers)
        self.global_proj = nn.Sequential(nn.Linear(i, out_dim), nn.LayerNorm(out_dim))
        self.token_proj = nn.Linear(i, out_dim)
        self.num_tokens = num_tokens
        self.selected_backward = True
        self.factored = False

    def _token_index(self, N: int, device) -> torch.Tensor:
        K = min(self.num_tokens, N)
        return torch.linspace(0, N - 1, K, device=device).round().long()

    CHUNK_POINTS = 16384
    """points per chunk of the autograd-free pass (ours: the (points x 64) float activations of a
    chunk, 4 MiB, stay in cache; on 2 CPU cores the all-points pass at batch 128 ran 2.5x faster)."""

    def _chunked(self, pc: torch.Tensor, reduce) -> tuple[torch.Tensor, ...]:
        """``reduce(self.mlp(pc))`` computed over chunks of the batch; the MLP acts on each point alone,
        so the result is the one of a single pass."""
        per = max(1, self.CHUNK_POINTS // max(1, pc.shape[1] * pc.shape[2]))
        if pc.shape[0] <= per:
            return reduce(self.mlp(pc))
        parts = [reduce(self.mlp(c)) for c in pc.split(per)]
        return tuple(torch.cat(p) for p in zip(*parts))

    def forward(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # pc: (B, S, N, 3) -> global (B, S, out), tokens (B, S * K, out)
        idx = self._token_index(pc.shape[2], pc.device)
        C = self.token_proj.in_features
        grad = torch.is_grad_enabled()
        if not grad and self.selected_backward:  # the teacher, inference: the per-point MLP in cache-sized chunks
            pooled, tok_f = self._chunked(pc, lambda f: (f.amax(dim=2), f[:, :, idx]))
        elif not (grad and self.selected_backward) or pc.shape[2] <= C + len(idx):  # the plain pass
            f = self.mlp(pc)
            pooled, tok_f = f.amax(dim=2), f[:, :, idx]
        else:
            with torch.no_grad():  # the point that wins each channel, (B, S, C)
                win = self._chunked(pc, lambda f: (f.argmax(dim=2),))[0]
            sel = torch.cat([win, idx.expand(*win.shape[:2], -1)], dim=2)  # (B, S, C + K)
            pts = torch.gather(pc, 2, sel.unsqueeze(-1).expand(-1, -1, -1, 3))
            f = self.mlp(pts)  # (B, S, C + K, C), with autograd
            pooled = f[:, :, :C].diagonal(dim1=2, dim2=3)  # channel c of the point that wins c
            tok_f = f[:, :, C:]
        g = self.global_proj(pooled)
        if self.factored:  # the projection is left to the cross-attention (see the class doc)
            return g, tok_f.flatten(1, 2)
        tok = self.token_proj(tok_f)  # (B, S, K, out)
        return g, tok.flatten(1, 2)


class ImageEncoder(nn.Module):
    """Small CNN from scratch: strided conv + GroupNorm + ReLU, spatial tokens and a pooled feature."""

    def __init__(self, channels: tuple[int, ...], out_dim: int):
        super().__init__()
        layers, c = [], 3
        for h in channels:
            layers += [nn.Conv2d(c, h, 3, stride=2, padding=1), nn.GroupNorm(min(8, h), h), nn.ReLU()]
            c = h
        self.cnn = nn.Sequential(*layers)
        self.global_proj = nn.Sequential(nn.Linear(c, out_dim), nn.LayerNorm(out_dim))
        self.token_proj = nn.Linear(c, out_dim)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # img: (B, S, H, W, 3) float in [0, 1]
        B, S = img.shape[:2]
        x = img.flatten(0, 1).permute(0, 3, 1, 2)
        f = self.cnn(x)  # (B*S, C, h, w)
        g = self.global_proj(f.mean(dim=(2, 3))).view(B, S, -1)
        tok = self.token_proj(f.flatten(2).transpose(1, 2))  # (B*S, h*w, out)
        return g, tok.reshape(B, -1, tok.shape[-1])


class ObsEncoder(nn.Module):
    """Encodes the observation dict of one sample's history into (c_obs (B, D), tokens (B, L, D))."""

    def __init__(self, cfg: ModelConfig, obs_spec: dict[str, dict]):
        super().__init__()
        D = cfg.d_model
        self.keys = sorted(obs_spec)
        known = {"agent_pos", "point_cloud", "image", "lang"}
        unknown = set(self.keys) - known
        if unknown:
            raise ValueError(f"observation keys {sorted(unknown)} are not supported; expected among {sorted(known)}")
        feat = 0
        if "agent_pos" in obs_spec:
            S = int(obs_spec["agent_pos"]["shape"][0])
            self.state = nn.Sequential(nn.Linear(S, cfg.state_hidden), nn.ReLU(), nn.Linear(cfg.state_hidden, D))
            self.state_token = nn.Linear(D, D)
            feat += D
        if "point_cloud" in obs_spec:
            self.pc = PointCloudEncoder(cfg.pc_hidden, D, cfg.pc_num_tokens)
            feat += D
        if "image" in obs_spec:
            self.image = ImageEncoder(cfg.image_channels, D)
            feat += D
        if "lang" in obs_spec:
            E = int(obs_spec["lang"]["shape"][0])
            self.lang = nn.Linear(E, D)
            feat += D
        if feat == 0:
            raise ValueError("the observation spec is empty: expected at least one of agent_pos, point_cloud, image")
        self.fuse = nn.Sequential(nn.Linear(feat * cfg.n_obs_steps, D), nn.SiLU(), nn.Linear(D, D))
        self.n_obs_steps = cfg.n_obs_steps

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | FactoredTokens]:
        """(c_obs, tokens). With the point-cloud encoder's ``factored`` on, the tokens are a
        ``FactoredTokens``: the other tokens dense, the point tokens as features and token_proj."""
        globals_, tokens = [], []
        pc_feat = None
        if hasattr(self, "state"):
            s = self.state(obs["agent_pos"])  # (B, S_obs, D)
            globals_.append(s)
            tokens.append(self.state_token(s))
        if hasattr(self, "pc"):
            g, t = self.pc(obs["point_cloud"])
            globals_.append(g)
            if self.pc.factored:
                pc_feat = t
            else:
                tokens.append(t)
        if hasattr(self, "image"):
            g, t = self.image(obs["image"])
            globals_.append(g)
            tokens.append(t)
        if hasattr(self, "lang"):
            la = self.lang(obs["lang"])  # (B, S_obs, D)
            globals_.append(la)
            tokens.append(la)
        g = torch.cat(globals_, dim=-1).flatten(1)  # (B, S_obs * feat)
        dense = torch.cat(tokens, dim=1) if tokens else None
        if pc_feat is not None:
            return self.fuse(g), FactoredTokens(dense, pc_feat, self.pc.token_proj.weight, self.pc.token_proj.bias)
        return self.fuse(g), dense
