import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROFILES = ROOT / "profiles"

# Another project's top-level ``hal`` (LinuxCNC's) ahead of everything, for the whole
# suite: rpmctl's HAL is installed and imported as ``rpmctl_hal`` and must not care.
sys.path.insert(0, str(ROOT / "tests" / "shadow"))


@pytest.fixture(autouse=True)
def _cwd_root(monkeypatch):
    """Every test runs from the repository root, as the README's commands do."""
    monkeypatch.chdir(ROOT)


@pytest.fixture
def profile():
    from rpmctl.config import load_profile

    return load_profile(PROFILES / "robot.yaml")


@pytest.fixture
def build():
    from rpmctl.config import load_sim_build

    return load_sim_build(PROFILES / "sim" / "table1.yaml")
