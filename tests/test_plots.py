"""The figures: written, with the axes, legends and markers a reader needs (issue 17)."""

import json
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from rpmctl.cli import main
from rpmctl.plots import load_run, track_figure

DATA = Path(__file__).resolve().parent / "data"


def test_track_figure_of_one_run(tmp_path):
    out, info = track_figure([DATA / "line.mcap"], tmp_path / "line.png")
    img = mpimg.imread(out)
    assert img.shape[0] > 500 and img.shape[1] > 800
    fig = info["figure"]
    assert fig["ylabels"] == ["X error (mm)", "Y error (mm)"]
    assert "path time (s)" in fig["xlabel"]
    assert any("encoders" in t and "max" in t and "RMS" in t for t in fig["legend"])
    assert any("true from the simulator" in t for t in fig["legend"])
    st = info["runs"][0]
    assert st["path_cycles"] > 100
    assert 0 < st["encoders"]["max_mm"][0] < 5.0 and 0 < st["true"]["max_mm"][0] < 5.0


def test_overlay_marks_the_fault_and_keeps_both_runs(tmp_path):
    out, info = track_figure([DATA / "fault.mcap", DATA / "line.mcap"], tmp_path / "both.png",
                             labels=["faulted run", "clean run"])
    legend = info["figure"]["legend"]
    assert "fault" in legend
    assert any(t.startswith("faulted run, encoders") for t in legend)
    assert any(t.startswith("clean run, encoders") for t in legend)
    assert len(info["runs"]) == 2
    # the fault's marker is inside the axis even where it comes after the run's last sample
    run = load_run(DATA / "fault.mcap")
    out, info = track_figure([DATA / "fault.mcap"], tmp_path / "fault.png")
    lo, hi = info["figure"]["xlim"]
    assert all(lo < tf - run.path_start < hi for tf, _ in run.faults), (info["figure"]["xlim"], run.faults)


def test_fault_run_alignment_is_at_the_path_start():
    run = load_run(DATA / "fault.mcap")
    assert run.faults, "the fault event is read from the log"
    m = run.path_mask()
    assert m.any()
    assert 0 <= run.t[m][0] - run.path_start < 0.004 + 1e-9  # the first path cycle: within one period (250 Hz)
    clean = load_run(DATA / "line.mcap")
    assert clean.stops == [], "the ramped stop that ends a finished plan is no interruption"


def test_plot_command_json(tmp_path, capsys):
    out = tmp_path / "f.png"
    assert main(["plot", str(DATA / "line.mcap"), str(DATA / "fault.mcap"), "--output", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["written"] == [str(out)] and out.stat().st_size > 10_000


def test_plot_of_a_log_without_motion_is_exit_2(tmp_path, capsys):
    assert main(["plot", str(DATA / "calibration.mcap") + ".missing"]) == 2
    assert "cannot open" in capsys.readouterr().err


def test_more_labels_than_logs_is_refused(capsys):
    assert main(["plot", str(DATA / "line.mcap"), "--label", "a", "--label", "b"]) == 2
    assert "--label" in capsys.readouterr().err


def test_validation_figure_is_a_file_or_goes_into_a_directory(tmp_path):
    import numpy as np

    from rpmctl import kinematics as K
    from rpmctl.calibration.run import plot_validation

    nominal = K.Geometry.from_mm([[0, 250], [433, 0], [433, 500]], [244] * 3, [244] * 3)
    true = K.Geometry.from_mm([[0, 250], [433, 2.1571], [436.5436, 500.4123]], [243.4827, 243.5634, 242.3579],
                              [243.8194, 243.9168, 246.7952], [2.2215e-3, 1.2223e-3, 2.7343e-3])
    q = K.inverse(true, K.circle_points((0.2165, 0.25), 0.07, 60, 2))
    models = {"nominal": nominal, "true build": true}
    (f,) = plot_validation(q, models, tmp_path / "fig3.png")
    assert f == str(tmp_path / "fig3.png") and mpimg.imread(f).shape[1] > 600
    (d,) = plot_validation(q, models, tmp_path / "figs")
    assert d == str(tmp_path / "figs" / "validation_joint_errors.png") and Path(d).is_file()


def _with_earlier_missed(src: Path, dst: Path, earlier: int) -> None:
    """A copy of a log whose /loop counts start at ``earlier`` (a daemon's log: the loop's count
    is since the daemon started), every other record as it was."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(r.get_header().profile, r.get_header().library)
        schemas, channels = {}, {}
        for schema, channel, m in r.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id], channel.metadata)
            data = m.data
            if channel.topic == "/loop":
                d = json.loads(data)
                d["missed"] += earlier
                data = json.dumps(d).encode()
            w.add_message(channels[channel.id], m.log_time, data, m.publish_time, m.sequence)
        for md in r.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        w.finish()


def test_a_daemon_logs_earlier_missed_cycles_are_no_marker(tmp_path):
    """/loop's missed count is the loop's since it started: a daemon's log begins with the
    total of its earlier jobs, which the plot drew as a missed cycle at the log's first record."""
    assert load_run(DATA / "line.mcap").missed == []
    shifted = tmp_path / "daemon.mcap"
    _with_earlier_missed(DATA / "line.mcap", shifted, 5)
    assert load_run(shifted).missed == []


def test_a_calibrate_log_is_two_runs_each_on_its_own_plan(tmp_path):
    """A calibrate log tracks two plans: the calibration path and the validation circle. Each is
    a run with its own phases and path time (the circle was drawn as the path's final settle,
    its cycles counted among the path's)."""
    from rpmctl.logs import LogFile
    from rpmctl.plots import load_runs

    grid, circle = load_runs(DATA / "calibration.mcap")
    md = LogFile(DATA / "calibration.mcap", need=("/reference",), topics=("/reference",)).metadata
    assert grid.phases == md["plan"]["phases"].split(",") and circle.phases == md["plan_validation"]["phases"].split(",")
    assert grid.label.endswith("calibration path calibration-mini") and circle.label.endswith("validation validation-mini")
    assert grid.t[-1] < circle.t[0] and circle.plan_t0 == circle.t[0]
    assert grid.stats()["path_cycles"] > 0 and circle.stats()["path_cycles"] > 0
    # the circle's path starts where its own plan says, after its approach and settle
    starts = [float(v) for v in md["plan_validation"]["phase_starts_s"].split(",")]
    assert circle.path_start == pytest.approx(circle.plan_t0 + starts[2])
    out, info = track_figure([DATA / "calibration.mcap"], tmp_path / "cal.png")
    assert [r["label"] for r in info["runs"]] == [grid.label, circle.label]
