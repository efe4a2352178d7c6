"""koopmanflow.client: talk to a served policy over Zenoh and execute its chunks safely.

Base install only (protocol + zenoh): importing this package imports no torch, no MuJoCo and no
gymnasium. `PolicyEnv` (the Gymnasium wrapper) and `run_episodes` are loaded on first use.
"""

from .chunk import Chunk, ChunkSource, HandshakeError, PolicyError, PolicyTimeout
from .executor import ChunkExecutor, ExecutorStats
from .inprocess import InProcessSource
from .obs_stack import ObsStack, SpecMismatch, check_env_spec
from .policy_client import PolicyClient, discover_policies

_LAZY = {"PolicyEnv": ".gym_wrapper", "run_episodes": ".runner", "RunSummary": ".runner", "RobotEnv": ".robot"}

__all__ = ["Chunk", "ChunkSource", "HandshakeError", "PolicyError", "PolicyTimeout", "ChunkExecutor",
           "ExecutorStats", "InProcessSource", "ObsStack", "SpecMismatch", "check_env_spec", "PolicyClient",
           "discover_policies", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
