"""Servo backends of the driver node: the interface (:mod:`.base`); the backends by name
are in :mod:`.factory`, the implementations in :mod:`.sim_bridge` and :mod:`.dynamixel`."""

from .base import (
    DIAG_ERROR,
    DIAG_OK,
    DIAG_STALE,
    DIAG_WARN,
    BackendError,
    DiagStatus,
    JointReading,
    ServoBackend,
)

__all__ = ["DIAG_ERROR", "DIAG_OK", "DIAG_STALE", "DIAG_WARN", "BackendError", "DiagStatus",
           "JointReading", "ServoBackend"]
