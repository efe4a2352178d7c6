"""Localized Dynamic Mode Decomposition with Tikhonov damping (paper Sec. 3.2, Eq. 4; appendix B.1).

Columns are states: X = [Z_1 .. Z_{tau_w-1}], Y = [Z_2 .. Z_{tau_w}], both d x m with m = tau_w - 1.

    K_loc = Y X^T (X X^T + lambda I)^-1                                        (Eq. 4, the d x d form)
          = Y (X^T X + lambda I)^-1 X^T                                        (push-through identity)

The push-through form needs only the m x m Gram matrix X^T X (m = 3 at T = 4, d = 128): we never
invert, nor even form, a d x d matrix in the model. ``apply_k_loc`` returns K_loc z for a batch of
vectors z; ``k_loc`` forms K_loc itself (tests, analysis). The SVD variant uses X = U S V^T and
K_loc = Y V diag(s / (s^2 + lambda)) U^T (filter factors), which is the same operator.

Two options of ours make K_loc do something a window does not already hold (the paper is silent on
the readout): ``step="forecast"`` applies the operator of the trailing window to the window's own
last state, a real one-step prediction, and ``rank`` r < m cuts the pseudo-inverse to the top r
singular directions of X (the paper's "Truncated SVD", Sec. 3.2), so that even inside the window
K_loc is a rank-r filter rather than the window's exact replay. Both clamp the spectral radius of
K_loc to ``max_radius`` and fall back to the identity where a result is not finite.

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


class _SymEig(torch.autograd.Function):
    """torch.linalg.eigh of a batch of symmetric matrices with a backward pass that stays finite
    when eigenvalues coincide (ours): the eigenvector term's 1 / (l_j - l_i) is broadened to
    (l_j - l_i) / ((l_j - l_i)^2 + eps), eps = (1e-9 max|l|)^2 (plus a floor). Away from ties it is
    the exact gradient; at a tie inside the kept (or the dropped) set, which the rank cut's projector
    does not depend on, it gives 0 instead of inf * 0. Backward: G_bar = V (diag(l_bar) + F o (V^T V_bar)) V^T,
    symmetrised."""

    @staticmethod
    def forward(ctx, G):
        L, V = torch.linalg.eigh(G)
        ctx.save_for_backward(L, V)
        return L, V

    @staticmethod
    def backward(ctx, gL, gV):
        L, V = ctx.saved_tensors
        Vt = V.transpose(-1, -2)
        inner = torch.zeros_like(V) if gL is None else torch.diag_embed(gL)
        if gV is not None:
            diff = L.unsqueeze(-2) - L.unsqueeze(-1)  # [i, j] = l_j - l_i
            eps = (1e-9 * L.abs().amax(-1, keepdim=True).unsqueeze(-1)) ** 2 + 1e-200
            F = diff / (diff * diff + eps)  # 0 on the diagonal (diff = 0 there)
            inner = inner + F * (Vt @ gV)
        gG = V @ inner @ Vt
        return 0.5 * (gG + gG.transpose(-1, -2))


def rank_cut_rows(X: torch.Tensor, lam: float, rank: int) -> torch.Tensor:
    """A_r = V_r diag(1 / (s_r^2 + lam)) V_r^T X^T (..., m, d) in float64: the damped pseudo-inverse
    of X cut to its top ``rank`` singular directions (the paper's truncated SVD; X = U S V^T, so
    A_r = V_r diag(s_r / (s_r^2 + lam)) U_r^T). V and s^2 come from the m x m Gram matrix X^T X
    (``_SymEig``): nothing d x d, and a finite gradient at repeated singular values. rank >= m: the
    uncut form, equal to ``_pinv_rows``."""
    Xd = X.double()
    Xt = Xd.transpose(-1, -2)
    m = Xd.shape[-1]
    L, V = _SymEig.apply(Xt @ Xd)  # ascending eigenvalues s^2
    r = min(rank, m)
    Vr, s2 = V[..., m - r:], L[..., m - r:].clamp_min(0.0)
    return (Vr / (s2 + lam).unsqueeze(-2)) @ (Vr.transpose(-1, -2) @ Xt)


@torch.compiler.disable  # complex eigenvalues: eager, outside any compiled graph
@torch.no_grad()
def radius_scale(A: torch.Tensor, Y: torch.Tensor, max_radius: float) -> torch.Tensor:
    """min(1, max_radius / rho(K_loc)) per window (..., 1), K_loc = Y A. The nonzero eigenvalues of
    the d x d K_loc = Y A are those of the m x m A Y, so rho costs an m x m eigenvalue problem. The
    scale is taken without gradient (as spectral normalisation holds its power-iteration vectors
    fixed): the clamped operator is rho-bounded, its gradient that of K_loc times the scale. Where rho
    is not finite the scale is 0 and the caller's identity fallback takes the window."""
    rho = torch.linalg.eigvals(A.double() @ Y.double()).abs().amax(-1, keepdim=True)
    scale = torch.where(rho > max_radius, max_radius / rho.clamp_min(1e-300), torch.ones_like(rho))
    return torch.where(torch.isfinite(rho), scale, torch.zeros_like(rho))


def apply_windows(X: torch.Tensor, Y: torch.Tensor, z: torch.Tensor, lam: float, rank: int = 0,
                  max_radius: float = 1.0, unrolled: bool = False) -> torch.Tensor:
    """K_loc z for each window (X, Y (..., d, m)) and one vector per window z (..., d), in float64,
    with the spectral radius of K_loc clamped to ``max_radius`` (<= 0: no clamp) and the identity
    (K_loc z = z) where the result is not finite. ``rank`` > 0 cuts the pseudo-inverse (``rank_cut_rows``)."""
    Xd, Yd, zd = X.double(), Y.double(), z.double()
    if rank > 0:
        A = rank_cut_rows(Xd, lam, rank)
    else:
        A = _pinv_rows(Xd, lam, "gram", unrolled)
    out = (Yd @ (A @ zd.unsqueeze(-1))).squeeze(-1)
    if max_radius > 0:
        out = out * radius_scale(A, Yd, max_radius)
    ok = torch.isfinite(out).all(-1, keepdim=True)
    return torch.where(ok, out, zd)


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


STEPS: tuple[str, ...] = ("onestep", "advance", "identity", "forecast")


def _forecast(Z: torch.Tensor, tau_w: int, lam: float, rank: int, max_radius: float, unrolled: bool) -> torch.Tensor:
    """``step="forecast"``: out[:, tau] = K_loc([tau - tau_w, tau - 1]) z_{tau-1}, the operator of the
    trailing window applied to its own last state (see ``localized_dmd``)."""
    T = Z.shape[1]
    Zd = Z.double()
    outs = [Zd[:, :min(T, 2)]]  # steps 0 and 1: no pair of states behind them, K_loc = I
    for tau in range(2, min(tau_w, T)):  # a window not yet full: the states 0..tau-1 (m = tau - 1)
        W = Zd[:, :tau].transpose(1, 2)  # (B, d, tau): columns are states
        outs.append(apply_windows(W[..., :-1], W[..., 1:], W[..., -1], lam, rank, max_radius, unrolled).unsqueeze(1))
    if T > tau_w:  # full windows: the one ending at tau - 1 for tau = tau_w .. T-1
        win = Zd[:, :-1].unfold(1, tau_w, 1)  # (B, T - tau_w, d, tau_w)
        outs.append(apply_windows(win[..., :-1], win[..., 1:], win[..., -1], lam, rank, max_radius, unrolled))
    return torch.cat(outs, dim=1).to(Z.dtype)


def _cut_in_window(Z: torch.Tensor, w: int, lam: float, rank: int, max_radius: float, step: str) -> torch.Tensor:
    """``onestep`` / ``advance`` with the rank-r pseudo-inverse: each step's centred window, as
    ``localized_dmd`` tiles them, applied through ``apply_windows``."""
    T = Z.shape[1]
    win = Z.double().unfold(1, w, 1)  # (B, n_win, d, w)
    starts = window_starts(T, w).to(Z.device)
    X, Y = win[:, starts, :, :-1], win[:, starts, :, 1:]  # (B, T, d, m): step tau's window
    src = Z if step == "advance" else torch.cat([Z[:, :1], Z[:, :-1]], dim=1)
    out = apply_windows(X, Y, src, lam, rank, max_radius)
    if step == "onestep":
        out = torch.cat([Z[:, :1].double(), out[:, 1:]], dim=1)
    return out.to(Z.dtype)


def localized_dmd(Z: torch.Tensor, tau_w: int, lam: float = 1e-3, solver: str = "gram",
                  step: str = "onestep", unrolled: bool = False, rank: int = 0,
                  max_radius: float = 1.0) -> torch.Tensor:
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
      (results/experiments/diag_hkffn_learning.json).
    - ``identity``: no DMD (K_loc = I), the ablation that measures what the local operator adds.
    - ``forecast`` (ours): out[:, tau] = K_loc([tau - tau_w, tau - 1]) z_{tau-1}, the operator
      fitted on the trailing window applied to that window's last state, which is a column of Y but
      not of X: a real one-step prediction, not a replay. With T = 16 and tau_w = 4 the 12 steps
      tau >= 4 have a full window behind them; a step 2 <= tau < tau_w uses the states 0..tau-1
      (m = tau - 1), and steps 0 and 1 pass z_tau through (no pair of states behind them). At T = 4
      steps 2 and 3 are predictions from 1 and 2 pairs. (Koopa's other form, K^k from one window,
      is not offered.)
    ``onestep`` and ``advance`` apply K_loc only to a column it was fitted on, so at m = tau_w - 1
    << d they reproduce the window up to lambda (identity / one-step shift to ~1e-5 on random
    latents). ``rank`` = r (0 < r < m, ours: the paper's truncated SVD) cuts A to the top r singular
    directions of X (``rank_cut_rows``), so that K_loc is a rank-r filter even there. ``forecast``
    and a rank cut clamp the spectral radius of K_loc to ``max_radius`` (``radius_scale``) and fall
    back to K_loc = I where a result is not finite; the uncut onestep / advance are left as they were.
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
    if step not in STEPS:
        raise ValueError(f"step must be one of {', '.join(repr(s) for s in STEPS)}, got {step!r}")
    if rank < 0:
        raise ValueError(f"rank must be >= 0 (0: no cut), got {rank}")
    if step == "identity":  # the no-DMD ablation: K_loc = I, h_var = D_var(E_var(X_var))
        return Z
    if step == "forecast":
        return _forecast(Z, min(tau_w, Z.shape[1]), lam, rank, max_radius, unrolled)
    Bsz, T, d = Z.shape
    w = min(tau_w, T)
    if 0 < rank < w - 1:  # a cut that removes something: the rank-r filter
        return _cut_in_window(Z, w, lam, rank, max_radius, step)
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
