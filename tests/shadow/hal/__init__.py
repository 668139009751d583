"""A stand-in for another project's top-level ``hal`` (LinuxCNC's Python bindings are
imported as ``hal``).  tests/conftest.py puts this folder first on sys.path for the whole
suite: rpmctl must import its own HAL as ``rpmctl_hal`` and never see this one."""

SHADOW = "linuxcnc-stand-in"


def component(name):  # the shape of LinuxCNC's API, nothing more
    raise RuntimeError(f"this is not rpmctl's HAL: hal.component({name!r})")
