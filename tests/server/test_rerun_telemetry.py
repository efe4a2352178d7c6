"""ServerTelemetry behind a real PolicyServer on loopback: two clients logging at once get two recordings
whose energies equal, sample for sample, the energies in their replies; a stuck logger or an absent
viewer never blocks a reply."""

import socket
import threading
import time

import numpy as np
import pytest
from tests.client.dummy_server import T, DummyPolicy, dummy_obs

from koopmanflow.client import PolicyClient
from koopmanflow.protocol import TransportSettings

pytest.importorskip("rerun")

from koopmanflow.telemetry.analyze import read_recordings  # noqa: E402
from koopmanflow.telemetry.server import ServerTelemetry  # noqa: E402

QUERIES, EVERY = 15, 4  # a query every 4 steps, chunks of T = 8: chunks overlap on the timeline


class EnergyPolicy(DummyPolicy):
    """Energies that tell which request they answer: v_inv = value + tau / 10, v_var = 2 value + tau."""

    def infer(self, obs, *, nfe=None, seeds=None):
        out = super().infer(obs, nfe=nfe, seeds=seeds)
        v = obs["agent_pos"][:, -1, 0].astype(np.float32)[:, None]
        tau = np.arange(T, dtype=np.float32)[None]
        return {**out, "energy_inv": v + tau / 10, "energy_var": 2 * v + tau}


@pytest.fixture(autouse=True)
def rerun_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))  # the analytics opt-out goes here


def connect(ep):
    return PolicyClient.connect("kf/dummy", settings=TransportSettings(connect=[ep], listen=[]), timeout=5.0)


def test_two_clients_two_recordings_with_the_reply_energies(serve_dummy, tmp_path):
    policy = EnergyPolicy()
    tel = ServerTelemetry(f"save:{tmp_path}/srv.rrd", policy.metadata)
    server, ep = serve_dummy(policy)
    server.telemetry = tel  # the fixture builds the server; telemetry is a plain attribute
    replies: dict[str, list] = {"rec-a": [], "rec-b": []}
    errors = []

    def run(rid: str, base: float):
        try:
            with connect(ep) as c:
                for q in range(QUERIES):
                    ch = c.act(dummy_obs(base + q), step=q * EVERY, recording=rid, rec_step=100 + q * EVERY)
                    replies[rid].append(ch)
        except Exception as e:
            errors.append(repr(e))

    threads = [threading.Thread(target=run, args=a) for a in (("rec-a", 1000.0), ("rec-b", 2000.0))]
    [t.start() for t in threads]
    [t.join(60) for t in threads]
    assert not errors, errors
    server.stop()
    summary = tel.close()
    assert summary["logged"] == 2 * QUERIES and summary["dropped"] == 0 and summary["errors"] == 0
    files = sorted(p.name for p in tmp_path.glob("srv.*.rrd"))
    assert files == ["srv.rec-a.rrd", "srv.rec-b.rrd"]

    for rid in replies:
        recs = read_recordings([tmp_path / f"srv.{rid}.rrd"])
        assert list(recs) == [rid]  # one recording per file, the client's id
        rec = recs[rid]
        for path, attr in (("energy/v_inv", "energy_inv"), ("energy/v_var", "energy_var")):
            got: dict[int, list] = {}
            for _, step, v in rec[path].rows:  # in logging order
                got.setdefault(step, []).append(v["Scalars:scalars"][0])
            want: dict[int, list] = {}
            for q, ch in enumerate(replies[rid]):  # tau of the chunk asked at rec_step s lands at s + tau
                for tau, e in enumerate(getattr(ch, attr)):
                    want.setdefault(100 + q * EVERY + tau, []).append(float(e))
            assert sum(map(len, got.values())) == T * QUERIES  # T samples per query
            assert got == want  # the reply's values, and at a shared step the later chunk comes last
        q_steps = [s for _, s, _ in rec["query/nfe"].rows]
        assert q_steps == [100 + q * EVERY for q in range(QUERIES)]
        totals = [v["Scalars:scalars"][0] for _, _, v in rec["query/energy_inv_total"].rows]
        np.testing.assert_allclose(totals, [float(ch.energy_inv.astype(np.float64).sum()) for ch in replies[rid]])
        for path in ("query/energy_var_total", "query/batch", "query/latency/total_ms", "query/latency/infer_ms",
                     "query/latency/queue_ms"):
            assert len(rec[path].rows) == QUERIES, path
        assert '"name": "dummy"' in rec["policy"].static("text")


def test_a_stuck_logger_drops_chunks_and_never_delays_a_reply(serve_dummy, tmp_path):
    policy = EnergyPolicy()
    tel = ServerTelemetry(f"save:{tmp_path}/srv.rrd", policy.metadata, maxsize=5, interval=0.01)
    stuck, release = threading.Event(), threading.Event()
    real = tel.worker.handler

    def blocked(items):
        stuck.set()
        release.wait(30)
        real(items)

    tel.worker.handler = blocked
    server, ep = serve_dummy(policy)
    server.telemetry = tel
    with connect(ep) as c:
        c.act(dummy_obs(1.0), recording="r")
        assert stuck.wait(5)  # the logger thread now hangs in a "slow viewer"
        for q in range(30):  # every one is answered while the logger hangs
            ch = c.act(dummy_obs(float(q)), step=q, recording="r")
            assert ch.actions[0, 0] == q
    release.set()
    server.stop()
    summary = tel.close()
    assert summary["dropped"] == 30 - 5 and summary["logged"] == 1 + 5


def test_an_absent_viewer_blocks_neither_replies_nor_shutdown(serve_dummy):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]  # nothing listens here
    policy = EnergyPolicy()
    tel = ServerTelemetry(f"connect:rerun+http://127.0.0.1:{dead}/proxy", policy.metadata, interval=0.01)
    server, ep = serve_dummy(policy)
    server.telemetry = tel
    with connect(ep) as c:
        for q in range(10):
            assert c.act(dummy_obs(float(q)), step=q, recording="r").actions[0, 0] == q
    server.stop()
    t0 = time.monotonic()
    summary = tel.close()  # gives up on the viewer after its flush timeout
    assert time.monotonic() - t0 < 20 and summary["logged"] == 10


def test_recordings_beyond_the_limit_close_the_least_recently_used(serve_dummy, tmp_path):
    """No client can use up the recordings: a new one beyond max_recordings closes the least recently
    logged one, and every chunk is still logged (into a new file when an old id comes back)."""
    policy = EnergyPolicy()
    tel = ServerTelemetry(f"save:{tmp_path}/srv.rrd", policy.metadata, max_recordings=2, interval=0.01)
    server, ep = serve_dummy(policy)
    server.telemetry = tel
    order = ["a", "b", "a", "c", "a", "b"]  # c evicts b (a was used after b); b back evicts c
    with connect(ep) as c:
        for i, rid in enumerate(order):
            c.act(dummy_obs(float(i)), step=i, recording=rid)
            deadline = time.monotonic() + 5
            while tel.worker.done < i + 1 and time.monotonic() < deadline:  # one burst per chunk: order kept
                time.sleep(0.01)
    server.stop()
    summary = tel.close()
    assert summary["logged"] == len(order) and summary["dropped"] == 0
    assert summary["evicted_recordings"] == 2 and summary["recordings"] == 4
    files = sorted(p.name for p in tmp_path.glob("srv.*.rrd"))
    assert files == ["srv.a.rrd", "srv.b-2.rrd", "srv.b.rrd", "srv.c.rrd"]
    n_rows = {f: len(read_recordings([tmp_path / f]).popitem()[1]["query/nfe"].rows) for f in files}
    assert n_rows == {"srv.a.rrd": 3, "srv.b.rrd": 1, "srv.c.rrd": 1, "srv.b-2.rrd": 1}
