"""DiT backbone (AdaLN-Zero), the whole network and sampling (Alg. E.2)."""

import pytest
import torch

from koopmanflow.policy.config import get_preset
from koopmanflow.policy.dit import DiTBlock, rope
from koopmanflow.policy.model import KoopmanFlowNet
from koopmanflow.policy.sampling import sample

SPEC = {"agent_pos": {"shape": [6], "dtype": "float32"}, "point_cloud": {"shape": [32, 3], "dtype": "float32"}}


def _obs(B, n_obs, g=None):
    return {"agent_pos": torch.randn(B, n_obs, 6, generator=g), "point_cloud": torch.randn(B, n_obs, 32, 3, generator=g)}


def test_fresh_dit_block_is_identity():
    blk = DiTBlock(32, 4, 4.0)
    x = torch.randn(2, 4, 32)
    assert torch.equal(blk(x, torch.randn(2, 32), torch.randn(2, 7, 32)), x)


def test_rope_preserves_norm_and_relative_position():
    q = torch.randn(1, 1, 6, 8)
    r = rope(q)
    assert torch.allclose(r.norm(dim=-1), q.norm(dim=-1), atol=1e-5)
    # <rope(q)_i, rope(k)_j> depends only on i - j for constant q, k
    v = torch.randn(8)
    a = rope(v.expand(1, 1, 6, 8))
    assert torch.allclose(a[0, 0, 1] @ a[0, 0, 3], a[0, 0, 2] @ a[0, 0, 4], atol=1e-5)


@pytest.mark.parametrize("name", ["tiny", "tiny:fm", "tiny:cfm", "tiny:mlp_readout"])
def test_methods_build_and_give_velocity(name):
    p = get_preset(name)
    m = KoopmanFlowNet(p.model, SPEC, 3)
    obs = _obs(2, p.model.n_obs_steps)
    out = m(obs, torch.randn(2, 4, 3), torch.rand(2), torch.rand(2))
    assert out.v.shape == (2, 4, 3)
    assert (out.v_inv is not None) == (name == "tiny")


def test_hkffn_in_all_blocks():
    p = get_preset("tiny")
    p.model.hkffn_blocks = "all"
    m = KoopmanFlowNet(p.model, SPEC, 3)
    assert sum(1 for mod in m.modules() if type(mod).__name__ == "HybridKoopmanFFN") == p.model.n_layers + 1
    out = m(_obs(2, 2), torch.randn(2, 4, 3), torch.rand(2), torch.rand(2))
    assert torch.isfinite(out.v).all()


def test_nfe1_sampling_is_exactly_one_euler_step():
    torch.manual_seed(0)
    p = get_preset("tiny")
    m = KoopmanFlowNet(p.model, SPEC, 3).eval()
    for prm in m.parameters():  # leave the zero init so v != 0
        prm.data.add_(0.05 * torch.randn_like(prm))
    obs, x0 = _obs(3, 2), torch.randn(3, 4, 3)
    out = sample(m, obs, x0, nfe=1)
    with torch.no_grad():
        v = m(obs, x0, torch.zeros(3), torch.ones(3))
    assert torch.equal(out["actions"], x0 + 1.0 * v.v)
    assert torch.allclose(out["energy_inv"], v.v_inv.pow(2).sum(-1))
    assert torch.allclose(out["energy_var"], v.v_var.pow(2).sum(-1))
    # NFE = 2: two Euler steps of dt = 1/2 at t = 0 and t = 1/2
    out2 = sample(m, obs, x0, nfe=2)
    with torch.no_grad():
        x_half = x0 + 0.5 * m(obs, x0, torch.zeros(3), torch.full((3,), 0.5)).v
        x_one = x_half + 0.5 * m(obs, x_half, torch.full((3,), 0.5), torch.full((3,), 0.5)).v
    assert torch.allclose(out2["actions"], x_one, atol=1e-6)


def test_image_and_lang_inputs():
    p = get_preset("tiny")
    spec = {"image": {"shape": [84, 84, 3], "dtype": "uint8"}, "lang": {"shape": [12], "dtype": "float32"},
            "agent_pos": {"shape": [4], "dtype": "float32"}}
    m = KoopmanFlowNet(p.model, spec, 2)
    obs = {"image": torch.rand(2, 2, 84, 84, 3), "lang": torch.randn(2, 2, 12), "agent_pos": torch.randn(2, 2, 4)}
    assert m(obs, torch.randn(2, 4, 2), torch.rand(2), torch.rand(2)).v.shape == (2, 4, 2)


def test_unknown_obs_key_is_a_clear_error():
    with pytest.raises(ValueError, match="not supported"):
        KoopmanFlowNet(get_preset("tiny").model, {"depth": {"shape": [4], "dtype": "float32"}}, 2)


def test_training_after_inference_mode_sampling():
    """Caches filled under torch.inference_mode (rope tables, the filter's projector) must serve training too."""
    p = get_preset("tiny")
    m = KoopmanFlowNet(p.model, SPEC, 3)
    obs = _obs(2, 2)
    with torch.inference_mode():
        sample(m.eval(), obs, torch.randn(2, 4, 3), nfe=1)
    m.train()
    out = m(obs, torch.randn(2, 4, 3), torch.rand(2), torch.rand(2))
    out.v.sum().backward()
