"""The installed names belong to this project: ``hal`` is LinuxCNC's (issue 18)."""

import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_a_foreign_hal_shadows_nothing():
    import hal  # the stand-in that conftest.py put first on sys.path

    assert hal.SHADOW == "linuxcnc-stand-in"
    import rpmctl_hal.base
    import rpmctl.loop

    assert Path(rpmctl_hal.base.__file__).resolve().parent == ROOT / "hal"
    # nothing of rpmctl reached for the foreign module
    for name, mod in list(sys.modules.items()):
        if name.startswith(("rpmctl", "rpmctl_hal")):
            assert "hal" not in vars(mod) or vars(mod)["hal"] is not hal, name


def test_no_project_module_imports_plain_hal():
    offenders = []
    for folder in ("rpmctl", "hal", "benchmarks"):
        for py in (ROOT / folder).rglob("*.py"):
            for n, line in enumerate(py.read_text().splitlines(), 1):
                s = line.strip()
                if s.startswith(("import hal", "from hal ", "from hal.")):
                    offenders.append(f"{py.relative_to(ROOT)}:{n}: {s}")
    assert not offenders, "\n".join(offenders)


def test_builtin_profiles_are_package_data():
    prof = importlib.import_module("rpmctl_profiles")
    for rel in ("robot.yaml", "drives.yaml", "drive.eds", "sim/table1.yaml", "trajectories/line.yaml"):
        assert (prof.PROFILES_DIR / rel).is_file(), rel
