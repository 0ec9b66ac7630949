# The paper's first study (Figs. 4-6): joint encoders and the external position
# sensor, both at 100 Hz. This is also the default scenario (Scenario()).
# Parameter priors are the paper's Table 5: the true values moved by 10 % up or down.
prior:
  a: {offset_pct: 10, std: 0.06}     # 0.6225 kg m^2 -> 0.68475 (the paper rounds to 0.6845)
  b: {offset_pct: 10, std: 0.01}     # 0.125 -> 0.1375 kg m^2
  d: {offset_pct: -10, std: 0.01}    # 0.1625 -> 0.14625 kg m^2 (the paper: 0.1463)
  L1: {offset_pct: -10, std: 0.05}   # 0.5 -> 0.45 m
  L2: {offset_pct: 10, std: 0.05}    # 0.5 -> 0.55 m
