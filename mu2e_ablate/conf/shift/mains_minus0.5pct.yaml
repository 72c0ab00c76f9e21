# The controllers' resonators stay where they were trained (state.resonator_hz).
description: every ripple line's frequency x0.995 (the mains 0.5 % low)
scale: {ripple_hz: 0.995}
