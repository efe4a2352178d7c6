"""Adroit wrapper on real gymnasium-robotics envs, and the expert registry for Adroit."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from koopmanflow.envs import make_env  # noqa: E402
from koopmanflow.envs.adroit_env import WORKSPACE  # noqa: E402
from koopmanflow.envs.experts import make_expert  # noqa: E402


@pytest.mark.parametrize("env_id,dim", [("adroit-door", 28), ("adroit-hammer", 26), ("adroit-pen", 24)])
def test_reset_and_step(env_id, dim):
    env = make_env(env_id)
    try:
        obs, info = env.reset(seed=0)
        assert obs["agent_pos"].shape == (dim,) and env.action_space.shape == (dim,)
        assert info == {"success": False, "events": []}
        for _ in range(3):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
        lo, hi = (np.asarray(v, np.float32) for v in WORKSPACE)
        assert np.all(obs["point_cloud"] >= lo) and np.all(obs["point_cloud"] <= hi)
    finally:
        env.close()


def test_door_layout_is_seeded_and_the_handle_is_seen():
    env = make_env("adroit-door")
    try:
        sim = env.unwrapped.sim
        obs, _ = env.reset(seed=1)
        handle = sim.data.site_xpos[sim.handle_site_id].copy()
        assert (np.linalg.norm(obs["point_cloud"] - handle, axis=1) < 0.06).sum() >= 3
        env.reset(seed=1)
        np.testing.assert_array_equal(sim.data.site_xpos[sim.handle_site_id], handle)
        env.reset(seed=2)
        assert np.linalg.norm(sim.data.site_xpos[sim.handle_site_id] - handle) > 1e-3
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ["adroit-hammer", "adroit-pen"])
def test_no_expert_yet_for_hammer_and_pen(env_id):
    env = make_env(env_id)
    try:
        with pytest.raises(NotImplementedError, match="no scripted expert"):
            make_expert(env_id, env, seed=0)
    finally:
        env.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_door_expert_opens_the_door(seed):
    # experiments/adroit_door_expert.py measures the rate (results/experiments/adroit_door_expert.json); these seeds
    # succeed there, so a failure here means the expert (or the env under it) changed.
    env = make_env("adroit-door")
    try:
        expert = make_expert("adroit-door", env, seed=seed)
        obs, _ = env.reset(seed=seed)
        expert.reset()
        events, done, steps = [], False, 0
        while not done:
            action = expert.act(obs)
            assert env.action_space.contains(action)
            obs, _, term, trunc, info = env.step(action)
            events += info["events"]
            steps += 1
            done = term or trunc
        assert info["success"] and term, f"seed {seed}: door at {expert.hinge():.2f} rad, phase {expert.phase}"
        assert expert.hinge() >= 1.35 and steps < env.unwrapped.max_episode_steps
        assert expert._latch() > 1.1  # the latch was turned past the unlock angle on the way
        assert "contact" in events and "grasp" in events  # the lever was gripped
    finally:
        env.close()
