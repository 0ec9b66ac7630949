# The paper's second study (Figs. 7-9): only the external end-effector position
# sensor. It cannot tell elbow-up from elbow-down by itself, so the small initial
# angle error of the default prior matters (docs/equations.md#what-the-paper-reports).
sensors:
  joint:
    enabled: false
