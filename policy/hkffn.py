"""Hybrid Koopman FFN (paper Sec. 3.1-3.2, Eqs. 1-3): the terminal readout that splits the velocity
field into a time-invariant part v_inv and a time-variant part v_var.

    X_inv, X_var = FourierFilter(h_in)                               (Eq. 1)
    h_inv = D_inv(E_inv(X_inv) K_inv)                                (Eq. 2, top)
    h_var = D_var(E_var(X_var) K_loc)                                (Eq. 2, bottom; K_loc from Eq. 4)
    v_inv = Proj_inv(h_inv), v_var = Proj_var(h_var), v = v_inv + v_var   (Eq. 3)

Both branches bypass the residual path (the HKFFN output is the velocity, not h_in + ...).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .dmd import localized_dmd
from .hkffn_fused import FoldedHKFFN


def parseval_weights(T: int) -> torch.Tensor:
    """Weight of each RFFT bin in the signal's energy: the bins 0 < k < T/2 stand for two conjugate bins."""
    n = T // 2 + 1
    w = torch.full((n,), 2.0)
    w[0] = 1.0
    if T % 2 == 0:
        w[-1] = 1.0
    return w


def energy_mask(amplitude: torch.Tensor, alpha: float, T: int, min_variant: int = 0) -> torch.Tensor:
    """Minimal set of top-amplitude frequencies whose cumulative energy reaches alpha (Sec. 3.1).

    amplitude: (T//2+1,) averaged amplitude spectrum. Energy of bin k (ours, Parseval):
    w_k * amplitude_k^2 with ``parseval_weights``. Bins are taken in order of decreasing amplitude
    (ties: lower frequency first) until the kept share of the total energy is >= alpha.
    ``min_variant`` = k > 0 (ours, ``model.min_variant_bins``): the k highest-frequency bins then go
    to the variant branch whatever alpha kept; should that leave no bin kept, the highest-amplitude
    bin below them is kept.
    Returns a bool mask (T//2+1,).
    """
    w = parseval_weights(T).to(amplitude)
    e = w * amplitude.float() ** 2
    n = e.numel()
    # stable descending sort by amplitude; ties keep the lower frequency first
    order = sorted(range(n), key=lambda k: (-float(amplitude[k]), k))
    total = float(e.sum())
    mask = torch.zeros(n, dtype=torch.bool)
    if total <= 0.0:
        mask[0] = True  # a silent spectrum: keep DC only
        return mask
    acc = 0.0
    for k in order:
        mask[k] = True
        acc += float(e[k])
        if acc >= alpha * total * (1 - 1e-9):
            break
    if min_variant > 0:
        if not 0 < min_variant < n:
            raise ValueError(f"min_variant must be in [0, {n - 1}] for {n} bins, got {min_variant}")
        mask[n - min_variant:] = False
        if not bool(mask.any()):
            mask[next(k for k in order if k < n - min_variant)] = True
    return mask


def describe_mask(mask) -> dict:
    """A frozen mask in words: the bins kept in X_inv, the bins of X_var, and whether X_var is empty
    (every bin kept: the variant branch idles, v_var is constant) or the Nyquist bin alone (at even T:
    (-1)^tau u, the same energy at every step, so it cannot place an event inside the chunk)."""
    m = [bool(b) for b in (mask.tolist() if hasattr(mask, "tolist") else mask)]
    var = [k for k, b in enumerate(m) if not b]
    n = len(m)
    return {"mask": m, "bins_kept": [k for k, b in enumerate(m) if b], "bins_variant": var,
            "variant_empty": not var, "variant_nyquist_only": var == [n - 1] and n > 1}


def mask_line(desc: dict) -> str:
    """One line for logs: 'kept [0, 1], variant [2] (the Nyquist bin alone)'."""
    note = (" (EMPTY: the variant branch idles)" if desc["variant_empty"] else
            " (the Nyquist bin alone)" if desc["variant_nyquist_only"] else "")
    return f"kept {desc['bins_kept']}, variant {desc['bins_variant']}{note}"


class FourierFilter(nn.Module):
    """RFFT along the physical step axis tau with a frequency mask from dataset-averaged amplitudes.

    Spectrum averaging (ours; the paper does not say how): in training mode every forward pass
    measures the amplitude |RFFT(h_in)| averaged over batch and channels (one mask shared by all
    channels, as Koopa does) and folds it into an exponential moving average (momentum 0.99; the first
    batches use a plain running mean, so early values are not biased to the init). The mask is
    recomputed from that average; in eval mode the average, and so the mask, is frozen: the checkpoint
    stores it (buffer ``amplitude`` and the mask in config.json), and inference never changes it.
    Because a change of mask changes the split abruptly (we saw the loss jump when it did), training
    freezes the mask after a warm-up (``TrainConfig.mask_warmup_steps``, ours): ``freeze()``.

    X_inv = IRFFT(mask * RFFT(h_in)) (applied as the equivalent T x T projector), X_var = h_in - X_inv,
    so X_inv + X_var == h_in exactly.
    """

    def __init__(self, T: int, alpha: float = 0.85, momentum: float = 0.99, min_variant: int = 0):
        super().__init__()
        self.T, self.alpha, self.momentum, self.min_variant = T, alpha, momentum, min_variant
        n = T // 2 + 1
        self.register_buffer("amplitude", torch.ones(n))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))
        self.register_buffer("mask", energy_mask(torch.ones(n), alpha, T, min_variant))
        self.register_buffer("frozen", torch.zeros((), dtype=torch.bool))
        self._frozen = False  # the buffer's value as a Python bool: no tensor read per call (torch.compile)
        self.cache_projector = False  # Shortcuts.cache_projector: P built once the mask is frozen
        self._P: torch.Tensor | None = None

    def freeze(self) -> None:
        self.frozen.fill_(True)
        self._frozen = True
        self._P = None
        if self.cache_projector:  # built here, not in the first compiled call after it (a recompile)
            self._frozen_projector(torch.float32, self.mask.device)

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self._frozen = bool(self.frozen)
        self._P = None

    @torch.compiler.disable  # runs eagerly under train.compile: its step count would recompile every step
    @torch.no_grad()
    def update(self, spec: torch.Tensor) -> None:
        amp = spec.abs().float().mean(dim=(0, 2))  # (T//2+1,): averaged over batch and channels
        c = int(self.count)
        m = min(self.momentum, c / (c + 1))
        self.amplitude.mul_(m).add_((1 - m) * amp)
        self.count.add_(1)
        self.mask.copy_(energy_mask(self.amplitude, self.alpha, self.T, self.min_variant).to(self.mask.device))

    def projector(self, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """P (T x T) with X_inv = P h along tau: P = IRFFT(mask * RFFT(I)). The filter is linear, so one
        small matmul replaces rfft -> mask -> irfft; built from the current mask on every call (a few
        T x T ops; the folded inference path keeps its own copy)."""
        eye = torch.eye(self.T, dtype=torch.float64, device=self.mask.device)
        spec = torch.fft.rfft(eye, dim=0) * self.mask.view(-1, 1)
        return torch.fft.irfft(spec, n=self.T, dim=0).to(dtype=dtype, device=device or self.mask.device)

    def _frozen_projector(self, dtype: torch.dtype, device) -> torch.Tensor:
        """``projector()`` of the frozen mask, built once (ours: the FFTs of building it took ~1 ms a
        call on 2 CPU cores, twice a training step); rebuilt after ``freeze`` or a load."""
        if self._P is None or self._P.dtype != dtype or self._P.device != device:
            with torch.no_grad():
                self._P = self.projector(dtype, device)
        return self._P

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.training and not self._frozen:
            self.update(torch.fft.rfft(h.detach().float(), dim=1))  # (B, T//2+1, D)
        if self.cache_projector and self._frozen:
            P = self._frozen_projector(h.dtype, h.device)
        else:
            P = self.projector(h.dtype, h.device)
        x_inv = P @ h
        return x_inv, h - x_inv


class Lift(nn.Module):
    """Encoder / decoder of a Koopman branch: a linear map plus a residual MLP, f(x) = W x + MLP(x).

    Ours (the paper names E and D but not their form). As EDMD dictionaries include the state itself
    next to nonlinear observables, the linear part carries the state and the MLP adds learned
    nonlinear observables; the MLP's last layer starts at zero, so a fresh lift is linear (Xavier).
    Why: with a plain MLP for E and D the readout E -> K -> D -> Proj is five maps deep, and on the
    dexart-bucket demos the HKFFN learned ~7x slower than an MLP readout (fm loss 0.58 vs 0.10 after
    150 tiny steps); on fixed backbone features the plain stack needed 3x the steps of a linear
    readout, this one none (results/experiments/diag_hkffn_learning.json).
    """

    def __init__(self, i: int, hidden: int, o: int):
        super().__init__()
        self.lin = nn.Linear(i, o, bias=False)
        nn.init.orthogonal_(self.lin.weight)
        self.mlp = nn.Sequential(nn.Linear(i, hidden), nn.GELU(), nn.Linear(hidden, o))
        nn.init.xavier_uniform_(self.mlp[0].weight)
        nn.init.zeros_(self.mlp[0].bias)
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lin(x) + self.mlp(x)


class InvariantBranch(nn.Module):
    """h_inv = D_inv(E_inv(X_inv) K_inv): a global learnable Koopman matrix (Sec. 3.2, SKO branch).

    K_inv (koopman_dim x koopman_dim) right-multiplies each step's lifted state, g(a_tau) K_inv ~ g(a_tau+1):
    one step tau -> tau+1 in the lifted space. Initialised orthogonal (ours).
    """

    def __init__(self, D: int, k: int):
        super().__init__()
        self.E_inv = Lift(D, D, k)
        self.K_inv = nn.Parameter(torch.empty(k, k))
        nn.init.orthogonal_(self.K_inv)
        self.D_inv = Lift(k, D, D)

    def forward(self, x_inv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.E_inv(x_inv)
        return self.D_inv(z @ self.K_inv), z

    def recon_loss(self, x_inv: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Optional Koopman reconstruction loss (ours): the decoded path reproduces X_inv,
        D_inv(E_inv(X_inv)) ~ X_inv, and one K_inv step lands on the next step, D_inv(z_tau K_inv) ~ X_inv[tau+1]."""
        target = x_inv.detach()
        rec = F.mse_loss(self.D_inv(z), target)
        adv = F.mse_loss(self.D_inv(z[:, :-1] @ self.K_inv), target[:, 1:])
        return rec + adv


class VariantBranch(nn.Module):
    """h_var = D_var(E_var(X_var) K_loc): localized DMD over sliding windows of tau_w steps (Sec. 3.2, Eq. 4)."""

    def __init__(self, D: int, d: int, tau_w: int, lam: float, solver: str, step: str = "onestep",
                 rank: int = 0, max_radius: float = 1.0):
        super().__init__()
        self.E_var = Lift(D, D, d)
        self.D_var = Lift(d, D, D)
        self.tau_w, self.lam, self.solver, self.step = tau_w, lam, solver, step
        self.rank, self.max_radius = rank, max_radius
        self.unrolled_solve = False  # Shortcuts.unrolled_solve: dmd.spd_solve written out

    def dmd(self, Z: torch.Tensor, unrolled: bool = False) -> torch.Tensor:
        """Z through the local operators (dmd.localized_dmd) with this branch's settings."""
        return localized_dmd(Z, self.tau_w, self.lam, self.solver, self.step, unrolled, self.rank, self.max_radius)

    def forward(self, x_var: torch.Tensor) -> torch.Tensor:
        Z = self.E_var(x_var)  # (B, T, d): Z_tau = E_var(x_var^(tau))
        return self.D_var(self.dmd(Z, self.unrolled_solve))


class HybridKoopmanFFN(nn.Module):
    """The HKFFN: filter, two Koopman branches, two projections. Returns (v_inv, v_var, aux)."""

    def __init__(self, D: int, out_dim: int, T: int, alpha: float, momentum: float, koopman_dim: int,
                 dynamic_dim: int, tau_w: int, lam: float, solver: str, zero_init: bool = True,
                 dmd_step: str = "onestep", dmd_rank: int = 0, dmd_max_radius: float = 1.0,
                 min_variant_bins: int = 0):
        super().__init__()
        self.filter = FourierFilter(T, alpha, momentum, min_variant_bins)
        self.inv = InvariantBranch(D, koopman_dim)
        self.var = VariantBranch(D, dynamic_dim, tau_w, lam, solver, dmd_step, dmd_rank, dmd_max_radius)
        self.Proj_inv = nn.Linear(D, out_dim)
        self.Proj_var = nn.Linear(D, out_dim)
        if zero_init:  # as DiT's final layer: a fresh model predicts v = 0
            for p in (self.Proj_inv, self.Proj_var):
                nn.init.zeros_(p.weight)
                nn.init.zeros_(p.bias)
        self.folded: FoldedHKFFN | None = None

    def fold_for_inference(self) -> "HybridKoopmanFFN":
        """Fold the linear maps together (policy/hkffn_fused.py) from the weights as they are now; the
        forward pass then uses the fold until ``train()``, ``load_state_dict`` or ``unfold()``."""
        self.eval()
        self.folded = FoldedHKFFN(self)
        return self

    def unfold(self) -> None:
        self.folded = None

    def train(self, mode: bool = True) -> "HybridKoopmanFFN":
        if mode:
            self.folded = None
        return super().train(mode)

    def _load_from_state_dict(self, *args, **kwargs):
        self.folded = None  # new weights: a fold taken before would be stale
        super()._load_from_state_dict(*args, **kwargs)

    def forward(self, h_in: torch.Tensor, want_recon: bool = False):
        if self.folded is not None and not want_recon:  # inference: the folded weights
            v_inv, v_var = self.folded(h_in)
            return v_inv, v_var, {}
        x_inv, x_var = self.filter(h_in)
        h_inv, z = self.inv(x_inv)
        h_var = self.var(x_var)
        v_inv, v_var = self.Proj_inv(h_inv), self.Proj_var(h_var)
        aux = {"recon": self.inv.recon_loss(x_inv, z)} if want_recon else {}
        return v_inv, v_var, aux


def count_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


__all__ = ["FourierFilter", "HybridKoopmanFFN", "InvariantBranch", "VariantBranch", "describe_mask", "energy_mask",
           "mask_line",
           "parseval_weights", "count_params"]
