"""Localized Dynamic Mode Decomposition with Tikhonov damping (paper Sec. 3.2, Eq. 4; appendix B.1).

Columns are states: X = [Z_1 .. Z_{tau_w-1}], Y = [Z_2 .. Z_{tau_w}], both d x m with m = tau_w - 1.

    K_loc = Y X^T (X X^T + lambda I)^-1                                        (Eq. 4, the d x d form)
          = Y (X^T X + lambda I)^-1 X^T                                        (push-through identity)

The push-through form needs only the m x m Gram matrix X^T X (m = 3 at T = 4, d = 128): we never
invert, nor even form, a d x d matrix in the model. ``apply_k_loc`` returns K_loc z for a batch of
vectors z; ``k_loc`` forms K_loc itself (tests, analysis). The SVD variant uses X = U S V^T and
K_loc = Y V diag(s / (s^2 + lambda)) U^T (filter factors), which is the same operator.

All functions take batched tensors: X, Y (..., d, m). The small m x m systems are solved in float64
(ours): with lambda = 1e-3 a float32 Gram matrix of large latents loses most digits. ``localized_dmd``
applies the solved operator in the latents' own dtype.
"""

from __future__ import annotations

import torch


def spd_solve(G: torch.Tensor, R: torch.Tensor, unrolled: bool = False) -> torch.Tensor:
    """G^-1 R for a batch of symmetric positive definite G (..., m, m) and R (..., m, k): a Cholesky
    solve. G's eigenvalues are >= lambda > 0, so it cannot fail on finite input (unchecked: no host sync).

    With ``unrolled`` (training, ``train.shortcuts``; inference keeps torch's batched Cholesky), m <= 4
    (the windows at small T: m = tau_w - 1 = 3 at T = 4) is written out entry by entry, G = L L^T
    then two triangular substitutions, as elementwise products over the batch that torch.compile fuses
    with the ops around them and autograd differentiates as such (ours: on 2 CPU cores the DMD's
    forward and backward at batch 128 took ~1 ms against 3.2 ms through the batched LAPACK calls);
    the same algorithm, so as stable on the near-singular windows of slowly moving latents. Larger m:
    torch's batched Cholesky."""
    m = G.shape[-1]
    if m > 4 or not unrolled:
        return torch.cholesky_solve(R, torch.linalg.cholesky_ex(G, check_errors=False)[0])

    def g(i: int, j: int) -> torch.Tensor:  # G_ij as (..., 1), broadcast over R's columns
        return G[..., i, j].unsqueeze(-1)

    def minus(a: torch.Tensor, terms: list[torch.Tensor]) -> torch.Tensor:  # a - sum(terms)
        for t in terms:
            a = a - t
        return a

    L: dict[tuple[int, int], torch.Tensor] = {}
    for j in range(m):  # G = L L^T
        L[j, j] = torch.sqrt(minus(g(j, j), [L[j, k] ** 2 for k in range(j)]))
        for i in range(j + 1, m):
            L[i, j] = minus(g(i, j), [L[i, k] * L[j, k] for k in range(j)]) / L[j, j]
    y: list[torch.Tensor] = []
    for i in range(m):  # L y = R
        y.append(minus(R[..., i, :], [L[i, k] * y[k] for k in range(i)]) / L[i, i])
    x: dict[int, torch.Tensor] = {}
    for i in reversed(range(m)):  # L^T x = y
        x[i] = minus(y[i], [L[k, i] * x[k] for k in range(i + 1, m)]) / L[i, i]
    return torch.stack([x[i] for i in range(m)], dim=-2)


def _pinv_rows(X: torch.Tensor, lam: float, solver: str = "gram", unrolled: bool = False) -> torch.Tensor:
    """A = (X^T X + lam I)^-1 X^T (..., m, d) in float64, so that K_loc = Y A.

    gram: an m x m solve of the Gram system (X^T X + lam I is positive definite, eigenvalues >= lam,
    so it stays solvable when X is rank-deficient); svd: X = U S V^T, A = V diag(s / (s^2 + lam)) U^T.
    """
    Xd = X.double()
    if solver == "gram":
        Xt = Xd.transpose(-1, -2)
        G = Xt @ Xd
        G.diagonal(dim1=-2, dim2=-1).add_(lam)  # + lam I, without building I on every call
        if unrolled:  # G is symmetric positive definite (eigenvalues >= lam > 0)
            return spd_solve(G, Xt, unrolled=True)
        # the LU solve cannot fail on finite input either: skip solve's per-call error checks (a host
        # sync each, a fifth of the DMD at batch 1)
        return torch.linalg.solve_ex(G, Xt, check_errors=False)[0]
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


_INDEX: dict = {}


def _onestep_index(T: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """For tau = 1..T-1: the window tau uses and the column of its X that holds z_{tau-1}."""
    key = (T, w, device)
    if key not in _INDEX:
        s = window_starts(T, w)[1:]
        _INDEX[key] = (s.to(device), (torch.arange(1, T) - 1 - s).to(device))
    return _INDEX[key]


def localized_dmd(Z: torch.Tensor, tau_w: int, lam: float = 1e-3, solver: str = "gram",
                  step: str = "onestep", unrolled: bool = False) -> torch.Tensor:
    """Pass every step's latent through its local Koopman operator K_loc(W(tau)) (Eq. 4).

    Z: (B, T, d) latents Z_tau = E_var(x_var^(tau)). Two readouts (ours; the paper writes
    h_var = D_var(E_var(X_var) K_loc) and is silent on the alignment):
    - ``onestep`` (default): the DMD one-step reconstruction of the trajectory,
      out[:, tau] = K_loc(W(tau)) Z_{tau-1} for tau >= 1 and out[:, 0] = Z_0 (the initial condition).
      The pair (Z_{tau-1}, Z_tau) is a column pair of the window, so out[:, tau] is Z_tau seen
      through the window's damped linear dynamics: what the window's modes explain of step tau is
      kept at tau, what they do not (directions with singular values << sqrt(lambda)) is damped.
    - ``advance``: out[:, tau] = K_loc(W(tau)) Z_tau, the next step predicted from step tau and
      written back at tau. It moves every step's content one step earlier, so the per-step content a
      velocity needs at tau (the noise of x_t at tau) must already sit at tau-1 in h_in. We default to
      onestep for that reason; on the dexart demos at T = 4 both trained to the same loss
      (results/diag_hkffn_learning.json).
    - ``identity``: no DMD (K_loc = I), the ablation that measures what the local operator adds.
    How windows tile T (ours):
    - the windows are all tau_w-long runs of consecutive steps (stride 1, T - tau_w + 1 of them);
    - step tau uses the window centred on it, clamped at the ends: start = clip(tau - tau_w // 2, 0, T - tau_w),
      which always holds the pair (tau-1, tau);
    - each output is written at tau (no averaging of overlaps: one window per step);
    - T < tau_w: one window of all T steps (m = T - 1).
    K_loc = Y A with A = (X^T X + lambda I)^-1 X^T is applied as Y (A z): one m x m solve per window,
    nothing d x d. For ``onestep`` (Gram form) even A is not needed: z_{tau-1} is a column of the
    window's X, x_j = X e_j, and with G = X^T X + lambda I

        K_loc x_j = Y G^-1 X^T X e_j = Y G^-1 (G - lambda I) e_j = y_j - lambda (Y G^-1) e_j,

    so out[:, tau] = z_tau - lambda (G^-1 Y^T)[j, :]: one solve against Y^T and a subtraction (exact
    algebra; a third of the ops, which is what costs at batch 1). ``unrolled``: see ``spd_solve``.
    """
    if step not in ("onestep", "advance", "identity"):
        raise ValueError(f"step must be 'onestep', 'advance' or 'identity', got {step!r}")
    if step == "identity":  # the no-DMD ablation: K_loc = I, h_var = D_var(E_var(X_var))
        return Z
    Bsz, T, d = Z.shape
    w = min(tau_w, T)
    if step == "onestep" and solver == "gram":
        Zd = Z.double()
        if T <= tau_w:  # one window of all T steps: X = Z_0..T-2, Y = Z_1..T-1 as rows, step tau is row tau - 1
            Xr, Yr = Zd[:, :-1], Zd[:, 1:]  # (B, m, d)
        else:
            win = Zd.unfold(1, w, 1).transpose(-1, -2)  # (B, n_win, w, d): each window's states as rows
            Xr, Yr = win[..., :-1, :], win[..., 1:, :]
        G = Xr @ Xr.transpose(-1, -2)
        G.diagonal(dim1=-2, dim2=-1).add_(lam)
        R = spd_solve(G, Yr, unrolled)  # G^-1 Y^T; G is symmetric positive definite (eigenvalues >= lam)
        if T > tau_w:
            s, j = _onestep_index(T, w, Z.device)
            R = R[:, s, j]  # (B, T - 1, d): the row of step tau's window that holds z_tau
        return torch.cat([Zd[:, :1], torch.add(Zd[:, 1:], R, alpha=-lam)], dim=1).to(Z.dtype)
    win = Z.unfold(1, w, 1)  # (B, n_win, d, w): columns are states
    X, Y = win[..., :-1], win[..., 1:]
    # the m x m solve runs in float64; A = (X^T X + lam I)^-1 X^T is bounded (its singular values are
    # s / (s^2 + lam) <= 1 / (2 sqrt(lam)) ~ 16), so applying it in Z's dtype loses nothing that matters
    A = _pinv_rows(X, lam, solver, unrolled).to(Z.dtype)  # (B, n_win, m, d)
    src = Z if step == "advance" else torch.cat([Z[:, :1], Z[:, :-1]], dim=1)  # z fed at each tau
    if win.shape[1] == 1:  # T <= tau_w: every step uses the one window
        out = (Y[:, 0] @ (A[:, 0] @ src.transpose(1, 2))).transpose(1, 2)  # (B, T, d)
    else:
        starts = window_starts(T, w).to(Z.device)
        out = (Y[:, starts] @ (A[:, starts] @ src.unsqueeze(-1))).squeeze(-1)
    if step == "onestep":
        out = torch.cat([Z[:, :1], out[:, 1:]], dim=1)
    return out
