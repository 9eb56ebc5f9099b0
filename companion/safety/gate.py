"""The safety gate: every outgoing motion command passes through it.

Each tick the daemon fills a :class:`GateInputs` snapshot; :func:`evaluate` (pure) turns it into the
raw verdict: reasons to HOLD, reasons to SLOW, and reasons to refuse descent. :class:`SafetyGate`
adds hysteresis (worse is immediate; better needs ``good_ticks_to_release`` consecutive better
evaluations, and HOLD lasts at least ``min_hold_s`` after the last evaluation that called for it; descent needs ``descent_good_ticks`` good
evaluations), logs every change with its reasons and queues a :class:`GateEvent` whose ``text`` is
ready for STATUSTEXT (<= 50 characters) with a MAVLink severity. A fault that appears while the gate
already holds (for a stale input it caused, say) gets an event of its own, so the ground station
hears every fault named.

:func:`filter_setpoint` applies a decision to a setpoint: HOLD gives a :class:`HoldCommand`, SLOW and
PROCEED clamp the speed (velocity and how far the position target may lead), and a refused descent
removes every downward component (no velocity down, no position target below the current height). A
refused descent also forbids LAND (:meth:`SafetyGate.may_land`). The companion cannot veto an
operator's or a failsafe's LAND and does not fight it: outside the companion's own modes the gate
holds *without* a mode change and sends nothing.

Hold actions: a position target at the current position with zero velocity (it never times out in
ArduPilot, so a dead daemon leaves the vehicle holding) and, when ``hold_with_mode_change`` is set or
at shutdown, the mode BRAKE (copter, 17) or HOLD (rover, 4).

Speed of a position target: ArduPilot's position controller flies feed-forward velocity + the
position error x PSC_POSXY_P (1/s by default). A position target ``d`` metres ahead with a
feed-forward ``v`` makes the vehicle fly at about ``v + d / position_horizon_s``, so the lead allowed
is what the speed limit leaves after the feed-forward: ``(v_max - |v|) x position_horizon_s`` (all of
``v_max x position_horizon_s`` for a position-only target).
"""

from __future__ import annotations

import logging
import math
import re
from collections import deque
from dataclasses import dataclass, replace

from companion.mapping.elevation_map import GroundBelow
from companion.planning.setpoints import COPTER_MASK_POS_VEL_YAW, ROVER_MASK_POSITION
from companion.safety.config import SafetyConfig
from companion.types import Action, CheckResult, GateDecision, ScaleConsensus, Setpoint, Verdict, VioHealth
from companion.vehicle import VehicleConfig

log = logging.getLogger(__name__)

VELOCITY_IGNORE = 0b111000  # type_mask bits 3-5: the target's velocity is ignored

# MAV_SEVERITY
SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6

HOLD_MODES = {"copter": ("BRAKE", 17), "rover": ("HOLD", 4)}
STATUSTEXT_MAX = 50

_RANK = {Action.PROCEED: 0, Action.SLOW: 1, Action.HOLD: 2}


@dataclass(frozen=True)
class GateInputs:
    """What the gate sees in one tick; the daemon fills it. Times on the daemon clock [s].

    Stamps are *capture* times (when the camera exposed the frame behind the depth / the map), not
    arrival times. ``None`` means "not available" and is judged as failing.
    """

    stamp_s: float  # now
    scale: ScaleConsensus | None = None
    depth_stamp_s: float | None = None  # capture time of the newest metric depth
    map_stamp_s: float | None = None  # capture time of the newest depth inside the costmap in use
    pose_stamp_s: float | None = None  # time of the newest pose estimate
    vio: VioHealth | None = None
    imu_rate_hz: float | None = None  # measured IMU sample rate [Hz]
    heartbeat_stamp_s: float | None = None  # arrival of the newest autopilot HEARTBEAT
    ekf_flags: int | None = None  # EKF_STATUS_REPORT.flags
    armed: bool = False
    mode: str = ""  # autopilot mode name ("GUIDED", "BRAKE", ...)
    landed: bool | None = None
    position_ned_m: tuple[float, float, float] | None = None
    ground_below: GroundBelow | None = None  # mapped ground under the vehicle (descent check)
    faults: tuple[str, ...] = ()  # internal faults: a stage hung or raised (short texts)


@dataclass(frozen=True)
class Assessment:
    """Raw (pre-hysteresis) verdict of one snapshot."""

    hold: tuple[str, ...]
    slow: tuple[str, ...]
    no_descent: tuple[str, ...]
    in_control: bool  # the vehicle is armed and in a mode the companion commands

    @property
    def action(self) -> Action:
        return Action.HOLD if self.hold else Action.SLOW if self.slow else Action.PROCEED


@dataclass(frozen=True)
class HoldCommand:
    """Hold the vehicle where it is.

    ``mode`` / ``custom_mode``: switch to this mode (BRAKE 17 copter / HOLD 4 rover) or None to leave
    the mode alone; ``setpoint``: a zero-velocity position target at the current position to send (None
    when the position is unknown or the companion is not in control, in which case nothing is sent).
    """

    stamp_s: float
    mode: str | None
    custom_mode: int | None
    setpoint: Setpoint | None
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class GateEvent:
    """A change of decision, for the log and the ground station (STATUSTEXT)."""

    stamp_s: float
    action: Action
    allow_descent: bool
    text: str  # <= 50 characters
    severity: int  # MAV_SEVERITY
    reasons: tuple[str, ...]


def _age(now: float, stamp: float | None) -> float:
    return math.inf if stamp is None else now - stamp


def evaluate(x: GateInputs, cfg: SafetyConfig, vehicle: VehicleConfig) -> Assessment:
    """Judge one snapshot (pure). Reasons are short, lower-case, with values."""
    hold: list[str] = []
    slow: list[str] = []
    now = x.stamp_s
    own_modes = set(cfg.guided_mode_names)
    if cfg.hold_with_mode_change:
        own_modes.add(HOLD_MODES[vehicle.kind][0])
    in_control = x.armed and x.mode in own_modes
    hb = _age(now, x.heartbeat_stamp_s)
    if hb > cfg.link_max_silence_s:
        hold.append("link lost" if x.heartbeat_stamp_s is None else f"link silent {hb:.1f}s")
    if not x.armed:
        hold.append("disarmed")
    elif x.mode not in own_modes:
        hold.append(f"mode {x.mode or '?'}")
    for f in x.faults:
        hold.append(f"fault {f}")
    if x.ekf_flags is None:
        hold.append("no EKF status")
    else:
        missing = cfg.ekf_required_flags & ~x.ekf_flags
        bad = cfg.ekf_bad_flags & x.ekf_flags
        if missing:
            hold.append(f"EKF lacks 0x{missing:X}")
        if bad:
            hold.append(f"EKF bad 0x{bad:X}")
    age = _age(now, x.pose_stamp_s)
    if age > cfg.pose_max_age_s:
        hold.append("no pose" if x.pose_stamp_s is None else f"pose stale {age:.1f}s")
    if x.imu_rate_hz is None or x.imu_rate_hz < cfg.imu_min_rate_hz:
        hold.append("no IMU" if x.imu_rate_hz is None else f"IMU {x.imu_rate_hz:.0f}Hz")
    if x.vio is None:
        hold.append("no VIO")
    elif now - x.vio.stamp_s > (cfg.vio_max_age_s if x.vio.initialised else cfg.vio_attempt_max_age_s):
        hold.append(f"VIO stale {now - x.vio.stamp_s:.1f}s")
    elif not x.vio.initialised:
        # a visual-inertial estimator initialises from motion: on the ground (a rover, a copter
        # before takeoff) slow motion is how it gets there, while the depth's scale rests on the
        # flat-ground prior and the checks (which still hold on their own); in the air, hold. Its
        # report may be older than an initialised one's: an attempt takes a few tenths of a second,
        # and an uninitialised VIO gives the depth nothing meanwhile (metric points are matched to
        # their frame; a frame whose points come late is fitted without them)
        (slow if vehicle.kind == "rover" or x.landed else hold).append("VIO not initialised")
    elif x.vio.tracked_features < cfg.vio_min_features:
        slow.append(f"VIO {x.vio.tracked_features} feats")
    if x.scale is None:
        hold.append("no scale check")
    elif now - x.scale.stamp_s > cfg.scale_max_age_s:
        hold.append(f"scale check stale {now - x.scale.stamp_s:.1f}s")
    elif x.scale.verdict is Verdict.FAILED:
        # which references disagreed, for the ground station (e.g. "scale failed (vio_vs_ekf)": the
        # VIO's displacement against the EKF's, how a diverging VIO shows)
        failed = [c.name for c in x.scale.checks if c.result is CheckResult.DISAGREE]
        hold.append("scale failed" + (f" ({'/'.join(failed)})" if failed else ""))
    elif x.scale.verdict is Verdict.DEGRADED:
        slow.append("scale degraded")
    age = _age(now, x.depth_stamp_s)
    if age > cfg.depth_max_age_s:
        hold.append("no depth" if x.depth_stamp_s is None else f"depth stale {age:.1f}s")
    elif age > cfg.depth_slow_age_s:
        slow.append(f"depth late {age:.2f}s")
    age = _age(now, x.map_stamp_s)
    if age > cfg.map_max_age_s:
        hold.append("no map" if x.map_stamp_s is None else f"map stale {age:.1f}s")
    if x.position_ned_m is None:
        hold.append("no position")
    else:
        n, e, d = x.position_ned_m
        if cfg.geofence_radius_m > 0 and math.hypot(n, e) > cfg.geofence_radius_m:
            hold.append(f"geofence {math.hypot(n, e):.0f}m")
        if cfg.geofence_max_height_m > 0 and -d > cfg.geofence_max_height_m:
            hold.append(f"ceiling {-d:.0f}m")
    no_descent = list(hold)
    if x.scale is None or x.scale.verdict is not Verdict.HEALTHY:
        no_descent.append("scale not healthy")
    gb = x.ground_below
    if gb is None or not (gb.known_fraction >= cfg.descent_min_known_fraction):
        no_descent.append("ground below unknown")
    else:
        if not gb.slope_deg <= cfg.descent_max_slope_deg:
            no_descent.append(f"ground slope {gb.slope_deg:.0f}deg")
        if not gb.roughness_m <= cfg.descent_max_roughness_m:
            no_descent.append(f"ground rough {gb.roughness_m:.2f}m")
        if not gb.max_obstacle_m <= cfg.descent_max_obstacle_m:
            no_descent.append(f"obstacle below {gb.max_obstacle_m:.1f}m")
        if not gb.max_sigma_m <= cfg.descent_max_ground_sigma_m:
            no_descent.append(f"ground sigma {gb.max_sigma_m:.2f}m")
    return Assessment(tuple(hold), tuple(slow), tuple(dict.fromkeys(no_descent)), in_control)


def statustext(action: Action, allow_descent: bool, reasons: tuple[str, ...]) -> str:
    """Short text (<= 50 characters) for STATUSTEXT, e.g. ``"HOLD: scale failed, depth stale 0.8s"``."""
    head = action.value.upper()
    if action is not Action.HOLD and not allow_descent:
        head += " NO DESCENT"
    text = head
    if reasons:
        text += ": " + ", ".join(reasons)
    if len(text) > STATUSTEXT_MAX:
        text = text[: STATUSTEXT_MAX - 1] + "~"
    return text


def hold_command(stamp_s: float, kind: str, position_ned_m: tuple[float, float, float] | None, yaw_rad: float,
                 reasons: tuple[str, ...], change_mode: bool, in_control: bool = True) -> HoldCommand:
    """The hold action for a vehicle kind (see the module doc)."""
    mode, custom = HOLD_MODES[kind]
    sp = None
    if position_ned_m is not None and in_control:
        mask = COPTER_MASK_POS_VEL_YAW if kind == "copter" else ROVER_MASK_POSITION
        sp = Setpoint(stamp_s, tuple(float(v) for v in position_ned_m), (0.0, 0.0, 0.0), yaw_rad, mask)  # type: ignore[arg-type]
    if not in_control:
        return HoldCommand(stamp_s, None, None, None, reasons)
    return HoldCommand(stamp_s, mode if change_mode else None, custom if change_mode else None, sp, reasons)


def filter_setpoint(setpoint: Setpoint, decision: GateDecision, position_ned_m: tuple[float, float, float] | None,
                    kind: str, horizon_s: float = 1.0, yaw_rad: float = 0.0, change_mode: bool = False,
                    in_control: bool = True) -> Setpoint | HoldCommand:
    """Apply ``decision`` to ``setpoint`` (pure; see the module doc).

    Never returns a setpoint with a downward velocity or a position target below ``position_ned_m``
    while descent is refused; without a position a refused descent holds, since it cannot be verified.
    """
    if decision.action is Action.HOLD or not in_control:
        return hold_command(setpoint.stamp_s, kind, position_ned_m, yaw_rad, decision.reasons, change_mode, in_control)
    if not decision.allow_descent and position_ned_m is None:
        return hold_command(setpoint.stamp_s, kind, None, yaw_rad, (*decision.reasons, "no position"), change_mode)
    vmax = max(decision.speed_limit_m_s, 0.0)
    vn, ve, vd = setpoint.velocity_ned_m_s
    if not all(math.isfinite(v) for v in (vn, ve, vd, *setpoint.position_ned_m)):
        return hold_command(setpoint.stamp_s, kind, position_ned_m, yaw_rad, ("non-finite setpoint",), change_mode)
    if not decision.allow_descent:
        vd = min(vd, 0.0)
    speed = math.sqrt(vn * vn + ve * ve + vd * vd)
    if speed > vmax:
        f = vmax / speed
        vn, ve, vd = vn * f, ve * f, vd * f
    pn, pe, pd = setpoint.position_ned_m
    if position_ned_m is not None:
        cn, ce, cd = position_ned_m
        feed_forward = 0.0 if setpoint.type_mask & VELOCITY_IGNORE == VELOCITY_IGNORE else min(speed, vmax)
        lead = max((vmax - feed_forward) * horizon_s, 0.0)  # see the module doc
        dn, de, dd = pn - cn, pe - ce, pd - cd
        if not decision.allow_descent:
            dd = min(dd, 0.0)
        dist = math.sqrt(dn * dn + de * de + dd * dd)
        if dist > lead:
            f = lead / dist
            dn, de, dd = dn * f, de * f, dd * f
        pn, pe, pd = cn + dn, ce + de, cd + dd
    return replace(setpoint, position_ned_m=(pn, pe, pd), velocity_ned_m_s=(vn, ve, vd))


_FIGURES = re.compile(r"[-+]?\d+(\.\d+)?")  # a reason's numbers, which change from tick to tick


class SafetyGate:
    """Hysteresis, logging and events around :func:`evaluate` (see the module doc)."""

    def __init__(self, config: SafetyConfig, vehicle: VehicleConfig):
        config.validate()
        vehicle.validate()
        self.config = config
        self.vehicle = vehicle
        self._action = Action.HOLD
        self._reasons: tuple[str, ...] = ("starting",)
        self._entered_s = -math.inf
        self._better_ticks = 0
        self._allow_descent = False
        self._descent_ticks = 0
        self._last_inputs: GateInputs | None = None
        self._last_assessment: Assessment | None = None
        self._faults_named: frozenset[str] = frozenset()  # the faults held on, as last told (numbers aside)
        self.decision = GateDecision(-math.inf, Action.HOLD, False, 0.0, self._reasons)
        self.events: deque[GateEvent] = deque(maxlen=64)

    def update(self, x: GateInputs) -> GateDecision:
        """Evaluate a snapshot and return the (hysteresis-filtered) decision."""
        cfg = self.config
        a = evaluate(x, cfg, self.vehicle)
        raw = a.action
        raw_reasons = a.hold or a.slow
        prev_action, prev_descent = self._action, self._allow_descent
        first = self._entered_s == -math.inf
        if first:
            self._entered_s = x.stamp_s
        if _RANK[raw] > _RANK[self._action]:
            self._action, self._entered_s, self._better_ticks = raw, x.stamp_s, 0
            self._reasons = raw_reasons
        elif _RANK[raw] < _RANK[self._action]:
            self._better_ticks += 1
            held_long = self._action is not Action.HOLD or x.stamp_s - self._entered_s >= cfg.min_hold_s
            if self._better_ticks >= cfg.good_ticks_to_release and held_long:
                self._action, self._entered_s, self._better_ticks = raw, x.stamp_s, 0
                self._reasons = raw_reasons
        else:
            # the hold timer runs from the last evaluation that called for the current state
            self._better_ticks = 0
            self._reasons = raw_reasons
            self._entered_s = x.stamp_s
        if a.no_descent:
            self._allow_descent, self._descent_ticks = False, 0
            descent_reasons = a.no_descent
        else:
            self._descent_ticks += 1
            if self._descent_ticks >= cfg.descent_good_ticks:
                self._allow_descent = True
            descent_reasons = ()
        if self._action is Action.HOLD:
            self._allow_descent = False
        speed = {Action.PROCEED: self.vehicle.max_speed_m_s, Action.SLOW: min(cfg.slow_speed_m_s,
                 self.vehicle.max_speed_m_s), Action.HOLD: 0.0}[self._action]
        reasons = self._reasons
        if not self._allow_descent and self._action is not Action.HOLD:
            reasons = tuple(dict.fromkeys((*reasons, *(descent_reasons or ("recovering",)))))
        self.decision = GateDecision(x.stamp_s, self._action, self._allow_descent, speed, reasons)
        self._last_inputs, self._last_assessment = x, a
        held = self._reasons if self._action is Action.HOLD else ()
        faults = {_FIGURES.sub("#", r): r for r in held if r.startswith("fault ")}
        new_faults = tuple(r for k, r in faults.items() if k not in self._faults_named)
        self._faults_named = frozenset(faults)
        if first or self._action is not prev_action or self._allow_descent is not prev_descent or new_faults:
            for lead in new_faults or (None,):  # one event per new fault, each leading its own text
                self._emit(x.stamp_s, prev_action, lead)
        return self.decision

    def _emit(self, stamp_s: float, prev: Action, lead: str | None = None) -> None:
        """Queue the decision as an event; ``lead`` (a fault new to the ground station) comes first in its text."""
        d = self.decision
        shown = d.reasons if d.action is not Action.PROCEED or not d.allow_descent else ()
        if lead is not None:
            shown = (lead, *(r for r in shown if r != lead))
        text = statustext(d.action, d.allow_descent, shown)
        sev = (SEVERITY_WARNING if d.action is Action.HOLD else
               SEVERITY_NOTICE if (d.action is Action.SLOW or not d.allow_descent) else SEVERITY_INFO)
        ev = GateEvent(stamp_s, d.action, d.allow_descent, text, sev, d.reasons)
        self.events.append(ev)
        level = logging.WARNING if sev <= SEVERITY_WARNING else logging.INFO
        log.log(level, "gate %s -> %s (descent %s): %s", prev.value, d.action.value,
                "allowed" if d.allow_descent else "refused", "; ".join(d.reasons) or "all checks pass")

    def pop_events(self) -> list[GateEvent]:
        """Events since the last call, oldest first (for STATUSTEXT)."""
        out = list(self.events)
        self.events.clear()
        return out

    def filter_setpoint(self, setpoint: Setpoint, decision: GateDecision | None = None) -> Setpoint | HoldCommand:
        """:func:`filter_setpoint` with the gate's last snapshot (position, control) and decision."""
        d = decision or self.decision
        x = self._last_inputs
        in_control = self._last_assessment.in_control if self._last_assessment else False
        pos = x.position_ned_m if x is not None else None
        return filter_setpoint(setpoint, d, pos, self.vehicle.kind, self.config.position_horizon_s,
                               setpoint.yaw_rad, self.config.hold_with_mode_change, in_control)

    def hold(self, yaw_rad: float = 0.0) -> HoldCommand:
        """The hold action now (e.g. when there is no path)."""
        x = self._last_inputs
        in_control = self._last_assessment.in_control if self._last_assessment else False
        return hold_command(x.stamp_s if x else 0.0, self.vehicle.kind, x.position_ned_m if x else None, yaw_rad,
                            self.decision.reasons, self.config.hold_with_mode_change, in_control)

    def shutdown_command(self, yaw_rad: float = 0.0) -> HoldCommand:
        """What to send before the daemon exits or after an internal fault: always a mode change to the
        hold mode, plus a hold target at the last position when known."""
        x = self._last_inputs
        mode, custom = HOLD_MODES[self.vehicle.kind]
        cmd = hold_command(x.stamp_s if x else 0.0, self.vehicle.kind, x.position_ned_m if x else None, yaw_rad,
                           ("shutdown",), True, True)
        return replace(cmd, mode=mode, custom_mode=custom)

    def may_land(self) -> bool:
        """True only while descent is allowed and the gate does not hold (copter)."""
        return self.vehicle.kind == "copter" and self.decision.allow_descent and self.decision.action is not Action.HOLD


__all__ = ["Assessment", "GateEvent", "GateInputs", "HoldCommand", "SafetyGate", "evaluate", "filter_setpoint",
           "hold_command", "statustext"]
