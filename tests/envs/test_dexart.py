"""dexart-* envs on real MuJoCo: gymnasium's checker, determinism, spaces, point clouds, experts."""
import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from koopmanflow.envs.dexart_env import SUCCESS_CRITERIA, WORKSPACE, DexArtEnv  # noqa: E402
from koopmanflow.envs.dexart_experts import make_dexart_expert  # noqa: E402
from koopmanflow.envs.dexart_objects import TASKS, instance_params  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(params=TASKS)
def env(request):
    e = DexArtEnv(request.param)
    yield e
    e.close()


def test_check_env(env):
    check_env(env, skip_render_check=True)


def test_same_seed_same_observations_and_spaces(env):
    o1, _ = env.reset(seed=3)
    a = env.action_space.sample()
    s1 = env.step(a)[0]
    o2, _ = env.reset(seed=3)
    s2 = env.step(a)[0]
    for k in o1:
        assert np.array_equal(o1[k], o2[k]) and np.array_equal(s1[k], s2[k]), k
    assert env.observation_space.contains(o1) and env.observation_space.contains(s1)
    assert o1["agent_pos"].shape == (30,) and o1["point_cloud"].shape == (512, 3)
    o3, _ = env.reset(seed=4)
    assert not np.array_equal(o1["point_cloud"], o3["point_cloud"]), "another seed moves the object"


def test_point_cloud_in_workspace_and_on_object(env):
    obs, info = env.reset(seed=0)
    pc = obs["point_cloud"]
    lo, hi = (np.float32(v) for v in WORKSPACE)
    assert np.all(pc >= lo) and np.all(pc <= hi)
    # distance of each point to the nearest object geom centre-ish: use the object's bounding box
    m, d = env.model, env.data
    geoms = np.flatnonzero(env.instance.object_geom)
    centres = d.geom_xpos[geoms]
    lo_o = centres.min(0) - m.geom_rbound[geoms].max()
    hi_o = centres.max(0) + m.geom_rbound[geoms].max()
    on_object = np.all((pc >= lo_o) & (pc <= hi_o), axis=1)
    assert on_object.mean() > 0.2, f"only {on_object.mean():.0%} of the points lie on the object"
    assert info["success"] is False and info["events"] == []


def test_horizon_truncates_and_info():
    env = DexArtEnv("faucet")
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, np.float32)
    for t in range(env.horizon):
        _, r, term, trunc, info = env.step(a)
        assert not term and trunc == (t == env.horizon - 1)
        assert isinstance(info["success"], bool) and isinstance(info["events"], list)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(env.action_space.shape, np.nan))
    env.close()


def test_options_image_and_render():
    env = DexArtEnv("laptop", image=True, num_points=128, render_mode="rgb_array", instances="unseen")
    obs, info = env.reset(seed=1, options={"instance": 2})
    assert info["instance"] == 2 and obs["point_cloud"].shape == (128, 3)
    assert obs["image"].shape == (84, 84, 3) and obs["image"].dtype == np.uint8 and obs["image"].std() > 5
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 5
    with pytest.raises(ValueError, match="instance"):
        env.reset(options={"instance": 99})
    env.close()
    with pytest.raises(ValueError, match="unknown dexart task"):
        DexArtEnv("kettle")


def test_seen_and_unseen_instances_differ():
    for task in TASKS:
        seen, unseen = instance_params(task, "seen"), instance_params(task, "unseen")
        assert len(seen) >= 3 and len(unseen) >= 3 and not set(seen) & set(unseen)


def test_bucket_rests_still_after_reset():
    """The bucket stands on the table at every reset (a table box once launched it on some draws)."""
    env = DexArtEnv("bucket")
    for k in range(len(env.params)):
        for seed in (100, 101, 103, 105):
            env.reset(seed=seed, options={"instance": k})
            free = env.instance.free_qadr
            assert abs(env.data.qpos[free + 2]) < 0.003, (k, seed, env.data.qpos[free:free + 3])
            obj_vel = env.data.qvel[env.model.jnt_dofadr[env.model.joint("object_free").id]:][:6]
            assert np.abs(obj_vel).max() < 0.05, (k, seed, obj_vel)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds(task):
    """Each task's scripted expert succeeds in 3 seeded episodes (experiments/dexart_experts.py measures rates)."""
    env = DexArtEnv(task)
    expert = make_dexart_expert(env, seed=0)
    wins, events = 0, set()
    for ep in range(3):
        obs, _ = env.reset(seed=100 + ep)
        expert.reset()
        for _ in range(env.horizon):
            obs, _, _, trunc, info = env.step(expert.act(obs))
            events.update(info["events"])
        assert trunc
        assert env.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0, "the simulation went unstable"
        wins += info["success"]
    env.close()
    assert wins >= 2, f"{task} expert succeeded in {wins}/3 episodes ({SUCCESS_CRITERIA[task]})"
    assert "contact" in events
    if task != "faucet":  # the faucet's lever is pushed by the side of the hand, not grasped
        assert "grasp" in events


def test_translation_spec_moves_the_hand_with_the_scene_and_kf_collect_stores_it(tmp_path):
    """train.shift_aug moves the state and action by the env's translation_spec(): moving the base
    joints by it moves the palm by exactly the world shift, and the actions by what action_for_ctrl
    gives for the shifted targets; kf-collect writes it into the dataset's attrs."""
    import mujoco
    import zarr

    from koopmanflow.envs.collect import collect

    raw = DexArtEnv("bucket")
    try:
        raw.reset(seed=3)
        spec = raw.translation_spec()
        d, delta = raw.data, np.array([0.02, -0.03, 0.01])
        palm = d.body("palm").xpos.copy()
        ctrl = d.ctrl.copy()
        a0 = raw.action_for_ctrl(ctrl)
        for dim, ax, c in spec["agent_pos"]:
            d.qpos[raw._hand_qadr[dim]] += c * delta[ax]
            ctrl[dim] += c * delta[ax]
        mujoco.mj_kinematics(raw.model, d)
        assert np.allclose(d.body("palm").xpos - palm, delta, atol=1e-4)
        want = a0.copy()
        for dim, ax, c in spec["action"]:
            want[dim] += c * delta[ax]
        assert np.allclose(raw.action_for_ctrl(ctrl), want, atol=1e-6)
    finally:
        raw.close()
    out = collect("dexart-bucket", 1, tmp_path / "b.zarr", seed=1000, progress=False)
    assert out["episodes"] == 1
    assert dict(zarr.open_group(str(tmp_path / "b.zarr"), mode="r").attrs)["translation"] == spec


def test_lid_stage_diagnostic_on_the_expert(tmp_path):
    """experiments/diag_lid_stages.py, run as the script it is: the laptop expert's episode is a success
    whose fingertip came in under the front edge."""
    out = tmp_path / "stages.json"
    run = subprocess.run([sys.executable, str(ROOT / "experiments" / "diag_lid_stages.py"), "--episodes", "1",
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    (ep,) = next(iter(json.loads(out.read_text())["runs"].values()))["per_episode"]
    assert ep["stage"] == "success" and ep["max_rise_rad"] > 1.0
    along, past, below, step = ep["tip_at_edge_m"]
    assert 0 < past < 0.01 and below < 0 and step > 0  # came in under the edge, from in front of it
    assert 0.03 < ep["deepest_before_raise_m"] < 0.06  # LID_INSERT: 3.5-4.5 cm, before the lid rose
