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
