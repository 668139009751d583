"""The one compiled part: the simulator's physics step (hal/sim/_physics.c).

Everything else is in pyproject.toml.  The extension is optional: without a C compiler (or
Python's headers) the install still succeeds and the simulator runs the same model in
Python (hal/sim/physics.py), about 20 us slower per cycle.  -ffp-contract=off keeps the
compiled arithmetic bit for bit that of the Python code (no fused multiply-add).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("rpmctl_hal.sim._physics", ["hal/sim/_physics.c"], optional=True,
                             extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"])])
