"""The decomposition's analysis numbers, numpy only: shared by kf-analyze (Rerun recordings,
koopmanflow/telemetry/analyze.py) and kf-eval (the episodes it runs, client/runner.py).

Definitions (ours; the paper gives none in closed form), per episode:
- event indicator: 1 at steps within +-``window`` (2) control steps of an env event, else 0;
- Event/Away ratio: mean v_inv energy on event steps / on the other steps (near 1: the invariant
  branch ignores events);
- Pearson r of the v_var energy with the indicator, against the same for a naive high-pass of the
  executed actions (RFFT along the episode, the bins the policy's rule would keep dropped, ``alpha``
  of the Parseval energy, inverse RFFT, energy = sum of squares over action dimensions at each step).
Steps of all episodes are pooled: ``episode_stats`` keeps the sums that pool exactly (``pool_stats``).

Two more readings of the same correlation, reported beside it for v_var and the high-pass alike
(``FORMS``), because the paper speaks of "frame-to-frame spikes" and a pooled r also counts how
episodes differ in level:
- ``within``: energy and indicator each minus its episode's mean (how v_var moves inside an episode);
- ``change``: the energy's frame-to-frame change |E_t - E_(t-1)| (0 at an episode's first step).
"""

from __future__ import annotations

import numpy as np

DEFAULT_ALPHA = 0.85


def energy_mask(amplitude: np.ndarray, alpha: float, n: int) -> np.ndarray:
    """The policy's rule (policy/hkffn.py): bins by decreasing amplitude (ties: lower first) until they
    hold ``alpha`` of the Parseval energy ``w_k amplitude_k^2``; ``n`` samples. Returns a bool mask."""
    w = np.full(amplitude.shape[0], 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    e = w * amplitude.astype(np.float64) ** 2
    mask = np.zeros(amplitude.shape[0], bool)
    total = float(e.sum())
    if total <= 0:
        mask[0] = True
        return mask
    acc = 0.0
    for k in sorted(range(len(e)), key=lambda k: (-float(amplitude[k]), k)):
        mask[k] = True
        acc += float(e[k])
        if acc >= alpha * total * (1 - 1e-9):
            break
    return mask


def naive_highpass_energy(actions: np.ndarray, alpha: float) -> np.ndarray:
    """Per step energy of the executed actions (L, A) after dropping the dominant (kept) RFFT bins."""
    x = np.asarray(actions, np.float64)
    L = x.shape[0]
    F = np.fft.rfft(x, axis=0)
    keep = energy_mask(np.abs(F).mean(axis=1), alpha, L)
    F[keep] = 0
    hp = np.fft.irfft(F, n=L, axis=0)
    e = (hp ** 2).sum(axis=1)
    # below float32 rounding of the input (relative amplitude ~1e-7): numerical noise, not signal
    e[e <= 1e-12 * float((x ** 2).sum(axis=1).mean())] = 0.0
    return e


def event_indicator(steps: np.ndarray, event_steps, window: int = 2) -> np.ndarray:
    """1.0 at steps within +-window of any event step, else 0.0."""
    steps = np.asarray(steps)
    ind = np.zeros(len(steps))
    for e in event_steps:
        ind[np.abs(steps - e) <= window] = 1.0
    return ind


def pearson(x: np.ndarray, y: np.ndarray) -> float | None:
    """Pearson's r, or None when either side is constant (no events, or a flat signal)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or np.std(x) == 0 or np.std(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])



FORMS: tuple[str, ...] = ("within", "change")
"""The secondary forms of the event correlation (module docstring); ``corr_v_var_<form>``."""


def form_series(x: np.ndarray, y: np.ndarray, form: str) -> tuple[np.ndarray, np.ndarray]:
    """One episode's (energy, indicator) in a secondary form (``FORMS``)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if form == "within":
        return x - x.mean(), y - y.mean()
    if form == "change":
        return np.abs(np.diff(x, prepend=x[:1])), y
    raise ValueError(f"unknown form {form!r}; expected one of {FORMS}")


def episode_stats(e_inv: np.ndarray, e_var: np.ndarray, actions: np.ndarray, event_steps, alpha: float,
                  window: int = 2, steps: np.ndarray | None = None) -> dict[str, float]:
    """The sums of one episode from which the pooled numbers follow exactly (``pool_stats``): for x in
    (v_var energy, naive high-pass energy) against the event indicator y: n, sum x, x^2, y, y^2, x y;
    and the v_inv energy's sums and counts on and off event steps. ``steps``: the step of each entry
    (default 0, 1, ...), against which ``event_steps`` are placed."""
    e_inv, e_var = np.asarray(e_inv, np.float64), np.asarray(e_var, np.float64)
    steps = np.arange(len(e_var)) if steps is None else np.asarray(steps)
    y = event_indicator(steps, event_steps, window)
    naive = naive_highpass_energy(actions, alpha) if len(actions) >= 2 else np.zeros(len(e_var))
    out = {"n": float(len(y)), "sy": float(y.sum()), "syy": float((y * y).sum()), "events": float(len(event_steps)),
           "inv_on": float(e_inv[y > 0].sum()), "n_on": float((y > 0).sum()),
           "inv_off": float(e_inv[y == 0].sum()), "n_off": float((y == 0).sum())}
    for name, x in (("var", e_var), ("naive", naive)):
        out.update({f"sx_{name}": float(x.sum()), f"sxx_{name}": float((x * x).sum()), f"sxy_{name}": float((x * y).sum())})
        fx, _ = form_series(x, y, "change")  # "within" follows from the sums above (_within)
        out.update({f"sx_{name}_change": float(fx.sum()), f"sxx_{name}_change": float((fx * fx).sum()),
                    f"sxy_{name}_change": float((fx * y).sum())})
    return out


def _within(s: dict) -> dict:
    """One episode's sums with energy and indicator centred on their episode means, from its plain sums
    (so kf-eval files written before the form existed give it too)."""
    n, sy = s["n"], s["sy"]
    out = {}
    for name in ("var", "naive"):
        sx = s[f"sx_{name}"]
        out.update({f"sx_{name}_within": 0.0, f"sxx_{name}_within": s[f"sxx_{name}"] - sx * sx / n,
                    f"sxy_{name}_within": s[f"sxy_{name}"] - sx * sy / n,
                    f"sy_{name}_within": 0.0, f"syy_{name}_within": s["syy"] - sy * sy / n})
    return out


def _pooled_r(t: dict, name: str) -> float | None:
    if f"sx_{name}" not in t:  # a form that stats from before it was added lack
        return None
    n, sx, sxx, sxy = t["n"], t[f"sx_{name}"], t[f"sxx_{name}"], t[f"sxy_{name}"]
    sy, syy = t.get(f"sy_{name}", t["sy"]), t.get(f"syy_{name}", t["syy"])
    vx, vy = n * sxx - sx * sx, n * syy - sy * sy
    if n < 2 or vx <= 1e-12 * max(1.0, n * sxx) or vy <= 0:
        return None  # a flat signal, or no events: no correlation
    return float((n * sxy - sx * sy) / np.sqrt(vx * vy))


def pool_stats(stats: list[dict]) -> dict:
    """The pooled numbers over episodes' ``episode_stats``: the correlations of v_var and of the naive
    high-pass with the events, v_inv's Event/Away ratio, and the counts behind them."""
    if not stats:
        return {"steps": 0, "events": 0, "event_steps": 0, "corr_v_var": None, "corr_naive_highpass": None,
                "event_away_ratio_v_inv": None, **{f"corr_{b}_{f}": None for b in ("v_var", "naive_highpass") for f in FORMS}}
    stats = [{**s, **_within(s)} if s["n"] > 0 else s for s in stats]
    t = {k: sum(s[k] for s in stats) for k in set.intersection(*(set(s) for s in stats))}
    ratio = None
    if t["n_on"] and t["n_off"] and t["inv_off"] > 0:
        ratio = float((t["inv_on"] / t["n_on"]) / (t["inv_off"] / t["n_off"]))
    return {"steps": int(t["n"]), "events": int(t["events"]), "event_steps": int(t["n_on"]),
            "corr_v_var": _pooled_r(t, "var"), "corr_naive_highpass": _pooled_r(t, "naive"),
            "event_away_ratio_v_inv": ratio,
            **{f"corr_{b}_{f}": _pooled_r(t, f"{n}_{f}") for b, n in (("v_var", "var"), ("naive_highpass", "naive"))
               for f in FORMS}}
