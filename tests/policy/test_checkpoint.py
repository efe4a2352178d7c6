"""Checkpoints: safetensors + JSON, verified on load; the runtime the server uses."""

import json

import numpy as np
import pytest
import torch

from koopmanflow.policy.checkpoint import CheckpointError, load_checkpoint
from koopmanflow.policy.runtime import PolicyRuntime, make_random_checkpoint

SPEC = {"agent_pos": {"shape": [5], "dtype": "float32"}, "point_cloud": {"shape": [16, 3], "dtype": "float32"}}


@pytest.fixture()
def ckpt(tmp_path):
    return make_random_checkpoint(tmp_path / "ck", SPEC, 3, config="tiny", name="unit", action_low=[-2, -1, 0],
                                  action_high=[2, 1, 5])


def _obs(B=2):
    rng = np.random.default_rng(0)
    return {"agent_pos": rng.standard_normal((B, 2, 5)).astype(np.float32),
            "point_cloud": rng.standard_normal((B, 2, 16, 3)).astype(np.float32)}


def test_roundtrip_and_metadata(ckpt):
    cfg = json.loads((ckpt / "config.json").read_text())
    for k in ("model", "normalizer", "obs_spec", "action_dim", "horizon", "n_obs_steps", "frequency_mask",
              "code_revision", "training", "weights_sha256"):
        assert k in cfg
    model, cfg2 = load_checkpoint(ckpt)
    assert not model.training and cfg2["name"] == "unit"
    assert not any(p.name.endswith((".pkl", ".pt", ".pth")) for p in ckpt.iterdir())


def test_runtime_predict_is_seeded_and_shaped(ckpt):
    rt = PolicyRuntime.load(ckpt)
    assert (rt.horizon, rt.n_obs_steps, rt.action_dim, rt.default_nfe) == (4, 2, 3, 1)
    a = rt.predict(_obs(), seeds=[1, 2])
    b = rt.predict(_obs(), seeds=[1, 2])
    assert a["actions"].shape == (2, 4, 3) and a["actions"].dtype == np.float32
    assert a["energy_inv"].shape == a["energy_var"].shape == (2, 4)
    assert np.array_equal(a["actions"], b["actions"])
    c = rt.predict(_obs(), seeds=[3, 2])
    assert not np.array_equal(a["actions"][0], c["actions"][0]) and np.array_equal(a["actions"][1], c["actions"][1])
    with pytest.raises(ValueError, match="expected"):
        rt.predict({"agent_pos": np.zeros((1, 2, 4), np.float32), "point_cloud": np.zeros((1, 2, 16, 3), np.float32)})


def test_missing_corrupt_truncated_mismatched(ckpt, tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "nope")
    w = ckpt / "model.safetensors"
    raw = w.read_bytes()
    # a flipped byte in the tensor data: only the recorded hash catches it
    flipped = bytearray(raw)
    flipped[-10] ^= 0xFF
    w.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(ckpt)
    # truncated, with the hash check removed: safetensors itself refuses
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg.pop("weights_sha256")
    (ckpt / "config.json").write_text(json.dumps(cfg))
    w.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="safetensors"):
        load_checkpoint(ckpt)
    # mismatched: a config asking for another width than the weights have
    w.write_bytes(raw)
    cfg["model"]["d_model"] = 32
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="does not match"):
        load_checkpoint(ckpt)
    (ckpt / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="JSON"):
        load_checkpoint(ckpt)


def test_weights_load_without_pickle(ckpt):
    from safetensors.torch import load_file
    state = load_file(str(ckpt / "model.safetensors"))
    assert all(isinstance(v, torch.Tensor) for v in state.values())
