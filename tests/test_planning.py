from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from choral_daemon.plan_report import plan_document
from planners.costs import Method, rates_at
from planners.errors import TeamError
from planners.geometry import sample_segments
from planners.grid import SemanticGrid, make_grid
from planners.planning import PlanParams, build_cost_model, plan_mission, solve_plan
from planners.scenarios import scenario
from planners.targets import TargetParams, find_targets
from planners.team import CollisionModel, Platform, RobotSpec, Team

from .plan_check import check_plan

GROUND = RobotSpec("ugv1", Platform.GROUND, 0.5, terrain_rates={"default": 1e-5, "rough": 0.05})
DRONE = RobotSpec("uav1", Platform.AERIAL, 1.0, collision=CollisionModel(beta=10.0, d_half=0.25))


def rough_length(grid: SemanticGrid, path: tuple[tuple[float, float], ...]) -> float:
    p = np.array(path).reshape(-1, 2)
    if len(p) < 2:
        return 0.0
    points, _, ds = sample_segments(p[:-1], p[1:], grid.resolution / 2)
    rough = grid.labels_at(points) == grid.class_index("rough")
    return float(ds[rough].sum())


def test_het_plan_keeps_the_ground_robot_off_rough_ground(rough_band: SemanticGrid) -> None:
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0)
    params = PlanParams(safety_distance=0.3, time_limit_s=1.0)
    het = plan_mission(rough_band, team, params)
    hom = plan_mission(
        rough_band, team, PlanParams(method=Method.HOMOGENEOUS, safety_distance=0.3, time_limit_s=1.0)
    )
    for plan in (het, hom):
        check_plan(plan_document(plan, rough_band), rough_band)
        assert not plan.unserved
    het_ground = next(r for r in het.robots if r.robot.name == "ugv1")
    hom_ground = next(r for r in hom.robots if r.robot.name == "ugv1")
    assert hom_ground.targets, "the homogeneous plan gives the ground robot targets across the band"
    assert rough_length(rough_band, hom_ground.path) > 1.0
    assert rough_length(rough_band, het_ground.path) == pytest.approx(0.0, abs=0.05)
    assert het.worst.traversability_risk < hom.worst.traversability_risk


def test_costs_equal_path_metrics(rough_band: SemanticGrid) -> None:
    """Each robot's arc cost is its time plus alpha times the accident probability of the path."""
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0)
    targets = find_targets(rough_band, TargetParams(safety_distance=0.3))
    model = build_cost_model(rough_band, team, targets, safety_distance=0.3)
    for k, robot in enumerate(team.robots):
        pp = model.paths[k]
        for i, j in ((0, 1), (1, 3), (2, 0)):
            path = pp.polyline(i, j)
            points, _, ds = sample_segments(path[:-1], path[1:], rough_band.resolution)
            terrain, collision = rates_at(rough_band, robot, points)
            expected = ds.sum() / robot.speed + 3.0 * (1 - np.exp(-((terrain + collision) * ds).sum()))
            assert model.cost[k, i, j] == pytest.approx(expected, rel=1e-6)
            assert model.distance[k, i, j] == pytest.approx(ds.sum(), rel=1e-9)


def test_every_robot_starts_where_it_is_and_replans_from_there(rough_band: SemanticGrid) -> None:
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0)
    targets = find_targets(rough_band, TargetParams(safety_distance=0.3))
    starts = [(10.0, 11.0), (3.0, 9.0)]
    model = build_cost_model(rough_band, team, targets, safety_distance=0.3, starts=starts)
    plan = solve_plan(model, time_limit_s=1.0)
    check_plan(plan_document(plan, rough_band), rough_band)
    assert [r.start for r in plan.robots] == starts
    for r in plan.robots:
        assert len(r.reached_at) == len(r.targets)
        for vertex, tid in zip(r.reached_at, r.targets, strict=True):
            assert r.path[vertex] == pytest.approx(plan.targets[tid].inspect_xy)
    # Warm-started from its own answer, the solve is no worse.
    warm = {r.robot.name: list(r.targets) for r in plan.robots}
    again = solve_plan(model, time_limit_s=0.5, warm_start=warm)
    assert again.objective <= plan.objective + 1e-9
    # Serving only some targets leaves the rest out entirely.
    part = solve_plan(model, time_limit_s=0.5, visit=[1, 2])
    assert sorted(t for r in part.robots for t in r.targets) == [1, 2]


def test_builtin_scenario_plans_every_target_and_writes_valid_json(tmp_path: Path) -> None:
    sc = scenario("orchard")
    plan = plan_mission(sc.grid, sc.team, PlanParams(safety_distance=sc.safety_distance, time_limit_s=2.0))
    doc = json.loads(json.dumps(plan_document(plan, sc.grid)))
    check_plan(doc, sc.grid)
    assert not doc["unserved"]
    assert len(doc["robots"]) == 3
    assert sum(len(r["targets"]) for r in doc["robots"]) == 30


def test_walled_off_target_is_named_unserved_with_a_reason(rough_band: SemanticGrid) -> None:
    labels = rough_band.labels.copy()
    # A box of obstacles around the target at (18, 8).
    iy, ix = int(8.0 / 0.25), int(18.0 / 0.25)
    labels[iy - 4 : iy + 5, ix - 4 : ix + 5] = rough_band.class_index("obstacle")
    labels[iy - 3 : iy + 4, ix - 3 : ix + 4] = rough_band.class_index("free")
    labels[iy, ix] = rough_band.class_index("task")
    grid = rough_band.with_labels(labels)
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0)
    plan = plan_mission(grid, team, PlanParams(safety_distance=0.3, time_limit_s=1.0))
    doc = plan_document(plan, grid)
    check_plan(doc, grid)
    (u,) = plan.unserved
    assert plan.targets[u.id].xy == pytest.approx((18.125, 8.125))
    assert u.reason


def test_a_start_inside_the_safety_margin_steps_out_first(rough_band: SemanticGrid) -> None:
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0)
    targets = find_targets(rough_band, TargetParams(safety_distance=0.3))
    starts = [(0.4, 6.0), (3.0, 9.0)]  # the drone is 0.25 m from the west wall's cell centres
    assert float(rough_band.distance_at(starts[0])) < 0.3
    model = build_cost_model(rough_band, team, targets, safety_distance=0.3, starts=starts)
    plan = solve_plan(model, time_limit_s=0.5)
    assert not plan.unserved
    drone = plan.robots[0]
    assert drone.path[0] == starts[0]
    assert float(rough_band.distance_at(drone.path[1])) >= 0.3
    check_plan(plan_document(plan, rough_band), rough_band)


def test_a_robot_standing_on_a_target_still_has_it_to_visit(rough_band: SemanticGrid) -> None:
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0)
    targets = find_targets(rough_band, TargetParams(safety_distance=0.3))
    on_target = targets[2].inspect_xy
    assert on_target is not None
    model = build_cost_model(rough_band, team, targets, safety_distance=0.3, starts=[on_target, (3.0, 9.0)])
    plan = solve_plan(model, time_limit_s=0.5)
    assert sorted(t for r in plan.robots for t in r.targets) == [1, 2, 3]


def path_risk(grid: SemanticGrid, robot: RobotSpec, path: np.ndarray) -> float:
    points, _, ds = sample_segments(path[:-1], path[1:], grid.resolution)
    terrain, collision = rates_at(grid, robot, points)
    return float(-np.expm1(-((terrain + collision) * ds).sum()))


def test_normalised_safety_weighs_the_riskiest_pair_like_the_longest(rough_band: SemanticGrid) -> None:
    targets = find_targets(rough_band, TargetParams(safety_distance=0.3))
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0, safety_scale="normalised")
    model = build_cost_model(rough_band, team, targets, safety_distance=0.3)
    shortest = build_cost_model(rough_band, team, targets, safety_distance=0.3, method=Method.HOMOGENEOUS)
    n = len(shortest.distance[0])
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    longest = max(shortest.distance[0][i, j] for i, j in pairs)
    riskiest = max(
        path_risk(rough_band, r, shortest.paths[0].polyline(i, j)) for r in team.robots for i, j in pairs
    )
    expected = 3.0 * longest / riskiest
    for k, robot in enumerate(team.robots):
        for i, j in pairs:
            p = path_risk(rough_band, robot, model.paths[k].polyline(i, j))
            if p > 1e-6:
                weight = (model.cost[k, i, j] - model.distance[k, i, j] / robot.speed) / p
                assert weight == pytest.approx(expected, rel=1e-4)
    with pytest.raises(TeamError, match="safety_scale"):
        Team(robots=(DRONE,), safety_scale="relative")


def test_drones_keep_clear_of_obstacles_through_clearance_rings() -> None:
    """Around a pillar, the ground robot (no collision model) hugs the safety distance; the
    drone takes the ring of corners where its collision rate has fallen to 1% per metre."""
    from planners.planning import clearance_rings
    from planners.roadmap import NODE_CLEARANCE

    from .conftest import CLASSES, FREE, OBSTACLE, TASK

    res = 0.1
    labels = np.full((120, 200), FREE, dtype=np.uint8)
    labels[:, 0] = labels[:, -1] = labels[0, :] = labels[-1, :] = OBSTACLE
    labels[50:70, 90:110] = OBSTACLE  # a 2 x 2 m pillar between the depot and the target
    labels[60, 170] = TASK
    grid = make_grid(labels, CLASSES, resolution=res, depot=(3.05, 6.05), source="pillar")
    team = Team(robots=(DRONE, GROUND), safety_weight=3.0)
    safety = 0.3
    (ring,) = clearance_rings(team, safety)
    assert ring == pytest.approx(0.25 + np.log(99.0) / 10.0 - safety, abs=1e-3)
    targets = find_targets(grid, TargetParams(safety_distance=safety))
    model = build_cost_model(grid, team, targets, safety_distance=safety)
    assert (model.roadmap.node_kind == NODE_CLEARANCE).any()
    (task,) = [t for t in targets if t.kind.value == "task"]
    a, b = model.start_terminals[0], model.terminal_of_target[task.id]
    clearance = {}
    for k, robot in enumerate(team.robots):
        path = model.paths[k].polyline(a, b)
        assert np.allclose(path[0], model.roadmap.nodes[a]) and np.allclose(path[-1], task.inspect_xy)
        points, _, _ = sample_segments(path[:-1], path[1:], res / 4)
        d = grid.distance_at(points)
        assert d.min() >= safety - 1e-9
        clearance[robot.name] = float(d.min())
    assert clearance["ugv1"] < safety + 0.15
    assert clearance["uav1"] >= safety + ring - 0.1
