"""Scenario files: the pydantic schema, its validation and its resolved numbers (robustrack.config.scenario)."""
