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


@pytest.fixture
def no_gc_pauses():
    """Real time in this process: no garbage collector pause inside the timed part.  The suite's
    heap holds the garbage of hundreds of rigs (canopen object dictionaries, cyclic): a full
    collection measured 60-190 ms here on an idle machine, longer on a loaded one, and it stops
    every thread of the process (the GIL), the simulated drives' included: longer than the
    drives' SYNC window (50 ms), the loop's stall limit (50 ms), a keep-alive's slack (150 ms),
    the master's TPDO wait in lockstep (0.25 s).  Collected before instead, and off during the
    test, as the real-time runner does in service (rpmctl.runner: collected only while every
    drive is disabled)."""
    import gc

    gc.collect()
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()
