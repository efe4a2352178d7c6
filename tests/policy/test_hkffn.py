"""The Fourier filter (Sec. 3.1) and the HKFFN's two branches (Sec. 3.2, Eq. 3)."""

import itertools

import pytest
import torch

from koopmanflow.policy.hkffn import (FourierFilter, HybridKoopmanFFN, describe_mask, energy_mask, mask_line,
                                      parseval_weights)


def test_split_is_exact():
    f = FourierFilter(16, alpha=0.85).train()
    h = torch.randn(8, 16, 32)
    x_inv, x_var = f(h)
    # X_var = h_in - X_inv, so the sum is h_in up to one float32 rounding
    assert torch.allclose(x_inv + x_var, h, rtol=0, atol=1e-6)
    xd_inv, xd_var = f(h.double())
    assert torch.allclose(xd_inv + xd_var, h.double(), rtol=0, atol=1e-14)
    assert not torch.allclose(x_var, torch.zeros_like(x_var))  # a real split at T=16


def _brute_force_minimal(amp, alpha, T):
    e = parseval_weights(T) * amp ** 2
    n = len(amp)
    for size in range(1, n + 1):
        for sub in itertools.combinations(range(n), size):
            if float(e[list(sub)].sum()) >= alpha * float(e.sum()) * (1 - 1e-9):
                return size
    return n


def test_mask_is_minimal_top_amplitude_set_reaching_alpha():
    g = torch.Generator().manual_seed(0)
    for T in (4, 7, 16):
        for alpha in (0.5, 0.8, 0.85, 0.95):
            amp = torch.rand(T // 2 + 1, generator=g) ** 3
            m = energy_mask(amp, alpha, T)
            e = parseval_weights(T) * amp ** 2
            kept = float(e[m].sum()) / float(e.sum())
            assert kept >= alpha - 1e-9
            assert int(m.sum()) == _brute_force_minimal(amp, alpha, T)
            # kept bins are the top-amplitude ones
            assert float(amp[m].min()) >= float(amp[~m].max()) if (~m).any() else True


def test_mask_hand_example():
    # T=8: bins 0..4, weights 1,2,2,2,1. amplitudes -> energies 4*1, 1*2, 0.25*2, 0, 0 ; total 6.5
    amp = torch.tensor([2.0, 1.0, 0.5, 0.0, 0.0])
    assert energy_mask(amp, 0.6, 8).tolist() == [True, False, False, False, False]  # 4/6.5 = 0.615
    assert energy_mask(amp, 0.9, 8).tolist() == [True, True, False, False, False]   # 6/6.5 = 0.923
    assert energy_mask(amp, 0.95, 8).tolist() == [True, True, True, False, False]


def test_spectrum_is_averaged_in_training_and_frozen_in_eval():
    f = FourierFilter(16, alpha=0.85)
    low = torch.sin(torch.linspace(0, 2 * torch.pi, 16))[None, :, None].repeat(4, 1, 8)
    f.train()
    f(low)
    assert int(f.count) == 1
    m_train = f.mask.clone()
    assert m_train.sum() < len(m_train)  # a pure low tone keeps few bins
    f.eval()
    before = f.amplitude.clone()
    f(torch.randn(4, 16, 8))
    assert torch.equal(f.amplitude, before) and torch.equal(f.mask, m_train)
    f.train()
    f.freeze()
    f(torch.randn(4, 16, 8))
    assert torch.equal(f.amplitude, before)


def test_hkffn_returns_two_fields_summing_to_v():
    torch.manual_seed(0)
    hk = HybridKoopmanFFN(32, 5, 16, 0.85, 0.99, 16, 24, 4, 1e-3, "gram", zero_init=False)
    v_inv, v_var, aux = hk(torch.randn(3, 16, 32), want_recon=True)
    assert v_inv.shape == v_var.shape == (3, 16, 5)
    assert torch.isfinite(aux["recon"])
    # K_inv starts orthogonal
    K = hk.inv.K_inv.detach()
    assert torch.allclose(K @ K.T, torch.eye(16), atol=1e-5)


def test_projector_follows_any_change_of_the_mask():
    f = FourierFilter(8, alpha=0.5).eval()
    h = torch.randn(2, 8, 3, dtype=torch.float64)
    for mask in ([True, False, False, False, False], [True, True, False, True, False]):
        f.mask.copy_(torch.tensor(mask))  # as an EMA copy or a load would
        spec = torch.fft.rfft(h, dim=1) * torch.tensor(mask, dtype=torch.float64).view(1, -1, 1)
        ref = torch.fft.irfft(spec, n=8, dim=1)
        assert torch.allclose(f(h)[0], ref, atol=1e-12)


def _perturbed_hkffn(seed: int = 0, dynamic_dim: int = 24, dmd_step: str = "onestep", dmd_rank: int = 0) -> HybridKoopmanFFN:
    torch.manual_seed(seed)
    hk = HybridKoopmanFFN(32, 5, 16, 0.85, 0.99, 16, dynamic_dim, 4, 1e-3, "gram", zero_init=False,
                          dmd_step=dmd_step, dmd_rank=dmd_rank)
    with torch.no_grad():
        for p in hk.parameters():  # the zero-initialised MLP layers must count too
            p.add_(0.1 * torch.randn_like(p))
    return hk.eval()


@pytest.mark.parametrize("dynamic_dim,dmd_step,dmd_rank", [
    (24, "onestep", 0), (16, "onestep", 0), (16, "advance", 0), (24, "identity", 0),
    (16, "forecast", 0), (24, "forecast", 0), (16, "onestep", 2), (16, "forecast", 1)])  # 16 == koopman_dim: stacked
def test_folded_inference_path_equals_the_module_path(dynamic_dim, dmd_step, dmd_rank):
    hk = _perturbed_hkffn(dynamic_dim=dynamic_dim, dmd_step=dmd_step, dmd_rank=dmd_rank)
    h = torch.randn(3, 16, 32)
    ref_inv, ref_var, _ = hk(h)  # not folded: the module path
    hk.fold_for_inference()
    assert (hk.folded.stacked is not None) == (dynamic_dim == 16)
    for ctx in (torch.enable_grad, torch.no_grad, torch.inference_mode):
        with ctx():
            v_inv, v_var, _ = hk(h)  # folded weights, whatever the grad mode
        assert torch.allclose(v_inv, ref_inv, rtol=1e-4, atol=1e-5)
        assert torch.allclose(v_var, ref_var, rtol=1e-4, atol=1e-5)


def test_the_fold_is_a_snapshot_dropped_by_train_and_load_state_dict():
    hk = _perturbed_hkffn().fold_for_inference()
    h = torch.randn(2, 16, 32)
    with torch.no_grad():
        before = hk(h)[0].clone()
        hk.inv.K_inv.mul_(0.5)
        assert torch.equal(hk(h)[0], before)  # folded once: later in-place changes are not seen
        hk.unfold()
        after = hk(h)[0].clone()
        assert not torch.allclose(before, after)
    hk.fold_for_inference().train()
    assert hk.folded is None
    other = _perturbed_hkffn(1)
    hk.eval().fold_for_inference()
    with torch.no_grad():
        hk.load_state_dict(other.state_dict())
        assert hk.folded is None and torch.allclose(hk(h)[0], other(h)[0], rtol=1e-4, atol=1e-5)


def test_a_model_built_under_inference_mode_folds_and_serves():
    ref = _perturbed_hkffn(dynamic_dim=16)
    h = torch.randn(2, 16, 32)
    with torch.inference_mode():
        hk = _perturbed_hkffn(dynamic_dim=16)
        want = hk(h)[0].clone()
        hk.fold_for_inference()
        a = hk(h)[0].clone()
    assert torch.allclose(a, want, rtol=1e-4, atol=1e-5) and torch.allclose(a, ref(h)[0].detach(), rtol=1e-4, atol=1e-5)


def test_the_runtime_serves_the_folded_model(tmp_path):
    from koopmanflow.policy.runtime import PolicyRuntime, make_random_checkpoint
    ckpt = make_random_checkpoint(tmp_path / "ck", {"agent_pos": {"shape": [5], "dtype": "float32"}}, 3)
    rt = PolicyRuntime.load(ckpt)
    hks = [m for m in rt.model.modules() if isinstance(m, HybridKoopmanFFN)]
    assert hks and all(m.folded is not None for m in hks) and not rt.model.training


def test_min_variant_bins_always_give_the_top_bins_to_the_variant_branch():
    # T = 4: bins DC, k = 1, Nyquist (weights 1, 2, 1); most energy low, as on the dexart demos
    amp = torch.tensor([3.0, 1.0, 0.5])
    assert energy_mask(amp, 0.99, 4).tolist() == [True, True, True]  # alpha keeps all: X_var = 0
    assert energy_mask(amp, 0.99, 4, min_variant=1).tolist() == [True, True, False]
    assert energy_mask(amp, 0.99, 4, min_variant=2).tolist() == [True, False, False]
    assert energy_mask(amp, 0.5, 4, min_variant=1).tolist() == [True, False, False]  # alpha had dropped more
    # energy at Nyquist: alpha keeps bin 2 alone, the cut takes it, the strongest bin below is kept
    top = torch.tensor([0.1, 0.2, 5.0])
    assert energy_mask(top, 0.8, 4).tolist() == [False, False, True]
    assert energy_mask(top, 0.8, 4, min_variant=1).tolist() == [False, True, False]
    with pytest.raises(ValueError, match="min_variant"):
        energy_mask(amp, 0.8, 4, min_variant=3)
    f = FourierFilter(4, alpha=1.0, min_variant=1).train()
    f(torch.randn(8, 4, 16))
    assert f.mask.tolist() == [True, True, False]  # the running mask too


def test_the_model_config_takes_min_variant_bins_and_its_filters_follow():
    from koopmanflow.policy.config import ConfigError, ModelConfig
    from koopmanflow.policy.model import KoopmanFlowNet

    with pytest.raises(ConfigError, match=r"min_variant_bins must be in \[0, 2\]"):
        ModelConfig(min_variant_bins=3).validate()
    cfg = ModelConfig(d_model=32, n_layers=1, n_heads=2, state_hidden=16, koopman_dim=16, dynamic_dim=16,
                      alpha=1.0, min_variant_bins=2, hkffn_blocks="all")
    m = KoopmanFlowNet(cfg, {"agent_pos": {"shape": [3]}}, 2)
    masks = m.frequency_masks()
    assert set(masks) == {"readout", "blocks.0.ffn"}
    assert all(d["bins_variant"] == [1, 2] and not d["variant_empty"] for d in masks.values())


def test_describe_mask_flags_an_empty_or_nyquist_only_variant_branch():
    d = describe_mask(torch.tensor([True, True, True]))
    assert d["variant_empty"] and d["bins_variant"] == [] and "EMPTY" in mask_line(d)
    d = describe_mask([True, True, False])
    assert d["variant_nyquist_only"] and not d["variant_empty"] and d["bins_kept"] == [0, 1]
    assert mask_line(d) == "kept [0, 1], variant [2] (the Nyquist bin alone)"
    d = describe_mask([True, False, False])
    assert not d["variant_nyquist_only"] and d["bins_variant"] == [1, 2]
