"""Zarr replay buffer (DP3 layout), sequence sampler with edge padding, min-max normaliser."""

import numpy as np
import pytest
import torch

from koopmanflow.policy.dataset import (DatasetError, SequenceSampler, load_replay_buffer, load_replay_buffers,
                                        split_episodes)
from koopmanflow.policy.normalizer import Normalizer
from koopmanflow.policy.synthetic import write_zarr


@pytest.fixture()
def buf_path(tmp_path):
    # two episodes of lengths 3 and 5; action value = global step index, state = 10 * index
    n = 8
    arrays = {"state": (np.arange(n, dtype=np.float32)[:, None] * 10).repeat(2, 1),
              "action": np.arange(n, dtype=np.float32)[:, None],
              "point_cloud": np.zeros((n, 4, 3), np.float32),
              "episode_ends": np.array([3, 8])}
    return write_zarr(tmp_path / "d.zarr", arrays)


def test_reader_maps_dp3_names(buf_path):
    buf = load_replay_buffer(buf_path)
    assert set(buf.data) == {"action", "agent_pos", "point_cloud"}
    assert buf.n_episodes == 2 and buf.n_steps == 8 and buf.action_dim == 1
    assert buf.obs_spec()["agent_pos"] == {"shape": [2], "dtype": "float32"}


def test_several_buffers_combine_episode_by_episode(tmp_path, buf_path):
    other = write_zarr(tmp_path / "e.zarr", {"state": np.full((4, 2), -1, np.float32), "action": np.full((4, 1), -1, np.float32),
                                             "point_cloud": np.zeros((4, 4, 3), np.float32), "episode_ends": np.array([4])})
    buf = load_replay_buffers([buf_path, other])
    assert buf.n_episodes == 3 and buf.n_steps == 12 and buf.episode_ends.tolist() == [3, 8, 12]
    assert buf.episode_bounds(2) == (8, 12) and (buf.data["action"][8:] == -1).all()
    assert buf.data["action"][:8, 0].tolist() == list(range(8))
    s = SequenceSampler(buf, np.array([1, 2]), 2, 3)  # each episode pads at its own edges
    b = s.get(np.array([4, 5]))  # the last step of ep 1, the first of the added ep 2
    assert b["action"][0, :, 0].tolist() == [7, 7, 7] and (b["action"][1] == -1).all()
    assert (b["agent_pos"][1] == -1).all()
    assert load_replay_buffers(buf_path).n_episodes == 2  # one path: as load_replay_buffer
    wrong = write_zarr(tmp_path / "w.zarr", {"state": np.zeros((4, 3), np.float32), "action": np.zeros((4, 1), np.float32),
                                             "point_cloud": np.zeros((4, 4, 3), np.float32), "episode_ends": np.array([4])})
    with pytest.raises(DatasetError, match="same arrays and shapes"):
        load_replay_buffers([buf_path, wrong])


def test_sampler_pads_at_episode_edges(buf_path):
    buf = load_replay_buffer(buf_path)
    s = SequenceSampler(buf, np.array([0, 1]), n_obs_steps=2, horizon=4)
    assert len(s) == 8
    b = s.get(np.array([0, 2, 3, 7]))
    # step 0 of ep 0: obs (0, 0) padded at the start, actions 0,1,2,2 padded at the end
    assert b["agent_pos"][0, :, 0].tolist() == [0, 0]
    assert b["action"][0, :, 0].tolist() == [0, 1, 2, 2]
    assert b["action"][1, :, 0].tolist() == [2, 2, 2, 2]
    # step 3 is the first of ep 1: never reaches back into ep 0
    assert b["agent_pos"][2, :, 0].tolist() == [30, 30]
    assert b["action"][2, :, 0].tolist() == [3, 4, 5, 6]
    assert b["action"][3, :, 0].tolist() == [7, 7, 7, 7]
    assert b["point_cloud"].shape == (4, 2, 4, 3)


def test_bad_datasets_are_clear_errors(tmp_path, buf_path):
    with pytest.raises(DatasetError, match="no dataset"):
        load_replay_buffer(tmp_path / "missing.zarr")
    bad = write_zarr(tmp_path / "bad.zarr", {"action": np.zeros((5, 1), np.float32), "episode_ends": np.array([3, 4])})
    with pytest.raises(DatasetError, match="episode_ends"):
        load_replay_buffer(bad)
    with pytest.raises(DatasetError, match="lacks observation"):
        load_replay_buffer(buf_path, keys=["image"])


def test_split_episodes():
    tr, va = split_episodes(40, 0.05, 0)
    assert len(va) == 2 and len(tr) == 38 and not set(tr) & set(va)
    assert split_episodes(1, 0.05, 0)[1].size == 0


def test_normalizer_roundtrip_and_range():
    rng = np.random.default_rng(0)
    a = rng.uniform(-3, 7, (100, 3)).astype(np.float32)
    a[:, 2] = 4.0  # a constant dimension
    n = Normalizer.fit({"action": a})
    y = n.normalize("action", torch.from_numpy(a))
    assert float(y[:, :2].min()) == pytest.approx(-1, abs=1e-5) and float(y[:, :2].max()) == pytest.approx(1, abs=1e-5)
    assert torch.all(y[:, 2] == 0)
    assert torch.allclose(n.unnormalize("action", y), torch.from_numpy(a), atol=1e-5)
    # whatever the network says on a constant dimension, the action there is the constant
    out = n.unnormalize("action", y + 0.3 * torch.randn_like(y))
    assert torch.all(out[:, 2] == 4.0)
    assert not torch.allclose(out[:, :2], torch.from_numpy(a[:, :2]), atol=1e-2)
    n2 = Normalizer.from_dict(n.to_dict())
    assert torch.allclose(n2.normalize("action", torch.from_numpy(a)), y)
    img = torch.full((2, 84, 84, 3), 255, dtype=torch.uint8)
    assert float(n.normalize("image", img).max()) == 1.0
    with pytest.raises(ValueError, match="NaN"):
        Normalizer.fit({"action": np.array([[np.nan]])})


# ------------------------------------------------------------------ the scene-shift augmentation (train.shift_aug)
SPEC = {"point_cloud": [0, 1, 2], "agent_pos": [[0, 0, -1.0], [1, 1, 2.0]], "action": [[0, 1, 0.5]]}


def test_shift_batch_moves_cloud_state_and_action_together_and_leaves_the_input():
    from koopmanflow.policy.dataset import check_translation, shift_batch

    rng = np.random.default_rng(0)
    batch = {"point_cloud": rng.normal(size=(2, 2, 5, 3)).astype(np.float32),
             "agent_pos": rng.normal(size=(2, 2, 3)).astype(np.float32),
             "action": rng.normal(size=(2, 4, 2)).astype(np.float32)}
    before = {k: v.copy() for k, v in batch.items()}
    shift = np.array([[0.01, -0.02, 0.0], [0.03, 0.0, 0.0]], np.float32)
    out = shift_batch(batch, check_translation(SPEC), shift)
    for k in batch:
        assert np.array_equal(batch[k], before[k])  # not changed in place
    assert np.allclose(out["point_cloud"] - before["point_cloud"], shift[:, None, None, :])
    ds = out["agent_pos"] - before["agent_pos"]
    assert np.allclose(ds[0, :, 0], -0.01) and np.allclose(ds[0, :, 1], -0.04) and np.allclose(ds[..., 2], 0)
    assert np.allclose(ds[1, :, 0], -0.03) and np.allclose(ds[1, :, 1], 0.0)
    da = out["action"] - before["action"]
    assert np.allclose(da[0, :, 0], -0.01) and np.allclose(da[1, :, 0], 0.0) and np.allclose(da[..., 1], 0)


@pytest.mark.parametrize("bad, match", [({"agent_pos": []}, "point_cloud"), ({"point_cloud": [0, 1]}, "columns"),
                                        ({"point_cloud": [0, 1, 2], "action": [[0, 3, 1.0]]}, "axes"),
                                        ({"point_cloud": [0, 1, 2], "action": [[0, 1]]}, "dim, axis, coef")])
def test_bad_translation_specs_are_clear_errors(bad, match):
    from koopmanflow.policy.dataset import check_translation

    with pytest.raises(DatasetError, match=match):
        check_translation(bad)


def test_translation_spec_read_from_attrs_combined_and_required_by_shift_aug(tmp_path, buf_path):
    from koopmanflow.policy.train import train

    arrays = {"state": np.zeros((6, 2), np.float32), "action": np.zeros((6, 1), np.float32),
              "point_cloud": np.zeros((6, 4, 3), np.float32), "episode_ends": np.array([3, 6])}
    a = write_zarr(tmp_path / "a.zarr", arrays, attrs={"translation": SPEC})
    b = write_zarr(tmp_path / "b.zarr", arrays, attrs={"translation": SPEC})
    c = write_zarr(tmp_path / "c.zarr", arrays, attrs={"translation": {**SPEC, "action": []}})
    assert load_replay_buffer(a).translation["agent_pos"] == SPEC["agent_pos"]
    assert load_replay_buffer(buf_path).translation is None
    assert load_replay_buffers([a, b]).translation == load_replay_buffer(a).translation
    assert load_replay_buffers([a, buf_path]).translation is None  # one file without: none for the whole
    with pytest.raises(DatasetError, match="different translation specs"):
        load_replay_buffers([a, c])
    with pytest.raises(DatasetError, match="shift_aug=0.03 needs the dataset's translation spec"):
        train(buf_path, "tiny", tmp_path / "run", steps=2, overrides=["train.shift_aug=0.03"], progress=False)
