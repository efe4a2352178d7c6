"""Checkpoints: a directory with ``model.safetensors`` (EMA weights) and ``config.json`` (model config,
normaliser, observation and action spec, horizons, frequency mask, code revision, training metadata,
and the SHA-256 of the weights). Never a pickle. Writes are atomic (a temp directory renamed into
place), so a crash never leaves a half checkpoint that looks complete.

Training state for resuming (online weights, EMA weights, optimizer moments, step) lives in ``train_state/``
inside the run directory, in safetensors + JSON too.
"""

from __future__ import annotations

from koopmanflow import KoopmanflowError

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .config import model_config_from_dict, to_dict
from .model import KoopmanFlowNet
from .normalizer import Normalizer
from .shortcuts import Shortcuts

FORMAT = "koopmanflow-checkpoint"
FORMAT_VERSION = 1
WEIGHTS, CONFIG, RUN_CONFIG = "model.safetensors", "config.json", "run_config.json"


class CheckpointError(KoopmanflowError, RuntimeError):
    """A checkpoint is missing, corrupt, truncated or does not match the code."""


def code_revision() -> str:
    try:
        here = Path(__file__).resolve().parent
        r = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5)
        rev = r.stdout.strip() if r.returncode == 0 else "unknown"
        d = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=5)
        return rev + ("+dirty" if d.returncode == 0 and d.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_dir(final: Path, write) -> None:
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        write(tmp)
        old = final.parent / f".{final.name}.old-{os.getpid()}"
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}


def save_checkpoint(path: str | Path, model: KoopmanFlowNet, normalizer: Normalizer, obs_spec: dict,
                    name: str, default_nfe: int, training: dict[str, Any] | None = None,
                    action_low: list[float] | None = None, action_high: list[float] | None = None,
                    run_config: dict[str, Any] | None = None) -> Path:
    """Write the (EMA) model as a checkpoint directory at ``path``; ``run_config``: kf-train's resolved
    config of the run, written beside it as ``run_config.json`` (how the checkpoint was trained)."""
    path = Path(path)
    if action_low is None and "action" in normalizer.stats:
        action_low, action_high = normalizer.stats["action"]["min"], normalizer.stats["action"]["max"]

    def write(d: Path) -> None:
        save_file(_state(model), str(d / WEIGHTS))
        cfg = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": name,
            "model": to_dict(model.cfg),
            "obs_spec": obs_spec,
            "action_dim": model.action_dim,
            "action_low": action_low,
            "action_high": action_high,
            "horizon": model.cfg.horizon,
            "n_obs_steps": model.cfg.n_obs_steps,
            "n_action_steps": model.cfg.n_action_steps,
            "default_nfe": default_nfe,
            "normalizer": normalizer.to_dict(),
            "frequency_mask": model.frequency_mask(),
            "frequency_masks": model.frequency_masks(),
            "num_params": model.num_params(),
            "code_revision": code_revision(),
            "training": training or {},
            "weights_sha256": sha256(d / WEIGHTS),
        }
        (d / CONFIG).write_text(json.dumps(cfg, indent=2))
        if run_config is not None:
            (d / RUN_CONFIG).write_text(json.dumps(run_config, indent=1))

    _atomic_dir(path, write)
    return path


def resolve(path: str | Path) -> Path:
    """A checkpoint directory, or a kf-train run directory holding one in ``ckpt/``."""
    path = Path(path)
    if not (path / CONFIG).exists() and (path / "ckpt" / CONFIG).exists():
        return path / "ckpt"
    return path


def masks_of(cfg: dict[str, Any]) -> dict[str, dict]:
    """The frozen masks of a checkpoint's config.json, per HKFFN layer (hkffn.describe_mask); a
    checkpoint written before they were recorded per layer gives its terminal mask as ``readout``.
    Empty for a model without an HKFFN."""
    from .hkffn import describe_mask

    if cfg.get("frequency_masks"):
        return cfg["frequency_masks"]
    if cfg.get("frequency_mask"):
        return {"readout": describe_mask(cfg["frequency_mask"])}
    return {}


def read_config(path: str | Path) -> dict[str, Any]:
    path = resolve(path)
    cf = path / CONFIG
    if not path.is_dir():
        raise CheckpointError(f"no checkpoint directory at {path}: expected a folder with {WEIGHTS} and {CONFIG} (made by kf-train)")
    if not cf.exists() or not (path / WEIGHTS).exists():
        raise CheckpointError(f"{path} is not a complete checkpoint: it needs both {WEIGHTS} and {CONFIG}")
    try:
        cfg = json.loads(cf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cf} is not valid JSON ({e}): the checkpoint is corrupt; retrain or restore it") from e
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
        raise CheckpointError(f"{cf} is not a koopmanflow checkpoint config (format != {FORMAT!r})")
    if cfg.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{cf} has format_version {cfg.get('format_version')}, this code reads {FORMAT_VERSION}")
    return cfg


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[KoopmanFlowNet, dict[str, Any]]:
    """Load and verify a checkpoint; returns the model in eval mode, on the serving path
    (``Shortcuts.serving()``), and its config dict."""
    path = resolve(path)
    cfg = read_config(path)
    wf = path / WEIGHTS
    want = cfg.get("weights_sha256")
    if want and sha256(wf) != want:
        raise CheckpointError(f"{wf} does not match the SHA-256 recorded in {CONFIG}: the weights are corrupt or truncated")
    try:
        mcfg = model_config_from_dict(cfg["model"])
        model = KoopmanFlowNet(mcfg, cfg["obs_spec"], int(cfg["action_dim"]), shortcuts=Shortcuts.serving())
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path / CONFIG}: cannot build the model from it ({e})") from e
    try:
        state = load_file(str(wf), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{wf} is not a readable safetensors file ({e}): corrupt or truncated") from e
    own = model.state_dict()
    missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    bad = [k for k in own if k in state and own[k].shape != state[k].shape]
    if missing or extra or bad:
        raise CheckpointError(
            f"{wf} does not match the model in {CONFIG}: missing {missing[:5]}, unexpected {extra[:5]}, "
            f"wrong shapes {[(k, tuple(state[k].shape), tuple(own[k].shape)) for k in bad[:5]]}")
    model.load_state_dict(state)
    return model.to(device).eval(), cfg


# ---- training state (resume) ----

def save_train_state(run_dir: str | Path, model: torch.nn.Module, ema_model: torch.nn.Module, opt: torch.optim.Optimizer,
                     meta: dict[str, Any]) -> None:
    tensors: dict[str, torch.Tensor] = {}
    for k, v in _state(model).items():
        tensors[f"online.{k}"] = v
    for k, v in _state(ema_model).items():
        tensors[f"ema.{k}"] = v
    osd = opt.state_dict()
    for pid, st in osd["state"].items():
        for name, val in st.items():
            tensors[f"opt.{pid}.{name}"] = torch.as_tensor(val).detach().cpu().contiguous()
    groups = [{k: v for k, v in g.items()} for g in osd["param_groups"]]

    def write(d: Path) -> None:
        save_file(tensors, str(d / "state.safetensors"))
        (d / "state.json").write_text(json.dumps({"param_groups": groups, **meta}, indent=1))

    _atomic_dir(Path(run_dir) / "train_state", write)


def read_train_meta(run_dir: str | Path) -> dict[str, Any]:
    d = Path(run_dir) / "train_state"
    try:
        return json.loads((d / "state.json").read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"cannot resume from {d} ({e}); delete it to start over") from e


def load_train_state(run_dir: str | Path, model: torch.nn.Module, ema_model: torch.nn.Module, opt: torch.optim.Optimizer):
    d = Path(run_dir) / "train_state"
    try:
        tensors = load_file(str(d / "state.safetensors"))
        meta = json.loads((d / "state.json").read_text())
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"cannot resume from {d} ({e}); delete it to start over") from e
    model.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("online.")})
    ema_model.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
    state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta.pop("param_groups")})
    return meta
