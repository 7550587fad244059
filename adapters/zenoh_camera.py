"""A camera's ROS 2 topics over Zenoh, as zenoh-bridge-ros2dds (or rmw_zenoh) carries them.

The roles and message types are those of a recorded survey: colour as sensor_msgs/Image or
sensor_msgs/CompressedImage, depth and per-pixel semantics as sensor_msgs/Image,
sensor_msgs/CameraInfo and geometry_msgs/PoseStamped, in ROS 2 CDR; a ROS topic ``/a/b`` is the
Zenoh key ``a/b``. :class:`CameraSubscription` subscribes to them and hands every message,
decoded, to a callback on the thread Zenoh delivers it on, as it arrives: a callback that
blocks holds back that Zenoh session's reception, which is how a full queue behind it pushes
back on the camera (a publisher with blocking congestion control waits).

:data:`DEFAULT_TOPICS` are the topic names the daemon and ``choral sim camera`` use by default
(under the drone's namespace), those of common ROS 2 camera drivers.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from .ros_messages import ros_key
from .zenoh_ground import ZenohSession

#: Topics of a camera by role, relative to its namespace (image_transport's ``/compressed``
#: for the compressed colour image).
DEFAULT_TOPICS = {
    "color": "camera/color/image_raw",
    "compressed": "camera/color/image_raw/compressed",
    "depth": "camera/aligned_depth_to_color/image_raw",
    "info": "camera/color/camera_info",
    "pose": "camera/pose",
    "probs": "camera/semantic/probabilities",
    "embeddings": "camera/semantic/embeddings",
}


class CameraStreamError(Exception):
    """The camera's topics could not be subscribed to."""


SurveyStreamError = CameraStreamError


def topic_name(namespace: str, topic: str) -> str:
    """The ROS name of ``topic`` under ``namespace`` (an absolute topic stays as it is)."""
    if topic.startswith("/"):
        return topic
    ns = namespace.strip("/")
    return f"/{ns}/{topic}" if ns else f"/{topic}"


class CameraSubscription:
    """Subscriptions to a camera's topics (role -> ROS topic, role -> message type).

    Constructing it does no I/O; :meth:`open` (blocking: call it off the event loop) opens its
    own Zenoh session and subscribes; :meth:`close` undeclares and closes. Each message is
    decoded with rosbags' Humble typestore and passed to ``on_message(role, message)``; one that
    cannot be decoded, or whose callback raises, is counted (``undecodable``, ``failed``) with
    the first error kept in ``error``.
    """

    def __init__(
        self,
        topics: Mapping[str, str],
        message_types: Mapping[str, str],
        on_message: Callable[[str, Any], None],
        *,
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
    ) -> None:
        missing = [r for r in topics if r not in message_types]
        if missing:
            raise CameraStreamError(f"no message type for role(s) {missing}")
        self.topics = dict(topics)
        self.message_types = {r: message_types[r] for r in topics}
        self.on_message = on_message
        self.connect = tuple(connect)
        self.listen = tuple(listen)
        self.received: dict[str, int] = dict.fromkeys(self.topics, 0)
        self.undecodable: dict[str, int] = dict.fromkeys(self.topics, 0)
        self.failed = 0
        self.error = ""
        self._lock = threading.Lock()
        self._session: Any = None
        self._subscribers: list[Any] = []

    @property
    def endpoints(self) -> list[str]:
        return [*self.connect, *self.listen]

    def open(self) -> None:
        import zenoh
        from rosbags.typesys import Stores, get_typestore

        if not (self.connect or self.listen):
            raise CameraStreamError("give at least one Zenoh endpoint to connect to or listen on")
        store = get_typestore(Stores.ROS2_HUMBLE)
        for typename in set(self.message_types.values()):
            store.get_msgdef(typename)  # build the deserialisers now, not on the first frame
        try:
            config = ZenohSession(connect=self.connect, listen=self.listen).zenoh_config()
        except ValueError as e:
            raise CameraStreamError(str(e)) from None
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as e:  # a malformed endpoint, or a port it cannot listen on
            raise CameraStreamError(f"cannot open a Zenoh session on {self.endpoints}: {e}") from e

        def handler(role: str) -> Any:
            topic, typename = self.topics[role], self.message_types[role]

            def on_sample(sample: zenoh.Sample) -> None:
                try:
                    msg = store.deserialize_cdr(sample.payload.to_bytes(), typename)
                except Exception as e:  # rosbags raises several types for malformed CDR
                    self._count(role, f"{topic} ({role}): cannot decode a {typename}: {e}", decoded=False)
                    return
                self._count(role, "", decoded=True)
                try:
                    self.on_message(role, msg)
                except Exception as e:  # a bug downstream must not kill Zenoh's thread silently
                    with self._lock:
                        self.failed += 1
                        self.error = self.error or f"{topic} ({role}): {e!r}"

            return zenoh.handlers.Callback(on_sample, indirect=False)

        try:
            self._subscribers = [
                self._session.declare_subscriber(ros_key("", topic), handler(role))
                for role, topic in self.topics.items()
            ]
        except zenoh.ZError as e:
            self.close()
            raise CameraStreamError(f"cannot subscribe to the camera's topics: {e}") from e

    def _count(self, role: str, error: str, *, decoded: bool) -> None:
        with self._lock:
            if decoded:
                self.received[role] += 1
            else:
                self.undecodable[role] += 1
                self.error = self.error or error

    def close(self) -> None:
        subscribers, self._subscribers = self._subscribers, []
        for sub in subscribers:
            sub.undeclare()
        session, self._session = self._session, None
        if session is not None:
            session.close()

    def __enter__(self) -> CameraSubscription:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
