"""Soak: many clients through kf-router to two kf-serve replicas, one killed with -9 and restarted mid-run (a script).

    python -m tests.reliability.soak [--clients 32] [--requests 1000] [--ckpt checkpoints/dexart-bucket-small] [--out results/reliability/soak.json]

Starts kf-router on a free 127.0.0.1 port and two kf-serve replicas (A and B) in client mode behind
it. ``--clients`` threads each open a PolicyClient (client mode, through the router; timeout 2 s, two
retries) and send ``--requests`` act requests, each with its own observation and seed. When a third of
all requests is answered, replica A is killed with SIGKILL, and started again 2 s later.

Counted: lost requests (a PolicyTimeout or PolicyError after the client's retries), round trips
(p50 / p99, ms), failovers and retries (the clients' own counters), replies per replica. Misrouted:
every reply is checked against its request: its id (PolicyClient checks it) and its actions, which a
replay of a sample of the requests (same observation, same seed, the replica left alive) must
reproduce to 1e-4. Writes ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
from koopmanflow.procs import stop  # noqa: E402
from koopmanflow.protocol.transport import free_port  # noqa: E402


def launch(args: list[str], ready: str) -> subprocess.Popen:
    env = dict(os.environ, RERUN_ANALYTICS="false")
    proc = subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=ROOT)
    for line in proc.stdout:
        if ready in line:
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc
    raise RuntimeError(f"{args[0]} did not start (exit {proc.wait()})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--ckpt", default=str(ROOT / "checkpoints" / "dexart-bucket-small"))
    ap.add_argument("--threads", type=int, default=1, help="torch threads per replica")
    ap.add_argument("--replay", type=int, default=500, help="requests replayed to check their actions")
    ap.add_argument("--out", default=str(ROOT / "results" / "reliability" / "soak.json"))
    a = ap.parse_args()

    from koopmanflow.client import PolicyClient
    from koopmanflow.client.chunk import PolicyError, PolicyTimeout
    from koopmanflow.protocol import TransportSettings

    ep = f"tcp/127.0.0.1:{free_port()}"
    serve = ["koopmanflow.server.serve", "--ckpt", a.ckpt, "--mode", "client", "--connect", ep,
             "--threads", str(a.threads)]
    router = launch(["koopmanflow.server.router", "--listen", ep], "routing on")
    procs = {"router": router}
    try:
        procs["A"] = launch(serve + ["--replica", "A"], "serving")
        procs["B"] = launch(serve + ["--replica", "B"], "serving")
        settings = TransportSettings(mode="client", connect=[ep])
        clients = [PolicyClient.connect(None, settings=settings, timeout=2.0, retries=2) for _ in range(a.clients)]
        meta = clients[0].metadata
        for c in clients:  # both replicas known to every client before the run
            deadline = time.monotonic() + 10
            while len(c.live_replicas()) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
        total = a.clients * a.requests
        answered = [0]
        lock = threading.Lock()
        kill_at = total // 3
        events: dict[str, float] = {}
        results: dict[tuple[int, int], tuple] = {}
        lost: list[str] = []
        rtts: list[float] = []

        def obs_for(i: int, k: int) -> dict:
            rng = np.random.default_rng([i, k])
            return {name: (rng.standard_normal((meta.n_obs_steps, *s.shape)) * 0.1).astype(s.dtype)
                    for name, s in meta.obs_spec.items()}

        def killer() -> None:
            while answered[0] < kill_at:
                time.sleep(0.01)
            events["kill_s"] = time.monotonic() - t0
            procs["A"].send_signal(signal.SIGKILL)
            procs["A"].wait()
            time.sleep(2.0)
            events["restart_s"] = time.monotonic() - t0
            procs["A"] = launch(serve + ["--replica", "A"], "serving")
            events["back_s"] = time.monotonic() - t0

        def run(i: int) -> None:
            c = clients[i]
            for k in range(a.requests):
                try:
                    ch = c.act(obs_for(i, k), step=k, seed=i * 100_000 + k)
                    with lock:
                        results[i, k] = (ch.replica, np.array(ch.actions))
                        rtts.append(ch.rtt_ms)
                except (PolicyTimeout, PolicyError) as e:
                    with lock:
                        lost.append(f"client {i} request {k}: {e}")
                with lock:
                    answered[0] += 1

        t0 = time.monotonic()
        kt = threading.Thread(target=killer)
        kt.start()
        ts = [threading.Thread(target=run, args=(i,)) for i in range(a.clients)]
        [t.start() for t in ts]
        [t.join() for t in ts]
        kt.join()
        wall = time.monotonic() - t0
        counters = {k: sum(c.counters[k] for c in clients) for k in clients[0].counters}
        per_replica: dict[str, int] = {}
        for rep, _ in results.values():
            per_replica[rep] = per_replica.get(rep, 0) + 1
        # misrouting: replay a sample on one replica; each reply must be its own request's chunk
        rng = np.random.default_rng(0)
        keys = list(results)
        sample = [keys[j] for j in rng.choice(len(keys), min(a.replay, len(keys)), replace=False)]
        replay = PolicyClient.connect("kf/" + meta.name + "/act/B", settings=settings, timeout=5.0, retries=0)
        mismatched = []
        for i, k in sample:
            again = replay.act(obs_for(i, k), step=k, seed=i * 100_000 + k)
            if not np.allclose(again.actions, results[i, k][1], atol=1e-4):
                mismatched.append([i, k, float(np.abs(again.actions - results[i, k][1]).max())])
        replay.close()
        for c in clients:
            c.close()
    finally:
        for p in procs.values():
            stop(p, 20)
    r = np.asarray(rtts)
    res = {"what": __doc__.split("\n")[0], "command": " ".join(sys.argv), "clients": a.clients,
           "requests_per_client": a.requests, "requests": total, "answered": len(results), "lost": len(lost),
           "lost_examples": lost[:10], "replayed": len(sample), "misrouted": len(mismatched),
           "misrouted_examples": mismatched[:10], "wall_s": round(wall, 1),
           "requests_per_s": round(total / wall, 1),
           "rtt_ms": {"p50": round(float(np.percentile(r, 50)), 2), "p99": round(float(np.percentile(r, 99)), 2),
                      "max": round(float(r.max()), 1)} if len(r) else None,
           "failovers": counters.get("failovers", 0), "retries": counters.get("retries", 0),
           "client_timeouts": counters.get("timeouts", 0),
           "replies_per_replica": per_replica, "kill": {k: round(v, 2) for k, v in events.items()},
           "server": {"ckpt": os.path.relpath(a.ckpt, ROOT), "policy": meta.name, "threads": a.threads},
           "ok": len(lost) == 0 and not mismatched and len(results) == total}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
