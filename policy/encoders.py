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


class PointCloudEncoder(nn.Module):
    """DP3-style: per-point (Linear -> LayerNorm -> ReLU) stack, max-pool over points.

    Global feature g = LN(W_g maxpool_n MLP(p_n) + b_g) per step; tokens: token_proj of the MLP features
    of K points per step (a strided subset of the N, FPS-ordered). ``features`` is the plain pass over
    all points; policy/fast.py holds the chunked pass and the selected-point backward of training.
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

    def _token_index(self, N: int, device) -> torch.Tensor:
        K = min(self.num_tokens, N)
        return torch.linspace(0, N - 1, K, device=device).round().long()

    def features(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pc (B, S, N, 3) -> the max-pooled MLP features (B, S, C) and those of the K token points (B, S, K, C)."""
        f = self.mlp(pc)
        return f.amax(dim=2), f[:, :, self._token_index(pc.shape[2], pc.device)]

    def forward(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # pc: (B, S, N, 3) -> global (B, S, out), tokens (B, S * K, out)
        pooled, tok_f = self.features(pc)
        return self.global_proj(pooled), self.token_proj(tok_f).flatten(1, 2)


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

    def tokens_per_image(self, H: int, W: int) -> int:
        """Tokens per image, h * w of the last feature map (a 3x3 conv of stride 2, padding 1 maps n to (n - 1) // 2 + 1)."""
        for m in self.cnn:
            if isinstance(m, nn.Conv2d):
                H, W = (H - 1) // 2 + 1, (W - 1) // 2 + 1
        return H * W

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
        D, S_obs = cfg.d_model, cfg.n_obs_steps
        self.keys = sorted(obs_spec)
        known = {"agent_pos", "point_cloud", "image", "lang"}
        unknown = set(self.keys) - known
        if unknown:
            raise ValueError(f"observation keys {sorted(unknown)} are not supported; expected among {sorted(known)}")
        self.state = self.state_token = self.pc = self.image = self.lang = None  # the keys the spec lacks
        feat = 0
        self.num_tokens = 0  # L, the tokens per sample the spec gives (KoopmanFlowNet.set_shortcuts reads it)
        self.n_points = 0  # N, the points per step of the spec's point cloud (0: none)
        if "agent_pos" in obs_spec:
            S = int(obs_spec["agent_pos"]["shape"][0])
            self.state = nn.Sequential(nn.Linear(S, cfg.state_hidden), nn.ReLU(), nn.Linear(cfg.state_hidden, D))
            self.state_token = nn.Linear(D, D)
            feat += D
            self.num_tokens += S_obs
        if "point_cloud" in obs_spec:
            self.pc = PointCloudEncoder(cfg.pc_hidden, D, cfg.pc_num_tokens)
            feat += D
            self.n_points = int(obs_spec["point_cloud"]["shape"][0])
            self.num_tokens += S_obs * min(cfg.pc_num_tokens, self.n_points)
        if "image" in obs_spec:
            self.image = ImageEncoder(cfg.image_channels, D)
            feat += D
            H, W = (int(n) for n in obs_spec["image"]["shape"][:2])
            self.num_tokens += S_obs * self.image.tokens_per_image(H, W)
        if "lang" in obs_spec:
            E = int(obs_spec["lang"]["shape"][0])
            self.lang = nn.Linear(E, D)
            feat += D
            self.num_tokens += S_obs
        if feat == 0:
            raise ValueError("the observation spec is empty: expected at least one of agent_pos, point_cloud, image")
        self.fuse = nn.Sequential(nn.Linear(feat * cfg.n_obs_steps, D), nn.SiLU(), nn.Linear(D, D))
        self.n_obs_steps = cfg.n_obs_steps

    def _point_cloud(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The point cloud's global feature (B, S_obs, D) and tokens (B, S_obs * K, D)."""
        return self.pc(pc)

    def _parts(self, obs: dict[str, torch.Tensor]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Each key's per-step global feature (B, S_obs, D) and its tokens, in the order fuse reads them."""
        parts = {}
        if self.state is not None:
            s = self.state(obs["agent_pos"])  # (B, S_obs, D)
            parts["agent_pos"] = (s, self.state_token(s))
        if self.pc is not None:
            parts["point_cloud"] = self._point_cloud(obs["point_cloud"])
        if self.image is not None:
            parts["image"] = self.image(obs["image"])
        if self.lang is not None:
            la = self.lang(obs["lang"])  # (B, S_obs, D)
            parts["lang"] = (la, la)
        return parts

    def _c_obs(self, parts: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """c_obs (B, D): the fuse MLP over every step's global features, (B, S_obs * feat)."""
        return self.fuse(torch.cat([g for g, _ in parts.values()], dim=-1).flatten(1))

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        parts = self._parts(obs)
        return self._c_obs(parts), torch.cat([t for _, t in parts.values()], dim=1)
