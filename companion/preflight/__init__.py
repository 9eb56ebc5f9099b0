"""``companion preflight``: what an operator runs before a flight (see :mod:`companion.preflight.cli`)."""
