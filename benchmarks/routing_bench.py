"""The routing engines by measurement: first plans and warm replans, separately.

Problems: the heterogeneous routing problem of each paper map with the (G,A) and (2G,2A)
teams, of park and cave with a three-robot team (one drone, two ground robots), and of
the built-in orchard scenario (30 targets, its own team), all from :func:`build_cost_model`.

* **First plans**: every engine configuration, cold, at each budget of ``--first`` (the
  daemon's first plan has 2 s by default): the default (``RoutingOptions()``, PyVRP with
  the cap bisection), OR-Tools with the same bisection, and OR-Tools with the paper's span
  cost and guided local search (the baseline). Per problem the objective as a ratio to
  the default's at the same budget, and the seconds used; medians over the problems.
* **Warm replans**: on the three-robot problems and the orchard scenario, ``--events``
  events after a first plan (robots have done 20-60% of their routes and start where they
  are): a robot lost, a target added (missing from the warm start), a target removed
  (still in it), and an area blocked (one robot's arcs around a target made 60% dearer,
  the cost change a block causes, emulated on the matrices). Each configuration solves
  warm-started from the routes left with ``--replan`` seconds (the daemon's replan
  limit) and stops early by its patience; judged against a cold solve of the same
  situation with 10x that budget that never stops early (default engine), as a ratio,
  and by the seconds it used: medians and 90th percentiles.

Runs that are compared are interleaved (configuration after configuration on the same
problem), and every table names the machine and its load average.

    python -m benchmarks.routing_bench [--maps ../shared/maps/paper] [--first 1,2] [--replan 1]
                                       [--events 8] [--only first,replan] [--seed 0] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine_line
from benchmarks.paper import routing_problem
from benchmarks.paper_data import MAPS, paper_team
from planners.costs import Method
from planners.maps import load_map
from planners.planning import build_cost_model
from planners.routing import RoutingOptions, RoutingProblem, solve_routing
from planners.scenarios import scenario
from planners.targets import TargetParams, find_targets
from planners.team import Team


@dataclass(frozen=True, slots=True)
class Config:
    name: str
    options: dict[str, Any]


DEFAULT = RoutingOptions().engine
CONFIGS = (
    Config(f"{DEFAULT} bisection (default)", {}),
    Config(
        f"{'ortools' if DEFAULT == 'pyvrp' else 'pyvrp'} bisection",
        {"engine": "ortools" if DEFAULT == "pyvrp" else "pyvrp"},
    ),
    Config("ortools span+GLS (paper)", {"engine": "ortools", "minmax_search": "span"}),
)
KINDS = ("robot lost", "target added", "target removed", "area blocked")


def _load() -> float:
    return os.getloadavg()[0]


def problems(maps_dir: Path) -> dict[str, RoutingProblem]:
    out: dict[str, RoutingProblem] = {}
    for name, pm in MAPS.items():
        path = maps_dir / f"{name}.pgm"
        if not path.exists():
            print(f"{name}: skipped, {path} is absent", file=sys.stderr)
            continue
        grid = load_map(path, resolution=pm.resolution)
        targets = find_targets(grid, TargetParams(safety_distance=pm.safety_distance))
        teams: dict[str, Team] = {key: paper_team(key, pm) for key in ("ga", "2g2a")}
        if name in ("park", "cave"):
            four = teams["2g2a"]
            teams["a2g"] = Team(
                robots=(four.robots[0], four.robots[2], four.robots[3]),
                safety_weight=four.safety_weight,
                safety_scale=four.safety_scale,
            )
        for key, team in teams.items():
            model = build_cost_model(
                grid, team, targets, method=Method.HETEROGENEOUS, safety_distance=pm.safety_distance
            )
            out[f"{name} {key}"] = routing_problem(model)
    sc = scenario("orchard")
    targets = find_targets(sc.grid, TargetParams(safety_distance=sc.safety_distance))
    model = build_cost_model(
        sc.grid, sc.team, targets, method=Method.HETEROGENEOUS, safety_distance=sc.safety_distance
    )
    out["scenario orchard"] = routing_problem(model)
    return out


def event(
    problem: RoutingProblem, routes: Sequence[Sequence[int]], kind: str, rng: np.random.Generator
) -> tuple[RoutingProblem, list[list[int]]]:
    """The situation after ``kind`` happened mid-mission, and the warm start (routes left)."""
    k_all = problem.n_robots
    starts: list[int] = []
    left: list[list[int]] = []
    for k in range(k_all):
        r = list(routes[k])
        done = int(rng.uniform(0.2, 0.6) * len(r))
        starts.append(r[done - 1] if done > 0 else problem.starts[k])
        left.append(r[done:])
    costs = problem.costs.copy()
    visits = [v for r in left for v in r]
    robots = list(range(k_all))
    warm = [list(r) for r in left]
    if kind == "robot lost":
        robots.remove(int(rng.integers(k_all)))
        warm = [warm[k] for k in robots]
    elif kind == "target added":
        v = int(rng.choice(visits))
        warm = [[x for x in r if x != v] for r in warm]
    elif kind == "target removed":
        visits.remove(int(rng.choice(visits)))
    else:
        k = int(rng.integers(k_all))
        w = int(rng.choice(visits))
        for u in np.argsort(costs[k, w])[:4]:
            costs[k, u, :] *= 1.6
            costs[k, :, u] *= 1.6
        np.fill_diagonal(costs[k], 0.0)
    situation = RoutingProblem(
        costs[robots], tuple(starts[k] for k in robots), tuple(visits), problem.capacities[robots]
    )
    return situation, warm


def _solve(
    problem: RoutingProblem, config: Config, budget: float, seed: int, warm: list[list[int]] | None = None
) -> dict[str, Any]:
    opts = RoutingOptions(time_limit_s=budget, seed=seed, **config.options)
    t = time.perf_counter()
    sol = solve_routing(problem, opts, warm_start=warm)
    wall = time.perf_counter() - t
    obj = sol.objective if not sol.unserved else math.inf
    return {"objective": obj, "used_s": wall, "stopped": sol.stopped, "load": _load()}


def _median(xs: Sequence[float]) -> float:
    return statistics.median(xs) if xs else math.nan


def _p90(xs: Sequence[float]) -> float:
    return sorted(xs)[min(len(xs) - 1, int(0.9 * len(xs)))] if xs else math.nan


def first_plans(probs: dict[str, RoutingProblem], budgets: Sequence[float], seed: int) -> dict[str, Any]:
    runs: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}  # budget -> problem -> config
    for b in budgets:
        for name, problem in probs.items():
            for cfg in CONFIGS:
                r = _solve(problem, cfg, b, seed)
                runs.setdefault(f"{b:g}", {}).setdefault(name, {})[cfg.name] = r
                print(
                    f"first {b:g} s {name} {cfg.name}: {r['objective']:.2f} in {r['used_s']:.2f} s",
                    file=sys.stderr,
                )
    return runs


def first_table(runs: dict[str, Any]) -> str:
    lines = [
        "First plans: objective / the default's at the same budget (median over problems, the best and the "
        "worst; 'better': problems where it beats the default), seconds used (median), load average (median)"
    ]
    head = (
        f"{'budget':>6} | {'configuration':<28} | {'ratio med':>9} | {'ratio min':>9} | {'ratio max':>9} | "
        f"{'better':>6} | {'used s':>6} | {'load':>5}"
    )
    lines += [head, "-" * len(head)]
    for b, per in runs.items():
        for cfg in CONFIGS:
            ratios = [p[cfg.name]["objective"] / p[CONFIGS[0].name]["objective"] for p in per.values()]
            used = [p[cfg.name]["used_s"] for p in per.values()]
            load = [p[cfg.name]["load"] for p in per.values()]
            better = f"{sum(r < 1.0 for r in ratios)}/{len(ratios)}"
            lines.append(
                f"{b:>6} | {cfg.name:<28} | {_median(ratios):9.4f} | {min(ratios):9.4f} | "
                f"{max(ratios):9.4f} | {better:>6} | {_median(used):6.2f} | {_median(load):5.2f}"
            )
    return "\n".join(lines)


def replans(
    probs: dict[str, RoutingProblem], budget: float, n_events: int, seed: int, first_s: float
) -> dict[str, Any]:
    names = [n for n in probs if n.endswith("a2g") or n.startswith("scenario")]
    out: dict[str, list[dict[str, Any]]] = {}
    for name in names:
        problem = probs[name]
        first = solve_routing(problem, RoutingOptions(time_limit_s=first_s, seed=seed))
        rng = np.random.default_rng(seed)
        for i in range(n_events):
            kind = KINDS[i % len(KINDS)]
            situation, warm = event(problem, first.routes, kind, rng)
            ref = _solve(situation, Config("reference", {"patience_s": math.inf}), 10 * budget, seed)
            row: dict[str, Any] = {"kind": kind, "reference": ref["objective"]}
            for cfg in CONFIGS:
                r = _solve(situation, cfg, budget, seed, warm)
                r["ratio"] = r["objective"] / ref["objective"]
                row[cfg.name] = r
                print(
                    f"replan {name} {kind} {cfg.name}: x{r['ratio']:.4f} in {r['used_s']:.3f} s "
                    f"({r['stopped']})",
                    file=sys.stderr,
                )
            out.setdefault(name, []).append(row)
    return out


def replan_table(runs: dict[str, Any], budget: float) -> str:
    lines = [
        f"Warm replans ({budget:g} s limit): objective / a cold {10 * budget:g} s solve of the same "
        "situation (median, p90), milliseconds used (median, p90), load average (median)"
    ]
    head = (
        f"{'problem':<18} | {'configuration':<28} | {'ratio med':>9} | {'ratio p90':>9} | "
        f"{'ms med':>6} | {'ms p90':>6} | {'load':>5}"
    )
    lines += [head, "-" * len(head)]
    every: dict[str, list[dict[str, Any]]] = {}
    for name, rows in [*runs.items(), ("all", [])]:
        for cfg in CONFIGS:
            rs = [row[cfg.name] for row in rows] if name != "all" else every[cfg.name]
            if name != "all":
                every.setdefault(cfg.name, []).extend(rs)
            ratios = [r["ratio"] for r in rs]
            ms = [1000 * r["used_s"] for r in rs]
            lines.append(
                f"{name:<18} | {cfg.name:<28} | {_median(ratios):9.4f} | {_p90(ratios):9.4f} | "
                f"{_median(ms):6.0f} | {_p90(ms):6.0f} | {_median([r['load'] for r in rs]):5.2f}"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--maps", type=Path, default=Path("../shared/maps/paper"))
    ap.add_argument("--first", default="1,2", help="first-plan budgets, s, comma-separated")
    ap.add_argument("--replan", type=float, default=1.0, help="replan budget, s (the daemon's)")
    ap.add_argument("--events", type=int, default=8, help="events per replan problem")
    ap.add_argument("--only", default="first,replan", help="first, replan or both")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    parts = {p.strip() for p in args.only.split(",")}
    probs = problems(args.maps)
    doc: dict[str, Any] = {"machine": machine_line(("numpy", "scipy", "ortools", "pyvrp"))}
    print(f"machine: {doc['machine']}")
    if "first" in parts:
        doc["first"] = first_plans(probs, [float(x) for x in args.first.split(",")], args.seed)
        print(first_table(doc["first"]))
    if "replan" in parts:
        doc["replan"] = replans(probs, args.replan, args.events, args.seed, first_s=2.0)
        print(replan_table(doc["replan"], args.replan))
    print(f"load average at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
