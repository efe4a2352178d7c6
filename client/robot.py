"""A robot is just another Gymnasium env: the adapter template for a real robot PC.

Write a class like `RobotEnv` below for your robot (no koopmanflow code changes), then

    from koopmanflow.client import PolicyClient
    from koopmanflow.client.gym_wrapper import PolicyEnv
    env = PolicyEnv(MyRobotEnv(...), PolicyClient.connect("kf/dexart-bucket", settings=...), timeout=0.05)
    obs, info = env.reset()
    while not done: obs, r, terminated, truncated, info = env.step()

What the adapter must do:
- ``observation_space``: a Dict with the keys and shapes of the policy's meta ``obs_spec``
  (``agent_pos`` (S,) float32 proprioception, ``point_cloud`` (N, 3) float32 in the frame and
  units the policy was trained in, optionally ``image`` uint8 (84, 84, 3)).
- ``action_space``: Box (A,) float32 with the robot's SAFE bounds; the executor clips every action
  to them and never sends NaN/inf.
- ``step(action)`` sends one command and returns when the control period is over (the adapter owns
  the rate); ``reset()`` brings the robot to its start pose. ``info["success"]`` if it can tell.
- ``timeout`` of PolicyEnv is the longest a step waits for a chunk; past it the watchdog repeats the
  last safe action (set ``safe_action`` for a different hold, e.g. zero velocity).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

try:  # gymnasium is not a base dependency; the template needs it only when used
    import gymnasium
    from gymnasium import spaces
except ImportError as e:  # pragma: no cover
    raise ImportError("the robot adapter needs gymnasium: pip install gymnasium") from e


class RobotEnv(gymnasium.Env):
    """Template adapter: plug in three callables (read state, read point cloud, send command)."""

    metadata = {"render_modes": []}

    def __init__(self, read_state: Callable[[], np.ndarray], read_point_cloud: Callable[[], np.ndarray],
                 send_command: Callable[[np.ndarray], None], action_low: np.ndarray, action_high: np.ndarray,
                 state_dim: int, num_points: int = 512, home: Callable[[], None] | None = None):
        self._read_state, self._read_pc, self._send, self._home = read_state, read_point_cloud, send_command, home
        self.observation_space = spaces.Dict({
            "agent_pos": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
            "point_cloud": spaces.Box(-np.inf, np.inf, (num_points, 3), np.float32),
        })
        self.action_space = spaces.Box(np.asarray(action_low, np.float32), np.asarray(action_high, np.float32))

    def _obs(self) -> dict[str, np.ndarray]:
        return {"agent_pos": np.asarray(self._read_state(), np.float32),
                "point_cloud": np.asarray(self._read_pc(), np.float32)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if self._home is not None:
            self._home()
        return self._obs(), {"success": False, "events": []}

    def step(self, action: np.ndarray):
        self._send(np.asarray(action, np.float32))
        return self._obs(), 0.0, False, False, {"success": False, "events": []}
