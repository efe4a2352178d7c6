"""MetaWorld wrapper on real MetaWorld v3 envs: layouts, observation, expert, events, errors."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from koopmanflow.envs import make_env  # noqa: E402
from koopmanflow.envs.experts import make_expert  # noqa: E402
from koopmanflow.envs.metaworld_env import INSTRUCTIONS, WORKSPACE, MetaWorldEnv  # noqa: E402
from koopmanflow.envs.registry import METAWORLD_TASKS  # noqa: E402


@pytest.fixture(scope="module")
def pick_place():
    env = make_env("metaworld-pick-place")
    yield env
    env.close()


def test_every_task_has_an_instruction():
    assert set(INSTRUCTIONS) == set(METAWORLD_TASKS)
    assert all(isinstance(s, str) and len(s.split()) >= 3 for s in INSTRUCTIONS.values())


def test_instruction_and_spaces(pick_place):
    u = pick_place.unwrapped
    assert u.instruction == INSTRUCTIONS["pick-place"]
    assert pick_place.observation_space["agent_pos"].shape == (9,)
    assert pick_place.action_space.shape == (4,)


def test_seeded_layouts_repeat_and_differ(pick_place):
    u = pick_place.unwrapped
    pick_place.reset(seed=3)
    obj_a = u.mw_obs[4:7].copy()
    goal_a = u.mw_obs[-3:].copy()
    pick_place.reset(seed=3)
    np.testing.assert_array_equal(u.mw_obs[4:7], obj_a)
    pick_place.reset(seed=4)
    assert np.linalg.norm(u.mw_obs[4:7] - obj_a) > 1e-3 or np.linalg.norm(u.mw_obs[-3:] - goal_a) > 1e-3
    pick_place.reset()  # unseeded resets keep drawing new layouts from the env's generator
    assert not np.array_equal(u.mw_obs[4:7], obj_a)


def test_point_cloud_in_workspace_and_sees_the_object(pick_place):
    obs, _ = pick_place.reset(seed=0)
    pc = obs["point_cloud"]
    lo, hi = (np.asarray(v, np.float32) for v in WORKSPACE)
    assert np.all(pc >= lo) and np.all(pc <= hi)
    obj = pick_place.unwrapped.mw_obs[4:7]
    assert (np.linalg.norm(pc - obj, axis=1) < 0.05).sum() >= 3
    assert len(np.unique(pc, axis=0)) > 400  # a real cloud, not padding


def test_expert_succeeds_and_events_fire(pick_place):
    expert = make_expert("metaworld-pick-place", pick_place, seed=0)
    for seed in (0, 1):
        obs, _ = pick_place.reset(seed=seed)
        expert.reset()
        events, done = [], False
        while not done:
            obs, _, term, trunc, info = pick_place.step(expert.act(obs))
            events += info["events"]
            done = term or trunc
        assert term and info["success"] is True
        assert "contact" in events and "grasp" in events
        assert events.index("contact") <= events.index("grasp")


def test_bad_actions_and_stepping_a_finished_episode_are_errors():
    env = MetaWorldEnv("reach", horizon=2)
    try:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(4, np.float32))
        env.reset(seed=0)
        with pytest.raises(ValueError, match="4 finite"):
            env.step(np.array([np.nan, 0, 0, 0], np.float32))
        env.step(np.zeros(4, np.float32))
        _, _, term, trunc, _ = env.step(np.zeros(4, np.float32))
        assert trunc and not term
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(4, np.float32))
    finally:
        env.close()


def test_image_option_and_render():
    env = MetaWorldEnv("button-press", image=True, render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=0)
        assert obs["image"].shape == (84, 84, 3) and obs["image"].dtype == np.uint8
        assert obs["image"].std() > 5  # a rendered scene, not a blank frame
        frame = env.render()
        assert frame.shape == (240, 320, 3)
    finally:
        env.close()


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="assembly"):
        MetaWorldEnv("asembly")
