"""kf-analyze on a synthetic session whose answers are known in closed form, written through the same
ServerTelemetry / ClientTelemetry code that kf-serve and kf-client use."""

import json

import numpy as np
import pytest

from koopmanflow.protocol import ArraySpec, PolicyMetadata

pytest.importorskip("rerun")

from koopmanflow.telemetry.client import ClientTelemetry  # noqa: E402
from koopmanflow.telemetry.analyze import analyze, main, naive_highpass_energy  # noqa: E402
from koopmanflow.telemetry.server import ServerTelemetry  # noqa: E402

L, T, EVERY, A = 40, 4, 3, 3  # episode length, chunk length, query period, action dims
EVENTS = [[10, 30], [20]]  # event steps of each episode (episode-relative), at peaks of the bin-K energy
A1, C, K = 1.0, 0.2, 2  # amplitudes of the slow (bin 1) and the fast (bin K) action components


def indicator(events):
    t = np.arange(L)
    return np.array([any(abs(i - e) <= 2 for e in events) for i in t], float)


def actions():
    t = np.arange(L)
    a = np.zeros((L, A))
    a[:, 0] = A1 * np.cos(2 * np.pi * t / L)
    a[:, 1] = C * np.cos(2 * np.pi * K * t / L)
    return a


@pytest.fixture
def session(tmp_path, monkeypatch):
    """Two episodes of L steps; v_inv = 3 on event steps, 1.5 elsewhere; v_var = 1 + 4 * indicator."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    meta = PolicyMetadata(name="synthetic", obs_spec={"agent_pos": ArraySpec((2,))}, action_dim=A, horizon=T,
                          n_action_steps=EVERY, extra={"model": {"alpha": 0.85}, "freq_mask": [True, False, False]})
    client = ClientTelemetry(f"save:{tmp_path}/client.rrd", recording_id="synth")
    server = ServerTelemetry(f"save:{tmp_path}/srv.rrd", meta)
    for ep, events in enumerate(EVENTS):
        off = ep * L
        ind = indicator(events)
        inv, var = np.where(ind > 0, 3.0, 1.5), 1.0 + 4.0 * ind
        client.episode_start(off, ep, seed=ep)
        for s in range(0, L, EVERY):  # each chunk logs the designed values of its T steps
            taus = np.arange(s, s + T) % L  # past the episode's end: overwritten by the next episode's chunks
            server.chunk("synth", "r", off + s, inv[taus], var[taus], 1, 1, 0.1, 1.0, 1.2)
        a = actions()
        for t in range(L):
            info = {"success": False, "events": ["contact"] if t in events else []}
            client.record_step(off + t, {"agent_pos": np.zeros(2, np.float32)}, a[t], False, info, t == L - 1)
    client.close()
    server.close()
    return [tmp_path / "client.rrd", tmp_path / "srv.synth.rrd"]


def test_known_answers(session):
    res, eps = analyze(session)
    assert res["steps"] == 2 * L and res["episodes"] == 2 and res["events"] == 3
    assert res["recordings"]["synth"]["alpha"] == 0.85  # read from the recorded policy
    assert res["event_away_ratio_v_inv"] == pytest.approx(2.0)
    assert res["corr_v_var"] == pytest.approx(1.0)
    # alpha 0.85 keeps (and so drops) only bin 1 (96% of the energy): the residual is the bin-K component
    t = np.arange(L)
    naive = np.concatenate([(C * np.cos(2 * np.pi * K * t / L)) ** 2] * 2)
    ind = np.concatenate([indicator(e) for e in EVENTS])
    expected = float(np.corrcoef(naive, ind)[0, 1])
    assert abs(expected) > 0.1  # a number that could come out wrong
    assert res["corr_naive_highpass"] == pytest.approx(expected, abs=1e-6)  # actions travel as float32
    np.testing.assert_allclose(np.concatenate([e.e_naive for e in eps]), naive, atol=1e-7)


def test_alpha_override_changes_the_high_pass(session):
    res, eps = analyze(session, alpha=0.99)  # both bins are needed for 99%: nothing is left
    assert all((e.e_naive == 0).all() for e in eps)
    assert res["corr_naive_highpass"] is None and res["corr_v_var"] == pytest.approx(1.0)


def test_highpass_of_a_flat_signal_is_zero():
    assert np.allclose(naive_highpass_energy(np.ones((16, 2)), 0.85), 0.0)


def test_cli_writes_json_and_png(session, tmp_path, capsys):
    assert main([str(p) for p in session] + ["--json", str(tmp_path / "a.json"), "--png", str(tmp_path / "a.png")]) == 0
    out = capsys.readouterr().out
    assert "Event/Away v_inv 2.000x" in out and "corr v_var 1.000" in out
    res = json.loads((tmp_path / "a.json").read_text())
    assert res["event_away_ratio_v_inv"] == pytest.approx(2.0) and res["png"] == str(tmp_path / "a.png")
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_one_sided_recording_is_left_out_not_fatal(session, tmp_path, capsys, monkeypatch):
    """server.*.rrd may hold other sessions than the client files given: those are left out (and
    named), the whole ones analysed."""
    meta = PolicyMetadata(name="synthetic", obs_spec={"agent_pos": ArraySpec((2,))}, action_dim=A, horizon=T,
                          n_action_steps=EVERY, extra={"model": {"alpha": 0.85}})
    other = ServerTelemetry(f"save:{tmp_path}/srv.rrd", meta)
    other.chunk("other", "r", 0, np.ones(T), np.ones(T), 1, 1, 0.1, 1.0, 1.2)
    other.close()
    assert main([str(p) for p in session] + [str(tmp_path / "srv.other.rrd")]) == 0
    cap = capsys.readouterr()
    assert "Event/Away v_inv 2.000x" in cap.out and "left out recording other" in cap.err
    res, _ = analyze(session + [tmp_path / "srv.other.rrd"])
    assert list(res["skipped_recordings"]) == ["other"] and list(res["recordings"]) == ["synth"]


def test_cli_says_which_file_is_missing(session, capsys):
    assert main([str(session[1])]) == 2  # the server file alone: no actions, no events
    err = capsys.readouterr().err
    assert "kf-analyze: error" in err and "kf-client" in err
    assert main(["/nonexistent.rrd"]) == 2
