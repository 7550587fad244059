"""Survey frames from a recorded ROS 2 bag (sqlite3 or mcap), read with rosbags.

Topics (by role): ``color`` (sensor_msgs/Image, or sensor_msgs/CompressedImage as JPEG or PNG
with ``compressed``), ``depth`` (sensor_msgs/Image), ``info`` (sensor_msgs/CameraInfo), ``pose``
(geometry_msgs/PoseStamped: the camera's optical frame in the world frame) and, unless a
segmenter is given, ``probs`` (sensor_msgs/Image with encoding ``32FC<C>`` or ``32FC(<C>)``: C
class probabilities per pixel) or ``embeddings`` (the same with D embedding channels). The
messages are paired into frames by their header stamps (:class:`~.pairing.FramePairer`, as a
live survey is); colour images without partners within ``max_dt`` are skipped and counted.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import BagError, FrameError
from .frames import Frame, Intrinsics, pose_matrix
from .pairing import FramePairer, FrameParts, PairingCounts, Pose
from .segmenters import Segmenter

ROLES = ("color", "depth", "info", "pose", "probs", "embeddings")
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
#: The message type each role's topic carries (the colour topic may be :data:`COMPRESSED`).
MESSAGE_TYPES = {
    "color": IMAGE,
    "depth": IMAGE,
    "probs": IMAGE,
    "embeddings": IMAGE,
    "info": "sensor_msgs/msg/CameraInfo",
    "pose": "geometry_msgs/msg/PoseStamped",
}


def message_types(*, compressed: bool = False) -> dict[str, str]:
    """Each role's message type; ``compressed``: the colour topic is a CompressedImage."""
    return {**MESSAGE_TYPES, "color": COMPRESSED if compressed else IMAGE}


def semantic_role(topics: Mapping[str, str], segmenter: Segmenter | None) -> str | None:
    """The role that carries the frames' semantics: none with a segmenter, else probs or
    embeddings (whichever is given)."""
    if segmenter is not None:
        return None
    given = [r for r in ("probs", "embeddings") if r in topics]
    if len(given) > 1:
        raise BagError("--topics: give probs or embeddings, not both")
    return given[0] if given else "probs"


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
    """How the bag's messages became frames: ``skipped`` colour images had no partners
    (``why`` says which), ``unused`` messages of other roles paired with no colour image."""

    frames: int
    skipped: int
    messages: dict[str, int]
    why: dict[str, int] | None = None
    unused: dict[str, int] | None = None


def stamp_ns(msg: Any) -> int:
    """A message's header stamp in nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


_stamp = stamp_ns


def pose_of(msg: Any) -> Pose:
    """A geometry_msgs/PoseStamped's pose."""
    p, q = msg.pose.position, msg.pose.orientation
    return Pose((float(p.x), float(p.y), float(p.z)), (float(q.x), float(q.y), float(q.z), float(q.w)))


def decode_color(msg: Any, topic: str) -> npt.NDArray[np.uint8]:
    """A colour image as ``H x W x 3`` uint8 RGB: a sensor_msgs/Image (rgb8, bgr8) or a
    CompressedImage (JPEG or PNG, decoded with OpenCV)."""
    if hasattr(msg, "format"):
        import cv2

        data = np.asarray(msg.data, dtype=np.uint8)
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if bgr is None or bgr.ndim != 3:
            raise BagError(f"{topic}: cannot decode a CompressedImage of format {str(msg.format)!r}")
        return np.ascontiguousarray(bgr[:, :, ::-1])
    rgb = decode_image(msg, topic)
    if rgb.ndim != 3 or rgb.dtype != np.uint8:
        raise BagError(f"{topic}: the colour topic must be rgb8 or bgr8, got {msg.encoding!r}")
    return rgb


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
    sem = semantic_role(topics, segmenter)
    needed = ["color", "depth", "info", "pose"] + ([] if sem is None else [sem])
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
            allowed = (IMAGE, COMPRESSED) if role == "color" else (MESSAGE_TYPES[role],)
            if conn.msgtype not in allowed:
                raise BagError(
                    f"{bag}: topic {topic!r} ({role}) is {conn.msgtype}, expected {' or '.join(allowed)}"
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


def frame_of(
    parts: FrameParts,
    topics: Mapping[str, str],
    *,
    segmenter: Segmenter | None = None,
    embeddings: bool = False,
    source: str = "<messages>",
) -> Frame:
    """The frame of one set of paired messages: images decoded, semantics from the segmenter (or
    the probs or embeddings topic), intrinsics from the camera info. ``embeddings``: the
    segmenter's output (or the topic) is per-pixel embeddings."""
    rgb = decode_color(parts.color, topics.get("color", "color"))
    depth_msg = parts.partners["depth"]
    depth = decode_image(depth_msg, topics.get("depth", "depth"))
    if depth.ndim != 2:
        raise BagError(
            f"{topics.get('depth', 'depth')}: the depth topic must be 32FC1 or 16UC1, "
            f"got {depth_msg.encoding!r}"
        )
    if depth.shape != rgb.shape[:2]:
        raise BagError(
            f"{source}: the frame at {parts.stamp_ns} ns: depth is {depth.shape[1]}x{depth.shape[0]}, "
            f"colour {rgb.shape[1]}x{rgb.shape[0]}; give depth aligned to the colour image"
        )
    k = [float(v) for v in parts.info.k]
    try:
        intr = Intrinsics(k[0], k[4], k[2], k[5])
        pose = pose_matrix(parts.pose.position, parts.pose.orientation)
        if segmenter is not None:
            sem: npt.NDArray[Any] = segmenter.segment(rgb)
        else:
            role = "embeddings" if embeddings else "probs"
            msg = parts.partners[role]
            sem = decode_image(msg, topics.get(role, role))
            if sem.ndim != 3 or sem.dtype.kind != "f":
                what = "embeddings" if embeddings else "probabilities"
                raise BagError(
                    f"{topics.get(role, role)}: {what} must be a 32FC<C> image, got {msg.encoding!r}"
                )
        if embeddings:
            return Frame(
                rgb=rgb, depth=depth, intrinsics=intr, pose=pose, embeddings=sem, stamp_ns=parts.stamp_ns
            )
        return Frame(
            rgb=rgb, depth=depth, intrinsics=intr, pose=pose, probabilities=sem, stamp_ns=parts.stamp_ns
        )
    except FrameError as e:
        raise BagError(
            f"{source}: the frame at {parts.stamp_ns} ns ({topics.get('color', 'color')}): {e}"
        ) from e


def pairer_for(
    topics: Mapping[str, str], segmenter: Segmenter | None, *, max_dt: float = 0.05, **kw: Any
) -> FramePairer:
    """The pairer for a survey's topics: depth always, and the semantic topic without a segmenter."""
    role = semantic_role(topics, segmenter)
    return FramePairer(("depth",) if role is None else ("depth", role), max_dt_s=max_dt, **kw)


def _feed(pairer: FramePairer, role: str, msg: Any) -> list[FrameParts]:
    if role == "pose":
        return pairer.add_pose(stamp_ns(msg), pose_of(msg))
    return pairer.add(role, stamp_ns(msg), msg)


def report_of(counts: PairingCounts) -> BagReport:
    return BagReport(
        counts.paired, counts.unpaired, dict(counts.received), dict(counts.unpaired_why), dict(counts.unused)
    )


def frames_from_messages(
    messages: Mapping[str, Sequence[Any]],
    topics: Mapping[str, str],
    *,
    segmenter: Segmenter | None = None,
    max_dt: float = 0.05,
    report: list[BagReport] | None = None,
    source: str = "<messages>",
    embeddings: bool | None = None,
) -> Iterator[Frame]:
    """Frames from decoded survey messages by role (from a bag, or received live), paired as a
    live survey pairs them, fed in stamp order."""
    if not (math.isfinite(max_dt) and max_dt > 0):
        raise BagError(f"max_dt must be a positive number of seconds, got {max_dt}")
    sem = semantic_role(topics, segmenter)
    needed = ["color", "depth", "info", "pose"] + ([] if sem is None else [sem])
    for role in needed:
        if not messages.get(role):
            raise BagError(f"{source}: topic {topics.get(role, '?')!r} ({role}) has no messages")
    if embeddings is None:
        embeddings = sem == "embeddings"
    order = {r: i for i, r in enumerate(["info", "pose", "depth", "probs", "embeddings", "color"])}
    stream: Iterable[tuple[int, int, str, Any]] = sorted(
        ((stamp_ns(m), order[r], r, m) for r in needed for m in messages[r]), key=lambda x: (x[0], x[1])
    )
    pairer = FramePairer(("depth",) if sem is None else ("depth", sem), max_dt_s=max_dt)
    for _, _, role, msg in stream:
        for parts in _feed(pairer, role, msg):
            yield frame_of(parts, topics, segmenter=segmenter, embeddings=embeddings, source=source)
    for parts in pairer.flush():
        yield frame_of(parts, topics, segmenter=segmenter, embeddings=embeddings, source=source)
    if report is not None:
        report.append(report_of(pairer.counts))
