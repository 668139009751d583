"""The HAL's exception tree, sorted by phase (as python-can does)."""

from __future__ import annotations

from typing import Optional


class HalError(Exception):
    """Base of every HAL error."""


class HalConfigError(HalError):
    """The hardware description is wrong (unknown backend, bad option)."""


class HalInitError(HalError):
    """Bringing the hardware up failed; names the node and the step."""

    def __init__(self, message: str, node: Optional[int] = None, step: Optional[str] = None):
        self.node = node
        self.step = step
        prefix = ""
        if node is not None:
            prefix += f"node {node}: "
        if step is not None:
            prefix += f"{step}: "
        super().__init__(prefix + message)


class ProfileMismatch(HalInitError, HalConfigError):
    """The drive contradicts the profile (rated torque, encoder resolution, gear, polarity), or
    holds a setting rpmctl cannot run with and will not change (a stored torque offset it refuses
    to clear, an EMCY identifier rpmctl's frames use): a configuration error too (exit 2: no
    restart fixes it), naming the joint; ``index``: the object, for the profile setting it
    is checked against (``field``, filled in by rpmctl.rig.configure)."""

    def __init__(self, message: str, node: Optional[int] = None, step: Optional[str] = None,
                 index: Optional[int] = None):
        super().__init__(message, node, step)
        self.index, self.field = index, None


class DriveRefusedValue(HalInitError, HalConfigError):
    """A drive refused a value the configuration asked for with a value-range SDO abort
    (0x0609003x): the configuration is wrong for this drive (exit 2), not the bus.  Carries the
    object, the value and the drive's range where its EDS gives one; ``field`` is filled in by
    whoever knows which setting produced the value."""

    def __init__(self, message: str, node: int, step: str, index: int, sub: int, value, field: Optional[str] = None):
        self.index, self.sub, self.value, self.field = index, sub, value, field
        super().__init__(message, node, step)


class HalOperationError(HalError):
    """A failure while running (bus error, call in the wrong lifecycle state)."""


class HalTimeoutError(HalOperationError):
    """Something did not answer in time."""


class LifecycleError(HalOperationError):
    """A call that the current lifecycle state does not allow (write outside ACTIVE)."""


# CiA 301 / CiA 402 emergency codes the drives send, with their meaning.
EMCY_MEANINGS = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit at the motor output",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature, device",
    0x4310: "excess temperature, drive",
    0x5530: "data storage error",
    0x6320: "parameter error",
    0x7305: "incremental sensor 1 fault (encoder)",
    0x7500: "communication error",
    0x8100: "communication (NMT left OPERATIONAL while enabled)",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8700: "sync controller: SYNC lost (0x1006 supervision)",
    0x8611: "following error",
    0x8612: "reference limit",
    0xFF00: "device specific",
}


def emcy_meaning(code: int) -> str:
    if code in EMCY_MEANINGS:
        return EMCY_MEANINGS[code]
    for mask in (0xFFF0, 0xFF00, 0xF000):
        if (code & mask) in EMCY_MEANINGS and (code & mask) != 0:
            return EMCY_MEANINGS[code & mask] + f" (0x{code:04X})"
    return f"unknown error code 0x{code:04X}"


class DriveFault(HalError):
    """A drive reported a fault: node, CiA 402 error code and its meaning."""

    def __init__(self, node: int, code: int, meaning: Optional[str] = None, source: str = "emcy"):
        self.node = node
        self.code = code
        self.meaning = meaning or emcy_meaning(code)
        self.source = source
        super().__init__(f"drive node {node}: fault 0x{code:04X} ({self.meaning}) [{source}]")
