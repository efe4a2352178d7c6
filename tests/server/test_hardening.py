"""Defects an outside client found: each request gets only its own error, non-finite chunks are never
sent as ok, header fields are typed, and nothing listens beyond loopback unless asked."""

import threading

import numpy as np
import pytest
import zenoh
from dummy_server import DummyPolicy, dummy_obs

from koopmanflow.client.session import zenoh_config
from koopmanflow.protocol import (BAD_REQUEST, PROTOCOL_VERSION, ActReply, ActRequest, ErrorReply, ProtocolError,
                                  decode_reply, decode_request, encode, packb)
from koopmanflow.server.serve import DEFAULT_LISTEN, ServeArgs


def query(session, key, payload: bytes, timeout=5.0):
    replies = list(session.get(key, payload=payload, timeout=timeout))
    assert len(replies) == 1, replies
    r = replies[0]
    return decode_reply((r.ok or r.err).payload.to_bytes())


def act_msg(**fields):
    msg = {"v": PROTOCOL_VERSION, "type": "act", "id": 5, "step": 0, "obs": dummy_obs(0.5)}
    msg.update(fields)
    return packb(msg)


@pytest.mark.parametrize("fields", [{"v": np.array([1, 1])}, {"v": np.zeros(0, np.int64)}, {"v": np.array([1])},
                                    {"type": np.array([1, 2])}, {"type": 3}, {"v": 1.0}])
def test_array_or_mistyped_header_fields_are_bad_requests(fields):
    with pytest.raises(ProtocolError) as e:
        decode_request(act_msg(**fields))
    assert e.value.code == BAD_REQUEST


def test_step_is_required():
    with pytest.raises(ProtocolError) as e:
        decode_request(act_msg(step=None))
    assert e.value.code == BAD_REQUEST and "'step'" in e.value.message
    assert decode_request(act_msg(step=3)).step == 3




def test_a_malformed_request_fails_alone_not_its_batch(serve_dummy, client_session):
    policy = DummyPolicy(delay_s=0.05)
    server, ep = serve_dummy(policy, max_batch=16)
    key = server.keys.act(server.replica)
    sessions = [client_session(ep) for _ in range(5)]
    out = {}

    def good(i):
        out[i] = [query(sessions[i], key, encode(ActRequest(id=i * 100 + k, obs=dummy_obs(float(i)))))
                  for k in range(6)]

    def bad():
        out["bad"] = [query(sessions[4], key, act_msg(v=np.array([1, 2]))) for _ in range(6)]

    ts = [threading.Thread(target=good, args=(i,)) for i in range(4)] + [threading.Thread(target=bad)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert max(policy.calls) > 1  # requests were batched together
    for i in range(4):
        assert all(isinstance(r, ActReply) for r in out[i]), out[i]
        assert [r.id for r in out[i]] == [i * 100 + k for k in range(6)]
    assert all(isinstance(r, ErrorReply) and r.code == BAD_REQUEST for r in out["bad"])


class NaNPolicy(DummyPolicy):
    """Answers NaN for a request whose agent_pos is 1e9 (finite but far outside the data)."""

    def infer(self, obs, *, nfe=None, seeds=None):
        out = super().infer(obs, nfe=nfe, seeds=seeds)
        bad = obs["agent_pos"][:, -1, 0] >= 1e9
        out["actions"][bad] = np.nan
        return out


def test_non_finite_chunks_are_an_error_reply_never_ok(serve_dummy, client_session):
    server, ep = serve_dummy(NaNPolicy())
    s = client_session(ep)
    key = server.keys.act(server.replica)
    rep = query(s, key, encode(ActRequest(id=77, obs=dummy_obs(1e9))))
    assert isinstance(rep, ErrorReply) and rep.code == "non_finite_output" and rep.id == 77
    ok = query(s, key, encode(ActRequest(id=78, obs=dummy_obs(0.5))))
    assert isinstance(ok, ActReply) and np.isfinite(ok.actions).all()


def _listen(settings):
    import json
    return json.loads(zenoh_config(settings).get_json("listen/endpoints"))


def test_zenoh_config_without_listen_keeps_to_loopback(tmp_path):
    bare = tmp_path / "bare.json5"
    bare.write_text('{ mode: "peer" }')
    assert _listen(ServeArgs(ckpt="x", zenoh_config=str(bare)).transport()) == [DEFAULT_LISTEN]
    assert _listen(ServeArgs(ckpt="x").transport()) == [DEFAULT_LISTEN]
    named = tmp_path / "named.json5"
    named.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:17999"] } }')
    assert _listen(ServeArgs(ckpt="x", zenoh_config=str(named)).transport()) == ["tcp/127.0.0.1:17999"]
    assert _listen(ServeArgs(ckpt="x", zenoh_config=str(named), listen=["tcp/127.0.0.1:18000"]).transport()) == \
        ["tcp/127.0.0.1:18000"]
    # kf-client listens nowhere; kf-router falls back to loopback too
    from koopmanflow.protocol import TransportSettings
    assert _listen(TransportSettings(connect=["tcp/127.0.0.1:1"], listen=[], config_file=str(bare))) == []
    r = TransportSettings(mode="router", listen=None, config_file=str(bare), fallback_listen=[DEFAULT_LISTEN])
    assert _listen(r) == [DEFAULT_LISTEN]
    assert zenoh.Config().get_json("listen/endpoints") != f'["{DEFAULT_LISTEN}"]'  # the default is wider
