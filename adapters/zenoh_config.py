"""A Nav2 ground robot's settings: its namespace, the Zenoh endpoints that reach it, its timeouts."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import KW_ONLY, dataclass
from typing import Annotated, Any, TypeGuard

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.json_schema import SkipJsonSchema

from .errors import AdapterConfigError, table_error
from .ros_messages import DISTROS

ENDPOINT = "a Zenoh endpoint like 'tcp/127.0.0.1:7447'"


def check_endpoint(endpoint: object) -> str:
    if not _is_endpoint(endpoint):
        raise ValueError(f"expected {ENDPOINT}, got {endpoint!r}")
    return endpoint


def _is_endpoint(endpoint: object) -> TypeGuard[str]:
    return isinstance(endpoint, str) and "/" in endpoint and bool(endpoint.split("/", 1)[1])


@dataclass(frozen=True, slots=True)
class ZenohGroundConfig:
    """One Nav2 ground robot reached over Zenoh.

    ``namespace`` is the robot's ROS namespace (default: its name). ``connect`` and ``listen``
    are Zenoh endpoints (``tcp/HOST:PORT``); the robot's bridge usually listens and the
    ground station connects to it. ``link_timeout_s`` and ``goal_timeout_s`` are wall
    seconds; ``home`` (planning frame) defaults to the first position the robot reports.

    Its fields' annotations are the schema of a ``[robots.zenoh]`` table; the name is the
    robot's.
    """

    __pydantic_config__ = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: SkipJsonSchema[str]
    namespace: Annotated[str, Field(min_length=1)] = ""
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
        """The robot's own checks; each names its field (``AdapterConfigError``)."""

        def bad(field: str, expected: str) -> AdapterConfigError:
            return AdapterConfigError(self.name or "robot", field, expected)

        if not self.name:
            raise bad("name", "a robot name")
        if not self.namespace:
            object.__setattr__(self, "namespace", self.name)
        for key in ("connect", "listen"):
            endpoints = tuple(getattr(self, key))
            for i, e in enumerate(endpoints):
                if not _is_endpoint(e):
                    raise bad(f"{key}[{i}]", f"{ENDPOINT}, got {e!r}")
            object.__setattr__(self, key, endpoints)
        if not (self.connect or self.listen):
            raise bad("connect", "at least one Zenoh endpoint to connect to (or listen on, in listen)")
        if self.distro not in DISTROS:
            raise bad("distro", f"one of {list(DISTROS)}, got {self.distro!r}")
        if not self.frame_id:
            raise bad("frame_id", "a non-empty frame name")
        for label in (
            "link_timeout_s",
            "goal_timeout_s",
            "connect_timeout_s",
            "telemetry_period_s",
            "result_poll_s",
        ):
            value = getattr(self, label)
            if not (math.isfinite(value) and value > 0):
                raise bad(label, f"a positive number of seconds, got {value}")
        if self.home is not None and not all(math.isfinite(v) for v in self.home):
            raise bad("home", f"[x, y] in metres, finite, got {self.home}")


ZENOH_SCHEMA = TypeAdapter(ZenohGroundConfig)


def zenoh_config_from_table(name: str, table: Mapping[str, Any], where: str) -> ZenohGroundConfig:
    """A robot's Zenoh settings from a TOML table, e.g.
    ``{namespace = "ugv1", connect = ["tcp/127.0.0.1:7447"], distro = "humble"}``.

    Unknown keys and wrong types are refused. Raises
    :class:`~adapters.errors.AdapterConfigError` naming ``where.KEY`` and what was expected for
    the first problem, caused by the ``ValidationError`` that lists them all.
    """
    if "name" in table:
        raise AdapterConfigError(where, "name", "no name here: the robot is named by its [[robots]] table")
    try:
        return ZENOH_SCHEMA.validate_json(json.dumps({**table, "name": name}, default=str), strict=True)
    except ValidationError as e:
        raise table_error(where, e, ZENOH_SCHEMA) from e
