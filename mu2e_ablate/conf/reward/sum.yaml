# reward minus the running sum of |e_t|
kind: sum
alpha: 0.5   # unused by this reward
