"""The installed names belong to this project (issue 18), and a non-editable install run
from any directory finds its own files (issue 12): built-ins are package data, and every
file a profile names resolves beside that profile."""

import importlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_a_foreign_hal_shadows_nothing():
    hal = importlib.import_module("hal")  # the stand-in that conftest.py put first on sys.path

    assert hal.SHADOW == "linuxcnc-stand-in"
    import rpmctl.loop  # noqa: F401
    import rpmctl_hal.base

    assert Path(rpmctl_hal.base.__file__).resolve().parent == ROOT / "hal"
    for name, mod in list(sys.modules.items()):
        if name.split(".")[0] in ("rpmctl", "rpmctl_hal"):
            assert vars(mod).get("hal") is not hal, f"{name} holds the foreign hal"


def test_no_project_module_imports_plain_hal():
    offenders = []
    for folder in ("rpmctl", "hal", "benchmarks", "tests"):
        for py in (ROOT / folder).rglob("*.py"):
            if "shadow" in py.parts:
                continue
            for n, line in enumerate(py.read_text().splitlines(), 1):
                s = line.strip()
                if s.startswith(("import hal", "from hal ", "from hal.")):
                    offenders.append(f"{py.relative_to(ROOT)}:{n}: {s}")
    assert not offenders, "\n".join(offenders)


def test_builtin_profiles_are_package_data():
    prof = importlib.import_module("rpmctl_profiles")
    for rel in ("robot.yaml", "drives.yaml", "drive.eds", "sim/table1.yaml", "trajectories/line.yaml"):
        assert (prof.PROFILES_DIR / rel).is_file(), rel


# ------------------------------------------------------------------ a non-editable install
@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """rpmctl as `pip install .` lays it out: a wheel built from this tree, unpacked into a
    folder of its own.  It runs with ``python -S`` and an explicit sys.path (that folder,
    then the test environment's site-packages for the dependencies) so that the editable
    install of the test environment (a .pth finder) cannot serve rpmctl from the tree."""
    base = tmp_path_factory.mktemp("install")
    wheels, target = base / "wheels", base / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                    str(wheels), str(ROOT)], check=True, capture_output=True, timeout=300)
    whl = next(wheels.glob("rpmctl-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(whl)],
                   check=True, capture_output=True, timeout=300)
    return target


def _run(installed: Path, cwd: Path, *argv: str, code: str | None = None):
    deps = sysconfig.get_paths()["purelib"]
    prog = code or ("import sys; from rpmctl.cli import main; sys.exit(main(sys.argv[1:]))")
    boot = f"import sys; sys.path[:0] = [{str(installed)!r}, {deps!r}]; " + prog
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RPMCTL_", "PYTHON"))}
    return subprocess.run([sys.executable, "-S", "-c", boot, *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_installed_has_no_plain_hal(installed, tmp_path):
    r = _run(installed, tmp_path, code="import rpmctl_hal, rpmctl_profiles, rpmctl.cli\n"
                                       "try:\n import hal\nexcept ImportError:\n print('no hal')")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "no hal"
    assert not (installed / "hal").exists()


def test_installed_runs_from_a_neutral_directory_with_a_copied_profile_set(installed, tmp_path):
    etc = tmp_path / "etc-rpmctl"
    etc.mkdir()
    for name in ("robot.yaml", "drives.yaml", "drive.eds"):
        shutil.copy(ROOT / "profiles" / name, etc / name)
    work = tmp_path / "var-lib-rpmctl"
    work.mkdir()
    prof = str(etc / "robot.yaml")

    r = _run(installed, work, "check", "--profile", prof)
    assert r.returncode == 0, r.stdout + r.stderr
    r = _run(installed, work, "drives", "--profile", prof, "--enable-test", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads(r.stdout)
    assert len(report["drives"]) == 3
    r = _run(installed, work, "track", "line", "--profile", prof, "--standalone", "--json",
             "--output", str(work / "line.mcap"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert (work / "line.mcap").stat().st_size > 0
    assert "Traceback" not in r.stderr


def test_installed_missing_or_broken_eds_is_a_configuration_error(installed, tmp_path):
    etc = tmp_path / "etc"
    etc.mkdir()
    for name in ("robot.yaml", "drives.yaml"):
        shutil.copy(ROOT / "profiles" / name, etc / name)
    r = _run(installed, tmp_path, "drives", "--profile", str(etc / "robot.yaml"))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "drive.eds" in r.stderr and "Traceback" not in r.stderr
    (etc / "drive.eds").write_text("[FileInfo\nthis is not an EDS\n")
    r = _run(installed, tmp_path, "drives", "--profile", str(etc / "robot.yaml"))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "drive.eds" in r.stderr and "Traceback" not in r.stderr
