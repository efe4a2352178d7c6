"""Stack the last n_obs_steps observations per key, and check an env against a policy's spec."""

from __future__ import annotations

from collections import deque
from typing import Any, Mapping

import numpy as np

from koopmanflow.protocol import PolicyMetadata


class SpecMismatch(ValueError):
    """The env's observation / action spaces do not fit the policy the client connected to."""


def check_env_spec(observation_space: Any, action_space: Any, meta: PolicyMetadata) -> None:
    """Raise SpecMismatch naming every key whose shape differs, or a wrong action dimension."""
    spaces = getattr(observation_space, "spaces", None)
    if spaces is None:
        raise SpecMismatch(f"the env's observation space is {observation_space}, a dict space with keys "
                           f"{sorted(meta.obs_spec)} is needed")
    problems = []
    for k, s in meta.obs_spec.items():
        if k not in spaces:
            problems.append(f"missing key {k!r}")
        elif tuple(spaces[k].shape) != tuple(s.shape):
            problems.append(f"{k!r} has shape {tuple(spaces[k].shape)}, the policy wants {tuple(s.shape)}")
    a_shape = tuple(getattr(action_space, "shape", ()) or ())
    if a_shape != (meta.action_dim,):
        problems.append(f"actions have shape {a_shape}, the policy makes ({meta.action_dim},)")
    if problems:
        raise SpecMismatch(f"env does not fit policy {meta.name!r}: " + "; ".join(problems) +
                           ". Use the env the checkpoint was trained on, or the matching --env")


class ObsStack:
    """History of the last n observations; the first observation of an episode is repeated."""

    def __init__(self, meta: PolicyMetadata):
        self.meta = meta
        self.n = meta.n_obs_steps
        self._hist: deque = deque(maxlen=self.n)

    def reset(self, obs: Mapping[str, np.ndarray]) -> None:
        self._hist.clear()
        for _ in range(self.n):
            self.push(obs)

    def push(self, obs: Mapping[str, np.ndarray]) -> None:
        missing = [k for k in self.meta.obs_spec if k not in obs]
        if missing:
            raise SpecMismatch(f"observation lacks {missing}; it has {sorted(obs)}")
        self._hist.append({k: np.asarray(obs[k], dtype=s.dtype) for k, s in self.meta.obs_spec.items()})

    def stacked(self) -> dict[str, np.ndarray]:
        """{key: (n_obs_steps, *shape)} in the spec's dtype."""
        return {k: np.stack([h[k] for h in self._hist]) for k in self.meta.obs_spec}
