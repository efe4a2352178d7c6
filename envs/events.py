"""Contact, grasp and release onsets from MuJoCo's contact list (the contract's ``info["events"]``).

Why: the paper correlates the variant energy v_var with visual/contact events; every env reports
the steps where they begin. Definitions, shared by the MetaWorld and Adroit wrappers:

- ``contact``: the hand goes from touching no object geom to touching one.
- ``grasp``: every pinch group (e.g. left pad and right pad; thumb and fingers) touches an object
  at once, where one step before they did not.
- ``release``: that grasp state ends.

A geom pair counts as touching when MuJoCo lists it with distance <= ``tol`` (contacts inside
the margin but apart are not touching). Contacts chatter for a step or two when a finger slides,
so a new contact or grasp state counts only after it held for ``hold`` consecutive steps (default
2); the event is reported at the step that confirms it.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import mujoco
import numpy as np


def body_subtree(model: mujoco.MjModel, root: int) -> set[int]:
    """Ids of ``root`` and all its descendant bodies."""
    out = {int(root)}
    for b in range(int(root) + 1, model.nbody):  # children always have larger ids than parents
        if int(model.body_parentid[b]) in out:
            out.add(b)
    return out


def geoms_of(model: mujoco.MjModel, bodies: Iterable[int]) -> np.ndarray:
    """Ids of every geom attached to one of ``bodies``."""
    bodies = set(int(b) for b in bodies)
    return np.array([g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies], dtype=np.int64)


class ContactEvents:
    """Tracks hand-object contact state and reports onsets step by step.

    Args:
        model: the compiled model.
        hand_geoms: geoms of the robot's hand / gripper.
        object_geoms: geoms of the manipulated objects.
        pinch_groups: lists of hand geoms; a grasp needs each group touching an object.
        tol: largest contact distance (m) that counts as touching.
        hold: steps a new state must persist before its onset is reported.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        hand_geoms: Sequence[int],
        object_geoms: Sequence[int],
        pinch_groups: Sequence[Sequence[int]],
        tol: float = 1e-3,
        hold: int = 2,
    ) -> None:
        if len(hand_geoms) == 0 or len(object_geoms) == 0:
            raise ValueError(
                f"ContactEvents needs hand and object geoms; got {len(hand_geoms)} hand and "
                f"{len(object_geoms)} object geoms"
            )
        self._is_hand = np.zeros(model.ngeom, dtype=bool)
        self._is_hand[np.asarray(hand_geoms, dtype=np.int64)] = True
        self._is_obj = np.zeros(model.ngeom, dtype=bool)
        self._is_obj[np.asarray(object_geoms, dtype=np.int64)] = True
        self._group = np.full(model.ngeom, -1, dtype=np.int64)
        for k, grp in enumerate(pinch_groups):
            self._group[np.asarray(grp, dtype=np.int64)] = k
        self._n_groups = len(pinch_groups)
        self.tol = float(tol)
        self.hold = max(1, int(hold))
        self.touching = False
        self.grasping = False
        self._pending: tuple[bool, bool] = (False, False)
        self._count = 0

    def _state(self, data: mujoco.MjData) -> tuple[bool, bool]:
        n = int(data.ncon)
        if n == 0:
            return False, False
        g = np.asarray(data.contact.geom[:n])
        close = np.asarray(data.contact.dist[:n]) <= self.tol
        g1, g2 = g[:, 0], g[:, 1]
        hand_side = np.where(self._is_hand[g1] & self._is_obj[g2], g1,
                             np.where(self._is_hand[g2] & self._is_obj[g1], g2, -1))
        hit = (hand_side >= 0) & close
        if not hit.any():
            return False, False
        groups = self._group[hand_side[hit]]
        grasp = self._n_groups > 0 and len(set(groups[groups >= 0].tolist())) == self._n_groups
        return True, bool(grasp)

    def reset(self, data: mujoco.MjData) -> list[str]:
        """Take the state at reset as the baseline; no events are reported for it."""
        self.touching, self.grasping = self._state(data)
        self._pending, self._count = (self.touching, self.grasping), 0
        return []

    def update(self, data: mujoco.MjData) -> list[str]:
        """Events that begin at this step (a fresh list every call)."""
        raw = self._state(data)
        if raw == (self.touching, self.grasping):
            self._count = 0
            return []
        self._count = self._count + 1 if raw == self._pending else 1
        self._pending = raw
        if self._count < self.hold:
            return []
        self._count = 0
        touching, grasping = raw
        events: list[str] = []
        if touching and not self.touching:
            events.append("contact")
        if grasping and not self.grasping:
            events.append("grasp")
        if self.grasping and not grasping:
            events.append("release")
        self.touching, self.grasping = touching, grasping
        return events
