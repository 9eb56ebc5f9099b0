"""Companion-computer daemon for MAVLink vehicles.

Camera + autopilot IMU -> dense metric depth -> elevation map -> safe path -> setpoints, with a
safety gate that holds the vehicle whenever the metric scale cannot be vouched for.
"""

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
