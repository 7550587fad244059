"""Small routing problems solved exactly: a subset dynamic programme per robot, combined.

For robot ``k`` and every subset ``S`` of the visits, Held-Karp gives the cost of the
cheapest open path from the robot's start through ``S`` (``inf`` where an arc is impossible
or the path breaks the robot's capacity). Combining the robots over disjoint subsets,
``g_k(M) = min over S within M of max(path_k(S), g_{k-1}(M - S))``, gives the min-max
optimum over every split; a second pass with sums in place of maxima, every robot capped at
that optimum, picks the least total cost among the optimal plans (the tie-breaker). When no
split serves every visit, the plans serving the most visits are compared.

The work grows as ``2**n * n**2`` per robot for the paths and ``3**n`` per robot for the
combination (``n`` visits); :func:`exact_work` tells the caller what a problem costs before
it asks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# Relative slack when comparing a path cost with a capacity.
_RTOL = 1e-9
# 3**16 pairs would not fit in memory anyway.
_MAX_VISITS = 16


@dataclass(frozen=True, slots=True)
class ExactPlan:
    """The optimum: per robot, visits in order (node ids), and each route's cost."""

    routes: tuple[tuple[int, ...], ...]
    costs: tuple[float, ...]


def exact_work(n_visits: int, n_robots: int) -> int:
    """Array elements the programme touches, a proxy for its time (about 10 ns each)."""
    return int(n_robots * ((1 << n_visits) * n_visits * n_visits + 3**n_visits))


@lru_cache(maxsize=4)
def _pairs(n: int) -> tuple[IntArray, IntArray, IntArray]:
    """Every (set, subset) pair of ``n`` bits, grouped by set in increasing order: sets,
    subsets, and where each set's group starts (``3**n`` pairs, built bit by bit)."""
    sets = np.zeros(1, dtype=np.int64)
    subs = np.zeros(1, dtype=np.int64)
    starts = np.zeros(1, dtype=np.int64)
    sizes = np.ones(1, dtype=np.int64)
    for i in range(n):
        bit = np.int64(1 << i)
        # Sets with the new bit follow those without it; the group of S | bit holds the
        # subsets of S, then the same with the bit.
        group = np.repeat(np.arange(len(starts)), sizes)
        local = np.arange(len(sets)) - starts[group]
        first = len(sets) + 2 * starts[group] + local
        second = first + sizes[group]
        total = 3 * len(sets)
        new_sets = np.empty(total, dtype=np.int64)
        new_subs = np.empty(total, dtype=np.int64)
        new_sets[: len(sets)] = sets
        new_subs[: len(sets)] = subs
        new_sets[first] = sets | bit
        new_subs[first] = subs
        new_sets[second] = sets | bit
        new_subs[second] = subs | bit
        starts = np.concatenate([starts, len(sets) + 2 * starts])
        sizes = np.concatenate([sizes, 2 * sizes])
        sets, subs = new_sets, new_subs
    for a in (sets, subs, starts):
        a.setflags(write=False)
    return sets, subs, starts


def _paths(cost: FloatArray, start: int, visits: Sequence[int], cap: float) -> tuple[FloatArray, FloatArray]:
    """Held-Karp: ``dp[S, j]``, the cheapest path from ``start`` through ``S`` ending at ``j``,
    and ``best[S]``, its minimum over ``j`` (``inf`` over the capacity; ``best[0] = 0``)."""
    n = len(visits)
    size = 1 << n
    sub = cost[np.ix_(visits, visits)]
    dp = np.full((size, n), np.inf)
    bits = 1 << np.arange(n, dtype=np.int64)
    dp[bits, np.arange(n)] = cost[start, list(visits)]
    masks = np.arange(size, dtype=np.int64)
    popcount = np.zeros(size, dtype=np.int64)
    for i in range(n):
        popcount += (masks >> i) & 1
    has = ((masks[:, None] >> np.arange(n)) & 1).astype(bool)  # has[S, j]: j in S
    for p in range(2, n + 1):
        layer = masks[popcount == p]
        # prev[S, j] = S without j; arriving at j from i costs dp[prev, i] + sub[i, j].
        prev = layer[:, None] ^ bits[None, :]
        cand = dp[prev] + sub.T[None, :, :]  # [S, j, i]
        val = cand.min(axis=2)
        val[~has[layer]] = np.inf
        dp[layer] = val
    best = dp.min(axis=1)
    best[0] = 0.0
    best[best > cap * (1 + _RTOL)] = np.inf
    return dp, best


def _order(dp: FloatArray, sub_cost: FloatArray, mask: int) -> list[int]:
    """The visit order (indices) of the cheapest path through ``mask``, by backtracking."""
    n = dp.shape[1]
    if mask == 0:
        return []
    j = int(np.argmin(dp[mask]))
    out = [j]
    while mask != 1 << j:
        rest = mask ^ (1 << j)
        members = [i for i in range(n) if rest >> i & 1]
        i = min(members, key=lambda i: dp[rest, i] + sub_cost[i, j])
        out.append(i)
        mask, j = rest, i
    return out[::-1]


def _combine(prev: FloatArray, path: FloatArray, *, use_max: bool, full_only: bool) -> FloatArray:
    """``g[M] = min over S within M of op(path[S], prev[M - S])``, op max or sum."""
    size = len(path)
    n = size.bit_length() - 1
    full = size - 1
    if full_only:
        subs = np.arange(size, dtype=np.int64)
        vals = np.maximum(path, prev[full ^ subs]) if use_max else path + prev[full ^ subs]
        out = np.full(size, np.inf)
        out[full] = vals.min()
        return out
    sets, subs, starts = _pairs(n)
    other = prev[sets ^ subs]
    vals = np.maximum(path[subs], other) if use_max else path[subs] + other
    return np.minimum.reduceat(vals, starts)


def _layers(paths: Sequence[FloatArray], *, use_max: bool) -> tuple[list[FloatArray], IntArray]:
    """Robot by robot, the best value of every set over the first robots, and the sets that
    serve the most visits with a finite value (the full set when it can be served)."""
    full = len(paths[0]) - 1
    g = [paths[0]]
    for k in range(1, len(paths)):
        g.append(_combine(g[-1], paths[k], use_max=use_max, full_only=k == len(paths) - 1))
    if math.isfinite(g[-1][full]):
        return g, np.array([full], dtype=np.int64)
    if len(paths) > 1:
        g[-1] = _combine(g[-2], paths[-1], use_max=use_max, full_only=False)
    finite = np.flatnonzero(np.isfinite(g[-1]))
    count = np.array([bin(int(m)).count("1") for m in finite])
    return g, finite[count == count.max()]


def solve_exact(
    costs: FloatArray,
    starts: Sequence[int],
    visits: Sequence[int],
    capacities: Sequence[float] | FloatArray,
    *,
    objective: Literal["minmax", "minsum"] = "minmax",
) -> ExactPlan:
    """The plan serving the most visits, then with the least largest route cost, then with
    the least total cost (``minsum``: the least total cost), of robots ``k`` paying
    ``costs[k, i, j]`` from ``starts[k]`` within ``capacities[k]``."""
    n_robots = len(starts)
    n = len(visits)
    if n > _MAX_VISITS:
        raise ValueError(f"solve_exact takes at most {_MAX_VISITS} visits, got {n}")
    if n == 0:
        return ExactPlan(tuple(() for _ in range(n_robots)), tuple(0.0 for _ in range(n_robots)))
    tables = [_paths(costs[k], starts[k], visits, float(capacities[k])) for k in range(n_robots)]
    paths = [best for _, best in tables]
    size = 1 << n

    capped = paths
    if objective == "minmax":
        g, target_sets = _layers(paths, use_max=True)
        optimum = float(g[-1][target_sets].min())
        target_sets = target_sets[g[-1][target_sets] <= optimum]
        # Then the least total among plans whose every route costs at most the optimum.
        capped = [np.where(p <= optimum, p, np.inf) for p in paths]
    h, served_sets = _layers(capped, use_max=False)
    if objective == "minsum":
        target_sets = served_sets
    mask = int(target_sets[np.argmin(h[-1][target_sets])])

    # Backtrack: which set each robot serves, then its order.
    sets: list[int] = [0] * n_robots
    every = np.arange(size, dtype=np.int64)
    for k in range(n_robots - 1, 0, -1):
        subs = every[(every & mask) == every]
        vals = capped[k][subs] + h[k - 1][mask ^ subs]
        s = int(subs[int(np.argmin(vals))])
        sets[k] = s
        mask ^= s
    sets[0] = mask
    routes: list[tuple[int, ...]] = []
    route_costs: list[float] = []
    for k in range(n_robots):
        dp, _ = tables[k]
        order = _order(dp, costs[k][np.ix_(visits, visits)], sets[k])
        routes.append(tuple(int(visits[i]) for i in order))
        route_costs.append(float(paths[k][sets[k]]))
    return ExactPlan(tuple(routes), tuple(route_costs))
