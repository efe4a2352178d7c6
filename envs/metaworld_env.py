"""MetaWorld v3 tasks (metaworld 3.1.1) with the contract's dict observation.

Why: MetaWorld's 50 Sawyer tasks are the paper's multi-task suite; its scripted policies give
demonstrations. This wrapper gives them the project's observation dict:

- ``agent_pos`` float32 (9,): end-effector position, left pad position, right pad position
  (world frame, m); the same 9 numbers DP3 stores as the MetaWorld state.
- ``point_cloud`` float32 (N, 3): depth of the ``corner2`` camera (moved to DP3's pose),
  back-projected to the world frame, cropped to the workspace box ``WORKSPACE`` (the tabletop
  area above the table surface: the table plane itself is cut away), farthest-point sampled.
- ``image`` (``image=True``): uint8 (84, 84, 3) RGB of the same camera.

``instruction`` is a one-sentence English description of the task. ``info`` carries
``success`` (MetaWorld's own criterion for the task, e.g. object within 5-7 cm of its goal),
``events`` (``contact``/``grasp``/``release`` onsets from the gripper-object contacts, see
envs/events.py: a grasp is both finger pads touching an object, MetaWorld's ``touching_object``
test applied to every object of the scene) and MetaWorld's reward terms (``near_object``,
``grasp_success``, ``obj_to_target``, ...).

Resets are seeded: object and goal positions are drawn from the task's random reset space with
this env's ``np_random`` (MetaWorld's ``seeded_rand_vec``), so ``reset(seed=s)`` repeats exactly and
unseeded resets keep drawing new layouts. The goal position is observable to the privileged
state (``mw_obs``, MetaWorld's 39-d vector) that the scripted experts read; policies see only
the dict. By default an episode terminates at the first success (MetaWorld's own
``AutoTerminateOnSuccessWrapper`` convention) and is truncated at ``max_episode_steps`` (200;
MetaWorld allows at most 500).
"""
from __future__ import annotations



from typing import Any  # noqa: E402

import gymnasium  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from koopmanflow.envs.camera import PointCloudCamera  # noqa: E402
from koopmanflow.envs.sim_env import CameraSimEnv  # noqa: E402
from koopmanflow.envs.events import ContactEvents, body_subtree, geoms_of  # noqa: E402
from koopmanflow.envs.teardown import close_at_exit  # noqa: E402
from koopmanflow.envs.registry import METAWORLD_TASKS  # noqa: E402

# World-frame crop box (m): the reachable tabletop, from just above the table surface (z = 0)
# to above the arm's highest reach; the robot's pedestal (y < 0.25) is cut away.
WORKSPACE = ((-0.6, 0.25, 0.005), (0.6, 1.05, 0.6))
CAMERA = "corner2"
CAMERA_POS = (0.75, 0.075, 0.7)  # DP3's position for corner2: closer, so objects get more pixels
CAMERA_TARGET = (0.0, 0.65, 0.1)  # the camera is re-aimed here, world z up (stock corner2 is upside down)
MAX_PATH_LENGTH = 500  # MetaWorld raises if stepped past this

INSTRUCTIONS: dict[str, str] = {
    "assembly": "Pick up the nut and place it onto the peg.",
    "basketball": "Pick up the ball and dunk it into the basket.",
    "bin-picking": "Pick the puck out of the left bin and place it into the right bin.",
    "box-close": "Pick up the lid and place it on the box to close it.",
    "button-press-topdown": "Press the button down from the top.",
    "button-press-topdown-wall": "Press the button down from the top, reaching past the wall.",
    "button-press": "Press the button on the front of the box.",
    "button-press-wall": "Press the button on the front of the box, reaching past the wall.",
    "coffee-button": "Push the button on the coffee machine.",
    "coffee-pull": "Pull the mug out from under the coffee machine.",
    "coffee-push": "Push the mug under the coffee machine.",
    "dial-turn": "Rotate the dial a full turn.",
    "disassemble": "Pick the nut up off the peg.",
    "door-close": "Push the door closed.",
    "door-lock": "Turn the lock on the door to lock it.",
    "door-open": "Pull the door open by its handle.",
    "door-unlock": "Turn the lock on the door to unlock it.",
    "hand-insert": "Push the puck into the hole in the table.",
    "drawer-close": "Push the drawer closed.",
    "drawer-open": "Pull the drawer open by its handle.",
    "faucet-open": "Rotate the faucet handle to open it.",
    "faucet-close": "Rotate the faucet handle to close it.",
    "hammer": "Pick up the hammer and hammer the nail into the board.",
    "handle-press-side": "Press the handle down from the side.",
    "handle-press": "Press the handle down.",
    "handle-pull-side": "Pull the handle up from the side.",
    "handle-pull": "Pull the handle up.",
    "lever-pull": "Pull the lever up.",
    "pick-place-wall": "Pick up the puck and place it at the goal behind the wall.",
    "pick-out-of-hole": "Pick the peg up out of the hole.",
    "pick-place": "Pick up the puck and place it at the goal.",
    "plate-slide": "Slide the plate into the cabinet.",
    "plate-slide-side": "Slide the plate sideways into the cabinet.",
    "plate-slide-back": "Slide the plate back out of the cabinet.",
    "plate-slide-back-side": "Slide the plate sideways out of the cabinet.",
    "peg-insert-side": "Pick up the peg and insert it sideways into the hole.",
    "peg-unplug-side": "Unplug the peg sideways from the hole.",
    "soccer": "Kick the ball into the goal.",
    "stick-push": "Grasp the stick and use it to push the thermos to the goal.",
    "stick-pull": "Grasp the stick and use it to pull the thermos to the goal.",
    "push": "Push the puck to the goal.",
    "push-wall": "Push the puck around the wall to the goal.",
    "push-back": "Push the puck backwards to the goal.",
    "reach": "Reach the goal position with the gripper.",
    "reach-wall": "Reach the goal position with the gripper, past the wall.",
    "shelf-place": "Pick up the puck and place it on the shelf.",
    "sweep-into": "Sweep the puck into the hole.",
    "sweep": "Sweep the puck off the table.",
    "window-open": "Slide the window open.",
    "window-close": "Slide the window closed.",
}

# Bodies of the scene that are neither robot nor manipulable objects.
_SCENE_BODIES = ("world", "tablelink", "RetainingWall", "mocap")


def look_at_quat(pos, target) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from ``pos`` at ``target`` with world z up.

    A MuJoCo camera looks along its -z axis with +y up, so its frame's columns are
    (right, up, -forward).
    """
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([right, up, -f]).reshape(-1))
    return quat


class MetaWorldEnv(CameraSimEnv, gymnasium.Env):
    """One MetaWorld v3 task with the dict observation (see the module docstring).

    Args:
        task: a MetaWorld task name without ``-v3``, e.g. ``"assembly"``.
        num_points: points in the cloud.
        image: also observe an 84 x 84 RGB image.
        render_mode: ``None`` or ``"rgb_array"`` (a 240 x 320 frame of the observation camera).
        horizon: steps before truncation (<= 500); ``gymnasium.make`` consumes a
            ``max_episode_steps`` kwarg itself (as a TimeLimit), so the env's own is ``horizon``.
        terminate_on_success: end the episode at the first successful step.
    """

    render_camera = CAMERA
    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str = "assembly",
        num_points: int = 512,
        image: bool = False,
        render_mode: str | None = None,
        horizon: int = 200,
        terminate_on_success: bool = True,
    ) -> None:
        if task not in INSTRUCTIONS:
            import difflib

            close = difflib.get_close_matches(task, METAWORLD_TASKS, n=3)
            raise ValueError(
                f"unknown MetaWorld task {task!r}; expected one of the 50 v3 task names without "
                f"'-v3' (close: {close or 'none'}), e.g. 'assembly'"
            )
        self._configure(render_mode, horizon, MAX_PATH_LENGTH, terminate_on_success, image)
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.task = task
        self.instruction = INSTRUCTIONS[task]

        mw = ALL_V3_ENVIRONMENTS[f"{task}-v3"]()
        # Goal-observable, seeded random resets without MetaWorld's pickled Task objects.
        mw._partially_observable = False
        try:
            del mw.sawyer_observation_space  # cached property: recompute with the goal visible
        except AttributeError:
            pass
        mw._set_task_called = True
        mw._freeze_rand_vec = False
        mw.seeded_rand_vec = True
        self._mw = mw
        model, data = mw.model, mw.data

        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        model.cam_pos[cam_id] = CAMERA_POS
        model.cam_quat[cam_id] = look_at_quat(CAMERA_POS, CAMERA_TARGET)
        self._camera = PointCloudCamera(model, [CAMERA], num_points=num_points, workspace=WORKSPACE, rgb=self.image)
        self._frame: mujoco.Renderer | None = None

        robot = body_subtree(model, model.body("base").id)
        hand = body_subtree(model, model.body("hand").id)
        named = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in _SCENE_BODIES)
        scene = {b for b in named if b >= 0} | robot  # not every task has every scene body
        objects = [b for b in range(model.nbody) if b not in scene]
        self._events = ContactEvents(
            model,
            hand_geoms=geoms_of(model, hand),
            object_geoms=geoms_of(model, objects) if objects else geoms_of(model, hand),
            pinch_groups=[
                geoms_of(model, body_subtree(model, model.body("leftclaw").id)),
                geoms_of(model, body_subtree(model, model.body("rightclaw").id)),
            ],
        )
        self._sites = [model.site("leftEndEffector").id, model.site("rightEndEffector").id]

        self.observation_space = self._observation_space(9, num_points, WORKSPACE)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.mw_obs = np.zeros(39)
        self._t = 0
        self._needs_reset = True
        close_at_exit(self)

    # -- observation ------------------------------------------------------------------
    def _agent_pos(self) -> np.ndarray:
        d = self._mw.data
        return np.concatenate(
            [self._mw.get_endeff_pos(), d.body("leftpad").xpos, d.body("rightpad").xpos]
        ).astype(np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        data = self._mw.data
        obs = {"agent_pos": self._agent_pos(), "point_cloud": self._camera.points(data)}
        if self.image:
            obs["image"] = self._camera.rgb(data)
        return obs

    # -- gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._mw.np_random = self.np_random  # MetaWorld draws the layout from our generator
        # State of the last episode (solver warm start, contacts) leaked into MetaWorld's settling
        # steps and made the same seed give point clouds ~1e-5 apart (check_env caught it on
        # metaworld-push): start every reset from MuJoCo's clean initial data.
        mujoco.mj_resetData(self._mw.model, self._mw.data)
        obs, _ = self._mw.reset()
        self.mw_obs = np.asarray(obs, dtype=np.float64).copy()
        self._t = 0
        self._needs_reset = False
        self._events.reset(self._mw.data)
        return self._obs(), {"success": False, "events": []}

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset() first")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 4 finite floats (dx, dy, dz, grip) in [-1, 1]; got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        mw_obs, reward, _, _, mw_info = self._mw.step(a)
        self.mw_obs = np.asarray(mw_obs, dtype=np.float64).copy()
        self._t += 1
        success = bool(mw_info.get("success", 0.0))
        info: dict[str, Any] = {k: float(v) for k, v in mw_info.items() if k != "success"}
        info["success"] = success
        info["events"] = self._events.update(self._mw.data)
        terminated, truncated = self._end_of_step(success)
        return self._obs(), float(reward), terminated, truncated, info

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step (MetaWorld's timestep x frame skip: 12.5 ms)."""
        return float(self._mw.dt)

    def _sim_model_data(self):
        return self._mw.model, self._mw.data

    def _close_sim(self) -> None:
        if getattr(self, "_mw", None) is not None:
            self._mw.close()
            self._mw = None
