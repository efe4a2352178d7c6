"""K_loc (paper Eq. 4) in push-through (Gram) and SVD form against the d x d closed form."""

import pytest
import torch

from koopmanflow.policy.dmd import apply_k_loc, k_loc, k_loc_naive, localized_dmd, spd_solve, window_starts


def _rel(a, b):
    return float((a - b).norm() / b.norm())


def test_gram_form_equals_naive_closed_form_float64():
    g = torch.Generator().manual_seed(0)
    X = torch.randn(128, 3, generator=g, dtype=torch.float64)
    Y = torch.randn(128, 3, generator=g, dtype=torch.float64)
    ref = k_loc_naive(X, Y, 1e-3)
    assert _rel(k_loc(X, Y, 1e-3, "gram"), ref) < 1e-6
    assert _rel(k_loc(X, Y, 1e-3, "svd"), ref) < 1e-6


def test_batched_matches_per_item():
    g = torch.Generator().manual_seed(1)
    X = torch.randn(5, 7, 64, 3, generator=g, dtype=torch.float64)
    Y = torch.randn(5, 7, 64, 3, generator=g, dtype=torch.float64)
    K = k_loc(X, Y, 1e-3)
    assert K.shape == (5, 7, 64, 64)
    for i in (0, 4):
        for j in (0, 6):
            assert _rel(K[i, j], k_loc_naive(X[i, j], Y[i, j], 1e-3)) < 1e-6
    Z = torch.randn(5, 7, 64, 2, generator=g, dtype=torch.float64)
    assert _rel(apply_k_loc(X, Y, Z, 1e-3), K @ Z) < 1e-9


def test_rank_deficient_X_stays_finite():
    g = torch.Generator().manual_seed(2)
    z = torch.randn(128, 1, generator=g, dtype=torch.float64)
    X = z.repeat(1, 3)  # repeated columns: rank 1
    Y = torch.randn(128, 3, generator=g, dtype=torch.float64)
    for solver in ("gram", "svd"):
        K = k_loc(X, Y, 1e-3, solver)
        assert torch.isfinite(K).all()
        assert _rel(K, k_loc_naive(X, Y, 1e-3)) < 1e-6
    X0 = torch.zeros(16, 3, dtype=torch.float64)  # an all-zero window
    assert torch.isfinite(k_loc(X0, Y[:16], 1e-3)).all()
    Xf = X.float()  # also in float32 inputs (solved in float64 inside)
    assert torch.isfinite(apply_k_loc(Xf, Y.float(), torch.randn(128, 1))).all()


def test_localized_dmd_uses_centred_clamped_windows():
    assert window_starts(4, 4).tolist() == [0, 0, 0, 0]
    assert window_starts(16, 4).tolist() == [0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 12]
    assert window_starts(3, 4).tolist() == [0, 0, 0]  # T < tau_w: one window of all steps
    g = torch.Generator().manual_seed(3)
    Z = torch.randn(2, 16, 8, generator=g, dtype=torch.float64)
    adv, one = localized_dmd(Z, 4, 1e-3, step="advance"), localized_dmd(Z, 4, 1e-3)
    for tau in (1, 9, 15):
        s = int(window_starts(16, 4)[tau])
        W = Z[1, s:s + 4].T  # d x tau_w
        K = k_loc_naive(W[:, :-1], W[:, 1:], 1e-3)
        assert _rel(adv[1, tau], K @ Z[1, tau]) < 1e-8  # advance: K_loc z_tau written at tau
        assert _rel(one[1, tau], K @ Z[1, tau - 1]) < 1e-8  # onestep: K_loc z_{tau-1} written at tau
    assert torch.equal(one[:, 0], Z[:, 0])  # the initial condition passes unchanged


def test_localized_dmd_onestep_reconstructs_what_the_window_explains():
    # d = 8 > m = 3 and well-conditioned windows: K_loc maps each column of X onto the next state,
    # so the one-step readout gives back the trajectory up to the Tikhonov damping
    g = torch.Generator().manual_seed(4)
    Z = 3 * torch.randn(5, 16, 8, generator=g, dtype=torch.float64)
    out = localized_dmd(Z, 4, 1e-3)
    assert _rel(out, Z) < 1e-3
    # a direction no window has seen (the component of z_tau outside span X) is not passed on:
    # with d < m the windows' dynamics cannot be exact and the readout differs from Z
    Z2 = torch.randn(5, 16, 2, generator=g, dtype=torch.float64)
    assert _rel(localized_dmd(Z2, 8, 1e-3), Z2) > 1e-2


def test_localized_dmd_rejects_an_unknown_step():
    with pytest.raises(ValueError, match="onestep"):
        localized_dmd(torch.randn(1, 4, 3), 4, 1e-3, step="back")


def test_localized_dmd_identity_is_the_no_dmd_ablation():
    Z = torch.randn(2, 8, 5)
    assert torch.equal(localized_dmd(Z, 4, 1e-3, step="identity"), Z)
    assert not torch.allclose(localized_dmd(Z, 4, 1e-3, step="advance"), Z, atol=1e-3)


def test_localized_dmd_gradients_flow_and_are_finite():
    Z = torch.randn(3, 4, 16, requires_grad=True)
    localized_dmd(Z, 4, 1e-3).pow(2).sum().backward()
    assert torch.isfinite(Z.grad).all() and Z.grad.abs().sum() > 0


@pytest.mark.parametrize("unrolled", [False, True])
@pytest.mark.parametrize("m", [1, 2, 3, 4, 5])
def test_spd_solve_matches_a_general_solve_with_its_gradient(m, unrolled):
    """The Cholesky solve, written out (m <= 4, ``unrolled``) or torch's, against torch.linalg.solve,
    also on a window whose Gram matrix is near singular (repeated states, lambda 1e-3), and its gradients."""
    g = torch.Generator().manual_seed(10 + m)
    X = torch.randn(6, 50, m, generator=g, dtype=torch.float64) * 5
    X[0] = X[0, :, :1].repeat(1, m)  # rank 1: eigenvalues of G down to lambda
    G = X.transpose(-1, -2) @ X + 1e-3 * torch.eye(m, dtype=torch.float64)
    R = torch.randn(6, m, 7, generator=g, dtype=torch.float64)
    ref = torch.linalg.solve(G, R)
    assert _rel(spd_solve(G, R, unrolled), ref) < 1e-9
    assert _rel(spd_solve(G[0], R[0], unrolled), ref[0]) < 1e-9  # the near-singular window alone
    Gs = G[1:3].clone().requires_grad_()
    Rs = R[1:3].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: spd_solve((a + a.transpose(-1, -2)) / 2, b, unrolled), (Gs, Rs))


def test_the_unrolled_solve_gives_the_dmd_of_the_batched_one():
    g = torch.Generator().manual_seed(20)
    base = torch.randn(8, 1, 32, generator=g)
    Z = base + 0.01 * torch.randn(8, 4, 32, generator=g)  # slowly moving latents: near-singular windows
    for step in ("onestep", "advance"):
        a, b = localized_dmd(Z, 4, 1e-3, step=step), localized_dmd(Z, 4, 1e-3, step=step, unrolled=True)
        assert _rel(b, a) < 1e-6, step


# ---- a local operator that predicts: forecast, the rank cut, the radius clamp (ours) ----

from koopmanflow.policy.dmd import _pinv_rows, _SymEig, apply_windows, radius_scale, rank_cut_rows  # noqa: E402


def _away(out, Z, first):
    """Relative distance of the readout from the identity (out[tau] = z_tau) and from either one-step
    shift (z_{tau+1}: what ``advance`` replays; z_{tau-1}: persistence), over steps first..T-2."""
    sl = slice(first, Z.shape[1] - 1)
    nxt, prev = Z[:, first + 1:], Z[:, first - 1:-2]
    return (_rel(out[:, sl], Z[:, sl]), _rel(out[:, sl], nxt), _rel(out[:, sl], prev))


@pytest.mark.parametrize("T", [4, 16])
def test_forecast_and_the_rank_cut_are_neither_the_identity_nor_a_shift(T):
    g = torch.Generator().manual_seed(30)
    Z = torch.randn(8, T, 128, generator=g, dtype=torch.float64)
    # today's readouts reproduce their window (the degeneracy the new ones remove)
    assert _rel(localized_dmd(Z, 4, 1e-3), Z) < 1e-4  # onestep: the identity
    assert _rel(localized_dmd(Z, 4, 1e-3, step="advance")[:, 1:-1], Z[:, 2:]) < 1e-4  # advance: a shift
    for kw, first in ((dict(step="forecast"), 2), (dict(step="onestep", rank=2), 1), (dict(step="onestep", rank=1), 1),
                      (dict(step="advance", rank=2), 1), (dict(step="forecast", rank=1), 2)):
        out = localized_dmd(Z, 4, 1e-3, **kw)
        assert out.shape == Z.shape and torch.isfinite(out).all()
        assert min(_away(out, Z, first)) >= 0.1, kw
    f = localized_dmd(Z, 4, 1e-3, step="forecast")
    assert torch.equal(f[:, :2], Z[:, :2])  # steps 0 and 1 have no pair behind them


def test_forecast_applies_the_trailing_window_to_its_own_last_state():
    g = torch.Generator().manual_seed(31)
    Z = torch.randn(2, 16, 12, generator=g, dtype=torch.float64)
    out = localized_dmd(Z, 4, 1e-3, step="forecast", max_radius=0)  # no clamp: Eq. 4's operator itself
    for tau in (2, 3, 4, 9, 15):
        W = Z[1, max(0, tau - 4):tau].T  # the states tau - tau_w .. tau - 1 as columns
        K = k_loc_naive(W[:, :-1], W[:, 1:], 1e-3)
        assert _rel(out[1, tau], K @ Z[1, tau - 1]) < 1e-8, tau
    # a trajectory the windows' dynamics explain is predicted: z_{tau+1} = A z_tau with A a rotation
    A = torch.linalg.qr(torch.randn(12, 12, generator=g, dtype=torch.float64))[0]
    z = [torch.randn(12, generator=g, dtype=torch.float64)]
    for _ in range(15):
        z.append(A @ z[-1])
    Zr = torch.stack(z)[None]
    pred = localized_dmd(Zr, 4, 1e-6, step="forecast")
    assert torch.isfinite(pred).all()
    # K_loc of the window sees 3 states in 12 dimensions: it predicts what lies in their span, so the
    # prediction is closer to the true next state than persisting the last one is
    assert _rel(pred[:, 4:], Zr[:, 4:]) < _rel(Zr[:, 3:-1], Zr[:, 4:])


def test_the_rank_cut_is_the_truncated_svd_and_uncut_at_full_rank():
    g = torch.Generator().manual_seed(32)
    X = torch.randn(4, 64, 3, generator=g, dtype=torch.float64)
    assert _rel(rank_cut_rows(X, 1e-3, 3), _pinv_rows(X, 1e-3)) < 1e-9
    U, s, Vh = torch.linalg.svd(X, full_matrices=False)
    for r in (1, 2):
        ref = Vh[..., :r, :].transpose(-1, -2) @ ((s[..., :r] / (s[..., :r] ** 2 + 1e-3)).unsqueeze(-1)
                                                   * U[..., :r].transpose(-1, -2))
        assert _rel(rank_cut_rows(X, 1e-3, r), ref) < 1e-9


def test_the_eigh_backward_is_exact_away_from_ties_and_finite_at_them():
    g = torch.Generator().manual_seed(33)
    M = torch.randn(3, 4, 4, generator=g, dtype=torch.float64)
    G = (M @ M.transpose(-1, -2)).requires_grad_()
    w = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)

    def f(G, eig):
        L, V = eig(G)
        Vr = V[..., 2:]  # the top-2 eigenspace's projector, as the rank cut uses it
        return (Vr @ Vr.transpose(-1, -2) @ w).sum() + L.pow(2).sum()

    ours = torch.autograd.grad(f(G, _SymEig.apply), G)[0]
    ref = torch.autograd.grad(f(G, torch.linalg.eigh), G)[0]
    assert _rel(ours, 0.5 * (ref + ref.transpose(-1, -2))) < 1e-6
    # repeated columns (rank 1: eigenvalues s^2, 0, 0) and an all-zero window: finite gradients
    for X in (torch.randn(32, 1, generator=g, dtype=torch.float64).repeat(1, 3), torch.zeros(32, 3, dtype=torch.float64)):
        X = X.clone().requires_grad_()
        Y = torch.randn(32, 3, generator=g, dtype=torch.float64)
        apply_windows(X, Y, torch.randn(32, generator=g, dtype=torch.float64), 1e-3, rank=2).sum().backward()
        assert torch.isfinite(X.grad).all()


@pytest.mark.parametrize("kw", [dict(step="forecast"), dict(step="onestep", rank=2), dict(step="forecast", rank=1)])
def test_the_new_readouts_have_finite_gradients_on_hard_windows(kw):
    g = torch.Generator().manual_seed(34)
    base = torch.randn(4, 1, 32, generator=g)
    for Z in (torch.randn(4, 16, 32, generator=g), base + 1e-4 * torch.randn(4, 16, 32, generator=g),
              torch.zeros(4, 16, 32), base.repeat(1, 16, 1)):
        Z = Z.clone().requires_grad_()
        out = localized_dmd(Z, 4, 1e-3, **kw)
        out.pow(2).sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(Z.grad).all(), kw
    Zf = torch.randn(2, 16, 32, generator=g, requires_grad=True)
    localized_dmd(Zf, 4, 1e-3, unrolled=True, **kw).sum().backward()  # the training path, float32 in
    assert Zf.grad.abs().sum() > 0


def test_the_spectral_radius_is_clamped():
    g = torch.Generator().manual_seed(35)
    X = torch.randn(6, 32, 3, generator=g, dtype=torch.float64)
    for Y, r in ((3 * X, 0), (torch.randn(6, 32, 3, generator=g, dtype=torch.float64) * 4, 0), (5 * X, 2)):
        A = rank_cut_rows(X, 1e-3, r) if r else _pinv_rows(X, 1e-3)
        K = Y @ A
        assert torch.linalg.eigvals(K).abs().amax() > 1.5  # a growing operator before the clamp
        Kc = K * radius_scale(A, Y, 1.0).unsqueeze(-1)
        assert float(torch.linalg.eigvals(Kc).abs().amax()) <= 1 + 1e-9
        z = torch.randn(6, 32, generator=g, dtype=torch.float64)
        assert _rel(apply_windows(X, Y, z, 1e-3, rank=r), (Kc @ z.unsqueeze(-1)).squeeze(-1)) < 1e-9
    # Y = 3X: K_loc ~ 3 P_X; clamped, it passes a state in span X through (nearly) unchanged
    out = apply_windows(X, 3 * X, X[..., 0], 1e-3)
    assert _rel(out, X[..., 0]) < 1e-3
    # a contracting operator is left alone
    assert torch.equal(radius_scale(_pinv_rows(X, 1e-3), 0.5 * X, 1.0), torch.ones(6, 1, dtype=torch.float64))


def test_a_non_finite_window_falls_back_to_the_identity():
    g = torch.Generator().manual_seed(36)
    Z = torch.randn(3, 8, 16, generator=g, dtype=torch.float64)
    Z[1, 2, 0] = float("inf")
    out = localized_dmd(Z, 4, 1e-3, step="forecast")
    assert torch.isfinite(out[0]).all() and torch.isfinite(out[2]).all()  # other samples untouched
    ok = localized_dmd(Z[[0, 2]], 4, 1e-3, step="forecast")
    assert torch.equal(out[[0, 2]], ok)
    for tau in range(3, 7):  # every window holding step 2 falls back to z_{tau-1}
        assert torch.equal(out[1, tau], Z[1, tau - 1]), tau


def test_the_rank_must_cut_something():
    from koopmanflow.policy.config import ConfigError, ModelConfig

    ModelConfig(dmd_rank=2).validate()  # tau_w = 4: m = 3 pairs, r = 1 or 2
    with pytest.raises(ConfigError, match=r"dmd_rank must be 0 \(no cut\) or 1..2"):
        ModelConfig(dmd_rank=3).validate()
    with pytest.raises(ValueError, match="rank must be >= 0"):
        localized_dmd(torch.randn(1, 4, 3), 4, 1e-3, rank=-1)
