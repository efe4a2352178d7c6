"""Zenoh key expressions of one served policy.

    <prefix>/<policy>/meta               queryable, every replica answers with its Meta
    <prefix>/<policy>/act/<replica>      queryable, act requests
    <prefix>/<policy>/stats/<replica>    queryable, counters and latency percentiles
    <prefix>/<policy>/alive/<replica>    liveliness token, present while the replica serves

A client learns the live replicas from the liveliness tokens and sends each request to one of
them, so a request runs exactly once; on a timeout it goes to another live replica.
"""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(value: str, what: str) -> str:
    """A single key chunk: letters, digits, '_', '-', '.'; no '/', wildcards or '$'."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(
            f"{what} {value!r} is not a valid key chunk; use letters, digits, '_', '-' or '.' (no '/', '*', '$', spaces)"
        )
    return value


def new_replica_id() -> str:
    """A random replica id (8 hex chars)."""
    return secrets.token_hex(4)


@dataclass(frozen=True)
class PolicyKeys:
    """The keys of policy ``policy`` under ``prefix`` (prefix may contain '/', e.g. 'lab/kf')."""

    policy: str
    prefix: str = "kf"

    def __post_init__(self):
        check_chunk(self.policy, "policy name")
        for part in self.prefix.split("/"):
            check_chunk(part, "prefix part")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.policy}"

    @property
    def meta(self) -> str:
        return f"{self.base}/meta"

    def act(self, replica: str) -> str:
        return f"{self.base}/act/{check_chunk(replica, 'replica id')}"

    def stats(self, replica: str) -> str:
        return f"{self.base}/stats/{check_chunk(replica, 'replica id')}"

    def admin(self, replica: str) -> str:
        return f"{self.base}/admin/{check_chunk(replica, 'replica id')}"

    def alive(self, replica: str) -> str:
        return f"{self.base}/alive/{check_chunk(replica, 'replica id')}"

    @property
    def alive_any(self) -> str:
        return f"{self.base}/alive/*"

    def replica_of(self, key: str) -> str | None:
        """The replica id in an ``.../alive/<replica>`` (or act / stats) key of this policy, else None."""
        head = self.base + "/"
        if not key.startswith(head):
            return None
        rest = key[len(head):].split("/")
        if len(rest) == 2 and rest[0] in ("alive", "act", "stats"):
            return rest[1]
        return None


def parse_policy_key(key: str) -> tuple[PolicyKeys, str | None]:
    """Parse a user's ``--key``: ``<prefix>/<policy>`` or ``<prefix>/<policy>/act/<replica>`` (pins a replica)."""
    parts = [p for p in key.strip("/").split("/") if p]
    replica = None
    if len(parts) >= 4 and parts[-2] == "act":
        replica = check_chunk(parts[-1], "replica id")
        parts = parts[:-2]
    if len(parts) < 2:
        raise ValueError(
            f"key {key!r} must be '<prefix>/<policy>' (e.g. 'kf/dexart-bucket') or '<prefix>/<policy>/act/<replica>'"
        )
    return PolicyKeys(policy=parts[-1], prefix="/".join(parts[:-1])), replica
