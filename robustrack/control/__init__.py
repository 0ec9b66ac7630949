"""The controller the loop runs and the robust gain's synthesis (LMI)."""
