"""The CHORAL paper's parameters and published figures, as listed in ``../shared/maps/README.md``.

Only the numbers live here; :mod:`benchmarks.paper` runs the evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

from planners.team import CollisionModel, Platform, RobotSpec, Team


@dataclass(frozen=True, slots=True)
class PaperMap:
    """One of the paper's virtual maps with the parameters its code used there."""

    name: str
    resolution: float  # metres per pixel
    safety_distance: float  # metres
    d_half: float  # the collision logistic's d_0.5, metres
    #: The issue's target for roadmap + distances + costs, ms (median).
    stage_target_ms: float


MAPS: dict[str, PaperMap] = {
    m.name: m
    for m in (
        PaperMap("orchard", 0.025, 0.4, 0.25, 30.0),
        PaperMap("forest", 0.0333, 0.4, 0.25, 15.0),
        PaperMap("park", 0.1, 0.4, 0.25, 25.0),
        PaperMap("cave", 0.3, 0.6, 0.4, 150.0),
    )
}

# Parameters shared by the four virtual maps.
COLLISION_BETA = 10.0
SAFETY_WEIGHT = 3.0
AERIAL_SPEED = 1.0
GROUND_SPEED = 0.5
GROUND_RATES = {"default": 1e-5, "rough": 0.05}

#: Team key -> (label, number of aerial robots, number of ground robots).
TEAMS: dict[str, tuple[str, int, int]] = {"ga": ("G,A", 1, 1), "2g2a": ("2G,2A", 2, 2)}


#: Parameter sets: "readme", the paper's parameters as ``../shared/maps/README.md`` lists them
#: (per-map d_0.5, safety weight 3); "results", those recorded in every row of the paper's
#: raw results (``paper_results.csv``: d_0.5 = 0.1 m and cost_scaling 2 on every map).
PARAMETER_SETS = ("readme", "results")
_RESULTS_D_HALF = 0.1
_RESULTS_SAFETY_WEIGHT = 2.0


def collision_d_half(pmap: PaperMap, parameters: str = "readme") -> float:
    """The collision logistic's d_0.5 on ``pmap`` under a parameter set."""
    if parameters not in PARAMETER_SETS:
        raise ValueError(f"parameters must be one of {PARAMETER_SETS}, got {parameters!r}")
    return _RESULTS_D_HALF if parameters == "results" else pmap.d_half


def paper_team(key: str, pmap: PaperMap, parameters: str = "readme") -> Team:
    """The paper's team ``key`` ("ga" or "2g2a") on ``pmap`` under a parameter set."""
    _, n_aerial, n_ground = TEAMS[key]
    collision = CollisionModel(beta=COLLISION_BETA, d_half=collision_d_half(pmap, parameters))
    weight = _RESULTS_SAFETY_WEIGHT if parameters == "results" else SAFETY_WEIGHT
    aerial = [
        RobotSpec(f"uav{i + 1}", Platform.AERIAL, AERIAL_SPEED, {"default": 0.0}, collision)
        for i in range(n_aerial)
    ]
    ground = [
        RobotSpec(f"ugv{i + 1}", Platform.GROUND, GROUND_SPEED, dict(GROUND_RATES)) for i in range(n_ground)
    ]
    return Team(robots=(*aerial, *ground), safety_weight=weight, safety_scale="normalised")


#: Table I of the paper: map -> (tasks, build PRM ms, all-pairs distances ms, heterogeneous costs ms).
PAPER_TABLE_I: dict[str, tuple[int, float, float, float]] = {
    "orchard": (110, 2.4, 167.2, 95.2),
    "forest": (58, 2.6, 31.6, 28.6),
    "park": (94, 4.4, 118.4, 36.0),
    "cave": (266, 17.6, 3590.2, 873.2),
}

METRICS = ("distance_m", "time_s", "traversability_risk", "collision_risk")
METRIC_LABELS = {
    "distance_m": "distance m",
    "time_s": "time s",
    "traversability_risk": "traversability accident prob.",
    "collision_risk": "collision accident prob.",
}
#: Decimals the paper prints each metric with (its figures are compared at that precision).
METRIC_DECIMALS = {"distance_m": 0, "time_s": 0, "traversability_risk": 2, "collision_risk": 2}

#: The paper's printed Table II in its corrected layout: columns orchard, forest, park, cave,
#: each under the map it was measured on (the print has the orchard and forest columns swapped).
_ORDER = ("orchard", "forest", "park", "cave")
_ROWS: dict[tuple[str, str, str], tuple[float, float, float, float]] = {
    ("distance_m", "ga", "hom"): (86, 80, 148, 1542),
    ("distance_m", "ga", "het"): (116, 115, 233, 1989),
    ("distance_m", "2g2a", "hom"): (43, 45, 75, 696),
    ("distance_m", "2g2a", "het"): (63, 66, 120, 1195),
    ("time_s", "ga", "hom"): (172, 160, 295, 3083),
    ("time_s", "ga", "het"): (163, 115, 237, 2098),
    ("time_s", "2g2a", "hom"): (86, 90, 149, 1391),
    ("time_s", "2g2a", "het"): (75, 68, 126, 1195),
    ("traversability_risk", "ga", "hom"): (0.61, 0.16, 0.91, 1.00),
    ("traversability_risk", "ga", "het"): (0.00, 0.07, 0.11, 0.04),
    ("traversability_risk", "2g2a", "hom"): (0.40, 0.24, 0.68, 0.97),
    ("traversability_risk", "2g2a", "het"): (0.00, 0.10, 0.11, 0.01),
    ("collision_risk", "ga", "hom"): (0.67, 0.37, 0.45, 0.70),
    ("collision_risk", "ga", "het"): (0.29, 0.05, 0.12, 0.12),
    ("collision_risk", "2g2a", "hom"): (0.63, 0.24, 0.22, 0.64),
    ("collision_risk", "2g2a", "het"): (0.12, 0.02, 0.06, 0.09),
}

#: Table II of the paper: map -> team -> method -> metric -> worst case over the team.
PAPER_TABLE_II: dict[str, dict[str, dict[str, dict[str, float]]]] = {
    name: {
        team: {
            method: {metric: float(_ROWS[(metric, team, method)][col]) for metric in METRICS}
            for method in ("hom", "het")
        }
        for team in TEAMS
    }
    for col, name in enumerate(_ORDER)
}

#: The time budgets of the convergence table, seconds.
BUDGETS_S = (1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0)
#: The solver targets (issue 16): the default engine's gap to the long reference run after
#: this many seconds, in every map/team cell; and after the short budget, in at least
#: SOLVER_SHORT_CELLS of the eight cells.
SOLVER_TARGET_S = 10.0
SOLVER_TARGET_GAP = 0.02
SOLVER_SHORT_S = 1.0
SOLVER_SHORT_GAP = 0.05
SOLVER_SHORT_CELLS = 6


def reference_budget_s(time_limit_s: float) -> float:
    """The long reference run's budget: 6x the time limit up to 60 s, at least 3x (360 s at
    the paper's 120 s)."""
    return max(3.0 * time_limit_s, min(6.0 * time_limit_s, 60.0))


#: Path quality targets: median ratio and 95th percentile.
PATH_MEDIAN_TARGET = 1.0
PATH_P95_TARGET = 1.05
