"""The loop, its clocks, the motion profiles and `rpmctl track` on the lockstep simulator."""

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from rpmctl import config as C
from rpmctl import jobs
from rpmctl.cli import main
from rpmctl.runner import Runner
from rpmctl.trajectory import Arc, RuckigProfile, Trapezoid, plan_trajectory


# ------------------------------------------------------------------ profiles
def test_trapezoid_matches_the_paper_line():
    L = math.hypot(0.13, 0.10)
    p = Trapezoid(L, 0.2, 5.0)
    assert p.duration == pytest.approx(L / 0.2 + 0.2 / 5.0)
    ts = np.linspace(0, p.duration, 2001)
    s = np.array([p.sample(t) for t in ts])
    assert s[-1, 0] == pytest.approx(L) and s[:, 1].max() == pytest.approx(0.2)
    assert np.all(np.diff(s[:, 0]) >= -1e-15)
    short = Trapezoid(0.001, 0.2, 5.0)  # triangular
    assert short.vpeak < 0.2 and short.sample(short.duration)[0] == pytest.approx(0.001)


def test_ruckig_profile_respects_its_limits():
    p = RuckigProfile(0.164, 0.2, 5.0, 200.0)
    dt = 1e-4
    ts = np.arange(0, p.duration + dt, dt)
    s = np.array([p.sample(t) for t in ts])
    assert s[-1, 0] == pytest.approx(0.164, abs=1e-9)
    assert np.abs(s[:, 1]).max() <= 0.2 + 1e-9
    assert np.abs(s[:, 2]).max() <= 5.0 + 1e-9
    jerk = np.diff(s[:, 2]) / dt
    assert np.abs(jerk).max() <= 200.0 * 1.01


def test_arc_geometry():
    a = Arc((0.29, 0.25), 0.04, 0.0, 2 * math.pi)
    for s in np.linspace(0, a.length, 17):
        p, t, k = a.at(s)
        assert math.hypot(p[0] - 0.29, p[1] - 0.25) == pytest.approx(0.04)
        assert math.hypot(*t) == pytest.approx(1.0)
        assert math.hypot(*k) == pytest.approx(1 / 0.04)
    cw = Arc((0.29, 0.25), 0.04, 0.0, -math.pi)
    assert cw.at(0.01)[0][1] < 0.25  # clockwise goes down first


def test_plan_approach_path_and_settle():
    traj = C.load_trajectory("profiles/trajectories/line.yaml")
    plan = plan_trajectory(traj, (0.29, 0.25))
    names = [p.name for p in plan.phases]
    assert names[0] == "approach" and names[1] == "settle" and names[-1] == "final"
    r0 = plan.sample(0.0)
    assert (r0.x, r0.y) == pytest.approx((0.29, 0.25))
    end = plan.sample(plan.duration)
    assert (end.x, end.y) == pytest.approx((0.35, 0.29)) and end.vx == 0.0


# ------------------------------------------------------------------ runner
class FakeLoop:
    period = 1e-3

    def __init__(self):
        self.calls = []

    def step(self, now, lateness=0.0, missed=0):
        self.calls.append((round(now, 6), missed))


def test_realtime_runner_counts_and_skips_missed_cycles_never_bunches():
    """A fake clock: cycle 5 wakes 3.5 periods late.  The runner counts 3 missed, skips
    them, and the next cycles are back on the grid: no burst of catch-up steps."""
    t = [0]
    hiccup = {5: 3_500_000}

    def clock():
        return t[0]

    def sleep(s):
        t[0] += int(round(s * 1e9))
        t[0] += hiccup.pop(len(loop.calls) + 1, 0)

    loop = FakeLoop()
    r = Runner(loop, lockstep=False, realtime_setup=False, clock_ns=clock, sleep=sleep)
    r.run(lambda: len(loop.calls) >= 10)
    stats = r.finish()
    assert stats.missed == 3
    nows = [c[0] for c in loop.calls]
    assert nows[:5] == [0.001, 0.002, 0.003, 0.004, 0.008]
    assert np.allclose(np.diff(nows[4:]), 0.001)
    assert [c[1] for c in loop.calls][4] == 3
    assert stats.lateness_us[4] == pytest.approx(500.0)


# ------------------------------------------------------------------ track
@pytest.fixture(scope="module")
def line_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("track") / "line.mcap"
    profile = C.load_profile("profiles/robot.yaml")
    build = C.load_sim_build("profiles/sim/table1.yaml")
    traj = C.load_trajectory("profiles/trajectories/line.yaml")
    return jobs.track(profile, build, traj, output=out), out


def test_track_line_on_table_i_build(line_run):
    res, out = line_run
    s = res.summary
    assert res.fault is None and s["fault"] is None
    assert s["missed_cycles"] == 0 and s["recorder_dropped"] == 0
    # encoder-based error: the PD tracks the nominal model's idea of the pose
    assert max(s["max_error_mm"]) < 1.0
    # the true error is larger: the nominal model is not the built robot (the paper's point)
    assert max(s["true_max_error_mm"]) > max(s["max_error_mm"])
    assert max(s["true_max_error_mm"]) < 3.0
    assert 0 < s["max_torque_nm"] < 40
    assert s["path_cycles"] == pytest.approx(863, abs=3)  # 0.164 m at 0.2 m/s, 5 m/s^2


def test_track_log_is_complete_and_indexed(line_run):
    res, out = line_run
    with open(out, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.chunk_indexes
        counts = {summary.channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
        cycles = res.summary["cycles"]
        for topic in ("/joint_state", "/task_state", "/loop", "/sim/truth"):
            assert counts[topic] == cycles
        # a command in every cycle that computed one (HOLD, TRACK, STOPPING): all but the enable/disable walks
        assert counts["/command"] == counts["/reference"] >= res.summary["path_cycles"]
        assert cycles - counts["/command"] < 200
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        names = [a.name for a in r.iter_attachments()]
        assert names == ["profile.yaml", "sim_build.yaml", "trajectory.yaml"]
        md = {m.name: m.metadata for m in r.iter_metadata()}
        assert md["rpmctl"]["schema_version"] == "1" and "python-can" in md["versions"]
        events = [json.loads(m.data)["message"] for _, _, m in r.iter_messages(topics=["/events"])]
        assert any("plan paper-line finished" in e for e in events)
        for _, ch, m in r.iter_messages(topics=["/command"]):
            d = json.loads(m.data)
            assert set(d) >= {"t", "tau1", "tau2", "tau3", "ex", "ey"}
            break
        # every chunk is small: a hard kill loses little
        assert max(c.uncompressed_size for c in summary.chunk_indexes) < 200_000


def test_enable_starts_at_the_measured_pose(line_run):
    res, out = line_run
    with open(out, "rb") as f:
        r = make_reader(f)
        first = next(json.loads(m.data) for _, _, m in r.iter_messages(topics=["/command"]))
    assert abs(first["ex"]) < 1e-6 and abs(first["ey"]) < 1e-6
    assert max(abs(first["tau1"]), abs(first["tau2"]), abs(first["tau3"])) < 0.05


def test_lockstep_track_is_deterministic(tmp_path, profile, build):
    traj = C.load_trajectory("profiles/trajectories/line.yaml")

    def commands(path):
        jobs.track(profile, build, traj, output=path)
        with open(path, "rb") as f:
            return [m.data for _, _, m in make_reader(f).iter_messages(topics=["/command", "/joint_state"])]

    assert commands(tmp_path / "a.mcap") == commands(tmp_path / "b.mcap")


def test_ruckig_line_tracks_with_smaller_errors(tmp_path, profile, build, line_run):
    traj = C.load_trajectory("profiles/trajectories/line-ruckig.yaml")
    res = jobs.track(profile, build, traj, output=tmp_path / "r.mcap")
    assert res.fault is None
    # jerk-limited: the acceleration steps that excite the errors are gone
    assert max(res.summary["max_error_mm"]) < max(line_run[0].summary["max_error_mm"])


def test_cli_track_json_and_plot(tmp_path, capsys):
    out, png = tmp_path / "run.mcap", tmp_path / "err.png"
    rc = main(["track", "profiles/trajectories/line.yaml", "--output", str(out), "--plot", str(png), "--json",
               "--standalone"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("max_error_mm", "rms_error_mm", "true_max_error_mm", "max_torque_nm", "cycles", "missed_cycles", "log"):
        assert key in s
    assert s["log"] == str(out) and out.exists() and png.stat().st_size > 10_000


def test_cli_track_prints_summary_table(tmp_path, capsys):
    rc = main(["track", "line", "--output", str(tmp_path / "run.mcap"), "--standalone"])
    assert rc == 0
    out = capsys.readouterr().out
    for needle in ("max error", "rms error", "true max error", "peak torque", "compute p50", "log"):
        assert needle in out
