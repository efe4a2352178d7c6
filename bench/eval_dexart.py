"""Evaluate a checkpoint on a dexart task through the real serving path (a script, not a test).

Starts `kf-serve --ckpt CKPT` on a free loopback port, runs `kf-client --env ENV` for each instance
set (seen, unseen), and writes one results file with the success rates, episode lengths and
latencies of both runs. With --rerun-dir, server and client save their Rerun recordings there
(`kf-analyze` reads them).

    python bench/eval_dexart.py --ckpt runs/bucket-small --env dexart-bucket --episodes 20 \
        --out results/eval_bucket_small.json [--rerun-dir runs/eval-rrd]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _proc import free_port, stop  # noqa: E402




def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", default="dexart-bucket")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--instances", nargs="+", default=["seen", "unseen"], choices=["seen", "unseen"])
    ap.add_argument("--seed", type=int, default=100000, help="first episode seed (far from the demos' seeds)")
    ap.add_argument("--nfe", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the server")
    ap.add_argument("--rerun-dir", default=None, help="save server and client recordings here")
    ap.add_argument("--out", required=True)
    ap.add_argument("--work", default="runs/eval", help="folder for the client summaries and the server log")
    args = ap.parse_args()

    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), RERUN_ANALYTICS="false")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rrd = Path(args.rerun_dir) if args.rerun_dir else None
    if rrd:
        rrd.mkdir(parents=True, exist_ok=True)
    serve = [str(BIN / "kf-serve"), "--ckpt", args.ckpt, "--listen", ep, "--threads", str(args.threads)]
    if args.nfe:
        serve += ["--nfe", str(args.nfe)]
    if rrd:
        serve += ["--rerun", f"save:{rrd / 'server.rrd'}"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    log_path = work / f"{out.stem}.serve.log"
    with open(log_path, "w") as log:
        srv = subprocess.Popen(serve, stdout=log, stderr=subprocess.STDOUT, env=env)
    results: dict = {"ckpt": args.ckpt, "env": args.env, "episodes": args.episodes, "seed": args.seed,
                     "nfe": args.nfe, "server_log": str(log_path), "runs": {}}
    try:
        for inst in args.instances:
            summary = work / f"{out.stem}.{inst}.client.json"
            cmd = [str(BIN / "kf-client"), "--env", args.env, "--episodes", str(args.episodes), "--connect", ep,
                   "--seed", str(args.seed), "--instances", inst, "--json", str(summary), "--connect-timeout", "120",
                   "--no-progress"]
            if rrd:
                cmd += ["--rerun", f"save:{rrd / f'client-{inst}.rrd'}"]
            t0 = time.time()
            print(f"== {args.env} {inst}: {args.episodes} episodes", flush=True)
            r = subprocess.run(cmd, env=env)
            if r.returncode != 0:
                print(f"kf-client failed with exit code {r.returncode}", file=sys.stderr)
                return r.returncode
            s = json.loads(summary.read_text())
            s["wall_s"] = round(time.time() - t0, 1)
            results["runs"][inst] = s
            print(f"   success {s.get('success_rate')} (at some step {s.get('ever_success_rate')})", flush=True)
    finally:
        stop(srv, 30, signal.SIGINT)
    results["success_rate"] = {k: v.get("success_rate") for k, v in results["runs"].items()}
    results["ever_success_rate"] = {k: v.get("ever_success_rate") for k, v in results["runs"].items()}
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(out)
    print(json.dumps(results["success_rate"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
