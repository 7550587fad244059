"""A Nav2 ground robot's settings: its namespace, the Zenoh endpoints that reach it, its timeouts."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import KW_ONLY, dataclass
from typing import Any

from .errors import AdapterConfigError
from .ros_messages import DISTROS


def check_endpoint(endpoint: object) -> str:
    if not isinstance(endpoint, str) or "/" not in endpoint or not endpoint.split("/", 1)[1]:
        raise ValueError(f"expected a Zenoh endpoint like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    return endpoint


@dataclass(frozen=True, slots=True)
class ZenohGroundConfig:
    """One Nav2 ground robot reached over Zenoh.

    ``namespace`` is the robot's ROS namespace (default: its name). ``connect`` and ``listen``
    are Zenoh endpoints (``tcp/HOST:PORT``); the robot's bridge usually listens and the
    ground station connects to it. ``link_timeout_s`` and ``goal_timeout_s`` are wall
    seconds; ``home`` (planning frame) defaults to the first position the robot reports.
    """

    name: str
    namespace: str = ""
    connect: tuple[str, ...] = ()
    _: KW_ONLY
    listen: tuple[str, ...] = ()
    distro: str = "humble"
    frame_id: str = "map"
    link_timeout_s: float = 3.0
    goal_timeout_s: float = 5.0
    connect_timeout_s: float = 5.0  # wall seconds connect() waits for the first odometry
    home: tuple[float, float] | None = None
    behavior_tree: str = ""
    telemetry_period_s: float = 0.5  # mission seconds between Telemetry updates
    result_poll_s: float = 30.0  # wall seconds one get_result query waits before it is re-sent

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("a robot needs a name")
        if not self.namespace:
            object.__setattr__(self, "namespace", self.name)
        object.__setattr__(self, "connect", tuple(check_endpoint(e) for e in self.connect))
        object.__setattr__(self, "listen", tuple(check_endpoint(e) for e in self.listen))
        if not (self.connect or self.listen):
            raise ValueError(f"{self.name}: give at least one Zenoh endpoint to connect to or listen on")
        if self.distro not in DISTROS:
            raise ValueError(f"{self.name}: distro must be one of {list(DISTROS)}, got {self.distro!r}")
        if not self.frame_id:
            raise ValueError(f"{self.name}: frame_id must not be empty")
        for label in (
            "link_timeout_s",
            "goal_timeout_s",
            "connect_timeout_s",
            "telemetry_period_s",
            "result_poll_s",
        ):
            value = getattr(self, label)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{self.name}: {label} must be a positive number of seconds, got {value}")
        if self.home is not None and not all(math.isfinite(v) for v in self.home):
            raise ValueError(f"{self.name}: home must be finite, got {self.home}")


_TABLE_KEYS = frozenset(
    {
        "namespace",
        "connect",
        "listen",
        "distro",
        "frame_id",
        "link_timeout_s",
        "goal_timeout_s",
        "connect_timeout_s",
        "home",
        "behavior_tree",
    }
)


def zenoh_config_from_table(name: str, table: Mapping[str, Any], where: str) -> ZenohGroundConfig:
    """A robot's Zenoh settings from a TOML table, e.g.
    ``{namespace = "ugv1", connect = ["tcp/127.0.0.1:7447"], distro = "humble"}``.

    Raises :class:`~adapters.errors.AdapterConfigError` naming ``where.field`` and what was
    expected.
    """

    def bad(key: str, expected: str, got: object) -> AdapterConfigError:
        return AdapterConfigError(where, key, f"{expected}, got {got!r}")

    unknown = sorted(set(table) - _TABLE_KEYS)
    if unknown:
        raise AdapterConfigError(where, unknown[0], f"one of the settings {sorted(_TABLE_KEYS)}")

    def text(key: str, default: str) -> str:
        value = table.get(key, default)
        if not isinstance(value, str) or not value:
            raise bad(key, "a non-empty string", value)
        return value

    def endpoints(key: str) -> tuple[str, ...]:
        value = table.get(key, [])
        if not isinstance(value, list | tuple):
            raise bad(key, "a list of Zenoh endpoints like 'tcp/127.0.0.1:7447'", value)
        try:
            return tuple(check_endpoint(e) for e in value)
        except ValueError:
            raise bad(key, "a list of Zenoh endpoints like 'tcp/127.0.0.1:7447'", value) from None

    def seconds(key: str, default: float) -> float:
        value = table.get(key, default)
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not (math.isfinite(value) and value > 0)
        ):
            raise bad(key, "a positive number of seconds", value)
        return float(value)

    namespace = text("namespace", name)
    connect, listen = endpoints("connect"), endpoints("listen")
    if not (connect or listen):
        raise bad("connect", "at least one Zenoh endpoint (in connect or listen)", table.get("connect"))
    distro = text("distro", "humble")
    if distro not in DISTROS:
        raise bad("distro", f"one of {list(DISTROS)}", distro)
    behavior_tree = table.get("behavior_tree", "")
    if not isinstance(behavior_tree, str):
        raise bad("behavior_tree", "a behaviour tree file or ID (a string)", behavior_tree)
    home_raw = table.get("home")
    home: tuple[float, float] | None = None
    if home_raw is not None:
        if (
            not isinstance(home_raw, list | tuple)
            or len(home_raw) != 2
            or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in home_raw
            )
        ):
            raise bad("home", "[x, y] in metres", home_raw)
        home = (float(home_raw[0]), float(home_raw[1]))
    return ZenohGroundConfig(
        name,
        namespace,
        connect,
        listen=listen,
        distro=distro,
        frame_id=text("frame_id", "map"),
        link_timeout_s=seconds("link_timeout_s", 3.0),
        goal_timeout_s=seconds("goal_timeout_s", 5.0),
        connect_timeout_s=seconds("connect_timeout_s", 5.0),
        home=home,
        behavior_tree=behavior_tree,
    )
