# The controllers' resonators stay where they were trained (state.resonator_hz).
description: every ripple line's frequency x1.005 (the mains 0.5 % high)
scale: {ripple_hz: 1.005}
