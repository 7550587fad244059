"""The planning frame on the globe, and the drone configuration read from TOML tables."""

from __future__ import annotations

import math
import tomllib

import pytest

from adapters.errors import AdapterConfigError
from adapters.geo import GeoOrigin, to_geodetic, to_planning
from adapters.mavsdk_config import MavsdkDroneConfig, mavsdk_config_from_table

ZURICH = GeoOrigin(47.397742, 8.545594, 488.0)


def test_the_origin_is_the_frame_origin() -> None:
    p = to_geodetic(ZURICH, 0.0, 0.0)
    assert (p.lat, p.lon, p.alt) == pytest.approx((ZURICH.lat, ZURICH.lon, ZURICH.alt))
    assert to_planning(ZURICH, ZURICH.lat, ZURICH.lon) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


@pytest.mark.parametrize(
    "xyz", [(10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (-35.5, 120.25, 12.0), (800.0, -650.0, 3.0)]
)
def test_planning_geodetic_round_trip(xyz: tuple[float, float, float]) -> None:
    p = to_geodetic(ZURICH, *xyz)
    assert to_planning(ZURICH, p.lat, p.lon, p.alt) == pytest.approx(xyz, abs=1e-6)


def test_east_is_longitude_and_north_is_latitude() -> None:
    east, north = to_geodetic(ZURICH, 100.0, 0.0), to_geodetic(ZURICH, 0.0, 100.0)
    assert east.lon > ZURICH.lon and east.lat == pytest.approx(ZURICH.lat, abs=1e-6)
    assert north.lat > ZURICH.lat and north.lon == pytest.approx(ZURICH.lon, abs=1e-9)
    # a degree of latitude is about 111 km
    assert (north.lat - ZURICH.lat) * 111_200 == pytest.approx(100.0, rel=0.01)


@pytest.mark.parametrize(
    "bad", [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (math.nan, 0.0, 0.0), (0.0, 0.0, math.inf)]
)
def test_origin_rejects_impossible_places(bad: tuple[float, float, float]) -> None:
    with pytest.raises(ValueError):
        GeoOrigin(*bad)


TABLE = """
url = "udpin://127.0.0.1:14550"
sysid = 2
origin = [47.397742, 8.545594, 488.0]
altitude_m = 15
speed = 4.5
hover_s = 2
link_timeout_s = 1.5
end = "rtl"
"""


def test_config_from_a_toml_table() -> None:
    cfg = mavsdk_config_from_table("d2", tomllib.loads(TABLE), "robots.d2")
    assert cfg == MavsdkDroneConfig(
        "d2",
        origin=ZURICH,
        url="udpin://127.0.0.1:14550",
        sysid=2,
        altitude_m=15.0,
        speed=4.5,
        hover_s=2.0,
        link_timeout_s=1.5,
        end="rtl",
    )


def test_config_defaults() -> None:
    cfg = mavsdk_config_from_table("d1", {"origin": [47.0, 8.0]}, "robots.d1")
    assert (cfg.url, cfg.sysid, cfg.altitude_m, cfg.speed, cfg.hover_s, cfg.link_timeout_s, cfg.end) == (
        "udpin://127.0.0.1:14540",
        1,
        10.0,
        None,
        0.0,
        3.0,
        "hold",
    )
    assert cfg.origin == GeoOrigin(47.0, 8.0, 0.0)
    assert (
        mavsdk_config_from_table("d1", {"origin": {"lat": 47.0, "lon": 8.0, "alt": 5}}, "r").origin.alt == 5.0
    )


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({}, "origin"),
        ({"origin": [47.0]}, "origin"),
        ({"origin": "47,8"}, "origin"),
        ({"origin": [95.0, 8.0, 0.0]}, "origin"),
        ({"origin": {"lat": 47.0, "lon": 8.0, "height": 1.0}}, "origin.height"),
        ({"origin": [47.0, 8.0], "sysid": 1.0}, "sysid"),
        ({"origin": [47.0, 8.0], "altitude_m": "10"}, "altitude_m"),
        ({"origin": [47.0, 8.0], "altitde_m": 10}, "altitde_m"),
        ({"origin": [47.0, 8.0], "name": "d2"}, "name"),
        ({"origin": [47.0, 8.0], "sysid": 0}, "sysid"),
        ({"origin": [47.0, 8.0], "sysid": "1"}, "sysid"),
        ({"origin": [47.0, 8.0], "sysid": True}, "sysid"),
        ({"origin": [47.0, 8.0], "url": "udp:/nowhere"}, "url"),
        ({"origin": [47.0, 8.0], "url": 14540}, "url"),
        ({"origin": [47.0, 8.0], "altitude_m": -3}, "altitude_m"),
        ({"origin": [47.0, 8.0], "speed": "fast"}, "speed"),
        ({"origin": [47.0, 8.0], "speed": 0}, "speed"),
        ({"origin": [47.0, 8.0], "hover_s": -1}, "hover_s"),
        ({"origin": [47.0, 8.0], "link_timeout_s": 0}, "link_timeout_s"),
        ({"origin": [47.0, 8.0], "end": "land"}, "end"),
    ],
)
def test_config_errors_name_the_field(table: dict[str, object], field: str) -> None:
    with pytest.raises(AdapterConfigError, match=rf"^robots\.d1\.{field}: expected ") as err:
        mavsdk_config_from_table("d1", table, "robots.d1")
    assert isinstance(err.value, ValueError)
    assert err.value.field == field
