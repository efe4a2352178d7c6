"""Scripted experts: the ``Expert`` protocol and ``make_expert(env_id, env, seed)``.

Why: demonstrations for training come from scripted policies that may read privileged
simulator state (object poses, goals) from the env they were built with; the policy being
trained only sees the observation dict. One registry maps every env id to its expert:

- ``dexart-*``: ``koopmanflow.envs.dexart_experts.make_dexart_expert`` (imported lazily).
- ``metaworld-*``: MetaWorld's own scripted policies (``metaworld.policies.ENV_POLICY_MAP``), fed
  the privileged 39-d MetaWorld state the env keeps in ``mw_obs``.
- ``adroit-door``: ours, ``koopmanflow.envs.adroit_experts.DoorExpert``.
- ``adroit-hammer``, ``adroit-pen``: none exists here yet (NotImplementedError).
"""
from __future__ import annotations

import warnings
from typing import Protocol, runtime_checkable

import gymnasium
import numpy as np

from koopmanflow.envs.registry import family, task_of


@runtime_checkable
class Expert(Protocol):
    """A scripted policy for one env instance."""

    def reset(self) -> None:
        """Called right after ``env.reset(seed=...)``."""

    def act(self, obs: dict) -> np.ndarray:
        """The action (float32, inside the env's action space) for this observation."""


class MetaWorldExpert:
    """MetaWorld's scripted policy for one task, acting on the env's privileged state.

    MetaWorld's policies are deterministic; variety between demonstrations comes from the
    seeded object and goal layouts. ``noise`` (default 0) adds seeded Gaussian action noise.
    """

    def __init__(self, env: gymnasium.Env, seed: int = 0, noise: float = 0.0) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self.env = env.unwrapped
        if not hasattr(self.env, "mw_obs"):
            raise TypeError(
                f"MetaWorldExpert needs a koopmanflow MetaWorldEnv (with .mw_obs); got {type(self.env).__name__}"
            )
        self.policy = ENV_POLICY_MAP[f"{self.env.task}-v3"]()
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def skip(self, n: int) -> None:
        """Resets draw nothing here; act draws only with ``noise``, so attempts skipped then differ."""
        if n > 0 and self.noise > 0:
            raise ValueError("a MetaWorldExpert with action noise draws per step: its attempts cannot be skipped to")

    def act(self, obs: dict) -> np.ndarray:
        with warnings.catch_warnings():
            # MetaWorld warns on every call that its gains "may be too high"; the env clips.
            warnings.simplefilter("ignore", UserWarning)
            a = np.asarray(self.policy.get_action(self.env.mw_obs), dtype=np.float64)
        if self.noise > 0:
            a = a + self.rng.normal(0.0, self.noise, a.shape)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


def make_expert(env_id: str, env: gymnasium.Env, seed: int = 0) -> Expert:
    """The scripted expert for ``env_id``, acting in ``env`` (may be wrapped), seeded by ``seed``."""
    fam, task = family(env_id), task_of(env_id)
    if fam == "dexart":
        from koopmanflow.envs.dexart_experts import make_dexart_expert

        return make_dexart_expert(env, seed)
    if fam == "metaworld":
        return MetaWorldExpert(env, seed)
    if task == "door":
        from koopmanflow.envs.adroit_experts import DoorExpert

        return DoorExpert(env, seed)
    raise NotImplementedError(
        f"no scripted expert exists for {env_id!r} here yet: Adroit's hammer and pen were solved with "
        "human teleoperation data, which cannot be downloaded on this machine. Experts exist for "
        "dexart-*, metaworld-* and adroit-door."
    )
