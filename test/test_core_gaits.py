"""Snake gaits and their motion (requbis_ros.core.gaits, requbis_ros.core.gait_motion); no ROS."""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from requbis_ros.core import gait_motion, model
from requbis_ros.core.gait_motion import (
    SnakeMotion,
    check_within_limits,
    gait_velocities,
    hermite,
    hermite_peak_velocity,
    max_speed,
    nearest_phase,
    peak_velocities,
    plan_blend,
)
from requbis_ros.core.gaits import (
    SNAKE_GAITS,
    GaitError,
    SinusoidGait,
    load_gaits,
    terminal_modifier,
)

REPO = Path(__file__).resolve().parents[1]
LO, HI = model.joint_limits()
VLIM = model.velocity_limits()


def config_gaits() -> dict:
    data = yaml.safe_load((REPO / "config" / "gaits.yaml").read_text())
    return data["gait"]["ros__parameters"]["gaits"]


@pytest.fixture(scope="module")
def gaits():
    return load_gaits(config_gaits())


def fd_velocity(g: SinusoidGait, t: float, h: float = 1e-6) -> np.ndarray:
    return (g.angles(t + h) - g.angles(t - h)) / (2 * h)


# --- the sinusoid -----------------------------------------------------------------------

@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_sinusoid_per_joint(direction):
    g = SinusoidGait(ax=0.5, ay=0.7, wx=2.0, wy=3.0, dx=0.4, dy=1.1, phi=0.3,
                     modifier=False, direction=direction)
    for t in np.linspace(0.0, 5.0, 23):
        q = g.angles(t)
        assert q.shape == (model.N_JOINTS,)
        assert q[0] == 0.0 and q[6] == 0.0  # terminal joints held at 0
        for n in (2, 4):  # even: lateral
            assert q[n] == pytest.approx(0.5 * math.sin(2.0 * t + direction * n * 0.4))
        for n in (1, 3, 5):  # odd: vertical, with phi
            assert q[n] == pytest.approx(0.7 * math.sin(3.0 * t + direction * n * 1.1 + 0.3))


def test_modifier_replaces_joints_1_and_5_only():
    plain = SinusoidGait(ax=0.5, ay=0.7, dx=0.4, dy=1.1, modifier=False)
    mod = SinusoidGait(ax=0.5, ay=0.7, dx=0.4, dy=1.1, modifier=True)
    for t in np.linspace(0.0, 3.0, 11):
        a, b = plain.angles(t), mod.angles(t)
        for n in (0, 2, 3, 4, 6):
            assert b[n] == a[n]
        for n in (1, 5):
            assert b[n] == pytest.approx(terminal_modifier(a[n]))


@pytest.mark.parametrize("phi_deg, expected", [
    (0.0, math.acos(2.0 / 3.0)),
    (60.0, math.acos(1.0 / 3.0)),
    (-60.0, math.acos(1.0 / 3.0)),
    (90.0, math.pi / 2),
])
def test_modifier_values_in_radians(phi_deg, expected):
    # theta = acos((2/3) cos phi), real 2/3, radians (the lab's code had integer 2/3 = 0)
    theta = terminal_modifier(math.radians(phi_deg))
    assert theta == pytest.approx(expected, abs=1e-12)


def test_modifier_at_zero_is_48_deg():
    assert terminal_modifier(0.0) == pytest.approx(0.8411, abs=1e-4)
    assert math.degrees(terminal_modifier(0.0)) == pytest.approx(48.19, abs=0.01)


def test_period():
    assert SinusoidGait(ax=0.5, wx=2.0, ay=0.0).period() == pytest.approx(math.pi)
    assert SinusoidGait(ax=0.5, ay=0.5, wx=2.0, wy=4.0).period() == pytest.approx(math.pi / 2)
    assert SinusoidGait(ax=0.0, ay=0.0).period() == math.inf


# --- configuration ------------------------------------------------------------------------

def test_config_file_loads(gaits):
    assert tuple(gaits) == SNAKE_GAITS
    lp = gaits["linear_progression"]
    assert lp.ay == pytest.approx(math.radians(60.0))
    assert lp.dy == pytest.approx(2 * math.pi / 3)
    assert lp.wy == pytest.approx(5 * math.pi / 6, abs=1e-3)
    assert lp.modifier is True


def test_from_config_converts_degrees():
    g = SinusoidGait.from_config("x", {"ax_deg": 30, "wx": 1.5, "phi_deg": 90.0,
                                       "modifier": False, "direction": -1})
    assert g.ax == pytest.approx(math.pi / 6)
    assert g.wx == 1.5
    assert g.phi == pytest.approx(math.pi / 2)
    assert g.modifier is False and g.direction == -1.0


@pytest.mark.parametrize("mutate, match", [
    (lambda c: c.pop("rolling"), "no parameters"),
    (lambda c: c.update(slithering={"ax_deg": 10.0}), "unknown gaits"),
    (lambda c: c["rolling"].update(amplitude=1.0), "unknown parameter"),
    (lambda c: c["rolling"].update(ax_deg=float("nan")), "not finite"),
    (lambda c: c["rolling"].update(wx=float("inf")), "not finite"),
    (lambda c: c["rolling"].update(ax_deg=111.0), "joint limit"),
    (lambda c: c["rolling"].update(ay_deg=-120.0), "joint limit"),
    (lambda c: c["rolling"].update(direction=0.5), "direction"),
])
def test_load_gaits_errors(mutate, match):
    cfg = {k: dict(v) for k, v in config_gaits().items()}
    mutate(cfg)
    with pytest.raises(GaitError, match=match):
        load_gaits(cfg)


def test_load_gaits_bad_value_type():
    cfg = {k: dict(v) for k, v in config_gaits().items()}
    cfg["rolling"]["ax_deg"] = "sixty"
    with pytest.raises(ValueError):
        load_gaits(cfg)


# --- limits -------------------------------------------------------------------------------

def _over_period(g: SinusoidGait, n: int = 400) -> np.ndarray:
    period = g.period()
    span = period if math.isfinite(period) else 1.0
    return np.array([g.angles(t) for t in np.linspace(0.0, span, n)])


def test_config_gaits_within_joint_limits(gaits):
    for name, g in gaits.items():
        q = _over_period(g)
        assert np.all(q >= LO) and np.all(q <= HI), name
        check_within_limits(q)


@pytest.mark.parametrize("modifier", [True, False])
def test_extreme_amplitudes_within_joint_limits(modifier):
    a = model.JOINT_LIMIT
    for phi in (0.0, 0.7, math.pi / 2):
        g = SinusoidGait(ax=a, ay=-a, dx=0.3, dy=2.0, phi=phi, modifier=modifier)
        check_within_limits(_over_period(g, 2000))


def test_check_within_limits_refuses():
    q = np.zeros((3, model.N_JOINTS))
    q[2, 4] = model.JOINT_LIMIT + 1e-9
    with pytest.raises(ValueError, match="point 2: joint 4"):
        check_within_limits(q)
    q[2, 4] = np.nan
    with pytest.raises(ValueError):
        check_within_limits(q)


# --- velocities ---------------------------------------------------------------------------

def test_velocities_match_finite_differences(gaits):
    extra = SinusoidGait(ax=1.2, ay=1.5, wx=1.3, wy=2.9, dx=0.4, dy=-0.8, phi=0.6,
                         modifier=True, direction=-1.0)
    for g in list(gaits.values()) + [extra]:
        for t in np.linspace(0.0, 4.0, 37):
            assert np.allclose(gait_velocities(g, t), fd_velocity(g, t), atol=1e-6), (g, t)


def test_peak_velocities(gaits):
    for name, g in gaits.items():
        ts = np.linspace(0.0, 2 * g.period(), 20001)
        sampled = np.max(np.abs([gait_velocities(g, t) for t in ts]), axis=0)
        peak = peak_velocities(g)
        assert np.allclose(peak, sampled, rtol=1e-3, atol=1e-9), name
    # unmodified joints peak at |A w|
    g = SinusoidGait(ax=0.5, ay=0.8, wx=2.0, wy=3.0, modifier=False)
    assert peak_velocities(g)[2] == pytest.approx(1.0)
    assert peak_velocities(g)[3] == pytest.approx(2.4)
    assert peak_velocities(g)[0] == 0.0 and peak_velocities(g)[6] == 0.0


def test_max_speed_reaches_the_limit_on_one_joint(gaits):
    for name, g in gaits.items():
        s, j = max_speed(g)
        assert 0.0 < s < math.inf
        assert s * peak_velocities(g)[j] == pytest.approx(VLIM[j])
        assert np.all(s * peak_velocities(g) <= VLIM * (1 + 1e-12)), name
    # nominal speed 1 is allowed for every configured gait
    assert all(max_speed(g)[0] >= 1.0 for g in gaits.values())
    # linear progression: joint 3 (A w = 60 deg * 5pi/6) limits it to 6.18 / 2.74
    s, j = max_speed(gaits["linear_progression"])
    assert j == 3
    assert s == pytest.approx(VLIM[3] / (math.radians(60) * 2.618), rel=1e-6)


def test_max_speed_of_a_still_gait():
    assert max_speed(SinusoidGait(ax=0.0, ay=0.0)) == (math.inf, -1)


# --- blends and motion --------------------------------------------------------------------

def test_hermite_endpoints_and_peak():
    rng = np.random.default_rng(1)
    for _ in range(50):
        p0, v0, p1, v1 = rng.uniform(-1, 1, (4, model.N_JOINTS))
        T = rng.uniform(0.1, 2.0)
        pos, vel = hermite(p0, v0, p1, v1, T, 0.0)
        assert np.allclose(pos, p0) and np.allclose(vel, v0)
        pos, vel = hermite(p0, v0, p1, v1, T, T)
        assert np.allclose(pos, p1) and np.allclose(vel, v1)
        ts = np.linspace(0.0, T, 4001)
        pos, vel = hermite(p0, v0, p1, v1, T, ts)
        assert np.allclose(np.gradient(pos, ts, axis=0)[5:-5], vel[5:-5], atol=1e-3)
        exact = hermite_peak_velocity(p0, v0, p1, v1, T)
        assert np.allclose(exact, np.max(np.abs(vel), axis=0), rtol=1e-4, atol=1e-9)


def test_blends_respect_velocity_and_joint_limits(gaits):
    rng = np.random.default_rng(7)
    for _ in range(200):
        g = gaits[SNAKE_GAITS[rng.integers(len(SNAKE_GAITS))]]
        speed = rng.uniform(0.05, 1.0) * max_speed(g)[0]
        p0 = rng.uniform(LO, HI)
        v0 = rng.uniform(-1, 1, model.N_JOINTS) * VLIM * rng.choice([0.0, 1.0])
        tau = rng.uniform(0, 10)
        p1, v1 = g.angles(tau), speed * gait_velocities(g, tau)
        T, a, b = plan_blend(p0, v0, p1, v1)
        assert T >= 0.2
        assert np.all(hermite_peak_velocity(p0, a, p1, b, T) <= VLIM)
        pos, _ = hermite(p0, a, p1, b, T, np.linspace(0, T, 301))
        check_within_limits(pos)


def test_blend_time_from_distance_and_half_the_limit():
    p0 = np.zeros(model.N_JOINTS)
    p1 = p0.copy()
    p1[3] = 1.5
    T, _, _ = plan_blend(p0, p0, p1, p0)
    assert T == pytest.approx(1.5 * 1.5 / (0.5 * VLIM[3]))
    assert np.max(hermite_peak_velocity(p0, p0, p1, p0, T)) == pytest.approx(0.5 * VLIM[3])


def test_motion_from_rest_is_continuous(gaits):
    g = gaits["linear_progression"]
    start = np.zeros(model.N_JOINTS)
    m = SnakeMotion("snake_a", g, 1.0, 100.0, start, np.zeros(model.N_JOINTS))
    p, v = m.state(100.0)
    assert np.allclose(p, start) and np.allclose(v, 0.0)
    ts = np.linspace(100.0, 100.0 + m.blend.duration + 3.0, 3001)
    states = [m.state(t) for t in ts]
    pos = np.array([s[0] for s in states])
    vel = np.array([s[1] for s in states])
    assert np.max(np.abs(np.diff(pos, axis=0))) < 0.01  # no jumps
    assert np.all(np.abs(vel) <= VLIM)
    after = ts > m.blend.end
    assert np.allclose(pos[after][0], g.angles(m.tau(ts[after][0])))


def test_speed_change_keeps_positions(gaits):
    g = gaits["sidewinding"]
    m = SnakeMotion("snake_a", g, 1.0, 0.0, g.angles(0.0), gait_velocities(g, 0.0), tau0=0.0)
    t = m.blend.end + 1.3
    before, _ = m.state(t)
    tau = m.tau(t)
    m.set_speed(2.5, t)
    after, v = m.state(t)
    assert np.allclose(before, after)
    assert np.allclose(v, 2.5 * gait_velocities(g, tau))
    assert m.tau(t + 1.0) == pytest.approx(tau + 2.5)


def test_speed_change_during_blend_keeps_positions(gaits):
    g = gaits["rolling"]
    m = SnakeMotion("snake_a", g, 1.0, 0.0, np.full(model.N_JOINTS, 0.5), np.zeros(7))
    t = 0.5 * m.blend.duration
    before, _ = m.state(t)
    m.set_speed(0.3, t)
    after, _ = m.state(t)
    assert np.allclose(before, after)
    assert m.blending(t + 1e-3)


def test_points(gaits):
    g = gaits["lateral_undulation"]
    m = SnakeMotion("snake_b", g, 1.0, 5.0, np.zeros(7), np.zeros(7))
    first, offsets, pos, vel = m.points(5.33, 0.4, 0.05)
    assert first == 5_300_000_000  # its grid's point at or before now (from its start, 5 s)
    assert offsets.tolist() == [k * 50_000_000 for k in range(9)]
    assert pos.shape == vel.shape == (9, model.N_JOINTS)
    for dt, p, v in zip(offsets, pos, vel):
        ep, ev = m.state((first + dt) * 1e-9)
        assert np.array_equal(p, ep) and np.array_equal(v, ev)
    # the next message, a point later, carries the points both share to the last bit
    first2, offsets2, pos2, vel2 = m.points(5.36, 0.4, 0.05)
    assert first2 == first + 50_000_000
    assert np.array_equal(pos2[:-1], pos[1:]) and np.array_equal(vel2[:-1], vel[1:])
    assert m.points(4.0, 0.4, 0.05)[0] == 5_000_000_000  # before its start: the start


def test_nearest_phase_picks_the_closest_pose(gaits):
    g = gaits["linear_progression"]
    target = g.angles(1.234)
    tau = nearest_phase(g, target, samples=400)
    assert np.max(np.abs(g.angles(tau) - target)) < 0.05


# --- legged gaits on one clock ---------------------------------------------------------

def _legged():
    from requbis_ros.core import keyframes as kf

    cycle = kf.parse_sequence({"interpolation": "linear", "keyframes": [
        {"duration": 1.0, "stance": "foot_a", "angles_deg": [0, 20, 0, 0, 0, 0, 0]},
        {"duration": 1.0, "stance": "both_feet", "angles_deg": [0, 20, 0, 20, 0, 0, 0]},
        {"duration": 1.0, "stance": "both_feet", "angles_deg": [0, 0, 0, 0, 0, 0, 0]}]})
    return gait_motion.LeggedGait("test_walk", cycle, {"a": np.zeros(7)},
                                  {"a": "*"})


def test_legged_gait_rest_times_and_angles():
    g = _legged()
    assert g.period() == 3.0
    assert g.rest_times(7.0) == [0.0, 2.0, 3.0, 5.0, 6.0]
    assert np.degrees(g.angles("a", 0.5))[1] == pytest.approx(10.0)
    assert np.degrees(g.angles("a", 3.5))[1] == pytest.approx(10.0)  # periodic
    assert np.degrees(g.velocities("a", 1.5))[3] == pytest.approx(20.0)
    tau, d = g.nearest_rest({"a": np.radians([0, 20, 0, 19, 0, 0, 0])})
    assert tau == 2.0 and math.degrees(d) == pytest.approx(1.0)


def test_legged_motion_blends_plays_and_stops_at_a_rest_pose():
    g = _legged()
    start = np.radians([0, 0, 0, 2, 0, 0, 0])
    m = gait_motion.LeggedMotion(g, 1.0, 10.0, {"a": start})
    assert m.tau0 == 0.0 and m.blend_time > 0
    p, _ = m.state("a", 10.0)
    assert np.allclose(p, start)
    t1 = 10.0 + m.blend_time
    assert np.allclose(m.state("a", t1)[0], 0.0)
    assert np.degrees(m.state("a", t1 + 0.5)[0])[1] == pytest.approx(10.0)
    end = m.stop_at_rest(t1 + 0.5)  # moving into the one-foot keyframe: next rest at tau 2
    assert end == pytest.approx(t1 + 2.0)
    p_end, _ = m.state("a", end)
    p_after, v_after = m.state("a", end + 5.0)
    assert np.allclose(p_after, p_end) and np.allclose(v_after, 0.0)
    assert m.stop_at_rest(end + 1) == end  # already stopping
    half = gait_motion.LeggedMotion(g, 0.5, 0.0, {"a": np.zeros(7)})
    assert half.tau(half.blend_time + 2.0) == pytest.approx(1.0)


def test_legged_motion_refuses_a_far_pose_or_a_bad_speed():
    g = _legged()
    with pytest.raises(ValueError, match="not in a pose of test_walk: the nearest is 30.0 deg"):
        gait_motion.LeggedMotion(g, 1.0, 0.0, {"a": np.radians([0, 0, 0, 0, 30, 0, 0])})
    with pytest.raises(ValueError, match="speed of a legged gait"):
        gait_motion.LeggedMotion(g, 1.5, 0.0, {"a": np.zeros(7)})
