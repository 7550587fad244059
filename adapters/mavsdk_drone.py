"""Drones over MAVLink through MAVSDK: a :class:`~adapters.protocol.Robot` per PX4 vehicle.

One :class:`MavsdkHub` is one MAVSDK instance listening on one URL (``udpin://HOST:PORT``:
the ground station listens, vehicles send to it); every drone on that URL shares it and
finds its vehicle by system id. A :class:`MavsdkDrone` turns a :class:`~adapters.types.Route`
into a raw MAVLink mission (take-off when on the ground, the route's points at a fixed
altitude and speed, hovers at targets, then hold or return to launch), flies it, and
reports telemetry, per-target progress, the route's outcome and link changes.

Everything the drone reports comes from its autopilot's own messages (its system id,
component 1), read from MAVSDK's MavlinkDirect stream in the order they arrive: position
and velocity (GLOBAL_POSITION_INT), armed state and flight mode (HEARTBEAT), battery
(BATTERY_STATUS, else SYS_STATUS), health (SYS_STATUS sensors, pre-arm check and a known
home, as MAVSDK's health_all_ok), in-air (EXTENDED_SYS_STATE) and the link (any message).
MAVSDK's telemetry plugin is not used: it takes these messages from every component of the
system, so a companion computer's or a smart battery's would move, drain or land the drone
in its reports. Other vehicles on the same URL have other system ids and are never heard.

Progress comes from the vehicle's MISSION_ITEM_REACHED and MISSION_CURRENT messages and is
mapped back to the route's waypoints through the mission sequence numbers of the upload. A
mission counts as aborted when the vehicle leaves mission mode on its own before finishing
(PX4 holds on a failed item, lands on a critical battery).

A ``connect()`` that fails (no vehicle with the system id within ``connect_timeout_s``:
NO_SYSTEM; a vehicle but no position yet, as PX4 before its GPS fix: TIMEOUT) leaves the
drone as it was before, so it can be called again until the vehicle is there.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .clock import Clock
from .errors import AdapterConfigError, AdapterError, CommandRejectedError, NotConnectedError
from .geo import to_geodetic, to_planning
from .mavsdk_config import DEFAULT_URL, MavsdkDroneConfig
from .types import (
    LinkChanged,
    LinkState,
    RobotUpdate,
    Route,
    RouteCompleted,
    RouteFailed,
    TargetReached,
    Telemetry,
    Waypoint,
    home_route_id,
)

log = logging.getLogger(__name__)

AUTOPILOT_COMPONENT = 1

# MAVLink numbers the mission is built from (common.xml).
_FRAME_MISSION = 2
_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
_CMD_NAV_WAYPOINT = 16
_CMD_NAV_RETURN_TO_LAUNCH = 20
_CMD_NAV_LAND = 21
_CMD_NAV_TAKEOFF = 22
_CMD_DO_CHANGE_SPEED = 178
_SPEED_TYPE_GROUND = 1
_MISSION_STATE_ACTIVE = 3
_MISSION_STATE_COMPLETE = 5
_SEVERITY_WARNING = 4
_PX4_AUTO, _PX4_AUTO_MISSION = 4, 4
_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
_MODE_FLAG_SAFETY_ARMED = 128
_LANDED_ON_GROUND, _LANDED_IN_AIR, _LANDED_TAKEOFF, _LANDED_LANDING = 1, 2, 3, 4
# SYS_STATUS sensor bits MAVSDK's health_all_ok looks at
_SENSOR_GYRO, _SENSOR_ACCEL, _SENSOR_MAG, _SENSOR_GPS, _PREARM_CHECK = 1, 2, 4, 32, 0x10000000
# PX4 custom modes (px4_custom_mode.h) by the names MAVSDK's FlightMode gives them
_PX4_MAIN_MODES = {
    1: "manual",
    2: "altctl",
    3: "posctl",
    5: "acro",
    6: "offboard",
    7: "stabilized",
    8: "rattitude",
}
_PX4_AUTO_MODES = {
    1: "ready",
    2: "takeoff",
    3: "hold",
    4: "mission",
    5: "return_to_launch",
    6: "land",
    8: "follow_me",
}

_ACCEPTANCE_M = 0.5
_AIRBORNE_M = 1.0  # above home: in the air, before the vehicle says whether it has landed
_TELEMETRY_PERIOD_S = 0.2  # wall seconds between Telemetry updates at most
_MOVING_M_S = 0.2
_HEALTH_SETTLE_S = 2.5  # wall seconds after connect before a vehicle reported not healthy is believed
# (PX4 streams HOME_POSITION at 0.5 Hz: a health without home is not believed before it had time)
_LOW_BATTERY = 0.15  # an abort with less charge than this is put down to the battery


# -- the shared MAVSDK instance -------------------------------------------------------------------


def _route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines to this module's logger instead of stdout (once per process)."""
    from mavsdk import LogLevel, log_subscribe

    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }
    mavsdk_log = logging.getLogger("mavsdk")

    def on_log(level: Any, message: str, file: str | None, line: int) -> bool:
        mavsdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True

    log_subscribe(on_log)


_logs_routed = False


class MavsdkHub:
    """One MAVSDK instance listening on ``url``, shared by every drone heard there.

    Constructing it does no I/O. The first drone's ``connect()`` opens it; it closes when
    the last drone closes, or on an explicit :meth:`close`.
    """

    def __init__(self, url: str = DEFAULT_URL, *, poll_s: float = 0.05) -> None:
        self._url = url
        self._poll_s = poll_s
        self._mavsdk: Any = None
        self._users = 0
        self._claimed: dict[int, str] = {}
        self._lock = asyncio.Lock()

    @property
    def url(self) -> str:
        return self._url

    @property
    def is_open(self) -> bool:
        return self._mavsdk is not None

    async def acquire(self, user: str, sysid: int) -> None:
        """Open the instance if it is not open yet and claim ``sysid`` for ``user``."""
        async with self._lock:
            if sysid in self._claimed:
                raise AdapterError(
                    user, f"system id {sysid} on {self._url} is already {self._claimed[sysid]}'s"
                )
            if self._mavsdk is None:
                await self._open()
            self._claimed[sysid] = user
            self._users += 1

    async def _open(self) -> None:
        global _logs_routed
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        if not _logs_routed:
            _route_mavsdk_logs()
            _logs_routed = True
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await mavsdk.add_any_connection(self._url)
        except BaseException:
            mavsdk.destroy()
            raise
        self._mavsdk = mavsdk
        log.info("mavsdk listening on %s", self._url)

    async def release(self, sysid: int) -> None:
        """Give ``sysid`` back; the last release closes the instance."""
        async with self._lock:
            if self._claimed.pop(sysid, None) is None:
                return
            self._users -= 1
            if self._users == 0:
                self._destroy()

    async def system(self, sysid: int, timeout_s: float) -> Any:
        """The vehicle with system id ``sysid`` and an autopilot, once discovered; None on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            mavsdk = self._mavsdk
            if mavsdk is None:
                raise RuntimeError(f"the MAVSDK hub on {self._url} is not open")
            for system in await mavsdk.get_systems():
                if await system.get_system_id() == sysid and await system.has_autopilot():
                    return system
            if time.monotonic() >= deadline:
                return None
            await asyncio.sleep(self._poll_s)

    async def close(self) -> None:
        """Close the instance now, whoever still uses it."""
        async with self._lock:
            self._claimed.clear()
            self._users = 0
            self._destroy()

    def _destroy(self) -> None:
        mavsdk, self._mavsdk = self._mavsdk, None
        if mavsdk is not None:
            # On the loop's thread: the systems it releases are also released by the garbage
            # collector here, and the two must not run at once.
            mavsdk.destroy()
            log.info("mavsdk on %s closed", self._url)


# -- the drone ------------------------------------------------------------------------------------


@dataclass(slots=True)
class _Flight:
    """The route being flown and how its waypoints map to the uploaded mission."""

    route: Route
    seqs: tuple[int, ...]  # mission seq of each waypoint
    total: int  # items in the mission
    reported: int = 0  # waypoints passed, in order
    expect_mission: bool = False  # the vehicle should be in mission mode (started and not paused)
    active_seen: bool = False  # the vehicle has been seen flying this mission since the last (re)start
    done: bool = False


class MavsdkDrone:
    """A PX4 drone behind the :class:`~adapters.protocol.Robot` interface, through MAVSDK."""

    def __init__(self, config: MavsdkDroneConfig, clock: Clock, hub: MavsdkHub) -> None:
        if hub.url != config.url:
            raise AdapterConfigError(config.name, "url", f"the hub's URL {hub.url!r}, got {config.url!r}")
        self._config = config
        self._clock = clock
        self._hub = hub
        self._queue: asyncio.Queue[RobotUpdate] = asyncio.Queue()
        self._tasks: list[asyncio.Task[None]] = []
        self._plugins: list[Any] = []
        self._connected = False
        self._mission: Any = None
        self._action: Any = None
        self._position_known = asyncio.Event()
        self._reset()

    def _reset(self) -> None:
        """Forget what an earlier connection (or attempt) heard from the vehicle."""
        self._link_up = True
        self._last_heard = time.monotonic()
        self._last_report = -math.inf
        self._lat = math.nan
        self._lon = math.nan
        self._batteries: dict[int, float] = {}  # BATTERY_STATUS id -> charge, 0..1
        self._sys_battery = math.nan  # SYS_STATUS's, for a vehicle that sends no BATTERY_STATUS
        self._armed = False
        self._mode = ""
        self._sensors_ok: bool | None = None  # None until the first SYS_STATUS
        self._home: tuple[float, float] | None = None  # planning frame, from HOME_POSITION
        self._health_settles_at = self._last_heard + _HEALTH_SETTLE_S
        self._in_air: bool | None = None  # None until the first EXTENDED_SYS_STATE
        self._relative_alt_m = 0.0  # above home, from GLOBAL_POSITION_INT
        self._speed = 0.0
        self._flight: _Flight | None = None
        self._last_text = ""
        self._position_known.clear()

    # -- Robot protocol --------------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self._config.name

    @property
    def config(self) -> MavsdkDroneConfig:
        return self._config

    @property
    def link_up(self) -> bool:
        return self._link_up

    async def connect(self) -> None:
        """Find the vehicle on the hub's URL and start following its messages.

        Raises :class:`CommandRejectedError` (NO_SYSTEM, or TIMEOUT for a vehicle that reports
        no position) after ``connect_timeout_s``, having let go of the hub; call it again, on
        the same drone, until the vehicle is there.
        """
        if self._connected:
            return
        cfg = self._config
        await self._hub.acquire(cfg.name, cfg.sysid)
        try:
            system = await self._hub.system(cfg.sysid, cfg.connect_timeout_s)
            if system is None:
                raise CommandRejectedError(
                    cfg.name,
                    "connect",
                    "NO_SYSTEM",
                    f"no autopilot with system id {cfg.sysid} on {cfg.url} within {cfg.connect_timeout_s} s",
                )
            self._start(system)
            try:
                async with asyncio.timeout(cfg.connect_timeout_s):
                    await self._position_known.wait()
            except TimeoutError:
                raise CommandRejectedError(
                    cfg.name,
                    "connect",
                    "TIMEOUT",
                    f"no position from the vehicle within {cfg.connect_timeout_s} s",
                ) from None
        except BaseException:
            await self._stop()
            await self._hub.release(cfg.sysid)
            raise
        self._connected = True

    async def close(self) -> None:
        if not self._connected:
            return
        self._connected = False
        await self._stop()
        await self._hub.release(self._config.sysid)

    async def updates(self) -> AsyncIterator[RobotUpdate]:
        self._require_connected()
        while True:
            yield await self._queue.get()

    async def follow(self, route: Route) -> None:
        """Upload ``route`` as a mission, arm if needed, and start it."""
        self._command("follow")
        if not route.waypoints:
            raise CommandRejectedError(self.name, "follow", "INVALID_ARGUMENT", "the route has no waypoints")
        from mavsdk.plugins.action import ActionError
        from mavsdk.plugins.mission_raw import MissionRawError

        items, seqs = self._mission_items(route)
        self._flight = None
        self._last_text = ""
        try:
            await self._mission.upload_mission(items)
        except MissionRawError as e:
            raise CommandRejectedError(
                self.name, "follow", e.result.name, "the vehicle refused the mission"
            ) from e
        flight = _Flight(route, seqs, len(items))
        self._flight = flight
        try:
            if not self._armed:
                await self._action.arm()
            flight.expect_mission = True
            await self._mission.start_mission()
        except (ActionError, MissionRawError) as e:
            self._flight = None
            raise CommandRejectedError(self.name, "follow", e.result.name, _origin_of(e)) from e
        log.info("%s: flying route %s (%d items)", self.name, route.id, len(items))

    async def pause(self) -> None:
        """Hold where it is; the mission stays loaded for :meth:`resume`."""
        self._command("pause")
        flight = self._flight
        if flight is not None:
            flight.expect_mission = False
        try:
            await self._call("pause", self._mission.pause_mission)
        except CommandRejectedError:
            if flight is not None:
                flight.expect_mission = True
            raise

    async def resume(self) -> None:
        """Continue the route from where it was paused."""
        self._command("resume")
        flight = self._flight
        if flight is None or flight.done:
            return
        flight.active_seen = False
        flight.expect_mission = True
        try:
            await self._call("resume", self._mission.start_mission)
        except CommandRejectedError:
            flight.expect_mission = False
            raise

    async def cancel(self) -> None:
        """Hold where it is and forget the route."""
        self._command("cancel")
        self._flight = None
        await self._call("cancel", self._action.hold)

    @property
    def home(self) -> tuple[float, float] | None:
        """The vehicle's home position (where it returns to launch), once it has sent one."""
        return self._home

    def restore_home(self, home: tuple[float, float]) -> None:
        """Ignored: the autopilot keeps its own home (HOME_POSITION says where)."""

    async def return_home(self, way: Sequence[Waypoint] = ()) -> None:
        """Return to launch (and land there), forgetting the route. In the air with ``way``
        given: a mission through its points to home, landing there (PX4's return mode would
        take its own way from the last point: ``RTL_TYPE``, rally points)."""
        self._command("return_home")
        self._flight = None
        home = self._home
        if not way or not self._airborne or home is None:
            await self._call("return_home", self._action.return_to_launch)
            return
        route = Route(home_route_id(self.name), (*way, Waypoint(*home)))
        items, seqs = self._mission_items(route, end="land")
        self._last_text = ""
        await self._call("return_home", lambda: self._mission.upload_mission(items))
        # Followed as a route: it is done once the vehicle begins to land at home, and failed if
        # the vehicle leaves mission mode before (a pilot's mode switch, a failsafe).
        self._flight = _Flight(route, seqs, len(items), expect_mission=True)
        try:
            await self._call("return_home", self._mission.start_mission)
        except CommandRejectedError:
            self._flight = None
            raise
        log.info("%s: returning home by %d waypoints", self.name, len(way))

    # -- commands --------------------------------------------------------------------------------

    def _require_connected(self) -> None:
        if not self._connected:
            raise NotConnectedError(self.name, "not connected: call await connect() first")

    def _command(self, command: str) -> None:
        self._require_connected()
        if not self._link_up:
            raise CommandRejectedError(self.name, command, "no_link", "no message from the vehicle")

    async def _call(self, command: str, call: Callable[[], Awaitable[Any]]) -> None:
        from mavsdk.plugins.action import ActionError
        from mavsdk.plugins.mission_raw import MissionRawError

        try:
            await call()
        except (ActionError, MissionRawError) as e:
            raise CommandRejectedError(self.name, command, e.result.name, _origin_of(e)) from e

    def _mission_items(self, route: Route, end: str | None = None) -> tuple[list[Any], tuple[int, ...]]:
        """The raw mission for ``route`` and the mission seq of each of its waypoints; ``end``
        ("hold", "rtl" or "land" at its last waypoint; None: the configured one) is what the
        vehicle does after it."""
        from mavsdk.plugins.mission_raw import MissionItem

        cfg = self._config
        nan = math.nan
        items: list[Any] = []
        altitude = cfg.altitude_m if route.altitude_m is None else route.altitude_m

        def add(
            command: int,
            frame: int,
            params: tuple[float, float, float, float],
            lat: float,
            lon: float,
            z: float,
        ) -> int:
            seq = len(items)
            x, y = (0, 0) if math.isnan(lat) else (round(lat * 1e7), round(lon * 1e7))
            items.append(MissionItem(seq, frame, command, int(seq == 0), 1, *params, x, y, z, 0))
            return seq

        if not self._airborne:
            add(
                _CMD_NAV_TAKEOFF,
                _FRAME_GLOBAL_RELATIVE_ALT_INT,
                (0.0, 0.0, 0.0, nan),
                self._lat,
                self._lon,
                altitude,
            )
        speed = route.speed or cfg.speed  # a route's own speed (the survey's) comes first
        if speed:
            add(_CMD_DO_CHANGE_SPEED, _FRAME_MISSION, (_SPEED_TYPE_GROUND, speed, -1.0, 0.0), nan, nan, 0.0)
        hover = route.hover_s or cfg.hover_s
        seqs = []
        for w in route.waypoints:
            p = to_geodetic(cfg.origin, w.x, w.y)
            hold = hover if w.target is not None else 0.0
            params = (hold, _ACCEPTANCE_M, 0.0, nan)
            seqs.append(
                add(_CMD_NAV_WAYPOINT, _FRAME_GLOBAL_RELATIVE_ALT_INT, params, p.lat, p.lon, altitude)
            )
        end = end or cfg.end
        if end == "rtl":
            add(_CMD_NAV_RETURN_TO_LAUNCH, _FRAME_MISSION, (0.0, 0.0, 0.0, 0.0), nan, nan, 0.0)
        elif end == "land" and route.waypoints:
            last = route.waypoints[-1]
            p = to_geodetic(cfg.origin, last.x, last.y)
            add(_CMD_NAV_LAND, _FRAME_GLOBAL_RELATIVE_ALT_INT, (0.0, 0.0, 0.0, nan), p.lat, p.lon, 0.0)
        return items, tuple(seqs)

    # -- streams ---------------------------------------------------------------------------------

    def _start(self, system: Any) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

        self._reset()
        self._mission = MissionRawAsync(system)
        self._action = ActionAsync(system)
        direct = MavlinkDirectAsync(system)
        self._plugins = [self._mission, self._action, direct]
        stream = self._follow_stream(direct.subscribe_message(""), self._on_mavlink)
        self._tasks.append(asyncio.create_task(stream, name=f"{self.name}:mavlink"))
        self._tasks.append(asyncio.create_task(self._watch_link(), name=f"{self.name}:link"))

    async def _stop(self) -> None:
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                try:
                    await task
                except Exception:
                    log.exception("%s: stream task %s had failed", self.name, task.get_name())
        plugins, self._plugins = self._plugins, []
        for plugin in plugins:
            plugin.destroy()
        self._mission = self._action = None
        self._flight = None
        self._position_known.clear()

    async def _follow_stream(self, stream: AsyncIterator[Any], handler: Callable[[Any], None]) -> None:
        async with contextlib.aclosing(stream):  # type: ignore[type-var]
            async for value in stream:
                try:
                    handler(value)
                except Exception:  # one bad value must not end the stream
                    log.exception("%s: could not handle %r", self.name, value)

    async def _watch_link(self) -> None:
        timeout = self._config.link_timeout_s
        period = min(0.1, timeout / 4)
        while True:
            await asyncio.sleep(period)
            if self._connected and self._link_up and time.monotonic() - self._last_heard > timeout:
                self._link_up = False
                log.warning("%s: link lost (nothing heard for %.1f s)", self.name, timeout)
                self._emit(LinkChanged(self.name, self._clock.now(), LinkState.LOST))

    def _emit(self, update: RobotUpdate) -> None:
        self._queue.put_nowait(update)

    def _heard(self) -> None:
        self._last_heard = time.monotonic()
        if not self._link_up:
            self._link_up = True
            log.warning("%s: link up again", self.name)
            self._emit(LinkChanged(self.name, self._clock.now(), LinkState.UP))

    # the autopilot's messages, in the order it sent them

    def _on_mavlink(self, msg: Any) -> None:
        if msg.system_id != self._config.sysid or msg.component_id != AUTOPILOT_COMPONENT:
            return  # another vehicle, or another component of this one (camera, companion, ...)
        self._heard()
        handler = self._handlers.get(msg.message_name)
        if handler is None:
            return
        try:
            fields = json.loads(msg.fields_json)
        except ValueError:
            log.warning("%s: unreadable %s: %r", self.name, msg.message_name, msg.fields_json)
            return
        handler(self, fields)

    def _on_global_position(self, f: Mapping[str, Any]) -> None:
        lat, lon = float(f.get("lat", 0)) * 1e-7, float(f.get("lon", 0)) * 1e-7
        if not (math.isfinite(lat) and math.isfinite(lon)):
            return
        self._lat, self._lon = lat, lon
        self._relative_alt_m = float(f.get("relative_alt", 0)) / 1000.0
        self._speed = math.hypot(float(f.get("vx", 0)), float(f.get("vy", 0)), float(f.get("vz", 0))) / 100.0
        self._position_known.set()
        now = time.monotonic()
        # Health combines SYS_STATUS and HOME_POSITION, which arrive apart: a first "not ok"
        # is believed only once both have had time to arrive.
        healthy = self._healthy
        settled = healthy or (self._sensors_ok is not None and now >= self._health_settles_at)
        known = not math.isnan(self._battery) and self._mode != "" and settled
        if known and self._link_up and now - self._last_report >= _TELEMETRY_PERIOD_S:
            self._last_report = now
            self._emit(self._telemetry_update())

    @property
    def _battery(self) -> float:
        """The lowest charge among the batteries the autopilot reports (SYS_STATUS's if none)."""
        return min(self._batteries.values()) if self._batteries else self._sys_battery

    @property
    def _airborne(self) -> bool:
        """In the air, as EXTENDED_SYS_STATE says; before it has said (just after a reconnect),
        higher above home than a vehicle on the ground would read."""
        return self._relative_alt_m > _AIRBORNE_M if self._in_air is None else self._in_air

    @property
    def _healthy(self) -> bool:
        return bool(self._sensors_ok) and self._home is not None

    def _telemetry_update(self) -> Telemetry:
        x, y, _ = to_planning(self._config.origin, self._lat, self._lon)
        return Telemetry(
            robot=self.name,
            at_s=self._clock.now(),
            x=x,
            y=y,
            battery=self._battery,
            moving=self._speed > _MOVING_M_S,
            armed=self._armed,
            mode=self._mode,
            healthy=self._healthy,
        )

    def _on_battery_status(self, f: Mapping[str, Any]) -> None:
        remaining = int(f.get("battery_remaining", -1))
        if remaining >= 0:
            self._batteries[int(f.get("id", 0))] = min(1.0, remaining / 100.0)

    def _on_sys_status(self, f: Mapping[str, Any]) -> None:
        remaining = int(f.get("battery_remaining", -1))
        if remaining >= 0:
            self._sys_battery = min(1.0, remaining / 100.0)
        present = int(f.get("onboard_control_sensors_present", 0))
        health = int(f.get("onboard_control_sensors_health", 0))

        def ok(bit: int) -> bool:  # a sensor the vehicle does not have cannot fail
            return not present & bit or bool(health & bit)

        self._sensors_ok = (
            ok(_SENSOR_GYRO)
            and bool(health & _SENSOR_ACCEL)  # PX4 up to 1.15 does not set it present
            and ok(_SENSOR_MAG)
            and bool(present & _SENSOR_GPS and health & _SENSOR_GPS)  # global (and so local) position
            and bool(health & _PREARM_CHECK)
        )

    def _on_home_position(self, f: Mapping[str, Any]) -> None:
        if "latitude" not in f or "longitude" not in f:
            return
        lat, lon = float(f["latitude"]) * 1e-7, float(f["longitude"]) * 1e-7
        if math.isfinite(lat) and math.isfinite(lon):
            self._home = to_planning(self._config.origin, lat, lon)[:2]

    def _on_extended_sys_state(self, f: Mapping[str, Any]) -> None:
        landed = int(f.get("landed_state", 0))
        if landed in (_LANDED_IN_AIR, _LANDED_TAKEOFF, _LANDED_LANDING):
            self._in_air = True
        elif landed == _LANDED_ON_GROUND:
            self._in_air = False

    def _on_heartbeat_message(self, f: Mapping[str, Any]) -> None:
        base, custom = int(f.get("base_mode", 0)), int(f.get("custom_mode", 0))
        self._armed = bool(base & _MODE_FLAG_SAFETY_ARMED)
        if base & _MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._mode = _px4_mode_name(custom)
        flight = self._flight
        if flight is not None and not flight.done:
            self._on_heartbeat(flight, custom)

    def _on_statustext(self, f: Mapping[str, Any]) -> None:
        if int(f.get("severity", 7)) <= _SEVERITY_WARNING:
            self._last_text = str(f.get("text", "")).rstrip("\x00")

    # mission progress

    def _on_mission_item_reached(self, f: Mapping[str, Any]) -> None:
        flight = self._flight
        if flight is None or flight.done:
            return
        seq = int(f.get("seq", -1))
        if seq in flight.seqs:
            self._pass(flight, flight.seqs.index(seq) + 1)

    def _on_mission_current_message(self, f: Mapping[str, Any]) -> None:
        flight = self._flight
        if flight is not None and not flight.done:
            self._on_mission_current(flight, f)

    _handlers: Mapping[str, Callable[[MavsdkDrone, Mapping[str, Any]], None]] = {
        "GLOBAL_POSITION_INT": _on_global_position,
        "HEARTBEAT": _on_heartbeat_message,
        "SYS_STATUS": _on_sys_status,
        "BATTERY_STATUS": _on_battery_status,
        "HOME_POSITION": _on_home_position,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "STATUSTEXT": _on_statustext,
        "MISSION_ITEM_REACHED": _on_mission_item_reached,
        "MISSION_CURRENT": _on_mission_current_message,
    }

    def _on_heartbeat(self, flight: _Flight, custom_mode: int) -> None:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        in_mission = main == _PX4_AUTO and sub == _PX4_AUTO_MISSION
        if in_mission:
            if flight.expect_mission:
                flight.active_seen = True
        elif flight.expect_mission and flight.active_seen:
            self._fail(flight)

    def _on_mission_current(self, flight: _Flight, fields: Mapping[str, Any]) -> None:
        if int(fields.get("total", -1)) != flight.total:
            return  # from another mission than the one uploaded
        seq, state = int(fields.get("seq", -1)), int(fields.get("mission_state", 0))
        if state == _MISSION_STATE_ACTIVE and flight.expect_mission:
            flight.active_seen = True
        if not flight.active_seen:
            return
        if state == _MISSION_STATE_COMPLETE or seq > flight.seqs[-1]:
            self._pass(flight, len(flight.seqs))
            flight.done = True
            self._flight = None
            self._emit(RouteCompleted(self.name, flight.route.id, self._clock.now()))
        else:
            self._pass(flight, sum(1 for s in flight.seqs if s < seq))

    def _pass(self, flight: _Flight, count: int) -> None:
        """Mark the first ``count`` waypoints passed, reporting each target among them once."""
        now = self._clock.now()
        while flight.reported < count:
            w = flight.route.waypoints[flight.reported]
            flight.reported += 1
            if w.target is not None:
                self._emit(TargetReached(self.name, flight.route.id, w.target, now))

    def _fail(self, flight: _Flight) -> None:
        flight.done = True
        self._flight = None
        low = not math.isnan(self._battery) and self._battery <= _LOW_BATTERY
        code = "battery" if low or "battery" in self._last_text.lower() else "aborted"
        reason = self._last_text or f"the vehicle left mission mode ({self._mode or 'unknown'})"
        log.warning("%s: route %s failed: %s", self.name, flight.route.id, reason)
        self._emit(RouteFailed(self.name, flight.route.id, self._clock.now(), reason, code))


def _px4_mode_name(custom_mode: int) -> str:
    """A PX4 custom mode by the name MAVSDK's FlightMode gives it (``unknown`` if it has none)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == _PX4_AUTO:
        return _PX4_AUTO_MODES.get(sub, "unknown")
    return _PX4_MAIN_MODES.get(main, "unknown")


def _origin_of(error: Any) -> str:
    return f"{getattr(error, 'origin', 'the vehicle')} failed"
