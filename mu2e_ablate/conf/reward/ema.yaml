# reward -EMA_t, EMA_t = alpha |e_t| + (1 - alpha) EMA_{t-1}
defaults:
  - ema_schema   # the typed schema of this option (config/schema.py)
  - _self_
kind: ema
alpha: 0.5
