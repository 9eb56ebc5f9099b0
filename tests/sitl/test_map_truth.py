"""The daemon's map judged against the truth, cell by cell (sitl.harness.map_truth), on small
synthetic maps over worlds of a few known obstacles."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import yaml

from companion.config import Config, to_dict
from sitl.harness.bench_nav import WITHIN_BUDGET_MIN, aggregate, error_row
from sitl.harness.map_truth import (ObstacleBand, cell_counts, judge_daemon_map, obstacle_band, phantom_distance_m,
                                    truth_obstacle_raster)
from sitl.world import World
from sitl.world.spec import Ditch, Hole, Log, Rock, ScenarioSpec, Tree

RES = 0.2
TRUNK_NE = (10.0, 0.0)
TRUNK_R = 0.3


def world_of(**obstacles) -> World:  # type: ignore[no-untyped-def]
    """A flat world with just these obstacles."""
    return World(ScenarioSpec(**obstacles))


def trunk_world() -> World:
    return world_of(trees=(Tree(*TRUNK_NE, radius_m=TRUNK_R, height_m=8.0),))


def copter_config() -> Config:
    c = Config()
    return replace(c, vehicle=replace(c.vehicle, kind="copter"))


ROVER = obstacle_band(Config())
COPTER = obstacle_band(copter_config())
CORNER = (5.0, -5.0)  # a 10 m x 10 m raster around the trunk
SHAPE = (50, 50)


def cell_centres(corner, shape, res=RES):  # type: ignore[no-untyped-def]
    ii, jj = np.indices(shape)
    return corner[0] + (ii + 0.5) * res, corner[1] + (jj + 0.5) * res


def footprint_cells(world: World) -> np.ndarray:
    """The cells one of whose 3x3 sample points lies in a ground obstacle's footprint (the world's
    own collision geometry: ``clearance_m <= 0``)."""
    k = (np.arange(3) + 0.5) / 3 * RES
    nn, ee = cell_centres(CORNER, SHAPE)
    sn = (nn - 0.5 * RES)[:, :, None, None] + k[None, None, :, None] + 0 * k[None, None, None, :]
    se = (ee - 0.5 * RES)[:, :, None, None] + 0 * k[None, None, :, None] + k[None, None, None, :]
    return (world.clearance_m(sn.ravel(), se.ravel()).reshape(sn.shape) <= 0).any(axis=(2, 3))


def test_bands_are_the_daemon_s_own_limits() -> None:
    cfg = Config()
    assert ROVER == ObstacleBand(min(cfg.mapping.max_obstacle_height_m, cfg.vehicle.max_step_m),
                                 cfg.vehicle.height_m + cfg.mapping.overhead_margin_m, cfg.vehicle.max_step_m)
    assert (ROVER.low_m, ROVER.high_m, ROVER.max_drop_m) == pytest.approx((0.10, 1.2, 0.15))
    # the copter: its traversability's lethal height (cruise - vertical clearance) up to its overhead cut
    assert (COPTER.low_m, COPTER.high_m, COPTER.max_drop_m) == pytest.approx((2.2, 4.2, None))
    # footprint 0.35 + clearance 0.3 + one 0.2 m cell + k 1.0 x 0.1 m sigma
    assert phantom_distance_m(cfg) == pytest.approx(0.95)


def test_a_trunk_s_cells_are_those_the_world_s_own_footprint_touches() -> None:
    """Agreement with the collision geometry the judge uses: a cell is a true obstacle exactly when
    one of its 3x3 sample points lies in the trunk's footprint (world.clearance_m < 0)."""
    world = trunk_world()
    got = truth_obstacle_raster(world, CORNER, SHAPE, RES, ROVER)
    want = footprint_cells(world)
    assert want.sum() > 0.9 * np.pi * TRUNK_R**2 / RES**2  # the disc and the cells its edge touches
    np.testing.assert_array_equal(got, want)
    # the copter at 3 m passes the same trunk no better
    np.testing.assert_array_equal(truth_obstacle_raster(world, CORNER, SHAPE, RES, COPTER), want)


def test_what_the_vehicle_can_pass_is_no_obstacle() -> None:
    # a rock lower than the rover's obstacle height, and a shallow hole, are nothing; a 0.4 m rock
    # is one, but only where its dome rises above 0.10 m (less than its whole footprint)
    low = world_of(rocks=(Rock(10.0, 0.0, radius_m=0.5, height_m=0.08),), holes=(Hole(8.0, 2.0, 0.8, 0.1),))
    assert not truth_obstacle_raster(low, CORNER, SHAPE, RES, ROVER).any()
    rock = world_of(rocks=(Rock(10.0, 0.0, radius_m=0.5, height_m=0.4),))
    tall, footprint = truth_obstacle_raster(rock, CORNER, SHAPE, RES, ROVER), footprint_cells(rock)
    assert 0 < tall.sum() < footprint.sum() and not (tall & ~footprint).any()
    nn, ee = cell_centres(CORNER, SHAPE)
    # a canopy from 5.5 m up is overhead for both; one down to 2.5 m is in the copter's way, not the rover's
    trunk_only = truth_obstacle_raster(trunk_world(), CORNER, SHAPE, RES, ROVER)
    high = world_of(trees=(Tree(*TRUNK_NE, radius_m=TRUNK_R, height_m=8.0, canopy_radius_m=2.0, canopy_half_height_m=2.5),))
    low_canopy = world_of(trees=(Tree(*TRUNK_NE, radius_m=TRUNK_R, height_m=5.0, canopy_radius_m=2.0,
                                      canopy_half_height_m=2.5),))
    for w in (high, low_canopy):
        np.testing.assert_array_equal(truth_obstacle_raster(w, CORNER, SHAPE, RES, ROVER), trunk_only)
    np.testing.assert_array_equal(truth_obstacle_raster(high, CORNER, SHAPE, RES, COPTER), trunk_only)
    under = truth_obstacle_raster(low_canopy, CORNER, SHAPE, RES, COPTER)
    assert under.sum() > 0.8 * np.pi * 2.0**2 / RES**2 > 10 * trunk_only.sum()
    # a ditch deeper than the rover's step blocks it across its floor; the copter flies over it
    ditch = world_of(ditches=(Ditch((10.0, -3.0), (10.0, 3.0), half_width_m=0.6, depth_m=0.5),))
    d = truth_obstacle_raster(ditch, CORNER, SHAPE, RES, ROVER)
    assert d[(np.abs(nn - 10.0) < 0.3) & (np.abs(ee) < 2.5)].all()
    assert not d[(np.abs(nn - 10.0) > 0.6) | (np.abs(ee) > 3.6)].any()
    assert not truth_obstacle_raster(ditch, CORNER, SHAPE, RES, COPTER).any()
    # a log (0.25 m, its axis 0.2 m up) is one for the rover over its length
    log_ = truth_obstacle_raster(world_of(logs=(Log((10.0, -2.0), (10.0, 2.0), 0.25),)), CORNER, SHAPE, RES, ROVER)
    assert log_[(np.abs(nn - 10.0) < 0.15) & (np.abs(ee) < 2.0)].all()
    assert not log_[(np.abs(nn - 10.0) > 0.25 + RES) | (np.abs(ee) > 2.25 + RES)].any()


def _counts(blocked, ever=None, track_e_m=3.0, final_ne=(7.0, 3.0)):  # type: ignore[no-untyped-def]
    """Counts on the 10 m raster around the trunk: everything observed, a track north along
    ``track_e_m`` (east), the vehicle's last position ``final_ne``."""
    truth = truth_obstacle_raster(trunk_world(), CORNER, SHAPE, RES, ROVER)
    track_ne = np.stack([np.linspace(5.0, 15.0, 101), np.full(101, track_e_m)], axis=1)
    to_ij = lambda ne: (np.asarray(ne) - np.asarray(CORNER)) / RES - 0.5  # noqa: E731
    ever = np.zeros(SHAPE, bool) if ever is None else ever
    return truth, cell_counts(truth, np.ones(SHAPE, bool), blocked, ever, to_ij(track_ne), tuple(to_ij(final_ne)), RES,
                              phantom_distance_m(Config()))


def _disc(centre_ne, radius_m):  # type: ignore[no-untyped-def]
    nn, ee = cell_centres(CORNER, SHAPE)
    return np.hypot(nn - centre_ne[0], ee - centre_ne[1]) <= radius_m


def test_a_map_that_blocks_the_trunk_misses_nothing_one_that_leaves_it_free_misses_its_cells() -> None:
    inflated = _disc(TRUNK_NE, TRUNK_R + 0.65)  # the trunk and its costmap inflation
    truth, c = _counts(inflated)
    assert c.missed_obstacle_cells == 0 and c.seen_obstacle_cells == truth.sum() > 0
    _, c = _counts(np.zeros(SHAPE, bool))
    assert c.missed_obstacle_cells == truth.sum()
    assert c.missed_obstacle_cells_near == 0  # the vehicle ended 3.6 m from the trunk
    _, c = _counts(np.zeros(SHAPE, bool), final_ne=(9.0, 1.5))
    assert c.missed_obstacle_cells_near == truth.sum()  # it ended beside the trunk it took for free
    # half the trunk blocked: the other half is missed
    _, c = _counts(inflated & (cell_centres(CORNER, SHAPE)[0] < TRUNK_NE[0]))
    assert 0 < c.missed_obstacle_cells < truth.sum()
    # a track 12 m away: the trunk was beyond the camera's mapping range, nothing judged
    _, c = _counts(np.zeros(SHAPE, bool), track_e_m=-12.0)
    assert c.seen_obstacle_cells == 0 and c.missed_obstacle_cells == 0
    # never observed (the final map has no count there): not missed either
    truth = truth_obstacle_raster(trunk_world(), CORNER, SHAPE, RES, ROVER)
    c = cell_counts(truth, ~_disc(TRUNK_NE, 1.0), np.zeros(SHAPE, bool), np.zeros(SHAPE, bool),
                    np.array([[0.0, 0.0], [49.0, 49.0]]), (0.0, 0.0), RES, 0.95)
    assert c.seen_obstacle_cells == 0 and c.missed_obstacle_cells == 0


def test_a_lethal_cell_in_open_ground_is_a_phantom_one_within_the_trunk_s_inflation_is_not() -> None:
    def one_cell(ne):  # type: ignore[no-untyped-def]
        m = np.zeros(SHAPE, bool)
        m[int((ne[0] - CORNER[0]) / RES), int((ne[1] - CORNER[1]) / RES)] = True
        return m

    open_ground = one_cell((13.05, 3.05))
    beside = one_cell((TRUNK_NE[0] + TRUNK_R + 0.55, 0.05))  # 0.6 m from the trunk's surface
    farther = one_cell((TRUNK_NE[0] + TRUNK_R + 1.25, 0.05))  # 1.3 m from it: beyond 0.95 m of inflation
    _, c = _counts(open_ground, ever=open_ground | beside)
    assert (c.phantom_lethal_cells, c.phantom_lethal_cells_final, c.ever_blocked_cells) == (1, 1, 2)
    _, c = _counts(beside, ever=beside | farther)
    assert (c.phantom_lethal_cells, c.phantom_lethal_cells_final) == (1, 0)
    # the trunk's full inflation, blocked all along: no phantom
    inflated = _disc(TRUNK_NE, TRUNK_R + 0.65)
    _, c = _counts(inflated, ever=inflated)
    assert c.phantom_lethal_cells == 0 and c.phantom_lethal_cells_final == 0 and c.ever_blocked_cells == inflated.sum()


def _report(tmp_path, offset_ne, blocked_fn, ever_ne):  # type: ignore[no-untyped-def]
    """A mission's report folder as the harness and the daemon leave it: the daemon's config and its
    map in its own frame (the world's minus ``offset_ne``)."""
    cfg = Config()
    (tmp_path / "daemon").mkdir(parents=True)
    (tmp_path / "daemon_config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    n, oi, oj = 100, 20, -50  # a 20 m map from (4 m, -10 m) in the daemon's frame
    ii, jj = np.indices((n, n))
    cn, ce = (oi + ii + 0.5) * RES, (oj + jj + 0.5) * RES
    np.savez_compressed(tmp_path / "daemon" / "daemon_map.npz", map_count=np.ones((n, n), np.int32),
                        map_elevation=np.zeros((n, n)), map_origin_ij=np.array([oi, oj]), map_resolution_m=np.array(RES),
                        costmap_blocked=blocked_fn(cn, ce), costmap_origin_ij=np.array([oi, oj]),
                        ever_blocked_ne_m=np.asarray(ever_ne, dtype=np.float64).reshape(-1, 2))
    return tmp_path


def test_a_report_folder_is_judged_in_the_daemon_s_frame_offset_by_the_start(tmp_path) -> None:
    """The daemon's frame starts at the vehicle's start: a trunk at world (10, 0) from a start at
    world (3.3, -2.1) is at (6.7, 2.1) in the daemon's map."""
    world, off = trunk_world(), (3.3, -2.1)
    t_n, t_e = TRUNK_NE[0] - off[0], TRUNK_NE[1] - off[1]
    # the true track (world frame) from the start to beside the trunk
    track = np.stack([np.linspace(off[0], 9.2, 50), np.linspace(off[1], -0.5, 50)], axis=1)

    def around_trunk(cn, ce):  # type: ignore[no-untyped-def]
        return np.hypot(cn - t_n, ce - t_e) <= TRUNK_R + 0.65

    phantom = (t_n + 3.0 + 0.1, t_e + 0.1)  # a cell centre 3 m from the trunk
    r = judge_daemon_map(_report(tmp_path / "a", off, around_trunk, [phantom]), world, off, track)
    assert r["seen_obstacle_cells"] > 0 and r["missed_obstacle_cells"] == 0, r
    assert r["phantom_lethal_cells"] == 1 and r["phantom_lethal_cells_final"] == 0 and r["ever_blocked_cells"] == 1
    free = judge_daemon_map(_report(tmp_path / "b", off, lambda cn, ce: np.zeros(cn.shape, bool), []), world, off, track)
    assert free["missed_obstacle_cells"] == r["seen_obstacle_cells"] and free["phantom_lethal_cells"] == 0
    assert free["missed_obstacle_cells_near"] == free["missed_obstacle_cells"]  # it stopped beside the trunk
    # judged without the offset the map's blocked disc lies 3.9 m from the trunk: all of it phantom
    wrong = judge_daemon_map(_report(tmp_path / "c", off, around_trunk, []), world, (0.0, 0.0), track)
    assert wrong["phantom_lethal_cells_final"] > 0.8 * np.pi * (TRUNK_R + 0.65) ** 2 / RES**2
    # a daemon that left no map: no figures
    (tmp_path / "d").mkdir()
    assert set(judge_daemon_map(tmp_path / "d", world, off, track).values()) == {None}


def test_the_bench_summary_totals_and_medians_the_cell_counts_over_missions_that_left_a_map() -> None:
    rows = [{**error_row(s), "outcome": "goal", "success": True, "collisions": 0, "unsafe_descents": 0, "spl": 0.9,
             "wall_s": 60.0, "missed_obstacle_cells": m, "missed_obstacle_cells_near": 0, "phantom_lethal_cells": p,
             "phantom_lethal_cells_final": 1} for s, m, p in ((1, 0, 40), (2, 6, 10), (3, 3, 25))]
    rows.append({**error_row(4), "error": "RuntimeError: lost twice"})  # no mission, no map
    out = aggregate(rows)
    assert out["missed_obstacle_cells_total"] == 9 and out["missed_obstacle_cells_median"] == 3
    assert out["phantom_lethal_cells_total"] == 75 and out["phantom_lethal_cells_median"] == 25
    assert out["phantom_lethal_cells_final_total"] == 3 and out["missed_obstacle_cells_near_total"] == 0


def test_the_bench_summary_tells_failures_on_a_starved_machine_from_the_others() -> None:
    def row(seed: int, success: bool, within: float | None) -> dict:
        return {**error_row(seed), "outcome": "goal" if success else "timeout", "success": success, "collisions": 0,
                "unsafe_descents": 0, "spl": 0.9 if success else 0.0, "wall_s": 60.0,
                "latency_within_budget_share": within, "starved": None if within is None else within < WITHIN_BUDGET_MIN}
    out = aggregate([row(1, True, 0.99), row(2, False, 0.55), row(3, False, 0.97), row(4, True, 0.8), row(5, False, None)])
    assert out["starved_missions"] == 2
    assert out["failures_starved"] == 1 and out["failures_with_budget"] == 1  # seed 5: no latency measured
    assert out["latency_within_budget_share_median"] == pytest.approx(0.885)
