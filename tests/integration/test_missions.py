"""Whole missions end to end: the simulated vehicle, world and camera in this process, the real daemon
as a separate process over loopback MAVLink, judged from the truth (sitl.harness.mission).

They run in real time (about 15-60 s each) in easy forests on the real pipeline: the depth-network emulator,
scale recovery from EKF-triangulated tracks (or the VIO) and the flat-ground prior, mapping, planning and the gate.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.vio.config import VioConfig
from sitl.harness.mission import MissionSpec, run_mission

pytestmark = pytest.mark.timeout(240)


def _texts(result: dict) -> list[str]:
    return [t["text"] for t in result["statustexts"]]


def test_short_rover_mission_reaches_the_goal_without_collision(tmp_path):
    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=12.0,
                                  timeout_s=120.0), tmp_path, progress=False)
    assert res["success"], res["outcome"]
    assert res["collisions"] == 0 and res["min_clearance_m"] > 0
    assert 0.5 < res["spl"] <= 1.0
    assert res["daemon_exit_code"] == 0
    # the ground station heard the companion start and its gate decisions
    texts = _texts(res)
    assert "companion: started" in texts
    assert any(t.startswith("PROCEED") for t in texts)
    assert (tmp_path / "report.png").stat().st_size > 10_000
    # the final map against the truth (sitl.harness.map_truth): cell counts, each bounded by its denominator
    for k in ("missed_obstacle_cells", "missed_obstacle_cells_near", "phantom_lethal_cells", "phantom_lethal_cells_final",
              "seen_obstacle_cells", "ever_blocked_cells"):
        assert isinstance(res[k], int) and res[k] >= 0, (k, res[k])
    assert res["missed_obstacle_cells_near"] <= res["missed_obstacle_cells"] <= res["seen_obstacle_cells"]
    assert res["phantom_lethal_cells"] <= res["ever_blocked_cells"]


def test_short_rover_mission_on_its_own_vio_reaches_the_goal_and_the_vio_has_the_metric_scale(tmp_path):
    """The metric points from the visual-inertial estimator instead of EKF triangulation: it
    initialises from the stop-and-go the daemon drives while it waits (at one speed the scale is
    unobservable), and the ODOMETRY it sends the autopilot covers the distances the truth does,
    within three times the scale 1-sigma its quality field tells the autopilot and within 20 % (0.5-3.7 %
    off; two fresh clones' 11.9 % and 19.8 % were a 1 m jump of the first pose sent after the
    initialisation, no longer sent: ``vio.odometry.settle_s``)."""
    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=12.0,
                                  timeout_s=150.0, metric="vio", send_odometry=True), tmp_path, progress=False)
    assert res["success"], res["outcome"]
    assert res["collisions"] == 0
    assert "VIO initialised" in (tmp_path / "daemon.log").read_text()
    odo = np.load(tmp_path / "odometry.npy")  # boot_s, x, y, z (the VIO's own world), quality, resets
    odo = odo[odo[:, 4] > 0]  # valid: initialised, scale not refuted
    # each re-initialisation starts a new world (reset_counter says so): take the longest stretch
    # of one (a first mission on a fresh machine compiles the estimator's kernels in the loop, and
    # the odometry that fell behind then resets once)
    counters, counts = np.unique(odo[:, 5], return_counts=True)
    odo = odo[odo[:, 5] == counters[np.argmax(counts)]]
    truth = np.load(tmp_path / "truth_track.npy")  # boot_s, north, east, down
    assert odo.shape[0] > 20
    # the VIO's world has its own yaw and origin: compare how far it says the rover went from its
    # first valid estimate with how far the rover really went over the same time
    p_true = np.stack([np.interp(odo[:, 0], truth[:, 0], truth[:, k]) for k in (1, 2, 3)], axis=1)
    d_vio = np.linalg.norm(odo[:, 1:4] - odo[0, 1:4], axis=1)
    d_true = np.linalg.norm(p_true - p_true[0], axis=1)
    assert d_true[-1] > 3.0
    # quality falls linearly from 100 at a scale 1-sigma of 0 to 1 at vio.odometry.max_scale_rel_sigma
    # (quality 50 at most while the scale is not observable: a sigma read from it errs on the large side)
    sigma = (1.0 - float(np.median(odo[:, 4])) / 100.0) * VioConfig().odometry.max_scale_rel_sigma
    err = abs(d_vio[-1] - d_true[-1]) / d_true[-1]
    print(f"VIO distance {d_vio[-1]:.2f} m, truth {d_true[-1]:.2f} m: {100 * err:.1f} % off, quality says 1-sigma "
          f"{100 * sigma:.1f} %")
    assert err < 3.0 * sigma, (d_vio[-1], d_true[-1], sigma)  # consistent with what it tells the autopilot
    assert err < 0.2, (d_vio[-1], d_true[-1], sigma)  # and metric: no gross scale error whatever it claims


def test_short_copter_mission_flies_to_the_goal_at_height(tmp_path):
    """Copter: takeoff, flight at the cruise height over the mapped ground, goal, hold. It runs on the
    *oracle* depth (the simulator's true depth, named so): hovering without parallax, the copter's
    scale rests on a flat-ground prior above home that terrain relief makes fail its residual check
    from run to run, and a flaky test would prove nothing; that bootstrap is an open problem."""
    res = run_mission(MissionSpec(vehicle="copter", difficulty="easy", seed=1, max_goal_distance_m=12.0,
                                  timeout_s=120.0, depth="oracle"), tmp_path, progress=False)
    assert res["success"], res["outcome"]
    assert res["collisions"] == 0 and res["unsafe_descents"] == 0
    track = np.load(tmp_path / "truth_track.npy")
    assert (-track[-20:, 3]).min() > 1.5  # still flying at the end (no landing was asked for)


def test_scale_failure_mid_mission_stops_the_rover_and_motion_resumes_once_checks_agree(tmp_path):
    """The emulator's depth network suddenly changes its scale (x1.7): the scale checks must fail, the
    gate must hold the rover and say why to the ground station, and motion must resume once the
    checks agree again on the new scale. (A jump that also moves the inverse-depth shift holds the
    rover until the shift drifts back: the missions' scale-only fit cannot represent it, and its
    residual check keeps failing, which is the safe outcome.)"""
    spec = MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=18.0, timeout_s=150.0,
                       faults=[{"at_s": 12.0, "emulator_jump": {"scale_factor": 1.7, "shift_rel": 0.0}}])
    res = run_mission(spec, tmp_path, progress=False)
    texts = res["statustexts"]
    holds = [t for t in texts if t["text"].startswith("HOLD") and "scale" in t["text"]]
    assert holds, f"no scale HOLD reported; texts: {[t['text'] for t in texts]}"
    t_hold = holds[0]["boot_s"]
    track = np.load(tmp_path / "truth_track.npy")
    t, ne = track[:, 0], track[:, 1:3]

    def speed_at(ts: float) -> float:
        i = int(np.searchsorted(t, ts))
        j = int(np.searchsorted(t, ts + 0.5))
        return float(np.linalg.norm(ne[min(j, len(t) - 1)] - ne[min(i, len(t) - 1)]) / 0.5)

    resumed = [x for x in texts if x["boot_s"] > t_hold and not x["text"].startswith("HOLD")]
    assert resumed, "the gate never released the hold"
    t_resume = resumed[0]["boot_s"]
    assert t_resume - t_hold >= 1.9  # the gate's minimum hold
    # the rover came to a stop during the hold (braking from at most 2 m/s at 1.5 m/s^2)
    assert min(speed_at(ts) for ts in np.arange(t_hold, t_resume, 0.1)) < 0.15
    assert res["collisions"] == 0
    assert res["success"], f"motion did not resume to the goal: {res['outcome']}"


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_copter_scale_failure_at_the_goal_holds_height_refuses_landing_then_lands(tmp_path, autopilot):
    """Copter on the real pipeline, asked to land at the goal, on either autopilot (PX4: offboard,
    the setpoints through the gate, AUTO.LAND once allowed). As it arrives, the emulator's depth
    network jumps in scale (x1.7): the gate must hold (STATUSTEXT with the reason), the copter must
    keep its height while the landing is refused, and land at the goal once the checks agree again.
    The copter carries a downward rangefinder here (not ArduPilot's default): the test is about the
    refusal and the recovery, which need a reference that vouches for the new scale at the goal."""
    spec = MissionSpec(vehicle="copter", autopilot=autopilot, difficulty="easy", seed=1, max_goal_distance_m=10.0, timeout_s=150.0,
                       land_at_goal=True, rangefinder=True,
                       faults=[{"at_goal": True, "emulator_jump": {"scale_factor": 1.7, "shift_rel": 0.0}}])
    res = run_mission(spec, tmp_path, progress=False)
    texts = res["statustexts"]
    holds = [t for t in texts if t["text"].startswith("HOLD") and "scale" in t["text"]]
    assert holds, f"no scale HOLD reported; texts: {[t['text'] for t in texts]}"
    t_hold = holds[0]["boot_s"]
    released = [x for x in texts if x["boot_s"] > t_hold and not x["text"].startswith("HOLD")]
    assert released, "the gate never released the hold"
    t_release = released[0]["boot_s"]
    # the gate's 2 s minimum hold, as the autopilot received the texts (arrival jitter of a loaded machine)
    assert t_release - t_hold >= 1.5
    track = np.load(tmp_path / "truth_track.npy")
    during = (track[:, 0] >= t_hold) & (track[:, 0] <= t_release)
    assert during.any()
    # height kept while the landing was refused: no descent below 80 % of the 3 m cruise height
    cruise = 3.0
    from sitl.world import generate_world

    world = generate_world("forest", "easy", 1)
    height = world.terrain_down_m(track[during, 1], track[during, 2]) - track[during, 3]
    assert height.min() > 0.8 * cruise, f"descended to {height.min():.2f} m during the hold"
    refusals = [t for t in texts if t["text"].startswith("LAND refused")]
    # its reason: the scale, or the map gone stale because depth whose scale is refuted is never
    # mapped (which of the two the gate lists first depends on the stages' timing)
    assert refusals and ("scale" in refusals[0]["text"] or "map stale" in refusals[0]["text"]), \
        f"no LAND refusal with its reason: {[t['text'] for t in texts]}"
    assert res["landed_at_goal"] and res["unsafe_descents"] == 0 and res["collisions"] == 0
    assert res["success"], res["outcome"]



def test_copter_whose_landing_stays_refused_hands_over_and_exits_3(tmp_path):
    """No rangefinder (ArduPilot's default copter), asked to land 26 m from where it took off: the
    ground it took off from (its one independent scale reference) has left its 40 m map, so no
    check can vouch for the ground at the goal. After safety.land_refused_timeout_s the daemon
    stops waiting: it says what the landing needs, leaves the copter in LOITER at its height, and
    --exit-when-done exits with 3. (A goal near the take-off point may be vouched for by the
    take-off ground check, and then the copter lands.)"""
    from mission.executor import LANDING_NEEDS

    spec = MissionSpec(vehicle="copter", difficulty="easy", seed=1, max_goal_distance_m=26.0, timeout_s=150.0,
                       land_at_goal=True, safety_overrides={"land_refused_timeout_s": 15.0})
    res = run_mission(spec, tmp_path, progress=False)
    texts = _texts(res)
    assert LANDING_NEEDS in "".join(texts), texts  # over 50 characters: it arrives in two chunks
    assert res["daemon_exit_code"] == 3, res["daemon_exit_code"]
    assert res["final_mode"] == "LOITER"
    assert not res["landed_at_goal"] and res["unsafe_descents"] == 0 and res["collisions"] == 0
    track = np.load(tmp_path / "truth_track.npy")
    assert (-track[-20:, 3]).min() > 1.5  # still in the air, holding for the operator


def test_a_rover_rides_out_a_clock_step_a_raising_network_and_a_link_flood_and_names_each(tmp_path):
    """Three faults in one mission, each through the simulator's or the camera's fault control: the
    autopilot's boot clock steps back 5 s without a reboot (named, held while TIMESYNC
    re-synchronises, never taken for a reboot), the depth network raises on every frame for 2 s (the
    perception stage fails: held, named), then 2 s of malformed MAVLink frames on the link (counted,
    the mission goes on). The rover reaches its goal without a collision."""
    faults = [{"after_motion_s": 3.0, "min_speed_m_s": 0.3, "vehicle": {"fault": "clock_jump", "offset_s": -5.0}},
              {"after_motion_s": 9.0, "min_speed_m_s": 0.3, "emulator_raise": True, "clear_after_s": 2.0, "clear": {"emulator_raise": False}},
              {"after_motion_s": 15.0, "min_speed_m_s": 0.3, "vehicle": {"fault": "link_flood", "rate_hz": 300.0, "duration_s": 2.0}}]
    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=18.0, timeout_s=180.0,
                                  faults=faults), tmp_path, progress=False)
    assert len(res["faults_fired"]) == 3, res["faults_fired"]
    texts = res["statustexts"]
    fired = [f["boot_s"] for f in res["faults_fired"]]
    after = [[t["text"] for t in texts if t["boot_s"] >= b and t["text"].startswith("HOLD")] for b in fired]
    assert any("autopilot clock jumped -5.0 s" in x for x in after[0]), after[0]
    assert any("perception failed" in x for x in after[1]), after[1]
    link = res["daemon"]["link"]
    assert link["clock_jumps"] >= 1 and link["reboots"] == 0
    assert not any("rebooted" in t["text"] for t in texts)
    sent = res["link_flood_sent"]
    assert sum(sent.values()) > 500 and link["bad_data"] > 0
    # every absurd frame the daemon read was rejected (the last few may still have been in flight)
    assert sum(link["rejected"].values()) >= 0.95 * sent["absurd"]
    assert link["foreign_messages"] >= 0.95 * sent["wrong_system"]
    assert res["daemon_exit_code"] == 0
    assert res["collisions"] == 0
    assert res["success"], res["outcome"]
