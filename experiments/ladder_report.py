"""The ladder's and the ablations' tables and bar plot, from the per-episode JSON files of kf-eval.

    python experiments/ladder_report.py [--results results] [--png docs/ladder.png] [--json results/ladder/summary.json]
    python experiments/ladder_report.py --docs README.md docs/benchmarks.md [--check]

Reads ``results/ladder/<task>-<method>[-seen|-unseen].json`` (experiments/ladder.sh; method
``koopmanflow-dec05``: KoopmanFlow trained with L_decoupled at the paper's lambda_dec 0.5, the earlier
default) and ``results/experiments/ablation/<task>-<variant>[-nfe<K>].json`` (experiments/ablations.sh; the set
``<task>-dec05-<variant>.json`` holds the ablations run around that earlier default); prints the tables as
Markdown (success % over the episodes of each cell, the paper's figures beside them), writes their
numbers with the file behind each cell to ``--json`` and a bar plot of the ladder to ``--png``.
The MetaWorld and dexart-laptop cells trained with more seeds (``SEED=S experiments/ladder.sh``:
``results/experiments/seeds/metaworld-<task>-<method>-seed<S>.json``, ``dexart-laptop-<method>-<instances>-seed<S>.json``;
the ladder's own cell is seed 0) make a table of their own, each cell its seeds' success % and their mean.
A cell without its file is "not run"; a method with no cell run gets no row. Nothing here trains or
evaluates. ``--results results/experiments/held-out-one`` makes the tables of the earlier ladder, which held one
demonstration of each MetaWorld and Adroit task's ten (5 of dexart's 100) out of training.

The documents' tables are this report's: ``--docs FILE ...`` rewrites each block between
``<!-- ladder_report:NAME -->`` and ``<!-- /ladder_report -->`` in those files with the table NAME
(``doc_tables``), so that no figure of a table is copied by hand; ``--check`` writes nothing and exits
1 naming each block that differs from the results (tests/test_ladder_report.py runs it on the
repository's own docs).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import sys
from pathlib import Path

from koopmanflow.telemetry.analysis import FORMS, pool_stats

METHODS = (("koopmanflow", "KoopmanFlow (w/o L_decoupled)", 1), ("koopmanflow-dec05", "KoopmanFlow + L_decoupled (lambda_dec 0.5)", 1),
           ("cfm", "cfm", 1), ("fm", "fm", 10))
METAWORLD = ("drawer-open", "door-open", "button-press-topdown", "plate-slide", "window-open", "lever-pull")
# columns: (label, file stem under results/ladder/)
COLUMNS = [*((t, f"metaworld-{t}") for t in METAWORLD),
           ("dexart-laptop seen", "dexart-laptop-{m}-seen"), ("dexart-laptop unseen", "dexart-laptop-{m}-unseen"),
           ("dexart-bucket seen", "dexart-bucket-{m}-seen"), ("dexart-bucket unseen", "dexart-bucket-{m}-unseen"),
           ("adroit-door", "adroit-door")]
# the paper's KoopmanFlow figures, another simulator and protocol (its multi-task MetaWorld table,
# DexArt laptop, Adroit door); None where it gives none
# (dexart at NFE 1, its NFE table; adroit-door from its main table, which gives no NFE; ManiFlow's
# laptop figure at NFE 1 from its latency table, the bucket's at NFE 10, the only one it gives)
PAPER = {"KoopmanFlow": {"drawer-open": 100, "door-open": 100, "button-press-topdown": 100, "plate-slide": 100,
                         "window-open": 100, "lever-pull": 85, "dexart-laptop seen": 93.3, "dexart-bucket seen": 58.0,
                         "adroit-door": 86.3},
         "other": {"dexart-laptop seen": ("ManiFlow, NFE 1", 90.7), "dexart-bucket seen": ("ManiFlow, NFE 10", 35.3),
                   "adroit-door": ("3D ManiFlow", 80.3)}}
DEC_ROW = "with L_decoupled (lambda_dec 0.5, the paper)"
ABLATIONS = (("full", "KoopmanFlow (default)"), ("dec", DEC_ROW),
             ("mlp_readout", "HKFFN -> MLP readout"), ("no_reg", "without L_reg"), ("no_ct", "without L_CT"),
             ("dmd_advance", "DMD readout `advance`"), ("dmd_identity", "no DMD (K_loc = I)"))
# the ablations run around the earlier default (L_decoupled on at 0.5): files <task>-dec05-<variant>.json
ABLATIONS_DEC05 = (("full", "KoopmanFlow with L_decoupled (0.5)"), ("no_dec", "lambda_dec = 0"),
                   ("no_reg", "without L_reg"), ("dmd_advance", "DMD readout `advance`"),
                   ("dmd_identity", "no DMD (K_loc = I)"))


def _cell(path: Path) -> dict | None:
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    n = len(d["episodes"]) if isinstance(d.get("episodes"), list) else int(d.get("episodes", 0))
    ck = d.get("checkpoint") or {}
    tr = ck.get("training") or {}
    an = d.get("analysis") or {}
    per = [e["analysis"] for e in d.get("per_episode") or [] if e.get("analysis")]
    if per:  # the secondary forms (within an episode, frame-to-frame change) from the episodes' sums
        an = {**pool_stats(per), **an}
    return {"file": str(path), "successes": int(d["successes"]), "episodes": n, "success_pct": round(100 * d["success_rate"], 1),
            "nfe": d.get("nfe"), "steps": tr.get("steps"), "val_mse_nfe1": tr.get("val_mse_nfe1"),
            "seed": tr.get("seed"), "mask": mask_text(ck), "corr_v_var": an.get("corr_v_var"),
            "corr_naive_highpass": an.get("corr_naive_highpass"),
            **{f"corr_{b}_{f}": an.get(f"corr_{b}_{f}") for b in ("v_var", "naive_highpass") for f in FORMS}}


def mask_text(ck: dict) -> str | None:
    """The terminal HKFFN's frozen mask as a cell shows it ('kept 0,1 / var 2'; 'var EMPTY' for an idle
    variant branch); None where the file does not record it (kf-eval before the masks were recorded,
    or a model without an HKFFN)."""
    masks = ck.get("frequency_masks") or {}
    m = masks.get("readout") or next(iter(masks.values()), None)
    if not m:
        return None
    var = ",".join(map(str, m["bins_variant"])) or "EMPTY"
    return f"kept {','.join(map(str, m['bins_kept']))} / var {var}"


def _sub(results: Path, name: str) -> Path:
    """``results/experiments/<name>`` (today's layout), or ``<results>/<name>`` for a folder kept in the
    earlier one (``--results results/experiments/held-out-one``)."""
    today = results / "experiments" / name
    return today if today.is_dir() or not (results / name).is_dir() else results / name


def _stem(col_stem: str, method: str) -> str:
    return col_stem.format(m=method) if "{m}" in col_stem else f"{col_stem}-{method}"


def ladder(results: Path) -> dict:
    out = {}
    for key, label, nfe in METHODS:
        out[f"{label} NFE {nfe}"] = {col: _cell(results / "ladder" / f"{_stem(stem, key)}.json") for col, stem in COLUMNS}
    return out


def ablations(results: Path) -> dict:
    """{set name: rows} per task: ``<task>`` (around today's default) and ``<task>, with L_decoupled``
    (around the earlier default). The default's "with L_decoupled" row is that set's "full" cell
    when it has no file of its own (the same configuration)."""
    tasks = sorted({p.name.rsplit("-full", 1)[0].removesuffix("-dec05")
                    for p in (_sub(results, "ablation")).glob("*-full.json")})
    out = {}
    for task in tasks:
        for prefix, table, name in (("", ABLATIONS, task), ("dec05-", ABLATIONS_DEC05, f"{task}, with L_decoupled")):
            rows = {label: _cell(_sub(results, "ablation") / f"{task}-{prefix}{v}.json") for v, label in table}
            if not prefix and rows[DEC_ROW] is None:
                rows[DEC_ROW] = _cell(_sub(results, "ablation") / f"{task}-dec05-full.json")
            nfe = {f"KoopmanFlow NFE {k}": _cell(_sub(results, "ablation") / f"{task}-{prefix}full-nfe{k}.json") for k in (2, 5, 10)}
            if any(c is not None for c in nfe.values()):  # the NFE sweep where it was run
                rows.update(nfe)
            if any(c is not None for c in rows.values()):
                out[name] = rows
    return out


SEED_METHODS = (("koopmanflow", "KoopmanFlow (w/o L_decoupled)", 1), ("cfm", "cfm", 1), ("fm", "fm", 10))
# the columns of the seed table: (label, file stem under results/ladder/; results/experiments/seeds/ adds -seed<S>)
SEED_COLUMNS = [*((t, f"metaworld-{t}-{{m}}") for t in METAWORLD),
                ("dexart-laptop seen", "dexart-laptop-{m}-seen"), ("dexart-laptop unseen", "dexart-laptop-{m}-unseen")]


def _seed_cells(results: Path, stem: str) -> dict[int, dict]:
    """{seed: cell} of one ladder cell: seed 0 from results/ladder/<stem>.json, seeds S >= 1 from
    results/experiments/seeds/<stem>-seed<S>.json; seeds without a file are absent."""
    cells = {0: _cell(results / "ladder" / f"{stem}.json")}
    for f in _sub(results, "seeds").glob(f"{stem}-seed*.json"):
        seed = f.stem.rsplit("-seed", 1)[1]
        if seed.isdigit():
            cells[int(seed)] = _cell(f)
    return {k: c for k, c in sorted(cells.items()) if c is not None}


def seeds(results: Path) -> dict:
    """{method label: {column: {"seeds": {seed: success %}, "files": [...], "mean": mean %}}} over the
    MetaWorld and dexart-laptop cells: seed 0 is the ladder's cell, seeds S >= 1 their results/experiments/seeds
    files; a method with no second seed anywhere is left out. ``"MetaWorld mean"``: the mean of the
    six tasks' means when every task has the same number of seeds, else None."""
    out = {}
    for key, label, nfe in SEED_METHODS:
        row = {}
        for col, stem in SEED_COLUMNS:
            cells = _seed_cells(results, stem.format(m=key))
            if cells:
                pct = {k: cells[k]["success_pct"] for k in sorted(cells)}
                row[col] = {"seeds": pct, "files": [cells[k]["file"] for k in sorted(cells)],
                            "mean": round(sum(pct.values()) / len(pct), 1)}
        if not any(len(c["seeds"]) > 1 for c in row.values()):
            continue
        counts = {len(row[t]["seeds"]) for t in METAWORLD if t in row}
        full = all(t in row for t in METAWORLD) and len(counts) == 1
        row["MetaWorld mean"] = round(sum(row[t]["mean"] for t in METAWORLD) / len(METAWORLD), 1) if full else None
        out[f"{label} NFE {nfe}"] = row
    return out


def markdown_seeds(sd: dict) -> str:
    """The seed table; a dexart-laptop column only where some method has that cell at two seeds or more."""
    cols = [c for c, _ in SEED_COLUMNS
            if c in METAWORLD or any(len(row.get(c, {}).get("seeds", {})) > 1 for row in sd.values())]
    lines = ["| method | " + " | ".join(cols) + " | MetaWorld mean |", "| --- |" + " --- |" * (len(cols) + 1)]
    for name, row in sd.items():
        cells = []
        for t in cols:
            c = row.get(t)
            cells.append("not run" if c is None else
                         " / ".join(f"{v:g}" for v in c["seeds"].values()) + (f" ({c['mean']:g})" if len(c["seeds"]) > 1 else ""))
        mean = row["MetaWorld mean"]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {'-' if mean is None else f'{mean:.1f}'} |")
    return "\n".join(lines)


CLAIM_METHODS = (("koopmanflow", "KoopmanFlow (w/o L_decoupled) NFE 1"), ("cfm", "cfm NFE 1"))
CLAIM_BESIDE = (("mlp_readout", "HKFFN -> MLP readout"), ("dmd_identity", "KoopmanFlow with K_loc = I"))


def bucket_claim(results: Path) -> dict | None:
    """The pre-registered dexart-bucket test (docs/benchmarks.md, experiments/bucket_claim.sh) from
    ``results/bucket-claim/<method>-seed<S>-{seen,unseen}.json``: each method's cells, its pooled
    success over them, and the verdict of the rule written down before the runs: the pooled gap
    (KoopmanFlow - cfm, points) >= +10 supports the paper's +22.7, <= 0 contradicts it, between is
    inconclusive. The verdict is given only when both methods have the same cells, all six."""
    d = results / "bucket-claim"
    if not d.is_dir():
        return None
    out: dict = {"methods": {}, "beside": {}}
    for key, label in (*CLAIM_METHODS, *CLAIM_BESIDE):
        cells = {}
        for f in sorted(d.glob(f"{key}-seed*-*.json")):
            seed, _, inst = f.stem.removeprefix(f"{key}-seed").partition("-")
            if seed.isdigit() and inst in ("seen", "unseen"):
                cells[f"seed{seed} {inst}"] = _cell(f)
        if not cells:
            continue
        k = sum(c["successes"] for c in cells.values())
        n = sum(c["episodes"] for c in cells.values())
        row = {"cells": cells, "successes": k, "episodes": n, "pooled_pct": round(100 * k / n, 1)}
        out["methods" if key in dict(CLAIM_METHODS) else "beside"][label] = row
    kf, cf = (out["methods"].get(label) for _, label in CLAIM_METHODS)
    out["verdict"] = None
    if kf and cf and set(kf["cells"]) == set(cf["cells"]) and len(kf["cells"]) == 6:
        p1, p2 = kf["successes"] / kf["episodes"], cf["successes"] / cf["episodes"]
        gap = round(100 * (p1 - p2), 9)  # 0.6 - 0.5 is 0.0999..: the rule's edges are whole points
        se = 100 * (p1 * (1 - p1) / kf["episodes"] + p2 * (1 - p2) / cf["episodes"]) ** 0.5
        verdict = "supports the paper" if gap >= 10 else "contradicts the paper" if gap <= 0 else "inconclusive"
        out["verdict"] = {"gap_points": round(gap, 1), "se_points": round(se, 1), "verdict": verdict,
                          "rule": ">= +10 supports the paper's +22.7; <= 0 contradicts it; between: inconclusive"}
    return out


def _corrs(cell: dict) -> str:
    """v_var's and the naive high-pass's event correlations, pooled and within episodes: table cells."""
    keys = ("corr_v_var", "corr_naive_highpass", "corr_v_var_within", "corr_naive_highpass_within")
    return " | ".join("-" if cell.get(k) is None else f"{cell[k]:.3f}" for k in keys)


def markdown_claim(bc: dict) -> str:
    cols = [f"seed{s} {i}" for s in (0, 1, 2) for i in ("seen", "unseen")]
    lines = ["| method | " + " | ".join(cols) + " | pooled | frozen mask (seed 0) |", "| --- |" + " --- |" * (len(cols) + 2)]
    for label, row in {**bc["methods"], **bc["beside"]}.items():
        c0 = row["cells"].get("seed0 seen") or next(iter(row["cells"].values()))
        lines.append(f"| {label} | " + " | ".join(_fmt(row["cells"].get(c)) if c in row["cells"] else "" for c in cols)
                     + f" | {row['successes']}/{row['episodes']} = {row['pooled_pct']:g} | {c0['mask'] or '-'} |")
    corr = [(label, c, row["cells"][c]) for label, row in {**bc["methods"], **bc["beside"]}.items()
            for c in cols if c in row["cells"] and row["cells"][c].get("corr_naive_highpass") is not None]
    if corr:
        lines += ["", "v_var's correlation with the env's events against the naive high-pass's (kf-eval's analysis; "
                      "the paper: 0.228 against 0.038; within: each episode centred on its mean):", "",
                  "| method | cell | v_var | naive high-pass | v_var within | high-pass within |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for label, c, cell in corr:
            lines.append(f"| {label} | {c} | {_corrs(cell)} |")
    v = bc.get("verdict")
    lines += ["", "Verdict: " + ("not yet (both methods need all six cells)" if v is None else
                                 f"gap {v['gap_points']:+.1f} points (SE {v['se_points']:.1f}): **{v['verdict']}** "
                                 f"(rule: {v['rule']})")]
    return "\n".join(lines)


H16_VARIANTS = (("koopmanflow", "KoopmanFlow, onestep"), ("forecast", "KoopmanFlow, forecast"),
                ("rank2", "KoopmanFlow, rank 2"), ("cfm", "cfm"))
H16_COLUMNS = (("dexart-bucket seen", "dexart-bucket", "-seen"), ("dexart-bucket unseen", "dexart-bucket", "-unseen"),
               ("metaworld-hammer", "metaworld-hammer", ""), ("metaworld-dial-turn", "metaworld-dial-turn", ""))


def h16(results: Path) -> dict | None:
    """The T = 16 table (``cells.sh`` GROUP=h16): per variant and column, the cells of every training
    seed from ``results/h16/h16-<task>-<variant>-seed<S>[-seen|-unseen].json``, and their mean."""
    d = results / "h16"
    if not d.is_dir():
        return None
    out = {}
    for key, label in H16_VARIANTS:
        row = {}
        for col, task, suffix in H16_COLUMNS:
            cells = {}
            for f in sorted(d.glob(f"h16-{task}-{key}-seed*{suffix}.json")):
                seed = f.stem.removeprefix(f"h16-{task}-{key}-seed").removesuffix(suffix)
                if seed.isdigit():
                    cells[int(seed)] = _cell(f)
            row[col] = None if not cells else {"seeds": cells, "mean_pct": round(
                sum(c["success_pct"] for c in cells.values()) / len(cells), 1)}
        out[label] = row
    return out if any(c for row in out.values() for c in row.values()) else None


def markdown_h16(tab: dict) -> str:
    """The T = 16 table: per method and cell the success % of each seed, the first seed's mask and held-out MSE."""
    cols = [c for c, _, _ in H16_COLUMNS]
    lines = ["| method | " + " | ".join(cols) + " |", "| --- |" + " --- |" * len(cols)]
    for label, row in tab.items():
        cells = []
        for c in cols:
            x = row[c]
            if x is None:
                cells.append("not run")
                continue
            figs = " / ".join(f"{v['success_pct']:g}" for _, v in sorted(x["seeds"].items()))
            first = x["seeds"][min(x["seeds"])]
            mse = "" if first["val_mse_nfe1"] is None else f", MSE {first['val_mse_nfe1']:.2g}"
            cells.append(figs + (f" ({x['mean_pct']:g})" if len(x["seeds"]) > 1 else "")
                         + f" [{first['mask'] or 'no HKFFN'}{mse}]")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


BUDGET_METHODS = (("koopmanflow", "KoopmanFlow"), ("cfm", "cfm"))


def budget(results: Path) -> dict | None:
    """The budget-and-seeds table (experiments/budget_seeds.sh): per task, method and budget the cells of
    every training seed from ``results/budget/<task>-ladder-metaworld-<method>-seed<S>-steps<N>.json`` (the
    task from each file's env), their mean, the spread between seeds (max - min) and their standard deviation."""
    d = results / "budget"
    if not d.is_dir():
        return None
    out: dict = {}
    for key, label in BUDGET_METHODS:
        for f in sorted(d.glob(f"*ladder-metaworld-{key}-seed*-steps*.json")):
            seed, steps = f.stem.split(f"ladder-metaworld-{key}-seed", 1)[1].split("-steps")
            task = json.loads(f.read_text()).get("env", "?")
            row = out.setdefault(task, {}).setdefault(label, {}).setdefault(int(steps), {"seeds": {}})
            row["seeds"][int(seed)] = _cell(f)
    for task in out.values():
        for by_steps in task.values():
            for row in by_steps.values():
                pct = [c["success_pct"] for c in row["seeds"].values()]
                row["mean_pct"] = round(sum(pct) / len(pct), 1)
                row["spread_pct"] = round(max(pct) - min(pct), 1)
                row["sd_pct"] = round(statistics.pstdev(pct) if len(pct) > 1 else 0.0, 1)
    return out or None


def markdown_budget(tab: dict) -> str:
    lines = ["| task | method | steps | success % per seed | mean | spread (max - min) | held-out MSE (mean) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for task, methods in sorted(tab.items()):
        if task not in BUDGET_TASKS:  # the ladder's other tasks at the chosen budget: their own table
            continue
        for label, by_steps in methods.items():
            for steps, row in sorted(by_steps.items()):
                seeds = sorted(row["seeds"].items())
                mse = [c["val_mse_nfe1"] for _, c in seeds if c["val_mse_nfe1"] is not None]
                lines.append(f"| {task} | {label} | {steps} | " + " / ".join(f"{c['success_pct']:g}" for _, c in seeds)
                             + f" | {row['mean_pct']:g} | {row['spread_pct']:g} | "
                             + (f"{sum(mse) / len(mse):.2g}" if mse else "-") + " |")
    return "\n".join(lines)


BUDGET_TASKS = ("metaworld-plate-slide", "metaworld-lever-pull")  # experiments/budget_seeds.sh's own TASKS
BUDGET_STEPS = (1500, 4000, 8000)
BUDGET_RANGE = 20  # docs/benchmarks.md's pre-registered rule: every (task, method) range below 20 points
LADDER_SEEDS = 3
# the ladder's tasks trained by the MetaWorld recipe (ladder-metaworld-<method>: adroit-door too), whose budget the rule sets
LADDER_AT = (*((t, f"metaworld-{t}") for t in METAWORLD), ("adroit-door", "adroit-door"))


def chosen_budget(tab: dict | None) -> dict:
    """docs/benchmarks.md's rule for the ladder's budget: the smallest of BUDGET_STEPS at which every
    (task, method) of the budget study has its 3 seeds with a range below BUDGET_RANGE points; where
    none does, the largest. ``steps`` stays None while a budget it depends on lacks a seed, unless only
    the largest is left: then it is the largest either way."""
    tab = tab or {}
    per: dict = {}
    for n in BUDGET_STEPS:
        rows = [tab.get(task, {}).get(label, {}).get(n) for task in BUDGET_TASKS for _, label in BUDGET_METHODS]
        complete = all(r is not None and len(r["seeds"]) >= LADDER_SEEDS for r in rows)
        worst = max((r["spread_pct"] for r in rows if r is not None), default=None)
        per[n] = {"complete": complete, "max_spread_pct": worst, "qualifies": complete and worst < BUDGET_RANGE}
    steps, why = BUDGET_STEPS[-1], f"no budget qualifies (each has a seed range of {BUDGET_RANGE} points or more): the largest"
    for n in BUDGET_STEPS:
        if per[n]["qualifies"]:
            steps, why = n, f"every seed range below {BUDGET_RANGE} points"
            break
        if not per[n]["complete"]:
            if n == BUDGET_STEPS[-1]:
                why = f"the smaller budgets failed: {n} by the rule or its fallback, its own row still running"
            else:
                steps, why = None, f"waiting for the {n}-step row"
            break
    return {"steps": steps, "why": why, "by_steps": per}


def _se_binom(p1: float, n1: int, p2: float, n2: int) -> float:
    return 100 * math.sqrt(p1 * (1 - p1) / n1 + p2 * (1 - p2) / n2)


# the dexart columns beside it, each at its own recipe (100 demonstrations, 4000 x 128): the laptop's seeds
# from the ladder (seed 0) and results/experiments/seeds, the bucket's from its pre-registered test, whose
# pooled verdict stands for it (so its columns give no verdict of their own)
DEXART_AT = ("dexart-laptop seen", "dexart-laptop unseen", "dexart-bucket seen", "dexart-bucket unseen")


def dexart_seeds(results: Path, bc: dict | None) -> dict:
    """{column: {method label: {seed: cell}}} for DEXART_AT, KoopmanFlow and cfm: the laptop's seeds as the
    seed table finds them, the bucket's from the bucket test (``bc``, bucket_claim's)."""
    out: dict = {}
    claim = dict(CLAIM_METHODS)
    for col in DEXART_AT:
        task, inst = col.split()
        for key, label in BUDGET_METHODS:
            if task == "dexart-laptop":
                cells = _seed_cells(results, f"{task}-{key}-{inst}")
            else:
                row = ((bc or {}).get("methods") or {}).get(claim[key]) or {"cells": {}}
                cells = {int(k.split()[0].removeprefix("seed")): c for k, c in sorted(row["cells"].items())
                         if k.endswith(f" {inst}")}
            if cells:
                out.setdefault(col, {})[label] = cells
    return out


def _over_seeds(cells: list[dict]) -> tuple[dict, float]:
    """One method's cell over its seeds (mean %, range, SD, pooled successes) and its unrounded mean."""
    pct = [c["success_pct"] for c in cells]
    mean = sum(pct) / len(pct)
    return {"seeds": len(pct), "mean_pct": round(mean, 1), "min_pct": min(pct), "max_pct": max(pct),
            "sd_pct": statistics.stdev(pct) if len(pct) > 1 else None,
            "successes": sum(c["successes"] for c in cells), "episodes": sum(c["episodes"] for c in cells),
            "steps": sorted({c["steps"] for c in cells if c.get("steps")})}, mean


def _gap_se(a: dict, b: dict) -> float:
    """The gap's SE by the pre-registered rule (experiments/README.md): the larger of the seeds' and the episodes'."""
    return max(math.sqrt(a["sd_pct"] ** 2 / a["seeds"] + b["sd_pct"] ** 2 / b["seeds"]),
               _se_binom(a["successes"] / a["episodes"], a["episodes"], b["successes"] / b["episodes"], b["episodes"]))


def _gap(a: dict | None, b: dict | None, mean_a: float, mean_b: float) -> dict | None:
    """The pre-registered comparison of two methods' cells: the gap of the means and its SE, a lead at
    >= 2 SE; None until both have their 3 seeds."""
    if not (a and b and a["seeds"] >= LADDER_SEEDS and b["seeds"] >= LADDER_SEEDS):
        return None
    gap, se = mean_a - mean_b, _gap_se(a, b)
    return {"points": round(gap, 1), "se": round(se, 1), "verdict": _verdict(gap, se)}


def ladder_at(tab: dict | None, steps: int, dexart: dict | None = None) -> dict:
    """The MetaWorld ladder at one budget from the budget folder's cells: per task and method the mean
    success % over its seeds with their range, and docs/benchmarks.md's pre-registered comparison
    (KoopmanFlow minus cfm, its SE the larger of the seeds' and the episodes', a lead at >= 2 SE);
    the MetaWorld mean (its six tasks; adroit-door beside them) likewise once each has its 3 seeds a method.
    ``dexart`` (dexart_seeds): the dexart columns at their own recipe, judged the same way but the bucket's
    (``"gap": "the bucket test"``: its pooled, pre-registered verdict)."""
    tab, dexart = tab or {}, dexart or {}
    out: dict = {"steps": steps, "tasks": {}}
    ses, gaps, means = [], [], {label: [] for _, label in BUDGET_METHODS}
    for t, env in (*LADDER_AT, *((c, None) for c in DEXART_AT)):
        cell: dict = {}
        raw: dict = {}  # the unrounded means the gaps are taken from
        for _, label in BUDGET_METHODS:
            if env is None:
                cells = list(dexart.get(t, {}).get(label, {}).values())
            else:
                row = tab.get(env, {}).get(label, {}).get(steps)
                cells = list(row["seeds"].values()) if row else []
            cell[label], raw[label] = _over_seeds(cells) if cells else (None, None)
        (ka, a), (kb, b) = ((label, cell[label]) for _, label in BUDGET_METHODS)
        cell["gap"] = _gap(a, b, raw[ka], raw[kb])
        if cell["gap"] and t.startswith("dexart-bucket"):
            cell["gap"] = "the bucket test"
        elif cell["gap"] and t in METAWORLD:
            gaps.append(raw[ka] - raw[kb])
            ses.append(_gap_se(a, b))
            for label in (ka, kb):
                means[label].append(raw[label])
        if env is None and a is None and b is None:
            continue
        out["tasks"][t] = cell
    if len(gaps) == len(METAWORLD):
        gap, se = sum(gaps) / len(gaps), math.sqrt(sum(s * s for s in ses)) / len(ses)
        out["metaworld_mean"] = {**{label: round(sum(m) / len(m), 1) for label, m in means.items()},
                                 "gap": {"points": round(gap, 1), "se": round(se, 1), "verdict": _verdict(gap, se)}}
    else:
        out["metaworld_mean"] = None
    return out


def _verdict(gap: float, se: float) -> str:
    kf, cfm = (label for _, label in BUDGET_METHODS)
    if gap > 0 and gap >= 2 * se:
        return f"{kf} leads"
    if gap < 0 and -gap >= 2 * se:
        return f"{cfm} leads"
    return "within noise"


def markdown_ladder_at(lad: dict) -> str:
    """The ladder at its budget: the MetaWorld tasks, their mean, then adroit-door and the dexart columns."""
    mw = [t for t in lad["tasks"] if t in METAWORLD]
    rest = [t for t in lad["tasks"] if t not in METAWORLD]
    mm = lad["metaworld_mean"]

    def fig(c: dict | None) -> str:
        if c is None:
            return "not run"
        return (f"{c['mean_pct']:g} ({c['min_pct']:g}-{c['max_pct']:g})"
                + ("" if c["seeds"] >= LADDER_SEEDS else f", {c['seeds']} of {LADDER_SEEDS} seeds"))

    def gap(g: dict | str | None) -> str:
        return "-" if g is None else g if isinstance(g, str) else f"{g['points']:+g} (SE {g['se']:g}): {g['verdict']}"

    def head(t: str) -> str:  # a dexart column at its own recipe says so
        steps = sorted({n for c in lad["tasks"][t].values() if isinstance(c, dict) and "steps" in c for n in c["steps"]})
        return t if not t.startswith("dexart") or not steps else f"{t} ({'/'.join(map(str, steps))} steps)"

    lines = ["| method | " + " | ".join([*mw, "MetaWorld mean", *map(head, rest)]) + " |", "| --- |" + " --- |" * (len(mw) + 1 + len(rest))]
    for _, label in BUDGET_METHODS:
        cells = [*(fig(lad["tasks"][t][label]) for t in mw), f"{mm[label]:g}" if mm else "-",
                 *(fig(lad["tasks"][t][label]) for t in rest)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    cells = [*(gap(lad["tasks"][t]["gap"]) for t in mw), gap(mm["gap"] if mm else None),
             *(gap(lad["tasks"][t]["gap"]) for t in rest)]
    lines.append("| gap (KoopmanFlow - cfm) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


_COMPACT_COLUMNS = "MetaWorld, 6 tasks (mean) | dexart-laptop seen / unseen | dexart-bucket seen / unseen | adroit-door |"


def _compact_paper_row() -> str:
    """The README tables' last row: the paper's KoopmanFlow in the compact columns."""
    paper = PAPER["KoopmanFlow"]
    return (f"| paper: KoopmanFlow (NFE 1; adroit: its main table) | {sum(paper[t] for t in METAWORLD) / len(METAWORLD):.1f} | "
            f"{paper['dexart-laptop seen']:g} | {paper['dexart-bucket seen']:g} | {paper['adroit-door']:g} |")


def markdown_compact_at(lad: dict, bc: dict | None) -> str:
    """The README's form of the ladder at its budget: KoopmanFlow and cfm as the means of their seeds
    (MetaWorld as the mean of its six tasks, seen / unseen in one cell), the gap by the pre-registered
    rule (the bucket's: the bucket test's pooled verdict), and the paper's row."""
    tasks, mm = lad["tasks"], lad["metaworld_mean"]

    def fig(t: str, label: str) -> str:
        c = tasks.get(t, {}).get(label)
        return "not run" if c is None else f"{c['mean_pct']:g}" + ("" if c["seeds"] >= LADDER_SEEDS else f" ({c['seeds']} of {LADDER_SEEDS} seeds)")

    def mean(label: str) -> str:
        if mm:
            return f"{mm[label]:g}"
        done = sum(bool(tasks.get(t, {}).get("gap")) for t in METAWORLD)
        return f"{done} of {len(METAWORLD)} tasks at {LADDER_SEEDS} seeds"

    def gap(g: dict | str | None) -> str:
        if g is None:
            return "-"
        if isinstance(g, str):  # the bucket: its test's pooled verdict
            v = (bc or {}).get("verdict")
            return "the bucket test" if v is None else f"{v['gap_points']:+g} (SE {v['se_points']:g}): {v['verdict']}"
        return f"{g['points']:+g} (SE {g['se']:g}): {g['verdict']}"

    def gaps(*ts: str) -> str:  # seen / unseen: one verdict said once where both have it
        got = [gap(tasks.get(t, {}).get("gap")) for t in ts]
        if len(set(got)) == 1:
            return got[0]
        figs, verdicts = zip(*(g.rsplit(": ", 1) if ": " in g else (g, "") for g in got))
        return " / ".join(figs) + (f": {verdicts[0]}" if len(set(verdicts)) == 1 else ": " + " / ".join(verdicts))

    dx_steps = sorted({n for t in DEXART_AT for c in tasks.get(t, {}).values() if isinstance(c, dict) and "steps" in c
                       for n in c["steps"]})
    budget = f"MetaWorld, adroit {lad['steps']} x 128" + (f"; dexart {'/'.join(map(str, dx_steps))} x 128" if dx_steps else "")
    lines = [f"| method (NFE 1, the mean of {LADDER_SEEDS} seeds; {budget}) | {_COMPACT_COLUMNS}", "| --- | --- | --- | --- | --- |"]
    full = {key: name for key, name, _ in SEED_METHODS}  # the rows say what they were trained without
    for key, label in BUDGET_METHODS:
        name = full[key]
        lines.append(f"| {name} | {mean(label)} | {fig('dexart-laptop seen', label)} / {fig('dexart-laptop unseen', label)} | "
                     f"{fig('dexart-bucket seen', label)} / {fig('dexart-bucket unseen', label)} | {fig('adroit-door', label)} |")
    lines.append(f"| gap (KoopmanFlow - cfm) | {gap(mm['gap'] if mm else None)} | {gaps('dexart-laptop seen', 'dexart-laptop unseen')} | "
                 f"{gaps('dexart-bucket seen', 'dexart-bucket unseen')} | {gaps('adroit-door')} |")
    lines.append(_compact_paper_row())
    return "\n".join(lines)


def _rows_run(lad: dict) -> dict:
    """The ladder's rows with at least one cell run (a method not trained at all gets no row)."""
    return {k: row for k, row in lad.items() if any(c is not None for c in row.values())}


def _fmt(c: dict | None) -> str:
    return "not run" if c is None else f"{c['success_pct']:g}"


def _mean_metaworld(row: dict) -> str:
    cells = [row[t] for t in METAWORLD]
    if any(c is None for c in cells):
        return "-"
    return f"{sum(c['success_pct'] for c in cells) / len(cells):.1f}"


def markdown(lad: dict, abl: dict) -> str:
    cols = [c for c, _ in COLUMNS]
    lines = ["| method | " + " | ".join(cols) + " | MetaWorld mean |", "| --- |" + " --- |" * (len(cols) + 1)]
    for row_name, row in _rows_run(lad).items():
        lines.append(f"| {row_name} | " + " | ".join(_fmt(row[c]) for c in cols) + f" | {_mean_metaworld(row)} |")
    paper = PAPER["KoopmanFlow"]
    lines.append("| paper: KoopmanFlow | " + " | ".join(f"{paper[c]:g}" if c in paper else "" for c in cols)
                 + f" | {sum(paper[t] for t in METAWORLD) / len(METAWORLD):.1f} |")
    other = PAPER["other"]
    lines.append("| paper: best baseline | " + " | ".join(f"{other[c][1]:g} ({other[c][0]})" if c in other else "" for c in cols)
                 + " | |")
    for task, rows in abl.items():
        lines += ["", f"Ablations on {task} (success %, held-out NFE-1 MSE):", "", "| variant | success % | held-out MSE |",
                  "| --- | --- | --- |"]
        for name, c in rows.items():
            mse = "" if c is None or c["val_mse_nfe1"] is None else f"{c['val_mse_nfe1']:.5f}"
            lines.append(f"| {name} | {_fmt(c)} | {mse} |")
    return "\n".join(lines)


def _pair(row: dict, a: str, b: str) -> str:
    if row[a] is None and row[b] is None:
        return "not run"
    return f"{_fmt(row[a])} / {_fmt(row[b])}"


def markdown_compact(lad: dict) -> str:
    """The README's table: MetaWorld as the mean of its six tasks, seen / unseen in one cell."""
    lines = [f"| method (NFE) | {_COMPACT_COLUMNS}", "| --- | --- | --- | --- | --- |"]
    for row_name, row in _rows_run(lad).items():
        mw = _mean_metaworld(row)
        done = sum(row[t] is not None for t in METAWORLD)
        if mw == "-" and done:
            mw = f"{done} of 6 run"
        elif mw == "-":
            mw = "not run"
        lines.append(f"| {row_name} | {mw} | {_pair(row, 'dexart-laptop seen', 'dexart-laptop unseen')} | "
                     f"{_pair(row, 'dexart-bucket seen', 'dexart-bucket unseen')} | {_fmt(row['adroit-door'])} |")
    lines.append(_compact_paper_row())
    return "\n".join(lines)


def _seed_figs(pcts: list[float]) -> str:
    """One cell's seeds as a table shows them: '54 / 72 / 100: 75.3 (46)' (mean, range); one seed alone."""
    figs = " / ".join(f"{v:g}" for v in pcts)
    return figs if len(pcts) < 2 else f"{figs}: {round(sum(pcts) / len(pcts), 1):g} ({max(pcts) - min(pcts):g})"


def markdown_budget_compact(tab: dict) -> str:
    """docs/benchmarks.md's budget table: a row per task and method of the budget study with a cell run,
    a column per budget, each cell its seeds' success % with their mean and range."""
    lines = ["| task | method | " + " | ".join(f"{n} steps" for n in BUDGET_STEPS) + " |",
             "| --- | --- |" + " --- |" * len(BUDGET_STEPS)]
    for task in BUDGET_TASKS:
        for _, label in BUDGET_METHODS:
            rows = tab.get(task, {}).get(label, {})
            if not rows:  # nothing of this task and method run: no row
                continue
            cells = ["not run" if n not in rows else _seed_figs([c["success_pct"] for _, c in sorted(rows[n]["seeds"].items())])
                     for n in BUDGET_STEPS]
            lines.append(f"| {task.removeprefix('metaworld-')} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_claim_compact(bc: dict) -> str:
    """docs/benchmarks.md's bucket-test table: successes of 50 per seed (seen / unseen), the pooled
    success, each seed's held-out MSE; then the verdict by the pre-registered rule."""
    lines = ["| method | seed 0 seen / unseen | seed 1 | seed 2 | pooled | held-out MSE, seeds 0 / 1 / 2 |",
             "| --- | --- | --- | --- | --- | --- |"]
    for beside, rows in ((False, bc["methods"]), (True, bc["beside"])):
        for label, row in rows.items():
            cells, mses = [], []
            for s in (0, 1, 2):
                got = [row["cells"].get(f"seed{s} {i}") for i in ("seen", "unseen")]
                cells.append("" if all(c is None for c in got) else
                             " / ".join("-" if c is None else str(c["successes"]) for c in got))
                mse = next((c["val_mse_nfe1"] for c in got if c and c["val_mse_nfe1"] is not None), None)
                if mse is not None:
                    mses.append(f"{mse:.5f}")
            lines.append(f"| {'beside it: ' if beside else ''}{label} | " + " | ".join(cells)
                         + f" | {row['successes']}/{row['episodes']} = {row['pooled_pct']:g} % | {' / '.join(mses) or '-'} |")
    v = bc.get("verdict")
    lines += ["", "**Verdict by the rule: " + ("not yet** (both methods need all six cells)" if v is None else
                                               f"a pooled gap of {v['gap_points']:+.1f} points (SE {v['se_points']:.1f}): "
                                               f"{v['verdict']}**")]
    return "\n".join(lines)


def markdown_ablation_rows(rows: dict) -> str:
    """One ablation set's rows that were run: variant, success %, held-out NFE-1 MSE."""
    lines = ["| variant | success % | held-out MSE |", "| --- | --- | --- |"]
    for name, c in rows.items():
        if c is not None:
            mse = "" if c["val_mse_nfe1"] is None else f"{c['val_mse_nfe1']:.5f}"
            lines.append(f"| {name} | {_fmt(c)} | {mse} |")
    return "\n".join(lines)


CORR_KEYS = ("corr_v_var", "corr_naive_highpass", "corr_v_var_within", "corr_naive_highpass_within")


def corr_groups(bc: dict | None, t16: dict | None) -> list[tuple[str, list[dict]]]:
    """The dexart-bucket KoopmanFlow cells with kf-eval's analysis, grouped as docs/benchmarks.md shows
    them: (label, cells in seed order, seen before unseen)."""
    groups = []
    if bc:
        for label, row in ((CLAIM_METHODS[0][1], bc["methods"].get(CLAIM_METHODS[0][1])),
                           (CLAIM_BESIDE[1][1], bc["beside"].get(CLAIM_BESIDE[1][1]))):
            if row:
                seeds = sorted({int(k.split()[0].removeprefix("seed")) for k in row["cells"]})
                which = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]}"
                groups.append((f"T = 4, {label}, {which}", [row["cells"][k] for k in sorted(row["cells"])]))
    for label, row in (t16 or {}).items():
        cells = [c for col in ("dexart-bucket seen", "dexart-bucket unseen") if row.get(col)
                 for _, c in sorted(row[col]["seeds"].items())]
        if cells:
            groups.append((f"T = 16, {label}", cells))
    return [(label, [c for c in cells if c.get("corr_naive_highpass") is not None]) for label, cells in groups
            if any(c.get("corr_naive_highpass") is not None and c.get("corr_v_var") is not None for c in cells)]


def markdown_corr(bc: dict | None, t16: dict | None) -> str:
    """v_var's event correlation against the naive high-pass's on the dexart-bucket KoopmanFlow cells,
    beside the paper's: two cells as 'seen / unseen', more as their range."""
    lines = ["| dexart-bucket, 50 episodes a cell | cells | v_var | naive high-pass | v_var within | high-pass within |",
             "| --- | --- | --- | --- | --- | --- |"]
    for label, cells in corr_groups(bc, t16):
        figs = []
        for k in CORR_KEYS:
            v = [c[k] for c in cells if c.get(k) is not None]
            figs.append("-" if not v else " / ".join(f"{x:.3f}" for x in v) if len(v) <= 2 else f"{min(v):.3f} to {max(v):.3f}")
        lines.append(f"| {label} | {len(cells)} | " + " | ".join(figs) + " |")
    lines.append("| the paper (its real-robot runs) | | 0.228 | 0.038 | | |")
    return "\n".join(lines)


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def doc_tables(lad: dict, abl: dict, bc: dict | None, t16: dict | None, bud: dict | None,
               dx: dict | None = None) -> dict[str, str]:
    """The tables the documents hold, by block name (``<!-- ladder_report:NAME -->``), from the
    report's gathered results; a table whose results folder is absent is left out."""
    out = {"ladder": markdown(lad, {}), "ladder-compact": markdown_compact(lad)}
    out.update({f"ablations-{_slug(task)}": markdown_ablation_rows(rows) for task, rows in abl.items()})
    if bc:
        out["bucket-claim"] = markdown_claim_compact(bc)
    if t16:
        out["h16"] = markdown_h16(t16)
    if corr_groups(bc, t16):
        out["correlations"] = markdown_corr(bc, t16)
    if bud:
        out["budget"] = markdown_budget_compact(bud)
        choice = chosen_budget(bud)
        if choice["steps"]:
            at = ladder_at(bud, choice["steps"], dx)
            out["ladder-at-budget"] = markdown_ladder_at(at)
            out["ladder-at-budget-compact"] = markdown_compact_at(at, bc)
    return out


BLOCK = re.compile(r"(<!-- ladder_report:(?P<name>[a-z0-9-]+) -->\n)(?P<body>.*?)(<!-- /ladder_report -->)", re.S)
OPEN = "<!-- ladder_report:"


def sync_docs(paths: list[Path], tables: dict[str, str], check: bool) -> list[str]:
    """Put each block's table into its file (all files written only when all parse; each by a rename,
    so no file is left half written); with ``check`` write nothing. Returns 'file: block' for each
    block whose text differs from its table. A block naming no table, or an opening marker without
    its closing one, is an error (ValueError) that names the file and the block."""
    new_texts, stale = {}, []
    for p in paths:
        text = p.read_text()
        if len(BLOCK.findall(text)) != text.count(OPEN):
            raise ValueError(f"{p}: a '{OPEN}NAME -->' marker without its '<!-- /ladder_report -->' (or one "
                             f"whose NAME is not lower-case letters, digits and '-')")

        def fill(m: re.Match, p: Path = p) -> str:
            name = m["name"]
            if name not in tables:
                raise ValueError(f"{p}: block {name!r} names no table of this report (its results may be missing); "
                                 f"expected one of {sorted(tables)}")
            body = tables[name].rstrip("\n") + "\n"
            if m["body"] != body:
                stale.append(f"{p}: {name}")
            return m.group(1) + body + m.group(4)

        new_texts[p] = BLOCK.sub(fill, text)
    if not check:
        for p, text in new_texts.items():
            if text != p.read_text():
                tmp = p.with_name(f".{p.name}.tmp")
                tmp.write_text(text)
                os.replace(tmp, p)
    return stale


def plot(lad: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [c for c, _ in COLUMNS]
    lad = _rows_run(lad)
    fig, ax = plt.subplots(figsize=(13, 4.2))
    width = 0.8 / len(lad)
    for i, (row_name, row) in enumerate(lad.items()):
        xs = [j + (i - (len(lad) - 1) / 2) * width for j in range(len(cols))]
        ys = [row[c]["success_pct"] if row[c] else 0.0 for c in cols]
        ax.bar(xs, ys, width, label=row_name)
        for x, c in zip(xs, (row[c] for c in cols)):
            if c is None:
                ax.text(x, 1, "n/r", ha="center", va="bottom", fontsize=6, rotation=90)
    paper = PAPER["KoopmanFlow"]
    ax.scatter([j for j, c in enumerate(cols) if c in paper], [paper[c] for c in cols if c in paper], marker="_", s=300,
               color="black", label="paper: KoopmanFlow (another simulator)")
    ax.set_xticks(range(len(cols)), [c.replace(" ", "\n", 1) for c in cols], fontsize=7)
    ax.set_ylabel("success % (50 episodes)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, 1.15))
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", default="results")
    ap.add_argument("--png", default="docs/ladder.png")
    ap.add_argument("--json", default="results/ladder/summary.json")
    ap.add_argument("--docs", nargs="+", type=Path, default=[], metavar="FILE",
                    help="rewrite the ladder_report blocks of these Markdown files with their tables")
    ap.add_argument("--check", action="store_true",
                    help="with --docs: write nothing; exit 1 naming each block that differs from the results")
    a = ap.parse_args(argv)
    results = Path(a.results)
    if a.check and not a.docs:
        ap.error("--check needs --docs FILE ...")
    lad, abl, sd = ladder(results), ablations(results), seeds(results)
    bc, t16, bud = bucket_claim(results), h16(results), budget(results)
    dx = dexart_seeds(results, bc)
    if a.docs:
        try:
            stale = sync_docs(a.docs, doc_tables(lad, abl, bc, t16, bud, dx), check=a.check)
        except (OSError, ValueError) as e:
            print(f"ladder_report: {e}", file=sys.stderr)
            return 2
        if a.check:
            if stale:
                print(f"ladder_report: these tables differ from the results under {results}/ (a results file "
                      "changed, or a table was edited by hand):\n  " + "\n  ".join(stale) + "\nregenerate them: "
                      "python experiments/ladder_report.py --docs " + " ".join(map(str, a.docs)), file=sys.stderr)
                return 1
            print(f"ladder_report: the tables of {len(a.docs)} file(s) match the results")
            return 0
        print(f"ladder_report: {len(stale)} table(s) rewritten" + (f": {', '.join(stale)}" if stale else ""))
    print(markdown(lad, abl))
    print()
    print(markdown_compact(lad))
    for data, title, md in (
            (sd, "MetaWorld and dexart-laptop over training seeds (success % per seed, seed 0 first; the mean in "
                 "brackets):", markdown_seeds),
            (bc, "The pre-registered dexart-bucket test (success %; pooled over the cells):", markdown_claim),
            (t16, "T = 16, 8 executed (success %, seed 0 first; [frozen mask of the first seed, held-out MSE]):",
             markdown_h16),
            (bud, "Budget and seeds (experiments/budget_seeds.sh; 50 episodes a cell):", markdown_budget)):
        if data:
            print(f"\n{title}\n\n{md(data)}")
    if corr_groups(bc, t16):
        print("\nv_var's event correlation against the naive high-pass's on dexart-bucket (the paper: 0.228 against "
              f"0.038; the goal: >= 0.2 and >= 2x the high-pass):\n\n{markdown_corr(bc, t16)}")
    choice = chosen_budget(bud)
    lad_at = ladder_at(bud, choice["steps"], dx) if choice["steps"] else None
    print(f"\nThe ladder's budget by the rule: {choice['steps'] or 'not yet'} ({choice['why']})")
    if lad_at:
        print(f"\nThe ladder at {choice['steps']} steps (success %, the mean of {LADDER_SEEDS} training seeds (min-max); "
              f"50 episodes a seed):\n\n{markdown_ladder_at(lad_at)}\n\n{markdown_compact_at(lad_at, bc)}")
    if a.json:
        Path(a.json).write_text(json.dumps({"ladder": lad, "ablations": abl, "seeds": sd, "bucket_claim": bc, "h16": t16, "budget": bud,
                                            "budget_choice": choice, "ladder_at_budget": lad_at, "paper": PAPER}, indent=1) + "\n")
    if a.png:
        plot(lad, Path(a.png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
