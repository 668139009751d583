"""MCAP recording that never blocks the loop.

``record()`` is a non-blocking append of a tuple to a bounded deque (a full one counts a
drop; a deque append takes no lock, so the loop never waits for the writer: a
``queue.Queue`` made the loop convoy behind the writer thread's mutex); a writer thread owns the ``mcap`` Writer, turns tuples into JSON messages with
flat numeric fields (jsonschema schemas, so Foxglove plots every field directly),
writes zstd chunks of at most 64 KiB and flushes the open chunk every 0.5 s, so a hard
kill loses less than a second (the flush interval plus the writer's lag).  ``close()`` always finishes the file (summary,
chunk indexes, statistics), also on a fault or a signal.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import orjson
from mcap.writer import CompressionType, Writer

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
        ("fresh", "bit i set: TPDO of drive i+1 arrived this cycle")],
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

MAX_DEFER_S = 0.005  # the writer yields to a real-time loop, never longer than this per record
_STOP = object()
_METADATA = object()
_SCENE_PATH = object()
SCENE_TOPICS = {SCENE_TOPIC: "foxglove.SceneUpdate", TF_TOPIC: "foxglove.FrameTransform"}


class Recorder:
    """One run, one MCAP file."""

    def __init__(self, path: str | Path, *, metadata: dict[str, dict[str, str]] | None = None,
                 attachments: Sequence[tuple[str, bytes, str]] = (), start_ns: Optional[int] = None,
                 queue_size: int = 200_000, chunk_size: int = 64 * 1024, flush_interval_s: float = 0.5,
                 backpressure: bool = False, scene=None, live=None):
        """``scene``: a :class:`rpmctl.scene.SceneTap` fed the records on the writer thread (the
        3D view in Foxglove); ``live``: a :class:`rpmctl.live.Live` server that gets every
        message as it is written (both optional, both off the loop's thread)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.start_ns = time.time_ns() if start_ns is None else start_ns
        self._q: collections.deque = collections.deque()
        self._cap = queue_size
        # lockstep runs are not real time: there the producer waits for the writer instead
        # of dropping (the writer is slower than a loop running at many times real time)
        self.backpressure = backpressure
        self.waited_s = 0.0
        self.dropped = 0
        self.written = 0
        self._flush_interval = flush_interval_s
        self._stream = open(self.path, "wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._writer.start(profile=PROFILE, library=f"rpmctl {_version()}")
        self._channels: dict[str, int] = {}
        for topic in TOPICS.values():
            sid = self._writer.register_schema(topic.schema, "jsonschema", json_schema(topic))
            self._channels[topic.name] = self._writer.register_channel(topic.name, "json", sid)
        sid = self._writer.register_schema("foxglove.Log", "jsonschema", LOG_SCHEMA)
        self._channels[EVENTS_TOPIC] = self._writer.register_channel(EVENTS_TOPIC, "json", sid)
        self._schemas = {t.name: (t.schema, json_schema(t)) for t in TOPICS.values()}
        self._schemas[EVENTS_TOPIC] = ("foxglove.Log", LOG_SCHEMA)
        self.scene = scene
        self.live = live
        if scene is not None:
            for topic, name in SCENE_TOPICS.items():
                data = foxglove_schema(name.split(".")[1])
                sid = self._writer.register_schema(name, "jsonschema", data)
                self._channels[topic] = self._writer.register_channel(topic, "json", sid)
                self._schemas[topic] = (name, data)
        metadata = dict(metadata or {})
        md = {"schema_version": str(SCHEMA_VERSION), "rpmctl_version": _version(), "start_ns": str(self.start_ns)}
        self._writer.add_metadata("rpmctl", md | metadata.pop("rpmctl", {}))
        for name, data in metadata.items():
            self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})
        for name, data, media in attachments:
            self._writer.add_attachment(self.start_ns, self.start_ns, name, media, data)
        self._writer.flush()
        self._closed = False
        self._wake = threading.Event()
        self._fields = {name: topic.fields for name, topic in TOPICS.items()}
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ producer side
    def record(self, topic: str, t: float, values: tuple) -> None:
        """Non-blocking.  ``values`` in the topic's field order, without ``t``."""
        q = self._q
        if len(q) >= self._cap and self.backpressure and not self._closed:
            t0 = time.perf_counter()
            while len(q) > self._cap // 2 and self._thread.is_alive():
                time.sleep(0.001)
            self.waited_s += time.perf_counter() - t0
        if len(q) < self._cap and not self._closed:
            q.append((topic, t, values))
        else:
            self.dropped += 1

    def add_metadata(self, name: str, data: dict) -> None:
        """A metadata record written by the writer thread (e.g. a calibration result)."""
        self.record(_METADATA, 0.0, (name, {k: str(v) for k, v in data.items()}))

    def event(self, t: float, level: str, message: str, name: str = "rpmctl") -> None:
        self.record(EVENTS_TOPIC, t, (LEVELS.get(level, 2), message, name))

    def set_scene_path(self, points) -> None:
        """The path the 3D scene draws (m): sent with the next scene."""
        if self.scene is not None:
            self.record(_SCENE_PATH, 0.0, (tuple((float(x), float(y)) for x, y in points),))

    # ------------------------------------------------------------ writer thread
    def _encode(self, topic: str, t: float, values) -> bytes:
        if topic == EVENTS_TOPIC:
            level, message, name = values
            ns = self.start_ns + int(round(t * 1e9))
            return orjson.dumps({"timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                                 "level": level, "message": message, "name": name, "file": "", "line": 0})
        # orjson: NaN and infinities come out as null (JSON has neither); numpy scalars as numbers
        return orjson.dumps(dict(zip(self._fields[topic], (t,) + tuple(values))), option=orjson.OPT_SERIALIZE_NUMPY)

    def _write(self, item) -> None:
        topic, t, values = item
        if topic is _METADATA:
            self._writer.add_metadata(values[0], values[1])
            return
        if topic is _SCENE_PATH:
            self.scene.set_path(values[0])
            return
        ns = self.start_ns + int(round(t * 1e9))
        data = self._encode(topic, t, values)
        self._writer.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns)
        self.written += 1
        live = self.live
        if live is not None:
            name, schema = self._schemas[topic]
            live.publish(topic, ns, data, name, schema)
        if self.scene is not None:
            for stopic, st, msg in self.scene.feed(topic, t, values):
                sns = self.start_ns + int(round(st * 1e9))
                sdata = encode_scene(msg)
                self._writer.add_message(self._channels[stopic], log_time=sns, data=sdata, publish_time=sns)
                self.written += 1
                if live is not None:
                    name, schema = self._schemas[stopic]
                    live.publish(stopic, sns, sdata, name, schema)

    def _run(self) -> None:
        """Write what the loop queued.  In a real-time run the writer keeps off the GIL while
        the loop steps or is about to wake (``runner.loop_is_quiet``): measured at 1 kHz,
        lateness p99 188 us instead of 414-494 us with the writer competing; it never defers
        a record longer than ``MAX_DEFER_S`` (a stuck loop cannot starve the log)."""
        from .runner import loop_is_quiet

        last_flush = time.monotonic()
        q = self._q
        deferred_since = None
        try:
            while True:
                n = 0
                while q and n < 5000:
                    if not loop_is_quiet():
                        now_d = time.monotonic()
                        deferred_since = deferred_since or now_d
                        if now_d - deferred_since < MAX_DEFER_S:
                            time.sleep(50e-6)  # releases the GIL to the loop
                            continue
                    deferred_since = None
                    item = q.popleft()
                    if item is _STOP:
                        return
                    self._write(item)
                    n += 1
                now = time.monotonic()
                if now - last_flush >= self._flush_interval and (loop_is_quiet(1000.0) or
                                                                 now - last_flush >= 1.5 * self._flush_interval):
                    self._writer.flush()
                    last_flush = now
                if not q:
                    self._wake.wait(0.005)  # poll: the producer never signals (that would cost it a lock)
        except BaseException as err:  # the loop must learn of it at close()
            self._error = err
            log.exception("recorder thread failed")

    # ------------------------------------------------------------ end
    def close(self) -> None:
        """Finish the file: drain the queue, write the summary and indexes.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._q.append(_STOP)
        self._wake.set()
        self._thread.join()
        try:
            self._writer.finish()
        finally:
            self._stream.close()
        if self._error is not None:
            raise RuntimeError(f"MCAP recorder failed: {self._error}") from self._error

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _version() -> str:
    from . import __version__

    return __version__
