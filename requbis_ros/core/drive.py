"""Velocity commands (geometry_msgs/Twist's numbers) to gait parameters, per mode (no ROS).

A command is (vx, vy, wz): m/s and rad/s in the agent's base frame, REP 103 axes (x
forward, y left, z up; positive wz turns counter-clockwise seen from above). A planner
returns what to play, what it expects the agent to do, and, per axis, what it limited and
why (:class:`Limit`); a command the mode cannot do at all is refused with a reason
(``refused``), never silently clamped. Non-finite numbers raise :class:`DriveError`.

Snakes (:class:`SnakeDrive`), base = the virtual chassis (:func:`odometry.snake_chassis`,
x from foot A towards foot B). Gait families, each a steerable wave
(:class:`requbis_ros.core.steering.WaveParams`) with a steering input u in [-1, 1]:

- ``crawl`` (linear.x): linear progression without the terminal modifier (the vertical wave
  of the paper, 60 deg, 120 deg apart), direction +1 forward (towards foot B), -1 back;
  u adds a bias on the lateral joints 2 and 4 (the offset serpenoid) and a small lateral
  wave at the same frequency (``ax``, ``dx``, ``phx``); measured, the two add up and turn
  the crawl 3-4 times more than the bias alone before the snake tips over (docs/drive.md).
- ``roll`` (linear.y): rolling, 45 deg, lateral and vertical joints in phase quadrature
  (phi = +90 deg rolls to +y, -90 deg to -y); u tapers the amplitude along the body
  (conical rolling), so one end rolls further and the roll turns.
- ``undulation`` (linear.x, only with friction low along the body: ``anisotropic``): lateral
  undulation with a bias (Bing et al. 2017, biased slithering).

The displacement per cycle of every family is calibrated in the DIRECT world
(``python -m requbis_ros.bench_drive calibrate`` writes ``config/drive.yaml``) as a table
over the speed factor and u per direction; velocities are the per-cycle motion times the
cycles per second (speed / period). The mapping inverts the table: the curvature wz / v
picks u, then v picks the speed. linear.x and linear.y do not compose in snake mode (two
different gaits): the larger share of its gait's reach is kept, the other limited to 0.
Turning in place is refused: every snake gait here turns along an arc.

The legged planners are in :mod:`requbis_ros.core.quad_drive` (quadruped) and
:mod:`requbis_ros.core.biped_drive` (biped); they share :class:`Twist`, :class:`Limit`.
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np
import yaml

from .odometry import NO_SLIP, BipedSlip, NoiseRates, SnakeOdometry, se2_log_many
from .steering import DriveMotion, WaveParams

CONFIG = pathlib.Path(__file__).resolve().parents[2] / "config" / "drive.yaml"
AXES = ("linear.x", "linear.y", "angular.z")
EPS_LINEAR = 1e-4  # m/s: below this a linear axis is 0
EPS_ANGULAR = 1e-3  # rad/s
TIPPED_DEG = 60.0  # link_3 past this roll/pitch in the calibration: the snake fell on its side


class DriveError(ValueError):
    """A command that is not a command (non-finite numbers); nothing changes."""


@dataclass(frozen=True)
class Twist:
    vx: float = 0.0  # m/s, linear.x
    vy: float = 0.0  # m/s, linear.y
    wz: float = 0.0  # rad/s, angular.z

    def __post_init__(self):
        for name in ("vx", "vy", "wz"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise DriveError(f"{name} = {v!r} is not a finite number")

    def value(self, axis: str) -> float:
        return {"linear.x": self.vx, "linear.y": self.vy, "angular.z": self.wz}[axis]

    def is_zero(self) -> bool:
        return (abs(self.vx) < EPS_LINEAR and abs(self.vy) < EPS_LINEAR
                and abs(self.wz) < EPS_ANGULAR)

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.vx, self.vy, self.wz)


@dataclass(frozen=True)
class Limit:
    """One axis the planner could not give as asked: what was asked, what it expects to
    get instead, and why."""

    axis: str
    requested: float
    applied: float
    reason: str

    def __str__(self) -> str:
        unit = "rad/s" if self.axis == "angular.z" else "m/s"
        return (f"{self.axis} {self.requested:+.4g} -> {self.applied:+.4g} {unit}: "
                f"{self.reason}")


# --- snake calibration ------------------------------------------------------------------


@dataclass(frozen=True)
class Family:
    """A steerable snake gait: its wave at u = 0 and what u = +1 adds, per direction
    (+1 / -1: the sign given to ``direction`` (crawl, undulation) or to ``phi`` (roll))."""

    name: str
    axis: str  # "linear.x" or "linear.y": the axis it carries
    wave: WaveParams  # u = 0, direction +1 (roll: phi > 0)
    steer: Mapping[int, Mapping[str, float]]  # sign -> {field: value at u = +1}
    flip: str = "direction"  # the field the sign flips: "direction" or "phi"
    anisotropic: bool = False  # needs friction low along the body (undulation)
    steerable: bool = True  # False: u stays 0 (calibrated at u = 0 only)

    def params(self, sign: int, u: float) -> WaveParams:
        sign = 1 if sign >= 0 else -1
        p = self.wave
        if self.flip == "phi":
            p = replace(p, phi=sign * abs(p.phi))
        else:
            p = replace(p, direction=float(sign))
        return replace(p, **{k: float(u) * v for k, v in self.steer[sign].items()})


D = math.radians
FAMILIES: dict[str, Family] = {
    "crawl": Family("crawl", "linear.x",
                    WaveParams(ay=D(60), dy=D(120), dx=D(22.5), phx=D(-45)),
                    {+1: {"bias": D(10), "ax": D(12)}, -1: {"bias": D(8), "ax": D(6)}}),
    # rolling is not steered: measured, a taper of 0.2-1.0 x 0.4 turns it by -3 to +20 deg
    # a cycle, jumping between states with the sign of neither the taper nor the speed
    # (docs/drive.md); so linear.y does not compose with angular.z
    "roll": Family("roll", "linear.y", WaveParams(ax=D(45), ay=D(45), phi=D(90)),
                   {+1: {}, -1: {}}, flip="phi", steerable=False),
    "undulation": Family("undulation", "linear.x", WaveParams(ax=D(60), dx=D(120)),
                         {+1: {"bias": D(30)}, -1: {"bias": D(30)}}, anisotropic=True),
}


@dataclass
class Table:
    """Per-cycle motion of one family in one direction: arrays [speed][u]."""

    speeds: np.ndarray
    steers: np.ndarray
    dx: np.ndarray  # m per cycle, chassis frame at the cycle's start
    dy: np.ndarray
    dyaw: np.ndarray  # rad per cycle
    tipped: np.ndarray  # bool

    def valid_steer(self) -> tuple[float, float]:
        """The widest u range around 0 where no calibrated speed tipped the snake over."""
        ok = ~self.tipped.any(axis=0)
        i0 = int(np.argmin(np.abs(self.steers)))
        if not ok[i0]:
            return 0.0, 0.0
        lo = hi = i0
        while lo > 0 and ok[lo - 1]:
            lo -= 1
        while hi < len(ok) - 1 and ok[hi + 1]:
            hi += 1
        return float(self.steers[lo]), float(self.steers[hi])

    def per_cycle(self, speed, u) -> np.ndarray:
        """Bilinear (dx, dy, dyaw) at speed factor(s) and u(s) (broadcast); below the
        lowest calibrated speed the lowest speed's (a quasi-static gait), above the top
        speed the top's."""
        s = np.clip(np.asarray(speed, float), self.speeds[0], self.speeds[-1])
        u = np.clip(np.asarray(u, float), self.steers[0], self.steers[-1])
        s, u = np.broadcast_arrays(s, u)
        i, fs = _cell(self.speeds, s)
        j, fu = _cell(self.steers, u)
        j1 = np.minimum(j + 1, len(self.steers) - 1)
        i1 = np.minimum(i + 1, len(self.speeds) - 1)
        out = []
        for a in (self.dx, self.dy, self.dyaw):
            v = ((1 - fs) * (1 - fu) * a[i, j] + fs * (1 - fu) * a[i1, j]
                 + (1 - fs) * fu * a[i, j1] + fs * fu * a[i1, j1])
            out.append(v)
        return np.stack(out, axis=-1)


def _cell(grid: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the grid cell holding x and the fraction across it (0 for a one-point grid)."""
    if len(grid) == 1:
        return np.zeros(x.shape, int), np.zeros(x.shape)
    i = np.clip(np.searchsorted(grid, x, side="right") - 1, 0, len(grid) - 2)
    return i, (x - grid[i]) / (grid[i + 1] - grid[i])


BIPED_GAITS = ("turn", "twist_walk", "sidestep")  # biped_drive's gaits


@dataclass(frozen=True)
class SlipTable:
    """A biped gait's slip factors (:class:`~requbis_ros.core.odometry.BipedSlip`) over
    the calibrated speed factors; between them linear, outside them the nearest."""

    speeds: tuple
    yaw: tuple
    translation: tuple
    drift: tuple  # rad per second of gait time
    heading: tuple  # rad

    def at(self, speed: float) -> BipedSlip:
        s = float(speed)
        return BipedSlip(float(np.interp(s, self.speeds, self.yaw)),
                         float(np.interp(s, self.speeds, self.translation)),
                         float(np.interp(s, self.speeds, self.drift)),
                         float(np.interp(s, self.speeds, self.heading)))


@dataclass
class Calibration:
    """config/drive.yaml, read: per snake family its definition and a table per
    direction; per biped gait and direction its slip factors over speed (``biped``)."""

    families: dict = field(default_factory=dict)  # name -> Family
    tables: dict = field(default_factory=dict)  # (name, sign) -> Table
    meta: dict = field(default_factory=dict)
    spread: dict = field(default_factory=dict)  # (name, sign) -> spread_m table or None
    biped: dict = field(default_factory=dict)  # (gait, sign) -> SlipTable

    def biped_slip(self, gait: str, sign: int, speed: float = 1.0) -> BipedSlip:
        """The slip of biped ``gait`` in direction ``sign`` at ``speed``; none (factors 1)
        for a gait the calibration does not have."""
        t = self.biped.get((gait, 1 if sign >= 0 else -1))
        return NO_SLIP if t is None else t.at(speed)

    def snake_noise(self, families) -> NoiseRates:
        """Noise rates of the snake odometry playing ``families``: x and y from the
        calibration's spread (the standard deviation of a cycle's planar displacement,
        half its square on each axis, per metre of the cycles' displacement: sum
        spread^2 / 2 / sum |displacement| over the cells that did not tip), the worst of
        the families and directions; the yaw's from the measured odometry error (the
        calibration keeps no yaw spread)."""
        rates, used = [], []
        for name in families:
            for sign in (+1, -1):
                sp, tb = self.spread.get((name, sign)), self.tables.get((name, sign))
                if sp is None or tb is None:
                    continue
                ok = ~tb.tipped
                dist = np.hypot(tb.dx, tb.dy)[ok]
                if dist.sum() > 0:
                    rates.append(float((sp[ok] ** 2).sum() / 2 / dist.sum()))
                    used.append(f"{name} {'plus' if sign > 0 else 'minus'}")
        if not rates:
            raise ValueError(f"drive.yaml: no spread_m for {list(families)}")
        k = int(np.argmax(rates))
        return NoiseRates(xy_per_m=rates[k], yaw_per_m=SNAKE_YAW_PER_M, source=(
            f"x, y: config/drive.yaml's spread of {used[k]} (the worst of {', '.join(used)}); "
            "yaw: the 1 m square's worst yaw error (docs/drive.md)"))

    @classmethod
    def load(cls, path=CONFIG) -> "Calibration":
        """The file at ``path``; ValueError (with the path) if it is no calibration."""
        loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # the C parser: 20x faster
        try:
            data = yaml.load(pathlib.Path(path).read_text(), Loader=loader)
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: not YAML: {e}") from None
        if not isinstance(data, Mapping):
            raise ValueError(f"{path}: not a mapping (snake:, biped:, ...), "
                             f"got {type(data).__name__}")
        try:
            return cls.from_mapping(data)
        except (KeyError, ValueError, TypeError, AttributeError) as e:
            raise ValueError(f"{path}: {e!r}" if isinstance(e, (KeyError, AttributeError))
                             else f"{path}: {e}") from None

    @classmethod
    def from_mapping(cls, data: Mapping) -> "Calibration":
        out = cls(meta={k: v for k, v in data.items() if k not in ("snake", "biped")})
        for name, fam in (data.get("snake") or {}).items():
            wave = _wave_from(fam["wave"])
            steer = {int(k): {_key(f): _unit(f, v) for f, v in s.items()}
                     for k, s in ((+1, fam["steer"]["plus"]), (-1, fam["steer"]["minus"]))}
            out.families[name] = Family(name, fam["axis"], wave, steer, fam.get("flip",
                                        "direction"), bool(fam.get("anisotropic", False)),
                                        bool(fam.get("steerable", True)))
            for key, sign in (("plus", +1), ("minus", -1)):
                t = fam["tables"][key]
                out.tables[(name, sign)] = Table(
                    np.asarray(fam["speeds"], float), np.asarray(fam["steers"], float),
                    np.asarray(t["dx_m"], float), np.asarray(t["dy_m"], float),
                    np.radians(np.asarray(t["dyaw_deg"], float)),
                    np.asarray(t["tipped"], bool))
                tb = out.tables[(name, sign)]
                shape = (len(tb.speeds), len(tb.steers))
                for what in ("dx", "dy", "dyaw", "tipped"):
                    if getattr(tb, what).shape != shape:
                        raise ValueError(f"drive.yaml: {name}.{key}.{what} is not "
                                         f"{shape[0]} x {shape[1]}")
                if "spread_m" in t:
                    sp = np.asarray(t["spread_m"], float)
                    if sp.shape != shape:
                        raise ValueError(f"drive.yaml: {name}.{key}.spread_m is not "
                                         f"{shape[0]} x {shape[1]}")
                    out.spread[(name, sign)] = sp
        if data.get("biped") is not None:
            out.biped = _biped_from(data["biped"])
        return out


# the snake odometry's yaw rate: the 1 m square's worst varied run (docs/drive.md), 2.6 deg
# off after 6.45 m; the calibration has no yaw spread (its cycles' sd of dyaw is not kept)
SNAKE_YAW_PER_M = math.radians(2.6) ** 2 / 6.45


def _number_list(where: str, v, n: int | None = None) -> tuple:
    if not isinstance(v, (list, tuple)) or not v or (n is not None and len(v) != n):
        want = f"a list of {n} numbers" if n else "a non-empty list of numbers"
        raise ValueError(f"drive.yaml: {where}: {want}, not {v!r}")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ValueError(f"drive.yaml: {where}: {x!r} is not a finite number")
    return tuple(float(x) for x in v)


def _biped_from(d) -> dict:
    """drive.yaml's ``biped:`` (bench_drive.calibrate's): {(gait, sign): SlipTable};
    ValueError naming the entry that is malformed."""
    if not isinstance(d, Mapping) or not isinstance(d.get("gaits"), Mapping):
        raise ValueError("drive.yaml: biped: expected a mapping with 'gaits'")
    out = {}
    for gait, dirs in d["gaits"].items():
        if gait not in BIPED_GAITS:
            raise ValueError(f"drive.yaml: biped.gaits.{gait}: not a biped gait "
                             f"({', '.join(BIPED_GAITS)})")
        if not isinstance(dirs, Mapping) or not dirs or set(dirs) - {"plus", "minus"}:
            raise ValueError(f"drive.yaml: biped.gaits.{gait}: expected 'plus' and/or "
                             f"'minus', not {dirs!r}")
        for key, e in dirs.items():
            where = f"biped.gaits.{gait}.{key}"
            if not isinstance(e, Mapping):
                raise ValueError(f"drive.yaml: {where}: expected a mapping, not {e!r}")
            for f in ("speeds", "yaw", "translation", "heading_deg", "drift_deg_s"):
                if f not in e:
                    raise ValueError(f"drive.yaml: {where}: no {f!r}")
            speeds = _number_list(f"{where}.speeds", e["speeds"])
            if list(speeds) != sorted(set(speeds)) or speeds[0] <= 0:
                raise ValueError(f"drive.yaml: {where}.speeds: not increasing and > 0: "
                                 f"{list(speeds)}")
            yaw = _number_list(f"{where}.yaw", e["yaw"], len(speeds))
            tr = _number_list(f"{where}.translation", e["translation"], len(speeds))
            drift = tuple(math.radians(v) for v in _number_list(
                f"{where}.drift_deg_s", e["drift_deg_s"], len(speeds)))
            heading = tuple(math.radians(v) for v in _number_list(
                f"{where}.heading_deg", e["heading_deg"], len(speeds)))
            for a, b, c, h in zip(yaw, tr, drift, heading):
                try:
                    BipedSlip(a, b, c, h)
                except ValueError as err:
                    raise ValueError(f"drive.yaml: {where}: {err}") from None
            out[(gait, +1 if key == "plus" else -1)] = SlipTable(speeds, yaw, tr, drift,
                                                                 heading)
    return out


_ANGLE_FIELDS = ("ax", "ay", "dx", "dy", "phi", "phx", "bias")


def _unit(name: str, value) -> float:
    return math.radians(float(value)) if name.endswith("_deg") else float(value)


def _key(name: str) -> str:
    return name[:-4] if name.endswith("_deg") else name


def _wave_from(d: Mapping) -> WaveParams:
    return WaveParams(**{_key(k): _unit(k, v) for k, v in d.items()})


def wave_to_mapping(p: WaveParams) -> dict:
    """A WaveParams as YAML-friendly numbers (angles in degrees, only non-default)."""
    out = {}
    for f in ("ax", "ay", "dx", "dy", "phi", "phx", "w", "bias", "taper", "direction",
              "modifier"):
        v = getattr(p, f)
        if v == getattr(WaveParams(), f):
            continue
        out[f + "_deg" if f in _ANGLE_FIELDS else f] = round(
            math.degrees(v) if f in _ANGLE_FIELDS else v, 6)
    return out


def steer_to_mapping(s: Mapping[str, float]) -> dict:
    return {(k + "_deg" if k in _ANGLE_FIELDS else k):
            round(math.degrees(v) if k in _ANGLE_FIELDS else v, 6) for k, v in s.items()}


# --- the snake planner ------------------------------------------------------------------


@dataclass(frozen=True)
class SnakePlan:
    """What a snake plays for a command: ``params`` at ``speed`` (gait time per second;
    0 = hold the pose, the phase stops), the calibrated ``per_cycle`` (dx, dy, dyaw) the
    odometry integrates, the velocities it expects, and what it limited."""

    gait: str  # a family name, or "stop"
    params: WaveParams | None
    speed: float
    per_cycle: tuple[float, float, float]
    expected: Twist
    steer: float = 0.0
    sign: int = 1
    limits: tuple = ()
    refused: str = ""

    @property
    def cycles_per_second(self) -> float:
        return 0.0 if self.params is None else self.speed / self.params.period()


class SnakeDrive:
    """Twist -> :class:`SnakePlan` for one snake (module doc).

    ``linear``: the family for linear.x (``crawl``, or ``undulation`` where the friction is
    low along the body); ``lateral``: the family for linear.y (``roll``). ``max_speed``:
    the highest speed factor used (default: the top calibrated speed, within the servos'
    no-load speed for every parameter set)."""

    def __init__(self, calibration: Calibration | None = None, linear: str = "crawl",
                 lateral: str = "roll", max_speed: float | None = None,
                 resolution: tuple[int, int] = (160, 161)):
        self.cal = Calibration.load() if calibration is None else calibration
        for name in (linear, lateral):
            if name not in self.cal.families:
                raise ValueError(f"drive calibration has no gait {name!r} "
                                 f"(has {sorted(self.cal.families)})")
        self.linear, self.lateral = linear, lateral
        self._grids: dict = {}
        for name in (linear, lateral):
            fam = self.cal.families[name]
            for sign in (+1, -1):
                tb = self.cal.tables[(name, sign)]
                lo, hi = tb.valid_steer()
                top = float(tb.speeds[-1]) if max_speed is None else float(max_speed)
                for u in (lo, hi, 0.0):
                    top = min(top, fam.params(sign, u).max_speed())
                s = np.linspace(0.0, top, resolution[0] + 1)[1:]
                us = np.linspace(lo, hi, resolution[1]) if hi > lo else np.array([0.0])
                pc = tb.per_cycle(s[:, None], us[None, :])
                # the mean body twist of a cycle (the arc that ends at its pose)
                tw = se2_log_many(pc)
                rate = s[:, None] / fam.wave.period()
                self._grids[(name, sign)] = (s, us, pc, tw * rate[..., None])

    # the velocity the family gives at its top speed along its axis, straight (u = 0)
    def reach(self, name: str, sign: int) -> float:
        s, us, pc, vel = self._grids[(name, sign)]
        k = self.cal.families[name].axis == "linear.y"
        j = int(np.argmin(np.abs(us)))
        return float(np.max(np.abs(vel[:, j, int(k)])))

    def _sign_for(self, name: str, value: float) -> int:
        """The direction sign whose straight gait moves along ``value``'s sign."""
        k = int(self.cal.families[name].axis == "linear.y")
        for sign in (+1, -1):
            s, us, pc, vel = self._grids[(name, sign)]
            j = int(np.argmin(np.abs(us)))
            if np.sign(np.median(vel[:, j, k])) == np.sign(value):
                return sign
        raise ValueError(f"gait {name} moves the same way in both directions")

    def plan(self, twist: Twist) -> SnakePlan:
        limits: list[Limit] = []
        if twist.is_zero():
            return SnakePlan("stop", None, 0.0, (0.0, 0.0, 0.0), Twist())
        vx, vy, wz = twist.as_tuple()
        moving_x, moving_y = abs(vx) >= EPS_LINEAR, abs(vy) >= EPS_LINEAR
        if not moving_x and not moving_y:
            return SnakePlan("stop", None, 0.0, (0.0, 0.0, 0.0), Twist(), refused=(
                "a snake cannot turn in place: its gaits turn along an arc (the crawl's "
                f"tightest radius is {self.min_radius(self.linear):.2f} m); send "
                "linear.x (or linear.y) with angular.z"))
        if moving_x and moving_y:
            fx = abs(vx) / self.reach(self.linear, self._sign_for(self.linear, vx))
            fy = abs(vy) / self.reach(self.lateral, self._sign_for(self.lateral, vy))
            drop = "linear.y" if fx >= fy else "linear.x"
            limits.append(Limit(drop, twist.value(drop), 0.0, (
                f"linear.x and linear.y do not compose in snake mode ({self.linear} and "
                f"{self.lateral} are different gaits); the larger share of its gait's "
                f"reach is kept ({max(fx, fy):.0%} against {min(fx, fy):.0%})")))
            if drop == "linear.y":
                vy, moving_y = 0.0, False
            else:
                vx, moving_x = 0.0, False
        name = self.linear if moving_x else self.lateral
        v = vx if moving_x else vy
        axis = "linear.x" if moving_x else "linear.y"
        k = 0 if moving_x else 1
        sign = self._sign_for(name, v)
        s, us, pc, vel = self._grids[(name, sign)]
        # 1. u from the curvature wz / v (the cycle's mean twist), at every speed
        with np.errstate(divide="ignore", invalid="ignore"):
            curv = vel[..., 2] / vel[..., k]
        want = wz / v
        # saturated before the speed is chosen (|along - 1e300| is 1e300 at every speed)
        v_req, v = v, math.copysign(min(abs(v), 2.0 * self.reach(name, sign)), v)
        ju = np.argmin(np.abs(curv - want), axis=1)
        rows = np.arange(len(s))
        # 2. the speed whose velocity along the axis is v
        along = vel[rows, ju, k]
        i = int(np.argmin(np.abs(along - v)))
        j = int(ju[i])
        got = vel[i, j]
        fam = self.cal.families[name]
        params = fam.params(sign, float(us[j]))
        exp = Twist(float(got[0]), float(got[1]), float(got[2]))
        # what differs from the request, and why
        top = float(np.max(np.abs(along)))
        if abs(exp.value(axis) - v_req) > max(0.02 * abs(v_req), 2e-4):
            limits.append(Limit(axis, v_req, exp.value(axis), (
                f"beyond the {name}'s reach: at most {top:.4f} m/s at this turn rate "
                f"(speed factor {s[i]:.2f}, the servos' speed or the calibration's top)")))
        if abs(exp.wz - wz) > max(0.05 * abs(wz), 0.005):
            limits.append(Limit("angular.z", wz, exp.wz, self._turn_reason(
                name, sign, float(np.nanmax(np.abs(curv[i]))))))
        other = "linear.y" if moving_x else "linear.x"
        o_req = twist.value(other) if not any(lm.axis == other for lm in limits) else 0.0
        if abs(exp.value(other) - o_req) > max(0.1 * abs(v), 2e-4):
            limits.append(Limit(other, o_req, exp.value(other), (
                f"the {name} slips {'sideways' if moving_x else 'along the body'} while "
                "it turns (calibrated; not commanded)")))
        return SnakePlan(name, params, float(s[i]), tuple(float(x) for x in pc[i, j]), exp,
                         float(us[j]), sign, tuple(limits))

    def _turn_reason(self, name: str, sign: int, cmax: float) -> str:
        fam, tb = self.cal.families[name], self.cal.tables[(name, sign)]
        if not fam.steerable:
            return (f"the {name} is not steered (calibrated at u = 0 only); it turns by its "
                    f"drift, {cmax:.2f} rad per m")
        lo, hi = tb.valid_steer()
        why = ("the snake tipped over beyond u in "
               f"[{lo:+.2f}, {hi:+.2f}] in the calibration" if (lo, hi) != (
                   float(tb.steers[0]), float(tb.steers[-1])) else "its full steering range")
        return (f"the {name} turns at most {cmax:.2f} rad per m travelled (radius "
                f"{1 / cmax if cmax > 0 else math.inf:.2f} m): {why}")

    def min_radius(self, name: str) -> float:
        """The tightest turning radius (m) of ``name`` over its calibrated range."""
        best = math.inf
        for sign in (+1, -1):
            vel = self._grids[(name, sign)][3]
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.hypot(vel[..., 0], vel[..., 1]) / np.abs(vel[..., 2])
            best = min(best, float(np.nanmin(r)))
        return best

    def per_cycle(self, name: str, sign: int, speed: float, u: float) -> np.ndarray:
        """The calibrated (dx, dy, dyaw) of one cycle of ``name`` (for odometry)."""
        return self.cal.tables[(name, sign)].per_cycle(speed, u)


class SnakeDriver:
    """One snake driven by velocity commands: the planner, the motion and the odometry
    together (what a gait node keeps per snake; no ROS).

    :meth:`command` plans a Twist and, unless refused, sends it to the motion (the first
    one starts it from the measured pose ``q0`` with a blend; later ones ramp in within a
    cycle); :meth:`state` / :meth:`points` are the joint setpoints; :meth:`odometry`
    integrates the calibrated per-cycle motion over the phase played since its last
    call, the per-cycle motion blended along each command's ramp as the parameters are."""

    def __init__(self, drive: SnakeDrive, pose=(0.0, 0.0, 0.0)):
        self.drive = drive
        self.motion: DriveMotion | None = None
        self.odom = SnakeOdometry(pose)
        self.plan: SnakePlan | None = None
        self._pc0 = np.zeros(3)  # per-cycle motion at the start of the present ramp
        self._pc1 = np.zeros(3)
        self._t_odom: float | None = None

    def _per_cycle(self, t: float) -> np.ndarray:
        f = self.motion.fraction(t) if self.motion is not None else 1.0
        return (1 - f) * self._pc0 + f * self._pc1

    def command(self, twist: Twist, now: float, q0=None, v0=None) -> SnakePlan:
        """Plan and play ``twist`` from ``now``; ``q0`` / ``v0``: the measured joint state,
        needed for the first command (the blend's start). A refused plan changes nothing."""
        plan = self.drive.plan(twist)
        if plan.refused:
            return plan
        if self.motion is None:
            if plan.params is None:  # stop before anything moved
                return plan
            if q0 is None:
                raise ValueError("the first command needs the measured joint angles q0")
            self.motion = DriveMotion(plan.params, plan.speed, now, q0, v0)
            self._pc0 = self._pc1 = np.asarray(plan.per_cycle, float)
            self._t_odom = now
        else:
            self.odometry(now)
            pc_now = self._per_cycle(now)
            params = plan.params if plan.params is not None else self.motion.target()[0]
            self.motion.command(params, plan.speed, now)
            self._pc0 = pc_now
            if plan.params is not None:
                self._pc1 = np.asarray(plan.per_cycle, float)
        self.plan = plan
        return plan

    def state(self, t: float):
        return self.motion.state(t)

    def points(self, now: float, horizon: float, step: float):
        return self.motion.points(now, horizon, step)

    def odometry(self, now: float, step: float = 0.05) -> np.ndarray:
        """The odometry pose (x, y, yaw) at ``now``, integrated in steps of at most
        ``step`` s of the phase played since the last call."""
        if self.motion is None or self._t_odom is None or now <= self._t_odom:
            return self.odom.pose.copy()
        t0 = self._t_odom
        n = max(1, int(math.ceil((now - t0) / step)))
        for k in range(n):
            a, b = t0 + (now - t0) * k / n, t0 + (now - t0) * (k + 1) / n
            self.odom.advance(self.motion.cycles(a, b), self._per_cycle((a + b) / 2))
        self._t_odom = now
        return self.odom.pose.copy()
