"""Bad requests over real Zenoh get the right error code, and the server answers a good one right after."""

import threading
import time

import msgpack
import numpy as np
import pytest
from tests.client.dummy_server import DummyPolicy, dummy_obs

from koopmanflow.protocol import (PROTOCOL_VERSION, ActReply, ActRequest, ErrorReply, Limits, decode_reply,
                                  decode_stats, encode, packb)


def query(session, key, payload: bytes, timeout=3.0):
    replies = list(session.get(key, payload=payload, timeout=timeout))
    assert len(replies) == 1, replies
    r = replies[0]
    return decode_reply((r.ok or r.err).payload.to_bytes())


def good(i=0):
    return encode(ActRequest(id=1000 + i, obs=dummy_obs(0.25)))


def req_with(**obs_changes):
    o = dummy_obs(0.0)
    o.update(obs_changes)
    return packb({"v": PROTOCOL_VERSION, "type": "act", "id": 9, "step": 0, "obs": o})


nan_pc = np.zeros((1, 16, 3), np.float32)
nan_pc[0, 3, 1] = np.nan
inf_pos = np.zeros((1, 5), np.float32)
inf_pos[0, 2] = np.inf
valid = good()
BAD = {
    "random bytes": (bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8)), "bad_request"),
    "truncated": (valid[: len(valid) // 2], "bad_request"),
    "empty": (b"", "bad_request"),
    "not a map": (msgpack.packb([1, 2]), "bad_request"),
    "wrong dtype": (req_with(agent_pos=np.zeros((1, 5), np.float64)), "bad_shape"),
    "int dtype": (req_with(point_cloud=np.zeros((1, 16, 3), np.int32)), "bad_shape"),
    "wrong shape": (req_with(point_cloud=np.zeros((1, 15, 3), np.float32)), "bad_shape"),
    "missing key": (packb({"v": PROTOCOL_VERSION, "type": "act", "id": 9, "step": 0,
                           "obs": {"agent_pos": np.zeros((1, 5), np.float32)}}), "bad_shape"),
    "nan": (req_with(point_cloud=nan_pc), "non_finite"),
    "inf": (req_with(agent_pos=inf_pos), "non_finite"),
    "oversized": (req_with(point_cloud=np.zeros((1, 16, 3), np.float32), junk=np.zeros(300_000, np.uint8)),
                  "too_large"),
    "future version": (packb({"v": PROTOCOL_VERSION + 1, "type": "act", "id": 9}), "version"),
    "model failure": (encode(ActRequest(id=9, obs=dummy_obs(777.0))), "internal"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_request_gets_its_code_then_a_good_request_is_answered(name, serve_dummy, client_session):
    payload, code = BAD[name]
    server, ep = serve_dummy(limits=Limits(max_message_bytes=200_000))
    s = client_session(ep)
    key = server.keys.act(server.replica)
    rep = query(s, key, payload)
    assert isinstance(rep, ErrorReply), rep
    assert rep.code == code and rep.message and rep.replica == server.replica
    ok = query(s, key, good())
    assert isinstance(ok, ActReply) and ok.id == 1000
    np.testing.assert_allclose(ok.actions[:, 0], 0.25 + 0.01 * np.arange(8), rtol=1e-6)
    st = decode_stats(list(s.get(server.keys.stats(server.replica), timeout=2.0))[0].ok.payload.to_bytes())
    assert st["errors"][code] == 1 and st["ok"] == 1 and st["received"] == 2


def test_batching_runs_queued_requests_in_one_call_and_max_batch_1_turns_it_off(serve_dummy, client_session):
    for max_batch, expect_batched in ((16, True), (1, False)):
        policy = DummyPolicy(delay_s=0.05)
        server, ep = serve_dummy(policy, max_batch=max_batch, name=f"b{max_batch}")
        sessions = [client_session(ep) for _ in range(6)]
        key = server.keys.act(server.replica)
        out = [None] * 6

        def go(i):
            out[i] = query(sessions[i], key, encode(ActRequest(id=i, obs=dummy_obs(float(i)))))

        ts = [threading.Thread(target=go, args=(i,)) for i in range(6)]
        [t.start() for t in ts]
        [t.join() for t in ts]
        for i, rep in enumerate(out):  # every reply answers its own request
            assert isinstance(rep, ActReply) and rep.id == i and rep.actions[0, 0] == pytest.approx(i)
        assert sum(policy.calls) == 6
        assert (max(policy.calls) > 1) == expect_batched, policy.calls


def test_full_queue_answers_overloaded(serve_dummy, client_session):
    server, ep = serve_dummy(DummyPolicy(delay_s=0.3), max_batch=1, max_queue=1)
    sessions = [client_session(ep) for _ in range(5)]
    key = server.keys.act(server.replica)
    codes = []

    def go(i):
        rep = query(sessions[i], key, encode(ActRequest(id=i, obs=dummy_obs(1.0))), timeout=5)
        codes.append("ok" if isinstance(rep, ActReply) else rep.code)

    ts = [threading.Thread(target=go, args=(i,)) for i in range(5)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert "overloaded" in codes and "ok" in codes, codes


def test_stop_answers_in_flight_requests(serve_dummy, client_session):
    server, ep = serve_dummy(DummyPolicy(delay_s=0.3), max_batch=1)
    sessions = [client_session(ep) for _ in range(3)]
    key = server.keys.act(server.replica)
    out = []

    def go(i):
        out.append(query(sessions[i], key, encode(ActRequest(id=i, obs=dummy_obs(1.0))), timeout=5))

    ts = [threading.Thread(target=go, args=(i,)) for i in range(3)]
    [t.start() for t in ts]
    time.sleep(0.15)  # all three arrived; the first is in the model
    server.stop()
    [t.join() for t in ts]
    assert len(out) == 3 and all(isinstance(r, ActReply) for r in out), out
    assert list(sessions[0].get(key, payload=good(), timeout=0.5)) == []  # gone: no queryable left
