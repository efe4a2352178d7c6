"""Gymnasium ids of the project's simulated envs, and ``make_env``.

Why: clients, collectors and benches name an env by a short id (``dexart-bucket``,
``metaworld-assembly``, ``adroit-door``) and get the contract's dict observation. Registration
uses string entry points only, so ``import koopmanflow.envs`` stays cheap: MuJoCo, MetaWorld and
gymnasium-robotics are imported when an env is built, not before.

Every env truncates itself at its own horizon, so no ``max_episode_steps`` is registered (which
would add a second TimeLimit); the horizon is ``env.unwrapped.max_episode_steps``.
"""
from __future__ import annotations

import difflib
from typing import Any

import gymnasium


DEXART_TASKS: tuple[str, ...] = ("bucket", "laptop", "faucet", "toilet")

# The 50 MetaWorld v3 tasks (metaworld.env_dict.ALL_V3_ENVIRONMENTS without the "-v3"), written
# out so registering them does not import metaworld. tests/envs/test_registry.py checks the list.
METAWORLD_TASKS: tuple[str, ...] = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
    "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button",
    "coffee-pull", "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock",
    "door-open", "door-unlock", "hand-insert", "drawer-close", "drawer-open", "faucet-open",
    "faucet-close", "hammer", "handle-press-side", "handle-press", "handle-pull-side",
    "handle-pull", "lever-pull", "pick-place-wall", "pick-out-of-hole", "pick-place",
    "plate-slide", "plate-slide-side", "plate-slide-back", "plate-slide-back-side",
    "peg-insert-side", "peg-unplug-side", "soccer", "stick-push", "stick-pull", "push",
    "push-wall", "push-back", "reach", "reach-wall", "shelf-place", "sweep-into", "sweep",
    "window-open", "window-close",
)

ADROIT_TASKS: tuple[str, ...] = ("hammer", "door", "pen")

_DEXART_ENTRY = "koopmanflow.envs.dexart_env:DexArtEnv"
_METAWORLD_ENTRY = "koopmanflow.envs.metaworld_env:MetaWorldEnv"
_ADROIT_ENTRY = "koopmanflow.envs.adroit_env:AdroitEnv"


def _entries() -> dict[str, tuple[str, dict[str, Any]]]:
    """env id -> (entry point, constructor kwargs)."""
    out: dict[str, tuple[str, dict[str, Any]]] = {}
    for t in DEXART_TASKS:
        out[f"dexart-{t}"] = (_DEXART_ENTRY, {"task": t})
    for t in METAWORLD_TASKS:
        out[f"metaworld-{t}"] = (_METAWORLD_ENTRY, {"task": t})
    for t in ADROIT_TASKS:
        out[f"adroit-{t}"] = (_ADROIT_ENTRY, {"task": t})
    return out


_ENTRIES = _entries()
ENV_IDS: tuple[str, ...] = tuple(_ENTRIES)


def family(env_id: str) -> str:
    """``"dexart"``, ``"metaworld"`` or ``"adroit"`` for a registered id (raises on unknown ids)."""
    check_env_id(env_id)
    return env_id.split("-", 1)[0]


def task_of(env_id: str) -> str:
    """The task part of an id: ``metaworld-pick-place`` -> ``pick-place``."""
    check_env_id(env_id)
    return env_id.split("-", 1)[1]


def check_env_id(env_id: str) -> None:
    """Raise a ValueError naming close matches when ``env_id`` is not one of ours."""
    if env_id in _ENTRIES:
        return
    close = difflib.get_close_matches(str(env_id), ENV_IDS, n=5, cutoff=0.5)
    hint = f"did you mean {', '.join(close)}?" if close else (
        "ids look like dexart-bucket, metaworld-<task> (e.g. metaworld-assembly), adroit-door"
    )
    raise ValueError(
        f"unknown env id {env_id!r}: {hint} "
        f"(koopmanflow.envs.ENV_IDS lists all {len(ENV_IDS)} registered ids)"
    )


def register_all() -> None:
    """Register every id with Gymnasium; safe to call twice (ids already there are kept)."""
    registry = gymnasium.envs.registration.registry
    for env_id, (entry, kwargs) in _ENTRIES.items():
        if env_id in registry:
            continue
        gymnasium.register(id=env_id, entry_point=entry, kwargs=dict(kwargs))


def make_env(env_id: str, **kwargs: Any) -> gymnasium.Env:
    """Build a registered env, as ``gymnasium.make(env_id, **kwargs)`` does, with a clear error
    for an unknown id. Keyword arguments go to the env's constructor (e.g. ``image=True``)."""
    check_env_id(env_id)
    register_all()
    return gymnasium.make(env_id, **kwargs)
