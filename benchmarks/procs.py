"""Child processes of the benchmarks and tests (``rpmctl sim``, ``rpmctl serve``)."""

from __future__ import annotations

import subprocess


def end(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM, up to ``timeout`` for the process to finish by itself, then SIGKILL (and reap)."""
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
