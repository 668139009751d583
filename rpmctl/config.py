"""Profiles and trajectories: YAML parsed once, at the door, into frozen typed objects.

Every validation error names the file, the key path, the value and the allowed range
(:class:`~rpmctl.errors.ConfigError`).  Values in YAML that are not SI carry their unit
in the key name (``base_mm``, ``counts_per_rev``, ``rate_hz``); the objects convert to
SI once (``Geometry``).
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import ConfigError
from .kinematics import Geometry

from rpmctl_profiles import PROFILES_DIR


def _frozen() -> ConfigDict:
    return ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


def _takes(annotation, types) -> bool:
    import typing

    if annotation in types:
        return True
    return any(_takes(a, types) for a in typing.get_args(annotation))


class _Model(BaseModel):
    """A profile or trajectory block.  YAML's true/false are not numbers here: pydantic's lax
    mode took ``repeats: true`` as 1 and ``max_acceleration_m_s2: true`` as 1.0 (and ran it)."""

    @model_validator(mode="before")
    @classmethod
    def _no_bool_numbers(cls, data):
        if isinstance(data, dict):
            for name, f in cls.model_fields.items():
                v = data.get(name, data.get(f.alias) if f.alias else None)
                if _takes(f.annotation, (bool,)) or not _takes(f.annotation, (int, float)):
                    continue
                if isinstance(v, bool) or (isinstance(v, (list, tuple)) and any(isinstance(x, bool) for x in v)):
                    raise ValueError(f"{name} = {str(v).lower() if isinstance(v, bool) else v}: a boolean where "
                                     f"a number is expected (allowed: {_allowed_of(f) or 'a number'})")
        return data


def _allowed_of(f) -> str:
    """The bounds a field declares, in interval notation ("[1, 1000]", "(0, 200]")."""
    lo, lo_open, hi, hi_open = _bounds(f.metadata)
    if lo is None and hi is None:
        return ""
    left = "(-inf" if lo is None else ("(" if lo_open else "[") + _num(lo)
    right = "inf)" if hi is None else _num(hi) + (")" if hi_open else "]")
    return f"{left}, {right}"


Pos = Annotated[float, Field(gt=0)]
Mm = Annotated[float, Field(ge=-2000, le=2000)]
Vec2Mm = tuple[Mm, Mm]
Mode = Literal[1, -1]


class GeometryModel(_Model):
    """The geometry block, the same shape in every file."""

    model_config = _frozen()
    base_mm: tuple[Vec2Mm, Vec2Mm, Vec2Mm]
    active_link_mm: tuple[Annotated[float, Field(gt=10, le=2000)], ...] = Field(min_length=3, max_length=3)
    passive_link_mm: tuple[Annotated[float, Field(gt=10, le=2000)], ...] = Field(min_length=3, max_length=3)
    encoder_bias_rad: tuple[Annotated[float, Field(ge=-0.5, le=0.5)], ...] = Field((0.0, 0.0, 0.0), min_length=3, max_length=3)
    working_mode: tuple[Mode, Mode, Mode] = (1, 1, 1)

    def to_geometry(self) -> Geometry:
        return Geometry.from_mm(self.base_mm, self.active_link_mm, self.passive_link_mm, self.encoder_bias_rad, self.working_mode)


class ReactionsModel(_Model):
    """The drive's own reactions, written at commissioning and read back.  The defaults
    are the safe ones: a lost master (heartbeat, SYNC, bus off, NMT leaving OPERATIONAL)
    faults the drive, which then stops on its quick-stop ramp; never "keep the last torque"."""

    model_config = _frozen()
    abort_connection_option: int = Field(1, ge=1, le=3, description="0x6007: 1 fault, 2 disable voltage, 3 quick stop "
                                                                    "(0 = keep the last torque is refused)")
    quick_stop_option: int = Field(2, ge=0, le=8, description="0x605A: 2 quick-stop ramp then SWITCH ON DISABLED; "
                                                              "6 the same, then stay in QUICK STOP ACTIVE")
    shutdown_option: int = Field(0, ge=0, le=1, description="0x605B: 0 power off, 1 slow down then off")
    disable_operation_option: int = Field(1, ge=0, le=1, description="0x605C: 0 power off, 1 slow down then off")
    fault_reaction_option: int = Field(2, ge=0, le=4, description="0x605E: 2 quick-stop ramp")
    communication_error: int = Field(0, ge=0, le=2, description="0x1029 sub1: 0 PRE-OPERATIONAL, 1 no change, 2 STOPPED")


class DriveModel(_Model):
    model_config = _frozen()
    name: str = Field(min_length=1, max_length=32)
    node_id: int = Field(ge=1, le=127)
    counts_per_rev: int = Field(ge=16, le=2**24, description="encoder counts per motor revolution")
    gear_ratio: float = Field(ge=1, le=1000, description="motor revolutions per joint revolution")
    motor_rated_torque_mnm: float = Field(gt=0, le=1e6, description="0x6076, motor side")
    max_torque_permille: int = Field(1000, ge=1, le=32767, description="0x6072")
    direction: Literal[1, -1] = 1
    zero_offset_counts: int = Field(0, ge=-(2**31), le=2**31 - 1)
    polarity: int = Field(0, ge=0, le=255, description="0x607E the drive must show (bit 7 inverts 0x6064, bit 6 "
                          "0x606C); direction stays the mechanical sign (the torque's)")
    reactions: ReactionsModel = ReactionsModel()
    sync_supervision: bool = Field(True, description="write 0x1006 = the loop period so that the drive faults on a "
                                   "missing SYNC (its own window, typically 1.5-2 periods, in every state); false: "
                                   "0x1006 = 0, only the heartbeat consumer watches the master (use on hosts whose "
                                   "cycle gaps exceed the drive's window)")


class BusModel(_Model):
    """Where the drives are.  ``interface: null`` defers to python-can's own
    configuration file and environment variables (CAN_INTERFACE, CAN_CHANNEL, ...)."""

    model_config = _frozen()
    interface: Optional[str] = "virtual"
    channel: Optional[Union[str, int]] = "rpmctl"
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000, description="CAN bit rate, bit/s")
    options: dict[str, Any] = Field(default_factory=dict)
    simulate: bool = Field(True, description="start the built-in simulated drives on this bus")
    master_node_id: int = Field(127, ge=1, le=127)
    master_heartbeat_ms: int = Field(100, ge=10, le=1000)
    drive_heartbeat_ms: int = Field(100, ge=10, le=1000)
    heartbeat_timeout_factor: float = Field(2.5, ge=1.5, le=10)
    boot_timeout_s: float = Field(3.0, gt=0, le=60)
    sdo_timeout_s: float = Field(0.5, gt=0, le=10)
    stop_timeout_s: float = Field(2.0, gt=0, le=30, description="DISABLING and RESETTING may take state_timeout_s plus "
                                  "this: the drives' own stop ramps (0x605C disable operation, 0x605E fault reaction)")
    fault_reset_pulse_s: float = Field(0.01, ge=0.002, le=0.1, description="fault reset: controlword bit 7 low this "
                                       "long, then high this long, repeated until the drive leaves FAULT")
    tpdo_fields: tuple[Literal["statusword", "position_actual", "torque_actual", "velocity_actual"], ...] = (
        "statusword",
        "position_actual",
    )
    tpdo_wait_fraction: float = Field(0.5, gt=0, le=0.9, description="share of the period read() waits for TPDOs")
    stale_cycles_fault: int = Field(3, ge=1, le=100)
    other_master_listen_ms: float = Field(1100, ge=0, le=5000, description="before sending anything, listen "
                                          "this long for another master (SYNC, NMT, SDO with these drives, RPDOs to "
                                          "them, a heartbeat with master_node_id; longer than a 1 s heartbeat); one "
                                          "heard refuses the start (0: don't listen; never on the simulator's "
                                          "in-process virtual bus, which nobody else can reach)")
    eds: Optional[str] = Field(None, min_length=1, description="the drives' EDS, relative to this profile's folder "
                               "(default drive.eds beside the profile)")
    sim_build: Optional[str] = Field(None, min_length=1, description="the simulated build (bus.simulate), relative to "
                                     "this profile's folder or a built-in name (default table1)")

    @field_validator("tpdo_fields")
    @classmethod
    def _tpdo_has_basics(cls, v):
        for need in ("statusword", "position_actual"):
            if need not in v:
                raise ValueError(f"must include {need!r}")
        if len(set(v)) != len(v):
            raise ValueError("must not repeat a field")
        sizes = {"statusword": 2, "position_actual": 4, "torque_actual": 2, "velocity_actual": 4}
        if sum(sizes[f] for f in v) > 8:
            raise ValueError(f"{list(v)} need {sum(sizes[f] for f in v)} bytes; one TPDO (a CAN frame) holds 8 "
                             "(statusword 2, position_actual 4, torque_actual 2, velocity_actual 4)")
        return v


class ControlModel(_Model):
    model_config = _frozen()
    rate_hz: float = Field(1000, ge=100, le=1000, description="the control loop's rate; the CAN budget tops out "
                           "near 1 kHz")
    kp_n_per_m: tuple[Annotated[float, Field(ge=0, le=1e7)], Annotated[float, Field(ge=0, le=1e7)]] = (35000, 35000)
    kv_n_s_per_m: tuple[Annotated[float, Field(ge=0, le=1e5)], Annotated[float, Field(ge=0, le=1e5)]] = (300, 300)
    velocity_filter_hz: float = Field(150, ge=0, le=5000, description="first-order low-pass on joint rates, 0 = off")
    torque_limit_nm: tuple[Annotated[float, Field(gt=0, le=1000)], ...] = Field((40, 40, 40), min_length=3, max_length=3)
    realtime: bool = Field(True, description="try SCHED_FIFO, mlockall, cpu_dma_latency")
    rt_priority: int = Field(80, ge=1, le=99)
    spin_us: float = Field(0, ge=0, le=1000, description="spin this long before each deadline (0: sleep only)")
    idle_rate_hz: float = Field(50, ge=0, le=1000, description="real time: the loop's rate while every drive is "
                                "disabled and nothing is asked (0: always the full rate); the drives' SYNC "
                                "supervision (0x1006) is off meanwhile, the heartbeat still watches")
    idle_after_s: float = Field(1.0, ge=0, le=3600, description="quiescent this long before the idle rate")


class LimitsModel(_Model):
    """Limits checked before motion and watched during it (the group fault reaction)."""

    model_config = _frozen()
    max_velocity_m_s: float = Field(0.5, gt=0, le=5)
    max_acceleration_m_s2: float = Field(20, gt=0, le=200)
    max_jerk_m_s3: float = Field(2000, gt=0, le=1e6)
    max_joint_velocity_rad_s: float = Field(6.0, gt=0, le=100)
    min_singularity_margin: float = Field(0.15, ge=0, le=1)
    workspace_x_mm: tuple[Mm, Mm] = Field((40, 500), description="[low, high] of the box the end-effector stays in")
    workspace_y_mm: tuple[Mm, Mm] = Field((20, 480), description="[low, high] of the box the end-effector stays in")
    following_error_mm: float = Field(5.0, gt=0, le=100, description="allowed task-space error at rest")
    following_error_per_m_s_mm: float = Field(20.0, ge=0, le=1000, description="added per m/s of reference speed")
    saturation_time_s: float = Field(0.2, gt=0, le=10, description="torque saturated longer than this faults")
    missed_cycle_streak: int = Field(10, ge=1, le=10000)
    encoder_jump_factor: float = Field(3.0, ge=1, le=100, description="x max joint velocity x period")
    stop_time_s: float = Field(0.15, gt=0, le=5, description="ramped stop duration")
    task_mass_estimate_kg: float = Field(3.0, gt=0, le=100, description="for the torque check before motion")
    # measured: an uncalibrated plausible build (lengths and bases +-3 mm, biases +-5 mrad, 40 random
    # builds) disagrees with the nominal model by up to 8 mm at the centre and 10 mm over the calibration
    # grid; gear 51 instead of 50 on joint 2: 12.9 mm, a lost motor turn 29 mm, joint 2 or 3 reversed
    # 47 / 17 mm.  A calibrated profile carries a tighter value (rpmctl calibrate writes it).
    closure_tolerance_mm: float = Field(10.0, gt=0, le=100,
                                        description="the three chains must agree on the end-effector point within this")
    max_stall_s: float = Field(0.05, gt=0, le=5, description="longest time between two completed cycles")

    @field_validator("workspace_x_mm", "workspace_y_mm")
    @classmethod
    def _ordered(cls, v):
        if not v[0] < v[1]:
            raise ValueError(f"must be [low, high] with low < high, got {list(v)}")
        return v


class RobotProfile(_Model):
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
    eds_file: Optional[str] = Field(None, exclude=True, description="bus.eds resolved (absolute)")
    sim_build_file: Optional[str] = Field(None, exclude=True, description="bus.sim_build resolved (absolute)")

    @field_validator("provenance")
    @classmethod
    def _trusted_is_a_boolean(cls, v):
        """What refuse_untrusted() reads must mean what it says: a quoted 'false', 0 or null would
        pass for trusted; a calibrated profile (calibrated_from) must say which it is."""
        if v is None:
            return v
        if "trusted" in v and not isinstance(v["trusted"], bool):
            raise ValueError(f"trusted = {v['trusted']!r}: allowed true or false (a YAML boolean, unquoted)")
        if "calibrated_from" in v and "trusted" not in v:
            raise ValueError("trusted: required in a calibrated profile's provenance (true or false)")
        return v

    @model_validator(mode="after")
    def _unique_nodes(self):
        ids = [d.node_id for d in self.drives]
        if len(set(ids)) != 3:
            raise ValueError(f"drives: node ids must be distinct, got {ids}")
        if self.bus.master_node_id in ids:
            raise ValueError(f"bus.master_node_id {self.bus.master_node_id} collides with a drive node id {ids}")
        return self

    @model_validator(mode="after")
    def _torque_limit_within_the_drives(self):
        """The controller's torque limit (it scales the command to it) is what a drive can give:
        above the drive's 0x6072 the drive clips one joint alone, the torque vector loses its
        direction and the run reports the command, not what was applied."""
        for i, (lim, d) in enumerate(zip(self.control.torque_limit_nm, self.drives)):
            top = d.max_torque_permille * d.motor_rated_torque_mnm * 1e-3 * d.gear_ratio * 1e-3
            if lim > top * (1 + 1e-9):
                raise ValueError(f"control.torque_limit_nm[{i}] = {lim:g} N*m exceeds what drive {d.name} (node "
                                 f"{d.node_id}) gives at the joint: max_torque_permille {d.max_torque_permille} of "
                                 f"motor_rated_torque_mnm {d.motor_rated_torque_mnm:g} x gear_ratio {d.gear_ratio:g} = "
                                 f"{top:.4g} N*m; allowed (0, {top:.4g}] N*m, or a higher drives[{i}].max_torque_permille")
        return self

    @model_validator(mode="after")
    def _workspace_reachable(self):
        """The workspace box must lie where the geometry reaches: inside the box around the
        three chains' outer reach, and holding points that every chain reaches."""
        import numpy as np

        from .kinematics import inverse

        g = self.geometry.to_geometry()
        reach = (g.active + g.passive) * 1e3
        base = g.base * 1e3
        (x0, x1), (y0, y1) = self.limits.workspace_x_mm, self.limits.workspace_y_mm
        for key, (lo, hi), axis in (("workspace_x_mm", (x0, x1), 0), ("workspace_y_mm", (y0, y1), 1)):
            rlo, rhi = float(np.min(base[:, axis] - reach)), float(np.max(base[:, axis] + reach))
            if lo < rlo or hi > rhi:
                raise ValueError(f"limits.{key} = {[lo, hi]}: outside what the geometry can reach on that axis "
                                 f"({rlo:.0f}..{rhi:.0f} mm: base points +- active + passive link)")
        xs, ys = np.meshgrid(np.linspace(x0, x1, 25), np.linspace(y0, y1, 25))
        q = inverse(g, np.stack((xs.ravel(), ys.ravel()), axis=-1) * 1e-3, check=False)
        if not np.any(np.all(np.isfinite(q), axis=-1)):
            raise ValueError(f"limits.workspace_x_mm {[x0, x1]} x workspace_y_mm {[y0, y1]}: no point of this box is "
                             "reached by all three chains")
        return self

    @property
    def period_s(self) -> float:
        return 1.0 / self.control.rate_hz


class EncoderSimModel(_Model):
    model_config = _frozen()
    noise_rad: float = Field(0.0, ge=0, le=0.01)
    seed: int = Field(1, ge=0, le=2**32 - 1)


class DynamicsModel(_Model):
    """Physical values of the simulated build (reasoning in profiles/sim/table1.yaml)."""

    model_config = _frozen()
    rotor_inertia_kg_m2: float = Field(1.4e-5, gt=0, le=1)
    active_link_inertia_kg_m2: float = Field(6.0e-3, ge=0, le=10, description="about the actuated joint")
    passive_link_mass_kg: float = Field(0.3, ge=0, le=50)
    end_effector_mass_kg: float = Field(0.5, gt=0, le=50)
    viscous_nm_s_per_rad: float = Field(0.3, ge=0, le=100, description="joint side")
    coulomb_nm: float = Field(0.2, ge=0, le=100, description="joint side")
    coulomb_smoothing_rad_s: float = Field(0.02, ge=0.005, le=1, description="tanh smoothing of Coulomb friction")


class SimDriveModel(_Model):
    """One simulated drive as built: its own units and parameters, never the master's.

    The drive model (which objects exist, the default PDO set, the option codes' factory
    values) is its EDS: a name relative to the build file's folder, else a built-in model
    in ``rpmctl_profiles/sim`` (``drive-a.eds``, ``drive-b.eds``)."""

    model_config = _frozen()
    node_id: int = Field(ge=1, le=127)
    eds: str = Field("drive-a.eds", min_length=1)
    counts_per_rev: int = Field(131072, ge=16, le=2**24, description="encoder increments per motor revolution (0x608F)")
    gear_ratio: float = Field(50, ge=1, le=1000, description="motor revolutions per joint revolution")
    motor_rated_torque_mnm: float = Field(640, gt=0, le=1e6, description="0x6076")
    max_torque_permille: int = Field(3000, ge=1, le=32767, description="0x6072 at power-on")
    direction: Literal[1, -1] = Field(1, description="sign of 0x6064 against the joint angle (polarity 0)")
    zero_offset_counts: int = Field(0, ge=-(2**31), le=2**31 - 1, description="0x6064 at joint angle 0")
    polarity: int = Field(0, ge=0, le=255, description="0x607E as the installer stored it (bit 7 inverts 0x6064)")
    quick_stop_time_s: float = Field(0.1, gt=0, le=10, description="the drive's stop ramp: time to standstill")
    quick_stop_damping_nm_s: float = Field(30.0, gt=0, le=1e4, description="joint side, while it brakes")
    sync_loss_periods: float = Field(2.0, ge=1.0, le=1000, description="with 0x1006 set: SYNC missing this many "
                                     "periods, in any state, is a communication error (EMCY 0x8700)")
    fault_reset_min_s: float = Field(0.0, ge=0, le=0.1, description="the drive takes a fault reset only when "
                                     "controlword bit 7 stays high this long (its controlword task is slower than SYNC)")
    feed_constant: Optional[tuple[int, int]] = Field(None, description="0x6092 (feed, shaft revolutions) as the "
                                                     "installer set it; null: one 0x6064 unit = one encoder increment")
    torque_offset_permille: int = Field(0, ge=-32768, le=32767, description="0x60B2 as stored (a vendor tool's "
                                        "gravity compensation, say): added to 0x6071 until the master clears it")
    emcy_cob_id: Optional[int] = Field(None, ge=0, le=2**32 - 1, description="0x1014 as stored; null: 0x80 + node "
                                       "id; bit 31 set: the drive sends no EMCY until the master validates it")
    sync_cob_id: int = Field(0x80, ge=1, le=0x7FF, description="0x1005 as stored: the SYNC identifier the drive "
                             "consumes (its synchronous PDOs follow only that)")
    eds_file: Optional[str] = Field(None, exclude=True)

    @field_validator("emcy_cob_id")
    @classmethod
    def _eleven_bit_identifier(cls, v):
        if v is not None and (v & 0x7FFFF800 or not v & 0x7FF):
            raise ValueError(f"0x{v:X}: allowed an 11-bit identifier 0x001..0x7FF, with bit 31 (0x80000000) set "
                             "for an EMCY the drive does not send")
        return v


_NOMINAL_SIM_DRIVES = (SimDriveModel(node_id=1), SimDriveModel(node_id=2), SimDriveModel(node_id=3))


class SimBuildModel(_Model):
    model_config = _frozen()
    name: str = "sim"
    geometry: GeometryModel
    encoder: EncoderSimModel = EncoderSimModel()
    dynamics: DynamicsModel = DynamicsModel()
    initial_position_mm: tuple[float, float] = (290.0, 250.0)
    vendor_id: int = Field(0x0000_05A1, ge=0, le=2**32 - 1)
    product_code: int = Field(0x402, ge=0, le=2**32 - 1)
    drives: tuple[SimDriveModel, SimDriveModel, SimDriveModel] = _NOMINAL_SIM_DRIVES
    source: Optional[str] = Field(None, exclude=True)
    sha256: Optional[str] = Field(None, exclude=True)

    @model_validator(mode="after")
    def _unique_nodes(self):
        ids = [d.node_id for d in self.drives]
        if len(set(ids)) != 3:
            raise ValueError(f"drives: node ids must be distinct, got {ids}")
        return self


# ------------------------------------------------------------------- trajectories
def _metres(v: float) -> float:
    if not -2.0 <= v <= 2.0:
        hint = f"; {v:g} looks like millimetres: write {v / 1000:g}" if 10 <= abs(v) <= 2000 else ""
        raise ValueError(f"{v:g} m is outside -2..2 m: this key is in metres (its name ends in _m){hint}")
    return v


Metre = Annotated[float, AfterValidator(_metres)]
Point = tuple[Metre, Metre]


MIN_PATH_M = 1e-4  # a path shorter than 0.1 mm is no motion (a copy-paste of one point)


class LinePath(_Model):
    model_config = _frozen()
    kind: Literal["line"]
    start_m: Point
    end_m: Point

    @model_validator(mode="after")
    def _length(self):
        n = math.hypot(self.end_m[0] - self.start_m[0], self.end_m[1] - self.start_m[1])
        if not n > MIN_PATH_M:
            raise ValueError(f"end_m {list(self.end_m)} is {n * 1e3:.4g} mm from start_m {list(self.start_m)}: "
                             f"allowed a line longer than {MIN_PATH_M * 1e3:g} mm")
        return self


class PolylinePath(_Model):
    model_config = _frozen()
    kind: Literal["polyline"]
    points_m: tuple[Point, ...] = Field(min_length=2, max_length=10000)

    @model_validator(mode="after")
    def _length(self):
        p = self.points_m
        n = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(p[:-1], p[1:]))
        if not n > MIN_PATH_M:
            raise ValueError(f"points_m: the polyline is {n * 1e3:.4g} mm long (its points coincide): "
                             f"allowed a length over {MIN_PATH_M * 1e3:g} mm")
        return self


class CirclePath(_Model):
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

    @model_validator(mode="after")
    def _length(self):
        n = abs(math.radians(self.sweep_deg)) * self.radius_m
        if not n > MIN_PATH_M:
            raise ValueError(f"sweep_deg = {self.sweep_deg:g} at radius_m = {self.radius_m:g} is an arc of "
                             f"{n * 1e3:.4g} mm: allowed an arc longer than {MIN_PATH_M * 1e3:g} mm")
        return self


class GridPath(_Model):
    """Computed from the profile's geometry: ~count points over the workspace that is
    reachable with at least ``min_singularity_margin`` (rpmctl.calibration.paths)."""

    model_config = _frozen()
    kind: Literal["grid"]
    count: int = Field(100, ge=12, le=2000)
    min_singularity_margin: float = Field(0.3, ge=0.05, le=0.95)


class MotionModel(_Model):
    model_config = _frozen()
    kind: Literal["trapezoidal", "ruckig"] = "trapezoidal"
    max_velocity_m_s: float = Field(gt=0, le=5)
    max_acceleration_m_s2: float = Field(gt=0, le=200)
    max_jerk_m_s3: Optional[float] = Field(None, gt=0, le=1e6)
    stop_at_corners: bool = True
    blend_tolerance_mm: float = Field(1.0, gt=0, le=50, description="with stop_at_corners: false, each corner is "
                                      "replaced by a smooth blend that stays within this distance of the path")

    @model_validator(mode="after")
    def _jerk(self):
        if self.kind == "ruckig" and self.max_jerk_m_s3 is None:
            raise ValueError("max_jerk_m_s3 is required for kind 'ruckig' (allowed (0, 1e6])")
        return self


class ApproachModel(_Model):
    model_config = _frozen()
    max_velocity_m_s: float = Field(0.05, gt=0, le=1)
    max_acceleration_m_s2: float = Field(0.5, gt=0, le=20)
    settle_s: float = Field(0.2, ge=0, le=10)


class SampleModel(_Model):
    """Calibration trajectories: stop at ``count`` points, settle, average a window."""

    model_config = _frozen()
    count: int = Field(100, ge=8, le=2000)
    settle_s: float = Field(0.15, ge=0, le=10)
    average_s: float = Field(0.05, ge=0.001, le=10)


class Trajectory(_Model):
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


UNITS = (  # key suffix -> unit, longest first
    ("_n_s_per_m", "N s/m"), ("_n_per_m", "N/m"), ("_nm_s_per_rad", "N*m s/rad"), ("_kg_m2", "kg m^2"),
    ("_rad_s", "rad/s"), ("_m_s3", "m/s^3"), ("_m_s2", "m/s^2"), ("_m_s", "m/s"), ("_mnm", "mN*m"),
    ("_permille", "per mille"), ("_per_m_s_mm", "mm per m/s"), ("_mm", "mm"), ("_hz", "Hz"), ("_us", "us"),
    ("_ms", "ms"), ("_deg", "deg"), ("_rad", "rad"), ("_nm", "N*m"), ("_kg", "kg"), ("_m", "m"), ("_s", "s"),
)
_BOUND_TYPES = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}


def _unit_of(key: str) -> str:
    for suffix, unit in UNITS:
        if key.endswith(suffix):
            return unit
    return ""


def _unwrap(ann):
    """Optional[X] -> X; Annotated[X, ...] -> (X, metadata)."""
    import typing

    meta = []
    while True:
        origin = typing.get_origin(ann)
        if origin is Annotated:
            args = typing.get_args(ann)
            ann = args[0]
            for m in args[1:]:
                meta += list(getattr(m, "metadata", [m]))
            continue
        if origin is Union:
            args = [a for a in typing.get_args(ann) if a is not type(None)]
            if len(args) == 1:
                ann = args[0]
                continue
        return ann, meta


def _field_at(model, loc):
    """The (field name, metadata, description) that ``loc`` points at in ``model``, or None."""
    import typing

    cls, ann, meta, name, desc = model, None, [], None, None
    for part in loc:
        if isinstance(part, int):
            args = typing.get_args(ann) if ann is not None else ()
            if not args:
                return None
            item = args[0] if (len(args) == 2 and args[1] is Ellipsis) else (args[part] if part < len(args) else None)
            if item is None:
                return None
            ann, m2 = _unwrap(item)
            meta = m2 or meta
            cls = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
            continue
        if cls is None:
            # a tagged union of models (path: line | polyline | circle | grid): pydantic puts the
            # tag in the location; the member whose kind it names
            members = [a for a in typing.get_args(ann) if isinstance(a, type) and issubclass(a, BaseModel)]
            hit = [m for m in members if "kind" in m.model_fields
                   and part in typing.get_args(m.model_fields["kind"].annotation)]
            if len(hit) == 1:
                cls = hit[0]
                continue
            return None
        f = cls.model_fields.get(part)
        if f is None:
            return None
        name, desc = part, f.description
        ann, m2 = _unwrap(f.annotation)
        meta = list(f.metadata) + m2
        cls = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
    return name, meta, desc


def _num(v) -> str:
    """A bound as written: whole numbers in full (2**24 is 16777216, not 1.67772e+07)."""
    if isinstance(v, int) or (isinstance(v, float) and v.is_integer() and abs(v) < 1e15):
        return str(int(v))
    return f"{v:g}"


def _bounds(meta) -> tuple:
    """(lo, lo_open, hi, hi_open) of a field's ge/gt/le/lt metadata (None where unbounded)."""
    lo = hi = None
    lo_open = hi_open = False
    for m in meta:
        for attr, is_lo, is_open in (("ge", True, False), ("gt", True, True), ("le", False, False), ("lt", False, True)):
            v = getattr(m, attr, None)
            if v is not None:
                if is_lo:
                    lo, lo_open = v, is_open
                else:
                    hi, hi_open = v, is_open
    return lo, lo_open, hi, hi_open


def _range_text(meta, unit: str) -> str:
    lo, lo_open, hi, hi_open = _bounds(meta)
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        if not lo_open and not hi_open:
            return f"allowed {_num(lo)}..{_num(hi)}{u}"
        return f"allowed {'>' if lo_open else '>='} {_num(lo)} and {'<' if hi_open else '<='} {_num(hi)}{u}"
    if lo is not None:
        return f"allowed {'>' if lo_open else '>='} {_num(lo)}{u}"
    if hi is not None:
        return f"allowed {'<' if hi_open else '<='} {_num(hi)}{u}"
    return ""


def _format_errors(source: str, err: ValidationError, model=None) -> tuple[str, Optional[str]]:
    """pydantic's errors in the project's words: file, key, value, the allowed range with its
    unit, what the key means. Returns the text and the first key's dotted path."""
    lines, first = [], None
    for e in err.errors():
        # drop the union tag pydantic inserts after "path" (path.line.start_m -> path.start_m)
        raw = list(e["loc"])
        loc = [p for k, p in enumerate(raw) if not (k > 0 and raw[k - 1] == "path" and p in PATH_KINDS)]
        value = e.get("input")
        shown = repr(value) if not isinstance(value, dict) else "{...}"
        if len(shown) > 60:
            shown = shown[:57] + "..."
        msg = e["msg"]
        key = _fmt_loc(loc)
        first = first or key
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "required key is missing"
            shown = None
        elif e["type"] in ("union_tag_not_found", "union_tag_invalid"):
            # a tagged union (path, motion): say which key picks the kind and what it may be
            tag = (e.get("ctx") or {}).get("discriminator", "'kind'").strip("'")
            allowed = (e.get("ctx") or {}).get("expected_tags") or ", ".join(repr(k) for k in PATH_KINDS)
            key = _fmt_loc(loc + [tag])
            if e["type"] == "union_tag_not_found":
                msg, shown = f"required key is missing: one of {allowed}", None
            else:
                msg = f"unknown kind: allowed {allowed}"
                shown = repr((e.get("ctx") or {}).get("tag"))
            first = first if first != _fmt_loc(loc) else key
        elif e["type"] == "value_error":
            msg = msg.removeprefix("Value error, ")
            if not loc:  # a check across keys: the message names them
                shown = None
        elif e["type"] in _BOUND_TYPES and model is not None:
            found = _field_at(model, raw)  # (the union's tag, kept in raw, picks its member)
            if found is not None:
                name, meta, desc = found
                rng = _range_text(meta, _unit_of(name))
                if rng:
                    msg = rng + (f" ({desc})" if desc else "")
                    if (name.endswith("_m") and isinstance(value, (int, float)) and not isinstance(value, bool)
                            and 10 <= abs(value) <= 2000):
                        msg += f"; {value:g} looks like millimetres: write {value / 1000:g}"
        head = f"{source}: {key}" + (f" = {shown}" if shown is not None else "") if loc else f"{source}"
        lines.append(f"{head}: {msg}")
    return "\n".join(lines), first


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
        text, field = _format_errors(source, err, model)
        raise ConfigError(text, field=field) from None


def default_profile_path() -> Path:
    """$RPMCTL_PROFILE, else the deployed /etc/rpmctl/robot.yaml, else the built-in nominal profile."""
    env = os.environ.get("RPMCTL_PROFILE")
    if env:
        return Path(env)
    for cand in (Path("/etc/rpmctl/robot.yaml"), PROFILES_DIR / "robot.yaml"):
        if cand.exists():
            return cand
    return PROFILES_DIR / "robot.yaml"


DEFAULT_SIM_BUILD = "table1"


def default_sim_build_path() -> Path:
    return PROFILES_DIR / "sim" / f"{DEFAULT_SIM_BUILD}.yaml"


def builtin_names(folder: str, suffix: str = ".yaml") -> list[str]:
    """The built-in files of ``rpmctl_profiles/<folder>`` by name (for messages)."""
    root = PROFILES_DIR / folder
    return sorted(p.name[: -len(suffix)] for p in root.glob(f"*{suffix}")) if root.is_dir() else []


def resolve_named(name_or_path: str, folder: str, suffix: str = ".yaml", base: Union[str, Path, None] = None) -> Path:
    """A file path, or the name of a built-in file in ``rpmctl_profiles/<folder>``.

    A relative path is taken against ``base`` (the folder of the file that names it), or
    the working directory when a user typed it; a bare name that is no such file is a
    built-in (``line`` -> ``<PROFILES_DIR>/trajectories/line.yaml``)."""
    p = Path(name_or_path).expanduser()
    if p.is_absolute():
        return p
    here = Path(base) / p if base is not None else p
    if here.exists():
        return here
    builtin = PROFILES_DIR / folder / (name_or_path if name_or_path.endswith(suffix) else name_or_path + suffix)
    if len(p.parts) == 1 and builtin.exists():
        return builtin
    return here


_EDS_CHECKED: dict[tuple[str, float], None] = {}


def check_eds(path: Path, where: str) -> None:
    """A missing or malformed EDS is a ConfigError naming the file and who names it."""
    if not path.is_file():
        raise ConfigError(f"{where}: EDS {path} not found", field="bus.eds")
    key = (str(path), path.stat().st_mtime)
    if key in _EDS_CHECKED:
        return
    from rpmctl_hal.canopen.commission import load_od
    from rpmctl_hal.errors import HalConfigError

    try:
        load_od(str(path), 1)
    except HalConfigError as err:
        raise ConfigError(f"{where}: {err}", field="bus.eds") from None
    _EDS_CHECKED[key] = None


def _profile_eds(path: Path, bus: dict) -> Path:
    """bus.eds against the profile's folder; by default ``drive.eds`` beside the profile."""
    folder = path.resolve().parent
    named = bus.get("eds") if isinstance(bus, dict) else None
    if isinstance(named, str) and named:
        return (folder / Path(named).expanduser()).resolve()
    return folder / "drive.eds"


def profile_eds(profile: "RobotProfile") -> Path:
    """The profile's EDS, checked: a missing or malformed file is a ConfigError naming it.
    Checked where the drives are used (rpmctl check talks to no drive and needs none)."""
    if not profile.eds_file:
        raise ConfigError(f"{profile.source or profile.name}: bus.eds: no EDS resolved (load the profile with "
                          "load_profile)", field="bus.eds")
    eds = Path(profile.eds_file)
    check_eds(eds, f"{profile.source or profile.name}: bus.eds" + ("" if profile.bus.eds else " (default: drive.eds "
                                                                    "beside the profile)"))
    return eds


def load_profile(path: Union[str, Path, None] = None) -> RobotProfile:
    path = Path(path) if path is not None else default_profile_path()
    data, raw = _read_yaml(path)
    folder = path.resolve().parent
    drives = data.get("drives")
    if isinstance(drives, str):
        dpath = (folder / Path(drives).expanduser()).resolve()
        if not dpath.is_file():
            raise ConfigError(f"{path}: drives = {drives!r}: drives file {dpath} not found", field="drives")
        ddata, _ = _read_yaml(dpath)
        if "drives" not in ddata:
            raise ConfigError(f"{dpath}: drives: required key is missing", field="drives")
        data = {**data, "drives": ddata["drives"]}
        src = f"{path} (drives from {dpath})"
    else:
        src = str(path)
    prof = _validate(RobotProfile, data, src)
    bus = data.get("bus") if isinstance(data.get("bus"), dict) else {}
    eds = _profile_eds(path, bus)
    sim_build = None
    if prof.bus.sim_build is not None:
        sim_build = resolve_named(prof.bus.sim_build, "sim", base=folder).resolve()
        if not sim_build.is_file():
            raise ConfigError(f"{path}: bus.sim_build = {prof.bus.sim_build!r}: {sim_build} not found; built-in "
                              f"builds: {', '.join(builtin_names('sim'))}", field="bus.sim_build")
    return prof.model_copy(update={"source": str(path), "sha256": hashlib.sha256(raw).hexdigest(),
                                   "eds_file": str(eds), "sim_build_file": str(sim_build) if sim_build else None})


TRUSTED_CONDITION = 1e4  # an identification's condition number below this is trusted (calibration.run)


def refuse_untrusted(profile: RobotProfile) -> None:
    """A calibrated profile whose identification was marked not trusted (badly conditioned, or
    at a search bound) moves no robot: its geometry may be millimetres off.  ``rpmctl check``
    names it; track, calibrate, drives --enable-test and the service refuse it until someone
    who has checked it by hand sets ``provenance.trusted: true``."""
    prov = profile.provenance or {}
    if prov.get("trusted") is False:
        cond = prov.get("condition_number")
        why = []
        if prov.get("at_bounds"):
            why.append(f"parameters at a search bound ({', '.join(map(str, prov['at_bounds']))})"
                       if isinstance(prov["at_bounds"], list) else "parameters at a search bound")
        if isinstance(cond, (int, float)) and cond >= TRUSTED_CONDITION:
            why.append(f"badly conditioned: condition number {cond:.3g}, trusted below {TRUSTED_CONDITION:g}")
        if not why:  # marked by hand, or by an rpmctl that did not record its reasons
            why.append("marked so" + (f"; condition number {cond:.3g}" if isinstance(cond, (int, float)) else ""))
        source = prov.get("calibrated_from")
        again = f"calibrate again from {source} (the grid path, the default)" if source else \
            "calibrate again from the nominal profile (the grid path, the default)"
        raise ConfigError(
            f"{profile.source or profile.name}: provenance.trusted: false ({'; '.join(why)}): its geometry may be "
            f"millimetres off: {again}, or set provenance.trusted: true once you have checked it by hand",
            field="provenance.trusted")


def load_sim_build(path: Union[str, Path, None] = None, profile: Optional[RobotProfile] = None) -> SimBuildModel:
    """A simulated build: a file, a built-in name, else the profile's ``bus.sim_build``,
    else the built-in default.  Each drive's EDS resolves against the build's folder."""
    if path is not None:
        p = resolve_named(str(path), "sim")
        if not p.exists():
            raise _unknown_name("simulated build", str(path), "sim", "--sim-build")
        path = p
    elif profile is not None and profile.sim_build_file:
        path = Path(profile.sim_build_file)
    else:
        path = default_sim_build_path()
    data, raw = _read_yaml(path)
    b = _validate(SimBuildModel, data, str(path))
    folder = path.resolve().parent
    drives = []
    for k, d in enumerate(b.drives):
        eds = resolve_named(d.eds, "sim", suffix=".eds", base=folder)
        if not eds.is_file() and "drives" not in data:
            eds = PROFILES_DIR / "sim" / d.eds  # a build without a drives block: the built-in model
        check_eds(eds.resolve() if eds.exists() else eds, f"{path}: drives[{k}].eds")
        _stored_objects_exist(d, eds.resolve(), f"{path}: drives[{k}]", f"drives[{k}]")
        drives.append(d.model_copy(update={"eds_file": str(eds.resolve())}))
    return b.model_copy(update={"source": str(path), "sha256": hashlib.sha256(raw).hexdigest(),
                                "drives": tuple(drives)})


def _stored_objects_exist(d: SimDriveModel, eds: Path, where: str, field: str) -> None:
    """A stored value the drive model has no object for would do nothing: refused, naming it."""
    from rpmctl_hal.canopen.commission import load_od

    od = load_od(str(eds), d.node_id)
    for attr, index, default in (("torque_offset_permille", 0x60B2, 0), ("emcy_cob_id", 0x1014, None),
                                 ("sync_cob_id", 0x1005, 0x80)):
        v = getattr(d, attr)
        if v != default and index not in od:
            shown = f"0x{v:X}" if attr != "torque_offset_permille" else str(v)
            raise ConfigError(f"{where}.{attr} = {shown}: the drive model {eds.name} has no 0x{index:04X}, so it would "
                              "do nothing; remove it, or give this drive a model that has the object",
                              field=f"{field}.{attr}")


def _unknown_name(what: str, name: str, folder: str, option: str) -> ConfigError:
    import difflib

    names = builtin_names(folder)
    close = difflib.get_close_matches(name, names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"{option} {name!r}: no such file and no built-in {what} of that name{hint}; "
                       f"built-in: {', '.join(names)}", field=option)


def load_trajectory(path: Union[str, Path], base: Union[str, Path, None] = None) -> Trajectory:
    """A trajectory file, or a built-in name (``line``); a relative path named by another
    file resolves against that file's folder (``base``)."""
    name = str(path)
    path = resolve_named(name, "trajectories", base=base)
    if not path.exists() and len(Path(name).parts) == 1 and Path(name).suffix not in (".yaml", ".yml"):
        raise _unknown_name("trajectory", name, "trajectories", "trajectory")
    data, _ = _read_yaml(path)
    t = _validate(Trajectory, data, str(path))
    return t.model_copy(update={"source": str(path)})


def profile_to_dict(p: RobotProfile) -> dict:
    """A self-contained profile (drives inline) for writing a calibrated copy: the files it
    names (EDS, simulated build) are written as the absolute paths they resolved to, so the
    copy finds them wherever it is saved."""
    d = p.model_dump(mode="json", exclude_none=True)
    bus = d.setdefault("bus", {})
    if p.eds_file:
        bus["eds"] = p.eds_file
    if p.sim_build_file:
        bus["sim_build"] = p.sim_build_file
    return d
