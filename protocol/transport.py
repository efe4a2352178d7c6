"""Zenoh session settings both sides share, as plain data (this package never imports zenoh).

``json5_items()`` gives the (path, JSON5 value) pairs for ``zenoh.Config.insert_json5``; the server
and the client apply them on top of an optional Zenoh config file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

MODES = ("peer", "client", "router")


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
    """

    mode: str = "peer"
    listen: list[str] | None = None
    connect: list[str] = field(default_factory=list)
    multicast: bool = False
    low_latency: bool = False
    config_file: str | None = None
    reconnect_ms: int = 500
    fallback_listen: list[str] | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} must be one of {MODES}")
        for ep in [*(self.listen or []), *self.connect]:
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r} must look like 'tcp/HOST:PORT'")
        if self.mode == "client" and not self.connect and not self.config_file:
            raise ValueError("mode 'client' needs --connect ENDPOINT (a Zenoh router), e.g. tcp/127.0.0.1:7447")

    def json5_items(self) -> list[tuple[str, str]]:
        items = [("mode", json.dumps(self.mode)), ("scouting/multicast/enabled", json.dumps(self.multicast))]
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
