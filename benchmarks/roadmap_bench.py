"""Roadmap and cost-model benchmark on the CHORAL paper's maps.

For each map, at the paper's resolution and safety distance, with the targets from
:func:`planners.targets.find_targets` and the paper's (G,A) team
(``config/teams/paper-ga.toml``; ``d_half = 0.4`` on the cave, as the team file says), it
runs :func:`planners.planning.build_cost_model` in the heterogeneous method ``--runs`` times
and prints the median milliseconds of its parts, as the model times them:

- ``build``: :func:`build_roadmap`;
- ``all-pairs``: the shortest-path searches, one per robot cost model;
- ``costs``: sampling the edges, the risk rates and integrals, and summing along the paths;
- ``total``: the whole call (everything after the targets are found);

and the ratio of our pair path lengths (distance-only shortest paths on the same roadmap)
to the paper code's ``distance_m`` (``../shared/reference/peer_matrices_<map>.npz``, matched
by ``tasks_xy``; node 0 is the depot) over the pairs both connect.

    python benchmarks/roadmap_bench.py [--runs 5] [map ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine_line
from planners.costs import Method
from planners.maps import load_map
from planners.planning import build_cost_model
from planners.roadmap import shortest_paths
from planners.targets import TargetParams, find_targets
from planners.team import CollisionModel, Team, load_team

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
TEAM = ROOT / "config" / "teams" / "paper-ga.toml"
MAPS = {"orchard": (0.025, 0.4), "forest": (0.0333, 0.4), "park": (0.1, 0.4), "cave": (0.3, 0.6)}
#: The benchmark issue's targets for the total, in ms on a 2-core machine.
TARGET_MS = {"orchard": 30.0, "forest": 15.0, "park": 25.0, "cave": 150.0}


def team_for(name: str) -> Team:
    team = load_team(TEAM)
    if name != "cave":
        return team
    robots = tuple(
        dataclasses.replace(r, collision=CollisionModel(beta=r.collision.beta, d_half=0.4))
        if r.collision is not None
        else r
        for r in team.robots
    )
    return dataclasses.replace(team, robots=robots)


def bench(name: str, runs: int) -> list[str] | None:
    res, safety = MAPS[name]
    path = SHARED / "maps" / "paper" / f"{name}.pgm"
    ref_path = SHARED / "reference" / f"peer_matrices_{name}.npz"
    if not path.exists() or not ref_path.exists():
        print(f"{name}: skipped, {path} or {ref_path} is absent", file=sys.stderr)
        return None
    grid = load_map(path, resolution=res)
    ref = np.load(ref_path)
    targets = find_targets(grid, TargetParams(safety_distance=safety))
    team = team_for(name)
    parts: dict[str, list[float]] = {"roadmap": [], "distances": [], "costs": [], "total": []}
    for _ in range(runs):
        t0 = time.perf_counter()
        model = build_cost_model(grid, team, targets, method=Method.HETEROGENEOUS, safety_distance=safety)
        parts["total"].append((time.perf_counter() - t0) * 1e3)
        for k in ("roadmap", "distances", "costs"):
            parts[k].append(model.timings_ms.get(k, 0.0))
    rm = model.roadmap
    # Distance-only paths on the same roadmap, against the paper's, matched by task position.
    pp = shortest_paths(rm, rm.edge_length)
    tasks = ref["tasks_xy"].astype(np.float64)
    xy = np.array([t.xy for t in targets])
    near = np.hypot(*(xy[None, :, :] - tasks[:, None, :]).transpose(2, 0, 1))
    tid = np.argmin(near, axis=1)
    matched = near[np.arange(len(tasks)), tid] <= res
    term = np.array([model.terminal_of_target.get(int(t), -1) for t in tid])
    ok = matched & (term >= 0)
    ours = pp.weight[np.ix_(term[ok], term[ok])]
    theirs = ref["distance_m"][np.ix_(ok, ok)]
    pair = np.isfinite(ours) & np.isfinite(theirs) & ~np.eye(int(ok.sum()), dtype=bool)
    ratio = ours[pair] / theirs[pair]
    med = {k: float(np.median(v)) for k, v in parts.items()}
    return [
        name,
        str(len(targets)),
        f"{int(ok.sum())}/{len(tasks)}",
        str(len(rm.nodes)),
        str(len(rm.edges)),
        f"{med['roadmap']:.1f}",
        f"{med['distances']:.1f}",
        f"{med['costs']:.1f}",
        f"{med['total']:.1f}",
        f"{TARGET_MS[name]:.0f}",
        f"{np.median(ratio):.4f}",
        f"{np.percentile(ratio, 5):.4f}",
        f"{np.percentile(ratio, 95):.4f}",
        str(len(model.unserved)),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("maps", nargs="*", default=list(MAPS), help=f"any of {', '.join(MAPS)} (default: all)")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    unknown = [m for m in args.maps if m not in MAPS]
    if unknown:
        ap.error(f"unknown map(s) {', '.join(unknown)}; choose from {', '.join(MAPS)}")
    head = [
        "map",
        "targets",
        "matched",
        "nodes",
        "edges",
        "build ms",
        "all-pairs ms",
        "costs ms",
        "total ms",
        "target ms",
        "ratio median",
        "p05",
        "p95",
        "unserved",
    ]
    print(f"# {machine_line()}")
    print(f"# (G,A) het cost model, median of {args.runs} runs; ratio: our distance-only paths / paper's")
    rows = [r for r in (bench(m, args.runs) for m in args.maps) if r is not None]
    if not rows:
        print("no map to benchmark (../shared is absent)", file=sys.stderr)
        return 1
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(head)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print("| " + " | ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
