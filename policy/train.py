"""kf-train: fused co-training of a KoopmanFlow policy (or a baseline) on a zarr replay buffer.

    kf-train --data data/bucket.zarr --config small --out runs/bucket
    torchrun --nproc_per_node 2 -m koopmanflow.policy.train --data ... --config small --out ...   # data parallel

Seeded and resumable: the run directory keeps ``train_state/`` (online + EMA weights, optimizer,
step); the same command continues where a cut-off run stopped. Every random draw of step k comes
from (seed, k, rank), so a resumed run is the run that was not cut. Outputs: ``ckpt/`` (the EMA
weights as a checkpoint, what kf-serve loads), ``losses.json`` (train loss parts and validation)
and ``losses.png`` (the same as curves, when matplotlib is installed).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
from torch.profiler import record_function

from koopmanflow.cliargs import add_arguments, arg, build

from .checkpoint import CheckpointError, load_train_state, read_train_meta, save_checkpoint, save_train_state
from .config import COMPILE_AUTO_STEPS, EXPERIMENTS, ConfigError, Preset, get_experiment, get_preset, model_config_from_dict, override, to_dict
from .dataset import DatasetError, SequenceSampler, load_replay_buffers, shift_batch, split_episodes
from .ema import EMA
from .hkffn import mask_line
from .losses import fused_loss
from .model import KoopmanFlowNet
from .normalizer import Normalizer
from .plots import plot_losses
from .sampling import sample
from .shortcuts import Shortcuts


class _Compiled:
    """A model seen through torch.compile'd ``encode_obs`` and ``velocity`` (``train.compile``); every
    other attribute is the model's own. The model itself stays eager (validation, checkpoints)."""

    warned = False

    def __init__(self, model: KoopmanFlowNet):
        self._model = model
        self.encode_obs = self._guarded(model.encode_obs)
        self.velocity = self._guarded(model.velocity)

    @classmethod
    def _guarded(cls, fn):
        """fn compiled; where the compiler itself fails (no C++ compiler, an unsupported platform) the
        call runs eagerly from then on, with one warning. An error of the computation itself is raised
        by the eager retry."""
        state = {"fn": torch.compile(fn, dynamic=False)}

        def call(*args, **kwargs):
            try:
                with warnings.catch_warnings():  # inductor's own deprecation and fallback notices, once per compile
                    warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch\._inductor")
                    warnings.filterwarnings("ignore", message=r".*does not support code generation for complex")
                    return state["fn"](*args, **kwargs)
            except Exception as e:  # noqa: BLE001 - only the compiler's failure falls back (see above)
                if state["fn"] is fn:
                    raise
                state["fn"] = fn
                if not cls.warned:
                    cls.warned = True
                    print(f"kf-train: warning: torch.compile failed ({type(e).__name__}: {str(e)[:200]}); "
                          "training eagerly (train.compile=false does so without trying)", file=sys.stderr)
                return fn(*args, **kwargs)
        return call

    def __getattr__(self, name: str):
        return getattr(self._model, name)


# TrainConfig fields that never reach the compiled graphs (the schedule, logging, seeds, data-side
# augmentation, the EMA's decay): runs that differ only in these share a compile cache
_CACHE_FREE = {"steps", "seed", "log_every", "ckpt_every", "val_fraction", "warmup_steps", "lr", "weight_decay",
               "grad_clip", "mask_warmup_steps", "state_noise", "shift_aug", "ema_max_decay", "ema_power"}


def _code_digest() -> str:
    """SHA-256 of the model and loss code (policy/*.py): a change there is a new cache."""
    h = hashlib.sha256()
    for f in sorted(Path(__file__).resolve().parent.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def compile_cache_dir(model_cfg: dict, train_cfg: dict, obs_spec: dict, action_dim: int) -> Path:
    """Where kf-train keeps torch.compile's caches for a run (FX graph, AOTAutograd, Inductor): one folder
    per key, the key a hash of what shapes the graphs (the model config, the training config but for
    ``_CACHE_FREE``, the observation spec, the action size, torch's version and the code of policy/).
    Root: $KF_COMPILE_CACHE, else ~/.cache/koopmanflow/compile. Runs at other seeds, lengths or data of
    the same shapes reuse it; another config or code version never sees it (torch keys its entries
    by graph as well)."""
    key = {"model": model_cfg, "train": {k: v for k, v in train_cfg.items() if k not in _CACHE_FREE},
           "obs_spec": obs_spec, "action_dim": int(action_dim), "torch": torch.__version__, "code": _code_digest()}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    root = Path(os.environ.get("KF_COMPILE_CACHE") or Path.home() / ".cache" / "koopmanflow" / "compile")
    return root / digest


def step_cost(model_cfg, batch_size: int) -> float:
    """A step's cost relative to `small`'s (T = 4, 2 observation frames, batch 128), from the shapes alone:
    the point-cloud encoder scales with the frames, the DiT and the HKFFN with the chunk, both with the
    batch. Static on purpose: whether a run compiles never depends on how fast the machine was."""
    return (batch_size / 128) * (model_cfg.n_obs_steps / 2) * (model_cfg.horizon / 4)


def decide_compile(setting, steps_left: int, warm: bool, cost: float = 1.0) -> tuple[bool, str]:
    """(compile?, why) for ``train.compile``: true / false as given; auto: when the steps left reach
    COMPILE_AUTO_STEPS of the cache's state, divided by the step's ``cost`` relative to `small`'s (a
    compile costs more than it saves below that; a heavier step pays for it sooner)."""
    if setting != "auto":
        return bool(setting), f"train.compile={str(bool(setting)).lower()}"
    state = "warm" if warm else "cold"
    need = max(1, math.ceil(COMPILE_AUTO_STEPS[state] / max(cost, 1e-6)))
    at = "" if cost == 1.0 else f" at {cost:g}x small's step"
    if steps_left >= need:
        return True, f"auto: {steps_left} steps >= {need} with a {state} compile cache{at}"
    return False, f"auto: {steps_left} steps < {need} with a {state} compile cache{at} (eager is quicker)"


def use_compile_cache(path: Path) -> bool:
    """Point torch's compile caches at ``path`` for this process (Inductor's cache directory, with the FX
    graph and AOTAutograd caches on); True when it already held entries (a warm start)."""
    path.mkdir(parents=True, exist_ok=True)
    warm = any(path.iterdir())
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(path)
    import torch._functorch.config as functorch_config
    import torch._inductor.config as inductor_config

    inductor_config.fx_graph_cache = True
    functorch_config.enable_autograd_cache = True
    return warm


class LossModule(nn.Module):
    """Wraps the model so DistributedDataParallel sees the whole loss computation as its forward.
    With ``compiled`` the loss runs through compiled views of the student and of the teacher."""

    def __init__(self, model: KoopmanFlowNet, compiled: bool = False):
        super().__init__()
        self.model = model
        self.compiled = compiled
        self._views: dict[int, _Compiled] = {}

    def _view(self, m: KoopmanFlowNet):
        if not self.compiled:
            return m
        if id(m) not in self._views:
            self._views[id(m)] = _Compiled(m)
        return self._views[id(m)]

    def forward(self, teacher, obs, x1, cfg, gen):
        return fused_loss(self._view(self.model), self._view(teacher), obs, x1, cfg, gen)


def apply_overrides(p: Preset, items: list[str]) -> Preset:
    """``model.alpha=0.9``, ``train.r_ct=0.25``, ``default_nfe=2`` (values parsed as JSON, else text)."""
    for it in items:
        key, sep, val = it.partition("=")
        if not sep:
            raise ConfigError(f"--set expects KEY=VALUE, got {it!r}")
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        if isinstance(v, list):
            v = tuple(v)
        part, _, field = key.partition(".")
        if part == "model" and field:
            p.model = override(p.model, **{field: v})
        elif part == "train" and field:
            p.train = override(p.train, **{field: v})
        elif key == "default_nfe":
            p.default_nfe = int(v)
        else:
            raise ConfigError(f"--set key {key!r} must be model.<field>, train.<field> or default_nfe")
    p.model.validate()
    p.train.validate()
    return p


def _to_torch(batch: dict[str, np.ndarray], norm: Normalizer, device) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    obs = {k: norm.normalize(k, torch.from_numpy(v).to(device)) for k, v in batch.items() if k != "action"}
    return obs, norm.normalize("action", torch.from_numpy(batch["action"]).to(device))


VAL_SEED = 0
"""Seed of the validation MSE's windows and noise: fixed, not the training seed, so that runs at
different training seeds are measured on the same 256 windows with the same noise (seed 0 keeps the
figures of the runs made before this was fixed at seed 0)."""


@torch.no_grad()
def evaluate(model: KoopmanFlowNet, sampler: SequenceSampler, norm: Normalizer, nfe: int, device,
             seed: int = VAL_SEED, n: int = 256) -> float:
    """MSE of sampled chunks against the demonstrations (normalised action space), fixed draws."""
    rng = np.random.default_rng(seed)
    batch = sampler.get(rng.integers(0, len(sampler), min(n, len(sampler))))
    obs, x1 = _to_torch(batch, norm, device)
    g = torch.Generator(device="cpu").manual_seed(seed)
    noise = torch.randn(x1.shape, generator=g).to(device)
    was = model.training
    model.eval()
    out = sample(model, obs, noise, nfe)
    model.train(was)
    return float(((out["actions"] - x1) ** 2).mean())


def make_optimizer(model: nn.Module, tc) -> torch.optim.Optimizer:
    """AdamW; with ``tc.shortcuts`` its fused kernel (one pass over all parameters, CPU and CUDA;
    ~6x faster than the per-tensor loop at ``small`` on 2 CPU cores)."""
    return torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay,
                             **({"fused": True} if tc.shortcuts else {}))


def train_step(loss_mod: nn.Module, model: KoopmanFlowNet, ema: EMA, opt: torch.optim.Optimizer, sampler: SequenceSampler,
               norm: Normalizer, tc, step: int, rank: int = 0, device="cpu") -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
    """One optimiser step of kf-train (without the learning-rate schedule): draw the batch of step
    ``step`` (seeded by (seed, step, rank)), the fused loss, backward, clip, AdamW, EMA. The parts are
    labelled for torch.profiler (``kf/...``; bench/train_speed.py reads the shares from them)."""
    with record_function("kf/data"):
        rng = np.random.default_rng([tc.seed, step, rank])
        gen = torch.Generator(device="cpu").manual_seed(int(rng.integers(2**62)))
        batch = sampler.sample(tc.batch_size, rng)
        if tc.shift_aug > 0:  # augmentation: the whole scene moved in x, y (dataset.shift_batch)
            shift = np.zeros((tc.batch_size, 3), np.float32)
            shift[:, :2] = rng.uniform(-tc.shift_aug, tc.shift_aug, (tc.batch_size, 2))
            batch = shift_batch(batch, sampler.buf.translation, shift)
        obs, x1 = _to_torch(batch, norm, device)
        if tc.state_noise > 0 and "agent_pos" in obs:  # augmentation: the proprioceptive history made coarser
            noise = torch.from_numpy(rng.standard_normal(obs["agent_pos"].shape).astype(np.float32)).to(device)
            obs["agent_pos"] = obs["agent_pos"] + tc.state_noise * noise
        if device != "cpu":
            gen = torch.Generator(device=device).manual_seed(int(rng.integers(2**62)))
    teacher = ema.model if tc.teacher == "ema" else model  # online: the student itself, under no_grad in the loss
    with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=tc.precision == "bf16"):
        total, parts = loss_mod(teacher, obs, x1, tc, gen)
    with record_function("kf/backward"):
        opt.zero_grad(set_to_none=True)
        total.backward()
    with record_function("kf/optimizer"):
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
    with record_function("kf/ema_update"):
        ema.update(model)
    return total, parts, gn


def _lr_lambda(warmup: int, total: int):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        prog = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * prog))  # cosine down to 10%
    return f


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _data_str(data) -> str:
    return str(data) if isinstance(data, (str, Path)) else " ".join(str(d) for d in data)


@dataclass
class _Data:
    """The demonstrations of a run: the buffer, its train / validation split, samplers, normaliser."""
    buf: Any
    obs_spec: dict
    train_eps: np.ndarray
    val_eps: np.ndarray
    train_sampler: SequenceSampler
    val_sampler: SequenceSampler
    norm: Normalizer


def resolve_experiment(experiment: str | None, config: str | None, overrides, steps):
    """(config, overrides, steps) of a run: a named experiment's preset, its overrides then the caller's,
    its steps unless the caller gives some; without one, ``config`` (default ``small``)."""
    if experiment is None:
        return config or "small", list(overrides or []), steps
    exp = get_experiment(experiment)
    if config is not None and config != exp.config:
        raise ConfigError(f"--experiment {experiment} is --config {exp.config}; leave --config out")
    return exp.config, [*exp.sets, *(overrides or [])], steps if steps is not None else exp.steps


def _preset(config: str, overrides, steps, batch_size, seed) -> Preset:
    p = apply_overrides(get_preset(config), overrides or [])
    if steps is not None:
        p.train.steps = steps
    if batch_size is not None:
        p.train.batch_size = batch_size
    if seed is not None:
        p.train.seed = seed
    p.train.validate()
    return p


def _distributed(device: str) -> tuple[int, int, str]:
    """(world size, rank, device) under torchrun (WORLD_SIZE / RANK set), else (1, 0, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        import torch.distributed as dist
        dist.init_process_group("gloo" if device == "cpu" else "nccl")
        if device.startswith("cuda"):
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    return world, rank, device


def _load_data(data, obs_keys, p: Preset, val_data=None) -> _Data:
    """The run's demonstrations. With ``val_data`` (other demonstrations of the same env), every episode of
    ``data`` trains and the held-out error is measured on ``val_data``; without it a ``train.val_fraction`` of
    the episodes is held out."""
    tc, mc = p.train, p.model
    buf = load_replay_buffers(data, obs_keys)
    if tc.shift_aug > 0 and buf.translation is None:
        raise DatasetError(f"train.shift_aug={tc.shift_aug} needs the dataset's translation spec (attrs 'translation', "
                           f"written by kf-collect for envs with a translation_spec()); {_data_str(data)} has none "
                           "(or one of its files has none): collect again, or train with train.shift_aug=0")
    if val_data:
        vbuf = load_replay_buffers(val_data, obs_keys)
        if vbuf.obs_spec() != buf.obs_spec() or vbuf.action_dim != buf.action_dim:
            raise DatasetError(f"--val-data {_data_str(val_data)} holds observations {vbuf.obs_spec()} and "
                               f"{vbuf.action_dim}-d actions, --data {_data_str(data)} {buf.obs_spec()} and "
                               f"{buf.action_dim}-d actions: the validation demonstrations must come from the same env")
        train_eps, val_eps = np.arange(buf.n_episodes), np.arange(vbuf.n_episodes)
    else:
        vbuf = buf
        train_eps, val_eps = split_episodes(buf.n_episodes, tc.val_fraction, tc.seed)
    train_sampler = SequenceSampler(buf, train_eps, mc.n_obs_steps, mc.horizon)
    val_sampler = (SequenceSampler(vbuf, val_eps, mc.n_obs_steps, mc.horizon) if len(val_eps)
                   else SequenceSampler(buf, train_eps, mc.n_obs_steps, mc.horizon))  # one episode: validate on it
    rows = np.concatenate([np.arange(*buf.episode_bounds(int(e))) for e in train_eps])
    fit = {k: (a[rows] if k != "point_cloud" else a[rows[:: max(1, len(rows) // 2000)]]) for k, a in buf.data.items()}
    return _Data(buf, buf.obs_spec(), train_eps, val_eps, train_sampler, val_sampler, Normalizer.fit(fit))


def _resume(out: Path, model, ema: EMA, opt, run_cfg: dict, history: dict, norm: Normalizer):
    """(first step, history, normaliser) of the run in ``out``: (0, as given) when it holds none."""
    if not (out / "train_state").exists():
        return 0, history, norm
    saved = dict(read_train_meta(out).get("run", {}))
    try:  # a run saved before a model field existed has that field's default
        saved["model"] = to_dict(model_config_from_dict(saved.get("model") or {}))
    except ConfigError:
        pass  # a field this code does not know: the comparison below refuses it
    if {k: saved.get(k) for k in ("model", "obs_spec")} != {k: run_cfg[k] for k in ("model", "obs_spec")}:
        raise CheckpointError(f"{out} holds a run with another model config or observation spec; "
                              "use a new --out or delete it to start over")
    meta = load_train_state(out, model, ema.model, opt)
    ema.step = int(meta["ema_step"])
    if (out / "losses.json").exists():
        history = json.loads((out / "losses.json").read_text())
    return int(meta["step"]), history, Normalizer.from_dict(meta["normalizer"])  # the run's own normaliser


def _freeze_masks(model, alpha_warn: bool) -> None:
    """End of the frequency mask's warm-up: freeze every HKFFN filter, print each frozen mask, and
    warn when one keeps every bin (an empty variant branch)."""
    model.freeze_frequency_masks()
    if not alpha_warn:
        return
    for name, desc in model.frequency_masks().items():
        print(f"kf-train: frequency mask frozen, {name}: {mask_line(desc)}", file=sys.stderr)
        if desc["variant_empty"]:
            n = len(desc["mask"])
            print(f"kf-train: warning: the frequency mask of {name} keeps every bin ({n} of {n}) at "
                  f"alpha={model.cfg.alpha}: X_var = 0, so the variant branch is idle (v_var is constant); "
                  "lower model.alpha, set model.min_variant_bins or use a longer horizon", file=sys.stderr)


def train(data: str | Path | list, config: str | None, out: str | Path, *, steps: int | None = None,
          batch_size: int | None = None,
          seed: int | None = None, device: str = "cpu", overrides: list[str] | None = None, name: str | None = None,
          obs_keys: list[str] | None = None, progress: bool = True, keep_every: int = 0,
          val_data: str | Path | list | None = None, experiment: str | None = None) -> dict[str, Any]:
    """Train (or resume) a run; returns the summary written to ``losses.json``. ``val_data``: demonstrations
    to measure the held-out error on, so that every episode of ``data`` trains (default: hold out a
    ``train.val_fraction`` of ``data``'s episodes). ``experiment``: a named recipe (config.EXPERIMENTS) whose
    preset, overrides and steps apply first (``config`` must then be None; ``overrides`` and ``steps`` go on
    top). The resolved config is written as ``run_config.json`` into the run and into every checkpoint."""
    config, overrides, steps = resolve_experiment(experiment, config, overrides, steps)
    p = _preset(config, overrides, steps, batch_size, seed)
    tc, mc = p.train, p.model
    world, rank, device = _distributed(device)
    torch.set_num_threads(max(1, tc.num_threads // world))
    torch.manual_seed(tc.seed)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    d = _load_data(data, obs_keys, p, val_data)
    # the student and the EMA teacher (also the validation sampler) each on its own exact rearrangements
    model = KoopmanFlowNet(mc, d.obs_spec, d.buf.action_dim, shortcuts=Shortcuts.training(tc.shortcuts)).to(device).train()
    ema = EMA(model, tc.ema_max_decay, tc.ema_power, fused=tc.shortcuts)
    ema.model.set_shortcuts(Shortcuts.teacher(tc.shortcuts))
    opt = make_optimizer(model, tc)
    run_cfg = {"experiment": experiment, "config": config, "overrides": list(overrides or []), "model": to_dict(mc),
               "train": to_dict(tc), "default_nfe": p.default_nfe, "data": _data_str(data),
               "val_data": _data_str(val_data) if val_data else None, "obs_spec": d.obs_spec, "world_size": world}
    start, history, norm = _resume(out, model, ema, opt, run_cfg, {"run": run_cfg, "train": [], "val": []}, d.norm)
    _write_json(out / "run_config.json", run_cfg)
    for g in opt.param_groups:
        g.setdefault("initial_lr", tc.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(tc.warmup_steps, tc.steps), last_epoch=start - 1)

    compile_info, compiled = None, False
    if tc.compile:
        cache = compile_cache_dir(run_cfg["model"], run_cfg["train"], d.obs_spec, d.buf.action_dim)
        warm = use_compile_cache(cache)
        compiled, why = decide_compile(tc.compile, tc.steps - start, warm, step_cost(mc, tc.batch_size))
        compile_info = {"setting": tc.compile, "compiled": compiled, "why": why, "cache_dir": str(cache), "warm": warm}
        history["compile"] = compile_info
        if rank == 0:
            print(f"kf-train: compile {'on' if compiled else 'off'}: {why}", file=sys.stderr)
    loss_mod: nn.Module = LossModule(model, compiled=compiled)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP
        loss_mod = DDP(loss_mod)
    name = name or out.name
    is_main = rank == 0

    def save(step: int) -> None:
        """Validate, then write ckpt/ (the EMA weights), a kept snapshot, train_state/ and losses.json."""
        if not is_main:
            return
        val = {"step": step, "val_mse_nfe1": evaluate(ema.model, d.val_sampler, norm, 1, device)}
        if p.default_nfe != 1:
            val[f"val_mse_nfe{p.default_nfe}"] = evaluate(ema.model, d.val_sampler, norm, p.default_nfe, device)
        history["val"].append(val)
        training = {"steps": step, "experiment": experiment, "config": config, "data": _data_str(data), "seed": tc.seed,
                    "world_size": world,
                    "train_episodes": int(len(d.train_eps)), "val_episodes": int(len(d.val_eps)),
                    **({"val_data": _data_str(val_data)} if val_data else {}), **val}
        save_checkpoint(out / "ckpt", ema.model, norm, d.obs_spec, name, p.default_nfe, training, run_config=run_cfg)
        if keep_every and step % keep_every == 0:  # a snapshot kept for success-against-samples curves
            save_checkpoint(out / f"ckpt-{step:06d}", ema.model, norm, d.obs_spec, name, p.default_nfe, training,
                            run_config=run_cfg)
        save_train_state(out, model, ema.model, opt, {"step": step, "ema_step": ema.step, "run": run_cfg,
                                                      "normalizer": norm.to_dict()})
        _write_json(out / "losses.json", history)
        plot_losses(history, out / "losses.png")

    it = range(start, tc.steps)
    bar = None
    if progress and is_main:
        from tqdm import tqdm
        bar = tqdm(it, initial=start, total=tc.steps, desc=f"kf-train {config}", file=sys.stderr, dynamic_ncols=True,
                   mininterval=0.5 if sys.stderr.isatty() else 10.0)
        it = bar
    t0, acc, n_acc = time.time(), {}, 0
    mask_warmup = tc.mask_warmup_steps if tc.mask_warmup_steps >= 0 else max(1, tc.steps // 10)
    for step in it:
        if step == mask_warmup or (step > mask_warmup and step == start):
            _freeze_masks(model, alpha_warn=rank == 0)
            ema.model.freeze_frequency_masks()  # the teacher's masks: copies of the student's, frozen with them
            history["frequency_masks"] = {"step": step, **model.frequency_masks()}
        total, parts, grad_norm = train_step(loss_mod, model, ema, opt, d.train_sampler, norm, tc, step, rank, device)
        sched.step()
        for k, v in {"loss": float(total.detach()), **parts}.items():
            acc[k] = acc.get(k, 0.0) + v
        n_acc += 1
        if step == start and compiled:  # the first step pays the compile (and so the cache)
            compile_info["first_step_s"] = round(time.time() - t0, 2)
        if (step + 1) % tc.log_every == 0 or step + 1 == tc.steps:
            rec = {"step": step + 1, **{k: v / n_acc for k, v in acc.items()}, "grad_norm": float(grad_norm),
                   "lr": sched.get_last_lr()[0], "elapsed_s": time.time() - t0}
            history["train"].append(rec)
            if bar is not None:
                bar.set_postfix(loss=f"{rec['loss']:.4f}")
            acc, n_acc = {}, 0
        if (step + 1) % tc.ckpt_every == 0 and step + 1 < tc.steps:
            save(step + 1)
    if start < tc.steps or not (out / "ckpt").exists():
        save(tc.steps)
    if world > 1:
        import torch.distributed as dist
        dist.barrier()
        dist.destroy_process_group()
    return history


@dataclass
class TrainArgs:
    """Everything kf-train takes (``kf-train --help``): each field is its flag, declared once
    (koopmanflow/cliargs.py). ``--steps``, ``--batch-size`` and ``--seed`` are short for ``--set
    train.steps=N`` and so on."""

    data: list[str] = arg(help="zarr replay buffer(s) (DP3/ManiFlow layout), e.g. from kf-collect; several are "
                               "combined")
    out: str = arg(help="run directory (resumed if it holds train_state/)")
    config: str | None = arg(None, help="tiny | small | small-h16 | paper, optionally :fm | :cfm | :mlp_readout "
                                        "(default small)")
    experiment: str | None = arg(None, metavar="NAME",
                                 help="a named recipe (its preset, --set overrides and steps; yours go on top): "
                                      + ", ".join(sorted(EXPERIMENTS)))
    steps: int | None = arg(None, help="total optimizer steps (default: the config's)")
    batch_size: int | None = arg(None, help="samples per step (default: the config's)")
    seed: int | None = arg(None, help="training seed (default: the config's, 0)")
    device: str = arg("cpu", help="cpu | cuda | cuda:N")
    name: str | None = arg(None, help="policy name served by kf-serve (default: the run directory's name)")
    obs_keys: list[str] | None = arg(None, help="observation keys to use (default: all in the dataset)")
    overrides: list[str] = arg(default_factory=list, flag="--set", metavar="KEY=VALUE", repeat=True,
                               help="override a config field, e.g. model.alpha=0.9 train.r_ct=0.25 (repeatable)")
    keep_every: int = arg(0, metavar="N", help="also keep the EMA checkpoint of every N-th step as ckpt-<step>/ "
                                               "(N a multiple of train.ckpt_every; default 0: only the latest, ckpt/)")
    val_data: list[str] | None = arg(None, metavar="DATA",
                                     help="demonstrations of the same env to measure the held-out error on; every "
                                          "episode of --data then trains (default: hold out train.val_fraction of "
                                          "--data's episodes)")
    no_progress: bool = arg(False, help="no progress bar")


def build_parser(cls=None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kf-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap, cls or TrainArgs)
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build(TrainArgs, build_parser().parse_args(argv))
    try:
        h = train(a.data, a.config, a.out, steps=a.steps, batch_size=a.batch_size, seed=a.seed, device=a.device,
                  overrides=a.overrides, name=a.name, obs_keys=a.obs_keys, progress=not a.no_progress,
                  keep_every=a.keep_every, val_data=a.val_data, experiment=a.experiment)
    except (ConfigError, CheckpointError, ValueError) as e:
        print(f"kf-train: error: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        last = h["val"][-1] if h["val"] else {}
        print(json.dumps({"out": str(a.out), "checkpoint": str(Path(a.out) / "ckpt"), **last}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
