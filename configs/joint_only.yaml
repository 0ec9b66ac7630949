# The paper's third study (Figs. 10-12): only the joint encoders. a, b, d are
# observable through the dynamics; L1 and L2 enter no measurement, so they stay
# at their priors (0.45 m, 0.55 m) and the tracking error stays of that order.
sensors:
  position:
    enabled: false
