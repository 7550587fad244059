"""A team of fake robot processes on loopback, and the daemon's robot configs that reach them.

Drones can fly as PX4-style fake autopilots over MAVLink (all on one UDP port, one sysid
each, reached through one MAVSDK instance), ground robots as Nav2-style fakes over Zenoh
(each listening on its own TCP port; the daemon's one Zenoh session connects to all).
Robots of the other kinds stay in-process simulations. With a :class:`SitlCamera`, the first
fake drone carries a fake RGB-D camera (``choral sim camera``, its own process): the drone's
MAVLink passes through it, and it publishes its frames over Zenoh on the camera's endpoint.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import AsyncIterator, Mapping, Sequence
from dataclasses import dataclass, replace

from adapters.sim import Fault
from adapters.sitl import SitlProcess, free_port
from planners.team import Platform, RobotSpec

from .config import RobotConfig

DRONE_LINKS = ("sim", "mavlink")
GROUND_LINKS = ("sim", "zenoh")
#: The planning frame's geodetic origin for the demo (PX4 SITL's default home).
DEMO_ORIGIN = (47.397742, 8.545594, 488.0)
DEMO_ALTITUDE_M = 3.0


@dataclass(frozen=True, slots=True)
class SitlCamera:
    """The fake camera on the first fake drone: it listens on ``endpoint`` (Zenoh), sees the map
    or scenario ``world``, takes ``rate`` frames a mission second, sends its colour images as
    ``color`` (raw, jpeg, png) and breaks as ``faults`` say (``stop:SECONDS[:DURATION]``...)."""

    endpoint: str
    world: str
    rate: float = 2.0
    color: str = "raw"
    faults: tuple[str, ...] = ()
    noise: float = 0.1
    seed: int = 0
    shuffle: int | None = None


def _fault_args(faults: Sequence[Fault]) -> list[str]:
    out: list[str] = []
    for f in faults:
        text = f"{f.kind.value}:{f.at_s:g}" + ("" if f.duration_s is None else f":{f.duration_s:g}")
        out += ["--fault", text]
    return out


@contextlib.asynccontextmanager
async def sitl_fleet(
    robots: Sequence[RobotSpec],
    faults: Mapping[str, Sequence[Fault]],
    *,
    default_start: tuple[float, float],
    time_scale: float,
    drones: str = "sim",
    ground: str = "sim",
    camera: SitlCamera | None = None,
) -> AsyncIterator[tuple[RobotConfig, ...]]:
    """Start the fake processes the choice of links needs; yield the robots' configs; stop them."""
    if drones not in DRONE_LINKS:
        raise ValueError(f"drones must be one of {DRONE_LINKS}, got {drones!r}")
    if camera is not None and drones != "mavlink":
        raise ValueError("the fake camera rides on a fake drone: it needs drones = 'mavlink'")
    if ground not in GROUND_LINKS:
        raise ValueError(f"ground must be one of {GROUND_LINKS}, got {ground!r}")
    from adapters.geo import GeoOrigin, to_geodetic

    origin = GeoOrigin(*DEMO_ORIGIN)
    udp_port = free_port() if drones == "mavlink" else 0
    processes: list[SitlProcess] = []
    configs: list[RobotConfig] = []
    # One Zenoh session reaches every fake ground robot: each listens on its own port.
    zenoh_ports = {
        spec.name: free_port(socket.SOCK_STREAM)
        for spec in robots
        if spec.platform is Platform.GROUND and ground == "zenoh"
    }
    endpoints = tuple(f"tcp/127.0.0.1:{port}" for port in zenoh_ports.values())
    sysid = 0
    for spec in robots:
        start = spec.start or default_start
        spec = replace(spec, start=start)
        own = tuple(faults.get(spec.name, ()))
        if spec.platform is Platform.AERIAL and drones == "mavlink":
            from adapters.mavsdk_config import MavsdkDroneConfig

            sysid += 1
            home = to_geodetic(origin, *start)
            to = udp_port
            if camera is not None and sysid == 1:  # its MAVLink goes through the camera
                to = free_port()
                processes.append(_camera_process(camera, spec.name, to, udp_port, time_scale))
            args = [
                "--mavlink", f"udpout:127.0.0.1:{to}",
                "--sysid", str(sysid),
                "--home", f"{home.lat:.9f},{home.lon:.9f},{home.alt:.3f}",
                "--speed", f"{spec.speed:g}",
                "--time-scale", f"{time_scale:g}",
                *_fault_args(own),
            ]  # fmt: skip
            processes.append(SitlProcess("adapters.fake_autopilot", args))
            link = MavsdkDroneConfig(
                name=spec.name,
                url=f"udpin://127.0.0.1:{udp_port}",
                sysid=sysid,
                origin=origin,
                altitude_m=DEMO_ALTITUDE_M,
            )
            configs.append(RobotConfig(spec, "mavsdk", (), link))
        elif spec.name in zenoh_ports:
            from adapters.zenoh_config import ZenohGroundConfig

            args = [
                "--zenoh", f"tcp/127.0.0.1:{zenoh_ports[spec.name]}",
                "--namespace", spec.name,
                "--start", f"{start[0]:g},{start[1]:g}",
                "--speed", f"{spec.speed:g}",
                "--time-scale", f"{time_scale:g}",
                *_fault_args(own),
            ]  # fmt: skip
            processes.append(SitlProcess("adapters.fake_ground", args))
            configs.append(RobotConfig(spec, "zenoh", (), ZenohGroundConfig(spec.name, spec.name, endpoints)))
        else:
            configs.append(RobotConfig(spec, "sim", own))
    try:
        for p in processes:
            await p.start()
        yield tuple(configs)
    finally:
        for p in processes:
            await p.stop()


def _camera_process(
    camera: SitlCamera, name: str, air_port: int, ground_port: int, time_scale: float
) -> SitlProcess:
    args = [
        "sim", "camera",
        "--zenoh", camera.endpoint,
        "--namespace", name,
        "--autopilot", f"udpin:127.0.0.1:{air_port}",
        "--ground-station", f"udpout:127.0.0.1:{ground_port}",
        "--origin", ",".join(f"{v:.9f}" for v in DEMO_ORIGIN),
        "--map", camera.world,
        "--rate", f"{camera.rate:g}",
        "--time-scale", f"{time_scale:g}",
        "--color", camera.color,
        "--noise", f"{camera.noise:g}",
        "--seed", str(camera.seed),
    ]  # fmt: skip
    for fault in camera.faults:
        args += ["--fault", fault]
    if camera.shuffle is not None:
        args += ["--shuffle", str(camera.shuffle)]
    return SitlProcess("choral_daemon.cli", args)
