"""Table II against the paper code's own plans: the corrected printed table, plan files read through
the schema, their scoring on our evaluator, and the Pareto front over the safety weight."""

from __future__ import annotations

import json
import math
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import given, settings

from benchmarks.paper_data import MAPS, METRIC_LABELS, PAPER_TABLE_II, TEAMS, paper_team
from benchmarks.paper_plans import (
    PAPER_CODE_PLANS,
    PlanFileError,
    closest_approach,
    load_plan_file,
    open_edge,
    paper_code_cells,
    routes_in_team_order,
    score_plan,
    score_plan_file,
)
from benchmarks.pareto import dominates, pareto_front, route_objective, weakly_dominates
from choral_daemon.cli import main
from choral_daemon.plan_report import plan_document
from planners.costs import Method
from planners.grid import SemanticGrid
from planners.maps import load_map
from planners.planning import Plan, build_cost_model, solve_plan
from planners.targets import TargetParams, find_targets

from .conftest import REFERENCE, SHARED, grid_from_rows, paper_map
from .test_bench import MAPS as TINY_MAPS
from .test_bench import shared as shared  # the tiny maps' folder, a fixture
from .test_bench import tables

PAPER_CODE = REFERENCE / PAPER_CODE_PLANS
SAFETY = 0.4


# --------------------------------------------------------------------------------------
# The corrected printed table
# --------------------------------------------------------------------------------------


def _readme_table_ii() -> dict[tuple[str, str, str, str], float]:
    """(map, team, method, metric) -> value, from the table in ``../shared/maps/README.md``."""
    path = SHARED / "maps" / "README.md"
    if not path.exists():
        pytest.skip(f"the paper's maps are not here ({path} is absent)")
    metric_of = {label: key for key, label in METRIC_LABELS.items()}
    team_of = {label: key for key, (label, _, _) in TEAMS.items()}
    head: list[str] = []
    out: dict[tuple[str, str, str, str], float] = {}
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[:3] == ["metric", "team", "method"]:
            head = cells[3:]
        elif head and len(cells) == 3 + len(head) and cells[0] in metric_of:
            for name, value in zip(head, cells[3:], strict=True):
                out[(name, team_of[cells[1]], cells[2].lower(), metric_of[cells[0]])] = float(value)
    return out


@pytest.mark.paper
def test_printed_table_ii_is_the_corrected_one_in_the_maps_readme() -> None:
    readme = _readme_table_ii()
    assert {k[0] for k in readme} == set(MAPS)
    for (name, team, method, metric), value in readme.items():
        assert PAPER_TABLE_II[name][team][method][metric] == value, (name, team, method, metric)


def _paper_code_plan(name: str, method: str) -> Path:
    path = PAPER_CODE / f"{name}_{method}.plan.json"
    if not path.exists():
        pytest.skip(f"the paper code's plans are not here ({path} is absent)")
    return path


@pytest.mark.paper
@pytest.mark.parametrize("method", ["het", "hom"])
@pytest.mark.parametrize("name", ["orchard", "forest"])
def test_printed_distances_stand_under_the_map_the_paper_code_ran_on(name: str, method: str) -> None:
    """The paper code's plan on a map covers, to the printed digit, the distance and time printed
    under that map's name (the figures that do not depend on how risk is evaluated)."""
    plan = load_plan_file(_paper_code_plan(name, method))
    printed = PAPER_TABLE_II[name][plan.team_key()][method]
    assert round(max(r.distance_m for r in plan.robots)) == printed["distance_m"]
    assert round(max(r.time_s for r in plan.robots)) == printed["time_s"]


# --------------------------------------------------------------------------------------
# Plan files
# --------------------------------------------------------------------------------------


@pytest.fixture
def field_with_rough() -> SemanticGrid:
    """12 x 8 m at 0.25 m: walls around, a pillar, a strip of rough ground and four targets."""
    rows = ["#" * 48]
    for r in range(30):
        row = ["."] * 48
        row[0] = row[-1] = "#"
        if 12 <= r < 18:
            row[20:24] = ["#"] * 4
        row[30:33] = ["~"] * 3
        rows.append("".join(row))
    rows.append("#" * 48)
    for r, c in ((4, 6), (25, 8), (6, 40), (24, 42), (2, 44)):
        rows[r] = rows[r][:c] + "T" + rows[r][c + 1 :]
    return grid_from_rows(rows, resolution=0.25, depot=(1.125, 1.125), source="field_with_rough")


def _our_plan(grid: SemanticGrid, method: str = "het") -> tuple[Plan, object]:
    team = paper_team("ga", MAPS["park"])
    targets = find_targets(grid, TargetParams(safety_distance=SAFETY))
    model = build_cost_model(grid, team, targets, method=Method(method), safety_distance=SAFETY)
    return solve_plan(model, time_limit_s=0.5, seed=0), model


def _write(path: Path, doc: object) -> Path:
    path.write_text(json.dumps(doc))
    return path


def test_our_plan_file_loads_and_scores_as_the_plan_itself(
    field_with_rough: SemanticGrid, tmp_path: Path
) -> None:
    plan, _ = _our_plan(field_with_rough)
    doc = plan_document(plan, field_with_rough)
    loaded = load_plan_file(_write(tmp_path / "plan.json", doc))
    assert [r.name for r in loaded.robots] == [r.robot.name for r in plan.robots]
    assert [r.targets for r in loaded.robots] == [r.targets for r in plan.robots]
    assert loaded.team_key() == "ga"
    team = paper_team("ga", MAPS["park"])
    from_file = score_plan_file(loaded, field_with_rough, team, safety_distance=SAFETY)
    direct = score_plan(plan, field_with_rough)
    for a, b in zip(from_file.robots, direct.robots, strict=True):
        assert a.name == b.name
        # the file rounds coordinates to 0.1 mm
        assert a.metrics.distance_m == pytest.approx(b.metrics.distance_m, abs=1e-2)
        assert a.metrics.traversability_risk == pytest.approx(b.metrics.traversability_risk, abs=1e-3)
        assert a.metrics.collision_risk == pytest.approx(b.metrics.collision_risk, abs=1e-3)
    # our evaluator is the one that scored the plan when it was made
    assert direct.worst == plan.worst
    assert direct.closest_m >= SAFETY - 1e-9  # our roadmap keeps the safety distance


@pytest.mark.paper
@pytest.mark.parametrize("name", sorted(MAPS))
def test_paper_code_plans_load_and_score_on_our_evaluator(name: str) -> None:
    pmap = MAPS[name]
    grid = load_map(paper_map(name), resolution=pmap.resolution)
    folder = _paper_code_plan(name, "het").parent
    teams = {"ga": paper_team("ga", pmap)}
    cells = paper_code_cells(folder, name, grid, teams=teams, safety_distance=pmap.safety_distance)
    assert set(cells["ga"]) == {"het", "hom"}
    for cell in cells["ga"].values():
        w = cell.score.worst
        assert 0.0 <= w.traversability_risk <= 1.0 and 0.0 <= w.collision_risk <= 1.0
        # an edge that is no obstacle never makes a path riskier, nor closer to one
        assert cell.open_edge.worst.collision_risk <= w.collision_risk + 1e-12
        assert cell.open_edge.closest_m >= cell.score.closest_m - 1e-12
        assert cell.open_edge.worst.traversability_risk == pytest.approx(w.traversability_risk)


def _plan_doc(field_with_rough: SemanticGrid) -> dict[str, object]:
    plan, _ = _our_plan(field_with_rough)
    doc: dict[str, object] = plan_document(plan, field_with_rough)
    return doc


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda d: d["robots"][1].update(spedd=0.5), "robots[1].spedd: unknown key; did you mean 'speed'?"),
        (
            lambda d: d["robots"][0]["path"].__setitem__(1, "x"),
            "robots[0].path[1]: expected [x, y] in metres",
        ),
        (lambda d: d["robots"][0].update(speed=-1.0), "robots[0].speed: expected a positive number of m/s"),
        (lambda d: d.update(schema="choral.plan/2"), "schema: expected one of 'choral.plan/1'"),
        (lambda d: d["robots"][0].pop("path"), "robots[0].path: missing"),
        (lambda d: d["robots"][0].update(platform="boat"), "robots[0].platform: expected one of"),
        (lambda d: d["robots"][0]["targets"].append(999), "visits targets [999] that the plan does not list"),
    ],
)
def test_a_bad_plan_file_is_refused_with_the_file_and_the_field(
    field_with_rough: SemanticGrid, tmp_path: Path, change: object, expected: str
) -> None:
    doc = _plan_doc(field_with_rough)
    change(doc)  # type: ignore[operator]
    path = _write(tmp_path / "bad.plan.json", doc)
    with pytest.raises(PlanFileError) as err:
        load_plan_file(path)
    assert str(path) in str(err.value)
    assert expected in str(err.value)


def test_a_plan_file_that_is_not_json_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.plan.json"
    path.write_text('{"schema": "choral.plan/1",\n  "method": het}\n')
    with pytest.raises(PlanFileError, match=rf"{path}: not JSON: .* line 2"):
        load_plan_file(path)


def test_a_plan_of_another_team_is_refused_by_name(field_with_rough: SemanticGrid, tmp_path: Path) -> None:
    doc = _plan_doc(field_with_rough)
    doc["robots"][1]["name"] = "rover7"  # type: ignore[index]
    path = _write(tmp_path / "other.plan.json", doc)
    team = paper_team("ga", MAPS["park"])
    with pytest.raises(
        PlanFileError, match=r"other.plan.json: robots\[1\].name: 'rover7' is not in the team"
    ):
        score_plan_file(
            load_plan_file(path), field_with_rough, team, safety_distance=SAFETY, source=str(path)
        )


def test_a_plan_made_on_another_grid_is_refused(field_with_rough: SemanticGrid, tmp_path: Path) -> None:
    doc = _plan_doc(field_with_rough)
    doc["map"]["width"] += 1  # type: ignore[index]
    path = _write(tmp_path / "elsewhere.plan.json", doc)
    team = paper_team("ga", MAPS["park"])
    with pytest.raises(PlanFileError, match=r"elsewhere.plan.json: map: planned on 49 x 32 cells"):
        plan = load_plan_file(path)
        score_plan_file(plan, field_with_rough, team, safety_distance=SAFETY, source=str(path))


# --------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------


@pytest.fixture
def wall_south() -> SemanticGrid:
    """10 x 4 m at 0.1 m: a wall along the south edge only, nothing else."""
    rows = ["." * 100 for _ in range(39)] + ["#" * 100]
    return grid_from_rows(rows, resolution=0.1, source="wall_south")


def test_closest_approach_is_the_least_clearance_along_the_path(wall_south: SemanticGrid) -> None:
    edge = open_edge(wall_south)
    for height in (0.5, 1.0, 2.0):
        path = np.array([[1.0, height], [9.0, height]])
        got = closest_approach(edge, path)
        # the wall's cell centres are at y = 0.05: within a cell of the true clearance
        assert abs(got - (height - 0.05)) <= wall_south.resolution
        # a path that dips towards the wall comes closer
        dip = np.array([[1.0, height], [5.0, height / 2], [9.0, height]])
        assert closest_approach(edge, dip) < got
        # never more than the clearance at any of its vertices
        assert got <= float(edge.distance_at(path).min()) + 1e-12


def test_closest_approach_skips_a_start_inside_the_margin(wall_south: SemanticGrid) -> None:
    edge = open_edge(wall_south)
    path = np.array([[1.0, 0.25], [1.0, 1.5], [9.0, 1.5]])  # starts 0.2 m from the wall
    assert closest_approach(edge, path) < 0.3
    stepped = closest_approach(edge, path, safety_distance=0.5)
    assert 0.5 - 0.1 <= stepped <= 1.5


def test_a_robot_that_never_leaves_its_start_has_no_closest_approach(wall_south: SemanticGrid) -> None:
    from benchmarks.paper_plans import PlanScore, RobotScore
    from planners.costs import RouteMetrics

    edge = open_edge(wall_south)
    idle = closest_approach(edge, np.array([[1.0, 0.25]]), safety_distance=0.5)
    assert idle == math.inf
    moving = closest_approach(edge, np.array([[1.0, 2.0], [9.0, 2.0]]), safety_distance=0.5)
    zero = RouteMetrics(0.0, 0.0, 0.0, 0.0)
    team = PlanScore((RobotScore("ugv1", zero, idle), RobotScore("uav1", zero, moving)))
    assert team.closest_m == moving
    assert PlanScore((RobotScore("ugv1", zero, idle),)).as_dict()["closest_m"] is None  # JSON has no inf


def test_open_edge_only_drops_the_outside(wall_south: SemanticGrid) -> None:
    edge = open_edge(wall_south)
    assert np.all(edge.distance >= wall_south.distance - 1e-12)
    # by the wall, away from the other edges, the map's own obstacle is nearest: nothing changes
    assert np.array_equal(edge.distance[:5, 10:-10], wall_south.distance[:5, 10:-10])
    # at the northern edge, with no wall there, the clearance is the distance to the south wall
    assert edge.distance_at(np.array([5.0, 3.95])) == pytest.approx(3.9)
    assert wall_south.distance_at(np.array([5.0, 3.95])) <= wall_south.resolution + 1e-12


# --------------------------------------------------------------------------------------
# The Pareto front
# --------------------------------------------------------------------------------------

points_3d = st.lists(st.tuples(*(st.integers(0, 6).map(float) for _ in range(3))), min_size=0, max_size=25)


@settings(max_examples=200, deadline=None)
@given(points_3d)
def test_pareto_front_keeps_exactly_the_undominated_points(points: list[tuple[float, ...]]) -> None:
    front = pareto_front(points)
    assert front == sorted(set(front))
    kept = [points[i] for i in front]
    for i in front:
        assert not any(dominates(q, points[i]) for q in points)
    for i, p in enumerate(points):
        if i not in front:  # dominated, or a repeat of a kept point
            assert any(dominates(q, p) for q in points) or p in kept
    assert len(set(kept)) == len(kept)


@settings(max_examples=100, deadline=None)
@given(points_3d, st.randoms(use_true_random=False))
def test_pareto_front_does_not_depend_on_the_order(points: list[tuple[float, ...]], rnd: object) -> None:
    shuffled = list(points)
    rnd.shuffle(shuffled)  # type: ignore[attr-defined]
    assert {points[i] for i in pareto_front(points)} == {shuffled[i] for i in pareto_front(shuffled)}


@settings(max_examples=100, deadline=None)
@given(
    points_3d.filter(bool), st.integers(0, 24), st.tuples(*(st.integers(0, 3).map(float) for _ in range(3)))
)
def test_a_dominated_point_leaves_the_front_as_it_was(
    points: list[tuple[float, ...]], pick: int, worse: tuple[float, ...]
) -> None:
    base = points[pick % len(points)]
    extra = tuple(b + w + (1.0 if k == 0 else 0.0) for k, (b, w) in enumerate(zip(base, worse, strict=True)))
    assert dominates(base, extra) and weakly_dominates(base, extra) and not dominates(extra, base)
    before = {points[i] for i in pareto_front(points)}
    after = [*points, extra]
    assert {after[i] for i in pareto_front(after)} == before


def test_route_objective_of_a_plans_own_routes_is_its_objective(field_with_rough: SemanticGrid) -> None:
    plan, model = _our_plan(field_with_rough)
    orders = [r.targets for r in plan.robots]
    assert route_objective(model, orders) == pytest.approx(plan.objective)  # type: ignore[arg-type]
    # routes given by position (as a paper code plan's are) cost the same
    doc = plan_document(plan, field_with_rough)
    from benchmarks.paper_plans import plan_from_dict

    team = paper_team("ga", MAPS["park"])
    by_position = routes_in_team_order(
        plan_from_dict(doc, "<plan>"),
        team,
        model.targets,
        tolerance=0.5 * field_with_rough.resolution,  # type: ignore[attr-defined]
    )
    assert by_position == [list(o) for o in orders]
    # one robot taking everything costs at least as much as the plan's best split
    everything = [[t for o in orders for t in o], []]
    assert route_objective(model, everything) >= plan.objective - 1e-9  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------
# choral bench
# --------------------------------------------------------------------------------------


def _paper_code_folder(shared: Path) -> Path:
    """A paper code plan for each tiny map: our own distance-only plan, as the bench would load it."""
    folder = shared.parent.parent / "reference" / PAPER_CODE_PLANS
    folder.mkdir()
    for name, res in TINY_MAPS.items():
        grid = load_map(shared / f"{name}.pgm", resolution=res)
        pmap = MAPS[name]
        targets = find_targets(grid, TargetParams(safety_distance=pmap.safety_distance))
        model = build_cost_model(
            grid,
            paper_team("ga", pmap),
            targets,
            method=Method.HOMOGENEOUS,
            safety_distance=pmap.safety_distance,
        )
        doc = plan_document(solve_plan(model, time_limit_s=0.2), grid)
        doc["method"] = "het"
        _write(folder / f"{name}_het.plan.json", doc)
    return folder


def test_bench_table_ii_scores_the_paper_code_plans_beside_ours(
    shared: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _paper_code_folder(shared)
    out_json = tmp_path / "bench.json"
    args = ["bench", "--maps", str(shared), "--tables", "II", "--teams", "ga", "--time-limit", "0.2"]
    assert main([*args, "--json", str(out_json)]) == 0
    t2 = tables(capsys.readouterr().out)["Table II"]
    assert t2[0] == ["metric", "team", "method", "park", "paper code", "paper", "cave", "paper code", "paper"]
    het = {r[0]: r for r in t2[1:] if r[2] == "Het"}
    assert all(het[label][4] != "—" for label in ("distance m", "time s"))  # the paper code's het
    hom = {r[0]: r for r in t2[1:] if r[2] == "Hom"}
    assert hom["time s"][4] == "—"  # no hom file
    doc = json.loads(out_json.read_text())
    for name in TINY_MAPS:
        code = doc["maps"][name]["paper_code"]["ga"]
        assert set(code) == {"het"}
        assert {"time_s", "traversability_risk", "collision_risk", "closest_m", "open_edge"} <= set(
            code["het"]
        )
        ours = doc["maps"][name]["results"]["ga"]["het"]
        assert ours["closest_m"] >= MAPS[name].safety_distance - 1e-9
    targets = {c["target"] for c in doc["checks"]}
    assert "Table II G,A: het time s <= the paper code's het, one evaluator" in targets
    assert "Table II G,A: het keeps the safety distance" in targets


def test_bench_without_the_paper_code_plans_leaves_their_column_out(
    shared: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["bench", "--maps", str(shared), "--only", "park", "--tables", "II", "--teams", "ga"]
    assert main([*args, "--time-limit", "0.2"]) == 0
    out = capsys.readouterr()
    assert tables(out.out)["Table II"][0] == ["metric", "team", "method", "park", "paper"]
    assert f"park: no paper code column, {shared / '..' / '..' / 'reference' / PAPER_CODE_PLANS}" in out.err


def test_bench_names_a_bad_paper_code_plan(shared: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _paper_code_folder(shared)
    bad = folder / "park_het.plan.json"
    doc = json.loads(bad.read_text())
    doc["robots"][0]["speeed"] = 1.0
    _write(bad, doc)
    args = ["bench", "--maps", str(shared), "--tables", "II", "--teams", "ga", "--time-limit", "0.2"]
    assert main([*args, "--only", "park"]) == 2
    err = capsys.readouterr().err
    assert "choral bench: error: " in err
    assert f"{bad.name}: robots[0].speeed: unknown key; did you mean 'speed'?" in err


def test_bench_pareto_table_json_and_plot(
    shared: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _paper_code_folder(shared)
    out_json = tmp_path / "bench.json"
    plot = tmp_path / "conv.png"
    args = ["bench", "--maps", str(shared), "--only", "park", "--tables", "pareto", "--time-limit", "0.1"]
    assert main([*args, "--json", str(out_json), "--plot", str(plot)]) == 0
    printed = tables(capsys.readouterr().out)
    front_table = printed["Pareto front over the safety weight"]
    doc = json.loads(out_json.read_text())
    sweep = doc["pareto"]["park"]
    assert len(front_table) == 1 + len(sweep["points"]) + 1  # ours, and the paper code's row
    on_front = [p for p in sweep["points"] if p["on_front"]]
    figures = [tuple(p[k] for k in sweep["objectives"]) for p in sweep["points"]]
    assert on_front and all(
        not any(dominates(q, tuple(p[k] for k in sweep["objectives"])) for q in figures) for p in on_front
    )
    weights = [p["safety_weight"] for p in sweep["points"]]
    assert weights == sorted(weights)
    at_three = next(p for p in sweep["points"] if p["safety_weight"] == sweep["reference_weight"])
    assert at_three["objective_at_reference_weight"] == pytest.approx(at_three["objective"])
    assert sweep["reference"] is not None and math.isfinite(sweep["reference_objective_at_its_weight"])
    assert (tmp_path / "conv-pareto.png").stat().st_size > 0
    check = next(c for c in doc["checks"] if c["target"].startswith("Pareto G,A"))
    at_weight = [p for p in sweep["points"] if p["safety_weight"] == sweep["reference_weight"]]
    dominating = [d for d in sweep["dominating_reference"] if d["safety_weight"] == sweep["reference_weight"]]
    assert check["holds"] == (len(dominating) == len(at_weight))
