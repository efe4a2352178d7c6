"""PolicyClient(busy_poll=True): polls the reply channel instead of sleeping in it. The same answers,
under concurrency, and the same timeouts: a query that ends without a reply, or gets none in time,
is a PolicyTimeout within the client's timeout, never a spin forever."""

import threading
import time

import pytest
import zenoh
from tests.client.dummy_server import DummyPolicy, dummy_obs

from koopmanflow.client import PolicyClient, PolicyTimeout
from koopmanflow.protocol import TransportSettings


def _connect(ep, **kw):
    return PolicyClient.connect("kf/dummy", settings=TransportSettings(connect=[ep], listen=[]), busy_poll=True, **kw)


def _hammer(clients, n: int) -> tuple[list, list[int]]:
    """Each client (its own thread) sends n requests whose value encodes (client, query); returns the
    mismatches / exceptions and the batch size of every reply."""
    errors, batches = [], []

    def run(c):
        try:
            for q in range(n):
                value = c * 1000 + q
                chunk = clients[c].act(dummy_obs(float(value)), step=q)
                batches.append(chunk.batch)
                if chunk.actions[0, 0] != value:
                    errors.append((c, q, float(chunk.actions[0, 0])))
        except Exception as e:
            errors.append((c, repr(e)))

    ts = [threading.Thread(target=run, args=(c,)) for c in range(len(clients))]
    [t.start() for t in ts]
    [t.join(60) for t in ts]
    return errors, batches


def test_busy_poll_clients_get_their_own_replies_under_concurrency(serve_dummy):
    policy = DummyPolicy(delay_s=0.002)
    server, ep = serve_dummy(policy)
    clients = [_connect(ep, timeout=5.0) for _ in range(4)]
    errors, _ = _hammer(clients, 50)
    try:
        assert not errors, errors[:5]
        assert clients[0].stats()["ok"] == 200
    finally:
        for c in clients:
            c.close()


def test_busy_poll_times_out_on_a_slow_replica(serve_dummy, client_session):
    server, ep = serve_dummy(DummyPolicy(delay_s=1.0))  # alive, but answers after the client gave up
    client = PolicyClient.connect("kf/dummy", session=client_session(ep), timeout=0.3, retries=0, busy_poll=True)
    try:
        t = time.monotonic()
        with pytest.raises(PolicyTimeout, match="Timeout|no reply"):
            client.act(dummy_obs(1.0))
        took = time.monotonic() - t
        assert 0.25 < took < 0.3 + 0.4, f"busy-poll wait took {took:.2f} s"
        assert client.counters["timeouts"] == 1
    finally:
        client.close()


def test_first_reply_returns_none_when_the_query_closes_without_one(serve_dummy, client_session):
    server, ep = serve_dummy(DummyPolicy())
    session = client_session(ep)
    client = PolicyClient.connect("kf/dummy", session=session, timeout=2.0, retries=0, busy_poll=True)
    q = session.declare_queryable("kf/dummy/drops", lambda q: q.drop())  # answers nothing, ends the query
    try:
        time.sleep(0.2)
        t = time.monotonic()
        assert client._first_reply(session.get("kf/dummy/drops")) is None
        assert time.monotonic() - t < 1.0
        assert isinstance(client._first_reply(session.get(server.keys.meta)), zenoh.Reply)
    finally:
        q.undeclare()
        client.close()


def test_polling_server_batches_answers_and_stops(serve_dummy):
    """ServerConfig(busy_poll=True) (kf-serve --busy-poll): the worker polls its queue instead of
    sleeping on it; replies still match their requests, concurrent requests still batch, and stop()
    (the stop marker reaches a polling worker too) returns promptly with nothing left unanswered."""
    server, ep = serve_dummy(DummyPolicy(delay_s=0.01), busy_poll=True, max_batch=8)
    clients = [_connect(ep, timeout=5.0) for _ in range(6)]
    errors, batches = _hammer(clients, 20)
    try:
        assert not errors, errors[:5]
        assert len(batches) == 120 and max(batches) > 1, "concurrent requests should share forward passes"
        assert clients[0].stats()["ok"] == 120
    finally:
        for c in clients:
            c.close()
    t = time.monotonic()
    server.stop()
    assert time.monotonic() - t < 2.0
    assert not server._worker.is_alive()
