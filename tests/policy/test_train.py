"""kf-train end to end: learning on synthetic data, resuming, torchrun data parallel."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from koopmanflow.policy.checkpoint import load_checkpoint
from koopmanflow.policy.dataset import SequenceSampler, load_replay_buffer, split_episodes
from koopmanflow.policy.runtime import PolicyRuntime
from koopmanflow.policy.synthetic import make_episodes, make_synthetic_zarr, write_zarr
from koopmanflow.policy.train import main, train


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_synthetic_zarr(tmp_path_factory.mktemp("syn") / "syn.zarr", n_episodes=40, length=60, seed=0)


def test_tiny_learns_smooth_motion_and_events(data, tmp_path):
    """Loss falls, and 1-step samples on held-out episodes beat a fixed error bound and the mean chunk."""
    h = train(data, "tiny", tmp_path / "run", steps=400, progress=False, obs_keys=["agent_pos"],
              overrides=["train.ckpt_every=1000"])
    losses = [r["loss"] for r in h["train"]]
    assert np.mean(losses[-3:]) < 0.4 * np.mean(losses[:2])
    rt = PolicyRuntime.load(tmp_path / "run")
    buf = load_replay_buffer(data, ["agent_pos"])
    _, val = split_episodes(buf.n_episodes, 0.05, 0)
    s = SequenceSampler(buf, val, 2, 4)
    b = s.get(np.arange(len(s)))
    pred = rt.predict({"agent_pos": b["agent_pos"]}, nfe=1, seeds=list(range(len(s))))["actions"]
    lo, hi = np.array(rt.normalizer.stats["action"]["min"]), np.array(rt.normalizer.stats["action"]["max"])
    scale = 2 / (hi - lo)
    mse = float((((pred - b["action"]) * scale) ** 2).mean())
    mean_chunk = float((((b["action"].mean(0, keepdims=True) - b["action"]) * scale) ** 2).mean())
    print(f"held-out 1-step MSE {mse:.4f} (normalised), mean-chunk baseline {mean_chunk:.4f}")
    assert mse < 0.12 and mse < 0.6 * mean_chunk
    # the chunk is finite and the energies of both branches are reported
    out = rt.predict({"agent_pos": b["agent_pos"][:4]}, seeds=[0, 1, 2, 3])
    assert np.isfinite(out["energy_inv"]).all() and np.isfinite(out["energy_var"]).all()
    assert json.loads((tmp_path / "run" / "losses.json").read_text())["val"]


def test_resume_equals_uninterrupted(data, tmp_path):
    kw = dict(progress=False, overrides=["train.ckpt_every=6", "train.log_every=2", "train.batch_size=16"])
    train(data, "tiny", tmp_path / "a", steps=12, **kw)
    train(data, "tiny", tmp_path / "b", steps=6, **kw)
    shutil.rmtree(tmp_path / "b" / "ckpt")  # as if cut off after its state was saved
    train(data, "tiny", tmp_path / "b", steps=12, **kw)
    ma, _ = load_checkpoint(tmp_path / "a")
    mb, cb = load_checkpoint(tmp_path / "b")
    assert cb["training"]["steps"] == 12
    for (k, pa), (_, pb) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert torch.allclose(pa, pb, atol=1e-6), k
    ha = json.loads((tmp_path / "a" / "losses.json").read_text())
    hb = json.loads((tmp_path / "b" / "losses.json").read_text())
    assert [r["step"] for r in hb["train"]] == [r["step"] for r in ha["train"]]


def test_resume_refuses_another_model(data, tmp_path):
    train(data, "tiny", tmp_path / "r", steps=2, progress=False)
    assert main(["--data", str(data), "--config", "tiny", "--out", str(tmp_path / "r"), "--steps", "4",
                 "--set", "model.d_model=32", "--no-progress"]) == 2


def test_cli_errors_are_clear(data, tmp_path, capsys):
    assert main(["--data", str(tmp_path / "none.zarr"), "--config", "tiny", "--out", str(tmp_path / "x")]) == 2
    assert "no dataset" in capsys.readouterr().err
    assert main(["--data", str(data), "--config", "huge", "--out", str(tmp_path / "x")]) == 2
    assert "unknown config" in capsys.readouterr().err
    assert main(["--data", str(data), "--config", "tiny", "--out", str(tmp_path / "x"), "--set", "model.nope=1"]) == 2


@pytest.mark.parametrize("method", ["fm", "cfm", "mlp_readout"])
def test_baselines_train(data, tmp_path, method):
    h = train(data, f"tiny:{method}", tmp_path / method, steps=4, progress=False,
              overrides=["train.batch_size=16", "train.log_every=2"])
    cfg = json.loads((tmp_path / method / "ckpt" / "config.json").read_text())
    assert cfg["model"]["method"] == method
    assert cfg["default_nfe"] == (10 if method == "fm" else 1)
    assert set(h["train"][-1]) >= {"fm"} and (("ct" in h["train"][-1]) == (method != "fm"))


def test_torchrun_two_cpu_processes(data, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "koopmanflow.policy.train", "--data", str(data), "--config", "tiny", "--out", str(tmp_path / "ddp"),
           "--steps", "6", "--batch-size", "16", "--no-progress", "--set", "train.log_every=2"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    h = json.loads((tmp_path / "ddp" / "losses.json").read_text())
    assert h["run"]["world_size"] == 2 and h["train"][-1]["step"] == 6
    load_checkpoint(tmp_path / "ddp")


def test_warns_when_the_mask_leaves_the_variant_branch_idle(data, tmp_path, capsys):
    kw = dict(progress=False, overrides=["train.batch_size=8", "train.log_every=100", "train.ckpt_every=100"])
    train(data, "tiny", tmp_path / "all", steps=3, **kw, obs_keys=["agent_pos"])
    assert "warning" not in capsys.readouterr().err  # alpha 0.85 on this data drops a bin
    train(data, "tiny", tmp_path / "kept", steps=3, obs_keys=["agent_pos"], progress=False,
          overrides=kw["overrides"] + ["model.alpha=1.0"])
    err = capsys.readouterr().err
    assert "frequency mask of readout keeps every bin" in err and "alpha=1.0" in err
    assert "frequency mask frozen, readout: kept [0, 1, 2], variant [] (EMPTY" in err
    # the frozen masks are recorded per HKFFN layer: losses.json, the checkpoint
    h = json.loads((tmp_path / "kept" / "losses.json").read_text())
    assert h["frequency_masks"]["readout"]["variant_empty"] is True
    cfg = json.loads((tmp_path / "kept" / "ckpt" / "config.json").read_text())
    assert cfg["frequency_masks"]["readout"]["bins_kept"] == [0, 1, 2]
    # model.min_variant_bins gives the branch the Nyquist bin whatever alpha keeps: no warning
    train(data, "tiny", tmp_path / "cut", steps=3, obs_keys=["agent_pos"], progress=False,
          overrides=kw["overrides"] + ["model.alpha=1.0", "model.min_variant_bins=1"])
    err = capsys.readouterr().err
    assert "warning" not in err and "variant [2] (the Nyquist bin alone)" in err
    cfg = json.loads((tmp_path / "cut" / "ckpt" / "config.json").read_text())
    assert cfg["frequency_masks"]["readout"]["bins_variant"] == [2] and cfg["frequency_mask"] == [True, True, False]


def test_the_online_teacher_is_the_student_without_gradient(data, tmp_path):
    import copy

    import torch

    from koopmanflow.policy.config import get_preset
    from koopmanflow.policy.losses import fused_loss
    from koopmanflow.policy.model import KoopmanFlowNet

    p = get_preset("tiny")
    torch.manual_seed(0)
    model = KoopmanFlowNet(p.model, {"agent_pos": {"shape": [5]}}, 3).train()
    model.freeze_frequency_masks()  # after the mask's warm-up, so the teacher's calls change no statistics
    obs, x1 = {"agent_pos": torch.randn(16, 2, 5)}, torch.randn(16, 4, 3).clamp(-1, 1)
    grads = []
    for teacher in (model, copy.deepcopy(model).requires_grad_(False)):
        model.zero_grad()
        total, parts = fused_loss(model, teacher, obs, x1, p.train, torch.Generator().manual_seed(1))
        total.backward()
        grads.append([q.grad.clone() for q in model.parameters() if q.grad is not None])
        assert {"ct", "ct_inv", "var_flow", "inv_cross"} <= set(parts)
    for a, b in zip(*grads):  # the same gradient as a frozen copy: nothing flows through the teacher
        torch.testing.assert_close(a, b)
    h = train(data, "tiny", tmp_path / "online", steps=4, progress=False,
              overrides=["train.batch_size=16", "train.teacher=online", "train.log_every=2"])
    assert h["run"]["train"]["teacher"] == "online" and "ct" in h["train"][-1]


def test_val_data_trains_on_every_episode_and_validates_on_the_other(data, tmp_path):
    """--val-data: every episode of --data trains, the held-out error comes from the other demonstrations,
    and demonstrations of another env are refused with what differs."""
    val = make_synthetic_zarr(tmp_path / "val.zarr", n_episodes=4, length=60, seed=7)
    rc = main(["--data", str(data), "--val-data", str(val), "--config", "tiny", "--out", str(tmp_path / "run"),
               "--steps", "4", "--set", "train.ckpt_every=4", "--no-progress"])
    assert rc == 0
    _, cfg = load_checkpoint(tmp_path / "run")
    t = cfg["training"]
    assert (t["train_episodes"], t["val_episodes"]) == (40, 4) and t["val_data"] == str(val)
    assert np.isfinite(t["val_mse_nfe1"])
    eps = make_episodes(2, 60, n_points=16, seed=1)  # a cloud of another size
    other = write_zarr(tmp_path / "other.zarr", eps)
    with pytest.raises(ValueError, match="same env"):
        train(data, "tiny", tmp_path / "bad", steps=2, progress=False, val_data=other)


@pytest.mark.parametrize("sets", [["model.dmd_step=forecast"], ["model.dmd_rank=2"],
                                  ["model.dmd_step=forecast", "model.dmd_rank=1", "model.min_variant_bins=2"],
                                  ["model.rtc_max_delay=2"]])
def test_the_predicting_readouts_and_rtc_train_and_serve(data, tmp_path, sets):
    h = train(data, "tiny", tmp_path / "run", steps=30, progress=False, obs_keys=["agent_pos"],
              overrides=["train.batch_size=16", "train.log_every=10", "train.ckpt_every=100", *sets])
    losses = [r["loss"] for r in h["train"]]
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]
    model, cfg = load_checkpoint(tmp_path / "run")
    for s in sets:
        key, val = s.split("=")
        assert str(cfg["model"][key.split(".")[1]]) == val
    rt = PolicyRuntime.load(tmp_path / "run")  # the folded serving path
    obs = {"agent_pos": np.zeros((2, 2, rt.obs_spec["agent_pos"]["shape"][0]), np.float32)}
    out = rt.predict(obs, seeds=[0, 1])
    assert np.isfinite(out["actions"]).all() and np.isfinite(out["energy_var"]).all()


def test_the_compile_cache_is_keyed_by_what_shapes_the_graphs(tmp_path, monkeypatch):
    import dataclasses

    from koopmanflow.policy.config import get_preset, to_dict
    from koopmanflow.policy.train import compile_cache_dir, use_compile_cache

    monkeypatch.setenv("KF_COMPILE_CACHE", str(tmp_path / "cc"))
    p = get_preset("small")
    spec = {"agent_pos": {"shape": [30], "dtype": "float32"}}

    def key(model=None, train=None, spec=spec, a=30):
        return compile_cache_dir(to_dict(model or p.model), to_dict(train or p.train), spec, a)

    base = key()
    assert base.parent == tmp_path / "cc"
    # another seed, length, schedule or augmentation: the same graphs, the same cache
    assert key(train=dataclasses.replace(p.train, seed=3, steps=99, lr=1e-3, state_noise=0.15)) == base
    # another config of what is compiled, another thread count, another env's shapes: another cache
    for other in (key(model=dataclasses.replace(p.model, alpha=0.8)), key(model=dataclasses.replace(p.model, dmd_step="forecast")),
                  key(train=dataclasses.replace(p.train, batch_size=64)),
                  key(train=dataclasses.replace(p.train, num_threads=1)),
                  key(spec={"agent_pos": {"shape": [39], "dtype": "float32"}}), key(a=4)):
        assert other != base
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    assert use_compile_cache(base) is False and os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(base)
    (base / "fxgraph").mkdir()
    assert use_compile_cache(base) is True  # entries there: a warm start


def test_the_bundled_checkpoint_carries_its_recipe_and_the_experiment_starts_from_it(data, tmp_path):
    from pathlib import Path

    from koopmanflow.policy.config import ConfigError

    bundled = json.loads((Path(__file__).resolve().parents[2] / "checkpoints" / "dexart-bucket-small" /
                          "run_config.json").read_text())
    assert bundled["experiment"] == "dexart-bucket-small" and bundled["train"]["steps"] == 8000
    h = train(data, None, tmp_path / "run", steps=2, progress=False, obs_keys=["agent_pos"],
              experiment="dexart-bucket-small", overrides=["train.compile=false", "train.batch_size=8"])
    run = json.loads((tmp_path / "run" / "run_config.json").read_text())
    assert run == json.loads((tmp_path / "run" / "ckpt" / "run_config.json").read_text()) == h["run"]
    assert run["experiment"] == "dexart-bucket-small" and run["config"] == bundled["config"] == "small"
    assert run["model"] == bundled["model"]  # the same architecture, field for field
    diff = {k for k in bundled["train"] if run["train"][k] != bundled["train"][k]}
    assert diff == {"steps", "compile", "batch_size"}  # exactly what this test changed
    assert run["overrides"] == bundled["overrides"] + ["train.compile=false", "train.batch_size=8"]
    cfg = json.loads((tmp_path / "run" / "ckpt" / "config.json").read_text())
    assert cfg["training"]["experiment"] == "dexart-bucket-small"
    with pytest.raises(ConfigError, match="leave --config out"):
        train(data, "tiny", tmp_path / "x", experiment="dexart-bucket-small")
    with pytest.raises(ConfigError, match="unknown experiment"):
        train(data, None, tmp_path / "y", experiment="nope")


def test_compile_auto_decides_by_the_steps_and_the_cache():
    from koopmanflow.policy.config import COMPILE_AUTO_STEPS, ConfigError, get_preset
    from koopmanflow.policy.train import decide_compile

    assert get_preset("small").train.compile == "auto"
    cold, warm = COMPILE_AUTO_STEPS["cold"], COMPILE_AUTO_STEPS["warm"]
    assert decide_compile("auto", cold, warm=False)[0] and not decide_compile("auto", cold - 1, warm=False)[0]
    assert decide_compile("auto", warm, warm=True)[0] and not decide_compile("auto", warm - 1, warm=True)[0]
    assert decide_compile(True, 1, warm=False) == (True, "train.compile=true")
    assert decide_compile(False, 10**6, warm=True)[0] is False
    # a heavier step pays for the compile sooner: T = 16 with 8 frames (16x small's shapes) at 1500 steps
    from koopmanflow.policy.train import step_cost

    h16 = get_preset("small-h16")
    cost = step_cost(h16.model, h16.train.batch_size)
    assert cost == 16.0 and step_cost(get_preset("small").model, 128) == 1.0
    assert decide_compile("auto", 1500, warm=False, cost=cost)[0] and not decide_compile("auto", 1500, warm=False)[0]
    with pytest.raises(ConfigError, match="compile must be"):
        p = get_preset("tiny")
        p.train.compile = "sometimes"
        p.train.validate()


def test_every_named_experiment_resolves_to_a_valid_config():
    from koopmanflow.policy.config import EXPERIMENTS
    from koopmanflow.policy.train import _preset, resolve_experiment

    assert {"dexart-bucket-small", "bucket-claim-koopmanflow", "h16-dexart-bucket-forecast", "bucket-rtc"} <= set(EXPERIMENTS)
    for name, exp in EXPERIMENTS.items():
        p = _preset(*resolve_experiment(name, None, None, None), None, None)  # validates model and train
        assert exp.doc and p.train.steps > 0, name
    h16 = _preset(*resolve_experiment("h16-metaworld-hammer-rank2", None, None, None), None, None)
    assert (h16.model.horizon, h16.model.n_action_steps, h16.model.dmd_rank) == (16, 8, 2)
    assert _preset(*resolve_experiment("bucket-rtc", None, None, None), None, None).model.rtc_max_delay == 2


def test_a_kf_train_option_is_one_declaration():
    import dataclasses

    from koopmanflow.cliargs import arg, build
    from koopmanflow.policy.train import TrainArgs, build_parser

    @dataclasses.dataclass
    class More(TrainArgs):
        canary: int = arg(7, help="a test-only option, to see it reach --help")

    ap = build_parser(More)
    assert "--canary" in ap.format_help()
    a = build(More, ap.parse_args(["--data", "a.zarr", "b.zarr", "--out", "r", "--set", "model.alpha=0.8",
                                   "--set", "train.seed=3", "--canary", "9"]))
    assert a.canary == 9 and a.data == ["a.zarr", "b.zarr"] and a.overrides == ["model.alpha=0.8", "train.seed=3"]
    assert build(TrainArgs, build_parser().parse_args(["--data", "a", "--out", "r"])).overrides == []


def test_bf16_precision_runs_the_forward_in_bfloat16_and_keeps_float32_weights(data, tmp_path):
    # the same seed and steps in fp32 and bf16: the losses differ by bfloat16's rounding (so autocast is
    # on), stay within a few percent, and the checkpoint is float32 either way
    hs = {}
    for prec in ("fp32", "bf16"):
        hs[prec] = train(data, "tiny", tmp_path / prec, steps=6, progress=False, obs_keys=["agent_pos"],
                         overrides=["train.batch_size=16", "train.log_every=1", f"train.precision={prec}"])
    a, b = ([r["loss"] for r in hs[p]["train"]] for p in ("fp32", "bf16"))
    assert a != b and all(np.isfinite(b))
    assert abs(b[0] - a[0]) < 0.05 * abs(a[0])
    assert hs["bf16"]["run"]["train"]["precision"] == "bf16"
    model, _ = load_checkpoint(tmp_path / "bf16")
    assert all(q.dtype == torch.float32 for q in model.parameters())
    with pytest.raises(Exception, match="precision must be 'fp32' or 'bf16'"):
        train(data, "tiny", tmp_path / "bad", steps=1, progress=False, overrides=["train.precision=fp16"])
