"""--rerun serve: a gRPC proxy and the web viewer, both listening on 127.0.0.1 only, stopped with the server."""

import time
import urllib.request

import numpy as np
import pytest
from tests.client.loopback import free_port

from koopmanflow.protocol import ArraySpec, PolicyMetadata

pytest.importorskip("rerun")

from koopmanflow.telemetry.server import ServerTelemetry  # noqa: E402

META = PolicyMetadata(name="p", obs_spec={"agent_pos": ArraySpec((2,))}, action_dim=2, horizon=4)


def listeners() -> dict[int, str]:
    """port -> local address of every listening TCP socket (IPv4 and IPv6) on this machine."""
    out = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            if f[3] == "0A":  # LISTEN
                addr, port = f[1].rsplit(":", 1)
                out[int(port, 16)] = addr
    return out


def test_serve_binds_loopback_and_stops_with_the_server(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    grpc, web = free_port(), free_port()
    tel = ServerTelemetry(f"serve:{grpc}", META, web_port=web, interval=0.01)
    try:
        assert f"rerun+http://127.0.0.1:{grpc}/proxy" in tel.where and f"http://127.0.0.1:{web}/" in tel.where
        ls = listeners()
        assert ls.get(grpc) == "0100007F" and ls.get(web) == "0100007F"  # 127.0.0.1, not 0.0.0.0
        page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode()
        assert "<html" in page.lower()
        for q in range(5):
            tel.chunk("rec", "r", q * 3, np.arange(4.0), np.ones(4), 1, 1, 0.1, 1.0, 1.2)
        time.sleep(0.2)
    finally:
        summary = tel.close()
    assert summary["logged"] == 5 and summary["recordings"] == 1 and summary["errors"] == 0
    time.sleep(0.2)
    ls = listeners()
    assert grpc not in ls and web not in ls  # the viewer went with the server
