"""Localized Dynamic Mode Decomposition with Tikhonov damping (paper Sec. 3.2, Eq. 4; appendix B.1).

Columns are states: X = [Z_1 .. Z_{tau_w-1}], Y = [Z_2 .. Z_{tau_w}], both d x m with m = tau_w - 1.

    K_loc = Y X^T (X X^T + lambda I)^-1                                        (Eq. 4, the d x d form)
          = Y (X^T X + lambda I)^-1 X^T                                        (push-through identity)

The push-through form needs only the m x m Gram matrix X^T X (m = 3 at T = 4, d = 128): we never
invert, nor even form, a d x d matrix in the model. ``apply_k_loc`` returns K_loc z for a batch of
vectors z; ``k_loc`` forms K_loc itself (tests, analysis). The SVD variant uses X = U S V^T and
K_loc = Y V diag(s / (s^2 + lambda)) U^T (filter factors), which is the same operator.

All functions take batched tensors: X, Y (..., d, m). The small m x m systems are solved in float64
(ours): with lambda = 1e-3 a float32 Gram matrix of large latents loses most digits.
"""

from __future__ import annotations

import torch


def _pinv_rows(X: torch.Tensor, lam: float, solver: str = "gram") -> torch.Tensor:
    """A = (X^T X + lam I)^-1 X^T (..., m, d) in float64, so that K_loc = Y A.

    gram: an m x m solve of the Gram system (X^T X + lam I is positive definite, eigenvalues >= lam,
    so it stays solvable when X is rank-deficient); svd: X = U S V^T, A = V diag(s / (s^2 + lam)) U^T.
    """
    Xd = X.double()
    if solver == "gram":
        m = Xd.shape[-1]
        G = Xd.transpose(-1, -2) @ Xd + lam * torch.eye(m, dtype=Xd.dtype, device=Xd.device)
        return torch.linalg.solve(G, Xd.transpose(-1, -2))
    if solver == "svd":
        U, s, Vh = torch.linalg.svd(Xd, full_matrices=False)
        return Vh.transpose(-1, -2) @ ((s / (s * s + lam)).unsqueeze(-1) * U.transpose(-1, -2))
    raise ValueError(f"solver must be 'gram' or 'svd', got {solver!r}")


def apply_k_loc(X: torch.Tensor, Y: torch.Tensor, Z: torch.Tensor, lam: float = 1e-3,
                solver: str = "gram") -> torch.Tensor:
    """K_loc Z without forming K_loc: Y ((X^T X + lam I)^-1 X^T Z). X, Y (..., d, m); Z (..., d, k)."""
    return (Y.double() @ (_pinv_rows(X, lam, solver) @ Z.double())).to(Z.dtype)


def k_loc(X: torch.Tensor, Y: torch.Tensor, lam: float = 1e-3, solver: str = "gram") -> torch.Tensor:
    """K_loc (..., d, d) in the push-through (Gram) or SVD form; for tests and analysis."""
    return (Y.double() @ _pinv_rows(X, lam, solver)).to(X.dtype)


def k_loc_naive(X: torch.Tensor, Y: torch.Tensor, lam: float = 1e-3) -> torch.Tensor:
    """Eq. 4 verbatim: Y X^T (X X^T + lam I)^-1, a d x d solve. Reference and benchmark only."""
    d = X.shape[-2]
    A = X @ X.transpose(-1, -2) + lam * torch.eye(d, dtype=X.dtype, device=X.device)
    # K A = Y X^T  <=>  A^T K^T = (Y X^T)^T, and A is symmetric
    return torch.linalg.solve(A, (Y @ X.transpose(-1, -2)).transpose(-1, -2)).transpose(-1, -2)


def window_starts(T: int, tau_w: int) -> torch.Tensor:
    """Start index of the window each step tau uses (ours; see ``localized_dmd``)."""
    w = min(tau_w, T)
    tau = torch.arange(T)
    return (tau - w // 2).clamp(0, T - w)


def localized_dmd(Z: torch.Tensor, tau_w: int, lam: float = 1e-3, solver: str = "gram") -> torch.Tensor:
    """Advance every step's latent by its local Koopman operator: out[:, tau] = K_loc(W(tau)) Z_tau.

    Z: (B, T, d) latents Z_tau = E_var(x_var^(tau)). How windows tile T (ours):
    - the windows are all tau_w-long runs of consecutive steps (stride 1, T - tau_w + 1 of them);
    - step tau uses the window centred on it, clamped at the ends: start = clip(tau - tau_w // 2, 0, T - tau_w),
      so every step lies inside the window whose dynamics advance it;
    - each advanced state K_loc Z_tau is written back at tau (no averaging of overlaps: one window per step);
    - T < tau_w: one window of all T steps (m = T - 1).
    K_loc = Y A with A = (X^T X + lambda I)^-1 X^T is applied as Y (A Z_tau): one m x m solve per window,
    nothing d x d.
    """
    Bsz, T, d = Z.shape
    w = min(tau_w, T)
    win = Z.unfold(1, w, 1)  # (B, n_win, d, w): columns are states
    X, Y = win[..., :-1], win[..., 1:]
    A = _pinv_rows(X, lam, solver)  # (B, n_win, m, d)
    Zd = Z.double()
    if win.shape[1] == 1:  # T <= tau_w: every step uses the one window
        out = Y[:, 0].double() @ (A[:, 0] @ Zd.transpose(1, 2))  # (B, d, T)
        return out.transpose(1, 2).to(Z.dtype)
    starts = window_starts(T, w).to(Z.device)
    c = A[:, starts] @ Zd.unsqueeze(-1)  # (B, T, m, 1)
    return (Y[:, starts].double() @ c).squeeze(-1).to(Z.dtype)
