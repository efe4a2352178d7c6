"""kf-collect and the zarr writer with a real env and real files: layout, atomicity, errors."""
import json
import os
import signal
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import zarr  # noqa: E402

from koopmanflow.envs.collect import collect, main  # noqa: E402
from koopmanflow.envs.replay_buffer import ZarrDemoWriter  # noqa: E402


def _episode(n, s=9, a=4, p=512, img=False, seed=0):
    rng = np.random.default_rng(seed)
    out = {"state": rng.random((n, s), dtype=np.float32), "action": rng.random((n, a), dtype=np.float32),
           "point_cloud": rng.random((n, p, 3), dtype=np.float32)}
    if img:
        out["img"] = rng.integers(0, 255, (n, 84, 84, 3), dtype=np.uint8)
    return out


def test_collect_writes_the_dp3_layout(tmp_path):
    out = tmp_path / "reach.zarr"
    summary = collect("metaworld-reach", 2, out, seed=5, progress=False)
    assert summary["episodes"] == 2 and summary["attempts"] >= 2 and not summary["reached_cap"]
    assert 0 < summary["expert_success_rate"] <= 1 and summary["steps_per_s"] > 0
    root = zarr.open_group(str(out), mode="r")
    assert root["data/state"].metadata.zarr_format == 2
    ends = root["meta/episode_ends"][:]
    assert ends.dtype == np.int64 and len(ends) == 2 and ends[-1] == summary["steps_stored"]
    n = int(ends[-1])
    assert root["data/state"].shape == (n, 9) and root["data/state"].dtype == np.float32
    assert root["data/action"].shape == (n, 4) and root["data/action"].dtype == np.float32
    assert root["data/point_cloud"].shape == (n, 512, 3)
    assert "img" not in root["data"]
    assert np.all(np.abs(root["data/action"][:]) <= 1.0)
    attrs = dict(root.attrs)
    for key in ("env_id", "seed", "expert_success_rate", "attempts", "created_by", "koopmanflow_version"):
        assert key in attrs
    assert attrs["env_id"] == "metaworld-reach" and attrs["created_by"] == "kf-collect" and attrs["seed"] == 5
    assert not list(tmp_path.glob("*.tmp-*"))
    # the policy's reader loads it (it is the lead's module; only numpy + zarr are needed)
    dataset = pytest.importorskip("koopmanflow.policy.dataset")
    buf = dataset.load_replay_buffer(out)
    assert buf.n_episodes == 2 and buf.data["agent_pos"].shape == (n, 9)


def test_cli_with_images_prints_json(tmp_path, capsys):
    out = tmp_path / "press.zarr"
    rc = main(["--env", "metaworld-button-press", "--episodes", "1", "--out", str(out), "--image", "--no-progress"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 1 and summary["image"] is True
    img = zarr.open_group(str(out), mode="r")["data/img"]
    assert img.dtype == np.uint8 and img.shape[1:] == (84, 84, 3) and img.shape[0] == summary["steps_stored"]
    # an existing output is refused before any work, with a hint
    assert main(["--env", "metaworld-button-press", "--episodes", "1", "--out", str(out), "--no-progress"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_bad_arguments_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="dexart"):
        collect("metaworld-reach", 1, tmp_path / "x.zarr", instances="unseen", progress=False)
    with pytest.raises(ValueError, match="unknown env id"):
        collect("metaworld-rech", 1, tmp_path / "x.zarr", progress=False)
    with pytest.raises(NotImplementedError, match="no scripted expert"):
        collect("adroit-pen", 1, tmp_path / "x.zarr", progress=False)
    assert not list(tmp_path.iterdir())


def test_no_success_writes_nothing(tmp_path):
    out = tmp_path / "never.zarr"
    with pytest.raises(RuntimeError, match="none of 2 attempts"):
        collect("metaworld-reach", 1, out, max_attempts=2, progress=False, env_options={"horizon": 2})
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_nothing(tmp_path):
    out = tmp_path / "fail.zarr"
    with pytest.raises(ValueError, match="NaN"):
        with ZarrDemoWriter(out, state_dim=9, action_dim=4, num_points=512) as w:
            w.add_episode(**_episode(5))
            bad = _episode(3)
            bad["action"][1, 0] = np.nan
            w.add_episode(**bad)
    assert not list(tmp_path.iterdir())


def test_writer_roundtrip_and_overwrite(tmp_path):
    out = tmp_path / "rt.zarr"
    eps = [_episode(n, img=True, seed=n) for n in (3, 7, 2)]
    with ZarrDemoWriter(out, state_dim=9, action_dim=4, num_points=512, image=True) as w:
        for e in eps:
            w.add_episode(**e)
        w.commit({"env_id": "test"})
    root = zarr.open_group(str(out), mode="r")
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [3, 10, 12])
    np.testing.assert_array_equal(root["data/point_cloud"][3:10], eps[1]["point_cloud"])
    np.testing.assert_array_equal(root["data/img"][10:], eps[2]["img"])
    with pytest.raises(FileExistsError):
        ZarrDemoWriter(out, state_dim=9, action_dim=4, num_points=512)
    with ZarrDemoWriter(out, state_dim=9, action_dim=4, num_points=512, overwrite=True) as w:
        w.add_episode(**_episode(4))
        w.commit()
    assert zarr.open_group(str(out), mode="r")["meta/episode_ends"][:].tolist() == [4]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rt.zarr"]


def test_killed_collection_leaves_no_complete_looking_file(tmp_path):
    out = tmp_path / "killed.zarr"
    proc = subprocess.Popen(
        [sys.executable, "-m", "koopmanflow.envs.collect", "--env", "metaworld-reach", "--episodes", "500",
         "--out", str(out), "--no-progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        tmp = out.parent / f"{out.name}.tmp-{proc.pid}"
        # wait until at least one episode is inside the temporary store, then kill hard
        while time.monotonic() < deadline and not (tmp / "data" / "action" / "0.0").exists():
            assert proc.poll() is None, "kf-collect exited early"
            time.sleep(0.2)
        assert tmp.exists(), "kf-collect never started writing"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not out.exists()
    # the next writer for the same path removes the dead process's temporary folder
    with ZarrDemoWriter(out, state_dim=9, action_dim=4, num_points=512) as w:
        w.add_episode(**_episode(2))
        w.commit()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["killed.zarr"]


def test_dart_noise_perturbs_what_runs_and_stores_the_clean_action(tmp_path):
    from koopmanflow.envs.collect import run_episode
    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env

    env = make_env("metaworld-reach", horizon=40)
    try:
        expert = make_expert("metaworld-reach", env, 3)
        clean, _ = run_episode(env, expert, 3, False)
        executed, step = [], env.step
        env.step = lambda a: (executed.append(np.array(a)), step(a))[1]  # record what the env is given
        noisy, _ = run_episode(env, expert, 3, False, action_noise=0.2, noise_dims="0:2")
        env.step = step
        again, _ = run_episode(env, expert, 3, False, action_noise=0.2, noise_dims="0:2")
        executed = np.stack(executed)
        # stored = the expert's action; executed = it plus noise on dims 0 and 1 only
        assert np.abs(executed[:, :2] - noisy["action"][:, :2]).mean() > 0.05
        assert np.array_equal(executed[:, 2:], noisy["action"][:, 2:])
        # the same start; then the executed noise moves the arm off the clean path ...
        assert np.array_equal(clean["state"][0], noisy["state"][0])
        assert not np.allclose(clean["state"][5:], noisy["state"][5:])
        # ... and the noise is seeded by the attempt's seed: the same attempt is the same episode
        assert np.array_equal(noisy["action"], again["action"]) and np.array_equal(noisy["state"], again["state"])
        assert np.all(np.abs(noisy["action"]) <= 1.0)
    finally:
        env.close()
    with pytest.raises(ValueError, match="A:B"):
        collect("metaworld-reach", 1, tmp_path / "x.zarr", action_noise=0.1, noise_dims="0-3", progress=False)
    with pytest.raises(ValueError, match="0 <= A < B <= 4"):
        collect("metaworld-reach", 1, tmp_path / "x.zarr", action_noise=0.1, noise_dims="0:9", progress=False)
    with pytest.raises(ValueError, match="action_noise"):
        collect("metaworld-reach", 1, tmp_path / "x.zarr", action_noise=1.5, progress=False)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("env_id", ["dexart-bucket", "dexart-laptop", "dexart-faucet"])
def test_dart_on_every_dimension_keeps_the_stored_action_clean(env_id):
    """The dexart experts edit their own last command, not the env's ctrl: with noise on every
    dimension, the stored action of an actuator the expert never moves stays what it is in a clean
    episode (reading the perturbed ctrl back had made it a random walk) and the moved ones differ
    from the clean episode only through the state they react to."""
    from koopmanflow.envs.collect import run_episode
    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env

    env = make_env(env_id)
    try:
        expert = make_expert(env_id, env, 5)
        clean, _ = run_episode(env, expert, 5, False)
        noisy, _ = run_episode(env, expert, 5, False, action_noise=0.05)
    finally:
        env.close()
    idle = np.ptp(clean["action"], axis=0) == 0  # actuators the expert holds still
    assert idle.any() and not idle.all()
    np.testing.assert_array_equal(noisy["action"][:, idle], clean["action"][:, idle])
    assert not np.allclose(noisy["state"], clean["state"])  # the noise did move the hand


@pytest.mark.parametrize("env_id", ["dexart-bucket", "dexart-laptop", "dexart-faucet", "adroit-door"])
def test_an_expert_skips_to_attempt_k_as_k_resets_would(env_id):
    from koopmanflow.envs.experts import make_expert
    from koopmanflow.envs.registry import make_env

    env = make_env(env_id)
    try:
        a = make_expert(env_id, env, 7)
        for k in range(3):
            env.reset(seed=100 + k)
            a.reset()
        b = make_expert(env_id, env, 7)
        b.skip(3)
        assert a.rng.bit_generator.state == b.rng.bit_generator.state
    finally:
        env.close()


@pytest.mark.parametrize("env_id,n", [("dexart-laptop", 2), ("metaworld-reach", 3)])
def test_workers_write_the_dataset_one_process_writes(tmp_path, env_id, n):
    a, b = tmp_path / "one.zarr", tmp_path / "two.zarr"
    sa = collect(env_id, n, a, seed=21, progress=False)
    sb = collect(env_id, n, b, seed=21, progress=False, workers=2)
    assert (sa["attempts"], sa["episodes"], sa["steps_stored"]) == (sb["attempts"], sb["episodes"], sb["steps_stored"])
    ra, rb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    for name in ("data/state", "data/action", "data/point_cloud", "meta/episode_ends"):
        x, y = ra[name][:], rb[name][:]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
