# reward -EMA_t, EMA_t = alpha |e_t| + (1 - alpha) EMA_{t-1}
kind: ema
alpha: 0.5
