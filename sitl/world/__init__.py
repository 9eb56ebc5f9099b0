"""Simulated worlds: procedural or file-defined off-road scenes with exact collision geometry.

Entry points: :func:`generate_world`, :func:`load_scenario`, :class:`World`. Nothing is computed at
import time.
"""

from sitl.world.generate import DIFFICULTIES, SCENARIOS, generate_world
from sitl.world.geometry import LABEL_NAMES
from sitl.world.model import World
from sitl.world.scenario import dump_scenario, load_scenario, world_from_dict
from sitl.world.spec import ScenarioSpec

__all__ = [
    "DIFFICULTIES",
    "LABEL_NAMES",
    "SCENARIOS",
    "ScenarioSpec",
    "World",
    "dump_scenario",
    "generate_world",
    "load_scenario",
    "world_from_dict",
]
