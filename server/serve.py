"""`kf-serve`: load a checkpoint, warm it up and serve it over Zenoh until SIGINT / SIGTERM.

    kf-serve --ckpt checkpoints/dexart-bucket-small [--name NAME] [--listen tcp/0.0.0.0:7447] [--max-batch 16]
             [--rerun MODE] [--admin-token TOKEN] [--openpi-port 8000 [--openpi-host H] [--openpi-api-key KEY]]

Reload without downtime: SIGHUP (or a reload request on ``<prefix>/<policy>/admin/<replica>`` carrying
the admin token, e.g. from kf-reload) loads the checkpoint again (the ``--ckpt`` path, or the one the
request names) while the old one serves, then swaps between two batches; nothing queued is dropped.

With ``--openpi-port`` it also serves openpi's websocket protocol (server/openpi_ws.py) on
``--openpi-host`` (default 127.0.0.1), through the same batching worker as Zenoh.

A thin layer over :func:`serve`, which tests call directly.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass, field

from koopmanflow import KoopmanflowError
from koopmanflow.protocol import TransportSettings
from koopmanflow.protocol.transport import DEFAULT_ENDPOINT, add_transport_args
from koopmanflow.rerun_io import DEFAULT_WEB_PORT

DEFAULT_LISTEN = DEFAULT_ENDPOINT
from .policy_server import DEFAULT_MAX_BATCH  # noqa: E402


@dataclass
class ServeArgs:
    """Everything kf-serve takes (see ``kf-serve --help``)."""

    ckpt: str
    name: str | None = None
    prefix: str = "kf"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    mode: str = "peer"
    device: str = "cpu"
    nfe: int | None = None
    max_batch: int = DEFAULT_MAX_BATCH
    max_queue: int = 256
    zenoh_config: str | None = None
    low_latency: bool = False
    busy_poll: bool = False  # the worker polls its queue (one core kept busy)
    replica: str | None = None
    threads: int | None = None
    rerun: str = "off"  # off | spawn | serve[:PORT] | connect[:URL] | save:PATH.rrd (koopmanflow/rerun_io.py)
    rerun_web_port: int = DEFAULT_WEB_PORT
    max_message_bytes: int | None = None  # None: from the policy's spec (protocol.policy.request_limit)
    max_queue_bytes: int = 64 * 1024 * 1024
    shared_memory: bool = False
    admin_token: str | None = None  # enables reload requests on <prefix>/<policy>/admin/<replica>
    max_obs_age_ms: float | None = None  # refuse (stale_obs) observations older than this (ServerConfig)
    inject_delay_ms: str | None = None  # test aid: 'MEAN[:JITTER]' ms added to every inference (ServerConfig)
    openpi_port: int | None = None  # None: no openpi websocket endpoint (server/openpi_ws.py); 0: a free port
    openpi_host: str = "127.0.0.1"
    openpi_api_key: str | None = None  # required from openpi clients (Authorization: Api-Key <key>) when set

    def transport(self) -> TransportSettings:
        """--listen if given; else, in peer mode, what the --zenoh-config file names, else DEFAULT_LISTEN
        (loopback); in client mode nothing (the router is the only link)."""
        listen = list(self.listen)
        return TransportSettings(mode=self.mode, listen=listen if (listen or self.mode == "client") else None,
                                 connect=list(self.connect), config_file=self.zenoh_config,
                                 low_latency=self.low_latency, shared_memory=self.shared_memory,
                                 fallback_listen=[DEFAULT_LISTEN] if self.mode == "peer" else None)


def serve(args: ServeArgs, stop: threading.Event, on_ready=None, reload: threading.Event | None = None) -> dict:
    """Serve until ``stop`` is set; returns the final stats. ``on_ready(server)`` runs once serving.
    Each time ``reload`` is set (kf-serve: SIGHUP) the ``--ckpt`` checkpoint is loaded again and swapped in."""
    from koopmanflow.protocol.session import listening_on, open_session
    from koopmanflow.rerun_io import parse_rerun_mode
    from koopmanflow.protocol import Limits
    from koopmanflow.protocol.policy import request_limit

    from .local_policy import LocalPolicy
    from .policy_server import PolicyServer, ServerConfig, parse_delay

    settings = args.transport()  # validate flags before the (slow) model load
    rerun = parse_rerun_mode(args.rerun)
    inject = parse_delay(args.inject_delay_ms) if args.inject_delay_ms else None
    policy = LocalPolicy.load(args.ckpt, device=args.device, nfe=args.nfe, name=args.name, threads=args.threads)
    policy.warmup()
    limit = args.max_message_bytes or request_limit(policy.metadata)
    # Zenoh reassembles at most twice the limit: a request a little too large still reaches the decoder
    # and is answered too_large; a far larger one is dropped by Zenoh before it is held in memory
    settings = dataclasses.replace(settings, max_message_bytes=max(2 * limit, 1024))
    telemetry = None
    if rerun.on:
        from .telemetry import ServerTelemetry
        telemetry = ServerTelemetry(rerun, policy.metadata, web_port=args.rerun_web_port)
        print(f"kf-serve: rerun {rerun}: {telemetry.where}", flush=True)
    try:
        session = open_session(settings)
    except BaseException:
        if telemetry is not None:
            telemetry.close()
        raise
    served_name = policy.metadata.name

    def loader(ckpt: str | None):
        new = LocalPolicy.load(ckpt or args.ckpt, device=args.device, nfe=args.nfe, name=served_name,
                               threads=args.threads)
        new.warmup()
        return new

    try:
        server = PolicyServer(policy, session, ServerConfig(prefix=args.prefix, name=args.name,
                                                            replica=args.replica, max_batch=args.max_batch,
                                                            max_queue=args.max_queue, busy_poll=args.busy_poll,
                                                            max_queue_bytes=args.max_queue_bytes,
                                                            limits=Limits(max_message_bytes=limit),
                                                            admin_token=args.admin_token,
                                                            max_obs_age_ms=args.max_obs_age_ms,
                                                            inject_delay_ms=inject),
                              telemetry=telemetry, loader=loader)

        def on_hup() -> None:  # SIGHUP: the --ckpt path again (the file may have been replaced)
            while not stop.is_set():
                if reload.wait(0.2):
                    reload.clear()
                    try:
                        rep = server.reload(None)
                        print(f"kf-serve: reloaded {args.ckpt}: now {rep.checkpoint} (was {rep.previous}, "
                              f"{rep.load_s:.1f} s)", flush=True)
                    except Exception as e:
                        print(f"kf-serve: reload of {args.ckpt} failed, still serving {server.checkpoint}: {e}",
                              flush=True)

        if reload is not None:
            threading.Thread(target=on_hup, name="kf-sighup", daemon=True).start()
        with server:
            openpi = None
            if args.openpi_port is not None:  # after the worker runs; stopped before it (finally below)
                from .openpi_ws import OpenpiEndpoint, describe
                openpi = OpenpiEndpoint(server, host=args.openpi_host, port=args.openpi_port,
                                        api_key=args.openpi_api_key).start()
            md = policy.metadata
            where = listening_on(settings)
            via = f" via {', '.join(settings.connect)}" if settings.connect else ""
            print(f"kf-serve: serving {md.name!r} ({md.num_params / 1e6:.2f}M params, T={md.horizon}, "
                  f"A={md.action_dim}, nfe {md.default_nfe}, {args.device}) on {server.act_key} | "
                  f"{settings.mode} listening on {where}{via} | max-batch {args.max_batch} | requests <= {limit} B | "
                  f"{'shared memory | ' if args.shared_memory else ''}"
                  f"{'busy-poll worker | ' if args.busy_poll else ''}"
                  f"{'admin on ' + server.keys.admin(server.replica) + ' | ' if args.admin_token else ''}"
                  f"checkpoint {server.checkpoint} | replica {server.replica}", flush=True)
            try:
                if openpi is not None:
                    print(describe(openpi), flush=True)
                if on_ready is not None:
                    on_ready(server)
                stop.wait()
            finally:
                if openpi is not None:
                    openpi.stop()
        final = server.stats.snapshot()
    finally:
        session.close()
        if telemetry is not None:
            t = telemetry.close()
            files = f" into {', '.join(t['files'])}" if t["files"] else ""
            print(f"kf-serve: rerun: {t['logged']} chunks in {t['recordings']} recording(s){files}; "
                  f"dropped {t['dropped']}; {t['evicted_recordings']} least recently used recording(s) closed early",
                  flush=True)
    print(f"kf-serve: stopped after {final['received']} requests ({final['ok']} answered, "
          f"{sum(final['errors'].values())} refused)", flush=True)
    return final


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kf-serve", description="Serve a KoopmanFlow checkpoint over Zenoh: "
                                 "action-chunk queries on <prefix>/<name>/act/<replica>.")
    ap.add_argument("--ckpt", required=True, metavar="DIR", help="checkpoint directory (kf-train output)")
    ap.add_argument("--name", default=None, help="policy key chunk (default: the checkpoint's name)")
    ap.add_argument("--prefix", default="kf")
    add_transport_args(ap, listen=True, connect=True, mode=True,
                       connect_help="a router (client mode) or another peer; repeatable")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    ap.add_argument("--nfe", type=int, default=None, help="default function evaluations per chunk")
    ap.add_argument("--max-batch", type=int, default=DEFAULT_MAX_BATCH, help="most queued requests run in one forward pass")
    ap.add_argument("--max-queue", type=int, default=256, help="queued requests beyond which it answers overloaded")
    ap.add_argument("--max-message-bytes", type=int, default=None, metavar="N",
                    help="largest act request taken (default: twice the policy's observation bytes + 64 KiB); "
                         "Zenoh drops anything over twice this before holding it")
    ap.add_argument("--max-queue-bytes", type=int, default=64 * 1024 * 1024, metavar="N",
                    help="queued request bytes beyond which it answers overloaded (default 64 MiB)")
    ap.add_argument("--admin-token", default=os.environ.get("KF_ADMIN_TOKEN"), metavar="TOKEN",
                    help="accept reload requests carrying this token on <prefix>/<policy>/admin/<replica> "
                         "(default: $KF_ADMIN_TOKEN; none: no admin key). SIGHUP reloads --ckpt either way")
    ap.add_argument("--busy-poll", action="store_true",
                    help="the worker polls for requests instead of sleeping on its queue: lower latency, one core "
                         "kept busy even when idle (pair with kf-client --busy-poll; for servers with cores to spare)")
    ap.add_argument("--max-obs-age-ms", type=float, default=None, metavar="MS",
                    help="refuse, with error code stale_obs, a request whose observation would be older than this "
                         "when its chunk goes out (its sent age plus the time here; protocol-1 clients send no age "
                         "and are served as before). Default: no limit")
    ap.add_argument("--inject-delay-ms", default=None, metavar="MEAN[:JITTER]",
                    help="TEST AID, never on a robot: add MEAN +- JITTER ms (uniform) to every inference, to measure "
                         "a client's real-time execution against a slow policy (docs/deploy.md)")
    ap.add_argument("--replica", default=None, help="replica id (default: random)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--rerun", default="off", metavar="MODE",
                    help="log every chunk's v_inv / v_var energies to Rerun, one recording per client: off | spawn | "
                         "serve[:PORT] (gRPC proxy + web viewer on 127.0.0.1) | connect[:URL] | save:PATH.rrd "
                         "(one file per recording: PATH.<recording>.rrd)")
    ap.add_argument("--rerun-web-port", type=int, default=DEFAULT_WEB_PORT, help="web viewer port of --rerun serve")
    ap.add_argument("--openpi-port", type=int, default=None, metavar="PORT",
                    help="also serve openpi's websocket protocol on this port, so an unmodified openpi-client "
                         "WebsocketClientPolicy gets chunks (docs/deploy.md, openpi clients); default: off")
    ap.add_argument("--openpi-host", default="127.0.0.1", metavar="HOST",
                    help="address of the openpi endpoint (default 127.0.0.1; 0.0.0.0 serves other machines)")
    ap.add_argument("--openpi-api-key", default=os.environ.get("KF_OPENPI_API_KEY"), metavar="KEY",
                    help="openpi clients must send this key (WebsocketClientPolicy(api_key=KEY); the header "
                         "'Authorization: Api-Key KEY'); default: $KF_OPENPI_API_KEY; none: no key asked")
    return ap


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    a = build_parser().parse_args(argv)
    args = ServeArgs(ckpt=a.ckpt, name=a.name, prefix=a.prefix, listen=a.listen or [], connect=a.connect or [],
                     mode=a.mode, device=a.device, nfe=a.nfe, max_batch=a.max_batch, max_queue=a.max_queue,
                     zenoh_config=a.zenoh_config, low_latency=a.low_latency, busy_poll=a.busy_poll, replica=a.replica,
                     threads=a.threads, rerun=a.rerun, rerun_web_port=a.rerun_web_port,
                     max_message_bytes=a.max_message_bytes, max_queue_bytes=a.max_queue_bytes,
                     shared_memory=a.shared_memory, admin_token=a.admin_token, openpi_port=a.openpi_port,
                     openpi_host=a.openpi_host, openpi_api_key=a.openpi_api_key,
                     max_obs_age_ms=a.max_obs_age_ms, inject_delay_ms=a.inject_delay_ms)
    stop, hup = threading.Event(), threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, lambda *_: hup.set())
    try:
        serve(args, stop, reload=hup)
    except (KoopmanflowError, ValueError, RuntimeError, OSError) as e:  # a bad checkpoint or flag, a port in use
        print(f"kf-serve: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
