"""Assemble the hardware (and, on the simulator, the simulated robot) from profiles.

This is where the validated profiles become the HAL's plain configuration objects:
the HAL knows nothing of rpmctl's profiles.
"""

from __future__ import annotations

import itertools
import logging
import os
from dataclasses import dataclass
from typing import Optional

from rpmctl_hal.base import Hardware
from rpmctl_hal.canopen.hardware import CanopenConfig, CanopenHardware, DriveSpec, Reactions
from rpmctl_hal.sim.drives import SimDriveSpec, SimSettings, SimulatedDrives
from rpmctl_hal.sim.faults import FaultScript
from rpmctl_hal.sim.physics import ChainParams, RobotPhysics
from rpmctl_hal.units import JointUnits

from .config import RobotProfile, SimBuildModel, profile_eds
from .errors import ConfigError

log = logging.getLogger(__name__)
_channel_counter = itertools.count()


def joint_units(profile: RobotProfile) -> tuple[JointUnits, JointUnits, JointUnits]:
    return tuple(
        JointUnits(d.counts_per_rev, d.gear_ratio, d.motor_rated_torque_mnm, d.direction, d.zero_offset_counts,
                   d.polarity)
        for d in profile.drives
    )


def bus_kwargs(profile: RobotProfile, channel: Optional[str] = None) -> dict:
    b = profile.bus
    if b.interface is None:
        return dict(b.options)  # python-can's configuration file and environment decide
    kw = {"interface": b.interface, "bitrate": b.bitrate, **b.options}
    ch = channel if channel is not None else b.channel
    if ch is not None:
        kw["channel"] = ch
    if b.interface == "virtual":
        kw.pop("bitrate", None)
    return kw


def canopen_config(profile: RobotProfile, *, lockstep: bool, channel: Optional[str] = None,
                   faults: Optional[FaultScript] = None) -> CanopenConfig:
    b = profile.bus
    units = joint_units(profile)
    eds = profile_eds(profile)  # a missing or malformed EDS: ConfigError naming the file
    return CanopenConfig(
        drives=tuple(DriveSpec(d.node_id, d.name, u, d.max_torque_permille, _reactions(d), d.polarity,
                               # drives.yaml sync_supervision (requested of config.py; default on)
                               bool(getattr(d, "sync_supervision", True)))
                     for d, u in zip(profile.drives, units)),
        eds=str(eds),
        period_s=profile.period_s,
        bus_kwargs=bus_kwargs(profile, channel),
        lockstep=lockstep,
        master_node_id=b.master_node_id,
        master_heartbeat_ms=b.master_heartbeat_ms,
        drive_heartbeat_ms=b.drive_heartbeat_ms,
        heartbeat_timeout_factor=b.heartbeat_timeout_factor,
        boot_timeout_s=b.boot_timeout_s,
        sdo_timeout_s=b.sdo_timeout_s,
        tpdo_fields=tuple(b.tpdo_fields),
        tpdo_wait_fraction=b.tpdo_wait_fraction,
        send_error=faults.host_events("send_error") if faults is not None else (),
        on_fault_fired=faults.mark_fired if faults is not None else None,
        # a bus others can reach (any real interface, socketcand to `rpmctl sim --listen` too); only the
        # built-in simulator's in-process virtual bus is a channel of this rig's own
        other_master_listen_s=0.0 if b.simulate and b.interface == "virtual" else b.other_master_listen_ms * 1e-3,
        **_optional(b, stop_timeout_s="stop_timeout_s", fault_reset_pulse_s="fault_reset_pulse_s"),
    )


def _optional(model, **keys) -> dict:
    """Keys a profile may carry once config.py has them (requested); absent: the HAL's defaults."""
    return {name: getattr(model, key) for name, key in keys.items() if getattr(model, key, None) is not None}


def _reactions(d) -> Reactions:
    r = d.reactions
    return Reactions(abort_connection=r.abort_connection_option, quick_stop=r.quick_stop_option,
                     shutdown=r.shutdown_option, disable_operation=r.disable_operation_option,
                     fault_reaction=r.fault_reaction_option, communication_error=r.communication_error)


def sim_units(build: SimBuildModel) -> tuple[JointUnits, JointUnits, JointUnits]:
    """The simulated drives' own units: from the build, never from the master's drives.yaml."""
    return tuple(JointUnits(d.counts_per_rev, d.gear_ratio, d.motor_rated_torque_mnm, d.direction, d.zero_offset_counts)
                 for d in build.drives)


def build_physics(profile: RobotProfile, build: SimBuildModel, x0_m=None) -> RobotPhysics:
    g = build.geometry.to_geometry()
    dyn = build.dynamics
    chains = []
    for i, d in enumerate(build.drives):  # the build's own gear: the physics is the build's
        J = float(dyn.rotor_inertia_kg_m2 * d.gear_ratio**2 + dyn.active_link_inertia_kg_m2
                  + 0.5 * dyn.passive_link_mass_kg * float(g.active[i]) ** 2)
        chains.append(ChainParams(float(g.base[i, 0]), float(g.base[i, 1]), float(g.active[i]), float(g.passive[i]),
                                  float(g.mode[i]), J, dyn.viscous_nm_s_per_rad, dyn.coulomb_nm, dyn.coulomb_smoothing_rad_s))
    m = dyn.end_effector_mass_kg + 3 * 0.5 * dyn.passive_link_mass_kg
    x0 = x0_m if x0_m is not None else (build.initial_position_mm[0] * 1e-3, build.initial_position_mm[1] * 1e-3)
    return RobotPhysics(tuple(chains), m, x0)


def build_simulator(profile: RobotProfile, build: SimBuildModel, *, clock: str, bus_kwargs_: dict,
                    faults: Optional[FaultScript] = None, x0_m=None, bus=None) -> SimulatedDrives:
    units = sim_units(build)
    specs = tuple(SimDriveSpec(d.node_id, u, eds=d.eds_file or "", max_torque_permille=d.max_torque_permille,
                               quick_stop_time_s=d.quick_stop_time_s, quick_stop_damping_nm_s=d.quick_stop_damping_nm_s,
                               sync_loss_periods=d.sync_loss_periods, polarity=d.polarity,
                               torque_offset_permille=d.torque_offset_permille, emcy_cob_id=d.emcy_cob_id,
                               sync_cob_id=d.sync_cob_id,
                               **_optional(d, feed_constant="feed_constant", fault_reset_min_s="fault_reset_min_s"))
                  for d, u in zip(build.drives, units))
    missing = [d.node_id for d in build.drives if not d.eds_file]
    if missing:
        raise ConfigError(f"{build.source or build.name}: drives {missing}: no EDS resolved (load the build with "
                          "load_sim_build)", field="drives")
    settings = SimSettings(
        period_s=profile.period_s,
        clock=clock,
        encoder_bias_rad=tuple(build.geometry.encoder_bias_rad),
        encoder_noise_rad=build.encoder.noise_rad,
        seed=build.encoder.seed,
        vendor_id=build.vendor_id,
    )
    return SimulatedDrives(specs, build_physics(profile, build, x0_m), settings, bus=bus,
                           bus_kwargs=bus_kwargs_, faults=faults)


@dataclass
class Rig:
    """The hardware the loop drives, and the simulator behind it when there is one."""

    hardware: Hardware
    sim: Optional[SimulatedDrives]
    lockstep: bool

    def truth(self):
        return None if self.sim is None else self.sim.truth

    def let_time_pass(self, seconds: float) -> None:
        """Time for the drives' own reactions (e.g. after a fault that stopped the cycle, before
        ``hw.drives_report()``): in lockstep the simulated clock runs without SYNC (the drives'
        heartbeat consumers and SYNC watch fire as on a real bus); otherwise it is wall time."""
        if self.sim is not None and self.lockstep:
            self.sim.advance(seconds)
        else:
            import time

            time.sleep(seconds)

    def close(self) -> None:
        try:
            self.hardware.shutdown()
        finally:
            if self.sim is not None:
                self.sim.stop()


def build_rig(profile: RobotProfile, build: Optional[SimBuildModel] = None, *, lockstep: Optional[bool] = None,
              faults: Optional[FaultScript] = None, x0_m=None, transport: str = "loopback") -> Rig:
    """Hardware from the profile's bus; with ``bus.simulate`` the simulated robot too.

    On the in-process bus, ``transport="loopback"`` (default) wires master and simulator
    through :class:`rpmctl_hal.sim.loopback.LoopbackHub`: frames are delivered in the sender's
    thread, so a SYNC returns with the TPDOs received (fast and deterministic in lockstep;
    in real time the simulator's work shows in the loop's compute time, and no thread
    hand-off can make a TPDO late).  ``transport="bus"`` uses the profile's python-can
    interface as it is (``virtual`` by default), with the simulator on its own threads.  On the in-process virtual
    bus each rig gets a channel of its own, so that rigs in one process never hear each
    other.
    """
    sim = None
    channel = None
    if transport not in ("loopback", "bus"):
        raise ValueError(f"transport must be 'loopback' or 'bus', got {transport!r}")
    profile_eds(profile)  # before anything starts: a missing or malformed EDS is a ConfigError
    if profile.bus.simulate and transport == "loopback" and profile.bus.interface == "virtual":
        from rpmctl_hal.sim.loopback import LoopbackHub

        if build is None:
            from .config import load_sim_build

            build = load_sim_build(profile=profile)
        lockstep = True if lockstep is None else lockstep
        hub = LoopbackHub()
        sim = build_simulator(profile, build, clock="lockstep" if lockstep else "realtime", bus_kwargs_={},
                              faults=faults, x0_m=x0_m, bus=hub.bus(channel="sim"))
        sim.start()
        hw = CanopenHardware(canopen_config(profile, lockstep=lockstep, faults=faults), bus=hub.bus(channel="master"))
        return Rig(hw, sim, lockstep)
    if profile.bus.simulate:
        if build is None:
            from .config import load_sim_build

            build = load_sim_build(profile=profile)
        lockstep = True if lockstep is None else lockstep
        if profile.bus.interface == "virtual":
            channel = f"{profile.bus.channel}-{os.getpid()}-{next(_channel_counter)}"
        sim = build_simulator(profile, build, clock="lockstep" if lockstep else "realtime",
                              bus_kwargs_=bus_kwargs(profile, channel), faults=faults, x0_m=x0_m)
        sim.start()
    else:
        lockstep = False
    try:
        hw = CanopenHardware(canopen_config(profile, lockstep=bool(lockstep), channel=channel, faults=faults))
    except BaseException:
        if sim is not None:
            sim.stop()
        raise
    return Rig(hw, sim, bool(lockstep))


# the profile setting each commissioned object's value comes from (a drive that refuses the
# value: DriveRefusedValue names it; "{i}" is the drive's index in the profile)
_FIELD_OF = {0x1006: "control.rate_hz", 0x60C2: "control.rate_hz", 0x6072: "drives[{i}].max_torque_permille",
             0x1017: "bus.drive_heartbeat_ms", 0x1016: "bus.master_heartbeat_ms",
             0x605A: "drives[{i}].reactions.quick_stop_option", 0x605E: "drives[{i}].reactions.fault_reaction_option",
             0x6007: "drives[{i}].reactions.abort_connection_option"}


# the profile setting a drive's own value is checked against (ProfileMismatch names it)
_CHECKED_AGAINST = {0x6076: "drives[{i}].motor_rated_torque_mnm", 0x608F: "drives[{i}].counts_per_rev",
                    0x6092: "drives[{i}].counts_per_rev", 0x6091: "drives[{i}].gear_ratio",
                    0x607E: "drives[{i}].polarity"}


def configure(rig, profile) -> None:
    """``rig.hardware.configure()``, with a value a drive refuses named by the profile setting
    that produced it, and a drive that contradicts the profile named by the setting it
    contradicts (configuration errors, exit 2: nothing was enabled)."""
    from rpmctl_hal.errors import DriveRefusedValue, ProfileMismatch

    try:
        rig.hardware.configure()
    except ProfileMismatch as err:
        i = next((k for k, d in enumerate(profile.drives) if d.node_id == err.node), 0)
        name = _CHECKED_AGAINST.get(err.index)
        if name is not None:
            err.field = name.format(i=i)
        raise
    except DriveRefusedValue as err:
        i = next((k for k, d in enumerate(profile.drives) if d.node_id == err.node), 0)
        name = _FIELD_OF.get(err.index)
        if name is not None:
            err.field = name.format(i=i)
            err.args = (f"{err.args[0]} (from {err.field} in {profile.source})",)
        raise
