"""The safety gate: each failing input holds with its reason, hysteresis, descent refusal, setpoint filtering."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.mapping.elevation_map import GroundBelow
from companion.planning.setpoints import COPTER_MASK_POS_VEL_YAW, ROVER_MASK_POSITION
from companion.safety.config import SafetyConfig
from companion.safety.gate import (
    STATUSTEXT_MAX,
    GateInputs,
    HoldCommand,
    SafetyGate,
    evaluate,
    filter_setpoint,
    statustext,
)
from companion.types import Action, CheckResult, GateDecision, ScaleCheck, ScaleConsensus, Setpoint, Verdict, VioHealth
from companion.vehicle import VehicleConfig

FLAT = GroundBelow(1.0, 1.0, 0.01, 0.02, 0.03, 0.0)


def good(now: float = 10.0, **kw) -> GateInputs:
    base = GateInputs(
        stamp_s=now,
        scale=ScaleConsensus(now - 0.05, Verdict.HEALTHY, (), ()),
        depth_stamp_s=now - 0.1,
        map_stamp_s=now - 0.15,
        pose_stamp_s=now - 0.02,
        vio=VioHealth(now - 0.02, True, 120, 5.0, True, 200.0),
        imu_rate_hz=200.0,
        heartbeat_stamp_s=now - 0.3,
        ekf_flags=0x033F,
        armed=True,
        mode="GUIDED",
        landed=False,
        position_ned_m=(1.0, 2.0, -3.0),
        ground_below=FLAT,
    )
    return dataclasses.replace(base, **kw)


CFG = SafetyConfig()
COPTER = VehicleConfig(kind="copter")

FAILURES = [
    (dict(scale=ScaleConsensus(9.9, Verdict.FAILED, (), ("jump",))), "scale failed"),
    # the references that disagreed are named (a diverging VIO against the EKF; an agreeing one is not)
    (dict(scale=ScaleConsensus(9.9, Verdict.FAILED, (ScaleCheck("vio_vs_ekf", CheckResult.DISAGREE, "VIO moved 14 m, EKF 9.8 m"),
                                                     ScaleCheck("fit_health", CheckResult.AGREE, "")), ("x",))),
     "scale failed (vio_vs_ekf)"),
    (dict(scale=None), "no scale check"),
    (dict(scale=ScaleConsensus(8.0, Verdict.HEALTHY, (), ())), "scale check stale"),
    (dict(vio=VioHealth(8.0, True, 120, 5.0, True, 200.0)), "VIO stale"),
    (dict(depth_stamp_s=9.0), "depth stale"),
    (dict(depth_stamp_s=None), "no depth"),
    (dict(map_stamp_s=9.0), "map stale"),
    (dict(pose_stamp_s=9.0), "pose stale"),
    (dict(vio=VioHealth(9.9, False, 0, 0.0, False, 200.0)), "VIO not initialised"),
    (dict(vio=None), "no VIO"),
    (dict(imu_rate_hz=12.0), "IMU 12Hz"),
    (dict(heartbeat_stamp_s=7.0), "link silent"),
    (dict(heartbeat_stamp_s=None), "link lost"),
    (dict(ekf_flags=0x0001), "EKF lacks"),
    (dict(ekf_flags=0x033F | 0x8000), "EKF bad 0x8000"),
    (dict(armed=False), "disarmed"),
    (dict(mode="LAND"), "mode LAND"),
    (dict(position_ned_m=None), "no position"),
    (dict(faults=("depth stage hung",)), "fault depth stage hung"),
]


def test_all_good_proceeds_with_descent_allowed() -> None:
    a = evaluate(good(), CFG, COPTER)
    assert a.action is Action.PROCEED and not a.no_descent and a.in_control


@pytest.mark.parametrize("change,reason", FAILURES, ids=[r for _, r in FAILURES])
def test_each_failing_input_holds_with_its_reason(change, reason) -> None:
    a = evaluate(good(**change), CFG, COPTER)
    assert a.action is Action.HOLD
    assert any(r.startswith(reason) for r in a.hold), a.hold
    gate = SafetyGate(CFG, COPTER)
    for k in range(30):  # past the initial HOLD's minimum hold time and release ticks
        gate.update(good(10.0 + k * 0.1))
    assert gate.decision.action is Action.PROCEED
    d = gate.update(good(13.0, **change))
    assert d.action is Action.HOLD and d.speed_limit_m_s == 0.0 and not d.allow_descent
    ev = gate.pop_events()[-1]
    assert ev.action is Action.HOLD and ev.text.startswith("HOLD: ") and len(ev.text) <= STATUSTEXT_MAX
    assert reason.split()[0] in ev.text


def test_an_uninitialised_vio_slows_a_vehicle_on_the_ground_and_holds_one_in_the_air() -> None:
    """VINS-style initialisation needs motion: holding a rover until its VIO has initialised held it
    for good (``--metric vio`` missions never moved)."""
    waiting = VioHealth(9.9, False, 40, 0.0, False, 200.0, ("not initialised: parallax 2 px",))
    rover = evaluate(good(vio=waiting), CFG, VehicleConfig(kind="rover"))
    assert rover.action is Action.SLOW and "VIO not initialised" in rover.slow
    assert evaluate(good(vio=waiting, landed=True), CFG, COPTER).action is Action.SLOW
    assert evaluate(good(vio=waiting), CFG, COPTER).action is Action.HOLD  # flying
    # an initialisation attempt keeps the estimator from reporting for a few tenths of a second:
    # an uninitialised report 1 s old still slows (an initialised one that old holds), a silent
    # estimator still holds
    rover_cfg = VehicleConfig(kind="rover")
    attempting = evaluate(good(vio=dataclasses.replace(waiting, stamp_s=9.0)), CFG, rover_cfg)
    assert attempting.action is Action.SLOW and "VIO not initialised" in attempting.slow
    lagging = evaluate(good(vio=VioHealth(9.0, True, 120, 5.0, True, 200.0)), CFG, rover_cfg)
    assert lagging.action is Action.HOLD and "VIO stale 1.0s" in lagging.hold
    stale = evaluate(good(vio=dataclasses.replace(waiting, stamp_s=7.5)), CFG, rover_cfg)
    assert stale.action is Action.HOLD and "VIO stale 2.5s" in stale.hold


def test_geofence_and_ceiling_hold() -> None:
    cfg = SafetyConfig(geofence_radius_m=50.0, geofence_max_height_m=20.0)
    assert "geofence 60m" in evaluate(good(position_ned_m=(60.0, 0.0, -3.0)), cfg, COPTER).hold
    assert "ceiling 25m" in evaluate(good(position_ned_m=(0.0, 0.0, -25.0)), cfg, COPTER).hold
    assert evaluate(good(position_ned_m=(30.0, 0.0, -10.0)), cfg, COPTER).action is Action.PROCEED


def test_degraded_inputs_slow() -> None:
    for change in (dict(scale=ScaleConsensus(9.9, Verdict.DEGRADED, (), ())),
                   dict(depth_stamp_s=10.0 - 0.4),
                   dict(vio=VioHealth(9.9, True, 5, 1.0, True, 200.0))):
        a = evaluate(good(**change), CFG, COPTER)
        assert a.action is Action.SLOW, change


def test_hysteresis_needs_consecutive_good_ticks_and_minimum_hold_time() -> None:
    cfg = SafetyConfig(good_ticks_to_release=5, min_hold_s=1.0)
    gate = SafetyGate(cfg, COPTER)
    t = 0.0
    bad = dict(scale=ScaleConsensus(0.0, Verdict.FAILED, (), ()))
    assert gate.update(good(t, **bad)).action is Action.HOLD
    # 0.1 s ticks: good ticks 1..4 are not enough; a bad tick resets the count
    for k in range(4):
        t += 0.1
        assert gate.update(good(t)).action is Action.HOLD
    t += 0.1
    gate.update(good(t, **bad))
    entered = t
    for k in range(6):
        t += 0.1
        assert gate.update(good(t)).action is Action.HOLD  # 6 good ticks but only 0.6 s in HOLD
    while t - entered < 1.0 - 1e-9:
        t += 0.1
        gate.update(good(t))
    assert gate.decision.action is Action.PROCEED
    # a single bad tick holds at once
    t += 0.1
    assert gate.update(good(t, **bad)).action is Action.HOLD
    texts = [e.text for e in gate.pop_events()]
    assert texts[0].startswith("HOLD: scale failed") and any(x.startswith("PROCEED") for x in texts)


def test_descent_refused_while_scale_is_not_healthy_or_ground_unfit() -> None:
    gate = SafetyGate(SafetyConfig(descent_good_ticks=3), COPTER)
    for k in range(30):
        gate.update(good(k * 0.1))
    assert gate.decision.allow_descent and gate.may_land()
    d = gate.update(good(3.0, scale=ScaleConsensus(3.0, Verdict.DEGRADED, (), ())))
    assert d.action is Action.SLOW and not d.allow_descent and not gate.may_land()
    assert "scale not healthy" in d.reasons
    ev = gate.pop_events()[-1]
    assert "NO DESCENT" in ev.text and len(ev.text) <= STATUSTEXT_MAX
    for gb, why in ((None, "ground below unknown"), (GroundBelow(1.0, 15.0, 0.01, 0.0, 0.02, 0.0), "ground slope"),
                    (GroundBelow(1.0, 1.0, 0.2, 0.0, 0.02, 0.0), "ground rough"),
                    (GroundBelow(1.0, 1.0, 0.01, 0.5, 0.02, 0.0), "obstacle below"),
                    (GroundBelow(0.3, 1.0, 0.01, 0.0, 0.02, 0.0), "ground below unknown")):
        a = evaluate(good(ground_below=gb), CFG, COPTER)
        assert a.action is Action.PROCEED and any(r.startswith(why) for r in a.no_descent)
    # descent returns only after descent_good_ticks good evaluations
    g2 = SafetyGate(SafetyConfig(descent_good_ticks=3, good_ticks_to_release=1, min_hold_s=0.0), COPTER)
    g2.update(good(0.0))
    assert not g2.decision.allow_descent
    g2.update(good(0.1))
    g2.update(good(0.2))
    assert g2.decision.allow_descent


def _sp(vel=(1.0, 0.5, 2.0), pos=(5.0, 2.0, 1.0)) -> Setpoint:
    return Setpoint(0.0, pos, vel, 0.3, COPTER_MASK_POS_VEL_YAW)


def test_filter_setpoint_never_descends_when_descent_is_refused() -> None:
    rng = np.random.default_rng(7)
    here = (1.0, 2.0, -3.0)
    dec = GateDecision(0.0, Action.PROCEED, False, 2.0, ("scale not healthy",))
    for _ in range(500):
        sp = _sp(tuple(rng.normal(0, 3, 3)), tuple(np.array(here) + rng.normal(0, 5, 3)))
        out = filter_setpoint(sp, dec, here, "copter")
        assert isinstance(out, Setpoint)
        assert out.velocity_ned_m_s[2] <= 0.0
        assert out.position_ned_m[2] <= here[2] + 1e-12
        assert math.sqrt(sum(v * v for v in out.velocity_ned_m_s)) <= 2.0 + 1e-9
        assert math.dist(out.position_ned_m, here) <= 2.0 * 1.0 + 1e-9
    # without a position a refused descent cannot be verified: hold
    assert isinstance(filter_setpoint(_sp(), dec, None, "copter"), HoldCommand)


def test_a_position_target_leads_only_by_what_the_speed_limit_leaves_after_the_feed_forward() -> None:
    # ArduPilot flies feed-forward + position error x PSC_POSXY_P (1/s): a copter sent a carrot 1.3 m
    # ahead with 2 m/s of feed-forward flew 3.3 m/s under a 2 m/s limit
    rng = np.random.default_rng(3)
    here = (1.0, 2.0, -3.0)
    dec = GateDecision(0.0, Action.PROCEED, True, 2.0, ())
    for _ in range(500):
        sp = _sp(tuple(rng.normal(0, 2, 3)), tuple(np.array(here) + rng.normal(0, 3, 3)))
        out = filter_setpoint(sp, dec, here, "copter", horizon_s=1.0)
        speed = math.sqrt(sum(v * v for v in out.velocity_ned_m_s))
        assert speed + math.dist(out.position_ned_m, here) / 1.0 <= 2.0 + 1e-9
    # at full feed-forward the target is the vehicle's own position
    out = filter_setpoint(_sp((2.0, 0.0, 0.0), (3.0, 2.0, -3.0)), dec, here, "copter")
    assert out.position_ned_m == pytest.approx(here)
    # a position-only target keeps the whole lead: the autopilot's own position loop sets its speed
    pos_only = Setpoint(0.0, (9.0, 2.0, -3.0), (0.0, 0.0, 0.0), 0.0, COPTER_MASK_POS_VEL_YAW | 0b111000)
    out = filter_setpoint(pos_only, dec, here, "copter", horizon_s=1.5)
    assert math.dist(out.position_ned_m, here) == pytest.approx(3.0)


def test_filter_setpoint_clamps_speed_and_keeps_allowed_descent() -> None:
    dec = GateDecision(0.0, Action.SLOW, True, 0.5, ("scale degraded",))
    out = filter_setpoint(_sp((3.0, 0.0, 4.0)), dec, (0.0, 0.0, 0.0), "copter")
    assert isinstance(out, Setpoint)
    assert out.velocity_ned_m_s == pytest.approx((0.3, 0.0, 0.4))
    assert out.type_mask == COPTER_MASK_POS_VEL_YAW


def test_hold_actions_per_vehicle() -> None:
    dec = GateDecision(0.0, Action.HOLD, False, 0.0, ("scale failed",))
    here = (1.0, 2.0, -3.0)
    h = filter_setpoint(_sp(), dec, here, "copter")
    assert isinstance(h, HoldCommand) and h.mode is None and h.setpoint is not None
    assert h.setpoint.position_ned_m == here and h.setpoint.velocity_ned_m_s == (0.0, 0.0, 0.0)
    assert h.setpoint.type_mask == COPTER_MASK_POS_VEL_YAW
    h = filter_setpoint(_sp(), dec, here, "rover", change_mode=True)
    assert (h.mode, h.custom_mode) == ("HOLD", 4) and h.setpoint.type_mask == ROVER_MASK_POSITION
    h = filter_setpoint(_sp(), dec, here, "copter", change_mode=True)
    assert (h.mode, h.custom_mode) == ("BRAKE", 17)
    # not in control (operator's LAND, disarmed): nothing is sent, no mode change
    h = filter_setpoint(_sp(), dec, here, "copter", change_mode=True, in_control=False)
    assert h.mode is None and h.setpoint is None


def test_gate_filters_with_its_snapshot_and_shuts_down_holding() -> None:
    gate = SafetyGate(CFG, COPTER)
    gate.update(good(0.0, mode="LAND"))
    out = gate.filter_setpoint(_sp())
    assert isinstance(out, HoldCommand) and out.setpoint is None and out.mode is None
    assert not gate.may_land()
    sd = gate.shutdown_command()
    assert (sd.mode, sd.custom_mode) == ("BRAKE", 17) and sd.setpoint.position_ned_m == (1.0, 2.0, -3.0)


def test_statustext_is_short() -> None:
    t = statustext(Action.HOLD, False, ("scale failed", "depth stale 12.3s", "map stale 12.3s", "pose stale 1.0s"))
    assert len(t) <= STATUSTEXT_MAX and t.startswith("HOLD: scale failed")
    assert statustext(Action.PROCEED, True, ()) == "PROCEED"


def test_a_fault_that_appears_while_holding_is_told_once_and_its_changing_figures_are_not() -> None:
    """A fault whose first sign is a stale input (a clock step rejects the poses before it is
    confirmed) finds the gate already holding: the ground station still hears the fault named."""
    gate = SafetyGate(CFG, COPTER)
    for k in range(30):
        gate.update(good(10.0 + k * 0.1))
    gate.pop_events()
    gate.update(good(13.0, pose_stamp_s=12.5))
    assert [e.text for e in gate.pop_events()] == ["HOLD: pose stale 0.5s"]
    gate.update(good(13.1, pose_stamp_s=12.5, faults=("autopilot clock jumped +5.0 s",)))
    assert [e.text for e in gate.pop_events()] == ["HOLD: fault autopilot clock jumped +5.0 s, pose s~"]
    for k in range(5):  # the same faults with other figures: nothing new to tell
        gate.update(good(13.2 + 0.1 * k, pose_stamp_s=12.5, faults=(f"autopilot clock runs at 0.{k + 3}x real time",
                                                                    "autopilot clock jumped +5.0 s")))
    assert [e.text for e in gate.pop_events()] == ["HOLD: fault autopilot clock runs at 0.3x real tim~"]
    # a new one leads the text, ahead of the faults already told (a STATUSTEXT holds 50 characters);
    # two new at once get a text each
    gate.update(good(13.8, pose_stamp_s=12.5, faults=("autopilot clock runs at 0.8x real time", "autopilot clock jumped +5.0 s",
                                                      "perception failed: ModelError: no output", "camera: stalled")))
    assert [e.text for e in gate.pop_events()] == ["HOLD: fault perception failed: ModelError: no out~",
                                                   "HOLD: fault camera: stalled, fault autopilot cloc~"]
