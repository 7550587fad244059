"""Pairing a camera's messages as a real camera delivers them: out of order, a depth frame
without its colour, a colour frame without its depth, poses at their own rate, a camera that
stops; and the live mapper's bounded queue."""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from planners.mapping.bag import frame_of, frames_from_messages, pose_of, stamp_ns
from planners.mapping.collapse import CollapseParams, GridExtent, collapse
from planners.mapping.errors import BagError, MappingError
from planners.mapping.frames import Frame
from planners.mapping.live import LiveMapper
from planners.mapping.pairing import FramePairer, FrameParts, Pose, interpolate
from planners.mapping.voxels import VoxelMap

from .conftest import CLASSES
from .test_mapping_bag import MSGTYPE, TOPIC_OF, expected_map, survey_frames, survey_messages

MS = 1_000_000
NADIR = (1.0, 0.0, 0.0, 0.0)


def pose(x: float) -> Pose:
    return Pose((x, 0.0, 3.0), NADIR)


def feed(pairer: FramePairer, items: list[tuple[str, int]]) -> list[FrameParts]:
    """Feed (role, stamp in ms) items; each image's message is its own stamp."""
    out: list[FrameParts] = []
    for role, t in items:
        if role == "pose":
            out += pairer.add_pose(t * MS, pose(t / 1000))
        else:
            out += pairer.add(role, t * MS, (role, t))
    return out


def frame_at(t: int) -> list[tuple[str, int]]:
    return [("color", t), ("depth", t), ("info", t), ("pose", t)]


def test_a_frame_is_paired_whatever_order_its_messages_arrive_in() -> None:
    base = frame_at(100)
    for order in ([0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2], [2, 0, 3, 1]):
        pairer = FramePairer(("depth",))
        out = feed(pairer, [base[i] for i in order])
        assert [p.stamp_ns for p in out] == [100 * MS]
        assert out[0].color == ("color", 100) and out[0].partners["depth"] == ("depth", 100)
        assert pairer.counts.paired == 1 and pairer.counts.unpaired == 0


def test_frames_come_out_in_stamp_order_when_they_arrive_out_of_order() -> None:
    rng = random.Random(0)
    items = [m for t in range(100, 1100, 100) for m in frame_at(t)]
    for _ in range(20):
        shuffled = items[:]
        # Swap whole frames and shuffle within them, as a camera's topics arrive.
        frames = [shuffled[i : i + 4] for i in range(0, len(shuffled), 4)]
        for i in range(len(frames) - 1):
            if rng.random() < 0.4:
                frames[i], frames[i + 1] = frames[i + 1], frames[i]
        for f in frames:
            rng.shuffle(f)
        pairer = FramePairer(("depth",))
        out = feed(pairer, [m for f in frames for m in f]) + pairer.flush()
        stamps = [p.stamp_ns // MS for p in out]
        assert sorted(stamps) == list(range(100, 1100, 100))
        assert stamps == sorted(stamps) or pairer.counts.late > 0
        assert all(p.partners["depth"][1] == p.stamp_ns // MS for p in out)


def test_a_depth_frame_without_its_colour_is_counted_and_does_not_hold_the_others() -> None:
    pairer = FramePairer(("depth",), window_s=0.5)
    items = [*frame_at(100), ("depth", 200), *frame_at(300), *frame_at(400)]
    out = feed(pairer, items) + pairer.flush()
    assert [p.stamp_ns // MS for p in out] == [100, 300, 400]
    assert pairer.counts.unused == {"depth": 1} and pairer.counts.unpaired == 0


def test_a_colour_frame_without_its_depth_is_unpaired_once_newer_frames_have_come() -> None:
    pairer = FramePairer(("depth",), max_dt_s=0.03)
    out = feed(pairer, [("color", 100), ("info", 100), ("pose", 100)])
    assert out == [] and pairer.pending == 1  # its depth may still come
    assert feed(pairer, frame_at(200)) == []  # frame 200 is complete, but waits for 100
    out = feed(pairer, frame_at(300))  # two newer frames: 100's depth is not on its way
    assert [p.stamp_ns // MS for p in out] == [200, 300]
    assert pairer.counts.unpaired == 1 and pairer.counts.unpaired_why == {"no depth": 1}


def test_partners_are_the_nearest_within_max_dt_and_used_once() -> None:
    pairer = FramePairer(("depth",), max_dt_s=0.05)
    items = [("info", 0), ("pose", 0), ("pose", 500)]
    items += [("color", 100), ("depth", 103), ("color", 200), ("depth", 190), ("depth", 260), ("color", 400)]
    out = feed(pairer, items) + pairer.flush()
    assert [(p.stamp_ns // MS, p.partners["depth"][1]) for p in out] == [(100, 103), (200, 190)]
    assert pairer.counts.unpaired_why == {"no depth": 1}  # 400: nothing within 50 ms
    assert pairer.counts.unused == {"depth": 1}  # 260 was never the nearest


def test_poses_are_interpolated_between_reports_and_needed() -> None:
    pairer = FramePairer(("depth",), pose_gap_s=0.5)
    out = feed(pairer, [("color", 250), ("depth", 250), ("info", 0), ("pose", 100), ("pose", 400)])
    (p,) = out + pairer.flush()
    assert p.pose.position == pytest.approx((0.25, 0.0, 3.0))
    # Too far apart to interpolate, and neither within max_dt: no pose.
    pairer = FramePairer(("depth",), pose_gap_s=0.2)
    feed(pairer, [("color", 250), ("depth", 250), ("info", 0), ("pose", 0), ("pose", 500)])
    assert pairer.flush() == []
    assert pairer.counts.unpaired_why == {"no pose": 1}
    half = interpolate(Pose((0, 0, 0), (0, 0, 0, 1)), Pose((2, 0, 0), (0, 0, 1, 0)), 0.5)
    assert half.position == (1, 0, 0) and half.orientation == pytest.approx((0, 0, 2**-0.5, 2**-0.5))


def test_a_camera_that_stops_leaves_nothing_waiting_after_flush() -> None:
    pairer = FramePairer(("depth",))
    feed(pairer, [*frame_at(100), ("color", 200), ("info", 200)])
    assert pairer.pending == 1
    assert pairer.flush() == [] and pairer.pending == 0
    assert pairer.counts.unpaired == 1 and pairer.counts.paired == 1


def test_pairer_settings_are_checked() -> None:
    with pytest.raises(MappingError, match="unknown partner role"):
        FramePairer(("colour",))
    with pytest.raises(MappingError, match="max_dt_s must be a positive"):
        FramePairer(max_dt_s=0.0)
    with pytest.raises(MappingError, match="unexpected role"):
        FramePairer(("depth",)).add("probs", 0, None)


# -- decoded messages: live (any order, through the mapper) and offline give the same map ------


def decoded(shuffle: int | None = None) -> Iterator[tuple[str, Any]]:
    """The survey's messages; ``shuffle``: each frame's in a random order, and now and then a
    frame after the next one, as a camera's topics arrive."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    frames: list[list[tuple[str, Any]]] = []
    for role, _, raw in survey_messages(survey_frames()):
        if role == "color":
            frames.append([])
        frames[-1].append((role, store.deserialize_cdr(raw, MSGTYPE[role])))
    if shuffle is not None:
        rng = random.Random(shuffle)
        for f in frames:
            rng.shuffle(f)
        for i in range(len(frames) - 1):
            if rng.random() < 0.5:
                frames[i], frames[i + 1] = frames[i + 1], frames[i]
    for f in frames:
        yield from f


def offer_all(mapper: LiveMapper, messages: Iterator[tuple[str, Any]]) -> None:
    """Offer each message to the mapper as a camera's receiving thread does."""
    for role, msg in messages:
        if role == "pose":
            mapper.offer_pose(stamp_ns(msg), pose_of(msg))
        else:
            mapper.offer(role, stamp_ns(msg), msg)


def live_map(messages: Iterator[tuple[str, Any]], **kw: Any) -> tuple[VoxelMap, LiveMapper]:
    vmap = VoxelMap(0.1, n_classes=4)
    mapper = LiveMapper(
        vmap,
        FramePairer(("depth", "probs"), window_s=10.0),
        lambda parts: frame_of(parts, TOPIC_OF),
        **kw,
    )
    worker = threading.Thread(target=mapper.run)
    worker.start()
    offer_all(mapper, messages)
    mapper.finish()
    worker.join(timeout=30)
    assert not worker.is_alive()
    return vmap, mapper


@pytest.mark.parametrize("shuffle", [None, 1, 2, 3])
def test_a_survey_fused_live_in_any_order_makes_the_offline_map(shuffle: int | None) -> None:
    vmap, mapper = live_map(decoded(shuffle))
    s = mapper.stats()
    assert s.received == s.paired == s.fused == 4 and s.dropped == s.unpaired == s.failed == 0
    got = collapse(vmap, CLASSES, GridExtent.around(vmap), params=CollapseParams(ground_z=0.05))
    assert np.array_equal(got.labels, expected_map(survey_frames()).labels)
    msgs: dict[str, list[Any]] = {}
    for role, msg in decoded():
        msgs.setdefault(role, []).append(msg)
    offline = list(frames_from_messages(msgs, TOPIC_OF))
    assert [f.stamp_ns for f in offline] == sorted(f.stamp_ns for f in offline) and len(offline) == 4


def test_a_full_queue_holds_the_producer_back_then_drops_and_counts() -> None:
    release = threading.Event()

    def slow(parts: FrameParts) -> Frame:
        release.wait(5.0)
        return frame_of(parts, TOPIC_OF)

    vmap = VoxelMap(0.1, n_classes=4)
    mapper = LiveMapper(vmap, FramePairer(("depth", "probs")), slow, queue_frames=1, block_s=0.05)
    worker = threading.Thread(target=mapper.run)
    worker.start()
    offer_all(mapper, decoded())
    start = time.monotonic()
    finishing = threading.Thread(target=mapper.finish)  # the last frames are paired here
    finishing.start()
    time.sleep(0.3)
    held = time.monotonic() - start
    release.set()
    finishing.join(timeout=30)
    worker.join(timeout=30)
    s = mapper.stats()
    # One frame being fused, one queued, the rest dropped after waiting for room.
    assert s.dropped >= 1 and s.fused + s.dropped == 4 and held >= 0.05


def test_counts_are_read_at_once_while_a_producer_waits_for_room() -> None:
    """A receiving thread held back by a full queue must not hold back whoever reads the counts
    (the daemon's event loop watches the camera with them)."""
    release = threading.Event()

    def slow(parts: FrameParts) -> Frame:
        release.wait(10.0)
        return frame_of(parts, TOPIC_OF)

    mapper = LiveMapper(
        VoxelMap(0.1, n_classes=4), FramePairer(("depth", "probs")), slow, queue_frames=1, block_s=5.0
    )
    worker = threading.Thread(target=mapper.run)
    worker.start()

    def produce() -> None:
        offer_all(mapper, decoded())
        mapper.finish()  # the last frames are paired here, and wait for room

    producer = threading.Thread(target=produce)
    producer.start()
    deadline = time.monotonic() + 5.0
    while mapper.stats().queued < 1 and time.monotonic() < deadline:  # one fusing, one queued
        time.sleep(0.01)
    time.sleep(0.2)  # the producer is now waiting for room with the next frame
    assert producer.is_alive()
    start = time.monotonic()
    s = mapper.stats()
    assert time.monotonic() - start < 1.0, "stats() waited for room in the queue"
    assert s.queued == 1 and s.fused == 0
    release.set()
    producer.join(timeout=30)
    worker.join(timeout=30)
    assert mapper.stats().fused == 4 and mapper.stats().dropped == 0


def test_frames_that_cannot_be_built_are_counted_with_the_first_reason() -> None:
    def broken(parts: FrameParts) -> Frame:
        raise BagError("cannot decode a CompressedImage of format 'jpeg'")

    mapper = LiveMapper(VoxelMap(0.1, n_classes=4), FramePairer(("depth", "probs")), broken)
    worker = threading.Thread(target=mapper.run)
    worker.start()
    offer_all(mapper, decoded())
    mapper.finish()
    worker.join(timeout=30)
    s = mapper.stats()
    assert s.failed == 4 and s.fused == 0 and "CompressedImage" in s.error


def test_a_stopped_mapper_ends_after_its_frame() -> None:
    mapper = LiveMapper(VoxelMap(0.1, n_classes=4), FramePairer(("depth",)), lambda p: frame_of(p, TOPIC_OF))
    worker = threading.Thread(target=mapper.run)
    worker.start()
    mapper.stop()
    worker.join(timeout=5)
    assert not worker.is_alive()
    mapper.offer("color", 0, None)  # ignored once stopped
    assert mapper.stats().received == 0
