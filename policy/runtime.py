"""PolicyRuntime: a loaded checkpoint behind a numpy-in / numpy-out ``predict``, for the server.

    rt = PolicyRuntime.load("ckpts/bucket", device="cpu")
    out = rt.predict({"agent_pos": (B, n_obs, S), "point_cloud": (B, n_obs, N, 3)}, nfe=1, seeds=[0, None])
    out["actions"] (B, T, A) float32 in env units; out["energy_inv"], out["energy_var"] (B, T)

``make_random_checkpoint`` writes an untrained model (for tests and benchmarks of the serving path).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import get_preset
from .model import KoopmanFlowNet
from .normalizer import Normalizer
from .sampling import sample
from .shortcuts import Shortcuts

__all__ = ["PolicyRuntime", "make_random_checkpoint", "random_checkpoint_for_env", "CheckpointError"]


class PolicyRuntime:
    def __init__(self, model: KoopmanFlowNet, config: dict[str, Any], device: str = "cpu"):
        # the serving path, whatever the model was set up for before
        self.model, self.config, self.device = model.set_shortcuts(Shortcuts.serving()).fold_for_inference(), config, device
        self.normalizer = Normalizer.from_dict(config["normalizer"])
        self.name: str = config["name"]
        self.obs_spec: dict[str, dict] = config["obs_spec"]
        self.action_dim: int = int(config["action_dim"])
        self.horizon: int = int(config["horizon"])
        self.n_obs_steps: int = int(config["n_obs_steps"])
        self.n_action_steps: int = int(config["n_action_steps"])
        self.default_nfe: int = int(config["default_nfe"])
        self.num_params: int = model.num_params()
        self.freq_mask: list[bool] = config.get("frequency_mask") or []
        self.rtc_max_delay: int = int(model.cfg.rtc_max_delay)

    @classmethod
    def load(cls, ckpt_dir: str | Path, device: str = "cpu") -> "PolicyRuntime":
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise CheckpointError(f"device {device!r} was asked for but torch sees no CUDA device; use --device cpu")
        model, cfg = load_checkpoint(ckpt_dir, device)
        return cls(model, cfg, device)

    def _noise(self, B: int, seeds: Sequence[int | None] | None) -> torch.Tensor:
        shape = (self.horizon, self.action_dim)
        if seeds is None or all(s is None for s in seeds):
            return torch.randn((B, *shape), device=self.device)
        if len(seeds) != B:
            raise ValueError(f"seeds has {len(seeds)} entries for a batch of {B}")
        rows = []
        for s in seeds:
            g = torch.Generator().manual_seed(int(s)) if s is not None else None
            rows.append(torch.randn(shape, generator=g))
        return torch.stack(rows).to(self.device)

    def _prefix(self, prefixes: Sequence[np.ndarray | None], B: int) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """(prefix (B, T, A) normalised, mask (B, T), used (B,)) from one (k, A) env-unit array or None per
        row; the first min(k, rtc_max_delay) steps are held (the model was trained with prefixes up to K)."""
        if len(prefixes) != B:
            raise ValueError(f"prefixes has {len(prefixes)} entries for a batch of {B}")
        T, A = self.horizon, self.action_dim
        pre = torch.zeros((B, T, A), device=self.device)
        mask = torch.zeros((B, T), dtype=torch.bool, device=self.device)
        used = np.zeros(B, bool)
        for i, p in enumerate(prefixes):
            if p is None or len(p) == 0:
                continue
            a = np.array(p, np.float32)  # a copy: decoded arrays are read-only views on the message
            if a.ndim != 2 or a.shape[1] != A or a.shape[0] >= T:
                raise ValueError(f"prefix {i} has shape {a.shape}, expected (k, {A}) with k < {T}")
            k = min(a.shape[0], self.rtc_max_delay)
            pre[i, :k] = self.normalizer.normalize("action", torch.from_numpy(a[:k]).to(self.device))
            mask[i, :k] = True
            used[i] = True
        return pre, mask, used

    @torch.inference_mode()
    def predict(self, obs: dict[str, np.ndarray], nfe: int | None = None,
                seeds: Sequence[int | None] | None = None,
                prefixes: Sequence[np.ndarray | None] | None = None) -> dict[str, np.ndarray]:
        """One chunk per row. ``prefixes``: with ``rtc_max_delay`` > 0, the committed actions per row
        (env units; see ``_prefix``); ignored by a model trained without them (``prefix_used`` false)."""
        missing = set(self.obs_spec) - set(obs)
        if missing:
            raise ValueError(f"observation lacks {sorted(missing)}; the policy expects {sorted(self.obs_spec)}")
        B = None
        tens = {}
        for k, spec in self.obs_spec.items():
            a = np.asarray(obs[k])
            want = (self.n_obs_steps, *spec["shape"])
            if a.ndim != len(want) + 1 or tuple(a.shape[1:]) != want:
                raise ValueError(f"obs[{k!r}] has shape {a.shape}, expected (B, {', '.join(map(str, want))})")
            B = a.shape[0] if B is None else B
            if a.shape[0] != B:
                raise ValueError(f"obs[{k!r}] has batch {a.shape[0]}, other keys {B}")
            tens[k] = self.normalizer.normalize(k, torch.from_numpy(np.ascontiguousarray(a)).to(self.device))
        pre = mask = None
        used = np.zeros(B, bool)
        if prefixes is not None and self.rtc_max_delay > 0 and any(p is not None for p in prefixes):
            pre, mask, used = self._prefix(prefixes, B)
        out = sample(self.model, tens, self._noise(B, seeds), nfe or self.default_nfe, prefix=pre, prefix_mask=mask)
        act = self.normalizer.unnormalize("action", out["actions"])
        return {"actions": act.float().cpu().numpy(),
                "energy_inv": out["energy_inv"].float().cpu().numpy(),
                "energy_var": out["energy_var"].float().cpu().numpy(), "prefix_used": used}

    def warmup(self, iters: int = 3) -> None:
        obs = {}
        for k, spec in self.obs_spec.items():
            dt = np.uint8 if spec.get("dtype") == "uint8" else np.float32
            obs[k] = np.zeros((1, self.n_obs_steps, *spec["shape"]), dtype=dt)
        for _ in range(iters):
            self.predict(obs, seeds=[0])


def make_random_checkpoint(out_dir: str | Path, obs_spec: dict[str, dict], action_dim: int, config: str = "tiny",
                           name: str = "random", seed: int = 0, action_low: Sequence[float] | None = None,
                           action_high: Sequence[float] | None = None) -> Path:
    """An untrained model as a real checkpoint (weights random, output projections zero-initialised
    by design are perturbed so actions are not constant). Normaliser: actions span [action_low, action_high]
    (default [-1, 1]), observations pass through."""
    torch.manual_seed(seed)
    p = get_preset(config)
    model = KoopmanFlowNet(p.model, obs_spec, action_dim)
    with torch.no_grad():
        for name_, prm in model.named_parameters():
            if prm.abs().sum() == 0 and prm.dim() == 2:  # zero-init readouts: give an untrained but non-trivial field
                prm.normal_(0.0, 0.02)
    lo = list(map(float, action_low)) if action_low is not None else [-1.0] * action_dim
    hi = list(map(float, action_high)) if action_high is not None else [1.0] * action_dim
    norm = Normalizer({"action": {"min": lo, "max": hi}})
    return save_checkpoint(out_dir, model.eval(), norm, obs_spec, name, p.default_nfe,
                           training={"kind": "random-init", "seed": seed, "config": config},
                           action_low=lo, action_high=hi)


def random_checkpoint_for_env(env, out_dir: str | Path, name: str = "random", config: str = "tiny",
                              seed: int = 0) -> Path:
    """``make_random_checkpoint`` shaped to a Gymnasium env: the observation spec from its Dict
    observation space (float32), the action dimension and bounds from its Box action space. ``env`` is
    any object with those two spaces (policy/ never imports envs/)."""
    spec = {k: {"shape": list(s.shape), "dtype": "float32"} for k, s in env.observation_space.spaces.items()}
    return make_random_checkpoint(out_dir, obs_spec=spec, action_dim=env.action_space.shape[0], config=config,
                                  name=name, seed=seed, action_low=env.action_space.low,
                                  action_high=env.action_space.high)
