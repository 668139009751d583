"""The Foxglove layout rpmctl ships (``profiles/foxglove/rpmctl-layout.json``), built with
Foxglove's own layout types (``foxglove.layouts`` in foxglove-sdk), so that the file is
what Foxglove reads and the topics and fields it names are the recorder's.

Panels: the 3D scene (``/scene`` in the frame ``rpmctl_base``: the measured and the true
linkage, the reference and the path), the X and Y tracking errors (the paper's Fig. 4,
``/command.ex`` / ``.ey``), the reference against the measured pose, the loop's lateness
and compute time, the three drives' CiA 402 statuswords as state transitions, and the
event log (``/events``).

``python -m rpmctl.layout`` rewrites the shipped file; a test checks it is up to date.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from rpmctl_profiles import PROFILES_DIR

from .scene import FRAME, SCENE_TOPIC

SHIPPED = PROFILES_DIR / "foxglove" / "rpmctl-layout.json"

# the (topic, field) pairs the layout plots: the test checks each against rpmctl.recorder.TOPICS
PLOTTED = {
    "errors": [("/command", "ex"), ("/command", "ey")],
    "pose": [("/reference", "x"), ("/task_state", "x"), ("/reference", "y"), ("/task_state", "y")],
    "timing": [("/loop", "lateness_us"), ("/loop", "compute_us")],
    "drives": [("/joint_state", "statusword1"), ("/joint_state", "statusword2"), ("/joint_state", "statusword3")],
}


def status_states() -> list[tuple[int, str]]:
    """Statusword -> CiA 402 state name, for the values a drive shows with only the state bits,
    voltage enabled and remote set (other bits, e.g. target reached, show as numbers)."""
    from rpmctl_hal import cia402

    return [(cia402.encode_status(st), st.value) for st in cia402.State]


def build():
    import foxglove.layouts as fl

    def series(topic, field, label, colour=None, style=None):
        return fl.PlotSeries(value=f"{topic}.{field}", label=label, color=colour, line_style=style,
                             timestamp_method="logTime")

    scene = fl.ThreeDeePanel(title="robot (measured blue, true orange, reference green)", config=fl.ThreeDeeConfig(
        follow_tf=FRAME, topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    errors = fl.PlotPanel(title="tracking error, reference - measured (m): the paper's Fig. 4", config=fl.PlotConfig(
        paths=[series("/command", "ex", "X error (m)", "#1f77b4"), series("/command", "ey", "Y error (m)", "#ff7f0e")],
        show_legend=True, legend_display="top"))
    pose = fl.PlotPanel(title="end-effector: reference and measured (m)", config=fl.PlotConfig(
        paths=[series("/reference", "x", "reference x", "#2ca02c", "dashed"), series("/task_state", "x", "measured x",
                                                                                     "#2ca02c"),
               series("/reference", "y", "reference y", "#d62728", "dashed"), series("/task_state", "y", "measured y",
                                                                                     "#d62728")],
        show_legend=True, legend_display="top"))
    timing = fl.PlotPanel(title="loop timing (us)", config=fl.PlotConfig(
        paths=[series("/loop", "lateness_us", "lateness"), series("/loop", "compute_us", "compute")],
        show_legend=True, legend_display="top"))
    states = [fl.StateTransitionsDiscreteCustomState(value=str(v), label=name) for v, name in status_states()]
    drives = fl.StateTransitionsPanel(title="drives: CiA 402 state", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value=f"/joint_state.statusword{i}", label=f"joint {i}",
                                  custom_states=fl.StateTransitionsDiscreteCustomStates(states=states))
        for i in (1, 2, 3)]))
    events = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/events"))
    left = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=3, content=scene),
                                                        fl.SplitItem(proportion=1, content=events)])
    right = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=errors), fl.SplitItem(content=pose),
                                                         fl.SplitItem(content=timing), fl.SplitItem(content=drives)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(proportion=1, content=left),
                                                                        fl.SplitItem(proportion=1, content=right)]))


def render() -> str:
    return json.dumps(json.loads(build().to_json()), indent=2) + "\n"


def main(argv=None) -> int:
    out = Path(argv[0]) if argv else SHIPPED
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
