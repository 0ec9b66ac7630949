"""One closed-loop step for all trials (plant, sensors, estimator, controller), its records and metrics."""
