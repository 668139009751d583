"""``rpmctl serve``: the system service that owns the bus and the loop.

The service only: the control socket and its protocol (:mod:`rpmctl.client`), sd_notify,
signals and the lifecycle.  The job logic is :mod:`rpmctl.jobs`, the same as the
standalone commands'.

Threads, and what each may do:

* the loop thread (:class:`~rpmctl.jobs.ThreadedEngine`) cycles from start-up to shutdown,
  at the configured rate, in every mode; it never touches a socket or a file;
* the socket thread serves every client with one ``selectors`` loop: a bounded number of
  clients (``max_clients``), a short idle timeout, per-client bounded outboxes (a client
  that stops reading loses progress messages, counted, and is disconnected after
  ``max_dropped_messages``); replies from other threads are posted to it through a queue;
* one job thread at a time plans, checks, opens and closes the log and waits for the loop;
  identification runs in a worker process;
* the watchdog thread pings systemd only while the loop cycles.

Start-up is INACTIVE (no torque); ``status`` says ``ready: false`` with the reason until the
bus is up and the loop holds an estimate from fresh readings of all three drives, and
``enable`` is refused until then.  SIGTERM: the job stopped (ramped), the drives disabled,
the log finished, exit 0.  SIGHUP: reload the configuration when idle, refuse during motion.
"""

from __future__ import annotations

import collections
import grp
import json
import logging
import os
import queue
import selectors
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from pydantic import BaseModel, ConfigDict, Field

from . import config as C
from . import jobs
from .rig import configure
from .runner import inversion_possible, off_cycle_delay, raise_python_threads, set_sched_fifo
from .client import (DEFAULT_SOCKET, PROTOCOL_VERSION, CalibrateRequest, ProtocolError, TrackRequest,
                     parse_request)
from .errors import ConfigError, PlanningError, RpmctlError, SafetyFault
from .loop import Mode

log = logging.getLogger("rpmctl.daemon")


class ServiceConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    profile: Optional[str] = None  # default: the built-in nominal profile (simulator)
    sim_build: Optional[str] = None
    socket: str = DEFAULT_SOCKET
    socket_mode: int = Field(0o660, ge=0, le=0o777)
    socket_group: Optional[str] = None
    log_dir: str = "runs"
    max_request_bytes: int = Field(8 * 1024 * 1024, ge=256, le=64 * 1024 * 1024)
    max_clients: int = Field(16, ge=1, le=1024)
    idle_timeout_s: float = Field(10.0, gt=0, le=3600)  # a client with nothing pending and silent this long
    outbox_messages: int = Field(64, ge=4, le=100_000)  # progress beyond this is dropped (counted)
    max_dropped_messages: int = Field(40, ge=1, le=1_000_000)  # then the client is disconnected
    status_interval_s: float = Field(1.0, gt=0, le=60)
    # the daemon's other threads (socket, jobs, the CANopen receiver) at a low SCHED_FIFO priority when
    # the profile asks for real time: outside load then cannot preempt a thread that holds the GIL
    # the loop needs (measured with two busy processes: 180 ms stalls without); 0: leave them alone
    helper_rt_priority: int = Field(10, ge=0, le=98)
    progress_interval_s: float = Field(0.25, ge=0.001, le=60)  # a job's progress messages
    client_send_buffer_bytes: Optional[int] = Field(None, ge=1024, le=16 * 1024 * 1024)  # SO_SNDBUF; None: the system's
    # the Foxglove WebSocket live view (off by default): every job's log topics and 3D scene as they
    # are written, served from the recorder's writer process (the loop never waits on a client)
    live: bool = False
    live_host: str = "127.0.0.1"
    live_port: int = Field(8765, ge=0, le=65535)


def load_service_config(path: Optional[str]) -> ServiceConfig:
    if path is None:
        return ServiceConfig(socket=os.environ.get("RPMCTL_SOCKET", DEFAULT_SOCKET))
    data, _ = C._read_yaml(Path(path))
    return C._validate(ServiceConfig, data, str(path))


def _round(v, nd: int = 1):
    return None if v is None else round(float(v), nd)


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


# ------------------------------------------------------------------ the control socket
class Conn:
    """One client: its buffers belong to the socket thread."""

    _ids = 0

    def __init__(self, sock: socket.socket):
        Conn._ids += 1
        self.id = Conn._ids
        self.sock = sock
        self.inbuf = b""
        self.out: collections.deque = collections.deque()
        self.out_off = 0
        self.last_rx = time.monotonic()
        self.pending = 0  # replies still to come (a command in progress, a job)
        self.dropped = 0
        self.alive = True
        self.close_after_flush = False
        self.last_drained = time.monotonic()  # the last time its outbox was empty


class ControlServer:
    """All clients on one thread with ``selectors``; ``post()`` is the only entry from
    other threads (a queue the socket thread drains every 10 ms)."""

    def __init__(self, srv: socket.socket, cfg: ServiceConfig, handle: Callable[["Conn", object], None],
                 on_close: Callable[["Conn"], None]):
        self.srv = srv
        self.cfg = cfg
        self.handle = handle
        self.on_close = on_close
        self.sel = selectors.DefaultSelector()
        self.conns: dict[int, Conn] = {}
        self._posts: queue.SimpleQueue = queue.SimpleQueue()
        self.stop = threading.Event()
        self.refused = 0  # connections refused over the limit
        self.served = 0
        self.dropped = 0
        self.disconnected_slow = 0
        srv.setblocking(False)
        self.sel.register(srv, selectors.EVENT_READ, None)

    # -------------------------------------------------------------- other threads
    def post(self, conn: Optional[Conn], msg: dict, *, droppable: bool = False, final: bool = False) -> None:
        if conn is not None:
            self._posts.put((conn, msg, droppable, final))

    # -------------------------------------------------------------- the socket thread
    def run(self) -> None:
        last_idle_check = time.monotonic()
        while not self.stop.is_set():
            try:
                events = self.sel.select(timeout=off_cycle_delay(0.01))  # idle wake-ups between the loop's steps
            except OSError:
                return
            for key, mask in events:
                if key.data is None:
                    self._accept()
                    continue
                conn = key.data
                if mask & selectors.EVENT_READ:
                    self._read(conn)
                if conn.alive and mask & selectors.EVENT_WRITE:
                    self._flush(conn)
            self._drain_posts()
            now = time.monotonic()
            if now - last_idle_check > 0.25:
                last_idle_check = now
                for conn in list(self.conns.values()):
                    if conn.pending <= 0 and not conn.out and now - conn.last_rx > self.cfg.idle_timeout_s:
                        self._close(conn, "idle")
                    elif conn.out and now - conn.last_drained > self.cfg.idle_timeout_s:
                        self.disconnected_slow += 1
                        self._close(conn, f"not reading its replies for {self.cfg.idle_timeout_s:g} s")
        for conn in list(self.conns.values()):
            self._close(conn, "shutdown")
        self.sel.close()

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self.srv.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            sock.setblocking(False)
            if self.cfg.client_send_buffer_bytes:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.cfg.client_send_buffer_bytes)
            if len(self.conns) >= self.cfg.max_clients:
                self.refused += 1
                msg = {"ok": False, "error": f"too many clients: {len(self.conns)} connected, the limit is "
                                             f"max_clients = {self.cfg.max_clients}; try again later",
                       "field": None}
                try:
                    sock.send((json.dumps(msg) + "\n").encode())
                except OSError:
                    pass
                sock.close()
                continue
            conn = Conn(sock)
            self.served += 1
            self.conns[conn.id] = conn
            self.sel.register(sock, selectors.EVENT_READ, conn)

    def _read(self, conn: Conn) -> None:
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._close(conn, "closed by the client")
            return
        conn.last_rx = time.monotonic()
        conn.inbuf += data
        self._process(conn)

    def _process(self, conn: Conn) -> None:
        """Requests while the client reads its replies: with a full outbox its requests wait
        (and it stops being read), so a client that floods and never reads costs nothing."""
        limit = self.cfg.max_request_bytes
        while b"\n" in conn.inbuf and conn.alive and len(conn.out) < self.cfg.outbox_messages:
            line, conn.inbuf = conn.inbuf.split(b"\n", 1)
            if len(line) > limit:
                self._queue(conn, {"ok": False, "error": f"request of {len(line)} bytes exceeds the limit of {limit}"})
                continue
            try:
                req = parse_request(line)
            except ProtocolError as err:
                self._queue(conn, err.reply())
                continue
            try:
                self.handle(conn, req)
            except Exception as err:  # report, never die
                log.exception("handling %s", getattr(req, "cmd", "?"))
                self._queue(conn, {"ok": False, "error": f"{getattr(req, 'cmd', '?')}: {err}"})
        if conn.alive and len(conn.inbuf) > limit and b"\n" not in conn.inbuf:
            self._queue(conn, {"ok": False, "error": f"request exceeds the limit of {limit} bytes; closing"})
            conn.inbuf = b""
            conn.close_after_flush = True

    def _drain_posts(self) -> None:
        while True:
            try:
                conn, msg, droppable, final = self._posts.get_nowait()
            except queue.Empty:
                return
            if final:
                conn.pending -= 1
            if conn.alive:
                self._queue(conn, msg, droppable)

    def _queue(self, conn: Conn, msg: dict, droppable: bool = False) -> None:
        if droppable and len(conn.out) >= self.cfg.outbox_messages:
            conn.dropped += 1
            self.dropped += 1
            if conn.dropped > self.cfg.max_dropped_messages:
                self.disconnected_slow += 1
                self._close(conn, f"not reading: {conn.dropped} messages dropped")
            return
        if len(conn.out) >= 4 * self.cfg.outbox_messages:  # replies piling up: the client reads nothing
            self.disconnected_slow += 1
            self._close(conn, "not reading its replies")
            return
        conn.out.append((json.dumps(msg, default=str) + "\n").encode())
        self._flush(conn)

    def _flush(self, conn: Conn) -> None:
        while conn.out:
            data = conn.out[0]
            try:
                n = conn.sock.send(data[conn.out_off:])
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._close(conn, "send failed")
                return
            conn.out_off += n
            if conn.out_off >= len(data):
                conn.out.popleft()
                conn.out_off = 0
            else:
                break
        if not conn.alive:
            return
        if not conn.out and conn.close_after_flush:
            self._close(conn, "closed after the reply")
            return
        if not conn.out:
            conn.last_drained = time.monotonic()
            if b"\n" in conn.inbuf:  # requests that waited for the replies to be read
                self._process(conn)
                if not conn.alive:
                    return
        reading = len(conn.out) < self.cfg.outbox_messages
        want = (selectors.EVENT_READ if reading else 0) | (selectors.EVENT_WRITE if conn.out else 0)
        try:
            self.sel.modify(conn.sock, want, conn)
        except (KeyError, ValueError, OSError):
            pass

    def _close(self, conn: Conn, why: str) -> None:
        if not conn.alive:
            return
        conn.alive = False
        log.debug("client %d: %s", conn.id, why)
        self.conns.pop(conn.id, None)
        try:
            self.sel.unregister(conn.sock)
        except (KeyError, ValueError, OSError):
            pass
        try:
            conn.sock.close()
        except OSError:
            pass
        self.on_close(conn)


# ------------------------------------------------------------------ the service
def _job_label(req) -> str:
    """What the journal calls a job: a track's trajectory name; a calibrate's built-in path name,
    or the ``name:`` of the path YAML the client sent (never the whole text)."""
    name = getattr(req, "name", None)
    if name:
        return name
    text = getattr(req, "path", None)
    if not text:
        return req.cmd
    if "\n" not in text and ":" not in text:  # a built-in name (grid, paper ...), as _trajectory_arg tells
        return text
    import yaml

    try:
        name = yaml.safe_load(text).get("name")
    except (yaml.YAMLError, AttributeError):
        name = None
    return f"{name} (path sent by the client)" if isinstance(name, str) and name else "a path sent by the client"


@dataclass
class JobState:
    id: int
    kind: str
    conn: Optional[Conn]
    stop: jobs.StopFlag = field(default_factory=jobs.StopFlag)
    started: float = field(default_factory=time.time)
    log: Optional[str] = None


STATE_NAMES = {"IDLE": "inactive", "ENABLING": "enabling", "HOLD": "holding", "TRACK": "moving",
               "STOPPING": "stopping", "DISABLING": "disabling", "FAULT": "fault", "RESETTING": "resetting"}


class Daemon:
    def __init__(self, cfg: ServiceConfig, config_path: Optional[str] = None):
        self.cfg = cfg
        self.config_path = config_path
        self.notify = Notifier()
        self.shutdown = threading.Event()
        self.lock = threading.Lock()  # guards holder, job, last_result, estop, _job_ids
        self.holder: Optional[Conn] = None  # the client holding motion
        self.job: Optional[JobState] = None
        self.last_result: Optional[dict] = None
        self._job_ids = 0
        self._estop = False
        self._last_cycle = -1
        self.engine: Optional[jobs.ThreadedEngine] = None
        self.server: Optional[ControlServer] = None
        self._srv_sock: Optional[socket.socket] = None
        self._job_thread: Optional[threading.Thread] = None
        self._commands: queue.Queue = queue.Queue(maxsize=8)
        self.worker: Optional[jobs.IdentifyWorker] = None
        self.helpers_realtime = False  # every Python thread here at helper_rt_priority (_helper_priority)
        self.live = None  # rpmctl.live.Live when the configuration asks for the live view
        self.exit_code = 0
        self.loaded_at = time.time()
        self._load_profiles()

    # ------------------------------------------------------------ configuration
    def _load_profiles(self) -> None:
        self.profile = C.load_profile(self.cfg.profile)
        C.refuse_untrusted(self.profile)  # (a reload with one keeps the running configuration: see reload())
        self.build = C.load_sim_build(self.cfg.sim_build) if self.profile.bus.simulate else None

    def reload(self) -> str:
        loop = self.engine.loop if self.engine else None
        with self.lock:
            busy = self.job is not None
        if loop is not None and (loop.mode is not Mode.IDLE or busy):
            msg = f"SIGHUP: reload refused: the robot is in {loop.mode.name}" + (" with a job" if busy else "")
            log.warning(msg)
            return msg
        old = (self.cfg, self.profile, self.build)
        try:
            self.cfg = load_service_config(self.config_path) if self.config_path else self.cfg
            self._load_profiles()
        except ConfigError as err:
            self.cfg, self.profile, self.build = old
            log.error("SIGHUP: configuration not reloaded: %s", err)
            return f"reload failed: {err}"
        self._tear_down()
        self._bring_up()
        self.loaded_at = time.time()
        log.info("SIGHUP: configuration reloaded (%s)", self.profile.source)
        return "reloaded"

    # ------------------------------------------------------------ lifecycle
    def _warm_imports(self) -> None:
        """Import what jobs need before the loop thread starts: a C extension's module
        initialisation holds the GIL for tens of milliseconds (measured: a 49 ms SYNC gap at
        the first calibrate when scipy was imported by the job thread), and a module of ours
        is compiled at its first import where no .pyc can be written (PYTHONDONTWRITEBYTECODE,
        a read-only install): compile() holds the GIL throughout (blend 7.5 ms here; an audit
        hook saw calibration.paths first imported by a calibrate's job thread with torque on).
        scipy.optimize is not among them: the identification and its report run in the worker
        process, which imports it (jobs._warm); this process never does."""
        import numpy as np

        from . import blend  # noqa: F401  (a blended path's planning)
        from .calibration import collect, params, paths, run  # noqa: F401  (paths: a grid path's planning)
        from .runner import RunStats

        # numpy imports numpy.ma at the first percentile (12 ms here): the first status request's
        # lateness and every job's summary take them
        RunStats().percentiles(np.arange(3.0))

        jobs.run_metadata("warm-up", self.profile, self.build)  # imports every library it names (ruckig, mcap, ...)

    def _bring_up(self) -> None:
        self._warm_imports()
        if self.worker is None:  # before the loop runs (and before mlockall): no fork with torque on
            self.worker = jobs.IdentifyWorker().start()
        rig, loop, runner = jobs.build_machine(self.profile, self.build, lockstep=False)
        try:
            configure(rig, self.profile)
        except BaseException:
            rig.close()
            raise
        eng = jobs.ThreadedEngine(rig, loop, runner, self.profile, self.build)
        eng.progress_interval_s = self.cfg.progress_interval_s
        loop.listeners.append(self._listener)
        eng.start()
        self.engine = eng

    def _open_live(self) -> None:
        if not self.cfg.live:
            return
        from .live import Live

        self.live = Live(self.cfg.live_host, self.cfg.live_port, name="rpmctl serve")
        log.info("live view on %s", self.live.url)

    def _tear_down(self) -> None:
        eng, self.engine = self.engine, None
        if eng is None:
            return
        try:
            eng.disable()
        except Exception as err:
            log.error("disabling the drives: %s", err)
        eng.stop()
        eng.runner.close()
        try:
            states = ", ".join(f"{d['node_id']}: {d['state']}" for d in jobs.drives_report(eng.rig.hardware))
        except Exception as err:  # a report is not worth a failed shutdown
            states = f"not read back ({err})"
        eng.rig.close()
        log.info("stopped: drives %s", states)

    def _spawn_children(self) -> None:
        """The child processes, before this process takes a real-time priority (they must not
        inherit it) and while it is small: the logs' writer process and the identification
        worker (each also lowers itself; a respawned one starts at normal scheduling)."""
        from .recorder import writer_service

        writer_service()
        if self.worker is None:
            self.worker = jobs.IdentifyWorker().start()

    def _check_priorities(self) -> None:
        """helper_rt_priority below the loop's control.rt_priority (else the helpers would run at
        or above the loop), before anything starts."""
        prio, loop_prio = self.cfg.helper_rt_priority, self.profile.control.rt_priority
        if prio and self.profile.control.realtime and prio >= loop_prio:
            raise ConfigError(f"helper_rt_priority = {prio}: allowed 0..{loop_prio - 1}, below the loop's "
                              f"control.rt_priority ({loop_prio}) of {self.profile.source or self.profile.name}",
                              field="helper_rt_priority")

    def _helper_priority(self) -> None:
        """SCHED_FIFO ``helper_rt_priority`` for this thread, before the other threads start:
        they inherit it (the control socket, the CAN receive thread, job threads; the loop thread
        raises itself to ``control.rt_priority``).  Not SCHED_RESET_ON_FORK: Linux applies that
        to new threads too, so nothing would inherit.  Checked on a probe thread, as logged."""
        prio = self.cfg.helper_rt_priority
        if not prio or not self.profile.control.realtime:
            return
        refused = set_sched_fifo(prio)
        if refused is not None:
            log.info("helper threads at normal priority (SCHED_FIFO refused: %s)", refused)
            return
        seen = {}
        probe = threading.Thread(target=lambda: seen.update(
            policy=os.sched_getscheduler(0), prio=os.sched_getparam(0).sched_priority), name="priority-probe")
        probe.start()
        probe.join()
        if seen.get("policy") == os.SCHED_FIFO and seen.get("prio") == prio:
            log.info("helper threads at SCHED_FIFO %d (a new thread inherits it: checked)", prio)
        else:
            log.warning("helper threads: SCHED_FIFO %d set, but a new thread runs at policy %s priority %s",
                        prio, seen.get("policy"), seen.get("prio"))
        # the threads started before this one took its priority (the identification pool's manager and
        # call-queue feeder: _spawn_children runs first, so that the child processes do not inherit a
        # real-time policy), to the same priority: each takes the GIL, and one left at normal priority,
        # preempted by ordinary work while it holds it, holds the loop thread too (priority inversion)
        raised, failed = raise_python_threads(prio)
        if raised:
            log.info("threads started before: raised to SCHED_FIFO %d: %s", prio, ", ".join(t.name for t, _ in raised))
        if failed:
            log.warning("threads started before, left at their priority: %s", "; ".join(failed))
        self.helpers_realtime = True

    def serve(self) -> int:
        # with mlockall(MCL_FUTURE) every new thread's stack is locked in at creation (8 MiB by
        # default): small stacks keep a job's threads (recorder writer, ...) cheap to start
        threading.stack_size(1 << 20)
        self._check_priorities()
        self._spawn_children()
        self._helper_priority()
        self._open_socket()
        self._signal_name = None

        def on_signal(signum, _frame):  # no logging here (a handler may interrupt a log call)
            self._signal_name = signal.Signals(signum).name
            self.shutdown.set()

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, on_signal)
        signal.signal(signal.SIGHUP, lambda *_: threading.Thread(target=self.reload, daemon=True).start())
        self.server = ControlServer(self._srv_sock, self.cfg, self._handle, self._client_gone)
        sock_thread = threading.Thread(target=self.server.run, name="control-socket", daemon=True)
        sock_thread.start()
        try:
            self._open_live()
            self._bring_up()
        except Exception as err:
            log.error("start-up failed: %s", err)
            self.notify.send(f"STATUS=start-up failed: {err}")
            self.server.stop.set()
            self._close_socket()
            raise
        mode = "simulator" if self.engine.rig.sim else "hardware"
        self.notify.send(f"READY=1\nSTATUS=inactive ({mode}, {self.profile.name}); socket {self.cfg.socket}")
        log.info("ready: %s, socket %s", mode, self.cfg.socket)
        threading.Thread(target=self._watchdog, name="sd-watchdog", daemon=True).start()
        threading.Thread(target=self._command_worker, name="commands", daemon=True).start()
        try:
            while not self.shutdown.wait(0.2):
                if self.engine is not None and self.engine.error is not None:
                    log.error("the control loop failed: %s", self.engine.error)
                    self.exit_code = 1
                    break
            if self._signal_name:
                log.info("%s: stopping (a running job is stopped on its ramp, then the drives are disabled)",
                         self._signal_name)
            self._graceful_stop()
        finally:
            self.notify.send("STOPPING=1\nSTATUS=stopping")
            self._tear_down()
            self.server.stop.set()
            sock_thread.join(5)
            self._close_socket()
            if self.worker is not None:
                self.worker.close(kill=True)  # the service is going: an identification still running is abandoned
            if self.live is not None:
                self.live.close()
        return self.exit_code

    def _graceful_stop(self) -> None:
        with self.lock:
            job = self.job
        if job is not None:
            job.stop.set("signal", "SIGTERM")
            if self._job_thread is not None:
                self._job_thread.join(30)
        elif self.engine is not None and self.engine.loop.mode in (Mode.TRACK, Mode.HOLD):
            try:
                self.engine.call(lambda lp, now: jobs._stop(lp, now, "SIGTERM"))
            except Exception as err:
                log.error("ramped stop: %s", err)

    # ------------------------------------------------------------ in-cycle (loop thread)
    def _listener(self, loop, now, js, est) -> None:
        if self._estop and loop.mode is not Mode.FAULT:
            self._estop = False
            loop.external_fault(now, "estop", "emergency stop requested on the control socket")

    # ------------------------------------------------------------ requests (socket thread)
    def _handle(self, conn: Conn, req) -> None:
        cmd = req.cmd
        if cmd == "status":
            self.server._queue(conn, self.status())
            return
        if cmd == "estop":  # anyone, always
            with self.lock:
                self._estop = True
                job = self.job
            if job is not None:
                job.stop.set("estop")
            self.server._queue(conn, {"ok": True, "state": "fault"})
            return
        if cmd == "stop":
            with self.lock:
                job = self.job
            if job is not None:
                job.stop.set("client", "stop requested on the control socket")
            elif self.engine is not None and self.engine.loop.mode is Mode.TRACK:
                self.engine.post(lambda lp, now: jobs._stop(lp, now, "stop requested on the control socket"))
            self.server._queue(conn, {"ok": True, "state": self.state_name(),
                                      "stopping": None if job is None else job.id})
            return
        eng = self.engine
        if eng is None:
            ready, why = jobs.readiness(None)
            self.server._queue(conn, {"ok": False, "error": f"{cmd}: not ready: {why}", "ready": False, "not_ready": why})
            return
        with self.lock:
            if self.holder is not None and self.holder is not conn and self.holder.alive:
                self.server._queue(conn, {"ok": False, "error": f"{cmd}: motion is held by another client"})
                return
            if cmd in ("track", "calibrate") and self.job is not None:
                self.server._queue(conn, {"ok": False, "error": f"{cmd}: busy: job {self.job.id} ({self.job.kind}) "
                                                                f"is running"})
                return
            if cmd in ("enable", "track", "calibrate"):
                self.holder = conn
        if cmd in ("track", "calibrate"):
            if eng.loop.mode is Mode.FAULT:
                f = eng.loop.fault
                self.server._queue(conn, {"ok": False, "event": "rejected", "error": f"{cmd}: fault active "
                                          f"({f.reason if f else 'fault'}): reset it first (rpmctl reset)"})
                return
            refusal = self._cannot_honour(req)
            if refusal is not None:
                field_name, text = refusal
                self.server._queue(conn, {"ok": False, "event": "rejected", "error": f"{cmd}: {text}",
                                          "field": field_name})
                return
            self._start_job(conn, req)
            return
        # enable / disable / reset: one command thread waits for the loop; the reply when done
        try:
            self._commands.put_nowait((conn, cmd))
        except queue.Full:
            self.server._queue(conn, {"ok": False, "error": f"{cmd}: busy: {self._commands.qsize()} commands queued"})
            return
        conn.pending += 1

    def _command_worker(self) -> None:
        while not self.shutdown.is_set():
            try:
                conn, cmd = self._commands.get(timeout=0.2)
            except queue.Empty:
                continue
            self._lifecycle_command(conn, cmd)

    def _lifecycle_command(self, conn: Conn, cmd: str) -> None:
        eng = self.engine
        try:
            if cmd == "enable":
                if eng.loop.mode is Mode.FAULT:
                    f = eng.loop.fault
                    raise SafetyFault("fault_active", f"{f.reason if f else 'fault'}: reset the fault first (rpmctl reset)")
                eng.enable()
                est = eng.loop.last
                hold = getattr(eng.loop, "hold", None)
                reply = {"ok": True, "state": self.state_name(),
                         "hold_mm": None if hold is None else [round(hold[0] * 1e3, 4), round(hold[1] * 1e3, 4)],
                         "position_mm": [round(est.x * 1e3, 4), round(est.y * 1e3, 4)]}
            elif cmd == "disable":
                with self.lock:
                    job = self.job
                if job is not None:
                    job.stop.set("client", "disable requested on the control socket")
                eng.disable()
                with self.lock:
                    self.holder = None
                reply = {"ok": True, "state": self.state_name()}
            else:  # reset
                eng.reset()
                with self.lock:
                    self._estop = False
                reply = {"ok": True, "state": self.state_name()}
        except SafetyFault as err:
            reply = {"ok": False, "error": f"{cmd}: {err}", "reason": err.reason, "state": self.state_name()}
            if err.reason == "not_ready":
                reply.update(ready=False, not_ready=err.detail)
        except Exception as err:  # report, never die
            log.error("%s failed: %s", cmd, err)
            reply = {"ok": False, "error": f"{cmd}: {err}", "state": self.state_name()}
        self.server.post(conn, reply, final=True)

    def _client_gone(self, conn: Conn) -> None:
        with self.lock:
            if self.holder is conn:
                self.holder = None

    # ------------------------------------------------------------ jobs
    def _cannot_honour(self, req) -> Optional[tuple[str, str]]:
        """(field, why) for an option of the job that this daemon cannot honour."""
        if req.profile is not None and req.profile != C.profile_to_dict(self.profile):
            mine = C.profile_to_dict(self.profile)
            diff = sorted({k for k in set(mine) | set(req.profile) if mine.get(k) != req.profile.get(k)})
            return "profile", (f"--profile {req.profile_source or '(sent)'} differs from the daemon's profile "
                               f"{self.profile.source} in {', '.join(diff)}; the daemon runs every job with its own "
                               "profile: run with --standalone, or configure the service with that profile")
        if req.sim_build is not None:
            if self.build is None:
                return "sim_build", "--sim-build: the daemon drives real hardware, not the simulator"
            try:
                b = C.load_sim_build(req.sim_build)
            except ConfigError as err:
                return "sim_build", f"--sim-build {req.sim_build}: {err}"
            if b.model_dump() != self.build.model_dump():
                return "sim_build", (f"--sim-build {req.sim_build} is not the daemon's simulated build "
                                     f"({self.build.name}): run with --standalone")
        if req.faults:
            return "faults", "--fault: fault injection is not available through the daemon: run with --standalone"
        if req.plot is not None:
            return "plot", ("--plot is not available through the daemon: plot the log afterwards "
                            "(rpmctl replay LOG --plot FILE), or run with --standalone")
        for key in ("output", "log"):
            val = getattr(req, key, None)
            if val is not None and not os.path.isabs(val):
                return key, f"{key} must be an absolute path (the client resolves it), got {val!r}"
        if isinstance(req, CalibrateRequest) and req.line_check:
            return "line_check", ("the line check after a calibration tracks with the calibrated profile, which "
                                  "the daemon cannot load: add --no-line-check, or run with --standalone")
        return None

    def _start_job(self, conn: Conn, req) -> None:
        with self.lock:
            self._job_ids += 1
            job = JobState(self._job_ids, req.cmd, conn)
            self.job = job
        log.info("job %d (%s) started: %s", job.id, job.kind, _job_label(req))
        conn.pending += 1
        target = self._track_job if isinstance(req, TrackRequest) else self._calibrate_job
        self._job_thread = threading.Thread(target=self._job_main, args=(job, target, req),
                                            name=f"job-{job.id}", daemon=True)
        self._job_thread.start()

    def _job_main(self, job: JobState, target, req) -> None:
        """Every job ends in a state the daemon reports: a result, kept for ``status``."""
        result: dict
        try:
            result = target(job, req)
        except (ConfigError, PlanningError) as err:
            result = {"ok": False, "event": "rejected", "error": f"{job.kind}: {err}", "field": err.field}
        except Exception as err:
            log.exception("job %d (%s) failed", job.id, job.kind)
            result = {"ok": False, "event": "done", "error": f"{job.kind}: {err}", "outcome": f"faulted ({err})"}
        result.setdefault("event", "done")
        result["job"] = job.id
        result.setdefault("state", self.state_name())
        with self.lock:
            self.last_result = {k: result.get(k) for k in ("job", "event", "ok", "outcome", "error", "log")} | {
                "kind": job.kind}
            self.job = None
        log.info("job %d (%s): %s%s", job.id, job.kind, result.get("outcome") or result.get("event"),
                 f", log {result['log']}" if result.get("log") else "")
        self.notify.send(f"STATUS={self.state_name()}; job {job.id} {result.get('outcome') or result.get('event')}")
        self.server.post(job.conn, result, final=True)

    def _progress(self, job: JobState, t0: float, of):
        def progress(now):
            self.server.post(job.conn, {"event": "progress", "job": job.id, "t": round(now - t0, 3),
                                        "of": None if of is None else round(of, 3),
                                        "mode": self.engine.loop.mode.name}, droppable=True)
        return progress

    def _open_log(self, job: JobState, kind: str, path: Optional[str], **kw):
        out = Path(path) if path else jobs.default_log_path(kind, self.cfg.log_dir, f"-{job.id}")
        try:
            rec = jobs.open_recorder(kind, self.engine, out, live=self.live, **kw)
        except OSError as err:
            raise ConfigError(f"log {out}: cannot write: {err.strerror or err}") from None
        job.log = str(out)
        return rec

    def _close_log(self, rec, result: dict) -> None:
        """Detach and finish the log; a recorder failure is part of the result, never a hang."""
        try:
            self.engine.attach(None)
        except Exception as err:
            log.error("detaching the recorder: %s", err)
        try:
            rec.close()
        except Exception as err:
            result["ok"] = False
            result["recorder_error"] = str(err)
            result.setdefault("warnings", []).append(f"the log {rec.path} may be incomplete: {err}")
        result["recorder_dropped"] = rec.dropped
        if rec.dropped:
            result.setdefault("warnings", []).append(f"the recorder dropped {rec.dropped} records: the log has gaps")

    def _track_job(self, job: JobState, req: TrackRequest) -> dict:
        eng = self.engine
        since = eng.loop.cycle
        traj = jobs.trajectory_from_text(req.trajectory, req.name)
        plan, chk = jobs.plan_for(eng, traj)  # off the loop thread; a bad plan: rejected, nothing moved
        rec = self._open_log(job, "track", req.output, attach=[("trajectory.yaml", req.trajectory.encode())],
                             extra_metadata={"trajectory": {"name": traj.name, "source": req.name}})
        eng.attach(rec)
        self.server.post(job.conn, {"event": "started", "job": job.id, "duration_s": round(plan.duration, 4),
                                    "log": job.log})
        self.notify.send(f"STATUS=tracking {traj.name} (job {job.id})")
        result: dict = {}
        mark = eng.runner.mark()
        try:
            outcome, result = jobs.track_job(eng, plan, chk, rec, progress=self._progress(job, eng.now, plan.duration),
                                             stop=job.stop, trace=False, since_cycle=since)
            result["ok"] = outcome.kind == "completed"
            result["loop"] = eng.runner.stats_since(mark)  # this job's cycles (the loop runs on between jobs)
        finally:
            self._close_log(rec, result)
        result.update(log=job.log, drives_after=jobs.drives_report(eng.rig.hardware))
        return result

    def _trajectory_arg(self, text: str, default_name: str):
        from .calibration import run as R

        if "\n" not in text and ":" not in text:  # a name: grid, paper, validation_circle ...
            return R.resolve_path(text)
        traj = jobs.trajectory_from_text(text, default_name)
        if traj.samples is None:
            raise ConfigError(f"{default_name}: samples: a calibration path needs a samples block")
        return traj

    def _calibrate_job(self, job: JobState, req: CalibrateRequest) -> dict:
        from .calibration import run as R
        from .calibration.params import parse_datum

        eng = self.engine
        traj = self._trajectory_arg(req.path, "calibration path")
        validation = self._trajectory_arg(req.validation, "validation path")
        parse_datum(req.datum, self.profile.geometry.to_geometry())
        settings = R.settings_from_args(req.paper_settings, req.seed, req.maxiter)
        output = jobs.calibration_output_checked(Path(req.output or Path(self.cfg.log_dir) / "calibrated.yaml"),
                                                 self.profile)
        was_inactive = eng.loop.mode is Mode.IDLE
        rec = self._open_log(job, "calibrate", req.log,
                             extra_metadata={"calibration": {"path": traj.name, "validation": validation.name}})
        eng.attach(rec)
        self.server.post(job.conn, {"event": "started", "job": job.id, "duration_s": None, "log": job.log})
        result: dict = {}
        pending = []  # the identification, started from the calibration readings while the validation path runs

        def identify(readings):
            pending.append(self.worker.identify(readings[0], self.profile, req.datum, settings))

        # the identification overlaps the validation path unless the worker pool's threads here (they take
        # the GIL) run at normal priority beside a SCHED_FIFO loop (helper_rt_priority 0 or refused): then it
        # follows the paths
        inversion = inversion_possible(eng.runner, self.helpers_realtime)

        try:
            col = jobs.calibrate_collect_job(eng, traj, validation, rec, progress=self._progress(job, eng.now, None),
                                             stop=job.stop, on_calibration_readings=None if inversion else identify)
            if was_inactive:
                eng.disable()  # it was off before the job: no torque while the rest of the optimisation runs
            result["outcome"] = str(col.outcome)
            if col.outcome.kind == "completed":
                try:
                    report = jobs.identify_and_write(col, self.profile, self.build, req.datum, settings, output, rec,
                                                     seed=req.seed, worker=self.worker,
                                                     pending=pending[0] if pending else None, stop=job.stop)
                except jobs.IdentificationCancelled:  # a stop (client, estop, SIGTERM) during the identification
                    result["outcome"] = str(jobs.Outcome("stopped", job.stop.why or "abandoned"))
                    result["error"] = f"calibrate: stopped during the identification " \
                                      f"({job.stop.message or 'the identification was abandoned'}); " \
                                      "no calibrated profile written"
                else:
                    report.pop("_identified_geometry", None)
                    result.update(report)
            result["ok"] = result["outcome"] == "completed" and bool(result.get("trusted"))
        finally:
            if pending:  # (done already, unless the job failed: the worker stops it at its next generation)
                pending[0].cancel(wait_s=0.0)
            self._close_log(rec, result)
            if pending:
                pending[0].cancel()  # and it has stopped before the next job can queue behind it
        loop = eng.loop
        result.update(log=job.log, drives_after=jobs.drives_report(eng.rig.hardware),
                      fault=None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail})
        return result

    # ------------------------------------------------------------ status
    def state_name(self) -> str:
        if self.engine is None:
            return "starting"
        return STATE_NAMES.get(self.engine.loop.mode.name, self.engine.loop.mode.name.lower())

    def status(self) -> dict:
        eng = self.engine
        loop = eng.loop if eng else None
        ready, why = jobs.readiness(loop)
        with self.lock:
            job, held, last = self.job, self.holder is not None, self.last_result
        srv = self.server
        st = {"ok": True, "state": self.state_name(), "ready": ready, "not_ready": why, "protocol": PROTOCOL_VERSION,
              "profile": self.profile.name, "simulator": bool(eng and eng.rig.sim),
              "job": None if job is None else {"id": job.id, "kind": job.kind, "log": job.log},
              "last_result": last, "motion_held": held,
              "clients": None if srv is None else {"connected": len(srv.conns), "limit": self.cfg.max_clients,
                                                   "refused": srv.refused, "dropped_messages": srv.dropped,
                                                   "disconnected_slow": srv.disconnected_slow}}
        if loop is not None:
            est = loop.last
            snap = loop.snapshot()
            hb = getattr(eng.rig.hardware, "heartbeat_ages_ms", None)
            total = loop.cycle + loop.missed
            st.update(position_mm=None if est is None else [round(est.x * 1e3, 4), round(est.y * 1e3, 4)],
                      cycles=loop.cycle, missed_cycles=loop.missed,
                      fault=None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail},
                      drives=list(snap.get("drives") or ()) or None,
                      heartbeat_age_ms=hb() if callable(hb) else None,
                      commissioning_warnings=jobs.commissioning_warnings(eng.rig.hardware),
                      loop={"rate_hz": self.profile.control.rate_hz, "mode": snap.get("mode"),
                            "idle_rate_hz": eng.runner.idle_rate_hz if eng.runner.idle else None,  # cycling slowly now
                            "idle_s": round(eng.runner.idle_seconds(), 1),
                            "missed_pct": round(100.0 * loop.missed / total, 3) if total else None,
                            "lateness_p99_us": _round(eng.runner.recent_lateness_us()),
                            "closure_mm": _round(snap.get("closure_mm"))})
        return st

    # ------------------------------------------------------------ watchdog
    def _watchdog(self) -> None:
        period = self.notify.watchdog_s / 2 if self.notify.watchdog_s else 1.0
        last_status = 0.0
        while not self.shutdown.wait(period):  # (not aligned to the loop's cycle: the pings keep their period)
            eng = self.engine
            cycle = eng.loop.cycle if eng else -1
            healthy = cycle > self._last_cycle  # the loop thread is cycling
            self._last_cycle = cycle
            if healthy:
                self.notify.send("WATCHDOG=1")
            else:
                log.error("loop not cycling: no watchdog ping (systemd will restart the service)")
            if time.monotonic() - last_status > self.cfg.status_interval_s:
                last_status = time.monotonic()
                self.notify.send(f"STATUS={self.state_name()}, {cycle} cycles")

    # ------------------------------------------------------------ the socket file
    def _open_socket(self) -> None:
        path = Path(self.cfg.socket)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() or path.is_symlink():
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(path))
                probe.close()
                raise RpmctlError(f"{path}: another rpmctl daemon is listening there")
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
        srv.listen(64)
        self._srv_sock = srv

    def _close_socket(self) -> None:
        if self._srv_sock is not None:
            self._srv_sock.close()
            self._srv_sock = None
            try:
                Path(self.cfg.socket).unlink()
            except OSError:
                pass
