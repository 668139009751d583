"""The subcommands behind :mod:`rpmctl.cli`.  Each takes the parsed args and returns an
exit code; cleanup in ``finally``."""

from __future__ import annotations

import gc
import json
import logging
import sys
import time
from pathlib import Path


from rpmctl_hal.canopen import pdo

from . import config as C
from .errors import ConfigError, PlanningError

log = logging.getLogger(__name__)

BUS_LOAD_WARNING = 0.70


def _wait_ready_s(args) -> float:
    """--wait-ready (0 means: do not wait); 30 s for callers without the option."""
    v = getattr(args, "wait_ready", None)
    return 30.0 if v is None else float(v)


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
def bus_summary(profile: C.RobotProfile, commissioning: list | None = None) -> dict:
    """The CAN budget: exactly the frames per SYNC that commissioning leaves on (the drives'
    report with ``commissioning``, else the plan for the profile's PDO layout), plus heartbeats."""
    layout = pdo.PdoLayout(tuple(profile.bus.tpdo_fields))
    report = commissioning or pdo.planned_report([d.node_id for d in profile.drives], tuple(profile.bus.tpdo_fields))
    from .jobs import heartbeat_rates

    hb = heartbeat_rates(profile)
    loads = {int(rate): pdo.bus_load_from_report(report, rate, profile.bus.bitrate, **hb)
             for rate in sorted({250.0, 500.0, 1000.0, float(profile.control.rate_hz)})}
    return {
        "counted_from": "the drives' commissioning report" if commissioning else "the profile's PDO layout (planned)",
        "frames_per_sync": pdo.frames_per_sync(report),
        "interface": profile.bus.interface or "(python-can configuration)",
        "channel": profile.bus.channel,
        "bitrate": profile.bus.bitrate,
        "simulate": profile.bus.simulate,
        "rpdo": list(pdo.RPDO_FIELDS),
        "tpdo": list(layout.fields),
        "tpdo_bytes": layout.size,
        "bits_per_cycle_worst_case": pdo.cycle_bits_from_report(report),
        "bits_per_cycle_nominal": pdo.cycle_bits_from_report(report, worst_case_stuffing=False),
        "load_at_rate": loads,
        "load": loads[int(profile.control.rate_hz)],
    }


def cmd_check(args) -> int:
    from . import kinematics as K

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
    failed = 0
    try:
        from .jobs import check_bus_budget

        check_bus_budget(profile)
    except ConfigError as err:  # the profile itself cannot run: no track or calibrate would start
        failed += 1
        report["files"].append({"file": str(profile.source), "ok": False, "error": str(err),
                                "kind": "configuration", "field": err.field})
    if report["bus"]["load"] > BUS_LOAD_WARNING:
        report["warnings"].append(
            f"CAN bus load {report['bus']['load'] * 100:.1f}% at {profile.control.rate_hz:g} Hz and "
            f"{profile.bus.bitrate} bit/s (worst-case stuffing) is above {BUS_LOAD_WARNING * 100:.0f}%: "
            "lower control.rate_hz or remove TPDO fields")
    prov = profile.provenance or {}
    if prov.get("trusted") is False:
        report["warnings"].append(f"{profile.source}: a calibrated profile marked NOT TRUSTED (provenance.trusted: "
                                  "false): its identification was badly conditioned or at a search bound; track, "
                                  "calibrate, drives --enable-test and the service refuse it")
    for f in args.files:  # every file is checked and reported, the bad ones with their error
        path = Path(f)
        try:
            report["files"].append(_check_file(f, path, profile, g))
        except (ConfigError, PlanningError) as err:
            failed += 1
            report["files"].append({"file": str(path), "ok": False, "error": str(err),
                                    "kind": "planning" if isinstance(err, PlanningError) else "configuration",
                                    "field": getattr(err, "field", None)})
    report["ok"] = failed == 0
    if args.json:
        _print_json(report)
        return 0 if report["ok"] else 2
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
        if f.get("ok") is False:
            err = str(f["error"])
            if not err.startswith(str(f["file"])):
                err = f"{f['file']}: {err}"
            print("FAILED     " + err.replace("\n", "\n           "))
        elif f["kind"] == "trajectory":
            after = round(f["duration_s"] - f["path_start_s"] - f["path_s"], 3)
            ap = f["approach_s"]
            before = (f"from the path's start (no approach: {f['path_start_s']} s settle" if not ap else
                      f"from ({f['from_mm'][0]:g}, {f['from_mm'][1]:g}) mm ({ap} s approach + "
                      f"{round(f['path_start_s'] - ap, 3)} s settle")
            print(f"trajectory {f['file']} ({f['name']}) OK: planned {f['duration_s']} s "
                  f"{before} + {f['path_s']} s path + {after} s settle), max {f['max_speed_m_s']} m/s, {f['max_accel_m_s2']} m/s^2, joints "
                  f"{f['max_joint_speed_rad_s']} rad/s, margin {f['min_singularity_margin']}, "
                  f"~{f['estimated_max_torque_nm']} N*m" + (f", {f['samples']} samples" if f["samples"] else ""))
        else:
            print(f"{f['kind']:10s} {f['file']} ({f['name']}) OK")
    for w in report["warnings"]:
        print(f"WARNING: {w}")
    if failed:
        print(f"{failed} of {len(report['files'])} files failed")  # (the profile counts when it fails itself)
    return 0 if failed == 0 else 2


def _check_file(f: str, path: Path, profile, g) -> dict:
    """One file of ``rpmctl check``: what it is and, for a trajectory, its plan's figures."""
    from .trajectory import check_plan, plan_trajectory

    resolved = C.resolve_named(f, "trajectories")
    if not resolved.exists():
        C.load_trajectory(f)  # a wrong name: the message lists the built-ins and the close one
    data, _ = C._read_yaml(resolved)
    if "path" in data:
        traj = C.load_trajectory(path)
        from .jobs import check_sampling

        check_sampling(traj, profile.control.rate_hz)
        start = traj_start(traj)
        plan = plan_trajectory(traj, start, g, profile.limits)
        chk = check_plan(plan, g, profile.limits, profile.control.torque_limit_nm,
                         profile.limits.task_mass_estimate_kg, source=str(path))
        return {"file": str(path), "ok": True, "kind": "trajectory", "name": traj.name,
                "duration_s": round(chk.duration_s, 3),
                "path_start_s": round(plan.path_start, 3), "path_s": round(plan.path_duration, 3),
                # the move from where the check assumes the robot is (traj_start) to the path's first point
                "approach_s": round(sum(p.duration for p in plan.phases if p.name == "approach"), 3),
                "from_mm": [round(start[0] * 1e3, 2), round(start[1] * 1e3, 2)],
                "max_speed_m_s": round(chk.max_speed_m_s, 4), "max_accel_m_s2": round(chk.max_accel_m_s2, 3),
                "max_joint_speed_rad_s": round(chk.max_joint_speed_rad_s, 3),
                "min_singularity_margin": round(chk.min_margin, 3),
                "estimated_max_torque_nm": round(chk.max_torque_nm, 2), "samples": len(plan.windows)}
    # a simulated build has drives: too (the drives as built): told apart by what only it has, at
    # the top or in its drive entries (a profile's drives each have a name; a build's have none)
    build_keys = {"dynamics", "encoder", "initial_position_mm", "vendor_id", "product_code"}
    drives = data.get("drives")
    unnamed = isinstance(drives, list) and drives and all(isinstance(d, dict) and "name" not in d for d in drives)
    if "geometry" in data and (build_keys & data.keys() or unnamed or "drives" not in data):
        return {"file": str(path), "ok": True, "kind": "sim-build", "name": C.load_sim_build(path).name}
    if "drives" in data:
        return {"file": str(path), "ok": True, "kind": "profile", "name": C.load_profile(path).name}
    if "geometry" in data:
        return {"file": str(path), "ok": True, "kind": "sim-build", "name": C.load_sim_build(path).name}
    raise ConfigError(f"{path}: (top level): not a trajectory (no 'path'), profile (no 'drives') "
                      "or simulated build (no 'geometry')")


def traj_start(traj) -> tuple[float, float]:
    """Where a check assumes the robot is: the start of the path (no approach), and for a
    calibration grid the workspace centre (the grid's first point is elsewhere: an approach)."""
    from .config import GridPath
    from .trajectory import segments_of

    if isinstance(traj.path, GridPath):
        return (0.29, 0.25)  # the workspace centre: where a calibration starts from
    return segments_of(traj.path)[0].at(0.0)[0]


# ------------------------------------------------------------------ track
class _PlanProgress:
    """A terminal bar over each plan a job follows: ``jobs.follow`` calls ``begin_plan`` with the
    plan's name, duration and start (loop time), then the bar is called with the loop's time.
    (It was made with a total of 1 s and stood at 100 % after the first second of every job.)"""

    def __init__(self, bar, desc: str) -> None:
        self.bar, self.desc, self.t0 = bar, desc, None

    def begin_plan(self, name: str, duration_s: float, t0: float) -> None:
        self.t0 = t0
        self.bar.reset(total=max(round(duration_s, 2), 0.01))
        self.bar.set_description_str(f"{self.desc} {name}", refresh=False)

    def __call__(self, now: float) -> None:
        if self.t0 is None:  # (enabling, before the plan)
            return
        self.bar.n = min(max(round(now - self.t0, 2), 0.0), self.bar.total)
        self.bar.refresh()


def _progress_bar(enabled: bool, desc: str):
    if not enabled or not sys.stderr.isatty():
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=1.0, unit="s", desc=desc, leave=False, file=sys.stderr,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
    return _PlanProgress(bar, desc), bar.close


def _pair(v, unit="mm") -> str:
    if v is None:
        return f"{'n/a':>9}     {'n/a':>9}   "
    return f"{v[0]:9.4f} {unit}  {v[1]:9.4f} {unit}"


def print_track_summary(s: dict) -> None:
    print(f"trajectory      {s['trajectory']}  ({s['mode']})")
    print(f"outcome         {s['outcome']}")
    if "path_s" in s:
        after = s["duration_s"] - s["path_start_s"] - s["path_s"]
        print(f"duration        {s['duration_s']:.3f} s planned = {s['path_start_s']:.3f} s approach and settle + "
              f"{s['path_s']:.3f} s path + {after:.3f} s settle; {s['cycles']} cycles, {s['path_cycles']} on the path")
    else:
        print(f"duration        {s['duration_s']:.3f} s planned, {s['cycles']} cycles, {s['path_cycles']} on the path")
    print("                      X            Y")
    print(f"max error       {_pair(s['max_error_mm'])}   (encoders, over the path cycles)")
    print(f"rms error       {_pair(s['rms_error_mm'])}   (encoders, over the path cycles)")
    if "true_max_error_mm" in s:
        print(f"true max error  {_pair(s['true_max_error_mm'])}   (simulator physics)")
        print(f"true rms error  {_pair(s['true_rms_error_mm'])}")
    peak = "n/a" if s["max_torque_nm"] is None else f"{s['max_torque_nm']:.3f} N*m"
    print(f"peak torque     {peak} ({s['saturated_cycles']} saturated cycles)")
    lp = s.get("loop")
    if lp:
        lat = lp["lateness_us"]
        cmp_ = lp["compute_us"]
        if lat["p50"] is not None:
            print(f"loop            lateness p50 {lat['p50']} us, p99 {lat['p99']} us, p99.9 {lat['p99.9']} us, max {lat['max']} us")
        stp = lp["step_us"]
        print(f"                compute p50 {cmp_['p50']} us, p99 {cmp_['p99']} us (step with the HAL's I/O: p50 "
              f"{stp['p50']} us, p99 {stp['p99']} us)")
        speed = f"; {lp['speed_x_realtime']}x real time" if lp.get("speed_x_realtime") is not None else ""
        print(f"                missed {s['missed_cycles']} ({lp['missed_pct']} %){speed}")
        if lp.get("realtime") and "sched_fifo" in lp["realtime"]:
            print(f"real time       {', '.join(f'{k} {v}' for k, v in lp['realtime'].items())}")
    for f in s.get("injected_faults") or []:
        when = ("never fired" if f["fired_cycle"] is None else f"fired at cycle {f['fired_cycle']}") + (
            " (host side)" if f["side"] == "host" else "")
        print(f"injected        {f['spec']}: {when}")
    if "recorder_dropped" in s:
        print(f"recorder        {s['recorder_dropped']} records dropped")
    print(f"log             {s['log']}")
    for d in s.get("drives_after") or []:
        if "node_id" in d:
            emcy = ", ".join(d.get("emcy") or []) or "none"
            print(f"drive {d['node_id']} after   {d.get('state')}; EMCY {emcy}")
    if s.get("fault"):
        print(f"FAULT           {s['fault']['reason']}: {s['fault']['detail']} (cycle {s['fault'].get('cycle')})")
    for w in s.get("warnings") or []:
        print(f"WARNING: {w}")


def _job_request(args, cmd: str, profile) -> dict:
    """Every option of a job, for the daemon: the content of the files (the service cannot
    see the users' files), paths resolved here; the daemon refuses what it cannot honour."""
    req: dict = {"cmd": cmd}
    if getattr(args, "profile", None):
        req["profile"] = C.profile_to_dict(profile)
        req["profile_source"] = str(Path(args.profile).resolve())
    if getattr(args, "sim_build", None):
        req["sim_build"] = args.sim_build
    if getattr(args, "fault", None):
        req["faults"] = list(args.fault)
    if getattr(args, "plot", None):
        req["plot"] = str(Path(args.plot).resolve())
    return req


def _hand_to_daemon(args, req: dict) -> int | None:
    """Run the job on a listening daemon; None when there is none (run standalone)."""
    from .client import daemon_running, run_job, socket_path
    from .jobs import exit_code

    path = socket_path(args)
    if getattr(args, "standalone", False) or not daemon_running(path):
        return None
    event, final = run_job(path, req, json_out=args.json, ready_timeout_s=_wait_ready_s(args),
                           show_progress=not getattr(args, "no_progress", False))
    if event in ("rejected", "error") or not final.get("ok", False) and "outcome" not in final:
        if args.json:
            _print_json(final)
        else:
            print(f"rpmctl {req['cmd']}: the daemon refused the job: {final.get('error')}", file=sys.stderr)
        return 2 if event == "rejected" else 1
    final.pop("event", None)
    final.pop("ok", None)
    interrupted = final.pop("interrupted", False)
    if args.json:
        _print_json(final)
    elif req["cmd"] == "track":
        print_track_summary(final)
    else:
        _print_calibration(final)
    if interrupted and str(final.get("outcome", "")).startswith("stopped"):
        return 130  # Ctrl-C on the client stopped the job on the daemon
    return exit_code(final) if req["cmd"] == "track" else _calibration_exit(final)


def cmd_track(args) -> int:
    from . import jobs

    profile = load_profile_arg(args)
    C.refuse_untrusted(profile)
    build = load_build_arg(args, profile)
    traj = C.load_trajectory(args.file)
    req = _job_request(args, "track", profile)
    req.update(name=traj.name, trajectory=Path(traj.source).read_text(), realtime=bool(args.realtime))
    if args.output:
        req["output"] = str(Path(args.output).resolve())
    handled = _hand_to_daemon(args, req)
    if handled is not None:
        return handled
    live = _open_live(args.live) if args.live else None
    update, close = _progress_bar(not args.no_progress and not args.json, "track")
    stop = _signal_stop()
    try:
        res = jobs.track(profile, build, traj, output=args.output, lockstep=None if not args.realtime else False,
                         faults=tuple(args.fault), progress=update, stop=stop, live=live)
    finally:
        close()
        _restore_signals()
        if live is not None:
            live.close()
    if args.plot:
        from .plots import track_figure

        track_figure([res.log], args.plot)
        res.summary["plot"] = args.plot
    if args.json:
        _print_json(res.summary)
    else:
        print_track_summary(res.summary)
    return jobs.exit_code(res.summary)


def _open_live(spec: str):
    """``--live [HOST:]PORT``: the Foxglove WebSocket view (127.0.0.1 unless a host is given)."""
    from .live import DEFAULT_HOST, Live, LiveError

    host, _, port = spec.rpartition(":")
    try:
        port_n = int(port)
    except ValueError:
        raise ConfigError(f"--live {spec}: expected [HOST:]PORT, e.g. 8765 or 127.0.0.1:8765", field="--live") from None
    if not 0 <= port_n <= 65535:
        raise ConfigError(f"--live {spec}: port {port_n} outside 0..65535", field="--live")
    try:
        live = Live(host or DEFAULT_HOST, port_n)
    except LiveError as err:
        raise ConfigError(f"--live {spec}: {err}", field="--live") from None
    print(f"live view: {live.url} (Foxglove: Open connection > Foxglove WebSocket)", file=sys.stderr)
    return live


_old_handlers: dict = {}


def _signal_stop():
    """SIGINT / SIGTERM during a run: a ramped stop, a finished log, then exit."""
    import signal
    import threading

    from .jobs import StopFlag

    ev = StopFlag()
    if threading.current_thread() is not threading.main_thread():
        return ev

    def handler(signum, frame):
        if ev.is_set():  # second signal: the loop is already stopping; do not kill the log
            return
        ev.set("signal")

    for sig in (signal.SIGINT, signal.SIGTERM):
        _old_handlers[sig] = signal.signal(sig, handler)
    return ev


def _restore_signals():
    import signal

    for sig, h in _old_handlers.items():
        signal.signal(sig, h)
    _old_handlers.clear()


# ------------------------------------------------------------------ drives
def cmd_drives(args) -> int:
    from . import jobs
    from .rig import configure

    profile = load_profile_arg(args)
    if args.enable_test:  # HOLD runs the estimator, the closure check and the controller on its geometry
        C.refuse_untrusted(profile)
    build = load_build_arg(args, profile)
    rig, loop, runner = jobs.build_machine(profile, build)
    report = {"bus": bus_summary(profile), "mode": "simulator" if rig.sim else "hardware", "drives": []}
    try:
        hw = rig.hardware
        configure(rig, profile)
        report["drives"] = hw.describe()
        commissioning = hw.commissioning_report()
        report["commissioning"] = commissioning
        report["bus"] = bus_summary(profile, commissioning)
        if args.enable_test:
            eng = jobs.InlineEngine(rig, loop, runner, profile, build)
            eng.cycles(5)
            report["enable_test"] = jobs.enable_test_job(eng)
    finally:
        rig.close()
    if args.json:
        _print_json(report)
        return 0 if report.get("enable_test", {}).get("ok", True) else 1
    b = report["bus"]
    fps = b["frames_per_sync"]
    print(f"{report['mode']} on {b['interface']} {b['channel']}: per SYNC {fps['tpdo']} TPDOs and {fps['rpdo']} RPDOs "
          f"(" + ", ".join(f"node {n}: {v['tpdo']} TPDO" for n, v in fps["per_drive"].items()) + f"); bus load "
          f"{b['load'] * 100:.1f} % at {profile.control.rate_hz:g} Hz")
    for d in report.get("commissioning") or []:
        wrote = d.get("written") or []
        bad = [w for w in wrote if not w.get("ok", True)]
        miss = d.get("missing") or []
        print(f"node {d.get('node_id')}: {len(wrote)} objects written and read back"
              + (f" ({len(bad)} differ)" if bad else ", all equal") + f"; {len(d.get('pdos_disabled') or [])} PDOs "
              "disabled" + ("; missing: " + ", ".join(str(m.get('object')) for m in miss) if miss else ""))
        for w in d.get("warnings") or []:
            print(f"  WARNING: {w}")
    print(f"{'node':>4}  {'name':8} {'vendor':>10} {'product':>10} {'serial':>10}  {'state':20} {'modes':14} "
          f"{'position':>12} {'heartbeat':>9}")
    for d in report["drives"]:
        pos = "-" if d["position_rad"] is None else f"{d['position_rad']:.5f} rad"
        hb = "-" if d["heartbeat_age_ms"] is None else f"{d['heartbeat_age_ms']:.0f} ms"
        print(f"{d['node_id']:>4}  {d['name']:8} {d['identity'].get('vendor_id', '?'):>10} "
              f"{d['identity'].get('product_code', '?'):>10} {d['identity'].get('serial', '?'):>10}  {d['state']:20} "
              f"{','.join(d['supported_modes']):14} {pos:>12} {hb:>9}")
    if "enable_test" in report:
        for s in report["enable_test"]["steps"]:
            print(f"enable test: {s['step']}: " + ", ".join(f"{k} {v}" for k, v in s.items() if k != "step"))
        for w in report["enable_test"].get("warnings") or []:
            print(f"WARNING: {w}")
        print(f"enable test: {report['enable_test']['outcome']}: " + ("OK" if report["enable_test"]["ok"] else "FAILED"))
        return 0 if report["enable_test"]["ok"] else 1
    return 0


# ------------------------------------------------------------------ calibrate / identify
def _de_progress(enabled: bool, total: int):
    if not enabled or not sys.stderr.isatty():
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, unit="gen", desc="differential evolution", leave=False, file=sys.stderr)

    def update(k, fun):
        bar.n = min(k, total)
        bar.set_postfix_str(f"J={fun:.3e}", refresh=False)
        bar.refresh()

    return update, bar.close


def _line_log(log_path: Path, name: str) -> Path:
    return log_path.with_name(f"{log_path.stem}.line-{name}.mcap")


def _line_run(name: str, profile, build, log_path: Path) -> dict:
    """The paper's line on the simulator with one profile; its log beside the calibration log."""
    from . import jobs

    log = _line_log(log_path, name)
    res = jobs.track(profile, build, C.load_trajectory("line"), output=log)
    return {"true_max_error_mm": res.summary["true_max_error_mm"],
            "true_rms_error_mm": res.summary["true_rms_error_mm"],
            "max_error_mm": res.summary["max_error_mm"], "outcome": res.summary["outcome"], "log": str(res.log)}


def _print_calibration(report: dict) -> None:
    from .calibration import run as R

    print(f"outcome         {report.get('outcome', 'completed')}")
    if "parameters" in report and "std" in report:
        R.print_report(report)
    if "line_check" in report:
        lc = report["line_check"]
        print(f"paper's line    true max error nominal {lc['nominal']['true_max_error_mm']} mm, "
              f"calibrated {lc['calibrated']['true_max_error_mm']} mm (X, Y)")
        for k in ("nominal", "calibrated"):
            if lc[k].get("log"):
                print(f"{'line log':16}{lc[k]['log']}  ({k} profile)")
    for key, name in (("log", "log"), ("readings_csv", "readings"), ("output", "profile")):
        if report.get(key):
            print(f"{name:16}{report[key]}" + (f"  (rpmctl track --profile {report[key]} ...)" if key == "output" else ""))
    for path in report.get("plots") or []:
        print(f"{'figure':16}{path}")
    for d in report.get("drives_after") or []:
        if "node_id" in d:
            print(f"drive {d['node_id']} after   {d.get('state')}; EMCY {', '.join(d.get('emcy') or []) or 'none'}")
    if report.get("fault"):
        print(f"FAULT           {report['fault']['reason']}: {report['fault']['detail']}")


def _calibration_exit(report: dict) -> int:
    from .jobs import exit_code

    code = exit_code(report)
    if code:
        return code
    return 0 if report.get("trusted") else 1


def cmd_calibrate(args) -> int:
    from . import jobs
    from .calibration import run as R
    from .calibration.params import parse_datum

    profile = load_profile_arg(args)
    C.refuse_untrusted(profile)
    build = load_build_arg(args, profile)
    traj = R.resolve_path(args.path)
    validation = R.resolve_path(args.validation)
    parse_datum(args.datum, profile.geometry.to_geometry())  # a bad datum fails before any motion
    settings = R.settings_from_args(args.paper_settings, args.seed, args.maxiter)
    output = jobs.calibration_output_checked(Path(args.output or "calibrated.yaml"), profile)
    req = _job_request(args, "calibrate", profile)
    req.update(path=args.path if args.path in R.PATHS else Path(traj.source).read_text(),
               validation=args.validation if args.validation == R.VALIDATION else Path(validation.source).read_text(),
               datum=args.datum, seed=args.seed, maxiter=args.maxiter, paper_settings=bool(args.paper_settings),
               output=str(output.resolve()), line_check=bool(profile.bus.simulate and not args.no_line_check))
    if args.log:
        req["log"] = str(Path(args.log).resolve())
    handled = _hand_to_daemon(args, req)
    if handled is not None:
        return handled
    t0 = time.perf_counter()
    # the identification's worker process starts before the drives are enabled (no spawn with
    # torque on, as the daemon's); on a real bus it has imported everything before the loop
    # starts, on the (lockstep) simulator it imports while the path is driven
    worker = jobs.IdentifyWorker()
    done = False
    lines = {"logs": [], "keep": False}  # the line check's logs, kept only with the report that names them
    try:
        worker.start(wait=not profile.bus.simulate)
        rc = _calibrate_standalone(args, profile, build, traj, validation, settings, output, worker, t0, lines)
        done = True
        return rc
    finally:
        # an exception (Ctrl-C included) does not wait for the optimiser, nor an unwanted line check for its end
        worker.close(kill=not (done and lines["keep"]))
        if not lines["keep"]:  # a calibration that did not complete (any path): none of its line checks is kept
            for log in lines["logs"]:
                try:
                    log.unlink()
                except OSError:
                    pass


def _calibrate_standalone(args, profile, build, traj, validation, settings, output, worker, t0, lines) -> int:
    from . import jobs
    from .calibration import run as R

    update, close = _progress_bar(not args.no_progress and not args.json, "calibrate")
    stop = _signal_stop()
    try:
        s = jobs.open_standalone("calibrate", profile, build, output=args.log,
                                 attach=[("calibration_path.yaml", traj.source),
                                         ("validation_path.yaml", validation.source)],
                                 extra_metadata={"calibration": {"path": traj.name, "validation": validation.name}})
    except BaseException:  # (a refused start: the bar and the signal handlers go now)
        close()
        _restore_signals()
        raise
    report: dict = {}
    nominal_line = None
    t_collected = None
    pending = []  # the identification, started from the calibration readings while the validation path runs

    def identify(readings):
        pending.append(worker.identify(readings[0], profile, args.datum, settings))

    try:
        if profile.bus.simulate and not args.no_line_check:
            # the nominal line check needs no calibration: the worker process runs it (lockstep, deterministic)
            # while the calibration path is driven here, before it optimises; its log beside the calibration log's
            lines["logs"] = [_line_log(Path(s.recorder.path), k) for k in ("nominal", "calibrated")]
            nominal_line = worker.call(_line_run, "nominal", profile, build, Path(s.recorder.path))
        try:
            # the identification overlaps the validation path unless the worker pool's threads here (they take
            # the GIL) would run at normal priority beside a SCHED_FIFO loop (helpers refused or left out): then
            # it waits for the paths' end, with the drives released
            col = jobs.calibrate_collect_job(s.engine, traj, validation, s.recorder, progress=update, stop=stop,
                                             on_calibration_readings=identify if s.no_priority_inversion else None)
        finally:
            close()
            _restore_signals()
        s.release()  # no torque, no bus while the rest of the optimisation runs; the log stays open
        t_collected = time.perf_counter()
        report["outcome"] = str(col.outcome)
        if col.outcome.kind == "completed":
            de_update, de_close = _de_progress(not args.no_progress and not args.json, settings.maxiter)
            try:
                report.update(jobs.identify_and_write(col, profile, build, args.datum, settings, output, s.recorder,
                                                      de_update, seed=args.seed, worker=worker,
                                                      pending=pending[0] if pending else None))
            finally:
                de_close()
        elif pending:
            pending[0].cancel()  # the validation path did not complete: no identification wanted
    finally:
        s.close()
    loop = s.engine.loop
    report["fault"] = None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail}
    report["drives_after"] = s.drives_after
    if s.commissioning_warnings:
        report["warnings"] = [f"commissioning: {w}" for w in s.commissioning_warnings] + list(report.get("warnings") or [])
    report["path"] = traj.name
    report["log"] = str(s.recorder.path)
    geometry = report.pop("_identified_geometry", None)
    history = report.pop("_de_history", [])
    t_identified = time.perf_counter()
    if nominal_line is not None and geometry is not None:  # (a completed calibration)
        line = nominal_line.result()
        report["line_check"] = {"nominal": line,
                                "calibrated": _line_run("calibrated", C.load_profile(output), build,
                                                        Path(report["log"]))}
        lines["keep"] = True
    if geometry is not None and args.plot:
        models = {"nominal": profile.geometry.to_geometry(), "identified": geometry}
        if build is not None and profile.bus.simulate:
            models["true build"] = build.geometry.to_geometry()
        report["plots"] = R.plot_validation(col.val[0], models, Path(args.plot))
        report["plots"] += R.plot_identification(report, history, Path(args.plot))
        lc = report.get("line_check")
        if lc and all(lc[k]["outcome"] == "completed" for k in ("nominal", "calibrated")):
            report["plots"] += R.plot_line_check({k: lc[k]["log"] for k in lc}, Path(args.plot))
    t_end = time.perf_counter()
    report["time_s"] = round(t_end - t0, 3)
    if t_collected is not None:  # wall time per part: the identification starts when the calibration path is
        # done and runs beside the validation path ("identify" is what is left of it after the path; the nominal
        # line check runs beside it)
        report["timing_s"] = {"collect": round(t_collected - t0, 3), "identify": round(t_identified - t_collected, 3),
                              "line_check_and_plots": round(t_end - t_identified, 3)}
    started = pending[0].started if pending else None  # by the worker's time.monotonic() (system-wide)
    if started is not None and "timing_s" in report:  # since the start, while the validation path was driven
        report["timing_s"]["identify_started"] = round(started - (time.monotonic() - (time.perf_counter() - t0)), 3)
    if args.json:
        _print_json(report)
    else:
        if geometry is not None:
            print(f"path            {traj.name}: {len(col.cal[0])} stations; validation {validation.name}: {len(col.val[0])}")
        _print_calibration(report)
    return _calibration_exit(report)


def cmd_identify(args) -> int:
    from .calibration import run as R

    profile = load_profile_arg(args)
    data = Path(args.data)
    sets = R.read_readings(data)
    settings = R.settings_from_args(args.paper_settings, args.seed, args.maxiter)
    build = None
    if profile.bus.simulate and getattr(args, "sim_build", None):
        build = C.load_sim_build(args.sim_build)
    update, close = _de_progress(not args.no_progress and not args.json, settings.maxiter)
    try:
        ident, report = R.run_identify(sets[0], sets.get(1), profile, args.datum, settings, build=build,
                                       data_sha=R.sha256_of(data), data_source=str(data), progress=update)
    finally:
        close()
    if args.output:
        R.write_profile(Path(args.output), R.calibrated_profile(profile, ident, report, (sets[0], sets.get(1))),
                        profile.source)
        report["output"] = args.output
    if args.json:
        _print_json(report)
    else:
        R.print_report(report)
        if args.output:
            print(f"profile         {args.output}")
    return 0 if report["trusted"] else 1


# ------------------------------------------------------------------ replay
def cmd_replay(args) -> int:
    from . import replay as RP

    profile = C.load_profile(args.profile) if args.profile else None
    res = RP.replay(args.log_file, profile)
    s = res.summary
    if args.plot:
        RP.plot_replay(res, args.plot)
        s["plot"] = args.plot
    if args.json:
        _print_json(s)
    else:
        print(f"log             {s['log']} (recorded by rpmctl {s['recorded_version']})")
        print(f"profile         {s['profile']}")
        print(f"cycles          {s['cycles']}, {s['commands_compared']} commands compared")
        d = s["max_abs_diff_nm"]
        print(f"command diff    max |replayed - recorded| = {d[0]:.3g}, {d[1]:.3g}, {d[2]:.3g} N*m"
              + ("  (identical)" if s["identical"] else ""))
        if s["tracking_cycles"]:
            print(f"tracking error  max {s['max_error_mm'][0]:.4f} / {s['max_error_mm'][1]:.4f} mm, "
                  f"rms {s['rms_error_mm'][0]:.4f} / {s['rms_error_mm'][1]:.4f} mm (X / Y, from the encoders over the "
                  f"{s['tracking_cycles']} path cycles: the definition rpmctl track uses)")
        print(f"speed           {s['duration_s']:.3f} s of log in {s['wall_s']:.3f} s: {s['speed_x_realtime']}x real time")
        for f in s["faults"]:
            print(f"recorded fault  {f}")
        for f in s.get("replayed_faults") or []:
            print(f"replayed fault  {f}  (the loop's own check, from the recorded readings)")
        for d in s.get("diverged") or []:
            print(f"WARNING: the replay diverged: {d}")
        if s.get("gaps"):
            g = s["gaps"]
            rec = sum(x["cycles_lost"] for x in g if x["by"] == "recorder")
            why = ("the recorder dropped them" if rec == s["cycles_lost"] else
                   "the loop recorded nothing in them" if not rec else f"the recorder dropped {rec} of them")
            print(f"WARNING: the log lacks {s['cycles_lost']} cycles in {len(g)} gaps ({why}), the first "
                  f"{g[0]['cycles_lost']} before t = {g[0]['t']:.3f} s: replay steps over them and makes their "
                  "requests at the next cycle; after the recorder's gaps the estimator takes up from its recorded "
                  "rates (commands are compared on the recorded cycles only)")
        if s["truncated"]:
            print(f"WARNING: {s['truncated']}")
    return 0


# ------------------------------------------------------------------ sim
def cmd_sim(args) -> int:
    """The simulated robot in a process of its own, behind a socketcand server on loopback
    and/or a Unix socket for python-can's interface rpmctl-sim."""
    import signal
    import threading

    from rpmctl_hal.sim.faults import FaultEvent, FaultScript
    from rpmctl_hal.sim.socketcand import SocketcandHub

    from .rig import build_simulator
    from .runner import set_sched_fifo

    profile = load_profile_arg(args)
    build = C.load_sim_build(getattr(args, "sim_build", None))
    prio = getattr(args, "rt_priority", 0)
    rt = "normal scheduling"
    if prio:  # before any thread starts: the hub's threads run the drives' SYNC handling and inherit it
        refused = set_sched_fifo(prio)
        rt = f"SCHED_FIFO {prio}" if refused is None else f"normal scheduling (SCHED_FIFO refused: {refused})"
    try:
        script = FaultScript(FaultEvent.parse(s) for s in args.fault)
    except ValueError as err:
        raise ConfigError(f"--fault: {err}") from None
    wire_path = getattr(args, "wire", None)
    listen = args.listen or (None if wire_path else "127.0.0.1:29536")
    hub = None
    try:
        if listen:
            host, _, port = listen.rpartition(":")
            try:
                hub = SocketcandHub((host or "127.0.0.1", int(port))).start()
            except (ValueError, OSError) as err:
                raise ConfigError(f"--listen {listen}: {err}") from None
        else:
            hub = SocketcandHub()
        if wire_path:
            try:
                hub.serve_wire(wire_path)
            except OSError as err:
                raise ConfigError(f"--wire {wire_path}: {err.strerror or err}") from None
    except BaseException:
        if hub is not None:
            hub.stop()
        raise
    # the simulated drives sit on the hub itself: a TCP client's frame reaches them in the hub's
    # thread for that client, their answers go straight back (no second TCP client in here)
    try:
        sim = build_simulator(profile, build, clock="realtime", bus_kwargs_={}, bus=hub.local_bus(), faults=script)
    except BaseException:
        hub.stop()  # (and its socket file)
        raise
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    seen = [None, None, None]
    try:
        sim.start()
        # as the loop's runner does: what start-up built is moved out of the collector's reach, so that
        # a full collection (tens of ms in a large heap, every thread stopped) scans only what came later
        gc.collect()
        gc.freeze()
        where = [f"socketcand {hub.address[0]}:{hub.port} channel can0"] if listen else []
        where += [f"rpmctl-sim {hub.wire_path}"] if hub.wire_path else []
        print(f"rpmctl sim: {build.name} on {' and '.join(where)} "
              f"(nodes {', '.join(str(d.node_id) for d in profile.drives)}; {rt}); ready", flush=True)
        while not stop.wait(0.01):
            for i, d in enumerate(sim.drives):
                st = (d.state.value, d.error_code)
                if st != seen[i]:
                    seen[i] = st
                    code = f" error 0x{d.error_code:04X}" if d.error_code else ""
                    print(f"{time.monotonic():.3f} node {d.spec.node_id}: {d.state.value}{code}", flush=True)
    finally:
        sim.stop()
        hub.stop()
    return 0


# ------------------------------------------------------------------ the service
def cmd_serve(args) -> int:
    from .daemon import Daemon, load_service_config

    if args.verbose == 0:  # a service logs what it does (journald keeps it)
        logging.getLogger().setLevel(logging.INFO)
    cfg = load_service_config(args.config)
    if args.socket:
        cfg = cfg.model_copy(update={"socket": args.socket})
    return Daemon(cfg, args.config).serve()


def _simple(args, cmd: str) -> int:
    from .client import DaemonClient, socket_path, wait_ready

    path = socket_path(args)
    if cmd == "enable":  # a motion command waits until the daemon can serve it
        wait_ready(path, _wait_ready_s(args))
    with DaemonClient(path, timeout=60.0) as c:
        r = c.request({"cmd": cmd})
    if args.json:
        _print_json(r)
    elif not r.get("ok", False):
        print(f"rpmctl {cmd}: {r.get('error')}", file=sys.stderr)
    else:
        print(_simple_line(cmd, r))
    return 0 if r.get("ok") else 1


def _simple_line(cmd: str, r: dict) -> str:
    """One sentence for a command's reply: ``enable: holding at (289.145, 249.871) mm``."""
    state = r.get("state")
    text = f"{cmd}: {state}" if state else f"{cmd}: done"
    hold = r.get("hold_mm") or (r.get("position_mm") if cmd == "enable" else None)
    if hold:
        text += f" at ({hold[0]:.3f}, {hold[1]:.3f}) mm"
    if r.get("message"):
        text += f": {r['message']}"
    return text


def status_lines(r: dict) -> list[str]:
    """The daemon's status as a short human summary."""
    if not r.get("ok", False):
        return [f"rpmctl status: {r.get('error')}"]
    where = "simulator" if r.get("simulator") else "hardware"
    ready = "ready" if r.get("ready") else f"not ready: {r.get('not_ready')}"
    out = [f"rpmctl  {r.get('state')} ({where}, profile {r.get('profile')}); {ready}"]
    pos = r.get("position_mm")
    lp = r.get("loop") or {}
    if pos is not None:
        clo = lp.get("closure_mm")
        out.append(f"  pose      ({pos[0]:.3f}, {pos[1]:.3f}) mm" + (f"; closure {clo} mm" if clo is not None else ""))
    drives = r.get("drives")
    if drives:
        hb = r.get("heartbeat_age_ms") or [None] * len(drives)
        out.append("  drives    " + " | ".join(f"{i + 1}: {d}" + (f" (heartbeat {a:.0f} ms ago)" if a is not None else "")
                                              for i, (d, a) in enumerate(zip(drives, hb))))
    if "cycles" in r:
        lat = lp.get("lateness_p99_us")
        idle = lp.get("idle_rate_hz")
        rate = (f"idle at {idle:g} Hz (every drive disabled; {lp['rate_hz']:g} Hz when asked)" if idle
                else f"{lp.get('rate_hz', '?'):g} Hz")
        out.append(f"  loop      {rate}, {r['cycles']} cycles, {r['missed_cycles']} missed"
                   + (f" ({lp['missed_pct']} %)" if lp.get("missed_pct") is not None else "")
                   + (f", lateness p99 {lat:.0f} us (the last 1000 full-rate cycles)" if lat is not None else ""))
    job = r.get("job")
    if job:
        out.append(f"  job       #{job['id']} {job['kind']}" + (f", log {job['log']}" if job.get("log") else ""))
    last = r.get("last_result")
    if last:
        what = last.get("outcome") or last.get("error") or last.get("event")
        out.append(f"  last job  #{last.get('job')}: {what}" + (f", log {last['log']}" if last.get("log") else ""))
    f = r.get("fault")
    if f:
        out.append(f"  FAULT     {f['reason']}: {f['detail']}  (rpmctl reset clears it once the cause is gone)")
    for w in r.get("commissioning_warnings") or []:  # what commissioning at the service's start found
        out.append(f"  WARNING   commissioning: {w}")
    cl = r.get("clients")
    if cl:
        out.append(f"  clients   {cl['connected']} of {cl['limit']}"
                   + (f", {cl['refused']} refused" if cl.get("refused") else "")
                   + (f", {cl['dropped_messages']} progress messages dropped" if cl.get("dropped_messages") else ""))
    return out


def cmd_status(args) -> int:
    """``rpmctl status [--watch [SECONDS]] [--json]``."""
    from .client import DaemonClient, socket_path

    path = socket_path(args)
    interval = getattr(args, "watch", None)
    rc = 0
    try:
        while True:
            try:
                with DaemonClient(path, timeout=10.0) as c:
                    r = c.request({"cmd": "status"})
            except Exception as err:
                if interval is None:
                    raise
                r = {"ok": False, "error": str(err)}
            rc = 0 if r.get("ok") else 1
            if args.json:
                print(json.dumps(r, default=_json_default, indent=None if interval else 2), flush=True)
            else:
                lines = status_lines(r)
                if interval is not None and sys.stdout.isatty():
                    print("\033[H\033[J", end="")  # refresh in place
                print("\n".join(lines), flush=True)
                if interval is not None and not sys.stdout.isatty():
                    print(flush=True)
            if interval is None:
                return rc
            time.sleep(interval)
    except KeyboardInterrupt:
        return rc


def cmd_enable(args) -> int:
    return _simple(args, "enable")


def cmd_disable(args) -> int:
    return _simple(args, "disable")


def cmd_stop(args) -> int:
    return _simple(args, "stop")


def cmd_estop(args) -> int:
    return _simple(args, "estop")


def cmd_reset(args) -> int:
    return _simple(args, "reset")
