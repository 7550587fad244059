"""Tests of the min-max heterogeneous open VRP (planners.routing)."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from planners.errors import RoutingError
from planners.routing import (
    PATIENCE_SHARE,
    RoutingOptions,
    RoutingProblem,
    RoutingSolution,
    route_cost,
    solve_routing,
)
from planners.routing_exact import solve_exact

ENGINES = ("ortools", "pyvrp")
FloatArray = npt.NDArray[np.float64]


# --------------------------------------------------------------------------------------
# Instances and reference answers
# --------------------------------------------------------------------------------------


def engine_only(engine: str, time_limit_s: float, **kw: Any) -> RoutingOptions:
    """The engine alone: no exact programme, no early stop (what it finds within the limit)."""
    return RoutingOptions(time_limit_s=time_limit_s, engine=engine, exact=False, patience_s=math.inf, **kw)


def random_costs(
    rng: np.random.Generator, n_nodes: int, speeds: Sequence[float], *, asym: float = 0.05
) -> FloatArray:
    """Euclidean distance over speed, plus an uphill term (asymmetric) and a tiny noise."""
    points = rng.uniform(0.0, 100.0, size=(n_nodes, 2))
    dist = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    uphill = np.maximum(0.0, points[None, :, 1] - points[:, None, 1])
    return np.stack([dist / s + asym * uphill + 1e-5 * rng.random(dist.shape) for s in speeds])


def random_problem(
    seed: int,
    n_visits: int,
    speeds: Sequence[float] = (1.0, 0.5),
    *,
    capacities: Sequence[float] | None = None,
    shared_start: bool = False,
) -> RoutingProblem:
    rng = np.random.default_rng(seed)
    k = len(speeds)
    n_starts = 1 if shared_start else k
    costs = random_costs(rng, n_starts + n_visits, speeds)
    starts = tuple(0 if shared_start else i for i in range(k))
    visits = tuple(range(n_starts, n_starts + n_visits))
    caps = np.full(k, np.inf) if capacities is None else np.asarray(capacities, dtype=float)
    return RoutingProblem(costs, starts, visits, caps)


def best_paths(problem: RoutingProblem, robot: int) -> dict[int, float]:
    """Cheapest open path from the robot's start through each subset of visits (Held-Karp)."""
    visits = problem.visits
    n = len(visits)
    c = problem.costs[robot]
    s = problem.starts[robot]
    dp = np.full((1 << n, n), np.inf)
    for j, v in enumerate(visits):
        dp[1 << j, j] = c[s, v]
    for mask in range(1, 1 << n):
        for j in range(n):
            d = dp[mask, j]
            if not math.isfinite(d):
                continue
            for t in range(n):
                if not mask & (1 << t):
                    nd = d + c[visits[j], visits[t]]
                    if nd < dp[mask | (1 << t), t]:
                        dp[mask | (1 << t), t] = nd
    out = {0: 0.0}
    for mask in range(1, 1 << n):
        out[mask] = float(dp[mask].min())
    return out


def brute_force(problem: RoutingProblem, objective: str = "minmax") -> float:
    """Optimum over plans serving every visit within the capacities (inf if there is none)."""
    k = problem.n_robots
    n = len(problem.visits)
    paths = [best_paths(problem, r) for r in range(k)]
    cap = problem.capacities

    def cost(r: int, mask: int) -> float:
        c = paths[r][mask]
        return c if c <= cap[r] else math.inf

    @cache
    def f(r: int, remaining: int) -> float:
        if r == k - 1:
            return cost(r, remaining)
        best = math.inf
        sub = remaining
        while True:
            here = cost(r, sub)
            if math.isfinite(here):
                rest = f(r + 1, remaining & ~sub)
                total = max(here, rest) if objective == "minmax" else here + rest
                best = min(best, total)
            if sub == 0:
                break
            sub = (sub - 1) & remaining
        return best

    return f(0, (1 << n) - 1)


def check_solution(problem: RoutingProblem, sol: RoutingSolution) -> None:
    """The properties every solution has, whatever the engine and the instance."""
    k = problem.n_robots
    assert len(sol.routes) == k and len(sol.route_costs) == k
    served = [v for r in sol.routes for v in r]
    unserved = [u.node for u in sol.unserved]
    assert len(served) == len(set(served)), "a visit is served twice"
    assert sorted(served + unserved) == sorted(problem.visits), "visits lost, duplicated or invented"
    for r, route in enumerate(sol.routes):
        assert problem.starts[r] not in route
        c = route_cost(problem, r, route)
        assert math.isfinite(c), f"robot {r} uses an impossible arc"
        assert sol.route_costs[r] == pytest.approx(c, rel=1e-12, abs=1e-12)
        assert c <= problem.capacities[r] * (1 + 1e-9)
    assert sol.objective == pytest.approx(max(sol.route_costs, default=0.0), rel=1e-12, abs=1e-12)
    assert sol.total_cost == pytest.approx(sum(sol.route_costs), rel=1e-12, abs=1e-12)
    assert sol.lower_bound <= sol.objective * (1 + 1e-9)
    for u in sol.unserved:
        assert u.reason


# --------------------------------------------------------------------------------------
# Properties and optimality on small instances
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(
    ("seed", "n_visits", "speeds"),
    [(1, 7, (1.0, 0.5)), (2, 6, (1.0, 0.7, 0.4)), (3, 7, (1.0, 1.0))],
)
def test_small_instances_reach_the_brute_force_optimum(
    engine: str, seed: int, n_visits: int, speeds: tuple[float, ...]
) -> None:
    problem = random_problem(seed, n_visits, speeds)
    sol = solve_routing(problem, engine_only(engine, 0.6))
    check_solution(problem, sol)
    assert not sol.unserved
    assert sol.engine == engine
    assert sol.objective == pytest.approx(brute_force(problem), rel=1e-7)


@pytest.mark.parametrize("engine", ENGINES)
def test_binding_capacities_are_respected_and_optimal(engine: str) -> None:
    problem = random_problem(4, 7, (1.0, 0.5))
    free = brute_force(problem)
    # Tight enough to change the answer, loose enough to keep every visit servable.
    caps = np.array([free * 0.8, free * 1.6])
    capped = RoutingProblem(problem.costs, problem.starts, problem.visits, caps)
    optimum = brute_force(capped)
    assert math.isfinite(optimum)
    sol = solve_routing(capped, engine_only(engine, 0.6))
    check_solution(capped, sol)
    assert not sol.unserved
    assert sol.objective == pytest.approx(optimum, rel=1e-7)


@pytest.mark.parametrize("engine", ENGINES)
def test_minsum_reaches_the_brute_force_optimum(engine: str) -> None:
    problem = random_problem(5, 6, (1.0, 0.6))
    opts = engine_only(engine, 0.5, objective="minsum")
    sol = solve_routing(problem, opts)
    check_solution(problem, sol)
    assert sol.total_cost == pytest.approx(brute_force(problem, "minsum"), rel=1e-7)


@pytest.mark.parametrize("engine", ENGINES)
def test_properties_on_a_larger_random_instance(engine: str) -> None:
    problem = random_problem(6, 40, (1.0, 0.5, 0.8), capacities=(300.0, 250.0, np.inf))
    sol = solve_routing(problem, RoutingOptions(time_limit_s=1.0, engine=engine))  # type: ignore[arg-type]
    check_solution(problem, sol)
    assert not sol.unserved
    assert sol.history and sol.history[-1][1] == pytest.approx(sol.objective)
    assert sol.solver_runs >= 1


def test_robots_may_share_a_start_node() -> None:
    problem = random_problem(7, 7, (1.0, 0.5, 0.5), shared_start=True)
    sol = solve_routing(problem, RoutingOptions(time_limit_s=0.6))
    check_solution(problem, sol)
    assert sol.objective == pytest.approx(brute_force(problem), rel=1e-7)


def test_no_visits_gives_empty_routes() -> None:
    problem = RoutingProblem(np.zeros((2, 2, 2)), (0, 1), (), np.full(2, np.inf))
    sol = solve_routing(problem, RoutingOptions(time_limit_s=0.2))
    assert sol.routes == ((), ()) and sol.route_costs == (0.0, 0.0)
    assert sol.objective == 0.0 and not sol.unserved


# --------------------------------------------------------------------------------------
# Impossible arcs, unreachable visits, drops
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ENGINES)
def test_impossible_arcs_are_never_used(engine: str) -> None:
    problem = random_problem(8, 7, (1.0, 0.5))
    costs = problem.costs.copy()
    rng = np.random.default_rng(8)
    # Forbid a third of the arcs between visits for each robot, and the one the fast robot
    # takes first in the unconstrained optimum's neighbourhood: its cheapest start arc.
    for k in range(2):
        mask = rng.random(costs[k].shape) < 0.33
        costs[k][mask] = np.inf
    v_first = min(problem.visits, key=lambda v: problem.costs[0, problem.starts[0], v])
    costs[0, problem.starts[0], v_first] = np.inf
    blocked = RoutingProblem(costs, problem.starts, problem.visits, problem.capacities)
    optimum = brute_force(blocked)
    sol = solve_routing(blocked, engine_only(engine, 0.6))
    check_solution(blocked, sol)  # includes: every route cost is finite
    if math.isfinite(optimum):
        assert not sol.unserved
        assert sol.objective == pytest.approx(optimum, rel=1e-7)


@pytest.mark.parametrize("engine", ENGINES)
def test_a_visit_no_robot_can_reach_is_unserved_with_a_reason(engine: str) -> None:
    base = random_problem(9, 5, (1.0, 0.5))
    costs = base.costs.copy()
    far, cut = base.visits[0], base.visits[1]
    costs[:, :, cut] = np.inf  # nobody has a path to `cut`
    costs[0, :, far] += 1000.0  # ugv1 could get to `far`, but not within its capacity
    costs[1, :, far] = np.inf  # uav1 cannot get there at all
    problem = RoutingProblem(
        costs, base.starts, base.visits, np.array([900.0, np.inf]), robot_names=("ugv1", "uav1")
    )
    sol = solve_routing(problem, engine_only(engine, 0.5))
    check_solution(problem, sol)
    reasons = {u.node: u.reason for u in sol.unserved}
    assert set(reasons) == {far, cut}
    assert "ugv1" in reasons[far] and "uav1" in reasons[far]
    assert "over its capacity 900.0" in reasons[far]
    assert "uav1 has no path to it" in reasons[far]
    assert "ugv1 has no path to it" in reasons[cut] and "uav1 has no path to it" in reasons[cut]
    assert reasons[cut].startswith("no robot can reach it")


@pytest.mark.parametrize("engine", ENGINES)
def test_visits_that_do_not_fit_together_are_dropped_with_a_reason(engine: str) -> None:
    # One robot; either visit fits its capacity alone, both do not.
    costs = np.array([[[0.0, 10.0, 10.0], [10.0, 0.0, 50.0], [10.0, 50.0, 0.0]]])
    problem = RoutingProblem(costs, (0,), (1, 2), np.array([30.0]), robot_names=("rover",))
    sol = solve_routing(problem, engine_only(engine, 0.4))
    check_solution(problem, sol)
    assert len(sol.routes[0]) == 1 and len(sol.unserved) == 1
    assert sol.objective == pytest.approx(10.0)
    reason = sol.unserved[0].reason
    assert "no route within the robots' capacities was found" in reason and "rover" in reason


def test_small_safety_costs_are_not_rounded_away() -> None:
    # Two orders differ by 1e-5 only; both costs are large compared with it.
    costs = np.zeros((1, 3, 3))
    costs[0] = [[0.0, 900.0, 900.0 + 1e-5], [np.inf, 0.0, 450.0], [np.inf, 450.0, 0.0]]
    costs[0, 2, 1] = 450.0 + 2e-5
    problem = RoutingProblem(costs, (0,), (1, 2), np.array([np.inf]))
    for engine in ENGINES:
        sol = solve_routing(problem, engine_only(engine, 0.3))
        assert sol.routes == ((1, 2),)
        assert sol.objective == 1350.0


def test_large_costs_and_zero_costs_do_not_overflow() -> None:
    problem = random_problem(10, 30, (1.0, 0.5))
    costs = problem.costs * 1e7
    costs[:, :, problem.visits[3]] = 0.0
    big = RoutingProblem(costs, problem.starts, problem.visits, np.array([np.inf, 5e9]))
    for engine in ENGINES:
        sol = solve_routing(big, RoutingOptions(time_limit_s=0.5, engine=engine))  # type: ignore[arg-type]
        check_solution(big, sol)
        assert not sol.unserved


# --------------------------------------------------------------------------------------
# Heterogeneity, warm starts, time, determinism
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ENGINES)
def test_minmax_beats_sending_everything_to_the_fastest_robot(engine: str) -> None:
    rng = np.random.default_rng(11)
    # Two clusters 100 apart; the fast robot starts at one, the slow one (5x slower) at the other.
    a = rng.normal((0.0, 0.0), 3.0, size=(4, 2))
    b = rng.normal((100.0, 0.0), 3.0, size=(3, 2))
    points = np.vstack([[[-5.0, 0.0]], [[105.0, 0.0]], a, b])
    dist = np.linalg.norm(points[:, None] - points[None], axis=2)
    costs = np.stack([dist / 1.0, dist / 0.2])
    problem = RoutingProblem(costs, (0, 1), tuple(range(2, 9)), np.full(2, np.inf))
    fastest_alone = best_paths(problem, 0)[(1 << 7) - 1]
    sol = solve_routing(problem, engine_only(engine, 0.6))
    check_solution(problem, sol)
    assert sol.routes[1], "the slow robot should take the cluster it starts in"
    assert sol.objective < 0.8 * fastest_alone
    assert sol.objective == pytest.approx(brute_force(problem), rel=1e-7)


@pytest.mark.parametrize("engine", ENGINES)
def test_warm_start_is_never_beaten_by_the_answer(engine: str) -> None:
    problem = random_problem(12, 40, (1.0, 0.5))
    # A reasonable but improvable plan: visits split by index parity.
    warm = [list(problem.visits[::2]), list(problem.visits[1::2])]
    warm_obj = max(route_cost(problem, k, r) for k, r in enumerate(warm))
    for limit in (0.05, 0.5):
        opts = RoutingOptions(time_limit_s=limit, engine=engine)  # type: ignore[arg-type]
        sol = solve_routing(problem, opts, warm_start=warm)
        check_solution(problem, sol)
        assert not sol.unserved
        assert sol.objective <= warm_obj


def test_warm_start_with_the_optimum_comes_back_unharmed() -> None:
    problem = random_problem(13, 6, (1.0, 0.5))
    first = solve_routing(problem, RoutingOptions(time_limit_s=0.5))
    again = solve_routing(problem, RoutingOptions(time_limit_s=0.05), warm_start=first.routes)
    assert again.objective <= first.objective


def test_warm_start_skips_stale_nodes_and_gets_missing_visits_inserted() -> None:
    problem = random_problem(14, 8, (1.0, 0.5))
    stale = problem.visits[-1]
    fewer = RoutingProblem(problem.costs, problem.starts, problem.visits[:-1], problem.capacities)
    # `stale` is no longer a visit; visits[0] and visits[1] are missing; visits[2] is repeated.
    warm = [[stale, *problem.visits[2:5]], [problem.visits[2], *problem.visits[5:7]]]
    sol = solve_routing(fewer, RoutingOptions(time_limit_s=0.5), warm_start=warm)
    check_solution(fewer, sol)
    assert not sol.unserved
    assert stale not in {v for r in sol.routes for v in r}


def test_warm_start_breaking_a_capacity_is_repaired() -> None:
    problem = random_problem(15, 8, (1.0, 0.5), capacities=(150.0, 400.0))
    warm = [list(problem.visits), []]  # far over the fast robot's capacity
    sol = solve_routing(problem, RoutingOptions(time_limit_s=0.5), warm_start=warm)
    check_solution(problem, sol)
    assert not sol.unserved
    assert sol.objective == pytest.approx(brute_force(problem), rel=1e-7)


@pytest.mark.parametrize("engine", ENGINES)
def test_the_time_limit_is_respected(engine: str) -> None:
    problem = random_problem(16, 120, (1.0, 0.5))
    for limit in (0.3, 1.0):
        sol = solve_routing(problem, RoutingOptions(time_limit_s=limit, engine=engine))  # type: ignore[arg-type]
        assert sol.solve_ms <= limit * 1000 + 100
        check_solution(problem, sol)
        assert not sol.unserved


@pytest.mark.parametrize("engine", ENGINES)
def test_iteration_bounded_solves_are_deterministic(engine: str) -> None:
    problem = random_problem(17, 15, (1.0, 0.5))
    opts = RoutingOptions(time_limit_s=8.0, engine=engine, iterations=30, seed=4)  # type: ignore[arg-type]
    first = solve_routing(problem, opts)
    second = solve_routing(problem, opts)
    assert first.routes == second.routes
    assert first.solve_ms < 8000  # finished on iterations, not on the clock


# --------------------------------------------------------------------------------------
# Malformed input
# --------------------------------------------------------------------------------------


def _ok_parts() -> tuple[FloatArray, tuple[int, ...], tuple[int, ...], FloatArray]:
    return np.ones((2, 4, 4)), (0, 1), (2, 3), np.array([10.0, np.inf])


@pytest.mark.parametrize(
    ("change", "field", "expected"),
    [
        (lambda c, s, v, k: (np.ones((2, 4, 3)), s, v, k), "costs", "shape (K, n, n)"),
        (lambda c, s, v, k: (np.ones((4, 4)), s, v, k), "costs", "shape (K, n, n)"),
        (lambda c, s, v, k: (np.ones((0, 4, 4)), (), v, np.zeros(0)), "costs", "K >= 1"),
        (lambda c, s, v, k: (np.where(c > 0, np.nan, c), s, v, k), "costs", "NaN"),
        (lambda c, s, v, k: (-c, s, v, k), "costs", ">= 0 or inf"),
        (lambda c, s, v, k: (c, (0,), v, k), "starts", "one node per robot"),
        (lambda c, s, v, k: (c, (0, 4), v, k), "starts[1]", "not a node index"),
        (lambda c, s, v, k: (c, (0, 1.5), v, k), "starts[1]", "integer"),
        (lambda c, s, v, k: (c, s, (2, 2), k), "visits", "unique"),
        (lambda c, s, v, k: (c, s, (1, 2), k), "visits", "start nodes"),
        (lambda c, s, v, k: (c, s, (2, -1), k), "visits[1]", "not a node index"),
        (lambda c, s, v, k: (c, s, v, np.ones(3)), "capacities", "shape (K,)"),
        (lambda c, s, v, k: (c, s, v, np.array([1.0, -2.0])), "capacities", ">= 0 or inf"),
        (lambda c, s, v, k: (c, s, v, np.array([1.0, np.nan])), "capacities", ">= 0 or inf"),
    ],
)
def test_malformed_problems_raise_naming_the_field(change, field: str, expected: str) -> None:  # type: ignore[no-untyped-def]
    costs, starts, visits, caps = change(*_ok_parts())
    with pytest.raises(RoutingError) as err:
        RoutingProblem(costs, starts, visits, caps)
    assert field in str(err.value) and expected in str(err.value)


def test_malformed_robot_names_raise() -> None:
    costs, starts, visits, caps = _ok_parts()
    with pytest.raises(RoutingError, match="robot_names"):
        RoutingProblem(costs, starts, visits, caps, robot_names=("a",))
    with pytest.raises(RoutingError, match="robot_names must be unique"):
        RoutingProblem(costs, starts, visits, caps, robot_names=("a", "a"))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"time_limit_s": 0.0}, "options.time_limit_s"),
        ({"time_limit_s": math.inf}, "options.time_limit_s"),
        ({"engine": "gurobi"}, "options.engine"),
        ({"objective": "maxmin"}, "options.objective"),
        ({"seed": -1}, "options.seed"),
        ({"iterations": 0}, "options.iterations"),
        ({"minmax_search": "span", "engine": "pyvrp"}, "options.minmax_search"),
    ],
)
def test_malformed_options_raise_naming_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(RoutingError, match=field.replace(".", r"\.")):
        RoutingOptions(**kwargs)  # type: ignore[arg-type]


def test_malformed_warm_starts_and_route_cost_arguments_raise() -> None:
    problem = RoutingProblem(*_ok_parts())
    with pytest.raises(RoutingError, match="warm_start must have one route per robot"):
        solve_routing(problem, RoutingOptions(time_limit_s=0.1), warm_start=[[2]])
    with pytest.raises(RoutingError, match=r"warm_start\[1\]\[0\] = 9"):
        solve_routing(problem, RoutingOptions(time_limit_s=0.1), warm_start=[[2], [9]])
    with pytest.raises(RoutingError, match="robot must be an index"):
        route_cost(problem, 2, [2])
    with pytest.raises(RoutingError, match=r"route\[0\] = 7"):
        route_cost(problem, 0, [7])


def test_problem_arrays_are_copied_and_read_only() -> None:
    costs, starts, visits, caps = _ok_parts()
    problem = RoutingProblem(costs, starts, visits, caps)
    costs[0, 0, 2] = 99.0
    assert problem.costs[0, 0, 2] == 1.0
    with pytest.raises(ValueError):
        problem.costs[0, 0, 2] = 5.0
    assert route_cost(problem, 0, [2, 3]) == 2.0
    assert route_cost(problem, 0, []) == 0.0


def test_every_permutation_of_a_tiny_instance_is_costed_like_route_cost() -> None:
    problem = random_problem(18, 4, (1.0, 0.5))
    for perm in itertools.permutations(problem.visits):
        total = problem.costs[1, problem.starts[1], perm[0]]
        total += sum(problem.costs[1, a, b] for a, b in itertools.pairwise(perm))
        assert route_cost(problem, 1, perm) == pytest.approx(float(total), rel=1e-12)


# --------------------------------------------------------------------------------------
# The exact programme, early stops
# --------------------------------------------------------------------------------------


def rough_problem(seed: int, n_visits: int, n_robots: int) -> RoutingProblem:
    """Asymmetric random costs, about a fifth of the arcs impossible, capacities that bind."""
    rng = np.random.default_rng(seed)
    n = n_robots + n_visits
    costs = rng.uniform(1.0, 20.0, size=(n_robots, n, n))
    costs[rng.random(costs.shape) < 0.2] = np.inf
    caps = rng.choice([np.inf, 25.0, 40.0, 60.0], size=n_robots)
    return RoutingProblem(costs, tuple(range(n_robots)), tuple(range(n_robots, n)), caps)


def enumerated_optimum(problem: RoutingProblem, objective: str = "minmax") -> tuple[int, float, float]:
    """(visits served, largest route, total) of the best plan, by trying every assignment of
    the visits to robots (or to nobody) and every order of each robot's visits."""
    k = problem.n_robots
    visits = problem.visits

    @cache
    def cheapest(robot: int, chosen: tuple[int, ...]) -> float:
        best = math.inf
        for order in itertools.permutations(chosen):
            c = route_cost(problem, robot, order)
            best = min(best, c)
        return best if best <= problem.capacities[robot] * (1 + 1e-9) else math.inf

    best_key: tuple[float, float, float] = (0.0, math.inf, math.inf)
    for owner in itertools.product(range(k + 1), repeat=len(visits)):
        route_costs = [
            cheapest(r, tuple(v for v, o in zip(visits, owner, strict=True) if o == r)) for r in range(k)
        ]
        if not all(math.isfinite(c) for c in route_costs):
            continue
        served = sum(1 for o in owner if o < k)
        key = (-served, max(route_costs), sum(route_costs))
        if objective == "minsum":
            key = (-served, sum(route_costs), max(route_costs))
        best_key = min(best_key, key)
    served, first, second = best_key
    if objective == "minsum":
        return int(-served), second, first
    return int(-served), first, second


@pytest.mark.parametrize("objective", ["minmax", "minsum"])
@pytest.mark.parametrize("seed", range(12))
def test_the_exact_programme_matches_enumeration(seed: int, objective: str) -> None:
    n_robots = 1 + seed % 3
    n_visits = 1 + seed % 5 if n_robots == 3 else 2 + seed % 5
    problem = rough_problem(seed, n_visits, n_robots)
    served, top, total = enumerated_optimum(problem, objective)
    plan = solve_exact(problem.costs, problem.starts, problem.visits, problem.capacities, objective=objective)  # type: ignore[arg-type]
    assert sum(len(r) for r in plan.routes) == served
    for r, route in enumerate(plan.routes):
        assert plan.costs[r] == pytest.approx(route_cost(problem, r, route), rel=1e-12)
        assert plan.costs[r] <= problem.capacities[r] * (1 + 1e-9)
    if served:
        key = (
            (max(plan.costs), sum(plan.costs))
            if objective == "minmax"
            else (sum(plan.costs), max(plan.costs))
        )
        want = (top, total) if objective == "minmax" else (total, top)
        assert key[0] == pytest.approx(want[0], rel=1e-9)
        if objective == "minmax":  # the tie-breaker: least total among the min-max optima
            assert key[1] == pytest.approx(want[1], rel=1e-9)


def test_small_problems_are_solved_exactly_and_at_once_whatever_the_limit() -> None:
    for seed in range(6):
        problem = rough_problem(100 + seed, 6, 2)
        served, top, total = enumerated_optimum(problem)
        sol = solve_routing(problem, RoutingOptions(time_limit_s=30.0))
        check_solution(problem, sol)
        assert sol.optimal and sol.stopped == "optimal"
        assert sol.solve_ms < 2000  # milliseconds in practice; a loaded machine is slower
        assert len(problem.visits) - len(sol.unserved) == served
        if served:
            assert sol.objective == pytest.approx(top, rel=1e-9)
            assert sol.total_cost == pytest.approx(total, rel=1e-9)
        if served == len(problem.visits):
            assert sol.lower_bound == pytest.approx(sol.objective)
        for u in sol.unserved:
            assert "no plan serving as many visits includes it" in u.reason or "no robot" in u.reason


def test_a_search_that_meets_the_lower_bound_stops() -> None:
    # One robot on a line of 40 visits: the LP bound (each visit's cheapest incoming arc) is
    # the path itself, too many visits for the exact programme.
    n = 41
    x = np.arange(n, dtype=float)
    costs = np.abs(x[:, None] - x[None, :])[None] * np.where(x[None, :] > x[:, None], 1.0, 3.0)[None]
    problem = RoutingProblem(costs, (0,), tuple(range(1, n)), np.array([np.inf]))
    sol = solve_routing(problem, RoutingOptions(time_limit_s=20.0))
    check_solution(problem, sol)
    assert sol.optimal and sol.stopped == "optimal"
    assert sol.objective == pytest.approx(n - 1.0)
    assert sol.solve_ms < 5000


@pytest.mark.parametrize("engine", ENGINES)
def test_a_warm_replan_stops_once_out_of_patience_and_keeps_the_repaired_warm_start(engine: str) -> None:
    problem = random_problem(19, 40, (1.0, 0.5))
    first = solve_routing(problem, RoutingOptions(time_limit_s=1.0, engine=engine))  # type: ignore[arg-type]
    # The situation changes: the visit the fast robot was about to make is done (gone).
    done = first.routes[0][0]
    later = RoutingProblem(
        problem.costs,
        (done, problem.starts[1]),
        tuple(v for v in problem.visits if v != done),
        problem.capacities,
    )
    warm = [list(first.routes[0]), list(first.routes[1])]  # still lists the visit done
    repaired = [first.routes[0][1:], first.routes[1]]
    repaired_obj = max(route_cost(later, k, r) for k, r in enumerate(repaired))
    limit = 20.0
    t = time.perf_counter()
    sol = solve_routing(
        later, RoutingOptions(time_limit_s=limit, engine=engine, patience_s=0.3), warm_start=warm
    )  # type: ignore[arg-type]
    wall = time.perf_counter() - t
    check_solution(later, sol)
    assert not sol.unserved
    assert sol.objective <= repaired_obj * (1 + 1e-12)
    assert sol.stopped in ("patience", "optimal")
    assert wall < 0.5 * limit
    # The default patience of a warm-started solve is a share of the limit; a cold one has none.
    assert RoutingOptions(time_limit_s=2.0).patience(True) == pytest.approx(2.0 * PATIENCE_SHARE)
    assert RoutingOptions(time_limit_s=2.0).patience(False) == math.inf
    assert RoutingOptions(time_limit_s=2.0, iterations=5).patience(True) == math.inf


@pytest.mark.parametrize("engine", ENGINES)
def test_iteration_bounded_warm_replans_are_deterministic(engine: str) -> None:
    problem = random_problem(20, 25, (1.0, 0.5, 0.7))
    warm = [list(problem.visits[0:8]), list(problem.visits[8:12]), []]  # the rest is missing
    opts = RoutingOptions(time_limit_s=8.0, engine=engine, iterations=25, seed=3)  # type: ignore[arg-type]
    first = solve_routing(problem, opts, warm_start=warm)
    second = solve_routing(problem, opts, warm_start=warm)
    check_solution(problem, first)
    assert first.routes == second.routes and first.stopped == second.stopped
    assert first.stopped in ("iterations", "optimal")
