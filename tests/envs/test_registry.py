"""The env registry: ids, cheap import, clear errors, and Gymnasium's env checker on real envs.

check_env runs on every registered id: the dexart and Adroit ids and four MetaWorld ids of
different kinds in their own tests (with the seeding and space checks), and all 50 MetaWorld ids
once each in ``test_check_env_every_metaworld_id`` (a few minutes on 2 cores).
"""
import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import koopmanflow.envs  # noqa: E402
from koopmanflow.envs import ENV_IDS, make_env  # noqa: E402
from koopmanflow.envs.registry import ADROIT_TASKS, DEXART_TASKS, METAWORLD_TASKS  # noqa: E402


CHECKED = [
    "metaworld-assembly", "metaworld-button-press", "metaworld-door-open", "metaworld-reach",
    "adroit-door", "adroit-hammer", "adroit-pen",
] + [f"dexart-{t}" for t in DEXART_TASKS]


@pytest.mark.slow
def test_check_env_every_metaworld_id():
    import warnings

    failed = {}
    for task in METAWORLD_TASKS:
        env = make_env(f"metaworld-{task}")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Box bounds of -inf in MetaWorld's state: expected
                check_env(env.unwrapped, skip_render_check=True)
        except Exception as e:  # noqa: BLE001 - collect every failing id, then report them all
            failed[task] = repr(e)[:200]
        finally:
            env.close()
    assert not failed, failed


def test_ids_cover_the_three_suites():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert sorted(METAWORLD_TASKS) == sorted(n[: -len("-v3")] for n in ALL_V3_ENVIRONMENTS)
    assert len(ENV_IDS) == len(set(ENV_IDS)) == 4 + 50 + 3
    for t in DEXART_TASKS:
        assert f"dexart-{t}" in ENV_IDS
    for t in ADROIT_TASKS:
        assert f"adroit-{t}" in ENV_IDS
    for env_id in ENV_IDS:
        assert env_id in gymnasium.envs.registration.registry
        assert gymnasium.spec(env_id).max_episode_steps is None  # every env truncates itself


def test_import_is_cheap_and_heavy_free():
    code = "import sys, koopmanflow.envs; print(sorted(m for m in ('mujoco', 'metaworld', 'torch', 'zenoh', 'rerun', 'gymnasium_robotics') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_unknown_id_names_close_matches():
    with pytest.raises(ValueError, match="metaworld-assembly"):
        make_env("metaworld-asembly")
    with pytest.raises(ValueError, match="ENV_IDS"):
        make_env("cartpole")


@pytest.mark.parametrize("env_id", CHECKED)
def test_check_env(env_id):
    env = gymnasium.make(env_id)
    try:
        check_env(env.unwrapped)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ["metaworld-pick-place", "adroit-door"])
def test_same_seed_same_observations_and_spaces_respected(env_id):
    env = make_env(env_id)
    try:
        def rollout(seed):
            env.action_space.seed(seed)
            obs, info = env.reset(seed=seed)
            seen = [obs]
            assert info["success"] is False and info["events"] == []
            for _ in range(5):
                obs, r, term, trunc, info = env.step(env.action_space.sample())
                assert isinstance(info["success"], bool) and isinstance(info["events"], list)
                seen.append(obs)
            return seen

        a, b, c = rollout(7), rollout(7), rollout(8)
        for oa, ob in zip(a, b):
            for k in oa:
                np.testing.assert_array_equal(oa[k], ob[k])
        assert not np.array_equal(a[0]["point_cloud"], c[0]["point_cloud"])  # another layout
        space = env.observation_space
        for obs in a:
            assert space.contains(obs)
            assert obs["point_cloud"].shape == (512, 3) and obs["point_cloud"].dtype == np.float32
        assert env.action_space.dtype == np.float32
        assert np.all(np.isfinite(env.action_space.low)) and np.all(np.isfinite(env.action_space.high))
    finally:
        env.close()
