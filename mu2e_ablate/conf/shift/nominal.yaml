# The identity shift: the simulator the controllers were trained on. Its column is the
# ablation table's (robustness checks that it reproduces every record's SDFs exactly).
description: the nominal simulator (the run's own sim)
