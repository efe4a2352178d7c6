"""experiments/ladder_report.py and experiments/bucket_summary.py, run as the scripts they are: the
ladder's, the ablations', the seeds' and the bucket test's tables and plot from kf-eval's JSON files;
and the experiment scripts parse."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from koopmanflow.telemetry.analysis import episode_stats

ROOT = Path(__file__).resolve().parents[1]
METAWORLD = ("drawer-open", "door-open", "button-press-topdown", "plate-slide", "window-open", "lever-pull")


def report(res: Path, png: Path | None = None) -> tuple[str, dict]:
    """Run experiments/ladder_report.py on ``res``: (its stdout, its summary JSON)."""
    js = res.parent / "summary.json"
    run = subprocess.run([sys.executable, str(ROOT / "experiments" / "ladder_report.py"), "--results", str(res),
                          "--json", str(js), "--png", str(png or "")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    return run.stdout, json.loads(js.read_text())


SEEDS = "over training seeds (success % per seed, seed 0 first; the mean in brackets):"
CLAIM = "The pre-registered dexart-bucket test (success %; pooled over the cells):"


def section(out: str, header: str) -> str:
    """The table printed after ``header`` (up to the next blank line); empty when it was not printed."""
    if header not in out:
        return ""
    rest = out.split(header, 1)[1].lstrip("\n")
    return rest.split("\n\n", 1)[0]


def _result(path: Path, successes: int, n: int = 50, nfe: int = 1, mse: float = 0.001) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"successes": successes, "success_rate": successes / n, "episodes": n, "nfe": nfe,
                                "checkpoint": {"training": {"steps": 1500, "val_mse_nfe1": mse}},
                                "per_episode": [{"seed": 100000 + i, "success": i < successes} for i in range(n)]}))


def test_tables_and_plot_from_the_result_files(tmp_path):
    res = tmp_path / "results"
    for i, t in enumerate(METAWORLD):
        _result(res / "ladder" / f"metaworld-{t}-koopmanflow.json", 40 + i)
    _result(res / "ladder" / "dexart-laptop-cfm-seen.json", 41)
    _result(res / "experiments" / "ablation" / "metaworld-lever-pull-full.json", 45)
    _result(res / "experiments" / "ablation" / "metaworld-lever-pull-no_reg.json", 30, mse=0.0005)
    _result(res / "experiments" / "ablation" / "metaworld-lever-pull-full-nfe5.json", 47, nfe=5)
    _result(res / "experiments" / "ablation" / "metaworld-lever-pull-dec05-full.json", 33)  # the earlier default's set
    _result(res / "experiments" / "ablation" / "metaworld-lever-pull-dec05-no_dec.json", 36)
    _result(res / "ladder" / "dexart-laptop-koopmanflow-dec05-seen.json", 20)
    png = tmp_path / "ladder.png"
    out, summary = report(res, png)
    kf = summary["ladder"]["KoopmanFlow (w/o L_decoupled) NFE 1"]
    assert kf["drawer-open"]["success_pct"] == 80.0 and kf["lever-pull"]["success_pct"] == 90.0
    assert kf["dexart-laptop seen"] is None  # no file: not run
    assert summary["ladder"]["cfm NFE 1"]["dexart-laptop seen"]["successes"] == 41
    abl = summary["ablations"]["metaworld-lever-pull"]
    assert abl["without L_reg"]["success_pct"] == 60.0 and abl["KoopmanFlow NFE 5"]["success_pct"] == 94.0
    assert abl["without L_CT"] is None
    assert abl["with L_decoupled (lambda_dec 0.5, the paper)"]["successes"] == 33  # that set's full run
    earlier = summary["ablations"]["metaworld-lever-pull, with L_decoupled"]
    assert earlier["lambda_dec = 0"]["successes"] == 36 and earlier["without L_reg"] is None
    assert summary["ladder"]["KoopmanFlow + L_decoupled (lambda_dec 0.5) NFE 1"]["dexart-laptop seen"]["successes"] == 20
    md = compact = out  # the full tables first, then the compact one
    assert "| KoopmanFlow (w/o L_decoupled) NFE 1 | 80 | 82 | 84 | 86 | 88 | 90 | not run |" in md
    assert "| 85.0 |" in md  # the MetaWorld mean of the six cells
    assert "| KoopmanFlow (w/o L_decoupled) NFE 1 | 85.0 | not run | not run | not run |" in compact
    assert "| cfm NFE 1 | not run | 82 / not run |" in compact
    assert "| fm NFE 10 |" not in md and "| fm NFE 10 |" not in compact  # nothing of fm run: no row
    assert summary["ladder"]["fm NFE 10"]["drawer-open"] is None
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_seed_table_gathers_each_cells_seeds(tmp_path):
    res = tmp_path / "results"
    for i, t in enumerate(METAWORLD):
        _result(res / "ladder" / f"metaworld-{t}-koopmanflow.json", 40 + i)
        _result(res / "ladder" / f"metaworld-{t}-cfm.json", 30)
        _result(res / "experiments" / "seeds" / f"metaworld-{t}-koopmanflow-seed1.json", 30 + i)
    _result(res / "experiments" / "seeds" / "metaworld-plate-slide-cfm-seed1.json", 40)
    _result(res / "ladder" / "metaworld-plate-slide-fm.json", 10)  # fm: no second seed, no row
    out, summary = report(res)
    sd = summary["seeds"]
    assert set(sd) == {"KoopmanFlow (w/o L_decoupled) NFE 1", "cfm NFE 1"}
    kf = sd["KoopmanFlow (w/o L_decoupled) NFE 1"]
    assert kf["drawer-open"]["seeds"] == {"0": 80.0, "1": 60.0} and kf["drawer-open"]["mean"] == 70.0
    assert kf["MetaWorld mean"] == 75.0  # (85 + 65) / 2 over the six tasks
    cfm = sd["cfm NFE 1"]
    assert cfm["plate-slide"]["mean"] == 70.0 and cfm["MetaWorld mean"] is None  # one task has two seeds, five one
    md = section(out, SEEDS)
    assert "| KoopmanFlow (w/o L_decoupled) NFE 1 | 80 / 60 (70) |" in md and "| cfm NFE 1 | 60 | 60 | 60 | 60 / 80 (70) |" in md
    assert md.splitlines()[-1].endswith("| - |")


def test_the_seed_table_has_a_laptop_column_only_where_a_laptop_cell_has_two_seeds(tmp_path):
    res = tmp_path / "results"
    _result(res / "ladder" / "dexart-laptop-koopmanflow-seen.json", 47)
    _result(res / "ladder" / "dexart-laptop-koopmanflow-unseen.json", 41)
    _result(res / "experiments" / "seeds" / "dexart-laptop-koopmanflow-seen-seed1.json", 43)
    out, summary = report(res)
    kf = summary["seeds"]["KoopmanFlow (w/o L_decoupled) NFE 1"]
    assert kf["dexart-laptop seen"]["seeds"] == {"0": 94.0, "1": 86.0} and kf["dexart-laptop seen"]["mean"] == 90.0
    assert kf["dexart-laptop unseen"]["seeds"] == {"0": 82.0} and kf["MetaWorld mean"] is None
    md = section(out, SEEDS)
    assert "dexart-laptop seen | MetaWorld mean |" in md.splitlines()[0]  # unseen: one seed, no column
    assert md.splitlines()[-1].endswith("| 94 / 86 (90) | - |")
    _result(res / "experiments" / "seeds" / "metaworld-lever-pull-koopmanflow-seed1.json", 40)
    (res / "experiments" / "seeds" / "dexart-laptop-koopmanflow-seen-seed1.json").unlink()
    for f in (res / "ladder").glob("dexart-laptop-*"):
        f.unlink()
    assert "dexart-laptop" not in section(report(res)[0], SEEDS)


def test_the_ladder_scripts_parse():
    for s in ("experiments/ladder.sh", "experiments/ablations.sh", "experiments/bucket_claim.sh", "experiments/cells.sh",
              "experiments/budget_seeds.sh"):
        assert subprocess.run(["bash", "-n", str(ROOT / s)]).returncode == 0, s


def _lane(lib: Path, script: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(["bash", "-c", f"source {lib}; {script}"], stdout=subprocess.PIPE, text=True,
                            start_new_session=True, **kw)


def test_a_lane_holds_its_cell_while_it_lives_and_no_lock_outlives_it(tmp_path):
    """experiments/lib.sh's kernel locks: a second lane skips a held cell, waits for a held collection, and takes
    either once the first lane ends (killed, no clean-up run) or drops it; a lock directory of the earlier
    scripts is replaced."""
    import os
    import signal

    lib, cell = ROOT / "experiments" / "lib.sh", tmp_path / "cell.lock"

    def other(script: str) -> str:
        return subprocess.run(["bash", "-c", f"source {lib}; {script}"], capture_output=True, text=True, timeout=30).stdout.strip()

    first = _lane(lib, f"take_lock {cell} && echo held && sleep 60")  # its stage (sleep) inherits the lock
    try:
        assert first.stdout.readline().strip() == "held"
        assert other(f"take_lock {cell} && echo got || echo busy") == "busy"
        waiter = _lane(lib, f"wait_lock {cell} && echo waited")
        assert other(f"take_lock {cell} && echo got || echo busy") == "busy"
    finally:
        os.killpg(first.pid, signal.SIGKILL)  # the lane and its stage, as a session's end takes them
        first.wait()
    assert waiter.communicate(timeout=30)[0].strip() == "waited"
    assert other(f"take_lock {cell} && echo got; drop_lock; take_lock {cell} && echo again") == "got\nagain"
    old = tmp_path / "old.lock"
    old.mkdir()
    (old / "pid").write_text("1\n")  # pid 1 lives: the earlier scripts would have skipped this cell for good
    assert other(f"take_lock {old} && echo got || echo busy") == "got" and old.is_file()


def _default(script: str, var: str) -> list[str]:
    """The words of ``VAR=${VAR:-"..."}`` in an experiment script."""
    line = next(ln for ln in (ROOT / "experiments" / script).read_text().splitlines() if ln.startswith(f"{var}=${{{var}:-"))
    return line.split(":-", 1)[1].split("}", 1)[0].strip('"').split()


def test_the_experiment_scripts_name_experiments_not_set_strings():
    from koopmanflow.policy.config import EXPERIMENTS

    for script in ("ladder.sh", "ablations.sh", "bucket_claim.sh", "cells.sh", "budget_seeds.sh"):
        code = [ln for ln in (ROOT / "experiments" / script).read_text().splitlines() if not ln.lstrip().startswith("#")]
        assert not [ln for ln in code if "--set" in ln or "--config" in ln], script
    names = {f"ladder-{fam}-{m}" for fam in ("metaworld", "dexart") for m in _default("ladder.sh", "METHODS")}
    names |= {f"ablation-{fam}{v}" for fam in ("", "dexart-") for v in _default("ablations.sh", "VARIANTS")}
    names |= {"bucket-claim-" + c.rsplit("-seed", 1)[0] for c in _default("bucket_claim.sh", "CELLS")}
    names |= {f"ladder-metaworld-{m}" for m in _default("budget_seeds.sh", "METHODS")}
    assert names - set(EXPERIMENTS) == set()


def test_the_bucket_summary_is_the_result_files(tmp_path):
    """experiments/bucket_summary.py: each figure and held-out MSE from its kf-eval file; a missing file is left
    out; the committed results/experiments/bucket/new_expert.json is what the script makes from the committed files."""
    script = [sys.executable, str(ROOT / "experiments" / "bucket_summary.py")]
    root = tmp_path / "bucket"
    _result(root / "8k" / "cfm-seen.json", 40)
    data = json.loads((root / "8k" / "cfm-seen.json").read_text())
    data.update(ever_success_rate=0.82, seed=100000, checkpoint={"training": {"steps": 8000, "config": "small:cfm",
                                                                               "val_mse_nfe1": 0.000226}})
    (root / "8k" / "cfm-seen.json").write_text(json.dumps(data))
    subprocess.run([*script, "--root", str(root), "--out", str(tmp_path / "s.json")], check=True, capture_output=True)
    runs = json.loads((tmp_path / "s.json").read_text())["runs"]
    cfm = runs["cfm, NFE 1, 8000 steps"]
    assert cfm["seen"]["successes"] == 40 and cfm["val_mse_nfe1"] == 0.000226 and "unseen" not in cfm
    assert "--config small:cfm --steps 8000" in cfm["train"]
    committed = json.loads((ROOT / "results" / "experiments" / "bucket" / "new_expert.json").read_text())
    subprocess.run([*script, "--out", str(tmp_path / "c.json")], cwd=ROOT, check=True, capture_output=True)
    assert json.loads((tmp_path / "c.json").read_text()) == committed


def _masked(path: Path, successes: int, mask=(True, True, False), n: int = 50) -> None:
    _result(path, successes, n)
    d = json.loads(path.read_text())
    var = [k for k, b in enumerate(mask) if not b]
    d["checkpoint"]["frequency_masks"] = {"readout": {"mask": list(mask), "bins_kept": [k for k, b in enumerate(mask) if b],
                                                      "bins_variant": var, "variant_empty": not var}}
    path.write_text(json.dumps(d))


def test_the_bucket_claim_pools_the_cells_and_applies_the_preregistered_rule(tmp_path):
    res = tmp_path / "results"
    d = res / "bucket-claim"
    for s in (0, 1, 2):
        for inst in ("seen", "unseen"):
            _masked(d / f"koopmanflow-seed{s}-{inst}.json", 30)
            if (s, inst) != (2, "unseen"):
                _masked(d / f"cfm-seed{s}-{inst}.json", 25, mask=(True, True, True))
    _masked(d / "dmd_identity-seed0-seen.json", 20)
    out, summary = report(res)
    assert summary["bucket_claim"]["verdict"] is None  # cfm lacks a cell: no verdict yet
    assert "not yet" in out.split(CLAIM, 1)[1]
    _masked(d / "cfm-seed2-unseen.json", 25)
    out, summary = report(res)
    bc = summary["bucket_claim"]
    kf, cf = bc["methods"]["KoopmanFlow (w/o L_decoupled) NFE 1"], bc["methods"]["cfm NFE 1"]
    assert (kf["successes"], kf["episodes"], cf["successes"]) == (180, 300, 150)
    v = bc["verdict"]
    assert v["gap_points"] == 10.0 and v["verdict"] == "supports the paper"  # +10 is the rule's edge: supports
    assert abs(v["se_points"] - 100 * (0.6 * 0.4 / 300 + 0.5 * 0.5 / 300) ** 0.5) < 0.06
    md = out.split(CLAIM, 1)[1]
    assert "| KoopmanFlow with K_loc = I | 40 |" in md and "kept 0,1 / var 2" in md and "var EMPTY" in md
    _masked(d / "koopmanflow-seed2-unseen.json", 0)  # 150 / 300: a gap of 0 contradicts
    assert report(res)[1]["bucket_claim"]["verdict"]["verdict"] == "contradicts the paper"
    _masked(d / "koopmanflow-seed2-unseen.json", 20)  # 170 / 300: +6.7 is inconclusive
    assert report(res)[1]["bucket_claim"]["verdict"]["verdict"] == "inconclusive"


def test_the_t16_table_gathers_variants_tasks_and_seeds(tmp_path):
    res = tmp_path / "results"
    d = res / "h16"
    _masked(d / "h16-metaworld-hammer-koopmanflow-seed0.json", 40, mask=(True, True, False, False, False))
    _masked(d / "h16-metaworld-hammer-koopmanflow-seed1.json", 30, mask=(True, True, False, False, False))
    _result(d / "h16-metaworld-hammer-cfm-seed0.json", 20)
    _masked(d / "h16-dexart-bucket-forecast-seed0-seen.json", 25)
    cell = json.loads((d / "h16-dexart-bucket-forecast-seed0-seen.json").read_text())
    cell["analysis"] = {"corr_v_var": 0.25, "corr_naive_highpass": 0.05}
    # the within-episode form comes from the episodes' sums: v_var one step high at each episode's event
    for i, ep in enumerate(cell["per_episode"][:2]):
        e_var = np.ones(20)
        e_var[5 + i] = 3.0
        ep["analysis"] = episode_stats(np.ones(20), e_var, np.zeros((20, 2)), [5 + i], 0.8, window=0)
    (d / "h16-dexart-bucket-forecast-seed0-seen.json").write_text(json.dumps(cell))
    out, summary = report(res)
    t = summary["h16"]
    assert t["KoopmanFlow, onestep"]["metaworld-hammer"]["mean_pct"] == 70.0  # (80 + 60) / 2
    assert t["cfm"]["metaworld-hammer"]["seeds"]["0"]["successes"] == 20 and t["cfm"]["metaworld-dial-turn"] is None
    md = section(out, "T = 16, 8 executed (success %, seed 0 first; [frozen mask of the first seed, held-out MSE]):")
    assert "| KoopmanFlow, onestep | not run | not run | 80 / 60 (70) [kept 0,1 / var 2,3,4, MSE 0.001] | not run |" in md
    assert "| cfm | not run | not run | 40 [no HKFFN, MSE 0.001] | not run |" in md
    corr = section(out, "v_var's event correlation against the naive high-pass's on dexart-bucket (the paper: "
                        "0.228 against 0.038; the goal: >= 0.2 and >= 2x the high-pass):")
    assert "| T = 16, KoopmanFlow, forecast | 1 | 0.250 | 0.050 | 1.000 | - |" in corr
    assert out.count("| 0.250 |") == 1  # printed once: the T = 16 table carries no correlations of its own


def test_the_budget_table_gives_each_budget_its_seeds_mean_and_spread(tmp_path):
    res = tmp_path / "results"
    d = res / "budget"
    for seed, (a, b) in enumerate([(40, 30), (10, 35), (25, 33)]):  # seed spread 30 points at 1500, 5 at 4000
        for steps, n in ((1500, a), (4000, b)):
            f = d / f"metaworld-lever-pull-ladder-metaworld-koopmanflow-seed{seed}-steps{steps}.json"
            _result(f, n)
            cell = json.loads(f.read_text())
            cell["env"] = "metaworld-lever-pull"
            f.write_text(json.dumps(cell))
    out, summary = report(res)
    row = summary["budget"]["metaworld-lever-pull"]["KoopmanFlow"]
    assert row["1500"]["mean_pct"] == 50.0 and row["1500"]["spread_pct"] == 60.0  # 80 / 20 / 50 %
    assert row["4000"]["spread_pct"] == 10.0 and sorted(row["4000"]["seeds"]) == ["0", "1", "2"]
    md = section(out, "Budget and seeds (experiments/budget_seeds.sh; 50 episodes a cell):")
    assert "| metaworld-lever-pull | KoopmanFlow | 1500 | 80 / 20 / 50 | 50 | 60 | 0.001 |" in md


def test_a_results_folder_in_the_earlier_layout_still_makes_its_tables(tmp_path):
    res = tmp_path / "held-out-one"  # ablation/ and seeds/ beside ladder/, as the earlier ladder kept them
    _result(res / "ablation" / "metaworld-lever-pull-full.json", 45)
    for i, t in enumerate(METAWORLD):
        _result(res / "ladder" / f"metaworld-{t}-koopmanflow.json", 40)
        _result(res / "seeds" / f"metaworld-{t}-koopmanflow-seed1.json", 30)
    _, summary = report(res)
    assert summary["ablations"]["metaworld-lever-pull"]["KoopmanFlow (default)"]["successes"] == 45
    assert summary["seeds"]["KoopmanFlow (w/o L_decoupled) NFE 1"]["MetaWorld mean"] == 70.0


def _budget_cell(d: Path, task: str, method: str, seed: int, steps: int, successes: int) -> None:
    env = task if task.startswith("adroit-") else f"metaworld-{task}"
    f = d / f"{env}-ladder-metaworld-{method}-seed{seed}-steps{steps}.json"
    _result(f, successes)
    cell = json.loads(f.read_text())
    cell["env"] = env
    f.write_text(json.dumps(cell))


BUDGET_STUDY = ("plate-slide", "lever-pull")


def _budget_row(d: Path, steps: int, per_seed: dict) -> None:
    """Both study tasks and methods at ``steps``: per_seed[(task, method)] is the successes of seeds 0-2."""
    for task in BUDGET_STUDY:
        for m in ("koopmanflow", "cfm"):
            for seed, n in enumerate(per_seed.get((task, m), (40, 40, 40))):
                _budget_cell(d, task, m, seed, steps, n)


def test_the_ladder_budget_is_the_smallest_where_every_seed_range_is_below_20_points(tmp_path):
    res = tmp_path / "results"
    d = res / "budget"
    _budget_row(d, 1500, {("plate-slide", "cfm"): (20, 30, 40)})  # range 40 points: fails
    _budget_row(d, 4000, {("lever-pull", "cfm"): (30, 25, 35)})  # range 20 points: fails (below 20 needed)
    out, summary = report(res)
    assert summary["budget_choice"]["by_steps"]["4000"] == {"complete": True, "max_spread_pct": 20.0, "qualifies": False}
    assert summary["budget_choice"]["steps"] == 8000 and "its own row still running" in out  # 8000 either way
    (d / "metaworld-plate-slide-ladder-metaworld-cfm-seed2-steps4000.json").unlink()
    out, summary = report(res)
    assert summary["budget_choice"]["steps"] is None and "waiting for the 4000-step row" in out
    assert summary["ladder_at_budget"] is None and "The ladder at" not in out
    _budget_row(d, 4000, {("lever-pull", "cfm"): (30, 25, 35)})
    _budget_row(d, 8000, {("lever-pull", "koopmanflow"): (30, 25, 34)})  # range 18: qualifies
    out, summary = report(res)
    assert summary["budget_choice"]["steps"] == 8000 and summary["ladder_at_budget"]["steps"] == 8000
    assert "The ladder's budget by the rule: 8000 (every seed range below 20 points)" in out
    _budget_row(d, 8000, {("lever-pull", "koopmanflow"): (30, 25, 40)})  # range 30: no budget qualifies
    assert report(res)[1]["budget_choice"]["steps"] == 8000  # the pre-registered fallback, the largest
    assert "no budget qualifies" in report(res)[0]
    _budget_row(d, 1500, {})  # every range 0 at 1500: the smallest that qualifies wins
    assert report(res)[1]["budget_choice"]["steps"] == 1500


def test_the_ladder_at_its_budget_applies_the_preregistered_two_se_rule(tmp_path):
    res = tmp_path / "results"
    d = res / "budget"
    for steps in (1500, 4000):
        _budget_row(d, steps, {("plate-slide", "cfm"): (10, 40, 40)})
    _budget_row(d, 8000, {})
    tasks = ("drawer-open", "door-open", "button-press-topdown", "window-open")
    for t, (kf, cfm) in zip(tasks, [((45, 46, 44), (30, 31, 29)),  # +15 points, seeds agree: KoopmanFlow leads
                                    ((45, 10, 44), (30, 31, 29)),  # +3 with a seed at 20 %: within noise
                                    ((25, 25, 25), (25, 25, 25)),  # equal, 50 %
                                    ((20, 21, 19), (40, 41, 39))]):  # -20: cfm leads
        for seed in range(3):
            _budget_cell(d, t, "koopmanflow", seed, 8000, kf[seed])
            _budget_cell(d, t, "cfm", seed, 8000, cfm[seed])
    for seed in range(3):  # adroit-door: the MetaWorld recipe, outside the MetaWorld mean
        _budget_cell(d, "adroit-door", "koopmanflow", seed, 8000, 5)
        _budget_cell(d, "adroit-door", "cfm", seed, 8000, 40)
    out, summary = report(res)
    lad = summary["ladder_at_budget"]["tasks"]
    assert lad["drawer-open"]["gap"]["verdict"] == "KoopmanFlow leads" and lad["drawer-open"]["gap"]["points"] == 30.0
    assert lad["door-open"]["gap"]["verdict"] == "within noise"
    assert lad["button-press-topdown"]["gap"] == {"points": 0.0, "se": 5.8, "verdict": "within noise"}  # the episodes' SE
    assert lad["window-open"]["gap"]["verdict"] == "cfm leads" and lad["adroit-door"]["gap"]["verdict"] == "cfm leads"
    assert lad["plate-slide"]["cfm"] == {"seeds": 3, "mean_pct": 80.0, "min_pct": 80.0, "max_pct": 80.0, "sd_pct": 0.0,
                                         "successes": 120, "episodes": 150, "steps": [1500]}
    mm = summary["ladder_at_budget"]["metaworld_mean"]
    assert mm["gap"]["points"] == round((30 + (66 - 60) + 0 - 40 + 0 + 0) / 6, 1)
    md = section(out, "The ladder at 8000 steps (success %, the mean of 3 training seeds (min-max); 50 episodes a seed):")
    assert "| KoopmanFlow | 90 (88-92) |" in md and "| gap (KoopmanFlow - cfm) | +30 (SE" in md
    assert "KoopmanFlow leads" in md and "cfm leads" in md
    budget_md = section(out, "Budget and seeds (experiments/budget_seeds.sh; 50 episodes a cell):")
    assert "drawer-open" not in budget_md and "metaworld-lever-pull" in budget_md  # the study's tasks alone
    (d / "metaworld-window-open-ladder-metaworld-cfm-seed2-steps8000.json").unlink()
    out, summary = report(res)
    assert summary["ladder_at_budget"]["metaworld_mean"] is None and "2 of 3 seeds" in out


def test_the_ladder_at_its_budget_carries_the_dexart_cells_at_their_recipe(tmp_path):
    """The laptop's seeds (the ladder's seed 0, results/experiments/seeds' 1 and 2) judged by the same rule; the
    bucket's from its pre-registered test, whose pooled verdict stands for them."""
    res = tmp_path / "results"
    for steps in (1500, 4000):
        _budget_row(res / "budget", steps, {("plate-slide", "cfm"): (10, 40, 40)})  # ranges of 60: 8000
    _budget_row(res / "budget", 8000, {})
    for t in ("drawer-open", "door-open", "button-press-topdown", "window-open"):
        for m in ("koopmanflow", "cfm"):
            for seed in range(3):
                _budget_cell(res / "budget", t, m, seed, 8000, 40)
    for m, figs in (("koopmanflow", (45, 46, 47)), ("cfm", (30, 31, 32))):  # seen: +15, seeds agree
        for inst, shift in (("seen", 0), ("unseen", -30)):
            _result(res / "ladder" / f"dexart-laptop-{m}-{inst}.json", figs[0] + shift)
            _result(res / "experiments" / "seeds" / f"dexart-laptop-{m}-{inst}-seed1.json", figs[1] + shift)
            for seed in range(3):
                _result(res / "bucket-claim" / f"{m}-seed{seed}-{inst}.json", 20 + seed)
    out, summary = report(res)
    lad = summary["ladder_at_budget"]["tasks"]
    assert lad["dexart-laptop seen"]["KoopmanFlow"]["seeds"] == 2 and lad["dexart-laptop seen"]["gap"] is None
    md = section(out, "The ladder at 8000 steps (success %, the mean of 3 training seeds (min-max); 50 episodes a seed):")
    assert "| 91 (90-92), 2 of 3 seeds |" in md
    for m, n in (("koopmanflow", 47), ("cfm", 32)):  # the third seed lands
        for inst, shift in (("seen", 0), ("unseen", -30)):
            _result(res / "experiments" / "seeds" / f"dexart-laptop-{m}-{inst}-seed2.json", n + shift)
    out, summary = report(res)
    lad = summary["ladder_at_budget"]["tasks"]
    assert lad["dexart-laptop seen"]["gap"]["points"] == 30.0 and lad["dexart-laptop seen"]["gap"]["verdict"] == "KoopmanFlow leads"
    assert lad["dexart-bucket unseen"]["KoopmanFlow"]["mean_pct"] == 42.0 and lad["dexart-bucket unseen"]["gap"] == "the bucket test"
    assert summary["ladder_at_budget"]["metaworld_mean"]["gap"]["points"] == 0.0  # the dexart columns stay out of it
    md = section(out, "The ladder at 8000 steps (success %, the mean of 3 training seeds (min-max); 50 episodes a seed):")
    header = md.splitlines()[0]
    assert header.index("lever-pull") < header.index("MetaWorld mean") < header.index("adroit-door") < header.index("dexart-laptop seen")
    assert md.splitlines()[-1].endswith("| the bucket test | the bucket test |")
    assert "| dexart-laptop seen (1500 steps) |" in header  # the cells' own budget (the test files say 1500)


def test_the_readmes_ladder_at_its_budget_is_the_means_the_gaps_and_the_paper(tmp_path):
    """The compact form: MetaWorld's mean once all six tasks have their seeds (until then how many do), seen /
    unseen in one cell with one verdict said once, the bucket's verdict its test's, the paper's row."""
    res = tmp_path / "results"
    for steps in (1500, 4000):
        _budget_row(res / "budget", steps, {("plate-slide", "cfm"): (10, 40, 40)})
    _budget_row(res / "budget", 8000, {})
    for t in ("drawer-open", "door-open", "button-press-topdown", "window-open", "adroit-door"):
        for m, n in (("koopmanflow", 45), ("cfm", 30)):
            for seed in range(2 if t == "window-open" else 3):
                _budget_cell(res / "budget", t, m, seed, 8000, n)
    for m, figs in (("koopmanflow", (45, 46, 47)), ("cfm", (30, 31, 32))):
        for inst, shift in (("seen", 0), ("unseen", -30)):
            _result(res / "ladder" / f"dexart-laptop-{m}-{inst}.json", figs[0] + shift)
            for seed in (1, 2):
                _result(res / "experiments" / "seeds" / f"dexart-laptop-{m}-{inst}-seed{seed}.json", figs[seed] + shift)
            for seed in range(3):
                _result(res / "bucket-claim" / f"{m}-seed{seed}-{inst}.json", 20 + seed)
    head = "| method (NFE 1, the mean of 3 seeds; MetaWorld, adroit 8000 x 128; dexart 1500 x 128) |"

    def compact() -> dict[str, str]:  # the printed compact table's rows by their first cell
        lines = report(res)[0].splitlines()
        at = next(i for i, line in enumerate(lines) if line.startswith(head))
        return {line.split(" | ")[0].removeprefix("| "): line for line in lines[at + 2:at + 6]}

    rows = compact()
    assert rows["KoopmanFlow (w/o L_decoupled)"] == "| KoopmanFlow (w/o L_decoupled) | 5 of 6 tasks at 3 seeds | 92 / 32 | 42 / 42 | 90 |"
    gap = rows["gap (KoopmanFlow - cfm)"]
    # seen and unseen share a verdict: said once; the bucket's is its test's pooled one (a gap of 0 contradicts the
    # paper); adroit-door has its own
    assert gap == ("| gap (KoopmanFlow - cfm) | - | +30 (SE 4.5) / +30 (SE 4): KoopmanFlow leads | "
                   "+0 (SE 4): contradicts the paper | +30 (SE 4.7): KoopmanFlow leads |")
    assert rows["paper: KoopmanFlow (NFE 1; adroit: its main table)"].endswith("| 97.5 | 93.3 | 58 | 86.3 |")
    for m, n in (("koopmanflow", 45), ("cfm", 30)):  # window-open's third seed: the mean and its verdict
        _budget_cell(res / "budget", "window-open", m, 2, 8000, n)
    rows = compact()
    assert rows["KoopmanFlow (w/o L_decoupled)"].startswith("| KoopmanFlow (w/o L_decoupled) | 86.7 | ")  # 4 x 90, 2 x 80
    assert rows["gap (KoopmanFlow - cfm)"].startswith("| gap (KoopmanFlow - cfm) | +20 (SE 1.9): KoopmanFlow leads | ")  # sqrt(4 x 4.7² + 2 x 4.6²) / 6


def _docs_run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "experiments" / "ladder_report.py"), "--png", "", "--json", "", *args],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_the_documents_tables_are_the_reports_own():
    """README.md's and docs/benchmarks.md's generated tables equal what the committed results make:
    a results file committed without its tables regenerated, or a figure edited by hand, fails here."""
    run = _docs_run("--docs", "README.md", "docs/benchmarks.md", "--check")
    assert run.returncode == 0, run.stdout + run.stderr
    for doc in ("README.md", "docs/benchmarks.md"):
        assert "<!-- ladder_report:" in (ROOT / doc).read_text()


def test_docs_blocks_are_rewritten_in_place_and_checked(tmp_path):
    res = tmp_path / "results"
    for seed, n in enumerate((40, 30, 45)):
        _budget_cell(res / "budget", "lever-pull", "koopmanflow", seed, 1500, n)
    doc = tmp_path / "doc.md"
    before = "# Title\n\nprose before\n\n<!-- ladder_report:budget -->\n| an old | table |\n<!-- /ladder_report -->\nprose after\n"
    doc.write_text(before)
    stale = _docs_run("--results", str(res), "--docs", str(doc), "--check")
    assert stale.returncode == 1 and f"{doc}: budget" in stale.stderr and "regenerate" in stale.stderr
    assert doc.read_text() == before  # --check writes nothing
    wrote = _docs_run("--results", str(res), "--docs", str(doc))
    assert wrote.returncode == 0, wrote.stderr
    text = doc.read_text()
    assert text.startswith("# Title\n\nprose before\n\n<!-- ladder_report:budget -->\n| task | method | 1500 steps |")
    assert "| lever-pull | KoopmanFlow | 80 / 60 / 90: 76.7 (30) | not run | not run |\n<!-- /ladder_report -->\nprose after\n" in text
    assert not list(tmp_path.glob(".*.tmp"))
    assert _docs_run("--results", str(res), "--docs", str(doc), "--check").returncode == 0
    # a block naming no table, and an opening marker without its closing one: an error naming it, nothing written
    for bad, says in (("<!-- ladder_report:no-such-table -->\n|x|\n<!-- /ladder_report -->\n", "'no-such-table' names no table"),
                      ("<!-- ladder_report:budget -->\n|x|\n", "without its '<!-- /ladder_report -->'")):
        doc.write_text(bad)
        run = _docs_run("--results", str(res), "--docs", str(doc))
        assert run.returncode == 2 and str(doc) in run.stderr and says in run.stderr, run.stderr
        assert doc.read_text() == bad


def _analysed(path: Path, v_var: float | None, highpass: float) -> None:
    """A bucket cell with kf-eval's pooled analysis (v_var None: a model without an HKFFN)."""
    _masked(path, 20)
    d = json.loads(path.read_text())
    d["analysis"] = {"corr_v_var": v_var, "corr_naive_highpass": highpass}
    path.write_text(json.dumps(d))


def test_the_correlation_table_groups_the_bucket_cells_beside_the_paper(tmp_path):
    res = tmp_path / "results"
    d = res / "bucket-claim"
    for s, (a, b) in enumerate([(0.01, -0.02), (0.05, -0.03), (-0.04, 0.02)]):
        _analysed(d / f"koopmanflow-seed{s}-seen.json", a, -0.09)
        _analysed(d / f"koopmanflow-seed{s}-unseen.json", b, -0.08)
        _analysed(d / f"cfm-seed{s}-seen.json", None, -0.07)  # no v_var: no row of its own
    _masked(d / "dmd_identity-seed0-seen.json", 20)  # no analysis: left out
    _analysed(res / "h16" / "h16-dexart-bucket-koopmanflow-seed0-seen.json", 0.21, 0.05)
    _analysed(res / "h16" / "h16-dexart-bucket-koopmanflow-seed0-unseen.json", 0.25, 0.06)
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- ladder_report:correlations -->\n<!-- /ladder_report -->\n")
    run = _docs_run("--results", str(res), "--docs", str(doc))
    assert run.returncode == 0, run.stderr
    rows = doc.read_text().splitlines()[3:-1]
    assert rows == ["| T = 4, KoopmanFlow (w/o L_decoupled) NFE 1, seeds 0-2 | 6 | -0.040 to 0.050 | -0.090 to -0.080 | - | - |",
                    "| T = 16, KoopmanFlow, onestep | 2 | 0.210 / 0.250 | 0.050 / 0.060 | - | - |",
                    "| the paper (its real-robot runs) | | 0.228 | 0.038 | | |"], rows


def test_a_cell_with_its_results_is_not_trained_again(tmp_path):
    """experiments/cells.sh: a cell whose result files exist is skipped even when its run folder is gone (ignored
    files do not outlive a machine; results are committed); a cell without them trains, then evaluates."""
    import os
    import stat

    bin_ = tmp_path / "bin"
    bin_.mkdir()
    for tool in ("kf-collect", "kf-train", "kf-eval"):  # stand-ins that say they ran and make what the script checks
        body = {"kf-collect": 'out=$(echo "$@" | sed "s/.*--out \\([^ ]*\\).*/\\1/"); mkdir -p "$out"',
                "kf-train": 'out=$(echo "$@" | sed "s/.*--out \\([^ ]*\\).*/\\1/"); mkdir -p "$out"',
                "kf-eval": 'out=$(echo "$@" | sed "s/.*--json \\([^ ]*\\).*/\\1/"); echo "{}" > "$out"'}[tool]
        (bin_ / tool).write_text(f'#!/usr/bin/env bash\necho "{tool} $*" >> "{tmp_path}/calls"\n{body}\n')
        (bin_ / tool).chmod((bin_ / tool).stat().st_mode | stat.S_IEXEC)
    env = {**os.environ, "BIN": str(bin_), "GROUP": "g", "NICE": "", "MUJOCO_GL": "egl"}
    done = tmp_path / "results" / "g" / "metaworld-x-ladder-metaworld-cfm-seed0-steps100.json"
    done.parent.mkdir(parents=True)
    done.write_text("{}")
    cells = "ladder-metaworld-cfm@metaworld-x@0@100 ladder-metaworld-cfm@metaworld-x@1@100"
    out = subprocess.run(["bash", str(ROOT / "experiments" / "cells.sh")], cwd=tmp_path, capture_output=True, text=True,
                         env={**env, "CELLS": cells}, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "skip metaworld-x-ladder-metaworld-cfm-seed0-steps100: its results are in" in out.stdout
    calls = (tmp_path / "calls").read_text()
    assert "seed 0" not in calls and "--seed 1" in calls
    assert (tmp_path / "results" / "g" / "metaworld-x-ladder-metaworld-cfm-seed1-steps100.json").is_file()
