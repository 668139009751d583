"""Values that cross the HAL boundary: immutable and in SI units.

The two made every cycle (:class:`JointState`, :class:`JointCommand`) are named tuples: built
in about 0.3 us against 1 us for a frozen dataclass of the same fields (its __init__ sets each
field through object.__setattr__), read by attribute as before."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import NamedTuple, Optional


class Lifecycle(enum.Enum):
    """ros2_control's lifecycle, each state with one meaning."""

    UNCONFIGURED = "unconfigured"  # nothing talks
    INACTIVE = "inactive"  # bus up, drives configured, read() works, no torque
    ENABLING = "enabling"  # the cycle walks every drive to OPERATION ENABLED (zero torque)
    ACTIVE = "active"  # drives enabled, write() takes torques
    DISABLING = "disabling"  # the cycle walks every drive to SWITCH ON DISABLED
    RESETTING = "resetting"  # fault reset by the cycle (rising edge of bit 7)
    FAULT = "fault"  # a drive or the bus failed: read() works, write() sends quick stop at zero torque
    FINALIZED = "finalized"  # shut down


class HalEventKind(enum.Enum):
    DRIVE_FAULT = "drive_fault"  # the statusword shows FAULT / FAULT REACTION ACTIVE (code: the drive's EMCY), or
    # a drive left OPERATION ENABLED / OPERATIONAL by itself while ACTIVE
    DRIVE_WARNING = "drive_warning"  # an EMCY while the drive did not fault (temperature, voltage...): logged, no stop
    HEARTBEAT_LOST = "heartbeat_lost"
    BUS_ERROR = "bus_error"  # error passive, bus off, error frames
    STALE = "stale"  # a TPDO missed this cycle


SEVERITIES = ("info", "warning", "fault")


@dataclass(frozen=True, slots=True)
class HalEvent:
    """``severity``: "info" (counted and logged: a single error frame, an ACK error, a
    controller restart), "warning" (error passive, a stale TPDO, an EMCY of a drive that
    did not fault: kind DRIVE_WARNING) or "fault" (bus off, a drive whose statusword shows
    FAULT, a lost heartbeat: the group fault reaction)."""

    kind: HalEventKind
    node: Optional[int]
    code: int = 0
    message: str = ""
    severity: str = "fault"


class JointState(NamedTuple):
    """One cycle's reading of the three actuated joints.

    ``position`` is the encoder angle q_a in rad (the HAL knows no kinematics: the
    encoder bias is the calibration's business).  ``velocity`` and ``torque`` are NaN
    when the PDO layout does not carry them.  ``fresh[i]`` is False when drive i's TPDO
    did not arrive for this cycle (the value is then the last one received).
    ``sample_time`` is when this cycle's SYNC went out (the drives sample at SYNC), in s
    on the HAL's clock: time.monotonic() in real time, the loop's ``now`` in lockstep;
    only differences are meaningful.  Differentiate encoder angles over it, not over ``t``.
    """

    t: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    torque: tuple[float, float, float]
    counts: tuple[int, int, int]
    statusword: tuple[int, int, int]
    fresh: tuple[bool, bool, bool]
    events: tuple[HalEvent, ...] = ()
    sample_time: float = float("nan")


class JointCommand(NamedTuple):
    """Joint-side torques in N*m."""

    torque: tuple[float, float, float]


ZERO_COMMAND = JointCommand((0.0, 0.0, 0.0))
