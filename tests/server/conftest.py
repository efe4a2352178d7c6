"""Fixtures: a PolicyServer over the DummyPolicy (tests/client/dummy_server.py) on a free loopback port."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "client"))

from dummy_server import DummyPolicy  # noqa: E402
from loopback import free_port  # noqa: E402

from koopmanflow.protocol.session import open_session  # noqa: E402
from koopmanflow.protocol import TransportSettings  # noqa: E402
from koopmanflow.server.policy_server import PolicyServer, ServerConfig  # noqa: E402


@pytest.fixture
def serve_dummy():
    """serve_dummy(policy=None, **ServerConfig kwargs) -> (server, endpoint); all stopped at teardown."""
    opened = []

    def start(policy=None, **cfg):
        ep = f"tcp/127.0.0.1:{free_port()}"
        session = open_session(TransportSettings(listen=[ep]))
        server = PolicyServer(policy or DummyPolicy(), session, ServerConfig(**cfg)).start()
        opened.append((server, session))
        return server, ep

    yield start
    for server, session in opened:
        server.stop()
        session.close()


@pytest.fixture
def client_session():
    """client_session(endpoint) -> a zenoh session connected to it (closed at teardown)."""
    opened = []

    def make(ep):
        s = open_session(TransportSettings(connect=[ep], listen=[]))
        opened.append(s)
        return s

    yield make
    for s in opened:
        s.close()
