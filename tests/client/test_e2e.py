"""End to end: real kf-serve and kf-client processes on loopback, peer to peer and through kf-router."""

import json
import signal

import pytest
from tests.client.loopback import endpoint

pytest.importorskip("torch")
pytest.importorskip("mujoco")

ENV_ID = "dexart-bucket"
STEPS = 24


def check_summary(path, episodes=2):
    s = json.loads(path.read_text())
    assert s["env"] == ENV_ID and s["policy"] == "tiny-test" and s["episodes"] == episodes
    assert s["episode_lengths"] == [STEPS] * episodes and 0.0 <= s["success_rate"] <= 1.0
    assert s["chunks"] >= episodes * STEPS // 8 and s["holds"] == 0 and s["failures"] == 0
    lat = s["latency_ms"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] < 5000
    return s


def test_kf_serve_and_kf_client_peer_to_peer(procs, tiny_ckpt, tmp_path):
    ep = endpoint()
    server = procs("kf-serve", "--ckpt", tiny_ckpt(ENV_ID), "--listen", ep, "--max-batch", "8")
    server.wait_for("kf-serve: serving")
    assert "tiny-test" in server.output and ep in server.output and "params" in server.output
    client = procs("kf-client", "--env", ENV_ID, "--episodes", "2", "--max-steps", STEPS, "--connect", ep,
                   "--json", tmp_path / "s.json", "--no-progress", "--prefetch", "1")
    assert client.wait(180) == 0, client.output
    assert "success" in client.output and "p99" in client.output
    s = check_summary(tmp_path / "s.json")
    server.stop(signal.SIGINT)  # clean shutdown prints its final count
    assert f"stopped after {s['client']['requests']} requests" in server.output, server.output


def test_through_kf_router_in_client_mode(procs, tiny_ckpt, tmp_path):
    ep = endpoint()
    router = procs("kf-router", "--listen", ep)
    router.wait_for("kf-router: routing")
    server = procs("kf-serve", "--ckpt", tiny_ckpt(ENV_ID), "--mode", "client", "--connect", ep,
                   "--busy-poll")  # the polling worker, in a real process
    server.wait_for("kf-serve: serving")
    assert "busy-poll worker" in server.output
    client = procs("kf-client", "--env", ENV_ID, "--episodes", "1", "--max-steps", STEPS, "--mode", "client",
                   "--connect", ep, "--key", "kf/tiny-test", "--json", tmp_path / "r.json", "--no-progress",
                   "--busy-poll")  # the polling reply wait, through a real process and the router
    assert client.wait(180) == 0, client.output
    check_summary(tmp_path / "r.json", episodes=1)


def test_client_without_server_fails_with_a_clear_message(procs):
    client = procs("kf-client", "--env", ENV_ID, "--connect", endpoint(), "--connect-timeout", "1", "--no-progress")
    assert client.wait(120) == 2
    assert "no policy server answered" in client.output and "kf-serve" in client.output


def test_kf_serve_with_a_missing_checkpoint_says_so(procs, tmp_path):
    server = procs("kf-serve", "--ckpt", tmp_path / "nope", "--listen", endpoint())
    assert server.wait(120) == 2
    assert "kf-serve: error" in server.output and "nope" in server.output


def test_realtime_against_a_slow_kf_serve_keeps_stepping_and_asks_ahead(procs, tiny_ckpt, tmp_path):
    """--realtime at 25 Hz (40 ms a step) against kf-serve with 60 ms of injected inference delay: the
    env keeps its rate, the requests leave two steps or more ahead, and the chunks join without holds
    once the delay is measured."""
    ep = endpoint()
    server = procs("kf-serve", "--ckpt", tiny_ckpt(ENV_ID), "--listen", ep, "--inject-delay-ms", "60:5")
    server.wait_for("kf-serve: serving")
    steps = 60
    client = procs("kf-client", "--env", ENV_ID, "--episodes", "1", "--max-steps", steps, "--connect", ep,
                   "--json", tmp_path / "rt.json", "--no-progress", "--realtime", "--control-hz", "25",
                   "--blend", "weighted_average", "--max-obs-age-ms", "1000")
    assert client.wait(180) == 0, client.output
    s = json.loads((tmp_path / "rt.json").read_text())
    rt = s["realtime"]
    assert rt["control_hz"] == 25 and rt["max_lead_steps"] >= 2  # 60+ ms at 40 ms a step: 2 steps ahead
    assert s["episode_lengths"] == [steps] and s["failures"] == 0
    assert s["holds"] <= 4  # only while the first delays are being measured
    assert s["per_episode"][0]["wall_s"] >= (steps - 1) / 25 * 0.9  # the env kept the clock's rate
    assert s["seam_ratio"] is not None and s["latency_ms"]["p50"] >= 60
