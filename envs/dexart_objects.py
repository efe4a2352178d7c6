"""Procedurally generated articulated objects of the dexart-* tasks, as MJCF text.

DexArt (SAPIEN, PartNet-Mobility meshes) trains on a `seen` set of object instances and tests on an
`unseen` one. Its meshes cannot be downloaded here, so each task's instances are drawn from a
parametric family: seen and unseen instances come from the same ranges with different fixed
seeds, so the unseen ones are new shapes of the same kind (as DexArt's unseen buckets are).

Every object sits near the world origin on the table (top at z = 0), with the hand coming from -y.
Names the env and the experts rely on: body ``object`` (root), joint ``object_joint`` (the
articulation the task is about), and a task-specific handle body (``bail``, ``lid``, ``lever``).
All object geoms have ``conaffinity="1"`` (the hand's geoms only have contype 1).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

TASKS = ("bucket", "laptop", "faucet", "toilet")
N_INSTANCES = {"bucket": (6, 4), "laptop": (5, 3), "faucet": (5, 3), "toilet": (5, 3)}  # (seen, unseen)
_SPLIT_SEED = {"seen": 0, "unseen": 1}
# a lid's hinge friction is this many times its weight torque, so it stays where it is left (ajar at
# the start, open at the end) as a real laptop's or toilet seat's stiff hinge does
LID_FRICTION_MARGIN = 1.3
GEOM = 'conaffinity="1" condim="4" friction="1 0.05 0.001"'
# geoms of the jointless objects (laptop, toilet, faucet): touched by the hand only. Their parts do
# not collide with each other (box-box contacts at the lid's hinge edge came out deep and blew the
# simulation up); the joint ranges keep a lid above its base.
FIXED_GEOM = 'contype="0" ' + GEOM


@dataclass(frozen=True)
class BucketParams:
    """A round bucket (bottom + 16 wall slabs) with a bail of 14 capsules on a hinge at its rim.

    Bails are square-shouldered (squareness 1.5..3): a purely elliptic one (squareness 1) rolled
    off a hand's hook as it was lifted in nearly every try. The bail hinge has a little damping and
    friction (0.02 N m s, 0.005 N m), as a real bail's ears do, so it does not swing freely.
    """

    radius: float  # wall radius [m]
    height: float  # rim height above the bottom [m]
    mass: float  # bucket mass without bail [kg]
    bail_half_width: float  # half distance between the bail's pivots [m]
    bail_height: float  # apex height of the bail above the pivots when upright [m]
    bail_radius: float  # capsule radius of the bail wire [m]
    bail_squareness: float  # 1 = elliptic arc, larger = flatter top, squarer shoulders


@dataclass(frozen=True)
class LidParams:
    """A box base with a lid on a hinge along its back edge (laptop and toilet)."""

    width: float  # along x [m]
    depth: float  # along y [m]
    base_height: float
    lid_thickness: float
    lid_mass: float
    overhang: float  # how far the lid's front edge sticks out over the base [m]
    start_angle: float  # initial lid opening [rad]
    friction: float  # hinge frictionloss [N m]: LID_FRICTION_MARGIN x the lid's weight torque when closed


@dataclass(frozen=True)
class FaucetParams:
    """A spout column with a lever handle on a vertical hinge at its top."""

    column_radius: float
    column_height: float
    lever_length: float
    lever_radius: float
    friction: float


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(round(rng.uniform(lo, hi), 4))


def instance_params(task: str, split: str) -> list:
    """The instance parameter list of ``task`` in ``split`` ('seen' or 'unseen'), fixed forever."""
    if task not in TASKS:
        raise ValueError(f"unknown dexart task {task!r}; expected one of {TASKS}")
    if split not in _SPLIT_SEED:
        raise ValueError(f"unknown instance split {split!r}; expected 'seen' or 'unseen'")
    n = N_INSTANCES[task][0 if split == "seen" else 1]
    rng = np.random.default_rng([TASKS.index(task), _SPLIT_SEED[split]])
    out = []
    for _ in range(n):
        if task == "bucket":
            r = _uniform(rng, 0.075, 0.10)
            out.append(BucketParams(
                radius=r, height=_uniform(rng, 0.11, 0.16), mass=_uniform(rng, 0.25, 0.5),
                bail_half_width=r + 0.008, bail_height=round(r + _uniform(rng, 0.035, 0.055), 4),
                bail_radius=_uniform(rng, 0.005, 0.007), bail_squareness=_uniform(rng, 1.5, 3.0),
            ))
        elif task in ("laptop", "toilet"):
            lap = task == "laptop"
            w, d, h = (_uniform(rng, 0.26, 0.34), _uniform(rng, 0.18, 0.24), _uniform(rng, 0.015, 0.025)) if lap else (
                _uniform(rng, 0.28, 0.34), _uniform(rng, 0.3, 0.36), _uniform(rng, 0.12, 0.17))
            lt, mass = (_uniform(rng, 0.006, 0.01), _uniform(rng, 0.2, 0.4)) if lap else (_uniform(rng, 0.012, 0.02), _uniform(rng, 0.3, 0.5))
            over, start = (_uniform(rng, 0.0, 0.01), _uniform(rng, 0.12, 0.2)) if lap else (_uniform(rng, 0.01, 0.02), _uniform(rng, 0.1, 0.16))
            out.append(LidParams(
                width=w, depth=d, base_height=h, lid_thickness=lt, lid_mass=mass, overhang=over, start_angle=start,
                friction=round(LID_FRICTION_MARGIN * mass * 9.81 * (d + over) / 2, 3),
            ))
        else:
            out.append(FaucetParams(
                column_radius=_uniform(rng, 0.02, 0.03), column_height=_uniform(rng, 0.12, 0.18),
                lever_length=_uniform(rng, 0.09, 0.13), lever_radius=_uniform(rng, 0.008, 0.012),
                friction=_uniform(rng, 0.05, 0.1),
            ))
    return out


def bail_points(p: BucketParams, n: int = 15) -> np.ndarray:
    """Points along the upright bail in the bail frame (pivot midpoint at the origin), (n, 3).

    A superellipse x = w cos(t)^(1/s)..., z = h sin(t)^(1/s) from one pivot (t = 0) to the other.
    """
    t = np.linspace(0, math.pi, n)
    e = 1.0 / p.bail_squareness
    c, s = np.cos(t), np.sin(t)
    x = p.bail_half_width * np.sign(c) * np.abs(c) ** e
    z = p.bail_height * np.abs(s) ** e
    return np.stack([x, np.zeros_like(x), z], axis=1)


def _capsule_chain(points: np.ndarray, radius: float, name: str, mass: float, rgba: str) -> str:
    m = mass / (len(points) - 1)
    geoms = []
    for i, (a, b) in enumerate(zip(points[:-1], points[1:])):
        geoms.append(
            f'<geom name="{name}{i}" type="capsule" fromto="{a[0]:.5f} {a[1]:.5f} {a[2]:.5f} {b[0]:.5f} {b[1]:.5f} {b[2]:.5f}" '
            f'size="{radius}" mass="{m:.5f}" rgba="{rgba}" {GEOM}/>'
        )
    return "".join(geoms)


BAIL_LYING = -1.45  # bail hinge angle [rad] when the bail lies on the rim, away from the hand


def bucket_xml(p: BucketParams) -> str:
    """Free-floating bucket; ``object_joint`` is the bail hinge (0 = upright, -1.45 = lying towards +y)."""
    # the walls start 2 mm up: the bottom alone stands on the table (4 contacts instead of ~70)
    n_wall, t, lift = 16, 0.006, 0.002
    w = 2 * p.radius * math.tan(math.pi / n_wall) + 0.002
    wall_mass = 0.8 * p.mass / n_wall
    walls = []
    for i in range(n_wall):
        a = 2 * math.pi * i / n_wall
        walls.append(
            f'<geom name="wall{i}" type="box" size="{t / 2} {w / 2} {(p.height - lift) / 2}" pos="{p.radius * math.cos(a):.5f} '
            f'{p.radius * math.sin(a):.5f} {(p.height + lift) / 2}" euler="0 0 {a:.5f}" mass="{wall_mass:.5f}" rgba="0.2 0.45 0.7 1" {GEOM}/>'
        )
    ears = (
        f'<geom name="ear0" type="cylinder" size="0.01 {0.004 + 0.004}" pos="{p.radius + 0.004} 0 {p.height}" euler="0 1.5708 0" '
        f'mass="0.005" rgba="0.3 0.3 0.3 1" {GEOM}/>'
        f'<geom name="ear1" type="cylinder" size="0.01 {0.004 + 0.004}" pos="{-p.radius - 0.004} 0 {p.height}" euler="0 1.5708 0" '
        f'mass="0.005" rgba="0.3 0.3 0.3 1" {GEOM}/>'
    )
    bail = _capsule_chain(bail_points(p), p.bail_radius, "bail", 0.03, "0.75 0.75 0.75 1")
    return f"""
    <body name="object" pos="0 0 0">
      <freejoint name="object_free"/>
      <geom name="bottom" type="cylinder" size="{p.radius + t / 2} 0.005" pos="0 0 0.005" mass="{0.2 * p.mass:.5f}" rgba="0.2 0.45 0.7 1" {GEOM}/>
      {"".join(walls)}{ears}
      <body name="bail" pos="0 0 {p.height}">
        <joint name="object_joint" type="hinge" axis="1 0 0" range="{BAIL_LYING} 1.45" damping="0.02" frictionloss="0.005" armature="0.0005"/>
        {bail}
      </body>
    </body>"""


def lid_xml(p: LidParams, kind: str) -> str:
    """Fixed base with a lid hinged at its back edge (+y); ``object_joint`` = lid opening angle (0 = closed)."""
    base_rgba, lid_rgba = ("0.25 0.25 0.28 1", "0.6 0.6 0.65 1") if kind == "laptop" else ("0.92 0.92 0.9 1", "0.85 0.85 0.95 1")
    d, w, h, lt = p.depth, p.width, p.base_height, p.lid_thickness
    lid_d = d + p.overhang
    # a laptop stands on a desk block so the hand's forearm clears the table while its fingers reach the lid
    stand = 0.1 if kind == "laptop" else 0.0
    stand_geom = (
        f'<geom name="stand" type="box" size="{w / 2} {d / 2} {stand / 2}" pos="0 0 {-stand / 2}" rgba="0.45 0.33 0.25 1" {FIXED_GEOM}/>'
        if stand else ""
    )
    return f"""
    <body name="object" pos="0 0 {stand}">
      {stand_geom}
      <geom name="base" type="box" size="{w / 2} {d / 2} {h / 2}" pos="0 0 {h / 2}" rgba="{base_rgba}" {FIXED_GEOM}/>
      <body name="lid" pos="0 {d / 2} {h}">
        <joint name="object_joint" type="hinge" axis="-1 0 0" range="0 2.2" damping="0.05" frictionloss="{p.friction}" armature="0.002"/>
        <geom name="lid" type="box" size="{w / 2} {lid_d / 2} {lt / 2}" pos="0 {-lid_d / 2} {lt / 2}" mass="{p.lid_mass}" rgba="{lid_rgba}" {FIXED_GEOM}/>
      </body>
    </body>"""


def faucet_xml(p: FaucetParams) -> str:
    """Fixed column with a lever on a vertical hinge; ``object_joint`` = lever angle (0 = pointing at the hand, -y)."""
    hc, r = p.column_height, p.column_radius
    L = p.lever_length
    return f"""
    <body name="object" pos="0 0 0">
      <geom name="plate" type="cylinder" size="{r + 0.03} 0.006" pos="0 0 0.006" rgba="0.7 0.7 0.72 1" {FIXED_GEOM}/>
      <geom name="column" type="cylinder" size="{r} {hc / 2}" pos="0 0 {hc / 2}" rgba="0.75 0.75 0.78 1" {FIXED_GEOM}/>
      <geom name="spout" type="capsule" fromto="0 0 {hc * 0.8} 0 0.09 {hc * 0.8}" size="{r * 0.5}" rgba="0.75 0.75 0.78 1" {FIXED_GEOM}/>
      <body name="lever" pos="0 0 {hc}">
        <joint name="object_joint" type="hinge" axis="0 0 1" range="-0.2 2.0" damping="0.05" frictionloss="{p.friction}" armature="0.002"/>
        <geom name="hub" type="cylinder" size="{r * 0.9} 0.015" pos="0 0 0.015" mass="0.05" rgba="0.8 0.2 0.2 1" {FIXED_GEOM}/>
        <geom name="lever" type="capsule" fromto="0 0 0.02 0 {-L} 0.03" size="{p.lever_radius}" mass="0.05" rgba="0.8 0.2 0.2 1" {FIXED_GEOM}/>
      </body>
    </body>"""


def object_xml(task: str, params) -> str:
    """The MJCF body text of one instance of ``task``."""
    if task == "bucket":
        return bucket_xml(params)
    if task in ("laptop", "toilet"):
        return lid_xml(params, task)
    if task == "faucet":
        return faucet_xml(params)
    raise ValueError(f"unknown dexart task {task!r}; expected one of {TASKS}")


def describe(params) -> dict:
    """Plain dict of an instance's parameters (for logs and zarr attributes)."""
    return asdict(params)
