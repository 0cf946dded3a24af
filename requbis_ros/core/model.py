"""The ReQuBiS snake: geometry, servos, masses, limits and DH forward kinematics.

This module is the single source of the robot model. The URDF in ``urdf/`` is rendered
from it (:mod:`requbis_ros.core.urdf`), and the simulator loads that rendering, so the
kinematics used for planning and the bodies that PyBullet simulates cannot drift apart.

Frames (snake lying straight, link 0 at the origin):
    x along the body from ``link_0`` (foot A) towards ``link_7`` (foot B), z up.
    Joints 0, 1, 3, 5, 6 turn about y (vertical plane: knees, ankles, spine pitch);
    joints 2 and 4 turn about z (lateral plane: the hips of the legged modes).
    Joints 0, 1, 5, 6 are parallel, as the paper requires for knees and ankles.

Units are SI (m, kg, rad, N m, rad/s) everywhere in the code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

N_JOINTS = 7
N_LINKS = N_JOINTS + 1

# --- servos (ROBOTIS e-manual datasheets, at 12 V) ---------------------------------


@dataclass(frozen=True)
class ServoSpec:
    name: str
    mass: float  # kg, servo alone
    stall_torque: float  # N m at 12 V
    no_load_speed: float  # rad/s at 12 V


def _rpm(x: float) -> float:
    return x * 2.0 * math.pi / 60.0


MX28 = ServoSpec("MX-28", mass=0.072, stall_torque=2.5, no_load_speed=_rpm(55.0))
AX12A = ServoSpec("AX-12A", mass=0.0546, stall_torque=1.5, no_load_speed=_rpm(59.0))

# MX-28 at both ends, AX-12A in the middle (paper, Mechanical Design).
SERVOS: tuple[ServoSpec, ...] = (MX28, AX12A, AX12A, AX12A, AX12A, AX12A, MX28)

# --- geometry -----------------------------------------------------------------------

NORMAL_LINK = 0.075  # m, joint-to-joint spacing of a middle module (DH a = 75 mm)
TERMINAL_LINK = 0.112  # m, terminal link = 1.5 x a normal link (DH a = 112 mm)
LINK_WIDTH = 0.050  # m, across the body (y), servo + bracket
LINK_HEIGHT = 0.040  # m, vertical (z)
FOOT_TIP_RADIUS = 0.012  # m, rounded foot post at the end of each terminal link

# Axis of each joint in the straight pose: 'y' = vertical plane, 'z' = lateral plane.
JOINT_AXES = ("y", "y", "z", "y", "z", "y", "y")
PITCH_JOINTS = tuple(i for i, a in enumerate(JOINT_AXES) if a == "y")
YAW_JOINTS = tuple(i for i, a in enumerate(JOINT_AXES) if a == "z")

# Joint limits: the paper asks for at least +-90 deg; the lab's keyframes reach 102.5 deg.
# The aluminium U-brackets collide at about +-120 deg; we keep a 10 deg margin below that.
JOINT_LIMIT = math.radians(110.0)
# a snake lies straight when every joint is within this of 0: what the sim's alignment
# asks of both snakes, and short of which ``set_mode snake`` straightens a snake
STRAIGHT_TOLERANCE = math.radians(5.0)

CENTRE_LINK = 3  # carries servo 3's housing and the attachment module (rack + magnets)
ATTACHMENT_MASS = 0.0215  # kg, half of the 43 g mechanism pair (paper: 43 g, 3.21 %)

# --- the attachment mechanism (rack and pinion on an SG-90, neodymium magnets) ----------
#
# Each snake's centre link carries a rack that slides out of one side face (y of the link
# frame) into the other snake's centre module when the two lie side by side, faces touching.
# RACK_SIDES: the side (+1 = +y, -1 = -y of link_3) per snake. snake_a's rack points +y and
# snake_b's -y, so with snake_b at snake_a's +y (parallel, faces touching) both racks face
# the other module and either snake can deploy. Other names get +1.
RACK_SIDES = {"snake_a": +1, "snake_b": -1}
RACK_TRAVEL = LINK_WIDTH / 2.0  # m: from inside its own module to halfway into the other's
RACK_HORN_TRAVEL = math.radians(90.0)  # the board's deploy angle (firmware config.h: 90.0)
PINION_RADIUS = RACK_TRAVEL / RACK_HORN_TRAVEL  # m, 15.9 mm: 90 deg of horn = full travel
SG90_STALL_TORQUE = 1.8 * 9.80665 / 100.0  # N m (1.8 kg cm at 4.8 V, datasheet)
SG90_SPEED = math.radians(60.0) / 0.1  # rad/s no-load (0.1 s / 60 deg at 4.8 V)
RACK_HORN_SPEED = math.radians(300.0)  # rad/s: the board ramps the horn at 300 deg/s
RACK_SPEED = RACK_HORN_SPEED * PINION_RADIUS  # m/s, 83 mm/s: the full travel in 0.30 s
RACK_FORCE = SG90_STALL_TORQUE / PINION_RADIUS  # N, 11.1 N: stall torque at the pinion
RACK_MASS = 0.002  # kg of ATTACHMENT_MASS that moves (printed rack); the rest stays on link_3


def rack_side(prefix: str) -> int:
    """+1 if ``prefix``'s rack slides out of link_3's +y face, -1 for the -y face."""
    return RACK_SIDES.get(prefix, +1)

# Masses. The paper gives 43 g = 3.21 % of the total, i.e. 1.34 kg for the two snakes,
# 0.670 kg a snake. Servos are 2 x 72 + 5 x 54.6 = 417 g. The rest (brackets, feet,
# cables, attachment) is spread as below; each servo's mass is split evenly between the
# two bodies it joins (housing on one, horn bracket on the other).
SNAKE_MASS = 0.670
FOOT_BRACKET_MASS = 0.040  # kg, terminal link bracket + foot post
_rest = SNAKE_MASS - sum(s.mass for s in SERVOS) - ATTACHMENT_MASS - 2 * FOOT_BRACKET_MASS
MIDDLE_BRACKET_MASS = _rest / (N_LINKS - 2)  # kg, each of the 6 middle bodies


def link_lengths() -> tuple[float, ...]:
    """Length along x of each of the 8 bodies, link_0 .. link_7.

    The terminal links (feet) reach 112 mm beyond the terminal joints; middle bodies
    span 75 mm between consecutive joint axes.
    """
    return (TERMINAL_LINK,) + (NORMAL_LINK,) * (N_LINKS - 2) + (TERMINAL_LINK,)


def link_masses() -> tuple[float, ...]:
    masses = []
    for i in range(N_LINKS):
        m = FOOT_BRACKET_MASS if i in (0, N_LINKS - 1) else MIDDLE_BRACKET_MASS
        if i - 1 >= 0:
            m += SERVOS[i - 1].mass / 2.0  # joint i-1 is the link's proximal joint
        if i < N_JOINTS:
            m += SERVOS[i].mass / 2.0  # joint i is the link's distal joint
        if i == CENTRE_LINK:
            m += ATTACHMENT_MASS
        masses.append(m)
    return tuple(masses)


def link_span(i: int) -> tuple[float, float]:
    """(x_start, x_end) of body i in its own link frame.

    Each link frame sits on its proximal joint axis (link 0's on joint 0) with the
    straight-pose orientation of the world. Link 0 extends backwards (-x) from joint 0.
    """
    length = link_lengths()[i]
    return (-length, 0.0) if i == 0 else (0.0, length)


def link_com(i: int) -> np.ndarray:
    """Centre of mass of body i in its link frame (middle of the box)."""
    a, b = link_span(i)
    return np.array([(a + b) / 2.0, 0.0, 0.0])


def link_inertia(i: int) -> np.ndarray:
    """Diagonal inertia (ixx, iyy, izz) of body i, a solid box about its centre."""
    m = link_masses()[i]
    lx, ly, lz = link_lengths()[i], LINK_WIDTH, LINK_HEIGHT
    return np.array(
        [m * (ly**2 + lz**2) / 12.0, m * (lx**2 + lz**2) / 12.0, m * (lx**2 + ly**2) / 12.0]
    )


def joint_names(prefix: str) -> list[str]:
    return [f"{prefix}_joint_{i}" for i in range(N_JOINTS)]


def link_names(prefix: str) -> list[str]:
    return [f"{prefix}_link_{i}" for i in range(N_LINKS)]


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(N_JOINTS, -JOINT_LIMIT)
    return lo, -lo


def effort_limits() -> np.ndarray:
    return np.array([s.stall_torque for s in SERVOS])


def velocity_limits() -> np.ndarray:
    return np.array([s.no_load_speed for s in SERVOS])


# --- DH kinematics ------------------------------------------------------------------
#
# Standard DH, one row per joint i: frame F_i has z along joint i's axis and its origin
# on that axis; F_{i+1} = F_i * Rz(theta_offset_i + q_i) * Tz(d_i) * Tx(a_i) * Rx(alpha_i).
# a_i is the distance from joint i to joint i+1 (and, for the last row, to foot B's tip).
# The twists alternate the axis between y and z of the straight pose as in JOINT_AXES.
# F_0 relative to the base (link_0 frame) is Rx(-90 deg), turning z onto joint 0's y axis.


@dataclass(frozen=True)
class DHRow:
    a: float
    alpha: float
    d: float = 0.0
    theta_offset: float = 0.0


_H = math.pi / 2.0
DH_TABLE: tuple[DHRow, ...] = (
    DHRow(NORMAL_LINK, 0.0),  # J0 (y) -> J1 (y)
    DHRow(NORMAL_LINK, +_H),  # J1 (y) -> J2 (z)
    DHRow(NORMAL_LINK, -_H),  # J2 (z) -> J3 (y)
    DHRow(NORMAL_LINK, +_H),  # J3 (y) -> J4 (z)
    DHRow(NORMAL_LINK, -_H),  # J4 (z) -> J5 (y)
    DHRow(NORMAL_LINK, 0.0),  # J5 (y) -> J6 (y)
    DHRow(TERMINAL_LINK, 0.0),  # J6 (y) -> tip of foot B
)


def rot_x(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def rot_z(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def trans(x: float, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def dh_transform(row: DHRow, q: float) -> np.ndarray:
    ct, st = math.cos(row.theta_offset + q), math.sin(row.theta_offset + q)
    ca, sa = math.cos(row.alpha), math.sin(row.alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, row.a * ct],
            [st, ct * ca, -ct * sa, row.a * st],
            [0.0, sa, ca, row.d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


BASE_TO_F0 = rot_x(-_H)


def _straight_dh_frames() -> list[np.ndarray]:
    frames = [BASE_TO_F0]
    for row in DH_TABLE:
        frames.append(frames[-1] @ dh_transform(row, 0.0))
    return frames


# Orientation of each DH frame F_i in the straight pose (rotation only), which maps the
# DH frame F_i * Rz(q_i) onto the URDF frame of link_{i+1}.
_STRAIGHT_INV = [np.linalg.inv(np.block([[f[:3, :3], np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]))
                 for f in _straight_dh_frames()]


def dh_frames(q, base: np.ndarray | None = None) -> list[np.ndarray]:
    """World transforms of the DH frames F_0 .. F_7 (F_7 = tip of foot B)."""
    q = np.asarray(q, dtype=float)
    if q.shape != (N_JOINTS,):
        raise ValueError(f"expected {N_JOINTS} joint angles, got shape {q.shape}")
    t = (np.eye(4) if base is None else np.asarray(base, dtype=float)) @ BASE_TO_F0
    frames = [t]
    for row, qi in zip(DH_TABLE, q):
        t = t @ dh_transform(row, qi)
        frames.append(t)
    return frames


def link_frames(q, base: np.ndarray | None = None) -> list[np.ndarray]:
    """World transforms of the URDF link frames link_0 .. link_7.

    link_0's frame is ``base``. link_{i+1}'s frame sits on joint i, turned by q_i:
    F_i * Rz(q_i) expressed with the straight-pose axes of the world.
    """
    frames = dh_frames(q, base)
    base = np.eye(4) if base is None else np.asarray(base, dtype=float)
    out = [base]
    q = np.asarray(q, dtype=float)
    for i in range(N_JOINTS):
                out.append(frames[i] @ rot_z(q[i]) @ _STRAIGHT_INV[i])
    return out


def joint_origin_in_parent(i: int) -> np.ndarray:
    """Position of joint i in its parent link's frame (link_i), straight pose."""
    return np.zeros(3) if i == 0 else np.array([link_lengths()[i], 0.0, 0.0])


def centre_of_mass(q, base: np.ndarray | None = None) -> np.ndarray:
    """Whole-body centre of mass in the world (base = link_0's world transform)."""
    masses = np.array(link_masses())
    frames = link_frames(q, base)
    pts = np.array([(f @ np.append(link_com(i), 1.0))[:3] for i, f in enumerate(frames)])
    return (masses[:, None] * pts).sum(axis=0) / masses.sum()


def total_mass() -> float:
    return float(sum(link_masses()))
