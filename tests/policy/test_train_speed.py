"""The training shortcuts change no value and no gradient: the point-cloud encoder's selected-point
backward, the value-last cross-attention, the point tokens folded into it and the batched teacher,
each against the plain computation."""

import copy

import torch

from koopmanflow.policy import fast
from koopmanflow.policy.config import get_preset
from koopmanflow.policy.dit import Attention
from koopmanflow.policy.ema import EMA
from koopmanflow.policy.encoders import PointCloudEncoder
from koopmanflow.policy.fast import FactoredTokens
from koopmanflow.policy.losses import fused_loss
from koopmanflow.policy.model import KoopmanFlowNet
from koopmanflow.policy.shortcuts import Shortcuts

SPEC = {"agent_pos": {"shape": [7]}, "point_cloud": {"shape": [64, 3]}}


def _grads(module):
    return [p.grad.clone() for p in module.parameters() if p.grad is not None]


def _close(a, b, rtol=1e-4):
    assert len(a) == len(b) and len(a) > 0
    for x, y in zip(a, b):
        scale = y.abs().max().clamp_min(1e-8)
        assert ((x - y).abs().max() / scale) < rtol


def test_selected_point_backward_matches_the_full_backward():
    torch.manual_seed(0)
    enc = PointCloudEncoder((16, 24), 32, 8)
    pc = torch.rand(5, 2, 64, 3) * 2 - 1
    w1, w2 = torch.randn(5, 2, 32), torch.randn(5, 16, 32)
    out = {}
    for on in (False, True):
        enc.zero_grad()
        fast.use(enc, fast.SelectedPointCloudEncoder if on else PointCloudEncoder)
        g, t = enc(pc)
        ((g * w1).sum() + (t * w2).sum()).backward()
        out[on] = (g.detach(), t.detach(), _grads(enc))
    torch.testing.assert_close(out[True][0], out[False][0])
    torch.testing.assert_close(out[True][1], out[False][1])
    _close(out[True][2], out[False][2])
    assert enc.mlp[0].weight.grad.abs().sum() > 0  # the gradient reaches the first layer


def test_the_chunked_autograd_free_pass_is_one_pass():
    torch.manual_seed(2)
    enc = PointCloudEncoder((16, 24), 32, 8)
    pc = torch.rand(7, 2, 64, 3) * 2 - 1
    with torch.no_grad():
        ref = enc(pc)
        fast.use(enc, fast.ChunkedPointCloudEncoder).chunk_points = 2 * 64 * 3  # chunks of 3, 3 and 1 samples
        got = enc(pc)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
    f = enc.mlp(pc)
    assert torch.equal(fast.chunked(enc.mlp, pc, lambda x: (x.argmax(dim=2),), 2 * 64 * 3)[0], f.argmax(dim=2))


def test_value_last_cross_attention_matches_sdpa():
    torch.manual_seed(1)
    att = Attention(32, 4, cross=True)
    x, ctx = torch.randn(3, 4, 32, requires_grad=True), torch.randn(3, 20, 32, requires_grad=True)
    w = torch.randn(3, 4, 32)
    out = {}
    for value_last in (False, True):  # scaled_dot_product_attention against the rearranged form
        fast.use(att, fast.ValueLastCrossAttention if value_last else Attention)
        att.zero_grad()
        x.grad = ctx.grad = None
        y = att(x, ctx)
        (y * w).sum().backward()
        out[value_last] = (y.detach(), x.grad.clone(), ctx.grad.clone(), _grads(att))
    for a, b in zip(out[True][:3], out[False][:3]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    _close(out[True][3], out[False][3])


def test_explicit_self_attention_matches_sdpa(monkeypatch):
    torch.manual_seed(4)
    att = Attention(32, 4, cross=False)
    x, w = torch.randn(5, 4, 32, requires_grad=True), torch.randn(5, 4, 32)
    out = {}
    for explicit in (False, True):  # the fused kernel against softmax(q k^T / sqrt(hd)) v written out
        fast.use(att, fast.ExplicitSelfAttention if explicit else Attention).train()
        att.zero_grad()
        x.grad = None
        y = att(x)
        (y * w).sum().backward()
        out[explicit] = (y.detach(), x.grad.clone(), _grads(att))
    torch.testing.assert_close(out[True][0], out[False][0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out[True][1], out[False][1], rtol=1e-5, atol=1e-6)
    _close(out[True][2], out[False][2])
    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention
    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", lambda *a, **k: calls.append(1) or sdpa(*a, **k))
    with torch.no_grad():
        att(x)  # written out
        assert calls == []
        fast.use(att, Attention)(x)  # the plain module: the fused kernel
        assert calls == [1]


def test_the_fused_ema_update_is_the_scaled_sum():
    torch.manual_seed(5)
    net = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.LayerNorm(8), torch.nn.Linear(8, 3))
    plain, fused = EMA(net), EMA(net, fused=True)
    for _ in range(4):
        with torch.no_grad():
            for prm in net.parameters():
                prm.add_(torch.randn_like(prm))
        assert plain.update(net) == fused.update(net)
    for a, b in zip(plain.model.parameters(), fused.model.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
    assert any((a - b).abs().max() > 0 for a, b in zip(plain.model.parameters(), net.parameters()))


def test_the_frozen_projector_is_built_once_and_dropped_with_the_mask():
    from koopmanflow.policy.hkffn import FourierFilter

    torch.manual_seed(6)
    f = FourierFilter(8, alpha=0.7).train()
    h = torch.randn(3, 8, 5)
    f(h)  # not frozen: the spectrum moves the mask, no cache
    assert f._P is None
    f.cache_projector = True
    f.freeze()
    a = f(h)
    P = f._P
    assert P is not None
    f(h)
    assert f._P is P  # built once
    f.cache_projector = False
    torch.testing.assert_close(a, f(h))  # the same split as the projector built per call
    state = f.state_dict()
    state["mask"] = torch.zeros_like(state["mask"])
    state["mask"][0] = True
    f.cache_projector = True
    f.load_state_dict(state)
    assert f._P is None  # a load drops the cache
    torch.testing.assert_close(f(h)[0], h.mean(dim=1, keepdim=True).expand_as(h))  # DC only: the mean over tau


def test_point_tokens_folded_into_the_cross_attention_match_the_projected_tokens():
    torch.manual_seed(4)
    att = fast.FoldedCrossAttention(32, 4, cross=True)
    plain = fast.use(copy.deepcopy(att), Attention)  # the same weights, projected tokens
    proj = torch.nn.Linear(12, 32)
    x = torch.randn(3, 4, 32, requires_grad=True)
    dense, feat = torch.randn(3, 2, 32, requires_grad=True), torch.randn(3, 16, 12, requires_grad=True)
    w = torch.randn(3, 4, 32)
    out = {}
    for folded in (False, True):
        for t in (x, dense, feat):
            t.grad = None
        m = att if folded else plain
        m.zero_grad()
        proj.zero_grad()
        y = m(x, FactoredTokens(dense, feat, proj.weight, proj.bias) if folded else torch.cat([dense, proj(feat)], dim=1))
        (y * w).sum().backward()
        out[folded] = (y.detach(), x.grad.clone(), dense.grad.clone(), feat.grad.clone(), _grads(m) + _grads(proj))
    for a, b in zip(out[True][:4], out[False][:4]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    _close(out[True][4], out[False][4])
    assert proj.weight.grad.abs().sum() > 0  # the folded projection still learns
    # without dense tokens; against the plain attention over the materialised tokens, in either mode
    ctx = FactoredTokens(None, feat, proj.weight, proj.bias)
    torch.testing.assert_close(att(x, ctx), plain(x, proj(feat)), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(att.eval()(x, ctx), plain.train()(x, ctx.materialize()), rtol=1e-5, atol=1e-5)


def test_inference_keeps_the_plain_path_and_the_encoder_its_tokens():
    p = get_preset("tiny")
    model = KoopmanFlowNet(p.model, SPEC, 5).eval()  # the default: the serving path
    assert model.shortcuts == Shortcuts.serving()
    kinds = {type(m) for m in model.modules()}
    assert fast.ChunkedPointCloudEncoder in kinds  # the one rearrangement serving ran before
    assert not kinds & {fast.ExplicitSelfAttention, fast.ValueLastCrossAttention, fast.FoldedCrossAttention,
                        fast.FoldedObsEncoder, fast.SelectedPointCloudEncoder}
    assert not any(getattr(m, "unrolled_solve", False) or getattr(m, "cache_projector", False) for m in model.modules())
    obs = {"agent_pos": torch.randn(2, 2, 7), "point_cloud": torch.rand(2, 2, 64, 3)}
    assert isinstance(model.encode_obs(obs)[1], torch.Tensor)
    model.set_shortcuts(Shortcuts.teacher())
    assert isinstance(model.encode_obs(obs)[1], FactoredTokens)


def _tiny_case(frozen: bool = True):
    """A trained-looking tiny model (non-zero readouts and gates, so every path carries gradient), its
    EMA teacher, a batch; with ``frozen`` the masks are frozen as after their warm-up."""
    p = get_preset("tiny")
    torch.manual_seed(2)
    model = KoopmanFlowNet(p.model, SPEC, 5).train()
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn_like(prm))
    if frozen:
        model.freeze_frequency_masks()
    obs = {"agent_pos": torch.randn(16, 2, 7), "point_cloud": torch.rand(16, 2, 64, 3) * 2 - 1}
    return p, model, EMA(model).model, obs, torch.randn(16, 4, 5).clamp(-1, 1)


def test_fused_loss_with_and_without_shortcuts_agree():
    p, model, teacher, obs, x1 = _tiny_case(frozen=False)
    res = {}
    for on in (False, True):
        m = copy.deepcopy(model).set_shortcuts(Shortcuts.training(on))
        te = copy.deepcopy(teacher).set_shortcuts(Shortcuts.teacher(on))  # as kf-train sets them
        tc = copy.deepcopy(p.train)
        tc.shortcuts = on
        total, parts = fused_loss(m, te, obs, x1, tc, torch.Generator().manual_seed(3))
        total.backward()
        res[on] = (float(total.detach()), parts, _grads(m))
    assert abs(res[True][0] - res[False][0]) < 1e-5 * abs(res[False][0])
    assert res[True][1].keys() == res[False][1].keys() and {"ct", "ct_inv", "var_flow"} <= set(res[True][1])
    _close(res[True][2], res[False][2], rtol=1e-3)


def test_the_compiled_training_step_gives_the_eager_loss_and_gradients():
    from koopmanflow.policy.train import LossModule

    p, model, teacher, obs, x1 = _tiny_case()
    model.set_shortcuts(Shortcuts.training())  # as kf-train runs it: the folded point tokens through both graphs
    teacher.set_shortcuts(Shortcuts.teacher())
    res = {}
    for compiled in (False, True):
        m = copy.deepcopy(model)
        total, parts = LossModule(m, compiled=compiled)(teacher, obs, x1, p.train, torch.Generator().manual_seed(3))
        total.backward()
        res[compiled] = (float(total.detach()), parts, _grads(m))
    assert abs(res[True][0] - res[False][0]) < 1e-4 * abs(res[False][0])
    assert res[True][1].keys() == res[False][1].keys()
    _close(res[True][2], res[False][2], rtol=1e-3)
    n_params = sum(1 for q in model.parameters() if q.requires_grad)
    assert len(res[True][2]) == len(res[False][2]) == n_params  # the folded token projection gets its gradient


def test_the_compiled_step_compiles_each_graph_once_and_every_graph_is_cacheable():
    # what a warm start costs: a graph that AOTAutograd cannot cache is compiled in full by every run,
    # and a recompile the code could avoid is one more graph per run (the RoPE tables' dict and the
    # frozen projector each caused one, and building the tables under inference_mode(False) a bypass)
    import torch._dynamo
    from torch._dynamo.utils import counters

    from koopmanflow.policy import dit
    from koopmanflow.policy.train import LossModule

    p, model, teacher, obs, x1 = _tiny_case(frozen=False)
    model.set_shortcuts(Shortcuts.training())
    teacher.set_shortcuts(Shortcuts.teacher())
    torch._dynamo.reset()
    counters.clear()
    dit._ROPE_CACHE.clear()  # as in a fresh process
    lm = LossModule(model, compiled=True)

    def step():
        total, _ = lm(teacher, obs, x1, p.train, torch.Generator().manual_seed(3))
        total.backward()
        return counters["stats"]["unique_graphs"]

    before = step()
    assert step() == before  # warm-up: nothing new on the second call
    model.freeze_frequency_masks()
    teacher.freeze_frequency_masks()
    frozen = step()
    assert frozen > before  # the frozen mask is a new graph (once)
    assert step() == frozen and step() == frozen
    assert counters["aot_autograd"].get("autograd_cache_bypass", 0) == 0, dict(counters["aot_autograd"])


def test_a_failing_compiler_falls_back_to_eager_with_one_warning(monkeypatch, capsys):
    from koopmanflow.policy import train as train_mod

    def broken_compile(fn, **kw):
        def call(*a, **k):
            raise RuntimeError("no C++ compiler")
        return call
    monkeypatch.setattr(train_mod.torch, "compile", broken_compile)
    monkeypatch.setattr(train_mod._Compiled, "warned", False)
    p, model, teacher, obs, x1 = _tiny_case()
    ref, _ = fused_loss(model, teacher, obs, x1, p.train, torch.Generator().manual_seed(3))
    lm = train_mod.LossModule(model, compiled=True)
    for _ in range(2):
        total, _ = lm(teacher, obs, x1, p.train, torch.Generator().manual_seed(3))
        assert torch.allclose(total, ref)
    err = capsys.readouterr().err
    assert err.count("torch.compile failed") == 1 and "no C++ compiler" in err
