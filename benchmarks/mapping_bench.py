"""Mapping benchmark: fusion throughput against OctoMap, and simulated-survey accuracy on the paper's maps.

1. Fusion throughput, in points per second with ray casting, on the same point clouds, from the
   same origins, at the same resolution and maximum range, side by side:
   ``VoxelMap.integrate_points`` (occupancy only, and with 4-class semantics) against
   pyoctomap's ``OcTree.insertPointCloud`` (OctoMap's own C++ batch insertion). Two cloud sets:
   nadir survey frames over the built-in orchard (0.1 m), and omnidirectional scans of random
   points within 12 m cut at an 8 m range. The OctoMap column is skipped, with a message, where
   pyoctomap is not installed (``pip install .[bench]``).
2. Map accuracy of :func:`planners.mapping.simulate_survey` with its defaults (noise 0.1) on each
   of the paper's maps under ``../shared/maps/paper`` (skipped where absent): IoU per cell kind,
   targets recovered within 0.5 m and spurious ones, against the issue's targets; and the
   worst-case time of the (G,A) team's heterogeneous plan on the surveyed map against the plan
   on the true map (the paper's parameters, the same solver time limit).

    python -m benchmarks.mapping_bench [--frames 40] [--maps orchard,forest,park,cave] [--no-survey]
                                       [--plan-time-limit 10]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from benchmarks import paper_data
from benchmarks.machine import machine_line
from planners.grid import SemanticGrid
from planners.mapping.segmenters import NoisySegmenter, confusion_matrix
from planners.mapping.simulate import SimulatedCamera, SimWorld, SurveyParams, simulate_survey
from planners.mapping.voxels import OccupancyParams, VoxelMap
from planners.maps import load_map
from planners.planning import PlanParams, plan_mission
from planners.scenarios import orchard_grid

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT.parent / "shared" / "maps" / "paper"
#: Resolutions from ../shared/maps/README.md.
PAPER_MAPS = {"orchard": 0.025, "forest": 0.0333, "park": 0.1, "cave": 0.3}
TARGETS = {"obstacle": 0.9, "free": 0.9, "terrain": 0.8}

Cloud = tuple[np.ndarray, np.ndarray]  # origin (3,), points (N, 3)


def survey_clouds(n: int, rng: np.random.Generator) -> list[Cloud]:
    """Nadir frames (96 x 72 px) flown east over the orchard at the survey's default altitude."""
    grid = orchard_grid()
    params = SurveyParams()
    res = grid.resolution
    world = SimWorld.from_grid(
        grid,
        obstacle_height=params.obstacle_height * res,
        task_height=params.task_height * res,
        ground_z=0.5 * res,
    )
    cam = params.camera()
    seg = NoisySegmenter(world.colours, confusion_matrix(len(grid.classes), 0.0), rng)
    sim = SimulatedCamera(world, cam, seg, rng)
    alt = params.altitude(res)
    out = []
    for i in range(n):
        frame = sim.capture(3.0 + 30.0 * i / max(n - 1, 1), 5.0 + 14.0 * (i % 3) / 2.0, alt)
        pts, _ = frame.points()
        out.append((frame.origin, pts))
    return out


def scan_clouds(n: int, rng: np.random.Generator, points: int = 20000) -> list[Cloud]:
    """Omnidirectional scans: random points within 12 m of the sensor (an 8 m range cuts some)."""
    out = []
    for i in range(n):
        origin = np.array([0.5 * i, 0.0, 1.5])
        d = rng.normal(size=(points, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out.append((origin, origin + d * rng.uniform(1.0, 12.0, size=(points, 1))))
    return out


def timed(fn: Callable[[], None]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def fusion_rows(
    name: str, clouds: list[Cloud], resolution: float, max_range: float | None
) -> list[tuple[str, str, float, str]]:
    n_points = sum(p.shape[0] for _, p in clouds)
    rng = np.random.default_rng(0)
    probs = [rng.dirichlet(np.ones(4), size=p.shape[0]).astype(np.float32) for _, p in clouds]
    rows: list[tuple[str, str, float, str]] = []

    def ours(semantic: bool) -> None:
        m = VoxelMap(
            resolution, n_classes=4 if semantic else None, occupancy=OccupancyParams(max_range=max_range)
        )
        for (o, p), v in zip(clouds, probs, strict=True):
            m.integrate_points(o, p, values=v if semantic else None)

    ours(False)  # warm-up: imports, allocation paths
    t_occ = timed(lambda: ours(False))
    t_sem = timed(lambda: ours(True))
    rows.append((name, "VoxelMap occupancy", n_points / t_occ, ""))
    rows.append((name, "VoxelMap + 4 classes", n_points / t_sem, ""))
    try:
        import pyoctomap
    except ImportError:
        rows.append(
            (name, "OctoMap", float("nan"), "skipped: pyoctomap is not importable (pip install .[bench])")
        )
        return rows

    def octo() -> None:
        tree = pyoctomap.OcTree(resolution)
        for o, p in clouds:
            tree.insertPointCloud(
                np.ascontiguousarray(p), np.asarray(o, dtype=np.float64), max_range=max_range or -1.0
            )

    t_oct = timed(octo)
    rows.append((name, "OctoMap insertPointCloud", n_points / t_oct, f"ours/OctoMap {t_oct / t_occ:.2f}x"))
    return rows


def worst_time(grid: SemanticGrid, name: str, time_limit_s: float) -> float:
    """Worst-case time of the (G,A) team's heterogeneous plan on ``grid`` with the paper's parameters."""
    pmap = paper_data.MAPS[name]
    team = paper_data.paper_team("ga", pmap)
    params = PlanParams(safety_distance=pmap.safety_distance, time_limit_s=time_limit_s)
    return plan_mission(grid, team, params).worst.time_s


def survey_rows(maps: Sequence[str], plan_time_limit_s: float) -> list[str]:
    lines = []
    head = (
        f"{'map':8} {'cells':>11} {'frames':>6} {'s':>6} {'obstacle':>8} {'free':>6} {'terrain':>7} "
        f"{'task':>6} {'targets':>9} {'recovered':>9} {'spurious':>8} {'plan time':>9} {'true':>7} "
        f"{'ratio':>6}  targets met"
    )
    lines.append(head)
    for name in maps:
        path = PAPER / f"{name}.pgm"
        if not path.exists():
            lines.append(f"{name:8} skipped: {path} is absent")
            continue
        grid = load_map(path, resolution=PAPER_MAPS[name])
        start = time.perf_counter()
        surveyed, stats = simulate_survey(grid, SurveyParams(), np.random.default_rng(0))
        seconds = time.perf_counter() - start
        acc = stats.accuracy
        on_survey = worst_time(surveyed, name, plan_time_limit_s)
        on_truth = worst_time(grid, name, plan_time_limit_s)
        ratio = on_survey / on_truth
        ok = all(acc.iou.get(k, 1.0) >= v for k, v in TARGETS.items())
        ok = ok and acc.recovery >= 0.95 and acc.spurious_fraction < 0.05 and ratio <= 1.05
        lines.append(
            f"{name:8} {grid.width:>5}x{grid.height:<5} {stats.frames:>6} {seconds:>6.1f} "
            f"{acc.iou.get('obstacle', float('nan')):>8.3f} {acc.iou.get('free', float('nan')):>6.3f} "
            f"{acc.iou.get('terrain', float('nan')):>7.3f} {acc.iou.get('task', float('nan')):>6.3f} "
            f"{acc.true_targets:>9} {100 * acc.recovery:>8.1f}% {100 * acc.spurious_fraction:>7.1f}% "
            f"{on_survey:>9.1f} {on_truth:>7.1f} {ratio:>6.3f}  {'yes' if ok else 'NO'}"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40, help="clouds per set for the throughput table")
    ap.add_argument("--maps", default=",".join(PAPER_MAPS), help="paper maps to survey, comma-separated")
    ap.add_argument("--no-survey", action="store_true", help="only the throughput table")
    ap.add_argument(
        "--plan-time-limit", type=float, default=10.0, help="solver time limit of each plan, s (default 10)"
    )
    args = ap.parse_args(argv)
    print(f"machine: {machine_line(('numpy', 'pyoctomap'))}")
    rng = np.random.default_rng(0)
    rows = fusion_rows("survey 0.1 m", survey_clouds(args.frames, rng), 0.1, None)
    rows += fusion_rows("scan 0.1 m, 8 m range", scan_clouds(max(1, args.frames // 4), rng), 0.1, 8.0)
    print(f"\n{'clouds':24} {'map':26} {'points/s':>12}  note")
    for cloud, who, rate, note in rows:
        shown = "-" if rate != rate else f"{rate:,.0f}"
        print(f"{cloud:24} {who:26} {shown:>12}  {note}")
    if not args.no_survey:
        maps = [m for m in args.maps.split(",") if m]
        unknown = [m for m in maps if m not in PAPER_MAPS]
        if unknown:
            print(f"unknown map(s) {unknown}; choose from {list(PAPER_MAPS)}", file=sys.stderr)
            return 2
        print(
            "\nsimulated survey, default noise 0.1 (targets: IoU obstacle, free >= 0.9, terrain >= 0.8; "
            ">= 95% targets within 0.5 m; < 5% spurious; (G,A) het plan's worst-case time on the surveyed "
            "map within 5% of the plan's on the true map)"
        )
        for line in survey_rows(maps, args.plan_time_limit):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
