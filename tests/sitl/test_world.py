"""Worlds: determinism, feasibility, truth queries against closed-form geometry, scenario files, CLI."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from companion.errors import ConfigError, ContractError
from sitl.world import DIFFICULTIES, World, dump_scenario, generate_world, load_scenario, world_from_dict
from sitl.world import cli as world_cli
from sitl.world.spec import Ditch, Hole, Log, Pose2D, Rock, ScenarioSpec, TerrainSpec, Tree, Wave

EXAMPLE = Path(__file__).resolve().parents[2] / "sitl" / "world" / "scenarios" / "example.yaml"


def flat_spec(**kw: object) -> ScenarioSpec:
    base = ScenarioSpec(name="t", bounds_ne_m=((-5.0, -10.0), (35.0, 10.0)), start=Pose2D(0.0, 0.0, 0.0),
                        goal=Pose2D(30.0, 0.0), terrain=TerrainSpec(resolution_m=0.25, margin_m=10.0))
    return replace(base, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------- generation
def test_same_seed_same_world_and_different_seed_different_world():
    a = generate_world("forest", "medium", 3).to_dict()
    b = generate_world("forest", "medium", 3).to_dict()
    c = generate_world("forest", "medium", 4).to_dict()
    assert a == b
    assert a != c


@pytest.mark.parametrize("difficulty", DIFFICULTIES)
def test_every_difficulty_has_a_feasible_path_of_sensible_length(difficulty):
    for seed in (0, 1):
        w = generate_world("forest", difficulty, seed)
        straight = float(np.linalg.norm(w.goal_ne_m - w.start_ne_m))
        assert 40.0 <= straight <= 61.0
        length, pts = w.shortest_path(0.35)
        assert math.isfinite(length)
        assert straight - 1e-6 <= length <= 1.5 * straight
        # the reference path itself is collision free for the footprint (to within the grid cell)
        assert np.all(w.clearance_m(pts[1:-1, 0], pts[1:-1, 1]) >= 0.35 - 1e-9)


def test_difficulty_levels_grow_in_clutter_and_negative_obstacles_start_at_medium():
    e, m, h = (generate_world("forest", d, 5) for d in DIFFICULTIES)
    assert len(e.trees) < len(m.trees) < len(h.trees)
    assert len(e.rocks) < len(m.rocks) < len(h.rocks)
    assert len(e.holes) + len(e.ditches) == 0 and len(e.grass) == 0
    for w in (m, h):
        assert len(w.holes) > 0 and len(w.ditches) > 0 and len(w.grass) > 0 and len(w.logs) > 0
    assert all(t.canopy_radius_m > 0 for t in m.trees)
    assert len(generate_world("meadow", "medium", 5).trees) == 0


def test_start_and_goal_are_clear_and_the_start_faces_the_goal():
    w = generate_world("forest", "hard", 11)
    for p in (w.start_ne_m, w.goal_ne_m):
        assert w.clearance_m(p[0], p[1]) >= 2.0
    to_goal = w.goal_ne_m - w.start_ne_m
    assert w.start_yaw_rad == pytest.approx(math.atan2(to_goal[1], to_goal[0]))


def test_generator_rejects_unknown_names():
    with pytest.raises(ConfigError, match="difficulty"):
        generate_world("forest", "brutal", 0)
    with pytest.raises(ConfigError, match="scenario"):
        generate_world("desert", "easy", 0)


# ---------------------------------------------------------------- truth queries, known answers
def test_terrain_follows_the_wave_formula_and_holes_are_carved():
    wave = Wave(amplitude_m=0.5, wavelength_m=20.0, direction_deg=90.0, phase_deg=0.0)
    w = World(flat_spec(terrain=TerrainSpec(resolution_m=0.25, margin_m=10.0, waves=(wave,)),
                        holes=(Hole(10.0, 5.0, 1.0, 0.6),)))
    east = np.array([0.0, 2.5, 5.0, -7.5])
    north = np.full(4, 20.0)
    # height = 0.5 sin(2 pi east / 20); at nodes the bilinear grid is exact
    np.testing.assert_allclose(w.terrain_down_m(north, east), -0.5 * np.sin(2 * np.pi * east / 20.0), atol=1e-12)
    # hole centre: the wave's ground at (10, 5) plus the full depth
    assert w.terrain_down_m(10.0, 5.0) == pytest.approx(-0.5 + 0.6, abs=1e-12)
    n = w.terrain_normal(20.0, 0.0)
    slope = 0.5 * 2 * np.pi / 20.0  # d height / d east at east = 0
    # the upward normal leans downhill (towards -east here)
    np.testing.assert_allclose(n, np.array([0.0, -slope, -1.0]) / math.hypot(1.0, slope), atol=2e-3)


def test_ground_clearance_and_collides_match_closed_form_footprints():
    w = World(flat_spec(trees=(Tree(10.0, 0.0, 0.3, 8.0, 2.0, 2.0),), rocks=(Rock(15.0, 3.0, 0.6, 0.4),),
                        logs=(Log((20.0, -2.0), (20.0, 2.0), 0.25),), holes=(Hole(25.0, -4.0, 1.0, 0.5),),
                        ditches=(Ditch((28.0, 5.0), (28.0, 9.0), 0.5, 0.5),)))
    cases = [
        ((10.0, 2.0), 2.0 - 0.3),  # trunk (the canopy overhead does not count)
        ((15.0, 4.0), 1.0 - 0.6),  # rock footprint
        ((21.0, 0.0), 1.0 - 0.25),  # log body
        ((20.0, 3.0), 1.0 - 0.25),  # log end cap
        ((25.0, -4.0), -1.0),  # inside the hole, at its centre
        ((28.0, 3.0), 2.0 - 0.5),  # ditch end
    ]
    pts = np.array([c[0] for c in cases])
    expect = np.array([c[1] for c in cases])
    got = w.clearance_m(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(np.minimum(got, 10.0), expect, atol=1e-9)
    assert w.collides(10.0, 2.0, 1.71) and not w.collides(10.0, 2.0, 1.69)
    assert w.collides(25.0, -4.0, 0.1)
    assert isinstance(w.clearance_m(10.0, 2.0), float)


def test_point_clearance_distance_and_is_free_match_closed_form_solids():
    w = World(flat_spec(trees=(Tree(10.0, 0.0, 0.3, 8.0, 2.0, 2.0),), rocks=(Rock(15.0, 3.0, 0.6, 0.45),)))
    # rock with height = 0.75 * radius is a sphere of radius 0.6 centred 0.15 m below ground
    pts = np.array([
        [10.0, 1.0, -1.0],  # 1 m from the trunk axis, 1 m above ground -> trunk at 0.7, ground at 1
        [10.0, 1.5, -8.0],  # level with the canopy centre (sphere r = 2), 1.5 m out: 0.5 inside
        [15.0, 3.0, 0.15 - 1.0],  # 1 m above the sphere centre -> 0.4 from its surface
        [5.0, -5.0, -2.0],  # open air, 2 m above ground
        [5.0, -5.0, 0.5],  # underground
        [10.0, 0.1, -1.0],  # inside the trunk
    ])
    np.testing.assert_allclose(w.distance_to_surface_m(pts), [0.7, 0.5, 0.4, 2.0, 0.5, 0.2], atol=1e-9)
    np.testing.assert_allclose(w.clearance_m(pts[:, 0], pts[:, 1], pts[:, 2]), [0.7, -0.5, 0.4, 2.0, -0.5, -0.2],
                               atol=1e-9)
    assert w.is_free(pts).tolist() == [True, False, True, True, False, False]
    with pytest.raises(ContractError, match=r"\[N, 3\]"):
        w.distance_to_surface_m(np.zeros((4, 2)))


def test_vectorised_ground_clearance_agrees_with_a_reference_loop(rng):
    w = generate_world("forest", "hard", 2)
    pts = rng.uniform(w.bounds_ne_m[0], w.bounds_ne_m[1], size=(400, 2))

    def ref(n: float, e: float) -> float:
        d = [math.hypot(n - t.north_m, e - t.east_m) - t.radius_m for t in w.trees]
        d += [math.hypot(n - r.north_m, e - r.east_m) - r.radius_m for r in w.rocks]
        d += [math.hypot(n - h.north_m, e - h.east_m) - h.radius_m for h in w.holes]
        for seg, r in [((lg.from_ne_m, lg.to_ne_m), lg.radius_m) for lg in w.logs] + \
                [((dd.from_ne_m, dd.to_ne_m), dd.half_width_m) for dd in w.ditches]:
            a, b = np.array(seg[0]), np.array(seg[1])
            s = np.clip(np.dot([n, e] - a, b - a) / np.dot(b - a, b - a), 0, 1)
            d.append(float(np.linalg.norm(a + s * (b - a) - [n, e])) - r)
        return min(d)

    np.testing.assert_allclose(w.clearance_m(pts[:, 0], pts[:, 1]), [ref(*p) for p in pts], atol=1e-9)
    soft = w.soft_mask(pts[:, 0], pts[:, 1])
    ref_soft = [any(math.hypot(p[0] - g.north_m, p[1] - g.east_m) <= g.radius_m for g in w.grass) for p in pts]
    assert soft.tolist() == ref_soft


def test_shortest_path_on_open_ground_is_the_straight_line_and_detours_around_a_wall():
    open_w = World(flat_spec())
    assert open_w.shortest_path_length_m(0.35) == pytest.approx(30.0, rel=2e-3)
    # a ditch across the whole width except a gap at east in [6, 10]: the path must pass the gap
    wall = World(flat_spec(ditches=(Ditch((15.0, -12.0), (15.0, 5.0), 0.5, 0.5),)))
    length, pts = wall.shortest_path(0.35)
    gap_e = 5.0 + 0.5 + 0.35
    lower = 2 * math.hypot(15.0, gap_e)  # straight to the gap's corner and on to the goal
    assert lower <= length <= lower * 1.03
    closed = World(flat_spec(ditches=(Ditch((15.0, -12.0), (15.0, 12.0), 0.5, 0.5),)))
    assert closed.shortest_path_length_m(0.35) == math.inf


# ---------------------------------------------------------------- scenario files
def test_example_scenario_loads_and_round_trips(tmp_path):
    w = load_scenario(EXAMPLE)
    assert len(w.trees) == 4 and len(w.ditches) == 1
    assert math.isfinite(w.shortest_path_length_m(0.35))
    p = tmp_path / "again.yaml"
    p.write_text(dump_scenario(w))
    w2 = load_scenario(p)
    assert w2.to_dict() == w.to_dict()
    np.testing.assert_array_equal(w2.grid_down_m, w.grid_down_m)


def test_generated_world_round_trips_through_yaml(tmp_path):
    w = generate_world("forest", "medium", 8)
    p = tmp_path / "gen.yaml"
    p.write_text(dump_scenario(w))
    w2 = load_scenario(p)
    np.testing.assert_array_equal(w2.cyl, w.cyl)
    np.testing.assert_array_equal(w2.sph, w.sph)
    np.testing.assert_array_equal(w2.grid_down_m, w.grid_down_m)


def _example_dict() -> dict:
    return yaml.safe_load(EXAMPLE.read_text())


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(colour="green"), r"unknown key\(s\) \['colour'\]"),
        (lambda d: d["trees"][0].update(radius="wide"), r"trees\[0\]: unknown key"),
        (lambda d: d["trees"][0].update(radius_m=-0.2), r"trees\[0\].*radius_m must be > 0"),
        (lambda d: d["trees"][1].update(canopy_half_height_m=10.0), r"canopy reaches down"),
        (lambda d: d["rocks"][0].update(height_m="tall"), r"rocks\[0\]\.height_m: must be a number"),
        (lambda d: d["logs"][0].update(to_ne_m=[21, -4]), r"shorter than 0.1 m"),
        (lambda d: d.update(goal={"north_m": 90, "east_m": 0}), r"goal .* outside bounds_ne_m"),
        (lambda d: d.update(bounds_ne_m=[[45, 12], [-5, -12]]), r"bounds_ne_m must be"),
        (lambda d: d["terrain"]["waves"][0].update(amplitude_m=5.0), r"wave too steep"),
        (lambda d: d["trees"].append({"north_m": 0.2, "east_m": 0.1}), r"start \(0.00, 0.00\) is .* closer than"),
        (lambda d: d["ditches"].append({"from_ne_m": [30, -13], "to_ne_m": [30, 13], "half_width_m": 0.6,
                                        "depth_m": 0.5}), r"no collision-free path"),
    ],
)
def test_scenario_validation_rejects_bad_files_with_a_clear_message(tmp_path, edit, message):
    d = _example_dict()
    edit(d)
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match=message):
        load_scenario(p)


def test_scenario_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read scenario file"):
        load_scenario(tmp_path / "missing.yaml")
    p = tmp_path / "broken.yaml"
    p.write_text("trees: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="must be a mapping"):
        world_from_dict([1, 2, 3])


# ---------------------------------------------------------------- command line
def test_world_cli_draws_the_top_view(tmp_path, capsys):
    png = tmp_path / "top.png"
    assert world_cli.main(["--scenario", "forest", "--difficulty", "easy", "--seed", "1", "--png", str(png),
                           "--px-per-m", "4"]) == 0
    img = cv2.imread(str(png))
    w = generate_world("forest", "easy", 1)
    (n0, e0), (n1, e1) = w.bounds_ne_m
    assert img.shape == (math.ceil((n1 - n0 + 6) * 4), math.ceil((e1 - e0 + 6) * 4), 3)
    # the start marker (green) sits at the start position: north up, east right, 3 m margin
    col = int(round((w.start_ne_m[1] - (e0 - 3)) * 4))
    row = int(round((n1 + 3 - w.start_ne_m[0]) * 4))
    b, g, r = img[row, col]
    assert g > 150 and r < 60 and b < 60
    assert '"shortest_path_m"' in capsys.readouterr().out
    assert world_cli.main(["--scenario", str(tmp_path / "nope.yaml")]) == 2
