"""The simulated world: a ground plane and the snakes on one PyBullet client, no ROS.

:class:`World` builds and steps the world on any PyBullet client: the sim node's own
(``p.DIRECT``, or ``p.GUI``; :mod:`requbis_sim.sim_node`, the only process that touches
PyBullet), and ``p.DIRECT`` clients in tests, benchmarks and the world harnesses
(:mod:`requbis_sim.keyframe_runner`, :mod:`requbis_sim.quadruped_runner`).

- ``physics_rate`` (240 Hz): the fixed physics step; sim time = steps / physics_rate.
- :data:`SOLVER_ITERATIONS` (50, Bullet's default): iterations of its constraint solver a
  step. With 50 the solver does not converge when contacts push a moving joint: a servo
  below its stall torque passes its no-load speed by up to about 30 % (a known defect of the
  servo model). 150 holds it within 3 % but changes the legged gaits' slip (the biped's
  forward walk made a quarter of its progress), so it waits for their retuning
  (docs/DESIGN.md, 2026-12-21).
- ``spawn``: per snake, [x, y, z, yaw] of link_0's frame; default: side by side and
  parallel along +x, y = -0.15 m, +0.15 m, ... (snake_b at +y of snake_a, the side
  snake_a's rack faces), centred on x = 0, lying on the ground.
  :func:`attached_spawns` gives the spawns of two snakes in the attached pose.
- ``lateral_friction``: Coulomb friction coefficient per link (8 values, link_0..7, or one
  for all); default 0.5. Bullet multiplies the two bodies' coefficients and the ground
  plane has 1.0, so this is the effective coefficient against the floor. 0.5 is the middle
  of what aluminium brackets and servo cases give on a hard floor (about 0.3 to 0.6); the
  paper gives no value. It is PyBullet's own default too.
- ``anisotropic_friction``: PyBullet ``changeDynamics(anisotropicFriction=[x, y, z])``
  scales the friction along each link's local x, y, z axes (x runs along the body). One
  3-vector for all links or 8 x 3 values (link_0..7, flattened). Default isotropic
  [1, 1, 1]. Lateral undulation on flat ground only moves the snake forward with low
  friction along the body and high across it, e.g. [0.1, 1, 1] (real snakes get this from
  their scales, snake robots from passive wheels).
- ``self_collision`` (true): links of one snake collide with each other, except a link with
  its parent (they touch at the joint).

The attachment mechanism (racks, magnets, the joint between the centre links) acts in
:meth:`World.step`, see :mod:`requbis_sim.attachment_sim`; :meth:`World.attachment_state`
reads it, :meth:`World.set_rack` commands a rack as a driver does. :meth:`World.place_beside`
moves one snake beside the other in the attached pose (``/sim/align_snakes``).
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import pybullet as p
import pybullet_data

from requbis_ros.core import model, urdf

from . import attachment_sim

DEFAULT_SNAKES = urdf.SNAKES
DEFAULT_LATERAL_FRICTION = 0.5
ISOTROPIC = (1.0, 1.0, 1.0)
SNAKE_SPACING = 0.30  # m between the snakes' centre lines (y)


@dataclass(frozen=True)
class Spawn:
    """Where a snake starts: link_0's frame at (x, y, z), turned by yaw about z."""

    x: float
    y: float
    z: float
    yaw: float = 0.0

    def as_list(self) -> list[float]:
        return [self.x, self.y, self.z, self.yaw]


def default_spawn(index: int) -> Spawn:
    """Snake ``index`` lying straight along +x, y = -0.15 + 0.30 index, centred on x = 0:
    snake_b at +y of snake_a, the side its rack faces (model.RACK_SIDES).

    z = half the body height: the boxes (and the feet's posts) then rest on the plane.
    """
    half_length = 3 * model.NORMAL_LINK  # link_0's frame to the middle of the body
    return Spawn(-half_length, -SNAKE_SPACING / 2 + SNAKE_SPACING * index,
                 model.LINK_HEIGHT / 2)


def attached_spawns(first: str = "snake_a", second: str = "snake_b",
                    at: Spawn | None = None, gap: float = 0.0,
                    offset: Sequence[float] = (0.0, 0.0, 0.0),
                    turn: float = 0.0) -> dict[str, Spawn]:
    """Spawns that put ``second`` where ``first``'s rack joins it, lying straight.

    ``at``: ``first``'s spawn (default: straight along +x centred on x = 0, y = 0). The
    second's centre module is then in the attached pose (side by side, magnet faces
    touching; see :func:`requbis_sim.attachment_sim.attached_relative`), moved by ``gap`` m
    more between the faces, by ``offset`` (x, y, z in ``first``'s frame, m) and turned by
    ``turn`` rad about z. ``World(client, spawn=attached_spawns())``.
    """
    if at is None:
        at = Spawn(-3 * model.NORMAL_LINK, 0.0, model.LINK_HEIGHT / 2)
    side_a, side_b = model.rack_side(first), model.rack_side(second)
    rel_p, rel_r = attachment_sim.attached_relative(side_a, side_b)
    rel_p = rel_p + np.array([0.0, side_a * gap, 0.0]) + np.asarray(offset, dtype=float)
    rel_yaw = math.atan2(rel_r[1, 0], rel_r[0, 0]) + turn
    # the centre link's middle in link_0's frame, straight pose
    mid = model.link_frames(np.zeros(model.N_JOINTS))[model.CENTRE_LINK][:3, 3] + \
        model.link_com(model.CENTRE_LINK)
    c, s = math.cos(at.yaw), math.sin(at.yaw)
    rot_a = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre_a = np.array([at.x, at.y, at.z]) + rot_a @ mid
    yaw_b = at.yaw + rel_yaw
    c, s = math.cos(yaw_b), math.sin(yaw_b)
    rot_b = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    base_b = centre_a + rot_a @ rel_p - rot_b @ mid
    return {first: at, second: Spawn(*map(float, base_b), yaw_b)}


def _per_link(name: str, values, width: int) -> np.ndarray:
    """``values`` as an (N_LINKS, width) array: one row for all links, or one per link."""
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.size == width:
        a = np.tile(a, model.N_LINKS)
    if a.size != width * model.N_LINKS:
        raise ValueError(f"{name}: need {width} or {width * model.N_LINKS} values, got {a.size}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"{name}: values must be finite and >= 0")
    return a.reshape(model.N_LINKS, width)


SOLVER_ITERATIONS = 50  # Bullet's constraint solver per step (see the module doc)


class World:
    """Ground plane and snakes on a PyBullet client; :meth:`load` once, then :meth:`step`.

    The joints start at 0 and the servos hold 0 (position control at the servo limits)
    until a driver sets other targets.
    """

    def __init__(self, client_id: int, snakes: Sequence[str] = DEFAULT_SNAKES,
                 spawn: Mapping[str, Spawn] | None = None, physics_rate: float = 240.0,
                 lateral_friction=DEFAULT_LATERAL_FRICTION, anisotropic_friction=ISOTROPIC,
                 self_collision: bool = True, gravity: float = -9.81):
        if physics_rate <= 0 or not math.isfinite(physics_rate):
            raise ValueError(f"physics_rate must be > 0, got {physics_rate}")
        if len(set(snakes)) != len(snakes) or not snakes:
            raise ValueError(f"snakes must be distinct names, got {list(snakes)}")
        self.client_id = client_id
        self.snakes = list(snakes)
        spawn = dict(spawn or {})
        self.spawn = {s: spawn.get(s, default_spawn(i)) for i, s in enumerate(self.snakes)}
        self.physics_rate = float(physics_rate)
        self.lateral_friction = _per_link("lateral_friction", lateral_friction, 1)[:, 0]
        self.anisotropic_friction = _per_link("anisotropic_friction", anisotropic_friction, 3)
        self.self_collision = bool(self_collision)
        self.gravity = float(gravity)
        self.bodies: dict[str, int] = {}
        self.plane: int | None = None
        self.steps = 0
        self._pair_list: list | None = None  # the bodies' rack sides: fixed by their URDF
        self._next_look: list[int] = []  # step of the next look at each pair (a schedule)
        self._forces: list = []  # the magnets' forces of each pair's last look

    @classmethod
    def create(cls, client_id: int, **kwargs) -> "World":
        world = cls(client_id, **kwargs)
        world.load()
        return world

    @property
    def sim_time(self) -> float:
        return self.steps / self.physics_rate

    def load(self) -> None:
        c = self.client_id
        p.setGravity(0, 0, self.gravity, physicsClientId=c)
        p.setTimeStep(1.0 / self.physics_rate, physicsClientId=c)
        p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS, physicsClientId=c)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        self.plane = p.loadURDF("plane.urdf", physicsClientId=c)
        flags = 0
        if self.self_collision:
            flags = p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        lo, hi = model.joint_limits()
        with tempfile.TemporaryDirectory(prefix="requbis-urdf-") as d:
            for snake in self.snakes:
                path = os.path.join(d, f"{snake}.urdf")
                with open(path, "w") as f:
                    f.write(urdf.render(snake))
                s = self.spawn[snake]
                body = p.loadURDF(path, [s.x, s.y, s.z], p.getQuaternionFromEuler([0, 0, s.yaw]),
                                  flags=flags, physicsClientId=c)
                self.bodies[snake] = body
                self._init_body(body)

    def _init_body(self, body: int) -> None:
        c = self.client_id
        effort, speed = model.effort_limits(), model.velocity_limits()
        for j in range(model.N_JOINTS):
            p.resetJointState(body, j, 0.0, 0.0, physicsClientId=c)
            p.setJointMotorControl2(body, j, p.POSITION_CONTROL, targetPosition=0.0,
                                    force=float(effort[j]), maxVelocity=float(speed[j]),
                                    physicsClientId=c)
        if attachment_sim.has_rack(c, body):  # retracted, its SG-90 holding it there
            p.resetJointState(body, attachment_sim.RACK_JOINT, 0.0, 0.0, physicsClientId=c)
            attachment_sim.command_rack(c, body, deploy=False)
        for i in range(model.N_LINKS):  # URDF link_i is PyBullet link i - 1 (base = -1)
            p.changeDynamics(body, i - 1, lateralFriction=float(self.lateral_friction[i]),
                             anisotropicFriction=[float(v) for v in self.anisotropic_friction[i]],
                             physicsClientId=c)

    def step(self, n: int = 1) -> None:
        """``n`` physics steps; before each the attachment mechanism acts (magnets, joint:
        :func:`requbis_sim.attachment_sim.step_pair`) between every pair of snakes.

        It looks at a pair (two calls) every 4 steps while their centre links are near
        (within attachment_sim.NEAR; the magnets' forces, updated at each look, are applied
        every step), every 6 steps while they are joined and every 24 steps otherwise. The
        schedule is part of the mechanism's measured behaviour (the magnets' update rate),
        the same in the sim node and in the DIRECT harnesses.
        """
        pairs = self._pairs()
        c = self.client_id
        for _ in range(n):
            for i, (a, b, side_a, side_b) in enumerate(pairs):
                if self.steps >= self._next_look[i]:
                    every, self._forces[i] = attachment_sim.step_pair(c, a, b, side_a, side_b)
                    self._next_look[i] = self.steps + every
                if self._forces[i] is not None:
                    attachment_sim.push(c, a, b, self._forces[i])
            p.stepSimulation(physicsClientId=c)
            self.steps += 1

    def _pairs(self) -> list[tuple[int, int, int, int]]:
        """(body, body, rack side, rack side) of every pair of snakes with racks."""
        if self._pair_list is None:
            c = self.client_id
            bodies = [self.bodies[s] for s in self.snakes
                      if attachment_sim.has_rack(c, self.bodies[s])]
            sides = {b: attachment_sim.rack_state(c, b).side for b in bodies}
            self._pair_list = [(a, b, sides[a], sides[b])
                               for i, a in enumerate(bodies) for b in bodies[i + 1:]]
            self._next_look = [0] * len(self._pair_list)
            self._forces = [None] * len(self._pair_list)
        return self._pair_list

    def attachment_state(self, a: str | None = None,
                         b: str | None = None) -> attachment_sim.PairState:
        """The attachment of snakes ``a`` and ``b`` (default: the first two), read from the
        world: racks, alignment both ways, the joint's constraint id (None: not joined)."""
        a = self.snakes[0] if a is None else a
        b = (self.snakes[1] if a != self.snakes[1] else self.snakes[0]) if b is None else b
        return attachment_sim.pair_state(self.client_id, self.bodies[a], self.bodies[b])

    def place_beside(self, first: str | None = None, second: str | None = None,
                     gap: float = 0.0005,
                     straight_tol: float = model.STRAIGHT_TOLERANCE) -> str:
        """Move ``second`` (default the second snake) to lie straight in the attached pose
        beside ``first`` where it lies now (``gap`` m more between the faces): what the
        paper assumes before attaching ("the location of one snake is known relative to
        the other"). Both must lie straight (every joint within ``straight_tol``, link_0
        level); raises ValueError with the reason otherwise, changing nothing. Returns a
        description of the move."""
        first = self.snakes[0] if first is None else first
        second = (self.snakes[1] if first != self.snakes[1] else self.snakes[0]) \
            if second is None else second
        c = self.client_id
        for snake in (first, second):
            q = self.joint_positions(snake)
            j = int(np.argmax(np.abs(q)))
            if abs(q[j]) > straight_tol:
                raise ValueError(f"{snake} is not lying straight (joint_{j} at "
                                 f"{math.degrees(q[j]):.0f} deg): lie down first (set_mode "
                                 "snake straightens a snake that lies bent)")
        pos, orn = p.getBasePositionAndOrientation(self.bodies[first], physicsClientId=c)
        lpos, lorn = p.getDynamicsInfo(self.bodies[first], -1, physicsClientId=c)[3:5]
        upos, uorn = p.multiplyTransforms(pos, orn, *p.invertTransform(lpos, lorn))
        r = np.array(p.getMatrixFromQuaternion(uorn)).reshape(3, 3)
        if r[2, 2] < math.cos(math.radians(10.0)):
            raise ValueError(f"{first} is not lying flat (link_0 tilted "
                             f"{math.degrees(math.acos(min(1.0, r[2, 2]))):.0f} deg)")
        yaw = math.atan2(r[1, 0], r[0, 0])
        target = attached_spawns(first, second, at=Spawn(*upos, yaw), gap=gap)[second]
        body = self.bodies[second]
        lpos, lorn = p.getDynamicsInfo(body, -1, physicsClientId=c)[3:5]
        bpos, born = p.multiplyTransforms([target.x, target.y, target.z],
                                          p.getQuaternionFromEuler([0.0, 0.0, target.yaw]),
                                          lpos, lorn)
        p.resetBasePositionAndOrientation(body, bpos, born, physicsClientId=c)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for j in range(model.N_JOINTS):
            p.resetJointState(body, j, 0.0, 0.0, physicsClientId=c)
        return (f"{second} placed beside {first}: link_0 at ({target.x:.3f}, {target.y:.3f}) m, "
                f"yaw {math.degrees(target.yaw):.1f} deg")

    def scale_masses(self, snake: str, scales: Sequence[float]) -> None:
        """Scale the masses (and inertias) of ``snake``'s links by ``scales`` (8 factors,
        link_0..7), for robustness runs (:func:`random_variation`)."""
        c, body = self.client_id, self.bodies[snake]
        for i, k in enumerate(scales):  # URDF link_i is PyBullet link i - 1
            info = p.getDynamicsInfo(body, i - 1, physicsClientId=c)
            p.changeDynamics(body, i - 1, mass=info[0] * float(k),
                             localInertiaDiagonal=[v * float(k) for v in info[2]],
                             physicsClientId=c)

    def set_rack(self, snake: str, deploy: bool) -> None:
        """Command ``snake``'s rack out or in (what its driver does through the backend)."""
        attachment_sim.command_rack(self.client_id, self.bodies[snake], deploy)

    def render(self, width: int, height: int, distance: float = 1.6) -> np.ndarray:
        """RGB image (height, width, 3) from PyBullet's TinyRenderer (no display needed),
        looking at the middle of the snakes from behind and above."""
        c = self.client_id
        target = np.mean([self.centre_link_pose(s)[0] for s in self.snakes], axis=0)
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[float(target[0]), float(target[1]), 0.0], distance=distance,
            yaw=35.0, pitch=-35.0, roll=0.0, upAxisIndex=2)
        proj = p.computeProjectionMatrixFOV(fov=50.0, aspect=width / height, nearVal=0.05,
                                            farVal=10.0)
        _, _, rgba, _, _ = p.getCameraImage(width, height, view, proj,
                                            renderer=p.ER_TINY_RENDERER, physicsClientId=c)
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]

    def centre_link_pose(self, snake: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """World position and quaternion (x, y, z, w) of ``<snake>_link_3``'s URDF frame."""
        state = p.getLinkState(self.bodies[snake], model.CENTRE_LINK - 1,
                               computeForwardKinematics=True, physicsClientId=self.client_id)
        return tuple(state[4]), tuple(state[5])

    def joint_positions(self, snake: str) -> np.ndarray:
        states = p.getJointStates(self.bodies[snake], list(range(model.N_JOINTS)),
                                  physicsClientId=self.client_id)
        return np.array([s[0] for s in states])

    def command_wave(self, t: float, amplitude: float = 0.5, omega: float = 2.618) -> None:
        """Servo goals of a travelling wave on joints 1..5 of every snake (terminal joints 0).

        The load of a crawling gait, for benchmarks: one ``setJointMotorControl2`` per joint,
        as the drivers send.
        """
        effort, speed = model.effort_limits(), model.velocity_limits()
        for body in self.bodies.values():
            for j in range(model.N_JOINTS):
                goal = 0.0 if j in (0, model.N_JOINTS - 1) else \
                    amplitude * math.sin(omega * t + j * 2.0 * math.pi / 3.0)
                p.setJointMotorControl2(body, j, p.POSITION_CONTROL, targetPosition=goal,
                                        force=float(effort[j]), maxVelocity=float(speed[j]),
                                        physicsClientId=self.client_id)

    @classmethod
    def benchmark_raw(cls, seconds: float = 5.0, warmup: int = 240, **world_kwargs) -> float:
        """Real-time factor of PyBullet alone stepping this world as fast as it can.

        A DIRECT client, the same bodies and physics rate as the node (``world_kwargs`` as
        for the constructor), motor commands (:meth:`command_wave`) before every step, no
        ROS. Runs for ``seconds`` of wall time after ``warmup`` steps.
        """
        c = p.connect(p.DIRECT)
        try:
            world = cls.create(c, **world_kwargs)
            for _ in range(warmup):
                world.command_wave(world.sim_time)
                world.step()
            t0, sim0 = time.perf_counter(), world.sim_time
            while True:
                for _ in range(24):
                    world.command_wave(world.sim_time)
                    world.step()
                wall = time.perf_counter() - t0
                if wall >= seconds:
                    return (world.sim_time - sim0) / wall
        finally:
            p.disconnect(physicsClientId=c)


def random_variation(rng: np.random.Generator | None, snakes: Sequence[str],
                     spread: float = 0.1, friction: float = DEFAULT_LATERAL_FRICTION
                     ) -> tuple[np.ndarray, dict[str, np.ndarray] | None]:
    """The robustness runs' world: (``lateral_friction`` per link, {snake: mass scale per
    link} for :meth:`World.scale_masses`), each factor drawn from U(1 - spread, 1 + spread)
    (the friction's first, then each snake's masses); ``rng`` None: the nominal world
    (``friction`` on every link, masses as modelled: None)."""
    if rng is None:
        return np.full(model.N_LINKS, friction), None
    lo, hi = 1.0 - spread, 1.0 + spread
    return (friction * rng.uniform(lo, hi, model.N_LINKS),
            {s: rng.uniform(lo, hi, model.N_LINKS) for s in snakes})


def measure_step_rate(steps: int = 2000, warmup: int = 240, **world_kwargs) -> float:
    """Raw stepping speed of the idle world (steps per wall second) on a DIRECT client.

    Divided by the physics rate, it is the real-time factor the world could reach with
    nothing else running (no ROS, no motor commands).
    """
    c = p.connect(p.DIRECT)
    try:
        world = World.create(c, **world_kwargs)
        world.step(warmup)
        t0 = time.perf_counter()
        world.step(steps)
        return steps / (time.perf_counter() - t0)
    finally:
        p.disconnect(physicsClientId=c)
