"""A MAVSDK drone's settings: where its vehicle is heard and how its routes are flown."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import KW_ONLY, dataclass
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.json_schema import SkipJsonSchema

from .errors import AdapterConfigError, table_error
from .geo import GeoOrigin

DEFAULT_URL = "udpin://127.0.0.1:14540"
ORIGIN_FORMS = "[lat, lon] or [lat, lon, alt] in degrees and metres, or {lat, lon, alt}"


def _origin_fields(value: object) -> object:
    """``[lat, lon]`` and ``[lat, lon, alt]`` as ``{lat, lon, alt}``; anything else as it is."""
    if isinstance(value, list | tuple) and len(value) in (2, 3):
        return dict(zip(("lat", "lon", "alt"), value, strict=False))
    return value


#: The planning frame's origin as a TOML value: ``[lat, lon]``, ``[lat, lon, alt]`` or a table.
Origin = Annotated[GeoOrigin, BeforeValidator(_origin_fields), Field(description=ORIGIN_FORMS)]


@dataclass(frozen=True, slots=True)
class MavsdkDroneConfig:
    """One drone: where its vehicle is heard, and how its routes are flown.

    ``speed`` None flies at the route's speed, or the vehicle's own cruise speed when the
    route has none. ``hover_s`` is the hover at each target when the route sets none.
    ``link_timeout_s`` is wall seconds without any message from the vehicle before the link
    counts as lost. ``end`` is what the vehicle does after the route: hold there or return
    to launch.

    Its fields' annotations are the schema of a ``[robots.mavsdk]`` table; the name is the
    robot's.
    """

    __pydantic_config__ = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: SkipJsonSchema[str]
    _: KW_ONLY
    origin: Origin
    url: str = DEFAULT_URL
    sysid: int = 1
    altitude_m: float = 10.0
    speed: float | None = None
    hover_s: float = 0.0
    link_timeout_s: float = 3.0
    end: Literal["hold", "rtl"] = "hold"
    connect_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        where = self.name or "drone"
        if not self.name:
            raise AdapterConfigError(where, "name", "a non-empty name")
        if not isinstance(self.origin, GeoOrigin):
            raise AdapterConfigError(where, "origin", f"a GeoOrigin, got {self.origin!r}")
        if not (
            isinstance(self.url, str) and self.url.partition("://")[0] in ("udpin", "udp", "tcpin", "tcp")
        ):
            raise AdapterConfigError(where, "url", f"a MAVSDK URL like {DEFAULT_URL!r}, got {self.url!r}")
        if isinstance(self.sysid, bool) or not isinstance(self.sysid, int) or not 1 <= self.sysid <= 254:
            raise AdapterConfigError(where, "sysid", f"an integer in 1..254, got {self.sysid!r}")
        _positive(where, "altitude_m", self.altitude_m)
        if self.speed is not None:
            _positive(where, "speed", self.speed)
        if not (math.isfinite(self.hover_s) and self.hover_s >= 0):
            raise AdapterConfigError(where, "hover_s", f"a number of seconds >= 0, got {self.hover_s!r}")
        _positive(where, "link_timeout_s", self.link_timeout_s)
        _positive(where, "connect_timeout_s", self.connect_timeout_s)
        if self.end not in ("hold", "rtl"):
            raise AdapterConfigError(where, "end", f"'hold' or 'rtl', got {self.end!r}")


def _positive(where: str, field: str, value: object) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if not ok:
        raise AdapterConfigError(where, field, f"a positive number, got {value!r}")


MAVSDK_SCHEMA = TypeAdapter(MavsdkDroneConfig)


def _plain(value: object) -> object:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)  # a GeoOrigin given as the origin
    return str(value)  # TOML dates and times: refused as what they are not


def mavsdk_config_from_table(name: str, table: Mapping[str, Any], where: str) -> MavsdkDroneConfig:
    """A drone's configuration from a TOML table, e.g.

    ``{url = "udpin://127.0.0.1:14540", sysid = 1, origin = [47.3977, 8.5456, 488.0],
    altitude_m = 10, speed = 5, hover_s = 2, link_timeout_s = 3, end = "hold"}``.

    Only ``origin`` is required; unknown keys and wrong types are refused. Raises
    :class:`~adapters.errors.AdapterConfigError` naming ``where.KEY`` and what was expected for
    the first problem, caused by the ``ValidationError`` that lists them all.
    """
    if "name" in table:
        raise AdapterConfigError(where, "name", "no name here: the drone is named by its [[robots]] table")
    try:
        return MAVSDK_SCHEMA.validate_json(json.dumps({**table, "name": name}, default=_plain), strict=True)
    except ValidationError as e:
        raise table_error(where, e, MAVSDK_SCHEMA) from e
