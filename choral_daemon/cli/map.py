"""``choral map``: build a planning map from a survey (a simulated flight, a recorded ROS 2 bag,
or a camera's topics received live over Zenoh).

    choral map --simulate MAP [--resolution R] --out DIR [--seed N] [--noise P]
    choral map --bag PATH --topics color=...,depth=...,info=...,pose=...[,probs=...|,embeddings=...]
               --classes FILE [--model SEG.onnx ...] [--class-embeddings FILE] --out DIR
    choral map --zenoh ENDPOINT --topics ... --classes FILE --out DIR [--duration S] [--frames N]

A live survey is fused as its frames arrive and stops after ``--duration`` seconds, ``--frames``
frames or on SIGINT (Ctrl-C), writing what it has.

Both write ``DIR/map.yaml`` + ``DIR/map.png`` (with the class table) for ``choral plan``.
Imports stay inside the functions so that ``choral --help`` starts fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from adapters.argtypes import fraction as _fraction
from adapters.argtypes import positive as _positive

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from planners.mapping.segmenters import Segmenter
    from planners.mapping.voxels import VoxelMap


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
        "(e.g. tcp/127.0.0.1:7447; repeatable), fusing frames as they arrive until --duration, "
        "--frames or Ctrl-C",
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
        help="ROLE=TOPIC pairs, comma-separated; roles color, depth, info, pose, and probs (class "
        "probabilities) or embeddings (per-pixel embeddings, with --class-embeddings); neither with --model",
    )
    bag.add_argument(
        "--compressed",
        action="store_true",
        help="with --zenoh: the colour topic is sensor_msgs/CompressedImage (a bag says so itself)",
    )
    bag.add_argument(
        "--classes",
        type=Path,
        help="YAML file with 'classes: [{value, name, kind}, ...]' in the order of the probability channels",
    )
    bag.add_argument("--model", type=Path, help="ONNX segmentation model to run on the colour images")
    bag.add_argument(
        "--model-output",
        choices=["probabilities", "logits", "embeddings"],
        default="probabilities",
        help="what the model gives per pixel (logits: a softmax is applied; default probabilities)",
    )
    bag.add_argument("--model-mean", type=_triple, default=(0.0, 0.0, 0.0), metavar="R,G,B")
    bag.add_argument("--model-std", type=_triple, default=(1.0, 1.0, 1.0), metavar="R,G,B")
    bag.add_argument(
        "--model-classes",
        type=_names,
        default=(),
        metavar="NAMES",
        help="the model's classes in output order, comma-separated (default: the class table's)",
    )
    bag.add_argument(
        "--class-map",
        type=_pairs,
        default={},
        metavar="MODEL=MAP,...",
        help="model classes to map classes (default: by name)",
    )
    bag.add_argument(
        "--class-embeddings",
        type=Path,
        metavar="FILE",
        help="YAML mapping of each class name to its text embedding: an embedding map, labelled by "
        "cosine similarity (with an embeddings topic or --model-output embeddings)",
    )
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
    bag.add_argument("--frames", type=int, metavar="N", help="with --zenoh: stop once N frames are fused")


def _triple(text: str) -> tuple[float, float, float]:
    try:
        a, b, c = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers R,G,B, got {text!r}") from None
    return a, b, c


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _pairs(text: str) -> dict[str, str]:
    out = {}
    for item in _names(text):
        a, sep, b = item.partition("=")
        if not sep or not a.strip() or not b.strip():
            raise argparse.ArgumentTypeError(f"expected MODEL=MAP pairs, got {item!r}")
        out[a.strip()] = b.strip()
    return out


def run(args: argparse.Namespace) -> int:
    if args.simulate is not None:
        return _run_simulate(args)
    return _run_messages(args)


def load_world(spec: str, resolution: float | None) -> object:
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

    grid = load_world(args.simulate, args.resolution)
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


def _read_yaml(path: Path, what: str) -> object:
    import yaml

    from planners.errors import MapError

    try:
        return yaml.safe_load(path.read_text())
    except OSError as e:
        raise MapError(f"{path}: cannot read {what}: {e.strerror or e}") from e
    except yaml.YAMLError as e:
        raise MapError(f"{path}: not valid YAML: {e}") from e


def class_embeddings_of(doc: object, names: Sequence[str], source: str) -> npt.NDArray[np.float64]:
    """The ``len(names) x D`` text embeddings of the classes, from a mapping of class name to a
    list of numbers; every class needs one, all of one length."""
    import numpy as np

    from planners.mapping.errors import MappingError

    if not isinstance(doc, dict) or not all(isinstance(k, str) for k in doc):
        raise MappingError(f"{source}: expected a mapping of class names to lists of numbers")
    missing = [n for n in names if n not in doc]
    unknown = sorted(set(doc) - set(names))
    if missing or unknown:
        raise MappingError(
            f"{source}: class embeddings must name every class ({', '.join(names)}); "
            f"missing: {missing or 'none'}, unknown: {unknown or 'none'}"
        )
    rows = []
    for n in names:
        v = doc[n]
        if not (
            isinstance(v, list)
            and v
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        ):
            raise MappingError(f"{source}: {n}: expected a non-empty list of numbers")
        rows.append([float(x) for x in v])
    if len({len(r) for r in rows}) != 1:
        raise MappingError(f"{source}: every class embedding must have the same length")
    t = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(t).all() or (np.linalg.norm(t, axis=1) == 0).any():
        raise MappingError(f"{source}: class embeddings must be finite and non-zero")
    return t


def _run_messages(args: argparse.Namespace) -> int:
    """A map from a recorded bag or from a survey received live over Zenoh."""
    from planners.errors import MapError
    from planners.mapping.bag import BagReport, parse_topics, read_bag, semantic_role
    from planners.mapping.collapse import CollapseParams, GridExtent, collapse
    from planners.mapping.errors import MappingError
    from planners.mapping.segmenters import onnx_segmenter
    from planners.mapping.voxels import OccupancyParams, VoxelMap
    from planners.maps import parse_classes, save_map

    source = str(args.bag) if args.bag is not None else "zenoh " + ",".join(args.zenoh)
    if args.topics is None or args.classes is None:
        raise MappingError(f"--{'bag' if args.bag is not None else 'zenoh'} needs --topics and --classes")
    topics = parse_topics(args.topics)
    doc = _read_yaml(args.classes, "the class table")
    if not isinstance(doc, dict) or "classes" not in doc:
        raise MapError(f"{args.classes}: expected a mapping with a 'classes' list")
    classes = parse_classes(doc["classes"], str(args.classes))
    names = [c.name for c in classes]
    class_emb = None
    if args.class_embeddings is not None:
        class_emb = class_embeddings_of(
            _read_yaml(args.class_embeddings, "the class embeddings"), names, str(args.class_embeddings)
        )
    embeddings = class_emb is not None
    segmenter: Segmenter | None = None
    if args.model is not None:
        if embeddings != (args.model_output == "embeddings"):
            raise MappingError("--model-output embeddings and --class-embeddings go together")
        segmenter = onnx_segmenter(
            args.model,
            names,
            mean=args.model_mean,
            std=args.model_std,
            output=args.model_output,
            model_classes=args.model_classes,
            class_map=args.class_map,
            embedding_dim=None if class_emb is None else class_emb.shape[1],
        )
    elif embeddings and "embeddings" not in topics:
        raise MappingError("--class-embeddings needs an embeddings topic in --topics (or --model)")
    elif not embeddings and "embeddings" in topics:
        raise MappingError("an embeddings topic needs --class-embeddings")
    semantic_role(topics, segmenter)  # probs and embeddings together are refused here
    vmap = VoxelMap(
        args.resolution or 0.1,
        n_classes=None if embeddings else len(classes),
        embedding_dim=None if class_emb is None else int(class_emb.shape[1]),
        occupancy=OccupancyParams(max_range=args.max_range),
    )
    report: list[BagReport] = []
    if args.bag is not None:
        frames = read_bag(args.bag, topics, segmenter=segmenter, max_dt=args.max_dt, report=report)
        for frame in frames:
            vmap.integrate(frame)
        r = report[0] if report else BagReport(0, 0, {})
        fused, skipped, extra = r.frames, r.skipped, ""
    else:
        fused, skipped, extra = _receive(args, topics, segmenter, vmap, embeddings, source)
    if fused == 0:
        raise MappingError(f"{source}: no frame could be paired (colour images skipped: {skipped}){extra}")
    grid = collapse(
        vmap,
        classes,
        GridExtent.around(vmap),
        params=CollapseParams(height_threshold=args.height_threshold, ground_z=args.ground_z),
        class_embeddings=class_emb,
        source=source,
    )
    path = save_map(grid, args.out)
    print(
        f"{source}: {fused} frames fused ({skipped} colour images without partners{extra}), "
        f"{vmap.n_blocks} voxel blocks; grid {grid.width}x{grid.height} at {grid.resolution} m"
    )
    print(f"wrote {path}")
    return 0


def _receive(
    args: argparse.Namespace,
    topics: dict[str, str],
    segmenter: Segmenter | None,
    vmap: VoxelMap,
    embeddings: bool,
    source: str,
) -> tuple[int, int, str]:
    """Fuse the frames received live until the duration, the frame count or Ctrl-C; (frames
    fused, colour images unpaired, a note of drops and failures)."""
    import threading
    import time

    from adapters.zenoh_camera import CameraStreamError, CameraSubscription
    from planners.mapping.bag import frame_of, message_types, pairer_for, pose_of, semantic_role, stamp_ns
    from planners.mapping.errors import MappingError
    from planners.mapping.live import LiveMapper

    sem = semantic_role(topics, segmenter)
    roles = {r: t for r, t in topics.items() if r in ("color", "depth", "info", "pose") or r == sem}
    missing = [r for r in ("color", "depth", "info", "pose", *([sem] if sem else [])) if r not in roles]
    if missing:
        raise MappingError(f"--topics lacks role(s) {', '.join(missing)}")
    mapper = LiveMapper(
        vmap,
        pairer_for(topics, segmenter, max_dt=args.max_dt),
        lambda parts: frame_of(parts, topics, segmenter=segmenter, embeddings=embeddings, source=source),
        queue_frames=16,
        block_s=0.5,
    )

    def on_message(role: str, msg: object) -> None:
        if role == "pose":
            mapper.offer_pose(stamp_ns(msg), pose_of(msg))
        else:
            mapper.offer(role, stamp_ns(msg), msg)

    subscription = CameraSubscription(
        roles, message_types(compressed=args.compressed), on_message, connect=args.zenoh
    )
    worker = threading.Thread(target=mapper.run, name="fusion", daemon=True)
    worker.start()
    until = f"{args.duration:g} s" + ("" if args.frames is None else f" or {args.frames} frames")
    print(f"listening on {source} for {until} (Ctrl-C writes what it has) ...", flush=True)
    try:
        subscription.open()
    except CameraStreamError as e:
        mapper.stop()
        raise MappingError(f"{source}: {e}") from None
    deadline = time.monotonic() + args.duration
    try:
        while time.monotonic() < deadline:
            if args.frames is not None and mapper.stats().fused >= args.frames:
                break
            time.sleep(0.05)
    except KeyboardInterrupt:
        print("interrupted: writing the map so far", flush=True)
    finally:
        subscription.close()
        mapper.finish()
        worker.join()
    stats = mapper.stats()
    extra = f", {stats.dropped} dropped" if stats.dropped else ""
    if stats.failed:
        extra += f", {stats.failed} failed: {stats.error}"
    if subscription.error:
        extra += f"; {subscription.error}"
    return stats.fused, stats.unpaired, extra


if __name__ == "__main__":
    from choral_daemon.cli import main

    sys.exit(main(["map", *sys.argv[1:]]))
