"""MCAP recording that never blocks the loop and costs its process almost nothing.

The loop's process keeps only the cheap half: ``record()`` appends a tuple to a bounded
deque (a full one counts a drop; a deque append takes no lock), and every ``batch``
records (about 20 cycles at 1 kHz) the thread that recorded the last one sends the
batch to a writer process of its own: one pickle and one non-blocking ``os.write`` to a
pipe.  Measured: a cycle's 6 records cost the loop's thread 2.3-3.8 us in all, the sends
included, against the ~60 us of CPU per cycle for the JSON encoding, ``mcap.Writer`` and
the scene that a writer thread used to take from the loop's GIL (plus the hand-overs;
~120 us per cycle in all).  Whatever the pipe cannot take now waits for the next batch; the
deque is the bounded backlog (5 s of records by default: beyond it, counted drops); in
lockstep (``backpressure``) the producer waits for the pipe instead of dropping.  However
long the backlog after a writer stall, one call sends at most ``_SEND_BATCHES`` batches
(each pickle holds the GIL: ~0.1 ms a batch), never more than the pipe takes.  A helper
thread of the recorder sends a batch that has waited ``max_age_s`` (the loop stopped
recording) at a moment the real-time loop is quiet, a batch at a time.

The writer process (one per process that records, started at the first recorder and
kept for the next ones, so a run never waits for its start-up) owns the ``mcap``
Writer: it turns tuples into JSON messages with flat numeric fields (jsonschema schemas,
so Foxglove plots every field directly), writes zstd chunks of at most 64 KiB, flushes
the open chunk every 0.5 s, feeds the 3D scene tap and serves the Foxglove live view
(:class:`rpmctl.live.Live` is a handle on a server in that process).  It runs at normal
scheduling from its start (``posix_spawn``'s scheduler attribute: never a spawning
thread's SCHED_FIFO, not even for its start-up) at a niceness of ``WRITER_NICE``, ignores
SIGINT/SIGTERM (the parent's signal handling closes the recorder), and when its parent
dies, even by SIGKILL, it reads what is left in the pipe and finishes the file itself
(summary, chunk indexes, statistics): a hard kill loses only the records not yet sent,
at most ``max_age_s`` plus one batch.  ``close()`` always finishes the file, also on a
fault or a signal, and raises if the writer failed; a writer that died makes every later
record a drop.  No wait for the writer is unbounded: one alive but not reading (stopped,
stuck in I/O on a hung disk) is given up after ``stall_timeout_s`` without progress
(close(): also past the backlog's time at 1 MB/s), SIGKILLed (the next recorder gets a
new one) and reported: close() raises, naming it and what the incomplete log lost.
"""

from __future__ import annotations

import collections
import itertools
import json
import logging
import math
import os
import pickle
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import orjson
from mcap.writer import CompressionType, Writer

try:  # POSIX: the pipe's size (F_SETPIPE_SZ) and fill level (FIONREAD); imported here, not at a job's end
    import fcntl
    import termios
except ImportError:  # pragma: no cover - elsewhere the defaults stay
    fcntl = termios = None

from .scene import SCENE_TOPIC, TF_TOPIC, encode as encode_scene, schema as foxglove_schema

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1  # bump when a topic's fields change meaning; replay refuses newer ones
PROFILE = "rpmctl"


@dataclass(frozen=True)
class Topic:
    name: str
    schema: str
    fields: tuple[str, ...]
    units: dict
    integer_fields: tuple[str, ...] = ()
    description: str = ""


def _num(units: str) -> dict:
    return {"type": ["number", "null"], "description": units}


def _topic(name, schema, spec: Sequence[tuple[str, str]], description="", ints=()) -> Topic:
    fields = ("t",) + tuple(f for f, _ in spec)
    units = {"t": "s since the start of the run"} | {f: u for f, u in spec}
    return Topic(name, schema, fields, units, tuple(ints), description)


TOPICS: dict[str, Topic] = {t.name: t for t in (
    _topic("/joint_state", "rpmctl.JointState", [
        ("q1", "rad"), ("q2", "rad"), ("q3", "rad"),
        ("qd1", "rad/s"), ("qd2", "rad/s"), ("qd3", "rad/s"),
        ("counts1", "counts"), ("counts2", "counts"), ("counts3", "counts"),
        ("torque_actual1", "N*m"), ("torque_actual2", "N*m"), ("torque_actual3", "N*m"),
        ("statusword1", "CiA 402"), ("statusword2", "CiA 402"), ("statusword3", "CiA 402"),
        ("fresh", "bit i set: TPDO of drive i+1 arrived this cycle"),
        ("sample_time", "s: when this cycle's SYNC went out (the encoders' sampling instant) on the HAL's "
                        "clock, monotonic in real time, t in lockstep; the estimator differences it")],
        "encoder readings and drive feedback, as the HAL delivered them",
        ints=("counts1", "counts2", "counts3", "statusword1", "statusword2", "statusword3", "fresh")),
    _topic("/task_state", "rpmctl.TaskState", [
        ("x", "m"), ("y", "m"), ("vx", "m/s"), ("vy", "m/s"), ("margin", "singularity margin, 0..1")],
        "end-effector estimate: FK of all three encoders, S^+ of the joint rates"),
    _topic("/reference", "rpmctl.Reference", [
        ("x", "m"), ("y", "m"), ("vx", "m/s"), ("vy", "m/s"), ("ax", "m/s^2"), ("ay", "m/s^2"),
        ("phase", "index of the plan phase"), ("mode", "0 idle 1 hold 2 track 3 stopping 4 fault")],
        "desired end-effector motion", ints=("phase", "mode")),
    _topic("/command", "rpmctl.Command", [
        ("tau1", "N*m"), ("tau2", "N*m"), ("tau3", "N*m"), ("fx", "N"), ("fy", "N"),
        ("ex", "m"), ("ey", "m"), ("scale", "torque saturation scale, 1 = none"), ("saturated", "0/1")],
        "task-space PD output and the joint torques sent", ints=("saturated",)),
    _topic("/loop", "rpmctl.LoopStats", [
        ("cycle", "count"), ("lateness_us", "us"), ("compute_us", "us"), ("missed", "cumulative count"),
        ("dropped", "recorder drops, cumulative")], "timing of each cycle", ints=("cycle", "missed", "dropped")),
    _topic("/sim/truth", "rpmctl.SimTruth", [
        ("x", "m"), ("y", "m"), ("vx", "m/s"), ("vy", "m/s")], "the simulator's true end-effector state"),
    _topic("/calibration/sample", "rpmctl.CalibrationSample", [
        ("set", "0 calibration, 1 validation"), ("index", "sample number"), ("q1", "rad"), ("q2", "rad"), ("q3", "rad"),
        ("std1", "rad"), ("std2", "rad"), ("std3", "rad"), ("n", "readings averaged"),
        ("target_x", "m"), ("target_y", "m")], "averaged encoder readings at a calibration station",
        ints=("set", "index", "n")),
)}


def json_schema(topic: Topic) -> bytes:
    props = {}
    for f in topic.fields:
        if f in topic.integer_fields:
            props[f] = {"type": "integer", "description": topic.units[f]}
        else:
            props[f] = _num(topic.units[f])
    return json.dumps({"title": topic.schema, "description": topic.description, "type": "object",
                       "properties": props, "required": list(topic.fields)}).encode()


LOG_SCHEMA = foxglove_schema("Log")  # Foxglove's published JSON schema, as shipped in rpmctl/foxglove_schemas
EVENTS_TOPIC = "/events"
LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

# special "topics" of the pipe (strings: they go through pickle)
_METADATA = "\x00metadata"
_SCENE_PATH = "\x00scene_path"
SCENE_TOPICS = {SCENE_TOPIC: "foxglove.SceneUpdate", TF_TOPIC: "foxglove.FrameTransform"}


def live_schemas() -> dict[str, tuple[str, bytes]]:
    """Topic -> (schema name, JSON schema) of every channel a log (and the live view) carries."""
    out = {t.name: (t.schema, json_schema(t)) for t in TOPICS.values()}
    out[EVENTS_TOPIC] = ("foxglove.Log", LOG_SCHEMA)
    for topic, name in SCENE_TOPICS.items():
        out[topic] = (name, foxglove_schema(name.split(".")[1]))
    return out
WRITER_NICE = 5  # the writer yields to the simulator and the relay; the identification worker runs at 10
MAGIC = b"\x89MCAP0\r\n"
_FRAME = struct.Struct("<I")  # a frame on a session's pipe: length, then a pickle
_PIPE_BYTES = 1 << 20  # F_SETPIPE_SZ: about 2 s of a 1 kHz run's records (unprivileged maximum by default)
_F_SETPIPE_SZ = 1031
_MIN_WRITER_RATE = 1e6  # B/s of pickled records close() allows for at least (the writer: ~13 MB/s of CPU)
_BYTES_PER_RECORD = 64  # pickled (381 B a cycle of 6)
_SEND_BATCHES = 3  # batches a send pickles at most (one call's GIL hold: ~0.1 ms a batch); drains at 2x


# ================================================================== the writer's side
_MESSAGE = struct.Struct("<BQHIQQ")  # MCAP Message record: opcode 0x05, length, channel, sequence, log, publish


def _message_appender(writer: Writer):
    """``append(channel_id, ns, data)``: ``writer.add_message(channel_id, log_time=ns,
    data=data, publish_time=ns)`` in 2.4 us instead of 5.6 (measured), for the writer
    process's throughput (it bounds lockstep: there the loop waits for it).

    It does exactly what mcap 1.x's ``Writer.add_message`` does with chunking on: the
    Message record packed in one struct call (mcap builds a ``Message`` object and writes
    its fields one by one, then patches the length) into the open chunk, the chunk's
    message index and time range, the file's statistics, then the same chunk-size check.
    It reaches into the Writer's private state, so it checks that state's shape first and
    returns None (the caller uses ``add_message``) if this mcap differs; a test writes
    the same records both ways and requires byte-identical files.
    """
    from mcap._chunk_builder import ChunkBuilder
    from mcap.records import MessageIndex, Statistics

    cb = getattr(writer, "_Writer__chunk_builder", None)
    st = getattr(writer, "_Writer__statistics", None)
    limit = getattr(writer, "_Writer__chunk_size", None)
    finalize = getattr(writer, "_Writer__finalize_chunk", None)
    if not (isinstance(cb, ChunkBuilder) and isinstance(st, Statistics) and isinstance(limit, int) and callable(finalize)
            and all(hasattr(cb, a) for a in ("record_writer", "message_indices", "num_messages",
                                                 "message_start_time", "message_end_time"))):
        return None
    pack = _MESSAGE.pack
    counts = st.channel_message_counts
    indices = cb.message_indices

    def append(channel_id: int, ns: int, data: bytes) -> None:
        rw = cb.record_writer  # (its buffer is replaced at each chunk end: look it up each time)
        offset = rw.count
        rw.write(pack(0x05, 22 + len(data), channel_id, 0, ns, ns) + data)
        if cb.num_messages == 0 or ns < cb.message_start_time:
            cb.message_start_time = ns
        if ns > cb.message_end_time:
            cb.message_end_time = ns
        index = indices.get(channel_id)
        if not index:
            index = indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((ns, offset))
        cb.num_messages += 1
        if st.message_count == 0 or ns < st.message_start_time:
            st.message_start_time = ns
        if ns > st.message_end_time:
            st.message_end_time = ns
        counts[channel_id] += 1
        st.message_count += 1
        if rw.count > limit:
            finalize()

    return append


class _LogWriter:
    """One MCAP file written with the ``mcap`` library (in the writer process)."""

    def __init__(self, stream, cfg: dict, lives: dict):
        self._stream = stream
        self.start_ns = cfg["start_ns"]
        self._writer = Writer(stream, chunk_size=cfg["chunk_size"], compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._writer.start(profile=PROFILE, library=f"rpmctl {cfg['version']}")
        self._channels: dict[str, int] = {}
        for topic in TOPICS.values():
            sid = self._writer.register_schema(topic.schema, "jsonschema", json_schema(topic))
            self._channels[topic.name] = self._writer.register_channel(topic.name, "json", sid)
        sid = self._writer.register_schema("foxglove.Log", "jsonschema", LOG_SCHEMA)
        self._channels[EVENTS_TOPIC] = self._writer.register_channel(EVENTS_TOPIC, "json", sid)
        self._schemas = live_schemas()  # for the live view
        self.scene = cfg["scene"]
        self.live = lives.get(cfg["live"]) if cfg["live"] is not None else None
        if self.scene is not None:
            for topic, name in SCENE_TOPICS.items():
                data = foxglove_schema(name.split(".")[1])
                sid = self._writer.register_schema(name, "jsonschema", data)
                self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        for name, data in cfg["metadata"]:
            self._writer.add_metadata(name, data)
        for name, data, media in cfg["attachments"]:
            self._writer.add_attachment(self.start_ns, self.start_ns, name, media, data)
        self._writer.flush()
        self._fields = {name: topic.fields for name, topic in TOPICS.items()}
        self.written = 0
        self._add = (_message_appender(self._writer) if cfg.get("fast", True) else None) or self._library_add

    def _library_add(self, channel_id: int, ns: int, data: bytes) -> None:
        self._writer.add_message(channel_id, log_time=ns, data=data, publish_time=ns)

    def _encode(self, topic: str, t: float, values) -> bytes:
        if topic == EVENTS_TOPIC:
            level, message, name = values
            ns = self.start_ns + int(round(t * 1e9))
            return orjson.dumps({"timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                                 "level": level, "message": message, "name": name, "file": "", "line": 0})
        # orjson: NaN and infinities come out as null (JSON has neither); numpy scalars as numbers
        return orjson.dumps(dict(zip(self._fields[topic], (t,) + tuple(values))), option=orjson.OPT_SERIALIZE_NUMPY)

    def write(self, item) -> None:
        topic, t, values = item
        if topic is None:  # record_many(): (topic, values) pairs at one time
            for topic, v in values:
                self.write((topic, t, v))
            return
        if topic == _METADATA:
            self._writer.add_metadata(values[0], values[1])
            return
        if topic == _SCENE_PATH:
            if self.scene is not None:
                self.scene.set_path(values[0])
            return
        ns = self.start_ns + int(round(t * 1e9))
        data = self._encode(topic, t, values)
        self._add(self._channels[topic], ns, data)
        self.written += 1
        live = self.live
        if live is not None:
            name, schema = self._schemas[topic]
            live.publish(topic, ns, data, name, schema)
        if self.scene is not None:
            for stopic, st, msg in self.scene.feed(topic, t, values):
                sns = self.start_ns + int(round(st * 1e9))
                sdata = encode_scene(msg)
                self._add(self._channels[stopic], sns, sdata)
                self.written += 1
                if live is not None:
                    name, schema = self._schemas[stopic]
                    live.publish(stopic, sns, sdata, name, schema)

    def flush(self) -> None:
        self._writer.flush()

    def finish(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._stream.close()


class _Session:
    """One recorder's pipe in the writer process: frames in, one file out, a status back."""

    def __init__(self, data_fd: int, status_fd: int, file_fd: int, lives: dict, flush_interval_s: float = 0.5):
        self.fd = data_fd
        self._status_fd = status_fd
        self._file_fd = file_fd
        self._lives = lives
        self._buf = bytearray()
        self.log: Optional[_LogWriter] = None
        self.error: Optional[str] = None
        self.dropped = 0  # records this side could not write (after an error)
        self.done = False
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self._dirty = False

    def feed(self, data: bytes) -> None:
        buf = self._buf
        buf += data
        off = 0
        while len(buf) - off >= 4 and not self.done:
            (n,) = _FRAME.unpack_from(buf, off)
            if len(buf) - off - 4 < n:
                break
            obj = pickle.loads(buf[off + 4:off + 4 + n])
            off += 4 + n
            self._handle(obj)
        del buf[:off]

    def _handle(self, obj) -> None:
        if obj is None:  # the recorder's close()
            self.finish()
            return
        if isinstance(obj, dict):  # the first frame: the file's configuration
            self._flush_interval = obj["flush_interval_s"]
            stream = os.fdopen(self._file_fd, "wb")
            self._file_fd = None
            try:
                if stream.seekable():  # the parent wrote the magic to find a full disk at once
                    stream.seek(0)
                    try:
                        stream.truncate()
                    except OSError:  # a device
                        pass
                self.log = _LogWriter(stream, obj, self._lives)
            except BaseException as err:
                stream.close()
                self._fail(err)
            return
        if self.error is not None or self.log is None:
            self.dropped += len(obj)
            return
        write = self.log.write
        for k, item in enumerate(obj):
            try:
                write(item)
            except BaseException as err:
                self._fail(err)
                self.dropped += len(obj) - k
                return
        self._dirty = True

    def _fail(self, err: BaseException) -> None:
        if self.error is None:
            self.error = f"{type(err).__name__}: {err}" if not isinstance(err, OSError) else str(err)
            sys.stderr.write(f"rpmctl recorder: writing the log failed: {self.error}\n")

    def tick(self, now: float) -> None:
        """Flush the open chunk every ``flush_interval_s``: a SIGKILL of both processes loses less than that."""
        if self._dirty and self.log is not None and self.error is None and now - self._last_flush >= self._flush_interval:
            try:
                self.log.flush()
            except BaseException as err:
                self._fail(err)
            self._last_flush = now
            self._dirty = False

    def finish(self, why: Optional[str] = None) -> None:
        """Finish the file and report to the recorder's close() (``why``: the parent went away)."""
        if self.done:
            return
        self.done = True
        if self._file_fd is not None:  # never configured
            os.close(self._file_fd)
        if self.log is not None:
            try:
                self.log.finish()
            except BaseException as err:
                self._fail(err)
        elif self.error is None:
            self.error = why or "the recorder sent no configuration"
        status = pickle.dumps({"error": self.error, "written": self.log.written if self.log else 0,
                               "dropped": self.dropped})
        try:
            os.set_blocking(self._status_fd, True)
            os.write(self._status_fd, status)
        except OSError:  # nobody to tell
            pass
        os.close(self._status_fd)


def _lower_priority() -> None:
    """The writer's niceness.  Its normal scheduling is set by ``_spawn`` before the exec (so
    the start-up never runs at a spawning thread's SCHED_FIFO); set again here for a writer
    started some other way."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) < WRITER_NICE:
            os.setpriority(os.PRIO_PROCESS, 0, WRITER_NICE)
    except OSError:
        pass


def _service_main(ctl_fd: int, parent_pid: int) -> None:
    """The writer process: sessions (one per recorder) and live servers, until the parent goes."""
    import selectors

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)  # the parent closes its recorders on a signal; EOF ends us
    _lower_priority()
    ctl = socket.socket(fileno=ctl_fd)
    sel = selectors.DefaultSelector()
    sel.register(ctl, selectors.EVENT_READ, None)
    sessions: dict[int, _Session] = {}
    lives: dict[int, object] = {}
    parent_gone = False

    def close_session(s: _Session) -> None:
        sel.unregister(s.fd)
        os.close(s.fd)
        sessions.pop(s.fd, None)

    while not parent_gone:
        for key, _ in sel.select(0.2):
            s = key.data
            if s is None:
                try:
                    msg, fds, _, _ = socket.recv_fds(ctl, 1 << 16, 4)
                except OSError:
                    msg, fds = b"", []
                if not msg:
                    parent_gone = True
                    break
                try:
                    _control(pickle.loads(msg), fds, ctl, sessions, lives, sel)
                except Exception as err:  # one bad request never ends the other recorders' files
                    sys.stderr.write(f"rpmctl recorder: control request failed: {err!r}\n")
                continue
            try:
                data = os.read(s.fd, 1 << 20)
            except BlockingIOError:
                continue
            try:
                if data:
                    s.feed(data)
                else:
                    s.finish("the recorder's process ended without closing it")
            except Exception as err:  # a corrupt frame (the sender interrupted mid-write): this file only
                s._fail(err)
                s.finish()
            if s.done:
                close_session(s)
        if os.getppid() != parent_pid:  # reparented: the parent died (another process may hold the socket)
            parent_gone = True
        now = time.monotonic()
        for s in list(sessions.values()):
            s.tick(now)
    # the parent is gone: write what it managed to send, finish every file
    for s in list(sessions.values()):
        while not s.done:
            try:
                data = os.read(s.fd, 1 << 20)
            except BlockingIOError:
                break
            if not data:
                break
            try:
                s.feed(data)
            except Exception as err:
                s._fail(err)
                break
        s.finish("the recorder's process died; the log ends where its data did")
        close_session(s)
    for live in lives.values():
        live.close()


def _control(msg: tuple, fds: list, ctl, sessions: dict, lives: dict, sel) -> None:
    import selectors

    if msg[0] == "open":
        data_fd, status_fd, file_fd = fds
        os.set_blocking(data_fd, False)
        s = _Session(data_fd, status_fd, file_fd, lives)
        sessions[data_fd] = s
        sel.register(data_fd, selectors.EVENT_READ, s)
    elif msg[0] == "live":
        _, lid, host, port, name, backlog = msg
        from .live import LiveServer

        try:
            lives[lid] = srv = LiveServer(host, port, name=name, backlog=backlog)
            # every channel a log can carry, advertised before any client can connect: a channel
            # first created while a client is connecting was advertised to it and then refused
            # its subscription ("unknown channel"; seen once in about 15 daemon live-view runs)
            for topic, (sname, sdata) in live_schemas().items():
                srv.channel(topic, sname, sdata)
            reply = ("ok", lid, srv.port, None)
        except Exception as err:
            reply = ("error", lid, None, str(err))
        ctl.send(pickle.dumps(reply))
    elif msg[0] == "live_close":
        srv = lives.pop(msg[1], None)
        if srv is not None:
            srv.close()
        ctl.send(pickle.dumps(("ok", msg[1], None, None)))


# ================================================================== the loop's side
class _Child:
    """The writer process as ``subprocess.Popen`` shows a child (``pid``, ``poll()``, ``wait()``,
    ``kill()``), for one started with ``os.posix_spawn`` (Popen has no scheduler argument)."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode: Optional[int] = None
        self._lock = threading.Lock()  # one waitpid at a time: a pid is reaped once

    def _reap(self, flags: int) -> Optional[int]:
        with self._lock:
            if self.returncode is None:
                try:
                    pid, status = os.waitpid(self.pid, flags)
                except ChildProcessError:  # reaped elsewhere (a waitpid(-1) in this process)
                    pid, status = self.pid, 255 << 8
                if pid == self.pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
            return self.returncode

    def poll(self) -> Optional[int]:
        return self._reap(os.WNOHANG)

    def wait(self, timeout: Optional[float] = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        t0 = time.monotonic()
        while self.poll() is None:
            now = time.monotonic()
            if deadline is not None and now > deadline:
                raise subprocess.TimeoutExpired(f"writer process {self.pid}", timeout)
            time.sleep(0.01 if now - t0 < 1.0 else 0.1)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:  # (never a signal to a reaped pid: it may be someone else's now)
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _spawn(argv: list[str], keep_fd: int) -> _Child:
    """Start ``argv`` at normal scheduling from the start, whatever the calling thread runs at.

    ``posix_spawn``'s scheduler attribute sets SCHED_OTHER in the child before its exec, so the
    interpreter's start-up and imports (~0.25 s of CPU) never run at the caller's SCHED_FIFO
    (a Popen child would inherit it until ``_lower_priority()`` runs after those imports).
    Like Popen(close_fds=True, pass_fds=(keep_fd,)): stdin and stdout on /dev/null, stderr
    kept (the writer's errors go to the journal), every other inheritable descriptor closed
    in the child; an empty signal mask.  (vfork-like: no copy of the caller's pages, so no
    copy-on-write faults for a locked real-time process.)"""
    actions = [(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
               (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0)]
    try:
        fds = [int(name) for name in os.listdir("/proc/self/fd")]
    except OSError:  # no /proc: every descriptor number that may be open
        fds = range(3, min(os.sysconf("SC_OPEN_MAX"), 65536))
    for fd in fds:
        if fd > 2 and fd != keep_fd:
            try:
                if os.get_inheritable(fd):
                    actions.append((os.POSIX_SPAWN_CLOSE, fd))
            except OSError:  # closed since the listing (the listing's own descriptor among them)
                pass
    os.set_inheritable(keep_fd, True)
    pid = os.posix_spawn(argv[0], argv, os.environ, file_actions=actions, setsigmask=(),
                         scheduler=(os.SCHED_OTHER, os.sched_param(0)))
    return _Child(pid)


class WriterService:
    """The writer process of this process, with its control socket (sessions' pipes and the
    file go to it as file descriptors)."""

    def __init__(self):
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        code = f"from rpmctl.recorder import _service_main; _service_main({b.fileno()}, {os.getpid()})"
        try:
            self.proc = _spawn([sys.executable, "-c", code], b.fileno())
        finally:
            b.close()
        self.pid = os.getpid()
        self._ctl = a
        self._lock = threading.Lock()  # one control exchange at a time (never taken by record())
        self._ids = itertools.count(1)
        self.abandoned: Optional[str] = None  # why it was killed as stuck (then never used again)

    def alive(self) -> bool:
        return self.abandoned is None and self.proc.poll() is None

    def abandon(self, why: str) -> None:
        """Kill a writer that is stuck (SIGKILL: it ignores the others); ``writer_service()``
        then starts a new one.  Reaped by a thread (a writer stuck in I/O dies when it returns)."""
        if self.abandoned is not None:
            return
        self.abandoned = why
        log.error("recorder: killing the writer process (pid %d): %s", self.proc.pid, why)
        try:
            self.proc.kill()
        except OSError:
            pass
        threading.Thread(target=self.proc.wait, name="mcap-writer-reap", daemon=True).start()

    def describe_exit(self) -> str:
        if self.abandoned is not None:
            return f"the writer process (pid {self.proc.pid}) was killed: {self.abandoned}"
        rc = self.proc.poll()
        if rc is None:
            return "the writer process is alive"
        how = f"signal {-rc}" if rc < 0 else f"code {rc}"
        return f"the writer process (pid {self.proc.pid}) exited with {how}"

    def open_session(self, fds: list[int]) -> None:
        with self._lock:
            socket.send_fds(self._ctl, [pickle.dumps(("open",))], fds)

    def request(self, msg: tuple, timeout_s: float = 60.0) -> tuple:
        """A control exchange that the writer process answers (live servers)."""
        with self._lock:
            self._ctl.send(pickle.dumps(msg))
            deadline = time.monotonic() + timeout_s
            while True:
                r, _, _ = select.select([self._ctl], [], [], 0.1)
                if r:
                    data = self._ctl.recv(1 << 16)
                    if not data:
                        raise RuntimeError(self.describe_exit())
                    return pickle.loads(data)
                if not self.alive():
                    raise RuntimeError(self.describe_exit())
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the writer process did not answer in {timeout_s:.0f} s")

    def new_id(self) -> int:
        return next(self._ids)


_SERVICE: Optional[WriterService] = None
_SERVICE_LOCK = threading.Lock()


def writer_service() -> WriterService:
    """This process's writer process, started on first use (call it early to have it warm)."""
    global _SERVICE
    with _SERVICE_LOCK:
        s = _SERVICE
        if s is None or s.pid != os.getpid() or not s.alive():
            if s is not None and s.pid == os.getpid():
                log.warning("recorder: %s; starting a new one", s.describe_exit())
            s = _SERVICE = WriterService()
        return s


class Recorder:
    """One run, one MCAP file, written by the writer process."""

    def __init__(self, path: str | Path, *, metadata: dict[str, dict[str, str]] | None = None,
                 attachments: Sequence[tuple[str, bytes, str]] = (), start_ns: Optional[int] = None,
                 queue_size: int = 30_000, chunk_size: int = 64 * 1024, flush_interval_s: float = 0.5,
                 backpressure: bool = False, scene=None, live=None, batch: int = 120, max_age_s: float = 0.2,
                 stall_timeout_s: float = 5.0):
        """``scene``: a :class:`rpmctl.scene.SceneTap` fed the records in the writer process (the
        3D view in Foxglove); ``live``: a :class:`rpmctl.live.Live` server (in the same writer
        process) that gets every message as it is written (both optional, both off the loop's
        process).  ``batch``: records per send; ``max_age_s``: the longest a record waits here.

        ``queue_size``: the backlog kept here while the writer does not keep up, in records (a
        record_many() entry counts as a loop cycle's 6): the default is 5 s of a 1 kHz loop; beyond
        it records are dropped and counted (real time) or the producer waits (``backpressure``).
        However long the backlog, a call sends at most ``_SEND_BATCHES`` batches (see ``_send_locked``).

        ``stall_timeout_s``: the longest any wait for the writer (the first frame, lockstep's
        back-pressure, close()) lasts without progress before the writer is given up (killed;
        the log is reported incomplete; see ``close()``)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.start_ns = time.time_ns() if start_ns is None else start_ns
        self._q: collections.deque = collections.deque()
        self._cap = max(1, int(queue_size))
        self._cap_many = max(1, self._cap // 6)  # record_many(): entries of a cycle's 6 records
        self._batch = max(1, int(batch))
        self._batch_cycles = max(1, self._batch // 6)  # record_many(): entries of 6 records each
        self._age = max_age_s
        self.stall_timeout_s = stall_timeout_s
        self._flush_s = flush_interval_s
        self._waiting_for = "the run waited for it (lockstep back-pressure)"
        self._deadline_s = stall_timeout_s
        # lockstep runs are not real time: there the producer waits for the writer instead
        # of dropping (the writer may be slower than a loop running at many times real time)
        self.backpressure = backpressure
        self.waited_s = 0.0
        self.dropped = 0
        self._full_calls = 0  # appends to a full queue (a send is tried at every batch_cycles-th)
        self.written = 0  # messages in the file (the scene's included), known at close()
        self.sent = 0  # entries (a record, or a record_many() cycle) handed to the writer process
        self.scene = scene
        self.live = live
        md = {"schema_version": str(SCHEMA_VERSION), "rpmctl_version": _version(), "start_ns": str(self.start_ns)}
        metadata = dict(metadata or {})
        meta = [("rpmctl", md | metadata.pop("rpmctl", {}))]
        meta += [(name, {k: str(v) for k, v in data.items()}) for name, data in metadata.items()]
        svc = writer_service()
        lid = None
        if live is not None:
            if getattr(live, "service", None) is not svc and hasattr(live, "restart"):
                live.restart()  # its writer process ended (died, or killed as stuck): on the new one
            if getattr(live, "service", None) is svc:
                lid = live.lid
            else:
                log.warning("live view: its server is not in this process's writer process; not published")
        cfg = {"start_ns": self.start_ns, "chunk_size": chunk_size, "flush_interval_s": flush_interval_s,
               "version": _version(), "metadata": meta, "attachments": list(attachments), "scene": scene,
               "live": lid}
        first = pickle.dumps(cfg, protocol=5)  # before anything is opened: an unpicklable argument fails here
        stream = open(self.path, "wb")  # a bad path fails here, in the caller
        data_r = data_w = status_r = status_w = None
        try:
            if stream.seekable():
                stream.write(MAGIC)
                stream.flush()  # a full disk (or /dev/full) fails here, not at close()
            data_r, data_w = os.pipe()
            status_r, status_w = os.pipe()
            try:
                if fcntl is not None:
                    fcntl.fcntl(data_w, _F_SETPIPE_SZ, _PIPE_BYTES)
            except OSError:  # the default 64 KiB then
                pass
            try:
                svc.open_session([data_r, status_w, stream.fileno()])
            except OSError:
                if svc.alive():
                    raise
                log.warning("recorder: %s; starting a new one", svc.describe_exit())
                svc = writer_service()  # it died since the check above: once more with a new one
                if cfg["live"] is not None:
                    log.warning("live view: its server died with the writer process; not published")
                    cfg["live"] = None
                    first = pickle.dumps(cfg, protocol=5)
                svc.open_session([data_r, status_w, stream.fileno()])
        except BaseException:
            for fd in (data_w, status_r):
                if fd is not None:
                    os.close(fd)
            raise
        finally:
            stream.close()  # the writer process has its own descriptor
            for fd in (data_r, status_w):
                if fd is not None:
                    os.close(fd)
        os.set_blocking(data_w, False)
        self._svc = svc
        self._fd = data_w
        self._status_fd = status_r
        self._lock = threading.Lock()  # the pipe's writer; record() only ever tries it
        self._pending: Optional[memoryview] = None  # the part of a batch the pipe did not take yet
        self._pending_items: list = []  # the entries of that batch
        self._error: Optional[str] = None
        self._dead = False
        self._closed = False
        self._accepting = True  # neither closed nor dead: the one flag record() reads
        self._last_send = time.monotonic()
        self._waiting_for = "opening the log"
        self._write_out(_FRAME.pack(len(first)) + first, True)
        if self._svc.abandoned:  # stuck: no log (not a run without one)
            os.close(data_w)
            os.close(status_r)
            raise RuntimeError(f"MCAP recorder failed: {self._error}")
        self._waiting_for = "the run waited for it (lockstep back-pressure)"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ producer side
    def record(self, topic: str, t: float, values: tuple) -> None:
        """Non-blocking in real time.  ``values`` in the topic's field order, without ``t``."""
        q = self._q
        if self._accepting and len(q) < self._cap:
            q.append((topic, t, values))
            if not len(q) % self._batch:  # every batch; while the pipe is full, a retry per batch only
                self._send(self.backpressure)
        else:
            self._full((topic, t, values), 1, self._cap)

    def _full(self, entry: tuple, n: int, cap: int) -> None:
        """An append to a full queue (or to a closed or failed recorder): a drop of the ``n``
        records of ``entry``, or in lockstep a wait until the queue is half empty."""
        q = self._q
        if self.backpressure and self._accepting:
            t0 = time.perf_counter()
            while len(q) > cap // 2 and self._accepting:
                self._send(True)  # (another thread may hold the pipe now: then wait for it)
                time.sleep(0.001)
            self.waited_s += time.perf_counter() - t0
        if self._accepting and len(q) < cap:
            q.append(entry)
        else:
            self.dropped += n
            self._full_calls += 1
            if self._accepting and not self._full_calls % self._batch_cycles:
                self._send(False)  # the writer may be back: a bounded send now and then, as a batch would

    def record_many(self, t: float, items: tuple) -> None:
        """A cycle's records at one time ``t``: ``items`` is a tuple of ``(topic, values)``
        pairs, the same as ``record(topic, t, values)`` for each, in order, for one append
        (measured: 2.2-2.9 against 2.9-3.6 us per cycle of 6 records, the batch sends included).
        The tuple is sent as it is: do not change it afterwards."""
        q = self._q
        if self._accepting and len(q) < self._cap_many:
            q.append((None, t, items))
            if not len(q) % self._batch_cycles:
                self._send(self.backpressure)
        else:
            self._full((None, t, items), len(items), self._cap_many)

    def add_metadata(self, name: str, data: dict) -> None:
        """A metadata record written by the writer (e.g. a calibration result)."""
        self.record(_METADATA, 0.0, (name, {k: str(v) for k, v in data.items()}))

    def event(self, t: float, level: str, message: str, name: str = "rpmctl") -> None:
        self.record(EVENTS_TOPIC, t, (LEVELS.get(level, 2), message, name))

    def set_scene_path(self, points) -> None:
        """The path the 3D scene draws (m): sent with the next scene."""
        if self.scene is not None:
            self.record(_SCENE_PATH, 0.0, (tuple((float(x), float(y)) for x, y in points),))

    # ------------------------------------------------------------ to the writer process
    def _send(self, block: bool, batches: Optional[int] = _SEND_BATCHES) -> bool:
        """Send what is queued, at most ``batches`` batches.  Skips if another thread is sending
        (never waits for the lock); ``block``: wait until the pipe took what was sent (lockstep,
        close).  True when nothing is left here (or another thread is sending it)."""
        if not self._lock.acquire(False):
            return True
        try:
            return self._send_locked(block, batches)
        finally:
            self._lock.release()

    def _send_locked(self, block: bool, batches: Optional[int] = _SEND_BATCHES,
                     deadline: Optional[float] = None) -> bool:
        """The pipe is this thread's: what is pending first, then the queue, one frame (one
        pickle) per batch, at most ``batches`` of them (None: all), and none once the pipe is
        full.  True when the queue is empty and nothing is pending.

        The bound is for the calling thread's GIL: pickle holds it throughout (~5 us a cycle of
        records), so after a writer stall (a slow disk) a backlog of seconds sent in one call
        took the loop's thread for tens of ms (a stall fault).  A call now pickles at most
        ``_SEND_BATCHES`` batches (~20 cycles each, ~0.1 ms), and never more than one the pipe
        does not take: the rest waits here, and the loop's next batch sends the next ones
        (the backlog drains at ``_SEND_BATCHES - 1`` times the rate it grows)."""
        q = self._q
        if self._dead:  # the writer is gone: what is queued is lost (counted), a batch a call
            self.dropped += _records(q, len(q) if batches is None else batches * self._batch)
            return not q
        if self._pending is not None and not self._write_out(self._pending, block, deadline):
            return False
        pop = q.popleft
        k = 0
        while batches is None or k < batches:
            n = len(q)
            if not n:
                return True
            k += 1
            if n <= (self._batch_cycles if q[0][0] is None else self._batch):
                items = [pop() for _ in range(n)]  # a batch as record()/record_many() send it
            else:  # a backlog: one batch's worth of records, whatever mix of entries it holds
                items = []
                count = 0
                while q and count < self._batch:
                    e = pop()
                    items.append(e)
                    count += 1 if e[0] is not None else len(e[2])
            try:
                data = pickle.dumps(items, protocol=5)
            except Exception:  # a value pickle cannot take: drop those records, keep the rest
                good = [it for it in items if _picklable(it)]
                lost = _records(collections.deque(it for it in items if not _picklable(it)))
                self.dropped += lost
                log.error("recorder %s: %d records with values that cannot be pickled were dropped", self.path, lost)
                items = good
                data = pickle.dumps(items, protocol=5)
            self.sent += len(items)
            self._pending_items = items  # (its records are counted only if they are lost)
            self._last_send = time.monotonic()
            if not self._write_out(_FRAME.pack(len(data)) + data, block, deadline):
                return False  # the pipe is full (or the writer gone): the rest waits
        return not q

    def _write_out(self, buf, block: bool, deadline: Optional[float] = None) -> bool:
        """Write ``buf`` to the pipe; True when all of it went.  What is left waits in ``_pending``.

        ``block``: wait for the pipe, but never for a writer that takes nothing for
        ``stall_timeout_s`` (stopped, or stuck in I/O: a hung disk or NFS mount), nor past
        ``deadline`` (close()): that writer is given up (``_stuck``) and False returned."""
        mv = buf if isinstance(buf, memoryview) else memoryview(buf)
        stall_at = None
        while True:
            try:
                k = os.write(self._fd, mv)
            except BlockingIOError:
                k = 0
            except OSError as err:  # EPIPE: the writer process is gone
                self._die(err)
                return False
            mv = mv[k:]
            if not mv:
                self._pending = None
                return True
            if not block:
                self._pending = mv
                return False
            now = time.monotonic()
            if k or stall_at is None:  # it took something: the writer is reading
                stall_at = now + self.stall_timeout_s
            if now > stall_at or (deadline is not None and now > deadline):
                self._pending = mv
                self._stuck(now > stall_at)
                return False
            t0 = time.perf_counter()
            _, w, _ = select.select([], [self._fd], [], 0.05)
            if not w and not self._svc.alive():
                self._pending = mv
                self._die(None)
                return False
            self.waited_s += time.perf_counter() - t0

    def _pipe_bytes(self) -> int:
        """Bytes in this log's pipe that the writer has not read yet."""
        if fcntl is None:
            return 0
        try:
            return struct.unpack("i", fcntl.ioctl(self._fd, termios.FIONREAD, b"\0\0\0\0"))[0]
        except OSError:
            return 0

    def _file_size(self) -> int:
        try:
            return os.stat(self.path).st_size
        except OSError:
            return -1

    def _stuck(self, stalled: bool) -> None:
        """The writer is alive but does not read (or too slowly for close()'s deadline): give
        this log up, say what is lost, and SIGKILL the writer so that the next recorder of this
        process gets a new one (``writer_service()``; the other logs it wrote end with it)."""
        svc = self._svc
        queued = _records(self._q)  # (they will never be sent)
        pending = _records(collections.deque(self._pending_items)) if self._pending is not None else 0
        self._pending = None
        inpipe = self._pipe_bytes()
        self.dropped += queued + pending
        how = (f"took nothing from this log's pipe for {self.stall_timeout_s:g} s" if stalled else
               f"was still not done after {self._deadline_s:.1f} s")
        svc.abandon(f"it {how} while {self._waiting_for}")
        self._dead = True
        self._accepting = False
        self._error = (
            f"the writer process (pid {svc.proc.pid}) {how} while {self._waiting_for} (stopped, or stuck in "
            f"I/O: a hung disk or NFS mount?); it was killed (SIGKILL) and the next recorder starts a new one. "
            f"The log {self.path} is incomplete: no summary (readable up to the writer's last flush, "
            f"{self._flush_s:g} s at most before it stopped); lost: {queued + pending} records never sent "
            f"(counted as dropped) and {inpipe / 1024:.0f} KiB of records it had not read from its pipe")
        log.error("recorder %s: %s", self.path, self._error)

    def _die(self, err) -> None:
        if self._dead:
            return
        self._dead = True
        self._accepting = False
        if self._pending is not None:
            self.dropped += _records(collections.deque(self._pending_items))
            self._pending = None
        why = self._svc.describe_exit() if not self._svc.alive() else "the writer process closed this log's pipe"
        self._error = why if err is None else f"{why} ({err})"
        log.error("recorder %s: %s; every later record is dropped", self.path, self._error)

    def _run(self) -> None:
        """Send records that waited ``max_age_s`` (the loop stopped recording, or records only
        come from other threads), at a moment the real-time loop is quiet; notice a dead writer."""
        from .runner import loop_is_quiet, off_cycle_delay

        while not self._stop.wait(off_cycle_delay(self._age / 2)):
            age = time.monotonic() - self._last_send
            if (self._q or self._pending is not None) and age >= self._age and \
                    (loop_is_quiet() or age >= 3 * self._age):
                # a batch at a time (each pickle holds the GIL ~0.1 ms), the GIL free between
                # them, until the queue is empty or the pipe full (then at the next wake-up)
                while not self._send(False, 1) and self._pending is None and not self._stop.is_set():
                    time.sleep(0.0005)
            if not self._dead and not self._svc.alive():
                self._die(None)

    # ------------------------------------------------------------ end
    def close(self) -> None:
        """Send the rest, let the writer process finish the file (summary, chunk indexes,
        statistics), wait for it.  Raises if the writer failed.  Idempotent.

        Never a hang: it gives up on a writer that makes no progress (takes nothing from the
        pipe, writes nothing to the file) for ``stall_timeout_s``, or that is not done after
        ``stall_timeout_s`` plus the backlog at 1 MB/s (~1/13 of the writer's measured rate);
        it then kills that writer and raises, naming it and what the incomplete log lost."""
        if self._closed:
            return
        self._closed = True
        self._accepting = False
        self._stop.set()
        self._thread.join()
        self._waiting_for = "closing the log"
        status = None
        try:
            # wait for a send in progress in another thread (bounded: a sender interrupted by
            # an exception between acquire and try would hold it for ever)
            locked = self._lock.acquire(timeout=self.stall_timeout_s + 1.0)
            try:
                backlog = self._pipe_bytes() + (len(self._pending) if self._pending is not None else 0) + \
                    _BYTES_PER_RECORD * sum(1 if e[0] is not None else len(e[2]) for e in self._q)
                self._deadline_s = self.stall_timeout_s + backlog / _MIN_WRITER_RATE
                deadline = time.monotonic() + self._deadline_s
                ok = self._send_locked(True, None, deadline) and not self._dead and \
                    self._write_out(_FRAME.pack(len(_END)) + _END, True, deadline)
            finally:
                if locked:
                    self._lock.release()
            if not self._svc.abandoned:
                status = self._read_status(deadline)  # also after an EPIPE: the writer may have said why
        finally:
            os.close(self._fd)
            os.close(self._status_fd)
        if status is not None:
            self.written = status["written"]
            self.dropped += status["dropped"]
            if status["error"]:
                self._error = status["error"]
            elif not ok and self._error is None:
                self._error = "the writer process ended this log early"
        elif self._error is None:
            self._error = self._svc.describe_exit()
        if self._error is not None:
            raise RuntimeError(f"MCAP recorder failed: {self._error}")

    def _read_status(self, deadline: float) -> Optional[dict]:
        """The writer's report on this log, once it finished the file; None if it died or is
        stuck (no progress: neither its pipe drains nor the file grows, for ``stall_timeout_s``)."""
        chunks = []
        seen = (self._pipe_bytes(), self._file_size())
        stall_at = time.monotonic() + self.stall_timeout_s
        while True:
            r, _, _ = select.select([self._status_fd], [], [], 0.1)
            if r:
                data = os.read(self._status_fd, 1 << 16)
                if not data:
                    break
                chunks.append(data)
                continue
            if not self._svc.alive():
                self._die(None)
                return None
            now = time.monotonic()
            progress = (self._pipe_bytes(), self._file_size())
            if progress != seen:
                seen = progress
                stall_at = now + self.stall_timeout_s
            if now > stall_at or now > deadline:
                self._stuck(now > stall_at)
                return None
        return pickle.loads(b"".join(chunks)) if chunks else None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_END = pickle.dumps(None)


def _records(q: collections.deque, limit: Optional[int] = None) -> int:
    """Pop up to ``limit`` entries (None: all) of ``q``; the number of records they held."""
    n = 0
    pop = q.popleft
    for _ in range(len(q) if limit is None else min(limit, len(q))):
        e = pop()
        n += 1 if e[0] is not None else len(e[2])
    return n


def _picklable(item) -> bool:
    try:
        pickle.dumps(item, protocol=5)
        return True
    except Exception:
        return False


def _version() -> str:
    from . import __version__

    return __version__
