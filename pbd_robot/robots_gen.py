"""Generate the shipped robot descriptions (URDF + YAML) from UR's DH parameters.

Run ``python3 -m pbd_robot.robots_gen [OUT_DIR]`` (default: ``pbd_robot/defaults/robots/``).
The generated files are committed; ``tests/test_robots.py`` checks they are up to date.

Frames. The URDF root link ``base`` is the controller's base frame (the frame in which
RTDE reports ``actual_TCP_pose``), *not* ROS's ``base_link`` (which is rotated by pi about
z). ``tool0`` is the flange (DH frame 6). Joint ``i`` of the URDF has the origin
``Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1})`` and rotates about its z axis, so that
``T_base_tool0(q) = prod_i Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``: the nominal
(standard) DH kinematics that UR publishes, exactly.

Link frames. Link ``i`` (shoulder_link ... wrist_3_link) has the origin of DH frame
``i-1`` and is turned by ``q_i`` about the joint axis (its z axis). The next joint sits at
``Tz(d_i) Tx(a_i)`` in it.

Sources of the numbers (all nominal, public):
- DH parameters, link masses and centres of mass: UR's article "DH parameters for
  calculations of kinematics and dynamics" (the same numbers appear in UR's ROS 2
  description, config/<robot>/default_kinematics.yaml and physical_parameters.yaml).
- Joint speed limits, reach and payload: the e-Series / CB3 datasheets and user manuals.
- Collision shapes: cylinders and spheres sized from the arms' outer dimensions (tube
  and housing diameters), rounded up by a few millimetres.
- Inertia tensors: solid cylinders of the link's mass about its centre of mass (UR does
  not publish full tensors for every arm); plausible, good for PyBullet position control.
- Acceleration and jerk limits: UR publishes none for joints (see ACCEL_NOTE).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
               "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
LINK_NAMES = ("base", "shoulder_link", "upper_arm_link", "forearm_link",
              "wrist_1_link", "wrist_2_link", "wrist_3_link")
FLANGE_LINK = "tool0"
UR_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

# Time to reach full acceleration at the jerk limit [s]: jerk = acceleration / JERK_RAMP_S.
JERK_RAMP_S = 0.02

ACCEL_NOTE = (
    "UR publishes no joint acceleration or jerk limits. These are conservative values "
    "chosen for replaying demonstrations: accelerations well below the ~14 rad/s^2 "
    "(800 deg/s^2) the controller accepts for movej and below what the joint torques "
    "allow at full payload; larger joints (base/shoulder) get less than the elbow and "
    "wrists. Jerk = 50 x acceleration per second: full acceleration is reached in "
    "20 ms, 10 periods of the e-Series 500 Hz servo loop (2.5 of CB3's 125 Hz). UR's own "
    "movej / movel use trapezoidal speed profiles, i.e. acceleration steps with no "
    "jerk limit at all; the limit here keeps every acceleration change a ramp."
)


@dataclass(frozen=True)
class ArmSpec:
    """Everything that defines one arm's description. Lengths [m], masses [kg]."""
    name: str
    series: str              # "e" or "CB3"
    d1: float
    a2: float
    a3: float
    d4: float
    d5: float
    d6: float
    masses: tuple            # 6 link masses [kg], shoulder .. wrist 3
    coms: tuple              # 6 centres of mass, each in DH frame i [m]
    base_mass: float
    qd_max_deg_s: tuple      # datasheet joint speeds [deg/s]
    qdd_max: tuple           # chosen accelerations [rad/s^2]
    reach_m: float
    payload_kg: float
    # collision sizes [m]
    r_base: float
    r_housing: float         # shoulder and elbow joint housings
    r_upper: float           # upper-arm tube
    r_fore: float            # forearm tube
    r_wrist: float           # wrist housings
    upper_z: float           # lateral offset of the upper-arm tube from the base-axis plane (along joint 2)

    @property
    def dh_a(self):
        return (0.0, self.a2, self.a3, 0.0, 0.0, 0.0)

    @property
    def dh_d(self):
        return (self.d1, 0.0, 0.0, self.d4, self.d5, self.d6)

    @property
    def period_s(self) -> float:
        return 0.002 if self.series == "e" else 0.008

    @property
    def fore_z(self) -> float:
        """Lateral offset of the forearm tube: beside the upper arm, on the base side."""
        return self.upper_z - (self.r_upper + self.r_fore + 0.01)


_UR5_COMS = ((0, -0.02561, 0.00193), (0.2125, 0, 0.11336), (0.15, 0, 0.0265),
             (0, -0.0018, 0.01634), (0, 0.0018, 0.01634), (0, 0, -0.001159))
_UR10_COMS = ((0.021, 0, 0.027), (0.38, 0, 0.158), (0.24, 0, 0.068),
              (0, 0.007, 0.018), (0, 0.007, 0.018), (0, 0, -0.026))
_UR3_COMS = ((0, -0.02, 0), (0.13, 0, 0.1157), (0.05, 0, 0.0238),
             (0, 0, 0.01), (0, 0, 0.01), (0, 0, -0.02))
_UR16_COMS = ((0, -0.016, 0.030), (0.302, 0, 0.160), (0.194, 0, 0.065),
              (0, -0.009, 0.011), (0, 0.018, 0.012), (0, 0, -0.044))

_SMALL_ACC = (8.0, 8.0, 10.0, 12.0, 12.0, 12.0)    # UR3(e)
_MEDIUM_ACC = (6.0, 6.0, 8.0, 12.0, 12.0, 12.0)    # UR5(e)
_LARGE_ACC = (4.0, 4.0, 6.0, 10.0, 10.0, 10.0)     # UR10(e), UR16e

ARMS = (
    ArmSpec("ur3e", "e", 0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921,
            (1.98, 3.4445, 1.437, 0.871, 0.805, 0.261), _UR3_COMS, 2.0,
            (180, 180, 180, 360, 360, 360), _SMALL_ACC, 0.500, 3.0,
            0.064, 0.045, 0.040, 0.032, 0.032, 0.120),
    ArmSpec("ur5e", "e", 0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996,
            (3.761, 8.058, 2.846, 1.37, 1.3, 0.365), _UR5_COMS, 4.0,
            (180, 180, 180, 180, 180, 180), _MEDIUM_ACC, 0.850, 5.0,
            0.076, 0.060, 0.054, 0.040, 0.045, 0.138),
    ArmSpec("ur10e", "e", 0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655,
            (7.369, 13.051, 3.989, 2.1, 1.98, 0.615), _UR10_COMS, 4.0,
            (120, 120, 180, 180, 180, 180), _LARGE_ACC, 1.300, 12.5,
            0.095, 0.075, 0.065, 0.050, 0.052, 0.176),
    ArmSpec("ur16e", "e", 0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655,
            (7.369, 10.45, 4.321, 2.18, 2.033, 0.907), _UR16_COMS, 4.0,
            (120, 120, 180, 180, 180, 180), _LARGE_ACC, 0.900, 16.0,
            0.095, 0.075, 0.065, 0.050, 0.052, 0.176),
    ArmSpec("ur3", "CB3", 0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819,
            (2.0, 3.42, 1.26, 0.8, 0.8, 0.35), _UR3_COMS, 2.0,
            (180, 180, 180, 360, 360, 360), _SMALL_ACC, 0.500, 3.0,
            0.064, 0.045, 0.040, 0.032, 0.032, 0.105),
    ArmSpec("ur5", "CB3", 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823,
            (3.7, 8.393, 2.33, 1.219, 1.219, 0.1879), _UR5_COMS, 4.0,
            (180, 180, 180, 180, 180, 180), _MEDIUM_ACC, 0.850, 5.0,
            0.075, 0.060, 0.054, 0.040, 0.045, 0.120),
    ArmSpec("ur10", "CB3", 0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922,
            (7.1, 12.7, 4.27, 2.0, 2.0, 0.365), _UR10_COMS, 4.0,
            (120, 120, 180, 180, 180, 180), _LARGE_ACC, 1.300, 10.0,
            0.095, 0.075, 0.065, 0.050, 0.050, 0.165),
)


# --- small transform helpers (generator only; numbers go into text) -----------------

def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _dh_offset(spec: ArmSpec, i: int) -> np.ndarray:
    """(4, 4) ``Tz(d_i) Tx(a_i) Rx(alpha_i)``: DH frame i in link i's frame (i = 0..5)."""
    T = np.eye(4)
    T[:3, :3] = _rx(UR_ALPHA[i])
    T[:3, 3] = (spec.dh_a[i], 0.0, spec.dh_d[i])
    return T


def _f(x: float) -> str:
    """Number as URDF text: repr-exact, with tiny rounding noise removed."""
    x = float(x)
    if abs(x) < 1e-15:
        x = 0.0
    return repr(round(x, 15))


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


# --- collision and inertia --------------------------------------------------------

@dataclass(frozen=True)
class Shape:
    kind: str            # "cylinder" (along the shape's z) or "sphere"
    xyz: tuple           # centre in the link frame [m]
    rpy: tuple           # orientation in the link frame [rad]
    radius: float
    length: float = 0.0


_ALONG_X = (0.0, math.pi / 2, 0.0)
_ALONG_Y = (math.pi / 2, 0.0, 0.0)
_ALONG_Z = (0.0, 0.0, 0.0)


def _cyl_z(z0: float, z1: float, r: float, x: float = 0.0, y: float = 0.0) -> Shape:
    return Shape("cylinder", (x, y, (z0 + z1) / 2), _ALONG_Z, r, abs(z1 - z0))


def collision_shapes(spec: ArmSpec) -> dict[str, list[Shape]]:
    """Collision geometry of every link, in its URDF link frame (see module docstring)."""
    rh, ru, rf, rw = spec.r_housing, spec.r_upper, spec.r_fore, spec.r_wrist
    base_h = max(0.02, min(0.09, spec.d1 - rh - 0.01))
    uz, fz = spec.upper_z, spec.fore_z
    a2, a3, d4, d5, d6 = spec.a2, spec.a3, spec.d4, spec.d5, spec.d6
    shapes = {
        # base flange and motor housing of joint 1
        "base": [_cyl_z(0.0, base_h, spec.r_base)],
        # joint-1 housing up to the shoulder, and the shoulder (joint-2) housing, whose
        # axis is the link's -y axis (z of DH frame 1)
        "shoulder_link": [
            _cyl_z(base_h + 0.002, spec.d1, rh),
            Shape("cylinder", (0.0, -(uz - ru) / 2 + 0.25 * rh, spec.d1), _ALONG_Y, rh, (uz - ru) + 1.5 * rh),
        ],
        # upper-arm tube at lateral offset uz, housings at both ends (axes along z)
        "upper_arm_link": [
            Shape("cylinder", (a2 / 2, 0.0, uz), _ALONG_X, ru, abs(a2) - 2 * rh),
            _cyl_z(uz - ru, uz + ru, rh),
            _cyl_z(uz - ru, uz + ru, rh, x=a2),
        ],
        # elbow housing, forearm tube at offset fz
        "forearm_link": [
            _cyl_z(fz - rf, fz + rf, rh * 0.95),
            Shape("cylinder", (a3 / 2, 0.0, fz), _ALONG_X, rf, abs(a3) - rh - rw),
        ],
        # wrist-1 housing, coaxial with joint 4, from the forearm to beyond joint 5
        "wrist_1_link": [_cyl_z(fz - rf, d4 + 0.6 * rw, rw)],
        # wrist-2 housing, coaxial with joint 5
        "wrist_2_link": [_cyl_z(0.6 * rw, d5 + 0.6 * rw, rw)],
        # wrist-3 housing up to the flange, coaxial with joint 6
        "wrist_3_link": [_cyl_z(0.6 * rw, d6, rw * 0.85)],
    }
    return shapes


def _cylinder_inertia(m: float, r: float, h: float, axis: int) -> np.ndarray:
    """(3, 3) inertia [kg m^2] of a solid cylinder about its centre, axis 0/1/2 = x/y/z."""
    I_ax = 0.5 * m * r * r
    I_perp = m * (3 * r * r + h * h) / 12.0
    I = np.full(3, I_perp)
    I[axis] = I_ax
    return np.diag(I)


def link_inertias(spec: ArmSpec) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """{link: (com (3,) in the link frame [m], inertia (3, 3) about the com [kg m^2], mass [kg])}."""
    out = {"base": (np.array([0.0, 0.0, 0.03]), _cylinder_inertia(spec.base_mass, spec.r_base, 0.06, 2), spec.base_mass)}
    # main body of each link: (radius, length, axis in the link frame)
    bodies = [
        (spec.r_housing, 2 * spec.r_housing + spec.upper_z, 1),
        (spec.r_upper, abs(spec.a2), 0),
        (spec.r_fore, abs(spec.a3), 0),
        (spec.r_wrist, 2.4 * spec.r_wrist, 2),
        (spec.r_wrist, 2.4 * spec.r_wrist, 2),
        (spec.r_wrist * 0.85, 0.05, 2),
    ]
    for i, link in enumerate(LINK_NAMES[1:]):
        com_dh = np.array([*spec.coms[i], 1.0])
        com = (_dh_offset(spec, i) @ com_dh)[:3]
        r, h, axis = bodies[i]
        out[link] = (com, _cylinder_inertia(spec.masses[i], r, h, axis), spec.masses[i])
    return out


def adjacent_pairs(spec: ArmSpec) -> list[tuple[str, str]]:
    """Link pairs never checked against each other: parent/child, plus pairs that touch by
    construction (the shoulder housing and the upper-arm's shoulder end, wrist housings
    that share a bearing)."""
    chain = list(LINK_NAMES) + [FLANGE_LINK]
    pairs = [(chain[i], chain[i + 1]) for i in range(len(LINK_NAMES) - 1)]
    pairs += [("base", "upper_arm_link"), ("wrist_1_link", "wrist_3_link")]
    return pairs


# --- writers ----------------------------------------------------------------------

def urdf_text(spec: ArmSpec) -> str:
    q_lim = [2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi]
    efforts = _efforts(spec)
    shapes = collision_shapes(spec)
    inertias = link_inertias(spec)
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- {spec.name}: generated by pbd_robot/robots_gen.py from UR's nominal DH parameters. Do not edit. -->",
        "<!-- Root link 'base' = the controller's base frame (as RTDE reports TCP poses; ROS's base_link is Rz(pi) of it). -->",
        "<!-- 'tool0' = the flange. No meshes: collision geometry is cylinders and spheres. -->",
        f'<robot name="{spec.name}">',
    ]
    for link in LINK_NAMES:
        com, I, m = inertias[link]
        lines.append(f'  <link name="{link}">')
        lines.append("    <inertial>")
        lines.append(f'      <origin xyz="{_vec(com)}" rpy="0 0 0"/>')
        lines.append(f'      <mass value="{_f(m)}"/>')
        lines.append(f'      <inertia ixx="{_f(I[0, 0])}" ixy="0" ixz="0" iyy="{_f(I[1, 1])}" iyz="0" izz="{_f(I[2, 2])}"/>')
        lines.append("    </inertial>")
        for s in shapes[link]:
            geom = (f'<cylinder radius="{_f(s.radius)}" length="{_f(s.length)}"/>' if s.kind == "cylinder"
                    else f'<sphere radius="{_f(s.radius)}"/>')
            for tag in ("visual", "collision"):
                lines.append(f"    <{tag}>")
                lines.append(f'      <origin xyz="{_vec(s.xyz)}" rpy="{_vec(s.rpy)}"/>')
                lines.append(f"      <geometry>{geom}</geometry>")
                lines.append(f"    </{tag}>")
        lines.append("  </link>")
    # tiny inertial on the flange link so simulators do not invent a 1 kg default
    lines += [f'  <link name="{FLANGE_LINK}">', "    <inertial>", '      <origin xyz="0 0 0" rpy="0 0 0"/>',
              '      <mass value="0.001"/>', '      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>',
              "    </inertial>", "  </link>"]
    qd = [math.radians(v) for v in spec.qd_max_deg_s]
    for i, joint in enumerate(JOINT_NAMES):
        parent, child = LINK_NAMES[i], LINK_NAMES[i + 1]
        if i == 0:
            xyz, rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            xyz, rpy = (spec.dh_a[i - 1], 0.0, spec.dh_d[i - 1]), (UR_ALPHA[i - 1], 0.0, 0.0)
        lines += [
            f'  <joint name="{joint}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="{child}"/>',
            f'    <origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>',
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{_f(-q_lim[i])}" upper="{_f(q_lim[i])}" effort="{_f(efforts[i])}" velocity="{_f(qd[i])}"/>',
            '    <dynamics damping="0" friction="0"/>',
            "  </joint>",
        ]
    lines += [
        '  <joint name="flange" type="fixed">',
        f'    <parent link="{LINK_NAMES[-1]}"/>',
        f'    <child link="{FLANGE_LINK}"/>',
        f'    <origin xyz="0 0 {_f(spec.d6)}" rpy="0 0 0"/>',
        "  </joint>",
        "</robot>",
        "",
    ]
    return "\n".join(lines)


def _efforts(spec: ArmSpec) -> tuple:
    """Joint torques [N m] (UR 'max joint torques' article; sizes 0-4 of the joint modules)."""
    table = {"ur3e": (56, 56, 28, 12, 12, 12), "ur5e": (150, 150, 150, 28, 28, 28),
             "ur10e": (330, 330, 150, 56, 56, 56), "ur16e": (330, 330, 150, 56, 56, 56),
             "ur3": (56, 56, 28, 12, 12, 12), "ur5": (150, 150, 150, 28, 28, 28),
             "ur10": (330, 330, 150, 56, 56, 56)}
    return table[spec.name]


def yaml_doc(spec: ArmSpec) -> dict:
    qd = [math.radians(v) for v in spec.qd_max_deg_s]
    q_max = [2 * math.pi] * 6
    q_max[2] = math.pi
    return {
        "format": "pbd-robot.robot",
        "version": 1,
        "name": spec.name,
        "manufacturer": "Universal Robots",
        "series": spec.series,
        "urdf": f"{spec.name}.urdf",
        "base_frame": "base",
        "flange_frame": FLANGE_LINK,
        "control_period_s": spec.period_s,
        "joints": list(JOINT_NAMES),
        "dh": {
            "convention": "standard DH: T_base_flange = prod_i Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)",
            "a_m": list(spec.dh_a),
            "d_m": list(spec.dh_d),
            "alpha_rad": list(UR_ALPHA),
        },
        "limits": {
            "note": ("position: +/-2 pi, elbow +/-pi as UR's ROS description (the arm cannot fold the elbow "
                     "further); velocity: datasheet; acceleration/jerk: " + ACCEL_NOTE),
            "position_min_rad": [-x for x in q_max],
            "position_max_rad": q_max,
            "velocity_rad_s": qd,
            "acceleration_rad_s2": list(spec.qdd_max),
            "jerk_rad_s3": [a / JERK_RAMP_S for a in spec.qdd_max],
        },
        "tcp_offset": {"xyz_m": [0.0, 0.0, 0.0], "rotvec_rad": [0.0, 0.0, 0.0]},
        "reach_m": spec.reach_m,
        "payload_kg": spec.payload_kg,
        "adjacent_links": [list(p) for p in adjacent_pairs(spec)],
    }


def yaml_text(spec: ArmSpec) -> str:
    head = (f"# {spec.name}: generated by pbd_robot/robots_gen.py. Do not edit; change the generator.\n"
            "# SI units: m, rad, s, kg. Joint order: base, shoulder, elbow, wrist 1, wrist 2, wrist 3.\n")
    return head + yaml.safe_dump(yaml_doc(spec), sort_keys=False, width=100, default_flow_style=None)


def generate(out_dir: str | Path) -> list[Path]:
    """Write ``<name>.urdf`` and ``<name>.yaml`` for every arm in ARMS; return the paths."""
    from .files import atomic_write_text
    out = Path(out_dir)
    paths = []
    for spec in ARMS:
        paths.append(atomic_write_text(out / f"{spec.name}.urdf", urdf_text(spec)))
        paths.append(atomic_write_text(out / f"{spec.name}.yaml", yaml_text(spec)))
    return paths


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path(__file__).resolve().parent / "defaults" / "robots"
    for p in generate(out):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
