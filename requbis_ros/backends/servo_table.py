"""The servo table of one snake: which Dynamixel drives which joint, and its units.

No ROS import and no I/O besides reading the YAML file: the dynamixel backend
(:mod:`requbis_ros.backends.dynamixel`) builds one :class:`ServoTable` from the file named
by the driver's ``servos`` parameter (default ``config/servos.yaml``), and the tests check
the conversions and the validation here without a bus.

File format (one section per snake; angles in degrees, as people write them)::

    snake_a:
      snake_a_joint_0: {id: 1, model: MX-28, direction: 1, zero_offset_deg: 0.0,
                        lower_deg: -110.0, upper_deg: 110.0}
      snake_a_joint_1: {id: 2, model: AX-12A, ...}
      ...

- ``id``: the servo's Dynamixel ID (1..253), unique on the bus.
- ``model``: ``AX-12A`` or ``MX-28`` (Protocol 1.0 firmware; the MX-28 "2.0" firmware,
  model number 30, speaks Protocol 2.0 and is refused).
- ``direction``: +1 when a positive joint angle turns the horn counter-clockwise (the way
  the servo's position counts up), -1 otherwise.
- ``zero_offset_deg``: the horn angle, from the servo's centre (AX 512, MX 2048), at which
  the joint is at 0.
- ``lower_deg`` / ``upper_deg``: the joint's limits. They must lie within the robot
  model's limits (:func:`requbis_ros.core.model.joint_limits`, the URDF's) and, once turned
  into position ticks, within the servo's range. The driver refuses goals outside them.
- ``max_velocity`` (optional, rad/s): the moving speed written with every goal; default
  the joint's velocity limit from the model (the servo's no-load speed).

Units (ROBOTIS e-manual):

=========  ======================================  =============================
model      position                                moving / present speed unit
=========  ======================================  =============================
AX-12A     0..1023 over 300 deg, 512 = centre      0.111 rpm (0 = no control)
MX-28      0..4095 over 360 deg, 2048 = centre     0.114 rpm (0 = no control)
=========  ======================================  =============================

``horn = direction * q + zero_offset`` (rad from the centre) and
``ticks = centre + horn / rad_per_tick``. A moving speed of 0 means "as fast as possible"
to the servo, so :meth:`ServoConfig.speed_units` never returns 0: the smallest speed it
sends is 1 unit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from requbis_ros.backends import dxl_protocol as ct

MODELS = {"AX-12A": ct.AX12A, "MX-28": ct.MX28}
KEYS = ("id", "model", "direction", "zero_offset_deg", "lower_deg", "upper_deg",
        "max_velocity")
REQUIRED = ("id", "model")
LOAD_FULL_SCALE = 1023  # present load: 0.1 % of the max torque a unit, bit 10 = CW
SPEED_MAX_UNITS = 1023  # joint mode moving speed range 0..1023
TOLERANCE = 1e-9


class TableError(ValueError):
    """The servo table is inconsistent; the message says which joint and what."""


def rpm_to_rad_s(rpm: float) -> float:
    return rpm * 2.0 * math.pi / 60.0


@dataclass(frozen=True)
class ServoConfig:
    """One joint's servo and the conversions between its registers and SI units."""

    joint: str
    id: int
    model: ct.ModelSpec
    direction: int = 1
    zero_offset: float = 0.0  # rad
    lower: float = -math.pi / 2  # rad
    upper: float = math.pi / 2  # rad
    max_velocity: float = 5.0  # rad/s
    stall_torque: float = 1.5  # N m, for the effort estimate from the present load

    @property
    def model_name(self) -> str:
        return self.model.name

    @property
    def rad_per_tick(self) -> float:
        return math.radians(self.model.position_range_deg) / self.model.position_resolution

    @property
    def rad_s_per_speed_unit(self) -> float:
        return rpm_to_rad_s(self.model.speed_unit_rpm)

    # positions -------------------------------------------------------------------------
    def ticks_float(self, q: float) -> float:
        """Unrounded position ticks of joint angle ``q`` (rad)."""
        horn = self.direction * q + self.zero_offset
        return self.model.centre + horn / self.rad_per_tick

    def to_ticks(self, q: float) -> int:
        """Position register value for joint angle ``q`` (rad); ValueError outside 0..max."""
        t = int(round(self.ticks_float(q)))
        if not 0 <= t <= self.model.position_max:
            raise ValueError(f"{self.joint}: {q:.4f} rad is tick {t}, outside the "
                             f"{self.model.name}'s 0..{self.model.position_max}")
        return t

    def to_rad(self, ticks: int) -> float:
        """Joint angle (rad) of a position register value."""
        horn = (ticks - self.model.centre) * self.rad_per_tick
        return self.direction * (horn - self.zero_offset)

    # speeds ----------------------------------------------------------------------------
    def speed_units(self, rad_s: float) -> int:
        """Moving speed register for a speed magnitude in rad/s: 1..1023, never 0.

        0 would mean "no speed control" (the servo's full speed), so a request that rounds
        to 0 is sent as 1 (0.111 / 0.114 rpm); above the register's range it is 1023.
        """
        if not math.isfinite(rad_s):
            raise ValueError(f"{self.joint}: speed {rad_s} is not finite")
        units = int(round(abs(rad_s) / self.rad_s_per_speed_unit))
        return min(max(units, 1), SPEED_MAX_UNITS)

    def speed_to_rad_s(self, register: int) -> float:
        """Present speed register (bits 0..9 magnitude, bit 10 = CW) to joint rad/s."""
        magnitude = (register & 0x3FF) * self.rad_s_per_speed_unit
        horn = -magnitude if register & ct.DIRECTION_BIT else magnitude
        return self.direction * horn

    def load_to_effort(self, register: int) -> float:
        """Present load (0.1 % of max torque, bit 10 = CW) to an estimate in N m.

        The servos report the PWM duty of the motor, not a torque: this is a rough
        estimate (load fraction x the model's stall torque) with the joint's sign.
        """
        fraction = (register & 0x3FF) / LOAD_FULL_SCALE
        horn = -fraction if register & ct.DIRECTION_BIT else fraction
        return self.direction * horn * self.stall_torque

    @staticmethod
    def load_percent(register: int) -> float:
        """Signed present load in % of max torque (+ = CCW)."""
        pct = (register & 0x3FF) / 10.0
        return -pct if register & ct.DIRECTION_BIT else pct

    # the servo's range -----------------------------------------------------------------
    def range_rad(self) -> tuple[float, float]:
        """Joint angles (lo, hi) of ticks 0 and max, in joint order."""
        a, b = self.to_rad(0), self.to_rad(self.model.position_max)
        return (min(a, b), max(a, b))

    def limit_ticks(self) -> tuple[int, int]:
        """The joint limits as (CW, CCW) tick bounds of the servo (low tick first)."""
        a, b = self.to_ticks(self.lower), self.to_ticks(self.upper)
        return (min(a, b), max(a, b))


class ServoTable:
    """The servos of one snake in joint order (the driver's ``joint_names`` order)."""

    def __init__(self, servos: Sequence[ServoConfig]):
        self.servos = list(servos)
        self._by_id = {s.id: s for s in self.servos}

    def __len__(self) -> int:
        return len(self.servos)

    def __iter__(self):
        return iter(self.servos)

    def __getitem__(self, i: int) -> ServoConfig:
        return self.servos[i]

    @property
    def ids(self) -> list[int]:
        return [s.id for s in self.servos]

    @property
    def joints(self) -> list[str]:
        return [s.joint for s in self.servos]

    def by_id(self, dxl_id: int) -> ServoConfig:
        return self._by_id[dxl_id]

    @property
    def lower(self) -> np.ndarray:
        return np.array([s.lower for s in self.servos])

    @property
    def upper(self) -> np.ndarray:
        return np.array([s.upper for s in self.servos])

    # building ---------------------------------------------------------------------------
    @classmethod
    def from_mapping(cls, entries: Mapping, joint_names: Sequence[str], lower, upper,
                     velocity_limits=None, stall_torques=None) -> ServoTable:
        """Build and validate a table from ``{joint: {id, model, ...}}``.

        ``joint_names``: the driver's joints, in order; ``lower`` / ``upper``: the robot
        model's limits (rad), which the table's limits must lie within;
        ``velocity_limits`` / ``stall_torques``: per joint defaults for ``max_velocity``
        and the effort estimate. Raises :class:`TableError` naming every problem found.
        """
        joint_names = list(joint_names)
        n = len(joint_names)
        lower = np.asarray(lower, dtype=float).reshape(-1)
        upper = np.asarray(upper, dtype=float).reshape(-1)
        vel = np.full(n, 5.0) if velocity_limits is None else np.asarray(velocity_limits, float)
        stall = np.full(n, 1.5) if stall_torques is None else np.asarray(stall_torques, float)
        if not isinstance(entries, Mapping):
            raise TableError(f"the servo table must map joint names to servos, got "
                             f"{type(entries).__name__}")
        problems: list[str] = []
        unknown = [j for j in entries if j not in joint_names]
        if unknown:
            problems.append(f"unknown joint(s) {unknown} (this snake's joints are "
                            f"{joint_names[0]} .. {joint_names[-1]})")
        missing = [j for j in joint_names if j not in entries]
        if missing:
            problems.append(f"missing joint(s) {missing}: every joint needs a servo")
        servos: list[ServoConfig] = []
        for i, joint in enumerate(joint_names):
            if joint not in entries:
                continue
            try:
                servos.append(_servo(joint, entries[joint], lower[i], upper[i], vel[i],
                                     stall[i]))
            except TableError as e:
                problems.append(str(e))
        seen: dict[int, str] = {}
        for s in servos:
            if s.id in seen:
                problems.append(f"duplicate ID {s.id}: {seen[s.id]} and {s.joint}")
            else:
                seen[s.id] = s.joint
        if problems:
            raise TableError("servo table refused: " + "; ".join(problems))
        return cls(servos)

    @classmethod
    def from_file(cls, path: str | Path, section: str, joint_names, lower, upper,
                  velocity_limits=None, stall_torques=None) -> ServoTable:
        """The table of ``section`` (the snake's name) in a YAML file."""
        import yaml

        path = Path(path)
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except OSError as e:
            raise TableError(f"cannot read the servo table {path}: {e}") from None
        except yaml.YAMLError as e:
            raise TableError(f"servo table {path} is not valid YAML: {e}") from None
        if not isinstance(doc, Mapping) or section not in doc:
            have = sorted(doc) if isinstance(doc, Mapping) else []
            raise TableError(f"servo table {path} has no section {section!r} (it has {have})")
        try:
            return cls.from_mapping(doc[section], joint_names, lower, upper, velocity_limits,
                                    stall_torques)
        except TableError as e:
            raise TableError(f"{path} [{section}]: {e}") from None


def _number(joint: str, key: str, value, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TableError(f"{joint}: {key} must be a number, got {value!r}")
    if integer and (not float(value).is_integer()):
        raise TableError(f"{joint}: {key} must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise TableError(f"{joint}: {key} is not finite ({value!r})")
    return float(value)


def _servo(joint: str, entry, lo_model: float, hi_model: float, vel_default: float,
           stall: float) -> ServoConfig:
    if not isinstance(entry, Mapping):
        raise TableError(f"{joint}: expected a mapping with {', '.join(REQUIRED)}, "
                         f"got {entry!r}")
    extra = [k for k in entry if k not in KEYS]
    if extra:
        raise TableError(f"{joint}: unknown key(s) {extra} (known: {', '.join(KEYS)})")
    absent = [k for k in REQUIRED if k not in entry]
    if absent:
        raise TableError(f"{joint}: missing {', '.join(absent)}")
    dxl_id = int(_number(joint, "id", entry["id"], integer=True))
    if not 0 <= dxl_id <= ct.MAX_ID:
        raise TableError(f"{joint}: ID {dxl_id} is outside 0..{ct.MAX_ID}")
    model = MODELS.get(str(entry["model"]).strip().upper())
    if model is None:
        raise TableError(f"{joint}: unknown model {entry['model']!r} "
                         f"(known: {', '.join(MODELS)})")
    direction = int(_number(joint, "direction", entry.get("direction", 1), integer=True))
    if direction not in (1, -1):
        raise TableError(f"{joint}: direction must be 1 or -1, got {direction}")
    offset = math.radians(_number(joint, "zero_offset_deg", entry.get("zero_offset_deg", 0.0)))
    lower = math.radians(_number(joint, "lower_deg", entry.get("lower_deg",
                                                              math.degrees(lo_model))))
    upper = math.radians(_number(joint, "upper_deg", entry.get("upper_deg",
                                                              math.degrees(hi_model))))
    max_velocity = _number(joint, "max_velocity", entry.get("max_velocity", vel_default))
    if lower >= upper:
        raise TableError(f"{joint}: lower limit {math.degrees(lower):.2f} deg is not below "
                         f"the upper limit {math.degrees(upper):.2f} deg")
    if lower < lo_model - TOLERANCE or upper > hi_model + TOLERANCE:
        raise TableError(
            f"{joint}: limits [{math.degrees(lower):.2f}, {math.degrees(upper):.2f}] deg "
            f"exceed the robot model's [{math.degrees(lo_model):.2f}, "
            f"{math.degrees(hi_model):.2f}] deg")
    if max_velocity <= 0:
        raise TableError(f"{joint}: max_velocity must be > 0 rad/s, got {max_velocity}")
    s = ServoConfig(joint, dxl_id, model, direction, offset, lower, upper, max_velocity, stall)
    lo_servo, hi_servo = s.range_rad()
    for name, q in (("lower", lower), ("upper", upper)):
        t = s.ticks_float(q)
        if round(t) < 0 or round(t) > model.position_max:
            raise TableError(
                f"{joint}: {name} limit {math.degrees(q):.2f} deg is tick {round(t)}, beyond "
                f"the {model.name}'s range 0..{model.position_max} (with direction "
                f"{direction} and zero offset {math.degrees(offset):.2f} deg the servo "
                f"reaches [{math.degrees(lo_servo):.2f}, {math.degrees(hi_servo):.2f}] deg)")
    return s


def default_table_path() -> Path:
    """``config/servos.yaml`` of the installed package, else of this checkout."""
    try:
        from ament_index_python.packages import get_package_share_directory

        p = Path(get_package_share_directory("requbis_ros")) / "config" / "servos.yaml"
        if p.is_file():
            return p
    except Exception:  # noqa: BLE001 - not installed / no ament index: use the checkout
        pass
    return Path(__file__).resolve().parents[2] / "config" / "servos.yaml"
