"""Setpoints along a path: a carrot (pure-pursuit lookahead) with a trusted-range speed limit.

The generator returns :class:`~companion.types.Setpoint` objects for SET_POSITION_TARGET_LOCAL_NED
(frame LOCAL_NED), never sends them; the safety gate filters them and the MAVLink layer transports
them. Its state: how long the current sharp turn has found every way blocked, where backing up
(for a blocked turn, or with no route) began, and why the latest setpoint stands still.

type_mask (ArduPilot; set bit = ignore):

- copter: position + velocity + yaw (2496); the velocity is ArduPilot's feed-forward. While it
  moves the position is the vehicle's own (ArduPilot then advances it with the velocity): its
  position controller adds the position error x PSC_POSXY_P (1/s) to the feed-forward, so a target
  at the carrot, a lookahead ahead, flew the copter at cruise + about 1.3 m/s, past every speed limit
  below. At the end of the path the position is the path's end, so the copter settles on it;
- rover: velocity only (3559) while moving, velocity + yaw (2535) with zero velocity when stopped.
  With a position ArduPilot Rover ignores velocity and yaw, and a velocity target stops the rover by
  itself 3 s after the stream ends, which is the safer failure. Velocity *with* a yaw (or yaw rate)
  makes ArduPilot Rover drive backwards whenever the velocity's north component is negative (it
  signs the speed with ``vx``, even in LOCAL_NED): a path heading anywhere south of east-west would
  reverse the rover into what it has not seen. Velocity alone gives heading = the velocity's
  direction and a positive speed. A zero velocity carries the current yaw, so a skid-steer rover
  does not pivot to north (the heading of a zero vector).

Speed limit: the vehicle must be able to stop within the range in which depth is trusted (1-sigma
below ``trusted_sigma_m``), after the latency has passed and with a margin:

    latency_s v + v^2 / (2 a) <= R_trusted - margin
    =>  v_max = a (-latency_s + sqrt(latency_s^2 + 2 (R_trusted - margin) / a))

where ``margin = stop_margin_m + footprint radius + clearance_m``: an obstacle at the trusted range
is a lethal cell, and the vehicle's centre has to stop where its inflation begins, not at the cell.

and further limited by the cruise speed, by braking to the path's end (``v <= sqrt(2 a d)``), by
the corners ahead (``v <= sqrt(a_lat R_corner)``, R from :func:`~companion.planning.astar.corner_radii`),
and by what the newest costmap has ahead: the same stopping rule with ``R`` = the distance the body
can move along the commanded direction (a car: along the turning-radius arc it sweeps from its
heading to that direction, then straight) before it touches a lethal cell, and ``stop_margin_m`` as
the margin (the path was planned on an older map; a ditch flagged late, or a route that now doubles
back, must not be driven into while the planner turns the vehicle away).

Sharp turns (rover): a car cannot turn on the spot. When the direction to the carrot is more than
``sharp_turn_deg`` off the heading (the path doubles back, the vehicle escapes an obstacle), the
body sweeps an arc of the turning radius before it points there, and that arc is not the path the
planner checked. The generator checks the arc on the costmap, the short way round first, then the
long way (commanded as a heading a right angle round, so the autopilot turns that way); it drives the
turn at ``sharp_turn_speed_m_s``. When both arcs are blocked it backs up to make room for the turn:
straight back, if the map has seen the ground behind it and it is clear (no camera looks backwards),
or back along the track the vehicle itself came in on (``track_ne_m``), steering to follow it when it
curved; at most ``no_route_back_up_m`` from where the backing began, until the vehicle has driven on
a metre beyond that (a route that flips between ahead and behind must not shuttle it to and fro
along its track); with neither, back on its turning circle over seen, clear ground, the nose coming
round towards the turn (the reverse leg of a three-point turn), within the same budget; else it stops (the planner and the map then have to offer something else; a stop is the safe failure).
A stop that lasts ``stuck_relax_after_s`` (the map did not change its mind) is retried with the
recovery clearance: the same arcs and the same way back, judged on cells no nearer a lethal cell
than the footprint radius plus ``recovery_clearance_m``, without the rest of the clearance margin and
the uncertainty inflation (a rover boxed in by inflated phantoms otherwise waited out its mission
there; with no margin at all, a map a few centimetres off let one graze a trunk). A vehicle still
boxed in after backing up its ``no_route_back_up_m`` gets another stretch back along its own track
after each such wait (a corridor between trees too narrow to turn in, ending at a ditch, held one
for the rest of its mission 2 m back from the ditch).
ArduPilot Rover reverses when a velocity+yaw target's north component is negative, whatever the
heading: a reverse is sent as velocity ``(-v, 0, 0)`` with a yaw (2535), which reads "back up at v,
steering to (or holding) this heading".
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.planning.astar import corner_radii
from companion.planning.config import PlanningConfig
from companion.types import DepthMap, Path, Setpoint

if TYPE_CHECKING:
    from companion.mapping.costmap import Costmap
    from companion.mapping.grid import GridSpec
from companion.vehicle import VehicleConfig

log = logging.getLogger(__name__)

COPTER_MASK_POS_VEL_YAW = 2496
COPTER_MASK_POS_YAW = 2552
COPTER_MASK_VEL_YAW = 2503
ROVER_MASK_VEL_YAW = 2535
ROVER_MASK_VELOCITY = 3559
REVERSE_STEP_M = 1.0  # a rover backs up only where this much of its track behind it is clear [m]
ROVER_MASK_POSITION = 3580
MAV_FRAME_LOCAL_NED = 1


def type_mask_for(kind: str) -> int:
    """The type_mask the setpoint stream uses for a vehicle kind (see the module doc)."""
    if kind == "copter":
        return COPTER_MASK_POS_VEL_YAW
    if kind == "rover":
        return ROVER_MASK_VELOCITY
    raise ContractError(f"vehicle kind must be 'rover' or 'copter', got {kind!r}")


def max_safe_speed(trusted_range_m: float, latency_s: float, decel_m_s2: float, margin_m: float) -> float:
    """Largest v [m/s] with ``latency_s v + v^2 / (2 decel) <= trusted_range_m - margin_m``; 0 if none."""
    if decel_m_s2 <= 0:
        raise ContractError(f"decel_m_s2 must be > 0, got {decel_m_s2}")
    room = trusted_range_m - margin_m
    if room == math.inf:
        return math.inf
    if not room > 0:  # also NaN
        return 0.0
    a, L = decel_m_s2, max(latency_s, 0.0)
    return a * (-L + math.sqrt(L * L + 2.0 * room / a))


def trusted_range_m(depth: DepthMap, sigma_bound_m: float, percentile: float = 95.0,
                    column_fraction: float = 0.5) -> float:
    """Range [m] up to which ``depth`` is trusted: a high percentile of the z-depth of valid pixels with
    1-sigma <= ``sigma_bound_m``, in the central ``column_fraction`` of the image (the direction of
    travel). 0 when no such pixel exists.
    """
    w = depth.intrinsics.width
    c0 = int(round(w * (1.0 - column_fraction) / 2))
    c1 = max(w - c0, c0 + 1)
    d = depth.depth_m[::2, c0:c1:2]
    s = depth.sigma_m[::2, c0:c1:2]
    ok = depth.valid[::2, c0:c1:2] & np.isfinite(d) & (s <= sigma_bound_m)
    if not ok.any():
        return 0.0
    return float(np.percentile(d[ok], percentile))


@dataclass(frozen=True)
class PathProgress:
    """Where the vehicle projects on the path: segment ``index``, arc length ``s_m`` from the start,
    ``remaining_m`` to the end, ``cross_track_m`` distance from the path."""

    index: int
    s_m: float
    remaining_m: float
    cross_track_m: float


def project_on_path(waypoints_ne: NDArray, p_ne: NDArray) -> PathProgress:
    """Closest point of the polyline ``[N, 2]`` to ``p_ne`` [m]."""
    w = np.asarray(waypoints_ne, dtype=np.float64)
    p = np.asarray(p_ne, dtype=np.float64)
    if len(w) == 1:
        d = float(np.hypot(*(p - w[0])))
        return PathProgress(0, 0.0, 0.0, d)
    a, b = w[:-1], w[1:]
    ab = b - a
    L = np.hypot(ab[:, 0], ab[:, 1])
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(L * L, 1e-12), 0.0, 1.0)
    q = a + ab * t[:, None]
    dist = np.hypot(*(q - p).T)
    k = int(np.argmin(dist))
    cum = np.concatenate([[0.0], np.cumsum(L)])
    s = float(cum[k] + t[k] * L[k])
    return PathProgress(k, s, float(cum[-1] - s), float(dist[k]))


def point_at(waypoints_ne: NDArray, down_m: NDArray, s_m: float) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
    """(north/east, down, unit tangent) at arc length ``s_m`` (clamped to the path)."""
    w = np.asarray(waypoints_ne, dtype=np.float64)
    dn = np.asarray(down_m, dtype=np.float64)
    if len(w) == 1:
        return w[0].copy(), float(dn[0]), np.array([1.0, 0.0])
    seg = np.diff(w, axis=0)
    L = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(L)])
    s = min(max(s_m, 0.0), cum[-1])
    k = int(min(np.searchsorted(cum, s, side="right") - 1, len(L) - 1))
    t = 0.0 if L[k] < 1e-12 else (s - cum[k]) / L[k]
    p = w[k] + seg[k] * t
    d = dn[k] + (dn[k + 1] - dn[k]) * t
    tangent = seg[k] / L[k] if L[k] > 1e-12 else np.array([1.0, 0.0])
    return p, float(d), tangent


def chord_is_clear(cost: NDArray, grid: "GridSpec", a_ne: NDArray, b_ne: NDArray) -> bool:
    """True when the straight segment from ``a_ne`` to ``b_ne`` [m] crosses no blocked (non-finite) cell
    of ``cost`` on ``grid`` once it has left the blocked cells it may start in (a vehicle escaping from
    an inflated obstacle starts inside one). Sampled every half cell; outside the grid counts as clear
    (the planner keeps the path itself in the map).
    """
    a = np.asarray(a_ne, dtype=np.float64)
    b = np.asarray(b_ne, dtype=np.float64)
    L = float(np.hypot(*(b - a)))
    n = max(int(math.ceil(L / (0.5 * grid.resolution_m))), 1)
    left_start = False
    for k in range(n + 1):
        q = a + (b - a) * (k / n)
        i, j = grid.cell_of(float(q[0]), float(q[1]))
        if not grid.contains(i, j):
            continue
        free = bool(np.isfinite(cost[i, j]))
        if free:
            left_start = True
        elif left_start:
            return False
    return True


def arc_points(p_ne: NDArray, yaw_rad: float, turn_rad: float, radius_m: float, arc_m: NDArray) -> NDArray[np.float64]:
    """Points ``[N, 2]`` a car at ``p_ne`` heading ``yaw_rad`` reaches after ``arc_m`` ``[N]`` metres on
    its turning circle of ``radius_m``, turning the way ``turn_rad`` says (> 0: right, yaw increasing)."""
    side = 1.0 if turn_rad >= 0 else -1.0
    # centre of the turning circle: a radius to the right (side +1) or left of the heading
    c = np.asarray(p_ne, dtype=np.float64) + side * radius_m * np.array([-math.sin(yaw_rad), math.cos(yaw_rad)])
    psi = yaw_rad + side * np.asarray(arc_m, dtype=np.float64) / radius_m
    return c[None, :] - side * radius_m * np.stack([-np.sin(psi), np.cos(psi)], axis=1)


def free_run_m(clearance: NDArray, grid: "GridSpec", p_ne: NDArray, direction_ne: NDArray, body_radius_m: float,
               max_m: float, yaw_rad: float | None = None, turn_radius_m: float = 0.0) -> float:
    """Distance [m] the body (radius ``body_radius_m``) can move from ``p_ne`` before it touches a
    lethal cell (``clearance``: the costmap's distance to the nearest one), up to ``max_m``: along
    the unit ``direction_ne``, or, for a car (``yaw_rad`` and ``turn_radius_m`` > 0), along what it
    sweeps steering there: an arc of the turning radius from its heading until it points along
    ``direction_ne``, then straight on. A body already nearer than its radius may move while it does
    not close in (leaving is allowed, as in :func:`turn_arc_clear`). Sampled every half cell;
    outside the grid counts as free.
    """
    p = np.asarray(p_ne, dtype=np.float64)
    d = np.asarray(direction_ne, dtype=np.float64)
    step = 0.5 * grid.resolution_m
    n = int(math.ceil(max_m / step))
    s = np.minimum(np.arange(n + 1) * step, max_m)
    if yaw_rad is not None and turn_radius_m > 0:
        err = _wrap(math.atan2(d[1], d[0]) - yaw_rad)
        arc = np.minimum(s, abs(err) * turn_radius_m)  # arc length done, then straight along d
        q = arc_points(p, yaw_rad, err, turn_radius_m, arc) + (s - arc)[:, None] * d[None, :]
    else:
        q = p[None, :] + s[:, None] * d[None, :]
    limit = None
    for k in range(n + 1):
        i, j = grid.cell_of(float(q[k, 0]), float(q[k, 1]))
        if not grid.contains(i, j):
            continue
        c_k = float(clearance[i, j])
        if limit is None:
            limit = min(body_radius_m, c_k - step)
        if c_k < limit:
            return float(s[k])
    return max_m


def turn_arc_clear(cost: NDArray, grid: "GridSpec", p_ne: NDArray, yaw_rad: float, turn_rad: float,
                   radius_m: float, clearance: NDArray | None = None) -> bool:
    """True when a car at ``p_ne`` heading ``yaw_rad`` can turn by ``turn_rad`` (> 0: right, i.e. yaw
    increasing; < 0: left) on a circle of ``radius_m`` without its centre entering a blocked cell of
    ``cost`` (the costmap is inflated by the footprint, so the centre's cells stand for the body).
    Blocked cells the vehicle starts in are ignored until it has left them, as in :func:`chord_is_clear`,
    but with ``clearance`` (the costmap's distance to the nearest lethal cell) only while the arc does
    not bring it closer to the obstacle than where it starts (inside an inflation, turning *into* the
    obstacle must not count as clear).
    """
    n = max(int(math.ceil(abs(turn_rad) * radius_m / (0.5 * grid.resolution_m))), 1)
    qs = arc_points(p_ne, yaw_rad, turn_rad, radius_m, abs(turn_rad) * radius_m * np.arange(n + 1) / n)
    left_start = False
    c0 = None
    for q in qs:
        i, j = grid.cell_of(float(q[0]), float(q[1]))
        if not grid.contains(i, j):
            continue
        if clearance is not None and c0 is None:
            c0 = float(clearance[i, j])
        if np.isfinite(cost[i, j]):
            left_start = True
        elif left_start:
            return False
        elif c0 is not None and float(clearance[i, j]) < c0 - 0.5 * grid.resolution_m:
            return False  # still inside the inflation, and closing in on the obstacle
    return True


def _reverse_setpoint(stamp_s: float, p_ned: NDArray, v: float, yaw_rad: float) -> Setpoint:
    """A rover's "move at ``v`` along the heading" (v < 0: back up; 0: stop) in ArduPilot's encoding:
    velocity ``(v, 0, 0)`` with ``yaw_rad``, the heading to hold or steer to (see the module doc)."""
    return Setpoint(stamp_s, (float(p_ned[0]), float(p_ned[1]), float(p_ned[2])), (v, 0.0, 0.0), float(yaw_rad),
                    ROVER_MASK_VEL_YAW)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class SetpointGenerator:
    """Carrot-following setpoints along the latest path (see the module doc)."""

    def __init__(self, planning: PlanningConfig, vehicle: VehicleConfig):
        planning.validate()
        vehicle.validate()
        self.planning = planning
        self.vehicle = vehicle
        self.type_mask = type_mask_for(vehicle.kind)
        self._boxed_in_since_s: float | None = None  # when the current sharp turn found every way blocked
        self._relaxed_logged = False
        self._back_out_from_ne: NDArray | None = None  # where backing out (no route) began
        self.stop_reason: str | None = None  # why the latest setpoint stands still, when it is known
        self._turn_reverse_from_ne: NDArray | None = None  # where backing up for a blocked turn began

    def _backed_up_m(self, p_ne: NDArray) -> float | None:
        """How far [m] the vehicle is from where backing up for a blocked turn began; None: it has not."""
        a = self._turn_reverse_from_ne
        return None if a is None else float(np.hypot(*(np.asarray(p_ne)[:2] - a)))

    @property
    def stop_reserve_m(self) -> float:
        """Distance [m] the stopping budget keeps short of the trusted range: the vehicle's centre must
        stop outside the obstacle's inflation (footprint radius + clearance margin), plus the margin."""
        return self.planning.stop_margin_m + self.vehicle.footprint_radius_m + self.planning.clearance_m

    def speed_limit(self, trusted_range: float, path: Path | None = None, progress: PathProgress | None = None) -> float:
        """The speed limit [m/s] from trusted range, cruise speed, path end and corners ahead."""
        a = self.vehicle.max_accel_m_s2
        v = min(self.vehicle.max_speed_m_s,
                max_safe_speed(trusted_range, self.planning.latency_s, a, self.stop_reserve_m))
        if path is not None and progress is not None:
            v = min(v, math.sqrt(2.0 * a * max(progress.remaining_m, 0.0)))
            radii = corner_radii(path.waypoints_ne_m)
            w = np.asarray(path.waypoints_ne_m)
            if len(w) > 2:
                cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(w, axis=0).T))])
                for k in range(progress.index + 1, len(w) - 1):
                    d_ahead = cum[k] - progress.s_m
                    if d_ahead < 0:
                        continue
                    v_corner = math.sqrt(self.planning.max_lateral_accel_m_s2 * radii[k])
                    # brake from v to v_corner over d_ahead: v^2 <= v_corner^2 + 2 a d
                    v = min(v, math.sqrt(v_corner**2 + 2.0 * a * d_ahead))
        return max(v, 0.0)

    def _mapped_stop_speed(self, costmap: "Costmap", p_ne: NDArray, direction: NDArray,
                           yaw_rad: float | None = None) -> float:
        """The speed [m/s] from which the vehicle stops, after the latency and with ``stop_margin_m``
        to spare, before its body touches a lethal cell of ``costmap`` along ``direction`` (a rover: or
        hidden ground, ``stop_clearance_m``; with its ``yaw_rad``: along the turning-radius arc it
        sweeps to get there, then straight).
        The path keeps clear of what the map knew when it was planned; this holds for what the newest
        map knows now, before the planner has turned the vehicle away (a ditch seen late, a route that
        now doubles back)."""
        a = self.vehicle.max_accel_m_s2
        reach = self.planning.latency_s * self.vehicle.max_speed_m_s + self.vehicle.max_speed_m_s ** 2 / (2.0 * a)
        car = self.vehicle.kind == "rover" and yaw_rad is not None
        # a rover also stops before hidden ground it may drive (unseen yet, maybe a ditch); a copter flies over it
        clearance = costmap.stop_clearance_m if self.vehicle.kind == "rover" else costmap.clearance_m
        run = free_run_m(clearance, costmap.grid, p_ne, direction, self.vehicle.footprint_radius_m,
                         reach + self.planning.stop_margin_m, yaw_rad if car else None,
                         self.vehicle.turning_radius_m if car else 0.0)
        v = max_safe_speed(run, self.planning.latency_s, a, self.planning.stop_margin_m)
        if v <= 1e-3:
            self.stop_reason = f"mapped obstacle {run:.1f} m ahead"
        return v

    def lookahead_for(self, path_ne: NDArray, down_m: NDArray, p_ne: NDArray, s_m: float,
                      costmap: "Costmap | None") -> float:
        """The carrot distance [m]: ``lookahead_m``, halved (down to ``min_lookahead_m``) while the
        straight chord from the vehicle to the carrot crosses a blocked cell of ``costmap``. Pure pursuit
        cuts the inside of every corner by up to the lookahead; next to an inflated obstacle that cut
        takes the body into it, so the carrot comes closer there and the vehicle follows the path itself.
        """
        L = self.planning.lookahead_m
        if costmap is None:
            return L
        L_min = min(self.planning.min_lookahead_m, L)
        while L > L_min:
            c, _, _ = point_at(path_ne, down_m, s_m + L)
            if chord_is_clear(costmap.cost, costmap.grid, p_ne, c):
                return L
            L = max(0.5 * L, L_min)
        return L

    def _sharp_turn(self, direction: NDArray, v: float, p_ne: NDArray, yaw: float, costmap: "Costmap",
                    track_ne_m: NDArray | None, stamp_s: float) -> tuple[NDArray, float]:
        """Direction and speed through a sharp turn (see the module doc); unchanged below the threshold.
        A negative speed means: back up, steering to the returned direction's heading.

        Boxed in on the inflated costmap (no arc either way, no way back), the vehicle waits
        ``stuck_relax_after_s`` for the map to change its mind, then tries the same manoeuvres with
        the recovery clearance (:meth:`_recovery_cost`): slowly, and never through a cell nearer a
        lethal one than the footprint radius plus ``recovery_clearance_m``. The wait restarts with
        the next sharp turn.
        """
        err = _wrap(math.atan2(direction[1], direction[0]) - yaw)
        if abs(err) <= math.radians(self.planning.sharp_turn_deg):
            self._boxed_in_since_s = None
            self._relaxed_logged = False
            return direction, v
        v = min(v, self.planning.sharp_turn_speed_m_s)
        d, s = self._turn_options(direction, v, p_ne, yaw, err, costmap, costmap.cost, track_ne_m)
        if s != 0.0:
            return d, s
        if self._boxed_in_since_s is None:
            self._boxed_in_since_s = stamp_s
        if stamp_s - self._boxed_in_since_s < self.planning.stuck_relax_after_s:
            return direction, 0.0
        backed = self._backed_up_m(p_ne)
        if backed is not None and backed >= self.planning.no_route_back_up_m:
            # it backed up its stretch and is still boxed in (a corridor too narrow to turn in, a
            # ditch across its end): another stretch back along its own track, after another wait
            log.info("boxed in after backing up %.1f m: backing up further along the track",
                     self.planning.no_route_back_up_m)
            self._turn_reverse_from_ne = None
            self._boxed_in_since_s = stamp_s
            return direction, 0.0
        d, s = self._turn_options(direction, v, p_ne, yaw, err, costmap, self._recovery_cost(costmap), track_ne_m)
        if s != 0.0 and not self._relaxed_logged:
            self._relaxed_logged = True
            log.info("boxed in for %.1f s: turning with the recovery clearance", stamp_s - self._boxed_in_since_s)
        return d, s

    def _turn_options(self, direction: NDArray, v: float, p_ne: NDArray, yaw: float, err: float,
                      costmap: "Costmap", cost: NDArray, track_ne_m: NDArray | None) -> tuple[NDArray, float]:
        """The short way round, the long way, backing up, or stopping (speed 0), judged on ``cost``."""
        R = self.vehicle.turning_radius_m
        if turn_arc_clear(cost, costmap.grid, p_ne, yaw, err, R, costmap.clearance_m):
            return direction, v
        long_way = err - math.copysign(2.0 * math.pi, err)
        if turn_arc_clear(cost, costmap.grid, p_ne, yaw, long_way, R, costmap.clearance_m):
            psi = yaw + math.copysign(math.pi / 2, long_way)
            log.debug("sharp turn of %.0f deg blocked the short way: turning the long way", math.degrees(err))
            return np.array([math.cos(psi), math.sin(psi)]), v
        backed = self._backed_up_m(p_ne)
        budget_left = backed is None or backed < self.planning.no_route_back_up_m
        back_yaw = self._reverse_heading(costmap, cost, p_ne, yaw, track_ne_m) if budget_left else None
        if back_yaw is None and budget_left:
            back_yaw = self._reverse_arc_heading(costmap, cost, p_ne, yaw, err)
        if back_yaw is not None:
            log.debug("sharp turn of %.0f deg blocked both ways: backing up", math.degrees(err))
            if backed is None:
                self._turn_reverse_from_ne = np.array(p_ne, dtype=np.float64)
            return np.array([math.cos(back_yaw), math.sin(back_yaw)]), -min(v, self.planning.sharp_turn_speed_m_s)
        log.debug("sharp turn of %.0f deg blocked both ways: stopping", math.degrees(err))
        self.stop_reason = f"boxed in: a {abs(math.degrees(err)):.0f} deg turn blocked both ways, no way back"
        return direction, 0.0

    def _reverse_heading(self, costmap: "Costmap", cost: NDArray, p_ne: NDArray, yaw: float,
                         track_ne_m: NDArray | None) -> float | None:
        """The heading to hold while backing up, or None where the vehicle may not back up: its own
        heading over seen ground clear on ``cost`` straight behind it, else the heading that takes its
        rear back along its own track (see :meth:`_reverse_along_track`)."""
        if self._behind_known_and_clear(costmap, cost, p_ne, yaw):
            return yaw
        return self._reverse_along_track(track_ne_m, p_ne, yaw, math.radians(self.planning.sharp_turn_deg))

    def _reverse_arc_heading(self, costmap: "Costmap", cost: NDArray, p_ne: NDArray, yaw: float,
                             err: float) -> float | None:
        """The heading to steer to while backing up on the turning circle, the rear swinging so that the
        nose comes round towards the turn of ``err`` (the short way, else the long way): the reverse leg
        of a three-point turn, over ``REVERSE_STEP_M`` plus the blocking radius of seen ground clear on
        ``cost`` (no camera looks backwards). None where neither arc is clear."""
        R = self.vehicle.turning_radius_m
        if R <= 0:
            return None
        s = self._reverse_samples(costmap)
        for sign in (math.copysign(1.0, err), -math.copysign(1.0, err)):
            # backing up with the yaw growing by ``sign``: the circle on the other side, run backwards
            if self._seen_and_clear(costmap, cost, arc_points(p_ne, yaw, -sign, R, -s), s):
                return _wrap(yaw + sign * REVERSE_STEP_M / R)
        return None

    def back_out(self, position_ned_m: tuple[float, float, float], stamp_s: float, yaw_rad: float,
                 costmap: "Costmap", track_ne_m: NDArray | None = None) -> Setpoint:
        """A rover with no route from where it stands (the planner has failed for a while): back up
        along its own track or straight back over seen ground clear by the recovery clearance, at
        most ``no_route_back_up_m`` since the planner last found a route, then stop. Near obstacles
        and unseen (hidden) ground are judged relative to the vehicle, so a metre or two back often
        reopens a route that the map closed around it.
        """
        p = np.asarray(position_ned_m, dtype=np.float64)
        if self._back_out_from_ne is None:
            self._back_out_from_ne = p[:2].copy()
        v, yaw, why = 0.0, yaw_rad, f"no route: backed out {self.planning.no_route_back_up_m:.1f} m"
        if float(np.hypot(*(p[:2] - self._back_out_from_ne))) < self.planning.no_route_back_up_m:
            back_yaw = self._reverse_heading(costmap, self._recovery_cost(costmap), p[:2], yaw_rad, track_ne_m)
            if back_yaw is None:
                why = "no route, and no way back"
            else:
                v, yaw, why = -self.planning.sharp_turn_speed_m_s, back_yaw, None
        self.stop_reason = why
        return _reverse_setpoint(stamp_s, p, v, yaw)

    def _recovery_cost(self, costmap: "Costmap") -> NDArray[np.float32]:
        """``costmap`` blocked only nearer a lethal cell than the footprint radius plus
        ``recovery_clearance_m`` (no sigma inflation, the rest of the margin dropped): what a
        boxed-in vehicle's recoveries are judged on."""
        r = self.vehicle.footprint_radius_m + self.planning.recovery_clearance_m
        return np.where(costmap.clearance_m >= r, np.float32(1.0), np.float32(np.inf)).astype(np.float32)

    @staticmethod
    def _reverse_samples(costmap: "Costmap") -> NDArray[np.float64]:
        """Distances [m] every half cell over ``REVERSE_STEP_M`` plus the blocking radius: what a
        backing-up check samples."""
        L = REVERSE_STEP_M + costmap.robot_radius_m
        n = max(int(math.ceil(L / (0.5 * costmap.grid.resolution_m))), 1)
        return L * np.arange(n + 1) / n

    @staticmethod
    def _seen_and_clear(costmap: "Costmap", cost: NDArray, qs: NDArray, s: NDArray) -> bool:
        """True when every point ``qs`` ``[N, 2]`` (``s`` [m] along the way back) lies in the map, free
        on ``cost`` and *seen* beyond the first half metre (no camera looks backwards: only what the
        map saw earlier counts, never unknown ground)."""
        g = costmap.grid
        for d, q in zip(s, qs):
            i, j = g.cell_of(float(q[0]), float(q[1]))
            if not g.contains(i, j) or (d > 0.5 and (not np.isfinite(cost[i, j]) or costmap.unknown[i, j])):
                return False
        return True

    def _behind_known_and_clear(self, costmap: "Costmap", cost: NDArray, p_ne: NDArray, yaw: float) -> bool:
        """True when the track straight behind the vehicle, ``REVERSE_STEP_M`` plus the blocking radius,
        is seen and clear (:meth:`_seen_and_clear`)."""
        s = self._reverse_samples(costmap)
        qs = np.asarray(p_ne, dtype=np.float64) - s[:, None] * np.array([math.cos(yaw), math.sin(yaw)])
        return self._seen_and_clear(costmap, cost, qs, s)

    @staticmethod
    def _reverse_along_track(track_ne_m: NDArray | None, p_ne: NDArray, yaw: float, max_turn_rad: float,
                             tol_m: float = 0.25) -> float | None:
        """The heading that backs the vehicle along its own recent track (``track_ne_m`` ``[N, 2]``,
        oldest first), or None. It drove there, so it can back up there, whatever the map now says of
        an inflation or unseen cells; a car that came in on a curve reverses on it, steering.

        The target is the newest track point ``REVERSE_STEP_M`` or more behind the vehicle (within 60
        degrees of straight back; half that on a shorter track: a rover boxed in 0.8 m after its
        start had no way back and waited three minutes for the map to change); the straight chord to it must stay within ``tol_m`` of the track
        (the vehicle is on it and the track does not bend away), and the heading that points the rear
        at it, ``atan2(p - q)``, may differ from the current one by at most ``max_turn_rad`` (the nose
        swings out by no more than a sharp turn's worth).
        """
        if track_ne_m is None or len(track_ne_m) < 2:
            return None
        tr = np.asarray(track_ne_m, dtype=np.float64)[:, :2]
        rel = tr - p_ne
        dist = np.hypot(rel[:, 0], rel[:, 1])
        back = -(rel @ np.array([math.cos(yaw), math.sin(yaw)]))  # distance behind the vehicle
        cand = np.flatnonzero((dist >= REVERSE_STEP_M) & (back >= 0.5 * dist))
        if not len(cand):  # a short track (just started): half a step of it will do
            cand = np.flatnonzero((dist >= 0.5 * REVERSE_STEP_M) & (back >= 0.5 * dist))
        if not len(cand):
            return None
        q = tr[cand[-1]]
        for f in np.linspace(0.0, 1.0, 9):
            x = p_ne + f * (q - p_ne)
            if float(np.min(np.hypot(tr[:, 0] - x[0], tr[:, 1] - x[1]))) > tol_m:
                return None
        heading = math.atan2(p_ne[1] - q[1], p_ne[0] - q[0])
        return heading if abs(_wrap(heading - yaw)) <= max_turn_rad else None

    def step(self, path: Path, position_ned_m: tuple[float, float, float], stamp_s: float,
             trusted_range: float, yaw_rad: float | None = None, costmap: "Costmap | None" = None,
             track_ne_m: NDArray | None = None) -> Setpoint:
        """The setpoint for the vehicle at ``position_ned_m`` following ``path``.

        ``trusted_range`` [m] from :func:`trusted_range_m`; ``yaw_rad`` (current yaw) is held when the
        path gives no direction; ``costmap`` (optional, the latest) shortens the lookahead where the
        chord to the carrot would cut through an inflated obstacle (:meth:`lookahead_for`). Raises
        ContractError on an empty path.
        """
        w = np.asarray(path.waypoints_ne_m, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 2 or len(w) == 0:
            raise ContractError(f"path waypoints must be [N>=1, 2], got {w.shape}")
        self._back_out_from_ne = None
        p = np.asarray(position_ned_m, dtype=np.float64)
        backed = self._backed_up_m(p)
        if backed is not None and backed > self.planning.no_route_back_up_m + REVERSE_STEP_M:
            self._turn_reverse_from_ne = None  # it drove on: the next blocked turn may back up again
        prog = project_on_path(w, p[:2])
        v = self.speed_limit(trusted_range, path, prog)
        self.stop_reason = None
        if not v > 0:
            self.stop_reason = ("at the end of the path" if prog.remaining_m <= self.planning.goal_tolerance_m
                                else f"trusted depth range {trusted_range:.1f} m leaves no room to move")
        lookahead = self.lookahead_for(w, path.down_m, p[:2], prog.s_m, costmap)
        carrot_ne, carrot_down, tangent = point_at(w, path.down_m, prog.s_m + lookahead)
        to_carrot = carrot_ne - p[:2]
        dist = float(np.hypot(*to_carrot))
        at_end = prog.remaining_m <= self.planning.goal_tolerance_m and dist <= self.planning.goal_tolerance_m
        if at_end:
            v = 0.0
            self.stop_reason = "at the end of the path"
        direction = to_carrot / dist if dist > 1e-6 else tangent
        if self.vehicle.kind == "rover" and yaw_rad is not None and costmap is not None and v > 0:
            direction, v = self._sharp_turn(direction, v, p[:2], float(yaw_rad), costmap, track_ne_m, stamp_s)
            if v < 0:  # back up, holding ``direction``'s heading (see the module doc for the encoding)
                self.stop_reason = None
                return _reverse_setpoint(stamp_s, p, v, math.atan2(direction[1], direction[0]))
        v_h = min(v, dist / max(self.planning.latency_s, 0.1)) if dist < lookahead else v
        if costmap is not None and v_h > 0:
            v_h = min(v_h, self._mapped_stop_speed(costmap, p[:2], direction,
                                                   None if yaw_rad is None else float(yaw_rad)))
        if v_h > 1e-3:
            self.stop_reason = None
        vel_ne = direction * v_h
        if self.vehicle.kind == "copter":
            dz = carrot_down - p[2]
            horizon_s = max(dist / max(v_h, 0.1), 0.5)
            vd = float(np.clip(dz / horizon_s, -self.planning.max_climb_m_s, self.planning.max_climb_m_s))
            if at_end:  # settle on it
                target = (float(carrot_ne[0]), float(carrot_ne[1]), float(carrot_down))
            else:  # the feed-forward flies (or stops it here); a position ahead would add to it
                target = (float(p[0]), float(p[1]), float(p[2]))
        else:
            vd = 0.0
            target = (float(carrot_ne[0]), float(carrot_ne[1]), float(p[2]))
        if dist > 1e-3 and v_h > 1e-3:
            yaw = math.atan2(direction[1], direction[0])
        elif yaw_rad is not None:
            yaw = float(yaw_rad)
        else:
            yaw = math.atan2(tangent[1], tangent[0])
        mask = self.type_mask
        if self.vehicle.kind == "rover" and not v_h > 1e-3:
            vel_ne = np.zeros(2)
            mask = ROVER_MASK_VEL_YAW
        return Setpoint(stamp_s, target, (float(vel_ne[0]), float(vel_ne[1]), vd), yaw, mask)
