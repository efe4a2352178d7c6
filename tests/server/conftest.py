"""Fixtures: a PolicyServer over the DummyPolicy (tests/client/dummy_server.py) on a free loopback port."""

import pytest

from tests.client.dummy_server import DummyPolicy
from tests.client.loopback import free_port

from koopmanflow.protocol.session import open_session
from koopmanflow.protocol import TransportSettings
from koopmanflow.server.policy_server import PolicyServer, ServerConfig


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
