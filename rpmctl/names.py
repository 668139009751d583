"""Names of the built-in files, and a way out when a name is wrong: ``track lien`` says
which trajectories exist and that ``line`` is the close one."""

from __future__ import annotations

import difflib
from pathlib import Path

from rpmctl_profiles import PROFILES_DIR

FOLDERS = {"trajectories": ("trajectory", "trajectories"), "sim": ("simulated build", "simulated builds")}


def builtin_names(folder: str, suffix: str = ".yaml") -> list[str]:
    """The names of the files shipped in ``profiles/<folder>`` (without the suffix)."""
    root = PROFILES_DIR / folder
    return sorted(p.name[: -len(suffix)] for p in root.glob(f"*{suffix}")) if root.is_dir() else []


def unknown_name_message(name: str, folder: str, extra: tuple[str, ...] = ()) -> str:
    """``lien: no such file, and no built-in trajectory of that name (did you mean 'line'?); built-in: ...``"""
    names = sorted(set(builtin_names(folder)) | set(extra))
    one, many = FOLDERS.get(folder, (folder, folder))
    close = difflib.get_close_matches(Path(name).stem, names, n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return (f"{name}: no such file, and no built-in {one} of that name{hint}; built-in {many}: "
            f"{', '.join(names) or 'none'}")
