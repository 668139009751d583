"""Property-based fuzzing of everything a user types: profile and trajectory YAML.
Always a clear error naming the field (exit 2), never a traceback, never motion."""

import copy
import math

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rpmctl import config as C
from rpmctl.cli import main
from rpmctl.errors import ConfigError, PlanningError

ROBOT = yaml.safe_load(open("profiles/robot.yaml"))
ROBOT["drives"] = yaml.safe_load(open("profiles/drives.yaml"))["drives"]
LINE = yaml.safe_load(open("profiles/trajectories/line.yaml"))
CIRCLE = yaml.safe_load(open("profiles/trajectories/calibration_circle.yaml"))

junk = st.recursive(
    st.none() | st.booleans() | st.integers(-10**12, 10**12) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=3),
    max_leaves=8)


def paths(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield prefix + (k,)
            yield from paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield prefix + (i,)
            yield from paths(v, prefix + (i,))


def mutate(base, data):
    d = copy.deepcopy(base)
    all_paths = list(paths(d))
    for _ in range(data.draw(st.integers(1, 3))):
        p = data.draw(st.sampled_from(all_paths))
        node = d
        try:
            for k in p[:-1]:
                node = node[k]
            action = data.draw(st.sampled_from(["set", "delete", "add"]))
            if action == "set":
                node[p[-1]] = data.draw(junk)
            elif action == "delete" and isinstance(node, dict):
                node.pop(p[-1], None)
            elif isinstance(node, dict):
                node[data.draw(st.text(min_size=1, max_size=8))] = data.draw(junk)
        except (KeyError, IndexError, TypeError):
            pass
    return d


def dump(tmp_path, name, d):
    p = tmp_path / name
    try:
        p.write_text(yaml.safe_dump(d))
    except yaml.YAMLError:
        p.write_text("{}")
    return p


FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(st.data())
def test_profile_fuzz_only_config_errors(tmp_path, data):
    p = dump(tmp_path, "p.yaml", mutate(ROBOT, data))
    try:
        prof = C.load_profile(p)
    except ConfigError as err:
        msg = str(err)
        assert str(p) in msg and ":" in msg
        return
    # a profile that validates is usable: geometry, period, bus load are well defined
    g = prof.geometry.to_geometry()
    assert math.isfinite(prof.period_s) and all(math.isfinite(v) for v in g.active)


@FUZZ
@given(st.data())
def test_trajectory_fuzz_only_config_or_planning_errors(tmp_path, data):
    base = data.draw(st.sampled_from([LINE, CIRCLE]))
    p = dump(tmp_path, "t.yaml", mutate(base, data))
    prof = C.load_profile("profiles/robot.yaml")
    from rpmctl.trajectory import check_plan, plan_trajectory

    try:
        traj = C.load_trajectory(p)
        plan = plan_trajectory(traj, (0.29, 0.25), prof.geometry.to_geometry(), prof.limits)
        check_plan(plan, prof.geometry.to_geometry(), prof.limits, prof.control.torque_limit_nm,
                   prof.limits.task_mass_estimate_kg, source=str(p))
    except (ConfigError, PlanningError) as err:
        assert str(p) in str(err) or "ruckig" in str(err)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=200))
def test_random_bytes_as_yaml(tmp_path, raw):
    p = tmp_path / "r.yaml"
    p.write_bytes(raw)
    with pytest.raises(ConfigError):
        C.load_profile(p)
    with pytest.raises(ConfigError):
        C.load_trajectory(p)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_cli_check_exit_codes_never_a_traceback(tmp_path, capsys, data):
    p = dump(tmp_path, "t.yaml", mutate(LINE, data))
    rc = main(["check", str(p)])
    out = capsys.readouterr()
    assert rc in (0, 2)
    assert "Traceback" not in out.err
