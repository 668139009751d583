"""rpmctl's built-in profiles, simulated builds, trajectories and the drives' EDS.

Installed as package data under the name ``rpmctl_profiles`` (the folder is
``profiles/`` in the repository), so that a non-editable install run from any directory
still finds them: ``rpmctl track line`` resolves ``line`` to
``<this folder>/trajectories/line.yaml``.
"""

from pathlib import Path

PROFILES_DIR = Path(__file__).resolve().parent
