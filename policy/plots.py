"""Loss curves of a kf-train run as a PNG (when matplotlib is installed: the [viz] extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def plot_losses(history: dict[str, Any], path: str | Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    tr, va = history.get("train", []), history.get("val", [])
    if not tr:
        return None
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["step"] for r in tr]
    skip = {"step", "grad_norm", "lr", "elapsed_s"}
    for k in [k for k in tr[-1] if k not in skip]:
        a.plot(steps, [r.get(k, float("nan")) for r in tr], label=k, lw=1.5 if k == "loss" else 1.0)
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_title("training loss parts")
    a.legend(fontsize=7, ncol=2)
    for k in sorted({k for r in va for k in r if k != "step"}):
        b.plot([r["step"] for r in va], [r.get(k, float("nan")) for r in va], "o-", label=k)
    b.set_xlabel("step")
    b.set_title("held-out sample MSE (normalised actions)")
    if va:
        b.legend(fontsize=8)
    fig.suptitle(f"kf-train {history.get('run', {}).get('config', '')}")
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return path
