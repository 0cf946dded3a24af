"""The driver's backends by name (its ``backend`` parameter)."""

from __future__ import annotations

from typing import Sequence

from .base import ATTACHMENT_TIMEOUT, BackendError, ServoBackend

BACKENDS = ("sim", "dynamixel")
ALIASES = {"pybullet": "sim"}  # the sim backend's name before it became a ROS bridge


def make_backend(name: str, joint_names: Sequence[str], lower, upper, **options) -> ServoBackend:
    """The backend called ``name``, not yet opened; unknown names raise BackendError.

    ``sim`` (alias ``pybullet``): the sim node's servos over its topics
    (:class:`~requbis_ros.backends.sim_bridge.SimBridgeBackend`); options ``snake``,
    ``context`` (rclpy context), ``connect_timeout``, ``state_timeout``,
    ``attachment_timeout`` (wall s), ``sim_identity`` (the sim to follow, '' = the first
    heard).
    ``dynamixel``: see :func:`requbis_ros.backends.dynamixel.from_options`.
    """
    name = ALIASES.get(name, name)
    if name == "sim":
        from .sim_bridge import SimBridgeBackend

        return SimBridgeBackend(
            str(options.get("snake", "")), joint_names, lower, upper,
            context=options.get("context"),
            connect_timeout=float(options.get("connect_timeout", 10.0)),
            state_timeout=float(options.get("state_timeout", 2.0)),
            sim_identity=str(options.get("sim_identity", "") or ""),
            attachment_timeout=float(options.get("attachment_timeout", ATTACHMENT_TIMEOUT)))
    if name == "dynamixel":
        from .dynamixel import from_options

        return from_options(joint_names, lower, upper, **options)
    raise BackendError(f"unknown backend {name!r}; known backends: {', '.join(BACKENDS)}")
