"""Zenoh session settings both sides share, as plain data (this package never imports zenoh).

``json5_items()`` gives the (path, JSON5 value) pairs for ``zenoh.Config.insert_json5``; the server
and the client apply them on top of an optional Zenoh config file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

MODES = ("peer", "client", "router")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""where kf-serve and kf-router listen and kf-client, kf-reload connect unless told otherwise."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (tests, benches and kf-eval --serve bind loopback servers on one)."""
    import socket

    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def add_transport_args(ap, *, listen: bool = False, connect: bool = False, mode: bool = False,
                       connect_help: str | None = None) -> None:
    """The Zenoh flags of the commands, declared once: --listen / --connect / --mode where the command
    has them, --zenoh-config, --low-latency and --shared-memory everywhere."""
    if listen:
        ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help=f"repeatable; default {DEFAULT_ENDPOINT} (tcp/0.0.0.0:7447 serves other machines)")
    if connect:
        ap.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help=connect_help or f"the server's or router's endpoint, repeatable; default {DEFAULT_ENDPOINT}")
    if mode:
        ap.add_argument("--mode", choices=["peer", "client"], default="peer",
                        help="peer: direct to the --connect endpoint; client: through a Zenoh router there")
    ap.add_argument("--zenoh-config", default=None, metavar="FILE",
                    help="Zenoh JSON5 config, loaded first (TLS, user/password: docs/deploy.md)")
    ap.add_argument("--low-latency", action="store_true", help="Zenoh LowLatency transport (set it on both sides)")
    ap.add_argument("--shared-memory", action="store_true",
                    help="Zenoh shared memory with same-host peers (off by default: each such session maps 16 MiB)")


@dataclass
class TransportSettings:
    """How to join the Zenoh network.

    mode: 'peer' (direct, no router needed), 'client' (through a router), 'router'.
    listen / connect: endpoints like 'tcp/127.0.0.1:7447'; listen None keeps Zenoh's default
        (a random port on every interface), [] listens nowhere (enough for a client).
    multicast: multicast scouting (off by default: explicit endpoints, predictable in tests and fleets).
    low_latency: Zenoh's LowLatency unicast transport (QoS off); both sides should set it alike.
    config_file: a Zenoh JSON5 config loaded first; the fields above override it only where set.
    fallback_listen: where to listen when neither ``listen`` nor the config file names any endpoint
        (kf-serve and kf-router: loopback, so nothing listens beyond this machine unless asked).
    shared_memory: Zenoh's shared-memory transport between processes of one host. Off unless asked
        (this flag decides it, over the config file): with it on, every same-host session maps a 16 MiB
        segment in its peers for as long as they run, and a session killed with -9 leaves its segment in
        /dev/shm; a 13 kB dexart request gains nothing measurable from it (docs/protocol.md).
    max_message_bytes: the largest message Zenoh reassembles on this session's links
        (``transport/link/rx/max_message_size``; None: Zenoh's default, 1 GiB). A larger one is dropped by
        Zenoh before it is held in memory, and its sender sees a timeout.
    """

    mode: str = "peer"
    listen: list[str] | None = None
    connect: list[str] = field(default_factory=list)
    multicast: bool = False
    low_latency: bool = False
    config_file: str | None = None
    reconnect_ms: int = 500
    fallback_listen: list[str] | None = None
    shared_memory: bool = False
    max_message_bytes: int | None = None

    def __post_init__(self):
        if self.max_message_bytes is not None and self.max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes must be >= 1024, got {self.max_message_bytes}")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} must be one of {MODES}")
        for ep in [*(self.listen or []), *self.connect]:
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r} must look like 'tcp/HOST:PORT'")
        if self.mode == "client" and not self.connect and not self.config_file:
            raise ValueError("mode 'client' needs --connect ENDPOINT (a Zenoh router), e.g. tcp/127.0.0.1:7447")

    def json5_items(self) -> list[tuple[str, str]]:
        items = [("mode", json.dumps(self.mode)), ("scouting/multicast/enabled", json.dumps(self.multicast)),
                 ("transport/shared_memory/enabled", json.dumps(self.shared_memory))]
        if self.max_message_bytes is not None:
            items.append(("transport/link/rx/max_message_size", json.dumps(int(self.max_message_bytes))))
        if self.listen is not None:
            items.append(("listen/endpoints", json.dumps(self.listen)))
        if self.connect:
            items.append(("connect/endpoints", json.dumps(self.connect)))
            # retry a lost or not-yet-started peer quickly, so a restarted server is found within a second
            retry = {"period_init_ms": self.reconnect_ms, "period_max_ms": max(self.reconnect_ms, 1000),
                     "period_increase_factor": 2}
            items.append(("connect/retry", json.dumps(retry)))
        if self.low_latency:
            items.append(("transport/unicast/lowlatency", "true"))
            items.append(("transport/unicast/qos/enabled", "false"))
        return items
