"""`kf-client`: run episodes of an env against a served policy and print a summary.

    kf-client --env dexart-bucket --episodes 10 [--connect tcp/HOST:7447] [--key kf/dexart-bucket] [--json out.json]
              [--rerun off|spawn|serve[:PORT]|connect[:URL]|save:PATH.rrd]

A thin layer over :func:`run_client`, which tests call directly.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
from dataclasses import dataclass, field

from koopmanflow.cliargs import add_arguments, arg, build
from koopmanflow.protocol import TransportSettings
from koopmanflow.protocol.transport import DEFAULT_ENDPOINT, add_transport_args
from koopmanflow.telemetry.rerun_io import DEFAULT_WEB_PORT

from .chunk import HandshakeError, PolicyError, PolicyTimeout
from .executor import ExecutionArgs
from .runner import make_env
from .obs_stack import SpecMismatch

DEFAULT_CONNECT = DEFAULT_ENDPOINT


@dataclass
class ClientArgs:
    """Everything kf-client takes (see ``kf-client --help``): each ``arg`` field is a flag, declared here
    once (koopmanflow/cliargs.py); the execution options are the ExecutionArgs section (shared with
    kf-eval); the Zenoh flags are the shared ones of ``add_transport_args``."""

    env: str = arg(help="env id from koopmanflow.envs, e.g. dexart-bucket, metaworld-reach")
    episodes: int = arg(1, help="episodes to run")
    connect: list[str] | None = None
    mode: str = "peer"
    zenoh_config: str | None = None
    low_latency: bool = False
    shared_memory: bool = False
    key: str | None = arg(None, help="'<prefix>/<policy>' or '<prefix>/<policy>/act/<replica>' (default: the one "
                                     "policy served under --prefix)")
    prefix: str = arg("kf", help="key prefix of the policies")
    seed: int = arg(0, help="seed of the first episode (then seed+1, ...)")
    nfe: int | None = arg(None, help="function evaluations per chunk (default: the server's)")
    instances: str | None = arg(None, choices=("seen", "unseen"), help="DexArt object instances")
    json: str | None = arg(None, metavar="PATH", help="write the summary as JSON")
    video: str | None = arg(None, metavar="DIR", help="write one GIF per episode")
    timeout: float = arg(1.0, help="seconds per request before retry / failover / hold")
    retries: int = arg(1, help="retries of a request (on another replica where there is one)")
    prefetch: int = arg(0, help="ask for the next chunk this many steps early")
    execution: ExecutionArgs = field(default_factory=ExecutionArgs)
    max_obs_age_ms: float | None = arg(None, metavar="MS",
                                       help="never execute a chunk that arrives more than MS after its observation was "
                                            "taken (the request counts as failed: the queued actions run on, else the "
                                            "arm holds); default: no limit")
    max_steps: int | None = arg(None, help="cut every episode after this many steps")
    connect_timeout: float = arg(10.0, help="seconds to wait for a server at start")
    busy_poll: bool = arg(False, help="poll for each reply instead of sleeping until it arrives: lower latency, at the "
                                      "cost of a CPU core kept busy while a chunk is in flight")
    stop_on_success: bool = arg(False, help="end an episode at the first step reporting success (default: run it out; "
                                            "success is judged at its last step)")
    no_progress: bool = arg(False, help="no progress bar")
    rerun: str = arg("off", metavar="MODE",
                     help="log camera, point cloud, state, actions, events to Rerun, in the recording the server logs "
                          "this session's chunks into: off | spawn | serve[:PORT] | connect[:URL] | save:PATH.rrd")
    rerun_web_port: int = arg(DEFAULT_WEB_PORT, help="web viewer port of --rerun serve")
    image: bool = arg(False, help="ask the env for 84x84 camera images as well (for policies that take them, and for "
                                  "the Rerun camera view)")

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.instances not in (None, "seen", "unseen"):
            raise ValueError(f"--instances must be 'seen' or 'unseen', got {self.instances!r}")
        self.connect = list(self.connect or [DEFAULT_CONNECT])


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

    from koopmanflow.telemetry.rerun_io import parse_rerun_mode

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
                from koopmanflow.telemetry.client import ClientTelemetry
                telemetry = ClientTelemetry(rerun, name=f"{args.env} with {md.name}", web_port=args.rerun_web_port)
                print(f"kf-client: rerun {rerun}: recording {telemetry.recording_id}, {telemetry.where}", flush=True)
            summary = run_episodes(env, client, episodes=args.episodes, seed=args.seed, max_steps=args.max_steps,
                                   prefetch=args.prefetch, timeout=args.timeout, nfe=args.nfe,
                                   stop_on_success=args.stop_on_success, video_dir=args.video, env_id=args.env,
                                   progress=not args.no_progress, telemetry=telemetry,
                                   **dataclasses.asdict(args.execution))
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


def build_parser(cls=None) -> argparse.ArgumentParser:
    """kf-client's flags: the ``arg`` fields of ``cls`` (ClientArgs) and its sections, and the Zenoh flags."""
    ap = argparse.ArgumentParser(prog="kf-client", description="Run episodes of an env against a served KoopmanFlow "
                                 "policy (kf-serve) over Zenoh and print success rate, lengths and latencies.")
    add_transport_args(ap, connect=True, mode=True)
    add_arguments(ap, cls or ClientArgs)
    return ap


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    a = build_parser().parse_args(argv)
    try:
        args = build(ClientArgs, a)
        run_client(args)
    except (ValueError, HandshakeError, SpecMismatch, PolicyError, PolicyTimeout, RuntimeError) as e:
        print(f"kf-client: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
