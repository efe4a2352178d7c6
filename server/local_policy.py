"""`LocalPolicy`: a checkpoint behind the `Policy` interface (via koopmanflow.policy.runtime).

The only place the server touches the model; everything else sees `Policy`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from koopmanflow.protocol import ArraySpec, PolicyMetadata


def checkpoint_id(cfg: Mapping) -> str:
    """'<name>@<first 12 hex of the weights' SHA-256>' (the content hash recorded in the checkpoint's config)."""
    return f"{cfg.get('name', '?')}@{str(cfg.get('weights_sha256') or 'unhashed')[:12]}"


class LocalPolicy:
    """Serve a `PolicyRuntime`. ``nfe`` overrides the checkpoint's default NFE (kf-serve --nfe)."""

    def __init__(self, runtime, nfe: int | None = None, name: str | None = None):
        from koopmanflow.policy.checkpoint import masks_of

        self.runtime = rt = runtime
        cfg = getattr(rt, "config", {}) or {}
        low = getattr(rt, "action_low", None) or cfg.get("action_low")
        high = getattr(rt, "action_high", None) or cfg.get("action_high")
        model_cfg = cfg.get("model") if isinstance(cfg.get("model"), dict) else {}
        self._meta = PolicyMetadata(
            name=name or rt.name,
            obs_spec={k: ArraySpec(tuple(v["shape"]), v.get("dtype", "float32")) for k, v in rt.obs_spec.items()},
            action_dim=int(rt.action_dim), horizon=int(rt.horizon), n_obs_steps=int(rt.n_obs_steps),
            n_action_steps=int(rt.n_action_steps), default_nfe=int(nfe or rt.default_nfe),
            num_params=int(rt.num_params),
            action_low=None if low is None else tuple(float(x) for x in low),
            action_high=None if high is None else tuple(float(x) for x in high),
            extra={"device": str(getattr(rt, "device", "cpu")), "freq_mask": list(getattr(rt, "freq_mask", []) or []),
                   "freq_masks": masks_of(cfg), "rtc_max_delay": int(model_cfg.get("rtc_max_delay", 0) or 0),
                   "model": {k: v for k, v in model_cfg.items() if isinstance(v, (int, float, str, bool))},
                   "checkpoint": checkpoint_id(cfg)},
        )

    @classmethod
    def load(cls, ckpt_dir: str | Path, device: str = "cpu", nfe: int | None = None, name: str | None = None,
             threads: int | None = None) -> "LocalPolicy":
        """Load a checkpoint directory (raises koopmanflow.policy CheckpointError with the reason).

        threads: torch intra-op threads (None keeps torch's default; 1 is best on a small shared CPU).
        """
        from koopmanflow.policy.runtime import PolicyRuntime

        if threads:
            import torch
            torch.set_num_threads(int(threads))

        return cls(PolicyRuntime.load(ckpt_dir, device=device), nfe=nfe, name=name)

    @property
    def metadata(self) -> PolicyMetadata:
        return self._meta

    def warmup(self) -> None:
        self.runtime.warmup()

    @property
    def accepts_prefix(self) -> bool:
        """Whether the checkpoint was trained for real-time chunking (``model.rtc_max_delay`` > 0)."""
        return getattr(self.runtime, "rtc_max_delay", 0) > 0

    def infer(self, obs: Mapping[str, np.ndarray], *, nfe: int | None = None,
              seeds: Sequence[int | None] | None = None,
              prefixes: Sequence[np.ndarray | None] | None = None) -> Mapping[str, np.ndarray]:
        return self.runtime.predict(dict(obs), nfe=nfe or self._meta.default_nfe, seeds=seeds, prefixes=prefixes)

    def reset(self) -> None:  # KoopmanFlow keeps no per-episode state
        pass
