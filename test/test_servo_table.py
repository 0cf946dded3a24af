"""The servo table (requbis_ros.backends.servo_table): units and validation, no bus, no ROS."""

from __future__ import annotations

import math

import pytest

from requbis_ros.backends import dxl_protocol as ct
from requbis_ros.backends.servo_table import (
    ServoConfig,
    ServoTable,
    TableError,
    default_table_path,
)
from requbis_ros.core import model as m

NAMES = m.joint_names("snake_a")
LO, HI = m.joint_limits()


def entries(**changes):
    """The default snake_a table as a dict, with per-joint changes {joint index: dict}."""
    out = {}
    for i, name in enumerate(NAMES):
        out[name] = {"id": i + 1, "model": "MX-28" if i in (0, 6) else "AX-12A",
                     "direction": 1, "zero_offset_deg": 0.0, "lower_deg": -110.0,
                     "upper_deg": 110.0}
    for key, change in changes.items():
        i = int(key[1:])
        if change is None:
            del out[NAMES[i]]
        else:
            out[NAMES[i]].update(change)
    return out


def table(**changes) -> ServoTable:
    return ServoTable.from_mapping(entries(**changes), NAMES, LO, HI, m.velocity_limits(),
                                   m.effort_limits())


def test_shipped_tables_are_valid():
    path = default_table_path()
    for snake, first in (("snake_a", 1), ("snake_b", 8)):
        t = ServoTable.from_file(path, snake, m.joint_names(snake), LO, HI)
        assert t.ids == list(range(first, first + 7))
        assert [s.model_name for s in t] == ["MX-28"] + ["AX-12A"] * 5 + ["MX-28"]
        assert t.lower == pytest.approx(LO) and t.upper == pytest.approx(HI)


def test_position_units_per_model():
    t = table()
    mx, ax = t[0], t[1]
    assert mx.to_ticks(0.0) == 2048 and ax.to_ticks(0.0) == 512
    # MX: 4096 ticks over 360 deg; AX: 1024 over 300 deg
    assert mx.to_ticks(math.radians(90)) == 3072 and mx.to_ticks(math.radians(-90)) == 1024
    assert ax.to_ticks(math.radians(90)) == 819 and ax.to_ticks(math.radians(-90)) == 205
    assert mx.to_rad(3072) == pytest.approx(math.pi / 2)
    assert ax.to_rad(1023) == pytest.approx(math.radians(511 * 300 / 1024))
    for s in (mx, ax):
        for q in (-1.5, -0.3, 0.0, 0.7, 1.9):
            assert s.to_rad(s.to_ticks(q)) == pytest.approx(q, abs=s.rad_per_tick / 2 + 1e-12)
    with pytest.raises(ValueError, match="outside"):
        ax.to_ticks(math.radians(160))


def test_direction_and_zero_offset():
    s = table(j2={"direction": -1, "zero_offset_deg": 10.0})[2]
    # horn = -q + 10 deg
    assert s.to_ticks(0.0) == round(512 + 10 * 1024 / 300)
    assert s.to_ticks(math.radians(10.0)) == 512
    assert s.to_ticks(math.radians(40.0)) < s.to_ticks(0.0)  # counts down
    assert s.to_rad(s.to_ticks(0.5)) == pytest.approx(0.5, abs=s.rad_per_tick)
    # speed and load follow the direction too
    assert s.speed_to_rad_s(100) < 0 < s.speed_to_rad_s(100 | ct.DIRECTION_BIT)
    assert s.load_to_effort(512) < 0 < s.load_to_effort(512 | ct.DIRECTION_BIT)


def test_speed_units_never_zero():
    t = table()
    mx, ax = t[0], t[1]
    # 1 unit = 0.114 rpm (MX), 0.111 rpm (AX)
    assert mx.speed_units(0.114 * 2 * math.pi / 60 * 100) == 100
    assert ax.speed_units(0.111 * 2 * math.pi / 60 * 300) == 300
    assert ax.speed_units(0.0) == 1 and mx.speed_units(1e-6) == 1  # never "no control"
    assert ax.speed_units(-1.0) == ax.speed_units(1.0)
    assert ax.speed_units(100.0) == 1023
    assert ax.speed_to_rad_s(300) == pytest.approx(300 * 0.111 * 2 * math.pi / 60)
    assert ax.speed_to_rad_s(300 | ct.DIRECTION_BIT) == pytest.approx(
        -300 * 0.111 * 2 * math.pi / 60)
    # the default moving speed is the joint's velocity limit (the no-load speed)
    assert mx.speed_units(mx.max_velocity) == round(55 / 0.114)
    assert ax.speed_units(ax.max_velocity) == round(59 / 0.111)
    with pytest.raises(ValueError):
        ax.speed_units(math.nan)


def test_load_units():
    s = table()[0]
    assert s.load_percent(512) == pytest.approx(51.2)
    assert s.load_percent(512 | ct.DIRECTION_BIT) == pytest.approx(-51.2)
    assert s.load_to_effort(1023) == pytest.approx(m.MX28.stall_torque)


@pytest.mark.parametrize("changes, message", [
    ({"j3": {"id": 2}}, r"duplicate ID 2: snake_a_joint_1 and snake_a_joint_3"),
    ({"j4": None}, r"missing joint\(s\) \['snake_a_joint_4'\]"),
    ({"j1": {"model": "XL-320"}}, r"snake_a_joint_1: unknown model 'XL-320'"),
    ({"j2": {"upper_deg": 120.0}}, r"snake_a_joint_2: limits .* exceed the robot model's"),
    ({"j2": {"lower_deg": -111.0}}, r"snake_a_joint_2: limits .* exceed the robot model's"),
    # within the URDF's +-110 but beyond the AX-12A's +-150 with a 50 deg zero offset
    ({"j5": {"zero_offset_deg": 50.0}}, r"snake_a_joint_5: upper limit 110.00 deg is tick "
                                        r"\d+, beyond the AX-12A's range 0..1023"),
    ({"j0": {"zero_offset_deg": -75.0}}, r"snake_a_joint_0: lower limit .* MX-28's range"),
    ({"j1": {"lower_deg": 10.0, "upper_deg": 5.0}}, r"snake_a_joint_1: lower limit .* not "
                                                    r"below"),
    ({"j1": {"direction": 2}}, r"snake_a_joint_1: direction must be 1 or -1"),
    ({"j1": {"id": 300}}, r"snake_a_joint_1: ID 300 is outside"),
    ({"j1": {"id": "two"}}, r"snake_a_joint_1: id must be a number"),
    ({"j1": {"speed": 3}}, r"snake_a_joint_1: unknown key\(s\) \['speed'\]"),
    ({"j1": {"max_velocity": 0.0}}, r"max_velocity must be > 0"),
])
def test_inconsistent_tables_are_refused(changes, message):
    with pytest.raises(TableError, match=message):
        table(**changes)


def test_every_problem_is_named_and_unknown_joints_too():
    doc = entries(j3={"id": 2}, j4=None)
    doc["snake_a_joint_7"] = {"id": 20, "model": "AX-12A"}
    with pytest.raises(TableError) as e:
        ServoTable.from_mapping(doc, NAMES, LO, HI)
    text = str(e.value)
    assert "unknown joint(s) ['snake_a_joint_7']" in text
    assert "missing joint(s) ['snake_a_joint_4']" in text
    assert "duplicate ID 2" in text


def test_optional_fields_default_to_the_model():
    doc = {n: {"id": i + 1, "model": "MX-28" if i in (0, 6) else "AX-12A"}
           for i, n in enumerate(NAMES)}
    t = ServoTable.from_mapping(doc, NAMES, LO, HI, m.velocity_limits())
    assert t.lower == pytest.approx(LO) and t.upper == pytest.approx(HI)
    assert [s.direction for s in t] == [1] * 7
    assert t[0].max_velocity == pytest.approx(m.velocity_limits()[0])


def test_narrower_limits_are_kept_and_limit_ticks():
    t = table(j2={"lower_deg": -90.0, "upper_deg": 90.0})
    assert t.lower[2] == pytest.approx(-math.pi / 2)
    assert t[2].limit_ticks() == (205, 819)  # the lab's AX range
    assert table(j0={"lower_deg": -90.0, "upper_deg": 90.0})[0].limit_ticks() == (1024, 3072)


def test_table_file_errors(tmp_path):
    path = tmp_path / "servos.yaml"
    path.write_text("snake_b: {}\n")
    with pytest.raises(TableError, match="no section 'snake_a'"):
        ServoTable.from_file(path, "snake_a", NAMES, LO, HI)
    path.write_text("snake_a: [1, 2\n")
    with pytest.raises(TableError, match="not valid YAML"):
        ServoTable.from_file(path, "snake_a", NAMES, LO, HI)
    with pytest.raises(TableError, match="cannot read"):
        ServoTable.from_file(tmp_path / "nope.yaml", "snake_a", NAMES, LO, HI)


def test_servo_config_is_plain_data():
    s = ServoConfig("j", 3, ct.AX12A)
    assert s.model_name == "AX-12A" and s.rad_per_tick == pytest.approx(math.radians(300) / 1024)
