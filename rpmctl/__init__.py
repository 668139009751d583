"""rpmctl: control daemon for a 2-DOF redundantly actuated planar parallel manipulator."""

__version__ = "0.1.0"
