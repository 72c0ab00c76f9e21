"""Controllers that leave the simulator: a linear spill regulator (PID, PID+R, a linear
actor over the state features) as a fixed-point program, its bit-accurate emulation, the
C99 source a firmware engineer builds, and the cost of one control step.

One description feeds every part (``program.Program``): the numpy emulation
(``emulate``) and the generated C (``c_source``) both walk the same ``FixedPlan``, so the
C check against the emulation's trace (``check.c``) tests the generator, not a second copy
of the arithmetic. docs/deployment.md has the number formats and the cost model.
"""
