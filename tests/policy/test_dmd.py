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
