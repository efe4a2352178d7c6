"""A Zenoh link that idles between requests: the first request after an idle gap, and how soon a
client notices a server that died without closing (kill -9), for Zenoh's default lease and a short one.

    python -m tests.reliability.keepalive [--leases 10000 2000] [--gaps 0.05 1 5 12] [--reps 3] [--out results/reliability/keepalive.json]

For each lease (``transport/link/tx/lease`` ms, with ``transport/link/tx/keep_alive`` 4: a keep-alive
every lease / 4 on an idle link), the same Zenoh config on both sides: a real kf-serve of the bundled
checkpoint on a free loopback port, and a PolicyClient here that sends one act request after each
idle gap (``--reps`` times). Then the seconds until the client's set of live replicas is empty, for a
server frozen with SIGSTOP (a hung process or a silently dead link: its socket stays open, only the
missing keep-alives tell) and, after SIGCONT, for the server killed with -9 (the kernel closes the
socket at once). Writes the round trips per
gap and the detection time per lease, with the command, the commit and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
from koopmanflow.evaluate import write_json  # noqa: E402
from koopmanflow.policy.checkpoint import code_revision  # noqa: E402
from koopmanflow.procs import stop  # noqa: E402
from koopmanflow.protocol.transport import free_port  # noqa: E402


def one_lease(lease_ms: int, gaps: list[float], reps: int, tmp: Path) -> dict:
    from koopmanflow.client import PolicyClient
    from koopmanflow.protocol import TransportSettings

    cfg = tmp / f"lease-{lease_ms}.json5"
    cfg.write_text(json.dumps({"transport": {"link": {"tx": {"lease": lease_ms, "keep_alive": 4}}}}))
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "RERUN_ANALYTICS": "false", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([str(Path(sys.executable).parent / "kf-serve"), "--ckpt",
                             str(ROOT / "checkpoints" / "dexart-bucket-small"), "--listen", ep, "--threads", "1",
                             "--zenoh-config", str(cfg)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    for line in proc.stdout:
        if line.startswith("kf-serve: serving"):
            break
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    out: dict = {"lease_ms": lease_ms, "keep_alive": 4, "round_trip_ms_after_gap": {}}
    try:
        settings = TransportSettings(connect=[ep], listen=[], config_file=str(cfg))
        with PolicyClient.connect(settings=settings, timeout=5.0) as c:
            md = c.metadata
            obs = {k: np.zeros((md.n_obs_steps, *s.shape), s.dtype) for k, s in md.obs_spec.items()}
            c.act(obs, step=0)  # warm
            for gap in gaps:
                rtts = []
                for _ in range(reps):
                    time.sleep(gap)
                    t0 = time.perf_counter()
                    c.act(obs, step=0)
                    rtts.append(round((time.perf_counter() - t0) * 1e3, 2))
                out["round_trip_ms_after_gap"][f"{gap:g}"] = rtts
            # a server that hangs, or a link that dies silently (a cable, a NAT, a host losing power): the
            # socket stays open and only the missing keep-alives tell; SIGSTOP freezes the process so
            t0 = time.monotonic()
            proc.send_signal(signal.SIGSTOP)
            while c.live_replicas() and time.monotonic() - t0 < 60:
                time.sleep(0.01)
            out["silent_server_noticed_s"] = round(time.monotonic() - t0, 2)
            proc.send_signal(signal.SIGCONT)
            while not c.live_replicas() and time.monotonic() - t0 < 90:  # it comes back: the token again
                time.sleep(0.05)
            out["back_after_cont"] = bool(c.live_replicas())
            t0 = time.monotonic()
            proc.send_signal(signal.SIGKILL)  # a process that dies: the kernel closes its socket at once
            while c.live_replicas() and time.monotonic() - t0 < 60:
                time.sleep(0.01)
            out["killed_server_noticed_s"] = round(time.monotonic() - t0, 2)
    finally:
        stop(proc)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--leases", type=int, nargs="+", default=[10000, 2000])
    ap.add_argument("--gaps", type=float, nargs="+", default=[0.05, 1.0, 5.0, 12.0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default="results/reliability/keepalive.json")
    a = ap.parse_args(argv)
    res = {"command": " ".join(["python", "-m", "tests.reliability.keepalive", *(argv if argv is not None else sys.argv[1:])]),
           "commit": code_revision(), "date": time.strftime("%Y-%m-%d %H:%M"), "load_avg_before": os.getloadavg()[0],
           "link": "TCP loopback", "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        for lease in a.leases:
            r = one_lease(lease, a.gaps, a.reps, Path(tmp))
            res["runs"].append(r)
            print(json.dumps(r), flush=True)
    res["load_avg_after"] = os.getloadavg()[0]
    write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
