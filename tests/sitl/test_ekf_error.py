"""The simulated EKF errs as ArduPilot SITL's does (sitl.vehicle.ekf_error): sizes, alignment, seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import ContractError
from sitl.vehicle.ekf_error import EkfError, EkfErrorConfig
from sitl.vehicle.simulator import Simulator, SimulatorConfig


def _standing(seed: int, ideal: bool = False, seconds: float = 60.0) -> tuple[Simulator, list[dict]]:
    sim = Simulator(SimulatorConfig(vehicle="rover", endpoints=[], ekf_delay_s=2.0, seed=seed,
                                    ekf_error=EkfErrorConfig(ideal=ideal)))
    snaps = []
    for _ in range(int(seconds * 10)):
        sim.run_for(0.1)
        snaps.append({**sim.status()["ekf_error"], "est": sim.autopilot.est_pos(), "yaw": sim.autopilot.yaw(),
                      "truth_yaw": math.atan2(sim.truth().R_world_body[1, 0], sim.truth().R_world_body[0, 0])})
    return sim, snaps


def test_a_standing_rovers_estimate_wanders_as_ardupilots_does():
    sim, snaps = _standing(seed=3)
    z = np.array([s["est"][2] for s in snaps[30:]])  # after the origin (1 s) and alignment
    # ArduPilot SITL at rest: z wanders by about +-0.1 m (the barometer)
    assert 0.08 < np.ptp(z) < 0.5 and np.abs(z).max() < 0.3
    # the yaw: about 13 deg off before the initial alignment (1 s), 1-2 deg after
    early = [s for s in snaps if not s["yaw_aligned"]]
    assert early and all(abs(abs(s["yaw_error_deg"]) - 13.0) < 1e-6 for s in early)
    late = np.array([abs(s["yaw_error_deg"]) for s in snaps if s["yaw_aligned"]])
    assert late.max() < 5.0
    # what the autopilot reports is the truth plus that error
    s = snaps[-1]
    assert math.degrees((s["yaw"] - s["truth_yaw"] + math.pi) % (2 * math.pi) - math.pi) == pytest.approx(s["yaw_error_deg"], abs=1e-3)
    texts = [p[1] for _, kind, p in sim.autopilot.history if kind == "statustext"]
    assert "EKF3 IMU0 MAG0 initial yaw alignment complete" in texts
    # seeded: the same seed gives the same errors, another seed others
    _, again = _standing(seed=3, seconds=5.0)
    assert [s["down_error_m"] for s in again] == [s["down_error_m"] for s in snaps[:50]]
    _, other = _standing(seed=4, seconds=5.0)
    assert [s["down_error_m"] for s in other] != [s["down_error_m"] for s in snaps[:50]]


def test_the_ideal_ekf_is_the_truth():
    sim, snaps = _standing(seed=3, ideal=True, seconds=5.0)
    assert all(s["down_error_m"] == 0.0 and s["yaw_error_deg"] == 0.0 for s in snaps)
    assert np.abs(np.array([s["est"] for s in snaps])).max() < 1e-9


def test_the_yaw_wander_moves_as_the_vehicle_moves():
    """The same process, its clock faster while moving: over the same time a turning vehicle's
    yaw error decorrelates from where it started, a standing one's barely does."""
    def spread(speed: float, rate: float) -> float:
        out = []
        for seed in range(40):
            e = EkfError(EkfErrorConfig(yaw_align_s=0.0), seed)
            e.step(0.02, 0.0, 0.0)
            start = e.yaw_error_rad()
            t = 0.02
            while t < 3.0:
                t += 0.02
                e.step(t, speed, rate)
            out.append(e.yaw_error_rad() - start)
        return float(np.std(out))

    assert spread(2.0, 1.0) > 2.0 * spread(0.0, 0.0)


def test_bad_ekf_error_settings_are_named():
    with pytest.raises(ContractError, match="baro_tau_s"):
        SimulatorConfig(ekf_error=EkfErrorConfig(baro_tau_s=0.0)).validate()
    with pytest.raises(ContractError, match="baro_wander_m"):
        EkfError(EkfErrorConfig(baro_wander_m=-1.0), 0)
