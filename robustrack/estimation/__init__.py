"""The estimators (UKF, square-root UKF, EKF) and their registry (robustrack.estimation.estimator)."""
