"""Server failures seen from the client: a killed server is held through and resumed; a hung replica
is failed over to the live one within one timeout. Real kf-serve processes, a real env."""

import signal
import time

import pytest
from tests.client.loopback import endpoint

pytest.importorskip("torch")
pytest.importorskip("mujoco")

from koopmanflow.client import PolicyClient  # noqa: E402
from koopmanflow.protocol import TransportSettings  # noqa: E402

ENV_ID = "metaworld-reach"
TIMEOUT = 0.5


def serve(procs, ckpt, ep, replica, *extra):
    p = procs("kf-serve", "--ckpt", ckpt, "--listen", ep, "--replica", replica, *extra)
    return p


def test_killed_server_is_held_through_and_resumed_when_back(procs, tiny_ckpt):
    from koopmanflow.client.gym_wrapper import PolicyEnv
    from koopmanflow.envs import make_env

    ckpt, ep = tiny_ckpt(ENV_ID), endpoint()
    first = serve(procs, ckpt, ep, "first")
    first.wait_for("kf-serve: serving")
    client = PolicyClient.connect("kf/tiny-test", settings=TransportSettings(connect=[ep], listen=[]),
                                  timeout=TIMEOUT, retries=0)
    env = PolicyEnv(make_env(ENV_ID), client, timeout=TIMEOUT)
    try:
        env.reset(seed=0)
        for _ in range(6):
            _, _, _, _, info = env.step()
            assert not info["policy"]["held"]
        first.stop(signal.SIGKILL)
        t_kill = time.monotonic()
        held_at = None
        for _ in range(10):  # the plan may still cover a step or two; then the watchdog holds
            _, _, _, _, info = env.step()
            if info["policy"]["held"]:
                held_at = time.monotonic()
                break
        assert held_at is not None and held_at - t_kill < 2 * TIMEOUT + 0.5, "no hold within the timeout"
        held_action = info["policy"]["action"]
        second = serve(procs, ckpt, ep, "second")
        resumed = None
        t_restart = time.monotonic()
        while time.monotonic() - t_restart < 60:
            _, _, _, _, info = env.step()
            if not info["policy"]["held"]:
                resumed = time.monotonic()
                break
            assert (info["policy"]["action"] == held_action).all()  # holds the last safe action
        assert resumed is not None, f"never resumed:\n{second.output}"
        assert "serving" in second.output
        assert env.executor.stats.holds >= 1 and env.executor.stats.failures >= 1
        assert client.live_replicas() == ["second"]
    finally:
        env.close()
        client.close()


def test_fails_over_from_a_hung_replica_within_one_timeout(procs, tiny_ckpt):
    import numpy as np

    ckpt, ep_a, ep_b = tiny_ckpt(ENV_ID), endpoint(), endpoint()
    a = serve(procs, ckpt, ep_a, "a")
    b = serve(procs, ckpt, ep_b, "b", "--connect", ep_a)
    a.wait_for("kf-serve: serving")
    b.wait_for("kf-serve: serving")
    client = PolicyClient.connect("kf/tiny-test", settings=TransportSettings(connect=[ep_a, ep_b], listen=[]),
                                  timeout=TIMEOUT, retries=1)
    try:
        t0 = time.monotonic()
        while client.live_replicas() != ["a", "b"]:
            assert time.monotonic() - t0 < 10, client.live_replicas()
            time.sleep(0.05)
        md = client.metadata
        obs = {k: np.zeros((md.n_obs_steps, *s.shape), np.float32) for k, s in md.obs_spec.items()}
        first = client.act(obs)
        used = first.replica
        hung = {"a": a, "b": b}[used]
        hung.p.send_signal(signal.SIGSTOP)  # alive (its liveliness token stays) but silent
        try:
            t = time.monotonic()
            chunk = client.act(obs)
            took = time.monotonic() - t
            assert chunk.replica != used and chunk.failovers == 1 and chunk.attempts == 2
            assert took < TIMEOUT + 0.4, f"failover took {took:.2f} s"
            assert client.act(obs).replica == chunk.replica  # sticks with the live one
            assert client.counters["failovers"] == 1
        finally:
            hung.p.send_signal(signal.SIGCONT)
    finally:
        client.close()
