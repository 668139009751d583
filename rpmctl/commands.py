"""The subcommands behind :mod:`rpmctl.cli`.  Each takes the parsed args and returns an
exit code; cleanup in ``finally``."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import yaml

from hal.canopen import pdo

from . import config as C
from .errors import ConfigError

log = logging.getLogger(__name__)

BUS_LOAD_WARNING = 0.70


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, default=_json_default))


def _json_default(o):
    import numpy as np

    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def load_profile_arg(args) -> C.RobotProfile:
    return C.load_profile(getattr(args, "profile", None))


def load_build_arg(args, profile) -> C.SimBuildModel | None:
    if not profile.bus.simulate:
        return None
    return C.load_sim_build(getattr(args, "sim_build", None))


# ------------------------------------------------------------------ check
def bus_summary(profile: C.RobotProfile) -> dict:
    layout = pdo.PdoLayout(tuple(profile.bus.tpdo_fields))
    hb_hz = 1000.0 / profile.bus.drive_heartbeat_ms
    loads = {
        int(rate): pdo.bus_load(rate, profile.bus.bitrate, layout, heartbeat_hz=hb_hz)
        for rate in sorted({250.0, 500.0, 1000.0, float(profile.control.rate_hz)})
    }
    return {
        "interface": profile.bus.interface or "(python-can configuration)",
        "channel": profile.bus.channel,
        "bitrate": profile.bus.bitrate,
        "simulate": profile.bus.simulate,
        "rpdo": list(pdo.RPDO_FIELDS),
        "tpdo": list(layout.fields),
        "tpdo_bytes": layout.size,
        "bits_per_cycle_worst_case": pdo.cycle_bits(layout),
        "bits_per_cycle_nominal": pdo.cycle_bits(layout, worst_case_stuffing=False),
        "load_at_rate": loads,
        "load": loads[int(profile.control.rate_hz)],
    }


def cmd_check(args) -> int:
    from . import kinematics as K
    from .trajectory import check_plan, plan_trajectory

    profile = load_profile_arg(args)
    g = profile.geometry.to_geometry()
    report = {"profile": profile.source, "name": profile.name, "ok": True, "warnings": [], "files": []}
    centre = (0.29, 0.25)
    c = K.conditioning(g, centre)
    report["geometry"] = profile.geometry.model_dump()
    report["control"] = profile.control.model_dump()
    report["drives"] = [d.model_dump() for d in profile.drives]
    report["bus"] = bus_summary(profile)
    report["centre_margin"] = float(c.margin)
    if report["bus"]["load"] > BUS_LOAD_WARNING:
        report["warnings"].append(
            f"CAN bus load {report['bus']['load'] * 100:.1f}% at {profile.control.rate_hz:g} Hz and "
            f"{profile.bus.bitrate} bit/s (worst-case stuffing) is above {BUS_LOAD_WARNING * 100:.0f}%: "
            "lower control.rate_hz or remove TPDO fields")
    for f in args.files:
        path = Path(f)
        data, _ = C._read_yaml(C.resolve_named(f, "trajectories"))
        if "path" in data:
            traj = C.load_trajectory(path)
            start = traj_start(traj)
            plan = plan_trajectory(traj, start)
            chk = check_plan(plan, g, profile.limits, profile.control.torque_limit_nm,
                             profile.limits.task_mass_estimate_kg, source=str(path))
            report["files"].append({"file": str(path), "kind": "trajectory", "name": traj.name,
                                    "duration_s": round(chk.duration_s, 3), "max_speed_m_s": round(chk.max_speed_m_s, 4),
                                    "max_accel_m_s2": round(chk.max_accel_m_s2, 3),
                                    "max_joint_speed_rad_s": round(chk.max_joint_speed_rad_s, 3),
                                    "min_singularity_margin": round(chk.min_margin, 3),
                                    "estimated_max_torque_nm": round(chk.max_torque_nm, 2),
                                    "samples": len(plan.windows)})
        elif "drives" in data:
            p2 = C.load_profile(path)
            report["files"].append({"file": str(path), "kind": "profile", "name": p2.name})
        elif "geometry" in data:
            b = C.load_sim_build(path)
            report["files"].append({"file": str(path), "kind": "sim-build", "name": b.name})
        else:
            raise ConfigError(f"{path}: (top level): not a trajectory (no 'path'), profile (no 'drives') "
                              "or simulated build (no 'geometry')")
    if args.json:
        _print_json(report)
        return 0
    b = report["bus"]
    print(f"profile   {profile.source}  ({profile.name})  OK")
    print(f"geometry  A = {[list(a) for a in profile.geometry.base_mm]} mm, la = {list(profile.geometry.active_link_mm)} mm, "
          f"lb = {list(profile.geometry.passive_link_mm)} mm, mode {list(profile.geometry.working_mode)}")
    print(f"control   {profile.control.rate_hz:g} Hz, Kp {list(profile.control.kp_n_per_m)} N/m, "
          f"Kv {list(profile.control.kv_n_s_per_m)} N s/m, torque limit {list(profile.control.torque_limit_nm)} N*m")
    print("drives    " + ", ".join(f"{d.name} node {d.node_id} ({d.counts_per_rev} cpr x {d.gear_ratio:g}:1)" for d in profile.drives))
    print(f"bus       {b['interface']} {b['channel']} @ {b['bitrate']} bit/s, simulate={b['simulate']}; "
          f"RPDO {b['rpdo']}, TPDO {b['tpdo']} ({b['tpdo_bytes']} bytes)")
    print(f"          {b['bits_per_cycle_worst_case']} bits per cycle worst case ({b['bits_per_cycle_nominal']} unstuffed)")
    for rate, load in b["load_at_rate"].items():
        mark = "  <- configured" if rate == int(profile.control.rate_hz) else ""
        print(f"          load at {rate:5d} Hz: {load * 100:5.1f} %{mark}")
    for f in report["files"]:
        if f["kind"] == "trajectory":
            print(f"trajectory {f['file']} ({f['name']}) OK: {f['duration_s']} s, max {f['max_speed_m_s']} m/s, "
                  f"{f['max_accel_m_s2']} m/s^2, joints {f['max_joint_speed_rad_s']} rad/s, margin {f['min_singularity_margin']}, "
                  f"~{f['estimated_max_torque_nm']} N*m" + (f", {f['samples']} samples" if f["samples"] else ""))
        else:
            print(f"{f['kind']:10s} {f['file']} ({f['name']}) OK")
    for w in report["warnings"]:
        print(f"WARNING: {w}")
    return 0


def traj_start(traj) -> tuple[float, float]:
    """Where a check assumes the robot is: the start of the path (no approach)."""
    from .trajectory import segments_of

    return segments_of(traj.path)[0].at(0.0)[0]
