"""kf-eval: the same seeds give the same episodes in process and through a served kf-serve."""

import json

import pytest

pytest.importorskip("torch")
pytest.importorskip("mujoco")

ENV_ID = "dexart-laptop"
STEPS = 20


def _run(procs, *args):
    p = procs("kf-eval", *map(str, args), "--no-progress")
    rc = p.wait(240)
    return rc, p.output


def test_in_process_and_served_give_the_same_episodes(procs, tiny_ckpt, tmp_path):
    ck = tiny_ckpt(ENV_ID)
    common = ["--ckpt", ck, "--env", ENV_ID, "--episodes", 2, "--max-steps", STEPS, "--seed", 7, "--instances", "unseen"]
    rc, out = _run(procs, *common, "--json", tmp_path / "local.json")
    assert rc == 0, out
    assert "kf-eval: dexart-laptop (unseen) with tiny-test at NFE 1, in-process: success" in out
    rc, out = _run(procs, *common, "--json", tmp_path / "served.json", "--serve")
    assert rc == 0, out
    assert ", served: success" in out
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("local.json", "served.json"))
    assert a["mode"] == "in-process" and b["mode"] == "served"
    assert [e["seed"] for e in a["per_episode"]] == [7, 8]
    assert all(e["length"] == STEPS for e in a["per_episode"])
    # the same per-episode outcomes, down to the digest of every executed action
    assert a["per_episode"] == b["per_episode"]
    assert a["per_episode"][0]["actions_sha1"] != a["per_episode"][1]["actions_sha1"]  # seeds differ, so do actions
    assert a["command"].startswith("kf-eval --ckpt") and "--serve" in b["command"]
    assert a["instances"] == "unseen" and a["nfe"] == 1 and a["episodes"] == 2
    assert 0.0 <= a["success_rate"] <= a["ever_success_rate"] <= 1.0
    assert b["latency_ms"]["p50"] > 0 and b["failures"] == 0 and b["holds"] == 0
    # what made the cell: the frozen mask per HKFFN layer, the readout, T
    ck = a["checkpoint"]
    assert ck["horizon"] == 4 and ck["readout"]["dmd_step"] == "onestep" and ck["readout"]["dmd_rank"] == 0
    assert len(ck["frequency_masks"]["readout"]["mask"]) == 3 and ck == b["checkpoint"]


def test_bad_arguments_are_clear_errors(procs, tiny_ckpt, tmp_path):
    rc, out = _run(procs, "--ckpt", tmp_path / "nothing", "--env", ENV_ID, "--episodes", 1)
    assert rc == 2 and "no checkpoint at" in out and "config.json" in out
    rc, out = _run(procs, "--ckpt", tiny_ckpt(ENV_ID), "--env", "metaworld-drawer-open", "--instances", "seen")
    assert rc == 2 and "--instances applies to dexart-* tasks only" in out
    rc, out = _run(procs, "--ckpt", tiny_ckpt(ENV_ID), "--env", "dexart-lapto")
    assert rc == 2 and "dexart-laptop" in out  # names the close match
    assert not (tmp_path / "x.json").exists()


def test_a_delay_and_a_join_are_recorded_and_change_the_episode(procs, tiny_ckpt, tmp_path):
    ck = tiny_ckpt(ENV_ID)
    common = ["--ckpt", ck, "--env", ENV_ID, "--episodes", 1, "--max-steps", 24, "--seed", 3]
    rc, out = _run(procs, *common, "--json", tmp_path / "d0.json")
    assert rc == 0, out
    rc, out = _run(procs, *common, "--json", tmp_path / "d2.json", "--delay-steps", 2, "--blend", "weighted_average")
    assert rc == 0, out
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("d0.json", "d2.json"))
    assert a["execution"]["timing"] == "frozen" and a["execution"]["delay_steps"] == 0
    assert a["execution"]["blend"] == "replace" and a["execution"]["seam_ratio"] > 0
    ex = b["execution"]
    assert ex["timing"] == "delay-steps" and ex["delay_steps"] == 2 and ex["blend"] == "weighted_average"
    assert ex["max_jump"] > 0 and b["per_episode"][0]["seams"] > 0 and b["holds"] == 0
    assert a["per_episode"][0]["actions_sha1"] != b["per_episode"][0]["actions_sha1"]  # the delay is real
    rc, out = _run(procs, *common, "--delay-steps", 4)  # T = 4: nothing of the chunk would be left to run
    assert rc == 2 and "delay_steps 4 must be in [0, horizon=4)" in out


def test_n_action_steps_sets_how_much_of_each_chunk_runs(procs, tiny_ckpt, tmp_path):
    ck = tiny_ckpt(ENV_ID)
    common = ["--ckpt", ck, "--env", ENV_ID, "--episodes", 1, "--max-steps", 24, "--seed", 3]
    rc, out = _run(procs, *common, "--json", tmp_path / "n3.json")
    assert rc == 0, out
    rc, out = _run(procs, *common, "--json", tmp_path / "n1.json", "--n-action-steps", 1)
    assert rc == 0, out
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("n3.json", "n1.json"))
    assert a["execution"]["n_action_steps"] == 3 and b["execution"]["n_action_steps"] == 1
    # a new chunk every step against one every three: three times the seams
    assert b["per_episode"][0]["seams"] >= 2.5 * a["per_episode"][0]["seams"] > 0
    rc, out = _run(procs, *common, "--n-action-steps", 5)
    assert rc == 2 and "n_action_steps 5 must be in [1, horizon=4]" in out


def test_workers_give_the_sequential_episodes_and_connect_evaluates_a_served_policy(procs, tiny_ckpt, tmp_path):
    from tests.client.loopback import endpoint

    ck = tiny_ckpt(ENV_ID)
    common = ["--env", ENV_ID, "--episodes", 3, "--max-steps", STEPS, "--seed", 11]
    rc, out = _run(procs, "--ckpt", ck, *common, "--json", tmp_path / "w1.json")
    assert rc == 0, out
    rc, out = _run(procs, "--ckpt", ck, *common, "--json", tmp_path / "w2.json", "--workers", 2)
    assert rc == 0, out
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("w1.json", "w2.json"))
    assert b["workers"] == 2 and a["workers"] == 1
    assert [e["seed"] for e in b["per_episode"]] == [11, 12, 13]
    assert [e["actions_sha1"] for e in a["per_episode"]] == [e["actions_sha1"] for e in b["per_episode"]]
    assert a["successes"] == b["successes"] and a["execution"]["seam_ratio"] == pytest.approx(b["execution"]["seam_ratio"])
    # the decomposition's numbers of the episodes run (koopmanflow/telemetry/analysis.py), pooled alike both ways
    assert a["analysis"]["steps"] == 3 * STEPS and a["analysis"]["alpha"] > 0
    for k in ("corr_v_var", "corr_naive_highpass", "event_away_ratio_v_inv"):
        assert (a["analysis"][k] is None and b["analysis"][k] is None) or a["analysis"][k] == pytest.approx(b["analysis"][k])
    # --connect: the same episodes from a kf-serve elsewhere (here on loopback), two workers sharing it
    ep = endpoint()
    server = procs("kf-serve", "--ckpt", ck, "--listen", ep, "--max-batch", 1)
    server.wait_for("kf-serve: serving")
    rc, out = _run(procs, *common, "--json", tmp_path / "c.json", "--connect", ep, "--workers", 2)
    assert rc == 0, out
    c = json.loads((tmp_path / "c.json").read_text())
    assert c["mode"] == "remote" and c["ckpt"] is None and c["latency_ms"]["p50"] > 0
    assert [e["actions_sha1"] for e in c["per_episode"]] == [e["actions_sha1"] for e in a["per_episode"]]
    rc, out = _run(procs, "--ckpt", ck, *common, "--workers", 0)
    assert rc == 2 and "--workers must be >= 1" in out


def test_bid_through_a_served_kf_serve_draws_samples_and_picks_among_them(procs, tiny_ckpt, tmp_path):
    ck = tiny_ckpt(ENV_ID)
    rc, out = _run(procs, "--ckpt", ck, "--env", ENV_ID, "--episodes", 1, "--max-steps", 16, "--seed", 3,
                   "--serve", "--delay-steps", 1, "--blend", "bid", "--json", tmp_path / "bid.json")
    assert rc == 0, out
    r = json.loads((tmp_path / "bid.json").read_text())
    ex = r["execution"]
    assert r["mode"] == "served" and ex["blend"] == "bid" and ex["delay_steps"] == 1
    # a random tiny policy's samples differ, so the most coherent one is not always the first
    assert ex["bid_switches"] > 0 and r["failures"] == 0 and r["holds"] == 0
