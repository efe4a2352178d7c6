"""koopmanflow.server: serve a `Policy` over Zenoh (PolicyServer, LocalPolicy, kf-serve, kf-router)."""

from .policy_server import PolicyServer, ServerConfig
from .stats import ServerStats

__all__ = ["PolicyServer", "ServerConfig", "ServerStats", "LocalPolicy"]


def __getattr__(name: str):
    if name == "LocalPolicy":  # imports torch (through koopmanflow.policy) only when asked for
        from .local_policy import LocalPolicy
        return LocalPolicy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
