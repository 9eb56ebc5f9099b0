"""The safety gate: every outgoing command passes through it."""
