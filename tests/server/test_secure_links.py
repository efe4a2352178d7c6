"""Authenticated and encrypted links on loopback, with the Zenoh config files of docs/zenoh/ (their
certificate and user-file paths pointed at this test's): a client with the right CA or credentials is
served, one without is not, and a TLS server answers nothing in the clear."""

import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from tests.client.loopback import free_port

pytest.importorskip("torch")

from koopmanflow.client import PolicyClient  # noqa: E402
from koopmanflow.client.chunk import HandshakeError  # noqa: E402
from koopmanflow.policy.runtime import make_random_checkpoint  # noqa: E402
from koopmanflow.protocol import TransportSettings  # noqa: E402
from koopmanflow.server.serve import ServeArgs, serve  # noqa: E402

DOCS = Path(__file__).resolve().parents[2] / "docs" / "zenoh"
OBS = {"agent_pos": np.zeros((2, 5), np.float32)}


def _config(name: str, tmp: Path, **replace) -> str:
    """A docs/zenoh file with /etc/koopmanflow/ pointed at ``tmp`` (and strings replaced)."""
    text = (DOCS / name).read_text().replace("/etc/koopmanflow/", f"{tmp}/")
    for a, b in replace.items():
        text = text.replace(a, b)
    out = tmp / name
    out.write_text(text)
    return str(out)


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture
def certs(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: no certificate can be made")
    d = tmp_path / "certs"
    d.mkdir()
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=koopmanflow-test-ca", cwd=d)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr",
             "-subj", "/CN=localhost", cwd=d)
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                               "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "server.pem", "-days", "2", "-extfile", "ext.cnf", cwd=d)
    return tmp_path


def _serving(tmp_path, listen: str, config: str):
    ckpt = make_random_checkpoint(tmp_path / "ckpt", {"agent_pos": {"shape": [5], "dtype": "float32"}}, 3, name="sec")
    stop, ready = threading.Event(), threading.Event()
    args = ServeArgs(ckpt=str(ckpt), listen=[listen], zenoh_config=config, threads=1)
    th = threading.Thread(target=serve, args=(args, stop), kwargs={"on_ready": lambda s: ready.set()})
    th.start()
    assert ready.wait(60)
    return stop, th


def _served(connect: str, config: str | None = None) -> bool:
    try:
        with PolicyClient.connect("kf/sec", settings=TransportSettings(connect=[connect], listen=[], config_file=config),
                                  timeout=3.0, connect_timeout=3.0) as c:
            return c.act(OBS).actions.shape == (4, 3)
    except HandshakeError:
        return False


def test_tls_serves_a_client_with_the_ca_and_nothing_in_the_clear(certs):
    port = free_port()
    stop, th = _serving(certs, f"tls/127.0.0.1:{port}", _config("server-tls.json5", certs))
    try:
        assert _served(f"tls/127.0.0.1:{port}", _config("client-tls.json5", certs))
        assert not _served(f"tcp/127.0.0.1:{port}")  # plain TCP to the TLS port: nothing answers
        other = certs / "other"
        other.mkdir()
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
                 "-subj", "/CN=someone-else", cwd=other)
        wrong_ca = _config("client-tls.json5", certs, **{f"{certs}/certs/ca.pem": f"{other}/ca.pem"})
        assert not _served(f"tls/127.0.0.1:{port}", wrong_ca)  # a server it cannot verify is not talked to
    finally:
        stop.set()
        th.join(30)


def test_user_password_serves_known_users_only(tmp_path):
    (tmp_path / "users.txt").write_text("robot-1:change-me-too\n")
    port = free_port()
    stop, th = _serving(tmp_path, f"tcp/127.0.0.1:{port}", _config("server-usrpwd.json5", tmp_path))
    try:
        ep = f"tcp/127.0.0.1:{port}"
        assert _served(ep, _config("client-usrpwd.json5", tmp_path))
        assert not _served(ep, _config("client-usrpwd.json5", tmp_path, **{"change-me-too": "guessed"}))
        assert not _served(ep)  # no credentials at all
    finally:
        stop.set()
        th.join(30)
