"""A MAVSDK drone's settings: where its vehicle is heard and how its routes are flown."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import KW_ONLY, dataclass
from typing import Any, Literal

from .errors import AdapterConfigError
from .geo import GeoOrigin

DEFAULT_URL = "udpin://127.0.0.1:14540"


@dataclass(frozen=True, slots=True)
class MavsdkDroneConfig:
    """One drone: where its vehicle is heard, and how its routes are flown.

    ``speed`` None flies at the route's speed, or the vehicle's own cruise speed when the
    route has none. ``hover_s`` is the hover at each target when the route sets none.
    ``link_timeout_s`` is wall seconds without any message from the vehicle before the link
    counts as lost. ``end`` is what the vehicle does after the route: hold there or return
    to launch.
    """

    name: str
    _: KW_ONLY
    origin: GeoOrigin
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


def _number(table: Mapping[str, Any], key: str, where: str) -> float | None:
    value = table.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise AdapterConfigError(where, key, f"a number, got {value!r}")
    return float(value)


def _origin(value: object, where: str) -> GeoOrigin:
    expected = "[lat, lon] or [lat, lon, alt] in degrees and metres, or {lat, lon, alt}"
    if isinstance(value, GeoOrigin):
        return value
    if isinstance(value, Mapping):
        parts: list[object] = [value.get("lat"), value.get("lon"), value.get("alt", 0.0)]
        if set(value) - {"lat", "lon", "alt"}:
            raise AdapterConfigError(where, "origin", f"{expected}, got {value!r}")
    elif isinstance(value, list | tuple) and len(value) in (2, 3):
        parts = [*value, 0.0] if len(value) == 2 else list(value)
    else:
        raise AdapterConfigError(where, "origin", f"{expected}, got {value!r}")
    if not all(isinstance(p, int | float) and not isinstance(p, bool) for p in parts):
        raise AdapterConfigError(where, "origin", f"{expected}, got {value!r}")
    try:
        return GeoOrigin(*(float(p) for p in parts))  # type: ignore[arg-type]
    except ValueError as e:
        raise AdapterConfigError(where, "origin", f"{expected}: {e}") from None


def mavsdk_config_from_table(name: str, table: Mapping[str, Any], where: str) -> MavsdkDroneConfig:
    """A drone's configuration from a TOML table, e.g.

    ``{url = "udpin://127.0.0.1:14540", sysid = 1, origin = [47.3977, 8.5456, 488.0],
    altitude_m = 10, speed = 5, hover_s = 2, link_timeout_s = 3, end = "hold"}``.

    Only ``origin`` is required. Keys it does not know are left to the caller. Raises
    :class:`~adapters.errors.AdapterConfigError` naming ``where.KEY`` on a bad value.
    """
    if "origin" not in table:
        raise AdapterConfigError(where, "origin", "[lat, lon, alt]: the planning frame's origin is required")
    kwargs: dict[str, Any] = {"origin": _origin(table["origin"], where)}
    if "url" in table:
        if not isinstance(table["url"], str):
            raise AdapterConfigError(where, "url", f"a MAVSDK URL like {DEFAULT_URL!r}, got {table['url']!r}")
        kwargs["url"] = table["url"]
    if "sysid" in table:
        sysid = table["sysid"]
        if isinstance(sysid, bool) or not isinstance(sysid, int):
            raise AdapterConfigError(where, "sysid", f"an integer in 1..254, got {sysid!r}")
        kwargs["sysid"] = sysid
    for key in ("altitude_m", "speed", "hover_s", "link_timeout_s", "connect_timeout_s"):
        value = _number(table, key, where)
        if value is not None:
            kwargs[key] = value
    if "end" in table:
        kwargs["end"] = table["end"]
    try:
        return MavsdkDroneConfig(name, **kwargs)
    except AdapterConfigError as e:
        raise AdapterConfigError(where, e.field, e.expected) from None
