"""Calibration: the identifiability fix, the identification against known builds, and
`rpmctl calibrate` / `rpmctl identify` end to end on the simulator."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from rpmctl import config as C
from rpmctl import kinematics as K
from rpmctl.calibration.identify import DESettings, identify, objective, residuals
from rpmctl.kinematics import forward_from_points
from rpmctl.calibration.params import (NAMES, SearchSpace, from_vector, invisible_transform, parse_datum,
                                       satisfy_datum, to_vector)
from rpmctl.calibration.paths import grid_points
from rpmctl.cli import main
from rpmctl.errors import ConfigError

NOM = K.NOMINAL
GRID = grid_points(NOM, (0.04, 0.5), (0.02, 0.48), 100, 0.3)
PAPER_CIRCLE = K.circle_points([0.29, 0.25], 0.04, 100)


def random_build(seed):
    """A plausible build: lengths and base coordinates within +-3 mm, biases within +-5 mrad."""
    rng = np.random.default_rng(seed)
    p = to_vector(NOM)
    p[:9] += rng.uniform(-3e-3, 3e-3, 9)
    p[9:] += rng.uniform(-5e-3, 5e-3, 3)
    return from_vector(p, NOM)


def readings(g, pts, noise=0.0, seed=0):
    q = K.inverse(g, pts)
    if noise:
        q = q + np.random.default_rng(seed).normal(0, noise, q.shape)
    return q


def test_the_invisible_direction_changes_no_joint_angle():
    p = to_vector(K.TABLE_I)
    q = readings(K.TABLE_I, GRID)
    for k in (0.98, 1.0137):
        p2 = invisible_transform(p, NOM, k)
        assert p2[0] != p[0] and abs(from_vector(p2, NOM).base[1, 0] - 0.433) < 1e-15  # x_a2 stays fixed
        E = residuals(p2, q, NOM)
        assert np.abs(E).max() < 1e-15  # every closure still holds
        assert K.aj_rmse(from_vector(p2, NOM), q) < 1e-12
    # but the paper's objective is not invariant away from the optimum: it prefers a smaller robot
    pn = to_vector(NOM)
    assert objective(invisible_transform(pn, NOM, 0.95), q, NOM) < objective(pn, q, NOM)


def _residuals_reference(P: np.ndarray, q: np.ndarray, template: K.Geometry) -> np.ndarray:
    """The residuals in the angle form th = q + dq through forward_from_points: the reference."""
    P = np.asarray(P, float)
    lead = P.shape[:-1]
    base = np.broadcast_to(template.base, lead + (3, 2)).copy()
    base[..., 1, 1] = P[..., 0]
    base[..., 2, 0] = P[..., 1]
    base[..., 2, 1] = P[..., 2]
    la, lb, dq = P[..., 3:6], P[..., 6:9], P[..., 9:12]
    th = q + dq[..., None, :]  # (..., M, 3)
    B = base[..., None, :, :] + la[..., None, :, None] * np.stack((np.cos(th), np.sin(th)), axis=-1)
    O, _ = forward_from_points(B, lb[..., None, :])
    d = O[..., None, :] - B
    return np.sum(d * d, axis=-1) - lb[..., None, :] ** 2


def test_residuals_in_the_linear_form_match_the_angle_form():
    """The population's residuals (lac/las form, one sine and cosine per reading) agree with the
    angle form th = q + dq through forward_from_points, for one set and for a population."""
    q = readings(random_build(3), GRID)
    rng = np.random.default_rng(4)
    P = to_vector(NOM) + np.concatenate([rng.uniform(-3e-3, 3e-3, (20, 9)), rng.uniform(-5e-3, 5e-3, (20, 3))], axis=1)
    E, R = residuals(P, q, NOM), _residuals_reference(P, q, NOM)
    assert E.shape == R.shape == (20, len(GRID), 3)
    assert np.abs(E - R).max() < 1e-15 and np.abs(R).max() > 1e-4  # m^2: rounding only, on residuals ~1e-4
    assert np.abs(residuals(P[7], q, NOM) - R[7]).max() < 1e-15
    assert np.abs(residuals(to_vector(random_build(3)), q, NOM)).max() < 1e-15  # the true build closes


def test_datum_parsing():
    assert parse_datum("mean_length", NOM).value == pytest.approx(0.244)
    d = parse_datum("l_a1=243.5", NOM)
    assert d.name == "l_a1" and d.value == pytest.approx(0.2435)
    with pytest.raises(ConfigError, match="unknown parameter; allowed: mean_length or one of y_a2"):
        parse_datum("lengthy", NOM)
    with pytest.raises(ConfigError, match="a bias cannot fix the scale"):
        parse_datum("dq_a1", NOM)


@pytest.mark.parametrize("spec", ["mean_length", "l_a1", "l_b2=244.3", "x_a3"])
def test_search_space_round_trip_and_datum(spec):
    d = parse_datum(spec, NOM)
    sp = SearchSpace(NOM, d)
    assert sp.n == 11
    p = to_vector(K.TABLE_I)
    p = satisfy_datum(p, NOM, d)
    z = sp.from_physical(p)
    assert np.allclose(sp.to_physical(z), p, atol=1e-12)
    if d.kind == "mean_length":
        assert np.mean(sp.to_physical(z)[3:9]) == pytest.approx(0.244)


@pytest.mark.parametrize("seed", range(5))
def test_noise_free_readings_recover_lengths_to_1e_3_mm(seed):
    g = random_build(seed)
    d = parse_datum("mean_length", NOM)
    r = identify(readings(g, GRID), NOM, d, DESettings(seed=seed))
    err = r.refined.parameters - satisfy_datum(to_vector(g), NOM, d)
    assert np.abs(err[:9]).max() * 1e3 < 1e-3
    assert not r.at_bounds and r.condition_number < 1e3


@pytest.mark.parametrize("seed", range(5))
def test_recommended_grid_with_averaged_encoder_noise(seed):
    """1e-4 rad per reading, averaged over the 50 readings of a 50 ms window at 1 kHz."""
    g = random_build(100 + seed)
    d = parse_datum("mean_length", NOM)
    q = readings(g, GRID, 1e-4 / np.sqrt(50), seed)
    r = identify(q, NOM, d, DESettings(seed=seed))
    err = r.refined.parameters - satisfy_datum(to_vector(g), NOM, d)
    assert np.abs(err[:9]).max() * 1e3 <= 0.3
    assert np.abs(err[9:]).max() <= 6e-4
    qv = readings(g, K.circle_points([0.2165, 0.25], 0.07, 100, 2), 1e-4 / np.sqrt(20), 50 + seed)
    assert K.aj_rmse(r.geometry, qv) <= 1.1 * K.aj_rmse(g, qv)


def test_paper_circle_is_badly_conditioned_but_improves_the_joints():
    d = parse_datum("mean_length", NOM)
    q = readings(K.TABLE_I, PAPER_CIRCLE)
    q = np.round(q * 1e6) / 1e6  # about the encoder quantum
    r = identify(q, NOM, d, DESettings())
    assert r.condition_number > 1e5
    assert r.warnings and "badly conditioned" in " ".join(r.warnings)
    qv = readings(K.TABLE_I, K.circle_points([0.2165, 0.25], 0.07, 100, 2))
    nominal, ident = K.aj_rmse(NOM, qv), K.aj_rmse(r.geometry, qv)
    assert ident <= 7e-4 and nominal / ident >= 5


def test_grid_is_computed_inside_the_conditioned_workspace():
    assert 90 <= len(GRID) <= 110
    c = K.conditioning(NOM, GRID)
    assert c.margin.min() >= 0.3


# ------------------------------------------------------------------ end to end
CHILDREN_CPU_S = {}  # the CPU time of the child processes a run left (the identification worker)


def _children_cpu_s() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)  # of the children reaped so far
    return ru.ru_utime + ru.ru_stime


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    out = d / "calibrated.yaml"
    log = d / "cal.mcap"
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    cpu0 = _children_cpu_s()
    with redirect_stdout(buf):
        rc = main(["calibrate", "--sim-build", "table1-noisy", "--output", str(out), "--log", str(log),
                   "--plot", str(d / "plots"), "--json", "--standalone"])
    CHILDREN_CPU_S["calibrate"] = _children_cpu_s() - cpu0  # the worker is joined when the job ends
    return rc, json.loads(buf.getvalue()), out, log, d


def test_calibrate_on_the_noisy_table_i_build(calibrated):
    rc, r, out, log, d = calibrated
    assert rc == 0 and r["trusted"]
    assert r["outcome"] == "completed" and r["fault"] is None
    assert [(x["node_id"], x["state"], x["emcy"]) for x in r["drives_after"]] == [
        (1, "SWITCH ON DISABLED", []), (2, "SWITCH ON DISABLED", []), (3, "SWITCH ON DISABLED", [])]
    assert set(r["parameters"]) == {f"{n}_{'rad' if n.startswith('dq') else 'mm'}" for n in NAMES}
    errs = r["errors_vs_build"]
    assert max(abs(v) for k, v in errs.items() if k.endswith("_mm")) <= 0.3
    assert max(abs(v) for k, v in errs.items() if k.endswith("_rad")) <= 6e-4
    aj = r["aj_rmse_rad"]
    assert aj["identified"] <= 1.1 * aj["true_build"]
    assert aj["nominal"] / aj["identified"] > 20
    for key in ("objective", "condition_number", "datum", "time_s", "output"):
        assert key in r
    assert r["datum"]["kind"] == "mean_length"
    # the identification's cost: its wall time (the report's), or where a loaded machine stretched
    # that (the worker runs at niceness 10: it yields to everything), its worker's CPU time
    wall, cpu = r["de"]["time_s"] + r["refinement"]["time_s"], CHILDREN_CPU_S["calibrate"]
    # it started from the calibration path's readings, while the validation path was driven
    t = r["timing_s"]
    assert 0 < t["identify_started"] < t["collect"], t
    assert min(wall, cpu) < 30, f"identification: {wall:.1f} s wall, its worker {cpu:.1f} s of CPU"
    # the paper's line again: smaller true error with the calibrated profile
    lc = r["line_check"]
    assert max(lc["calibrated"]["true_max_error_mm"]) < max(lc["nominal"]["true_max_error_mm"])
    assert Path(r["plots"][0]).stat().st_size > 10_000
    # every figure --plot promises, into the directory it names: Fig. 3, the identification
    # (DE convergence, parameters with their std), the line check (Fig. 4, nominal vs calibrated)
    assert [Path(p).name for p in r["plots"]] == ["validation_joint_errors.png", "identification.png",
                                                 "line_check_errors.png"]
    import matplotlib.image as mpimg

    for p in r["plots"]:
        assert Path(p).parent == d / "plots" and mpimg.imread(p).shape[1] > 900, p
    for k in ("nominal", "calibrated"):  # the line check's logs are kept beside the calibration log
        assert lc[k]["outcome"] == "completed" and Path(lc[k]["log"]).parent == log.parent
        assert Path(lc[k]["log"]).name == f"cal.line-{k}.mcap"


def test_calibrated_profile_has_provenance_and_loads(calibrated):
    rc, r, out, log, d = calibrated
    from rpmctl.config import load_profile

    p = load_profile(out)
    prov = p.provenance
    for key in ("data", "date", "objective_m4", "aj_rmse_rad", "datum", "condition_number"):
        assert key in prov
    assert prov["data"]["sha256"] and prov["datum"].startswith("mean of the six link lengths")
    g = p.geometry.to_geometry()
    assert g.passive[2] * 1e3 == pytest.approx(r["parameters"]["l_b3_mm"], abs=1e-5)


def test_calibration_log_has_the_readings(calibrated):
    rc, r, out, log, d = calibrated
    with open(log, "rb") as f:
        reader = make_reader(f)
        samples = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/calibration/sample"])]
        md = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len([s for s in samples if s["set"] == 0]) == 100 and len([s for s in samples if s["set"] == 1]) == 100
    assert all(s["n"] >= 45 for s in samples if s["set"] == 0)  # 50 ms windows at 1 kHz
    assert all(s["n"] >= 18 for s in samples if s["set"] == 1)  # 20 ms windows
    assert "calibration_result" in md
    assert (d / "calibrated.readings.csv").exists()


def test_identify_offline_reproduces_the_recorded_result(calibrated, capsys):
    rc, r, out, log, d = calibrated
    for data in (log, d / "calibrated.readings.csv"):
        assert main(["identify", str(data), "--json", "--no-progress"]) == 0
        r2 = json.loads(capsys.readouterr().out)
        for k, v in r["parameters"].items():
            assert r2["parameters"][k] == pytest.approx(v, abs=1e-9 if k.endswith("_rad") else 1e-6)


def test_calibrate_refuses_to_overwrite_the_nominal_profile(capsys):
    assert main(["calibrate", "--output", "profiles/robot.yaml", "--standalone"]) == 2
    assert "refusing to overwrite the nominal profile" in capsys.readouterr().err


def test_bad_datum_fails_before_motion(capsys):
    assert main(["calibrate", "--datum", "nonsense", "--standalone"]) == 2
    assert "unknown parameter" in capsys.readouterr().err


def test_identify_bad_inputs(tmp_path, capsys):
    bad = tmp_path / "r.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["identify", str(bad)]) == 2
    assert "not a readings CSV" in capsys.readouterr().err
    junk = tmp_path / "x.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert main(["identify", str(junk)]) == 2  # an unusable input: a usage error
    assert "not an MCAP file" in capsys.readouterr().err
    # a track log: the message lists the topics it does have (not only the ones read)
    assert main(["identify", str(Path(__file__).parent / "data" / "line.mcap")]) == 2
    err = capsys.readouterr().err
    assert "/calibration/sample missing" in err and "/joint_state" in err and "/command" in err, err


def test_calibrate_a_random_plausible_build_end_to_end(tmp_path, capsys):
    g = random_build(7)
    build = yaml.safe_load(open("profiles/sim/table1-noisy.yaml"))
    build["name"] = "random7"
    build["geometry"] = g.to_mm_dict()
    bpath = tmp_path / "random7.yaml"
    bpath.write_text(yaml.safe_dump(build))
    rc = main(["calibrate", "--sim-build", str(bpath), "--output", str(tmp_path / "c.yaml"), "--log",
               str(tmp_path / "c.mcap"), "--json", "--standalone"])
    r = json.loads(capsys.readouterr().out)
    assert rc == 0
    errs = r["errors_vs_build"]
    assert max(abs(v) for k, v in errs.items() if k.endswith("_mm")) <= 0.3
    assert max(abs(v) for k, v in errs.items() if k.endswith("_rad")) <= 6e-4
    assert r["aj_rmse_rad"]["identified"] <= 1.1 * r["aj_rmse_rad"]["true_build"]
    # the calibrated profile supervises its own model more tightly than the nominal one
    cal = C.load_profile(tmp_path / "c.yaml")
    assert 1.5 <= cal.limits.closure_tolerance_mm < C.load_profile("profiles/robot.yaml").limits.closure_tolerance_mm


def test_the_identification_figure_shows_the_de_convergence(tmp_path):
    """The DE history reaches the figure (one best objective per generation, never rising)."""
    from rpmctl import kinematics as K
    from rpmctl.calibration.identify import DESettings, identify
    from rpmctl.calibration.params import parse_datum

    nom = K.Geometry.from_mm([[0, 250], [433, 0], [433, 500]], [244] * 3, [244] * 3)
    true = K.Geometry.from_mm([[0, 250], [433, 2.1571], [436.5436, 500.4123]], [243.4827, 243.5634, 242.3579],
                              [243.8194, 243.9168, 246.7952], [2.2215e-3, 1.2223e-3, 2.7343e-3])
    q = K.inverse(true, K.circle_points((0.29, 0.25), 0.07, 60, 2))
    r = identify(q, nom, parse_datum("mean_length", nom), DESettings(maxiter=30))
    h = np.asarray(r.de_history)
    assert h.size == r.de.iterations and np.all(np.diff(h) <= 0) and h[-1] == pytest.approx(r.de.objective)


def test_an_interrupted_calibration_keeps_no_line_check(tmp_path):
    """The nominal line check runs in the worker process from the start (it needs no
    calibration); a calibration stopped on its path reports no line check and leaves none of
    its logs behind, and ends promptly."""
    import os
    import signal
    import subprocess
    import sys
    import time

    log = tmp_path / "cal.mcap"
    nominal = tmp_path / "cal.line-nominal.mcap"
    p = subprocess.Popen([sys.executable, "-m", "rpmctl.cli", "calibrate", "--standalone", "--json", "--no-progress",
                          "--output", str(tmp_path / "calibrated.yaml"), "--log", str(log)],
                         cwd=Path(__file__).parent.parent, env=dict(os.environ, PYTHONPATH=str(Path(__file__).parent.parent)),
                         stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not nominal.exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)  # the worker's line check has begun: the grid is being driven
        assert nominal.exists(), "the nominal line check did not start in the worker"
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    r = json.loads(out)
    assert p.returncode != 0 and r["outcome"].startswith("stopped"), (p.returncode, r.get("outcome"), err[-2000:])
    assert "line_check" not in r and not nominal.exists(), sorted(x.name for x in tmp_path.iterdir())
    assert not (tmp_path / "cal.line-calibrated.mcap").exists() and log.exists()


def test_an_output_that_cannot_be_written_is_refused_before_motion(tmp_path, capsys):
    """The calibrated profile's folder is checked before the paths, not found unwritable after
    them: a file where the folder should be is exit 2 naming --output."""
    (tmp_path / "afile").write_text("x")
    rc = main(["calibrate", "--standalone", "--json", "--no-progress", "--output", str(tmp_path / "afile" / "cal.yaml"),
               "--log", str(tmp_path / "cal.mcap")])
    out = capsys.readouterr().out
    assert rc == 2 and "--output" in out and "is not a folder" in out, out
    assert not (tmp_path / "cal.mcap").exists()  # nothing ran


def test_a_calibration_failing_after_its_paths_keeps_no_line_check(tmp_path, monkeypatch, capsys):
    """An error after a completed collection (here the profile's write) ends the command with the
    error; the nominal line check the worker ran during the grid leaves no log behind."""
    from rpmctl import jobs

    def fail(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(jobs, "identify_and_write", fail)
    log = tmp_path / "cal.mcap"
    with pytest.raises(OSError, match="No space left"):
        main(["calibrate", "--standalone", "--json", "--no-progress", "--output", str(tmp_path / "cal.yaml"),
              "--log", str(log)])
    assert log.exists()
    assert sorted(x.name for x in tmp_path.iterdir() if "line" in x.name) == []


def test_a_path_that_cannot_identify_the_parameters_is_refused_before_motion(tmp_path, capsys):
    """A 1 degree arc of 20 stations: condition number 1.4e8 at the nominal geometry (a 2e-6
    degree one drove to 1e53 and wrote its profile); refused before any drive is enabled."""
    import json

    from rpmctl.cli import main
    from rpmctl.logs import open_log

    path = tmp_path / "tiny.yaml"
    path.write_text("name: tiny-circle\n"
                    "path: {kind: circle, center_m: [0.2165, 0.25], radius_m: 0.07, sweep_deg: 1}\n"
                    "motion: {kind: trapezoidal, max_velocity_m_s: 0.1, max_acceleration_m_s2: 1.0}\n"
                    "samples: {count: 20, settle_s: 0.1, average_s: 0.02}\n")
    rc = main(["calibrate", "--path", str(path), "--json", "--no-line-check", "--log", str(tmp_path / "c.mcap"),
               "--output", str(tmp_path / "cal.yaml")])
    err = json.loads(capsys.readouterr().out)
    assert rc == 2 and err["kind"] == "planning" and "cannot identify the 12 parameters" in err["error"], err
    assert not (tmp_path / "cal.yaml").exists()
    with open_log(tmp_path / "c.mcap") as lf:
        assert not any("enabl" in m["message"] for m in lf.messages("/events"))
