"""`kf-router`: a Zenoh router run from Python, for clients in 'client' mode and single-host setups.

    kf-router --listen tcp/0.0.0.0:7447

(no zenohd binary can be had here; production fleets may use the eclipse/zenoh image instead).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from koopmanflow.protocol import TransportSettings
from koopmanflow.protocol.transport import DEFAULT_ENDPOINT, add_transport_args

DEFAULT_LISTEN = DEFAULT_ENDPOINT
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # the most a router reassembles of one message (Zenoh's own: 1 GiB)


def run_router(listen: list[str] | None, stop: threading.Event, config_file: str | None = None,
               low_latency: bool = False, on_ready=None, shared_memory: bool = False,
               max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> None:
    """Run a router until ``stop`` is set. No ``listen``: the config file's endpoints, else DEFAULT_LISTEN."""
    from koopmanflow.protocol.session import listening_on, open_session

    settings = TransportSettings(mode="router", listen=list(listen) if listen else None, config_file=config_file,
                                 low_latency=low_latency, fallback_listen=[DEFAULT_LISTEN], shared_memory=shared_memory,
                                 max_message_bytes=max_message_bytes)
    session = open_session(settings)
    try:
        print(f"kf-router: routing on {listening_on(settings)} (zid {session.zid()})", flush=True)
        if on_ready is not None:
            on_ready(session)
        stop.wait()
    finally:
        session.close()
    print("kf-router: stopped", flush=True)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kf-router", description="A Zenoh router for kf-serve / kf-client in "
                                 "client mode.")
    add_transport_args(ap, listen=True)
    ap.add_argument("--max-message-bytes", type=int, default=DEFAULT_MAX_MESSAGE_BYTES, metavar="N",
                    help="largest message routed (default 64 MiB); larger ones are dropped")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        run_router(a.listen or [], stop, a.zenoh_config, a.low_latency, shared_memory=a.shared_memory,
                   max_message_bytes=a.max_message_bytes)
    except (RuntimeError, ValueError) as e:
        print(f"kf-router: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
