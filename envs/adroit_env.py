"""Adroit hand tasks (gymnasium-robotics 1.4.2) with the contract's dict observation.

Why: Adroit's door, hammer and pen are the dexterous-hand benchmarks of DP3 and ManiFlow. This
wrapper builds gymnasium-robotics' ``AdroitHandDoor/Hammer/Pen`` MuJoCo envs directly (their
dynamics, action scaling and success tests unchanged) and observes:

- ``agent_pos`` float32 (A,): the positions of the actuated joints (arm base joints, wrist and
  fingers), so the state has as many numbers as the action (door 28, hammer 26, pen 24).
- ``point_cloud`` float32 (N, 3): depth of the ``fixed`` camera above the table, back-projected
  to the world frame, cropped to the box ``WORKSPACE`` above the table top, farthest-point sampled.
- ``image`` (``image=True``): uint8 (84, 84, 3) RGB of the same camera.

Actions are gymnasium-robotics' normalised ones: Box [-1, 1]^A mapped linearly onto each
actuator's control range (position targets).

Success (gymnasium-robotics' criteria, per step): door, the door hinge opened past 1.35 rad;
hammer, the nail driven to within 1 cm of the board; pen, the pen within 7.5 cm of the target
position with orientation cosine similarity above 0.95. By default the episode terminates at
the first success and is truncated at ``max_episode_steps`` (200, gymnasium-robotics' default).
``events`` are contact/grasp/release onsets between hand and object geoms (envs/events.py; a
grasp is the thumb and at least one finger touching the object at once).

Resets are seeded: the door frame position, the nail board height and the pen target orientation are
drawn from this env's ``np_random``.
"""
from __future__ import annotations



import contextlib  # noqa: E402
import io  # noqa: E402
import warnings  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from koopmanflow.envs.camera import PointCloudCamera  # noqa: E402
from koopmanflow.envs.sim_env import CameraSimEnv  # noqa: E402
from koopmanflow.envs.events import ContactEvents, body_subtree, geoms_of  # noqa: E402
from koopmanflow.envs.teardown import close_at_exit  # noqa: E402

CAMERA = "fixed"
# World-frame crop box (m): the table top (z = 0 is its surface, cut away) up to the door's top.
WORKSPACE = ((-0.55, -0.5, 0.005), (0.55, 0.55, 0.8))

# task -> (gymnasium-robotics module, class, object root bodies)
_TASKS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "door": ("adroit_door", "AdroitHandDoorEnv", ("frame",)),
    "hammer": ("adroit_hammer", "AdroitHandHammerEnv", ("Object", "nail_board")),
    "pen": ("adroit_pen", "AdroitHandPenEnv", ("Object",)),
}
_FINGER_PREFIXES = ("ff", "mf", "rf", "lf")


def _inner_env_class(task: str):
    import importlib

    module, cls, _ = _TASKS[task]
    # gymnasium-robotics prints a notice to stderr at import about its v1 reward changes (rewards
    # are not used here) and may warn about deprecated registrations: keep both off the console.
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        mod = importlib.import_module(f"gymnasium_robotics.envs.adroit_hand.{module}")
    return getattr(mod, cls)


class AdroitEnv(CameraSimEnv, gymnasium.Env):
    """One Adroit task with the dict observation (see the module docstring).

    Args:
        task: ``"door"``, ``"hammer"`` or ``"pen"``.
        num_points: points in the cloud.
        image: also observe an 84 x 84 RGB image.
        render_mode: ``None`` or ``"rgb_array"`` (a 240 x 320 frame of the observation camera).
        horizon: steps before truncation; ``gymnasium.make`` consumes a ``max_episode_steps``
            kwarg itself (as a TimeLimit), so the env's own is ``horizon``.
        terminate_on_success: end the episode at the first successful step.
    """

    render_camera = CAMERA
    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(
        self,
        task: str = "door",
        num_points: int = 512,
        image: bool = False,
        render_mode: str | None = None,
        horizon: int = 200,
        terminate_on_success: bool = True,
    ) -> None:
        if task not in _TASKS:
            raise ValueError(f"unknown Adroit task {task!r}; expected one of {sorted(_TASKS)}")
        self._configure(render_mode, horizon, None, terminate_on_success, image)
        self.task = task

        self.sim = _inner_env_class(task)()  # the gymnasium-robotics env (privileged state lives here)
        model = self.sim.model
        self._camera = PointCloudCamera(model, [CAMERA], num_points=num_points, workspace=WORKSPACE, rgb=self.image)
        self._frame: mujoco.Renderer | None = None

        # Actuated joints, in actuator order: the proprioceptive state.
        joints = [int(model.actuator_trnid[i, 0]) for i in range(model.nu)]
        self._qpos_adr = np.array([model.jnt_qposadr[j] for j in joints], dtype=np.int64)

        hand = body_subtree(model, model.body("forearm").id)
        objects: set[int] = set()
        for name in _TASKS[task][2]:
            objects |= body_subtree(model, model.body(name).id)
        names = {b: model.body(b).name for b in hand}
        thumb = [b for b, n in names.items() if n.startswith("th")]
        fingers = [b for b, n in names.items() if n.startswith(_FINGER_PREFIXES)]
        self._events = ContactEvents(
            model, geoms_of(model, hand), geoms_of(model, objects),
            pinch_groups=[geoms_of(model, thumb), geoms_of(model, fingers)],
        )

        self.observation_space = self._observation_space(model.nu, num_points, WORKSPACE)
        self.action_space = spaces.Box(-1.0, 1.0, (model.nu,), np.float32)
        self._t = 0
        self._needs_reset = True
        close_at_exit(self)

    def _obs(self) -> dict[str, np.ndarray]:
        data = self.sim.data
        obs = {
            "agent_pos": data.qpos[self._qpos_adr].astype(np.float32),
            "point_cloud": self._camera.points(data),
        }
        if self.image:
            obs["image"] = self._camera.rgb(data)
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.sim.np_random = self.np_random  # the task layout is drawn from our generator
        self.sim.reset()
        self._t = 0
        self._needs_reset = False
        self._events.reset(self.sim.data)
        return self._obs(), {"success": False, "events": []}

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset() first")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != self.action_space.shape or not np.all(np.isfinite(a)):
            raise ValueError(
                f"action must be {self.action_space.shape[0]} finite floats in [-1, 1]; got shape {a.shape}"
            )
        _, reward, _, _, sim_info = self.sim.step(np.clip(a, -1.0, 1.0))
        self._t += 1
        success = bool(sim_info.get("success", False))
        info: dict[str, Any] = {"success": success, "events": self._events.update(self.sim.data)}
        terminated, truncated = self._end_of_step(success)
        return self._obs(), float(reward), terminated, truncated, info

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step (the Adroit env's timestep x frame skip: 10 ms)."""
        return float(self.sim.dt)

    def _sim_model_data(self):
        return self.sim.model, self.sim.data

    def _close_sim(self) -> None:
        if getattr(self, "sim", None) is not None:
            self.sim.close()
            self.sim = None
