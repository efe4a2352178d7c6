"""A scripted expert for ``adroit-door``: reach the handle, grip it, turn it, pull the door open.

Why: Adroit's own demonstrations are human teleoperation data that cannot be downloaded here,
so the door gets a scripted expert of ours. It reads privileged state (handle, latch and hinge
poses) from the simulator and drives the hand through the env's normal action interface.

How it moves the hand: the four arm joints (ARTz slides along world +y, ARRx pitches about
world -x, ARRy yaws about world +z, ARRz rolls about world +y) get their targets from damped
least-squares inverse kinematics of the ``S_grasp`` site (the spot between palm and fingers)
for a Cartesian target plus a roll target for ARRz, solved on a scratch copy of the state.
Adroit's arm actuators are compliant (force = 500 ctrl - 200 q), so the command adds gravity
compensation: ctrl = (200 q_des + qfrc_bias) / 500 holds q_des at rest.

Phases (targets are computed from the handle's current pose, so they follow a moving handle):

1. ``reach``: above the handle bar, fingers open.
2. ``descend``: onto the bar.
3. ``grip``: curl the fingers and thumb around the bar.
4. ``turn``: sweep the grip point down the lever's arc about the latch axis (rolling the hand
   with it) until the latch passes ``LATCH_OPEN`` rad (the bolt clears the frame near 1.1 rad).
5. ``pull``: move the grip point along the door's arc about its hinge, a little ahead of the
   door's current angle, until the env reports success (hinge >= 1.35 rad).

Seeded variety: each episode draws small offsets of the grip point along the bar and of the
approach height, so demonstrations are not identical for identical layouts.

Status (measured on seeds 0-7): reach, grip and the latch turn work in every episode; the pull
opens the door to ~1.1 rad in about half of them and then stalls where the arm's yaw joint
(ARRy, +-0.75 rad) and the wrist run out of range, short of the 1.35 rad success line. So the
80% target is not met yet (0/8); a different pull (e.g. re-grip further along the bar, or push
the door's edge once it is ajar) is the next thing to try.
"""
from __future__ import annotations

import mujoco
import numpy as np

LATCH_OPEN = 1.25  # rad: the door is pulled once the latch has turned this far
PULL_AHEAD = 0.4  # rad: the pull target leads the door's angle by this much
UNROLL_TO = 1.0  # fraction of the turn roll kept once the door is ajar
WRIST_WEIGHT = 0.3  # in the pull the wrist helps where the arm runs out of range
ROLL_LEAD = 0.3  # rad: the hand rolls this much further than the latch should turn
ARM_JOINTS = ("ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
GRIP_LOCAL = np.array([0.12, -0.15, 0.0])  # grip point on the bar, in the latch body's frame

# Finger postures as actuator targets (rad); names are Adroit's actuators.
OPEN_HAND: dict[str, float] = {}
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

    def __init__(self, env, seed: int = 0) -> None:
        u = env.unwrapped
        if getattr(u, "task", None) != "door":
            raise TypeError(f"DoorExpert needs koopmanflow's adroit-door env; got {type(u).__name__}")
        self.env = u
        sim = u.sim
        m = sim.model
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
        self._ik_weights = np.array([1.0, 1.0, 1.0, 1.0, WRIST_WEIGHT, WRIST_WEIGHT])
        self._ik_weights_arm = np.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])  # wrist held until the pull
        self.reset()

    # -- geometry from the simulator ----------------------------------------------------
    def _latch(self) -> float:
        d = self.env.sim.data
        return float(d.qpos[self.env.sim.model.jnt_qposadr[self._latch_j]])

    def _hinge(self) -> float:
        d = self.env.sim.data
        return float(d.qpos[self.env.sim.model.jnt_qposadr[self._hinge_j]])

    def _grip_point(self) -> np.ndarray:
        d = self.env.sim.data
        return d.xpos[self._latch_b] + d.xmat[self._latch_b].reshape(3, 3) @ self.grip_local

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

    def _solve_ik(self, target: np.ndarray, roll: float, iters: int = 8) -> np.ndarray:
        """Arm joint positions putting ``S_grasp`` at ``target`` with ARRz at ``roll``.

        Damped least squares on a scratch copy of the state (kinematics only), warm-started
        from the previous solution; the result is clipped to the joint ranges.
        """
        sim = self.env.sim
        m, d, s = sim.model, sim.data, self._scratch
        s.qpos[:] = d.qpos
        q = self.q_cmd.copy()
        if self.phase != "pull":  # the wrist is not commanded yet: plan with where it really is
            q[4:] = d.qpos[self._arm_qadr[4:]]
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
            # the wrist is cheap to leave where it is: weight its motion down (W^-1 scaling)
            W = np.diag(self._ik_weights if self.phase == "pull" else self._ik_weights_arm)
            dq = W @ J.T @ np.linalg.solve(J @ W @ J.T + 1e-4 * np.eye(4), err)
            q = np.clip(q + dq, self._arm_lo, self._arm_hi)
        self.q_cmd = q
        return q

    def _next_phase(self, name: str) -> None:
        self.phase, self.t_phase = name, 0

    def act(self, obs: dict) -> np.ndarray:
        sim = self.env.sim
        m, d = sim.model, sim.data
        grasp = d.site_xpos[sim.grasp_site_id].copy()
        bar = self._grip_point()
        latch, hinge = self._latch(), self._hinge()
        roll = 0.0  # the hand stays palm-down until the turn
        self.t_phase += 1

        if self.phase == "reach":
            target = bar + np.array([0.0, -0.01, self.above])
            if np.linalg.norm(target - grasp) < 0.02 or self.t_phase > 45:
                self._next_phase("descend")
        elif self.phase == "descend":
            target = bar + np.array([0.0, -0.01, 0.01])
            if np.linalg.norm(target - grasp) < 0.015 or self.t_phase > 15:
                self._next_phase("grip")
        elif self.phase == "grip":
            target = bar + np.array([0.0, -0.01, 0.01])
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
        else:  # pull
            anchor = d.xanchor[self._hinge_j]
            axis = d.xaxis[self._hinge_j]
            target = _rotate(bar, anchor, axis, PULL_AHEAD) + np.array([0, -0.01, 0.01])
            # once the bolt has cleared the frame, roll back towards palm-down: the lever turns
            # back up with the hand, and a horizontal bar is easier to keep hold of while pulling
            roll = (self.latch_goal + ROLL_LEAD) * float(np.clip(1.0 - (hinge - 0.15) / 0.3, UNROLL_TO, 1.0))

        q_des = self._solve_ik(target, roll)
        ctrl = sim.act_mean.copy()
        # Adroit's arm actuators: force = 500 ctrl - 200 q. Holding q_des against gravity needs
        # 500 ctrl = 200 q_des + qfrc_bias (bias = gravity + Coriolis at the current state).
        bias = d.qfrc_bias[self._arm_dof]
        for i, a in enumerate(("A_ARTz", "A_ARRx", "A_ARRy", "A_ARRz")):
            ctrl[self._act[a]] = (200.0 * q_des[i] + bias[i]) / 500.0
        # wrist actuators are position servos with kp = 10 (force = 10 ctrl - 10 q)
        # (until the pull the wrist is left compliant at 0: a stiff wrist loses the lever in the turn)
        comp = 1.0 if self.phase == "pull" else 0.0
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
