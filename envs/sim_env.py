"""What the MetaWorld and Adroit envs share: the end-of-step bookkeeping, the rendered frame of the
observation camera, and closing the camera, the renderer and the simulation in that order.

An env that mixes this in names its observation camera (``render_camera``), gives its MuJoCo model
and data (``_sim_model_data``), closes its own simulation (``_close_sim``), and keeps ``_camera``
(a PointCloudCamera or None), ``_frame`` (None), ``_t``, ``max_episode_steps``,
``terminate_on_success``, ``_needs_reset`` and ``render_mode``.
"""

from __future__ import annotations

import mujoco
import numpy as np
from gymnasium import spaces

from koopmanflow.envs.camera import prepare_model_for_offscreen

FRAME_SIZE = (240, 320)  # render(): height, width


class CameraSimEnv:
    render_camera: str = ""

    def _configure(self, render_mode: str | None, horizon: int, max_horizon: int | None,
                   terminate_on_success: bool, image: bool) -> None:
        """Check and keep the constructor arguments every such env takes (a clear error for a bad one)."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array'; got {render_mode!r}")
        if int(horizon) < 1 or (max_horizon is not None and int(horizon) > max_horizon):
            raise ValueError(f"horizon must be in 1..{max_horizon or 'any'}; got {horizon}")
        self.render_mode = render_mode
        self.max_episode_steps = int(horizon)
        self.terminate_on_success = bool(terminate_on_success)
        self.image = bool(image)

    def _observation_space(self, state_dim: int, num_points: int, workspace) -> spaces.Dict:
        """agent_pos (state_dim), point_cloud (num_points x 3 inside ``workspace``), and image when asked."""
        lo, hi = (np.asarray(v, np.float32) for v in workspace)
        obs: dict[str, spaces.Space] = {
            "agent_pos": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
            "point_cloud": spaces.Box(np.tile(lo, (num_points, 1)), np.tile(hi, (num_points, 1)), dtype=np.float32),
        }
        if self.image:
            obs["image"] = spaces.Box(0, 255, (84, 84, 3), np.uint8)
        return spaces.Dict(obs)

    def _sim_model_data(self):
        raise NotImplementedError

    def _close_sim(self) -> None:
        raise NotImplementedError

    def _end_of_step(self, success: bool) -> tuple[bool, bool]:
        """(terminated, truncated) after ``self._t`` was advanced; marks the env for reset when either holds."""
        terminated = success and self.terminate_on_success
        truncated = (not terminated) and self._t >= self.max_episode_steps
        self._needs_reset = terminated or truncated
        return terminated, truncated

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        model, data = self._sim_model_data()
        if self._frame is None:
            prepare_model_for_offscreen(model, *FRAME_SIZE)
            self._frame = mujoco.Renderer(model, *FRAME_SIZE)
        self._frame.update_scene(data, camera=self.render_camera)
        return self._frame.render().copy()

    def close(self) -> None:
        if getattr(self, "_camera", None) is not None:
            self._camera.close()
            self._camera = None
        if getattr(self, "_frame", None) is not None:
            self._frame.close()
            self._frame = None
        self._close_sim()
