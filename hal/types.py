"""Values that cross the HAL boundary: frozen and in SI units."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Optional


class Lifecycle(enum.Enum):
    """ros2_control's lifecycle, each state with one meaning."""

    UNCONFIGURED = "unconfigured"  # nothing talks
    INACTIVE = "inactive"  # bus up, drives configured, read() works, no torque
    ACTIVE = "active"  # drives enabled, write() accepted
    FAULT = "fault"  # a drive or the bus failed: read() works, write() refuses
    FINALIZED = "finalized"  # shut down


class HalEventKind(enum.Enum):
    DRIVE_FAULT = "drive_fault"  # EMCY or statusword fault bit
    HEARTBEAT_LOST = "heartbeat_lost"
    BUS_ERROR = "bus_error"  # error passive, bus off, error frames
    STALE = "stale"  # a TPDO missed this cycle


@dataclass(frozen=True, slots=True)
class HalEvent:
    kind: HalEventKind
    node: Optional[int]
    code: int = 0
    message: str = ""


@dataclass(frozen=True, slots=True)
class JointState:
    """One cycle's reading of the three actuated joints.

    ``position`` is the encoder angle q_a in rad (the HAL knows no kinematics: the
    encoder bias is the calibration's business).  ``velocity`` and ``torque`` are NaN
    when the PDO layout does not carry them.  ``fresh[i]`` is False when drive i's TPDO
    did not arrive for this cycle (the value is then the last one received).
    """

    t: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    torque: tuple[float, float, float]
    counts: tuple[int, int, int]
    statusword: tuple[int, int, int]
    fresh: tuple[bool, bool, bool]
    events: tuple[HalEvent, ...] = field(default=())


@dataclass(frozen=True, slots=True)
class JointCommand:
    """Joint-side torques in N*m."""

    torque: tuple[float, float, float]


ZERO_COMMAND = JointCommand((0.0, 0.0, 0.0))
