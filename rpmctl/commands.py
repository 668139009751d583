"""The subcommands behind :mod:`rpmctl.cli`.  Each takes the parsed args and returns an
exit code; cleanup in ``finally``."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path


from rpmctl_hal.canopen import pdo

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
            plan = plan_trajectory(traj, start, g, profile.limits)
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
    from .config import GridPath
    from .trajectory import segments_of

    if isinstance(traj.path, GridPath):
        return (0.29, 0.25)  # the workspace centre: where a calibration starts from
    return segments_of(traj.path)[0].at(0.0)[0]


# ------------------------------------------------------------------ track
def _progress_bar(total_s: float, enabled: bool, desc: str):
    if not enabled or not sys.stderr.isatty():
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=round(total_s, 2), unit="s", desc=desc, leave=False, file=sys.stderr,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")

    def update(now):
        bar.n = min(round(now, 2), bar.total)
        bar.refresh()

    return update, bar.close


def print_track_summary(s: dict) -> None:
    print(f"trajectory      {s['trajectory']}  ({s['mode']})")
    print(f"duration        {s['duration_s']:.3f} s planned, {s['cycles']} cycles")
    print("                      X            Y")
    print(f"max error       {s['max_error_mm'][0]:9.4f} mm  {s['max_error_mm'][1]:9.4f} mm   (encoders, path phases)")
    print(f"rms error       {s['rms_error_mm'][0]:9.4f} mm  {s['rms_error_mm'][1]:9.4f} mm")
    if "true_max_error_mm" in s:
        print(f"true max error  {s['true_max_error_mm'][0]:9.4f} mm  {s['true_max_error_mm'][1]:9.4f} mm   (simulator physics)")
        print(f"true rms error  {s['true_rms_error_mm'][0]:9.4f} mm  {s['true_rms_error_mm'][1]:9.4f} mm")
    print(f"peak torque     {s['max_torque_nm']:.3f} N*m ({s['saturated_cycles']} saturated cycles)")
    lp = s["loop"]
    lat = lp["lateness_us"]
    cmp_ = lp["compute_us"]
    if lat["p50"] is not None:
        print(f"loop            lateness p50 {lat['p50']} us, p99 {lat['p99']} us, p99.9 {lat['p99.9']} us, max {lat['max']} us")
    stp = lp["step_us"]
    print(f"                compute p50 {cmp_['p50']} us, p99 {cmp_['p99']} us (step with the HAL's I/O: p50 "
          f"{stp['p50']} us, p99 {stp['p99']} us)")
    print(f"                missed {s['missed_cycles']} ({lp['missed_pct']} %); {lp['speed_x_realtime']}x real time")
    if lp.get("realtime") and "sched_fifo" in lp["realtime"]:
        print(f"real time       {', '.join(f'{k} {v}' for k, v in lp['realtime'].items())}")
    print(f"recorder        {s['recorder_dropped']} records dropped")
    print(f"log             {s['log']}")
    if s.get("fault"):
        print(f"FAULT           {s['fault']['reason']}: {s['fault']['detail']} (cycle {s['fault']['cycle']})")


def plot_errors(trace, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    d = trace.view()
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    t = d[:, 0] - (d[0, 0] if len(d) else 0.0)
    for ax, col, tcol, name in ((axes[0], 1, 3, "X"), (axes[1], 2, 4, "Y")):
        ax.plot(t, d[:, col] * 1e3, label="from the encoders")
        if np.isfinite(d[:, tcol]).any():
            ax.plot(t, d[:, tcol] * 1e3, "--", label="true (simulator)")
        ax.set_ylabel(f"{name} error (mm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time on the path (s)")
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cmd_track(args) -> int:
    from . import jobs

    profile = load_profile_arg(args)
    build = load_build_arg(args, profile)
    traj = C.load_trajectory(args.file)
    if not args.standalone:
        from .client import try_daemon

        handled = try_daemon(args, {"cmd": "track", "file": str(Path(C.resolve_named(args.file, "trajectories")).resolve()),
                                    "output": args.output})
        if handled is not None:
            return handled
    update, close = _progress_bar(1.0, not args.no_progress and not args.json, "track")
    stop = _signal_stop()
    try:
        res = jobs.track(profile, build, traj, output=args.output, lockstep=None if not args.realtime else False,
                         faults=tuple(args.fault), progress=update, stop=stop)
    finally:
        close()
        _restore_signals()
    if args.plot and res.trace is not None:
        plot_errors(res.trace, args.plot, f"{traj.name}: tracking errors ({profile.name} profile)")
        res.summary["plot"] = args.plot
    if args.json:
        _print_json(res.summary)
    else:
        print_track_summary(res.summary)
    return 1 if res.fault is not None else 0


_old_handlers: dict = {}


def _signal_stop():
    """SIGINT / SIGTERM during a run: a ramped stop, a finished log, then exit."""
    import signal
    import threading

    ev = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        return ev

    def handler(signum, frame):
        if ev.is_set():  # second signal: the loop is already stopping; do not kill the log
            return
        ev.set()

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
    from rpmctl_hal.types import JointCommand

    from .rig import build_rig

    profile = load_profile_arg(args)
    build = load_build_arg(args, profile)
    rig = build_rig(profile, build)
    report = {"bus": bus_summary(profile), "mode": "simulator" if rig.sim else "hardware", "drives": []}
    try:
        hw = rig.hardware
        hw.configure()
        report["drives"] = hw.describe()
        if args.enable_test:
            test = {"steps": []}
            hw.activate()
            test["steps"].append({"step": "enable", "states": [d["state"] for d in hw.describe()]})
            period = profile.period_s
            n = int(round(1.0 / period))
            t0 = time.monotonic()
            stale = 0
            for k in range(n):
                js = hw.read(k * period)
                stale += 3 - sum(js.fresh)
                hw.write(JointCommand((0.0, 0.0, 0.0)))
                if not rig.lockstep:
                    delay = t0 + (k + 1) * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
            test["steps"].append({"step": "zero torque for 1 s", "cycles": n, "stale_tpdos": stale,
                                  "position_rad": list(js.position)})
            hw.deactivate()
            test["steps"].append({"step": "disable", "states": [d["state"] for d in hw.describe()]})
            test["ok"] = all(s == "SWITCH ON DISABLED" for s in test["steps"][-1]["states"])
            report["enable_test"] = test
    finally:
        rig.close()
    if args.json:
        _print_json(report)
        return 0 if report.get("enable_test", {}).get("ok", True) else 1
    print(f"{report['mode']} on {report['bus']['interface']} {report['bus']['channel']}")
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
        print("enable test: " + ("OK" if report["enable_test"]["ok"] else "FAILED"))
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


def _line_check(profile, calibrated_path, build) -> dict:
    """The paper's line with the nominal and with the calibrated profile (simulator only)."""
    import tempfile

    from . import jobs

    traj = C.load_trajectory("line")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, prof in (("nominal", profile), ("calibrated", C.load_profile(calibrated_path))):
            res = jobs.track(prof, build, traj, output=Path(tmp) / f"{name}.mcap")
            out[name] = {"true_max_error_mm": res.summary["true_max_error_mm"],
                         "true_rms_error_mm": res.summary["true_rms_error_mm"],
                         "max_error_mm": res.summary["max_error_mm"]}
    return out


def cmd_calibrate(args) -> int:
    from .calibration import run as R
    from .calibration.collect import write_csv
    from .calibration.params import parse_datum

    profile = load_profile_arg(args)
    build = load_build_arg(args, profile)
    traj = R.resolve_path(args.path)
    validation = R.resolve_path(args.validation)
    parse_datum(args.datum, profile.geometry.to_geometry())  # a bad datum fails before any motion
    settings = R.settings_from_args(args.paper_settings, args.seed, args.maxiter)
    output = Path(args.output or "calibrated.yaml")
    if profile.source and output.resolve() == Path(profile.source).resolve():
        raise ConfigError(f"--output {output}: refusing to overwrite the nominal profile; choose another file")
    if not args.standalone:
        from .client import try_daemon

        handled = try_daemon(args, {"cmd": "calibrate", "path": args.path, "validation": args.validation,
                                    "datum": args.datum, "seed": args.seed, "paper_settings": args.paper_settings,
                                    "output": str(output.resolve())})
        if handled is not None:
            return handled
    t0 = time.perf_counter()
    update, close = _progress_bar(1.0, not args.no_progress and not args.json, "calibrate")
    stop = _signal_stop()
    try:
        session, cal, val = R.collect(profile, build, traj, validation, log_path=args.log, progress=update, stop=stop)
    finally:
        close()
        _restore_signals()
    try:
        session.release()  # no torque, no bus while the optimiser runs; the log stays open
        csv_path = output.with_suffix(".readings.csv")
        write_csv(csv_path, [(0, *cal), (1, *val)])
        de_update, de_close = _de_progress(not args.no_progress and not args.json, settings.maxiter)
        try:
            ident, report = R.run_identify(cal[0], val[0], profile, args.datum, settings,
                                           build=build if profile.bus.simulate else None,
                                           data_sha=R.sha256_of(csv_path), data_source=str(csv_path), progress=de_update)
        finally:
            de_close()
        session.recorder.add_metadata("calibration_result", {**report["parameters"], "datum": args.datum,
                                                             "seed": args.seed, "maxiter": settings.maxiter})
    finally:
        session.close()
    report["path"] = traj.name
    report["log"] = str(session.recorder.path)
    report["readings_csv"] = str(csv_path)
    R.write_profile(output, R.calibrated_profile(profile, ident, report), profile.source)
    report["output"] = str(output)
    if profile.bus.simulate and not args.no_line_check:
        report["line_check"] = _line_check(profile, output, build)
    if args.plot:
        geoms = {"nominal": profile.geometry.to_geometry(), "identified": ident.geometry}
        report["plots"] = R.plot_validation(val[0], geoms, Path(args.plot))
    report["time_s"] = round(time.perf_counter() - t0, 3)
    if args.json:
        _print_json(report)
    else:
        print(f"path            {traj.name}: {len(cal[0])} stations; validation {validation.name}: {len(val[0])}")
        R.print_report(report)
        if "line_check" in report:
            lc = report["line_check"]
            print(f"paper's line    true max error nominal {lc['nominal']['true_max_error_mm']} mm, "
                  f"calibrated {lc['calibrated']['true_max_error_mm']} mm")
        print(f"log             {report['log']}")
        print(f"readings        {report['readings_csv']}")
        print(f"profile         {report['output']}  (rpmctl track --profile {report['output']} ...)")
    return 0 if report["trusted"] else 1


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
        R.write_profile(Path(args.output), R.calibrated_profile(profile, ident, report), profile.source)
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
                  f"rms {s['rms_error_mm'][0]:.4f} / {s['rms_error_mm'][1]:.4f} mm (X / Y, {s['tracking_cycles']} cycles)")
        print(f"speed           {s['duration_s']:.3f} s of log in {s['wall_s']:.3f} s: {s['speed_x_realtime']}x real time")
        for f in s["faults"]:
            print(f"recorded fault  {f}")
        if s["truncated"]:
            print(f"WARNING: {s['truncated']}")
    return 0


# ------------------------------------------------------------------ sim
def cmd_sim(args) -> int:
    """The simulated robot in a process of its own, behind a socketcand server on loopback."""
    import signal
    import threading

    from rpmctl_hal.sim.faults import FaultEvent, FaultScript
    from rpmctl_hal.sim.socketcand import SocketcandHub

    from .rig import build_simulator

    profile = load_profile_arg(args)
    build = C.load_sim_build(getattr(args, "sim_build", None))
    host, _, port = args.listen.rpartition(":")
    try:
        hub = SocketcandHub((host or "127.0.0.1", int(port))).start()
    except (ValueError, OSError) as err:
        raise ConfigError(f"--listen {args.listen}: {err}") from None
    try:
        script = FaultScript(FaultEvent.parse(s) for s in args.fault)
    except ValueError as err:
        raise ConfigError(f"--fault: {err}") from None
    bus = {"interface": "socketcand", "channel": "can0", "host": hub.address[0], "port": hub.port, "tcp_tune": True}
    sim = build_simulator(profile, build, clock="realtime", bus_kwargs_=bus, faults=script)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    seen = [None, None, None]
    try:
        sim.start()
        print(f"rpmctl sim: {build.name} on socketcand {hub.address[0]}:{hub.port} channel can0 "
              f"(nodes {', '.join(str(d.node_id) for d in profile.drives)}); ready", flush=True)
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
    from .client import DaemonClient, socket_path

    c = DaemonClient(socket_path(args))
    try:
        r = c.request({"cmd": cmd})
    finally:
        c.close()
    if args.json:
        _print_json(r)
    else:
        if not r.get("ok", False):
            print(f"rpmctl {cmd}: {r.get('error')}", file=sys.stderr)
        else:
            print(" ".join(f"{k}={v}" for k, v in r.items() if k != "ok"))
    return 0 if r.get("ok") else 1


def cmd_status(args) -> int:
    return _simple(args, "status")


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
