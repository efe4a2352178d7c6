"""`kf-analyze`: the paper's analysis numbers from Rerun recordings of kf-serve and kf-client.

    kf-analyze runs/srv.*.rrd runs/client.rrd [--json OUT] [--png OUT] [--alpha A] [--window 2]

Files are grouped by recording id (a server file and a client file of one session share it); per
recording, each control step t of an episode has the executed action (client ``action/executed``),
the env's events (client ``events``) and the energies of the chunk that was executed there (server
``energy/v_inv`` / ``energy/v_var``: the value logged last at t, i.e. the latest chunk covering t).

Definitions (ours; the paper gives none in closed form):
- event indicator: 1 at steps within +-``window`` (2) control steps of an env event of that episode, else 0;
- Event/Away ratio: mean v_inv energy on event steps / mean v_inv energy on the other steps
  (near 1: the invariant branch ignores events);
- Pearson correlation of v_var energy with the indicator, against the same correlation for a naive
  high-pass of the executed actions: per episode, RFFT of the actions along time, drop the bins the
  policy's rule would keep (bins by decreasing mean amplitude until they hold ``alpha`` of the
  Parseval energy; ``alpha`` from the recorded policy, default 0.85), inverse RFFT, energy = the sum of
  squares over action dimensions at each step.
Steps of all episodes of all recordings are pooled. The PNG shows the first ``--episodes-plotted``
(4) episodes side by side, each on its own time axis: v_inv energy, v_var energy and the naive
high-pass energy, the env's events (contact, grasp, release) as dashed lines in their colours.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from koopmanflow.telemetry.analysis import (DEFAULT_ALPHA, FORMS, energy_mask, event_indicator,  # noqa: F401
                                            form_series, naive_highpass_energy, pearson)
_SKIP_COLUMNS = ("rerun.controls.RowId", "log_time", "log_tick", "step")


# ---------------------------------------------------------------------------------------------- reading
@dataclass
class Entity:
    """Rows of one entity, in logging order: step (None when static) and {component: value}."""

    rows: list[tuple[bytes, int | None, dict]] = field(default_factory=list)

    def sort(self) -> None:
        self.rows.sort(key=lambda r: r[0])

    def latest(self, component: str) -> dict[int, object]:
        """step -> the value logged last at that step (for a component ending in ``component``)."""
        out: dict[int, object] = {}
        for _, step, values in self.rows:
            if step is None:
                continue
            for name, v in values.items():
                if name.endswith(component) and v is not None:
                    out[step] = v
        return out

    def steps(self) -> list[int]:
        return sorted({s for _, s, _ in self.rows if s is not None})

    def static(self, component: str):
        for _, step, values in self.rows:
            if step is None:
                for name, v in values.items():
                    if name.endswith(component):
                        return v
        return None


Recording = dict[str, Entity]  # entity path (no leading '/') -> Entity


def read_recordings(paths) -> dict[str, Recording]:
    """{recording id: {entity path: Entity}} of the recordings in the .rrd files, merged by id."""
    from koopmanflow.telemetry.rerun_io import import_rerun

    import_rerun()  # analytics off before rerun loads
    from rerun.chunk import RrdReader

    recs: dict[str, Recording] = defaultdict(lambda: defaultdict(Entity))
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise FileNotFoundError(f"no recording at {p}: pass .rrd files written by --rerun save:PATH.rrd")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # files of a killed process have no footer; still readable
            reader = RrdReader(p)
            for store in reader.recordings():
                rec = recs[store.recording_id]
                for chunk in reader.stream(store=store).to_chunks():
                    _add_chunk(rec[chunk.entity_path.lstrip("/")], chunk)
    for rec in recs.values():
        for ent in rec.values():
            ent.sort()
    return {k: dict(v) for k, v in recs.items()}


def _add_chunk(ent: Entity, chunk) -> None:
    rb = chunk.to_record_batch()
    cols = rb.schema.names
    ids = rb.column("rerun.controls.RowId").to_pylist()
    steps = rb.column("step").to_pylist() if "step" in cols else [None] * len(ids)
    comps = {n: rb.column(n).to_pylist() for n in cols if n not in _SKIP_COLUMNS}
    for i, row_id in enumerate(ids):
        ent.rows.append((bytes(row_id), steps[i], {n: _value(v[i]) for n, v in comps.items()}))


def _value(v):
    """A component cell as a flat numpy array (numbers), a str (text), or None."""
    if v is None:
        return None
    if isinstance(v, list) and v and isinstance(v[0], str):
        return v[0] if len(v) == 1 else " ".join(v)
    if isinstance(v, str):
        return v
    try:
        return np.asarray(v, np.float64).reshape(-1)
    except (TypeError, ValueError):
        return v


# ---------------------------------------------------------------------------------------------- the numbers
@dataclass
class Episode:
    recording: str
    index: int
    steps: np.ndarray  # recording timeline steps with an executed action and both energies
    e_inv: np.ndarray
    e_var: np.ndarray
    e_naive: np.ndarray
    indicator: np.ndarray
    events: list[int]  # event steps
    names: list[str]  # event texts


def recording_alpha(rec: Recording) -> float | None:
    doc = rec.get("policy").static("text") if "policy" in rec else None
    try:
        a = json.loads(doc).get("alpha") if isinstance(doc, str) else None
        return float(a) if a is not None else None
    except (ValueError, TypeError, AttributeError):
        return None


def episodes_of(rec_id: str, rec: Recording, alpha: float, window: int = 2) -> list[Episode]:
    """Split one recording into episodes (at ``episode/start``) and line up the per-step series."""
    missing = [e for e in ("energy/v_inv", "energy/v_var", "action/executed") if e not in rec]
    if missing:
        side = "kf-serve" if "action/executed" in rec else "kf-client"
        raise ValueError(f"recording {rec_id} has no {', '.join(missing)}: pass the {side} --rerun save file of the "
                         "same session too (both sides write the same recording id)")
    inv, var = rec["energy/v_inv"].latest("scalars"), rec["energy/v_var"].latest("scalars")
    act = rec["action/executed"].latest("scalars")
    ev = rec["events"].latest("text") if "events" in rec else {}
    starts = rec["episode/start"].steps() if "episode/start" in rec else [min(act)]
    bounds = starts + [max(act) + 1]
    out = []
    for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        steps = np.array([s for s in sorted(act) if a <= s < b and s in inv and s in var], np.int64)
        if len(steps) < 2:
            continue
        actions = np.stack([act[s] for s in steps])
        evs = sorted(s for s in ev if a <= s < b)
        out.append(Episode(recording=rec_id, index=i, steps=steps,
                           e_inv=np.array([inv[s][0] for s in steps]), e_var=np.array([var[s][0] for s in steps]),
                           e_naive=naive_highpass_energy(actions, alpha),
                           indicator=event_indicator(steps, evs, window), events=evs,
                           names=[str(ev[s]) for s in evs]))
    return out


def _numbers(eps: list[Episode]) -> dict:
    if not eps:
        return {"steps": 0, "episodes": 0, "events": 0, "event_steps": 0, "event_away_ratio_v_inv": None,
                "corr_v_var": None, "corr_naive_highpass": None,
                **{f"corr_{b}_{f}": None for b in ("v_var", "naive_highpass") for f in FORMS}}
    ind = np.concatenate([e.indicator for e in eps])
    inv = np.concatenate([e.e_inv for e in eps])
    on, off = ind > 0, ind == 0
    ratio = float(inv[on].mean() / inv[off].mean()) if on.any() and off.any() and inv[off].mean() > 0 else None
    return {"steps": int(len(ind)), "episodes": len(eps), "events": int(sum(len(e.events) for e in eps)),
            "event_steps": int(on.sum()), "event_away_ratio_v_inv": ratio,
            "corr_v_var": pearson(np.concatenate([e.e_var for e in eps]), ind),
            "corr_naive_highpass": pearson(np.concatenate([e.e_naive for e in eps]), ind),
            **{f"corr_{b}_{f}": pearson(*(np.concatenate(z) for z in zip(
                *(form_series(getattr(e, attr), e.indicator, f) for e in eps))))
               for b, attr in (("v_var", "e_var"), ("naive_highpass", "e_naive")) for f in FORMS},
            "mean_v_inv_event": float(inv[on].mean()) if on.any() else None,
            "mean_v_inv_away": float(inv[off].mean()) if off.any() else None}


def analyze(paths, *, alpha: float | None = None, window: int = 2) -> tuple[dict, list[Episode]]:
    """The numbers (pooled and per recording) and the episodes they came from."""
    recs = read_recordings(paths)
    if not recs:
        raise ValueError(f"no recordings in {', '.join(map(str, paths))}")
    per, all_eps, alphas, skipped = {}, [], {}, {}
    for rec_id, rec in recs.items():
        if "energy/v_inv" not in rec and "action/executed" not in rec:
            continue  # not a koopmanflow recording
        a = alpha if alpha is not None else (recording_alpha(rec) or DEFAULT_ALPHA)
        try:
            eps = episodes_of(rec_id, rec, a, window)
        except ValueError as e:  # one side of this session only (e.g. server.*.rrd of other sessions)
            skipped[rec_id] = str(e)
            continue
        alphas[rec_id] = a
        per[rec_id] = {"alpha": a, **_numbers(eps)}
        all_eps += eps
    if not per:
        if skipped:
            raise ValueError(next(iter(skipped.values())))
        raise ValueError("none of the recordings holds koopmanflow telemetry (energy/v_inv, action/executed)")
    res = {"files": [str(p) for p in paths], "window": window,
           "definitions": {"indicator": f"1 within +-{window} control steps of an env event",
                           "event_away_ratio_v_inv": "mean v_inv energy on event steps / elsewhere",
                           "corr_v_var": "Pearson r of v_var energy with the indicator",
                           "corr_naive_highpass": "Pearson r of the naive high-pass energy of the executed actions "
                                                  "(RFFT per episode, alpha of the energy dropped) with the indicator",
                           "corr_*_within": "the same with energy and indicator centred on each episode's mean",
                           "corr_*_change": "the same for the energy's frame-to-frame change |E_t - E_(t-1)|"},
           **_numbers(all_eps), "recordings": per}
    if skipped:  # analysed what is whole; say what was left out and why
        res["skipped_recordings"] = skipped
    return res, all_eps


EVENT_COLORS = {"contact": "tab:orange", "grasp": "tab:purple", "release": "tab:brown"}


def plot(eps: list[Episode], path: str | Path, recording: str | None = None, title: str = "",
         n_episodes: int = 4) -> str:
    """A figure a person reads: ``n_episodes`` episodes side by side, each on its own time axis (the
    step within the episode), three rows (v_inv energy, v_var energy, the naive high-pass energy of the
    executed actions), the env's events marked where they happen (contact, grasp, release; each its
    colour and named once in the legend). The episodes are the first ones of ``recording`` (default:
    every recording, in order)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    if n_episodes < 1:
        raise ValueError(f"--episodes-plotted must be >= 1, got {n_episodes}")
    sel = [e for e in eps if recording is None or e.recording == recording][:n_episodes]
    if not sel:
        raise ValueError(f"no episodes of recording {recording!r} to plot" if recording else "no episodes to plot")
    n = len(sel)
    fig, axes = plt.subplots(3, n, figsize=(3.2 * n + 1.2, 6.5), sharex="col", sharey="row", squeeze=False)
    rows = (("e_inv", "v_inv energy", "tab:blue"), ("e_var", "v_var energy", "tab:red"),
            ("e_naive", "naive high-pass\nenergy of the actions", "tab:gray"))
    seen: set[str] = set()
    for j, e in enumerate(sel):
        t = e.steps - e.steps[0]
        for i, (attr, label, color) in enumerate(rows):
            ax = axes[i, j]
            ax.plot(t, getattr(e, attr), color=color, lw=1.1)
            for s, name in zip(e.events, e.names):
                for kind in name.split(", "):
                    seen.add(kind)
                    ax.axvline(s - e.steps[0], color=EVENT_COLORS.get(kind, "k"), ls="--", lw=0.9, alpha=0.8)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(label)
        axes[0, j].set_title(f"episode {e.index}" + (f" ({len(e.events)} events)" if e.events else " (no events)"),
                             fontsize=9)
        axes[-1, j].set_xlabel("step in the episode")
    handles = [Line2D([], [], color=EVENT_COLORS.get(k, "k"), ls="--", label=k) for k in sorted(seen)]
    if handles:
        fig.legend(handles=handles, loc="upper right", fontsize=8, ncol=len(handles))
    fig.suptitle(title or "v_inv / v_var energies per episode, env events dashed", fontsize=10, x=0.4)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def _fmt(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="kf-analyze", description="The v_inv / v_var analysis numbers (Event/Away "
                                 "ratio, correlations with env events) from kf-serve and kf-client Rerun recordings.")
    ap.add_argument("paths", nargs="+", metavar="PATH.rrd", help="server and client .rrd files (grouped by recording id)")
    ap.add_argument("--json", default=None, metavar="OUT", help="write the numbers as JSON")
    ap.add_argument("--png", default=None, metavar="OUT", help="write the figure")
    ap.add_argument("--alpha", type=float, default=None, help="energy share of the dropped bins (default: the "
                    f"recorded policy's alpha, else {DEFAULT_ALPHA})")
    ap.add_argument("--window", type=int, default=2, help="control steps on each side of an event")
    ap.add_argument("--recording", default=None, help="recording id to plot (default: every recording, in order)")
    ap.add_argument("--episodes-plotted", type=int, default=4, metavar="N",
                    help="episodes in the figure, each on its own time axis (default 4)")
    a = ap.parse_args(argv)
    try:
        res, eps = analyze(a.paths, alpha=a.alpha, window=a.window)
        if a.png:
            res["png"] = plot(eps, a.png, a.recording, n_episodes=a.episodes_plotted)
    except (ValueError, FileNotFoundError) as e:
        print(f"kf-analyze: error: {e}", file=sys.stderr)
        return 2
    print(f"kf-analyze: {res['steps']} steps, {res['episodes']} episode(s), {res['events']} event(s) in "
          f"{len(res['recordings'])} recording(s): Event/Away v_inv {_fmt(res['event_away_ratio_v_inv'])}x, "
          f"corr v_var {_fmt(res['corr_v_var'])} vs naive high-pass {_fmt(res['corr_naive_highpass'])}"
          + "".join(f"; {f} {_fmt(res[f'corr_v_var_{f}'])} vs {_fmt(res[f'corr_naive_highpass_{f}'])}" for f in FORMS))
    for rec_id in res.get("skipped_recordings", {}):
        print(f"kf-analyze: left out recording {rec_id}: only one side of it was given", file=sys.stderr)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
