"""Simulation: worlds, camera renderer, a MAVLink vehicle that behaves like ArduPilot, the scenario
suite and the benchmark harness. The simulator may know the truth; it may import ``companion``, never
the other way round.
"""

import logging

logging.getLogger(__name__).addHandler(logging.NullHandler())
