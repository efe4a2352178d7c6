"""8 concurrent clients x 200 queries: every reply matches its request, nothing is lost, stats count all."""

import threading

import numpy as np
from tests.client.dummy_server import DummyPolicy, dummy_obs

from koopmanflow.client import PolicyClient
from koopmanflow.protocol import TransportSettings

CLIENTS, QUERIES = 8, 200


def test_eight_clients_two_hundred_queries_each(serve_dummy):
    policy = DummyPolicy()
    server, ep = serve_dummy(policy)
    clients = [PolicyClient.connect("kf/dummy", settings=TransportSettings(connect=[ep], listen=[]), timeout=5.0)
               for _ in range(CLIENTS)]
    errors, counts = [], [0] * CLIENTS

    def run(c: int):
        try:
            for q in range(QUERIES):
                value = c * 1000 + q  # exact in float32
                chunk = clients[c].act(dummy_obs(float(value)), step=q)
                if chunk.actions[0, 0] != value or chunk.replica != server.replica:
                    errors.append((c, q, chunk.actions[0, 0]))
                counts[c] += 1
        except Exception as e:  # surfaces in the assert below
            errors.append((c, repr(e)))

    threads = [threading.Thread(target=run, args=(c,)) for c in range(CLIENTS)]
    [t.start() for t in threads]
    [t.join(120) for t in threads]
    try:
        assert not errors, errors[:5]
        assert counts == [QUERIES] * CLIENTS
        st = clients[0].stats()
        assert st["received"] == st["ok"] == CLIENTS * QUERIES
        assert sum(st["errors"].values()) == 0
        assert sum(policy.calls) == CLIENTS * QUERIES
        assert np.isfinite(st["total_ms"]["p99"])
    finally:
        for c in clients:
            c.close()
