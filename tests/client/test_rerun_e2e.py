"""Acceptance of issue 5: real kf-serve and two kf-client processes at once, all with --rerun save:...

The server writes one file per client recording; each holds T energy samples per query on the
client's timeline; the client's file has the same recording id and its entities on the same steps;
the two sessions never mix; kf-analyze reads a pair back."""

import json
import signal

import numpy as np
import pytest
from tests.client.loopback import endpoint

pytest.importorskip("torch")
pytest.importorskip("mujoco")
pytest.importorskip("rerun")

from koopmanflow.telemetry.analyze import analyze, read_recordings  # noqa: E402

ENV_ID, STEPS, EPISODES = "dexart-bucket", 12, 2


@pytest.fixture
def rerun_home(procs, tmp_path):
    """Child processes keep Rerun's analytics opt-out in a temp dir (ENV: the environment `procs` starts
    them with, in tests/client/conftest.py; taken from the fixture so no conftest module is imported)."""
    env = procs.__globals__["ENV"]
    env["XDG_CONFIG_HOME"] = str(tmp_path / "xdg")
    yield
    env.pop("XDG_CONFIG_HOME", None)


def test_serve_and_two_clients_save_two_recordings_that_do_not_mix(procs, tiny_ckpt, tmp_path, rerun_home):
    ep = endpoint()
    server = procs("kf-serve", "--ckpt", tiny_ckpt(ENV_ID), "--listen", ep, "--threads", "1",
                   "--rerun", f"save:{tmp_path}/srv.rrd")
    server.wait_for("kf-serve: serving")
    assert f"saving to {tmp_path}/srv.<recording>.rrd" in server.output
    clients = [procs("kf-client", "--env", ENV_ID, "--episodes", EPISODES, "--max-steps", STEPS, "--connect", ep,
                     "--seed", seed, "--no-progress", "--json", tmp_path / f"c{i}.json",
                     "--rerun", f"save:{tmp_path}/c{i}.rrd") for i, seed in enumerate((0, 50))]
    for c in clients:
        assert c.wait(180) == 0, c.output
    server.stop(signal.SIGINT)
    assert "kf-serve: rerun: " in server.output and "dropped 0" in server.output, server.output

    summaries = [json.loads((tmp_path / f"c{i}.json").read_text()) for i in range(2)]
    ids = [s["rerun"]["recording"] for s in summaries]
    assert ids[0] != ids[1] and all(s["rerun"]["dropped"] == 0 for s in summaries)
    assert sorted(p.name for p in tmp_path.glob("srv.*.rrd")) == sorted(f"srv.{r}.rrd" for r in ids)

    for i, rid in enumerate(ids):
        srv = read_recordings([tmp_path / f"srv.{rid}.rrd"])
        cli = read_recordings([tmp_path / f"c{i}.rrd"])
        assert list(srv) == [rid] and list(cli) == [rid]  # the client's id on both sides, nothing else
        s, c = srv[rid], cli[rid]
        T = json.loads(s["policy"].static("text"))["horizon"]
        queries = summaries[i]["client"]["requests"]
        q_steps = [st for _, st, _ in s["query/nfe"].rows]
        assert len(q_steps) == queries == summaries[i]["chunks"]
        for path in ("energy/v_inv", "energy/v_var"):
            assert len(s[path].rows) == T * queries  # T samples per query ...
            got = sorted(st for _, st, _ in s[path].rows)
            assert got == sorted(q + tau for q in q_steps for tau in range(T))  # ... at s + tau
        # the per-query totals are the sums of the chunk's samples
        per_step: dict[int, list] = {}
        for _, st, v in s["energy/v_inv"].rows:
            per_step.setdefault(st, []).append(v["Scalars:scalars"][0])
        totals = [v["Scalars:scalars"][0] for _, _, v in s["query/energy_inv_total"].rows]
        assert q_steps[0] == 0  # the first chunk's samples come first at each of its steps
        assert np.isclose(totals[0], sum(per_step[tau][0] for tau in range(T)))
        # one timeline: the client's steps run across both episodes, the server's queries sit on them
        act_steps = c["action/executed"].steps()
        assert act_steps == list(range(EPISODES * STEPS))
        assert c["episode/start"].steps() == [0, STEPS]
        assert set(q_steps) <= set(act_steps) and STEPS in q_steps  # episode 2 asks at its own offset
        for path in ("world/point_cloud", "state/agent_pos", "episode/success", "policy/held"):
            assert c[path].steps() == act_steps, path
        cloud = c["world/point_cloud"].rows[-1][2]  # coloured by height: the lowest point blue, the highest yellow
        pos = np.asarray(cloud["Points3D:positions"]).reshape(-1, 3)
        rgba = np.asarray(cloud["Points3D:colors"]).astype(np.uint32)  # packed 0xRRGGBBAA, one per point
        assert len(rgba) == len(pos) > 100
        low, high = rgba[pos[:, 2].argmin()], rgba[pos[:, 2].argmax()]
        assert (low >> 8) & 0xFF > (low >> 24) and (high >> 24) > (high >> 8) & 0xFF  # blue low, red-yellow high

    # the two sessions saw different observations: their energies differ (nothing was mixed up)
    e = [[v["Scalars:scalars"][0] for _, _, v in read_recordings([tmp_path / f"srv.{r}.rrd"])[r]["energy/v_inv"].rows]
         for r in ids]
    assert e[0] != e[1]

    res, eps = analyze([tmp_path / "c0.rrd", tmp_path / f"srv.{ids[0]}.rrd"])
    assert res["steps"] == EPISODES * STEPS and res["episodes"] == EPISODES
    assert res["event_away_ratio_v_inv"] is None or res["event_away_ratio_v_inv"] > 0
