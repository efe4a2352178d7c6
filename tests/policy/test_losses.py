"""Fused co-training (Sec. 3.3, Alg. E.1, appendix B) against hand-computed values."""

import dataclasses
import math

import pytest
import torch

from koopmanflow.policy.config import ConfigError, get_preset
from koopmanflow.policy.ema import EMA, ema_decay
from koopmanflow.policy.losses import (ct_target, fused_loss, interpolate, reg_loss, sample_ct_times, sample_fm_t,
                                       split_batch)
from koopmanflow.policy.model import KoopmanFlowNet

SPEC = {"agent_pos": {"shape": [5], "dtype": "float32"}}


def test_ct_target_hand_value():
    x_t, x_t2, v = torch.tensor([[1.0]]), torch.tensor([[2.0]]), torch.tensor([[3.0]])
    got = ct_target(x_t, torch.tensor([0.2]), x_t2, torch.tensor([0.5]), v)
    assert got.item() == pytest.approx((2 + 0.5 * 3 - 1) / 0.8)
    # t' = 1: the target is the straight FM velocity X_1 - X_0
    x0, x1 = torch.tensor([[0.5]]), torch.tensor([[2.5]])
    t = torch.tensor([0.3])
    got = ct_target(interpolate(x0, x1, t), t, x1, torch.tensor([1.0]), torch.tensor([[123.0]]))
    assert got.item() == pytest.approx(2.0)


def test_interpolate_is_ot_path():
    x0, x1 = torch.zeros(2, 1, 1), torch.ones(2, 1, 1) * 4
    assert interpolate(x0, x1, torch.tensor([0.25, 1.0])).flatten().tolist() == [1.0, 4.0]


def test_batch_split_and_time_sampling():
    assert split_batch(10, 0.2) == 2 and split_batch(64, 0.2) == 13 and split_batch(8, 0.0) == 0
    t, dt, t2 = sample_ct_times(1000, torch.Generator().manual_seed(0))
    assert set((t * 10).round().int().tolist()) <= set(range(10))
    assert t.max() <= 0.9 + 1e-6 and (dt >= 0).all() and (dt <= 1).all()
    assert torch.allclose(t2, torch.clamp(t + dt, max=1.0)) and (1 - t >= 0.1 - 1e-6).all()
    b = sample_fm_t(20000, "beta", torch.Generator().manual_seed(0))
    assert b.max() < 0.999 and abs(float(b.mean()) - 0.999 * 1 / 2.5) < 0.01  # Beta(1, 1.5) mean 0.4


def test_ema_schedule_and_update():
    assert ema_decay(0) == 0.0
    assert ema_decay(1) == pytest.approx(1 - 2 ** -0.75)
    assert ema_decay(10**9) == 0.9999
    lin = torch.nn.Linear(1, 1, bias=False)
    lin.weight.data.fill_(1.0)
    ema = EMA(lin)
    lin.weight.data.fill_(3.0)
    ema.update(lin)  # decay 0: copy
    assert ema.model.weight.item() == 3.0
    lin.weight.data.fill_(5.0)
    d = ema.update(lin)
    assert ema.model.weight.item() == pytest.approx(d * 3.0 + (1 - d) * 5.0)


def test_reg_loss_hand_values():
    v = torch.tensor([[[1.0], [3.0]], [[-1.0], [1.0]]])  # (B=2, T=2, A=1)
    nxt = torch.tensor([[[0.0], [0.0]], [[0.0], [4.0]]])
    r = reg_loss(v, nxt, lambda_temporal=0.1, lambda_spatial=0.01)
    assert r["temp_diff"].item() == pytest.approx(0.1 * (1 + 3 + 1 + 3) / 4)
    # d_tau v = [2, 2], d_tau nxt = [0, 4] -> |2| + |-2|
    assert r["change_rate"].item() == pytest.approx(0.1 * (2 + 2) / 2)
    # batch mean [[0], [2]] -> |1| |1| |-1| |-1|
    assert r["spatial"].item() == pytest.approx(0.01 * 1.0)


def _manual(model, teacher, obs, x1, cfg, seed):
    """The fused loss spelled out term by term from the same random draws."""
    g = torch.Generator().manual_seed(seed)
    B = x1.shape[0]
    n = int(round(B * cfg.r_ct))
    x0 = torch.randn(x1.shape, generator=g)
    t_fm = torch.rand(B - n, generator=g)
    t_ct = torch.randint(0, 10, (n,), generator=g).float() / 10
    dt = torch.rand(n, generator=g)
    t2 = torch.clamp(t_ct + dt, max=1.0)

    def path(t, a, b):
        return t[:, None, None] * b + (1 - t[:, None, None]) * a

    sq = lambda a, b: ((a - b) ** 2).sum() / a.numel()  # noqa: E731
    ab = lambda a, b: (a - b).abs().sum() / a.numel()  # noqa: E731
    fm = model(obs_slice(obs, n, B), path(t_fm, x0[n:], x1[n:]), t_fm, torch.zeros(B - n))
    xt = path(t_ct, x0[:n], x1[:n])
    xt2 = path(t2, x0[:n], x1[:n])
    st = model(obs_slice(obs, 0, n), xt, t_ct, dt)
    dt_te = dt if cfg.teacher_dt == "same" else torch.zeros(n)  # the teacher's event variable
    with torch.no_grad():
        te2 = teacher(obs_slice(obs, 0, n), xt2, t2, dt_te)
        dt_an = dt if cfg.anchor_dt == "same" else torch.zeros(n)  # at the student's own point
        te1 = teacher(obs_slice(obs, 0, n), xt, t_ct, dt_an)
        t3, te3 = t2, te2  # the cross terms' later point: t' ...
        if cfg.cross_step > 0:  # ... or one step t + cross_step
            t3 = torch.clamp(t_ct + cfg.cross_step, max=1.0)
            dt_cr = torch.full((n,), cfg.cross_step) if cfg.teacher_dt == "same" else torch.zeros(n)
            te3 = teacher(obs_slice(obs, 0, n), path(t3, x0[:n], x1[:n]), t3, dt_cr)
    target = (xt2 + (1 - t2)[:, None, None] * te2.v - xt) / (1 - t_ct)[:, None, None]
    mu = st.v_inv.mean(0, keepdim=True)
    k = (t3 < 1) if cfg.cross_at_end == "skip" else torch.ones(n, dtype=torch.bool)  # samples of the cross terms
    assert 0 < int(k.sum()) and (int(k.sum()) < n or cfg.cross_at_end == "keep" or cfg.cross_step > 0)  # t' = 1 drawn
    return {
        "fm": sq(fm.v, (x1 - x0)[n:]).item(),
        "ct": sq(st.v, target).item(),
        "ct_inv": cfg.lambda_dec * sq(st.v_inv, te1.v_inv).item(),
        "inv_cross": cfg.lambda_dec * sq(st.v_inv[k], te3.v_inv[k]).item(),
        "var_flow": cfg.lambda_dec * sq(st.v_var, te1.v_var).item(),
        "temp_diff": cfg.lambda_temporal * ab(st.v_inv[k], te3.v_inv[k]).item(),
        "change_rate": cfg.lambda_temporal * ab(st.v_inv[k].diff(dim=1), te3.v_inv[k].diff(dim=1)).item(),
        "spatial": cfg.lambda_spatial * ab(st.v_inv, mu.expand_as(st.v_inv)).item(),
    }


def obs_slice(obs, a, b):
    return {k: v[a:b] for k, v in obs.items()}


def test_each_loss_term_matches_the_formulas():
    torch.manual_seed(0)
    p = get_preset("tiny")
    model = KoopmanFlowNet(p.model, SPEC, 3)
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn_like(prm))
    model.eval()  # same filter mask in both evaluations (train mode would update the spectrum)
    teacher = EMA(model).model
    with torch.no_grad():
        for prm in teacher.parameters():
            prm.add_(0.05 * torch.randn_like(prm))  # a teacher that differs from the student
    B = 10
    obs = {"agent_pos": torch.randn(B, 2, 5)}
    x1 = torch.randn(B, 4, 3)
    seen = {}
    for teacher_dt, at_end, anchor, step in (("zero", "skip", "zero", 0.0), ("same", "skip", "zero", 0.0),
                                             ("zero", "keep", "zero", 0.0), ("zero", "skip", "same", 0.0),
                                             ("zero", "skip", "zero", 0.1), ("same", "skip", "zero", 0.1)):
        cfg = dataclasses.replace(p.train, teacher_dt=teacher_dt, cross_at_end=at_end, anchor_dt=anchor, cross_step=step)
        total, parts = fused_loss(model, teacher, obs, x1, cfg, torch.Generator().manual_seed(7))
        want = _manual(model, teacher, obs, x1, cfg, 7)
        assert set(parts) == set(want)
        for k in want:
            assert parts[k] == pytest.approx(want[k], rel=1e-4, abs=1e-7), (teacher_dt, k)
            assert math.isfinite(parts[k])
        assert total.item() == pytest.approx(sum(want.values()), rel=1e-4)
        assert parts["var_flow"] > 0 and parts["ct_inv"] > 0
        for sc in (False, True):  # the teacher's calls one by one and batched give the same terms
            _, other = fused_loss(model, teacher, obs, x1, dataclasses.replace(cfg, shortcuts=sc),
                                  torch.Generator().manual_seed(7))
            assert other == pytest.approx(parts, rel=1e-5, abs=1e-8)
        seen[teacher_dt, at_end, anchor, step] = parts
    seen = {k[:3] if k[3] == 0.0 else k: v for k, v in seen.items()}
    step = seen["zero", "skip", "zero", 0.1]
    base = seen["zero", "skip", "zero"]
    assert step["inv_cross"] != pytest.approx(base["inv_cross"], rel=1e-4)  # one step later, not t'
    assert step["ct"] == pytest.approx(base["ct"], rel=1e-6) and step["ct_inv"] == pytest.approx(base["ct_inv"], rel=1e-6)
    assert base["ct"] != pytest.approx(seen["same", "skip", "zero"]["ct"], rel=1e-4)  # the teacher's dt changes the target
    assert base["inv_cross"] != pytest.approx(seen["zero", "keep", "zero"]["inv_cross"], rel=1e-4)  # t' = 1 left out
    assert base["ct_inv"] != pytest.approx(seen["zero", "skip", "same"]["ct_inv"], rel=1e-4)  # the anchor's dt
    assert base["ct"] == pytest.approx(seen["zero", "skip", "same"]["ct"], rel=1e-6)


def test_switches_drop_terms():
    p = get_preset("tiny")
    model = KoopmanFlowNet(p.model, SPEC, 3)
    teacher = EMA(model).model
    obs, x1 = {"agent_pos": torch.randn(10, 2, 5)}, torch.randn(10, 4, 3)
    for flag, gone in (("use_ct", {"ct", "ct_inv", "inv_cross", "var_flow", "temp_diff"}), ("use_decoupled", {"ct_inv", "inv_cross", "var_flow"}),
                       ("use_reg", {"temp_diff", "change_rate", "spatial"})):
        cfg = get_preset("tiny").train
        setattr(cfg, flag, False)
        _, parts = fused_loss(model, teacher, obs, x1, cfg)
        assert not (gone & set(parts)) and "fm" in parts
    # some of L_decoupled's terms: the others are gone, the ones kept have the values of the full set
    full = fused_loss(model, teacher, obs, x1, get_preset("tiny").train, torch.Generator().manual_seed(3))[1]
    for keep in (("inv_cross",), ("ct_inv", "var_flow")):
        cfg = get_preset("tiny").train
        cfg.dec_terms = keep
        _, parts = fused_loss(model, teacher, obs, x1, cfg, torch.Generator().manual_seed(3))
        assert {"ct_inv", "inv_cross", "var_flow"} & set(parts) == set(keep)
        assert all(parts[k] == pytest.approx(full[k], rel=1e-5, abs=1e-9) for k in keep)
    with pytest.raises(ConfigError, match="dec_terms"):
        dataclasses.replace(get_preset("tiny").train, dec_terms=("ct_inv", "nope")).validate()
    # without L_CT every sample trains as FM: the loss is the FM loss of the whole batch, none dropped
    cfg = get_preset("tiny").train
    cfg.use_ct = False
    g = torch.Generator().manual_seed(5)
    total, parts = fused_loss(model, teacher, obs, x1, cfg, g)
    assert set(parts) == {"fm"} and total.item() == pytest.approx(parts["fm"])
    pf = get_preset("tiny:fm")
    fm = KoopmanFlowNet(pf.model, SPEC, 3)
    _, parts = fused_loss(fm, EMA(fm).model, obs, x1, pf.train)
    assert set(parts) == {"fm"}


# ---- training-time real-time chunking (model.rtc_max_delay) ----

def _rtc_pair(K: int = 2, seed: int = 0):
    p = get_preset("tiny")
    p.model.rtc_max_delay = K
    torch.manual_seed(seed)
    model = KoopmanFlowNet(p.model.validate(), SPEC, 3)
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn_like(prm))
    teacher = KoopmanFlowNet(p.model, SPEC, 3)
    teacher.load_state_dict(model.state_dict())
    return p, model, teacher.eval()


def _batch(B=12, T=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"agent_pos": torch.randn(B, 2, 5, generator=g)}, torch.randn(B, T, 3, generator=g)


def _fix_prefix(monkeypatch, d: int) -> None:
    """Every sample's prefix is its first d steps (instead of a drawn delay)."""
    import koopmanflow.policy.losses as L

    monkeypatch.setattr(L, "rtc_prefix", lambda B, T, K, gen=None, device="cpu":
                        (torch.arange(T) < d).unsqueeze(0).expand(B, T).clone())


def test_rtc_with_no_prefix_is_todays_loss(monkeypatch):
    import koopmanflow.policy.losses as L

    p, model, teacher = _rtc_pair()
    base = dataclasses.replace(p.model, rtc_max_delay=0)
    m0, t0 = KoopmanFlowNet(base, SPEC, 3), KoopmanFlowNet(base, SPEC, 3).eval()
    state = {k: v for k, v in model.state_dict().items() if k != "prefix_embed"}
    m0.load_state_dict(state)
    t0.load_state_dict(state)
    obs, x1 = _batch()
    monkeypatch.setattr(L, "rtc_prefix", lambda B, T, K, gen=None, device="cpu": torch.zeros(B, T, dtype=torch.bool))
    tot, parts = fused_loss(model, teacher, obs, x1, p.train, torch.Generator().manual_seed(5))
    ref, ref_parts = fused_loss(m0, t0, obs, x1, p.train, torch.Generator().manual_seed(5))
    assert set(parts) == set(ref_parts) and len(parts) >= 4
    for k in parts:
        assert parts[k] == pytest.approx(ref_parts[k], rel=1e-5, abs=1e-7), k


def test_rtc_puts_no_loss_on_the_prefix_and_gives_it_at_flow_time_1(monkeypatch):
    p, model, teacher = _rtc_pair()
    obs, x1 = _batch()
    d = 2
    _fix_prefix(monkeypatch, d)
    seen = []
    real = KoopmanFlowNet.velocity

    def spy(self, x_t, *a, prefix_mask=None, **kw):
        seen.append((x_t.detach().clone(), prefix_mask))
        out = real(self, x_t, *a, prefix_mask=prefix_mask, **kw)
        if self is model:  # a huge error on the student's prefix steps: it must not reach the loss
            bump = torch.zeros_like(out.v)
            bump[:, :d] = 1e3
            out = type(out)(out.v + bump, None if out.v_inv is None else out.v_inv + bump, out.v_var, out.recon)
        return out

    monkeypatch.setattr(KoopmanFlowNet, "velocity", spy)
    tot, parts = fused_loss(model, teacher, obs, x1, p.train, torch.Generator().manual_seed(5))
    assert math.isfinite(tot.item()) and tot.item() < 100  # the 1e3 on the prefix is not in any term
    monkeypatch.setattr(KoopmanFlowNet, "velocity", real)
    clean, _ = fused_loss(model, teacher, obs, x1, p.train, torch.Generator().manual_seed(5))
    assert tot.item() == pytest.approx(clean.item(), rel=1e-5)
    # every point the student and the teacher saw holds the true actions on the prefix, marked
    for x_t, pm in seen:
        assert pm is not None and pm[:, :d].all() and not pm[:, d:].any()
        n, n_ct = x_t.shape[0], split_batch(x1.shape[0], p.train.r_ct)
        rows = x1 if n == x1.shape[0] else x1[:n_ct].repeat(n // n_ct, 1, 1)  # the teacher: the CT part, k points
        assert torch.equal(x_t[:, :d], rows[:, :d])
        assert not torch.equal(x_t[:, d:], rows[:, d:])  # the rest is on the flow path
    assert len(seen) == 2  # the student, and the teacher's points in one batched call


def test_rtc_prefix_noise_shows_one_noisy_prefix_to_student_and_teacher(monkeypatch):
    p, model, teacher = _rtc_pair()
    obs, x1 = _batch()
    d = 2
    _fix_prefix(monkeypatch, d)
    seen = []
    real = KoopmanFlowNet.velocity

    def spy(self, x_t, *a, **kw):
        seen.append(x_t.detach().clone())
        return real(self, x_t, *a, **kw)

    monkeypatch.setattr(KoopmanFlowNet, "velocity", spy)
    cfg = dataclasses.replace(p.train, rtc_prefix_noise=0.1)
    tot, _ = fused_loss(model, teacher, obs, x1, cfg, torch.Generator().manual_seed(5))
    assert math.isfinite(tot.item())
    student, te = seen[0][:, :d], seen[1][:, :d]
    n_ct = split_batch(x1.shape[0], p.train.r_ct)
    noise = student - x1[:, :d]
    assert 0.05 < float(noise.std()) < 0.2  # X_1 + 0.1 N(0, I) on the prefix
    # the teacher's points carry the very prefix the student saw (the CT part, k points)
    assert torch.equal(te, student[:n_ct].repeat(te.shape[0] // n_ct, 1, 1))
    with pytest.raises(ConfigError, match="rtc_prefix_noise must be >= 0"):
        dataclasses.replace(p.train, rtc_prefix_noise=-1.0).validate()


def test_rtc_samples_hold_the_prefix_and_a_model_without_rtc_ignores_it(tmp_path):
    import numpy as np

    from koopmanflow.policy.runtime import PolicyRuntime, make_random_checkpoint

    ck = make_random_checkpoint(tmp_path / "plain", SPEC, 3, config="tiny")
    rt = PolicyRuntime.load(ck)
    obs = {"agent_pos": np.zeros((2, 2, 5), np.float32)}
    pre = [np.array([[0.5, -0.5, 0.25]], np.float32), None]
    a, b = rt.predict(obs, seeds=[1, 2]), rt.predict(obs, seeds=[1, 2], prefixes=pre)
    assert np.array_equal(a["actions"], b["actions"]) and not b["prefix_used"].any()
    p, model, _ = _rtc_pair(K=2)
    from koopmanflow.policy.checkpoint import save_checkpoint
    from koopmanflow.policy.normalizer import Normalizer

    norm = Normalizer({"action": {"min": [-1.0] * 3, "max": [1.0] * 3}})
    ck2 = save_checkpoint(tmp_path / "rtc", model.eval(), norm, SPEC, "rtc", 1)
    rt2 = PolicyRuntime.load(ck2)
    three = [np.array([[0.5, -0.5, 0.25], [0.1, 0.2, 0.3], [0.0, 0.0, 0.0]], np.float32), None]
    out = rt2.predict(obs, seeds=[1, 2], prefixes=three)
    assert out["prefix_used"].tolist() == [True, False]
    np.testing.assert_allclose(out["actions"][0, :2], three[0][:2], atol=1e-6)  # K = 2 of the 3 held
    assert not np.allclose(out["actions"][0, 2], three[0][2])
    with pytest.raises(ValueError, match="prefix 0 has shape"):
        rt2.predict(obs, seeds=[1, 2], prefixes=[np.zeros((4, 3), np.float32), None])


def test_rtc_max_delay_must_leave_a_step_to_predict():
    p = get_preset("tiny")
    p.model.rtc_max_delay = 4
    with pytest.raises(ConfigError, match="rtc_max_delay"):
        p.model.validate()
