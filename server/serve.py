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
from koopmanflow.cliargs import add_arguments, arg, build
from koopmanflow.protocol import TransportSettings
from koopmanflow.protocol.transport import DEFAULT_ENDPOINT, add_transport_args
from koopmanflow.telemetry.rerun_io import DEFAULT_WEB_PORT

DEFAULT_LISTEN = DEFAULT_ENDPOINT
from .policy_server import ServerConfig  # noqa: E402


@dataclass
class ServeArgs:
    """Everything kf-serve takes (see ``kf-serve --help``): each ``arg`` field is a flag, declared here
    once (koopmanflow/cliargs.py); the replica's own options are the ServerConfig section; the Zenoh
    flags are the shared ones of ``add_transport_args``."""

    ckpt: str = arg(help="checkpoint directory (kf-train output)", metavar="DIR")
    server: ServerConfig = field(default_factory=ServerConfig)
    listen: list[str] | None = None
    connect: list[str] | None = None
    mode: str = "peer"
    zenoh_config: str | None = None
    low_latency: bool = False
    shared_memory: bool = False
    device: str = arg("cpu", help="cpu or cuda[:N]")
    nfe: int | None = arg(None, help="default function evaluations per chunk")
    threads: int | None = arg(None, help="torch CPU threads (default: torch's choice)")
    max_message_bytes: int | None = arg(None, metavar="N",
                                        help="largest act request taken (default: twice the policy's observation bytes "
                                             "+ 64 KiB); Zenoh drops anything over twice this before holding it")
    rerun: str = arg("off", metavar="MODE",
                     help="log every chunk's v_inv / v_var energies to Rerun, one recording per client: off | spawn | "
                          "serve[:PORT] (gRPC proxy + web viewer on 127.0.0.1) | connect[:URL] | save:PATH.rrd "
                          "(one file per recording: PATH.<recording>.rrd)")
    rerun_web_port: int = arg(DEFAULT_WEB_PORT, help="web viewer port of --rerun serve")
    openpi_port: int | None = arg(None, metavar="PORT",
                                  help="also serve openpi's websocket protocol on this port, so an unmodified "
                                       "openpi-client WebsocketClientPolicy gets chunks (docs/deploy.md, openpi "
                                       "clients); default: off")
    openpi_host: str = arg("127.0.0.1", metavar="HOST",
                           help="address of the openpi endpoint (default 127.0.0.1; 0.0.0.0 serves other machines)")
    openpi_api_key: str | None = arg(None, env="KF_OPENPI_API_KEY", metavar="KEY",
                                     help="openpi clients must send this key (WebsocketClientPolicy(api_key=KEY); the "
                                          "header 'Authorization: Api-Key KEY'); default: $KF_OPENPI_API_KEY; none: "
                                          "no key asked")

    def transport(self) -> TransportSettings:
        """--listen if given; else, in peer mode, what the --zenoh-config file names, else DEFAULT_LISTEN
        (loopback); in client mode nothing (the router is the only link)."""
        listen = list(self.listen or [])
        return TransportSettings(mode=self.mode, listen=listen if (listen or self.mode == "client") else None,
                                 connect=list(self.connect or []), config_file=self.zenoh_config,
                                 low_latency=self.low_latency, shared_memory=self.shared_memory,
                                 fallback_listen=[DEFAULT_LISTEN] if self.mode == "peer" else None)


def serve(args: ServeArgs, stop: threading.Event, on_ready=None, reload: threading.Event | None = None) -> dict:
    """Serve until ``stop`` is set; returns the final stats. ``on_ready(server)`` runs once serving.
    Each time ``reload`` is set (kf-serve: SIGHUP) the ``--ckpt`` checkpoint is loaded again and swapped in."""
    from koopmanflow.protocol.session import listening_on, open_session
    from koopmanflow.telemetry.rerun_io import parse_rerun_mode
    from koopmanflow.protocol import Limits
    from koopmanflow.protocol.policy import request_limit

    from .local_policy import LocalPolicy
    from .policy_server import PolicyServer

    settings = args.transport()  # validate flags before the (slow) model load
    rerun = parse_rerun_mode(args.rerun)
    policy = LocalPolicy.load(args.ckpt, device=args.device, nfe=args.nfe, name=args.server.name, threads=args.threads)
    policy.warmup()
    limit = args.max_message_bytes or request_limit(policy.metadata)
    # Zenoh reassembles at most twice the limit: a request a little too large still reaches the decoder
    # and is answered too_large; a far larger one is dropped by Zenoh before it is held in memory
    settings = dataclasses.replace(settings, max_message_bytes=max(2 * limit, 1024))
    telemetry = None
    if rerun.on:
        from koopmanflow.telemetry.server import ServerTelemetry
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
        server = PolicyServer(policy, session, dataclasses.replace(args.server, limits=Limits(max_message_bytes=limit)),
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
                  f"{settings.mode} listening on {where}{via} | max-batch {args.server.max_batch} | requests <= {limit} B | "
                  f"{'shared memory | ' if args.shared_memory else ''}"
                  f"{'busy-poll worker | ' if args.server.busy_poll else ''}"
                  f"{'admin on ' + server.keys.admin(server.replica) + ' | ' if args.server.admin_token else ''}"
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


def build_parser(cls=None) -> argparse.ArgumentParser:
    """kf-serve's flags: the ``arg`` fields of ``cls`` (ServeArgs) and its sections, and the Zenoh flags."""
    ap = argparse.ArgumentParser(prog="kf-serve", description="Serve a KoopmanFlow checkpoint over Zenoh: "
                                 "action-chunk queries on <prefix>/<name>/act/<replica>.")
    add_transport_args(ap, listen=True, connect=True, mode=True,
                       connect_help="a router (client mode) or another peer; repeatable")
    add_arguments(ap, cls or ServeArgs)
    return ap


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        args = build(ServeArgs, build_parser().parse_args(argv))
    except ValueError as e:  # a flag's value the config refuses (e.g. --inject-delay-ms 10:20)
        print(f"kf-serve: error: {e}", file=sys.stderr)
        return 2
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
