"""The perception and mapping stages as calls on explicit inputs.

The daemon's stage threads gather these inputs from the link, the camera and each other's newest
outputs, then call :func:`perceive` and :func:`map_and_plan`; ``companion replay`` builds the same
inputs from a recording and calls the same functions in the recorded order. Nothing here reads a
link or another stage's mailbox (the clock only to time itself), so the same inputs give the same outputs either way.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, replace
from functools import cached_property, partial
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from companion import clock
from companion.errors import CameraError, PlanningError
from companion.perception.ground_prior import flat_ground_points, level_ground_mask, mapped_ground_points
from companion.types import DepthMap, Frame, Path as PlanPath, RelativeDepth, ScaleConsensus, SparsePoints, Verdict

EMULATOR_ATTACHMENT = "emulator_inv_depth"
ORACLE_ATTACHMENT = "oracle_depth_m"


@dataclass(frozen=True)
class RangefinderReading:
    """A fresh downward rangefinder reading [m] (the body's down axis, from the body origin)."""

    distance_m: float
    min_m: float
    max_m: float


@dataclass(frozen=True)
class PerceptionInputs:
    """What perception turns one frame into metric depth from.

    ``rel`` the network's relative depth of ``frame`` (None: the oracle, whose true depth rides on the
    frame); ``points`` the frame's metric points from the odometry (empty when they came too late);
    ``camera_height_on_ground_m`` set while the vehicle stands on the ground; ``home_ned_m`` the home
    point (None before the autopilot sends it); ``costmap`` the newest costmap at the time (None
    before the first); ``vio_baseline`` the VIO's and the EKF's displacement over the same recent
    window [m] for the VIO-vs-EKF check (None: no such check: the EKF-triangulation source, an
    autopilot fusing the companion's own ODOMETRY, or no continuous window yet).
    """

    frame: Frame
    T_world_body: NDArray[np.float64]
    rel: RelativeDepth | None
    points: SparsePoints
    camera_height_on_ground_m: float | None
    ekf_ok: bool
    rangefinder: RangefinderReading | None
    home_ned_m: tuple[float, float, float] | None
    costmap: Any
    vio_baseline: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None


@dataclass(frozen=True)
class PerceptionResult:
    depth: DepthMap
    consensus: ScaleConsensus
    ms: dict[str, float]  # ground_prior, depth, scale_checks [ms]


@dataclass(frozen=True)
class MappingInputs:
    """What mapping and planning take from one depth map: the vehicle's position then, the newest scale
    consensus then (None before the first), the goal (None: map only) and the camera's height while the
    vehicle stands on the ground."""

    depth: DepthMap
    position_ned_m: tuple[float, float, float]
    scale: ScaleConsensus | None
    goal_ne_m: tuple[float, float] | None
    camera_height_on_ground_m: float | None
    fence: Any = None  # mission.fence.Fence from the autopilot (None: none): outside it is lethal


@dataclass(frozen=True)
class MappingResult:
    """``costmap`` None: the depth map was not fused (its scale verdict was "failed"); ``path`` None with
    ``plan_error`` set: the planner found no route (``plan_error`` None and no path: no goal)."""

    costmap: Any
    trusted_range_m: float | None
    path: PlanPath | None
    plan_error: str | None
    ms: dict[str, float]  # map_costmap, plan [ms]


def oracle_depth_map(frame: Frame, T_world_cam: NDArray[np.float64], max_range_m: float) -> DepthMap:
    """Simulation upper bound: the simulator's *true* depth, explicitly named ``oracle``."""
    d = frame.attachments.get(ORACLE_ATTACHMENT)
    if d is None:
        raise CameraError(f"frame {frame.frame_no} carries no '{ORACLE_ATTACHMENT}': start the simulator with the oracle attached")
    d = np.asarray(d, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0) & (d <= max_range_m)
    depth = np.where(valid, d, np.nan).astype(np.float32)
    sigma = np.where(valid, 0.01 * d, np.nan).astype(np.float32)
    return DepthMap(frame.stamp_s, depth, sigma, valid, frame.intrinsics, T_world_cam, "oracle")


def camera_height_on_ground_m(cfg: Any, landed_state: str | None) -> float | None:
    """The camera's height above the ground while the vehicle stands on it (None when airborne or
    when the mounting puts the camera at or below the body origin, which sits on the ground)."""
    on_ground = cfg.vehicle.kind == "rover" or landed_state == "on_ground"
    h = -float(cfg.camera.position_body_m[2])
    return h if on_ground and h > 0.05 else None


def rangefinder_args(rf: RangefinderReading | None, frame: Frame) -> dict[str, Any]:
    """The downward rangefinder for the scale check (none without a reading): its axis (the body's
    down axis) and position (the body origin) in the camera frame, its reading and limits."""
    if rf is None:
        return {}
    R_cb = frame.T_body_cam[:3, :3].T
    return {"rangefinder_m": rf.distance_m, "rangefinder_ray_cam": R_cb @ np.array([0.0, 0.0, 1.0]),
            "rangefinder_origin_cam_m": -R_cb @ frame.T_body_cam[:3, 3],
            "rangefinder_limits_m": (rf.min_m, rf.max_m)}


def camera_height_above_home_m(home_ned_m: tuple[float, float, float] | None, T_world_cam: NDArray) -> float | None:
    """Camera height above the home point's level [m] (None without home or outside 0.5-15 m)."""
    if home_ned_m is None:
        return None
    h = float(home_ned_m[2] - T_world_cam[2, 3])
    return h if 0.5 <= h <= 15.0 else None


def takeoff_ground(cfg: Any, frame: Frame, T_world_cam: NDArray, home_ned_m: tuple[float, float, float] | None,
                   costmap: Any) -> tuple[float | None, Any]:
    """An airborne copter's camera height above its take-off point (home, where it stood: EKF) and
    where the lower image's rays meet the mapped ground with the map's relief hung from that point
    (the take-off ground check; None, None for a rover or without home or height)."""
    if cfg.vehicle.kind != "copter":
        return None, None
    h = camera_height_above_home_m(home_ned_m, T_world_cam)
    if h is None or costmap is None or home_ned_m is None:
        return h, None
    cc = cfg.depth.checks
    return h, mapped_ground_points(
        frame.intrinsics, T_world_cam[:3, :3], h, T_world_cam, costmap.ground_up_at,
        np.asarray(home_ned_m, dtype=np.float64), usable_at=partial(costmap.level_at, tol_m=math.inf, unknown=False),
        lower_fraction=cc.ground_region_rows, stride_px=cc.ground_stride_px, anchor_radius_m=cc.takeoff_anchor_radius_m)


class GroundPrior:
    """The metric points one frame's fit gets (:func:`ground_prior`): ``points`` the frame's own (or,
    airborne without them, the hover prior's); ``bootstrap`` True when they are fewer than the fit
    needs. On the ground, :meth:`prior_points` gives the flat-ground prior's, which join the fit while
    the frame's own do not pin the scale, and :meth:`level_mask` the pixels whose flat-ground hit the
    map does not contradict (None without a map; the ground-plane check uses it where the map knows
    nothing at the wheels). Both are made on the first call only: most frames need neither."""

    def __init__(self, points: SparsePoints, bootstrap: bool,
                 make_level: Callable[[], NDArray[np.bool_] | None] | None = None,
                 make_prior: Callable[[NDArray[np.bool_] | None], SparsePoints] | None = None) -> None:
        self.points = points
        self.bootstrap = bootstrap
        self._make_level = make_level
        self._make_prior = make_prior

    @cached_property
    def _level(self) -> NDArray[np.bool_] | None:
        return None if self._make_level is None else self._make_level()

    @cached_property
    def _prior(self) -> SparsePoints | None:
        return None if self._make_prior is None else self._make_prior(self._level)

    def level_mask(self) -> NDArray[np.bool_] | None:
        return self._level

    def prior_points(self) -> SparsePoints | None:
        return self._prior


@dataclass(frozen=True)
class GroundReference:
    """What the map predicts the ground-plane checks should see (:func:`ground_reference`): where the
    lower image's rays meet the mapped ground (``mapped``, on the ground; None: assume level) and, for
    an airborne copter, its camera height above the take-off point with the take-off ground."""

    mapped: Any
    h_takeoff: float | None
    takeoff: Any


def ground_prior(cfg: Any, frame: Frame, T_world_body: NDArray[np.float64], points: SparsePoints,
                 camera_height_on_ground: float | None, costmap: Any,
                 home_ned_m: tuple[float, float, float] | None) -> GroundPrior:
    """The fit's points of one frame (no state: the daemon's perception stage and ``companion bench
    pipeline`` call it alike)."""
    T_wc = T_world_body @ frame.T_body_cam
    # on the ground, the flat ground near the vehicle is a metric reference too: it constrains
    # the fit where motion gives no parallax yet (standing still, driving straight at the points)
    bootstrap = len(points) < cfg.depth.fit.min_points
    mount_h = camera_height_on_ground
    if mount_h is not None:
        K, R_bc = frame.intrinsics, frame.T_body_cam[:3, :3]
        level = None if costmap is None else partial(level_ground_mask, K, R_bc, mount_h, T_wc, costmap.level_at)
        return GroundPrior(points, bootstrap, level,
                           lambda mask: flat_ground_points(K, R_bc, mount_h, frame.stamp_s, pixel_mask=mask))
    if bootstrap:
        # airborne without parallax (hovering): the ground near home as a flat plane under
        # gravity, a weaker prior (terrain relief), used only until tracks give points again
        h_home = camera_height_above_home_m(home_ned_m, T_wc)
        if h_home is not None:
            points = flat_ground_points(frame.intrinsics, T_wc[:3, :3], h_home, frame.stamp_s,
                                        max_depth_m=2.0 * h_home, slope_sigma_rad=0.15)
    return GroundPrior(points, bootstrap)


def ground_reference(cfg: Any, frame: Frame, T_world_body: NDArray[np.float64],
                     camera_height_on_ground: float | None, costmap: Any,
                     home_ned_m: tuple[float, float, float] | None) -> GroundReference:
    """The ground-plane checks' references of one frame from the map (no state)."""
    T_wb = T_world_body
    T_wc = T_wb @ frame.T_body_cam
    mount_h = camera_height_on_ground
    if mount_h is None:
        return GroundReference(None, *takeoff_ground(cfg, frame, T_wc, home_ned_m, costmap))
    if costmap is None:
        return GroundReference(None, None, None)
    cc = cfg.depth.checks
    # only ground the map saw from elsewhere judges this view's depth: a map made from the very
    # viewpoint of the depth took in its errors (a rover standing at its start; docs/perception.md)
    seen_elsewhere = partial(costmap.ground_up_at, seen_away_from_ne_m=T_wc[:2, 3],
                             min_baseline_m=cc.ground_view_baseline_m)
    # the body origin sits on the ground (see camera_height_on_ground_m): the wheels' contact
    return GroundReference(mapped_ground_points(
        frame.intrinsics, frame.T_body_cam[:3, :3], mount_h, T_wc, seen_elsewhere, T_wb[:3, 3],
        usable_at=partial(costmap.level_at, tol_m=math.inf, unknown=False),  # known, no obstacle
        lower_fraction=cc.ground_region_rows, stride_px=cc.ground_stride_px), None, None)


def perceive(cfg: Any, estimator: Any, inp: PerceptionInputs) -> PerceptionResult:
    """Relative depth + metric points -> scale fit + filter + edge mask -> :class:`DepthMap`, and the
    scale checks -> :class:`ScaleConsensus` (``estimator``: a MetricDepthEstimator, updated)."""
    frame = inp.frame
    T_wc = inp.T_world_body @ frame.T_body_cam
    t2 = clock.now()
    gp = ground_prior(cfg, frame, inp.T_world_body, inp.points, inp.camera_height_on_ground_m, inp.costmap,
                      inp.home_ned_m)
    ref = ground_reference(cfg, frame, inp.T_world_body, inp.camera_height_on_ground_m, inp.costmap, inp.home_ned_m)
    t3 = clock.now()
    rel = inp.rel
    dm = (oracle_depth_map(frame, T_wc, cfg.depth.max_range_m) if rel is None
          else estimator.update(rel, gp.points, T_wc, frame.intrinsics, prior=gp.prior_points))
    t4 = clock.now()
    if rel is None:
        consensus = ScaleConsensus(frame.stamp_s, Verdict.HEALTHY, (), ("oracle depth",))
    else:
        consensus = estimator.check_scale(dm, mounting_height_m=inp.camera_height_on_ground_m, ekf_healthy=inp.ekf_ok,
                                          ground_mask=gp.level_mask() if ref.mapped is None else None,
                                          mapped_ground=ref.mapped,
                                          height_above_takeoff_m=ref.h_takeoff, takeoff_ground=ref.takeoff,
                                          include_vio=inp.vio_baseline is not None,
                                          vio_displacement_m=None if inp.vio_baseline is None else inp.vio_baseline[0],
                                          ekf_displacement_m=None if inp.vio_baseline is None else inp.vio_baseline[1],
                                          **rangefinder_args(inp.rangefinder, frame))
        if gp.bootstrap and consensus.verdict is Verdict.HEALTHY:
            # without points from motion the ground-plane check compares the prior with itself:
            # not an independent vouch, so slow motion only until parallax gives points
            consensus = replace(consensus, verdict=Verdict.DEGRADED,
                                reasons=consensus.reasons + ("scale from the flat-ground prior only",))
    t5 = clock.now()
    return PerceptionResult(dm, consensus, {"ground_prior": (t3 - t2) * 1e3, "depth": (t4 - t3) * 1e3,
                                            "scale_checks": (t5 - t4) * 1e3})


def sensing_range_m(cfg: Any, dm: DepthMap, camera_height_on_ground: float | None) -> float:
    """The range the speed limit lets the vehicle stop within: where depth is trusted, and for a
    rover no further than where a ditch ``mapping.negative_obstacle_width_m`` wide is first flagged
    as hidden ground (a forward camera low over the ground sees one late)."""
    from companion.mapping.ground import hidden_ground_range_m
    from companion.planning.setpoints import trusted_range_m

    r = trusted_range_m(dm, cfg.planning.trusted_sigma_m)
    h = camera_height_on_ground if cfg.vehicle.kind == "rover" else None
    if h is not None:
        m = cfg.mapping
        r = min(r, hidden_ground_range_m(m.negative_obstacle_width_m, h, m.cloud_stride_px / dm.intrinsics.fy,
                                         m.hidden_min_gap_m, m.hidden_spacing_factor,
                                         math.radians(m.hidden_edge_loss_deg)))
    return r


def map_and_plan(cfg: Any, mapper: Any, planner: Any, inp: MappingInputs) -> MappingResult:
    """Depth map -> elevation map -> traversability -> costmap -> plan (A*) to the goal.

    Depth whose metric scale the checks refute (the newest consensus, of this frame or a later one,
    says "failed") is not fused: it would put obstacles and ground at the wrong ranges and heights,
    and the cells it wrote would outlive the failure (the gate holds meanwhile, on the scale and then
    on the map's age).
    """
    dm = inp.depth
    s = inp.scale
    if s is not None and s.stamp_s >= dm.stamp_s and s.verdict is Verdict.FAILED:
        return MappingResult(None, None, None, None, {})
    t0 = clock.now()
    cm = mapper.update(dm, inp.position_ned_m)
    if inp.fence is not None:
        from companion.ground_station import fence_costmap

        cm = fence_costmap(cm, inp.fence, cfg.vehicle.footprint_radius_m)
    t1 = clock.now()
    tr = sensing_range_m(cfg, dm, inp.camera_height_on_ground_m)
    path, err = None, None
    if inp.goal_ne_m is not None:
        try:
            path = planner.plan(cm, inp.position_ned_m, inp.goal_ne_m, dm.stamp_s).path
        except PlanningError as e:
            err = str(e)
    t2 = clock.now()
    return MappingResult(cm, tr, path, err, {"map_costmap": (t1 - t0) * 1e3, "plan": (t2 - t1) * 1e3})


@dataclass
class StageSet:
    """The stateful stage objects of one daemon (or one replay), built from its configuration."""

    backend: Any  # a DepthBackend (None: the oracle)
    estimator: Any  # MetricDepthEstimator
    mapper: Any  # Mapper
    planner: Any  # Planner
    setpoints: Any  # SetpointGenerator
    gate: Any  # SafetyGate


def build_mapper(cfg: Any) -> Any:
    """A new, empty map (at start-up, and after a jump of the EKF's estimate)."""
    from companion.mapping.mapper import Mapper

    return Mapper(cfg.mapping, cfg.vehicle, cfg.planning.clearance_m)


def depth_config_for(cfg: Any) -> Any:
    """The depth configuration a vehicle's estimator runs with: ``cfg.depth``, but a copter never
    deepens the dense depth at far metric points (``point_overlay.far_band_rel``, for the holes and
    ditches a ground vehicle must stop for): it flies over those, and beside a thin trunk the band
    could take in the trunk's blurred pixels."""
    d = cfg.depth
    if cfg.vehicle.kind == "copter" and d.point_overlay.far_band_rel > 0:
        return replace(d, point_overlay=replace(d.point_overlay, far_band_rel=0.0))
    return d


def build_stages(cfg: Any, backend: Any) -> StageSet:
    from companion.perception.pipeline import MetricDepthEstimator
    from companion.planning.planner import Planner
    from companion.planning.setpoints import SetpointGenerator
    from companion.safety.gate import SafetyGate

    return StageSet(backend, MetricDepthEstimator(depth_config_for(cfg)), build_mapper(cfg),
                    Planner(cfg.planning, cfg.vehicle), SetpointGenerator(cfg.planning, cfg.vehicle),
                    SafetyGate(cfg.safety, cfg.vehicle))
