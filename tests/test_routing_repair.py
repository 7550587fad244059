"""Tests of how a warm-started replan repairs and uses its starting solution (planners.routing)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import pyvrp

from planners.routing import (
    PATIENCE_MAX_SHARE,
    PATIENCE_SHARE,
    PATIENCE_VISITS,
    RoutingOptions,
    RoutingProblem,
    _Instance,
    _make_plan,
    _Plan,
    _PyVrpEngine,
    _PyVrpStop,
    _rebalance,
    route_cost,
    solve_routing,
)
from tests.test_routing import check_solution, random_problem


def plan_of(problem: RoutingProblem, routes: list[list[int]]) -> _Plan:
    return _make_plan(problem, routes)


def check_plan(problem: RoutingProblem, plan: _Plan, visits: set[int]) -> None:
    """Every visit exactly once, every route feasible and costed like route_cost."""
    served = [v for r in plan.routes for v in r]
    assert sorted(served) == sorted(visits), "a visit lost, duplicated or invented"
    for k, route in enumerate(plan.routes):
        cost = route_cost(problem, k, route)
        assert math.isfinite(cost)
        assert cost <= problem.capacities[k] * (1 + 1e-9)
        assert plan.costs[k] == pytest.approx(cost, rel=1e-12)


def sorted_costs(plan: _Plan) -> tuple[float, ...]:
    return tuple(sorted(plan.costs, reverse=True))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_rebalancing_a_plan_left_to_one_robot_lowers_its_largest_route(seed: int) -> None:
    problem = random_problem(seed, 30, (1.0, 0.5, 0.8))
    start = plan_of(problem, [list(problem.visits), [], []])  # two robots joined with nothing
    inst = _Instance(problem)
    out = _rebalance(problem, inst, start)
    check_plan(problem, out, set(problem.visits))
    assert out.max < start.max
    assert all(out.routes), "a robot that joined idle is given nothing"


@pytest.mark.parametrize("seed", [4, 5])
def test_rebalancing_never_raises_the_sorted_route_costs(seed: int) -> None:
    problem = random_problem(seed, 24, (1.0, 0.6))
    rng = np.random.default_rng(seed)
    owners = rng.integers(0, 2, size=len(problem.visits))
    routes = [[v for v, o in zip(problem.visits, owners, strict=True) if o == k] for k in range(2)]
    start = plan_of(problem, routes)
    out = _rebalance(problem, _Instance(problem), start)
    check_plan(problem, out, set(problem.visits))
    assert sorted_costs(out) <= sorted_costs(start)
    # A balanced plan that no single move improves comes back as it is.
    again = _rebalance(problem, _Instance(problem), out)
    assert sorted_costs(again) <= sorted_costs(out)


def test_rebalancing_respects_capacities_and_arcs_a_robot_cannot_use() -> None:
    base = random_problem(6, 16, (1.0, 0.5, 0.5))
    costs = np.array(base.costs)
    far = base.visits[:4]
    costs[1][:, far] = np.inf  # robot 1 cannot reach these four visits at all
    caps = np.array([np.inf, np.inf, 0.6 * base.costs[2].max()])  # robot 2 has a tight capacity
    problem = RoutingProblem(costs, base.starts, base.visits, caps)
    start = plan_of(problem, [list(problem.visits), [], []])
    out = _rebalance(problem, _Instance(problem), start)
    check_plan(problem, out, set(problem.visits))
    assert not set(out.routes[1]) & set(far)
    assert out.max <= start.max


def test_a_warm_start_through_an_arc_that_closed_is_cut_back_even_without_capacities() -> None:
    base = random_problem(7, 10, (1.0, 0.5))
    costs = np.array(base.costs)
    a, b = base.visits[2], base.visits[3]
    costs[0][a, b] = np.inf  # a block closed the way from a to b for robot 0
    problem = RoutingProblem(costs, base.starts, base.visits, base.capacities)
    warm = plan_of(problem, [list(problem.visits[:6]), list(problem.visits[6:])])
    assert all(math.isfinite(c) for c in warm.costs)
    assert b not in warm.routes[0]
    sol = solve_routing(problem, RoutingOptions(time_limit_s=0.3, iterations=20), warm_start=warm.routes)
    check_solution(problem, sol)
    assert not sol.unserved


@pytest.mark.parametrize("engine", ["ortools", "pyvrp"])
def test_a_replan_with_a_robot_back_is_no_worse_than_its_rebalanced_start(engine: str) -> None:
    problem = random_problem(8, 40, (1.0, 0.5, 0.7))
    first = solve_routing(
        RoutingProblem(problem.costs[:2], problem.starts[:2], problem.visits, problem.capacities[:2]),
        RoutingOptions(time_limit_s=0.5, engine=engine),  # type: ignore[arg-type]
    )
    warm = [list(first.routes[0]), list(first.routes[1]), []]  # robot 2 is back, with nothing
    start = _rebalance(problem, _Instance(problem), plan_of(problem, warm))
    sol = solve_routing(
        problem,
        RoutingOptions(time_limit_s=1.0, engine=engine),  # type: ignore[arg-type]
        warm_start=warm,
    )
    check_solution(problem, sol)
    assert not sol.unserved
    assert sol.objective <= start.max * (1 + 1e-12) < first.objective
    assert sol.routes[2], "the robot that came back is given nothing"
    # Searched from two starts, the history still tells the call's best plans only.
    tops = [top for _, top in sol.history]
    assert tops == sorted(tops, reverse=True)
    assert tops[-1] == pytest.approx(sol.objective)


def test_the_patience_of_a_warm_replan_grows_with_its_visits_up_to_a_bound() -> None:
    opts = RoutingOptions(time_limit_s=2.0)
    sizes = [0, 10, PATIENCE_VISITS, 2 * PATIENCE_VISITS, 10 * PATIENCE_VISITS]
    patience = [opts.patience(True, n) for n in sizes]
    assert patience == sorted(patience)
    assert patience[0] == pytest.approx(2.0 * PATIENCE_SHARE)
    assert patience[2] == pytest.approx(2.0 * PATIENCE_SHARE)
    assert patience[-1] == pytest.approx(2.0 * PATIENCE_MAX_SHARE)
    assert opts.patience(False, 1000) == math.inf
    assert RoutingOptions(time_limit_s=2.0, patience_s=0.7).patience(True, 1000) == 0.7


def test_pyvrp_runs_on_kept_neighbourhoods_find_what_pyvrp_solve_finds() -> None:
    problem = random_problem(9, 30, (1.0, 0.5))
    inst = _Instance(problem)
    engine = _PyVrpEngine(inst, seed=5)
    caps = [math.inf, math.inf]
    ours = [
        engine.run(caps=caps, mode="sum", init=None, time_s=10.0, stop_drops=None, iterations=40, run_no=1)
        for _ in range(2)
    ]
    stop = _PyVrpStop(math.inf, 40, None)
    data = engine.data.replace(
        vehicle_types=[
            vt.replace(max_distance=engine.int_cap(c))
            for vt, c in zip(engine.vehicle_types, caps, strict=True)
        ]
    )
    result = pyvrp.solve(data, stop, seed=(5 + 7919) % 2**32, collect_stats=False, display=False)
    first = inst.n_starts + 1
    theirs: list[list[int]] = [[] for _ in caps]
    for route in result.best.routes():
        theirs[route.vehicle_type()] = [inst.nodes[first + a.idx] for a in route if a.is_client()]
    assert ours[0] == ours[1] == theirs


def test_rebalancing_moves_nothing_after_its_deadline() -> None:
    problem = random_problem(10, 20, (1.0, 0.5))
    start = plan_of(problem, [list(problem.visits), []])
    out = _rebalance(problem, _Instance(problem), start, deadline=0.0)
    assert out.routes == start.routes


def test_a_warm_replan_of_a_smaller_problem_uses_a_share_of_the_limit() -> None:
    problem = random_problem(11, 40, (1.0, 0.5, 0.7))
    warm = [list(problem.visits[:20]), list(problem.visits[20:]), []]
    limit = 4.0
    opts = RoutingOptions(time_limit_s=limit, patience_s=2 * limit)  # never out of patience
    t = time.perf_counter()
    sol = solve_routing(problem, opts, warm_start=warm)
    wall = time.perf_counter() - t
    check_solution(problem, sol)
    assert not sol.unserved
    assert wall < 0.6 * limit
    # A first plan of the same problem has the whole limit.
    assert solve_routing(problem, RoutingOptions(time_limit_s=0.5, exact=False)).solve_ms > 0.3 * 1000
