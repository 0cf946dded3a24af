"""The ReQuBiS attachment mechanism in PyBullet: rack, magnets and the joint they make.

Every function here takes a PyBullet client id: the sim's own
(:class:`requbis_sim.world.World`, which looks at each pair with :func:`step_pair` and
applies the magnets before every physics step) or a ``DIRECT`` client in tests. Nothing is
kept in Python objects: the rack is a joint of each snake, the joint between the snakes a PyBullet
constraint with a user-data tag, and everything else is computed from the bodies' poses.

The mechanism (numbers in :mod:`requbis_ros.core.model` and below):

- **Rack**: the prismatic joint ``<snake>_rack`` (PyBullet joint 7, after the 7 servos) on
  the centre link, sliding out of link_3's side face ``model.rack_side(snake)`` * y:
  travel 25 mm (halfway into the other snake's 50 mm wide module, as the paper has it),
  driven by the SG-90 through a pinion of 15.9 mm (90 deg of horn = 25 mm, the board's
  deploy angle): position control at 83 mm/s (the board ramps the horn at 300 deg/s: the
  full travel in 0.30 s) with 11.1 N (1.8 kg cm stall torque / pinion radius). Visual only.
- **Magnets**: one magnet face on each centre link's rack side, centred on the face. Between
  two snakes whose magnet faces face each other (normals within 60 deg of opposite), with
  ``g`` the distance between the two face centres: F(g) = MAGNET_MAX_FORCE (1 - g / R)^2
  for g < R = CAPTURE_RANGE, 0 beyond; 6 N at contact, 3.4 N at 2.5 mm, 1.5 N at 5 mm,
  0.06 N at 9 mm. (Four 6 x 3 mm N35 discs behind 1 mm of printed wall each, about 1.5 N a
  pair at contact; the paper gives no figure.) Applied with ``applyExternalForce`` at the
  face centres, opposite and equal, towards each other: they close the gap and pull the
  faces into line (self-alignment).
- **Joint**: a ``JOINT_FIXED`` constraint between the two centre links in the attached pose
  (side by side, parallel, magnet faces touching: the other centre link's middle at
  ``side * (LINK_WIDTH + FACE_GAP)`` along y of this one's; FACE_GAP = 2 mm is a PyBullet
  artefact, see there), made when a rack is deployed (within
  DEPLOYED_TOL of its full travel) while the other centre module is within 5 mm and 3 deg
  of that pose; removed when no rack of the pair is deployed any more. Its max force is the
  rack's plus the magnets' (11.1 + 6 = 17.1 N), so it pulls the last millimetres of
  misalignment in like the rack entering its slot, and cannot hold more than they could.
  Tagged with user data ``requbis_attachment`` = the constraint id on both bodies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from requbis_ros.core import model

RACK_JOINT = model.N_JOINTS  # PyBullet index of <snake>_rack, after the servo joints
CENTRE = model.CENTRE_LINK - 1  # PyBullet link index of link_3
CAPTURE_RANGE = 0.010  # m between the magnet face centres where the magnets start to pull
MAGNET_MAX_FORCE = 6.0  # N at contact
FACING_COS = -0.5  # the faces' normals must be within 60 deg of opposite for the magnets
ALIGN_POSITION_TOL = 0.005  # m: the paper's "below 5 mm"
ALIGN_ANGLE_TOL = math.radians(3.0)
DEPLOYED_TOL = 0.001  # m short of the full travel that still counts as deployed
RETRACTED_TOL = 0.001  # m from 0 that counts as retracted
MOVING_SPEED = 0.002  # m/s of rack speed above which the rack counts as moving
JOINT_MAX_FORCE = model.RACK_FORCE + MAGNET_MAX_FORCE  # N, 17.1
# m left between the centre links' faces in the attached pose. PyBullet makes the foot
# posts (URDF cylinders) convex hulls with a 1 mm collision margin, so they stand out of
# the 50 mm width by about 1 mm on each side: two straight snakes side by side touch at
# their feet with their centre faces 1.9 mm apart (measured). A joint pulling the faces
# closer would fight those contacts.
FACE_GAP = 0.002
TAG = "requbis_attachment"


# --- small frame helpers ------------------------------------------------------------------

def _matrix(quat) -> np.ndarray:
    return np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_angle(r: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0)))


def magnet_force(gap: float) -> float:
    """The magnets' pull (N) at ``gap`` m between the face centres: 0 from CAPTURE_RANGE on."""
    if not math.isfinite(gap) or gap >= CAPTURE_RANGE:
        return 0.0
    return MAGNET_MAX_FORCE * (1.0 - max(0.0, gap) / CAPTURE_RANGE) ** 2


def attached_relative(side_x: int, side_y: int) -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation) of Y's centre-link middle in X's when they are attached.

    Side by side, magnet faces touching (but for FACE_GAP): Y's middle LINK_WIDTH +
    FACE_GAP along X's rack side. With mirrored racks (snake_a +y, snake_b -y) the two are
    parallel; two snakes with their racks on the same side would face each other turned by
    180 deg about z.
    """
    pos = np.array([0.0, side_x * (model.LINK_WIDTH + FACE_GAP), 0.0])
    rot = np.eye(3) if side_x != side_y else _rz(math.pi)
    return pos, rot


# --- reading the world --------------------------------------------------------------------

def body_name(client: int, body: int) -> str:
    return p.getBodyInfo(body, physicsClientId=client)[1].decode()


def has_rack(client: int, body: int) -> bool:
    if p.getNumJoints(body, physicsClientId=client) <= RACK_JOINT:
        return False
    info = p.getJointInfo(body, RACK_JOINT, physicsClientId=client)
    return info[1].decode() == f"{body_name(client, body)}_rack"


def snakes(client: int) -> dict[str, int]:
    """Name -> body id of every body with an attachment rack."""
    out = {}
    for i in range(p.getNumBodies(physicsClientId=client)):
        b = p.getBodyUniqueId(i, physicsClientId=client)
        if has_rack(client, b):
            out[body_name(client, b)] = b
    return out


@dataclass(frozen=True)
class RackState:
    position: float  # m, 0 = retracted
    velocity: float  # m/s
    side: int  # +1: out of link_3's +y face, -1: -y

    @property
    def deployed(self) -> bool:
        return self.position >= model.RACK_TRAVEL - DEPLOYED_TOL

    @property
    def retracted(self) -> bool:
        return self.position <= RETRACTED_TOL

    @property
    def moving(self) -> bool:
        return abs(self.velocity) > MOVING_SPEED

    def describe(self) -> str:
        what = "deployed" if self.deployed else "retracted" if self.retracted else \
            "moving" if self.moving else "stopped"
        return f"{what} ({1e3 * self.position:.1f} of {1e3 * model.RACK_TRAVEL:.0f} mm)"


def rack_state(client: int, body: int) -> RackState:
    pos, vel = p.getJointState(body, RACK_JOINT, physicsClientId=client)[:2]
    axis = p.getJointInfo(body, RACK_JOINT, physicsClientId=client)[13]
    return RackState(float(pos), float(vel), 1 if axis[1] > 0 else -1)


def centre_pose(client: int, body: int) -> tuple[np.ndarray, np.ndarray]:
    """World (position, rotation) of the middle of ``body``'s centre link (its CoM frame)."""
    state = p.getLinkState(body, CENTRE, computeForwardKinematics=True,
                           physicsClientId=client)
    return np.array(state[0]), _matrix(state[1])


@dataclass(frozen=True)
class Alignment:
    """Where Y's centre module is relative to where X's rack would join it."""

    offset: np.ndarray  # m, in X's centre-link frame: x along the body, y the gap, z up
    angle: float  # rad

    @property
    def position_error(self) -> float:
        return float(np.linalg.norm(self.offset))

    @property
    def aligned(self) -> bool:
        return self.position_error < ALIGN_POSITION_TOL and self.angle < ALIGN_ANGLE_TOL

    def describe(self) -> str:
        return (f"position error {1e3 * self.position_error:.1f} mm, angle error "
                f"{math.degrees(self.angle):.1f} deg")


def alignment(client: int, x: int, y: int) -> Alignment:
    """Alignment of body ``y``'s centre module to the attached pose of ``x``'s rack."""
    px, rx = centre_pose(client, x)
    py, ry = centre_pose(client, y)
    want_p, want_r = attached_relative(rack_state(client, x).side, rack_state(client, y).side)
    rel_p = rx.T @ (py - px)
    rel_r = rx.T @ ry
    return Alignment(rel_p - want_p, rotation_angle(want_r.T @ rel_r))


def joint_of(client: int, body: int) -> tuple[int, int] | None:
    """(constraint id, other body) of the attachment joint ``body`` is in, or None."""
    tag = p.getUserDataId(body, TAG, physicsClientId=client)
    if tag < 0:
        return None
    uid = int(p.getUserData(tag, physicsClientId=client).decode())
    try:
        info = p.getConstraintInfo(uid, physicsClientId=client)
    except p.error:
        return None
    if body not in (info[0], info[2]):
        return None
    return uid, info[2] if info[0] == body else info[0]


def constraint_alive(client: int, uid: int) -> tuple[int, int] | None:
    """(parent body, child body) of constraint ``uid`` if the world still has it, else None.

    A constraint id is never reused. PyBullet prints a line when it is gone.
    """
    try:
        p.getConstraintState(uid, physicsClientId=client)
        info = p.getConstraintInfo(uid, physicsClientId=client)
    except p.error:
        return None
    return info[0], info[2]


def find_joint(client: int, a: int, b: int) -> int | None:
    """Id of the attachment constraint between bodies ``a`` and ``b``, or None."""
    found = joint_of(client, a)
    return found[0] if found is not None and found[1] == b else None


@dataclass(frozen=True)
class PairState:
    """The attachment of two snakes as the world has it now."""

    names: tuple[str, str]
    racks: tuple[RackState, RackState]
    alignments: tuple[Alignment, Alignment]  # [0]: b to a's rack, [1]: a to b's rack
    joint: int | None  # constraint id

    @property
    def attached(self) -> bool:
        return self.joint is not None


def pair_state(client: int, a: int, b: int) -> PairState:
    joint = find_joint(client, a, b)
    return PairState((body_name(client, a), body_name(client, b)),
                     (rack_state(client, a), rack_state(client, b)),
                     (alignment(client, a, b), alignment(client, b, a)), joint)


# --- acting on the world ------------------------------------------------------------------

def command_rack(client: int, body: int, deploy: bool) -> None:
    """The SG-90's goal: the rack out (full travel) or in (0), at its speed and force."""
    p.setJointMotorControl2(body, RACK_JOINT, p.POSITION_CONTROL,
                            targetPosition=model.RACK_TRAVEL if deploy else 0.0,
                            force=model.RACK_FORCE, maxVelocity=model.RACK_SPEED,
                            physicsClientId=client)


def _face(pos, orn, side: int) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """(centre, outward normal) of the magnet face of a centre link at (pos, orn)."""
    x, y, z, w = orn  # the link's y axis: 2nd column of the rotation matrix
    ny = (2 * (x * y - w * z) * side, (1 - 2 * (x * x + z * z)) * side,
          2 * (y * z + w * x) * side)
    h = model.LINK_WIDTH / 2.0
    return (pos[0] + h * ny[0], pos[1] + h * ny[1], pos[2] + h * ny[2]), ny


@dataclass(frozen=True)
class Look:
    """One look at a pair, in two calls (``getLinkStates`` of the centre link and the rack
    link per body, as of the last physics step): what the sim's step needs."""

    pos: tuple  # centre-link middles (CoM frames), world
    orn: tuple  # their quaternions
    rack: tuple  # rack positions (m)
    sides: tuple

    @property
    def distance(self) -> float:
        a, b = self.pos
        return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)

    def deployed(self, i: int) -> bool:
        return self.rack[i] >= model.RACK_TRAVEL - DEPLOYED_TOL


def look(client: int, a: int, b: int, side_a: int, side_b: int) -> Look:
    pos, orn, rack = [], [], []
    for body, side in ((a, side_a), (b, side_b)):
        centre, rack_link = p.getLinkStates(body, [CENTRE, RACK_JOINT], physicsClientId=client)
        c, q, r = centre[0], centre[1], rack_link[4]
        _, n = _face(c, q, side)  # the rack's axis; its joint sits at the CoM of link_3
        pos.append(c)
        orn.append(q)
        rack.append(sum((r[i] - c[i]) * n[i] for i in range(3)))
    return Look(tuple(pos), tuple(orn), tuple(rack), (side_a, side_b))


def magnet_forces(lk: Look):
    """(force in N, a's face centre, b's face centre, force on a as a vector) or None."""
    fa, na = _face(lk.pos[0], lk.orn[0], lk.sides[0])
    fb, nb = _face(lk.pos[1], lk.orn[1], lk.sides[1])
    if na[0] * nb[0] + na[1] * nb[1] + na[2] * nb[2] > FACING_COS:
        return None
    d = [fb[i] - fa[i] for i in range(3)]
    force = magnet_force(math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2))
    if force <= 0.0:
        return None
    d = [d[i] + 0.001 * na[i] for i in range(3)]  # along a's normal when the faces touch
    k = force / math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    return force, fa, fb, [k * v for v in d]


def _push(client: int, a: int, b: int, forces) -> float:
    if forces is None:
        return 0.0
    force, fa, fb, f = forces
    p.applyExternalForce(a, CENTRE, f, fa, p.WORLD_FRAME, physicsClientId=client)
    p.applyExternalForce(b, CENTRE, [-v for v in f], fb, p.WORLD_FRAME, physicsClientId=client)
    return force


def apply_magnets(client: int, a: int, b: int, side_a: int | None = None,
                  side_b: int | None = None) -> float:
    """Apply this physics step's magnet forces between ``a``'s and ``b``'s centre links.

    Returns the force (N) applied to each (0 when out of range or not facing).
    ``side_a`` / ``side_b``: the rack sides if known (else read from the bodies).
    """
    side_a = rack_state(client, a).side if side_a is None else side_a
    side_b = rack_state(client, b).side if side_b is None else side_b
    return _push(client, a, b, magnet_forces(look(client, a, b, side_a, side_b)))


def _create_joint(client: int, a: int, b: int) -> int:
    sa, sb = rack_state(client, a).side, rack_state(client, b).side
    # the joint frame: the middle of a's magnet face; b's face turned as attached_relative
    parent_orn = p.getQuaternionFromEuler([0, 0, math.pi]) if sa == sb else (0, 0, 0, 1)
    h = (model.LINK_WIDTH + FACE_GAP) / 2.0
    uid = p.createConstraint(a, CENTRE, b, CENTRE, p.JOINT_FIXED, [0, 0, 0],
                             [0, sa * h, 0], [0, sb * h, 0],
                             parentFrameOrientation=parent_orn, physicsClientId=client)
    p.changeConstraint(uid, maxForce=JOINT_MAX_FORCE, physicsClientId=client)
    for body in (a, b):
        p.addUserData(body, TAG, str(uid), physicsClientId=client)
    return uid


def _remove_joint(client: int, a: int, b: int, uid: int) -> None:
    p.removeConstraint(uid, physicsClientId=client)
    for body in (a, b):
        tag = p.getUserDataId(body, TAG, physicsClientId=client)
        if tag >= 0:
            p.removeUserData(tag, physicsClientId=client)


def _aligned(lk: Look, i: int) -> bool:
    """Whether the other module is aligned to rack ``i``'s attached pose (0: a's, 1: b's)."""
    j = 1 - i
    rx, ry = _matrix(lk.orn[i]), _matrix(lk.orn[j])
    want_p, want_r = attached_relative(lk.sides[i], lk.sides[j])
    rel = rx.T @ (np.array(lk.pos[j]) - np.array(lk.pos[i]))
    return Alignment(rel - want_p, rotation_angle(want_r.T @ rx.T @ ry)).aligned


def update_joint(client: int, a: int, b: int, lk: Look | None = None) -> int | None:
    """Make or remove the joint of ``a`` and ``b`` as the racks and alignment say.

    Made when a rack is deployed while the other module is aligned to it; removed when
    neither rack is deployed. Only the client that steps the world calls it (the sim).
    Returns the joint's constraint id or None.
    """
    if lk is None:
        lk = look(client, a, b, rack_state(client, a).side, rack_state(client, b).side)
    out_a, out_b = lk.deployed(0), lk.deployed(1)
    uid = find_joint(client, a, b)
    if uid is not None:
        if not (out_a or out_b):
            _remove_joint(client, a, b, uid)
            return None
        return uid
    if not (out_a or out_b):
        return None
    if any(p.getUserDataId(x, TAG, physicsClientId=client) >= 0 for x in (a, b)):
        return None  # one of them is joined to a third snake already
    if (out_a and _aligned(lk, 0)) or (out_b and _aligned(lk, 1)):
        return _create_joint(client, a, b)
    return None


# Steps between looks at a pair (the sim's own client pays a round trip to its server
# thread per call, which is what limits the sim's speed on a loaded machine: see World).
NEAR = model.LINK_WIDTH + FACE_GAP + CAPTURE_RANGE + 0.020  # m between the centres
NEAR_EVERY = 4  # steps (60 Hz) while near: the magnets' forces are updated at this rate
FAR_EVERY = 24  # steps (0.1 s at 240 Hz) while the centre links are further than NEAR
JOINED_EVERY = 6  # steps (25 ms) while joined: only a retracting rack changes anything


def step_pair(client: int, a: int, b: int, side_a: int, side_b: int):
    """One look at the pair before a physics step: the joint made or removed, and the
    magnets' forces. Returns (steps until the next look, forces or None); the caller
    applies the forces (:func:`push`) before every step until then. No magnets while
    joined: the joint holds the faces together and the pull is internal to the pair."""
    lk = look(client, a, b, side_a, side_b)
    if update_joint(client, a, b, lk) is not None:
        return JOINED_EVERY, None
    if lk.distance >= NEAR:
        return FAR_EVERY, None
    return NEAR_EVERY, magnet_forces(lk)


def push(client: int, a: int, b: int, forces) -> float:
    """Apply magnet ``forces`` (from :func:`magnet_forces`) for the next physics step."""
    return _push(client, a, b, forces)
