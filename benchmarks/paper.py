"""``choral bench``: the CHORAL paper's evaluation on its own maps, beside its figures.

Four tables, all by default (``--tables`` picks some):

* **I**: per map, the number of targets and the wall time of each planning stage
  (roadmap, all-pairs distances, heterogeneous costs) of :func:`build_cost_model` for the
  (G,A) team, mean and standard deviation over ``--repeat`` runs after one warm-up run.
* **II**: per map and team, the worst case over the team (distance, time, traversability
  and collision accident probabilities) of homogeneous and heterogeneous plans solved for
  ``--time-limit`` seconds, and each plan's closest approach to an obstacle, beside the paper
  code's own plans (``paper_code_plans/``, :mod:`benchmarks.paper_plans`) scored by the same
  evaluator, and beside the paper's printed Table II (corrected layout).
* **convergence**: the min-max objective of the heterogeneous problem against the time
  budget, as the gap to a long reference run of the same problem (the best of one run of
  each engine with the cap bisection for :func:`reference_budget_s`, never stopping
  early), which is never one of the runs judged; and the time each run used (solves stop
  early once optimal or out of patience). (G,A): every engine configuration (the default,
  ``RoutingOptions().engine`` with the cap bisection; the other engine with it; OR-Tools
  with the paper's span cost and guided local search) at every budget, beside the paper's
  curve; (2G,2A): the default at every budget and the others at 10 s. The runs of one
  budget are interleaved, and all reuse the same cost matrices.
* **paths**: per map, the ratio of our shortest pair path lengths (the homogeneous
  model) to the paper code's (``distance_m`` of ``peer_matrices_<map>.npz``), targets
  matched by coordinates, at the same safety distance; and the ratio of the same pair paths
  (every leg a distance-only plan can take) to the shortest path on the 16-connected grid of
  the cells that keep the safety distance (``planners.grid_paths``), over every ordered pair
  of terminals: a shortest path scores at most 1.

Not by default: **replan** (:mod:`benchmarks.replan`) and **pareto** (:mod:`benchmarks.pareto`:
our (G,A) heterogeneous plans over the safety weight, their Pareto front against the paper
code's plan).

Then every target of the issue is checked and listed, and ``--json`` / ``--plot`` write
every figure and the convergence plot. Parameters are the paper's (``paper_data``); none
is tuned per map.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from planners.costs import Method
from planners.errors import PlanningError
from planners.grid import SemanticGrid
from planners.grid_paths import grid_paths
from planners.maps import load_map
from planners.planning import CostModel, build_cost_model, solve_plan
from planners.routing import RoutingOptions, RoutingProblem, solve_routing
from planners.targets import Target, TargetKind, TargetParams, find_targets

from . import paper_plans
from . import pareto as weight_sweep
from .machine import machine_info
from .options import DEFAULT_TABLES as DEFAULT_TABLES
from .options import MAP_NAMES as MAP_NAMES
from .options import TABLES as TABLES
from .options import TEAM_KEYS as TEAM_KEYS
from .paper_data import (
    BUDGETS_S,
    MAPS,
    METRIC_DECIMALS,
    METRIC_LABELS,
    METRICS,
    PAPER_TABLE_I,
    PAPER_TABLE_II,
    PATH_MEDIAN_TARGET,
    PATH_P95_TARGET,
    SOLVER_SHORT_CELLS,
    SOLVER_SHORT_GAP,
    SOLVER_SHORT_S,
    SOLVER_TARGET_GAP,
    SOLVER_TARGET_S,
    TEAMS,
    PaperMap,
    collision_d_half,
    paper_team,
    reference_budget_s,
)
from .pareto import SHOWN_DECIMALS

FloatArray = npt.NDArray[np.float64]

STAGES = ("roadmap", "distances", "costs")
METHODS = ("hom", "het")
#: The routing engine's default, the configuration the targets are about.
DEFAULT_ENGINE: Literal["ortools", "pyvrp"] = RoutingOptions().engine


@dataclass(frozen=True, slots=True)
class EngineConfig:
    key: str
    label: str
    engine: Literal["ortools", "pyvrp"]
    minmax_search: Literal["bisection", "span"]


def _label(engine: str, text: str) -> str:
    return f"{text} (default)" if engine == DEFAULT_ENGINE else text


ENGINES: tuple[EngineConfig, ...] = tuple(
    sorted(
        (
            EngineConfig("ortools", _label("ortools", "ortools, cap bisection"), "ortools", "bisection"),
            EngineConfig("pyvrp", _label("pyvrp", "pyvrp, cap bisection"), "pyvrp", "bisection"),
            EngineConfig("ortools-span", "ortools, span + GLS (paper's recipe)", "ortools", "span"),
        ),
        key=lambda c: c.key != DEFAULT_ENGINE,
    )
)
#: The engines whose long runs make the reference (the best of them).
REFERENCE_ENGINES = ("pyvrp", "ortools")


@dataclass(frozen=True, slots=True)
class BenchOptions:
    maps_dir: Path
    reference_dir: Path
    only: tuple[str, ...] = tuple(MAPS)
    tables: tuple[str, ...] = DEFAULT_TABLES
    teams: tuple[str, ...] = tuple(TEAMS)
    time_limit_s: float = 10.0
    repeat: int = 5
    json_path: Path | None = None
    plot_path: Path | None = None
    seed: int = 0
    parameters: str = "readme"


def run(args: argparse.Namespace) -> int:
    """Entry point of ``choral bench``."""
    maps_dir: Path = args.maps
    reference: Path = args.reference if args.reference is not None else maps_dir / ".." / ".." / "reference"
    opts = BenchOptions(
        maps_dir=maps_dir,
        reference_dir=reference,
        only=args.only,
        tables=args.tables,
        teams=args.teams,
        time_limit_s=args.time_limit,
        repeat=args.repeat,
        json_path=args.json,
        plot_path=args.plot,
        seed=args.seed,
        parameters=args.parameters,
    )
    run_bench(opts)
    return 0


# --------------------------------------------------------------------------------------
# Machine and statistics
# --------------------------------------------------------------------------------------


def _stats(values: Sequence[float]) -> dict[str, Any]:
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else 0.0,
        "median": statistics.median(values),
        "runs": list(values),
    }


def _progress(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _budget_key(b: float) -> str:
    return f"{b:g}"


def budgets_for(time_limit_s: float) -> tuple[float, ...]:
    """The convergence budgets up to the time limit, and the time limit itself."""
    return tuple(sorted({b for b in BUDGETS_S if b <= time_limit_s} | {time_limit_s}))


# --------------------------------------------------------------------------------------
# Per map
# --------------------------------------------------------------------------------------


def routing_problem(model: CostModel) -> RoutingProblem:
    """The routing problem :func:`solve_plan` solves for ``model`` (every served task)."""
    excluded = {u.id for u in model.unserved}
    visits = tuple(
        model.terminal_of_target[t.id]
        for t in model.targets
        if t.kind is TargetKind.TASK and t.id not in excluded and t.id in model.terminal_of_target
    )
    capacities = np.array([r.capacity for r in model.team.robots], dtype=np.float64)
    if model.method is Method.HOMOGENEOUS:
        capacities[:] = math.inf
    return RoutingProblem(
        costs=model.cost,
        starts=model.start_terminals,
        visits=visits,
        capacities=capacities,
        robot_names=tuple(r.name for r in model.team.robots),
    )


def path_ratios(model: CostModel, ref_xy: FloatArray, ref_dist: FloatArray, tol: float) -> dict[str, Any]:
    """Ratios of ``model``'s pair distances to ``ref_dist``, targets matched by coordinates."""
    ours: list[int] = []  # terminal index
    theirs: list[int] = []  # reference node
    unmatched = 0
    for t in model.targets:
        d = np.hypot(ref_xy[:, 0] - t.xy[0], ref_xy[:, 1] - t.xy[1])
        j = int(np.argmin(d))
        if d[j] > tol or t.id not in model.terminal_of_target:
            unmatched += 1
            continue
        ours.append(model.terminal_of_target[t.id])
        theirs.append(j)
    a = np.asarray(ours, dtype=np.intp)
    b = np.asarray(theirs, dtype=np.intp)
    mine = model.distance[0][np.ix_(a, a)]
    ref = ref_dist[np.ix_(b, b)]
    off = ~np.eye(len(a), dtype=bool)
    ok = off & np.isfinite(mine) & np.isfinite(ref) & (ref > 0)
    ratio = mine[ok] / ref[ok]
    moved = sum(1 for t in model.targets if t.inspect_xy is not None and t.inspect_xy != t.xy)
    out: dict[str, Any] = {
        "pairs": int(ratio.size),
        "unmatched_targets": unmatched,
        "ours_unconnected_pairs": int(np.count_nonzero(off & ~np.isfinite(mine))),
        "moved_inspection_points": moved,
    }
    if ratio.size:
        out.update(
            median=float(np.median(ratio)),
            p05=float(np.percentile(ratio, 5)),
            p95=float(np.percentile(ratio, 95)),
            min=float(ratio.min()),
            max=float(ratio.max()),
        )
    return out


#: The issue's goal for distance-only legs against the fine grid's shortest safe path.
LEG_MAX_TARGET = 1.02


def leg_ratios(model: CostModel) -> dict[str, Any]:
    """Our pair path lengths over the fine grid's shortest safe paths (:mod:`planners.grid_paths`),
    over every ordered pair of distinct terminals either one joins."""
    rm = model.roadmap
    pts = rm.terminals
    ref = grid_paths(model.grid, rm.params.safety_distance).lengths(pts, pts)
    ours = model.distance[0]
    off = ~np.eye(len(pts), dtype=bool)
    both = off & np.isfinite(ref) & np.isfinite(ours) & (ref > 0)
    ratio = ours[both] / ref[both]
    out: dict[str, Any] = {
        "pairs": int(ratio.size),
        "ours_only_pairs": int(np.count_nonzero(off & np.isfinite(ours) & ~np.isfinite(ref))),
        "grid_only_pairs": int(np.count_nonzero(off & ~np.isfinite(ours) & np.isfinite(ref))),
    }
    if ratio.size:
        out.update(
            median=float(np.median(ratio)),
            p95=float(np.percentile(ratio, 95)),
            max=float(ratio.max()),
            over_1=int(np.count_nonzero(ratio > 1.0 + 1e-6)),
        )
    return out


@dataclass(slots=True)
class MapRun:
    """Everything measured on one map."""

    pmap: PaperMap
    parameters: str = "readme"
    targets: int = 0
    find_targets_ms: float = 0.0
    timings: dict[str, list[float]] = field(default_factory=dict)
    path_ratio: dict[str, Any] | None = None
    leg_ratio: dict[str, Any] | None = None
    results: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    # team -> engine -> budget key -> objective (inf: a visit left out), and the seconds used
    objectives: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    used_s: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    # team -> reference engine -> objective of its long run
    reference: dict[str, dict[str, float]] = field(default_factory=dict)
    reference_s: float = 0.0
    lower_bound: dict[str, float] = field(default_factory=dict)
    reused: list[str] = field(default_factory=list)
    # team -> method -> the paper code's plan on our evaluator (its Table II cell and more)
    paper_code: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    pareto: weight_sweep.ParetoResult | None = None

    def best(self, team: str) -> float | None:
        """The reference objective: the best long reference run (none of the judged runs)."""
        finite = [v for v in self.reference.get(team, {}).values() if math.isfinite(v)]
        return min(finite) if finite else None

    def n_runs(self, team: str) -> int:
        return len(self.reference.get(team, {}))

    def gaps(self, team: str, engine: str) -> dict[str, float]:
        best = self.best(team)
        per = self.objectives.get(team, {}).get(engine, {})
        if best is None or best <= 0:
            return {}
        return {k: v / best - 1.0 for k, v in per.items()}


class MapBench:
    """Builds and caches the cost models of one map and runs the selected tables on it."""

    def __init__(self, pmap: PaperMap, path: Path, opts: BenchOptions) -> None:
        self.pmap = pmap
        self.opts = opts
        self.grid: SemanticGrid = load_map(path, resolution=pmap.resolution)
        t0 = time.perf_counter()
        self.target_list: tuple[Target, ...] = find_targets(
            self.grid, TargetParams(safety_distance=pmap.safety_distance)
        )
        self.out = MapRun(pmap=pmap, parameters=opts.parameters, targets=len(self.target_list))
        self.out.find_targets_ms = (time.perf_counter() - t0) * 1000.0
        self._models: dict[tuple[str, str], CostModel] = {}

    def model(self, team: str, method: str) -> CostModel:
        key = (team, method)
        if key not in self._models:
            self._models[key] = build_cost_model(
                self.grid,
                paper_team(team, self.pmap, self.opts.parameters),
                self.target_list,
                method=Method(method),
                safety_distance=self.pmap.safety_distance,
                seed=self.opts.seed,
            )
        return self._models[key]

    def table_i(self) -> None:
        runs: dict[str, list[float]] = {s: [] for s in (*STAGES, "total")}
        for i in range(self.opts.repeat + 1):  # the first run warms caches up and is not counted
            model = build_cost_model(
                self.grid,
                paper_team("ga", self.pmap, self.opts.parameters),
                self.target_list,
                method=Method.HETEROGENEOUS,
                safety_distance=self.pmap.safety_distance,
                seed=self.opts.seed,
            )
            if i == 0:
                continue
            for s in STAGES:
                runs[s].append(float(model.timings_ms.get(s, 0.0)))
            runs["total"].append(sum(float(model.timings_ms.get(s, 0.0)) for s in STAGES))
            self._models[("ga", "het")] = model
        self.out.timings = runs

    def paths(self) -> None:
        self.out.leg_ratio = leg_ratios(self.model("ga", "hom"))
        ref_path = self.opts.reference_dir / f"peer_matrices_{self.pmap.name}.npz"
        if not ref_path.exists():
            _progress(f"{self.pmap.name}: no path table, {ref_path} is absent")
            return
        with np.load(ref_path) as ref:
            xy = np.asarray(ref["tasks_xy"], dtype=np.float64)
            dist = np.asarray(ref["distance_m"], dtype=np.float64)
        self.out.path_ratio = path_ratios(self.model("ga", "hom"), xy, dist, 0.5 * self.pmap.resolution)

    def table_ii(self) -> None:
        for team in self.opts.teams:
            per: dict[str, dict[str, Any]] = {}
            for method in METHODS:
                model = self.model(team, method)
                plan = solve_plan(
                    model, time_limit_s=self.opts.time_limit_s, seed=self.opts.seed, engine=DEFAULT_ENGINE
                )
                w = plan.worst
                cell = paper_plans.our_cell(plan, self.grid)
                per[method] = {
                    "distance_m": w.distance_m,
                    "time_s": w.time_s,
                    "traversability_risk": w.traversability_risk,
                    "collision_risk": w.collision_risk,
                    "closest_m": cell.score.as_dict()["closest_m"],
                    "open_edge": cell.open_edge.as_dict(),
                    "objective": plan.objective,
                    "unserved": float(len(plan.unserved)),
                    "solve_ms": float(plan.timings_ms.get("solve", 0.0)),
                }
                _progress(
                    f"{self.pmap.name} {TEAMS[team][0]} {method}: worst time {w.time_s:.1f} s, "
                    f"trav {w.traversability_risk:.3f}, coll {w.collision_risk:.3f}, "
                    f"objective {plan.objective:.2f}"
                )
            self.out.results[team] = per
        self.paper_code()

    def paper_code(self) -> None:
        """The paper code's plans on this map, scored on our evaluator (Table II's middle column)."""
        folder = self.opts.reference_dir / paper_plans.PAPER_CODE_PLANS
        if not folder.is_dir():
            _progress(f"{self.pmap.name}: no paper code column, {folder} is absent")
            return
        teams = {t: paper_team(t, self.pmap, self.opts.parameters) for t in self.opts.teams}
        cells = paper_plans.paper_code_cells(
            folder, self.pmap.name, self.grid, teams=teams, safety_distance=self.pmap.safety_distance
        )
        if not cells:
            _progress(f"{self.pmap.name}: no paper code column, {folder} has no plan of these teams")
        self.out.paper_code = {t: {m: c.as_dict() for m, c in per.items()} for t, per in cells.items()}

    def pareto(self) -> None:
        """Our (G,A) Het plans over the safety weight, against the paper code's Het plan."""
        team = paper_team("ga", self.pmap, self.opts.parameters)
        safety = self.pmap.safety_distance
        at_weight = self.model("ga", "het")  # the paper's weight: the objective the others are costed by
        points = weight_sweep.sweep(
            self.grid,
            team,
            self.target_list,
            safety_distance=safety,
            time_limit_s=self.opts.time_limit_s,
            seed=self.opts.seed,
            extra_seeds=tuple(self.opts.seed + s for s in weight_sweep.EXTRA_SEEDS),
            reference=at_weight,
            progress=lambda msg: _progress(f"{self.pmap.name} pareto: {msg}"),
        )
        result = weight_sweep.ParetoResult(
            self.pmap.name, tuple(points), self.opts.time_limit_s, reference_weight=team.safety_weight
        )
        path = paper_plans.plan_paths(self.opts.reference_dir / paper_plans.PAPER_CODE_PLANS, self.pmap.name)
        if "het" not in path:
            _progress(f"{self.pmap.name}: pareto without the paper code's point, its het plan is absent")
        else:
            plan = paper_plans.load_plan_file(path["het"])
            score = paper_plans.score_plan_file(
                plan, self.grid, team, safety_distance=safety, source=str(path["het"])
            )
            routes = paper_plans.routes_in_team_order(
                plan, team, self.target_list, tolerance=0.5 * self.pmap.resolution
            )
            result = replace(
                result, reference=score, reference_objective=weight_sweep.route_objective(at_weight, routes)
            )
        self.out.pareto = result

    def _solve(
        self, team: str, cfg: EngineConfig, budget: float, *, patience_s: float | None = None
    ) -> tuple[float, float]:
        """The objective (inf if a visit is left out) and the seconds the solve used."""
        if (
            cfg.key == DEFAULT_ENGINE
            and patience_s is None
            and budget == self.opts.time_limit_s
            and team in self.out.results
        ):
            # Table II's heterogeneous solve is this very run (same matrices, options, budget).
            self.out.reused.append(f"{team}/{cfg.key}/{_budget_key(budget)}")
            het = self.out.results[team]["het"]
            return (het["objective"] if het["unserved"] == 0 else math.inf), het["solve_ms"] / 1000.0
        problem = routing_problem(self.model(team, "het"))
        options = RoutingOptions(
            time_limit_s=budget,
            engine=cfg.engine,
            minmax_search=cfg.minmax_search,
            seed=self.opts.seed,
            patience_s=patience_s,
        )
        sol = solve_routing(problem, options)
        if len(sol.unserved):
            _progress(f"{self.pmap.name} {team} {cfg.key} {budget:g} s left {len(sol.unserved)} unserved")
        lb = self.out.lower_bound.get(team, 0.0)
        self.out.lower_bound[team] = max(lb, sol.lower_bound)
        return (sol.objective if not sol.unserved else math.inf), sol.solve_ms / 1000.0

    def convergence(self) -> None:
        budgets = budgets_for(self.opts.time_limit_s)
        at = min(SOLVER_TARGET_S, self.opts.time_limit_s)
        by_key = {c.key: c for c in ENGINES}
        for team in self.opts.teams:
            label = TEAMS[team][0]
            objectives: dict[str, dict[str, float]] = {}
            used: dict[str, dict[str, float]] = {}
            # The runs of one budget are interleaved, engine after engine.
            for b in budgets:
                for cfg in ENGINES:
                    if team != "ga" and cfg.key != DEFAULT_ENGINE and b != at:
                        continue
                    obj, secs = self._solve(team, cfg, b)
                    objectives.setdefault(cfg.key, {})[_budget_key(b)] = obj
                    used.setdefault(cfg.key, {})[_budget_key(b)] = secs
                    _progress(f"{self.pmap.name} {label} {cfg.key} {b:g} s: {obj:.2f} in {secs:.2f} s")
            self.out.objectives[team] = objectives
            self.out.used_s[team] = used
            # The reference: long runs that never stop early, none of them judged.
            ref_s = reference_budget_s(self.opts.time_limit_s)
            self.out.reference_s = ref_s
            ref: dict[str, float] = {}
            for key in REFERENCE_ENGINES:
                ref[key], _ = self._solve(team, by_key[key], ref_s, patience_s=math.inf)
                _progress(f"{self.pmap.name} {label} reference {key} {ref_s:g} s: objective {ref[key]:.2f}")
            self.out.reference[team] = ref


# --------------------------------------------------------------------------------------
# Reference files
# --------------------------------------------------------------------------------------


def paper_curve(reference_dir: Path) -> dict[str, dict[float, float]]:
    """``paper_cost_vs_solver_time.csv``: map -> budget s -> the paper's total cost."""
    path = reference_dir / "paper_cost_vs_solver_time.csv"
    out: dict[str, dict[float, float]] = {}
    if not path.exists():
        return out
    lines = path.read_text().splitlines()
    head = [h.strip() for h in lines[0].split(",")]
    for line in lines[1:]:
        if not line.strip():
            continue
        row = dict(zip(head, (c.strip() for c in line.split(",")), strict=False))
        try:
            out.setdefault(row["map"].lower(), {})[float(row["vrp_time"])] = float(row["total_cost"])
        except (KeyError, ValueError):
            continue
    return out


def paper_gaps(curve: dict[float, float]) -> dict[float, float]:
    best = min(curve.values())
    return {b: c / best - 1.0 for b, c in curve.items()}


# --------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------


def format_table(head: Sequence[str], rows: Sequence[Sequence[str]], left: int = 1) -> str:
    """A pipe table; the first ``left`` columns are left-aligned, the rest right-aligned."""
    widths = [max(len(h), *(len(r[k]) for r in rows)) if rows else len(h) for k, h in enumerate(head)]

    def line(cells: Sequence[str]) -> str:
        parts = [
            c.ljust(w) if k < left else c.rjust(w) for k, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return "| " + " | ".join(parts) + " |"

    sep = (
        "|"
        + "|".join(("-" * (w + 2)) if k < left else ("-" * (w + 1) + ":") for k, w in enumerate(widths))
        + "|"
    )
    return "\n".join([line(head), sep, *(line(r) for r in rows)])


def _ms(x: float) -> str:
    return f"{x:.1f}"


def table_i_text(runs: Sequence[MapRun], machine: dict[str, Any], repeat: int) -> str:
    head = ["map", "targets"]
    for s in STAGES:
        head += [f"{s} ms", "paper"]
    head += ["total median ms", "target ms", "find targets ms"]
    rows = []
    for r in runs:
        if not r.timings:
            continue
        paper = PAPER_TABLE_I[r.pmap.name]
        row = [r.pmap.name, str(r.targets)]
        for k, s in enumerate(STAGES):
            st = _stats(r.timings[s])
            row += [f"{st['mean']:.1f} ± {st['std']:.1f}", _ms(paper[k + 1])]
        row += [
            _ms(statistics.median(r.timings["total"])),
            f"{r.pmap.stage_target_ms:g}",
            _ms(r.find_targets_ms),
        ]
        rows.append(row)
    title = (
        f"Table I: planning stages for the (G,A) team, heterogeneous, ms, mean ± std over {repeat} runs "
        f"after one warm-up run; paper = the paper's Table I\n"
        f"machine: {machine['cpu']}, {machine['cores']} cores ({machine['usable_cores']} usable), "
        f"{machine['platform']}, Python {machine['python']}, load average at start "
        f"{', '.join(str(x) for x in machine['load_average_at_start'])}"
    )
    return title + "\n" + format_table(head, rows)


def _fmt_metric(metric: str, v: float) -> str:
    return f"{v:.1f}" if METRIC_DECIMALS[metric] == 0 else f"{v:.3f}"


def _fmt_paper(metric: str, v: float) -> str:
    return f"{v:.{METRIC_DECIMALS[metric]}f}"


def _closest_cell(cell: dict[str, Any] | None, safety: float) -> str:
    if cell is None or cell.get("closest_m") is None:
        return "—"
    v = float(cell["closest_m"])
    return f"{v:.3f}" + (" !" if v < safety - 1e-9 else "")


def table_ii_text(runs: Sequence[MapRun], teams: Sequence[str], time_limit_s: float) -> str:
    present = [r for r in runs if r.results]
    with_code = any(r.paper_code for r in present)
    head = ["metric", "team", "method"]
    for r in present:
        head += [f"{r.pmap.name}", *(["paper code"] if with_code else []), "paper"]
    rows = []
    for metric in (*METRICS, "closest_m"):
        for team in teams:
            for method in METHODS:
                label = METRIC_LABELS.get(metric, "closest approach m")
                row = [label, TEAMS[team][0], method.capitalize()]
                for r in present:
                    ours = r.results.get(team, {}).get(method)
                    code = r.paper_code.get(team, {}).get(method)
                    if metric == "closest_m":
                        safety = r.pmap.safety_distance
                        row.append(_closest_cell(ours, safety))
                        row += [_closest_cell(code, safety)] if with_code else []
                        row.append("—")
                        continue
                    row.append("—" if ours is None else _fmt_metric(metric, ours[metric]))
                    if with_code:
                        row.append("—" if code is None else _fmt_metric(metric, code[metric]))
                    row.append(_fmt_paper(metric, PAPER_TABLE_II[r.pmap.name][team][method][metric]))
                rows.append(row)
    title = (
        f"Table II: worst case over the team, ours ({DEFAULT_ENGINE}, {time_limit_s:g} s limit) beside "
        + ("the paper code's own plans (60 s solve) scored on our evaluator, and " if with_code else "")
        + "the paper's printed table (120 s solve, its own evaluator; corrected layout); Hom = "
        "distance-only, Het = traversal-aware; closest approach: the least distance to an obstacle "
        "along the paths, '!' where it is under the map's safety distance"
    )
    notes = _open_edge_notes(present, teams)
    return title + "\n" + format_table(head, rows, left=3) + ("\n" + "\n".join(notes) if notes else "")


def _open_edge_notes(runs: Sequence[MapRun], teams: Sequence[str]) -> list[str]:
    """Cells whose figures change when the map's edge is not an obstacle (maps without a wall there)."""
    notes: list[str] = []
    for r in runs:
        for team in teams:
            for method in METHODS:
                sides = {
                    "ours": r.results.get(team, {}).get(method),
                    "paper code": r.paper_code.get(team, {}).get(method),
                }
                changed = [
                    f"{who} {METRIC_LABELS[m].split()[0]} {_fmt_metric(m, c[m])} -> "
                    f"{_fmt_metric(m, c['open_edge'][m])}"
                    for who, c in sides.items()
                    if c is not None and "open_edge" in c
                    for m in ("traversability_risk", "collision_risk")
                    if abs(c["open_edge"][m] - c[m]) >= 0.0005
                ]
                if changed:
                    notes.append(
                        f"  {r.pmap.name} {TEAMS[team][0]} {method.capitalize()}, the map's edge not counted "
                        f"as an obstacle: {'; '.join(changed)}"
                    )
    return notes


def _gap_cell(gaps: dict[str, float], used: dict[str, float], key: str) -> str:
    if key not in gaps:
        return "—"
    g = gaps[key]
    shown = "n/a" if not math.isfinite(g) else f"{100 * g:+.1f}%"
    return f"{shown} in {used[key]:.2f} s" if key in used else shown


def table_convergence_text(
    runs: Sequence[MapRun], curves: dict[str, dict[float, float]], time_limit_s: float
) -> str:
    budgets = budgets_for(time_limit_s)
    head = ["map", "team", "engine", *(f"{_budget_key(b)} s" for b in budgets), "reference", "LP bound"]
    rows = []
    ref_s = 0.0
    for r in runs:
        if not r.objectives:
            continue
        ref_s = r.reference_s
        for team, per_engine in r.objectives.items():
            best = r.best(team)
            for cfg in ENGINES:
                if cfg.key not in per_engine:
                    continue
                gaps = r.gaps(team, cfg.key)
                used = r.used_s.get(team, {}).get(cfg.key, {})
                cells = [_gap_cell(gaps, used, _budget_key(b)) for b in budgets]
                rows.append(
                    [
                        r.pmap.name,
                        TEAMS[team][0],
                        cfg.label,
                        *cells,
                        "—" if best is None else f"{best:.2f}",
                        f"{r.lower_bound[team]:.2f}" if team in r.lower_bound else "—",
                    ]
                )
        curve = curves.get(r.pmap.name)
        if curve:
            g = paper_gaps(curve)
            cells = [f"{100 * g[b]:+.1f}%" if b in g else "—" for b in budgets]
            rows.append(
                [
                    r.pmap.name,
                    "G,A",
                    "paper's curve (its own matrices)",
                    *cells,
                    f"{min(curve.values()):.0f}",
                    "—",
                ]
            )
    title = (
        "Solver convergence: min-max objective (longest route cost, s + weighted risk) of the heterogeneous "
        "problem against the time budget, as the gap to the reference (the best of long runs of "
        f"{' and '.join(REFERENCE_ENGINES)} with the cap bisection, {ref_s:g} s each, never stopping early, "
        "none of them a judged run), and the seconds each run used; the paper's curve is its total cost "
        "against its budget, as the gap to its best (up to 360 s)"
    )
    return title + "\n" + format_table(head, rows, left=3)


def table_paths_text(runs: Sequence[MapRun]) -> str:
    head = ["map", "safety m", "pairs", "median", "p05", "p95", "min", "max", "unmatched", "moved points"]
    rows = []
    for r in runs:
        p = r.path_ratio
        if p is None:
            continue
        vals = [f"{p[k]:.4f}" if k in p else "—" for k in ("median", "p05", "p95", "min", "max")]
        rows.append(
            [
                r.pmap.name,
                f"{r.pmap.safety_distance:g}",
                str(p["pairs"]),
                *vals,
                str(p["unmatched_targets"]),
                str(p["moved_inspection_points"]),
            ]
        )
    title = (
        "Path quality: our shortest pair path length / the paper code's distance_m, over ordered target "
        "pairs matched by coordinates, at the paper's safety distance ('moved points': targets whose "
        "inspection point was moved to keep the safety distance)"
    )
    return title + "\n" + format_table(head, rows) + "\n\n" + table_legs_text(runs)


def table_legs_text(runs: Sequence[MapRun]) -> str:
    head = ["map", "safety m", "pairs", "median", "p95", "max", "over 1", "joined by one only"]
    rows = []
    for r in runs:
        p = r.leg_ratio
        if p is None:
            continue
        vals = [f"{p[k]:.4f}" if k in p else "—" for k in ("median", "p95", "max")]
        one_only = p["ours_only_pairs"] + p["grid_only_pairs"]
        row = [r.pmap.name, f"{r.pmap.safety_distance:g}", str(p["pairs"]), *vals]
        rows.append([*row, str(p.get("over_1", 0)), str(one_only)])
    title = (
        "Leg length: our distance-only pair path / the shortest path on the 16-connected grid of the "
        "cells that keep the safety distance (at most 2.7% longer than the shortest), over every "
        f"ordered pair of terminals; goal: max <= {LEG_MAX_TARGET:g} ('over 1': pairs above 1 + 1e-6)"
    )
    return title + "\n" + format_table(head, rows)


# --------------------------------------------------------------------------------------
# Checks against the targets
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Check:
    target: str
    map: str
    holds: bool
    figure: str

    def as_dict(self) -> dict[str, Any]:
        return {"target": self.target, "map": self.map, "holds": self.holds, "figure": self.figure}


def checks_for(r: MapRun, teams: Sequence[str], time_limit_s: float) -> list[Check]:
    name = r.pmap.name
    out: list[Check] = []
    if r.timings:
        total = statistics.median(r.timings["total"])
        out.append(
            Check(
                "Table I: roadmap + distances + costs",
                name,
                total <= r.pmap.stage_target_ms,
                f"median {total:.1f} ms vs <= {r.pmap.stage_target_ms:g} ms",
            )
        )
    p = r.path_ratio
    if p is not None and "median" in p:
        out.append(
            Check(
                "Path quality: median ratio",
                name,
                p["median"] <= PATH_MEDIAN_TARGET,
                f"{p['median']:.4f} vs <= {PATH_MEDIAN_TARGET:g}",
            )
        )
        out.append(
            Check(
                "Path quality: p95 ratio",
                name,
                p["p95"] <= PATH_P95_TARGET,
                f"{p['p95']:.4f} vs <= {PATH_P95_TARGET:g}",
            )
        )
    legs = r.leg_ratio
    if legs is not None and "max" in legs:
        out.append(
            Check(
                "Leg length / fine-grid shortest: max",
                name,
                legs["max"] <= LEG_MAX_TARGET,
                f"{legs['max']:.4f} vs <= {LEG_MAX_TARGET:g}",
            )
        )
    for team in teams:
        res = r.results.get(team)
        if res is None:
            continue
        label = TEAMS[team][0]
        paper = PAPER_TABLE_II[name][team]["het"]
        for metric in ("time_s", "traversability_risk", "collision_risk"):
            ours = res["het"][metric]
            shown = round(ours, METRIC_DECIMALS[metric])
            out.append(
                Check(
                    f"Table II {label}: het {METRIC_LABELS[metric]} <= paper's het",
                    name,
                    shown <= paper[metric],
                    f"{_fmt_metric(metric, ours)} (at the paper's precision "
                    f"{_fmt_paper(metric, shown)}) vs {_fmt_paper(metric, paper[metric])}",
                )
            )
        out += _paper_code_checks(r, team)
        for metric in ("time_s", "traversability_risk", "collision_risk"):
            het, hom = res["het"][metric], res["hom"][metric]
            out.append(
                Check(
                    f"Table II {label}: het < hom on {METRIC_LABELS[metric]}",
                    name,
                    het < hom,
                    f"het {_fmt_metric(metric, het)} vs hom {_fmt_metric(metric, hom)}",
                )
            )
    if r.pareto is not None and r.pareto.reference is not None:
        out.append(_pareto_check(r.pareto))
    for team in r.objectives:
        gaps = r.gaps(team, DEFAULT_ENGINE)
        for at, target in ((SOLVER_TARGET_S, SOLVER_TARGET_GAP), (SOLVER_SHORT_S, SOLVER_SHORT_GAP)):
            key = _budget_key(at)
            if key not in gaps:
                continue
            g = gaps[key]
            used = r.used_s.get(team, {}).get(DEFAULT_ENGINE, {}).get(key, math.nan)
            out.append(
                Check(
                    f"Solver {TEAMS[team][0]}: within {100 * target:g}% of the reference after "
                    f"{at:g} s ({DEFAULT_ENGINE})",
                    name,
                    g <= target,
                    f"gap {100 * g:+.2f}% in {used:.2f} s (reference {r.best(team) or math.nan:.2f}, "
                    f"the best of {r.n_runs(team)} runs of {r.reference_s:g} s)",
                )
            )
    return out


def _paper_code_checks(r: MapRun, team: str) -> list[Check]:
    """Our Het plan against the paper code's on one evaluator, and the safety distance kept."""
    label = TEAMS[team][0]
    res = r.results[team]
    out: list[Check] = []
    code = r.paper_code.get(team, {}).get("het")
    if code is not None:
        metrics = ("time_s", "traversability_risk", "collision_risk")
        for metric, decimals in zip(metrics, SHOWN_DECIMALS, strict=True):
            ours, theirs = res["het"][metric], code[metric]
            figure = f"{ours:.{decimals + 2}f} vs {theirs:.{decimals + 2}f} (compared at {10**-decimals:g})"
            out.append(
                Check(
                    f"Table II {label}: het {METRIC_LABELS[metric]} <= the paper code's het, one evaluator",
                    r.pmap.name,
                    round(ours, decimals) <= round(theirs, decimals),
                    figure,
                )
            )
    for method in METHODS:
        closest = res[method].get("closest_m")
        if closest is None:
            continue
        out.append(
            Check(
                f"Table II {label}: {method} keeps the safety distance",
                r.pmap.name,
                closest >= r.pmap.safety_distance - 1e-9,
                f"closest approach {closest:.3f} m vs {r.pmap.safety_distance:g} m",
            )
        )
    return out


def _pareto_check(result: weight_sweep.ParetoResult) -> Check:
    """Whether our plans at the paper's safety weight dominate the paper code's, seed by seed."""
    at_weight = [i for i, p in enumerate(result.points) if p.safety_weight == result.reference_weight]
    dominating = [i for i in result.dominating() if i in at_weight]
    seeds = ", ".join(str(result.points[i].seed) for i in dominating) or "none"
    return Check(
        f"Pareto G,A: het at the paper's weight {result.reference_weight:g} dominates the paper code's",
        result.map,
        len(dominating) == len(at_weight) > 0,
        f"{len(dominating)} of {len(at_weight)} seeds do ({seeds}), at the precision shown",
    )


def solver_summary(runs: Sequence[MapRun]) -> list[Check]:
    """The issue's cell counts: within the target gap after 10 s in every map/team cell, and
    within the short gap after 1 s in at least SOLVER_SHORT_CELLS of them."""
    out: list[Check] = []
    for at, target, need in (
        (SOLVER_TARGET_S, SOLVER_TARGET_GAP, None),
        (SOLVER_SHORT_S, SOLVER_SHORT_GAP, SOLVER_SHORT_CELLS),
    ):
        key = _budget_key(at)
        gaps = [g[key] for r in runs for team in r.objectives if key in (g := r.gaps(team, DEFAULT_ENGINE))]
        if not gaps:
            continue
        ok = sum(g <= target for g in gaps)
        want = len(gaps) if need is None else min(need, len(gaps))
        out.append(
            Check(
                f"Solver: within {100 * target:g}% of the reference after {at:g} s ({DEFAULT_ENGINE}), "
                f"in {'every' if need is None else f'at least {need} of the'} map/team cells",
                "all",
                ok >= want,
                f"{ok} of {len(gaps)} cells",
            )
        )
    return out


def checks_text(checks: Sequence[Check]) -> str:
    rows = [[c.target, c.map, "holds" if c.holds else "NOT MET", c.figure] for c in checks]
    n_ok = sum(c.holds for c in checks)
    return f"Targets: {n_ok} of {len(checks)} hold\n" + format_table(
        ["target", "map", "status", "figure"], rows, left=4
    )


# --------------------------------------------------------------------------------------
# JSON and plot
# --------------------------------------------------------------------------------------


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def map_json(r: MapRun, curves: dict[str, dict[float, float]]) -> dict[str, Any]:
    doc: dict[str, Any] = {"targets": r.targets, "find_targets_ms": r.find_targets_ms}
    doc["parameters"] = {
        "resolution": r.pmap.resolution,
        "safety_distance": r.pmap.safety_distance,
        "d_half": collision_d_half(r.pmap, r.parameters),
        "set": r.parameters,
    }
    if r.timings:
        doc["timings_ms"] = {s: _stats(v) for s, v in r.timings.items()}
    if r.path_ratio is not None:
        doc["path_ratio"] = r.path_ratio
    if r.leg_ratio is not None:
        doc["leg_ratio"] = r.leg_ratio
    if r.results:
        doc["results"] = r.results
    if r.objectives:
        gaps = r.gaps("ga", DEFAULT_ENGINE)
        doc["convergence"] = {k: _finite(v) for k, v in gaps.items()}
        doc["convergence_engines"] = {
            team: {
                eng: {
                    "objective": {k: _finite(v) for k, v in per.items()},
                    "gap": {k: _finite(v) for k, v in r.gaps(team, eng).items()},
                }
                for eng, per in per_engine.items()
            }
            for team, per_engine in r.objectives.items()
        }
        doc["used_s"] = r.used_s
        doc["reference_objective"] = {team: r.best(team) for team in r.objectives}
        doc["reference_runs"] = {
            team: {eng: _finite(v) for eng, v in per.items()} for team, per in r.reference.items()
        }
        doc["reference_s"] = r.reference_s
        doc["lower_bound"] = dict(r.lower_bound)
        doc["reused_table_ii_solves"] = list(r.reused)
        if r.pmap.name in curves:
            doc["paper_convergence"] = {_budget_key(b): g for b, g in paper_gaps(curves[r.pmap.name]).items()}
    if r.paper_code:
        doc["paper_code"] = r.paper_code
    doc["paper"] = {
        "timings_ms": dict(zip(STAGES, PAPER_TABLE_I[r.pmap.name][1:], strict=True)),
        "results": PAPER_TABLE_II[r.pmap.name],
    }
    return doc


def write_plot(path: Path, runs: Sequence[MapRun], curves: dict[str, dict[float, float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in runs if r.objectives]
    if not shown:
        return
    cols = min(2, len(shown))
    rows_n = math.ceil(len(shown) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(6 * cols, 4 * rows_n), squeeze=False)
    for ax, r in zip(axes.flat, shown, strict=False):
        for cfg in ENGINES:
            gaps = r.gaps("ga", cfg.key)
            pts = sorted((float(k), 100 * v) for k, v in gaps.items() if math.isfinite(v))
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=cfg.label)
        curve = curves.get(r.pmap.name)
        if curve:
            g = sorted(paper_gaps(curve).items())
            ax.plot([b for b, _ in g], [100 * v for _, v in g], "k--", marker="x", label="paper's curve")
        ax.set_xscale("log")
        ax.set_xlabel("time budget, s")
        ax.set_ylabel("gap to the reference, %")
        ax.set_title(f"{r.pmap.name}, (G,A), heterogeneous")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(shown) :]:
        ax.set_visible(False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------


def _resolve_maps(opts: BenchOptions) -> list[tuple[PaperMap, Path]]:
    if not opts.maps_dir.is_dir():
        raise PlanningError(
            f"the paper's maps folder {opts.maps_dir} is absent (resolved: {opts.maps_dir.resolve()}); "
            "pass --maps DIR with the folder holding orchard.pgm, forest.pgm, park.pgm and cave.pgm"
        )
    found: list[tuple[PaperMap, Path]] = []
    for name in opts.only:
        path = opts.maps_dir / f"{name}.pgm"
        if path.exists():
            found.append((MAPS[name], path))
        else:
            _progress(f"{name}: skipped, {path} is absent")
    if not found:
        raise PlanningError(f"none of the maps {', '.join(opts.only)} is in {opts.maps_dir}")
    return found


def pareto_plot_path(plot_path: Path) -> Path:
    """Where the Pareto plot goes: beside ``--plot``'s, ``NAME-pareto.png``."""
    return plot_path.with_name(f"{plot_path.stem}-pareto{plot_path.suffix or '.png'}")


def estimated_solver_s(opts: BenchOptions, n_maps: int) -> float:
    per_map = 0.0
    if "II" in opts.tables:
        per_map += len(opts.teams) * len(METHODS) * opts.time_limit_s
    if "pareto" in opts.tables:
        per_map += (len(weight_sweep.WEIGHTS) + len(weight_sweep.EXTRA_SEEDS)) * opts.time_limit_s
    if "convergence" in opts.tables:
        budgets = budgets_for(opts.time_limit_s)
        at = min(SOLVER_TARGET_S, opts.time_limit_s)
        for team in opts.teams:
            per_map += sum(budgets) + (len(ENGINES) - 1) * (sum(budgets) if team == "ga" else at)
            per_map += len(REFERENCE_ENGINES) * reference_budget_s(opts.time_limit_s)
            if "II" in opts.tables:
                per_map -= opts.time_limit_s
    return per_map * n_maps


def run_bench(opts: BenchOptions, emit: Callable[[str], None] = print) -> dict[str, Any]:
    """Runs the selected tables, prints them with ``emit`` and returns the JSON document."""
    maps = _resolve_maps(opts)
    machine = machine_info()
    est = estimated_solver_s(opts, len(maps))
    _progress(
        f"maps {', '.join(m.name for m, _ in maps)}; tables {', '.join(opts.tables)}; "
        f"solver time about {est / 60:.1f} min"
    )
    t_start = time.perf_counter()
    runs: list[MapRun] = []
    for pmap, path in maps:
        bench = MapBench(pmap, path, opts)
        _progress(f"{pmap.name}: {bench.out.targets} targets")
        if "I" in opts.tables:
            bench.table_i()
            _progress(
                f"{pmap.name}: Table I, median total {statistics.median(bench.out.timings['total']):.1f} ms"
            )
        if "paths" in opts.tables:
            bench.paths()
        if "II" in opts.tables:
            bench.table_ii()
        if "convergence" in opts.tables:
            bench.convergence()
        if "pareto" in opts.tables:
            bench.pareto()
        runs.append(bench.out)
    curves = paper_curve(opts.reference_dir)

    sections: list[str] = []
    if "I" in opts.tables:
        sections.append(table_i_text(runs, machine, opts.repeat))
    if "II" in opts.tables:
        sections.append(table_ii_text(runs, opts.teams, opts.time_limit_s))
    if "convergence" in opts.tables:
        sections.append(table_convergence_text(runs, curves, opts.time_limit_s))
    if "paths" in opts.tables:
        sections.append(table_paths_text(runs))
    replans: dict[str, Any] = {}
    if "replan" in opts.tables:
        from . import replan

        for pmap, _ in maps:
            if pmap.name in replan.REPLAN_MAPS:
                _progress(f"{pmap.name}: replanning after {replan.EVENT_COUNT} events")
                replans[pmap.name] = replan.run_map(
                    pmap.name,
                    opts.maps_dir,
                    events=replan.EVENT_COUNT,
                    cold_s=10.0,
                    replan_s=1.0,
                    seed=opts.seed,
                )
        sections.append(
            replan.table_text(replans) if replans else "Replanning: runs on park and cave (--only)"
        )
    fronts = [r.pareto for r in runs if r.pareto is not None]
    if fronts:
        cpu = f"{machine['cpu']}, {machine['cores']} cores"
        sections.append(weight_sweep.table_text(fronts, machine=cpu))
    checks = [c for r in runs for c in checks_for(r, opts.teams, opts.time_limit_s)]
    checks += solver_summary(runs)
    sections.append(checks_text(checks))
    emit("\n\n".join(sections))

    doc: dict[str, Any] = {
        "machine": machine,
        "settings": {
            "tables": list(opts.tables),
            "teams": list(opts.teams),
            "time_limit_s": opts.time_limit_s,
            "repeat": opts.repeat,
            "seed": opts.seed,
            "parameters": opts.parameters,
            "budgets_s": list(budgets_for(opts.time_limit_s)),
            "engines": {c.key: c.label for c in ENGINES},
            "default_engine": DEFAULT_ENGINE,
            "wall_s": time.perf_counter() - t_start,
        },
        "maps": {r.pmap.name: map_json(r, curves) for r in runs},
        "checks": [c.as_dict() for c in checks],
    }
    if replans:
        doc["replan"] = replans
    if fronts:
        doc["pareto"] = {f.map: f.as_dict() for f in fronts}
    if opts.json_path is not None:
        opts.json_path.parent.mkdir(parents=True, exist_ok=True)
        opts.json_path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        _progress(f"wrote {opts.json_path}")
    if opts.plot_path is not None and "convergence" in opts.tables:
        write_plot(opts.plot_path, runs, curves)
        _progress(f"wrote {opts.plot_path}")
    if opts.plot_path is not None and fronts:
        pareto_png = pareto_plot_path(opts.plot_path)
        weight_sweep.write_plot(pareto_png, fronts)
        _progress(f"wrote {pareto_png}")
    return doc
