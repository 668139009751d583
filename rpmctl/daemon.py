"""``rpmctl serve``: the system service that owns the bus and the loop.

Threads: the loop thread (the only one that touches the hardware: it runs the control
loop continuously, and the jobs on it), one thread per control-socket client, and the
systemd watchdog.  Clients never call the hardware: they queue a command that the loop
thread takes between cycles (enable, disable, reset, jobs) or set a flag that a loop
listener acts on within one cycle (stop, estop).

Start-up is INACTIVE (no torque) until a client enables; a restart by systemd comes back
INACTIVE too.  SIGTERM: a ramped stop, drives disabled, the job's log finished, exit 0.
SIGHUP: reload the configuration when idle, refuse (logged) during motion.
"""

from __future__ import annotations

import grp
import json
import logging
import os
import queue
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from pydantic import BaseModel, ConfigDict, Field

from . import config as C
from .errors import ConfigError, PlanningError, RpmctlError, SafetyFault
from .loop import ControlLoop, Mode, TrackingStats
from .recorder import Recorder
from .rig import build_rig
from .runner import Runner

log = logging.getLogger("rpmctl.daemon")

DEFAULT_SOCKET = "/run/rpmctl/control.sock"
PROTOCOL_VERSION = 1


class ServiceConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    profile: Optional[str] = None  # default: the built-in nominal profile (simulator)
    sim_build: Optional[str] = None
    socket: str = DEFAULT_SOCKET
    socket_mode: int = Field(0o660, ge=0, le=0o777)
    socket_group: Optional[str] = None
    log_dir: str = "runs"
    max_request_bytes: int = Field(65536, ge=256, le=16 * 1024 * 1024)
    status_interval_s: float = Field(1.0, gt=0, le=60)


def load_service_config(path: Optional[str]) -> ServiceConfig:
    if path is None:
        return ServiceConfig(socket=os.environ.get("RPMCTL_SOCKET", DEFAULT_SOCKET))
    data, _ = C._read_yaml(Path(path))
    return C._validate(ServiceConfig, data, str(path))


# ------------------------------------------------------------------ sd_notify
class Notifier:
    """systemd's notify protocol over $NOTIFY_SOCKET (a no-op without it)."""

    def __init__(self):
        addr = os.environ.get("NOTIFY_SOCKET")
        self.sock = None
        if addr:
            if addr.startswith("@"):
                addr = "\0" + addr[1:]
            self.addr = addr
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        usec = os.environ.get("WATCHDOG_USEC")
        self.watchdog_s = int(usec) / 1e6 if usec and usec.isdigit() else None

    def send(self, text: str) -> None:
        if self.sock is not None:
            try:
                self.sock.sendto(text.encode(), self.addr)
            except OSError as err:
                log.debug("sd_notify: %s", err)


# ------------------------------------------------------------------ the service
@dataclass
class Job:
    kind: str
    request: dict
    client: Optional["Client"]
    id: int


class Client:
    def __init__(self, daemon: "Daemon", conn: socket.socket):
        self.daemon = daemon
        self.conn = conn
        self.lock = threading.Lock()
        self.alive = True

    def send(self, obj: dict) -> None:
        if not self.alive:
            return
        data = (json.dumps(obj, default=str) + "\n").encode()
        try:
            with self.lock:
                self.conn.sendall(data)
        except OSError:
            self.alive = False


class Daemon:
    def __init__(self, cfg: ServiceConfig, config_path: Optional[str] = None):
        self.cfg = cfg
        self.config_path = config_path
        self.notify = Notifier()
        self.commands: queue.Queue = queue.Queue()
        self.shutdown = threading.Event()
        self.flags = {"stop": False, "estop": False}
        self.holder: Optional[Client] = None  # the client holding motion
        self.job: Optional[Job] = None
        self._job_ids = 0
        self._last_cycle = -1
        self.rig = None
        self.loop: Optional[ControlLoop] = None
        self.runner: Optional[Runner] = None
        self.recorder: Optional[Recorder] = None
        self.exit_code = 0
        self._server: Optional[socket.socket] = None
        self.loaded_at = time.time()
        self._load_profiles()

    # ------------------------------------------------------------ configuration
    def _load_profiles(self) -> None:
        self.profile = C.load_profile(self.cfg.profile)
        self.build = C.load_sim_build(self.cfg.sim_build) if self.profile.bus.simulate else None

    def reload(self) -> str:
        if self.loop is not None and (self.loop.mode not in (Mode.IDLE,) or self.job is not None):
            msg = f"SIGHUP: reload refused: the robot is in {self.loop.mode.name}" + (" with a job" if self.job else "")
            log.warning(msg)
            return msg
        try:
            cfg = load_service_config(self.config_path) if self.config_path else self.cfg
            old = (self.cfg, self.profile, self.build)
            self.cfg = cfg
            self._load_profiles()
        except ConfigError as err:
            self.cfg, self.profile, self.build = old
            log.error("SIGHUP: configuration not reloaded: %s", err)
            return f"reload failed: {err}"
        self.commands.put(("rebuild", None, None))
        self.loaded_at = time.time()
        log.info("SIGHUP: configuration reloaded (%s)", self.profile.source)
        return "reloaded"

    # ------------------------------------------------------------ lifecycle
    def _bring_up(self) -> None:
        self.rig = build_rig(self.profile, self.build, lockstep=False)
        self.rig.hardware.configure()
        self.loop = ControlLoop(self.rig.hardware, self.profile, truth=(lambda: self.rig.sim.truth) if self.rig.sim else None)
        self.loop.listeners.append(self._listener)
        self.runner = Runner(self.loop, lockstep=False, realtime_setup=self.profile.control.realtime,
                             rt_priority=self.profile.control.rt_priority, spin_us=self.profile.control.spin_us)

    def _tear_down(self) -> None:
        if self.rig is not None:
            try:
                if self.loop is not None and self.rig.hardware.state.value in ("active", "fault"):
                    self.loop.disable(self.runner.now)
            except Exception as err:
                log.error("disabling the drives: %s", err)
            self.rig.close()
            self.rig = None

    def serve(self) -> int:
        self._open_socket()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.shutdown.set())
        signal.signal(signal.SIGHUP, lambda *_: threading.Thread(target=self.reload, daemon=True).start())
        threading.Thread(target=self._accept, name="control-socket", daemon=True).start()
        try:
            self._bring_up()
        except Exception as err:
            log.error("start-up failed: %s", err)
            self.notify.send(f"STATUS=start-up failed: {err}")
            self._close_socket()
            raise
        mode = "simulator" if self.rig.sim else "hardware"
        self.notify.send(f"READY=1\nSTATUS=inactive ({mode}, {self.profile.name}); socket {self.cfg.socket}")
        log.info("ready: %s, socket %s", mode, self.cfg.socket)
        threading.Thread(target=self._watchdog, name="sd-watchdog", daemon=True).start()
        try:
            self._main_loop()
        finally:
            self.notify.send("STOPPING=1\nSTATUS=stopping")
            self._finish_job_log()
            self._tear_down()
            self._close_socket()
        return self.exit_code

    def _main_loop(self) -> None:
        """The loop thread: cycles continuously; commands and jobs between runs."""
        while True:
            if self.shutdown.is_set():
                self._graceful_stop()
                return
            try:
                kind, arg, client = self.commands.get_nowait()
            except queue.Empty:
                self.runner.run(lambda: self.shutdown.is_set() or not self.commands.empty(), max_s=3600)
                continue
            self._execute(kind, arg, client)

    def _graceful_stop(self) -> None:
        loop = self.loop
        if loop.mode in (Mode.TRACK, Mode.HOLD):
            loop.request_stop(self.runner.now, "SIGTERM")
            self.runner.run(lambda: loop.mode is not Mode.STOPPING, max_s=5.0)
        if self.job is not None:
            self._end_job({"stopped": "SIGTERM"})

    # ------------------------------------------------------------ commands (loop thread)
    def _execute(self, kind: str, arg: Any, client: Optional[Client]) -> None:
        loop, now = self.loop, self.runner.now
        try:
            if kind == "enable":
                if loop.mode is Mode.FAULT:
                    raise SafetyFault("fault_active", f"{loop.fault.reason if loop.fault else 'fault'}: "
                                                      "reset the fault first (rpmctl reset)")
                if loop.mode is Mode.IDLE:
                    loop.enable(now)
                reply = {"ok": True, "state": self.state_name()}
            elif kind == "disable":
                if loop.mode in (Mode.TRACK, Mode.HOLD):
                    loop.request_stop(now, "disable")
                    self.runner.run(lambda: loop.mode is not Mode.STOPPING, max_s=5.0)
                loop.disable(self.runner.now)
                self.holder = None
                reply = {"ok": True, "state": self.state_name()}
            elif kind == "reset":
                loop.reset_fault(now)
                self.flags["estop"] = False
                reply = {"ok": True, "state": self.state_name()}
            elif kind == "rebuild":
                self._tear_down()
                self._bring_up()
                reply = {"ok": True}
            elif kind == "track":
                self._run_track(arg, client)
                return
            elif kind == "calibrate":
                self._run_calibrate(arg, client)
                return
            else:
                reply = {"ok": False, "error": f"unknown command {kind!r}"}
        except (RpmctlError, Exception) as err:  # report, never die
            log.error("%s failed: %s", kind, err)
            reply = {"ok": False, "error": f"{kind}: {err}", "state": self.state_name()}
        if client is not None:
            client.send(reply)

    def _run_track(self, req: dict, client: Optional[Client]) -> None:
        from .jobs import attachments_for, run_metadata
        from .trajectory import check_plan, plan_trajectory

        loop = self.loop
        self._job_ids += 1
        job = Job("track", req, client, self._job_ids)
        try:
            traj = C.load_trajectory(req["file"])
            g = self.profile.geometry.to_geometry()
            est = loop.last
            plan = plan_trajectory(traj, (est.x, est.y), g, self.profile.limits)
            check_plan(plan, g, self.profile.limits, self.profile.control.torque_limit_nm,
                       self.profile.limits.task_mass_estimate_kg, source=str(traj.source))
        except (ConfigError, PlanningError, KeyError) as err:
            client and client.send({"ok": False, "event": "rejected", "error": str(err)})
            return
        out = Path(req.get("output") or (Path(self.cfg.log_dir) / f"track-{time.strftime('%Y%m%d-%H%M%S')}-{job.id}.mcap"))
        self.recorder = Recorder(out, metadata=run_metadata("track", self.profile, self.build),
                                 attachments=attachments_for(self.profile, self.build, ("trajectory.yaml", traj.source)),
                                 start_ns=time.time_ns() - int(self.runner.now * 1e9))
        loop.recorder = self.recorder
        self.job = job
        loop.tracking = TrackingStats()
        loop.peak_torque = 0.0
        try:
            if loop.mode is Mode.IDLE:
                loop.enable(self.runner.now)
            loop.start_plan(plan, self.runner.now)
        except (RpmctlError, Exception) as err:
            self._end_job({"ok": False, "error": str(err)})
            return
        client and client.send({"event": "started", "job": job.id, "duration_s": plan.duration, "log": str(out)})
        self.notify.send(f"STATUS=tracking {traj.name} (job {job.id})")
        t_start = self.runner.now

        def progress(now):
            if client is not None:
                client.send({"event": "progress", "job": job.id, "t": round(now - t_start, 3),
                             "of": round(plan.duration, 3), "mode": loop.mode.name})

        self.runner.run(lambda: self.shutdown.is_set() or loop.mode is Mode.FAULT or
                        (loop.mode is Mode.HOLD and (loop.plan_done or loop._stop is not None)),
                        max_s=plan.duration + 60, progress=progress)
        if self.shutdown.is_set():
            self._graceful_stop()
            return
        tr = loop.tracking
        rx, ry = tr.rms()
        result = {"ok": loop.fault is None, "event": "done", "job": job.id, "log": str(out),
                  "max_error_mm": [tr.max_ex * 1e3, tr.max_ey * 1e3], "rms_error_mm": [rx * 1e3, ry * 1e3],
                  "max_torque_nm": loop.peak_torque, "cycles": loop.cycle, "missed_cycles": loop.missed,
                  "fault": None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail},
                  "state": self.state_name()}
        if self.rig.sim is not None:
            result["true_max_error_mm"] = [tr.true_max_ex * 1e3, tr.true_max_ey * 1e3]
        self._end_job(result)

    def _run_calibrate(self, req: dict, client: Optional[Client]) -> None:
        """Collect on the running loop, disable, identify on a worker thread while the loop
        keeps cycling (no torque), write the calibrated profile."""
        from .calibration import run as R
        from .calibration.collect import write_csv
        from .calibration.params import parse_datum
        from .jobs import Session, attachments_for, run_metadata

        loop = self.loop
        self._job_ids += 1
        job = Job("calibrate", req, client, self._job_ids)
        try:
            traj = R.resolve_path(str(req.get("path", "grid")))
            validation = R.resolve_path(str(req.get("validation", R.VALIDATION)))
            datum = str(req.get("datum", "mean_length"))
            parse_datum(datum, self.profile.geometry.to_geometry())
            output = Path(str(req.get("output") or Path(self.cfg.log_dir) / "calibrated.yaml"))
            if self.profile.source and output.resolve() == Path(self.profile.source).resolve():
                raise ConfigError(f"output {output}: refusing to overwrite the nominal profile")
            settings = R.settings_from_args(bool(req.get("paper_settings")), int(req.get("seed", 1)), None)
        except (ConfigError, ValueError, TypeError) as err:
            client and client.send({"ok": False, "event": "rejected", "error": str(err)})
            return
        stamp = time.strftime("%Y%m%d-%H%M%S")
        log_path = Path(self.cfg.log_dir) / f"calibrate-{stamp}-{job.id}.mcap"
        self.recorder = Recorder(log_path, metadata=run_metadata("calibrate", self.profile, self.build),
                                 attachments=attachments_for(self.profile, self.build,
                                                             ("calibration_path.yaml", traj.source)),
                                 start_ns=time.time_ns() - int(self.runner.now * 1e9))
        loop.recorder = self.recorder
        self.job = job
        session = Session(self.profile, self.rig, loop, self.runner, self.recorder)
        client and client.send({"event": "started", "job": job.id, "duration_s": None, "log": str(log_path)})
        t0 = self.runner.now

        def progress(now):
            client and client.send({"event": "progress", "job": job.id, "t": round(now - t0, 2), "of": 0.0,
                                    "mode": loop.mode.name})

        try:
            cal = R._collect(session, traj, 0, progress)
            val = R._collect(session, validation, 1, progress)
            loop.disable(self.runner.now)  # no torque while the optimiser runs
        except (RpmctlError, Exception) as err:
            self._end_job({"ok": False, "event": "done", "job": job.id, "error": f"calibrate: {err}",
                           "state": self.state_name()})
            return
        csv_path = output.with_suffix(".readings.csv")
        write_csv(csv_path, [(0, *cal), (1, *val)])
        box: dict = {}

        def work():
            try:
                box["result"] = R.run_identify(cal[0], val[0], self.profile, datum, settings,
                                               build=self.build, data_sha=R.sha256_of(csv_path),
                                               data_source=str(csv_path))
            except Exception as err:  # reported to the client
                box["error"] = err

        worker = threading.Thread(target=work, name="identify", daemon=True)
        worker.start()
        self.runner.run(lambda: not worker.is_alive() or self.shutdown.is_set(), max_s=600)
        worker.join()
        if "error" in box:
            self._end_job({"ok": False, "event": "done", "job": job.id, "error": f"identify: {box['error']}"})
            return
        ident, report = box["result"]
        R.write_profile(output, R.calibrated_profile(self.profile, ident, report), self.profile.source)
        self.recorder.add_metadata("calibration_result", {**report["parameters"], "datum": datum})
        self._end_job({"ok": report["trusted"], "event": "done", "job": job.id, "log": str(log_path),
                       "output": str(output), "parameters": report["parameters"],
                       "aj_rmse_rad": report.get("aj_rmse_rad"), "condition_number": report["condition_number"],
                       "datum": report["datum"]["description"], "warnings": report["warnings"],
                       "state": self.state_name()})

    def _end_job(self, result: dict) -> None:
        job = self.job
        self._finish_job_log()
        self.job = None
        if job is not None and job.client is not None:
            job.client.send(result)
        self.notify.send(f"STATUS={self.state_name()}")

    def _finish_job_log(self) -> None:
        if self.recorder is not None:
            if self.loop is not None:
                self.loop.recorder = None
            self.recorder.close()
            self.recorder = None

    # ------------------------------------------------------------ in-cycle flags
    def _listener(self, loop, now, js, est) -> None:
        if self.flags["estop"] and loop.mode is not Mode.FAULT:
            loop.external_fault(now, "estop", "emergency stop requested on the control socket")
        if self.flags["stop"]:
            self.flags["stop"] = False
            loop.request_stop(now, "stop requested on the control socket")

    def state_name(self) -> str:
        if self.loop is None:
            return "starting"
        return {Mode.IDLE: "inactive", Mode.HOLD: "holding", Mode.TRACK: "moving", Mode.STOPPING: "stopping",
                Mode.FAULT: "fault"}[self.loop.mode]

    def status(self) -> dict:
        loop = self.loop
        st = {"ok": True, "state": self.state_name(), "protocol": PROTOCOL_VERSION,
              "profile": self.profile.name, "simulator": bool(self.rig and self.rig.sim),
              "job": None if self.job is None else {"id": self.job.id, "kind": self.job.kind},
              "motion_held": self.holder is not None}
        if loop is not None and loop.last is not None:
            st.update(position_mm=[loop.last.x * 1e3, loop.last.y * 1e3], cycles=loop.cycle, missed_cycles=loop.missed,
                      fault=None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail})
        return st

    # ------------------------------------------------------------ watchdog
    def _watchdog(self) -> None:
        period = self.notify.watchdog_s / 2 if self.notify.watchdog_s else 1.0
        last_status = 0.0
        while not self.shutdown.wait(period):
            cycle = self.loop.cycle if self.loop else -1
            healthy = cycle > self._last_cycle  # the loop thread is cycling
            self._last_cycle = cycle
            if healthy:
                self.notify.send("WATCHDOG=1")
            else:
                log.error("loop not cycling: no watchdog ping (systemd will restart the service)")
            if time.monotonic() - last_status > self.cfg.status_interval_s:
                last_status = time.monotonic()
                self.notify.send(f"STATUS={self.state_name()}, {cycle} cycles")

    # ------------------------------------------------------------ control socket
    def _open_socket(self) -> None:
        path = Path(self.cfg.socket)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() or path.is_symlink():
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(path))
                probe.close()
                raise RpmctlError(f"{path}: another rpmctl daemon is listening there")
            except (ConnectionRefusedError, FileNotFoundError):
                path.unlink()
            except OSError:
                path.unlink()
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        srv.bind(str(path))
        os.chmod(path, self.cfg.socket_mode)
        if self.cfg.socket_group:
            try:
                os.chown(path, -1, grp.getgrnam(self.cfg.socket_group).gr_gid)
            except KeyError:
                raise ConfigError(f"socket_group = {self.cfg.socket_group!r}: no such group") from None
        srv.listen(8)
        srv.settimeout(0.2)
        self._server = srv

    def _close_socket(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
            try:
                Path(self.cfg.socket).unlink()
            except OSError:
                pass

    def _accept(self) -> None:
        while not self.shutdown.is_set() and self._server is not None:
            try:
                conn, _ = self._server.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(Client(self, conn),), daemon=True).start()

    def _client(self, c: Client) -> None:
        limit = self.cfg.max_request_bytes
        buf = b""
        c.conn.settimeout(300)
        try:
            while c.alive and not self.shutdown.is_set():
                try:
                    data = c.conn.recv(65536)
                except socket.timeout:
                    break
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if len(line) > limit:
                        c.send({"ok": False, "error": f"request of {len(line)} bytes exceeds the limit of {limit}"})
                        continue
                    self._request(c, line)
                if len(buf) > limit:
                    c.send({"ok": False, "error": f"request exceeds the limit of {limit} bytes; closing"})
                    break
        except OSError:
            pass
        finally:
            c.alive = False
            if self.holder is c:
                self.holder = None
            try:
                c.conn.close()
            except OSError:
                pass

    MOTION = ("enable", "track", "calibrate")

    def _request(self, c: Client, line: bytes) -> None:
        try:
            req = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            c.send({"ok": False, "error": f"malformed request: not JSON ({err})"})
            return
        if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
            c.send({"ok": False, "error": "malformed request: expected an object with a string 'cmd'"})
            return
        cmd = req["cmd"]
        if cmd == "status":
            c.send(self.status())
        elif cmd == "estop":  # anyone, always
            self.flags["estop"] = True
            c.send({"ok": True, "state": "fault"})
        elif cmd == "stop":
            self.flags["stop"] = True
            c.send({"ok": True})
        elif cmd in ("enable", "disable", "reset", "track", "calibrate"):
            if cmd in self.MOTION or cmd == "disable":
                if self.holder is not None and self.holder is not c and self.holder.alive:
                    c.send({"ok": False, "error": "motion is held by another client"})
                    return
                if cmd in self.MOTION:
                    self.holder = c
            if cmd in ("track", "calibrate"):
                if self.job is not None:
                    c.send({"ok": False, "error": f"busy: job {self.job.id} ({self.job.kind}) is running"})
                    return
                if cmd == "track" and not isinstance(req.get("file"), str):
                    c.send({"ok": False, "error": "track: 'file' (a trajectory path) is required"})
                    return
            self.commands.put((cmd, req, c))
        elif cmd == "identify":
            self._identify(c, req)
        else:
            c.send({"ok": False, "error": f"unknown cmd {cmd!r}; allowed: status, enable, disable, stop, estop, "
                                          "reset, track, calibrate, identify"})

    def _identify(self, c: Client, req: dict) -> None:
        """Offline: no motion, on this client's thread; one job at a time."""
        from .calibration import run as R

        if self.job is not None:
            c.send({"ok": False, "error": f"busy: job {self.job.id} ({self.job.kind}) is running"})
            return
        data = req.get("data")
        if not isinstance(data, str):
            c.send({"ok": False, "error": "identify: 'data' (a log or CSV path) is required"})
            return
        self._job_ids += 1
        self.job = Job("identify", req, c, self._job_ids)
        try:
            sets = R.read_readings(Path(data))
            settings = R.settings_from_args(False, int(req.get("seed", 1)), None)
            _, rep = R.run_identify(sets[0], sets.get(1), self.profile, str(req.get("datum", "mean_length")), settings,
                                    data_sha=R.sha256_of(data), data_source=data,
                                    progress=lambda k, f: c.send({"event": "progress", "generation": k, "objective": f}))
            c.send({"ok": True, "event": "done", "parameters": rep["parameters"], "aj_rmse_rad": rep.get("aj_rmse_rad"),
                    "condition_number": rep["condition_number"], "trusted": rep["trusted"]})
        except (RpmctlError, OSError, ValueError) as err:
            c.send({"ok": False, "error": f"identify: {err}"})
        finally:
            self.job = None
