"""The planning session: plans from its kept roadmap are valid and as good as a full build's,
and only what changed is built again."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from choral_daemon.plan_report import plan_document
from planners.blocking import BlockedArea, block_grid
from planners.costs import Method
from planners.grid import make_grid
from planners.planning import CostModel, build_cost_model, solve_plan
from planners.roadmap import _make_field, _optional_class, _redundant, _tangent_at_both
from planners.scenarios import scenario
from planners.session import PlanningSession, StartNotJoined, _join_reach, _kind
from planners.targets import Target, TargetKind, TargetParams, find_targets
from planners.team import Platform, RobotSpec, Team
from tests.conftest import CLASSES, OBSTACLE, TASK
from tests.plan_check import check_plan

ORCHARD = scenario("orchard")
TARGETS = find_targets(ORCHARD.grid, TargetParams(safety_distance=ORCHARD.safety_distance))
STARTS = [(1.5, 1.5), (20.0, 12.0), (30.5, 3.2)]


def test_a_session_plan_is_valid_and_costs_what_a_full_build_does() -> None:
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    model = session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    full = build_cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    plan = solve_plan(model, time_limit_s=1.0, seed=0)
    check_plan(plan_document(plan, grid), grid)
    assert [r.start for r in plan.robots] == [tuple(s) for s in STARTS], "every robot starts where it is"
    assert_costs_like(model, full)
    ids = sorted(model.terminal_of_target)
    for k in range(len(team.robots)):
        a = model.cost[k, model.start_terminals[k], [model.terminal_of_target[t] for t in ids]]
        b = full.cost[k, full.start_terminals[k], [full.terminal_of_target[t] for t in ids]]
        assert np.array_equal(np.isfinite(a), np.isfinite(b))
        ok = np.isfinite(a) & (b > 0)
        assert abs(float(np.median(a[ok] / b[ok])) - 1.0) < 0.01
    full_plan = solve_plan(full, time_limit_s=1.0, seed=0)
    assert plan.objective <= 1.05 * full_plan.objective


def test_only_what_changed_is_built_again() -> None:
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    moved = [(x + 0.7, y + 0.3) for x, y in STARTS]
    model = session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=moved)
    assert session.builds == 1 and model.timings_ms["session_base"] == 0.0, "new starts reuse the roadmap"
    assert [tuple(model.starts[k]) for k in range(3)] == moved
    added = Target(len(TARGETS), (12.0, 6.0), (12.0, 5.6), TargetKind.TASK)
    one_more = (*TARGETS, added)
    model = session.cost_model(grid, team, one_more, safety_distance=safety, starts=moved)
    assert session.builds == 2, "a target added is a terminal of a roadmap built with it"
    fresh = PlanningSession().cost_model(grid, team, one_more, safety_distance=safety, starts=moved)
    assert np.array_equal(model.cost, fresh.cost)
    plan = solve_plan(model, time_limit_s=0.5)
    check_plan(plan_document(plan, grid), grid)
    assert any(added.id in r.targets for r in plan.robots), "the new target is served"
    wall = BlockedArea(centre=(10.0, 10.0), radius=1.0, platform=Platform.GROUND)
    model = session.cost_model(grid, team, one_more, safety_distance=safety, starts=moved, blocks={1: wall})
    assert (session.builds, session.updates) == (2, 1), (
        "the drone keeps its base; the ground robots block on theirs"
    )
    plan = solve_plan(model, time_limit_s=0.5)
    for r in plan.robots:
        if r.robot.platform is Platform.GROUND and len(r.path) > 1:
            path = np.asarray(r.path)
            t = np.linspace(0.0, 1.0, 50)[:, None]
            pts = np.concatenate([a + t * (b - a) for a, b in itertools.pairwise(path)])
            assert np.hypot(*(pts - np.asarray(wall.centre)).T).min() >= wall.radius


def test_the_homogeneous_method_plans_on_distances() -> None:
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    model = session.cost_model(
        grid, team, TARGETS, method=Method.HOMOGENEOUS, safety_distance=safety, starts=STARTS
    )
    assert np.allclose(model.cost[np.isfinite(model.cost)], model.distance[np.isfinite(model.cost)])
    plan = solve_plan(model, time_limit_s=0.5)
    check_plan(plan_document(plan, grid), grid)


def test_a_start_the_roadmap_does_not_reach_asks_for_a_full_build() -> None:
    # 12 x 8 m: open ground with one target, and a solid block 5 m wide: a robot reported in
    # its middle (a bad fix, a map that is wrong) is more than 2 m from any safe place.
    res = 0.1
    labels = np.zeros((80, 120), dtype=np.uint8)
    labels[10:70, 60:115] = OBSTACLE
    labels[20, 20] = TASK
    grid = make_grid(labels, CLASSES, resolution=res)
    targets = find_targets(grid, TargetParams(safety_distance=0.4))
    team = Team((RobotSpec("ugv1", Platform.GROUND, 1.0),))
    session = PlanningSession()
    model = session.cost_model(grid, team, targets, safety_distance=0.4, starts=[(5.0, 5.0)])
    assert np.isfinite(model.cost[0, model.start_terminals[0]]).all()
    inside = (8.75, 4.0)
    with pytest.raises(StartNotJoined, match="keeps no safety distance"):
        session.cost_model(grid, team, targets, safety_distance=0.4, starts=[inside])
    full = build_cost_model(grid, team, targets, safety_distance=0.4, starts=[inside])
    assert np.isinf(full.cost[0, full.start_terminals[0], full.terminal_of_target[0]])
    plan = solve_plan(full, time_limit_s=0.5)
    assert not plan.robots[0].targets
    assert plan.stranded == {
        "ugv1": "no target to visit is reached from (8.75, 4.00) keeping the safety distance"
    }
    assert not solve_plan(model, time_limit_s=0.5).stranded


def test_a_target_added_and_then_blocked_over_for_ground_robots_is_left_to_the_drone() -> None:
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    added = Target(len(TARGETS), (12.0, 6.0), (12.0, 5.6), TargetKind.TASK)
    one_more = (*TARGETS, added)
    session.cost_model(grid, team, one_more, safety_distance=safety, starts=STARTS)
    over = BlockedArea(centre=(12.0, 5.6), radius=1.0, platform=Platform.GROUND)
    model = session.cost_model(grid, team, one_more, safety_distance=safety, starts=STARTS, blocks={1: over})
    assert (session.builds, session.updates) == (2, 1), "the block is applied to the roadmap built with it"
    term = model.terminal_of_target[added.id]
    kinds = [r.platform for r in team.robots]
    for k, platform in enumerate(kinds):
        reach = np.isfinite(model.cost[k, model.start_terminals[k], term])
        assert reach == (platform is Platform.AERIAL), f"{team.robots[k].name} reaches the blocked target"
    assert added.id not in {u.id for u in model.unserved}, "the drone can still inspect it"
    plan = solve_plan(model, time_limit_s=0.5, seed=0)
    by = {r.robot.name: r for r in plan.robots}
    visitors = [n for n, r in by.items() if added.id in r.targets]
    assert len(visitors) == 1 and by[visitors[0]].robot.platform is Platform.AERIAL
    everywhere = BlockedArea(centre=(12.0, 5.6), radius=1.0)
    model = session.cost_model(
        grid, team, one_more, safety_distance=safety, starts=STARTS, blocks={2: everywhere}
    )
    assert session.builds == 2, "the block is applied to the roadmap built with the target"
    plan = solve_plan(model, time_limit_s=0.5, seed=0)
    assert added.id in {u.id for u in plan.unserved}
    assert all(added.id not in r.targets for r in plan.robots)


def test_an_area_blocked_later_is_applied_to_the_kept_roadmap() -> None:
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    area = BlockedArea(centre=(14.0, 6.0), radius=1.0)
    model = session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks={1: area})
    assert (session.builds, session.updates) == (1, 1), "blocked on the kept roadmap, not built again"
    plan = solve_plan(model, time_limit_s=0.5, seed=0)
    blocked = block_grid(grid, [area])
    check_plan(plan_document(plan, blocked), blocked)  # clear of the area and its margin
    fresh = PlanningSession().cost_model(
        grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks={1: area}
    )
    ids = [t.id for t in TARGETS if t.id in fresh.terminal_of_target]
    a = model.cost[:, [model.terminal_of_target[t] for t in ids]][
        :, :, [model.terminal_of_target[t] for t in ids]
    ]
    b = fresh.cost[:, [fresh.terminal_of_target[t] for t in ids]][
        :, :, [fresh.terminal_of_target[t] for t in ids]
    ]
    assert np.array_equal(np.isfinite(a), np.isfinite(b))
    ok = np.isfinite(a) & (b > 0)
    assert (
        abs(float(np.median(a[ok] / b[ok])) - 1.0) < 0.01 and float(np.percentile(a[ok] / b[ok], 95)) < 1.05
    )
    # Unblocked again, the session still has the map without it.
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks={})
    assert (session.builds, session.updates) == (1, 1)


def test_an_area_on_obstacles_alone_changes_no_cost() -> None:
    """An area that covers only cells that are obstacles already (a robot's failed goal inside
    rubble that a survey update had put on the map) blocks nothing more."""
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    obstacle = next(i for i, c in enumerate(grid.classes) if c.kind.value == "obstacle")
    iy, ix = np.argwhere(grid.labels == obstacle)[0]
    labels = grid.labels.copy()
    labels[max(iy - 12, 0) : iy + 13, max(ix - 12, 0) : ix + 13] = obstacle  # a 2.5 m pile
    piled = make_grid(labels, grid.classes, resolution=grid.resolution, origin=grid.origin, depot=grid.depot)
    session = PlanningSession()
    before = session.cost_model(piled, team, TARGETS, safety_distance=safety, starts=STARTS)
    inside = BlockedArea(centre=tuple(float(v) for v in piled.centres(ix, iy)), radius=0.5)
    after = session.cost_model(
        piled, team, TARGETS, safety_distance=safety, starts=STARTS, blocks={1: inside}
    )
    assert (session.builds, session.updates) == (1, 1)
    assert np.array_equal(after.cost, before.cost)
    assert after.terminal_of_target == before.terminal_of_target


def test_a_map_that_only_adds_obstacles_is_applied_to_the_kept_roadmap() -> None:
    """A survey update that found new obstacles takes the blocks' local path; one that frees
    a cell builds afresh. Either way the plan is valid on the new map."""
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    obstacle = next(i for i, c in enumerate(grid.classes) if c.kind.value == "obstacle")
    labels = grid.labels.copy()
    labels[55:65, 130:150] = obstacle  # a fallen trunk, 1 x 2 m
    found = make_grid(labels, grid.classes, resolution=grid.resolution, origin=grid.origin, depot=grid.depot)
    model = session.cost_model(found, team, TARGETS, safety_distance=safety, starts=STARTS)
    assert (session.builds, session.updates) == (1, 1), "the new obstacles were blocked on the kept roadmap"
    plan = solve_plan(model, time_limit_s=0.5, seed=0)
    check_plan(plan_document(plan, found), found)
    fresh = PlanningSession().cost_model(found, team, TARGETS, safety_distance=safety, starts=STARTS)
    both = np.isfinite(model.cost) & np.isfinite(fresh.cost) & (fresh.cost > 0)
    assert np.array_equal(np.isfinite(model.cost), np.isfinite(fresh.cost))
    assert abs(float(np.median(model.cost[both] / fresh.cost[both])) - 1.0) < 0.01
    free = next(i for i, c in enumerate(grid.classes) if c.kind.value == "free")
    freed = labels.copy()
    iy, ix = np.argwhere(grid.labels == obstacle)[len(np.argwhere(grid.labels == obstacle)) // 2]
    freed[iy, ix] = free  # a cell of a tree cleared
    cleared = make_grid(freed, grid.classes, resolution=grid.resolution, origin=grid.origin, depot=grid.depot)
    session.cost_model(cleared, team, TARGETS, safety_distance=safety, starts=STARTS)
    assert (session.builds, session.updates) == (2, 1), "a freed cell needs a full build"


def test_a_map_update_inside_a_blocked_area_keeps_the_area_blocked() -> None:
    """A survey update whose new obstacles all lie in an area already blocked changes no cell
    the planner may use: the kept roadmap stands, and the area stays out of every path after
    the next block too."""
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    target = next(t for t in TARGETS if t.kind is TargetKind.TASK and 8 < t.inspect_xy[0] < 28)  # type: ignore[index]
    p = target.inspect_xy
    assert p is not None
    area = BlockedArea(centre=p, radius=1.5)
    second = {1: area, 2: BlockedArea(centre=(p[0] + 2.2, p[1]), radius=0.6)}
    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks={1: area})
    obstacle = next(i for i, c in enumerate(grid.classes) if c.kind.value == "obstacle")
    labels = grid.labels.copy()
    ix, iy, _ = grid.cells_of(np.asarray([p]))
    labels[int(iy[0]) - 3 : int(iy[0]) + 3, int(ix[0]) - 3 : int(ix[0]) + 3] = obstacle
    found = make_grid(labels, grid.classes, resolution=grid.resolution, origin=grid.origin, depot=grid.depot)
    session.cost_model(found, team, TARGETS, safety_distance=safety, starts=STARTS, blocks={1: area})
    assert session.builds == 1, "the update was taken on the kept roadmap"
    kept = list(session._bases.values())[-1].grid  # what the kept roadmap is checked against
    exact = block_grid(found, [area])
    assert not ((exact.distance < safety) & (kept.distance >= safety)).any(), (
        "no cell of the area counts as safe"
    )
    model = session.cost_model(found, team, TARGETS, safety_distance=safety, starts=STARTS, blocks=second)
    fresh = PlanningSession().cost_model(
        found, team, TARGETS, safety_distance=safety, starts=STARTS, blocks=second
    )
    assert np.array_equal(np.isfinite(model.cost), np.isfinite(fresh.cost))
    inside = area.cells(found)
    n = model.cost.shape[1]
    for k in range(len(team.robots)):
        for i, j in itertools.combinations(range(n), 2):
            if np.isfinite(model.cost[k, i, j]):
                line = model.paths[k].polyline(i, j)
                t = np.linspace(0.0, 1.0, 20)[:, None]
                pts = np.concatenate([a + t * (b - a) for a, b in itertools.pairwise(line)])
                cx, cy, ok = found.cells_of(pts)
                assert not inside[cy[ok], cx[ok]].any(), f"robot {k}'s path {i}-{j} crosses the blocked area"


def test_paths_kept_after_blocks_are_real_and_the_best_on_the_updated_roadmap() -> None:
    """After areas are blocked one after the other, each kind's kept paths are paths of the
    updated roadmap (their edges add up to their weight) and what a full search of it finds
    (also where the bend points around an area shorten a path the areas did not cut)."""
    from scipy import sparse
    from scipy.sparse import csgraph

    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    areas = {1: BlockedArea(centre=(14.0, 6.0), radius=1.0), 2: BlockedArea(centre=(8.0, 10.0), radius=0.8)}
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks={1: areas[1]})
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks=areas)
    assert (session.builds, session.updates) == (1, 2)
    base = next(reversed(session._bases.values()))
    # The segment-check field, refreshed only near each area, never jumps farther than the
    # blocked map's own allows, and is unsafe exactly where that one is.
    exact = _make_field(block_grid(grid, list(areas.values())), safety)
    assert (base.field.jump <= exact.jump).all() and np.array_equal(base.field.jump < 0, exact.jump < 0)
    assert base.field.safe_cells == exact.safe_cells
    rm = base.roadmap
    for kind in base.kinds.values():
        # The pairs' matrices, updated where the repairs searched again, are what the trees
        # give in full.
        whole = _kind(kind.robot, rm, kind.weight, kind.risk, kind.trees, base.alpha)
        assert np.array_equal(kind.pairs.weight, whole.pairs.weight)
        assert np.array_equal(kind.distance, whole.distance) and np.array_equal(kind.cost, whole.cost)
        pairs = kind.pairs
        ok_e = np.isfinite(kind.weight)
        e, w = rm.edges[ok_e], kind.weight[ok_e]
        n = len(rm.nodes)
        arcs = (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])
        graph = sparse.csr_array((np.r_[w, w], arcs), shape=(n, n))
        full = csgraph.dijkstra(graph, directed=True, indices=rm.terminal_nodes)[:, rm.terminal_nodes]
        assert np.array_equal(np.isfinite(pairs.weight), np.isfinite(full))
        ok = np.isfinite(full)
        assert np.allclose(pairs.weight[ok], full[ok], rtol=1e-9, atol=1e-9)
        edge_of = {(int(a), int(b)): k for k, (a, b) in enumerate(rm.edges)}
        rng = np.random.default_rng(0)
        for i, j in rng.integers(0, len(rm.terminal_nodes), size=(40, 2)):
            if i == j or not ok[i, j]:
                continue
            # The session holds each pair's path from its first target.
            nodes = pairs.node_path(int(min(i, j)), int(max(i, j)))[:: 1 if i < j else -1]
            assert nodes[0] == rm.terminal_nodes[i] and nodes[-1] == rm.terminal_nodes[j]
            ids = [
                edge_of.get((int(a), int(b)), edge_of.get((int(b), int(a))))
                for a, b in itertools.pairwise(nodes)
            ]
            assert None not in ids
            assert sum(kind.weight[k] for k in ids) == pytest.approx(pairs.weight[i, j], rel=1e-9)


def test_a_start_joins_the_targets_best_paths_where_it_sees_the_roadmap() -> None:
    """A start's costs to the targets, taken from the targets' trees at the nodes it sees, are
    what a search from the start over the roadmap finds (on a fresh roadmap and on one a block
    was applied to); its polylines run from the start to the target and add up to its
    distances."""
    from planners.planning import _path_key
    from planners.session import _arc_costs, _join, _join_weights
    from planners.tree_repair import grow

    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    session = PlanningSession()
    area = BlockedArea(centre=(14.0, 6.0), radius=1.0)
    for blocks in ({}, {1: area}):
        model = session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks=blocks)
        base = next(reversed(session._bases.values()))
        n_base = base.roadmap.n_terminals
        leaves = [k for k, t in enumerate(model.start_terminals) if t >= n_base]
        assert len(leaves) == 2, "the robots away from the depot start from leaves"
        for k in leaves:
            robot, start = team.robots[k], model.start_terminals[k]
            # The search from the start as a leaf of the roadmap, as a reference.
            join = _join(base, STARTS[k], _join_reach(base))
            kind = base.kinds[_path_key(robot)]
            rm, leaf = base.roadmap, base.roadmap.nodes.shape[0]
            edges = np.concatenate([rm.edges, np.stack([join.nodes, np.full_like(join.nodes, leaf)], 1)])
            weight = np.concatenate([kind.weight, _join_weights(base, kind, [join], Method.HETEROGENEOUS)])
            trees = grow(
                leaf + 1, edges, weight, np.concatenate([rm.edge_length, join.length]), np.array([leaf])
            )
            d = trees.length[:, rm.terminal_nodes]
            c = _arc_costs(kind, base, trees.cost[:, rm.terminal_nodes], d, Method.HETEROGENEOUS)
            mine, theirs = model.cost[k, start, :n_base], c[0, :n_base]
            ok = np.isfinite(theirs)
            assert np.array_equal(np.isfinite(mine), ok), f"{robot.name} reaches other targets"
            assert ok.sum() > n_base // 2
            assert np.allclose(mine[ok], theirs[ok], rtol=1e-9, atol=1e-9), f"{robot.name}: not the best path"
            assert np.allclose(model.distance[k, start, :n_base][ok], d[0, :n_base][ok], rtol=1e-9)
            for col in np.nonzero(ok)[0][::7]:
                line = model.paths[k].polyline(start, int(col))
                end = model.roadmap.nodes[model.roadmap.terminal_nodes[col]]
                assert np.allclose(line[0], STARTS[k]) and np.allclose(line[-1], end)
                length = float(np.hypot(*np.diff(line, axis=0).T).sum())
                assert length == pytest.approx(model.distance[k, start, col], rel=1e-9)
            assert np.isinf(model.cost[k, :, start][np.arange(model.cost.shape[1]) != start]).all(), (
                "no path leads to a start"
            )


def test_a_block_on_the_kept_roadmap_costs_what_a_fresh_build_finds_around_it() -> None:
    """The nodes a block adds to the kept roadmap are those a fresh roadmap traces around it
    (the safe outline's corners, the clearance rings' corners, the gaps it narrows), so every
    pair costs within 2.5% of a fresh build's, wherever the block falls: near obstacles, near
    targets, in the open."""
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    rng = np.random.default_rng(0)
    free = np.argwhere(grid.distance >= safety + 1.2)
    for k in range(10):
        iy, ix = free[rng.integers(len(free))]
        area = {1: BlockedArea(centre=tuple(float(v) for v in grid.centres(ix, iy)), radius=1.0)}
        session = PlanningSession()
        before = session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS).roadmap
        kept = session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks=area)
        assert session.updates == 1, "blocked on the kept roadmap"
        # Its new edges bend at corners along their outlines, old corners as well as new ones,
        # as a fresh roadmap's edges do.
        rm = kept.roadmap
        had = {tuple(e) for e in before.edges.tolist()}
        new = np.asarray([e for e in rm.edges.tolist() if tuple(e) not in had], dtype=np.intp)
        assert len(new) and (new[:, 0] < before.node_cells.shape[0]).any()
        sides = rm.node_sides
        assert _tangent_at_both(rm.node_cells, sides[:, 0], sides[:, 1], new[:, 0], new[:, 1]).all()
        # and none that two shorter ones through another node replace (a fresh roadmap prunes those).
        is_new = np.isin(
            rm.edges[:, 0] * len(rm.node_cells) + rm.edges[:, 1], new[:, 0] * len(rm.node_cells) + new[:, 1]
        )
        every = np.ones(len(rm.edges), dtype=bool)
        redundant = _redundant(
            len(rm.node_cells), rm.edges, rm.edge_length, every, rm.params, _optional_class(rm.node_kind)
        )
        assert not (redundant & is_new).any()
        fresh = PlanningSession().cost_model(
            grid, team, TARGETS, safety_distance=safety, starts=STARTS, blocks=area
        )
        assert np.array_equal(np.isfinite(kept.cost), np.isfinite(fresh.cost))
        ok = np.isfinite(fresh.cost) & (fresh.cost > 0)
        ratio = kept.cost[ok] / fresh.cost[ok]
        assert ratio.max() < 1.025 and np.percentile(ratio, 99) < 1.005, f"block {k} at {area[1].centre}"


def test_a_start_is_joined_as_a_fresh_roadmap_joins_a_terminal_there() -> None:
    """A start's edges reach the nodes a roadmap built with the start among its terminals joins
    it to (at a corner, only along its outline's tangent), so its shortest distances to the
    targets are that roadmap's."""
    from planners.roadmap import RoadmapParams, build_roadmap, shortest_paths

    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    model = PlanningSession().cost_model(
        grid, team, TARGETS, method=Method.HOMOGENEOUS, safety_distance=safety, starts=STARTS
    )
    rm = model.roadmap
    n_base = len(model.terminal_of_target)  # the targets' terminals, then the starts'
    points = rm.nodes[rm.terminal_nodes[:n_base]]
    leaves = [k for k, t in enumerate(model.start_terminals) if t >= n_base]
    assert len(leaves) == 2
    for k in leaves:
        fresh = build_roadmap(
            grid,
            np.vstack([points, [STARTS[k]]]),
            RoadmapParams(safety_distance=safety),
            anchors=range(n_base),
        )
        best = shortest_paths(fresh, fresh.edge_length).weight[n_base, :n_base]
        mine = model.distance[k, model.start_terminals[k], :n_base]
        assert np.array_equal(np.isfinite(mine), np.isfinite(best))
        ok = np.isfinite(best)
        assert np.allclose(mine[ok], best[ok], rtol=1e-9, atol=1e-9)
    # The join's edges themselves: tangent at every corner they reach.
    from planners.roadmap import _to_cells
    from planners.session import _join

    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    base = next(iter(session._bases.values()))
    cells, sides = base.roadmap.node_cells, base.roadmap.node_sides
    for k in leaves:
        join = _join(base, STARTS[k], _join_reach(base))
        m = join.nodes.size
        ends = np.vstack([cells[join.nodes], _to_cells(grid, np.asarray([STARTS[k]]))])
        at = np.concatenate([sides[join.nodes], np.full((1, 2, 2), np.nan)])
        assert m and _tangent_at_both(ends, at[:, 0], at[:, 1], np.arange(m), np.full(m, m)).all()


def test_a_team_that_lost_its_drone_keeps_the_roadmap_and_the_ground_robots_costs() -> None:
    grid, team, safety = ORCHARD.grid, ORCHARD.team, ORCHARD.safety_distance
    assert team.safety_scale == "absolute"
    session = PlanningSession()
    whole = session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    ground = [k for k, r in enumerate(team.robots) if r.platform is Platform.GROUND]
    assert 0 < len(ground) < len(team.robots)
    left = replace(team, robots=tuple(team.robots[k] for k in ground))
    starts = [STARTS[k] for k in ground]
    model = session.cost_model(grid, left, TARGETS, safety_distance=safety, starts=starts)
    assert session.builds == 1 and model.timings_ms["session_base"] == 0.0, "the kept base serves"
    ids = sorted(whole.terminal_of_target)
    for j, k in enumerate(ground):  # every ground robot costs what it did in the whole team
        a = [whole.start_terminals[k], *(whole.terminal_of_target[t] for t in ids)]
        b = [model.start_terminals[j], *(model.terminal_of_target[t] for t in ids)]
        assert np.array_equal(model.cost[j][np.ix_(b, b)], whole.cost[k][np.ix_(a, a)])
    plan = solve_plan(model, time_limit_s=0.5, seed=0)
    check_plan(plan_document(plan, grid), grid)
    assert_costs_like(
        model, PlanningSession().cost_model(grid, left, TARGETS, safety_distance=safety, starts=starts)
    )
    # Back to the whole team: its own base again, nothing built.
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    assert (session.builds, session.updates) == (1, 0)
    # A block for the team that lost its drone is applied to the kept base.
    wall = {1: BlockedArea(centre=(10.0, 10.0), radius=1.0)}
    blocked = session.cost_model(grid, left, TARGETS, safety_distance=safety, starts=starts, blocks=wall)
    assert (session.builds, session.updates) == (1, 1)
    fresh = PlanningSession().cost_model(
        grid, left, TARGETS, safety_distance=safety, starts=starts, blocks=wall
    )
    assert_costs_like(blocked, fresh)


def assert_costs_like(model: CostModel, fresh: CostModel) -> None:
    """The targets' pair costs are a fresh build's, up to the roadmaps' other nodes."""
    ids = sorted(fresh.terminal_of_target)
    a, b = ([m.terminal_of_target[t] for t in ids] for m in (model, fresh))
    mine, theirs = model.cost[:, a][:, :, a], fresh.cost[:, b][:, :, b]
    assert np.array_equal(np.isfinite(mine), np.isfinite(theirs)), "the same pairs are reachable"
    ok = np.isfinite(mine) & (theirs > 0)
    ratio = mine[ok] / theirs[ok]
    assert abs(float(np.median(ratio)) - 1.0) < 0.005 and ratio.min() > 0.95 and ratio.max() < 1.05


def test_with_safety_normalised_over_the_team_a_team_that_lost_a_kind_gets_its_own_base() -> None:
    grid, safety = ORCHARD.grid, ORCHARD.safety_distance
    team = replace(ORCHARD.team, safety_scale="normalised")
    session = PlanningSession()
    session.cost_model(grid, team, TARGETS, safety_distance=safety, starts=STARTS)
    ground = [k for k, r in enumerate(team.robots) if r.platform is Platform.GROUND]
    left = replace(team, robots=tuple(team.robots[k] for k in ground))
    model = session.cost_model(
        grid, left, TARGETS, safety_distance=safety, starts=[STARTS[k] for k in ground]
    )
    assert session.builds == 2, "the safety weight depends on the team's kinds"
    fresh = PlanningSession().cost_model(
        grid, left, TARGETS, safety_distance=safety, starts=[STARTS[k] for k in ground]
    )
    assert np.array_equal(model.cost, fresh.cost)
