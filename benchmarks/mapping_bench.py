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
3. The live path: frames a second fused from a camera's ROS 2 topics over loopback Zenoh (a
   publisher process sends rendered orchard frames, JPEG CompressedImage colour, 32FC1 depth,
   CameraInfo, PoseStamped and 32FC4 class probabilities, as fast as the receiver's back-pressure
   lets it; the receiver decodes, pairs and fuses them as the daemon's camera survey does) at
   320x240 and 640x480, beside the same frames fused directly (no transport, no decoding): the
   median of three runs each, and the ratio.

    python -m benchmarks.mapping_bench [--frames 40] [--maps orchard,forest,park,cave] [--no-survey]
                                       [--plan-time-limit 10] [--live-frames 30] [--no-live]
"""

from __future__ import annotations

import argparse
import multiprocessing
import pickle
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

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


# -- 3. the live path ----------------------------------------------------------------------------

LIVE_SIZES = (320, 640)
LIVE_TOPICS = {
    "color": "cam/color/image_raw/compressed",
    "depth": "cam/depth",
    "info": "cam/info",
    "pose": "cam/pose",
    "probs": "cam/probs",
}


def live_frames(width: int, n: int) -> list[list[tuple[str, bytes]]]:
    """``n`` orchard frames of ``width`` x 3/4 ``width`` pixels as each frame's (role, CDR) messages,
    from the demo survey's altitude (6.65 m: finer pixels, the same footprint)."""
    from adapters.fake_camera import NADIR_QUATERNION, CameraMessages
    from planners.mapping.simulate import CameraScene

    base = SurveyParams()
    params = SurveyParams(image_width=width, gsd=base.gsd * base.image_width / width)
    scene = CameraScene.of(orchard_grid(), params, np.random.default_rng(0))
    alt = params.altitude(0.1)
    m = CameraMessages()
    out = []
    for i in range(n):
        x, y = 4.0 + 28.0 * i / max(n - 1, 1), 6.0 + 12.0 * (i % 3) / 2.0
        seen = scene.view(x, y, alt)
        assert seen is not None
        rgb, depth, probs = seen
        t = 1_000_000_000 + i * 100_000_000
        out.append(
            [
                ("depth", m.image(t, depth, "32FC1")),
                ("info", m.info(t, scene.width, scene.height, scene.intrinsics)),
                ("pose", m.pose(t, (x, y, alt), NADIR_QUATERNION)),
                ("probs", m.image(t, probs, f"32FC{probs.shape[2]}")),
                ("color", m.compressed(t, rgb, "jpeg")),
            ]
        )
    return out


def _publish(endpoint: str, path: str) -> None:
    """The camera: once the receiver listens, send every frame as fast as it takes them, and
    stay until the receiver leaves."""
    import zenoh

    from adapters.zenoh_ground import ZenohSession

    frames = pickle.loads(Path(path).read_bytes())
    session = zenoh.open(ZenohSession(listen=(endpoint,)).zenoh_config())
    pubs = {
        r: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
        for r, k in LIVE_TOPICS.items()
    }
    deadline = time.monotonic() + 30.0
    while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
        time.sleep(0.02)
    for frame in frames:
        for role, payload in frame:
            pubs[role].put(payload)
    # What was put may still be on its way (the receiver holds it back): stay until it has
    # everything and leaves, or the session's close would discard the rest.
    deadline = time.monotonic() + 120.0
    while any(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    for p in pubs.values():
        p.undeclare()
    session.close()


def live_run(frames: list[list[tuple[str, bytes]]]) -> tuple[float, int]:
    """Frames a second fused from Zenoh (from the first colour image received to the last frame
    fused), and frames dropped."""
    from adapters.sitl import free_port
    from adapters.zenoh_camera import CameraSubscription
    from planners.mapping.bag import frame_of, message_types, pairer_for, pose_of, stamp_ns
    from planners.mapping.live import LiveMapper

    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    topics = {r: "/" + k for r, k in LIVE_TOPICS.items()}
    vmap = VoxelMap(0.1, n_classes=len(orchard_grid().classes))
    mapper = LiveMapper(
        vmap, pairer_for(topics, None), lambda p: frame_of(p, topics), queue_frames=8, block_s=30.0
    )
    done = threading.Event()
    last_fused = [0.0]

    def on_message(role: str, msg: Any) -> None:
        if role == "pose":
            mapper.offer_pose(stamp_ns(msg), pose_of(msg))
        else:
            mapper.offer(role, stamp_ns(msg), msg)

    def work() -> None:
        mapper.run()
        last_fused[0] = time.monotonic()
        done.set()

    sub = CameraSubscription(topics, message_types(compressed=True), on_message, listen=())
    sub.connect = (endpoint,)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.pickle"
        path.write_bytes(pickle.dumps(frames))
        camera = multiprocessing.get_context("spawn").Process(target=_publish, args=(endpoint, str(path)))
        camera.start()
        worker = threading.Thread(target=work, daemon=True)
        worker.start()
        sub.open()
        deadline = time.monotonic() + 120.0
        while mapper.stats().received < len(frames) and time.monotonic() < deadline:
            time.sleep(0.01)
        sub.close()
        mapper.finish()
        done.wait(120.0)
        camera.join(10.0)
        if camera.is_alive():
            camera.terminate()
    s = mapper.stats()
    first = s.first_s or last_fused[0]
    return s.fused / max(last_fused[0] - first, 1e-9), s.dropped


def direct_run(frames: list[list[tuple[str, bytes]]]) -> float:
    """Frames a second fused from the same (decoded, paired) frames, no transport."""
    from rosbags.typesys import Stores, get_typestore

    from planners.mapping.bag import frames_from_messages, message_types

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = message_types(compressed=True)
    msgs: dict[str, list[Any]] = {}
    for frame in frames:
        for role, raw in frame:
            msgs.setdefault(role, []).append(store.deserialize_cdr(raw, types[role]))
    topics = {r: "/" + k for r, k in LIVE_TOPICS.items()}
    decoded = list(frames_from_messages(msgs, topics))
    vmap = VoxelMap(0.1, n_classes=len(orchard_grid().classes))
    start = time.perf_counter()
    for f in decoded:
        vmap.integrate(f)
    return len(decoded) / (time.perf_counter() - start)


def live_rows(n: int, repeats: int = 3) -> list[str]:
    lines = [
        f"{'image':>9} {'frames':>6} {'live fused/s':>12} {'direct fused/s':>14} {'ratio':>6} {'dropped':>7}"
    ]
    for width in LIVE_SIZES:
        frames = live_frames(width, n)
        live, direct, dropped = [], [], 0
        for _ in range(repeats):
            rate, lost = live_run(frames)
            live.append(rate)
            dropped += lost
            direct.append(direct_run(frames))
        lv, dr = statistics.median(live), statistics.median(direct)
        lines.append(
            f"{width:>5}x{width * 3 // 4:<3} {n:>6} {lv:>12.2f} {dr:>14.2f} {lv / dr:>6.3f} {dropped:>7}"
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
    ap.add_argument("--live-frames", type=int, default=30, help="frames per run of the live table")
    ap.add_argument("--no-live", action="store_true", help="skip the live table")
    ap.add_argument("--only-live", action="store_true", help="only the live table")
    args = ap.parse_args(argv)
    print(f"machine: {machine_line(('numpy', 'pyoctomap', 'eclipse-zenoh', 'opencv-python-headless'))}")
    if args.only_live:
        print("\nlive path: frames fused from Zenoh (JPEG colour, depth, info, pose, 4 classes) vs directly")
        for line in live_rows(args.live_frames):
            print(line)
        return 0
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
    if not args.no_live:
        print("\nlive path: frames fused from Zenoh (JPEG colour, depth, info, pose, 4 classes) vs directly")
        for line in live_rows(args.live_frames):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
