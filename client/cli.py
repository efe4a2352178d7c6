"""`kf-client`: run episodes of an env against a served policy and print a summary.

    kf-client --env dexart-bucket --episodes 10 [--connect tcp/HOST:7447] [--key kf/dexart-bucket] [--json out.json]
              [--rerun off|spawn|serve[:PORT]|connect[:URL]|save:PATH.rrd]

A thin layer over :func:`run_client`, which tests call directly.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass, field

from koopmanflow.protocol import TransportSettings
from koopmanflow.protocol.transport import DEFAULT_ENDPOINT, add_transport_args
from koopmanflow.rerun_io import DEFAULT_WEB_PORT

from .chunk import HandshakeError, PolicyError, PolicyTimeout
from .executor import add_execution_args
from .runner import make_env
from .obs_stack import SpecMismatch

DEFAULT_CONNECT = DEFAULT_ENDPOINT


@dataclass
class ClientArgs:
    """Everything kf-client takes (see ``kf-client --help``)."""

    env: str
    episodes: int = 1
    connect: list[str] = field(default_factory=lambda: [DEFAULT_CONNECT])
    mode: str = "peer"
    key: str | None = None
    prefix: str = "kf"
    seed: int = 0
    nfe: int | None = None
    instances: str | None = None
    json: str | None = None
    video: str | None = None
    timeout: float = 1.0
    retries: int = 1
    prefetch: int = 0
    delay_steps: int = 0  # client/executor.py: the chunk asked at t is usable from t + delay_steps
    blend: str = "replace"  # client/executor.py BLENDS
    max_obs_age_ms: float | None = None  # PolicyClient: never execute a chunk whose observation is older
    realtime: bool = False  # client/runner.py: the env steps on the client's clock
    control_hz: float | None = None  # the rate of --realtime (default: the env's own)
    max_steps: int | None = None
    connect_timeout: float = 10.0
    zenoh_config: str | None = None
    low_latency: bool = False
    shared_memory: bool = False
    busy_poll: bool = False  # poll for replies instead of sleeping (PolicyClient busy_poll): lower latency, one busy core
    stop_on_success: bool = False
    progress: bool = True
    image: bool = False  # ask the env for camera images too (logged to Rerun; a policy may ignore them)
    rerun: str = "off"  # off | spawn | serve[:PORT] | connect[:URL] | save:PATH.rrd (koopmanflow/rerun_io.py)
    rerun_web_port: int = DEFAULT_WEB_PORT

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.instances not in (None, "seen", "unseen"):
            raise ValueError(f"--instances must be 'seen' or 'unseen', got {self.instances!r}")


def _finite(x):
    """NaN / inf -> None, recursively, so the JSON is standard."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def run_client(args: ClientArgs) -> dict:
    """Connect, run the episodes, print and (with --json) write the summary; returns it as a dict."""
    from .policy_client import PolicyClient
    from .runner import run_episodes

    from koopmanflow.rerun_io import parse_rerun_mode

    settings = TransportSettings(mode=args.mode, connect=list(args.connect), listen=[],
                                 config_file=args.zenoh_config, low_latency=args.low_latency,
                                 shared_memory=args.shared_memory)
    rerun = parse_rerun_mode(args.rerun)
    env = make_env(args.env, args.instances, render=bool(args.video), image=args.image)
    telemetry = None
    try:
        with PolicyClient.connect(args.key, settings=settings, prefix=args.prefix, timeout=args.timeout,
                                  retries=args.retries, connect_timeout=args.connect_timeout,
                                  busy_poll=args.busy_poll, max_obs_age_ms=args.max_obs_age_ms) as client:
            md = client.metadata
            print(f"kf-client: {args.env} -> {client.keys.base} ({md.name}, replicas {client.live_replicas()}, "
                  f"T={md.horizon}, n_action_steps={md.n_action_steps}, n_obs_steps={md.n_obs_steps})", flush=True)
            if rerun.on:  # rerun is imported only here
                from .telemetry import ClientTelemetry
                telemetry = ClientTelemetry(rerun, name=f"{args.env} with {md.name}", web_port=args.rerun_web_port)
                print(f"kf-client: rerun {rerun}: recording {telemetry.recording_id}, {telemetry.where}", flush=True)
            summary = run_episodes(env, client, episodes=args.episodes, seed=args.seed, max_steps=args.max_steps,
                                   prefetch=args.prefetch, timeout=args.timeout, nfe=args.nfe,
                                   stop_on_success=args.stop_on_success, video_dir=args.video, env_id=args.env,
                                   progress=args.progress, telemetry=telemetry, delay_steps=args.delay_steps,
                                   blend=args.blend, realtime=args.realtime, control_hz=args.control_hz)
            out = summary.to_dict()
            out["client"] = dict(client.counters)
    finally:
        env.close()
        if telemetry is not None:
            t = telemetry.close()
    if telemetry is not None:
        out["rerun"] = t
        print(f"kf-client: rerun: recording {t['recording']}, {t['logged']} records, dropped {t['dropped']}",
              flush=True)
    out = _finite(out)
    print(summary.to_text(), flush=True)
    if args.json:
        from pathlib import Path
        p = Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(out, indent=2) + "\n")
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kf-client", description="Run episodes of an env against a served KoopmanFlow "
                                 "policy (kf-serve) over Zenoh and print success rate, lengths and latencies.")
    ap.add_argument("--env", required=True, help="env id from koopmanflow.envs, e.g. dexart-bucket, metaworld-reach")
    ap.add_argument("--episodes", type=int, default=1)
    add_transport_args(ap, connect=True, mode=True)
    ap.add_argument("--key", default=None, help="'<prefix>/<policy>' or '<prefix>/<policy>/act/<replica>' "
                                                "(default: the one policy served under --prefix)")
    ap.add_argument("--prefix", default="kf")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode (then seed+1, ...)")
    ap.add_argument("--nfe", type=int, default=None, help="function evaluations per chunk (default: the server's)")
    ap.add_argument("--instances", choices=["seen", "unseen"], default=None, help="DexArt object instances")
    ap.add_argument("--json", default=None, metavar="PATH", help="write the summary as JSON")
    ap.add_argument("--video", default=None, metavar="DIR", help="write one GIF per episode")
    ap.add_argument("--timeout", type=float, default=1.0, help="seconds per request before retry / failover / hold")
    ap.add_argument("--retries", type=int, default=1)
    ap.add_argument("--prefetch", type=int, default=0, help="ask for the next chunk this many steps early")
    add_execution_args(ap)
    ap.add_argument("--max-obs-age-ms", type=float, default=None, metavar="MS",
                    help="never execute a chunk that arrives more than MS after its observation was taken (the "
                         "request counts as failed: the queued actions run on, else the arm holds); default: no limit")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--connect-timeout", type=float, default=10.0)
    ap.add_argument("--busy-poll", action="store_true",
                    help="poll for each reply instead of sleeping until it arrives: lower latency, at the cost of a "
                         "CPU core kept busy while a chunk is in flight")
    ap.add_argument("--stop-on-success", action="store_true",
                    help="end an episode at the first step reporting success (default: run it out; success is judged at its last step)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--rerun", default="off", metavar="MODE",
                    help="log camera, point cloud, state, actions, events to Rerun, in the recording the server "
                         "logs this session's chunks into: off | spawn | serve[:PORT] | connect[:URL] | save:PATH.rrd")
    ap.add_argument("--rerun-web-port", type=int, default=DEFAULT_WEB_PORT, help="web viewer port of --rerun serve")
    ap.add_argument("--image", action="store_true", help="ask the env for 84x84 camera images as well (for "
                    "policies that take them, and for the Rerun camera view)")
    return ap


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    a = build_parser().parse_args(argv)
    try:
        args = ClientArgs(env=a.env, episodes=a.episodes, connect=a.connect or [DEFAULT_CONNECT], mode=a.mode,
                          key=a.key, prefix=a.prefix, seed=a.seed, nfe=a.nfe, instances=a.instances, json=a.json,
                          video=a.video, timeout=a.timeout, retries=a.retries, prefetch=a.prefetch,
                          delay_steps=a.delay_steps, blend=a.blend, max_obs_age_ms=a.max_obs_age_ms,
                          realtime=a.realtime, control_hz=a.control_hz,
                          max_steps=a.max_steps, connect_timeout=a.connect_timeout, zenoh_config=a.zenoh_config,
                          low_latency=a.low_latency, shared_memory=a.shared_memory, busy_poll=a.busy_poll, stop_on_success=a.stop_on_success, progress=not a.no_progress,
                          rerun=a.rerun, rerun_web_port=a.rerun_web_port, image=a.image)
        run_client(args)
    except (ValueError, HandshakeError, SpecMismatch, PolicyError, PolicyTimeout, RuntimeError) as e:
        print(f"kf-client: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
