"""The reliability suite in small: a client written from docs/protocol.md alone (tests/reliability/wire_client.py,
importing nothing of this package) against a real PolicyServer on loopback, and a few thousand fuzzed
messages, each of which must get exactly one coded reply while the server keeps serving."""

import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from tests.client.dummy_server import DummyPolicy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.reliability import fuzz
from tests.reliability.wire_client import WireClient, pack

ROOT = Path(__file__).resolve().parents[2]

VALID_OBS = {"agent_pos": np.full((1, 5), 0.25, np.float32), "point_cloud": np.zeros((1, 16, 3), np.float32)}


@pytest.fixture(scope="module")
def served():
    """One server and one wire client for the whole module (hypothesis calls the test many times)."""
    from tests.client.loopback import free_port

    from koopmanflow.protocol.session import open_session
    from koopmanflow.protocol import TransportSettings
    from koopmanflow.server.policy_server import PolicyServer

    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(TransportSettings(listen=[ep]))
    server = PolicyServer(DummyPolicy(), session).start()
    client = WireClient(ep)
    yield server, client, ep
    client.close()
    server.stop()
    session.close()


def one_coded_reply(server, client, payload: bytes) -> str:
    verdict = fuzz.classify(client.query(server.act_key, payload, timeout=5.0))
    assert verdict == "ok" or verdict in fuzz.CODES, verdict
    return verdict


def still_serving(server, client) -> None:
    rep = client.act(server.replica, "kf/dummy", VALID_OBS, step=0, rid=9)
    assert rep["type"] == "act_reply" and rep["id"] == 9 and float(rep["actions"][0, 0]) == pytest.approx(0.25)


def test_the_wire_client_needs_nothing_of_this_package(served):
    server, _, ep = served
    code = ("import sys; import numpy as np; from tests.reliability.wire_client import WireClient\n"
            f"c = WireClient({ep!r}); m = c.meta('kf/*')\n"
            "assert [x['policy']['name'] for x in m] == ['dummy'], m\n"
            "r = c.act(m[0]['replica'], 'kf/dummy', {'agent_pos': np.ones((1, 5), np.float32), "
            "'point_cloud': np.zeros((1, 16, 3), np.float32)}, step=0, rid='x')\n"
            "assert r['type'] == 'act_reply' and r['id'] == 'x' and r['actions'].shape == (8, 3), r\n"
            "bad = c.act(m[0]['replica'], 'kf/dummy', {'agent_pos': np.ones((1, 4), np.float32)}, step=0, rid=3)\n"
            "assert bad['type'] == 'error' and bad['code'] == 'bad_shape' and bad['id'] == 3, bad\n"
            "assert not [k for k in sys.modules if k.startswith('koopmanflow')]\n"
            "c.close(); print('WIRE-OK')")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "WIRE-OK" in run.stdout, run.stdout + run.stderr


def test_two_thousand_mutated_requests_each_get_one_coded_reply(served):
    server, client, _ = served
    meta = client.meta("kf/dummy")[0]
    rng = np.random.default_rng(123)
    seen = {}
    for j in range(2000):
        v = one_coded_reply(server, client, fuzz.fuzzed(rng, meta, j))
        seen[v] = seen.get(v, 0) + 1
    assert seen.get("ok", 0) > 100 and seen.get("bad_request", 0) > 500 and seen.get("bad_shape", 0) > 10, seen
    still_serving(server, client)


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=200) | st.binary(max_size=64),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)
FIELDS = ["v", "type", "id", "obs", "step", "episode", "nfe", "seed", "recording", "rec_step"]


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.dictionaries(st.sampled_from(FIELDS), json_like, max_size=10), st.booleans())
def test_any_structure_in_any_field_gets_one_coded_reply(served, fields, base):
    server, client, _ = served
    msg = {"v": 1, "type": "act", "id": 1, "step": 0, "obs": VALID_OBS} if base else {}
    msg.update(fields)
    one_coded_reply(server, client, pack(msg))


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_any_bytes_get_one_coded_reply(served, data):
    server, client, _ = served
    valid = bytearray(msgpack.packb({"v": 1, "type": "act", "id": 1, "step": 0, "obs": {}}, use_bin_type=True)
                      if data.draw(st.booleans()) else pack({"v": 1, "type": "act", "id": 1, "step": 0, "obs": VALID_OBS}))
    for _ in range(data.draw(st.integers(0, 4))):
        i = data.draw(st.integers(0, len(valid) - 1))
        valid[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(valid)))
    tail = data.draw(st.binary(max_size=16))
    one_coded_reply(server, client, bytes(valid[:cut]) + tail)


def test_after_the_fuzzing_the_server_still_serves(served):
    server, client, _ = served
    still_serving(server, client)
    assert server.stats.snapshot()["errors"]["internal"] == 0
