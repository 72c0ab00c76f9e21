# Macro-particles through the Henon-type map instead of the reduced model. Its cost is per
# spill and particle (docs/performance.md, Robustness), hence few of both: the counting noise
# of 4,000 particles over 430 bins (~9 per bin) lowers every controller's SDF alike, so
# read this column as vs PID.
description: the macro-particle tracking backend (4,000 particles, 2 spills per setting)
set: {backend: tracking, tracking_particles: 4000}
episodes: 2
