"""The Pareto front of our heterogeneous plans over the safety weight, against another plan's point.

:func:`sweep` plans the (G,A) team on one map at each safety weight (the rest of the team as
the paper has it), scores every plan on our evaluator (:func:`benchmarks.paper_plans.score_plan`)
and :func:`pareto_front` keeps the plans no other one beats in every figure (worst time,
traversability and collision accident probabilities over the team, all minimised).
Every plan's routes are also costed by the objective at the paper's safety weight
(:func:`route_objective`), the paper code's plan too: the plan the solver returns at that
weight should cost the least there, and a plan that dominates the paper code's but costs
more shows that the weight, not the solver, makes the trade. :func:`table_text` prints them
beside the paper code's plan and says which of ours dominate it; :func:`write_plot` draws the
three projections.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from planners.costs import Method
from planners.grid import SemanticGrid
from planners.planning import CostModel, build_cost_model, solve_plan
from planners.targets import Target
from planners.team import Team

from .paper_plans import PlanScore, score_plan

#: The figures a front is over, all minimised (``PlanScore.figures``).
OBJECTIVES = ("time_s", "traversability_risk", "collision_risk")
#: The safety weights swept (the paper's is 3), geometric from 0.5 to 100, and 0 (time only).
WEIGHTS = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 15.0, 30.0, 100.0)
#: The plot's probability axes are logarithmic above this.
PROBABILITY_LINTHRESH = 1e-4
#: More seeds solved at the paper's weight.
EXTRA_SEEDS = (1, 2)

Point = tuple[float, ...]


#: Decimals each figure is shown with; the verdict against the reference plan is at this precision.
SHOWN_DECIMALS = (1, 3, 3)


def shown(figures: Sequence[float]) -> Point:
    """``figures`` (time, traversability, collision) rounded as the tables show them."""
    return tuple(round(x, d) for x, d in zip(figures, SHOWN_DECIMALS, strict=True))


def dominates(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether ``a`` is at least as good as ``b`` in every figure and better in one (minimising)."""
    return all(x <= y for x, y in zip(a, b, strict=True)) and any(x < y for x, y in zip(a, b, strict=True))


def weakly_dominates(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether ``a`` is at least as good as ``b`` in every figure."""
    return all(x <= y for x, y in zip(a, b, strict=True))


def pareto_front(points: Sequence[Sequence[float]]) -> list[int]:
    """Indices of the points no other point dominates, in their order; of equal points, the first."""
    front: list[int] = []
    for i, p in enumerate(points):
        beaten = any(dominates(q, p) for q in points)
        repeated = any(tuple(points[j]) == tuple(p) for j in front)
        if not beaten and not repeated:
            front.append(i)
    return front


@dataclass(frozen=True, slots=True)
class SweepPoint:
    """One safety weight's plan on our evaluator."""

    safety_weight: float
    score: PlanScore
    objective: float
    unserved: int
    solve_s: float
    #: The routes' min-max objective at the reference safety weight (the paper's).
    reference_objective: float = math.nan
    seed: int = 0

    @property
    def figures(self) -> Point:
        return self.score.figures()

    def as_dict(self) -> dict[str, Any]:
        return {
            "safety_weight": self.safety_weight,
            "seed": self.seed,
            **self.score.as_dict(),
            "objective": self.objective,
            "objective_at_reference_weight": _finite(self.reference_objective),
            "unserved": self.unserved,
            "solve_s": self.solve_s,
        }


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def route_objective(model: CostModel, orders: Sequence[Sequence[int]]) -> float:
    """The min-max objective of routes given as target ids per robot (the team's order) on
    ``model``'s costs: the largest route cost, each robot from its start through its targets.

    Targets the model has no terminal for are passed by; ``inf`` if an arc is impossible.
    """
    if len(orders) != len(model.team.robots):
        raise ValueError(f"expected {len(model.team.robots)} routes, got {len(orders)}")
    worst = 0.0
    for k, order in enumerate(orders):
        stops = [
            model.start_terminals[k],
            *(model.terminal_of_target[t] for t in order if t in model.terminal_of_target),
        ]
        cost = float(sum(model.cost[k, a, b] for a, b in itertools.pairwise(stops)))
        worst = max(worst, cost)
    return worst


def sweep(
    grid: SemanticGrid,
    team: Team,
    targets: Sequence[Target],
    *,
    safety_distance: float,
    weights: Sequence[float] = WEIGHTS,
    time_limit_s: float = 10.0,
    seed: int = 0,
    extra_seeds: Sequence[int] = (),
    reference: CostModel | None = None,
    progress: Callable[[str], None] = lambda _: None,
) -> list[SweepPoint]:
    """Our heterogeneous plan of ``team`` at each safety weight, scored on our evaluator, and
    its routes costed on ``reference`` (the cost model at the reference weight) if given.

    ``extra_seeds``: more solves at the team's own weight (the reference), one per seed, to
    show how far apart the time-limited solves of one problem land.
    """
    runs = [(w, seed) for w in weights] + [(team.safety_weight, s) for s in extra_seeds]
    runs.sort(key=lambda run: run[0])
    models: dict[float, CostModel] = {}
    out: list[SweepPoint] = []
    for w, run_seed in runs:
        if w not in models:
            models[w] = cost_model_at(
                grid, team, targets, safety_weight=w, safety_distance=safety_distance, seed=seed
            )
        plan = solve_plan(models[w], time_limit_s=time_limit_s, seed=run_seed)
        at_reference = (
            math.nan if reference is None else route_objective(reference, [r.targets for r in plan.robots])
        )
        solve_s = plan.timings_ms.get("solve", math.nan) / 1000.0
        score = score_plan(plan, grid)
        point = SweepPoint(
            w,
            score,
            plan.objective,
            unserved=len(plan.unserved),
            solve_s=solve_s,
            reference_objective=at_reference,
            seed=run_seed,
        )
        out.append(point)
        t, trav, coll = point.figures
        progress(f"safety weight {w:g} seed {run_seed}: time {t:.1f} s, trav {trav:.3f}, coll {coll:.3f}")
    return out


def cost_model_at(
    grid: SemanticGrid,
    team: Team,
    targets: Sequence[Target],
    *,
    safety_weight: float,
    safety_distance: float,
    seed: int = 0,
) -> CostModel:
    """The heterogeneous cost model of ``team`` with its safety weight replaced."""
    return build_cost_model(
        grid,
        replace(team, safety_weight=safety_weight),
        targets,
        method=Method.HETEROGENEOUS,
        safety_distance=safety_distance,
        seed=seed,
    )


@dataclass(frozen=True, slots=True)
class ParetoResult:
    """A sweep on one map, and the plan it is held against (None where its file is absent)."""

    map: str
    points: tuple[SweepPoint, ...]
    time_limit_s: float
    reference: PlanScore | None = None
    reference_label: str = "paper code"
    #: The reference plan's safety weight, and its routes' objective on our costs at that weight.
    reference_weight: float = 3.0
    reference_objective: float = math.nan

    def front(self) -> list[int]:
        return pareto_front([p.figures for p in self.points])

    def reference_figures(self) -> Point | None:
        if self.reference is None:
            return None
        return self.reference.figures()

    def dominating(self) -> list[int]:
        """Indices of our plans at least as good as the reference plan in every figure, as shown."""
        ref = self.reference_figures()
        if ref is None:
            return []
        return [i for i, p in enumerate(self.points) if weakly_dominates(shown(p.figures), shown(ref))]

    def reference_on_front(self) -> bool | None:
        """Whether none of our plans dominates the reference plan (None without one)."""
        ref = self.reference_figures()
        if ref is None:
            return None
        return not any(dominates(p.figures, ref) for p in self.points)

    def as_dict(self) -> dict[str, Any]:
        front = set(self.front())
        return {
            "objectives": list(OBJECTIVES),
            "time_limit_s": self.time_limit_s,
            "points": [{**p.as_dict(), "on_front": i in front} for i, p in enumerate(self.points)],
            "reference": None if self.reference is None else self.reference.as_dict(),
            "reference_label": self.reference_label,
            "reference_weight": self.reference_weight,
            "reference_objective_at_its_weight": _finite(self.reference_objective),
            "dominating_reference": [
                {"safety_weight": self.points[i].safety_weight, "seed": self.points[i].seed}
                for i in self.dominating()
            ],
            "reference_undominated": self.reference_on_front(),
        }


def _verdict(figures: Point, ref: Point | None) -> str:
    if ref is None:
        return "—"
    ours, theirs = shown(figures), shown(ref)
    if weakly_dominates(ours, theirs):
        return "dominates"
    worse = [name for name, x, y in zip(("time", "trav", "coll"), ours, theirs, strict=True) if x > y]
    return "worse in " + ", ".join(worse)


def _objective_cell(x: float) -> str:
    return "—" if math.isnan(x) else "inf" if math.isinf(x) else f"{x:.1f}"


def table_text(results: Sequence[ParetoResult], *, machine: str = "") -> str:
    from .paper import format_table

    weight = results[0].reference_weight if results else math.nan
    head = ["map", "plan", "safety weight", "seed", "time s", "trav P", "coll P", "closest m"]
    head += ["front", "vs paper code", f"objective at weight {weight:g}"]
    rows: list[list[str]] = []
    for r in results:
        front = set(r.front())
        ref = r.reference_figures()
        for i, p in enumerate(r.points):
            t, trav, coll = p.figures
            rows.append(
                [
                    r.map,
                    "ours",
                    f"{p.safety_weight:g}",
                    str(p.seed),
                    f"{t:.1f}",
                    f"{trav:.4f}",
                    f"{coll:.3f}",
                    f"{p.score.closest_m:.3f}",
                    "yes" if i in front else "",
                    _verdict(p.figures, ref),
                    _objective_cell(p.reference_objective),
                ]
            )
        if r.reference is not None and ref is not None:
            rows.append(
                [
                    r.map,
                    r.reference_label,
                    f"{r.reference_weight:g}",
                    "—",
                    f"{ref[0]:.1f}",
                    f"{ref[1]:.4f}",
                    f"{ref[2]:.3f}",
                    f"{r.reference.closest_m:.3f}",
                    "yes" if r.reference_on_front() else "",
                    "",
                    _objective_cell(r.reference_objective),
                ]
            )
    limit = results[0].time_limit_s if results else math.nan
    where = f" on {machine}" if machine else ""
    title = (
        "Pareto front over the safety weight: our (G,A) heterogeneous plans (each solved for "
        f"{limit:g} s{where}, shared with other work) on our evaluator, worst over the team, beside the "
        "paper code's plan (60 s); 'front': no plan of the map beats it in every figure; 'vs paper code' "
        "at the precision shown (0.1 s, 0.001); the last column costs each plan's routes with our objective "
        f"at the paper's weight {weight:g} (the least is what that weight asks for; the extra seeds show how "
        "far apart time-limited solves of that one problem land)"
    )
    return title + "\n" + format_table(head, rows, left=2)


def _point_label(p: SweepPoint, points: Sequence[SweepPoint]) -> str:
    """The safety weight, and the seed where the weight was solved more than once."""
    repeated = sum(q.safety_weight == p.safety_weight for q in points) > 1
    return f"{p.safety_weight:g} (seed {p.seed})" if repeated else f"{p.safety_weight:g}"


def write_plot(path: Path, results: Sequence[ParetoResult]) -> None:
    """One row of three projections per map: time against each risk, and the risks together."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in results if r.points]
    if not shown:
        return
    pairs = ((0, 1), (0, 2), (1, 2))
    labels = ("worst time, s", "worst traversability P", "worst collision P")
    fig, axes = plt.subplots(len(shown), 3, figsize=(15, 4.2 * len(shown)), squeeze=False)
    for row, r in zip(axes, shown, strict=True):
        front = set(r.front())
        ref = r.reference_figures()
        for ax, (a, b) in zip(row, pairs, strict=True):
            for i, p in enumerate(r.points):
                f = p.figures
                ax.plot(f[a], f[b], "o", color="C0" if i in front else "0.6")
                ax.annotate(
                    _point_label(p, r.points),
                    (f[a], f[b]),
                    fontsize=7,
                    xytext=(3, 3),
                    textcoords="offset points",
                )
            if ref is not None:
                ax.plot(ref[a], ref[b], "*", color="C3", markersize=14, label="paper code (weight 3)")
            ax.plot([], [], "o", color="C0", label="ours, on the front (safety weight)")
            ax.plot([], [], "o", color="0.6", label="ours, dominated")
            ax.set_xlabel(labels[a])
            ax.set_ylabel(labels[b])
            # probabilities on a log scale (linear near 0): a plan that never touches rough
            # ground (1e-3) stands apart from one that crosses a little of it (1e-2)
            if a > 0:
                ax.set_xscale("symlog", linthresh=PROBABILITY_LINTHRESH)
            ax.set_yscale("symlog", linthresh=PROBABILITY_LINTHRESH)
            ax.grid(True, alpha=0.3)
        row[0].set_title(f"{r.map}, (G,A): our plans over the safety weight ({r.time_limit_s:g} s solves)")
        row[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
