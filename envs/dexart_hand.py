"""The dexterous hand of the dexart-* tasks: the Adroit hand of gymnasium-robotics on a 6-DoF base.

Why text composition: the Adroit files ``<include>`` inside ``<body>``, which dm_control.mjcf
cannot load, so the scene XML is written here by pasting the included files into
one string with absolute mesh/texture folders, then compiled with ``mujoco.MjModel.from_xml_string``.

Changes to the stock relocate hand, all found in a feasibility probe of the hand in MuJoCo:
- ``gravcomp="1"`` on the forearm and every hand body (the stock base sags under gravity);
- ``position`` actuators on the base: slides kp 3000 with joint damping 150, hinges kp 300 with
  damping 20 (the stock affine actuators settle at 2.5x their control);
- ARTy (world +z) widened from 0..0.2 m to -0.25..0.55 m so the hand can lift an object 0.3 m;
- solver: implicitfast, timestep 2 ms, elliptic cones, no noslip iterations;
- the table collides as a plane (hidden, geom group 3) and is drawn as a box that collides with
  nothing: box-box contacts between a table box and a bucket's wall slabs lying flush on it sometimes
  came out ~0.6 m deep and launched the bucket at reset;
- coarser primitive tessellation (numslices 12, numstacks 6): software-EGL depth renders about 2x faster.

Base frame (forearm ``euler="-1.57 0 3.14"`` at ``BASE_POS``): ARTx moves along world -x, ARTy along
world +z, ARTz along world +y (towards the objects, which sit near the world origin).
"""
from __future__ import annotations

import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path

# find_spec, not import: importing gymnasium_robotics prints a deprecation notice and loads its envs.
_GR = importlib.util.find_spec("gymnasium_robotics")
if _GR is None or not _GR.submodule_search_locations:
    raise ImportError("gymnasium-robotics is not installed; the dexart hand needs its Adroit assets: pip install gymnasium-robotics==1.4.2")
ADROIT_DIR = Path(list(_GR.submodule_search_locations)[0]) / "envs" / "assets" / "adroit_hand"
BASE_POS = (0.0, -0.7, 0.2)
BASE_JOINTS = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz")
BASE_RANGES = {
    "ARTx": (-0.25, 0.25),
    "ARTy": (-0.25, 0.55),
    "ARTz": (-0.3, 0.5),
    "ARRx": (-0.75, 0.75),
    "ARRy": (-0.75, 0.75),
    "ARRz": (-0.75, 0.75),
}
FINGERTIP_SITES = ("S_fftip", "S_mftip", "S_rftip", "S_lftip", "S_thtip")


@dataclass(frozen=True)
class HandConfig:
    """Base actuator gains (the values that worked in the feasibility probe)."""

    slide_kp: float = 3000.0
    slide_damping: float = 150.0
    hinge_kp: float = 300.0
    hinge_damping: float = 20.0


def _read_include(name: str) -> str:
    text = (ADROIT_DIR / name).read_text()
    text = re.sub(r"<!--.*?-->", "", text, flags=re.S)
    return text.replace("<mujocoinclude>", "").replace("</mujocoinclude>", "")


def _assets_text() -> str:
    """adroit_assets.xml without its compiler/option/size/visual lines (the scene sets its own)."""
    text = _read_include("adroit_assets.xml")
    for tag in ("compiler", "option", "size"):
        text = re.sub(rf"<{tag}\b[^>]*/>", "", text)
    text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    return text


def _hand_body_text(cfg: HandConfig) -> str:
    model = _read_include("adroit_model.xml").replace("<body ", '<body gravcomp="1" ')
    joints = []
    for j in BASE_JOINTS:
        lo, hi = BASE_RANGES[j]
        kind = "slide" if j.startswith("ART") else "hinge"
        damping = cfg.slide_damping if kind == "slide" else cfg.hinge_damping
        axis = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}[j[-1]]
        joints.append(
            f'<joint name="{j}" pos="0 0 0" axis="{axis}" type="{kind}" range="{lo} {hi}" damping="{damping}"/>'
        )
    x, y, z = BASE_POS
    return f"""
    <body name="forearm" gravcomp="1" pos="{x} {y} {z}" euler="-1.57 0 3.14">
      <inertial pos="0.001 -0.002 0.29" quat="0.982037 -0.0160006 0 -0.188007" mass="4" diaginertia="0.01 0.01 0.0075"/>
      {"".join(joints)}
      <geom name="V_forearm" class="D_Vizual" pos="0 -.01 .181" euler="0 0 -1.57" mesh="forearm_simple"/>
      <geom name="C_forearm1" class="DC_Hand" size="0.05 0.033" pos="0 0 0.29" type="capsule" rgba="0.4 0.5 0.6 0.1"/>
      {model}
    </body>"""


def _base_actuators_text(cfg: HandConfig) -> str:
    lines = []
    for j in BASE_JOINTS:
        lo, hi = BASE_RANGES[j]
        kp = cfg.slide_kp if j.startswith("ART") else cfg.hinge_kp
        lines.append(f'<position name="A_{j}" joint="{j}" ctrlrange="{lo} {hi}" kp="{kp}"/>')
    return "<actuator>" + "".join(lines) + "</actuator>"


def scene_xml(
    name: str,
    object_xml: str,
    object_assets: str = "",
    cameras_xml: str = "",
    cfg: HandConfig = HandConfig(),
) -> str:
    """The full MJCF text: table, lights, the hand on its base, ``object_xml`` in the worldbody.

    Base actuators come first in the actuator list (6), then the stock wrist and finger ones (24).
    Object geoms must have ``conaffinity="1"`` to touch the hand (hand geoms are contype 1, conaffinity 0).
    """
    res = ADROIT_DIR / "resources"
    return f"""<mujoco model="{name}">
  <compiler angle="radian" meshdir="{res / 'meshes'}/" texturedir="{res / 'textures'}/" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" noslip_iterations="0" iterations="50"/>
  <size njmax="2000" nconmax="500"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6" numquads="1"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  {_base_actuators_text(cfg)}
  {_assets_text()}
  <asset>{object_assets}</asset>
  <worldbody>
    <light directional="true" diffuse=".7 .7 .7" specular="0.03 0.03 0.03" pos="0 -1 3" dir="0 0.3 -1" castshadow="false"/>
    <light directional="true" diffuse=".3 .3 .3" specular="0 0 0" pos="1 1 3" dir="-0.3 -0.3 -1" castshadow="false"/>
    <geom name="ground" size="1.5 1.5 0.25" pos="0 0 -0.8" type="plane" contype="1" conaffinity="0" material="groundplane"/>
    <body name="table">
      <geom name="table_top" size="0.45 0.45 0.025" pos="0 0 -0.025" type="box" material="tablecube" contype="0" conaffinity="0"/>
      <geom name="table_plane" size="0.45 0.45 0.025" type="plane" group="3" rgba="0 0 0 0" contype="1" conaffinity="1" condim="4"/>
    </body>
    {cameras_xml}
    {_hand_body_text(cfg)}
    {object_xml}
  </worldbody>
</mujoco>"""
