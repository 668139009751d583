"""Profiles and trajectories: YAML parsed once, at the door, into frozen typed objects.

Every validation error names the file, the key path, the value and the allowed range
(:class:`~rpmctl.errors.ConfigError`).  Values in YAML that are not SI carry their unit
in the key name (``base_mm``, ``counts_per_rev``, ``rate_hz``); the objects convert to
SI once (``Geometry``).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import ConfigError
from .kinematics import Geometry

from rpmctl_profiles import PROFILES_DIR


def _frozen() -> ConfigDict:
    return ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


Pos = Annotated[float, Field(gt=0)]
Mm = Annotated[float, Field(ge=-2000, le=2000)]
Vec2Mm = tuple[Mm, Mm]
Mode = Literal[1, -1]


class GeometryModel(BaseModel):
    """The geometry block, the same shape in every file."""

    model_config = _frozen()
    base_mm: tuple[Vec2Mm, Vec2Mm, Vec2Mm]
    active_link_mm: tuple[Annotated[float, Field(gt=10, le=2000)], ...] = Field(min_length=3, max_length=3)
    passive_link_mm: tuple[Annotated[float, Field(gt=10, le=2000)], ...] = Field(min_length=3, max_length=3)
    encoder_bias_rad: tuple[Annotated[float, Field(ge=-0.5, le=0.5)], ...] = Field((0.0, 0.0, 0.0), min_length=3, max_length=3)
    working_mode: tuple[Mode, Mode, Mode] = (1, 1, 1)

    def to_geometry(self) -> Geometry:
        return Geometry.from_mm(self.base_mm, self.active_link_mm, self.passive_link_mm, self.encoder_bias_rad, self.working_mode)


class DriveModel(BaseModel):
    model_config = _frozen()
    name: str = Field(min_length=1, max_length=32)
    node_id: int = Field(ge=1, le=127)
    counts_per_rev: int = Field(ge=16, le=2**24, description="encoder counts per motor revolution")
    gear_ratio: float = Field(ge=1, le=1000, description="motor revolutions per joint revolution")
    motor_rated_torque_mnm: float = Field(gt=0, le=1e6, description="0x6076, motor side")
    max_torque_permille: int = Field(1000, ge=1, le=32767, description="0x6072")
    direction: Literal[1, -1] = 1
    zero_offset_counts: int = Field(0, ge=-(2**31), le=2**31 - 1)


class BusModel(BaseModel):
    """Where the drives are.  ``interface: null`` defers to python-can's own
    configuration file and environment variables (CAN_INTERFACE, CAN_CHANNEL, ...)."""

    model_config = _frozen()
    interface: Optional[str] = "virtual"
    channel: Optional[Union[str, int]] = "rpmctl"
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000)
    options: dict[str, Any] = Field(default_factory=dict)
    simulate: bool = Field(True, description="start the built-in simulated drives on this bus")
    master_node_id: int = Field(127, ge=1, le=127)
    master_heartbeat_ms: int = Field(100, ge=10, le=1000)
    drive_heartbeat_ms: int = Field(100, ge=10, le=1000)
    heartbeat_timeout_factor: float = Field(2.5, ge=1.5, le=10)
    boot_timeout_s: float = Field(3.0, gt=0, le=60)
    sdo_timeout_s: float = Field(0.5, gt=0, le=10)
    tpdo_fields: tuple[Literal["statusword", "position_actual", "torque_actual", "velocity_actual"], ...] = (
        "statusword",
        "position_actual",
    )
    tpdo_wait_fraction: float = Field(0.5, gt=0, le=0.9, description="share of the period read() waits for TPDOs")
    stale_cycles_fault: int = Field(3, ge=1, le=100)

    @field_validator("tpdo_fields")
    @classmethod
    def _tpdo_has_basics(cls, v):
        for need in ("statusword", "position_actual"):
            if need not in v:
                raise ValueError(f"must include {need!r}")
        if len(set(v)) != len(v):
            raise ValueError("must not repeat a field")
        return v


class ControlModel(BaseModel):
    model_config = _frozen()
    rate_hz: float = Field(1000, ge=100, le=1000)
    kp_n_per_m: tuple[Annotated[float, Field(ge=0, le=1e7)], Annotated[float, Field(ge=0, le=1e7)]] = (35000, 35000)
    kv_n_s_per_m: tuple[Annotated[float, Field(ge=0, le=1e5)], Annotated[float, Field(ge=0, le=1e5)]] = (300, 300)
    velocity_filter_hz: float = Field(150, ge=0, le=5000, description="first-order low-pass on joint rates, 0 = off")
    torque_limit_nm: tuple[Annotated[float, Field(gt=0, le=1000)], ...] = Field((40, 40, 40), min_length=3, max_length=3)
    realtime: bool = Field(True, description="try SCHED_FIFO, mlockall, cpu_dma_latency")
    rt_priority: int = Field(80, ge=1, le=99)
    spin_us: float = Field(0, ge=0, le=1000, description="spin this long before each deadline (0: sleep only)")


class LimitsModel(BaseModel):
    """Limits checked before motion and watched during it (the group fault reaction)."""

    model_config = _frozen()
    max_velocity_m_s: float = Field(0.5, gt=0, le=5)
    max_acceleration_m_s2: float = Field(20, gt=0, le=200)
    max_jerk_m_s3: float = Field(2000, gt=0, le=1e6)
    max_joint_velocity_rad_s: float = Field(6.0, gt=0, le=100)
    min_singularity_margin: float = Field(0.15, ge=0, le=1)
    workspace_x_mm: tuple[float, float] = (40, 500)
    workspace_y_mm: tuple[float, float] = (20, 480)
    following_error_mm: float = Field(5.0, gt=0, le=100, description="allowed task-space error at rest")
    following_error_per_m_s_mm: float = Field(20.0, ge=0, le=1000, description="added per m/s of reference speed")
    saturation_time_s: float = Field(0.2, gt=0, le=10, description="torque saturated longer than this faults")
    missed_cycle_streak: int = Field(10, ge=1, le=10000)
    encoder_jump_factor: float = Field(3.0, ge=1, le=100, description="x max joint velocity x period")
    stop_time_s: float = Field(0.15, gt=0, le=5, description="ramped stop duration")
    task_mass_estimate_kg: float = Field(3.0, gt=0, le=100, description="for the torque check before motion")
    closure_tolerance_mm: float = Field(5.0, gt=0, le=100,
                                        description="the three chains must agree on the end-effector point within this")
    max_stall_s: float = Field(0.05, gt=0, le=5, description="longest time between two completed cycles")


class RobotProfile(BaseModel):
    model_config = _frozen()
    name: str = "robot"
    geometry: GeometryModel
    drives: tuple[DriveModel, DriveModel, DriveModel]
    control: ControlModel = ControlModel()
    limits: LimitsModel = LimitsModel()
    bus: BusModel = BusModel()
    provenance: Optional[dict[str, Any]] = None
    source: Optional[str] = Field(None, exclude=True)
    sha256: Optional[str] = Field(None, exclude=True)

    @model_validator(mode="after")
    def _unique_nodes(self):
        ids = [d.node_id for d in self.drives]
        if len(set(ids)) != 3:
            raise ValueError(f"drives: node ids must be distinct, got {ids}")
        if self.bus.master_node_id in ids:
            raise ValueError(f"bus.master_node_id {self.bus.master_node_id} collides with a drive node id {ids}")
        return self

    @property
    def period_s(self) -> float:
        return 1.0 / self.control.rate_hz


class EncoderSimModel(BaseModel):
    model_config = _frozen()
    noise_rad: float = Field(0.0, ge=0, le=0.01)
    seed: int = Field(1, ge=0, le=2**32 - 1)


class DynamicsModel(BaseModel):
    """Physical values of the simulated build (reasoning in profiles/sim/table1.yaml)."""

    model_config = _frozen()
    rotor_inertia_kg_m2: float = Field(1.4e-5, gt=0, le=1)
    active_link_inertia_kg_m2: float = Field(6.0e-3, ge=0, le=10, description="about the actuated joint")
    passive_link_mass_kg: float = Field(0.3, ge=0, le=50)
    end_effector_mass_kg: float = Field(0.5, gt=0, le=50)
    viscous_nm_s_per_rad: float = Field(0.3, ge=0, le=100, description="joint side")
    coulomb_nm: float = Field(0.2, ge=0, le=100, description="joint side")
    coulomb_smoothing_rad_s: float = Field(0.02, ge=0.005, le=1, description="tanh smoothing of Coulomb friction")


class SimBuildModel(BaseModel):
    model_config = _frozen()
    name: str = "sim"
    geometry: GeometryModel
    encoder: EncoderSimModel = EncoderSimModel()
    dynamics: DynamicsModel = DynamicsModel()
    initial_position_mm: tuple[float, float] = (290.0, 250.0)
    vendor_id: int = Field(0x0000_05A1, ge=0, le=2**32 - 1)
    product_code: int = Field(0x402, ge=0, le=2**32 - 1)
    source: Optional[str] = Field(None, exclude=True)
    sha256: Optional[str] = Field(None, exclude=True)


# ------------------------------------------------------------------- trajectories
Point = tuple[float, float]


class LinePath(BaseModel):
    model_config = _frozen()
    kind: Literal["line"]
    start_m: Point
    end_m: Point


class PolylinePath(BaseModel):
    model_config = _frozen()
    kind: Literal["polyline"]
    points_m: tuple[Point, ...] = Field(min_length=2, max_length=10000)


class CirclePath(BaseModel):
    model_config = _frozen()
    kind: Literal["circle", "arc"]
    center_m: Point
    radius_m: float = Field(gt=1e-4, le=1.0)
    start_angle_deg: float = Field(0.0, ge=-360, le=360)
    sweep_deg: float = Field(360.0, ge=-3600, le=3600, description="counter-clockwise positive")

    @field_validator("sweep_deg")
    @classmethod
    def _nonzero(cls, v):
        if abs(v) < 1e-6:
            raise ValueError("must not be 0")
        return v


class GridPath(BaseModel):
    """Computed from the profile's geometry: ~count points over the workspace that is
    reachable with at least ``min_singularity_margin`` (rpmctl.calibration.paths)."""

    model_config = _frozen()
    kind: Literal["grid"]
    count: int = Field(100, ge=12, le=2000)
    min_singularity_margin: float = Field(0.3, ge=0.05, le=0.95)


class MotionModel(BaseModel):
    model_config = _frozen()
    kind: Literal["trapezoidal", "ruckig"] = "trapezoidal"
    max_velocity_m_s: float = Field(gt=0, le=5)
    max_acceleration_m_s2: float = Field(gt=0, le=200)
    max_jerk_m_s3: Optional[float] = Field(None, gt=0, le=1e6)
    stop_at_corners: bool = True

    @model_validator(mode="after")
    def _jerk(self):
        if self.kind == "ruckig" and self.max_jerk_m_s3 is None:
            raise ValueError("max_jerk_m_s3 is required for kind 'ruckig' (allowed (0, 1e6])")
        return self


class ApproachModel(BaseModel):
    model_config = _frozen()
    max_velocity_m_s: float = Field(0.05, gt=0, le=1)
    max_acceleration_m_s2: float = Field(0.5, gt=0, le=20)
    settle_s: float = Field(0.2, ge=0, le=10)


class SampleModel(BaseModel):
    """Calibration trajectories: stop at ``count`` points, settle, average a window."""

    model_config = _frozen()
    count: int = Field(100, ge=8, le=2000)
    settle_s: float = Field(0.15, ge=0, le=10)
    average_s: float = Field(0.05, ge=0.001, le=10)


class Trajectory(BaseModel):
    model_config = _frozen()
    name: str = "trajectory"
    path: Union[LinePath, PolylinePath, CirclePath, GridPath] = Field(discriminator="kind")
    motion: MotionModel
    repeats: int = Field(1, ge=1, le=1000)
    approach: ApproachModel = ApproachModel()
    settle_s: float = Field(0.3, ge=0, le=60)
    samples: Optional[SampleModel] = None
    source: Optional[str] = Field(None, exclude=True)


PATH_KINDS = ("line", "polyline", "circle", "arc", "grid")


# ------------------------------------------------------------------- loading
def _fmt_loc(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _format_errors(source: str, err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        # drop the union tag pydantic inserts after "path" (path.line.start_m -> path.start_m)
        raw = list(e["loc"])
        loc = [p for k, p in enumerate(raw) if not (k > 0 and raw[k - 1] == "path" and p in PATH_KINDS)]
        value = e.get("input")
        shown = repr(value) if not isinstance(value, dict) else "{...}"
        if len(shown) > 60:
            shown = shown[:57] + "..."
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "required key is missing"
            shown = None
        lines.append(f"{source}: {_fmt_loc(loc)}" + (f" = {shown}" if shown is not None else "") + f": {msg}")
    return "\n".join(lines)


def _read_yaml(path: Path) -> tuple[dict, bytes]:
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror or err}") from err
    try:
        data = yaml.safe_load(raw)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1} column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}:{where}: not valid YAML: {getattr(err, 'problem', err)}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: (top level): expected a mapping of keys, got {type(data).__name__}")
    return data, raw


def _validate(model, data: dict, source: str):
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(source, err)) from None


def default_profile_path() -> Path:
    env = os.environ.get("RPMCTL_PROFILE")
    if env:
        return Path(env)
    for cand in (Path("profiles/robot.yaml"), PROFILES_DIR / "robot.yaml", Path("/etc/rpmctl/robot.yaml")):
        if cand.exists():
            return cand
    return Path("profiles/robot.yaml")


def default_sim_build_path() -> Path:
    for cand in (Path("profiles/sim/table1.yaml"), PROFILES_DIR / "sim" / "table1.yaml"):
        if cand.exists():
            return cand
    return Path("profiles/sim/table1.yaml")


def resolve_named(name_or_path: str, folder: str, suffix: str = ".yaml") -> Path:
    """A file path, or the name of a file in ``profiles/<folder>``."""
    p = Path(name_or_path)
    if p.exists() or p.suffix in (".yaml", ".yml", ".csv", ".mcap"):
        return p
    for root in (Path("profiles"), PROFILES_DIR):
        cand = root / folder / (name_or_path + suffix)
        if cand.exists():
            return cand
    return p


def load_profile(path: Union[str, Path, None] = None) -> RobotProfile:
    path = Path(path) if path is not None else default_profile_path()
    data, raw = _read_yaml(path)
    drives = data.get("drives")
    if isinstance(drives, str):
        dpath = (path.parent / drives).resolve()
        ddata, _ = _read_yaml(dpath)
        if "drives" not in ddata:
            raise ConfigError(f"{dpath}: drives: required key is missing")
        data = {**data, "drives": ddata["drives"]}
        src = f"{path} (drives from {dpath})"
    else:
        src = str(path)
    prof = _validate(RobotProfile, data, src)
    return prof.model_copy(update={"source": str(path), "sha256": hashlib.sha256(raw).hexdigest()})


def load_sim_build(path: Union[str, Path, None] = None) -> SimBuildModel:
    path = resolve_named(str(path), "sim") if path is not None else default_sim_build_path()
    data, raw = _read_yaml(path)
    b = _validate(SimBuildModel, data, str(path))
    return b.model_copy(update={"source": str(path), "sha256": hashlib.sha256(raw).hexdigest()})


def load_trajectory(path: Union[str, Path]) -> Trajectory:
    path = resolve_named(str(path), "trajectories")
    data, _ = _read_yaml(path)
    t = _validate(Trajectory, data, str(path))
    return t.model_copy(update={"source": str(path)})


def profile_to_dict(p: RobotProfile) -> dict:
    """A self-contained profile (drives inline) for writing a calibrated copy."""
    return p.model_dump(mode="json", exclude_none=True)
