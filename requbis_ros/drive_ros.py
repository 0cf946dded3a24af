"""The gait node's drive part: cmd_vel per agent, its refusals and limits, odometry.

Kept apart from gait_node.py, which calls it; the planning and the motion are the core's
(:mod:`requbis_ros.core.drive`, :mod:`~requbis_ros.core.drive_agent`, the legged planners).
The legged planners run model checks of seconds (the quadruped's stride: about 3 s of
bisection and 7-20 s of full check per new shape; the biped's gaits: about 30 s each the
first time) in a planning process (:func:`plan_worker`), started at the first legged
command: the node's timers keep their rate, and a newer command replaces one waiting.
"""

from __future__ import annotations

import math
import signal

import numpy as np

from requbis_ros.core.drive import AXES, Limit, Twist
from requbis_ros.core.odometry import BIPED_NOISE, QUAD_NOISE

UNUSED_AXES = ("linear.z", "angular.x", "angular.y")


def twist_of(msg) -> tuple[Twist | None, str, tuple]:
    """(Twist, "", limits for unused axes) of a geometry_msgs/Twist, or (None, why, ())
    when a field is not finite."""
    vals = {"linear.x": msg.linear.x, "linear.y": msg.linear.y, "linear.z": msg.linear.z,
            "angular.x": msg.angular.x, "angular.y": msg.angular.y, "angular.z": msg.angular.z}
    bad = [f"{k} = {v}" for k, v in vals.items() if not math.isfinite(v)]
    if bad:
        return None, f"not finite: {', '.join(bad)}", ()
    unused = tuple(Limit(a, vals[a], 0.0, "a planar robot: not used")
                   for a in UNUSED_AXES if vals[a] != 0.0)
    return Twist(vals["linear.x"], vals["linear.y"], vals["angular.z"]), "", unused


def fill_twist(msg, twist: Twist):
    msg.linear.x, msg.linear.y, msg.angular.z = (float(v) for v in twist.as_tuple())
    return msg


def describe(plan_name: str, expected: Twist, limits) -> str:
    text = (f"driving {plan_name}: expected linear.x {expected.vx:+.4f} linear.y "
            f"{expected.vy:+.4f} m/s, angular.z {expected.wz:+.4f} rad/s")
    if limits:
        text += "; limited: " + "; ".join(str(lm) for lm in limits)
    return text


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def body_velocity(p0, p1, dt: float) -> np.ndarray:
    """(vx, vy, wz) in the base frame at p0 that moved p0 to p1 in dt."""
    if dt <= 0:
        return np.zeros(3)
    c, s = math.cos(p0[2]), math.sin(p0[2])
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    dth = (p1[2] - p0[2] + math.pi) % (2 * math.pi) - math.pi
    return np.array([c * dx + s * dy, -s * dx + c * dy, dth]) / dt


def noise_rates(cal, linear: str, lateral: str) -> dict:
    """The odometry's random-walk rates per kind of agent: ``snake`` from the calibration's
    spread of the families it drives, the legged agents' from their measured courses
    (odometry.BIPED_NOISE, QUAD_NOISE)."""
    return {"snake": cal.snake_noise((linear, lateral)), "biped": BIPED_NOISE,
            "quadruped": QUAD_NOISE}


def plan_worker(conn, cache_dir: str | None, calibration=None) -> None:
    """The drive's planning process: receives (agent, kind, twist tuple), plans the latest
    request per agent, sends (agent, kind, twist tuple, plan, sequence, error). The biped's
    checked gaits are kept in ``cache_dir`` across runs (None: not kept); ``calibration``
    (:class:`requbis_ros.core.drive.Calibration`): the biped's planner plans with its slip
    (the world's velocities; None: the model's)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from requbis_ros.core import biped, quad_turn
    from requbis_ros.core.biped_drive import BipedDrive
    from requbis_ros.core.drive_agent import cycle_of
    from requbis_ros.core.plan_cache import PlanCache
    from requbis_ros.core.quad_drive import QuadDrive

    cache = PlanCache(cache_dir)
    slip = None if calibration is None else calibration.biped_slip
    bd, qdr, entry = BipedDrive(check=True, cache=cache, slip=slip), QuadDrive(), None
    while True:
        try:
            reqs = [conn.recv()]
            while conn.poll():
                reqs.append(conn.recv())
        except (EOFError, OSError):
            return
        latest = {}
        for r in reqs:
            latest[r[0]] = r
        for agent, kind, tw in latest.values():
            try:
                if kind == "biped":
                    plan = bd.plan(Twist(*tw))
                    if entry is None:
                        entry = cache.get("biped_entry", (), lambda: biped.walk_sequence(
                            biped.WalkParams(steps=1))[0])
                    seq = None if plan.refused or not plan.sequences else (
                        cycle_of(plan.sequences, f"drive_{plan.gait}"), entry)
                else:
                    plan = qdr.plan(Twist(*tw), check=True)
                    seq = None if plan.refused else (
                        quad_turn.checked_cycle(plan.motion, qdr.params)[0], None)
                conn.send((agent, kind, tw, plan, seq, ""))
            except Exception as e:  # noqa: BLE001 - the node reports it as a refusal
                conn.send((agent, kind, tw, None, None, f"{type(e).__name__}: {e}"))


__all__ = ["AXES", "twist_of", "fill_twist", "describe", "yaw_quaternion", "body_velocity",
           "noise_rates", "plan_worker"]
