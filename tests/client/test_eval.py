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
