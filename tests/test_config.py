"""Config at the door: typed, frozen, and every error names file, key, value and range."""

import pytest
import yaml

from rpmctl import config as C
from rpmctl.cli import main
from rpmctl.errors import ConfigError

ROOT_PROFILE = "profiles/robot.yaml"


def write(tmp_path, name, data):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


def robot_dict():
    d = yaml.safe_load(open(ROOT_PROFILE))
    d["drives"] = yaml.safe_load(open("profiles/drives.yaml"))["drives"]
    return d


def test_profiles_load_and_are_frozen(profile, build):
    assert profile.control.rate_hz == 1000
    assert profile.geometry.working_mode == (1, 1, 1)
    assert build.geometry.base_mm[2] == (436.5436, 500.4123)
    with pytest.raises(Exception):
        profile.control.rate_hz = 5  # frozen
    g = profile.geometry.to_geometry()
    assert g.active[0] == pytest.approx(0.244)


@pytest.mark.parametrize("path,value,needle", [
    (("control", "rate_hz"), 5000, "control.rate_hz = 5000: allowed 100..1000 Hz (the control loop's rate"),
    (("control", "rate_hz"), 10, "control.rate_hz = 10: allowed 100..1000 Hz"),
    (("geometry", "working_mode"), [1, 0, 1], "geometry.working_mode[1] = 0"),
    (("geometry", "active_link_mm"), [244, -1, 244], "geometry.active_link_mm[1] = -1: allowed > 10 and <= 2000 mm"),
    (("bus", "bitrate"), 5, "bus.bitrate = 5: allowed 10000..1000000"),  # (whole bounds in full, not 1e+06)
    (("drives", 0, "counts_per_rev"), 2**25, "drives[0].counts_per_rev = 33554432: allowed 16..16777216"),
    (("limits", "workspace_x_mm"), [1e12, 500], "limits.workspace_x_mm[0] = 1000000000000.0: allowed -2000..2000 mm"),
    (("limits", "workspace_x_mm"), [40, -1e9], "limits.workspace_x_mm[1] = -1000000000.0: allowed -2000..2000 mm"),
    (("limits", "workspace_x_mm"), [500, 40], "limits.workspace_x_mm = [500, 40]: must be [low, high] with low < high"),
    (("limits", "workspace_y_mm"), [-1500, 480], "limits.workspace_y_mm = [-1500.0, 480.0]: outside what the geometry"),
    (("limits", "workspace_y_mm"), [900, 950], "no point of this box is reached by all three chains"),
    (("drives",), None, "drives"),
])
def test_profile_errors_name_key_value_and_range(tmp_path, path, value, needle):
    d = robot_dict()
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    p = write(tmp_path, "bad.yaml", d)
    with pytest.raises(ConfigError) as exc:
        C.load_profile(p)
    assert str(p) in str(exc.value)
    assert needle in str(exc.value)


def test_metres_that_look_like_millimetres_say_so(tmp_path):
    t = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    t["path"]["start_m"] = [220, 190]
    with pytest.raises(ConfigError, match=r"path.start_m\[0\] = 220: .*in metres.*looks like millimetres: write 0.22"):
        C.load_trajectory(write(tmp_path, "t.yaml", t))


def test_a_wrong_builtin_name_lists_the_names_and_the_close_one():
    with pytest.raises(ConfigError, match=r"did you mean 'line'\?.*line-ruckig"):
        C.load_trajectory("lien")


def test_unknown_key_is_named(tmp_path):
    d = robot_dict()
    d["control"]["kp"] = 3
    with pytest.raises(ConfigError, match=r"control.kp = 3: unknown key"):
        C.load_profile(write(tmp_path, "bad.yaml", d))


def test_duplicate_node_ids_rejected(tmp_path):
    d = robot_dict()
    d["drives"][1]["node_id"] = 1
    with pytest.raises(ConfigError, match="node ids must be distinct"):
        C.load_profile(write(tmp_path, "bad.yaml", d))


def test_not_yaml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid YAML"):
        C.load_profile(write(tmp_path, "bad.yaml", "a: [1, 2\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        C.load_profile(tmp_path / "nope.yaml")


def test_trajectory_errors(tmp_path):
    good = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    t = C.load_trajectory("profiles/trajectories/line.yaml")
    assert t.path.start_m == (0.22, 0.19) and t.motion.max_velocity_m_s == 0.2
    bad = dict(good, motion={"kind": "ruckig", "max_velocity_m_s": 0.2, "max_acceleration_m_s2": 5})
    with pytest.raises(ConfigError, match="max_jerk_m_s3 is required"):
        C.load_trajectory(write(tmp_path, "t.yaml", bad))
    bad = dict(good, path={"kind": "spiral"})
    with pytest.raises(ConfigError, match="path"):
        C.load_trajectory(write(tmp_path, "t.yaml", bad))


@pytest.mark.parametrize("path,needle", [
    ({"kind": "line", "start_m": [0.25, 0.25], "end_m": [0.25, 0.25]}, "allowed a line longer than 0.1 mm"),
    ({"kind": "polyline", "points_m": [[0.25, 0.25]] * 3}, "its points coincide): allowed a length over 0.1 mm"),
    ({"kind": "circle", "center_m": [0.25, 0.25], "radius_m": 0.07, "sweep_deg": 2e-6},
     "allowed an arc longer than 0.1 mm"),
])
def test_a_path_without_length_is_refused_naming_it(tmp_path, path, needle):
    """A zero-length line ran to 'completed' with a 0 s path and null errors; a polyline of one
    point crashed check; a 2e-6 degree arc drove a calibration to a condition number of 1e53."""
    good = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        C.load_trajectory(write(tmp_path, "t.yaml", dict(good, path=path)))


def test_a_torque_limit_the_drives_cannot_give_is_refused(tmp_path):
    """40 N*m in control.torque_limit_nm against drives capped at 100 per mille (3.2 N*m at the
    joint): the controller believed in torque it never got (6.9 mm errors, 40 N*m reported)."""
    d = robot_dict()
    for x in d["drives"]:
        x["max_torque_permille"] = 100
    d["bus"]["eds"] = "profiles/drive.eds"
    with pytest.raises(ConfigError, match=r"control.torque_limit_nm\[0\] = 40 N\*m exceeds .* = 3.2 N\*m; "
                                          r"allowed \(0, 3.2\] N\*m"):
        C.load_profile(write(tmp_path, "p.yaml", d))
    d["control"]["torque_limit_nm"] = [3.2, 3.2, 3.2]
    assert C.load_profile(write(tmp_path, "p.yaml", d)).control.torque_limit_nm == (3.2, 3.2, 3.2)


def test_a_boolean_is_no_number(tmp_path):
    """YAML's true was taken as 1 by pydantic's lax mode: repeats: true ran once, and
    max_acceleration_m_s2: true ran at 1 m/s^2."""
    good = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    with pytest.raises(ConfigError, match=r"repeats = true: a boolean where a number is expected \(allowed: \[1, 1000\]\)"):
        C.load_trajectory(write(tmp_path, "t.yaml", dict(good, repeats=True)))
    bad = dict(good, motion=dict(good["motion"], max_acceleration_m_s2=True))
    with pytest.raises(ConfigError, match=r"max_acceleration_m_s2 = true: a boolean .* \(allowed: \(0, 200\]\)"):
        C.load_trajectory(write(tmp_path, "t.yaml", bad))
    d = robot_dict()
    d["control"]["torque_limit_nm"] = [True, 40, 40]
    with pytest.raises(ConfigError, match="torque_limit_nm = \\[True, 40, 40\\]: a boolean"):
        C.load_profile(write(tmp_path, "p.yaml", d))


def test_a_path_keys_range_error_names_its_range_and_unit(tmp_path):
    """Inside the path union the errors were pydantic's own ("Input should be less than or equal
    to 1"), without the unit or the millimetre hint the other keys give."""
    good = yaml.safe_load(open("profiles/trajectories/validation_circle.yaml"))
    bad = dict(good, path=dict(good["path"], radius_m=40))
    with pytest.raises(ConfigError, match=r"path.radius_m = 40: allowed > 0.0001 and <= 1 m; 40 looks like "
                                          r"millimetres: write 0.04"):
        C.load_trajectory(write(tmp_path, "t.yaml", bad))
    grid = yaml.safe_load(open("profiles/trajectories/calibration_grid.yaml"))
    with pytest.raises(ConfigError, match=r"path.count = 3: allowed 12..2000"):
        C.load_trajectory(write(tmp_path, "g.yaml", dict(grid, path=dict(grid["path"], count=3))))


def test_check_command_prints_bus_load(capsys):
    assert main(["check", "profiles/trajectories/line.yaml"]) == 0
    out = capsys.readouterr().out
    # 685 bits per cycle worst case at 1 kHz on 1 Mbit/s, plus four 10 Hz heartbeats
    from rpmctl_hal.canopen import pdo

    expected = pdo.bus_load(1000, 1_000_000, pdo.PdoLayout(pdo.DEFAULT_TPDO_FIELDS), heartbeat_hz=10)
    assert expected == pytest.approx(0.685 + 40 * pdo.frame_bits(1) / 1e6)
    assert f"load at  1000 Hz: {expected * 100:5.1f} %" in out
    assert "paper-line" in out


def test_check_warns_above_70_percent(tmp_path, capsys):
    d = robot_dict()
    d["bus"]["tpdo_fields"] = ["statusword", "position_actual", "torque_actual"]
    p = write(tmp_path, "p.yaml", d)
    assert main(["check", "--profile", str(p)]) == 0
    out = capsys.readouterr().out
    assert "WARNING: CAN bus load 74.8%" in out


def test_check_exit_2_on_bad_file_no_traceback(tmp_path, capsys):
    p = write(tmp_path, "t.yaml", {"path": {"kind": "line", "start_m": [0.2, 0.2], "end_m": [0.3, 0.3]},
                                   "motion": {"max_velocity_m_s": -1, "max_acceleration_m_s2": 1}})
    assert main(["check", str(p)]) == 2
    cap = capsys.readouterr()
    assert "motion.max_velocity_m_s = -1: allowed > 0 and <= 5 m/s" in cap.out and "Traceback" not in cap.out + cap.err
