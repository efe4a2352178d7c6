"""Reload without downtime: a served checkpoint is swapped on a reload request (with the admin token) or
on SIGHUP while clients keep asking; no request is dropped, replies and meta name the checkpoint that
made them, and a checkpoint with another spec is refused while the old one serves on."""

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from tests.client.loopback import free_port

pytest.importorskip("torch")

from koopmanflow.client import PolicyClient  # noqa: E402
from koopmanflow.client.admin import live_replicas, reload_replica  # noqa: E402
from koopmanflow.client.chunk import PolicyError  # noqa: E402
from koopmanflow.protocol.session import open_session  # noqa: E402
from koopmanflow.policy.runtime import make_random_checkpoint  # noqa: E402
from koopmanflow.protocol import TransportSettings  # noqa: E402
from koopmanflow.server.local_policy import checkpoint_id  # noqa: E402
from koopmanflow.server.policy_server import ServerConfig  # noqa: E402
from koopmanflow.server.serve import ServeArgs, serve  # noqa: E402

SPEC = {"agent_pos": {"shape": [5], "dtype": "float32"}}
TOKEN = "s3cret-token"


def _ckpt(path, seed, spec=SPEC, action_dim=3):
    return make_random_checkpoint(path, spec, action_dim, name="swap", seed=seed)


def _cid(path) -> str:
    import json
    return checkpoint_id(json.loads((Path(path) / "config.json").read_text()))


@pytest.fixture
def running(tmp_path):
    a, b = _ckpt(tmp_path / "a", 0), _ckpt(tmp_path / "b", 1)
    other = _ckpt(tmp_path / "other", 2, spec={"agent_pos": {"shape": [6], "dtype": "float32"}})
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop, ready, hup, box = threading.Event(), threading.Event(), threading.Event(), {}
    args = ServeArgs(ckpt=str(a), listen=[ep], threads=1, server=ServerConfig(admin_token=TOKEN, max_batch=4))
    th = threading.Thread(target=lambda: box.update(final=serve(args, stop, on_ready=lambda s: (box.update(srv=s),
                                                                                                ready.set()), reload=hup)))
    th.start()
    assert ready.wait(60)
    yield box["srv"], ep, {"a": a, "b": b, "other": other}, hup
    stop.set()
    th.join(30)


def test_reload_under_load_drops_nothing_and_names_the_checkpoint(running):
    srv, ep, ck, _ = running
    id_a, id_b = _cid(ck["a"]), _cid(ck["b"])
    assert id_a != id_b and srv.checkpoint == id_a and srv.meta.extra["checkpoint"] == id_a
    settings = TransportSettings(connect=[ep], listen=[])
    clients = [PolicyClient.connect("kf/swap", settings=settings, timeout=5.0, retries=0) for _ in range(4)]
    seen, errors, going = [], [], threading.Event()
    going.set()

    def hammer(c, i):
        k = 0
        while going.is_set():
            try:
                ch = c.act({"agent_pos": np.full((2, 5), 0.1 * i, np.float32)}, step=k, seed=k)
                seen.append((time.monotonic(), ch.checkpoint))
            except Exception as e:  # noqa: BLE001 - any failure is a dropped request
                errors.append(repr(e))
            k += 1

    ts = [threading.Thread(target=hammer, args=(c, i)) for i, c in enumerate(clients)]
    [t.start() for t in ts]
    time.sleep(0.5)
    session = open_session(settings)
    try:
        keys = srv.keys
        assert live_replicas(session, keys) == [srv.replica]
        with pytest.raises(PolicyError) as e:
            reload_replica(session, keys, srv.replica, "wrong", str(ck["b"]))
        assert e.value.code == "unauthorized"
        t_swap = time.monotonic()
        rep = reload_replica(session, keys, srv.replica, TOKEN, str(ck["b"]))
        assert rep.previous == id_a and rep.checkpoint == id_b
        time.sleep(0.5)
        with pytest.raises(PolicyError) as e:  # another spec: refused, b serves on
            reload_replica(session, keys, srv.replica, TOKEN, str(ck["other"]))
        assert e.value.code == "reload_failed" and "obs_spec" in e.value.message and id_b in e.value.message
        with pytest.raises(PolicyError) as e:
            reload_replica(session, keys, srv.replica, TOKEN, "/nonexistent/ckpt")
        assert e.value.code == "reload_failed"
        time.sleep(0.3)
    finally:
        going.clear()
        [t.join(30) for t in ts]
        session.close()
    for c in clients:
        assert c.meta.extra.get("checkpoint") == id_a  # what it connected to
        c.close()
    assert not errors, errors[:3]
    names = [n for _, n in seen]
    assert set(names) == {id_a, id_b} and len(names) > 50
    assert all(n == id_a for t, n in seen if t < t_swap)  # nothing from b before the swap was asked
    assert names[-1] == id_b and srv.checkpoint == id_b
    assert srv.stats.snapshot()["errors"]["internal"] == 0


def test_sighup_reloads_the_ckpt_path_again(running):
    srv, ep, ck, hup = running
    id_a, id_b = _cid(ck["a"]), _cid(ck["b"])
    shutil.rmtree(ck["a"])
    shutil.copytree(ck["b"], ck["a"])  # the file at --ckpt replaced, as a deploy would
    hup.set()
    deadline = time.monotonic() + 30
    while srv.checkpoint != id_b and time.monotonic() < deadline:
        time.sleep(0.05)
    assert srv.checkpoint == id_b and id_a != id_b


def test_kf_serve_process_reloads_on_sighup(tmp_path):
    a, b = _ckpt(tmp_path / "a", 0), _ckpt(tmp_path / "b", 1)
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, RERUN_ANALYTICS="false")
    p = subprocess.Popen([sys.executable, "-m", "koopmanflow.server.serve", "--ckpt", str(a), "--listen", ep,
                          "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        lines = []
        for line in p.stdout:
            lines.append(line)
            if "serving" in line:
                break
        assert f"checkpoint {_cid(a)}" in lines[-1], lines
        shutil.rmtree(a)
        shutil.copytree(b, a)
        p.send_signal(signal.SIGHUP)
        for line in p.stdout:
            lines.append(line)
            if "reloaded" in line or "failed" in line:
                break
        assert f"now {_cid(b)}" in lines[-1], lines
        with PolicyClient.connect("kf/swap", settings=TransportSettings(connect=[ep], listen=[]), timeout=5.0) as c:
            assert c.act({"agent_pos": np.zeros((2, 5), np.float32)}).checkpoint == _cid(b)
    finally:
        p.terminate()
        p.wait(30)


def test_kf_reload_command(running, capsys):
    from koopmanflow.client.admin import main
    srv, ep, ck, _ = running
    assert main(["--connect", ep, "--key", "kf/swap", "--token", "nope", "--ckpt", str(ck["b"])]) == 1
    assert "unauthorized" in capsys.readouterr().err
    assert main(["--connect", ep, "--key", "kf/swap", "--token", TOKEN, "--ckpt", str(ck["b"])]) == 0
    out = capsys.readouterr().out
    assert f"{_cid(ck['a'])} -> {_cid(ck['b'])}" in out and srv.replica in out
