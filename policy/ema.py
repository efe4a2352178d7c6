"""EMA teacher / evaluation weights (ours, following ManiFlow):
decay_k = min(0.9999, 1 - (1 + k)^-0.75) after step k; theta_ema <- decay theta_ema + (1 - decay) theta.
Buffers (the HKFFN's spectrum and mask) are copied, not averaged. The EMA weights are the ones
evaluated, saved in checkpoints and served.
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn


def ema_decay(step: int, max_decay: float = 0.9999, power: float = 0.75) -> float:
    return min(max_decay, 1.0 - (1.0 + step) ** (-power))


class EMA:
    """``fused`` (kf-train with ``train.shortcuts``): the update as one pass, theta_ema + (1 - decay)
    (theta - theta_ema), the same value up to float rounding; off: the scaled sum written above."""

    def __init__(self, model: nn.Module, max_decay: float = 0.9999, power: float = 0.75, fused: bool = False):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.max_decay, self.power, self.step, self.fused = max_decay, power, 0, fused

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        d = ema_decay(self.step, self.max_decay, self.power)
        pe = list(self.model.parameters())
        if self.fused:
            torch._foreach_lerp_(pe, [p.detach() for p in model.parameters()], 1.0 - d)
        else:
            torch._foreach_mul_(pe, d)
            torch._foreach_add_(pe, [p.detach() for p in model.parameters()], alpha=1.0 - d)
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)
        self.step += 1
        return d
