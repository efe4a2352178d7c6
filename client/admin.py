"""`kf-reload`: swap served replicas to another checkpoint without stopping them.

    kf-reload --connect tcp/127.0.0.1:7447 --key kf/dexart-bucket --token "$KF_ADMIN_TOKEN" [--ckpt DIR] [--replica R]

Sends a reload request (docs/protocol.md, "Admin") to each live replica of the policy in turn (or to
the one named), so a fleet is swapped one replica at a time while the others serve. ``--ckpt`` is a
path on the server's machine; without it each replica reads its own ``--ckpt`` again. A replica that
cannot load the checkpoint, or finds another observation or action spec in it, answers
``reload_failed`` and serves on with the old one.
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from koopmanflow.protocol import (ErrorReply, ProtocolError, ReloadReply, ReloadRequest, TransportSettings, encode,
                                  parse_policy_key, unpackb)
from koopmanflow.protocol.transport import DEFAULT_ENDPOINT, add_transport_args

from .chunk import PolicyError
from koopmanflow.protocol.session import open_session


def live_replicas(session: zenoh.Session, keys, timeout: float = 2.0) -> list[str]:
    out = []
    for r in session.liveliness().get(keys.alive_any, timeout=timeout):
        if r.ok is not None:
            replica = keys.replica_of(str(r.ok.key_expr))
            if replica:
                out.append(replica)
    return sorted(set(out))


def reload_replica(session: zenoh.Session, keys, replica: str, token: str, ckpt: str | None = None,
                   timeout: float = 120.0) -> ReloadReply:
    """One reload request; returns the reply or raises PolicyError (unauthorized, reload_failed, ...)."""
    payload = encode(ReloadRequest(token=token, ckpt=ckpt))
    for r in session.get(keys.admin(replica), payload=payload, timeout=timeout):
        sample = r.ok if r.ok is not None else r.err
        raw = sample.payload.to_bytes()
        try:
            msg = unpackb(raw)
        except ProtocolError:
            raise PolicyError("internal", f"replica {replica}: {raw.decode('utf-8', 'replace')}", replica) from None
        if r.ok is not None:
            return ReloadReply.from_wire(msg)
        err = ErrorReply.from_wire(msg)
        raise PolicyError(err.code, err.message, replica)
    raise PolicyError("internal", f"replica {replica} has no admin key: was it started with --admin-token?", replica)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="kf-reload", description=__doc__.split("\n")[0])
    add_transport_args(ap, connect=True, mode=True)
    ap.add_argument("--key", required=True, help="<prefix>/<policy>, e.g. kf/dexart-bucket")
    ap.add_argument("--replica", default=None, help="only this replica (default: every live one, in turn)")
    ap.add_argument("--token", required=True, help="the servers' --admin-token")
    ap.add_argument("--ckpt", default=None, help="checkpoint directory on the server (default: its own --ckpt again)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for each replica's load")
    a = ap.parse_args(argv)
    keys, pinned = parse_policy_key(a.key)
    settings = TransportSettings(mode=a.mode, connect=a.connect or [DEFAULT_ENDPOINT], listen=[],
                                 config_file=a.zenoh_config, low_latency=a.low_latency,
                                 shared_memory=a.shared_memory)
    try:
        session = open_session(settings)
    except RuntimeError as e:
        print(f"kf-reload: error: {e}", file=sys.stderr)
        return 2
    failed = 0
    try:
        replicas = [a.replica or pinned] if (a.replica or pinned) else live_replicas(session, keys)
        if not replicas:
            print(f"kf-reload: no live replica of {keys.base}", file=sys.stderr)
            return 2
        for replica in replicas:
            try:
                rep = reload_replica(session, keys, replica, a.token, a.ckpt, a.timeout)
                print(f"kf-reload: {keys.base} replica {replica}: {rep.previous} -> {rep.checkpoint} ({rep.load_s:.1f} s)")
            except PolicyError as e:
                failed += 1
                print(f"kf-reload: {keys.base} replica {replica}: {e}", file=sys.stderr)
    finally:
        session.close()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
