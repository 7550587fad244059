"""The planning worker's partner solve: a second, cold solve in a helper process, the better
plan kept; a helper that dies or is busy leaves the solve to go on alone."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import replace

import pytest

from choral_daemon import planning_worker as pw
from planners.compiled_paths import usable_cores
from planners.routing import RoutingOptions, RoutingSolution, Unserved, solve_routing
from tests.test_routing import random_problem

#: Runs that stop after a number of iterations, not on the clock: the same plan every time.
REPRODUCIBLE = RoutingOptions(time_limit_s=30.0, iterations=20, exact=False)


@pytest.fixture
def partner() -> Iterator[pw.PartnerSolve]:
    if usable_cores() < 2:
        pytest.skip("a partner solve needs a second core")
    solve = pw.PartnerSolve()
    solve.start()
    solve.wait_ready()
    yield solve
    solve.stop()


def _served(solution: RoutingSolution) -> list[int]:
    return sorted(v for route in solution.routes for v in route)


def _solution(objective: float, unserved: int = 0, total: float = 0.0) -> RoutingSolution:
    return RoutingSolution(
        routes=((),),
        route_costs=(objective,),
        unserved=tuple(Unserved(i, "unreachable") for i in range(unserved)),
        objective=objective,
        engine="pyvrp",
        solve_ms=1.0,
        total_cost=total,
    )


def test_the_better_plan_serves_more_then_costs_less() -> None:
    cheap_but_short, dear_but_whole = _solution(10.0, unserved=1), _solution(50.0)
    assert pw._better(cheap_but_short, dear_but_whole) is dear_but_whole
    assert pw._better(_solution(20.0), _solution(19.0)).objective == 19.0
    first, second = _solution(20.0, total=30.0), _solution(20.0, total=30.0)
    assert pw._better(first, second) is first  # a tie keeps the solve's own
    assert pw._better(_solution(20.0, total=31.0), _solution(20.0, total=30.0)).total_cost == 30.0


@pytest.mark.parametrize("instance", [0, 5])  # the next seed's plan is better on 0, worse on 5
def test_a_first_plan_takes_the_better_of_two_seeds(partner: pw.PartnerSolve, instance: int) -> None:
    problem = random_problem(instance, 40, (1.0, 0.5, 0.5))
    alone = solve_routing(problem, REPRODUCIBLE)
    next_seed = solve_routing(problem, replace(REPRODUCIBLE, seed=1))
    assert alone.objective != next_seed.objective, "the instance must tell the two seeds apart"
    both = partner(problem, REPRODUCIBLE, None)
    best = min(alone, next_seed, key=lambda s: s.objective)
    assert both.objective == best.objective and both.routes == best.routes
    assert _served(both) == sorted(problem.visits)  # every visit exactly once


def test_which_solves_get_a_partner() -> None:
    small, large = random_problem(0, 30), random_problem(0, pw.PARTNER_WARM_VISITS)
    options = RoutingOptions(time_limit_s=1.0, seed=4)
    warm = [[2, 3], [4]]
    cold = pw.partner_options(small, options, None)
    assert cold == replace(options, seed=5)
    assert pw.partner_options(small, options, warm) is None  # a small replan stops early: alone
    late = pw.partner_options(large, options, warm)
    assert late is not None and late.seed == options.seed
    assert late.time_limit_s < options.time_limit_s  # back before the replan's own time is up


def test_a_dead_helper_leaves_the_solve_alone(partner: pw.PartnerSolve) -> None:
    pool = partner._pool
    assert pool is not None
    for pid in list(pool._processes):  # type: ignore[attr-defined]
        os.kill(pid, 9)
    problem = random_problem(5, 25)
    solution = partner(problem, RoutingOptions(time_limit_s=0.5), None)
    assert _served(solution) == sorted(problem.visits)
    assert partner._pool is None  # the next solves go alone at once
    again = partner(problem, RoutingOptions(time_limit_s=0.3), None)
    assert _served(again) == sorted(problem.visits)


def test_a_busy_helper_is_not_queued_behind(partner: pw.PartnerSolve) -> None:
    """While the helper is still at an earlier partner (one that outlived a proven optimum, or
    came late), a solve goes alone instead of waiting behind it."""
    assert partner._pool is not None
    busy = partner._last = partner._pool.submit(time.sleep, 60)
    problem = random_problem(6, 30)
    t0 = time.monotonic()
    solution = partner(problem, RoutingOptions(time_limit_s=0.5), None)
    assert time.monotonic() - t0 < 30  # not the minute the helper is busy for
    assert _served(solution) == sorted(problem.visits)
    assert partner._last is busy  # nothing else was sent to queue behind it
