"""Open a Zenoh session from :class:`TransportSettings` (shared by client, server and router)."""

from __future__ import annotations

import json

import zenoh

from koopmanflow.protocol.transport import TransportSettings



def zenoh_config(settings: TransportSettings) -> zenoh.Config:
    """A zenoh.Config: the settings' config file (if any), then the settings on top."""
    cfg = zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    for path, value in settings.json5_items():
        cfg.insert_json5(path, value)
    if settings.listen is None and settings.fallback_listen is not None:
        # the file left Zenoh's default (every interface, random port): listen where asked instead
        if cfg.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints"):
            cfg.insert_json5("listen/endpoints", json.dumps(settings.fallback_listen))
    return cfg


def listening_on(settings: TransportSettings) -> str:
    """The listen endpoints a session opened with ``settings`` uses (flags, else the config file, else
    the fallback), for start-up lines."""
    eps = json.loads(zenoh_config(settings).get_json("listen/endpoints"))
    if isinstance(eps, dict):  # Zenoh's per-mode form
        eps = eps.get(settings.mode, [])
    return ", ".join(eps) or "nowhere"


def open_session(settings: TransportSettings) -> zenoh.Session:
    """Open a session; raises RuntimeError saying which endpoint / mode failed and what to check."""
    try:
        return zenoh.open(zenoh_config(settings))
    except Exception as e:  # zenoh.ZError: bad config, port in use, no router in client mode
        raise RuntimeError(
            f"could not open a Zenoh session (mode={settings.mode}, listen={settings.listen}, "
            f"connect={settings.connect}): {e}. Check that the port is free, that a router runs at the "
            "connect endpoint in 'client' mode, and the --zenoh-config file if one is given"
        ) from e
