"""Smoke test of ``choral bench`` on two tiny maps written here: the tables' shape and the JSON layout.

The real evaluation (the paper's maps, long solves) stays out of the test suite; nothing
here is timed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from choral_daemon.cli import main
from planners.routing import RoutingOptions

# The paper's pixel codes.
OBSTACLE, FREE, ROUGH, TASK = 0, 255, 125, 200
MAPS = {"park": 0.1, "cave": 0.3}  # names the bench knows, with their paper resolutions


def tiny_image() -> np.ndarray:
    """60 x 40 px: a walled field with a rough band, a pillar and five task pixels (top row first)."""
    img = np.full((40, 60), FREE, dtype=np.uint8)
    img[:2, :] = img[-2:, :] = img[:, :2] = img[:, -2:] = OBSTACLE
    img[8:32, 28:34] = ROUGH
    img[18:24, 12:16] = OBSTACLE
    for row, col in ((8, 8), (30, 8), (14, 45), (30, 50), (20, 24)):
        img[row, col] = TASK
    return img


def write_pgm(path: Path, img: np.ndarray) -> None:
    h, w = img.shape
    body = "\n".join(" ".join(str(v) for v in row) for row in img)
    path.write_text(f"P2\n# tiny test map\n{w} {h}\n255\n{body}\n")


def task_xy(img: np.ndarray, resolution: float) -> np.ndarray:
    """Task pixels in the paper's world frame, the depot (top row, then largest column) first."""
    rows, cols = np.nonzero(img == TASK)
    order = np.lexsort((-cols, rows))
    rows, cols = rows[order], cols[order]
    h = img.shape[0]
    return np.stack([(cols + 0.5) * resolution, (h - 1 - rows + 0.5) * resolution], axis=1)


@pytest.fixture
def shared(tmp_path: Path) -> Path:
    maps = tmp_path / "shared" / "maps" / "paper"
    reference = tmp_path / "shared" / "reference"
    maps.mkdir(parents=True)
    reference.mkdir()
    img = tiny_image()
    lines = ["map,num_tasks,vrp_time,total_cost"]
    for name, res in MAPS.items():
        write_pgm(maps / f"{name}.pgm", img)
        xy = task_xy(img, res)
        straight = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2)
        risk = np.zeros_like(straight)
        np.savez(
            reference / f"peer_matrices_{name}.npz",
            tasks_xy=xy,
            distance_m=straight,
            risk_aerial=risk,
            risk_ground=risk,
        )
        lines += [f"{name.capitalize()},4,{t},{1000 - t}" for t in (1, 2, 5)]
    (reference / "paper_cost_vs_solver_time.csv").write_text("\n".join(lines) + "\n")
    return maps


def tables(out: str) -> dict[str, list[list[str]]]:
    """The printed pipe tables by the first word(s) of their title, header row first."""
    found: dict[str, list[list[str]]] = {}
    for section in out.strip().split("\n\n"):
        lines = section.splitlines()
        title = lines[0].split(":")[0]
        rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines if ln.startswith("|")]
        found[title] = [rows[0], *rows[2:]]  # drop the alignment row
    return found


def test_bench_tables_and_json_on_tiny_maps(
    shared: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_json = tmp_path / "out" / "bench.json"
    out_png = tmp_path / "out" / "convergence.png"
    args = ["bench", "--maps", str(shared), "--time-limit", "0.3", "--repeat", "1"]
    args += ["--json", str(out_json), "--plot", str(out_png)]
    assert main(args) == 0
    printed = tables(capsys.readouterr().out)
    assert set(printed) == {
        "Table I",
        "Table II",
        "Solver convergence",
        "Path quality",
        "Leg length",
        "Targets",
    }

    t1 = printed["Table I"]
    assert t1[0][:2] == ["map", "targets"] and len(t1) == 1 + len(MAPS)
    assert [r[0] for r in t1[1:]] == list(MAPS)
    t2 = printed["Table II"]
    assert t2[0] == ["metric", "team", "method", "park", "paper", "cave", "paper"]
    assert len(t2) == 1 + 5 * 2 * 2  # (metrics, closest approach) x teams x methods
    assert {(r[1], r[2]) for r in t2[1:]} == {
        ("G,A", "Hom"),
        ("G,A", "Het"),
        ("2G,2A", "Hom"),
        ("2G,2A", "Het"),
    }
    conv = printed["Solver convergence"]
    assert conv[0][:4] == ["map", "team", "engine", "0.3 s"]
    assert conv[0][-2:] == ["reference", "LP bound"]
    # per map: three engines for each team (the others only at 10 s or the limit), the paper's curve
    assert len(conv) == 1 + len(MAPS) * 7
    assert all("(default)" in r[2] for r in conv[1:] if r[2].startswith(RoutingOptions().engine))
    paths = printed["Path quality"]
    assert len(paths) == 1 + len(MAPS) and paths[0][3] == "median"
    legs = printed["Leg length"]
    assert len(legs) == 1 + len(MAPS) and legs[0][3:6] == ["median", "p95", "max"]
    assert all(float(r[5]) <= 1.0 + 1e-6 for r in legs[1:]), "distance-only legs are shortest"
    assert all(len(r) == len(tbl[0]) for tbl in printed.values() for r in tbl)

    doc = json.loads(out_json.read_text())
    assert {"cpu", "cores"} <= set(doc["machine"])
    assert set(doc["maps"]) == set(MAPS)
    for entry in doc["maps"].values():
        assert entry["targets"] == 5  # four tasks and the depot
        assert set(entry["timings_ms"]) >= {"roadmap", "distances", "costs"}
        assert all({"mean", "std"} <= set(v) for v in entry["timings_ms"].values())
        assert set(entry["path_ratio"]) >= {"median", "p05", "p95"}
        assert entry["path_ratio"]["median"] >= 1.0 - 1e-9  # no path beats the straight line
        assert entry["leg_ratio"]["max"] <= 1.0 + 1e-6 and entry["leg_ratio"]["over_1"] == 0
        assert set(entry["results"]) == {"ga", "2g2a"}
        for team in entry["results"].values():
            assert set(team) == {"hom", "het"}
            for cell in team.values():
                assert set(cell) >= {"distance_m", "time_s", "traversability_risk", "collision_risk"}
        assert set(entry["convergence"]) == {"0.3"}
        assert min(v for v in entry["convergence"].values() if v is not None) >= 0.0
        # Judged against long reference runs of their own, never against a set holding them.
        assert set(entry["reference_runs"]) == {"ga", "2g2a"}
        for team, runs in entry["reference_runs"].items():
            assert set(runs) == {"pyvrp", "ortools"}
            assert entry["reference_objective"][team] == min(runs.values())
        assert entry["reference_s"] > 0.3
        assert set(entry["used_s"]["ga"]) == {"pyvrp", "ortools", "ortools-span"}
    assert doc["checks"] and all({"target", "map", "holds", "figure"} <= set(c) for c in doc["checks"])
    assert doc["settings"]["default_engine"] == RoutingOptions().engine
    assert out_png.stat().st_size > 0


def test_bench_names_the_missing_maps_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nowhere" / "paper"
    assert main(["bench", "--maps", str(missing), "--tables", "I"]) == 2
    assert str(missing) in capsys.readouterr().err
