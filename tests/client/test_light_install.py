"""The robot-PC install: a fresh venv with the package WITHOUT extras has protocol + client, no torch,
no MuJoCo, no gymnasium, and its client talks to a real server. Needs the package registry at
set-up time (pip fetches numpy, msgpack, eclipse-zenoh); deselect with `-m "not install"`."""

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from tests.client.loopback import endpoint

pytestmark = pytest.mark.install

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = textwrap.dedent("""
    import importlib.util, sys
    import numpy as np
    import koopmanflow.protocol as P
    from koopmanflow.client import PolicyClient
    for heavy in ("torch", "mujoco", "gymnasium", "rerun"):
        assert importlib.util.find_spec(heavy) is None, heavy + " is installed"
    assert not any(m.startswith(("koopmanflow.server", "koopmanflow.policy")) for m in sys.modules)
    c = PolicyClient.connect("kf/dummy", settings=P.TransportSettings(connect=[sys.argv[1]], listen=[]))
    chunk = c.act({"agent_pos": np.full((1, 5), 0.5, np.float32), "point_cloud": np.zeros((1, 16, 3), np.float32)})
    print("LIGHT-OK", chunk.actions.shape, float(chunk.actions[0, 0]))
    c.close()
""")


def test_install_without_extras_imports_client_and_protocol_only(tmp_path):
    from tests.client.dummy_server import DummyPolicy

    from koopmanflow.protocol.session import open_session
    from koopmanflow.protocol import TransportSettings
    from koopmanflow.server.policy_server import PolicyServer

    src = tmp_path / "src"  # a copy, so the build leaves nothing behind in the checkout
    ignore = shutil.ignore_patterns(".git", ".hypothesis", ".pytest_cache", "__pycache__", "*.egg-info", ".venv", "build", "runs", "data", "results", "docs")
    shutil.copytree(ROOT, src, ignore=ignore, dirs_exist_ok=True)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", str(src)], capture_output=True, text=True,
                         timeout=240)
    assert pip.returncode == 0, pip.stdout + pip.stderr
    ep = endpoint()
    session = open_session(TransportSettings(listen=[ep]))
    try:
        with PolicyServer(DummyPolicy(), session):
            run = subprocess.run([str(venv / "bin" / "python"), "-c", SCRIPT, ep], capture_output=True, text=True,
                                 timeout=60, cwd=tmp_path)
    finally:
        session.close()
    assert run.returncode == 0 and "LIGHT-OK (8, 3) 0.5" in run.stdout, run.stdout + run.stderr
