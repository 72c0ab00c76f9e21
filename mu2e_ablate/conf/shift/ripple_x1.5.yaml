description: every ripple line's amplitude x1.5
scale: {ripple_tune: 1.5}
