"""The simulated cell as MJCF, written in code: table with a pink mat, two 7-DoF
iiwa-14-like arms with compliant parallel grippers, an overhead and a left-wrist camera,
a box, a can and random distractors. Every visual property is drawn from the episode's
RNG, so one seed gives one scene.

World frame (paper, appendix "Action space"): origin at the corner of the pink mat
closest to the right arm's base, on the mat's top surface; x along the mat's short side
(away from the robots), y along its long side (towards the left arm), z up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAT_X = 0.60  # mat size along x (m)
MAT_Y = 0.80  # mat size along y (m)
MAT_THICKNESS = 0.003
TABLE_HEIGHT = 0.75

# iiwa14 link offsets along the straight arm (m): base->J1, J1->J2, ..., J7->flange.
IIWA14_OFFSETS = (0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081, 0.045)
IIWA14_LIMITS_DEG = (170, 120, 170, 120, 170, 120, 175)
IIWA14_AXES = ("0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1")
LINK_RADII = (0.07, 0.065, 0.065, 0.06, 0.055, 0.05, 0.04)

ARM_NAMES = ("right", "left")
ARM_BASES = {"right": (-0.22, 0.05), "left": (-0.22, 0.75)}

# Gripper geometry in the flange frame (z = approach direction).
PALM_HALF = (0.02, 0.05, 0.02)  # palm box half-sizes; centre at z = PALM_HALF[2]
FINGER_HALF = (0.008, 0.006, 0.03)  # finger box half-sizes (x pad width, y thickness, z)
FINGER_Z = 2 * PALM_HALF[2] + FINGER_HALF[2]  # finger box centre along z
FINGERTIP_Z = FINGER_Z + FINGER_HALF[2]  # finger bottom face
FINGER_Y_CLOSED = FINGER_HALF[1] + 0.001  # finger centre offset when closed
FINGER_TRAVEL = 0.04  # slide range per finger (m): opening 2 mm .. 82 mm
TCP_Z = FINGERTIP_Z - 0.01  # grasp centre, 1 cm above the fingertips
WRIST_SIDE = 0.06  # skeleton's wrist-side point: palm centre + 6 cm along local x

CAN_RADIUS = 0.033
CAN_HALF_HEIGHT = 0.061

# Camera intrinsics as a vertical field of view (square pixels, centred principal
# point): D415 colour at 640x480 has fy ~ 615 px -> 42.6 deg; D405 ~ 58 deg.
OVERHEAD_FOVY = 42.5
WRIST_FOVY = 58.0
OVERHEAD_POS = np.array([0.95, 0.40, 0.90])
OVERHEAD_TARGET = np.array([0.20, 0.40, 0.10])
WRIST_CAM_POS = np.array([-0.065, 0.0, 0.0])  # in the left gripper's flange frame
WRIST_CAM_TARGET = np.array([0.0, 0.0, 0.14])

CAMERA_NAMES = ("overhead", "left_wrist")


@dataclass
class SceneSpec:
    """What one episode's scene looks like; drawn by `sample_scene`."""

    box_pos: tuple[float, float]
    box_yaw: float
    box_half: tuple[float, float, float]
    box_rgb: tuple[float, float, float]
    can_pos: tuple[float, float]
    can_rgb: tuple[float, float, float]
    mat_rgb1: tuple[float, float, float]
    mat_rgb2: tuple[float, float, float]
    mat_builtin: str
    table_rgb: tuple[float, float, float]
    light_pos: tuple[float, float, float]
    light_diffuse: float
    distractors: list[dict] = field(default_factory=list)

    def object_names(self) -> list[str]:
        return ["box", "can"] + [d["name"] for d in self.distractors]


def _rgb(rng, lo=0.05, hi=0.95):
    return tuple(float(v) for v in rng.uniform(lo, hi, 3))


def _far_enough(p, taken, dist):
    return all(np.hypot(p[0] - q[0], p[1] - q[1]) >= dist for q in taken)


def sample_scene(rng: np.random.Generator, n_distractors: int | None = None) -> SceneSpec:
    """Random poses, colours, lighting and mat texture; objects kept apart on the mat."""
    box_half = (
        float(rng.uniform(0.025, 0.04)),
        float(rng.uniform(0.025, 0.04)),
        float(rng.uniform(0.025, 0.04)),
    )
    # Box and can in the middle band of the mat so pushes of +-12.5 cm stay on it.
    box_pos = (float(rng.uniform(0.25, 0.42)), float(rng.uniform(0.28, 0.52)))
    taken = [box_pos]
    while True:
        can_pos = (float(rng.uniform(0.22, 0.45)), float(rng.uniform(0.18, 0.62)))
        if _far_enough(can_pos, taken, 0.15):
            break
    taken.append(can_pos)
    pink = np.array([0.95, 0.45, 0.65]) + rng.uniform(-0.08, 0.05, 3)
    mat_rgb1 = tuple(float(v) for v in np.clip(pink, 0, 1))
    mat_rgb2 = tuple(float(v) for v in np.clip(pink * rng.uniform(0.8, 0.95), 0, 1))
    n = int(rng.integers(0, 4)) if n_distractors is None else n_distractors
    distractors = []
    for i in range(n):
        for _ in range(100):
            p = (float(rng.uniform(0.05, 0.55)), float(rng.uniform(0.05, 0.75)))
            if _far_enough(p, taken, 0.14):
                break
        else:
            continue
        taken.append(p)
        kind = str(rng.choice(["box", "sphere", "cylinder"]))
        distractors.append(
            {
                "name": f"distractor{i}",
                "kind": kind,
                "pos": p,
                "size": float(rng.uniform(0.015, 0.03)),
                "yaw": float(rng.uniform(-np.pi, np.pi)),
                "rgb": _rgb(rng),
            }
        )
    return SceneSpec(
        box_pos=box_pos,
        box_yaw=float(rng.uniform(-0.35, 0.35)),
        box_half=box_half,
        box_rgb=_rgb(rng),
        can_pos=can_pos,
        can_rgb=_rgb(rng),
        mat_rgb1=mat_rgb1,
        mat_rgb2=mat_rgb2,
        mat_builtin=str(rng.choice(["flat", "checker", "gradient"])),
        table_rgb=_rgb(rng, 0.3, 0.8),
        light_pos=(
            float(rng.uniform(-0.3, 0.9)),
            float(rng.uniform(-0.2, 1.0)),
            float(rng.uniform(1.5, 2.5)),
        ),
        light_diffuse=float(rng.uniform(0.5, 0.9)),
        distractors=distractors,
    )


def _v(a) -> str:
    return " ".join(f"{float(x):.6g}" for x in a)


def look_xyaxes(pos, target, up_hint=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` of a camera at `pos` looking at `target` (MuJoCo cameras look
    down their -z with +y up in the image)."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up_hint)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return _v(np.concatenate([x, y]))


def _gripper_xml(arm: str) -> str:
    px, py, pz = PALM_HALF
    fx, fy, fz = FINGER_HALF
    fingers = []
    for side, sign in (("a", 1), ("b", -1)):
        fingers.append(
            f"""
          <body name="{arm}_finger_{side}" pos="0 {sign * FINGER_Y_CLOSED:.6g} {FINGER_Z:.6g}" gravcomp="1">
            <joint name="{arm}_finger_{side}" type="slide" axis="0 {sign} 0" range="0 {FINGER_TRAVEL}"
                   damping="5" armature="0.01"/>
            <geom name="{arm}_finger_{side}_geom" type="box" size="{fx} {fy} {fz}" mass="0.05"
                  friction="0.6 0.01 0.001" rgba="0.15 0.15 0.15 1" class="robot"/>
            <site name="{arm}_tip_{side}" pos="0 0 {fz:.6g}" size="0.003"/>
          </body>"""
        )
    cam = ""
    if arm == "left":
        cam = (
            f'<camera name="left_wrist" pos="{_v(WRIST_CAM_POS)}" fovy="{WRIST_FOVY}" '
            f'xyaxes="{look_xyaxes(WRIST_CAM_POS, WRIST_CAM_TARGET, (1.0, 0.0, 0.0))}"/>'
            f'<geom type="box" size="0.012 0.03 0.012" pos="{_v(WRIST_CAM_POS + [0, 0, -0.02])}" '
            f'rgba="0.2 0.2 0.25 1" class="robot" contype="0" conaffinity="0"/>'
        )
    return f"""
        <body name="{arm}_gripper" pos="0 0 {IIWA14_OFFSETS[7]}" gravcomp="1">
          <geom name="{arm}_palm" type="box" size="{px} {py} {pz}" pos="0 0 {pz}" mass="0.4"
                rgba="0.3 0.3 0.3 1" class="robot"/>
          <site name="{arm}_palm_centre" pos="0 0 {pz}" size="0.003"/>
          <site name="{arm}_tcp" pos="0 0 {TCP_Z:.6g}" size="0.003"/>
          <site name="{arm}_closed_tip" pos="0 0 {FINGERTIP_Z:.6g}" size="0.003"/>
          <site name="{arm}_wrist_side" pos="{WRIST_SIDE} 0 {pz}" size="0.003"/>
          {cam}{''.join(fingers)}
        </body>"""


def _arm_xml(arm: str) -> str:
    bx, by = ARM_BASES[arm]
    off = IIWA14_OFFSETS
    inner = _gripper_xml(arm)
    # Build from the flange inwards: link k carries joint k at its origin.
    for k in range(6, -1, -1):
        lim = np.deg2rad(IIWA14_LIMITS_DEG[k])
        grey = 0.85 if k % 2 == 0 else 0.95
        inner = f"""
      <body name="{arm}_link{k + 1}" pos="0 0 {off[k]}" gravcomp="1">
        <joint name="{arm}_j{k + 1}" axis="{IIWA14_AXES[k]}" range="{-lim:.6f} {lim:.6f}"
               damping="2" armature="0.1"/>
        <geom type="capsule" fromto="0 0 0 0 0 {off[k + 1]}" size="{LINK_RADII[k]}" mass="{2.5 - 0.3 * k:.3g}"
              rgba="{grey} {grey} {grey} 1" class="robot"/>
        {inner}
      </body>"""
    return f"""
    <body name="{arm}_base" pos="{bx} {by} {-MAT_THICKNESS}" gravcomp="1">
      <geom type="cylinder" size="0.09 {off[0] / 2}" pos="0 0 {off[0] / 2}" rgba="0.9 0.5 0.1 1" class="robot"/>
      {inner}
    </body>"""


def _objects_xml(s: SceneSpec) -> str:
    bh = s.box_half
    out = [
        f"""
    <body name="box" pos="{s.box_pos[0]} {s.box_pos[1]} {bh[2] + 0.0005}" euler="0 0 {s.box_yaw}">
      <freejoint name="box"/>
      <geom name="box" type="box" size="{_v(bh)}" mass="0.25" friction="0.5 0.005 0.0001" rgba="{_v(s.box_rgb)} 1"/>
    </body>""",
        f"""
    <body name="can" pos="{s.can_pos[0]} {s.can_pos[1]} {CAN_HALF_HEIGHT + 0.0005}">
      <freejoint name="can"/>
      <geom name="can" type="cylinder" size="{CAN_RADIUS} {CAN_HALF_HEIGHT}" mass="0.12"
            friction="0.6 0.005 0.0001" rgba="{_v(s.can_rgb)} 1"/>
    </body>""",
    ]
    for d in s.distractors:
        r = d["size"]
        if d["kind"] == "box":
            geom, z = f'type="box" size="{r} {r * 0.8} {r}"', r
        elif d["kind"] == "sphere":
            geom, z = f'type="sphere" size="{r}"', r
        else:
            geom, z = f'type="cylinder" size="{r} {r * 1.3}"', r * 1.3
        out.append(
            f"""
    <body name="{d['name']}" pos="{d['pos'][0]} {d['pos'][1]} {z + 0.0005}" euler="0 0 {d['yaw']}">
      <freejoint name="{d['name']}"/>
      <geom name="{d['name']}" {geom} mass="0.1" rgba="{_v(d['rgb'])} 1"/>
    </body>"""
        )
    return "".join(out)


def build_mjcf(s: SceneSpec) -> str:
    """The full MJCF document of a scene."""
    half_t = MAT_THICKNESS / 2
    return f"""<mujoco model="hdvpd_cell">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <statistic extent="2" center="0.3 0.4 0.3"/>
  <visual>
    <map znear="0.01" zfar="20"/>
    <quality shadowsize="1024"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.2 0.2 0.2" specular="0 0 0"/>
  </visual>
  <default>
    <default class="robot">
      <!-- contype 2 / conaffinity 1: robot geoms touch the world and objects, never each other. -->
      <geom contype="2" conaffinity="1" condim="4"/>
    </default>
    <geom condim="4" solref="0.004 1"/>
  </default>
  <asset>
    <texture name="mat" type="2d" builtin="{s.mat_builtin}" rgb1="{_v(s.mat_rgb1)}" rgb2="{_v(s.mat_rgb2)}"
             width="128" height="128"/>
    <material name="mat" texture="mat" texrepeat="4 4"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.4 0.4 0.42" rgb2="0.35 0.35 0.37" width="64" height="64"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="key" pos="{_v(s.light_pos)}" dir="{_v(-np.asarray(s.light_pos) + [0.3, 0.4, 0])}"
           diffuse="{s.light_diffuse} {s.light_diffuse} {s.light_diffuse}" castshadow="true"/>
    <light name="fill" pos="0.3 0.4 2.5" dir="0 0 -1" diffuse="0.25 0.25 0.25" castshadow="false"/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 {-TABLE_HEIGHT}" material="floor"/>
    <geom name="table" type="box" size="0.55 0.65 {(TABLE_HEIGHT - MAT_THICKNESS) / 2}"
          pos="{MAT_X / 2 - 0.12} {MAT_Y / 2} {-(TABLE_HEIGHT + MAT_THICKNESS) / 2}" rgba="{_v(s.table_rgb)} 1"/>
    <geom name="mat" type="box" size="{MAT_X / 2} {MAT_Y / 2} {half_t}" pos="{MAT_X / 2} {MAT_Y / 2} {-half_t}"
          material="mat" friction="0.6 0.005 0.0001"/>
    <camera name="overhead" pos="{_v(OVERHEAD_POS)}" fovy="{OVERHEAD_FOVY}"
            xyaxes="{look_xyaxes(OVERHEAD_POS, OVERHEAD_TARGET)}"/>
    {_arm_xml("right")}
    {_arm_xml("left")}
    {_objects_xml(s)}
  </worldbody>
  <actuator>
    {_actuators_xml()}
  </actuator>
</mujoco>
"""


def _actuators_xml() -> str:
    out = []
    for arm in ARM_NAMES:
        for k in range(7):
            kp = (4000, 4000, 2500, 2500, 800, 800, 400)[k]
            out.append(
                f'<position name="{arm}_j{k + 1}" joint="{arm}_j{k + 1}" kp="{kp}" kv="{kp / 20:.6g}" '
                f'forcerange="-{kp / 10:.6g} {kp / 10:.6g}"/>'
            )
        # Compliant fingers: a soft position servo with a force limit (a grasp squeezes
        # with at most 20 N; contact pushes the fingers back against the spring).
        for side in ("a", "b"):
            out.append(
                f'<position name="{arm}_finger_{side}" joint="{arm}_finger_{side}" kp="400" kv="10" '
                f'forcerange="-20 20" ctrlrange="0 {FINGER_TRAVEL}"/>'
            )
    return "\n    ".join(out)
