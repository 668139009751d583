"""Regenerate the golden replay logs when a change of behaviour is intended:

    .venv/bin/python tests/data/regenerate.py

Each log is recorded on the lockstep simulator (deterministic), at the 250 Hz test
profile so that it stays under 1.5 MB.  Commit the new files with the change that needs them.
"""

import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent


def main() -> int:
    import os

    os.chdir(ROOT)
    from rpmctl.cli import main as rpmctl

    prof = str(HERE / "profile-250hz.yaml")
    build = str(HERE / "build-line.yaml")
    runs = [
        ["track", "line", "--profile", prof, "--sim-build", build, "--output", str(HERE / "line.mcap"),
         "--standalone", "--no-progress"],
        ["track", "line", "--profile", prof, "--sim-build", build, "--output", str(HERE / "fault.mcap"),
         "--fault", "drive_fault@120:node=2,code=0x2310", "--standalone", "--no-progress"],
    ]
    with tempfile.TemporaryDirectory() as tmp:
        runs.append(["calibrate", "--profile", prof, "--sim-build", "table1", "--path",
                     str(HERE / "calibration_mini.yaml"), "--validation", str(HERE / "validation_mini.yaml"),
                     "--log", str(HERE / "calibration.mcap"), "--output", str(Path(tmp) / "c.yaml"),
                     "--no-line-check", "--standalone", "--no-progress"])
        for argv in runs:
            rc = rpmctl(argv)
            print(f"rpmctl {' '.join(argv[:2])} -> exit {rc}", file=sys.stderr)
            expected = 1 if "--fault" in argv else (0, 1)
            if (rc not in expected) if isinstance(expected, tuple) else rc != expected:
                return 1
    for f in sorted(HERE.glob("*.mcap")):
        print(f"{f.name}: {f.stat().st_size / 1024:.0f} KiB", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
