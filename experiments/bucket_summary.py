"""Collects the dexart-bucket runs on today's expert's demonstrations into results/experiments/bucket/new_expert.json.

    python experiments/bucket_summary.py [--root results/experiments/bucket] [--out results/experiments/bucket/new_expert.json]

Every figure comes from a kf-eval file under results/ (its successes, episodes, seeds, NFE, and the
checkpoint's own training record: steps, config, held-out NFE-1 MSE); each run is listed with the
kf-train command that made it and each figure with the file it came from. A file that is not there
is left out, so the summary can be made again at any point of the work.

The data: 100 demonstrations of the 4.5-5.5 cm expert (``BucketExpert.OUT``), ``kf-collect --env
dexart-bucket --episodes 100 --out data/dexart-bucket-wide.zarr --seed 1000``; seen / unseen: kf-eval 50
episodes from seed 100000; validation: 50 from seed 300000, the seeds used for choosing (never the
evaluation seeds); seeds 200000..: the stage diagnostic's 30.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

R = Path("results/experiments/bucket")
TRAIN = ("kf-train --data {data} --config {cfg} --steps {steps} --set model.alpha=0.8 --set train.num_threads=1 "
         "--set train.state_noise=0.15 --keep-every 2000 --name {name} --out {out}")
WIDE = "data/dexart-bucket-wide.zarr"

# run label -> how it was trained and which kf-eval files hold its figures (paths under results/experiments/bucket/)
RUNS: dict[str, dict] = {
    "KoopmanFlow, NFE 1, 4000 steps (the ladder cell)": dict(
        cfg="small", steps=4000, name="dexart-bucket", out="runs/scale/wide", data=WIDE,
        files={"seen": "../../ladder/dexart-bucket-koopmanflow-seen", "unseen": "../../ladder/dexart-bucket-koopmanflow-unseen",
               "validation": "val/wide-expert", "NFE 5, seen": "../../ladder/dexart-bucket-koopmanflow-nfe5-seen"}),
    "cfm, NFE 1, 4000 steps (the ladder cell)": dict(
        cfg="small:cfm", steps=4000, name="dexart-bucket-cfm", out="runs/scale/wide-cfm", data=WIDE,
        files={"seen": "../../ladder/dexart-bucket-cfm-seen", "unseen": "../../ladder/dexart-bucket-cfm-unseen"}),
    "fm, NFE 10, 4000 steps (the ladder cell)": dict(
        cfg="small:fm", steps=4000, name="dexart-bucket-fm", out="runs/scale/wide-fm", data=WIDE,
        files={"seen": "../../ladder/dexart-bucket-fm-seen", "unseen": "../../ladder/dexart-bucket-fm-unseen"}),
    "KoopmanFlow, NFE 1, 8000 steps (bundled)": dict(
        cfg="small", steps=8000, name="dexart-bucket", out="runs/scale/wide-8k", data=WIDE,
        files={"seen": "8k/seen", "unseen": "8k/unseen", "validation": "val/wide-8k", "NFE 5, seen": "8k/nfe5-seen",
               "seeds 200000.. (the stage diagnostic's), seen": "val/wide-8k-seed200000",
               **{f"validation, snapshot at step {s}": f"val/wide-8k-ckpt-{s:06d}" for s in (2000, 4000, 6000)}}),
    "cfm, NFE 1, 8000 steps": dict(
        cfg="small:cfm", steps=8000, name="dexart-bucket-cfm", out="runs/scale/wide-cfm-8k", data=WIDE,
        files={"seen": "8k/cfm-seen", "unseen": "8k/cfm-unseen", "validation": "val/wide-cfm-8k",
               "seeds 200000.. (the stage diagnostic's), seen": "val/wide-cfm-8k-seed200000"}),
    "fm, NFE 10, 8000 steps": dict(
        cfg="small:fm", steps=8000, name="dexart-bucket-fm", out="runs/scale/wide-fm-8k", data=WIDE,
        files={"seen": "8k/fm-seen", "unseen": "8k/fm-unseen"}),
    "KoopmanFlow, NFE 1, 4000 steps, hook 6-7 cm (data/dexart-bucket-wider.zarr)": dict(
        cfg="small", steps=4000, name="dexart-bucket", out="runs/scale/wider", data="data/dexart-bucket-wider.zarr",
        files={"validation": "val/wider"}),
}
DATA = {
    WIDE: "kf-collect --env dexart-bucket --episodes 100 --out data/dexart-bucket-wide.zarr --seed 1000",
    "data/dexart-bucket-wider.zarr": (
        "python -c \"import sys; from koopmanflow.envs import dexart_experts as d; d.BucketExpert.OUT = (0.06, 0.07); "
        "from koopmanflow.envs.collect import main; sys.exit(main())\" --env dexart-bucket --episodes 100 "
        "--out data/dexart-bucket-wider.zarr --seed 1000"),
}


def figure(path: Path, d: dict) -> dict:
    """The figures of one kf-eval file ``d`` (read from ``path``)."""
    return {"successes": d["successes"], "episodes": d["episodes"], "success_rate": d["success_rate"],
            "ever_success_rate": d["ever_success_rate"], "nfe": d["nfe"], "seed": d["seed"],
            "instances": d.get("instances"), "file": str(path)}


def summarise(root: Path = R) -> dict:
    runs = {}
    for label, r in RUNS.items():
        entry: dict = {"train": TRAIN.format(**r)}
        for part, f in r["files"].items():
            path = root / f"{f}.json"
            if not path.exists():
                continue
            d = json.loads(path.read_text())
            entry[part] = figure(path, d)
            training = d.get("checkpoint", {}).get("training", {})
            if training.get("steps") == r["steps"] and training.get("config") == r["cfg"]:  # the run's last checkpoint
                for k in ("val_mse_nfe1", "val_mse_nfe10"):
                    if k in training:
                        entry.setdefault(k, round(training[k], 6))
        runs[label] = entry
    return {"what": "dexart-bucket on the demonstrations of today's expert (hook down 4.5-5.5 cm beyond the wire), "
                    "100 demos, small, steps x 128, each run's last checkpoint unless a snapshot is named; seen / "
                    "unseen: kf-eval 50 episodes from seed 100000; validation: 50 from seed 300000 (for choosing, "
                    "never the evaluation seeds); success = the env's criterion at the episode's end, "
                    "ever_success_rate = at some step",
            "made_by": "python experiments/bucket_summary.py", "data": DATA, "runs": runs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(R), help="the folder of the kf-eval files")
    ap.add_argument("--out", default=str(R / "new_expert.json"))
    a = ap.parse_args(argv)
    doc = summarise(Path(a.root))
    tmp = Path(a.out + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(a.out)  # never a half-written summary
    for label, e in doc["runs"].items():
        figs = {p: f"{v['successes']}/{v['episodes']}" for p, v in e.items() if isinstance(v, dict)}
        print(label, figs, e.get("val_mse_nfe1"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
