"""Steerable snake waves and their continuous motion (no ROS): the drive's snake gaits.

:class:`WaveParams` is the paper's sinusoid (``core/gaits.py``) with three additions that a
velocity command needs, all continuous so that any two parameter sets can be blended:

- ``bias`` (rad) on the lateral joints 2 and 4 (the joints that turn about z in this robot;
  1, 3, 5 are vertical, 0 and 6 are held at 0): the offset serpenoid of Hirose, used by
  Tesch et al. 2009 ("Parameterized and scripted gaits for modular snake robots") and Bing
  et al. 2017 (biased slithering) to steer. It bends the body into an arc of constant
  curvature, and the gait then travels along an arc;
- ``taper`` (dimensionless, |taper| < 1): the amplitude of joint n is scaled by
  ``1 + taper (n - 3) / 2`` (joint 1 by 1 - taper, joint 5 by 1 + taper): a conical wave.
  Rolling with a taper rolls one end further than the other, so it turns;
- ``direction`` in [-1, 1] (the sign of the spatial phase; the paper's gait has +-1): the
  wave's travelling direction; a blend from +1 to -1 passes through 0 (every joint in
  phase), so the wave reverses without a jump;
- ``phx``: a phase of the lateral wave against the vertical one (the paper's formula has
  0), signed with ``direction``. The drive's crawl steers with a small lateral wave at the
  vertical wave's frequency besides the bias (measured, a cycle: a 10 deg bias alone turns
  it 4.4 deg and 15 deg tips it over, a 12 deg lateral wave alone 12.7 deg, the two
  together 18.0 deg; docs/drive.md).

``modifier`` in [0, 1] weighs the terminal-link modifier (0 off, 1 the paper's acos(2/3 cos)).
The drive's gaits (:mod:`requbis_ros.core.drive`) run with it off: measured, linear
progression with the modifier tips over on its side as soon as the lateral joints bend
by 10 deg, and without it carries a bias of 12 deg.

:class:`DriveMotion` plays a wave and takes new (parameters, speed) commands at any time:
the parameters and the speed move to the new ones along a smoothstep ramp of at most one
gait cycle (the phase stays continuous, so positions and velocities never jump); a
start from an arbitrary pose goes through :func:`requbis_ros.core.gait_motion.plan_blend`,
as :class:`~requbis_ros.core.gait_motion.SnakeMotion` does. It exposes the gait phase
(cycles played), which the snake odometry integrates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from . import model as m
from .gait_motion import Blend, nearest_phase, plan_blend, sample_on_grid
from .gaits import MODIFIED_JOINTS, SinusoidGait, terminal_modifier

LATERAL = tuple(m.YAW_JOINTS)  # (2, 4): the joints that turn about z
VERTICAL = (1, 3, 5)
DEFAULT_W = 5.0 * math.pi / 6.0  # rad/s of gait time (ReBiS, config/gaits.yaml)
RAMP_MIN = 0.3  # s, shortest ramp of a command
_FD = 1e-4  # s, the finite-difference step of DriveMotion's velocities


@dataclass(frozen=True)
class WaveParams:
    """Parameters of a steerable snake wave; angles in rad, w in rad per s of gait time.

    angle(n) = k_n ax sin(w tau + direction (n dx + phx)) + bias   (n = 2, 4)
    angle(n) = k_n ay sin(w tau + direction n dy + phi)    (n = 1, 3, 5)
    k_n = 1 + taper (n - 3) / 2; joints 0 and 6 at 0; the modifier blended in on 1 and 5.
    """

    ax: float = 0.0
    ay: float = 0.0
    dx: float = 0.0
    dy: float = 0.0
    phi: float = 0.0
    phx: float = 0.0
    w: float = DEFAULT_W
    bias: float = 0.0
    taper: float = 0.0
    direction: float = 1.0
    modifier: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            if not math.isfinite(getattr(self, f.name)):
                raise ValueError(f"wave parameter {f.name} is not finite")
        if self.w <= 0:
            raise ValueError(f"w must be > 0, got {self.w}")

    @classmethod
    def from_gait(cls, g: SinusoidGait, **changes) -> "WaveParams":
        """The same wave as a SinusoidGait with wx == wy (every gait of config/gaits.yaml)."""
        w = g.wx if g.ax != 0.0 else g.wy
        if g.ax != 0.0 and g.ay != 0.0 and abs(g.wx - g.wy) > 1e-12:
            raise ValueError("a wave has one frequency; this gait has wx != wy")
        out = cls(ax=g.ax, ay=g.ay, dx=g.dx, dy=g.dy, phi=g.phi, w=w,
                  direction=g.direction, modifier=1.0 if g.modifier else 0.0)
        return replace(out, **changes)

    def period(self) -> float:
        return 2.0 * math.pi / self.w

    def scale(self, n: int) -> float:
        return 1.0 + self.taper * (n - 3) / 2.0

    def angles(self, tau: float) -> np.ndarray:
        q = np.zeros(m.N_JOINTS)
        x = self.w * tau
        for n in LATERAL:
            q[n] = self.scale(n) * self.ax * math.sin(
                x + self.direction * (n * self.dx + self.phx)) + self.bias
        for n in VERTICAL:
            q[n] = self.scale(n) * self.ay * math.sin(x + self.direction * n * self.dy + self.phi)
        if self.modifier:
            for n in MODIFIED_JOINTS:
                q[n] += self.modifier * (terminal_modifier(q[n]) - q[n])
        return q

    def peak_rates(self) -> np.ndarray:
        """Peak |d angle / d tau| per joint (rad per s of gait time), sampled; with the
        modifier the terminal joints' rate is larger than the sinusoid's."""
        out = np.zeros(m.N_JOINTS)
        for n in LATERAL:
            out[n] = abs(self.scale(n) * self.ax * self.w)
        for n in VERTICAL:
            out[n] = abs(self.scale(n) * self.ay * self.w)
        if self.modifier:
            taus = np.linspace(0.0, self.period(), 512, endpoint=False)
            h = 1e-5
            for n in MODIFIED_JOINTS:
                r = [abs(self.angles(t + h)[n] - self.angles(t - h)[n]) / (2 * h) for t in taus]
                out[n] = max(out[n], max(r))
        return out

    def peak_angles(self) -> np.ndarray:
        """Largest |angle| per joint over a cycle (bounds, exact without the modifier)."""
        out = np.zeros(m.N_JOINTS)
        for n in LATERAL:
            out[n] = abs(self.scale(n) * self.ax) + abs(self.bias)
        for n in VERTICAL:
            a = abs(self.scale(n) * self.ay)
            out[n] = max(a, math.pi / 2) if self.modifier and n in MODIFIED_JOINTS else a
        return out

    def max_speed(self, vlim=None) -> float:
        """Largest speed (gait time per time) keeping every joint within ``vlim``."""
        vlim = m.velocity_limits() if vlim is None else np.asarray(vlim, dtype=float)
        r = self.peak_rates()
        with np.errstate(divide="ignore"):
            s = np.where(r > 0, vlim / np.where(r > 0, r, 1.0), np.inf)
        return float(s.min())


def lerp(a: WaveParams, b: WaveParams, s: float) -> WaveParams:
    """Parameters a fraction s of the way from a to b (each field linearly)."""
    return WaveParams(**{f.name: (1 - s) * getattr(a, f.name) + s * getattr(b, f.name)
                         for f in fields(WaveParams)})


def smoothstep(u: float) -> float:
    u = min(1.0, max(0.0, u))
    return u * u * (3.0 - 2.0 * u)


def _smoothstep_integral(u: float) -> float:
    """Integral of smoothstep from 0 to u (u in [0, 1]): u^3 - u^4 / 2."""
    u = min(1.0, max(0.0, u))
    return u**3 - u**4 / 2.0


@dataclass(frozen=True)
class _Ramp:
    start: float  # absolute time
    duration: float
    p0: WaveParams
    p1: WaveParams
    s0: float  # speed before
    s1: float  # speed after
    tau0: float  # gait time at start

    def fraction(self, t: float) -> float:
        return smoothstep((t - self.start) / self.duration)

    def params(self, t: float) -> WaveParams:
        u = self.fraction(t)
        return self.p0 if u <= 0.0 else self.p1 if u >= 1.0 else lerp(self.p0, self.p1, u)

    def speed(self, t: float) -> float:
        return self.s0 + (self.s1 - self.s0) * self.fraction(t)

    def tau(self, t: float) -> float:
        dt = t - self.start
        if dt <= 0.0:
            return self.tau0 + self.s0 * dt
        if dt >= self.duration:
            return (self.tau0 + self.duration * (self.s0 + self.s1) / 2.0
                    + self.s1 * (dt - self.duration))
        u = dt / self.duration
        return self.tau0 + self.s0 * dt + (self.s1 - self.s0) * self.duration * \
            _smoothstep_integral(u)


class DriveMotion:
    """The commanded motion of one snake driving a steerable wave (module doc).

    ``state(t)`` gives (positions, velocities) at absolute time t; :meth:`command` takes a
    new (parameters, speed) from ``now``; :meth:`tau` is the gait time (the phase: cycles
    played = tau / period)."""

    def __init__(self, params: WaveParams, speed: float, now: float, p0, v0=None,
                 vlim=None, tau0: float | None = None):
        if not (math.isfinite(speed) and speed >= 0.0):
            raise ValueError(f"speed must be finite and >= 0, got {speed}")
        self.vlim = m.velocity_limits() if vlim is None else np.asarray(vlim, dtype=float)
        p0 = np.asarray(p0, dtype=float)
        v0 = np.zeros(m.N_JOINTS) if v0 is None else np.asarray(v0, dtype=float)
        tau0 = nearest_phase(params, p0, self.vlim) if tau0 is None else float(tau0)
        p1 = params.angles(tau0)
        v1 = speed * self._rate(params, tau0)
        duration, v0u, v1u = plan_blend(p0, v0, p1, v1, self.vlim)
        self.blend: Blend | None = Blend(now, duration, p0, v0u, p1, v1u)
        start = now + duration
        self._ramp = _Ramp(start, 1e-9, params, params, speed, speed, tau0)
        self.t_start = start  # the wave starts (the blend ends) here

    @staticmethod
    def _rate(params: WaveParams, tau: float) -> np.ndarray:
        h = 1e-6
        return (params.angles(tau + h) - params.angles(tau - h)) / (2 * h)

    # -- queries --

    def blending(self, t: float) -> bool:
        return self.blend is not None and t < self.blend.end

    def params(self, t: float) -> WaveParams:
        return self._ramp.params(max(t, self.t_start))

    def speed(self, t: float) -> float:
        return 0.0 if t < self.t_start else self._ramp.speed(t)

    def tau(self, t: float) -> float:
        """Gait time at t (constant during the start blend)."""
        return self._ramp.tau(max(t, self.t_start))

    def cycles(self, t0: float, t1: float) -> float:
        """Gait cycles played between t0 and t1 (at the period of the parameters at t1)."""
        return (self.tau(t1) - self.tau(t0)) / self.params(t1).period()

    def fraction(self, t: float) -> float:
        """How far the last command's ramp is at t (0 at its start, 1 from its end)."""
        return self._ramp.fraction(max(t, self.t_start))

    def target(self) -> tuple[WaveParams, float]:
        """The (parameters, speed) the motion is going to."""
        return self._ramp.p1, self._ramp.s1

    def ramp_end(self) -> float:
        return self._ramp.start + self._ramp.duration

    def _position(self, t: float) -> np.ndarray:
        if self.blending(t):
            return self.blend.state(t)[0]
        t = max(t, self.t_start)
        return self._ramp.params(t).angles(self._ramp.tau(t))

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if self.blending(t):
            return self.blend.state(t)
        q = self._position(t)
        # central difference in time (one-sided at the end of the start blend)
        lo = max(t - _FD, self.t_start)
        v = (self._position(t + _FD) - self._position(lo)) / (t + _FD - lo)
        return q, v

    # -- commands --

    def command(self, params: WaveParams, speed: float, now: float,
                ramp: float | None = None) -> float:
        """Move to ``params`` at ``speed`` from ``now`` along a ramp of ``ramp`` s (default:
        one cycle of the new wave at the faster of the old and new speeds, at least
        RAMP_MIN: the command is in within a gait cycle); the ramp is lengthened (x1.25
        steps) until the joints stay within their velocity and joint limits. Returns the
        ramp's duration.
        During the start blend, the blend is re-planned onto the new wave."""
        if not (math.isfinite(speed) and speed >= 0.0):
            raise ValueError(f"speed must be finite and >= 0, got {speed}")
        if self.blending(now):
            q, v = self.blend.state(now)
            self.__init__(params, speed, now, q, v, self.vlim, self._ramp.tau0)
            return self.blend.duration
        now = max(now, self.t_start)
        p0, s0, tau0 = self._ramp.params(now), self._ramp.speed(now), self._ramp.tau(now)
        if ramp is None:
            ramp = max(RAMP_MIN, params.period() / max(s0, speed, 1e-3))
        ramp = float(ramp)
        for _ in range(20):
            r = _Ramp(now, ramp, p0, params, s0, float(speed), tau0)
            if self._ramp_ok(r):
                break
            ramp *= 1.25
        self._ramp = r
        return ramp

    def _ramp_ok(self, r: _Ramp, samples: int = 60) -> bool:
        ts = r.start + np.linspace(0.0, r.duration, samples + 1)
        qs = np.array([r.params(t).angles(r.tau(t)) for t in ts])
        v = np.abs(np.diff(qs, axis=0)) / (r.duration / samples)
        lo, hi = m.joint_limits()
        return bool(np.all(v <= self.vlim) and np.all(qs >= lo) and np.all(qs <= hi))

    def shift(self, dt: float) -> None:
        """Move the plan by dt in time (after a clock jump)."""
        r = self._ramp
        self._ramp = replace(r, start=r.start + dt)
        self.t_start += dt
        if self.blend is not None:
            b = self.blend
            self.blend = Blend(b.start + dt, b.duration, b.p0, b.v0, b.p1, b.v1)

    def points(self, now: float, horizon: float, step: float):
        """(first, offsets, positions, velocities) over ``horizon`` s on the clock's grid of
        ``step`` from 0 (:func:`~requbis_ros.core.gait_motion.sample_on_grid`)."""
        return sample_on_grid(self.state, now, 0.0, horizon, step)
