"""A scripted expert for ``adroit-door``: grip and turn the lever, pull the door ajar, push it open.

Why: Adroit's own demonstrations are human teleoperation data that cannot be downloaded here,
so the door gets a scripted expert of ours. It reads privileged state (handle, latch and hinge
poses) from the simulator and drives the hand through the env's normal action interface.

How it moves the hand: the four arm joints (ARTz slides along world +y, ARRx pitches about
world -x, ARRy yaws about world +z, ARRz rolls about world +y) get their targets from damped
least-squares inverse kinematics of the ``S_grasp`` site (the spot between palm and fingers)
for a Cartesian target plus a roll target for ARRz, solved on a scratch copy of the state.
Adroit's arm actuators are compliant (force = 500 ctrl - 200 q); the command adds gravity
compensation and a stiffer virtual PD: 500 ctrl = 200 q + kp (q_des - q) - kd qdot + qfrc_bias.

Why the door is pushed at the end: pulling the lever cannot open the door past ~1.25 rad. The
door swings towards the robot, and beyond that angle its front face (where the lever is) turns
away from the arm's base: the lever ends up at x ~ 0.42 m while the grip site reaches at most
~0.38 m (ARRy and the wrist at their limits). The door's back face stays within easy reach, so
the hand lets go of the lever at ``SWITCH`` rad, goes round the door's free edge, and pushes the
back face along the door's arc.

Phases (targets are computed from the handle's / door's current pose, so they follow them):

1. ``reach``: above the handle bar, fingers open, the palm held level by the wrist.
2. ``descend``: onto the bar.
3. ``grip``: curl the fingers and thumb around the bar.
4. ``turn``: sweep the grip point down the lever's arc about the latch axis (rolling the hand
   with it) until the latch passes ``LATCH_OPEN`` rad (the bolt clears the frame near 1.1 rad).
5. ``pull``: move the grip point along the door's arc about its hinge, a little ahead of the
   door's current angle, until the hinge passes ``SWITCH``.
6. ``release``: open the hand where it is, then back off the lever (the door coasts on).
7. ``around``: straight back towards the robot until the fingers are clear of the free edge,
   then sideways past it, rolling the palm to face +x once the hand is clear of the lever.
8. ``behind``: forward to just behind the door's back face.
9. ``push``: push the back face ``T_PUSH`` m from the hinge towards an angle ``LEAD`` rad ahead
   of the door's, until the env reports success (hinge >= 1.35 rad).

Seeded variety: each episode draws small offsets of the grip point along the bar and of the
approach height, so demonstrations are not identical for identical layouts.

Measured (experiments/adroit_door_expert.py, results/experiments/adroit_door_expert.json): see docs/envs.md; about
95% success within the env's 200-step horizon, most episodes succeed after 125-190 steps.
"""
from __future__ import annotations

import mujoco
import numpy as np

LATCH_OPEN = 1.25  # rad: the door is pulled once the latch has turned this far
PULL_AHEAD = 0.4  # rad: the pull target leads the door's angle by this much
WRIST_WEIGHT = 0.3  # in the pull the wrist helps where the arm runs out of range
ROLL_LEAD = 0.3  # rad: the hand rolls this much further than the latch should turn
SWITCH = 0.85  # rad: hinge angle at which the hand lets go of the lever
PUSH_ROLL = -1.0  # ARRz for the push: the palm faces +x (and a little down), towards the back face
HALF_DOOR = 0.56  # m: hinge axis to the outer surface of the door's free edge
T_PUSH = 0.45  # m: the push point's distance from the hinge along the door
H_TOUCH = 0.06  # m: S_grasp behind the door's mid-plane when the palm just touches the back face
H_PUSH = 0.0  # m: push target behind the mid-plane (inside the door: the palm presses)
LEAD = 0.25  # rad: the push target leads the door's angle by this much
SIDE = 0.10  # m: S_grasp passes the free edge this far on its -x side ...
BELOW = 0.20  # m: ... and this far below it in y (the fingers reach ~0.13 m past S_grasp)
REL_OPEN = 4  # steps: the hand opens in place before backing off the lever
REL_BACK = 4  # steps: then backs off RETREAT m towards the robot
RETREAT = 0.1
ROLL_CLEAR = 0.12  # m: the palm starts to roll once S_grasp is this far from the grip point
ARM_JOINTS = ("ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
GRIP_LOCAL = np.array([0.12, -0.15, 0.0])  # grip point on the bar, in the latch body's frame
# virtual PD gains (kp, kd) of the arm joints per stage of the task
GAINS = {"early": (400.0, 10.0), "pull": (600.0, 20.0), "late": (200.0, 0.0)}
EARLY = ("reach", "descend", "grip", "turn")
LEVEL = ("reach", "descend", "grip")  # phases in which the wrist keeps the palm level

# Finger postures as actuator targets (rad); names are Adroit's actuators.
CLOSED_HAND: dict[str, float] = {
    **{f"A_{f}J2": 1.3 for f in ("FF", "MF", "RF", "LF")},
    **{f"A_{f}J1": 1.3 for f in ("FF", "MF", "RF", "LF")},
    **{f"A_{f}J0": 1.0 for f in ("FF", "MF", "RF", "LF")},
    "A_THJ4": 0.8, "A_THJ3": 1.2, "A_THJ1": 0.3, "A_THJ0": -0.8,
}


def _rotate(p: np.ndarray, pivot: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotate point ``p`` about the line through ``pivot`` along unit ``axis`` by ``angle``."""
    v = p - pivot
    k = axis / np.linalg.norm(axis)
    c, s = np.cos(angle), np.sin(angle)
    return pivot + v * c + np.cross(k, v) * s + k * np.dot(k, v) * (1 - c)


class DoorExpert:
    """Scripted door opener for a koopmanflow ``AdroitEnv("door")`` (see the module docstring)."""

    RESET_DRAWS = 2  # uniform draws per reset (and none per act): see ``skip``

    def skip(self, n: int) -> None:
        """Advance the generator as ``n`` resets would, without touching the env (kf-collect --workers)."""
        if n > 0:
            self.rng.uniform(size=n * self.RESET_DRAWS)

    def __init__(self, env, seed: int = 0) -> None:
        u = env.unwrapped
        if getattr(u, "task", None) != "door":
            raise TypeError(f"DoorExpert needs koopmanflow's adroit-door env; got {type(u).__name__}")
        self.env = u
        m = u.sim.model
        self.rng = np.random.default_rng(seed)
        self._arm_j = [m.joint(n).id for n in ARM_JOINTS]
        self._arm_dof = np.array([m.jnt_dofadr[j] for j in self._arm_j])
        self._arm_qadr = np.array([m.jnt_qposadr[j] for j in self._arm_j])
        self._arm_lo = m.jnt_range[self._arm_j, 0].copy()
        self._arm_hi = m.jnt_range[self._arm_j, 1].copy()
        self._latch_j = m.joint("latch").id
        self._hinge_j = m.joint("door_hinge").id
        self._latch_b = m.body("latch").id
        self._act = {m.actuator(i).name: i for i in range(m.nu)}
        self._jac = np.zeros((3, m.nv))
        self._scratch = mujoco.MjData(m)
        self.reset()

    # -- geometry from the simulator ----------------------------------------------------
    def _latch(self) -> float:
        d = self.env.sim.data
        return float(d.qpos[self.env.sim.model.jnt_qposadr[self._latch_j]])

    def hinge(self) -> float:
        """The door hinge angle [rad]."""
        d = self.env.sim.data
        return float(d.qpos[self.env.sim.model.jnt_qposadr[self._hinge_j]])

    def _grip_point(self) -> np.ndarray:
        d = self.env.sim.data
        return d.xpos[self._latch_b] + d.xmat[self._latch_b].reshape(3, 3) @ self.grip_local

    def _door_point(self, t: float, h: float, angle: float) -> np.ndarray:
        """World point ``t`` m from the hinge along the door and ``h`` m behind its mid-plane,
        were the door at ``angle`` rad; at the height the hand had when it let go of the lever."""
        anchor = self.env.sim.data.xanchor[self._hinge_j]
        along = np.array([-np.cos(angle), -np.sin(angle), 0.0])  # hinge -> free edge
        back = np.array([-np.sin(angle), np.cos(angle), 0.0])  # the back face's outward normal
        p = anchor + t * along + h * back
        p[2] = self.z
        return p

    # -- protocol ----------------------------------------------------------------------
    def reset(self) -> None:
        sim = self.env.sim
        self.q_cmd = sim.data.qpos[self._arm_qadr].copy()
        self.phase = "reach"
        self.t_phase = 0
        self.grip_local = GRIP_LOCAL + np.array([self.rng.uniform(-0.02, 0.02), 0.0, 0.0])
        self.above = self.rng.uniform(0.05, 0.08)
        self.fingers = 0.0  # 0 open .. 1 closed
        self.latch_goal = 0.0
        self.pull_roll = 0.0  # ARRz while pulling, kept while letting go
        self.z = 0.0  # height of the hand when it let go of the lever
        self.release_from = np.zeros(3)
        self.backed = False  # "around": done backing off towards the robot
        self.k_roll = 0.0  # "around": progress of the roll from the pull pose to PUSH_ROLL

    def _solve_ik(self, target: np.ndarray, roll: float, wrist: float, iters: int = 8) -> np.ndarray:
        """Arm joint positions putting ``S_grasp`` at ``target`` with ARRz at ``roll``.

        Damped least squares on a scratch copy of the state (kinematics only), warm-started
        from the previous solution; the result is clipped to the joint ranges. ``wrist`` weights
        the wrist joints' share of the motion (0: the wrist stays where it is; in the LEVEL
        phases it cancels the arm's pitch instead, so the palm stays level).
        """
        sim = self.env.sim
        m, d, s = sim.model, sim.data, self._scratch
        s.qpos[:] = d.qpos
        q = self.q_cmd.copy()
        level = self.phase in LEVEL
        if wrist == 0.0:
            q[4:] = d.qpos[self._arm_qadr[4:]]
        if level:
            q[4], q[5] = 0.0, -q[1]
        W = np.diag([1.0, 1.0, 1.0, 1.0, wrist, wrist])  # motion weights (W^-1 scaling)
        for _ in range(iters):
            s.qpos[self._arm_qadr] = q
            mujoco.mj_kinematics(m, s)
            mujoco.mj_comPos(m, s)
            mujoco.mj_jacSite(m, s, self._jac, None, sim.grasp_site_id)
            J = np.zeros((4, len(q)))
            J[:3] = self._jac[:, self._arm_dof]
            J[3, 3] = 1.0
            err = np.concatenate([target - s.site_xpos[sim.grasp_site_id], [roll - q[3]]])
            if np.linalg.norm(err) < 1e-4:
                break
            dq = W @ J.T @ np.linalg.solve(J @ W @ J.T + 1e-4 * np.eye(4), err)
            q = np.clip(q + dq, self._arm_lo, self._arm_hi)
            if level:
                q[4], q[5] = 0.0, float(np.clip(-q[1], self._arm_lo[5], self._arm_hi[5]))
        self.q_cmd = q
        return q

    def _next_phase(self, name: str) -> None:
        self.phase, self.t_phase = name, 0

    def _target(self, grasp: np.ndarray) -> tuple[np.ndarray, float, float]:
        """This step's (S_grasp target, ARRz target, wrist weight); advances the phase."""
        d = self.env.sim.data
        bar = self._grip_point()
        latch, hinge = self._latch(), self.hinge()
        roll, wrist = 0.0, 0.0  # palm down, wrist not used, unless a phase says otherwise

        if self.phase == "reach":
            target = bar + np.array([0.0, -0.01, self.above])
            if np.linalg.norm(target - grasp) < 0.02 or self.t_phase > 45:
                self._next_phase("descend")
        elif self.phase == "descend":
            target = bar.copy()
            if np.linalg.norm(target - grasp) < 0.015 or self.t_phase > 15:
                self._next_phase("grip")
        elif self.phase == "grip":
            target = bar.copy()
            self.fingers = min(1.0, self.fingers + 0.15)
            if self.t_phase > 10:
                self._next_phase("turn")
                self.latch_goal = latch
        elif self.phase == "turn":
            self.latch_goal = min(LATCH_OPEN + 0.3, self.latch_goal + 0.06)
            axis = d.xmat[self._latch_b].reshape(3, 3)[:, 1]
            target = _rotate(bar, d.xpos[self._latch_b], axis, self.latch_goal - latch) + np.array([0, -0.01, 0.01])
            roll = self.latch_goal + ROLL_LEAD  # the grip gives a little: roll a bit further
            if latch >= LATCH_OPEN:
                self._next_phase("pull")
        if self.phase == "pull":
            target = _rotate(bar, d.xanchor[self._hinge_j], d.xaxis[self._hinge_j], PULL_AHEAD)
            target = target + np.array([0, -0.01, 0.01])
            roll = self.latch_goal + ROLL_LEAD
            wrist = WRIST_WEIGHT
            self.pull_roll, self.z, self.release_from = roll, grasp[2], grasp.copy()
            if hinge > SWITCH:
                self._next_phase("release")
        if self.phase == "release":
            self.fingers = max(0.0, self.fingers - 0.3)
            back = float(np.clip((self.t_phase - REL_OPEN) / REL_BACK, 0.0, 1.0))
            target = self.release_from + np.array([0.0, -RETREAT * back, 0.0])
            roll = self.pull_roll
            if self.t_phase >= REL_OPEN + REL_BACK:
                self._next_phase("around")
                self.backed, self.k_roll = False, 0.0
        elif self.phase == "around":
            edge = self._door_point(HALF_DOOR - 0.05, 0.0, hinge)
            target = edge + np.array([-SIDE, -BELOW, 0.0])
            if not self.backed:  # first straight back, so the open fingers slide off the lever
                target = np.array([self.release_from[0], edge[1] - BELOW, self.z])
                if grasp[1] < edge[1] - BELOW + 0.1 or self.t_phase > 12:
                    self.backed = True
            # roll only once clear of the lever: a rolling thumb would knock the door shut
            clear = np.linalg.norm(grasp - bar) - ROLL_CLEAR
            self.k_roll = max(self.k_roll, float(np.clip(clear / 0.08, 0.0, 1.0)))
            roll = (1 - self.k_roll) * self.pull_roll + self.k_roll * PUSH_ROLL
            if grasp[0] < edge[0] - SIDE + 0.05 or self.t_phase > 25:
                self._next_phase("behind")
        elif self.phase == "behind":
            target = self._door_point(T_PUSH, H_TOUCH + 0.04, hinge - 0.1)
            roll = PUSH_ROLL
            if np.linalg.norm(target[:2] - grasp[:2]) < 0.07 or self.t_phase > 12:
                self._next_phase("push")
        elif self.phase == "push":
            target = self._door_point(T_PUSH, H_PUSH, min(hinge + LEAD, 1.57))
            roll = PUSH_ROLL
        return target, roll, wrist

    def act(self, obs: dict) -> np.ndarray:
        sim = self.env.sim
        m, d = sim.model, sim.data
        self.t_phase += 1
        target, roll, wrist = self._target(d.site_xpos[sim.grasp_site_id].copy())
        q_des = self._solve_ik(target, roll, wrist)

        ctrl = sim.act_mean.copy()
        # Adroit's arm actuators: force = 500 ctrl - 200 q. Holding q_des against gravity needs
        # 500 ctrl = 200 q_des + qfrc_bias; a virtual PD (kp, kd) makes the arm quicker.
        bias = d.qfrc_bias[self._arm_dof]
        q, qd = d.qpos[self._arm_qadr], d.qvel[self._arm_dof]
        kp, kd = GAINS["early" if self.phase in EARLY else "pull" if self.phase == "pull" else "late"]
        for i, a in enumerate(("A_ARTz", "A_ARRx", "A_ARRy", "A_ARRz")):
            ctrl[self._act[a]] = (200.0 * q[i] + kp * (q_des[i] - q[i]) - kd * qd[i] + bias[i]) / 500.0
        # wrist actuators are position servos with kp = 10 (force = 10 ctrl - 10 q); in the turn
        # the wrist is left compliant where it is (a stiff wrist loses the lever)
        comp = 0.0 if self.phase == "turn" else 1.0
        ctrl[self._act["A_WRJ1"]] = q_des[4] + comp * bias[4] / 10.0
        ctrl[self._act["A_WRJ0"]] = q_des[5] + comp * bias[5] / 10.0
        for name, i in self._act.items():
            if name.startswith("A_AR") or name.startswith("A_WR"):
                continue
            lo, hi = m.actuator_ctrlrange[i]
            closed = CLOSED_HAND.get(name, float(np.clip(0.0, lo, hi)))
            ctrl[i] = self.fingers * closed + (1 - self.fingers) * float(np.clip(0.0, lo, hi))
        a = (ctrl - sim.act_mean) / sim.act_rng
        return np.clip(a, -1.0, 1.0).astype(np.float32)
