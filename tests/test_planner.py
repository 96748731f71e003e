import itertools
import time
from pathlib import Path

import numpy as np
import pytest

from collector.drone.base import TELLO
from collector.grid import Box, Target
from collector.grid_file import load_grid
from collector.planner import SpeedProfile, plan_tour, route_leg
from collector.planner.search import improve

GRIDS = Path(__file__).resolve().parents[1] / "grids"
FENCE = Box((0.5, 0.5, 0.3), (6.5, 6.5, 2.2))


def _targets(points: list[tuple[float, float, float]]) -> list[Target]:
    return [Target(i, i, 0, 0, *p) for i, p in enumerate(points)]


def _segment_enters(a, b, box: Box, n: int = 400) -> bool:
    pts = np.linspace(np.asarray(a, float), np.asarray(b, float), n)
    return any(box.contains(p) for p in pts)


def _check_tour_shape(tour, targets, start):
    assert sorted(t.point_id for t in tour.order) == sorted(t.point_id for t in targets)
    prev = start
    for target, leg in zip(tour.order, tour.legs, strict=True):
        assert leg.target == target and leg.waypoints[-1] == target.xyz
        assert np.allclose(leg.start, prev) and leg.path == (leg.start, *leg.waypoints)
        prev = target.xyz
    assert tour.cost_s == pytest.approx(sum(leg.time_s for leg in tour.legs))
    assert tour.cost_s >= tour.lower_bound_s - 1e-6


def test_speed_profile_trapezoid_and_max_of_axes():
    p = SpeedProfile(horizontal_mps=0.5, vertical_mps=0.4, accel_mps2=0.5, settle_s=1.0)
    # 0.5 m horizontally reaches 0.5 m/s exactly: 0.5/0.5 + 0.5/0.5 = 2 s; 0.1 m never cruises: 2*sqrt(0.1/0.5).
    assert float(p.flight_time(np.zeros(3), np.array([0.5, 0, 0]))) == pytest.approx(2.0)
    assert float(p.flight_time(np.zeros(3), np.array([0, 0.1, 0]))) == pytest.approx(2 * np.sqrt(0.2))
    # Horizontal and vertical are flown together: the slower axis decides.
    h = float(p.flight_time(np.zeros(3), np.array([3.0, 4.0, 0])))
    v = float(p.flight_time(np.zeros(3), np.array([0, 0, 0.3])))
    assert float(p.flight_time(np.zeros(3), np.array([3.0, 4.0, 0.3]))) == pytest.approx(max(h, v))
    with pytest.raises(ValueError, match="vertical_mps"):
        SpeedProfile(vertical_mps=0.0)


def test_quick_grid_tour_visits_everything_once():
    grid = load_grid(GRIDS / "quick.yaml")
    targets = grid.targets()
    start = (3.2, 3.1, 0.0)
    tour = plan_tour(targets, start, SpeedProfile(), bounds=grid.geofence)
    _check_tour_shape(tour, targets, start)
    assert "ratio" in tour.report() and tour.length_m > 0


def test_local_search_matches_brute_force_on_small_instances():
    rng = np.random.default_rng(1)
    for _ in range(5):
        pts = rng.uniform(0, 4, size=(8, 3))  # node 0 = start
        c = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        ce = np.zeros((9, 9))
        ce[:8, :8] = c
        best = min(sum(c[a, b] for a, b in itertools.pairwise((0, *perm)))
                   for perm in itertools.permutations(range(1, 8)))
        start = np.concatenate([[0], rng.permutation(np.arange(1, 8))])
        path = improve(start, ce)
        assert path[0] == 0 and sorted(path) == list(range(8))
        cost = c[path[:-1], path[1:]].sum()
        assert best - 1e-9 <= cost <= 1.05 * best


def test_paper_grid_near_lower_bound_and_fast():
    grid = load_grid(GRIDS / "5x5.yaml")
    targets = grid.targets()
    t0 = time.perf_counter()
    tour = plan_tour(targets, (1.0, 1.0, 0.0), SpeedProfile(), bounds=grid.geofence)
    elapsed = time.perf_counter() - t0
    _check_tour_shape(tour, targets, (1.0, 1.0, 0.0))
    assert len(tour.order) == 605
    assert tour.ratio <= 1.05, tour.report()
    assert elapsed < 20.0  # ~3 s on 2 free cores; generous for a loaded CI machine


def test_resume_plans_only_the_remaining_points_from_where_the_drone_is():
    grid = load_grid(GRIDS / "quick.yaml")
    remaining = grid.targets()[3:]
    here = (3.4, 3.0, 1.2)
    tour = plan_tour(remaining, here, SpeedProfile())
    _check_tour_shape(tour, remaining, here)


def test_leg_through_a_wall_is_routed_over_it_and_costs_more():
    wall = Box((2.5, 0.5, 0.0), (3.5, 6.5, 1.6))
    start, goal = (2.0, 3.0, 1.0), (4.0, 3.0, 1.0)
    profile = SpeedProfile()
    tour = plan_tour(_targets([goal]), start, profile, keep_out=(wall,), bounds=FENCE)
    _check_tour_shape(tour, _targets([goal]), start)
    leg = tour.legs[0]
    assert len(leg.waypoints) > 1 and leg.detour and tour.detours == 1
    assert not any(_segment_enters(a, b, wall) for a, b in itertools.pairwise(leg.path))
    assert max(p[2] for p in leg.path) > 1.6
    straight = float(profile.flight_time(np.array(start), np.array(goal))) + profile.settle_s
    assert leg.time_s > straight and leg.length_m > 2.0


def test_grid_around_a_pillar_never_enters_it():
    pillar = Box((2.3, 2.3, 0.0), (2.7, 2.7, 2.2))
    pts = [(x, y, z) for z in (1.0, 1.5) for y in np.arange(1.5, 4.01, 0.5) for x in np.arange(1.5, 4.01, 0.5)]
    targets = _targets([p for p in pts if not pillar.contains(p)])
    start = (2.5, 1.0, 1.0)
    tour = plan_tour(targets, start, SpeedProfile(), keep_out=(pillar,), bounds=FENCE, seed=3)
    _check_tour_shape(tour, targets, start)
    for leg in tour.legs:
        assert not any(_segment_enters(a, b, pillar) for a, b in itertools.pairwise(leg.path))


def test_targets_on_both_sides_of_a_wall_cross_it_once():
    wall = Box((2.5, 0.5, 0.0), (3.5, 6.5, 1.6))
    pts = [(x, y, 1.0) for x in (2.0, 4.0) for y in (2.0, 3.0, 4.0, 5.0)]
    tour = plan_tour(_targets(pts), (2.0, 1.0, 1.0), SpeedProfile(), keep_out=(wall,), bounds=FENCE)
    _check_tour_shape(tour, _targets(pts), (2.0, 1.0, 1.0))
    assert tour.detours == 1  # lazy detour costs make a second crossing visibly expensive
    assert [t.x for t in tour.order] == [2.0] * 4 + [4.0] * 4
    for leg in tour.legs:
        assert not any(_segment_enters(a, b, wall) for a, b in itertools.pairwise(leg.path))


def test_route_leg_for_the_mission_and_drone_profiles():
    wall = Box((2.5, 0.5, 0.0), (3.5, 6.5, 1.6))
    assert route_leg((1.0, 1.0, 1.0), (2.0, 2.0, 1.2), (wall,)) == [(2.0, 2.0, 1.2)]
    way = route_leg((2.0, 3.0, 1.0), (4.0, 3.0, 1.0), (wall,), TELLO, bounds=FENCE)
    assert way[-1] == (4.0, 3.0, 1.0) and len(way) >= 2
    assert not any(_segment_enters(a, b, wall) for a, b in itertools.pairwise([(2.0, 3.0, 1.0), *way]))
    t0 = time.perf_counter()
    assert route_leg((2.0, 2.0, 1.0), (4.0, 2.5, 1.2), (wall,), TELLO, bounds=FENCE)[-1] == (4.0, 2.5, 1.2)
    assert time.perf_counter() - t0 < 0.5  # the lattice is cached between legs
    # A DroneProfile is flown at the controller's default limits (rc 40 of 1.0 m/s horizontally).
    assert SpeedProfile.for_drone(TELLO).horizontal_mps == pytest.approx(0.4)
    tour = plan_tour(_targets([(3.0, 3.0, 1.0), (3.5, 3.0, 1.0)]), (3.0, 2.5, 1.0), TELLO)
    assert [t.x for t in tour.order] == [3.0, 3.5]


def test_bad_inputs_are_named():
    box = Box((2.0, 2.0, 0.0), (3.0, 3.0, 2.0))
    with pytest.raises(ValueError, match="start"):
        plan_tour(_targets([(4.0, 4.0, 1.0)]), (2.5, 2.5, 1.0), SpeedProfile(), keep_out=(box,))
    with pytest.raises(ValueError, match="target 0"):
        plan_tour(_targets([(2.5, 2.5, 1.0)]), (4.0, 4.0, 1.0), SpeedProfile(), keep_out=(box,))
    with pytest.raises(ValueError, match="start_xyz"):
        plan_tour(_targets([(4.0, 4.0, 1.0)]), (1.0, float("nan"), 1.0), SpeedProfile())
