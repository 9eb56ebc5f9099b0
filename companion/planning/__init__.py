"""Planner, path smoothing, setpoint generation and speed limits."""
