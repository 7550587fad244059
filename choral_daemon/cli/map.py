"""``choral map``: build a planning map from a survey (a simulated flight or a recorded ROS 2 bag).

    choral map --simulate MAP [--resolution R] --out DIR [--seed N] [--noise P]
    choral map --bag PATH --topics color=...,depth=...,info=...,pose=...[,probs=...]
               --classes FILE [--model SEG.onnx] --out DIR

Both write ``DIR/map.yaml`` + ``DIR/map.png`` (with the class table) for ``choral plan``.
Imports stay inside the functions so that ``choral --help`` starts fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from adapters.argtypes import fraction as _fraction
from adapters.argtypes import positive as _positive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--simulate",
        metavar="MAP",
        help="survey a simulated world made from MAP: a .yaml map, a paper .pgm (with --resolution) "
        "or a built-in scenario name (orchard)",
    )
    src.add_argument("--bag", type=Path, metavar="PATH", help="a recorded ROS 2 bag (directory or .mcap)")
    src.add_argument(
        "--zenoh",
        action="append",
        metavar="ENDPOINT",
        help="receive the survey live over Zenoh (zenoh-bridge-ros2dds), connecting to ENDPOINT "
        "(e.g. tcp/127.0.0.1:7447; repeatable) for --duration seconds",
    )
    parser.add_argument("--out", type=Path, required=True, help="output directory for map.yaml and map.png")
    parser.add_argument(
        "--resolution", type=_positive, help="metres per pixel of a .pgm MAP; voxel size of --bag"
    )
    sim = parser.add_argument_group("simulated survey")
    sim.add_argument("--seed", type=int, default=0, help="seed of the simulated sensors (default 0)")
    sim.add_argument("--noise", type=_fraction, default=0.1, help="segmenter confusion rate (default 0.1)")
    sim.add_argument(
        "--depth-noise", type=float, default=0.0, help="depth noise, 1 sigma in voxels (default 0)"
    )
    bag = parser.add_argument_group("recorded bag or live survey")
    bag.add_argument(
        "--topics",
        help="ROLE=TOPIC pairs, comma-separated; roles color, depth, info, pose and probs "
        "(probs is not needed with --model)",
    )
    bag.add_argument(
        "--classes",
        type=Path,
        help="YAML file with 'classes: [{value, name, kind}, ...]' in the order of the probability channels",
    )
    bag.add_argument("--model", type=Path, help="ONNX segmentation model to run on the colour images")
    bag.add_argument(
        "--height-threshold", type=_positive, default=0.5, help="obstacle height, m (default 0.5)"
    )
    bag.add_argument(
        "--ground-z", type=float, default=0.0, help="ground height in the world frame, m (default 0)"
    )
    bag.add_argument("--max-range", type=_positive, help="ray length limit, m (default: none)")
    bag.add_argument("--max-dt", type=_positive, default=0.05, help="pairing tolerance, s (default 0.05)")
    bag.add_argument(
        "--duration", type=_positive, default=30.0, help="seconds to listen with --zenoh (default 30)"
    )


def run(args: argparse.Namespace) -> int:
    if args.simulate is not None:
        return _run_simulate(args)
    return _run_messages(args)


def _load_world(spec: str, resolution: float | None) -> object:
    from planners.errors import MapError
    from planners.maps import load_map
    from planners.scenarios import SCENARIOS, scenario

    path = Path(spec)
    if path.suffix.lower() in (".yaml", ".yml", ".pgm"):
        return load_map(path, resolution=resolution)
    if spec in SCENARIOS:
        return scenario(spec).grid
    raise MapError(f"{spec}: not a .yaml or .pgm map, nor a built-in scenario ({', '.join(SCENARIOS)})")


def _run_simulate(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from planners.grid import SemanticGrid
    from planners.mapping.simulate import SurveyParams, simulate_survey
    from planners.maps import save_map

    grid = _load_world(args.simulate, args.resolution)
    assert isinstance(grid, SemanticGrid)
    params = SurveyParams(noise=args.noise, depth_noise=args.depth_noise)
    start = time.perf_counter()
    surveyed, stats = simulate_survey(grid, params, np.random.default_rng(args.seed))
    seconds = time.perf_counter() - start
    path = save_map(surveyed, args.out)
    acc = stats.accuracy
    print(
        f"{grid.source}: {grid.width}x{grid.height} cells at {grid.resolution} m; {stats.frames} frames of "
        f"{stats.image_size[0]}x{stats.image_size[1]} px from {stats.altitude:.2f} m, {stats.rays} rays, "
        f"{seconds:.1f} s"
    )
    print("IoU by kind: " + ", ".join(f"{k} {v:.3f}" for k, v in sorted(acc.iou.items())))
    print(
        f"targets: {acc.recovered}/{acc.true_targets} recovered within {acc.match_radius} m "
        f"({100 * acc.recovery:.1f}%), {acc.spurious}/{acc.surveyed_targets} spurious "
        f"({100 * acc.spurious_fraction:.1f}%); unknown cells {100 * acc.unknown_fraction:.2f}%"
    )
    print(f"wrote {path}")
    return 0


def _run_messages(args: argparse.Namespace) -> int:
    """A map from a recorded bag or from a survey received live over Zenoh."""
    import yaml

    from planners.errors import MapError
    from planners.mapping.bag import MESSAGE_TYPES, BagReport, frames_from_messages, parse_topics, read_bag
    from planners.mapping.collapse import CollapseParams, GridExtent, collapse
    from planners.mapping.errors import MappingError
    from planners.mapping.segmenters import OnnxSegmenter, Segmenter
    from planners.mapping.voxels import OccupancyParams, VoxelMap
    from planners.maps import parse_classes, save_map

    source = str(args.bag) if args.bag is not None else "zenoh " + ",".join(args.zenoh)
    if args.topics is None or args.classes is None:
        raise MappingError(f"--{'bag' if args.bag is not None else 'zenoh'} needs --topics and --classes")
    topics = parse_topics(args.topics)
    try:
        doc = yaml.safe_load(args.classes.read_text())
    except OSError as e:
        raise MapError(f"{args.classes}: cannot read the class table: {e.strerror or e}") from e
    except yaml.YAMLError as e:
        raise MapError(f"{args.classes}: not valid YAML: {e}") from e
    if not isinstance(doc, dict) or "classes" not in doc:
        raise MapError(f"{args.classes}: expected a mapping with a 'classes' list")
    classes = parse_classes(doc["classes"], str(args.classes))
    segmenter: Segmenter | None = None
    if args.model is not None:
        segmenter = OnnxSegmenter.load(args.model)
        if segmenter.n_classes != len(classes):
            raise MappingError(
                f"{args.model}: the model gives {segmenter.n_classes} classes, "
                f"{args.classes} lists {len(classes)}"
            )
    vmap = VoxelMap(
        args.resolution or 0.1,
        n_classes=len(classes),
        occupancy=OccupancyParams(max_range=args.max_range),
    )
    report: list[BagReport] = []
    if args.bag is not None:
        frames = read_bag(args.bag, topics, segmenter=segmenter, max_dt=args.max_dt, report=report)
    else:
        from adapters.zenoh_camera import SurveyStreamError, receive_survey

        roles = {r: t for r, t in topics.items() if r != "probs" or segmenter is None}
        print(f"listening on {source} for {args.duration:g} s ...", flush=True)
        try:
            messages = receive_survey(roles, MESSAGE_TYPES, connect=args.zenoh, duration_s=args.duration)
        except SurveyStreamError as e:
            raise MappingError(f"{source}: {e}") from None
        frames = frames_from_messages(
            messages, topics, segmenter=segmenter, max_dt=args.max_dt, report=report, source=source
        )
    for frame in frames:
        vmap.integrate(frame)
    if not report or report[0].frames == 0:
        raise MappingError(
            f"{source}: no frame could be paired (colour images skipped: "
            f"{report[0].skipped if report else 0})"
        )
    grid = collapse(
        vmap,
        classes,
        GridExtent.around(vmap),
        params=CollapseParams(height_threshold=args.height_threshold, ground_z=args.ground_z),
        source=source,
    )
    path = save_map(grid, args.out)
    r = report[0]
    print(
        f"{source}: {r.frames} frames fused ({r.skipped} colour images without partners), "
        f"{vmap.n_blocks} voxel blocks; grid {grid.width}x{grid.height} at {grid.resolution} m"
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    from choral_daemon.cli import main

    sys.exit(main(["map", *sys.argv[1:]]))
