"""Scripted experts of the dexart-* tasks (``make_dexart_expert(env, seed)``).

Each expert reads privileged state from the env it was built with (object pose, joint angle) and
drives the hand through a few phases by interpolating position targets of the base and the
fingers. Seeded variety (grasp offsets, heights, phase durations) makes demonstrations differ, so a
policy trained on them has to look at the observation to know where the object is.

The hand is never rotated: a point fixed to the palm moves in the world by T(q) = (-ARTx, ARTz, ARTy)
(dexart_hand's base frame), so a target for a palm point maps straight onto base targets.
"""
from __future__ import annotations

import numpy as np

from .dexart_objects import BAIL_LYING, bail_points

_FINGERS4 = ("FF", "MF", "RF", "LF")


def _base_from_world(v: np.ndarray) -> np.ndarray:
    """Inverse of T: world displacement (x, y, z) -> (ARTx, ARTy, ARTz)."""
    return np.array([-v[0], v[2], v[1]])


def _world_from_base(q: np.ndarray) -> np.ndarray:
    return np.array([-q[0], q[2], q[1]])


def _smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3 - 2 * s)


class _Scripted:
    """Shared machinery: actuator lookup, finger postures, palm-point -> base-target mapping.

    ``RESET_DRAWS``: the uniform draws each ``reset`` takes from ``self.rng`` (and ``act`` takes none),
    so that ``skip(n)`` puts the generator where n resets would (kf-collect --workers: attempt k of a
    run in another process gets the parameters it gets in one process; tests/envs/test_collect.py)."""

    RESET_DRAWS = 0

    def skip(self, n: int) -> None:
        """Advance the generator as ``n`` resets would, without touching the env."""
        if n > 0 and self.RESET_DRAWS:
            self.rng.uniform(size=n * self.RESET_DRAWS)

    def __init__(self, env, seed: int) -> None:
        self.env = env.unwrapped
        self.rng = np.random.default_rng(seed)
        m = self.env.model
        self.names = [m.actuator(i).name for i in range(m.nu)]
        self.t = 0
        self._last: np.ndarray | None = None

    def command(self, t: int) -> np.ndarray:
        """A copy of the expert's own last command (at t = 0: the env's ctrl after reset), which each
        act() edits. Not the env's current ctrl: under DART (kf-collect --action-noise) the env ran a
        perturbed action, and reading it back would carry the noise into the stored clean action of
        every actuator the expert leaves alone (a random walk over the episode)."""
        if t == 0 or self._last is None:
            self._last = self.env.data.ctrl.copy()
        return self._last.copy()

    def commit(self, ctrl: np.ndarray) -> np.ndarray:
        """Remember ``ctrl`` as the expert's command and return it as an action."""
        self._last = ctrl.copy()
        return self.env.action_for_ctrl(ctrl)

    def _a(self, name: str) -> int:
        return self.names.index(name)

    def finger_ctrl(self, ctrl: np.ndarray, j2: float, j1: float, j0: float, thumb: tuple = (0, 0, 0, 0, 0)) -> None:
        for f in _FINGERS4:
            ctrl[self._a(f"A_{f}J2")] = j2
            ctrl[self._a(f"A_{f}J1")] = j1
            ctrl[self._a(f"A_{f}J0")] = j0
        for j, v in zip(("THJ4", "THJ3", "THJ2", "THJ1", "THJ0"), thumb):
            ctrl[self._a(f"A_{j}")] = v

    def palm_origin(self) -> np.ndarray:
        """Palm position the base at q = 0 would give (constant while the hand does not rotate)."""
        d = self.env.data
        q = d.qpos[self.env._hand_qadr[:3]]
        return d.body("palm").xpos - _world_from_base(q)

    def base_for(self, point_target: np.ndarray, palm_offset: np.ndarray) -> np.ndarray:
        """Base slide targets that put the palm point ``palm + palm_offset`` at ``point_target``."""
        return _base_from_world(point_target - palm_offset - self.p0)


class BucketExpert(_Scripted):
    """Swing-up hook: curl the fingers into a hook, lower it beyond the bail lying on the rim, move
    in so the fingertips pass under the wire, pull the wire along its arc to part-upright (still
    leaning away from the hand), then lift while moving part of the way over the bail's hinge line;
    the bucket swings under the hand and hangs with its bail upright.

    Why this shape (each from a failure seen while tuning):
    - the hook opens towards the hand, so the wire must keep leaning away from the hand: pulled all
      the way upright it ran on past the fingertips and dropped over the other side;
    - the plan lives in the bucket frame measured when the hook goes down (then frozen): targets
      that followed the live bucket pose dragged the bucket along once the hook pulled on it;
    - the pull follows the arc slightly inside it (no tension on the hinge, which tipped the
      bucket) and never leads the measured bail angle by more than ``lead``.
    - the hook goes down 4.5-5.5 cm beyond the wire: at 3-4 cm the fingertips cleared it by about
      1 cm, and a policy that places the hook 1-2 cm short (experiments/diag_bucket_stages.py) came down
      on the wire instead of beyond it.
    The hook's hollow (where the wire should sit) is the palm-fixed point HOLLOW.
    """

    RESET_DRAWS = 9

    HOLLOW = np.array([-0.011, 0.12, -0.024])  # palm -> inside of the curled fingers, world frame, hand unrotated
    TUCK = (-1.0, 0.0, -0.26, 0.52, 0.0)  # thumb THJ4..THJ0: tip raised above the palm, clear of the bail
    OUT = (0.045, 0.055)  # how far beyond the bar the hook goes down [m], drawn per episode (6-7 cm: fewer lifts kept)

    def reset(self) -> None:
        r = self.rng
        self.t = 0
        self.p0 = self.palm_origin()
        env = self.env
        self.params = env.params[env.instance_index]
        self.dx = r.uniform(-0.012, 0.012)  # grasp point along the bar
        self.out = r.uniform(*self.OUT)  # how far beyond the bar the hook goes down
        self.above = r.uniform(0.05, 0.09)
        self.lift = r.uniform(0.22, 0.28)
        scale = r.uniform(0.85, 1.15)
        # phase ends (control steps): approach, descend, hook in, pull up, lift; then hold
        durations = np.array([45, 25, 20, 90, 70]) * scale
        self.ends = np.cumsum(durations).astype(int)
        self.start_base = env.data.qpos[env._hand_qadr[:3]].copy()
        self.phi_end = r.uniform(-0.5, -0.35)  # pull to part-upright, the bail still leaning away from the hand
        self.slack = r.uniform(-0.003, 0.0)  # follow the arc up to 3 mm inside it: no tension on the hinge
        self.lead = r.uniform(0.15, 0.25)  # the hook leads the measured bail angle by at most this [rad]
        self.over = r.uniform(0.3, 0.6)  # fraction of the way to the hinge line the hook moves while lifting
        self.phi = BAIL_LYING
        self.lift_from = None
        self.freeze()  # self.frame: (hinge position, bucket rotation)

    def freeze(self) -> None:
        """Freeze the bucket frame (hinge position, bucket rotation) at this step into ``self.frame``."""
        d = self.env.data
        bail = d.body("bail")
        q = d.qpos[self.env._inst.object_qadr]
        cq, sq = np.cos(q), np.sin(q)
        rot_q = np.array([[1, 0, 0], [0, cq, -sq], [0, sq, cq]])
        # bail frame at q = 0 is the bucket frame: strip the current hinge rotation
        self.frame = (bail.xpos.copy(), bail.xmat.reshape(3, 3) @ rot_q.T)

    def _apex(self, phi: float, slack: float = 0.0) -> np.ndarray:
        """World position of the bail's grasp point at hinge angle ``phi`` (frozen bucket frame),
        pushed ``slack`` further out from the hinge axis."""
        pivot, rot = self.frame
        h = bail_points(self.params)[:, 2].max() + slack
        c, s = np.cos(phi), np.sin(phi)
        return pivot + rot @ np.array([self.dx, -s * h, c * h])

    def lying_and_outward(self) -> tuple[np.ndarray, np.ndarray]:
        """The grasp point of the bail lying on the rim (frozen bucket frame) and the horizontal unit
        vector pointing away from the bucket there (roughly the bail's outward direction)."""
        lying = self._apex(BAIL_LYING)
        outward = lying - self._apex(BAIL_LYING + 0.3)
        outward[2] = 0.0
        outward /= np.linalg.norm(outward) + 1e-9
        return lying, outward

    def act(self, obs: dict) -> np.ndarray:
        env, t, e = self.env, self.t, self.ends
        self.t += 1
        ctrl = self.command(t)
        # hook posture throughout (curled while approaching, from the first steps)
        curl = _smooth(t / 20)
        # thumb tucked under the palm, clear of the bail's arms
        self.finger_ctrl(ctrl, 0.35 * curl, 1.5 * curl, 1.35 * curl, thumb=tuple(curl * np.array(self.TUCK)))
        if t <= e[1]:
            self.freeze()  # track the bucket's pose while approaching; frozen from when the hook goes in
        lying, outward = self.lying_and_outward()
        beyond = lying + self.out * outward
        if t < e[0]:
            s = _smooth(t / e[0])
            goal = self.base_for(beyond + (0, 0, self.above), self.HOLLOW)
            base = (1 - s) * self.start_base + s * goal
        elif t < e[1]:
            s = _smooth((t - e[0]) / (e[1] - e[0]))
            target = beyond + (0, 0, self.above * (1 - s) - 0.008 * s)
            base = self.base_for(target, self.HOLLOW)
        elif t < e[2]:
            s = _smooth((t - e[1]) / (e[2] - e[1]))
            target = (1 - s) * (beyond + (0, 0, -0.008)) + s * (lying + (0, 0, -0.004))
            base = self.base_for(target, self.HOLLOW)
        elif t < e[3]:
            s = _smooth((t - e[2]) / (e[3] - e[2]))
            q = float(env.data.qpos[env._inst.object_qadr])
            # advance along the arc, but never more than `lead` ahead of where the bail really is
            self.phi = min(BAIL_LYING + s * (self.phi_end - BAIL_LYING), max(self.phi, q + self.lead))
            base = self.base_for(self._apex(self.phi, self.slack) + (0, 0, -0.004), self.HOLLOW)
        else:
            s = _smooth((t - e[3]) / (e[4] - e[3]))
            if self.lift_from is None:
                self.lift_from = self._apex(self.phi, self.slack) + (0, 0, -0.004)
                self.lift_to = (1 - self.over) * self.lift_from + self.over * self._apex(0.0) + (0, 0, self.lift)
            sh = _smooth(2 * (t - e[3]) / (e[4] - e[3]))  # over the hinge line first, then up
            goal = (1 - sh) * self.lift_from + sh * self.lift_to
            goal[2] = (1 - s) * self.lift_from[2] + s * self.lift_to[2]
            base = self.base_for(goal, self.HOLLOW)
        ctrl[:3] = base
        ctrl[3:6] = 0.0
        return self.commit(ctrl)


def _lerp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    return (1 - s) * np.asarray(a) + s * np.asarray(b)


# How far the fingertips go in under the lid's front edge [m]. The laptop's go 3.5-4.5 cm, deep enough
# that a policy 1-2 cm short still lifts the lid: at 2-3 cm a policy's shallower insertion let the edge
# slip off the fingertips as the lid rose (experiments/diag_lid_stages.py, docs/training.md).
LID_INSERT = {"laptop": (0.035, 0.045), "toilet": (0.02, 0.03)}


class LidExpert(_Scripted):
    """Laptop and toilet: slide straight fingertips under the lid's front edge, sweep them along the
    lid's arc about its hinge up to a seeded final angle, then draw the hand back."""

    RESET_DRAWS = 5

    def reset(self) -> None:
        r, env = self.rng, self.env
        self.t = 0
        self.p0 = self.palm_origin()
        self.params = env.params[env.instance_index]
        self.dx = r.uniform(-0.04, 0.04)  # where along the front edge the fingers go in
        self.insert = r.uniform(*LID_INSERT[env.task])
        self.theta_end = r.uniform(1.3, 1.5)
        self.clear = r.uniform(0.009, 0.012)  # fingertip height above the base top
        scale = r.uniform(0.85, 1.15)
        self.ends = np.cumsum(np.array([45, 25, 20, 80, 20]) * scale).astype(int)
        self.start_base = env.data.qpos[env._hand_qadr[:3]].copy()

    def _tip_offset(self) -> np.ndarray:
        d = self.env.data
        return d.site("S_mftip").xpos - d.body("palm").xpos

    def act(self, obs: dict) -> np.ndarray:
        env, t, e, p = self.env, self.t, self.ends, self.params
        self.t += 1
        d = env.data
        ctrl = self.command(t)
        self.finger_ctrl(ctrl, 0.0, 0.0, 0.0, thumb=(0.0, 0.0, 0.0, 0.0, 0.0))
        lid = d.body("lid")
        rot = lid.xmat.reshape(3, 3)
        q = d.qpos[env._inst.object_qadr]
        c, s_ = np.cos(q), np.sin(q)
        base_rot = rot @ np.array([[1, 0, 0], [0, c, s_], [0, -s_, c]]).T  # the object's frame (lid closed)
        pivot = lid.xpos
        lid_d = p.depth + p.overhang
        top = pivot[2]  # base top height

        def arc(theta: float, radius: float) -> np.ndarray:
            return pivot + base_rot @ np.array([self.dx, -radius * np.cos(theta), radius * np.sin(theta)])

        front = pivot + base_rot @ np.array([self.dx, -lid_d, 0.0])
        off = self._tip_offset()
        radius = lid_d - self.insert
        if t < e[0]:
            goal = front + (0, -0.05, 0.06)
            base = _lerp(self.start_base, self.base_for(goal, off), _smooth(t / e[0]))
        elif t < e[1]:
            sm = _smooth((t - e[0]) / (e[1] - e[0]))
            goal = _lerp(front + (0, -0.05, 0.06), front + (0, -0.04, 0.0), sm)
            goal[2] = _lerp(top + 0.06, top + self.clear, sm)
            base = self.base_for(goal, off)
        elif t < e[2]:
            sm = _smooth((t - e[1]) / (e[2] - e[1]))
            goal = _lerp(front + (0, -0.04, 0.0), arc(0.0, radius), sm)
            goal[2] = top + self.clear
            base = self.base_for(goal, off)
        elif t < e[3]:
            sm = _smooth((t - e[2]) / (e[3] - e[2]))
            goal = arc(sm * self.theta_end, radius)
            goal[2] = max(goal[2], top + self.clear)
            base = self.base_for(goal, off)
        else:
            sm = _smooth((t - e[3]) / (e[4] - e[3]))
            goal = arc(self.theta_end, radius) + (0, -0.08 * sm, 0.0)
            base = self.base_for(goal, off)
        ctrl[:3] = base
        ctrl[3:6] = 0.0
        return self.commit(ctrl)


class FaucetExpert(_Scripted):
    """Faucet: fingers bent down at the knuckles like a paddle, lowered beside the lever (on its -x
    side), then swept around the hinge axis so the little-finger side pushes the lever round."""

    RESET_DRAWS = 4

    def reset(self) -> None:
        r, env = self.rng, self.env
        self.t = 0
        self.p0 = self.palm_origin()
        self.params = env.params[env.instance_index]
        self.frac = r.uniform(0.7, 0.85)  # contact point along the lever
        self.theta_end = r.uniform(1.05, 1.25)
        self.lead = r.uniform(0.012, 0.018)
        scale = r.uniform(0.85, 1.15)
        self.ends = np.cumsum(np.array([45, 25, 90, 20]) * scale).astype(int)
        self.start_base = env.data.qpos[env._hand_qadr[:3]].copy()

    def act(self, obs: dict) -> np.ndarray:
        env, t, e, p = self.env, self.t, self.ends, self.params
        self.t += 1
        d = env.data
        ctrl = self.command(t)
        bend = _smooth(t / 20)
        self.finger_ctrl(ctrl, 1.0 * bend, 0.0, 0.0, thumb=(0.0, 0.0, 0.0, 0.0, 0.0))
        lever = d.body("lever")
        axis_pos = lever.xpos
        q = d.qpos[env._inst.object_qadr]
        yaw0 = np.arctan2(lever.xmat.reshape(3, 3)[1, 0], lever.xmat.reshape(3, 3)[0, 0]) - q  # object yaw
        z = axis_pos[2] + 0.025
        radius = self.frac * p.lever_length
        side = p.lever_radius + 0.009 - self.lead  # aim a little into the lever: the stiff base pushes it

        def push_point(theta: float) -> np.ndarray:
            a = yaw0 + theta
            u = np.array([np.sin(a), -np.cos(a), 0.0])  # along the lever
            n = np.array([np.cos(a), np.sin(a), 0.0])  # push direction
            return axis_pos + radius * u - side * n + (0, 0, z - axis_pos[2])

        # the contact point: the little finger's tip region (the +x-most finger)
        off = d.site("S_lftip").xpos - d.body("palm").xpos + np.array([0.0, -0.012, 0.0])
        start = push_point(-0.35)
        if t < e[0]:
            base = _lerp(self.start_base, self.base_for(start + (0, 0, 0.06), off), _smooth(t / e[0]))
        elif t < e[1]:
            sm = _smooth((t - e[0]) / (e[1] - e[0]))
            base = self.base_for(start + (0, 0, 0.06 * (1 - sm)), off)
        elif t < e[2]:
            sm = _smooth((t - e[1]) / (e[2] - e[1]))
            base = self.base_for(push_point(-0.35 + sm * (self.theta_end + 0.35)), off)
        else:
            sm = _smooth((t - e[2]) / (e[3] - e[2]))
            base = self.base_for(push_point(self.theta_end) + (0, -0.04 * sm, 0.05 * sm), off)
        ctrl[:3] = base
        ctrl[3:6] = 0.0
        return self.commit(ctrl)


_EXPERTS = {"bucket": BucketExpert, "laptop": LidExpert, "toilet": LidExpert, "faucet": FaucetExpert}


def make_dexart_expert(env, seed: int):
    """The scripted expert of a DexArtEnv (or a wrapper of one), seeded."""
    task = env.unwrapped.task
    if task not in _EXPERTS:
        raise ValueError(f"no scripted expert for dexart task {task!r} yet; have {sorted(_EXPERTS)}")
    return _EXPERTS[task](env, seed)
