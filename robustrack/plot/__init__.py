"""Figures from logs, stores and gain files (never re-simulates)."""
