"""Live survey frames over Zenoh: the camera's ROS 2 topics as zenoh-bridge-ros2dds carries them.

The roles and message types are those of a recorded survey (``planners.mapping.bag``):
colour, depth and class probabilities as sensor_msgs/Image, sensor_msgs/CameraInfo and
geometry_msgs/PoseStamped, in ROS 2 CDR. :func:`receive_survey` listens for a while and returns
the decoded messages by role, for :func:`planners.mapping.bag.frames_from_messages` to pair.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

from .ros_messages import ros_key
from .zenoh_ground import ZenohSession


class SurveyStreamError(Exception):
    """The live survey could not be received."""


def receive_survey(
    topics: Mapping[str, str],
    message_types: Mapping[str, str],
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    duration_s: float,
) -> dict[str, list[Any]]:
    """Subscribe to each role's topic (a ROS name, e.g. ``/uav1/camera/color``) for ``duration_s``
    wall seconds; the messages received on each, decoded. Undecodable payloads are an error
    naming the topic."""
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    if not (connect or listen):
        raise SurveyStreamError("give at least one Zenoh endpoint to connect to or listen on")
    store = get_typestore(Stores.ROS2_HUMBLE)
    received: dict[str, list[bytes]] = {role: [] for role in topics}
    lock = threading.Lock()

    def keep(role: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                received[role].append(sample.payload.to_bytes())

        return zenoh.handlers.Callback(on_sample, indirect=False)

    config = ZenohSession(connect=connect, listen=listen).zenoh_config()
    try:
        session = zenoh.open(config)
    except zenoh.ZError as e:  # a malformed endpoint, or a port it cannot listen on
        raise SurveyStreamError(f"cannot open a Zenoh session on {list(connect) + list(listen)}: {e}") from e
    try:
        subscribers = [
            session.declare_subscriber(ros_key("", topic), keep(role)) for role, topic in topics.items()
        ]
        time.sleep(duration_s)
        for sub in subscribers:
            sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        session.close()  # type: ignore[no-untyped-call]
    out: dict[str, list[Any]] = {}
    for role, payloads in received.items():
        try:
            out[role] = [store.deserialize_cdr(p, message_types[role]) for p in payloads]
        except Exception as e:  # rosbags raises several types for malformed CDR
            raise SurveyStreamError(
                f"{topics[role]} ({role}): cannot decode a {message_types[role]}: {e}"
            ) from e
    return out
