"""kf-serve's openpi websocket endpoint (server/openpi_ws.py, openpi_codec.py, openpi_keys.py).

- unit level: the msgpack-numpy codec (openpi's format) round-trips and refuses object / unknown dtypes;
  the key-mapping rule; a wrong shape or dtype is a clear error;
- the endpoint over a real websocket (websockets' own sync client and this codec) in front of a
  PolicyServer of the DummyPolicy: api key, errors that keep the connection, the shared worker;
- end to end with the REAL openpi-client 0.1.2 (marked `install`: it builds a venv once and caches it
  under pytest's cache dir, and skips when pip cannot reach the package registry): kf-serve's `serve()`
  with --openpi-port, an unmodified WebsocketClientPolicy gets (4, 3) chunks equal to what PolicyClient
  gets over Zenoh with the same seed; a wrong api key is refused; a bad shape is a clear error.
Everything listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading

import msgpack
import numpy as np
import pytest
from tests.client.dummy_server import DummyPolicy, dummy_obs
from tests.client.loopback import free_port

from koopmanflow.protocol import ALLOWED_DTYPES, BAD_REQUEST, BAD_SHAPE, ArraySpec, PolicyMetadata, ProtocolError
from koopmanflow.server.openpi_codec import packb, unpackb
from koopmanflow.server.openpi_keys import map_observation, spec_key_for
from koopmanflow.server.openpi_ws import OpenpiEndpoint

OPENPI_CLIENT = "openpi-client==0.1.2"


# ---------------------------------------------------------------------------------------------- codec
def _openpi_array(dtype: str, shape, data: bytes) -> bytes:
    """An array map as openpi's msgpack_numpy.pack_array writes it (built by hand: any dtype string)."""
    return msgpack.packb({"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}},
                         use_bin_type=True)


@pytest.mark.parametrize("dtype", ALLOWED_DTYPES)
def test_codec_round_trips_every_allowed_dtype(dtype):
    a = (np.arange(24) % 2 if dtype == "bool" else np.arange(24)).astype(dtype).reshape(2, 3, 4)
    msg = {"a": a, "empty": np.zeros((0, 3), dtype), "zero_d": np.array(1, dtype), "scalar": a.reshape(-1)[1],
           "text": "pick up the bucket", "nested": {"list": [1, 2.5, None], "bytes": b"\x00\x01"}}
    out = unpackb(packb(msg))
    for k in ("a", "empty", "zero_d"):
        assert out[k].dtype == np.dtype(dtype) and out[k].shape == msg[k].shape and np.array_equal(out[k], msg[k])
    # a numpy scalar comes back as one (np.float64 is a Python float, which msgpack writes as a float, as openpi's does)
    assert out["scalar"] == msg["scalar"] and type(out["scalar"]) is (float if dtype == "float64" else type(msg["scalar"]))
    assert out["text"] == msg["text"] and out["nested"] == msg["nested"]
    # the wire is openpi's: an ndarray is a map with byte-string keys and the numpy dtype string
    raw = msgpack.unpackb(packb({"a": a}), raw=False)["a"]
    assert raw == {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": [2, 3, 4]}


@pytest.mark.parametrize("dtype", ["|O", "|O8", "<c8", "<c16", "|V4", "<U1", "|S1", "<M8[s]", ">f4",
                                   "[('a', '<f4')]", "float32", 10, None])
def test_codec_refuses_object_and_unknown_dtypes(dtype):
    with pytest.raises(ProtocolError) as e:
        unpackb(_openpi_array(dtype, [1], b"\x00" * 8))
    assert e.value.code == BAD_REQUEST and "not allowed" in e.value.message and "never read" in e.value.message
    scalar = msgpack.packb({b"__npgeneric__": True, b"data": 1, b"dtype": dtype}, use_bin_type=True)
    with pytest.raises(ProtocolError):
        unpackb(scalar)


def test_codec_refuses_to_write_object_arrays_and_malformed_input():
    for bad in (np.array([{"a": 1}], dtype=object), np.array(["s"]), np.zeros(2, np.complex64), object()):
        with pytest.raises(ProtocolError) as e:
            packb({"x": bad})
        assert e.value.code == BAD_REQUEST
    cases = [_openpi_array("<f4", [2], b"\x00" * 4),  # data shorter than the shape says
             _openpi_array("<f4", [-1], b""), _openpi_array("<f4", "12", b""),
             msgpack.packb({"x": msgpack.ExtType(1, b"\x00")}), b"\xc1", packb({"a": 1}) + b"\x00", b""]
    for buf in cases:
        with pytest.raises(ProtocolError) as e:
            unpackb(buf)
        assert e.value.code == BAD_REQUEST, buf
    with pytest.raises(ProtocolError) as e:
        unpackb(packb({"a": np.zeros(100, np.float32)}), max_bytes=100)
    assert e.value.code == "too_large"


# ---------------------------------------------------------------------------------------------- key mapping
META = PolicyMetadata(name="m", obs_spec={"agent_pos": ArraySpec((5,)), "point_cloud": ArraySpec((16, 3))},
                      action_dim=3, horizon=4, n_obs_steps=2)


def test_key_mapping_rule():
    spec = META.obs_spec
    for key, want in [("agent_pos", "agent_pos"), ("observation/agent_pos", "agent_pos"),
                      ("observation.point_cloud", "point_cloud"), ("state", "agent_pos"),
                      ("observation/state", "agent_pos"), ("observation.state", "agent_pos"),
                      ("observation/image", None), ("prompt", None), ("obs/agent_pos", None),
                      ("observation/observation/agent_pos", None), ("Agent_Pos", None)]:
        assert spec_key_for(key, spec) == want, key
    # a spec that has its own `state` keeps it; `state` names agent_pos only when the spec has agent_pos
    assert spec_key_for("observation/state", {"state": 0, "agent_pos": 0}) == "state"
    assert spec_key_for("state", {"point_cloud": 0}) is None
    obs, fields, ignored = map_observation(
        {"observation/state": np.zeros((2, 5), np.float32), "point_cloud": np.zeros((2, 16, 3), np.float32),
         "prompt": "pick", "observation/image": np.zeros((2, 2, 3), np.uint8), "seed": np.int64(7), "nfe": 2,
         "step": 3}, META)
    assert sorted(obs) == ["agent_pos", "point_cloud"] and fields == {"seed": 7, "nfe": 2, "step": 3}
    assert ignored == ["prompt", "observation/image"]


def _err(msg, meta=META) -> ProtocolError:
    with pytest.raises(ProtocolError) as e:
        map_observation(msg, meta)
    return e.value


def test_wrong_shape_dtype_or_missing_key_is_a_clear_error():
    pc = np.zeros((2, 16, 3), np.float32)
    e = _err({"observation/state": np.zeros((3, 5), np.float32), "point_cloud": pc})
    assert e.code == BAD_SHAPE
    assert "'observation/state' (the policy's 'agent_pos') has shape [3, 5], expected float32 of shape [2, 5]" in e.message
    e = _err({"state": np.zeros((2, 5), np.float64), "point_cloud": pc})
    assert e.code == BAD_SHAPE and "dtype float64" in e.message and ".astype(np.float32)" in e.message
    e = _err({"observation/agent_po": np.zeros((2, 5), np.float32), "point_cloud": pc})  # a typo: missing
    assert e.code == BAD_SHAPE and "missing observation 'agent_pos'" in e.message
    assert "observation/state" in e.message and "ignored ['observation/agent_po']" in e.message
    e = _err({"state": np.zeros((2, 5), np.float32), "agent_pos": np.zeros((2, 5), np.float32), "point_cloud": pc})
    assert e.code == BAD_SHAPE and "both name" in e.message
    e = _err({"state": [0.0] * 5, "point_cloud": pc})
    assert e.code == BAD_SHAPE and "must be a numpy array, got list" in e.message
    for bad in ({"nfe": 0}, {"nfe": 65}, {"seed": -1}, {"step": 1.5}, {"seed": True}, {"nfe": "2"}):
        e = _err({"state": np.zeros((2, 5), np.float32), "point_cloud": pc, **bad})
        assert e.code == BAD_REQUEST and f"field {next(iter(bad))!r}" in e.message
    assert _err([1, 2]).code == BAD_REQUEST
    single = PolicyMetadata(name="s", obs_spec={"agent_pos": ArraySpec((5,))}, action_dim=3, horizon=4)
    assert map_observation({"state": np.zeros(5, np.float32)}, single)[0]["agent_pos"].shape == (5,)


# ---------------------------------------------------------------------------------------------- endpoint (dummy)
@pytest.fixture
def dummy_endpoint(serve_dummy):
    """(server, ws url) of an OpenpiEndpoint with api key 'k' in front of a PolicyServer(DummyPolicy())."""
    pytest.importorskip("websockets")
    server, _ = serve_dummy(DummyPolicy(), max_batch=16)
    ep = OpenpiEndpoint(server, host="127.0.0.1", port=0, api_key="k").start()
    yield server, ep
    ep.stop()


def _connect(url, key="k"):
    from websockets.sync.client import connect
    return connect(url, compression=None, additional_headers={"Authorization": f"Api-Key {key}"} if key else None,
                   open_timeout=10)


def test_endpoint_serves_through_the_policy_servers_worker(dummy_endpoint):
    from websockets.exceptions import InvalidStatus
    server, ep = dummy_endpoint
    assert ep.url.startswith("ws://127.0.0.1:")
    with _connect(ep.url) as ws:
        meta = unpackb(ws.recv(10))
        assert meta["horizon"] == 8 and meta["action_dim"] == 3 and meta["replica"] == server.replica
        assert meta["obs_spec"] == {"agent_pos": {"shape": [5], "dtype": "float32"},
                                    "point_cloud": {"shape": [16, 3], "dtype": "float32"}}
        assert "observation/state" in meta["observation_keys"]["agent_pos"]
        obs = {"observation/state": dummy_obs(0.5)["agent_pos"], "observation/point_cloud": dummy_obs(0.5)["point_cloud"],
               "prompt": "x"}
        ws.send(packb(obs))
        rep = unpackb(ws.recv(10))
        assert rep["actions"].shape == (8, 3) and rep["actions"].dtype == np.float32
        assert np.allclose(rep["actions"][:, 0], 0.5 + 0.01 * np.arange(8))
        assert rep["energy_inv"].shape == rep["energy_var"].shape == (8,)
        assert set(rep["server_timing"]) == {"infer_ms", "queue_ms", "total_ms"} and rep["ignored_keys"] == ["prompt"]
        # a bad shape: a text frame with the code and what was expected; the connection serves on
        ws.send(packb({**obs, "observation/state": np.zeros((2, 5), np.float32)}))
        err = ws.recv(10)
        assert isinstance(err, str) and err.startswith("[bad_shape]") and "expected float32 of shape [1, 5]" in err
        ws.send(packb({**obs, "observation/state": np.full((1, 5), np.nan, np.float32)}))  # refused by the worker
        assert ws.recv(10).startswith("[non_finite]")
        ws.send("not binary")
        assert ws.recv(10).startswith("[bad_request]")
        ws.send(b"\xc1garbage")
        assert ws.recv(10).startswith("[bad_request]")
        ws.send(packb({**obs, "nfe": 3}))
        rep = unpackb(ws.recv(10))
        assert rep["nfe"] == 3 and "prev_total_ms" in rep["server_timing"]
    snap = server.stats.snapshot()
    assert snap["received"] == 6 and snap["ok"] == 2 and sum(snap["errors"].values()) == 4
    import urllib.request
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never through an http_proxy
    with direct.open(f"http://127.0.0.1:{ep.port}/healthz", timeout=10) as r:  # no key needed
        assert r.status == 200 and r.read() == b"OK\n"
    for key in ("wrong", None):
        with pytest.raises(InvalidStatus) as e:
            _connect(ep.url, key)
        assert e.value.response.status_code == 401
        assert (b"wrong api key" if key else b"needs an api key") in e.value.response.body


def test_endpoint_bounds_message_size_and_refuses_bad_ports(dummy_endpoint):
    server, ep = dummy_endpoint
    assert ep.max_size == 4 * server.limits.max_message_bytes
    with _connect(ep.url) as ws:
        ws.recv(10)
        ws.send(packb({"image": np.zeros(ep.max_size + 1, np.uint8)}))
        from websockets.exceptions import ConnectionClosed
        with pytest.raises(ConnectionClosed) as e:
            ws.recv(10)
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big
    with pytest.raises(RuntimeError, match="cannot listen"):
        OpenpiEndpoint(server, port=ep.port).start()  # in use
    with pytest.raises(ValueError):
        OpenpiEndpoint(server, port=70000)


# ---------------------------------------------------------------------------------------------- the real openpi-client
CLIENT_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    port = int(sys.argv[1])
    out = {}
    p = WebsocketClientPolicy(host="127.0.0.1", port=port, api_key="k")
    md = p.get_server_metadata()
    out["meta"] = {k: md[k] for k in ("name", "horizon", "action_dim", "n_obs_steps", "obs_spec", "checkpoint")}
    r = p.infer({"observation/state": np.zeros((2, 5), np.float32)})
    out["shape"], out["finite"] = list(r["actions"].shape), bool(np.isfinite(r["actions"]).all())
    out["dtype"], out["timing"] = str(r["actions"].dtype), sorted(r["server_timing"])
    r = p.infer({"observation/state": np.full((2, 5), 0.25, np.float32), "seed": 7, "prompt": "pick"})
    out["seeded"], out["ignored"] = r["actions"].tolist(), r["ignored_keys"]
    try:
        p.infer({"observation/state": np.zeros((3, 5), np.float32)})
        out["bad_shape"] = "no error"
    except RuntimeError as e:
        out["bad_shape"] = str(e)
    out["after_error"] = list(p.infer({"state": np.zeros((2, 5), np.float32)})["actions"].shape)
    for name, key in (("wrong_key", "wrong"), ("no_key", None)):
        try:
            WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
            out[name] = "connected"
        except Exception as e:
            resp = getattr(e, "response", None)
            out[name] = type(e).__name__ + ": " + str(e) + " | " + (resp.body.decode() if resp is not None else "")
    print("OPENPI " + json.dumps(out))
""")


@pytest.fixture(scope="session")
def openpi_python(request, tmp_path_factory):
    """The python of a venv with the real openpi-client, made once and cached in pytest's cache dir
    (.pytest_cache/d/; a temp dir when the cache plugin is off)."""
    cache = getattr(request.config, "cache", None)
    venv = cache.mkdir("openpi-client-0.1.2-venv") if cache is not None else tmp_path_factory.mktemp("openpi-venv")
    py = venv / "bin" / "python"
    stamp = venv / ".kf-ready"
    probe = [str(py), "-c", "import openpi_client.websocket_client_policy, numpy"]
    if stamp.exists() and py.exists() and subprocess.run(probe, capture_output=True, timeout=120).returncode == 0:
        return py
    subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True, timeout=300)
    # numpy<2: openpi-client 0.1.2 pins it; typing_extensions: its websocket_client_policy imports it but the
    # 0.1.2 wheel does not declare it
    pip = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "--disable-pip-version-check", OPENPI_CLIENT,
                          "numpy<2", "typing_extensions"], capture_output=True, text=True, timeout=600)
    if pip.returncode != 0:
        pytest.skip(f"could not pip install {OPENPI_CLIENT} (is the package registry reachable?): "
                    f"{(pip.stdout + pip.stderr).strip()[-600:]}")
    ok = subprocess.run(probe, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, f"{OPENPI_CLIENT} installed but does not import:\n{ok.stderr}"
    stamp.write_text(OPENPI_CLIENT + "\n")
    return py


@pytest.fixture(scope="module")
def kf_serve_openpi(tmp_path_factory):
    """kf-serve's serve() on a tiny random checkpoint, Zenoh and openpi both on 127.0.0.1."""
    pytest.importorskip("torch")
    from koopmanflow.policy.runtime import make_random_checkpoint
    from koopmanflow.server.serve import ServeArgs, serve

    ckpt = make_random_checkpoint(tmp_path_factory.mktemp("openpi") / "pi", {"agent_pos": {"shape": [5], "dtype": "float32"}},
                                  3, name="pi")
    zport, oport = free_port(), free_port()
    args = ServeArgs(ckpt=str(ckpt), listen=[f"tcp/127.0.0.1:{zport}"], openpi_port=oport, openpi_api_key="k",
                     threads=1)
    assert ServeArgs(ckpt="x").openpi_host == "127.0.0.1"  # the default keeps to loopback
    ready, stop, box = threading.Event(), threading.Event(), {}

    def run():
        try:
            box["final"] = serve(args, stop, on_ready=lambda s: (box.update(srv=s), ready.set()))
        except BaseException as e:
            box["error"] = e
            ready.set()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert ready.wait(120) and "error" not in box, box.get("error")
    yield box["srv"], f"tcp/127.0.0.1:{zport}", oport
    stop.set()
    th.join(30)
    assert not th.is_alive() and "final" in box


@pytest.mark.install
def test_unmodified_openpi_client_gets_chunks(openpi_python, kf_serve_openpi):
    from koopmanflow.client import PolicyClient
    from koopmanflow.protocol import TransportSettings

    srv, zenoh_ep, oport = kf_serve_openpi
    run = subprocess.run([str(openpi_python), "-c", CLIENT_SCRIPT, str(oport)], capture_output=True, text=True,
                         timeout=120)
    line = next((x for x in run.stdout.splitlines() if x.startswith("OPENPI ")), None)
    assert run.returncode == 0 and line, run.stdout + run.stderr
    out = json.loads(line[len("OPENPI "):])
    assert out["meta"]["name"] == "pi" and out["meta"]["horizon"] == 4 and out["meta"]["action_dim"] == 3
    assert out["meta"]["obs_spec"] == {"agent_pos": {"shape": [5], "dtype": "float32"}}
    assert out["meta"]["checkpoint"] == srv.checkpoint and out["meta"]["checkpoint"].startswith("pi@")
    assert out["shape"] == [4, 3] and out["finite"] and out["dtype"] == "float32"
    assert {"infer_ms", "queue_ms", "total_ms"} <= set(out["timing"])
    assert out["ignored"] == ["prompt"] and out["after_error"] == [4, 3]
    assert "Error in inference server" in out["bad_shape"] and "[bad_shape]" in out["bad_shape"]
    assert "has shape [3, 5], expected float32 of shape [2, 5]" in out["bad_shape"]
    assert "401" in out["wrong_key"] and "wrong api key" in out["wrong_key"]
    assert "401" in out["no_key"] and "needs an api key" in out["no_key"]
    # the same request over Zenoh with the same seed: the same chunk, bit for bit
    with PolicyClient.connect("kf/pi", settings=TransportSettings(connect=[zenoh_ep], listen=[]), timeout=10.0) as c:
        ch = c.act({"agent_pos": np.full((2, 5), 0.25, np.float32)}, seed=7)
    assert np.array_equal(np.asarray(out["seeded"], np.float32), ch.actions)
    snap = srv.stats.snapshot()
    assert snap["ok"] == 4 and snap["errors"].get("bad_shape") == 1
