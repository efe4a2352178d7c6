"""Protocol 2 over real Zenoh: version-1 clients are still served, the reply echoes episode and step,
and an observation older than max_obs_age never gets an ok reply (server side and client side)."""

import numpy as np
import pytest
from tests.client.dummy_server import DummyPolicy, dummy_obs
from tests.server.test_server_errors import query

from koopmanflow.client import PolicyClient, PolicyError
from koopmanflow.protocol import (SUPPORTED_VERSIONS, ActReply, ActRequest, ErrorReply, Meta, TransportSettings,
                                  encode, packb)
from koopmanflow.protocol.messages import decode_meta


def test_a_version_1_request_is_answered_in_version_1(serve_dummy, client_session):
    server, ep = serve_dummy()
    s = client_session(ep)
    v1 = packb({"v": 1, "type": "act", "id": 7, "step": 3, "episode": "e", "obs": dummy_obs(0.1)})
    rep = query(s, server.act_key, v1)
    assert isinstance(rep, ActReply) and rep.v == 1 and rep.episode is None and rep.step is None  # no v2 fields
    v2 = encode(ActRequest(id=8, obs=dummy_obs(0.1), episode="e", step=3, obs_age_ms=1.5))
    rep = query(s, server.act_key, v2)
    assert rep.v == 2 and rep.episode == "e" and rep.step == 3 and rep.obs_age_ms >= 1.5
    # a version-1 peer reads the meta: it is written as version 1 and lists both versions
    m = decode_meta(encode(server.meta))
    assert encode(server.meta) and m.versions == SUPPORTED_VERSIONS == (1, 2) and m.act_version() == 2
    old = Meta(policy=server.meta.policy, replica="r", versions=(1,))
    assert decode_meta(encode(old)).act_version() == 1


def test_an_observation_too_old_on_arrival_or_by_the_reply_is_refused(serve_dummy, client_session):
    server, ep = serve_dummy(max_obs_age_ms=80.0, inject_delay_ms=(60.0, 0.0))
    s = client_session(ep)
    fresh = query(s, server.act_key, encode(ActRequest(id=1, obs=dummy_obs(0.1), obs_age_ms=0.0)))
    assert isinstance(fresh, ActReply) and 60 <= fresh.obs_age_ms <= 80
    old = query(s, server.act_key, encode(ActRequest(id=2, obs=dummy_obs(0.1), step=4, obs_age_ms=200.0)))
    assert isinstance(old, ErrorReply) and old.code == "stale_obs" and "200.0 ms" in old.message
    # 30 ms old when sent, then 60 ms of inference: 90 > 80 when the chunk would go out
    aged = query(s, server.act_key, encode(ActRequest(id=3, obs=dummy_obs(0.1), obs_age_ms=30.0)))
    assert isinstance(aged, ErrorReply) and aged.code == "stale_obs" and aged.id == 3
    # a version-1 request gives no age: served as before
    v1 = query(s, server.act_key, packb({"v": 1, "type": "act", "id": 4, "step": 0, "obs": dummy_obs(0.1)}))
    assert isinstance(v1, ActReply)
    assert server.stats.snapshot()["errors"].get("stale_obs") == 2


def test_the_client_never_returns_a_chunk_older_than_its_max_obs_age(serve_dummy):
    server, ep = serve_dummy(inject_delay_ms=(80.0, 0.0))  # the server itself has no limit
    settings = TransportSettings(connect=[ep], listen=[])
    with PolicyClient.connect(settings=settings, timeout=2.0, max_obs_age_ms=40.0) as c:
        with pytest.raises(PolicyError) as e:
            c.act(dummy_obs(0.1), episode="e", step=0)
        assert e.value.code == "stale_obs" and c.counters["stale"] == 1
    with PolicyClient.connect(settings=settings, timeout=2.0, max_obs_age_ms=500.0) as c:
        ch = c.act(dummy_obs(0.1), episode="e", step=5)
        assert ch.actions.shape == (DummyPolicy().metadata.horizon, DummyPolicy().metadata.action_dim)


def test_a_prefix_of_the_wrong_shape_is_refused(serve_dummy, client_session):
    server, ep = serve_dummy()
    s = client_session(ep)
    md = server.meta.policy
    ok = query(s, server.act_key, encode(ActRequest(id=1, obs=dummy_obs(0.1),
                                                    prefix=np.zeros((md.horizon - 1, md.action_dim), np.float32))))
    assert isinstance(ok, ActReply) and ok.prefix_used is False  # the dummy policy takes no prefix
    for bad in (np.zeros((md.horizon, md.action_dim), np.float32), np.zeros((1, md.action_dim + 1), np.float32)):
        rep = query(s, server.act_key, encode(ActRequest(id=2, obs=dummy_obs(0.1), prefix=bad)))
        assert isinstance(rep, ErrorReply) and rep.code == "bad_shape" and "prefix" in rep.message
    nan = np.zeros((1, md.action_dim), np.float32)
    nan[0, 0] = np.nan
    rep = query(s, server.act_key, encode(ActRequest(id=3, obs=dummy_obs(0.1), prefix=nan)))
    assert rep.code == "non_finite"


def test_bad_server_settings_are_clear_errors():
    from koopmanflow.server.policy_server import ServerConfig, parse_delay

    assert parse_delay("50") == (50.0, 0.0) and parse_delay("50:10") == (50.0, 10.0)
    for bad in ("x", "10:20", "-5"):
        with pytest.raises(ValueError, match="MEAN"):
            parse_delay(bad)
    with pytest.raises(ValueError, match="max_obs_age_ms"):
        ServerConfig(max_obs_age_ms=0)


def test_a_policy_trained_for_rtc_conditions_on_the_prefix_over_zenoh(serve_dummy, client_session, tmp_path):
    import torch

    from koopmanflow.policy.checkpoint import save_checkpoint
    from koopmanflow.policy.config import get_preset
    from koopmanflow.policy.model import KoopmanFlowNet
    from koopmanflow.policy.normalizer import Normalizer
    from koopmanflow.server.local_policy import LocalPolicy

    spec = {"agent_pos": {"shape": [5], "dtype": "float32"}}
    p = get_preset("tiny")
    p.model.rtc_max_delay = 2
    torch.manual_seed(0)
    model = KoopmanFlowNet(p.model, spec, 3)
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn_like(prm))
    ck = save_checkpoint(tmp_path / "rtc", model.eval(), Normalizer({"action": {"min": [-2.0] * 3, "max": [2.0] * 3}}),
                         spec, "rtc", 1)
    policy = LocalPolicy.load(ck)
    assert policy.accepts_prefix and policy.metadata.extra["rtc_max_delay"] == 2
    server, ep = serve_dummy(policy)
    s = client_session(ep)
    obs = {"agent_pos": np.zeros((2, 5), np.float32)}
    pre = np.array([[0.5, -0.5, 1.0]], np.float32)
    rep = query(s, server.act_key, encode(ActRequest(id=1, obs=obs, prefix=pre)))
    assert isinstance(rep, ActReply) and rep.prefix_used is True
    np.testing.assert_allclose(rep.actions[0], pre[0], atol=1e-5)  # the chunk continues the committed action
    plain = query(s, server.act_key, encode(ActRequest(id=2, obs=obs)))
    assert plain.prefix_used is False
