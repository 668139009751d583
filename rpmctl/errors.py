"""rpmctl's exception tree.  HAL errors live in :mod:`rpmctl_hal.errors` and are translated
at the boundary; the CLI maps ConfigError to exit code 2 and RpmctlError to 1."""


class RpmctlError(Exception):
    """Base of every error rpmctl raises on purpose."""


class ConfigError(RpmctlError):
    """A profile, trajectory or request that does not validate; names file, key, value, range."""


class PlanningError(RpmctlError):
    """A trajectory that fails the checks before motion (reach, singularity, limits)."""


class SafetyFault(RpmctlError):
    """The group fault reaction fired: the robot was stopped. ``reason`` is a short code."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


class LogError(RpmctlError):
    """An MCAP log that cannot be used (unknown schema, missing topic, damaged)."""
