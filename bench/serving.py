"""Benchmark of the serving path: what our protocol and server add on top of raw Zenoh, and batching.

Two processes on loopback, one Zenoh session each, the same transport settings for every path:
- the server process serves the `small` model (random weights) twice, batching on (max-batch 16)
  and off (max-batch 1), plus a bare queryable that answers with the bytes of a real reply;
- this process measures, interleaved in rounds so both see the same machine noise:
  raw:      querier round trip of the real request bytes to the bare queryable (the floor);
  act:      PolicyClient.act round trip; overhead = round trip - the server-reported inference time;
  busy:     PolicyClient(busy_poll=True).act to the same replica (polls for the reply, no sleeping
            thread to wake), and raw_busy, the bare queryable's reply polled for the same way;
  zero:     the same through a policy with an instant infer (our code's cost without the model's idle gap);
  spin:     a second server process, started after the first one stopped, whose only replica runs
            PolicyServer(busy_poll=True) (its worker polls the queue instead of sleeping on it: it keeps
            a core busy, so it gets the machine alone); a polling client against it, and the raw
            (blocking) raw query again in the same rounds (overhead_spin_*: both sides polling, the
            lowest we get; half as many requests as the other paths, since the phase runs alone);
  gap:      the bare queryable after sleeping the model's median time, minus that sleep (the floor for a
            request with a model-long gap: threads that slept get woken on a shared CPU);
  batching: 16 threads (one PolicyClient / querier each) for a fixed time, batching on vs off;
  rerun:    the act round trip to a replica that logs every chunk to Rerun (ServerTelemetry saving to
            a file in a temp dir) against the same requests to one that does not, in alternating
            phases of 50 (rerun_overhead_ratio = p50 on / p50 off);
  openpi:   the same requests as `act` to the same replica through kf-serve's openpi websocket endpoint
            (server/openpi_ws.py, on a 127.0.0.1 port of the server process), from an openpi-style client
            (websockets' sync client and openpi's msgpack-numpy format, as openpi-client's
            WebsocketClientPolicy.infer does), in the same rounds: openpi_ws_p50_ms / openpi_ws_p99_ms
            beside the Zenoh path's act_rtt_p50_ms / act_rtt_p99_ms.

    python bench/serving.py [--n 2000] [--low-latency] [--out results/bench/serving.json]

Writes results/bench/serving.json (overhead_p50_ms, overhead_p99_ms, raw_zenoh_p50_ms,
batching_speedup_16, rerun_overhead_ratio, openpi_ws_p50_ms, openpi_ws_p99_ms, and the details).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from koopmanflow.protocol.transport import free_port

S, P, A = 33, 512, 26  # state dim, points, action dim (the scale of the measurements)
RAW_KEY = "bench/raw"
GAP_KEY = "bench/raw_gap"
TARGETS = {"overhead_p50_ms": 0.35, "overhead_p50_over_raw": 1.3, "overhead_p99_ms": 1.0, "batching_speedup_16": 3.0,
           "rerun_overhead_ratio": 1.10}
RERUN_RECORDING = "bench-serving"


def obs_spec() -> dict:
    return {"agent_pos": {"shape": [S], "dtype": "float32"}, "point_cloud": {"shape": [P, 3], "dtype": "float32"}}


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def settings(args, server: bool, ep: str):
    from koopmanflow.protocol import TransportSettings
    if server:
        return TransportSettings(listen=[ep], low_latency=args.low_latency)
    return TransportSettings(connect=[ep], listen=[], low_latency=args.low_latency)


# ---------------------------------------------------------------------------------------- server side
class ZeroPolicy:
    """The small model's metadata with an instant `infer` (zeros): the whole serving path minus the
    model, to separate what our code costs from the OS waking threads after a model-long idle gap."""

    def __init__(self, metadata):
        self.metadata = metadata

    def infer(self, obs, *, nfe=None, seeds=None):
        B, T, A_ = len(next(iter(obs.values()))), self.metadata.horizon, self.metadata.action_dim
        return {"actions": np.zeros((B, T, A_), np.float32), "energy_inv": np.zeros((B, T), np.float32),
                "energy_var": np.zeros((B, T), np.float32)}

    def reset(self):
        pass


def run_server(args) -> None:
    from koopmanflow.protocol.session import open_session
    from koopmanflow.protocol import ActReply, encode
    from koopmanflow.server.local_policy import LocalPolicy
    from koopmanflow.server.policy_server import PolicyServer, ServerConfig

    policy = LocalPolicy.load(args.ckpt, threads=args.threads or None)
    policy.warmup()
    md = policy.metadata
    session = open_session(settings(args, True, args.listen))
    reply = encode(ActReply(id=1, actions=np.zeros((md.horizon, md.action_dim), np.float32),
                            energy_inv=np.zeros(md.horizon, np.float32), energy_var=np.zeros(md.horizon, np.float32),
                            queue_ms=0.01, infer_ms=1.0, total_ms=1.1, replica="abcdef01", batch=1, nfe=1))

    def echo(q):
        with q:
            q.reply(RAW_KEY, reply)

    raw = session.declare_queryable(RAW_KEY, echo)
    # the same bare queryable after a model-long pause (sleeping the model's median time): what any
    # request with an inference gap pays on this machine for threads waking up, our code or not
    obs = {k: np.zeros((1, md.n_obs_steps, *s.shape), np.float32) for k, s in md.obs_spec.items()}
    times = []
    for _ in range(20):
        t = time.perf_counter()
        policy.infer(obs, seeds=[0])
        times.append(time.perf_counter() - t)
    gap = float(np.median(times))

    def echo_gap(q):
        t = time.perf_counter()
        time.sleep(gap)
        waited = f"{(time.perf_counter() - t) * 1e3:.6f}".encode()
        with q:
            q.reply(GAP_KEY, reply, attachment=waited)

    raw_gap = session.declare_queryable(GAP_KEY, echo_gap)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    tel = None
    if args.spin_only:  # one replica whose worker polls its queue (it keeps a core busy)
        servers = [PolicyServer(policy, session, ServerConfig(name="bench-spin", max_batch=16, busy_poll=True))]
    else:
        from koopmanflow.telemetry.server import ServerTelemetry
        tel = ServerTelemetry(f"save:{args.rerun_dir}/bench.rrd", md)
        servers = [PolicyServer(policy, session, ServerConfig(name="bench-b16", max_batch=16)),
                   PolicyServer(policy, session, ServerConfig(name="bench-b1", max_batch=1)),
                   PolicyServer(ZeroPolicy(md), session, ServerConfig(name="bench-zero", max_batch=16)),
                   PolicyServer(policy, session, ServerConfig(name="bench-rr", max_batch=16), telemetry=tel)]
    for srv in servers:
        srv.start()
    openpi = None
    if args.openpi_port:  # openpi clients of the batching replica, through its own worker
        from koopmanflow.server.openpi_ws import OpenpiEndpoint
        openpi = OpenpiEndpoint(servers[0], host="127.0.0.1", port=args.openpi_port).start()
    print(f"READY {md.num_params} {md.horizon} {len(reply)}", flush=True)
    stop.wait()
    if openpi is not None:
        openpi.stop()
    for srv in servers:
        srv.stop()
    if tel is not None:
        print("RERUN " + json.dumps(tel.close()), flush=True)
    raw.undeclare()
    raw_gap.undeclare()
    session.close()


# ---------------------------------------------------------------------------------------- client side
def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs, np.float64), q))


def measure_codec(obs, md) -> dict:
    from koopmanflow.protocol import ActReply, ActRequest, decode_reply, decode_request, encode
    req = ActRequest(id=1, obs=obs, episode="e", step=0)
    rep = ActReply(id=1, actions=np.zeros((md.horizon, md.action_dim), np.float32),
                   energy_inv=np.zeros(md.horizon, np.float32), energy_var=np.zeros(md.horizon, np.float32))
    rb, pb = encode(req), encode(rep)
    out = {}
    for name, fn in (("encode_request_us", lambda: encode(req)), ("decode_request_us", lambda: decode_request(rb)),
                     ("encode_reply_us", lambda: encode(rep)), ("decode_reply_us", lambda: decode_reply(pb))):
        best = float("inf")
        for _ in range(5):  # best of 5 batches: a microbenchmark on a shared machine
            t = time.perf_counter()
            for _ in range(1000):
                fn()
            best = min(best, (time.perf_counter() - t) / 1000 * 1e6)
        out[name] = best
    out["request_bytes"], out["reply_bytes"] = len(rb), len(pb)
    return out


def throughput(session, key: str, obs, seconds: float, threads: int = 16) -> tuple[float, list[int]]:
    from koopmanflow.client import PolicyClient
    from koopmanflow.protocol import parse_policy_key

    keys, _ = parse_policy_key(key)
    metas = PolicyClient._handshake(session, keys, "kf")[1]
    clients = [PolicyClient(session, keys, metas, timeout=10.0, owns_session=False) for _ in range(threads)]
    for c in clients:
        c.act(obs)  # warm each querier
    counts, batches = [0] * threads, []
    start = threading.Barrier(threads + 1)
    stop_at = [0.0]

    def run(i):
        start.wait()
        while time.perf_counter() < stop_at[0]:
            ch = clients[i].act(obs)
            counts[i] += 1
            batches.append(ch.batch)

    ts = [threading.Thread(target=run, args=(i,)) for i in range(threads)]
    [t.start() for t in ts]
    stop_at[0] = time.perf_counter() + seconds
    t0 = time.perf_counter()
    start.wait()
    [t.join() for t in ts]
    elapsed = time.perf_counter() - t0
    for c in clients:
        c.close()
    return sum(counts) / elapsed, batches


def start_server(args, ckpt, ep: str, tmp: Path, spin_only: bool = False, openpi_port: int | None = None):
    """The bench's server process; returns it and (num_params, horizon, reply_bytes) once it is ready."""
    cmd = [sys.executable, __file__, "--role", "server", "--ckpt", str(ckpt), "--listen", ep,
           "--threads", str(args.threads), "--rerun-dir", str(tmp)] + (["--low-latency"] if args.low_latency else [])
    if spin_only:
        cmd.append("--spin-only")
    if openpi_port:
        cmd += ["--openpi-port", str(openpi_port)]
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    line = server.stdout.readline()
    if not line.startswith("READY"):
        stop_server(server)
        raise RuntimeError(f"bench server did not start: {line!r}")
    return server, tuple(map(int, line.split()[1:]))


def stop_server(server) -> str:
    server.send_signal(signal.SIGTERM)
    try:
        rest, _ = server.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        server.kill()
        rest = ""
    return rest or ""


def bench_request(md):
    """The observation every path sends (fixed seed) and its encoded ActRequest for the raw paths."""
    from koopmanflow.protocol import ActRequest, encode
    rng = np.random.default_rng(0)
    obs = {"agent_pos": rng.standard_normal((md.n_obs_steps, S)).astype(np.float32),
           "point_cloud": rng.standard_normal((md.n_obs_steps, P, 3)).astype(np.float32)}
    return obs, encode(ActRequest(id=123456, obs=obs, episode="e", step=0))


def raw_rtt_ms(querier, payload: bytes) -> float:
    """One bare round trip of payload through querier (the reply's bytes are read, as a client would)."""
    t = time.perf_counter()
    for r in querier.get(payload=payload):
        r.ok.payload.to_bytes()
    return (time.perf_counter() - t) * 1e3


class OpenpiWsClient:
    """What openpi-client's WebsocketClientPolicy does on the wire (its package lives in another venv:
    numpy<2): connect, read the metadata frame, then one packed observation out and one packed reply in
    per request; a text frame is an error."""

    def __init__(self, port: int):
        from websockets.sync.client import connect

        from koopmanflow.server.openpi_codec import packb, unpackb
        self._packb, self._unpackb = packb, unpackb
        # entered as a context manager (websockets >= 17 warns otherwise); closed by close()
        self._ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=10).__enter__()
        self.metadata = unpackb(self._ws.recv(10))

    def infer(self, obs: dict) -> dict:
        self._ws.send(self._packb(obs))
        r = self._ws.recv(10)
        if isinstance(r, str):
            raise RuntimeError(f"openpi endpoint: {r}")
        return self._unpackb(r)

    def close(self) -> None:
        self._ws.close()


def measure_spin(args, ckpt, tmp: Path) -> dict:
    """Both sides polling: PolicyServer(busy_poll=True) in a fresh server process (alone on the machine,
    since its worker keeps a core busy) and PolicyClient(busy_poll=True); the raw query in the same rounds."""
    from koopmanflow.client import PolicyClient
    from koopmanflow.protocol.session import open_session

    ep = free_endpoint()
    server, _ = start_server(args, ckpt, ep, tmp, spin_only=True)
    try:
        session = open_session(settings(args, False, ep))
        c = PolicyClient.connect("kf/bench-spin", session=session, timeout=10.0, busy_poll=True)
        obs, raw_payload = bench_request(c.metadata)
        raw_q = session.declare_querier(RAW_KEY, timeout=10.0)
        for _ in range(200):
            c.act(obs)
        raw, spin = [], []
        rounds, per = 10, max(1, args.n // 20)  # n / 2 requests: this phase runs after all the others
        for _ in range(rounds):
            raw += [raw_rtt_ms(raw_q, raw_payload) for _ in range(per)]
            for i in range(per):
                ch = c.act(obs, step=i)
                spin.append(ch.rtt_ms - ch.infer_ms)
        c.close()
        session.close()
    finally:
        stop_server(server)
    return {"overhead_spin_p50_ms": pct(spin, 50), "overhead_spin_p90_ms": pct(spin, 90),
            "overhead_spin_p99_ms": pct(spin, 99), "raw_zenoh_spin_phase_p50_ms": pct(raw, 50),
            "requests_spin_path": len(spin)}


def run_client(args) -> dict:
    from koopmanflow.client import PolicyClient
    from koopmanflow.protocol.session import open_session
    from koopmanflow.policy.runtime import make_random_checkpoint

    load_before = os.getloadavg()[0]  # other jobs on the machine inflate every latency here: recorded
    tmp = Path(tempfile.mkdtemp(prefix="kf-bench-"))
    ckpt = make_random_checkpoint(tmp / "small", obs_spec=obs_spec(), action_dim=A, config=args.config,
                                  name="bench", seed=0)
    ep = free_endpoint()
    openpi_port = free_port()
    server, (num_params, horizon, reply_bytes) = start_server(args, ckpt, ep, tmp, openpi_port=openpi_port)
    try:
        session = open_session(settings(args, False, ep))
        client = PolicyClient.connect("kf/bench-b16", session=session, timeout=10.0)
        md = client.metadata
        obs, raw_payload = bench_request(md)
        raw_q = session.declare_querier(RAW_KEY, timeout=10.0)
        gap_q = session.declare_querier(GAP_KEY, timeout=10.0)
        gap_floor = []
        zclient = PolicyClient.connect("kf/bench-zero", session=session, timeout=10.0)
        rclient = PolicyClient.connect("kf/bench-rr", session=session, timeout=10.0)
        bclient = PolicyClient.connect("kf/bench-b16", session=session, timeout=10.0, busy_poll=True)
        pclient = OpenpiWsClient(openpi_port)  # the same replica (bench-b16) through its openpi endpoint
        openpi_obs = {"observation/state": obs["agent_pos"], "observation/point_cloud": obs["point_cloud"]}
        openpi_rtt, openpi_overhead = [], []
        raw, rtt, infer, overhead, zero, rtt_rr = [], [], [], [], [], []
        raw_busy, busy = [], []
        for i in range(200):  # warm-up of every path
            for r in raw_q.get(payload=raw_payload):
                r.ok.payload.to_bytes()
            client.act(obs)
            bclient.act(obs)
            zclient.act(obs)
            rclient.act(obs, step=i, recording=RERUN_RECORDING)
            pclient.infer(openpi_obs)
        rr_step = 200
        rounds = 10
        per = max(1, args.n // rounds)
        for _ in range(rounds):
            raw += [raw_rtt_ms(raw_q, raw_payload) for _ in range(per)]
            for i in range(per):
                ch = client.act(obs, step=i)
                rtt.append(ch.rtt_ms)
                infer.append(ch.infer_ms)
                overhead.append(ch.rtt_ms - ch.infer_ms)
            for _ in range(per):  # the same requests to the same replica, openpi's way
                t = time.perf_counter()
                r = pclient.infer(openpi_obs)
                openpi_rtt.append((time.perf_counter() - t) * 1e3)
                openpi_overhead.append(openpi_rtt[-1] - r["server_timing"]["infer_ms"])
            for i in range(per):
                ch = zclient.act(obs, step=i)
                zero.append(ch.rtt_ms - ch.infer_ms)
            for _ in range(per):  # the floor for a polling client: the same raw query, its reply polled for
                t = time.perf_counter()
                bclient._first_reply(raw_q.get(payload=raw_payload)).ok.payload.to_bytes()
                raw_busy.append((time.perf_counter() - t) * 1e3)
            for i in range(per):
                ch = bclient.act(obs, step=i)
                busy.append(ch.rtt_ms - ch.infer_ms)
            for _ in range(max(1, per // 4)):  # a quarter as many: each one sleeps a model time
                t = time.perf_counter()
                for r in gap_q.get(payload=raw_payload):
                    r.ok.payload.to_bytes()
                    waited = float(r.ok.attachment.to_bytes())
                gap_floor.append((time.perf_counter() - t) * 1e3 - waited)
        # Rerun on vs off: alternating phases of 50 requests to the replica that logs every chunk and to
        # the one that does not (same process, same model), each phase after the same pause, so the
        # logger's burst (every 0.1 s) of an "on" phase lands before the next "off" phase starts
        rtt_off = []
        for _ in range(max(1, args.n // 50)):
            time.sleep(0.15)
            rtt_off += [client.act(obs, step=i).rtt_ms for i in range(50)]
            time.sleep(0.15)
            for _ in range(50):
                rtt_rr.append(rclient.act(obs, step=rr_step, recording=RERUN_RECORDING).rtt_ms)
                rr_step += 1
        client.close()
        zclient.close()
        rclient.close()
        bclient.close()
        pclient.close()
        thr_on, b_on = throughput(session, "kf/bench-b16", obs, args.seconds)
        thr_off, b_off = throughput(session, "kf/bench-b1", obs, args.seconds)
        session.close()
    finally:
        rest = stop_server(server)
    spin_res = measure_spin(args, ckpt, tmp)
    rerun_info = next((json.loads(ln[6:]) for ln in (rest or "").splitlines() if ln.startswith("RERUN ")), {})
    for f in tmp.glob("bench*.rrd"):  # the recording only had to be written
        f.unlink()
    codec = measure_codec(obs, md)
    res = {
        "overhead_p50_ms": pct(overhead, 50), "overhead_p90_ms": pct(overhead, 90), "overhead_p99_ms": pct(overhead, 99),
        "raw_zenoh_p50_ms": pct(raw, 50), "raw_zenoh_p90_ms": pct(raw, 90), "raw_zenoh_p99_ms": pct(raw, 99),
        "raw_zenoh_after_gap_p50_ms": pct(gap_floor, 50), "raw_zenoh_after_gap_p99_ms": pct(gap_floor, 99),
        "overhead_zero_model_p50_ms": pct(zero, 50), "overhead_zero_model_p99_ms": pct(zero, 99),
        "overhead_busy_poll_p50_ms": pct(busy, 50), "overhead_busy_poll_p90_ms": pct(busy, 90),
        "overhead_busy_poll_p99_ms": pct(busy, 99), "raw_zenoh_busy_poll_p50_ms": pct(raw_busy, 50),
        "act_rtt_p50_ms": pct(rtt, 50), "act_rtt_p99_ms": pct(rtt, 99), "infer_p50_ms": pct(infer, 50),
        "batching_speedup_16": thr_on / thr_off, "throughput_batching_on_rps": thr_on,
        "throughput_batching_off_rps": thr_off, "mean_batch_on": float(np.mean(b_on)),
        "mean_batch_off": float(np.mean(b_off)), "requests_per_path": len(raw), "codec": codec,
        "rerun_on_rtt_p50_ms": pct(rtt_rr, 50), "rerun_on_rtt_p99_ms": pct(rtt_rr, 99),
        "rerun_off_rtt_p50_ms": pct(rtt_off, 50), "rerun_off_rtt_p99_ms": pct(rtt_off, 99),
        "rerun_overhead_ratio": pct(rtt_rr, 50) / pct(rtt_off, 50),
        "openpi_ws_p50_ms": pct(openpi_rtt, 50), "openpi_ws_p99_ms": pct(openpi_rtt, 99),
        "openpi_ws_overhead_p50_ms": pct(openpi_overhead, 50), "openpi_ws_overhead_p99_ms": pct(openpi_overhead, 99),
        "openpi_ws": {"what": "openpi websocket round trip (msgpack-numpy, server/openpi_ws.py) to the same replica "
                              "as act_rtt_*; overhead = round trip - the server-reported inference time",
                      "requests": len(openpi_rtt)},
        "rerun": {"mode": "save (a file in a temp dir)", "chunks_logged": rerun_info.get("logged"),
                  "dropped": rerun_info.get("dropped"), "errors": rerun_info.get("errors")},
        "setup": {"model_config": args.config, "num_params": num_params, "horizon": horizon, "action_dim": A,
                  "obs": {"agent_pos": [md.n_obs_steps, S], "point_cloud": [md.n_obs_steps, P, 3]},
                  "request_bytes": len(raw_payload), "reply_bytes": reply_bytes, "low_latency": args.low_latency,
                  "transport": "tcp loopback, peer to peer, multicast off", "torch_threads": args.threads,
                  "cpus": os.cpu_count(), "loadavg_1m_before": load_before, "loadavg_1m_after": os.getloadavg()[0], "python": platform.python_version(), "machine": platform.machine(),
                  "batching_threads": 16, "batching_seconds": args.seconds},
    }
    res.update(spin_res)
    res["overhead_p50_over_raw"] = res["overhead_p50_ms"] / res["raw_zenoh_p50_ms"]
    res["overhead_p50_over_raw_after_gap"] = res["overhead_p50_ms"] / res["raw_zenoh_after_gap_p50_ms"]
    res["overhead_zero_model_p50_over_raw"] = res["overhead_zero_model_p50_ms"] / res["raw_zenoh_p50_ms"]
    res["overhead_busy_poll_p50_over_raw_busy_poll"] = res["overhead_busy_poll_p50_ms"] / res["raw_zenoh_busy_poll_p50_ms"]
    res["targets"] = {k: {"target": v, "value": res[k],
                          "met": res[k] >= v if k == "batching_speedup_16" else res[k] <= v}
                      for k, v in TARGETS.items()}
    # the same latency targets for a client that polls for its replies (PolicyClient(busy_poll=True))
    busy_vals = {"overhead_p50_ms": res["overhead_busy_poll_p50_ms"], "overhead_p99_ms": res["overhead_busy_poll_p99_ms"],
                 "overhead_p50_over_raw": res["overhead_busy_poll_p50_ms"] / res["raw_zenoh_p50_ms"]}
    res["targets_busy_poll"] = {k: {"target": TARGETS[k], "value": v, "met": v <= TARGETS[k]} for k, v in busy_vals.items()}
    # and for both sides polling (kf-serve --busy-poll, kf-client --busy-poll), against its own phase's raw floor
    spin_vals = {"overhead_p50_ms": res["overhead_spin_p50_ms"], "overhead_p99_ms": res["overhead_spin_p99_ms"],
                 "overhead_p50_over_raw": res["overhead_spin_p50_ms"] / res["raw_zenoh_spin_phase_p50_ms"]}
    res["targets_spin"] = {k: {"target": TARGETS[k], "value": v, "met": v <= TARGETS[k]} for k, v in spin_vals.items()}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=["client", "server"], default="client")
    ap.add_argument("--n", type=int, default=2000, help="requests per path (raw and act)")
    ap.add_argument("--seconds", type=float, default=4.0, help="duration of each throughput run")
    ap.add_argument("--config", default="small", help="model preset")
    ap.add_argument("--threads", type=int, default=1, help="torch threads in the server (0: torch's default)")
    ap.add_argument("--low-latency", action="store_true")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "bench" / "serving.json"))
    ap.add_argument("--ckpt")
    ap.add_argument("--listen")
    ap.add_argument("--rerun-dir")
    ap.add_argument("--spin-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--openpi-port", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "server":
        run_server(args)
        return 0
    res = run_client(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    for k in ("raw_zenoh_p50_ms", "raw_zenoh_after_gap_p50_ms", "overhead_zero_model_p50_ms", "overhead_p50_ms",
              "overhead_p99_ms", "overhead_p50_over_raw", "overhead_p50_over_raw_after_gap", "raw_zenoh_busy_poll_p50_ms",
              "overhead_busy_poll_p50_ms", "overhead_busy_poll_p99_ms", "raw_zenoh_spin_phase_p50_ms",
              "overhead_spin_p50_ms", "overhead_spin_p99_ms", "infer_p50_ms",
              "batching_speedup_16", "rerun_off_rtt_p50_ms", "rerun_on_rtt_p50_ms", "rerun_overhead_ratio",
              "act_rtt_p50_ms", "act_rtt_p99_ms", "openpi_ws_p50_ms", "openpi_ws_p99_ms", "openpi_ws_overhead_p50_ms"):
        print(f"{k:34s} {res[k]:.3f}")
    print("targets:", {k: v["met"] for k, v in res["targets"].items()})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
