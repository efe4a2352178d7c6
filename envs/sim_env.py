"""What the MetaWorld and Adroit envs share: the end-of-step bookkeeping, the rendered frame of the
observation camera, and closing the camera, the renderer and the simulation in that order.

An env that mixes this in names its observation camera (``render_camera``), gives its MuJoCo model
and data (``_sim_model_data``), closes its own simulation (``_close_sim``), and keeps ``_camera``
(a PointCloudCamera or None), ``_frame`` (None), ``_t``, ``max_episode_steps``,
``terminate_on_success``, ``_needs_reset`` and ``render_mode``.
"""

from __future__ import annotations

import mujoco

from koopmanflow.envs.camera import prepare_model_for_offscreen

FRAME_SIZE = (240, 320)  # render(): height, width


class CameraSimEnv:
    render_camera: str = ""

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
