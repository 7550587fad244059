"""Assigns inspection targets to a heterogeneous team and orders them: a min-max open VRP.

The problem (:class:`RoutingProblem`) is asymmetric and heterogeneous: robot ``k`` pays
``costs[k, i, j]`` for the arc ``i -> j`` (``inf`` where it cannot go), starts at
``starts[k]``, never returns (open routes) and may not spend more than ``capacities[k]`` in
total. Every node of ``visits`` must be served once by one robot. The default objective is
min-max (the largest route cost, total cost as tie-breaker); ``minsum`` minimises the total.

How it is solved
----------------
Visits no robot can reach within its capacity are set aside first, with a reason naming
every robot. Problems small enough (few visits; see ``_EXACT_MAX_WORK``) are then solved
exactly by a subset dynamic programme (:mod:`planners.routing_exact`) in milliseconds,
whatever the time limit. The rest go to one of two engines behind the same driver:

* ``pyvrp`` (the default, by measurement: it wins first plans and warm replans on the
  paper's maps and the orchard scenario, see ``benchmarks/routing_bench.py``): PyVRP's
  iterated local search, one routing profile and vehicle type per robot with
  ``max_distance`` as the cap; clients are required while the plan to beat serves every
  visit, and optional with a prize of the same size otherwise.
* ``ortools``: OR-Tools' routing library with guided local search. Each robot's arc costs
  are registered as a transit matrix; a cost dimension carries the caps; every visit is a
  disjunction with a penalty that makes dropping it worse than any plan serving it.

Open routes end at a dummy node that every node reaches for free. For min-max, OR-Tools'
span cost (the paper's recipe, still available as ``minmax_search="span"``, the baseline:
it always spends the whole limit) stalls well above the best plans, so the driver bisects
instead on a cap on every route:

1. an upper bound: the visits the warm start lacks (all of them without one) inserted
   where they raise the largest route least; a warm start is then rebalanced (visits moved
   off its longest route while that lowers the route costs, largest first) unless a robot
   that could serve visits has none in it (it joined or came back): then the steps below
   run twice, half the time each, from the repaired start and from it rebalanced, and the
   better plan is kept; if some visits do not fit, a min-sum run that stops at the first
   plan serving every visit it can; then (OR-Tools, without a warm start) a short
   span-cost run from it;
2. an LP relaxation: a proven lower bound (``RoutingSolution.lower_bound``);
3. steps: min-sum with every robot capped at a target below the best plan so far,
   warm-started from that plan cut back to fit, and (first plans only) once more from
   scratch if that fails; each stops at the first plan serving as many visits. The target
   gallops down after a success and bisects after a failure (a warm-started solve keeps
   what a failed step found, completed and rebalanced, when it beats the incumbent); a
   closed bracket is reopened with longer steps;
4. a last min-sum run under the final cap for the total cost (the tie-breaker).

Everything runs within ``options.time_limit_s`` (a warm-started replan of fewer than
``_WARM_FULL_VISITS`` visits within a share of it in proportion), and ends earlier when the plan is proven
optimal (solved exactly, or the lower bound met) or, for a warm-started solve, once it has
not improved for a patience (by default :data:`PATIENCE_SHARE` of the limit per
:data:`PATIENCE_VISITS` visits, at least one share and at most :data:`PATIENCE_MAX_SHARE`).
``RoutingSolution.stopped`` says which.

Costs are scaled to integers with a factor chosen from the largest finite arc cost and
the number of visits so that no sum can overflow int64 (nor PyVRP's value bound). Arc
costs are rounded up and caps down, so a plan the engine deems feasible is feasible in
the original float costs, and a positive safety cost is never rounded to zero. Impossible
arcs get a cost above every cap and, where possible, are also removed from the OR-Tools
variable domains. Every plan an engine returns is re-checked in float costs.

Determinism: OR-Tools' search has no random component (``options.seed`` only seeds
PyVRP), but both engines stop on wall-clock limits and the bisection's targets depend on
what each timed step found, so results vary from run to run with machine load. The exact
programme is deterministic. With
``options.iterations`` set, every solver run also stops after that many solutions
(OR-Tools) or iterations (PyVRP) and the bisection ends when its bracket closes; as long
as no run and not the whole call hits its time limit, the result is then a deterministic
function of the problem, the warm start and the options.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import pyvrp
from ortools.constraint_solver import pywrapcp, routing_enums_pb2
from pyvrp.exceptions import PenaltyBoundWarning
from pyvrp.IteratedLocalSearch import IteratedLocalSearch
from pyvrp.PenaltyManager import PenaltyManager
from pyvrp.search import LocalSearch, PerturbationManager, compute_neighbours
from pyvrp.solve import SolveParams
from scipy.optimize import linprog
from scipy.sparse import coo_matrix

from .errors import RoutingError
from .routing_exact import exact_work, solve_exact

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

EngineName = Literal["ortools", "pyvrp"]
ObjectiveName = Literal["minmax", "minsum"]
MinmaxSearch = Literal["bisection", "span"]
RunMode = Literal["sum", "span", "paper"]
StopReason = Literal["optimal", "patience", "time", "iterations", "nothing"]

# Relative slack when checking float route costs against a capacity or a cap.
_CAP_RTOL = 1e-9
# Bisection: shares of the time for the span run, for the run completing a plan (it stops
# as soon as it has one), for the final polish and for one step; the first relative cap
# decrease, its maximum, and the tolerance at which a bracket counts as closed.
_FIRST_FRAC = 0.15
_COMPLETE_FRAC = 0.3
_POLISH_FRAC = 0.1
_STEP_FRAC = 0.06
_GAP0 = 0.05
_GAP_MAX = 0.1
_TOL = 2e-3
# A closed bracket reopens this close to the incumbent (measured: 0.8% beats 5% in 5 of 8
# 10 s solves of the (2G,2A) paper problems, two seeds each, and ties in the others); a
# warm start, usually close to the optimum already, starts its gallop at 2% (measured on
# replans after events on park, cave and the orchard scenario: mean 1.0% above a cold 10 s
# solve against 2.0% from 5%, and a little sooner).
_GAP_REOPEN = 4 * _TOL
_GAP0_WARM = 0.02
# A warm start's rebalancing stops moving visits after this share of the limit (it takes
# 25 ms for 255 visits; a huge problem must leave its search time).
_REBALANCE_SHARE = 0.25
# A warm-started replan (one with a patience) may use the whole limit from this many visits
# on, a share in proportion below (at least the minimum): a smaller problem's search has
# settled sooner, and its routes should go out. Measured on park (94 targets; one drone, two
# ground robots; 1 s): the replan after a robot came back took 0.85 s with the whole limit,
# 0.38 s with 0.47 of it, both at the cold 10 s solve's objective.
_WARM_FULL_VISITS = 200
_WARM_MIN_SHARE = 0.4
#: Early stop: a warm-started search ends once it has not improved for this share of the
#: time limit (unless ``RoutingOptions.patience_s`` says otherwise). Measured on warm
#: replans after robot-lost, target-added, target-removed and area-blocked events on park
#: and cave (one drone, two ground robots) and the orchard scenario, 1 s limit, PyVRP:
#: 0.1 returns in a median 0.18 s at 0.9% above a cold 10 s solve of the same situation,
#: 0.15 in 0.35 s at 0.0% (mean 0.03%); spending the whole second: 0.0%
#: (benchmarks/routing_bench.py).
PATIENCE_SHARE = 0.1
#: ... for this many visits; a larger problem's steps take longer and it waits in proportion,
#: up to PATIENCE_MAX_SHARE of the limit. Measured on the replans of cave (266 targets; one
#: drone, two ground robots; 1 s): 0.2 s of patience came back 3.4% above a cold 10 s solve
#: (median of 20) in a median 0.81 s, 0.1 s 4.4% in 0.46 s.
PATIENCE_VISITS = 130
PATIENCE_MAX_SHARE = 0.2
# Problems whose exact programme touches at most this many array elements are solved
# exactly (see routing_exact.exact_work): up to 11 visits for 2 to 4 robots, 12 for one.
# Measured on 2 shared cores under load: 11 visits take 9 to 22 ms (2 to 4 robots), 12 up
# to 53 ms and 13 up to 172 ms, the first call of a process up to twice that. It is also
# skipped when it could take more than half the time limit (at 20 ns an element).
_EXACT_MAX_WORK = 2_000_000
_EXACT_S_PER_WORK = 2e-8
# Bisection: whether a failed warm-started step is tried once more from scratch, per engine,
# and the warm attempt's share of the step (it succeeds within milliseconds or not at all,
# while the attempt from scratch needs its time). Measured with the gallop capped at 10%
# instead of 30%, over the eight paper cells at 1 s and 10 s, two seeds on four of them: the
# sum of the gaps to the long reference fell from 17.7 to 7.8 points at 10 s (cells over
# 2%: 2 of 12 to 1) and from 33.5 to 28.8 at 1 s; warm replans did not change.
_RETRY_COLD = {"ortools": True, "pyvrp": True}
_WARM_STEP_SHARE = 0.25
# Span cost coefficient of the OR-Tools span solve (the paper's recipe).
_SPAN_COEF = 100
# Largest scaled arc cost we ever ask for: finer than this buys nothing.
_MAX_UNIT = 10**12
# PyVRP refuses matrix entries above 2**44 and multiplies excess distance by penalties of
# up to 1e5 (PenaltyParams.max_penalty); both bound its scale.
_PYVRP_MAX_VALUE = 1 << 44
_PYVRP_MAX_PENALTY = 100_000.0


# --------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------


def _is_int(x: object) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def _index_tuple(values: object, what: str, n: int) -> tuple[int, ...]:
    if isinstance(values, str | bytes) or not isinstance(values, Sequence | np.ndarray):
        raise RoutingError(f"{what} must be a sequence of node indices, got {type(values).__name__}")
    out: list[int] = []
    for pos, v in enumerate(values):
        if not _is_int(v):
            raise RoutingError(f"{what}[{pos}] must be an integer node index, got {v!r}")
        iv = int(v)
        if not 0 <= iv < n:
            raise RoutingError(f"{what}[{pos}] = {iv} is not a node index in [0, {n})")
        out.append(iv)
    return tuple(out)


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return "inf"
    return f"{x:.1f}" if abs(x) >= 1 else f"{x:.3g}"


# --------------------------------------------------------------------------------------
# Public values
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class RoutingProblem:
    """An asymmetric, capacitated, heterogeneous open VRP.

    ``costs[k, i, j]`` is robot ``k``'s cost of the arc ``i -> j`` (``np.inf``: impossible).
    The costs are expected to be shortest-path costs (so the direct arc is the cheapest
    approach), but nothing relies on it. ``capacities[k]`` caps robot ``k``'s cumulative
    route cost (``np.inf``: none). ``robot_names`` (optional, one per robot) is used in
    reasons; robots are called ``robot 0``, ``robot 1``, ... without it.

    The arrays are copied and made read-only on construction.
    """

    costs: FloatArray
    starts: tuple[int, ...]
    visits: tuple[int, ...]
    capacities: FloatArray
    robot_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        try:
            costs = np.array(self.costs, dtype=np.float64, copy=True)
        except (TypeError, ValueError) as e:
            raise RoutingError(f"costs must be a numeric array of shape (K, n, n): {e}") from None
        if costs.ndim != 3 or costs.shape[1] != costs.shape[2]:
            raise RoutingError(f"costs must have shape (K, n, n), got {costs.shape}")
        n_robots, n = int(costs.shape[0]), int(costs.shape[1])
        if n_robots < 1:
            raise RoutingError("costs must describe at least one robot (K >= 1), got K = 0")
        if n < 1:
            raise RoutingError("costs must describe at least one node (n >= 1), got n = 0")
        bad = np.isnan(costs)
        if bad.any():
            k, i, j = (int(x) for x in np.argwhere(bad)[0])
            raise RoutingError(f"costs must not contain NaN, found one at costs[{k}, {i}, {j}]")
        bad = costs < 0
        if bad.any():
            k, i, j = (int(x) for x in np.argwhere(bad)[0])
            raise RoutingError(f"costs must be >= 0 or inf, got {costs[k, i, j]} at costs[{k}, {i}, {j}]")
        costs.setflags(write=False)
        object.__setattr__(self, "costs", costs)

        starts = _index_tuple(self.starts, "starts", n)
        if len(starts) != n_robots:
            raise RoutingError(f"starts must have one node per robot (K = {n_robots}), got {len(starts)}")
        object.__setattr__(self, "starts", starts)

        visits = _index_tuple(self.visits, "visits", n)
        seen: set[int] = set()
        for pos, v in enumerate(visits):
            if v in seen:
                raise RoutingError(f"visits must be unique, node {v} appears again at visits[{pos}]")
            seen.add(v)
        clash = sorted(seen.intersection(starts))
        if clash:
            raise RoutingError(f"visits must not contain start nodes, got {clash}")
        object.__setattr__(self, "visits", visits)

        try:
            caps = np.array(self.capacities, dtype=np.float64, copy=True)
        except (TypeError, ValueError) as e:
            raise RoutingError(f"capacities must be a numeric array of shape (K,): {e}") from None
        if caps.shape != (n_robots,):
            raise RoutingError(f"capacities must have shape (K,) = ({n_robots},), got {caps.shape}")
        for k, c in enumerate(caps.tolist()):
            if math.isnan(c) or c < 0:
                raise RoutingError(f"capacities must be >= 0 or inf, got {c} at capacities[{k}]")
        caps.setflags(write=False)
        object.__setattr__(self, "capacities", caps)

        given: object = self.robot_names
        if isinstance(given, str):
            raise RoutingError(f"robot_names must be a sequence of names, got the string {given!r}")
        names = tuple(self.robot_names)
        if names:
            if len(names) != n_robots:
                raise RoutingError(
                    f"robot_names must be empty or have one name per robot (K = {n_robots}), got {len(names)}"
                )
            if not all(isinstance(s, str) and s for s in names):
                raise RoutingError(f"robot_names must be non-empty strings, got {names!r}")
            if len(set(names)) != len(names):
                raise RoutingError(f"robot_names must be unique, got {names!r}")
        object.__setattr__(self, "robot_names", names)

    @property
    def n_robots(self) -> int:
        return int(self.costs.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.costs.shape[1])

    def robot_name(self, robot: int) -> str:
        return self.robot_names[robot] if self.robot_names else f"robot {robot}"


@dataclass(frozen=True, slots=True)
class Unserved:
    """A visit the plan leaves out, and why (naming robots and figures)."""

    node: int
    reason: str


@dataclass(frozen=True, slots=True)
class RoutingSolution:
    """A plan: per robot, the visits in order (start excluded, no return).

    ``objective`` is ``max(route_costs)`` whatever the objective option. ``lower_bound``
    is a proven lower bound on the largest route cost of any plan serving the same visits
    (an LP relaxation), so ``objective / lower_bound - 1`` bounds the optimality gap of a
    min-max solve. ``history`` lists ``(seconds since the call, objective)`` each time the
    search's incumbent improved; ``solver_runs`` counts engine runs. ``optimal`` is true
    when the plan is proven optimal for the objective (solved exactly, or the lower bound
    met); ``stopped`` says why the search ended: ``optimal``, ``patience`` (no improvement
    for the patience, see :class:`RoutingOptions`), ``time`` (the limit), ``iterations``
    (the bisection's bracket closed under ``options.iterations``) or ``nothing`` (no visit
    any robot can reach).
    """

    routes: tuple[tuple[int, ...], ...]
    route_costs: tuple[float, ...]
    unserved: tuple[Unserved, ...]
    objective: float
    engine: str
    solve_ms: float
    total_cost: float = 0.0
    lower_bound: float = 0.0
    history: tuple[tuple[float, float], ...] = ()
    solver_runs: int = 0
    optimal: bool = False
    stopped: StopReason = "time"


@dataclass(frozen=True, slots=True)
class RoutingOptions:
    """How to solve.

    ``time_limit_s`` bounds the whole call. ``minmax_search`` selects, for the min-max
    objective, the cap bisection (default) or the paper's plain span-cost search
    (OR-Tools only; kept for comparison: it always spends the whole limit). ``iterations``,
    when set, also stops every solver run after that many solutions (OR-Tools) or
    iterations (PyVRP), which makes the result reproducible as long as no time limit is
    hit.

    The search ends before the limit when the plan is proven optimal (``exact``: problems
    small enough are solved exactly by a subset dynamic programme, see
    :mod:`planners.routing_exact`; or the lower bound is met) and when it has not improved
    for ``patience_s`` seconds (``math.inf``: never; ``None``, the default: a share of the
    limit that grows with the visits, see :meth:`patience`, for a warm-started solve, whose
    routes should go out as soon as they are good, and never for a first plan, which is
    judged by its quality at the limit). The patience is measured on the clock, so it is not used when
    ``iterations`` is set.
    """

    time_limit_s: float = 5.0
    engine: EngineName = "pyvrp"
    objective: ObjectiveName = "minmax"
    seed: int = 0
    minmax_search: MinmaxSearch = "bisection"
    iterations: int | None = None
    patience_s: float | None = None
    exact: bool = True

    def __post_init__(self) -> None:
        t = self.time_limit_s
        if isinstance(t, bool) or not isinstance(t, int | float) or not (math.isfinite(t) and t > 0):
            raise RoutingError(f"options.time_limit_s must be a positive number of seconds, got {t!r}")
        if self.engine not in ("ortools", "pyvrp"):
            raise RoutingError(f"options.engine must be 'ortools' or 'pyvrp', got {self.engine!r}")
        if self.objective not in ("minmax", "minsum"):
            raise RoutingError(f"options.objective must be 'minmax' or 'minsum', got {self.objective!r}")
        if self.minmax_search not in ("bisection", "span"):
            raise RoutingError(
                f"options.minmax_search must be 'bisection' or 'span', got {self.minmax_search!r}"
            )
        if self.minmax_search == "span" and self.engine != "ortools":
            raise RoutingError("options.minmax_search 'span' needs options.engine 'ortools'")
        if not _is_int(self.seed) or not 0 <= self.seed < 2**32:
            raise RoutingError(f"options.seed must be an integer in [0, 2**32), got {self.seed!r}")
        it = self.iterations
        if it is not None and (not _is_int(it) or it < 1):
            raise RoutingError(f"options.iterations must be None or a positive integer, got {it!r}")
        p = self.patience_s
        if p is not None and (isinstance(p, bool) or not isinstance(p, int | float) or not p > 0):
            raise RoutingError(
                f"options.patience_s must be None or a positive number of seconds (inf: never), got {p!r}"
            )
        if not isinstance(self.exact, bool):
            raise RoutingError(f"options.exact must be True or False, got {self.exact!r}")

    def patience(self, warm: bool, visits: int = 0) -> float:
        """Seconds without improvement after which a (``warm``-started) search of ``visits``
        visits stops: by default :data:`PATIENCE_SHARE` of the limit per
        :data:`PATIENCE_VISITS` visits (at least one share), at most :data:`PATIENCE_MAX_SHARE`."""
        if self.iterations is not None or (self.objective == "minmax" and self.minmax_search == "span"):
            return math.inf
        if self.patience_s is not None:
            return float(self.patience_s)
        if not warm:
            return math.inf
        share = PATIENCE_SHARE * max(1.0, visits / PATIENCE_VISITS)
        return min(PATIENCE_MAX_SHARE, share) * self.time_limit_s


def route_cost(problem: RoutingProblem, robot: int, route: Sequence[int]) -> float:
    """Robot ``robot``'s cost of going from its start through ``route`` (no return).

    ``inf`` if the route uses an impossible arc. Raises :class:`RoutingError` for a robot
    or node index out of range.
    """
    if not _is_int(robot) or not 0 <= robot < problem.n_robots:
        raise RoutingError(f"robot must be an index in [0, {problem.n_robots}), got {robot!r}")
    nodes = _index_tuple(route, "route", problem.n_nodes)
    c = problem.costs[robot]
    total = 0.0
    prev = problem.starts[robot]
    for v in nodes:
        total += float(c[prev, v])
        prev = v
    return total


def solve_routing(
    problem: RoutingProblem,
    options: RoutingOptions = RoutingOptions(),
    *,
    warm_start: Sequence[Sequence[int]] | None = None,
) -> RoutingSolution:
    """Plans routes for ``problem``; never raises for infeasibility, only for bad input.

    ``warm_start`` gives one node list per robot: nodes that are not (solvable) visits are
    skipped, duplicates keep their first occurrence, a route that breaks its robot's
    capacity or uses an impossible arc is cut back to a feasible subsequence, and missing
    visits are left to the solver. The returned plan is never worse than that repaired warm
    start (more visits served first, then the objective, then the other cost).
    """
    t0 = time.perf_counter()
    if not isinstance(problem, RoutingProblem):
        raise RoutingError(f"problem must be a RoutingProblem, got {type(problem).__name__}")
    if not isinstance(options, RoutingOptions):
        raise RoutingError(f"options must be RoutingOptions, got {type(options).__name__}")
    inst = _Instance(problem)
    warm = _read_warm_start(problem, inst, warm_start)
    driver = _Driver(problem, inst, options, t0)
    best = driver.solve(warm)
    return driver.finish(best)


# --------------------------------------------------------------------------------------
# The instance as the engines see it
# --------------------------------------------------------------------------------------


class _Instance:
    """Reachability, reasons, and a compact node layout shared by both engines.

    Compact layout: the distinct start nodes first, then the dummy end node, then the
    solvable visits. ``fmat[k]`` is robot ``k``'s float cost matrix over that layout, with
    free arcs into the end node and impossible arcs (``inf``) into starts and out of the end.
    """

    def __init__(self, problem: RoutingProblem) -> None:
        self.problem = problem
        n_robots = problem.n_robots
        visits = list(problem.visits)
        self.approach = np.full((n_robots, len(visits)), np.inf)
        for k in range(n_robots):
            self.approach[k] = _cheapest_approach(problem.costs[k], problem.starts[k], visits)
        caps = problem.capacities
        reach = np.isfinite(self.approach) & (self.approach <= caps[:, None] * (1 + _CAP_RTOL))
        self.solvable: tuple[int, ...] = tuple(v for i, v in enumerate(visits) if reach[:, i].any())
        self.unreachable: tuple[Unserved, ...] = tuple(
            Unserved(v, self._unreachable_reason(i)) for i, v in enumerate(visits) if not reach[:, i].any()
        )
        vpos = {v: i for i, v in enumerate(visits)}
        sol_idx = [vpos[v] for v in self.solvable]
        # can[k, i]: robot k can reach solvable visit i within its capacity.
        self.can = reach[:, sol_idx] if sol_idx else np.zeros((n_robots, 0), dtype=bool)
        self.approach_solvable = self.approach[:, sol_idx]

        start_nodes = list(dict.fromkeys(problem.starts))
        self.n_starts = len(start_nodes)
        self.end_c = self.n_starts
        self.nodes: tuple[int, ...] = (*start_nodes, -1, *self.solvable)
        self.m = len(self.nodes)
        self.start_c = tuple(start_nodes.index(s) for s in problem.starts)
        self.visit_c = tuple(range(self.n_starts + 1, self.m))
        self.compact_of = {v: c for c, v in enumerate(self.nodes) if v >= 0}
        real = np.array([v for v in self.nodes if v >= 0], dtype=np.intp)
        real_c = np.array([c for c, v in enumerate(self.nodes) if v >= 0], dtype=np.intp)
        fmat = np.full((n_robots, self.m, self.m), np.inf)
        for k in range(n_robots):
            fmat[k][np.ix_(real_c, real_c)] = problem.costs[k][np.ix_(real, real)]
        # An arc dearer than its robot's capacity can never be used; dropping it also keeps
        # such arcs from setting the integer scale.
        fmat[fmat > caps[:, None, None] * (1 + _CAP_RTOL)] = np.inf
        fmat[:, :, : self.n_starts] = np.inf
        fmat[:, :, self.end_c] = 0.0
        fmat[:, self.end_c, :] = np.inf
        idx = np.arange(self.m)
        fmat[:, idx, idx] = np.inf
        fmat[:, self.end_c, self.end_c] = 0.0
        self.fmat = fmat

    def _unreachable_reason(self, i: int) -> str:
        problem = self.problem
        parts = []
        for k in range(problem.n_robots):
            name = problem.robot_name(k)
            a = float(self.approach[k, i])
            if math.isinf(a):
                parts.append(f"{name} has no path to it")
            else:
                parts.append(
                    f"{name}'s cheapest approach costs {_fmt(a)}, over its capacity "
                    f"{_fmt(float(problem.capacities[k]))}"
                )
        return "no robot can reach it: " + "; ".join(parts)

    def dropped_reason(self, node: int, time_limit_s: float | None) -> str:
        """Why a reachable visit is left out: no route was found in the time limit, or
        (``None``) it is proven that no plan serving as many visits includes it."""
        i = self.solvable.index(node)
        problem = self.problem
        alone = [
            f"{problem.robot_name(k)} at {_fmt(float(self.approach_solvable[k, i]))} of capacity "
            f"{_fmt(float(problem.capacities[k]))}"
            for k in range(problem.n_robots)
            if self.can[k, i]
        ]
        found = "no route within the robots' capacities was found"
        if time_limit_s is None:
            found += " that also serves it: no plan serving as many visits includes it"
        else:
            found += f" in {time_limit_s:.1f} s that also serves it"
        return f"{found} (on its own it is reachable by {', '.join(alone)})"


def _cheapest_approach(costs: FloatArray, start: int, visits: Sequence[int]) -> FloatArray:
    """Shortest-path cost from ``start`` to each visit, through visits only (Bellman-Ford)."""
    if not visits:
        return np.zeros(0)
    nodes = [start, *visits]
    sub = costs[np.ix_(nodes, nodes)]
    d = sub[0].copy()
    d[0] = 0.0
    for _ in range(len(nodes)):
        nd = np.minimum(d, np.min(d[:, None] + sub, axis=0))
        if np.array_equal(nd, d):
            break
        d = nd
    return np.asarray(d[1:], dtype=np.float64)


def _lower_bound(problem: RoutingProblem, inst: _Instance, served: Sequence[int]) -> float:
    """A proven lower bound on the largest route cost of any plan serving exactly ``served``.

    A robot's open route costs the sum of its visits' incoming arcs, each at least the
    visit's cheapest incoming arc for that robot; so the LP "split the visits fractionally
    among the robots able to reach them, minimising the largest sum of cheapest incoming
    arcs" is a relaxation. The largest cheapest approach is another bound; take the larger.
    """
    if not served:
        return 0.0
    n_robots = problem.n_robots
    pos = {v: i for i, v in enumerate(inst.solvable)}
    cols = [pos[v] for v in served]
    can = inst.can[:, cols]
    approach = inst.approach_solvable[:, cols]
    n_v = len(served)
    inc = np.full((n_robots, n_v), np.inf)
    for k in range(n_robots):
        sub = problem.costs[k][np.ix_([problem.starts[k], *served], list(served))].copy()
        sub[1:][np.arange(n_v), np.arange(n_v)] = np.inf
        inc[k] = sub.min(axis=0)
    can = can & np.isfinite(inc)
    bound = float(np.max(np.min(np.where(can, approach, np.inf), axis=0)))
    if not math.isfinite(bound):
        return 0.0
    ks, vs = np.nonzero(can)
    n_x = len(ks)
    c = np.zeros(n_x + 1)
    c[-1] = 1.0
    a_eq = coo_matrix((np.ones(n_x), (vs, np.arange(n_x))), shape=(n_v, n_x + 1))
    rows = np.concatenate([ks, np.arange(n_robots)])
    colv = np.concatenate([np.arange(n_x), np.full(n_robots, n_x)])
    vals = np.concatenate([inc[ks, vs], -np.ones(n_robots)])
    a_ub = coo_matrix((vals, (rows, colv)), shape=(n_robots, n_x + 1))
    res = linprog(
        c,
        A_ub=a_ub.tocsr(),
        b_ub=np.zeros(n_robots),
        A_eq=a_eq.tocsr(),
        b_eq=np.ones(n_v),
        bounds=[(0.0, 1.0)] * n_x + [(0.0, None)],
        method="highs",
    )
    if res.status == 0:
        # The LP's optimum is only as exact as the solver's tolerances: back off a little.
        bound = max(bound, float(res.fun) * (1 - 1e-7))
    return bound


# --------------------------------------------------------------------------------------
# Plans in float costs
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Plan:
    routes: tuple[tuple[int, ...], ...]
    costs: tuple[float, ...]
    served: int

    @property
    def max(self) -> float:
        return max(self.costs) if self.costs else 0.0

    @property
    def total(self) -> float:
        return math.fsum(self.costs)


def _make_plan(problem: RoutingProblem, routes: Sequence[Sequence[int]]) -> _Plan:
    """Checks routes in float costs, cutting out whatever breaks a capacity or an arc."""
    out: list[tuple[int, ...]] = []
    costs: list[float] = []
    seen: set[int] = set()
    for k in range(problem.n_robots):
        c = problem.costs[k]
        cap = float(problem.capacities[k]) * (1 + _CAP_RTOL)
        prev = problem.starts[k]
        total = 0.0
        kept: list[int] = []
        for v in routes[k] if k < len(routes) else ():
            if v in seen:
                continue
            step = float(c[prev, v])
            if math.isfinite(step) and total + step <= cap:
                kept.append(v)
                seen.add(v)
                total += step
                prev = v
        out.append(tuple(kept))
        costs.append(route_cost(problem, k, kept))
    return _Plan(tuple(out), tuple(costs), len(seen))


def _insertion_costs(
    problem: RoutingProblem, robot: int, route: Sequence[int], visits: IntArray
) -> tuple[FloatArray, IntArray]:
    """Per visit of ``visits``: the least increase of robot ``robot``'s route cost when it is
    inserted into ``route`` (``inf`` where every arc to or from it is impossible), and the
    position that gives it."""
    c = problem.costs[robot]
    prev = np.array([problem.starts[robot], *route], dtype=np.intp)
    # Between consecutive nodes: c[p, v] + c[v, n] - c[p, n]; after the last: c[last, v].
    delta = c[np.ix_(prev, visits)]  # [position, visit]
    if len(prev) > 1:
        nxt = prev[1:]
        with np.errstate(invalid="ignore"):
            delta[:-1] += c[np.ix_(visits, nxt)].T - c[prev[:-1], nxt][:, None]
        delta[np.isnan(delta)] = np.inf
    pos = np.argmin(delta, axis=0)
    return delta[pos, np.arange(len(visits))], pos.astype(np.int64)


def _removal_savings(problem: RoutingProblem, robot: int, route: Sequence[int]) -> FloatArray:
    """Per position of ``route``: how much robot ``robot``'s route cost falls when that visit
    is taken out (``-inf`` where its neighbours cannot be joined)."""
    c = problem.costs[robot]
    nodes = np.array([problem.starts[robot], *route], dtype=np.intp)
    prev, here = nodes[:-1], nodes[1:]
    saving = c[prev, here].copy()
    if len(here) > 1:
        nxt = here[1:]
        with np.errstate(invalid="ignore"):
            saving[:-1] += c[here[:-1], nxt] - c[prev[:-1], nxt]
    saving[~np.isfinite(saving)] = -np.inf
    return np.asarray(saving, dtype=np.float64)


def _insert_missing(problem: RoutingProblem, inst: _Instance, plan: _Plan) -> _Plan:
    """``plan`` with the solvable visits it leaves out inserted where they raise the largest
    route cost least (then the total), hardest visit first, as capacities allow.

    A repaired warm start (or, from empty routes, a first plan) in microseconds per visit,
    already balanced: a min-sum solve that completes the plan would pile the missing visits
    onto the cheapest robot and leave the bisection a long way down.
    """
    served = {v for r in plan.routes for v in r}
    missing = [v for v in inst.solvable if v not in served]
    if not missing:
        return plan
    n_robots = problem.n_robots
    routes = [list(r) for r in plan.routes]
    costs = list(plan.costs)
    caps = problem.capacities * (1 + _CAP_RTOL)
    column = {v: i for i, v in enumerate(inst.solvable)}
    pending = np.array(missing, dtype=np.intp)
    can = inst.can[:, [column[int(v)] for v in pending]]

    def best_insertion(k: int) -> tuple[FloatArray, IntArray]:
        """Per pending visit: the least cost increase of inserting it in robot k's route
        (inf where it breaks the capacity or the robot cannot serve it), and where."""
        d, pos = _insertion_costs(problem, k, routes[k], pending)
        d[~(np.isfinite(d) & (costs[k] + d <= caps[k]) & can[k])] = np.inf
        return d, pos

    cached = [best_insertion(k) for k in range(n_robots)]
    while len(pending):
        top = max(costs, default=0.0)
        delta = np.stack([d for d, _ in cached])  # [robot, visit]
        key = np.maximum(np.array(costs)[:, None] + delta, top)
        key[~np.isfinite(delta)] = np.inf
        # Per visit its best robot by (largest cost, increase); insert the visit whose best is worst.
        order = np.lexsort((delta, key), axis=0)[0]
        cols = np.arange(len(pending))
        vkey, vdelta = key[order, cols], delta[order, cols]
        cand = np.flatnonzero(np.isfinite(vkey))
        if not len(cand):
            break
        pick = int(cand[np.lexsort((-vdelta[cand], -vkey[cand]))[0]])
        k = int(order[pick])
        routes[k].insert(int(cached[k][1][pick]), int(pending[pick]))
        costs[k] = route_cost(problem, k, routes[k])
        pending = np.delete(pending, pick)
        can = np.delete(can, pick, axis=1)
        cached = [(np.delete(d, pick), np.delete(pos, pick)) for d, pos in cached]
        if len(pending):
            cached[k] = best_insertion(k)
    return _make_plan(problem, routes)


def _rebalance(
    problem: RoutingProblem,
    inst: _Instance,
    plan: _Plan,
    *,
    moves: int | None = None,
    deadline: float = math.inf,
) -> _Plan:
    """``plan`` with visits moved off its longest route, one at a time, while that lowers the
    route costs sorted from the largest (lexicographically): each move takes the visit of
    the longest route, and the robot and position to take it, that leave the largest route
    cost (then the next largest) least. At most ``moves`` moves (default: one per visit), and
    none after ``deadline`` (``time.perf_counter()``).

    A warm start is the previous plan repaired to a new situation: a robot that joined with
    nothing to do, or one that took a lost robot's visits, leaves it far from balanced, and
    a cap search from there would need many steps to close the gap.
    """
    n_robots = problem.n_robots
    if n_robots < 2 or plan.served == 0:
        return plan
    routes = [list(r) for r in plan.routes]
    costs = np.array(plan.costs, dtype=np.float64)
    caps = problem.capacities * (1 + _CAP_RTOL)
    column = {v: i for i, v in enumerate(inst.solvable)}
    budget = plan.served if moves is None else moves
    for _ in range(budget):
        if time.perf_counter() > deadline:
            break
        move = _best_relocation(problem, inst, routes, costs, caps, column)
        if move is None:
            break
        src, i, dst, pos = move
        v = routes[src].pop(i)
        routes[dst].insert(pos, v)
        costs[src] = route_cost(problem, src, routes[src])
        costs[dst] = route_cost(problem, dst, routes[dst])
    return _make_plan(problem, routes)


def _best_relocation(
    problem: RoutingProblem,
    inst: _Instance,
    routes: Sequence[Sequence[int]],
    costs: FloatArray,
    caps: FloatArray,
    column: dict[int, int],
) -> tuple[int, int, int, int] | None:
    """The move of one visit off the longest route that lowers the sorted route costs most:
    (from robot, index in its route, to robot, position), or None if no move lowers them."""
    src = int(np.argmax(costs))
    route = routes[src]
    if not route:
        return None
    visits = np.array(route, dtype=np.intp)
    after_src = costs[src] - _removal_savings(problem, src, route)
    current = np.sort(costs)[::-1]
    best: tuple[float, float, float] | None = None
    found: tuple[int, int, int, int] | None = None
    for dst in range(problem.n_robots):
        if dst == src:
            continue
        delta, pos = _insertion_costs(problem, dst, routes[dst], visits)
        able = inst.can[dst, [column[int(v)] for v in visits]]
        after_dst = costs[dst] + delta
        ok = able & np.isfinite(after_dst) & (after_dst <= caps[dst]) & np.isfinite(after_src)
        if not ok.any():
            continue
        rest = np.sort(np.delete(costs, [src, dst]))[::-1][:2]
        rest = np.concatenate([rest, np.full(2 - len(rest), -np.inf)])
        after = np.column_stack([after_src, after_dst, np.broadcast_to(rest, (len(visits), 2))])
        after = -np.sort(-after, axis=1)  # per move: the route costs it leaves, largest first
        top, second = after[:, 0], after[:, 1]
        total = after_dst - costs[dst] + after_src - costs[src]
        top = np.where(ok, top, np.inf)
        i = int(np.lexsort((total, second, top))[0])
        key = (float(top[i]), float(second[i]), float(total[i]))
        if best is None or key < best:
            best, found = key, (src, i, dst, int(pos[i]))
    if best is None:
        return None
    first, runner_up = float(current[0]), float(current[1])
    lower = best[0] < first * (1 - 1e-9)
    level = best[0] <= first and best[1] < runner_up * (1 - 1e-9)
    return found if lower or level else None


def _read_warm_start(
    problem: RoutingProblem, inst: _Instance, warm_start: Sequence[Sequence[int]] | None
) -> _Plan | None:
    if warm_start is None:
        return None
    given: object = warm_start
    if isinstance(given, str | bytes) or not isinstance(given, Sequence):
        raise RoutingError(f"warm_start must be a sequence of routes, got {type(given).__name__}")
    if len(warm_start) != problem.n_robots:
        raise RoutingError(
            f"warm_start must have one route per robot (K = {problem.n_robots}), got {len(warm_start)}"
        )
    solvable = set(inst.solvable)
    routes = []
    for k, r in enumerate(warm_start):
        nodes = _index_tuple(r, f"warm_start[{k}]", problem.n_nodes)
        routes.append([v for v in nodes if v in solvable])
    return _make_plan(problem, routes)


# --------------------------------------------------------------------------------------
# Engines
# --------------------------------------------------------------------------------------


def _scale_factor(fmat: FloatArray, unit_budget: float) -> float:
    finite = fmat[np.isfinite(fmat)]
    largest = float(finite.max()) if finite.size else 0.0
    unit = min(float(_MAX_UNIT), max(1.0, math.floor(unit_budget)))
    return unit / largest if largest > 0 else 1.0


class _Engine:
    """Common part: the scaled integer matrices and the trimming of warm starts.

    ``run`` modes: ``sum`` minimises the total cost under the caps; ``span`` adds
    OR-Tools' global span cost (the largest route) to it; ``paper`` is ``span`` with
    OR-Tools' default search settings, the recipe the bisection is compared against.
    """

    name: str = ""

    def __init__(self, inst: _Instance, unit_budget: float) -> None:
        self.inst = inst
        n_v = len(inst.solvable)
        self.scale = _scale_factor(inst.fmat, unit_budget)
        finite = np.isfinite(inst.fmat)
        scaled = np.zeros(inst.fmat.shape)
        np.multiply(inst.fmat, self.scale, out=scaled, where=finite)
        largest = int(np.ceil(scaled.max())) if finite.any() else 0
        # Any feasible route has at most n_v + 1 arcs of at most `largest` each.
        self.route_bound = (largest + 1) * (n_v + 1)
        self.forbidden = self.route_bound + 1
        self.mat: IntArray = np.where(finite, np.ceil(scaled), self.forbidden).astype(np.int64)

    def int_cap(self, cap: float) -> int:
        if not math.isfinite(cap):
            return self.route_bound
        return int(min(self.route_bound, math.floor(cap * self.scale)))

    def cap_above(self, cost: float) -> float:
        """A cap that a route costing ``cost`` still fits once its arcs are rounded up."""
        return cost + (len(self.inst.solvable) + 2) / self.scale

    def trim(self, routes: Sequence[Sequence[int]], caps: Sequence[int]) -> list[list[int]]:
        """Keeps, per robot, the subsequence of its compact visits that fits its scaled cap."""
        out = []
        for k, r in enumerate(routes):
            m = self.mat[k]
            prev = self.inst.start_c[k]
            total = 0
            kept: list[int] = []
            for c in r:
                step = int(m[prev, c])
                if total + step <= caps[k]:
                    kept.append(c)
                    total += step
                    prev = c
            out.append(kept)
        return out

    def run(
        self,
        *,
        caps: Sequence[float],
        mode: RunMode,
        init: Sequence[Sequence[int]] | None,
        time_s: float,
        stop_drops: int | None,
        iterations: int | None,
        run_no: int,
        patience_s: float = math.inf,
    ) -> list[list[int]] | None:
        """One solver run; routes in original node ids, or None if nothing came out.

        ``caps`` are per-robot caps on the route cost, ``init`` routes to start from (cut
        back to fit the caps), ``stop_drops`` stops the run at the first plan leaving out
        at most that many visits, ``patience_s`` once its best plan has not improved for
        that long.
        """
        raise NotImplementedError

    def to_compact(self, routes: Sequence[Sequence[int]]) -> list[list[int]]:
        co = self.inst.compact_of
        return [[co[v] for v in r if v in co] for r in routes]

    def to_nodes(self, routes: Sequence[Sequence[int]]) -> list[list[int]]:
        nodes = self.inst.nodes
        return [[nodes[c] for c in r] for r in routes]


class _OrToolsEngine(_Engine):
    name = "ortools"

    def __init__(self, inst: _Instance) -> None:
        n_v = len(inst.solvable)
        k = inst.problem.n_robots
        # The objective is at most n_v * penalty + (K + span coefficient) * route_bound with
        # penalty ~ (K + span coefficient) * route_bound and route_bound ~ unit * (n_v + 1):
        # keep it below 2**58, which leaves room for guided local search's penalty terms.
        weight = k + _SPAN_COEF
        super().__init__(inst, 2.0**58 / ((n_v + 2) ** 2 * (weight + 1)))
        # Dropping a visit costs more than any plan: it is done only when nothing else fits.
        self.penalty = weight * self.route_bound + 1
        self.lists = [self.mat[i].tolist() for i in range(k)]
        vc = np.array(inst.visit_c, dtype=np.intp)
        forbidden = self.mat >= self.forbidden
        # Arcs between visits that no robot can use, and start arcs a robot cannot use,
        # are also taken out of the variables' domains.
        between = np.asarray(forbidden[:, vc][:, :, vc].all(axis=0), dtype=bool)
        np.fill_diagonal(between, False)
        self.no_next = [np.flatnonzero(row).tolist() for row in between]
        self.start_forbidden = (
            np.stack([forbidden[i, inst.start_c[i], vc] for i in range(k)])
            if n_v
            else np.zeros((k, 0), dtype=bool)
        )

    def run(
        self,
        *,
        caps: Sequence[float],
        mode: RunMode,
        init: Sequence[Sequence[int]] | None,
        time_s: float,
        stop_drops: int | None,
        iterations: int | None,
        run_no: int,
        patience_s: float = math.inf,
    ) -> list[list[int]] | None:
        inst = self.inst
        n_robots = inst.problem.n_robots
        manager = pywrapcp.RoutingIndexManager(inst.m, n_robots, list(inst.start_c), [inst.end_c] * n_robots)
        routing = pywrapcp.RoutingModel(manager)
        transits = [routing.RegisterTransitMatrix(self.lists[k]) for k in range(n_robots)]
        for k in range(n_robots):
            routing.SetArcCostEvaluatorOfVehicle(transits[k], k)
        int_caps = [self.int_cap(c) for c in caps]
        routing.AddDimensionWithVehicleTransitAndCapacity(transits, 0, int_caps, True, "cost")
        if mode != "sum":
            routing.GetDimensionOrDie("cost").SetGlobalSpanCostCoefficient(_SPAN_COEF)
        index = [manager.NodeToIndex(c) for c in inst.visit_c]
        # Robot k may serve visit i only if its cheapest approach fits under its cap.
        can = inst.can & (inst.approach_solvable <= np.array(caps)[:, None] * (1 + _CAP_RTOL))
        for i in range(len(index)):
            routing.AddDisjunction([index[i]], self.penalty)
            unable = np.flatnonzero(~can[:, i]).tolist()
            if unable:
                routing.VehicleVar(index[i]).RemoveValues(unable)
            if self.no_next[i]:
                routing.NextVar(index[i]).RemoveValues([index[j] for j in self.no_next[i]])
        for k in range(n_robots):
            banned = np.flatnonzero(self.start_forbidden[k] | ~can[k]).tolist()
            if banned:
                routing.NextVar(routing.Start(k)).RemoveValues([index[j] for j in banned])

        if stop_drops is not None or math.isfinite(patience_s):
            threshold = -1 if stop_drops is None else (stop_drops + 1) * self.penalty
            # [done, best objective, when it was found]
            state: list[Any] = [False, math.inf, time.perf_counter()]

            def at_solution() -> None:
                # Exceptions raised here would be swallowed by the solver: keep it trivial.
                value = routing.CostVar().Value()
                if value < threshold:
                    state[0] = True
                if value < state[1]:
                    state[1] = value
                    state[2] = time.perf_counter()

            def stop() -> bool:
                return bool(state[0]) or time.perf_counter() - state[2] > patience_s

            routing.AddAtSolutionCallback(at_solution)
            routing.AddSearchMonitor(routing.solver().CustomLimit(stop))

        strategies = routing_enums_pb2.FirstSolutionStrategy
        params = pywrapcp.DefaultRoutingSearchParameters()
        params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
        if mode == "paper":
            params.first_solution_strategy = strategies.PATH_CHEAPEST_ARC
        else:
            # Measured here: parallel cheapest insertion builds plans that fit tight caps far
            # more often than path-cheapest-arc, and the bandit-driven operator choice makes
            # the search re-insert dropped visits within milliseconds instead of only after
            # exhausting the relocate moves of the min-sum objective.
            params.first_solution_strategy = strategies.PARALLEL_CHEAPEST_INSERTION
            params.use_multi_armed_bandit_concatenate_operators = True
        params.time_limit.FromMilliseconds(max(1, int(time_s * 1000)))
        if iterations is not None:
            params.solution_limit = iterations
        # The metaheuristic is fixed when the model is closed: close first, then read routes.
        routing.CloseModelWithParameters(params)
        start = None
        trimmed: list[list[int]] | None = None
        if init is not None:
            trimmed = self.trim(self.to_compact(init), int_caps)
            idx_routes = [[manager.NodeToIndex(c) for c in r] for r in trimmed]
            start = routing.ReadAssignmentFromRoutes(idx_routes, True)
        if start is not None:
            solution = routing.SolveFromAssignmentWithParameters(start, params)
        else:
            solution = routing.SolveWithParameters(params)
        if solution is None:
            # No solution at all, or the search was stopped on the restored start itself.
            return None if start is None or trimmed is None else self.to_nodes(trimmed)
        routes = []
        for k in range(n_robots):
            r = []
            i = solution.Value(routing.NextVar(routing.Start(k)))
            while not routing.IsEnd(i):
                r.append(manager.IndexToNode(i))
                i = solution.Value(routing.NextVar(i))
            routes.append(r)
        return self.to_nodes(routes)


class _PyVrpStop:
    """PyVRP stopping criterion: deadline, iteration cap, 'serves enough visits', patience."""

    def __init__(
        self, deadline: float, iterations: int | None, threshold: int | None, patience_s: float = math.inf
    ) -> None:
        self.deadline = deadline
        self.iterations = iterations
        self.threshold = threshold
        self.patience_s = patience_s
        self.calls = 0
        self.best = math.inf
        self.best_at = time.perf_counter()

    def __call__(self, best_cost: float) -> bool:
        self.calls += 1
        if self.iterations is not None and self.calls > self.iterations:
            return True
        if self.threshold is not None and best_cost < self.threshold:
            return True
        now = time.perf_counter()
        if best_cost < self.best:
            self.best, self.best_at = best_cost, now
        elif now - self.best_at > self.patience_s:
            return True
        return now >= self.deadline


def _pyvrp_search(
    data: pyvrp.ProblemData,
    stop: _PyVrpStop,
    *,
    seed: int,
    neighbours: Any,
    initial: pyvrp.Solution | None,
) -> pyvrp.Result:
    """PyVRP's iterated local search with its default parameters, as ``pyvrp.solve`` runs it,
    but on given neighbourhoods (computing them is a fixed cost per run)."""
    params = SolveParams()
    rng = pyvrp.RandomNumberGenerator(seed=seed)
    search = LocalSearch(data, rng, neighbours, PerturbationManager(params.perturbation))
    for operator in params.operators:
        if operator.supports(data):
            search.add_operator(operator(data))
    penalties = PenaltyManager(params.penalty.midpoint_penalties(data), params.penalty)
    if initial is None:
        random_start = pyvrp.Solution.make_random(data, rng)
        initial = search(random_start, penalties.max_cost_evaluator(), exhaustive=True)
    ils = IteratedLocalSearch(data, penalties, search, initial, params.ils)
    return ils.run(stop, collect_stats=False, display=False)


class _PyVrpEngine(_Engine):
    name = "pyvrp"

    def __init__(self, inst: _Instance, seed: int) -> None:
        n_v = len(inst.solvable)
        n_robots = inst.problem.n_robots
        # A route full of forbidden arcs (~ unit * (n_v + 1)**2) times PyVRP's largest penalty
        # must fit int64, a forbidden arc must stay below PyVRP's value bound, and so must the
        # sum of all prizes.
        budget = min(
            2.0**61 / (_PYVRP_MAX_PENALTY * (n_v + 2) ** 2),
            _PYVRP_MAX_VALUE / (2.0 * (n_v + 2)),
            2.0**60 / ((n_v + 2) ** 2 * (n_robots + 1)),
        )
        super().__init__(inst, budget)
        self.seed = seed
        self.neighbours: dict[bool, Any] = {}
        self.penalty = n_robots * self.route_bound + 1
        mat = self.mat.copy()
        idx = np.arange(inst.m)
        mat[:, idx, idx] = 0
        self.locations = [pyvrp.Location(0.0, 0.0) for _ in range(inst.m)]
        self.depots = [pyvrp.Depot(c) for c in range(inst.n_starts + 1)]
        # Optional clients with a prize above any plan's cost, like OR-Tools' disjunctions;
        # required ones when every visit is to be served (PyVRP then searches through plans
        # breaking the caps, with adaptive penalties, which it does much better).
        self.optional = [pyvrp.Client(c, required=False, prize=self.penalty) for c in inst.visit_c]
        self.required = [pyvrp.Client(c) for c in inst.visit_c]
        self.vehicle_types = [
            pyvrp.VehicleType(
                1,
                start_depot=inst.start_c[k],
                end_depot=inst.end_c,
                profile=k,
                unit_distance_cost=1,
                max_distance=self.route_bound,
            )
            for k in range(n_robots)
        ]
        zeros = np.zeros((inst.m, inst.m), dtype=np.int64)
        distances: list[Any] = [mat[k] for k in range(n_robots)]
        durations: list[Any] = [zeros for _ in range(n_robots)]
        self.data = pyvrp.ProblemData(
            self.locations, self.optional, self.depots, self.vehicle_types, distances, durations
        )

    def run(
        self,
        *,
        caps: Sequence[float],
        mode: RunMode,
        init: Sequence[Sequence[int]] | None,
        time_s: float,
        stop_drops: int | None,
        iterations: int | None,
        run_no: int,
        patience_s: float = math.inf,
    ) -> list[list[int]] | None:
        if mode != "sum":
            raise RoutingError("the pyvrp engine has no span objective")  # pragma: no cover
        inst = self.inst
        int_caps = [self.int_cap(c) for c in caps]
        vts = [vt.replace(max_distance=int_caps[k]) for k, vt in enumerate(self.vehicle_types)]
        data = self.data.replace(
            vehicle_types=vts, clients=self.required if stop_drops == 0 else self.optional
        )
        first = inst.n_starts + 1
        initial = None
        if init is not None:
            trimmed = self.trim(self.to_compact(init), int_caps)
            initial = pyvrp.Solution(
                data, [pyvrp.Route(data, [c - first for c in r], k) for k, r in enumerate(trimmed) if r]
            )
        threshold = None if stop_drops is None else (stop_drops + 1) * self.penalty
        stop = _PyVrpStop(time.perf_counter() + time_s, iterations, threshold, patience_s)
        seed = (self.seed + 7919 * run_no) % 2**32
        required = stop_drops == 0
        if required not in self.neighbours:
            # They depend on the matrices and the clients only, not on the caps: computed once
            # per client kind, not at every run of the bisection (half of a short run's time).
            self.neighbours[required] = compute_neighbours(data)
        with warnings.catch_warnings():
            # Steps below the optimum are infeasible by design; PyVRP warns when its penalties
            # saturate on them.
            warnings.simplefilter("ignore", PenaltyBoundWarning)
            result = _pyvrp_search(
                data, stop, seed=seed, neighbours=self.neighbours[required], initial=initial
            )
        routes: list[list[int]] = [[] for _ in vts]
        for route in result.best.routes():
            routes[route.vehicle_type()] = [first + a.idx for a in route if a.is_client()]
        return self.to_nodes(routes)


# --------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------


def warm_share(visits: int) -> float:
    """The share of the limit a warm-started replan of ``visits`` visits may use."""
    return min(1.0, max(_WARM_MIN_SHARE, visits / _WARM_FULL_VISITS))


@dataclass(slots=True)
class _Driver:
    problem: RoutingProblem
    inst: _Instance
    options: RoutingOptions
    t0: float
    engine: _Engine | None = None
    history: list[tuple[float, float]] = field(default_factory=list)
    runs: int = 0
    overhead_s: float = 0.02
    lb: float = 0.0
    improved_at: float = 0.0
    record: _Plan | None = None
    limit_s: float = 0.0  # the time this call may use (0: the options' limit)
    patience: float = math.inf
    optimal: bool = False
    stopped: StopReason = "time"

    @property
    def deadline(self) -> float:
        # Leave a little for checking the result and building the answer.
        t = self.limit_s or self.options.time_limit_s
        return self.t0 + t - min(0.08, 0.04 * t)

    def remaining(self) -> float:
        return self.deadline - time.perf_counter()

    def stale(self) -> bool:
        """No improvement for the patience: time to stop."""
        return time.perf_counter() - self.improved_at > self.patience

    def key(self, plan: _Plan) -> tuple[int, float, float]:
        if self.options.objective == "minsum":
            return (-plan.served, plan.total, plan.max)
        return (-plan.served, plan.max, plan.total)

    def better(self, a: _Plan, b: _Plan | None) -> _Plan:
        return b if b is not None and self.key(b) < self.key(a) else a

    def improve(self, best: _Plan, found: _Plan | None) -> _Plan:
        """The better of ``best`` and ``found``; the history records the best of the call."""
        new = self.better(best, found)
        if new is not best:
            self.improved_at = time.perf_counter()
            self.note(new)
        return new

    def note(self, plan: _Plan) -> None:
        """Records ``plan`` in the history if it is the best of the call so far."""
        if self.record is None or self.key(plan) < self.key(self.record):
            self.record = plan
            self.history.append((time.perf_counter() - self.t0, plan.max))

    def at_bound(self, plan: _Plan) -> bool:
        """The plan serves every visit and meets the lower bound: min-max optimal."""
        return (
            self.options.objective == "minmax"
            and plan.served == len(self.inst.solvable)
            and plan.max <= self.lb * (1 + _CAP_RTOL)
        )

    def run(
        self,
        *,
        caps: Sequence[float],
        mode: RunMode,
        init: _Plan | None,
        time_s: float,
        stop_drops: int | None,
        patience_s: float = math.inf,
    ) -> _Plan | None:
        assert self.engine is not None
        budget = min(time_s, self.remaining() - self.overhead_s)
        if budget < 0.005:
            return None
        t = time.perf_counter()
        routes = self.engine.run(
            caps=caps,
            mode=mode,
            init=None if init is None else init.routes,
            time_s=budget,
            stop_drops=stop_drops,
            iterations=self.options.iterations,
            run_no=self.runs,
            patience_s=patience_s,
        )
        self.runs += 1
        elapsed = time.perf_counter() - t
        # Learn how much a run overshoots its solver time (model building, stopping).
        self.overhead_s = min(0.5, max(0.005, 0.5 * self.overhead_s + 0.5 * max(0.0, elapsed - budget)))
        return None if routes is None else _make_plan(self.problem, routes)

    def solve(self, warm: _Plan | None) -> _Plan:
        problem, inst, opts = self.problem, self.inst, self.options
        n_robots = problem.n_robots
        self.improved_at = time.perf_counter()
        self.patience = patience = opts.patience(warm is not None, len(inst.solvable))
        if warm is not None and math.isfinite(patience):
            self.limit_s = opts.time_limit_s * warm_share(len(inst.solvable))
        best = _Plan(tuple(() for _ in range(n_robots)), tuple(0.0 for _ in range(n_robots)), 0)
        best = self.improve(best, warm)
        if not inst.solvable:
            self.optimal, self.stopped = True, "nothing"
            return best
        paper = opts.objective == "minmax" and opts.minmax_search == "span"
        if opts.exact and not paper:
            exact = self.exact()
            if exact is not None:
                self.optimal, self.stopped = True, "optimal"
                return self.improve(best, exact)
        self.lb = _lower_bound(problem, inst, inst.solvable)
        if not paper and self.at_bound(best):
            self.optimal, self.stopped = True, "optimal"
            return best
        if opts.engine == "pyvrp":
            self.engine = _PyVrpEngine(inst, opts.seed)
        else:
            self.engine = _OrToolsEngine(inst)
        robot_caps = [float(c) for c in problem.capacities]
        total = self.remaining()

        if opts.objective == "minsum" or paper:
            mode: RunMode = "sum" if opts.objective == "minsum" else "paper"
            found = self.run(
                caps=robot_caps, mode=mode, init=warm, time_s=total, stop_drops=None, patience_s=patience
            )
            best = self.improve(best, found)
            self.stopped = "time" if self.remaining() < 0.05 else "patience"
            return best

        # Bisection on a common cap. First an upper bound: the missing visits inserted where
        # they raise the largest route least; if some do not fit, any plan serving every visit
        # it can; then (OR-Tools, without a warm start) a short span-cost search from it.
        if best.served < len(inst.solvable):
            best = self.improve(best, _insert_missing(problem, inst, best))
        rebalance_by = self.t0 + _REBALANCE_SHARE * opts.time_limit_s
        rebalanced = None if warm is None else _rebalance(problem, inst, best, deadline=rebalance_by)
        two_lines = warm is not None and self.idle_robot(warm)
        if rebalanced is not None and not two_lines:
            best = self.improve(best, rebalanced)
        if best.served < len(inst.solvable):
            found = self.run(
                caps=robot_caps,
                mode="sum",
                init=best,
                time_s=max(_COMPLETE_FRAC * total, 0.05),
                stop_drops=0,
            )
            best = self.improve(best, found)
        if warm is None and self.engine.name == "ortools":
            found = self.run(
                caps=robot_caps,
                mode="span",
                init=best,
                time_s=_FIRST_FRAC * total,
                stop_drops=None,
                patience_s=0.5 * patience,
            )
            best = self.improve(best, found)
        polish_s = _POLISH_FRAC * total
        step_s = max(0.04, _STEP_FRAC * total)
        if two_lines and rebalanced is not None:
            # Two searches, from the repaired warm start and from it rebalanced: each falls
            # into a basin of its own, and neither is reliably the better (measured on five
            # replans after a robot came back on cave, 1 s: from the rebalanced start alone
            # 2.8% to 29.5% above a cold 10 s solve, from the repaired one 3.3% to 31%, the
            # better of both halves 2.0% to 16%).
            first = self.bisect(
                best, robot_caps, step_s=step_s, reserve_s=0.5 * (self.remaining() + polish_s)
            )
            if self.optimal:
                return first
            self.improved_at, self.stopped = time.perf_counter(), "time"
            self.note(rebalanced)
            second = self.bisect(rebalanced, robot_caps, step_s=step_s, reserve_s=polish_s)
            best = self.better(first, second)
        else:
            best = self.bisect(best, robot_caps, step_s=step_s, reserve_s=polish_s)
        if self.optimal:
            return best
        # Polish: the least total cost under the best cap found.
        if self.remaining() > 0.02 and best.served > 0:
            found = self.run(
                caps=[min(c, self.engine.cap_above(best.max)) for c in robot_caps],
                mode="sum",
                init=best,
                time_s=self.remaining(),
                stop_drops=None,
                patience_s=0.5 * patience,
            )
            best = self.improve(best, found)
        if self.stopped == "patience" and self.remaining() < 0.05:
            self.stopped = "time"
        return best

    def exact(self) -> _Plan | None:
        """The optimum by the subset programme, if the problem is small enough for it."""
        problem, inst = self.problem, self.inst
        work = exact_work(len(inst.solvable), problem.n_robots)
        if work > _EXACT_MAX_WORK or work * _EXACT_S_PER_WORK > 0.5 * self.remaining():
            return None
        plan = solve_exact(
            problem.costs,
            problem.starts,
            inst.solvable,
            problem.capacities,
            objective=self.options.objective,
        )
        self.runs += 1
        return _make_plan(problem, plan.routes)

    def bisect(self, best: _Plan, robot_caps: Sequence[float], *, step_s: float, reserve_s: float) -> _Plan:
        """Lowers a cap on every route while a min-sum solve under it serves as many visits.

        The target gallops down from the incumbent (the step doubles after each success)
        and bisects between the incumbent and the lowest failed target after a failure.
        Failures are heuristic (the solver may just have needed longer), so once the bracket
        is closed it is reopened with steps twice as long, as time and patience allow.
        """
        n_solvable = len(self.inst.solvable)
        hi = best.max
        failed: float | None = None
        gap = _GAP0 if self.patience == math.inf else _GAP0_WARM
        # A replan in a hurry (with a patience) has no time for attempts from scratch: its
        # warm attempts get the whole step (measured on replans after events: median 1.000
        # of a cold 10 s solve instead of 1.009, sooner at the same patience).
        retry = _RETRY_COLD[self.options.engine] and self.patience == math.inf
        while True:
            if self.remaining() - reserve_s <= max(0.02, 0.25 * step_s):
                self.stopped = "time"
                break
            if self.at_bound(best):
                self.optimal, self.stopped = True, "optimal"
                break
            if self.stale():
                self.stopped = "patience"
                break
            target = hi * (1 - gap)
            if failed is not None:
                target = max(target, 0.5 * (failed + hi))
            target = max(target, self.lb)
            if hi - target <= _TOL * hi:
                if self.options.iterations is not None:
                    # Runs are bounded by iterations, not time: longer steps change nothing.
                    self.stopped = "iterations"
                    break
                # Closed at this step length: reopen with longer steps.
                step_s *= 2
                failed = None
                gap = _GAP_REOPEN
                continue
            caps = [min(c, target) for c in robot_caps]
            ok = False
            # Warm-started from the incumbent (cut back to fit); if that fails, once more from
            # scratch: the two fail on different instances, as measured.
            for init in (best, None) if retry else (best,):
                share = _WARM_STEP_SHARE if init is not None and retry else 1.0
                found = self.run(
                    caps=caps,
                    mode="sum",
                    init=init,
                    time_s=min(share * step_s, self.remaining() - reserve_s),
                    stop_drops=n_solvable - best.served,
                )
                ok = found is not None and found.served >= best.served
                ok = ok and found is not None and found.max <= target * (1 + _CAP_RTOL)
                if ok or self.remaining() - reserve_s < 0.25 * step_s or self.stale():
                    break
            if ok:
                best = self.improve(best, found)
                hi = best.max
                gap = min(_GAP_MAX, 2 * gap)
            else:
                failed = target
                gap = 0.5 * gap
                if self.patience < math.inf and found is not None:
                    # A replan in a hurry keeps what the failed step found, completed and
                    # rebalanced, when that beats the incumbent.
                    best = self.improve(best, self.salvage(found))
                    hi = best.max
                    if failed >= hi:
                        failed = None
        return best

    def idle_robot(self, warm: _Plan) -> bool:
        """Whether a robot that can serve some visit has none in the warm start."""
        return any(not route and self.inst.can[k].any() for k, route in enumerate(warm.routes))

    def salvage(self, found: _Plan) -> _Plan:
        """``found`` with the visits it leaves out inserted, then rebalanced."""
        plan = _insert_missing(self.problem, self.inst, found)
        by = min(self.deadline, time.perf_counter() + _REBALANCE_SHARE * self.options.time_limit_s)
        return _rebalance(self.problem, self.inst, plan, deadline=by)

    def finish(self, best: _Plan) -> RoutingSolution:
        inst, problem = self.inst, self.problem
        served = {v for r in best.routes for v in r}
        proven = self.optimal and self.stopped == "optimal"
        dropped = [
            Unserved(v, inst.dropped_reason(v, None if proven else self.options.time_limit_s))
            for v in inst.solvable
            if v not in served
        ]
        order = {v: i for i, v in enumerate(problem.visits)}
        unserved = sorted([*inst.unreachable, *dropped], key=lambda u: order[u.node])
        served_list = [v for v in inst.solvable if v in served]
        if proven and self.options.objective == "minmax":
            lb = best.max  # the optimum itself
        elif len(served_list) == len(inst.solvable) and self.lb > 0:
            lb = self.lb
        else:
            lb = _lower_bound(problem, inst, served_list)
        return RoutingSolution(
            routes=best.routes,
            route_costs=best.costs,
            unserved=tuple(unserved),
            objective=best.max,
            engine=self.options.engine,
            solve_ms=(time.perf_counter() - self.t0) * 1000.0,
            total_cost=best.total,
            lower_bound=min(lb, best.max),
            history=tuple(self.history),
            solver_runs=self.runs,
            optimal=self.optimal,
            stopped=self.stopped,
        )
