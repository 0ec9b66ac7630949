# The paper's Fig. 3: every parameter and state known exactly, perfect measurements.
# The controller is fed the true state and the true a, b, d, L1, L2; no filter runs.
mode: perfect
