"""rpmctl's exception tree.  HAL errors live in :mod:`rpmctl_hal.errors` and are translated
at the boundary; the CLI maps ConfigError, PlanningError and LogError to exit code 2 and every other
RpmctlError to 1."""


class RpmctlError(Exception):
    """Base of every error rpmctl raises on purpose."""


class ConfigError(RpmctlError):
    """A profile, trajectory or request that does not validate; names file, key, value, range.

    ``field`` is the offending key's dotted path (``limits.workspace_x_mm``) or option
    (``--fault``) when there is one: ``--json`` errors carry it."""

    def __init__(self, message: str, field: str | None = None):
        self.field = field
        super().__init__(message)


class PlanningError(RpmctlError):
    """A trajectory that fails the checks before motion (reach, singularity, limits).

    ``field``: the key that bounds what failed, the profile's limit (``limits.max_velocity_m_s``)
    or the trajectory's own key (``path``, ``motion.max_jerk_m_s3``): ``--json`` errors carry it."""

    def __init__(self, message: str, field: str | None = None):
        self.field = field
        super().__init__(message)


class SafetyFault(RpmctlError):
    """The group fault reaction fired: the robot was stopped. ``reason`` is a short code."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


class LogError(RpmctlError):
    """An input log or readings file that cannot be used (not rpmctl's, unknown schema,
    missing topic, damaged): a usage error, exit 2, nothing moved."""
