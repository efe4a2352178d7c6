"""Which exact rearrangements of the network's computation a model runs, chosen once where it is set up.

The model files (dit.py, encoders.py) hold the plain computation, as the paper states it; policy/fast.py
holds the rearrangements: the same function of the same parameters up to float rounding, faster where
they are used (tests/policy/test_train_speed.py, tests/policy/test_shortcuts.py). None adds, removes or
renames a parameter or buffer, so every checkpoint loads under every choice.

    KoopmanFlowNet(cfg, spec, A)                                      # Shortcuts(): the serving path
    KoopmanFlowNet(cfg, spec, A, shortcuts=Shortcuts.training())      # kf-train's student
    ema.model.set_shortcuts(Shortcuts.teacher())                      # kf-train's EMA teacher

kf-train picks the student's and the teacher's from ``train.shortcuts`` (false: ``plain()`` for both);
load_checkpoint and PolicyRuntime set ``serving()``. A module never picks one by itself (not by grad
mode, train / eval mode or its input's type).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class Shortcuts:
    """The defaults are the serving path: a model built for inference ran the chunked pass only."""

    chunked_point_pass: bool = True
    """Point-cloud encoder: its passes over all N points without autograd (the whole pass of serving and
    of the EMA teacher, the winner search of ``selected_point_backward``) run over cache-sized chunks of
    the batch (fast.CHUNK_POINTS points each). The MLP acts on each point alone, so the chunks give the
    values of one pass; on 2 CPU cores the all-points pass at batch 128 ran 2.5x faster. Under
    autograd (a student without ``selected_point_backward``) the chunks keep their graph."""

    selected_point_backward: bool = False
    """Point-cloud encoder, training: the max-pool passes gradient only to the point that wins each
    channel and the token projection only to the K token points, so the per-point MLP runs once over all
    N points without autograd (to find the winners) and again, with autograd, over the C + K points that
    get gradient (96 of 512 at ``small``). Used only where the spec's N exceeds C + K."""

    folded_point_tokens: bool = False
    """Point tokens c = W f + b left unprojected (fast.FactoredTokens) and W, b folded into every
    cross-attention's key and value maps, W_k c + b_k = (W_k W) f + (W_k b + b_k): no (S K) x C x D
    projection, keys at C instead of D channels. Needs ``value_last_cross``; without a point cloud in
    the spec it does nothing."""

    value_last_cross: bool = False
    """Cross-attention, for T action tokens over L > T observation tokens: the value projection after
    the attention weights, A (C W_v^T + b_v) = (A C) W_v^T + b_v (rows of A sum to 1), and the key norm
    as a scale on the logits, q.(k g / rms(k)) = (q g).k / rms(k). Used where the spec's L exceeds T
    (or with ``folded_point_tokens``); elsewhere the plain attention runs."""

    explicit_self: bool = False
    """Self-attention over the T action tokens as softmax(q k^T / sqrt(hd)) v written out instead of the
    fused kernel: the compiled training step fuses the tiny (T x T) logits with the ops around them (the
    kernel's forward and backward were ~8% of a ``small`` step, 148 against 136 ms)."""

    unrolled_solve: bool = False
    """DMD (hkffn.VariantBranch): the m x m Cholesky solves written out entry by entry (dmd.spd_solve)
    instead of batched LAPACK calls; the same algorithm."""

    cache_projector: bool = False
    """Frequency filter (hkffn.FourierFilter): the frozen mask's T x T projector built once, not per
    call (the FFTs took ~1 ms a call on 2 CPU cores, twice a training step)."""

    def __post_init__(self):
        if self.folded_point_tokens and not self.value_last_cross:
            raise ValueError("Shortcuts: folded_point_tokens needs value_last_cross (the plain "
                             "cross-attention takes projected tokens)")

    @classmethod
    def plain(cls) -> "Shortcuts":
        """Every computation as the model files write it (train.shortcuts=false; for checking)."""
        return cls(chunked_point_pass=False)

    @classmethod
    def serving(cls) -> "Shortcuts":
        """A model loaded for inference (load_checkpoint, PolicyRuntime): the chunked pass only."""
        return cls()

    @classmethod
    def training(cls, on: bool = True) -> "Shortcuts":
        """kf-train's student (train mode, autograd): every rearrangement; ``on=False``: ``plain()``."""
        if not on:
            return cls.plain()
        return cls(chunked_point_pass=True, selected_point_backward=True, folded_point_tokens=True,
                   value_last_cross=True, explicit_self=True, unrolled_solve=True, cache_projector=True)

    @classmethod
    def teacher(cls, on: bool = True) -> "Shortcuts":
        """kf-train's EMA teacher (eval mode, no autograd; also its validation sampling): the student's
        set without the selected-point backward (no gradient to select points for)."""
        return dataclasses.replace(cls.training(on), selected_point_backward=False) if on else cls.plain()
