"""Calibration: the simulator's disturbance fitted to measured, unregulated spills.

``spill_file`` reads and writes spill files (time and counts, or one column at a stated bin
width) and bins them into the control step; ``forward`` simulates unregulated spills without
the control loop (the same numbers as ``sim.ReducedSpillModel`` with command 0, in one pass);
``spectrum`` reduces spills to the statistics the fit matches (line powers, the noise floor
between the lines, band shares, the SDF distribution); ``fit`` finds the ``sim`` keys whose
simulated statistics match the measured ones; ``preset_writer`` writes the fitted preset.
The method and why: docs/calibration.md.
"""
