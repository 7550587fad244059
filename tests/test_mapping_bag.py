"""A ROS 2 bag written here (rosbags, sqlite3) round-trips into the same map as fusing its frames directly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

from choral_daemon.cli import main
from planners.grid import SemanticGrid, make_grid
from planners.mapping.bag import parse_topics, read_bag
from planners.mapping.collapse import CollapseParams, GridExtent, collapse
from planners.mapping.errors import BagError
from planners.mapping.frames import Frame, PinholeCamera
from planners.mapping.segmenters import NoisySegmenter, confusion_matrix
from planners.mapping.simulate import SimulatedCamera, SimWorld
from planners.mapping.voxels import VoxelMap
from planners.maps import load_map

from .conftest import CLASSES, FREE, OBSTACLE, TASK

TOPICS = "color=/cam/color,depth=/cam/depth,info=/cam/info,pose=/cam/pose,probs=/cam/probs"
CLASS_FILE = """classes:
  - {value: 0, name: free, kind: free}
  - {value: 1, name: obstacle, kind: obstacle}
  - {value: 2, name: rough, kind: terrain}
  - {value: 3, name: task, kind: task}
"""


def survey_frames() -> list[Frame]:
    labels = np.full((20, 30), FREE, dtype=np.uint8)
    labels[5:10, 5:10] = OBSTACLE
    labels[14:16, 20:22] = TASK
    grid = make_grid(labels, CLASSES, resolution=0.1)
    world = SimWorld.from_grid(grid, obstacle_height=1.0, task_height=0.2, ground_z=0.05)
    seg = NoisySegmenter(world.colours, confusion_matrix(4, 0.0), np.random.default_rng(0))
    cam = SimulatedCamera(world, PinholeCamera.from_fov(40, 30, 60.0), seg, np.random.default_rng(0))
    return [
        cam.capture(x, y, 3.0, stamp_ns=i * 100_000_000)
        for i, (x, y) in enumerate([(1.0, 1.0), (1.5, 1.2), (2.0, 1.0), (2.2, 1.4)])
    ]


TOPIC_OF = dict(part.split("=") for part in TOPICS.split(","))
MSGTYPE = {
    "color": "sensor_msgs/msg/Image",
    "depth": "sensor_msgs/msg/Image",
    "probs": "sensor_msgs/msg/Image",
    "info": "sensor_msgs/msg/CameraInfo",
    "pose": "geometry_msgs/msg/PoseStamped",
}


def survey_messages(frames: list[Frame], *, probs_encoding: str = "32FC4") -> list[tuple[str, int, bytes]]:
    """(role, stamp ns, CDR payload) of every message of the frames, as a camera driver sends them."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types

    def header(ns: int) -> object:
        stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return t["std_msgs/msg/Header"](stamp=stamp, frame_id="cam")

    def image(ns: int, arr: np.ndarray, enc: str) -> object:
        h, wd = arr.shape[:2]
        data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
        return t["sensor_msgs/msg/Image"](
            header=header(ns),
            height=h,
            width=wd,
            encoding=enc,
            is_bigendian=0,
            step=data.size // h,
            data=data,
        )

    out = []
    for f in frames:
        ns = f.stamp_ns + 1_000_000_000
        k = f.intrinsics
        assert f.probabilities is not None
        msgs = {
            "color": image(ns, f.rgb, "rgb8"),
            "depth": image(ns + 3_000_000, f.depth.astype(np.float32), "32FC1"),  # 3 ms later
            "probs": image(ns, f.probabilities.astype(np.float32), probs_encoding),
            "info": t["sensor_msgs/msg/CameraInfo"](
                header=header(ns),
                height=f.height,
                width=f.width,
                distortion_model="plumb_bob",
                d=np.zeros(5),
                k=np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], dtype=np.float64),
                r=np.eye(3).ravel(),
                p=np.zeros(12),
                binning_x=0,
                binning_y=0,
                roi=t["sensor_msgs/msg/RegionOfInterest"](
                    x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
                ),
            ),
            "pose": t["geometry_msgs/msg/PoseStamped"](
                header=header(ns),
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=f.pose[0, 3], y=f.pose[1, 3], z=f.pose[2, 3]),
                    orientation=t["geometry_msgs/msg/Quaternion"](x=1.0, y=0.0, z=0.0, w=0.0),
                ),
            ),
        }
        out += [(role, ns, bytes(ts.serialize_cdr(msg, MSGTYPE[role]))) for role, msg in msgs.items()]
    return out


def write_bag(path: Path, frames: list[Frame], *, probs_encoding: str = "32FC4") -> None:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=9) as w:
        conns = {role: w.add_connection(TOPIC_OF[role], MSGTYPE[role], typestore=ts) for role in MSGTYPE}
        for role, ns, raw in survey_messages(frames, probs_encoding=probs_encoding):
            w.write(conns[role], ns, raw)


def expected_map(frames: list[Frame]) -> SemanticGrid:
    direct = VoxelMap(0.1, n_classes=4)
    for f in frames:
        direct.integrate(f)
    return collapse(direct, CLASSES, GridExtent.around(direct), params=CollapseParams(ground_z=0.05))


def test_a_bag_round_trips_into_the_same_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frames = survey_frames()
    bag = tmp_path / "survey_bag"
    write_bag(bag, frames)
    read = list(read_bag(bag, parse_topics(TOPICS)))
    assert len(read) == 4
    assert np.array_equal(read[0].rgb, frames[0].rgb)
    assert np.allclose(read[0].depth, frames[0].depth.astype(np.float32))
    assert np.allclose(read[0].pose, frames[0].pose)
    expected = expected_map(frames)
    (tmp_path / "classes.yaml").write_text(CLASS_FILE)
    out = tmp_path / "map"
    args = ["map", "--bag", str(bag), "--topics", TOPICS, "--classes", str(tmp_path / "classes.yaml")]
    assert main([*args, "--out", str(out), "--resolution", "0.1", "--ground-z", "0.05"]) == 0
    assert "4 frames fused" in capsys.readouterr().out
    got = load_map(out / "map.yaml")
    assert np.array_equal(got.labels, expected.labels)
    assert got.origin == pytest.approx(expected.origin)
    assert (got.labels == OBSTACLE).sum() >= 25 and (got.labels == TASK).sum() >= 1


def test_bag_errors_name_the_topic_and_field(tmp_path: Path) -> None:
    bag = tmp_path / "b"
    write_bag(bag, survey_frames()[:1], probs_encoding="32FC8")
    with pytest.raises(BagError, match=r"/cam/probs: image of 40x30 32FC8 needs 1280 bytes a row; step 640"):
        list(read_bag(bag, parse_topics(TOPICS)))
    with pytest.raises(BagError, match=r"no topic '/cam/other' \(pose\)"):
        list(read_bag(bag, parse_topics(TOPICS.replace("/cam/pose", "/cam/other"))))
    with pytest.raises(BagError, match="lacks role"):
        list(read_bag(bag, parse_topics("color=/cam/color")))
    with pytest.raises(BagError, match="unknown role 'colour'"):
        parse_topics("colour=/x")


@pytest.mark.sitl
def test_a_survey_received_live_over_zenoh_makes_the_same_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A camera publishes its topics on the keys zenoh-bridge-ros2dds uses; ``choral map --zenoh``
    receives them for a while and fuses the same map as the frames fused directly."""
    import socket
    import threading
    import time

    import zenoh

    from adapters.sitl import free_port
    from adapters.zenoh_ground import ZenohSession

    frames = survey_frames()
    port = free_port(socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{port}"
    camera = zenoh.open(ZenohSession(listen=(endpoint,)).zenoh_config())
    publishers = {
        role: camera.declare_publisher(
            TOPIC_OF[role].strip("/"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for role in MSGTYPE
    }
    sent = threading.Event()

    def publish_once_heard() -> None:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not all(
            p.matching_status.matching for p in publishers.values()
        ):
            time.sleep(0.05)
        for role, _, raw in survey_messages(frames):
            publishers[role].put(raw)
        sent.set()

    camera_thread = threading.Thread(target=publish_once_heard, daemon=True)
    camera_thread.start()
    try:
        (tmp_path / "classes.yaml").write_text(CLASS_FILE)
        out = tmp_path / "map"
        args = ["map", "--zenoh", endpoint, "--topics", TOPICS, "--classes", str(tmp_path / "classes.yaml")]
        opts = ["--out", str(out), "--resolution", "0.1", "--ground-z", "0.05", "--duration", "4"]
        assert main([*args, *opts]) == 0
        assert sent.is_set(), "the receiver never subscribed"
    finally:
        camera_thread.join(timeout=25.0)
        for p in publishers.values():
            p.undeclare()
        camera.close()
    assert "4 frames fused" in capsys.readouterr().out
    got, expected = load_map(out / "map.yaml"), expected_map(frames)
    assert np.array_equal(got.labels, expected.labels)
    assert got.origin == pytest.approx(expected.origin)
