"""DexArt's four articulated-object tasks rebuilt in MuJoCo: bucket, laptop, faucet, toilet.

A 30-DoF Adroit hand on a 6-DoF base (``dexart_hand``) and a procedurally generated object
(``dexart_objects``; a `seen` and an `unseen` instance set per task). Control at 100 Hz
(timestep 2 ms, frame skip 5). Actions are 30 numbers in [-1, 1], mapped linearly onto each
actuator's control range: position targets of the 6 base joints (ARTx, ARTy, ARTz, ARRx, ARRy,
ARRz), then of the 24 wrist and finger joints, as in Adroit.

Observation (dict, the project's contract):
- ``agent_pos`` float32 (30,): the hand's joint positions (base 6 + wrist/fingers 24).
- ``point_cloud`` float32 (N, 3): world frame, from the depth of one fixed camera (``pc_cam``; more
  by option), cropped to ``WORKSPACE`` (which excludes the table top), FPS to N (512).
- ``image`` uint8 (84, 84, 3), only with ``image=True``.

Reset (seeded): picks an instance of the split, shifts the object by up to 3 cm in x and y and turns
it by up to 0.15 rad about z. The episode ends by truncation after the task's fixed horizon
(``HORIZON``); ``terminated`` is always False.

Success criteria, in DexArt's form ("progress" of the articulation and, for the bucket, lift),
evaluated on the current state; the episode counts as a success if ``info["success"]`` holds at
its last step (DexArt checks at the episode's end). The texts are in ``SUCCESS_CRITERIA``:
- bucket: handle raised, progress > 0.7, where progress = 1 - |q_bail| / |q_lying| (0 = lying on the
  rim, 1 = upright), and the bucket's base lifted > 0.15 m above its start height (DexArt's
  ``target_delta_height``). The bail starts lying on the rim (q = -1.45 rad), as in DexArt: the hand
  must swing it up before it can lift by it.
- laptop: lid opened by > 1.0 rad (~57 deg) from closed; it starts ajar (0.12-0.2 rad).
- faucet: lever turned by > 0.8 rad (~46 deg) from its start.
- toilet: lid opened by > 1.0 rad from closed; it starts ajar (0.1-0.16 rad).
The thresholds for laptop, faucet and toilet are ours (DexArt's depend on each mesh's joint range;
ours ask for about half of a usual lid's or lever's travel). Lids and levers have hinge friction
that holds them where the hand leaves them (``dexart_objects``), so "at the last step" is fair.

``info``: ``success`` (bool), ``events`` (onsets at this step among "contact" -- any hand geom
touches the object, "grasp" -- at least 3 of the 5 fingers/palm touch the object's moving part,
"release" -- that grasp ends), ``progress`` (float), ``instance`` (index in the split).
"""
from __future__ import annotations



from dataclasses import dataclass  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from .camera import PointCloudCamera  # noqa: E402
from .dexart_hand import scene_xml  # noqa: E402
from .dexart_objects import BAIL_LYING, TASKS, instance_params, object_xml  # noqa: E402

FRAME_SKIP = 5
HORIZON = {"bucket": 300, "laptop": 200, "faucet": 200, "toilet": 250}
WORKSPACE = ((-0.35, -0.4, 0.005), (0.35, 0.4, 0.8))  # crop box [m]; z > 5 mm drops the table top
POS_NOISE, YAW_NOISE = 0.03, 0.15
HANDLE_BODY = {"bucket": "bail", "laptop": "lid", "toilet": "lid", "faucet": "lever"}
# hand base start pose per task (ARTx, ARTy, ARTz, ARRx, ARRy, ARRz)
START_BASE = {
    "bucket": (0.0, 0.2, 0.05, 0, 0, 0),
    "laptop": (0.0, 0.05, -0.05, 0, 0, 0),
    "faucet": (0.0, 0.05, 0.0, 0, 0, 0),
    "toilet": (0.0, 0.1, -0.05, 0, 0, 0),
}
CAMERAS = {
    "pc_cam": ((0.55, 0.45, 0.6), (0.0, 0.0, 0.15)),
    "side_cam": ((-0.55, 0.45, 0.6), (0.0, 0.0, 0.15)),
    "view": ((0.75, -0.55, 0.65), (0.0, -0.05, 0.15)),
}
RENDER_SIZE = (360, 480)  # (height, width) of render() frames
BUCKET_PROGRESS, BUCKET_LIFT = 0.7, 0.15  # DexArt's bucket thresholds: bail progress, base lift [m]
OPEN_ANGLE = {"laptop": 1.0, "faucet": 0.8, "toilet": 1.0}  # joint travel [rad] that counts as done
SUCCESS_CRITERIA = {
    "bucket": f"bail progress > {BUCKET_PROGRESS} (1 - |q|/1.45; 0 = lying on the rim, 1 = upright) and bucket base "
              f"lifted > {BUCKET_LIFT} m, at the last step (DexArt's criterion); the bail starts lying on the rim",
    "laptop": f"lid opened > {OPEN_ANGLE['laptop']} rad from closed, at the last step (starts ajar, 0.12-0.2 rad)",
    "faucet": f"lever turned > {OPEN_ANGLE['faucet']} rad about its vertical axis from its start, at the last step",
    "toilet": f"lid opened > {OPEN_ANGLE['toilet']} rad from closed, at the last step (starts ajar, 0.1-0.16 rad)",
}
_FINGERS = ("ff", "mf", "rf", "lf", "th")


def lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` (camera looks along its -z)."""
    pos, target, up = (np.asarray(v, float) for v in (pos, target, up))
    back = pos - target
    back /= np.linalg.norm(back)
    x = np.cross(up, back)
    x /= np.linalg.norm(x)
    y = np.cross(back, x)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def _cameras_xml() -> str:
    return "".join(
        f'<camera name="{n}" pos="{p[0]} {p[1]} {p[2]}" xyaxes="{lookat_xyaxes(p, t)}" fovy="50"/>'
        for n, (p, t) in CAMERAS.items()
    )


@dataclass
class _Instance:
    """One compiled instance with its renderers and index tables."""

    model: mujoco.MjModel
    data: mujoco.MjData
    camera: PointCloudCamera
    object_body: int
    object_qadr: int  # qpos address of object_joint
    free_qadr: int  # qpos address of the bucket's free joint, -1 if fixed
    finger_of_geom: np.ndarray  # per geom: 0..4 finger, 5 palm/base, -1 not hand
    object_geom: np.ndarray  # per geom: bool, part of the object
    handle_geom: np.ndarray  # per geom: bool, part of the moving part
    base_pos: np.ndarray
    base_quat: np.ndarray


class DexArtEnv(gym.Env):
    """One dexart task: see the module docstring for observations, actions and success."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str = "bucket",
        instances: str = "seen",
        num_points: int = 512,
        image: bool = False,
        render_mode: str | None = None,
        cameras: tuple[str, ...] = ("pc_cam",),
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown dexart task {task!r}; expected one of {TASKS}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array'; got {render_mode!r}")
        unknown = [c for c in cameras if c not in ("pc_cam", "side_cam")]
        if unknown or not cameras:
            raise ValueError(f"cameras must be a non-empty subset of ('pc_cam', 'side_cam'); got {cameras}")
        self.task, self.split, self.num_points, self.use_image = task, instances, int(num_points), bool(image)
        self.render_mode, self.cameras = render_mode, tuple(cameras)
        self.params = instance_params(task, instances)
        self.horizon = HORIZON[task]
        self._cache: dict[int, _Instance] = {}
        self._inst: _Instance | None = None
        self._render: mujoco.Renderer | None = None
        self.instance_index = 0
        self._inst = probe = self._load(0)  # model and data exist before the first reset
        m = probe.model
        self._ctrl_lo, self._ctrl_hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        jr = m.jnt_range[[m.actuator_trnid[i, 0] for i in range(m.nu)]]
        lo, hi = WORKSPACE
        spaces = {
            "agent_pos": gym.spaces.Box((jr[:, 0] - 0.5).astype(np.float32), (jr[:, 1] + 0.5).astype(np.float32), dtype=np.float32),
            "point_cloud": gym.spaces.Box(
                np.tile(np.float32(lo), (self.num_points, 1)), np.tile(np.float32(hi), (self.num_points, 1)), dtype=np.float32
            ),
        }
        if self.use_image:
            spaces["image"] = gym.spaces.Box(0, 255, (84, 84, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (m.nu,), dtype=np.float32)
        self._hand_qadr = np.array([m.jnt_qposadr[m.actuator_trnid[i, 0]] for i in range(m.nu)])
        self._t = 0
        self._contact = self._grasp = False
        self.start_height = 0.0
        self.start_q = 0.0

    # ---------------------------------------------------------------- model building
    def _load(self, k: int) -> _Instance:
        if k in self._cache:
            return self._cache[k]
        xml = scene_xml(f"dexart-{self.task}-{self.split}-{k}", object_xml(self.task, self.params[k]), cameras_xml=_cameras_xml())
        m = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(m)
        cam = PointCloudCamera(m, list(self.cameras), num_points=self.num_points, workspace=WORKSPACE, rgb=self.use_image)
        obj = m.body("object").id
        handle = m.body(HANDLE_BODY[self.task]).id
        finger = np.full(m.ngeom, -1, dtype=np.int64)
        root_forearm = m.body("forearm").id
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            if m.body_rootid[b] == root_forearm and m.geom_contype[g]:
                name = m.body(b).name
                finger[g] = next((i for i, f in enumerate(_FINGERS) if name.startswith(f)), 5)
        is_obj = m.body_rootid[m.geom_bodyid] == obj
        is_handle = m.geom_bodyid == handle
        free = m.joint("object_free").qposadr[0] if self.task == "bucket" else -1
        inst = _Instance(
            m, d, cam, obj, int(m.joint("object_joint").qposadr[0]), int(free), finger, is_obj, is_handle,
            m.body_pos[obj].copy(), m.body_quat[obj].copy(),
        )
        self._cache[k] = inst
        return inst

    # ---------------------------------------------------------------- gym API
    @property
    def model(self) -> mujoco.MjModel:
        return self._inst.model

    @property
    def data(self) -> mujoco.MjData:
        return self._inst.data

    @property
    def instance(self) -> "_Instance":
        """The loaded object instance: its model and data, and the indices of its parts (object body,
        hinge qpos address, object / handle / finger geoms)."""
        return self._inst

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        k = int(rng.integers(len(self.params)))
        if options and "instance" in options:
            k = int(options["instance"])
            if not 0 <= k < len(self.params):
                raise ValueError(f"options['instance'] must be in 0..{len(self.params) - 1}; got {k}")
        if self._render is not None and self._inst is not self._load(k):
            self._render.close()
            self._render = None
        self.instance_index = k
        self._inst = inst = self._load(k)
        m, d = inst.model, inst.data
        mujoco.mj_resetData(m, d)
        dx, dy = rng.uniform(-POS_NOISE, POS_NOISE, 2)
        yaw = rng.uniform(-YAW_NOISE, YAW_NOISE)
        self.object_offset = np.array([dx, dy, yaw])
        quat = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        if inst.free_qadr >= 0:
            d.qpos[inst.free_qadr:inst.free_qadr + 3] = inst.base_pos + (dx, dy, 0)
            d.qpos[inst.free_qadr + 3:inst.free_qadr + 7] = quat
        else:
            m.body_pos[inst.object_body] = inst.base_pos + (dx, dy, 0)
            m.body_quat[inst.object_body] = quat
        d.qpos[inst.object_qadr] = self._start_joint(k)
        base = np.array(START_BASE[self.task], float)
        d.qpos[self._hand_qadr[:6]] = base
        d.ctrl[:] = np.clip(0.0, self._ctrl_lo, self._ctrl_hi)
        d.ctrl[:6] = base
        mujoco.mj_forward(m, d)
        for _ in range(20):  # let contacts settle before the first observation
            mujoco.mj_step(m, d)
        self._t = 0
        self.start_height = float(d.xpos[inst.object_body][2])
        self.start_q = float(d.qpos[inst.object_qadr])
        self._contact = self._grasp = False
        return self._obs(), self._info([])

    def _start_joint(self, k: int) -> float:
        if self.task == "bucket":
            return BAIL_LYING
        if self.task in ("laptop", "toilet"):
            return self.params[k].start_angle
        return 0.0

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (len(self._ctrl_lo),) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be {len(self._ctrl_lo)} finite numbers in [-1, 1]; got shape {a.shape}")
        a = np.clip(a, -1.0, 1.0)
        m, d = self._inst.model, self._inst.data
        d.ctrl[:] = self._ctrl_lo + (a + 1.0) * 0.5 * (self._ctrl_hi - self._ctrl_lo)
        mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        self._t += 1
        events = self._events()
        info = self._info(events)
        return self._obs(), float(info["success"]), False, self._t >= self.horizon, info

    def translation_spec(self) -> dict:
        """How the observation and the action move when the whole scene moves by (dx, dy, dz) in the
        world (for training's shift augmentation, ``train.shift_aug``; kf-collect stores it in the
        dataset): the cloud's columns are world x, y, z; the hand base's slide joints map onto the
        world as (ARTx, ARTy, ARTz) -> (-x, z, y) (``dexart_hand``); each action is its actuator's
        target scaled onto [-1, 1], so it moves by 2 / (control range) per metre."""
        rows = [(0, 0, -1.0), (1, 2, 1.0), (2, 1, 1.0)]  # (ARTx, ARTy, ARTz): (dim, world axis, metres per metre)
        span = self._ctrl_hi - self._ctrl_lo
        return {"point_cloud": [0, 1, 2],
                "agent_pos": [[d, ax, c] for d, ax, c in rows],
                "action": [[d, ax, float(c * 2.0 / span[d])] for d, ax, c in rows]}

    def action_for_ctrl(self, ctrl: np.ndarray) -> np.ndarray:
        """The action in [-1, 1] that commands actuator controls ``ctrl`` (clipped to their ranges)."""
        c = np.clip(ctrl, self._ctrl_lo, self._ctrl_hi)
        return (2.0 * (c - self._ctrl_lo) / (self._ctrl_hi - self._ctrl_lo) - 1.0).astype(np.float32)

    # ---------------------------------------------------------------- observation, success, events
    def _obs(self) -> dict:
        d = self._inst.data
        obs = {
            "agent_pos": d.qpos[self._hand_qadr].astype(np.float32),
            "point_cloud": self._inst.camera.points(d),
        }
        if self.use_image:
            obs["image"] = self._inst.camera.rgb(d)
        return obs

    def progress(self) -> float:
        """The articulation's progress towards the goal (see the module docstring)."""
        q = float(self._inst.data.qpos[self._inst.object_qadr])
        if self.task == "bucket":
            return float(np.clip(1.0 - abs(q) / abs(BAIL_LYING), 0.0, 1.0))
        zero = self.start_q if self.task == "faucet" else 0.0
        return float(np.clip((q - zero) / OPEN_ANGLE[self.task], 0.0, 2.0))

    def lift_height(self) -> float:
        """Height of the object's base above its start [m]."""
        return float(self._inst.data.xpos[self._inst.object_body][2]) - self.start_height

    def is_success(self) -> bool:
        if self.task == "bucket":
            return self.progress() > BUCKET_PROGRESS and self.lift_height() > BUCKET_LIFT
        return self.progress() >= 1.0

    def contacts(self) -> tuple[bool, int]:
        """(a finger touches the object, how many hand parts touch its handle) at this step."""
        inst, d = self._inst, self._inst.data
        if d.ncon == 0:
            return False, 0
        g = d.contact.geom[: d.ncon]
        f1, f2 = inst.finger_of_geom[g[:, 0]], inst.finger_of_geom[g[:, 1]]
        o1, o2 = inst.object_geom[g[:, 0]], inst.object_geom[g[:, 1]]
        h1, h2 = inst.handle_geom[g[:, 0]], inst.handle_geom[g[:, 1]]
        touch = ((f1 >= 0) & o2) | ((f2 >= 0) & o1)
        on_handle = np.concatenate([f1[(f1 >= 0) & h2], f2[(f2 >= 0) & h1]])
        return bool(touch.any()), len(np.unique(on_handle))

    def _events(self) -> list[str]:
        touch, n_parts = self.contacts()
        grasp = n_parts >= 3
        events = []
        if touch and not self._contact:
            events.append("contact")
        if grasp and not self._grasp:
            events.append("grasp")
        if self._grasp and not grasp:
            events.append("release")
        self._contact, self._grasp = touch, grasp
        return events

    def _info(self, events: list[str]) -> dict:
        return {
            "success": bool(self.is_success()),
            "events": events,
            "progress": self.progress(),
            "instance": self.instance_index,
        }

    # ---------------------------------------------------------------- rendering, teardown
    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step (timestep x FRAME_SKIP: 10 ms, 100 Hz)."""
        return float(self._inst.model.opt.timestep) * FRAME_SKIP if self._inst is not None else 0.002 * FRAME_SKIP

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._inst is None:
            raise RuntimeError("call reset() before render()")
        if self._render is None:
            self._render = mujoco.Renderer(self._inst.model, *RENDER_SIZE)
        self._render.update_scene(self._inst.data, camera="view")
        return self._render.render().copy()

    def close(self) -> None:
        if self._render is not None:
            self._render.close()
            self._render = None
        for inst in self._cache.values():
            inst.camera.close()
        self._cache.clear()
        self._inst = None
