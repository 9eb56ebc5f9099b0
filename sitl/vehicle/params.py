"""The autopilot's parameter table: ArduPilot names, units and defaults for a small realistic set.

Values are stored as float (MAVLink PARAM_VALUE carries a float whatever the type); integer types
are rounded on set. Order is fixed (index = position), as the parameter protocol requires.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from companion.errors import ContractError

log = logging.getLogger(__name__)

# MAV_PARAM_TYPE values
INT8, INT16, INT32, REAL32 = 2, 4, 6, 9


@dataclass
class Param:
    name: str
    value: float
    ptype: int
    minimum: float = -math.inf
    maximum: float = math.inf


_COMMON: list[tuple[str, float, int, float, float]] = [
    ("SYSID_THISMAV", 1, INT16, 1, 255),
    ("SYSID_MYGCS", 255, INT16, 1, 255),
    ("ARMING_CHECK", 1, INT32, 0, 1e9),
    ("INS_GYRO_FILTER", 20, INT16, 0, 256),
    ("INS_ACCEL_FILTER", 20, INT16, 0, 256),
    ("AHRS_EKF_TYPE", 3, INT8, 0, 11),
    ("EK3_ENABLE", 1, INT8, 0, 1),
    ("GPS_TYPE", 1, INT8, 0, 30),
    ("BATT_CAPACITY", 3300, INT32, 0, 1e7),
    ("FS_GCS_ENABLE", 0, INT8, 0, 7),
    ("LOG_BITMASK", 176126, INT32, 0, 1e9),
    ("SERIAL0_PROTOCOL", 2, INT8, -1, 50),
    ("SR0_POSITION", 0, INT16, 0, 400),
    ("SR0_RAW_SENS", 0, INT16, 0, 400),
]

_COPTER: list[tuple[str, float, int, float, float]] = [
    ("FRAME_CLASS", 1, INT8, 0, 20),
    ("SCHED_LOOP_RATE", 400, INT16, 50, 2000),  # main loop rate [Hz]; caps stream rates at 0.8x
    ("GUID_TIMEOUT", 3.0, REAL32, 0.1, 5.0),  # velocity/accel target timeout [s]
    ("WPNAV_SPEED", 500, REAL32, 10, 2000),  # horizontal speed [cm/s]
    ("WPNAV_SPEED_UP", 250, REAL32, 10, 1000),  # climb speed [cm/s]
    ("WPNAV_SPEED_DN", 150, REAL32, 10, 500),  # descent speed [cm/s]
    ("WPNAV_ACCEL", 250, REAL32, 50, 500),  # horizontal acceleration [cm/s/s]
    ("WPNAV_RADIUS", 200, REAL32, 5, 1000),  # waypoint radius [cm]
    ("PILOT_ACCEL_Z", 250, INT16, 50, 500),  # vertical acceleration [cm/s/s]
    ("ANGLE_MAX", 3000, INT16, 1000, 8000),  # lean angle limit [cdeg]
    ("WP_YAW_BEHAVIOR", 2, INT8, 0, 3),  # 0 never, 1 face next wp, 2 except RTL, 3 along course
    ("ATC_RATE_Y_MAX", 0, REAL32, 0, 1080),  # yaw rate limit [deg/s], 0 = default 90
    ("LAND_SPEED", 50, INT16, 30, 200),  # final descent speed [cm/s]
    ("LAND_ALT_LOW", 1000, INT16, 100, 10000),  # height to slow to LAND_SPEED [cm]
    ("RTL_ALT", 1500, INT32, 200, 300000),  # return altitude [cm]
    ("RTL_ALT_FINAL", 0, INT32, 0, 100000),  # final RTL altitude, 0 = land [cm]
    ("RTL_SPEED", 0, INT16, 0, 2000),  # return speed, 0 = WPNAV_SPEED [cm/s]
    ("DISARM_DELAY", 10, INT8, 0, 127),  # auto-disarm on ground [s]
    ("PILOT_TKOFF_ALT", 0, REAL32, 0, 1000),
]

_ROVER: list[tuple[str, float, int, float, float]] = [
    ("FRAME_CLASS", 1, INT8, 0, 3),
    ("SCHED_LOOP_RATE", 50, INT16, 50, 400),  # main loop rate [Hz]; caps stream rates at 0.8x
    ("CRUISE_SPEED", 2.0, REAL32, 0, 100),  # cruise speed [m/s]
    ("WP_SPEED", 2.0, REAL32, 0, 100),  # waypoint speed [m/s], 0 = CRUISE_SPEED
    ("WP_RADIUS", 2.0, REAL32, 0, 100),  # waypoint radius [m]
    ("ATC_ACCEL_MAX", 1.0, REAL32, 0, 10),  # acceleration [m/s/s]
    ("ATC_DECEL_MAX", 0.0, REAL32, 0, 10),  # deceleration [m/s/s], 0 = ATC_ACCEL_MAX
    ("ATC_STR_RAT_MAX", 120.0, REAL32, 0, 1000),  # turn rate limit [deg/s]
    ("TURN_RADIUS", 0.9, REAL32, 0, 10),  # minimum turning radius [m]
    ("RTL_SPEED", 0.0, REAL32, 0, 100),  # return speed, 0 = WP_SPEED [m/s]
    ("MIS_DONE_BEHAVE", 0, INT8, 0, 3),  # 0 HOLD at mission end
]


class ParamStore:
    """Ordered parameter table. ``get`` by name; ``set`` validates type and range.

    Failure modes: unknown names raise ``KeyError`` in ``get``/``set`` (the protocol layer ignores
    them, as ArduPilot does); non-finite or out-of-range values raise ``ContractError``.
    """

    def __init__(self, vehicle: str) -> None:
        if vehicle not in ("rover", "copter"):
            raise ContractError(f"vehicle must be 'rover' or 'copter', got {vehicle!r}")
        rows = _COMMON + (_COPTER if vehicle == "copter" else _ROVER)
        self._params: list[Param] = [Param(n, float(v), t, lo, hi) for n, v, t, lo, hi in rows]
        self._by_name = {p.name: i for i, p in enumerate(self._params)}

    def __len__(self) -> int:
        return len(self._params)

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def index(self, name: str) -> int:
        return self._by_name[name]

    def by_index(self, index: int) -> Param:
        return self._params[index]

    def get(self, name: str) -> float:
        return self._params[self._by_name[name]].value

    def set(self, name: str, value: float) -> Param:
        p = self._params[self._by_name[name]]
        if not math.isfinite(value):
            raise ContractError(f"parameter {name} must be finite, got {value}")
        if p.ptype != REAL32:
            value = float(round(value))
        if not (p.minimum <= value <= p.maximum):
            raise ContractError(f"parameter {name} must be in [{p.minimum}, {p.maximum}], got {value}")
        p.value = float(value)
        log.info("param %s = %g", name, value)
        return p

    def names(self) -> list[str]:
        return [p.name for p in self._params]
