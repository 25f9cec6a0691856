#!/usr/bin/env python3
"""Generate the project's Niryo Ned2 MJCF files from the published kinematic table.

    .venv/bin/python tools/gen_ned_model.py          # (re)write models/ned/ned2.xml and scene.xml
    .venv/bin/python tools/gen_ned_model.py --check  # exit 1 if the committed files differ

The committed XML files are the source of truth that MuJoCo and Pinocchio load; this script only
exists so the joint-origin quaternions are computed (URDF rpy -> quaternion) instead of typed by
hand. tests/test_ned_model.py checks that its output equals the committed files.

Kinematic numbers: /work/shared/NED2_KINEMATICS.md (published facts). Geometry, masses and
inertias are this project's own approximations built from primitives (no manufacturer meshes).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NED2_PATH = ROOT / "models" / "ned" / "ned2.xml"
SCENE_PATH = ROOT / "models" / "ned" / "scene.xml"

PI = math.pi

# name, parent-frame xyz (m), rpy (rad, URDF convention), lower/upper (deg), max vel (rad/s), effort (N m)
JOINTS = [
    ("joint_1", (0.0, 3.7961e-05, 0.1013), (0.0, 0.0, 0.0), -169.03, 169.03, 2.2, 10.0),
    ("joint_2", (0.0, 0.0, 0.065), (PI / 2, -PI / 2, 0.0), -119.75, 34.96, 2.2, 10.0),
    ("joint_3", (0.221, -0.012, 0.0), (0.0, 0.0, -PI / 2), -76.78, 89.96, 2.0, 7.0),
    ("joint_4", (0.065, 0.0325, 0.0), (0.0, PI / 2, 0.0), -119.75, 119.75, 2.0, 7.0),
    ("joint_5", (0.0, 0.0, 0.17), (PI, -PI / 2, PI), -110.01, 60.17, 2.0, 6.0),
    ("joint_6", (0.0197, 0.00925, 0.0), (0.0, PI / 2, 0.0), -144.96, 144.96, 2.0, 5.0),
]
TOOL_XYZ = (0.0, 0.0, 0.0215)  # hand -> tool, fixed
TOOL_RPY = (-PI / 2, -PI / 2, 0.0)

LINKS = ["base_link", "shoulder_link", "arm_link", "elbow_link", "forearm_link", "wrist_link", "hand_link"]

# Gripper layout, expressed in the tool frame (x = approach, y = finger travel, z = third axis).
FINGER_ROOT_X = 0.030  # palm front face / finger bodies' origin along the approach axis
PAD_CENTER_X = 0.035  # pad centre along the approach axis, from the finger root
TCP_OFFSET = FINGER_ROOT_X + PAD_CENTER_X  # tool -> tcp along tool +x: 0.065 m
FINGER_STROKE = 0.02

# Position servo gains (per joint): kp (N m/rad), kv (N m s/rad), joint damping, armature.
GAINS = {
    "joint_1": (300.0, 20.0, 1.0, 0.05),
    "joint_2": (300.0, 20.0, 1.0, 0.05),
    "joint_3": (300.0, 15.0, 1.0, 0.05),
    "joint_4": (100.0, 5.0, 0.3, 0.02),
    "joint_5": (100.0, 5.0, 0.3, 0.02),
    "joint_6": (100.0, 4.0, 0.2, 0.02),
}
FINGER_KP, FINGER_KV, FINGER_DAMPING, FINGER_ARMATURE, FINGER_FORCE = 200.0, 5.0, 0.5, 0.01, 10.0

# Approximate masses (kg), centre of mass (body frame) and a box whose inertia approximates the link.
INERTIA = {
    "base_link": (1.2, (0.0, 0.0, 0.045), (0.15, 0.15, 0.09)),
    "shoulder_link": (0.5, (0.0, 0.0, 0.035), (0.09, 0.09, 0.08)),
    "arm_link": (0.7, (0.11, -0.006, 0.0), (0.221, 0.06, 0.06)),
    "elbow_link": (0.25, (0.035, 0.016, 0.0), (0.07, 0.05, 0.06)),
    "forearm_link": (0.4, (0.0, 0.0, 0.085), (0.05, 0.05, 0.17)),
    "wrist_link": (0.15, (0.008, 0.004, 0.0), (0.045, 0.045, 0.045)),
    # hand carries the flange and the gripper palm; its com is between flange and palm
    "hand_link": (0.15, (0.0, 0.0, 0.035), (0.06, 0.05, 0.06)),
}
FINGER_MASS = 0.015


# ----------------------------------------------------------------------------------------------
# maths


def rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def fmt(*vals: float) -> str:
    out = []
    for v in vals:
        v = float(v)
        if abs(v) < 1e-15:
            v = 0.0
        out.append(repr(round(v, 15)) if v != 0.0 else "0")
    return " ".join(s[:-2] if s.endswith(".0") else s for s in out)


def box_inertia(m: float, dims) -> tuple[float, float, float]:
    a, b, c = dims
    return (m * (b * b + c * c) / 12, m * (a * a + c * c) / 12, m * (a * a + b * b) / 12)


# ----------------------------------------------------------------------------------------------
# ned2.xml


def _inertial(link: str, ind: str) -> str:
    m, com, dims = INERTIA[link]
    return f'{ind}<inertial pos="{fmt(*com)}" mass="{fmt(m)}" diaginertia="{fmt(*box_inertia(m, dims))}"/>\n'


def _tool_xform(p_local) -> str:
    """Position (hand frame) of a point given in tool coordinates."""
    r = rpy_matrix(*TOOL_RPY)
    return fmt(*(np.array(TOOL_XYZ) + r @ np.array(p_local)))


def build_ned2() -> str:
    tool_quat = fmt(*mat_to_quat(rpy_matrix(*TOOL_RPY)))
    L = []
    a = L.append
    a('<mujoco model="ned2">\n')
    a("  <!-- GENERATED by tools/gen_ned_model.py from the published Ned2 kinematic table; do not\n"
      "       edit by hand (the test suite checks this file equals the generator output).\n"
      "       Project-authored model: primitive geometry only, approximate masses/inertias.\n"
      "       Body frames are the URDF link frames; every arm joint is a hinge about local z. -->\n")
    a('  <compiler angle="radian" autolimits="true"/>\n')
    a('  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>\n\n')

    a("  <default>\n")
    a('    <default class="ned">\n')
    a('      <joint type="hinge" axis="0 0 1" limited="true"/>\n')
    # robot geoms: contype 1 / conaffinity 0 -> they collide with the environment (table, block:
    # contype 1 / conaffinity 1) but never with each other (no self-collision at all).
    a('      <geom contype="1" conaffinity="0" condim="3" friction="0.8 0.02 0.001" rgba="0.72 0.72 0.74 1"/>\n')
    a('      <site group="3" rgba="1 0.5 0 1" size="0.004"/>\n')
    a('      <default class="ned_gripper">\n')
    a('        <geom rgba="0.12 0.12 0.13 1"/>\n')
    a('        <joint type="slide" range="0 0.02"/>\n')
    a("      </default>\n")
    a('      <default class="ned_pad">\n')
    a('        <geom type="box" condim="4" friction="1.5 0.02 0.001" solref="0.01 1" solimp="0.95 0.99 0.001" rgba="0.05 0.05 0.05 1"/>\n')
    a("      </default>\n")
    a("    </default>\n")
    a("  </default>\n\n")

    a('  <worldbody>\n')
    a('    <body name="base_link" childclass="ned">\n')
    a(_inertial("base_link", "      "))
    a('      <geom name="base_foot" type="box" pos="0 0 0.01" size="0.08 0.08 0.01"/>\n')
    a('      <geom name="base_body" type="cylinder" pos="0 0 0.0555" size="0.065 0.0455"/>\n')

    # geometry per child link, in that link's own frame
    geoms = {
        "shoulder_link": [
            '<geom name="shoulder_body" type="cylinder" pos="0 0 0.03" size="0.05 0.03"/>',
            '<geom name="shoulder_hub" type="cylinder" fromto="0 0.045 0.065 0 -0.045 0.065" size="0.04"/>',
        ],
        "arm_link": [
            '<geom name="arm_beam" type="capsule" fromto="0.02 -0.003 0 0.2 -0.009 0" size="0.03"/>',
            '<geom name="arm_elbow_hub" type="cylinder" fromto="0.221 -0.012 -0.04 0.221 -0.012 0.04" size="0.035"/>',
        ],
        "elbow_link": [
            '<geom name="elbow_body" type="capsule" fromto="0 0 0 0.045 0.0325 0" size="0.03"/>',
        ],
        "forearm_link": [
            '<geom name="forearm_beam" type="capsule" fromto="0 0 0.01 0 0 0.145" size="0.026"/>',
        ],
        "wrist_link": [
            '<geom name="wrist_hub" type="cylinder" fromto="0 0 -0.027 0 0 0.027" size="0.024"/>',
            '<geom name="wrist_neck" type="capsule" fromto="0 0 0 0.0197 0.00925 0" size="0.018"/>',
        ],
        "hand_link": [
            '<geom name="hand_flange" class="ned_gripper" type="cylinder" fromto="0 0 0 0 0 0.0215" size="0.02"/>',
            f'<geom name="gripper_palm" class="ned_gripper" type="box" pos="{_tool_xform((FINGER_ROOT_X / 2, 0, 0))}"'
            f' quat="{tool_quat}" size="{fmt(FINGER_ROOT_X / 2, 0.032, 0.018)}"/>',
        ],
    }

    ind = "      "
    closes = []
    for i, (jname, xyz, rpy, lo, hi, _vel, eff) in enumerate(JOINTS):
        link = LINKS[i + 1]
        quat = fmt(*mat_to_quat(rpy_matrix(*rpy)))
        kp, kv, damping, armature = GAINS[jname]
        a(f'{ind}<body name="{link}" pos="{fmt(*xyz)}" quat="{quat}">\n')
        ind2 = ind + "  "
        # actuatorfrcrange: MuJoCo clamps the joint's total actuator force; Pinocchio reads it as effortLimit
        a(f'{ind2}<joint name="{jname}" range="{fmt(math.radians(lo), math.radians(hi))}" '
          f'actuatorfrcrange="{fmt(-eff, eff)}" damping="{fmt(damping)}" armature="{fmt(armature)}"/>\n')
        a(_inertial(link, ind2))
        for g in geoms[link]:
            a(f"{ind2}{g}\n")
        closes.append(ind)
        ind = ind2

    # hand_link is open: tool / tcp sites and the fingers
    a(f'{ind}<site name="tool" pos="{fmt(*TOOL_XYZ)}" quat="{tool_quat}"/>\n')
    a(f'{ind}<site name="tcp" pos="{_tool_xform((TCP_OFFSET, 0, 0))}" quat="{tool_quat}"/>\n')
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        a(f'{ind}<body name="finger_{side}_link" pos="{_tool_xform((FINGER_ROOT_X, 0, 0))}" quat="{tool_quat}">\n')
        i3 = ind + "  "
        a(f'{i3}<joint name="finger_{side}" class="ned_gripper" axis="0 {fmt(sgn)} 0" '
          f'actuatorfrcrange="{fmt(-FINGER_FORCE, FINGER_FORCE)}" damping="{fmt(FINGER_DAMPING)}" armature="{fmt(FINGER_ARMATURE)}"/>\n')
        a(f'{i3}<inertial pos="{fmt(0.022, sgn * 0.005, 0)}" mass="{fmt(FINGER_MASS)}" '
          f'diaginertia="{fmt(*box_inertia(FINGER_MASS, (0.045, 0.008, 0.016)))}"/>\n')
        a(f'{i3}<geom name="finger_{side}_bar" class="ned_gripper" type="box" pos="{fmt(0.0225, sgn * 0.0055, 0)}" '
          f'size="0.0225 0.0025 0.008"/>\n')
        # pad: inner face exactly on the tcp plane (y = 0) when the joint is at 0
        a(f'{i3}<geom name="finger_{side}_pad" class="ned_pad" pos="{fmt(PAD_CENTER_X, sgn * 0.0015, 0)}" '
          f'size="0.01 0.0015 0.01"/>\n')
        a(f"{ind}</body>\n")
    for c in reversed(closes):
        a(f"{c}</body>\n")
    a("    </body>\n")
    a("  </worldbody>\n\n")

    a("  <actuator>\n")
    for jname, _xyz, _rpy, lo, hi, _vel, eff in JOINTS:
        kp, kv, _d, _a = GAINS[jname]
        a(f'    <position name="act_{jname}" joint="{jname}" kp="{fmt(kp)}" kv="{fmt(kv)}" '
          f'ctrlrange="{fmt(math.radians(lo), math.radians(hi))}" forcerange="{fmt(-eff, eff)}"/>\n')
    for side in ("left", "right"):
        a(f'    <position name="act_finger_{side}" joint="finger_{side}" kp="{fmt(FINGER_KP)}" kv="{fmt(FINGER_KV)}" '
          f'ctrlrange="0 {fmt(FINGER_STROKE)}" forcerange="{fmt(-FINGER_FORCE, FINGER_FORCE)}"/>\n')
    a("  </actuator>\n\n")

    a("  <!-- published joint velocity limits (rad/s); MuJoCo does not enforce them -->\n")
    a("  <custom>\n")
    for jname, _xyz, _rpy, _lo, _hi, vel, _eff in JOINTS:
        a(f'    <numeric name="max_vel_{jname}" data="{fmt(vel)}"/>\n')
    a(f'    <numeric name="tcp_offset" data="{fmt(TCP_OFFSET)}"/>\n')
    a("  </custom>\n")
    a("</mujoco>\n")
    return "".join(L)


# ----------------------------------------------------------------------------------------------
# scene.xml


def _camera_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    pos, target, up = np.array(pos), np.array(target), np.array(up)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return fmt(*np.round(x, 6), *np.round(y, 6))


def build_scene() -> str:
    cam_pos = (0.62, -0.45, 0.42)
    cam_target = (0.15, 0.03, 0.14)
    return f"""<mujoco model="ned2_scene">
  <!-- GENERATED by tools/gen_ned_model.py. Ned2 workspace: table top at world z = 0, robot base at
       the origin, a 25 mm cube "block" and a visual placement marker "place_point". -->
  <include file="ned2.xml"/>

  <statistic center="0.2 0 0.1" extent="0.6"/>
  <visual>
    <global offwidth="640" offheight="480" azimuth="140" elevation="-25"/>
    <headlight diffuse="0.5 0.5 0.5" ambient="0.25 0.25 0.25" specular="0.1 0.1 0.1"/>
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.32 0.34 0.36" rgb2="0.26 0.28 0.30" width="256" height="256"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="6 6" reflectance="0.05"/>
    <material name="wood_mat" rgba="0.6 0.43 0.27 1" specular="0.15" shininess="0.3"/>
    <texture name="sky_tex" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.75" rgb2="0.15 0.17 0.2" width="256" height="256"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.4 -0.6 1.6" dir="-0.2 0.4 -1" directional="true" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <light name="fill" pos="-0.6 0.6 1.2" dir="0.4 -0.4 -1" directional="true" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.72" size="3 3 0.05" material="floor_mat"/>
    <!-- table: 0.9 x 0.8 m top, 0.04 m thick, surface at z = 0 -->
    <body name="table" pos="0.2 0 0">
      <geom name="table_top" type="box" pos="0 0 -0.02" size="0.45 0.4 0.02" material="wood_mat" friction="0.8 0.02 0.001"/>
      <geom name="table_leg_1" type="box" pos="0.4 0.35 -0.38" size="0.025 0.025 0.34" material="wood_mat"/>
      <geom name="table_leg_2" type="box" pos="0.4 -0.35 -0.38" size="0.025 0.025 0.34" material="wood_mat"/>
      <geom name="table_leg_3" type="box" pos="-0.4 0.35 -0.38" size="0.025 0.025 0.34" material="wood_mat"/>
      <geom name="table_leg_4" type="box" pos="-0.4 -0.35 -0.38" size="0.025 0.025 0.34" material="wood_mat"/>
    </body>
    <site name="place_point" type="cylinder" pos="0.22 0.15 0.0005" size="0.02 0.0005" rgba="0.1 0.9 0.2 0.45" group="0"/>
    <camera name="workspace_cam" mode="fixed" pos="{fmt(*cam_pos)}" xyaxes="{_camera_xyaxes(cam_pos, cam_target)}" fovy="55"/>
    <body name="block" pos="0.25 0 0.0125">
      <freejoint name="block_free"/>
      <geom name="block_geom" type="box" size="0.0125 0.0125 0.0125" mass="0.03" rgba="0.85 0.1 0.1 1" condim="4" friction="1.0 0.02 0.001"/>
    </body>
  </worldbody>
</mujoco>
"""


OUTPUTS = {NED2_PATH: build_ned2, SCENE_PATH: build_scene}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare with the committed files")
    args = ap.parse_args(argv)
    bad = 0
    for path, fn in OUTPUTS.items():
        text = fn()
        if args.check:
            if not path.exists() or path.read_text() != text:
                print(f"{path.relative_to(ROOT)} differs from generator output", file=sys.stderr)
                bad = 1
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    return bad


if __name__ == "__main__":
    sys.exit(main())
