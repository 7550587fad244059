"""Survey frames from a recorded ROS 2 bag (sqlite3 or mcap), read with rosbags.

Topics (by role): ``color`` and ``depth`` (sensor_msgs/Image), ``info``
(sensor_msgs/CameraInfo), ``pose`` (geometry_msgs/PoseStamped: the camera's optical frame in
the world frame) and, unless a segmenter is given, ``probs`` (sensor_msgs/Image with encoding
``32FC<C>`` or ``32FC(<C>)``: C class probabilities per pixel). Each colour image is paired
with the depth, probability, pose and camera-info messages nearest to it in time (header
stamps); colour images without a partner within ``max_dt`` are skipped and counted.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import BagError, FrameError
from .frames import Frame, Intrinsics, pose_matrix
from .segmenters import Segmenter

ROLES = ("color", "depth", "info", "pose", "probs")
#: The message type each role's topic carries.
MESSAGE_TYPES = {
    "color": "sensor_msgs/msg/Image",
    "depth": "sensor_msgs/msg/Image",
    "probs": "sensor_msgs/msg/Image",
    "info": "sensor_msgs/msg/CameraInfo",
    "pose": "geometry_msgs/msg/PoseStamped",
}
_MULTI = re.compile(r"^32FC\(?(\d+)\)?$")


def parse_topics(text: str) -> dict[str, str]:
    """``color=/cam/color,depth=/cam/depth,...`` -> ``{"color": "/cam/color", ...}``."""
    out: dict[str, str] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        role, sep, topic = item.partition("=")
        role = role.strip()
        if not sep or not topic.strip():
            raise BagError(f"--topics: expected ROLE=TOPIC, got {item!r}")
        if role not in ROLES:
            raise BagError(f"--topics: unknown role {role!r} (roles: {', '.join(ROLES)})")
        if role in out:
            raise BagError(f"--topics: role {role!r} given twice")
        out[role] = topic.strip()
    return out


@dataclass(frozen=True, slots=True)
class BagReport:
    """How the bag's messages became frames."""

    frames: int
    skipped: int
    messages: dict[str, int]


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def decode_image(msg: Any, topic: str) -> npt.NDArray[Any]:
    """A sensor_msgs/Image as ``H x W`` or ``H x W x C``: rgb8/bgr8 -> uint8 RGB, 32FC1 -> metres,
    16UC1 -> millimetres converted to metres, 32FC<C> -> float32 channels."""
    enc = str(msg.encoding)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    order = ">" if msg.is_bigendian else "<"
    if enc in ("rgb8", "bgr8"):
        channels, dtype = 3, np.dtype(np.uint8)
    elif enc in ("32FC1", "32FC"):
        channels, dtype = 1, np.dtype(order + "f4")
    elif enc in ("16UC1", "mono16"):
        channels, dtype = 1, np.dtype(order + "u2")
    elif (m := _MULTI.match(enc)) is not None:
        channels, dtype = int(m.group(1)), np.dtype(order + "f4")
    else:
        raise BagError(f"{topic}: unsupported image encoding {enc!r} (rgb8, bgr8, 32FC1, 16UC1, 32FC<C>)")
    row = w * channels * dtype.itemsize
    if h < 1 or w < 1 or step < row or data.size < step * h:
        raise BagError(
            f"{topic}: image of {w}x{h} {enc} needs {row} bytes a row; step {step}, {data.size} bytes"
        )
    rows = data[: step * h].reshape(h, step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels)
    if enc == "bgr8":
        img = img[:, :, ::-1]
    if enc in ("16UC1", "mono16"):
        return img[:, :, 0].astype(np.float64) / 1000.0
    if channels == 1 and dtype.kind == "f":
        return img[:, :, 0].astype(np.float64)
    return np.ascontiguousarray(img.astype(dtype.newbyteorder("=")))


def _nearest(stamps: npt.NDArray[np.int64], t: int) -> int:
    i = int(np.searchsorted(stamps, t))
    if i == 0:
        return 0
    if i == stamps.size:
        return stamps.size - 1
    return i if stamps[i] - t < t - stamps[i - 1] else i - 1


def read_bag(
    path: str | Path,
    topics: Mapping[str, str],
    *,
    segmenter: Segmenter | None = None,
    max_dt: float = 0.05,
    report: list[BagReport] | None = None,
) -> Iterator[Frame]:
    """The bag's frames, in colour-image order. ``report`` (if given) receives a :class:`BagReport`."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    bag = Path(path)
    needed = ["color", "depth", "info", "pose"] + ([] if segmenter is not None else ["probs"])
    missing = [r for r in needed if r not in topics]
    if missing:
        raise BagError(f"--topics lacks role(s) {', '.join(missing)}")
    if not (math.isfinite(max_dt) and max_dt > 0):
        raise BagError(f"max_dt must be a positive number of seconds, got {max_dt}")
    if not bag.exists():
        raise BagError(f"{bag}: bag not found")
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except (AnyReaderError, OSError) as e:
        raise BagError(f"{bag}: cannot open the bag: {e}") from e
    try:
        by_topic = {c.topic: c for c in reader.connections}
        msgs: dict[str, list[Any]] = {}
        for role in needed:
            topic = topics[role]
            conn = by_topic.get(topic)
            if conn is None:
                raise BagError(f"{bag}: no topic {topic!r} ({role}); the bag has {sorted(by_topic)}")
            if conn.msgtype != MESSAGE_TYPES[role]:
                raise BagError(
                    f"{bag}: topic {topic!r} ({role}) is {conn.msgtype}, expected {MESSAGE_TYPES[role]}"
                )
            items: list[Any] = []
            for c, _, raw in reader.messages(connections=[conn]):
                try:
                    items.append(reader.deserialize(raw, c.msgtype))
                except Exception as e:  # rosbags raises several types for corrupt data
                    raise BagError(f"{bag}: cannot decode a message on {topic!r}: {e}") from e
            msgs[role] = items
    finally:
        reader.close()
    yield from frames_from_messages(
        msgs, topics, segmenter=segmenter, max_dt=max_dt, report=report, source=str(bag)
    )


def frames_from_messages(
    messages: Mapping[str, Sequence[Any]],
    topics: Mapping[str, str],
    *,
    segmenter: Segmenter | None = None,
    max_dt: float = 0.05,
    report: list[BagReport] | None = None,
    source: str = "<messages>",
) -> Iterator[Frame]:
    """Frames from decoded survey messages by role (from a bag, or received live), each colour
    image paired with the other roles' messages nearest to it in time."""
    needed = ["color", "depth", "info", "pose"] + ([] if segmenter is not None else ["probs"])
    for role in needed:
        if not messages.get(role):
            raise BagError(f"{source}: topic {topics.get(role, '?')!r} ({role}) has no messages")
    msgs = {r: sorted(((_stamp(m), m) for m in messages[r]), key=lambda x: x[0]) for r in needed}
    stamps = {r: np.array([t for t, _ in v], dtype=np.int64) for r, v in msgs.items()}
    tol = int(max_dt * 1e9)
    frames = skipped = 0
    for t, color in msgs["color"]:
        picks: dict[str, Any] = {}
        ok = True
        for role in needed[1:]:
            j = _nearest(stamps[role], t)
            if role != "info" and abs(int(stamps[role][j]) - t) > tol:
                ok = False
                break
            picks[role] = msgs[role][j][1]
        if not ok:
            skipped += 1
            continue
        rgb = decode_image(color, topics["color"])
        if rgb.ndim != 3 or rgb.dtype != np.uint8:
            raise BagError(
                f"{topics['color']}: the colour topic must be rgb8 or bgr8, got {color.encoding!r}"
            )
        depth = decode_image(picks["depth"], topics["depth"])
        if depth.ndim != 2:
            raise BagError(
                f"{topics['depth']}: the depth topic must be 32FC1 or 16UC1, got {picks['depth'].encoding!r}"
            )
        info = picks["info"]
        k = [float(v) for v in info.k]
        pose_msg = picks["pose"].pose
        try:
            intr = Intrinsics(k[0], k[4], k[2], k[5])
            pose = pose_matrix(
                (pose_msg.position.x, pose_msg.position.y, pose_msg.position.z),
                (
                    pose_msg.orientation.x,
                    pose_msg.orientation.y,
                    pose_msg.orientation.z,
                    pose_msg.orientation.w,
                ),
            )
            if segmenter is not None:
                probs: npt.NDArray[Any] = segmenter.segment(rgb)
            else:
                probs = decode_image(picks["probs"], topics["probs"])
                if probs.ndim != 3 or probs.dtype.kind != "f":
                    raise BagError(
                        f"{topics['probs']}: probabilities must be a 32FC<C> image, "
                        f"got {picks['probs'].encoding!r}"
                    )
            frame = Frame(rgb=rgb, depth=depth, intrinsics=intr, pose=pose, probabilities=probs, stamp_ns=t)
        except FrameError as e:
            raise BagError(f"{source}: the frame at {t} ns ({topics['color']}): {e}") from e
        frames += 1
        yield frame
    if report is not None:
        report.append(BagReport(frames, skipped, {r: len(v) for r, v in msgs.items()}))
