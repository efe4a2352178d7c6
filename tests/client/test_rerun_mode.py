"""The --rerun flag, the logger thread that never blocks its caller, analytics off, and no rerun import
in the client unless telemetry is switched on."""

import json
import subprocess
import sys
import threading
import time

import pytest

from koopmanflow.telemetry.rerun_io import LogWorker, RerunMode, disable_analytics, parse_rerun_mode


@pytest.mark.parametrize("text, expected", [
    (None, RerunMode("off")), ("off", RerunMode("off")), ("spawn", RerunMode("spawn")),
    ("serve", RerunMode("serve", port=9876)), ("serve:19000", RerunMode("serve", port=19000)),
    ("connect", RerunMode("connect", url="rerun+http://127.0.0.1:9876/proxy")),
    ("connect:rerun+http://10.0.0.5:9876/proxy", RerunMode("connect", url="rerun+http://10.0.0.5:9876/proxy")),
    ("save:runs/x.rrd", RerunMode("save", path="runs/x.rrd")),
])
def test_modes_parse(text, expected):
    m = parse_rerun_mode(text)
    assert m == expected and m.on == (expected.kind != "off")
    assert parse_rerun_mode(str(m)) == m  # str() gives the flag back


@pytest.mark.parametrize("text, says", [
    ("serve:abc", "port"), ("serve:70000", "port"), ("connect:http://x:1/proxy", "rerun+http"),
    ("connect:rerun+http://x:1/other", "/proxy"), ("save:x.txt", ".rrd"), ("save:", ".rrd"), ("viewer", "one of"),
])
def test_bad_modes_say_what_is_expected(text, says):
    with pytest.raises(ValueError, match="--rerun") as e:
        parse_rerun_mode(text)
    assert says in str(e.value)


def test_client_modules_do_not_import_rerun():
    code = ("import sys, koopmanflow.client, koopmanflow.telemetry.client, koopmanflow.client.cli, "
            "koopmanflow.client.runner, koopmanflow.client.gym_wrapper; "
            "assert not [m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings')], 'rerun imported'")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr


def test_log_worker_drops_and_counts_instead_of_blocking():
    entered, release, seen = threading.Event(), threading.Event(), []

    def handler(items):
        entered.set()
        release.wait(10)
        seen.extend(items)

    w = LogWorker(maxsize=4, interval=0.01, handler=handler)
    w.submit("first")
    assert entered.wait(5)  # the logger is now stuck in the handler
    t0 = time.perf_counter()
    accepted = [w.submit(i) for i in range(10)]
    assert time.perf_counter() - t0 < 0.5  # never waits for the stuck logger
    assert accepted == [True] * 4 + [False] * 6 and w.dropped == 6
    release.set()
    w.close()
    assert seen == [("first",), (0,), (1,), (2,), (3,)] and w.done == 5 and w.errors == 0


def test_log_worker_survives_a_failing_handler():
    w = LogWorker(interval=0.01, handler=lambda items: 1 / 0)
    w.submit(1)
    time.sleep(0.1)
    w.submit(2)
    w.close()
    assert w.errors >= 1 and w.done == 0


def test_disable_analytics_writes_an_opt_out_that_keeps_the_id(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    cfg = disable_analytics()
    assert cfg == tmp_path / "rerun" / "analytics.json"
    data = json.loads(cfg.read_text())
    assert data["analytics_enabled"] is False and len(data["analytics_id"]) == 32
    # an existing config that opted in is turned off, its id kept
    cfg.write_text(json.dumps({**data, "analytics_enabled": True, "analytics_id": "ab" * 16}))
    disable_analytics()
    data = json.loads(cfg.read_text())
    assert data["analytics_enabled"] is False and data["analytics_id"] == "ab" * 16


def test_act_request_carries_the_recording_timeline_step():
    import numpy as np

    from koopmanflow.protocol import ActRequest, ProtocolError, decode_request, encode
    from koopmanflow.protocol.codec import packb

    obs = {"agent_pos": np.zeros((1, 2), np.float32)}
    back = decode_request(encode(ActRequest(id=1, obs=obs, step=3, recording="rec", rec_step=103)))
    assert (back.step, back.recording, back.rec_step) == (3, "rec", 103)
    assert decode_request(encode(ActRequest(id=1, obs=obs))).rec_step is None  # optional
    bad = packb({"v": 1, "type": "act", "id": 1, "step": 0, "obs": obs, "rec_step": -1})
    with pytest.raises(ProtocolError, match="rec_step") as e:
        decode_request(bad)
    assert e.value.code == "bad_request"
