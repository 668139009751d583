"""The robot as Foxglove draws it: ``foxglove.SceneUpdate`` and ``foxglove.FrameTransform``
messages (JSON, to Foxglove's published JSON schemas, shipped in
``rpmctl/foxglove_schemas/``), built from what the loop already records.

:class:`SceneTap` is fed the recorder's records (``/joint_state``, ``/task_state``,
``/reference``, ``/sim/truth``) in the recorder's writer process, never in the loop's, and
returns at most ``rate_hz`` scenes a second, so the 3D panel costs the loop nothing:

* ``robot``: the linkage as the controller sees it: the base points A_i, the active links
  A_i-B_i from the encoders (with the profile's geometry and encoder bias) and the passive
  links B_i-O to the end-effector from forward kinematics of all three encoders;
* ``true``: on the simulator, the linkage of the simulated build at the true end-effector
  point (inverse kinematics with the build's geometry), drawn beside the nominal one;
* ``reference``: the reference point; ``path``: the plan's path as a line strip.

Everything is in metres in the frame ``rpmctl_base`` (the robot's own X-Y plane, z = 0),
published as a child of ``world`` by one ``foxglove.FrameTransform``.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import orjson

from . import kinematics as K

SCHEMA_DIR = Path(__file__).resolve().parent / "foxglove_schemas"
SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
FRAME = "rpmctl_base"
WORLD = "world"

IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
ORIGIN = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": IDENTITY}
COLOURS = {
    "base": {"r": 0.3, "g": 0.3, "b": 0.3, "a": 1.0},
    "active": {"r": 0.12, "g": 0.47, "b": 0.71, "a": 1.0},
    "passive": {"r": 0.55, "g": 0.75, "b": 0.9, "a": 1.0},
    "ee": {"r": 0.12, "g": 0.47, "b": 0.71, "a": 1.0},
    "true": {"r": 1.0, "g": 0.5, "b": 0.05, "a": 0.8},
    "reference": {"r": 0.17, "g": 0.63, "b": 0.17, "a": 1.0},
    "path": {"r": 0.17, "g": 0.63, "b": 0.17, "a": 0.5},
}


@lru_cache(maxsize=None)
def schema(name: str) -> bytes:
    """Foxglove's published JSON schema for ``foxglove.<name>`` (SceneUpdate, FrameTransform, Log)."""
    return (SCHEMA_DIR / f"{name}.json").read_bytes()


def stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def _p(x: float, y: float) -> dict:
    return {"x": float(x), "y": float(y), "z": 0.0}


def _pose(x: float, y: float) -> dict:
    return {"position": _p(x, y), "orientation": IDENTITY}


def _line(points: Sequence[tuple[float, float]], colour: dict, thickness: float, kind: int = 2) -> dict:
    """A line primitive: ``kind`` 0 strip, 1 loop, 2 list (pairs)."""
    return {"type": kind, "pose": ORIGIN, "thickness": thickness, "scale_invariant": False,
            "points": [_p(x, y) for x, y in points], "color": colour, "colors": [], "indices": []}


def _sphere(x: float, y: float, d: float, colour: dict) -> dict:
    return {"pose": _pose(x, y), "size": {"x": d, "y": d, "z": d}, "color": colour}


def _entity(t_ns: int, eid: str, *, lines=(), spheres=(), texts=(), metadata=()) -> dict:
    return {"timestamp": stamp(t_ns), "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": True, "metadata": [{"key": k, "value": v} for k, v in metadata],
            "arrows": [], "cubes": [], "spheres": list(spheres), "cylinders": [], "lines": list(lines),
            "triangles": [], "texts": list(texts), "models": []}


def _text(x: float, y: float, text: str, colour: dict) -> dict:
    return {"pose": _pose(x, y), "billboard": True, "font_size": 12.0, "scale_invariant": True, "color": colour,
            "text": text}


def frame_transform(t_ns: int) -> dict:
    """``world`` -> ``rpmctl_base``: the robot's plane is the world's X-Y plane."""
    return {"timestamp": stamp(t_ns), "parent_frame_id": WORLD, "child_frame_id": FRAME,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": IDENTITY}


def linkage(g: K.Geometry, q, O) -> tuple[np.ndarray, np.ndarray]:
    """Base points A (3, 2) and passive joints B (3, 2) for encoder readings ``q``."""
    return np.asarray(g.base, float), K.active_points(g, np.asarray(q, float))


def linkage_entity(t_ns: int, eid: str, g: K.Geometry, q, O, *, colours=None, label: str = "") -> dict:
    A, B = linkage(g, q, O)
    c = colours or COLOURS
    ox, oy = float(O[0]), float(O[1])
    active = _line([tuple(p) for i in range(3) for p in (A[i], B[i])], c["active"], 0.008)
    passive = _line([tuple(p) for i in range(3) for p in (B[i], (ox, oy))], c["passive"], 0.005)
    spheres = [_sphere(*A[i], 0.02, c["base"]) for i in range(3)]
    spheres += [_sphere(*B[i], 0.012, c["active"]) for i in range(3)]
    spheres.append(_sphere(ox, oy, 0.014, c["ee"]))
    md = [("O_mm", f"{ox * 1e3:.3f}, {oy * 1e3:.3f}")] + [(f"q{i + 1}_rad", f"{float(q[i]):.6f}") for i in range(3)]
    texts = [_text(ox, oy + 0.02, label, c["ee"])] if label else []
    return _entity(t_ns, eid, lines=[active, passive], spheres=spheres, texts=texts, metadata=md)


class SceneTap:
    """Turns the recorder's records into scenes, at most ``rate_hz`` a second of log time.

    ``feed(topic, t, values)`` takes the tuples the loop records (the layout of
    :data:`rpmctl.recorder.TOPICS`, ``t`` in s since the start of the run) and returns
    ``[(topic, t, message dict), ...]`` to write; the first scene also carries the path
    and is preceded by the frame transform (repeated every ``tf_every_s``).
    """

    def __init__(self, geometry: K.Geometry, *, true_geometry: Optional[K.Geometry] = None,
                 path_points: Optional[Sequence[tuple[float, float]]] = None, start_ns: int = 0,
                 rate_hz: float = 30.0, tf_every_s: float = 1.0):
        self.g = geometry
        self.true_g = true_geometry
        self.path = list(path_points or [])
        self.start_ns = int(start_ns)
        self.period = 1.0 / rate_hz
        self.tf_every = tf_every_s
        self._next = -math.inf
        self._next_tf = -math.inf
        self._q = None
        self._O = None
        self._ref = None
        self._truth = None
        self._path_sent = False
        self.scenes = 0

    def set_path(self, points: Sequence[tuple[float, float]]) -> None:
        self.path = list(points)
        self._path_sent = False

    def _ns(self, t: float) -> int:
        return self.start_ns + int(round(t * 1e9))

    def feed(self, topic: str, t: float, values) -> list:
        if topic == "/joint_state":
            self._q = (values[0], values[1], values[2])
            return []
        if topic == "/reference":
            self._ref = (values[0], values[1])
            return []
        if topic == "/sim/truth":
            self._truth = (values[0], values[1])
            return []
        if topic != "/task_state" or self._q is None:
            return []
        self._O = (values[0], values[1])
        if t < self._next or not (math.isfinite(self._O[0]) and math.isfinite(self._O[1])):
            return []
        self._next = t + self.period
        out = []
        if t >= self._next_tf:
            self._next_tf = t + self.tf_every
            out.append((TF_TOPIC, t, frame_transform(self._ns(t))))
        out.append((SCENE_TOPIC, t, self.scene(t)))
        self.scenes += 1
        return out

    def scene(self, t: float) -> dict:
        ns = self._ns(t)
        ents = [linkage_entity(ns, "robot", self.g, self._q, self._O, label="measured (profile)")]
        if self._truth is not None and self.true_g is not None:
            try:
                qt = K.inverse(self.true_g, np.array(self._truth))
                ents.append(linkage_entity(ns, "true", self.true_g, qt, self._truth,
                                           colours={**COLOURS, "active": COLOURS["true"], "passive": COLOURS["true"],
                                                    "ee": COLOURS["true"]}, label="true (simulator)"))
            except K.KinematicsError:
                pass
        if self._ref is not None:
            ents.append(_entity(ns, "reference", spheres=[_sphere(self._ref[0], self._ref[1], 0.01,
                                                                  COLOURS["reference"])]))
        if self.path and not self._path_sent:
            self._path_sent = True
            ents.append(_entity(ns, "path", lines=[_line(self.path, COLOURS["path"], 0.003, kind=0)]))
        return {"deletions": [], "entities": ents}


def encode(message: dict) -> bytes:
    """Compact JSON; orjson: the same JSON as ``json.dumps(separators=(",", ":"))`` for these
    dicts of floats and strings, 16 us a scene against 255 us (measured), and non-finite
    numbers come out as null (json.dumps would write NaN, which JSON does not have)."""
    return orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY)
