"""The 3D scene: messages that validate against Foxglove's published JSON schemas (issue 16)."""

import json
import math

import jsonschema
import numpy as np
import pytest

from rpmctl import kinematics as K
from rpmctl.scene import SCENE_TOPIC, TF_TOPIC, SceneTap, frame_transform, schema


@pytest.fixture(scope="module")
def validators():
    return {name: jsonschema.Draft202012Validator(json.loads(schema(name)))
            for name in ("SceneUpdate", "FrameTransform", "Log")}


def _records(g, O, t):
    q = K.inverse(g, np.array(O))
    return [("/joint_state", t, tuple(q) + (0.0,) * 13), ("/reference", t, (O[0], O[1], 0, 0, 0, 0, 2, 2)),
            ("/sim/truth", t, (O[0] + 0.001, O[1] - 0.001, 0.0, 0.0)), ("/task_state", t, (O[0], O[1], 0, 0, 0.5))]


def test_scene_and_transform_validate_and_are_rate_limited(validators):
    g = K.Geometry.from_mm([[0, 250], [433, 0], [433, 500]], [244] * 3, [244] * 3)
    gt = K.Geometry.from_mm([[0, 250], [433, 2.1571], [436.5436, 500.4123]], [243.4827, 243.5634, 242.3579],
                            [243.8194, 243.9168, 246.7952], [2.2215e-3, 1.2223e-3, 2.7343e-3])  # Table I
    tap = SceneTap(g, true_geometry=gt, path_points=[(0.22, 0.19), (0.35, 0.29)], start_ns=1_700_000_000_000_000_000)
    out = []
    for k in range(1000):  # 1 s at 1 kHz
        t = k * 1e-3
        O = (0.22 + 0.13 * t, 0.19 + 0.10 * t)
        for topic, tt, values in _records(g, O, t):
            out += tap.feed(topic, tt, values)
    scenes = [m for topic, _, m in out if topic == SCENE_TOPIC]
    tfs = [m for topic, _, m in out if topic == TF_TOPIC]
    assert 29 <= len(scenes) <= 31, len(scenes)
    assert len(tfs) == 1
    for m in scenes:
        validators["SceneUpdate"].validate(m)
    for m in tfs:
        validators["FrameTransform"].validate(m)
    first = {e["id"]: e for e in scenes[0]["entities"]}
    assert set(first) == {"robot", "true", "reference", "path"}
    assert "path" not in {e["id"] for e in scenes[1]["entities"]}
    robot = first["robot"]
    # the passive links end at the measured end-effector point, the active ones start at the bases
    pts = robot["lines"][1]["points"]
    assert all(math.isclose(p["x"], 0.22, abs_tol=1e-9) for p in pts[1::2])
    assert {(round(p["x"], 6), round(p["y"], 6)) for p in robot["lines"][0]["points"][0::2]} == \
        {(0.0, 0.25), (0.433, 0.0), (0.433, 0.5)}
    # the true linkage ends at the simulator's point
    tp = first["true"]["lines"][1]["points"]
    assert math.isclose(tp[1]["x"], 0.221, abs_tol=1e-9)


def test_frame_transform_schema_rejects_a_broken_message(validators):
    m = frame_transform(5)
    validators["FrameTransform"].validate(m)
    del m["rotation"]
    with pytest.raises(jsonschema.ValidationError):
        validators["FrameTransform"].validate(m)


def test_shipped_layout_is_current_and_names_recorded_fields():
    from rpmctl.layout import PLOTTED, SHIPPED, render
    from rpmctl.recorder import TOPICS

    assert SHIPPED.read_text() == render(), "run: python -m rpmctl.layout"
    text = SHIPPED.read_text()
    for pairs in PLOTTED.values():
        for topic, field in pairs:
            assert field in TOPICS[topic].fields, (topic, field)
            assert f"{topic}.{field}" in text
    assert '"/scene"' in text and '"/events"' in text


def test_a_track_log_carries_the_scene_and_every_foxglove_message_validates(tmp_path, validators):
    from mcap.reader import make_reader

    from rpmctl.cli import main

    out = tmp_path / "line.mcap"
    assert main(["track", "line", "--standalone", "--output", str(out)]) == 0
    counts = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        for sch, ch, msg in reader.iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            if sch.name.startswith("foxglove."):
                assert sch.encoding == "jsonschema" and json.loads(sch.data)["title"] == sch.name
                validators[sch.name.split(".")[1]].validate(json.loads(msg.data))
    loop_s = counts["/loop"] / 1000.0  # 1 kHz profile
    assert 25 * loop_s <= counts["/scene"] <= 31 * loop_s + 1, counts  # 30 Hz of log time
    assert counts["/tf"] >= 1 and counts["/events"] >= 3
