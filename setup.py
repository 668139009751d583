"""The two compiled parts: the simulator's physics step (hal/sim/_physics.c) and the
controller's per-cycle numerics (rpmctl/_cycle.c: forward kinematics, Jacobian, closure,
estimator, task-space PD).

Everything else is in pyproject.toml.  Both extensions are optional: without a C compiler (or
Python's headers) the install still succeeds and the same arithmetic runs in Python
(hal/sim/physics.py, rpmctl/control.py and rpmctl/kinematics.py), about 20 and 7 us slower per
cycle.  -ffp-contract=off keeps the compiled arithmetic bit for bit that of the Python code (no
fused multiply-add); -fno-builtin-sin/-cos keeps cos and sin two libm calls, as Python makes
them (no merging into sincos()).
"""

from setuptools import Extension, setup

FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]

setup(ext_modules=[Extension("rpmctl_hal.sim._physics", ["hal/sim/_physics.c"], optional=True,
                             extra_compile_args=FLAGS),
                   Extension("rpmctl._cycle", ["rpmctl/_cycle.c"], optional=True,
                             extra_compile_args=FLAGS + ["-fno-builtin-sin", "-fno-builtin-cos"])])
