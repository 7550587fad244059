"""A SITL-style RGB-D survey camera in its own process, publishing ROS 2 topics over Zenoh.

It rides on a fake drone: the drone's MAVLink passes through it on its way to the ground
station, as through mavlink-router on a companion computer (``--autopilot udpin:HOST:PORT``,
where the autopilot sends, and ``--ground-station udpout:HOST:PORT``, where the ground station
listens; both directions are forwarded untouched), and it reads the drone's position from the
autopilot's GLOBAL_POSITION_INT (component 1; ``--origin`` is the planning frame's geodetic
origin, the height the one above home). ``--rate`` times a mission second (``--time-scale``
mission seconds per wall second), while it is in the air and someone listens, it renders a
nadir frame where the drone is (its last reported position, flown on at the reported velocity
since; a gimballed camera: image top to the north)
and publishes it, every message with the same header stamp (wall clock), on the keys
zenoh-bridge-ros2dds gives the topics under ``--namespace`` (the names of
:data:`adapters.zenoh_camera.DEFAULT_TOPICS`):

- the colour image as sensor_msgs/Image (rgb8), or sensor_msgs/CompressedImage
  (``--color jpeg|png``, on ``.../image_raw/compressed``);
- the depth image aligned to it as sensor_msgs/Image (32FC1, metres along the optical axis);
- its sensor_msgs/CameraInfo and the camera's geometry_msgs/PoseStamped (frame ``map``);
- the robot's own segmentation as a sensor_msgs/Image of ``32FC<C>`` class probabilities
  (``--semantics none`` leaves it out, for a ground station that segments the images itself).

What it sees comes from a :class:`Scene`, which the caller builds (``choral sim camera``
renders a map file or a built-in scenario). Faults (``--fault KIND:SECONDS[:DURATION]``, in
mission seconds from its first frame): ``stop`` publishes nothing (the camera died, for
DURATION or for good; the MAVLink goes on passing), ``no_depth`` publishes frames without
their depth image. ``--shuffle SEED`` sends each frame's messages in a random order and now
and then a frame after the next one, as a camera's topics can arrive.

It prints ``READY camera=NS`` once serving and exits 0 on SIGTERM or SIGINT, printing how many
frames it published to stderr. Zenoh, rosbags, OpenCV and pymavlink are imported when it runs,
so building the CLI's parser stays cheap.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from .argtypes import lat_lon_alt
from .argtypes import positive as _positive
from .ros_messages import ros_key
from .sim import split_fault
from .sitl import serve_until_signalled
from .zenoh_camera import DEFAULT_TOPICS, topic_name

#: The optical frame of a nadir camera, image top to the north, as a quaternion (x, y, z, w).
NADIR_QUATERNION = (1.0, 0.0, 0.0, 0.0)
#: Wall seconds: a position report older than this is no position; one is flown on (at its
#: velocity) for at most AHEAD_S, about two of the autopilot's report periods.
STALE_S = 0.5
AHEAD_S = 0.1


class Scene(Protocol):
    """What the camera sees: a frame of a nadir camera at ``(x, y, z)``, or None when it cannot
    see from there (too low)."""

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """fx, fy, cx, cy in pixels."""
        ...

    def view(
        self, x: float, y: float, z: float
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], npt.NDArray[np.float32]] | None:
        """RGB (H x W x 3), depth (H x W, metres) and class probabilities (H x W x C)."""
        ...


class CameraFault(StrEnum):
    STOP = "stop"
    NO_DEPTH = "no_depth"


@dataclass(frozen=True, slots=True)
class Fault:
    kind: CameraFault
    at_s: float
    duration_s: float | None = None

    def active(self, t: float) -> bool:
        return t >= self.at_s and (self.duration_s is None or t < self.at_s + self.duration_s)


def parse_fault(text: str) -> Fault:
    """``KIND:SECONDS[:DURATION]``, e.g. ``stop:60`` or ``no_depth:10:5``."""
    try:
        kind, at_s, duration = split_fault(text, [k.value for k in CameraFault])
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"fault {text!r}: {e}") from None
    return Fault(CameraFault(kind), at_s, duration)


def _udp(prefix: str) -> Callable[[str], tuple[str, int]]:
    def parse(text: str) -> tuple[str, int]:
        parts = text.split(":")
        if len(parts) != 3 or parts[0] != prefix or not parts[2].isdigit():
            raise argparse.ArgumentTypeError(f"expected {prefix}:HOST:PORT, got {text!r}")
        return parts[1], int(parts[2])

    return parse


def _endpoint(text: str) -> str:
    if "/" not in text or not text.split("/", 1)[1]:
        raise argparse.ArgumentTypeError(f"expected a Zenoh endpoint like tcp/127.0.0.1:7447, got {text!r}")
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--zenoh", type=_endpoint, required=True, metavar="ENDPOINT", help="Zenoh endpoint to listen on"
    )
    parser.add_argument(
        "--connect", type=_endpoint, action="append", default=[], metavar="ENDPOINT", help="a peer to join"
    )
    parser.add_argument("--namespace", required=True, help="the drone's ROS namespace, e.g. uav1")
    parser.add_argument(
        "--autopilot",
        type=_udp("udpin"),
        required=True,
        metavar="udpin:HOST:PORT",
        help="where the autopilot's MAVLink arrives (its udpout)",
    )
    parser.add_argument(
        "--ground-station",
        type=_udp("udpout"),
        required=True,
        metavar="udpout:HOST:PORT",
        help="where to pass the MAVLink on to (the ground station's udpin)",
    )
    parser.add_argument(
        "--origin",
        type=lat_lon_alt("origin"),
        default=(47.397742, 8.545594, 488.0),
        metavar="LAT,LON,ALT",
        help="the planning frame's geodetic origin (default PX4's Zurich)",
    )
    parser.add_argument("--rate", type=_positive, default=2.0, help="frames per mission second (default 2)")
    parser.add_argument("--time-scale", type=_positive, default=1.0, help="mission seconds per wall second")
    parser.add_argument(
        "--color",
        choices=["raw", "jpeg", "png"],
        default="raw",
        help="raw: sensor_msgs/Image rgb8 (default); jpeg, png: sensor_msgs/CompressedImage",
    )
    parser.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality 1..100 (default 95)")
    parser.add_argument(
        "--semantics",
        choices=["probs", "none"],
        default="probs",
        help="probs: publish the robot's class probabilities (default); none: images only",
    )
    parser.add_argument(
        "--fault",
        type=parse_fault,
        action="append",
        default=[],
        metavar="KIND:SECONDS[:DURATION]",
        help="stop or no_depth, SECONDS mission seconds after the first frame (repeatable)",
    )
    parser.add_argument("--shuffle", type=int, metavar="SEED", help="send messages out of order (seeded)")
    parser.add_argument("--exit-after", type=_positive, metavar="S", help="exit after S wall seconds")
    world = parser.add_argument_group("what it sees")
    world.add_argument("--map", metavar="MAP", help="a .yaml map, a paper .pgm or a built-in scenario name")
    world.add_argument("--resolution", type=_positive, help="metres per pixel of a .pgm MAP")
    world.add_argument("--noise", type=float, default=0.1, help="the robot's segmenter's confusion rate")
    world.add_argument("--seed", type=int, default=0, help="seed of its noise (default 0)")
    world.add_argument("--width", type=int, default=96, help="image width in pixels (4:3; default 96)")
    world.add_argument("--hfov", type=_positive, default=60.0, help="horizontal field of view, degrees")


# -- the drone's position: its MAVLink passing through ----------------------------------------


@dataclass(frozen=True, slots=True)
class Position:
    """The drone's reported position and velocity (planning frame; metres, mission m/s) and
    when the report arrived (monotonic wall seconds)."""

    x: float
    y: float
    z: float
    seq: int
    ve: float = 0.0
    vn: float = 0.0
    vu: float = 0.0
    at: float = 0.0

    def ahead(self, wall_s: float, time_scale: float) -> Position:
        """Where it is ``wall_s`` wall seconds after the report, flying on as it was."""
        t = max(0.0, wall_s) * time_scale
        return Position(
            self.x + self.ve * t,
            self.y + self.vn * t,
            self.z + self.vu * t,
            self.seq,
            self.ve,
            self.vn,
            self.vu,
        )


class MavlinkPassThrough:
    """Forwards MAVLink between the autopilot and the ground station, reading positions on the way."""

    def __init__(
        self,
        listen: tuple[str, int],
        ground_station: tuple[str, int],
        origin: tuple[float, float, float],
    ) -> None:
        from pymavlink.dialects.v20 import common

        from .geo import GeoOrigin

        self.origin = GeoOrigin(*origin)
        self.ground_station = ground_station
        self.air = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.air.bind(listen)
        self.ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ground.bind((listen[0], 0))
        self.autopilot: tuple[str, int] | None = None
        self.parser = common.MAVLink(None)
        self.parser.robust_parsing = True
        self.position: Position | None = None
        self._seq = 0

    def close(self) -> None:
        self.air.close()
        self.ground.close()

    def serve(self, stop: threading.Event) -> None:
        while not stop.is_set():
            ready, _, _ = select.select([self.air, self.ground], [], [], 0.1)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.air:
                    self.autopilot = addr
                    self._read(data)
                    self._send(self.ground, data, self.ground_station)
                elif self.autopilot is not None:
                    self._send(self.air, data, self.autopilot)

    @staticmethod
    def _send(sock: socket.socket, data: bytes, to: tuple[str, int]) -> None:
        with contextlib.suppress(OSError):  # nobody listens there yet: UDP goes on
            sock.sendto(data, to)

    def _read(self, data: bytes) -> None:
        from .geo import to_planning

        try:
            messages = self.parser.parse_buffer(data) or []
        except Exception:  # a corrupt datagram is passed on for the ground station to judge
            return
        for m in messages:
            if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcComponent() == 1:
                x, y, _ = to_planning(self.origin, m.lat * 1e-7, m.lon * 1e-7)
                self._seq += 1
                # MAVLink's velocities are north, east and down, in cm/s.
                self.position = Position(
                    x,
                    y,
                    m.relative_alt / 1000.0,
                    self._seq,
                    m.vy / 100,
                    m.vx / 100,
                    -m.vz / 100,
                    time.monotonic(),
                )


# -- the messages -------------------------------------------------------------------------


class CameraMessages:
    """Builds the camera's ROS 2 messages in CDR (rosbags' Humble typestore)."""

    def __init__(self, frame_id: str = "camera_color_optical_frame") -> None:
        from rosbags.typesys import Stores, get_typestore

        self.store = get_typestore(Stores.ROS2_HUMBLE)
        self.t: Any = self.store.types
        self.frame_id = frame_id

    def _header(self, stamp_ns: int, frame_id: str | None = None) -> Any:
        stamp = self.t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id or self.frame_id)

    def image(self, stamp_ns: int, array: npt.NDArray[Any], encoding: str) -> bytes:
        h = array.shape[0]
        data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        msg = self.t["sensor_msgs/msg/Image"](
            header=self._header(stamp_ns),
            height=h,
            width=array.shape[1],
            encoding=encoding,
            is_bigendian=0,
            step=data.size // h,
            data=data,
        )
        return bytes(self.store.serialize_cdr(msg, "sensor_msgs/msg/Image"))

    def compressed(self, stamp_ns: int, rgb: npt.NDArray[np.uint8], fmt: str, quality: int = 95) -> bytes:
        import cv2

        bgr = np.ascontiguousarray(rgb[:, :, ::-1])
        params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else []
        ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", bgr, params)
        if not ok:
            raise RuntimeError(f"OpenCV could not encode a {fmt} image")
        msg = self.t["sensor_msgs/msg/CompressedImage"](
            header=self._header(stamp_ns),
            format=f"rgb8; {fmt} compressed bgr8",
            data=np.asarray(buf, dtype=np.uint8).reshape(-1),
        )
        return bytes(self.store.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage"))

    def info(self, stamp_ns: int, width: int, height: int, k: tuple[float, float, float, float]) -> bytes:
        fx, fy, cx, cy = k
        t = self.t
        msg = t["sensor_msgs/msg/CameraInfo"](
            header=self._header(stamp_ns),
            height=height,
            width=width,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64),
            r=np.eye(3).ravel(),
            p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64),
            binning_x=0,
            binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )
        return bytes(self.store.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo"))

    def pose(
        self, stamp_ns: int, xyz: tuple[float, float, float], q: tuple[float, float, float, float]
    ) -> bytes:
        t = self.t
        msg = t["geometry_msgs/msg/PoseStamped"](
            header=self._header(stamp_ns, "map"),
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
                orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
            ),
        )
        return bytes(self.store.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))


# -- the camera ---------------------------------------------------------------------------


class FakeCamera:
    """The camera's state and publishers; :meth:`serve` runs it until told to stop."""

    def __init__(self, args: argparse.Namespace, scene: Scene) -> None:
        self.args = args
        self.scene = scene
        self.faults: tuple[Fault, ...] = tuple(args.fault)
        self.rng = random.Random(args.shuffle) if args.shuffle is not None else None
        self.session: Any = None
        self.pub: dict[str, Any] = {}
        self.router: MavlinkPassThrough | None = None
        self.messages: CameraMessages | None = None
        self.published = 0
        self.first_wall: float | None = None
        self._held: list[tuple[str, bytes]] = []

    def topics(self) -> dict[str, str]:
        ns = self.args.namespace
        roles = ["depth", "info", "pose"] + (["probs"] if self.args.semantics == "probs" else [])
        out = {r: topic_name(ns, DEFAULT_TOPICS[r]) for r in roles}
        color = "color" if self.args.color == "raw" else "compressed"
        out["color"] = topic_name(ns, DEFAULT_TOPICS[color])
        return out

    def open(self) -> None:
        import zenoh

        self.messages = CameraMessages()
        self.router = MavlinkPassThrough(self.args.autopilot, self.args.ground_station, self.args.origin)
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps([self.args.zenoh]))
        config.insert_json5("connect/endpoints", json.dumps(list(self.args.connect)))
        self.session = zenoh.open(config)
        self.pub = {
            role: self.session.declare_publisher(
                ros_key("", topic), congestion_control=zenoh.CongestionControl.BLOCK
            )
            for role, topic in self.topics().items()
        }

    def close(self) -> None:
        for p in self.pub.values():
            p.undeclare()
        self.pub = {}
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.router is not None:
            self.router.close()

    def mission_s(self) -> float:
        """Mission seconds since the first frame (0 before it)."""
        if self.first_wall is None:
            return 0.0
        scale: float = self.args.time_scale
        return (time.monotonic() - self.first_wall) * scale

    def _active(self, kind: CameraFault) -> bool:
        t = self.mission_s()
        return self.first_wall is not None and any(f.kind is kind and f.active(t) for f in self.faults)

    def take(self, position: Position) -> bool:
        """Render and publish one frame at ``position``; False when there was nothing to take."""
        assert self.messages is not None
        if self._active(CameraFault.STOP):
            return False
        seen = self.scene.view(position.x, position.y, position.z)
        if seen is None:
            return False
        rgb, depth, probs = seen
        if self.first_wall is None:
            self.first_wall = time.monotonic()
        stamp = time.time_ns()
        m = self.messages
        if self.args.color == "raw":
            color = m.image(stamp, rgb, "rgb8")
        else:
            color = m.compressed(stamp, rgb, self.args.color, self.args.jpeg_quality)
        out = [("color", color)]
        if not self._active(CameraFault.NO_DEPTH):
            out.append(("depth", m.image(stamp, depth.astype(np.float32), "32FC1")))
        out.append(("info", m.info(stamp, self.scene.width, self.scene.height, self.scene.intrinsics)))
        out.append(("pose", m.pose(stamp, (position.x, position.y, position.z), NADIR_QUATERNION)))
        if self.args.semantics == "probs":
            out.append(("probs", m.image(stamp, probs.astype(np.float32), f"32FC{probs.shape[2]}")))
        batches = [out]
        if self.rng is not None:
            self.rng.shuffle(out)
            if not self._held and self.rng.random() < 0.3:
                self._held = out  # sent after the next frame
                return True
            if self._held:
                batches, self._held = [out, self._held], []
        for batch in batches:
            for role, payload in batch:
                self.pub[role].put(payload)
            self.published += 1
        return True

    def serve(self, stop: threading.Event) -> None:
        assert self.router is not None
        router = threading.Thread(target=self.router.serve, args=(stop,), name="mavlink", daemon=True)
        router.start()
        period = 1.0 / (self.args.rate * self.args.time_scale)
        deadline = None if self.args.exit_after is None else time.monotonic() + self.args.exit_after
        print(f"READY camera={self.args.namespace}", flush=True)
        next_wake = time.monotonic()
        try:
            while not stop.is_set():
                next_wake = max(next_wake + period, time.monotonic() - period)
                if stop.wait(max(0.0, next_wake - time.monotonic())):
                    break
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                position = self.router.position
                if position is None or now - position.at > STALE_S:
                    continue  # no position, or none lately: no idea where it looks
                if not self.pub["color"].matching_status.matching:
                    continue  # nobody listens: render nothing
                # Between two reports, where the drone has flown on to since the last one.
                self.take(position.ahead(min(now - position.at, AHEAD_S), self.args.time_scale))
        finally:
            stop.set()
            router.join(timeout=2.0)


def run(args: argparse.Namespace, scene: Scene) -> int:
    camera = FakeCamera(args, scene)
    try:
        serve_until_signalled(camera)
    finally:
        print(
            f"fake camera {args.namespace}: {camera.published} frames published", file=sys.stderr, flush=True
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m adapters.fake_camera`` has no scene to render: ``choral sim camera`` builds one."""
    print("run the fake camera as 'choral sim camera' (it renders a map)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
