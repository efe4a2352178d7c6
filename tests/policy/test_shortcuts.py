"""Shortcuts (policy/shortcuts.py): each rearrangement on against off gives the same outputs and gradients,
changes which computation runs (so the comparison is not of a path with itself), and leaves the
parameters and state_dict keys as they are; the plain modules pick no path by themselves."""

import copy
import dataclasses
import inspect
from pathlib import Path

import numpy as np
import pytest
import torch

from koopmanflow.policy import dit, encoders, fast
from koopmanflow.policy.config import get_preset
from koopmanflow.policy.model import KoopmanFlowNet
from koopmanflow.policy.runtime import PolicyRuntime
from koopmanflow.policy.shortcuts import Shortcuts

SPEC = {"agent_pos": {"shape": [7]}, "point_cloud": {"shape": [64, 3]}}  # tiny: N = 64 > C + K = 40, L = 18 > T = 4
FIELDS = [f.name for f in dataclasses.fields(Shortcuts)]
NEEDS = {"folded_point_tokens": {"value_last_cross": True}}
CKPT = Path(__file__).resolve().parents[2] / "checkpoints" / "dexart-bucket-small"


def _model():
    torch.manual_seed(3)
    model = KoopmanFlowNet(get_preset("tiny").model, SPEC, 5)
    with torch.no_grad():  # non-zero gates and readouts, so every path carries signal and gradient
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn_like(prm))
    model.freeze_frequency_masks()  # the cached projector only acts on a frozen mask
    return model


def _inputs(B=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {"agent_pos": torch.randn(B, 2, 7, generator=g), "point_cloud": torch.rand(B, 2, 64, 3, generator=g) * 2 - 1}
    return obs, torch.randn(B, 4, 5, generator=g), torch.rand(B, generator=g), torch.rand(B, generator=g)


def _run(model, sc, grad: bool):
    """v (and the parameters' gradients of a fixed function of it) with the model set up by sc."""
    m = copy.deepcopy(model).set_shortcuts(sc).train(grad)
    obs, x, t, dt = _inputs()
    with torch.set_grad_enabled(grad):
        c, tok = m.encode_obs(obs)
        out = m.velocity(x, t, dt, c, tok)
    if not grad:
        return out.v, {}, m
    (out.v * torch.linspace(-1, 1, out.v.numel()).view_as(out.v)).sum().backward()
    return out.v.detach(), {n: p.grad for n, p in m.named_parameters() if p.grad is not None}, m


def _state(m):
    """What a shortcut may switch: the class of every module and the HKFFN's flags."""
    return [(n, type(mod).__name__, getattr(mod, "unrolled_solve", None), getattr(mod, "cache_projector", None),
             getattr(mod, "chunk_points", None)) for n, mod in m.named_modules()]


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "autograd"])
@pytest.mark.parametrize("field", FIELDS)
def test_each_shortcut_on_and_off_give_the_same_outputs(field, grad, monkeypatch):
    monkeypatch.setattr(fast, "CHUNK_POINTS", 2 * 64 * 3)  # chunks of 3 samples: the batch of 10 in 4 chunks
    model = _model()
    base = dataclasses.replace(Shortcuts.plain(), **NEEDS.get(field, {}))
    on = dataclasses.replace(base, **{field: True})
    v0, g0, m0 = _run(model, base, grad)
    v1, g1, m1 = _run(model, on, grad)
    assert _state(m0) != _state(m1), f"{field} changed nothing"
    torch.testing.assert_close(v1, v0, rtol=1e-4, atol=1e-5)
    assert g1.keys() == g0.keys() and (not grad or len(g0) == sum(1 for _ in model.parameters()))
    for n in g0:
        scale = g0[n].abs().max().clamp_min(1e-8)
        assert (g1[n] - g0[n]).abs().max() / scale < 1e-3, (field, n)
    assert m1.state_dict().keys() == m0.state_dict().keys() == model.state_dict().keys()


@pytest.mark.parametrize("preset", ["plain", "serving", "training", "teacher"])
def test_every_preset_keeps_the_parameters_and_the_state_dict(preset):
    model = _model()
    params = list(model.parameters())
    keys = list(model.state_dict())
    model.set_shortcuts(getattr(Shortcuts, preset)())
    assert list(model.parameters()) == params and list(model.state_dict()) == keys  # the same tensors, in order
    built = KoopmanFlowNet(get_preset("tiny").model, SPEC, 5, shortcuts=getattr(Shortcuts, preset)())
    built.load_state_dict(model.state_dict())  # strict: every key matches
    obs, x, t, dt = _inputs(4)
    with torch.no_grad():
        torch.testing.assert_close(built.eval()(obs, x, t, dt).v, model.eval()(obs, x, t, dt).v, rtol=0, atol=0)


def test_the_presets():
    assert Shortcuts.training(False) == Shortcuts.teacher(False) == Shortcuts.plain()
    assert not any(dataclasses.astuple(Shortcuts.plain()))
    assert Shortcuts.serving() == Shortcuts() == Shortcuts(chunked_point_pass=True)
    assert all(dataclasses.astuple(Shortcuts.training()))
    assert Shortcuts.teacher() == dataclasses.replace(Shortcuts.training(), selected_point_backward=False)
    with pytest.raises(ValueError, match="value_last_cross"):
        Shortcuts(folded_point_tokens=True)


def test_the_choice_follows_the_spec():
    """Where a rearrangement does not pay (few points, few tokens) the plain module runs, as before."""
    cfg = get_preset("tiny").model
    few = KoopmanFlowNet(cfg, {"agent_pos": {"shape": [7]}, "point_cloud": {"shape": [32, 3]}}, 5,
                         shortcuts=Shortcuts.training())
    assert type(few.obs_encoder.pc) is encoders.PointCloudEncoder  # N = 32 <= C + K = 40: nothing to leave out
    state_only = KoopmanFlowNet(cfg, {"agent_pos": {"shape": [7]}}, 5, shortcuts=Shortcuts.training())
    assert state_only.obs_encoder.num_tokens == 2 and type(state_only.obs_encoder) is encoders.ObsEncoder
    assert type(state_only.blocks[0].cross_attn) is dit.Attention  # L = 2 <= T = 4
    assert type(state_only.blocks[0].self_attn) is fast.ExplicitSelfAttention
    img = KoopmanFlowNet(cfg, {"image": {"shape": [20, 18, 3]}}, 5)
    obs = {"image": torch.rand(1, 2, 20, 18, 3)}
    assert img.encode_obs(obs)[1].shape[1] == img.obs_encoder.num_tokens


def test_the_plain_modules_pick_no_path():
    """The numeric tests above are the check; this one keeps the switches out of the forward passes."""
    fns = [dit.Attention.forward, dit.Attention.attend, encoders.PointCloudEncoder.forward,
           encoders.PointCloudEncoder.features, encoders.ObsEncoder.forward, encoders.ObsEncoder._parts,
           encoders.ObsEncoder._point_cloud, fast.ExplicitSelfAttention.attend, fast.ValueLastCrossAttention.forward,
           fast.ValueLastCrossAttention._value_last, fast.FoldedCrossAttention.forward,
           fast.ChunkedPointCloudEncoder.features, fast.SelectedPointCloudEncoder.features,
           fast.FoldedObsEncoder.forward, fast.FoldedObsEncoder._point_cloud, fast.chunked]
    for fn in fns:
        src = inspect.getsource(fn)
        for word in ("hasattr", "is_grad_enabled", "self.training", "isinstance", "getattr"):
            assert word not in src, f"{fn.__qualname__} uses {word}"


def test_the_bundled_checkpoint_gives_the_same_chunks_on_every_preset():
    """The served weights through the training and teacher rearrangements: the same actions to rounding."""
    rng = np.random.default_rng(0)
    obs = {"agent_pos": rng.uniform(-0.5, 0.5, (3, 2, 30)).astype(np.float32),
           "point_cloud": rng.uniform(-0.3, 0.3, (3, 2, 512, 3)).astype(np.float32)}
    rt = PolicyRuntime.load(CKPT)
    assert rt.model.shortcuts == Shortcuts.serving()
    ref = rt.predict(obs, seeds=[0, 1, 2])["actions"]
    tens = {k: rt.normalizer.normalize(k, torch.from_numpy(v)) for k, v in obs.items()}
    noise = rt._noise(3, [0, 1, 2])
    for preset in ("plain", "teacher", "training"):
        m = copy.deepcopy(rt.model).set_shortcuts(getattr(Shortcuts, preset)()).eval()
        with torch.no_grad():
            c, tok = m.encode_obs(tens)
            x = noise + m.velocity(noise, torch.zeros(3), torch.ones(3), c, tok).v
        got = rt.normalizer.unnormalize("action", x).numpy()
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max(), err_msg=preset)
