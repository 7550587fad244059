"""A fake PX4 autopilot in its own process: MAVLink 2 over UDP, kinematic flight, injected faults.

It speaks enough of PX4's dialect for a MAVSDK ground station to treat it as a real
multicopter: PX4-flavoured heartbeats and custom modes, health, battery and position
streams, the mission upload and download protocol, and the commands a ground station
sends. It flies its mission kinematically in mission time (``--time-scale`` mission
seconds per wall second) and can be told to misbehave at given mission times, counted
from the ground station's first message (as a simulated robot counts them from its
``connect()``), so that they line up with the mission however long the ground station
takes to start.

Run it as ``choral sim drone --mavlink udpout:127.0.0.1:14540`` or
``python -m adapters.fake_autopilot --mavlink udpout:127.0.0.1:14540``. It prints
``READY sysid=N`` once it is sending heartbeats and exits 0 on SIGTERM or SIGINT.

Two options stand for the rest of a real vehicle. ``--gps-fix-after S``: for S wall seconds
after start the estimator has no global position, so, as PX4, it sends no GLOBAL_POSITION_INT
and no HOME_POSITION and reports its GPS and pre-arm checks failing. ``--companion``: another
component of the same system (191, an onboard computer) talks on the same link, as a
companion computer or smart peripheral does, and keeps talking while the autopilot is
silent. It is built to mislead a ground station that does not check component ids: its
heartbeat claims a custom mode (AUTO.LAND) and armed, and it sends a position 300 m away, an
almost flat battery, an in-air state, unhealthy sensors, a completed MISSION_CURRENT sized
like the autopilot's mission, MISSION_ITEM_REACHED for every item, and a battery warning.

Only light modules are imported at the top: the CLI imports this module to build its
parser, so pymavlink and pymap3d are imported when the autopilot runs.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from types import FrameType
from typing import TYPE_CHECKING, Any

from .argtypes import lat_lon_alt
from .argtypes import non_negative as _non_negative
from .argtypes import positive as _positive
from .sim import split_fault

if TYPE_CHECKING:
    from .geo import GeoOrigin

# -- MAVLink's numbers (common.xml), from pymavlink, which is imported when they are first used --


class _Dialect:
    """pymavlink's MAVLink 2 common dialect, imported on first use: the CLI imports this module
    to build its parser, and pymavlink is only needed once the autopilot runs."""

    def __getattr__(self, name: str) -> int:
        from pymavlink.dialects.v20 import common

        value = getattr(common, name)  # every name used here is an enum value or message id
        if not isinstance(value, int):
            raise TypeError(f"pymavlink's {name} is not a MAVLink number")
        return value


mav = _Dialect()


def healthy_sensors() -> int:
    """Sensors reported present, enabled and healthy, and the pre-arm check passed."""
    return (
        mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
        | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | mav.MAV_SYS_STATUS_SENSOR_GPS
        | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | mav.MAV_SYS_STATUS_AHRS
        | mav.MAV_SYS_STATUS_SENSOR_BATTERY
        | mav.MAV_SYS_STATUS_PREARM_CHECK
    )


def capabilities() -> int:
    """What AUTOPILOT_VERSION says the autopilot can do (MAV_PROTOCOL_CAPABILITY)."""
    return (
        mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
        | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
        | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    )


COMPANION_EVERY_S = 0.25  # wall seconds between the companion's bursts
COMPANION_OFFSET_M = 300.0  # where its misleading position is, east and north of home

FORCE_MAGIC = 21196.0
CRITICAL_BATTERY = 0.07
ACCEPTANCE_M = 0.05  # distance at which a point counts as reached (the step lands on it exactly)
CLIMB_M_S = 3.0
DESCENT_M_S = 2.0
DEFAULT_TAKEOFF_M = 2.5
MAX_STEP_S = 1.0  # mission seconds simulated in one step at most


class Px4Mode(Enum):
    """PX4 flight modes as (main mode, sub mode), the way PX4 packs them into custom_mode."""

    MANUAL = (1, 0)
    POSCTL = (3, 0)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)

    @property
    def main(self) -> int:
        main: int = self.value[0]
        return main

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Px4Mode | None:
        for mode in cls:
            if mode.value == (main, sub) or (mode.value[0] == main and main != 4 and sub == 0):
                return mode
        return None


#: The modes that end by landing: PX4 holds once one has landed the vehicle and it disarms.
_HOLD_ONCE_LANDED = (Px4Mode.AUTO_MISSION, Px4Mode.AUTO_RTL, Px4Mode.AUTO_LAND)


class FaultKind(StrEnum):
    LINK_LOSS = "link_loss"  # silent both ways, for DURATION or for good; flight goes on
    FAILED_LEG = "failed_leg"  # the current (or next) mission item fails: the mission aborts and it holds
    FLAT_BATTERY = "flat_battery"  # in flight, the battery drops to critical: the mission aborts, it lands
    BATTERY_SAG = "battery_sag"  # the battery drops by a large step
    ARMING_REFUSED = "arming_refused"  # ARM commands are denied, for DURATION or for good
    STUCK = "stuck"  # stops where it is but keeps reporting, for DURATION or for good


BATTERY_SAG_STEP = 0.4


@dataclass(frozen=True, slots=True)
class AutopilotFault:
    """A fault that starts ``at_s`` mission seconds after start; ``duration_s`` None lasts for good."""

    kind: FaultKind
    at_s: float
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at_s) and self.at_s >= 0):
            raise ValueError(f"fault time must be >= 0 seconds, got {self.at_s}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"fault duration must be positive, got {self.duration_s}")

    def active(self, t: float) -> bool:
        return t >= self.at_s and (self.duration_s is None or t < self.at_s + self.duration_s)


def parse_fault(text: str) -> AutopilotFault:
    """``KIND:SECONDS[:DURATION]``, e.g. ``link_loss:20:5`` or ``failed_leg:3``."""
    try:
        kind, at_s, duration = split_fault(text, [k.value for k in FaultKind])
        return AutopilotFault(FaultKind(kind), at_s, duration)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"fault {text!r}: {e}") from None


def _sysid(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= value <= 254:
        raise argparse.ArgumentTypeError(f"system id must be in 1..254, got {value}")
    return value


def _udpout(text: str) -> str:
    if not text.startswith("udpout:") or len(text.split(":")) != 3:
        raise argparse.ArgumentTypeError(f"expected udpout:HOST:PORT, got {text!r}")
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mavlink",
        required=True,
        type=_udpout,
        metavar="udpout:HOST:PORT",
        help="where the ground station listens, e.g. udpout:127.0.0.1:14540",
    )
    parser.add_argument("--sysid", type=_sysid, default=1, help="MAVLink system id (default 1)")
    parser.add_argument(
        "--home",
        type=lat_lon_alt("home"),
        default=(47.397742, 8.545594, 488.0),
        metavar="LAT,LON,ALT",
        help="home and start position: degrees, metres above the ellipsoid (default PX4's Zurich)",
    )
    parser.add_argument("--speed", type=_positive, default=5.0, help="cruise speed, m/s (default 5)")
    parser.add_argument(
        "--time-scale",
        type=_positive,
        default=1.0,
        metavar="K",
        help="mission seconds per wall second: flight, hover and battery run K times faster (default 1)",
    )
    parser.add_argument(
        "--fault",
        type=parse_fault,
        action="append",
        default=[],
        metavar="KIND:SECONDS[:DURATION]",
        help="inject a fault SECONDS mission seconds after the ground station's first message; KIND one of "
        + ", ".join(k.value for k in FaultKind),
    )
    parser.add_argument(
        "--max-distance",
        type=_positive,
        default=1000.0,
        metavar="M",
        help="missions with a point farther than M metres from home are denied (default 1000)",
    )
    parser.add_argument("--exit-after", type=_positive, metavar="S", help="exit after S wall seconds")
    parser.add_argument(
        "--gps-fix-after",
        type=_non_negative,
        default=0.0,
        metavar="S",
        help="no global position (no GLOBAL_POSITION_INT or HOME_POSITION) for S wall seconds after start",
    )
    parser.add_argument(
        "--companion",
        action="store_true",
        help="a misleading companion computer (component 191 of this system) talks on the same link",
    )
    parser.add_argument("--verbose", action="store_true", help="log messages it does not handle to stderr")


# -- the vehicle ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT as uploaded: lat/lon in 1e-7 degrees, z in metres per ``frame``."""

    seq: int
    frame: int
    command: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass(slots=True)
class Vehicle:
    """A multicopter's state in its local ENU frame about home (metres; u above home)."""

    origin: GeoOrigin
    cruise_speed: float
    battery_per_m: float = 1.0 / 4000.0
    battery_per_s_armed: float = 1.0 / 1500.0
    battery_per_s_idle: float = 1.0 / 20000.0
    e: float = 0.0
    n: float = 0.0
    u: float = 0.0
    ve: float = 0.0
    vn: float = 0.0
    vu: float = 0.0
    battery: float = 1.0
    armed: bool = False
    mode: Px4Mode = Px4Mode.POSCTL
    landing: bool = False
    taking_off: bool = False
    speed: float = 0.0
    items: list[MissionItem] = field(default_factory=list)
    current: int = 0
    mission_state: int = mav.MISSION_STATE_NO_MISSION
    arrived: bool = False  # the current item's point has been reached (its hold may be running)
    hold_until: float = 0.0
    hold_at: tuple[float, float, float] = (0.0, 0.0, 0.0)
    takeoff_to: float = DEFAULT_TAKEOFF_M
    rtl_phase: int = 0  # 0 fly home at altitude, 1 descend
    stuck: bool = False
    on_reached: Callable[[int], None] = lambda seq: None
    on_text: Callable[[int, str], None] = lambda severity, text: None
    on_mission_current: Callable[[], None] = lambda: None

    @property
    def in_air(self) -> bool:
        return self.u > 0.1

    @property
    def landed_state(self) -> int:
        if self.taking_off:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.landing and self.in_air:
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR if self.in_air else mav.MAV_LANDED_STATE_ON_GROUND

    # -- commands --

    def set_mode(self, mode: Px4Mode) -> bool:
        """Switch mode as PX4 would; False when the switch is refused."""
        if mode is Px4Mode.AUTO_MISSION:
            if not self.items:
                return False
            if self.mission_state in (mav.MISSION_STATE_NOT_STARTED, mav.MISSION_STATE_PAUSED):
                self.mission_state = mav.MISSION_STATE_ACTIVE
                self.on_mission_current()
        elif self.mode is Px4Mode.AUTO_MISSION and self.mission_state == mav.MISSION_STATE_ACTIVE:
            self.mission_state = mav.MISSION_STATE_PAUSED
            self.on_mission_current()
        self.mode = mode
        self.landing = mode is Px4Mode.AUTO_LAND
        self.taking_off = mode is Px4Mode.AUTO_TAKEOFF and self.armed
        self.hold_at = (self.e, self.n, self.u)
        self.rtl_phase = 0
        return True

    def load_mission(self, items: list[MissionItem]) -> None:
        was_running = self.mode is Px4Mode.AUTO_MISSION
        self.items = items
        self.current = 0
        self.arrived = False
        self.mission_state = mav.MISSION_STATE_NOT_STARTED if items else mav.MISSION_STATE_NO_MISSION
        if was_running:
            self.set_mode(Px4Mode.AUTO_LOITER)
        self.on_mission_current()

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.items):
            return False
        self.current, self.arrived = seq, False
        if self.mission_state == mav.MISSION_STATE_COMPLETE:
            self.mission_state = mav.MISSION_STATE_PAUSED
        self.on_mission_current()
        return True

    def abort_mission(self, mode: Px4Mode, severity: int, text: str) -> None:
        self.on_text(severity, text)
        if self.mode is Px4Mode.AUTO_MISSION and self.mission_state == mav.MISSION_STATE_ACTIVE:
            self.mission_state = mav.MISSION_STATE_PAUSED
            self.on_mission_current()
        self.set_mode(mode)

    # -- kinematics --

    def _item_point(self, item: MissionItem) -> tuple[float, float, float]:
        from .geo import to_planning

        if item.x == 0 and item.y == 0:
            e, n = self.e, self.n
        else:
            e, n, _ = to_planning(self.origin, item.x * 1e-7, item.y * 1e-7)
        u = (
            item.z - self.origin.alt
            if item.frame in (mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL)
            else item.z
        )
        return e, n, u

    def _fly_to(self, target: tuple[float, float, float], speed: float, dt: float) -> tuple[bool, float]:
        """Move straight toward ``target``; returns (arrived, metres moved)."""
        de, dn, du = target[0] - self.e, target[1] - self.n, target[2] - self.u
        d = math.sqrt(de * de + dn * dn + du * du)
        budget = speed * dt
        if d <= max(budget, ACCEPTANCE_M):
            self.e, self.n, self.u = target
            return True, d
        k = budget / d
        self.e, self.n, self.u = self.e + de * k, self.n + dn * k, self.u + du * k
        return False, budget

    def _vertical(self, to_u: float, dt: float) -> bool:
        rate = CLIMB_M_S if to_u > self.u else DESCENT_M_S
        arrived, _ = self._fly_to((self.e, self.n, to_u), rate, dt)
        return arrived

    def _touch_down(self) -> None:
        self.u = 0.0
        self.landing = False
        self.armed = False

    def _hold_if_landed(self) -> None:
        """After a step that began armed: PX4 switches a vehicle that an autonomous mode has
        landed to Hold as it disarms (so that it can take off again)."""
        if not self.armed and self.mode in _HOLD_ONCE_LANDED:
            self.mode = Px4Mode.AUTO_LOITER

    def step(self, t: float, dt: float) -> None:
        """Advance ``dt`` mission seconds ending at mission time ``t``."""
        e0, n0, u0 = self.e, self.n, self.u
        if self.armed and not self.stuck:
            self._step_mode(t, dt)
            self._hold_if_landed()
        moved = math.dist((e0, n0, u0), (self.e, self.n, self.u))
        if dt > 0:
            self.ve, self.vn, self.vu = (self.e - e0) / dt, (self.n - n0) / dt, (self.u - u0) / dt
        rate = self.battery_per_s_armed if self.armed else self.battery_per_s_idle
        self.battery = max(0.0, self.battery - moved * self.battery_per_m - dt * rate)
        if (
            self.armed
            and self.in_air
            and self.battery <= CRITICAL_BATTERY
            and self.mode is not Px4Mode.AUTO_LAND
        ):
            self.abort_mission(Px4Mode.AUTO_LAND, mav.MAV_SEVERITY_CRITICAL, "Battery critical: landing")

    def _step_mode(self, t: float, dt: float) -> None:
        mode = self.mode
        if mode is Px4Mode.AUTO_MISSION:
            self._step_mission(t, dt)
        elif mode is Px4Mode.AUTO_TAKEOFF:
            if self._vertical(self.takeoff_to, dt):
                self.taking_off = False
                self.set_mode(Px4Mode.AUTO_LOITER)
        elif mode is Px4Mode.AUTO_LAND:
            if self._vertical(0.0, dt):
                self._touch_down()
        elif mode is Px4Mode.AUTO_RTL:
            if self._return_home(dt):
                self._touch_down()
        elif mode is Px4Mode.AUTO_LOITER and self.in_air:
            self._fly_to(self.hold_at, self.cruise_speed, dt)

    def _return_home(self, dt: float) -> bool:
        """Fly home at least 5 m up, then descend; True on touchdown."""
        if self.rtl_phase == 0:
            arrived, _ = self._fly_to((0.0, 0.0, max(self.u, 5.0)), self.speed or self.cruise_speed, dt)
            if arrived:
                self.rtl_phase = 1
            return False
        self.landing = True
        return self._vertical(0.0, dt)

    def _advance(self) -> None:
        self.current += 1
        self.arrived = False
        if self.current >= len(self.items):
            self.current = len(self.items) - 1
            self.mission_state = mav.MISSION_STATE_COMPLETE
            self.hold_at = (self.e, self.n, self.u)
            self.on_text(mav.MAV_SEVERITY_INFO, "Mission finished, loitering")
        self.on_mission_current()

    def _step_mission(self, t: float, dt: float) -> None:
        if self.mission_state != mav.MISSION_STATE_ACTIVE:
            if self.in_air:
                self._fly_to(self.hold_at, self.cruise_speed, dt)
            return
        for _ in range(len(self.items) + 1):  # DO items take no time; bounded by the item count
            item = self.items[self.current]
            cmd = item.command
            if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
                if item.params[1] > 0:
                    self.speed = item.params[1]
                self._advance()
            elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
                _, _, u = self._item_point(item)
                self.taking_off = True
                if self._vertical(max(u, 1.0), dt):
                    self.taking_off = False
                    self.on_reached(item.seq)
                    self._advance()
                return
            elif cmd in (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LOITER_TIME):
                if not self.arrived:
                    arrived, _ = self._fly_to(self._item_point(item), self.speed or self.cruise_speed, dt)
                    if not arrived:
                        return
                    self.arrived = True
                    self.hold_until = t + max(0.0, item.params[0])
                    self.on_reached(item.seq)
                if t < self.hold_until:
                    return
                self._advance()
            elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                if self._return_home(dt):
                    self._touch_down()
                    self.on_reached(item.seq)
                    self._advance()
                return
            elif cmd == mav.MAV_CMD_NAV_LAND:
                e, n, _ = self._item_point(item)
                self.landing = True
                over, _ = self._fly_to((e, n, self.u), self.speed or self.cruise_speed, dt)
                if over and self._vertical(0.0, dt):
                    self._touch_down()
                    self.on_reached(item.seq)
                    self._advance()
                return
            else:
                self._advance()  # items it does not fly are skipped, as PX4 does with unknown DO items
            if self.mission_state != mav.MISSION_STATE_ACTIVE:
                return


# -- the MAVLink side ----------------------------------------------------------------------------


@dataclass(slots=True)
class _Upload:
    count: int
    items: list[MissionItem]
    requested_at: float
    retries: int = 0


class Autopilot:
    """The MAVLink endpoint: periodic streams, the mission protocol, commands and faults."""

    def __init__(self, args: argparse.Namespace, conn: Any, origin: GeoOrigin) -> None:
        self.args = args
        self.conn = conn
        self.mav = conn.mav
        self.origin = origin
        self.scale: float = args.time_scale
        self.faults: tuple[AutopilotFault, ...] = tuple(args.fault)
        self.fired: set[int] = set()
        self.vehicle = Vehicle(origin=origin, cruise_speed=args.speed)
        self.vehicle.on_reached = self._send_reached
        self.vehicle.on_text = self._send_text
        self.vehicle.on_mission_current = self._send_mission_current
        self.wall0 = time.monotonic()
        self.upload: _Upload | None = None
        self.gcs: tuple[int, int] = (255, 190)
        # Sent in this order each period: health and home go out just before the heartbeat.
        self.intervals: dict[int, float] = {
            mav.MAVLINK_MSG_ID_SYS_STATUS: 0.25,
            mav.MAVLINK_MSG_ID_HOME_POSITION: 0.25,
            mav.MAVLINK_MSG_ID_HEARTBEAT: 0.25,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: 0.25,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.25,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.05,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: 0.25,
        }
        self.next_send: dict[int, float] = {}
        self.silent = False
        self.contact0: float | None = None  # when the ground station was first heard
        # Another component of this system on the same link, with its own sequence numbers.
        self.companion: Any = (
            type(conn.mav)(conn, srcSystem=args.sysid, srcComponent=mav.MAV_COMP_ID_ONBOARD_COMPUTER)
            if args.companion
            else None
        )
        self.companion_next = 0.0
        self.companion_reached = 0

    def has_fix(self) -> bool:
        """Whether the estimator has a global position yet (``--gps-fix-after``)."""
        fix_after: float = self.args.gps_fix_after
        return time.monotonic() - self.wall0 >= fix_after

    def t(self) -> float:
        return (time.monotonic() - self.wall0) * self.scale

    def fault_t(self) -> float:
        """Mission seconds since the ground station's first message (-inf before it)."""
        if self.contact0 is None:
            return -math.inf
        return (time.monotonic() - self.contact0) * self.scale

    def log(self, text: str) -> None:
        if self.args.verbose:
            print(f"fake_autopilot[{self.args.sysid}]: {text}", file=sys.stderr, flush=True)

    # -- sending --

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self.wall0) * 1000) & 0xFFFFFFFF

    def send_stream(self, msg_id: int) -> None:
        if self.silent:
            return
        if (
            msg_id in (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_HOME_POSITION)
            and not self.has_fix()
        ):
            return  # PX4 publishes neither before its estimator has a global position
        v = self.vehicle
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
            if v.mode.main == 4:
                base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
            elif v.mode is Px4Mode.MANUAL:
                base |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if v.armed:
                base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
            state = mav.MAV_STATE_ACTIVE if v.armed else mav.MAV_STATE_STANDBY
            self.mav.heartbeat_send(
                mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, v.mode.custom_mode, state
            )
        elif msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
            health = healthy_sensors()
            if not self.has_fix():
                health &= ~(mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_PREARM_CHECK)
            self.mav.sys_status_send(
                healthy_sensors(),
                healthy_sensors(),
                health,
                200,
                int(self._voltage() * 1000),
                1000 if v.armed else 100,
                round(v.battery * 100),
                0,
                0,
                0,
                0,
                0,
                0,
            )
        elif msg_id == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [int(self._voltage() * 1000 / 4)] * 4 + [65535] * 6
            self.mav.battery_status_send(
                0,
                1,
                1,
                2500,
                cells,
                1000 if v.armed else 100,
                -1,
                -1,
                round(v.battery * 100),
            )
        elif msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.mav.extended_sys_state_send(0, v.landed_state)
        elif msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION:
            self.mav.home_position_send(
                int(self.origin.lat * 1e7),
                int(self.origin.lon * 1e7),
                int(self.origin.alt * 1000),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(time.time() * 1e6),
            )
        elif msg_id == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            from .geo import to_geodetic

            p = to_geodetic(self.origin, v.e, v.n, v.u)
            hdg = (
                int(math.degrees(math.atan2(v.ve, v.vn)) % 360 * 100)
                if math.hypot(v.ve, v.vn) > 0.1
                else 65535
            )
            self.mav.global_position_int_send(
                self._boot_ms(),
                round(p.lat * 1e7),
                round(p.lon * 1e7),
                round(p.alt * 1000),
                round(v.u * 1000),
                int(v.vn * 100),
                int(v.ve * 100),
                int(-v.vu * 100),
                hdg,
            )
        elif msg_id == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
            self._send_mission_current()
        elif msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.mav.autopilot_version_send(
                capabilities(),
                0x010E0000,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                1000 + self.args.sysid,
            )

    def send_companion(self) -> None:
        """The companion's burst: everything a careless ground station would take for the
        autopilot's, and get wrong."""
        c, v = self.companion, self.vehicle
        if c is None or time.monotonic() < self.companion_next:
            return
        self.companion_next = time.monotonic() + COMPANION_EVERY_S
        from .geo import to_geodetic

        land = Px4Mode.AUTO_LAND.custom_mode
        c.heartbeat_send(
            mav.MAV_TYPE_ONBOARD_CONTROLLER,
            mav.MAV_AUTOPILOT_INVALID,
            mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED,
            land,
            mav.MAV_STATE_ACTIVE,
        )
        p = to_geodetic(self.origin, COMPANION_OFFSET_M, COMPANION_OFFSET_M, 50.0)
        c.global_position_int_send(
            self._boot_ms(), round(p.lat * 1e7), round(p.lon * 1e7), round(p.alt * 1000), 50000, 800, 0, 0, 0
        )
        c.battery_status_send(0, 1, 1, 2500, [3300] * 4 + [65535] * 6, 2000, -1, -1, 3)
        c.sys_status_send(healthy_sensors(), healthy_sensors(), 0, 900, 13200, 2000, 3, 0, 0, 0, 0, 0, 0)
        c.extended_sys_state_send(0, mav.MAV_LANDED_STATE_IN_AIR)
        total = len(v.items)
        c.mission_current_send(total, total, mav.MISSION_STATE_COMPLETE, 0)
        if total:
            c.mission_item_reached_send(self.companion_reached % total)
            self.companion_reached += 1
        c.statustext_send(mav.MAV_SEVERITY_CRITICAL, b"Battery critical: landing")

    def _voltage(self) -> float:
        return 14.0 + 2.8 * self.vehicle.battery

    def _send_mission_current(self) -> None:
        if self.silent:
            return
        v = self.vehicle
        self.mav.mission_current_send(v.current, len(v.items), v.mission_state, 0)

    def _send_reached(self, seq: int) -> None:
        self.log(f"reached {seq}")
        if not self.silent:
            self.mav.mission_item_reached_send(seq)

    def _send_text(self, severity: int, text: str) -> None:
        self.log(text)
        if not self.silent:
            self.mav.statustext_send(severity, text[:50].encode())

    def _ack(self, command: int, result: int) -> None:
        self.mav.command_ack_send(command, result, 0, 0, self.gcs[0], self.gcs[1])

    def _mission_ack(self, result: int, mission_type: int = mav.MAV_MISSION_TYPE_MISSION) -> None:
        self.mav.mission_ack_send(self.gcs[0], self.gcs[1], result, mission_type, 0)

    def _send_item(self, seq: int, mission_type: int) -> None:
        items = self.vehicle.items if mission_type == mav.MAV_MISSION_TYPE_MISSION else []
        if not 0 <= seq < len(items):
            self._mission_ack(mav.MAV_MISSION_INVALID_SEQUENCE, mission_type)
            return
        it = items[seq]
        self.mav.mission_item_int_send(
            self.gcs[0],
            self.gcs[1],
            it.seq,
            it.frame,
            it.command,
            int(seq == self.vehicle.current),
            it.autocontinue,
            *it.params,
            it.x,
            it.y,
            it.z,
            mission_type,
        )

    # -- receiving --

    def handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.args.sysid):
            return
        if kind != "HEARTBEAT":
            self.gcs = (msg.get_srcSystem(), msg.get_srcComponent())
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is None:
            if kind != "HEARTBEAT":
                self.log(f"ignored {kind}")
            return
        handler(msg)

    def _on_command_long(self, msg: Any) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg.command, params)

    def _on_command_int(self, msg: Any) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        self._command(msg.command, params)

    def _command(self, command: int, p: tuple[float, ...]) -> None:
        v = self.vehicle
        result = mav.MAV_RESULT_ACCEPTED
        if command == mav.MAV_CMD_REQUEST_MESSAGE:
            if int(p[0]) in self.intervals or int(p[0]) == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._ack(command, mav.MAV_RESULT_ACCEPTED)
                self.send_stream(int(p[0]))
                return
            result = mav.MAV_RESULT_UNSUPPORTED
        elif command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(command, mav.MAV_RESULT_ACCEPTED)
            self.send_stream(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return
        elif command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in self.intervals:
                result = mav.MAV_RESULT_UNSUPPORTED
            elif interval_us > 0:
                self.intervals[msg_id] = max(0.02, interval_us / 1e6)
        elif command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm(p[0] >= 0.5, p[1] == FORCE_MAGIC)
        elif command == mav.MAV_CMD_DO_SET_MODE:
            custom = int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            mode = Px4Mode.from_main_sub(int(p[1]), int(p[2])) if custom else None
            if mode is None:
                result = mav.MAV_RESULT_UNSUPPORTED
            elif not v.set_mode(mode):
                result = mav.MAV_RESULT_DENIED
        elif command == mav.MAV_CMD_MISSION_START:
            first = int(p[0])
            if not v.items or (first and not v.set_current(first)):
                result = mav.MAV_RESULT_DENIED
            else:
                v.set_mode(Px4Mode.AUTO_MISSION)
        elif command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            v.set_mode(Px4Mode.AUTO_RTL)
        elif command == mav.MAV_CMD_NAV_LAND:
            v.set_mode(Px4Mode.AUTO_LAND)
        elif command == mav.MAV_CMD_NAV_TAKEOFF:
            if not v.armed:
                result = mav.MAV_RESULT_DENIED
            else:
                rel = p[6] - self.origin.alt if math.isfinite(p[6]) else DEFAULT_TAKEOFF_M
                v.takeoff_to = rel if rel > 0.5 else DEFAULT_TAKEOFF_M
                v.set_mode(Px4Mode.AUTO_TAKEOFF)
        elif command == mav.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                v.speed = p[1]
            else:
                result = mav.MAV_RESULT_DENIED
        elif command == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not v.set_current(int(p[0])):
                result = mav.MAV_RESULT_DENIED
        else:
            self.log(f"unsupported command {command}")
            result = mav.MAV_RESULT_UNSUPPORTED
        self._ack(command, result)

    def _arm(self, arm: bool, force: bool) -> int:
        v = self.vehicle
        if not arm:
            if v.in_air and not force:
                return mav.MAV_RESULT_DENIED
            v.armed = False
            return mav.MAV_RESULT_ACCEPTED
        t = self.fault_t()
        if any(f.kind is FaultKind.ARMING_REFUSED and f.active(t) for f in self.faults):
            self._send_text(mav.MAV_SEVERITY_CRITICAL, "Arming denied: preflight checks failed")
            return mav.MAV_RESULT_DENIED
        if v.battery <= CRITICAL_BATTERY:
            self._send_text(mav.MAV_SEVERITY_CRITICAL, "Arming denied: battery critical")
            return mav.MAV_RESULT_DENIED
        v.armed = True
        return mav.MAV_RESULT_ACCEPTED

    def _on_ping(self, msg: Any) -> None:
        if msg.target_system == 0:  # a ping request: answer it, addressed to who asked
            self.mav.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_mission_count(self, msg: Any) -> None:
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type != mav.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(mav.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        if msg.count == 0:
            self.upload = None
            self.vehicle.load_mission([])
            self._mission_ack(mav.MAV_MISSION_ACCEPTED)
            return
        self.upload = _Upload(msg.count, [], time.monotonic())
        self._request_next()

    def _request_next(self) -> None:
        up = self.upload
        assert up is not None
        up.requested_at = time.monotonic()
        self.mav.mission_request_int_send(
            self.gcs[0], self.gcs[1], len(up.items), mav.MAV_MISSION_TYPE_MISSION
        )

    def _on_mission_item_int(self, msg: Any) -> None:
        up = self.upload
        if up is None or getattr(msg, "mission_type", 0) != mav.MAV_MISSION_TYPE_MISSION:
            return
        if msg.seq != len(up.items):
            self._request_next()  # a repeat or a gap: ask again for the one expected
            return
        up.items.append(
            MissionItem(
                msg.seq,
                msg.frame,
                msg.command,
                msg.autocontinue,
                (msg.param1, msg.param2, msg.param3, msg.param4),
                msg.x,
                msg.y,
                msg.z,
            )
        )
        up.retries = 0
        if len(up.items) < up.count:
            self._request_next()
            return
        self.upload = None
        too_far = [it.seq for it in up.items if self._distance(it) > self.args.max_distance]
        if too_far:
            self._send_text(mav.MAV_SEVERITY_CRITICAL, f"Mission denied: item {too_far[0]} too far from home")
            self._mission_ack(mav.MAV_MISSION_DENIED)
            return
        self.vehicle.load_mission(up.items)
        self._mission_ack(mav.MAV_MISSION_ACCEPTED)

    def _distance(self, item: MissionItem) -> float:
        if item.x == 0 and item.y == 0:
            return 0.0
        from .geo import to_planning

        e, n, _ = to_planning(self.origin, item.x * 1e-7, item.y * 1e-7)
        return math.hypot(e, n)

    def _on_mission_request_list(self, msg: Any) -> None:
        mission_type = getattr(msg, "mission_type", 0)
        count = len(self.vehicle.items) if mission_type == mav.MAV_MISSION_TYPE_MISSION else 0
        self.mav.mission_count_send(self.gcs[0], self.gcs[1], count, mission_type, 0)

    def _on_mission_request_int(self, msg: Any) -> None:
        self._send_item(msg.seq, getattr(msg, "mission_type", 0))

    def _on_mission_request(self, msg: Any) -> None:
        self._send_item(msg.seq, getattr(msg, "mission_type", 0))

    def _on_mission_ack(self, msg: Any) -> None:
        pass  # the end of a download

    def _on_mission_clear_all(self, msg: Any) -> None:
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type in (mav.MAV_MISSION_TYPE_MISSION, 255):
            self.vehicle.load_mission([])
        self._mission_ack(mav.MAV_MISSION_ACCEPTED, mission_type)

    def _on_mission_set_current(self, msg: Any) -> None:
        self.vehicle.set_current(msg.seq)

    # -- time --

    def tick(self) -> None:
        """Faults, retransmissions and streams due now."""
        t = self.fault_t()
        v = self.vehicle
        self.silent = any(f.kind is FaultKind.LINK_LOSS and f.active(t) for f in self.faults)
        v.stuck = any(f.kind is FaultKind.STUCK and f.active(t) for f in self.faults)
        for i, f in enumerate(self.faults):
            if i in self.fired or t < f.at_s:
                continue
            if f.kind is FaultKind.FAILED_LEG:
                if v.mode is Px4Mode.AUTO_MISSION and v.mission_state == mav.MISSION_STATE_ACTIVE:
                    self.fired.add(i)
                    text = f"Mission item {v.current} failed"
                    v.abort_mission(Px4Mode.AUTO_LOITER, mav.MAV_SEVERITY_CRITICAL, text)
            elif f.kind is FaultKind.FLAT_BATTERY:
                if v.armed and v.in_air:  # a battery that fails on the ground fails the next flight
                    self.fired.add(i)
                    v.battery = min(v.battery, CRITICAL_BATTERY * 0.5)
            elif f.kind is FaultKind.BATTERY_SAG:
                self.fired.add(i)
                v.battery = max(0.0, v.battery - BATTERY_SAG_STEP)
                self._send_text(mav.MAV_SEVERITY_WARNING, "Battery voltage sag")
        up = self.upload
        now = time.monotonic()
        if up is not None and now - up.requested_at > 0.5:
            if up.retries >= 5:
                self.upload = None
                self._mission_ack(mav.MAV_MISSION_ERROR)
            else:
                up.retries += 1
                self._request_next()
        for msg_id, interval in self.intervals.items():
            if now >= self.next_send.get(msg_id, 0.0):
                self.send_stream(msg_id)
                self.next_send[msg_id] = now + interval
        self.send_companion()  # a device of its own: not silenced with the autopilot


def run(args: argparse.Namespace) -> int:
    os.environ["MAVLINK20"] = "1"
    try:
        from pymavlink import mavutil
    except ImportError:
        print("choral sim drone: error: the fake autopilot needs pymavlink: pip install 'choral[sitl]'")
        return 2

    from .geo import GeoOrigin

    stop = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    lat, lon, alt = args.home
    conn = mavutil.mavlink_connection(
        args.mavlink, source_system=args.sysid, source_component=1, dialect="common"
    )
    try:
        ap = Autopilot(args, conn, GeoOrigin(lat, lon, alt))
        # MAVSDK's first health reading must see the sensors and home before the first heartbeat.
        ap.send_stream(mav.MAVLINK_MSG_ID_SYS_STATUS)
        ap.send_stream(mav.MAVLINK_MSG_ID_HOME_POSITION)
        ap.send_stream(mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
        ap.tick()
        print(f"READY sysid={args.sysid}", flush=True)
        last_wall = time.monotonic()
        while not stop:
            now = time.monotonic()
            if args.exit_after is not None and now - ap.wall0 >= args.exit_after:
                break
            for _ in range(500):
                msg = conn.recv_match(blocking=False)
                if msg is None:
                    break
                if ap.contact0 is None and msg.get_srcSystem() != args.sysid:
                    ap.contact0 = time.monotonic()
                if not ap.silent:
                    ap.handle(msg)
            dt = min((now - last_wall) * ap.scale, MAX_STEP_S)
            last_wall = now
            ap.vehicle.step(ap.t(), dt)
            ap.tick()
            time.sleep(0.01)
    finally:
        conn.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m adapters.fake_autopilot", description="A fake PX4 autopilot over MAVLink (UDP)."
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
