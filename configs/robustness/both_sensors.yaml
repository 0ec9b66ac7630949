# Robustness study (docs/robustness.md): the paper's both sensors case with the true a, b, d, L1, L2 anywhere
# within +-10 % of the nominal plant (Table 2). The filter's prior is the paper's Table 5 (unchanged by the box).
# robustrack worst-case configs/robustness/both_sensors.yaml; robustrack sensitivity configs/robustness/both_sensors.yaml
uncertainty:
  parameters:
    a: {pct: 10}
    b: {pct: 10}
    d: {pct: 10}
    L1_m: {pct: 10}
    L2_m: {pct: 10}
