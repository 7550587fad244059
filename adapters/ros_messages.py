"""ROS 2 messages for Nav2 ground robots, in CDR, without a ROS installation.

:func:`codec` returns a :class:`Nav2Codec` for one distribution (``humble`` or ``jazzy``): a
rosbags typestore with the ``nav2_msgs/action/NavigateThroughPoses`` action and the
``action_msgs/srv/CancelGoal`` service registered from their text definitions, and
helpers that turn the messages the ground adapter and its fake exchange into small frozen
values and back. Payloads carry the 4-byte CDR encapsulation header, as on the wire.

Importing this module is cheap: rosbags and numpy are imported when a codec is first built.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

DISTROS: tuple[str, ...] = ("humble", "jazzy")

ACTION = "nav2_msgs/action/NavigateThroughPoses"
GOAL = f"{ACTION}_Goal"
RESULT = f"{ACTION}_Result"
FEEDBACK = f"{ACTION}_Feedback"
SEND_GOAL_REQUEST = f"{ACTION}_SendGoal_Request"
SEND_GOAL_RESPONSE = f"{ACTION}_SendGoal_Response"
GET_RESULT_REQUEST = f"{ACTION}_GetResult_Request"
GET_RESULT_RESPONSE = f"{ACTION}_GetResult_Response"
FEEDBACK_MESSAGE = f"{ACTION}_FeedbackMessage"
CANCEL_GOAL_REQUEST = "action_msgs/srv/CancelGoal_Request"
CANCEL_GOAL_RESPONSE = "action_msgs/srv/CancelGoal_Response"
GOAL_STATUS_ARRAY = "action_msgs/msg/GoalStatusArray"
ODOMETRY = "nav_msgs/msg/Odometry"
BATTERY_STATE = "sensor_msgs/msg/BatteryState"

# Definitions as in nav2_msgs/action/NavigateThroughPoses.action (goal and feedback are the
# same on Humble and Jazzy; Jazzy's result replaces std_msgs/Empty with an error code).
_GOAL_DEF = """\
geometry_msgs/PoseStamped[] poses
string behavior_tree
"""
_RESULT_DEFS = {
    "humble": "std_msgs/Empty result\n",
    "jazzy": """\
uint16 NONE=0
uint16 error_code
string error_msg
""",
}
_FEEDBACK_DEF = """\
geometry_msgs/PoseStamped current_pose
builtin_interfaces/Duration navigation_time
builtin_interfaces/Duration estimated_time_remaining
int16 number_of_recoveries
float32 distance_remaining
int16 number_of_poses_remaining
"""
# The messages rosidl generates around every action's goal, result and feedback.
_ACTION_WRAPPERS = {
    SEND_GOAL_REQUEST: f"unique_identifier_msgs/UUID goal_id\n{GOAL} goal\n",
    SEND_GOAL_RESPONSE: "bool accepted\nbuiltin_interfaces/Time stamp\n",
    GET_RESULT_REQUEST: "unique_identifier_msgs/UUID goal_id\n",
    GET_RESULT_RESPONSE: f"int8 status\n{RESULT} result\n",
    FEEDBACK_MESSAGE: f"unique_identifier_msgs/UUID goal_id\n{FEEDBACK} feedback\n",
}
# action_msgs/srv/CancelGoal.srv, request and response.
_CANCEL_DEFS = {
    CANCEL_GOAL_REQUEST: "action_msgs/GoalInfo goal_info\n",
    CANCEL_GOAL_RESPONSE: """\
int8 ERROR_NONE=0
int8 ERROR_REJECTED=1
int8 ERROR_UNKNOWN_GOAL_ID=2
int8 ERROR_GOAL_TERMINATED=3
int8 return_code
action_msgs/GoalInfo[] goals_canceling
""",
}


_EXCHANGED = (
    SEND_GOAL_REQUEST,
    SEND_GOAL_RESPONSE,
    GET_RESULT_REQUEST,
    GET_RESULT_RESPONSE,
    FEEDBACK_MESSAGE,
    CANCEL_GOAL_REQUEST,
    CANCEL_GOAL_RESPONSE,
    GOAL_STATUS_ARRAY,
    ODOMETRY,
    BATTERY_STATE,
)


class GoalStatus(IntEnum):
    """action_msgs/msg/GoalStatus codes."""

    UNKNOWN = 0
    ACCEPTED = 1
    EXECUTING = 2
    CANCELING = 3
    SUCCEEDED = 4
    CANCELED = 5
    ABORTED = 6

    @property
    def terminal(self) -> bool:
        return self in (GoalStatus.SUCCEEDED, GoalStatus.CANCELED, GoalStatus.ABORTED)


class CancelCode(IntEnum):
    """action_msgs/srv/CancelGoal return codes."""

    NONE = 0
    REJECTED = 1
    UNKNOWN_GOAL_ID = 2
    GOAL_TERMINATED = 3


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose: position in metres, heading (yaw) in radians from the x axis."""

    x: float
    y: float
    yaw: float = 0.0


@dataclass(frozen=True, slots=True)
class NavGoal:
    """A NavigateThroughPoses send_goal request."""

    goal_id: bytes
    poses: tuple[Pose2D, ...]
    frame_id: str
    behavior_tree: str = ""
    stamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class NavFeedback:
    goal_id: bytes
    current: Pose2D
    frame_id: str
    navigation_time_s: float
    estimated_time_remaining_s: float
    number_of_recoveries: int
    distance_remaining: float
    number_of_poses_remaining: int


#: Nav2's planner error codes (nav2_msgs ComputePathToPose 2xx, ComputePathThroughPoses 3xx),
#: which Jazzy's NavigateThroughPoses result carries as its ``error_code`` when the planner
#: was what failed; by name, as the adapter reports them.
NAV2_ERRORS: dict[int, str] = {
    base + offset: name
    for base in (200, 300)
    for offset, name in enumerate(
        (
            "UNKNOWN",
            "INVALID_PLANNER",
            "TF_ERROR",
            "START_OUTSIDE_MAP",
            "GOAL_OUTSIDE_MAP",
            "START_OCCUPIED",
            "GOAL_OCCUPIED",
            "TIMEOUT",
            "NO_VALID_PATH",
        )
    )
} | {309: "NO_VIAPOINTS_GIVEN"}
NO_VALID_PATH = 308


@dataclass(frozen=True, slots=True)
class NavResult:
    """A get_result response: the goal's final status and, on Jazzy, Nav2's error code."""

    status: GoalStatus
    error_code: int = 0
    error_msg: str = ""


@dataclass(frozen=True, slots=True)
class GoalStatusEntry:
    goal_id: bytes
    status: GoalStatus
    stamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class CancelResponse:
    code: CancelCode
    goals_canceling: tuple[bytes, ...]


@dataclass(frozen=True, slots=True)
class Odometry:
    pose: Pose2D
    vx: float
    vy: float
    wz: float
    frame_id: str
    child_frame_id: str
    stamp_s: float


@dataclass(frozen=True, slots=True)
class ActionKeys:
    """The Zenoh keys zenoh-bridge-ros2dds gives one action of a namespaced robot."""

    send_goal: str
    cancel_goal: str
    get_result: str
    feedback: str
    status: str


def ros_key(namespace: str, name: str) -> str:
    """The Zenoh key for a ROS name: ``("/ugv1", "/odom")`` -> ``"ugv1/odom"``."""
    parts = [p for p in (namespace.strip("/"), name.strip("/")) if p]
    return "/".join(parts)


def action_keys(namespace: str, action: str = "navigate_through_poses") -> ActionKeys:
    base = ros_key(namespace, action) + "/_action"
    return ActionKeys(
        send_goal=f"{base}/send_goal",
        cancel_goal=f"{base}/cancel_goal",
        get_result=f"{base}/get_result",
        feedback=f"{base}/feedback",
        status=f"{base}/status",
    )


def yaw_of(qz: float, qw: float, qx: float = 0.0, qy: float = 0.0) -> float:
    """Yaw of a quaternion, radians."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _split_time(seconds: float) -> tuple[int, int]:
    sec = math.floor(seconds)
    nanosec = min(999_999_999, round((seconds - sec) * 1e9))
    return int(sec), int(nanosec)


@functools.cache
def codec(distro: str) -> Nav2Codec:
    """The (shared) codec for ``distro``; building the first one takes a fraction of a second."""
    if distro not in DISTROS:
        raise ValueError(f"unknown ROS 2 distribution {distro!r}: expected one of {list(DISTROS)}")
    return Nav2Codec(_build_typestore(distro), distro)


def _build_typestore(distro: str) -> Typestore:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if distro == "humble" else Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in (
        (GOAL, _GOAL_DEF),
        (RESULT, _RESULT_DEFS[distro]),
        (FEEDBACK, _FEEDBACK_DEF),
        *_ACTION_WRAPPERS.items(),
    ):
        types.update(get_types_from_msg(text, name))
    for name, text in _CANCEL_DEFS.items():
        # The msg parser files every type under msg/; services live under srv/.
        parsed = get_types_from_msg(text, name.replace("/srv/", "/msg/"))
        types.update({k.replace("/msg/", "/srv/"): v for k, v in parsed.items()})
    store.register(types)
    for name in _EXCHANGED:  # generate the (de)serialisers now rather than on the first message
        store.get_msgdef(name)
    return store


class Nav2Codec:
    """Encode and decode the messages of a Nav2 ground robot for one distribution."""

    def __init__(self, store: Typestore, distro: str) -> None:
        self.distro = distro
        self._store = store
        self._t: Any = store.types

    # -- raw access ----------------------------------------------------------------------

    def serialize(self, message: object, typename: str) -> bytes:
        return bytes(self._store.serialize_cdr(message, typename))

    def deserialize(self, data: bytes, typename: str) -> Any:
        return self._store.deserialize_cdr(data, typename)

    # -- building blocks -----------------------------------------------------------------

    def _time(self, seconds: float) -> Any:
        sec, nanosec = _split_time(seconds)
        return self._t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def _duration(self, seconds: float) -> Any:
        sec, nanosec = _split_time(max(0.0, seconds))
        return self._t["builtin_interfaces/msg/Duration"](sec=sec, nanosec=nanosec)

    def _uuid(self, goal_id: bytes) -> Any:
        import numpy as np

        if len(goal_id) != 16:
            raise ValueError(f"a goal id is 16 bytes, got {len(goal_id)}")
        return self._t["unique_identifier_msgs/msg/UUID"](uuid=np.frombuffer(goal_id, dtype=np.uint8).copy())

    def _header(self, frame_id: str, stamp_s: float) -> Any:
        return self._t["std_msgs/msg/Header"](stamp=self._time(stamp_s), frame_id=frame_id)

    def _pose(self, pose: Pose2D) -> Any:
        t = self._t
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(pose.x), y=float(pose.y), z=0.0),
            orientation=t["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=math.sin(pose.yaw / 2.0), w=math.cos(pose.yaw / 2.0)
            ),
        )

    def _pose_stamped(self, pose: Pose2D, frame_id: str, stamp_s: float) -> Any:
        return self._t["geometry_msgs/msg/PoseStamped"](
            header=self._header(frame_id, stamp_s), pose=self._pose(pose)
        )

    def _goal_info(self, goal_id: bytes, stamp_s: float = 0.0) -> Any:
        return self._t["action_msgs/msg/GoalInfo"](goal_id=self._uuid(goal_id), stamp=self._time(stamp_s))

    def _result(self, error_code: int, error_msg: str) -> Any:
        if self.distro == "humble":
            return self._t[RESULT](
                result=self._t["std_msgs/msg/Empty"](structure_needs_at_least_one_member=0)
            )
        return self._t[RESULT](error_code=error_code, error_msg=error_msg)

    # -- the action ----------------------------------------------------------------------

    def encode_send_goal_request(self, goal: NavGoal) -> bytes:
        poses = [self._pose_stamped(p, goal.frame_id, goal.stamp_s) for p in goal.poses]
        msg = self._t[SEND_GOAL_REQUEST](
            goal_id=self._uuid(goal.goal_id),
            goal=self._t[GOAL](poses=poses, behavior_tree=goal.behavior_tree),
        )
        return self.serialize(msg, SEND_GOAL_REQUEST)

    def decode_send_goal_request(self, data: bytes) -> NavGoal:
        msg = self.deserialize(data, SEND_GOAL_REQUEST)
        poses = msg.goal.poses
        return NavGoal(
            goal_id=_uuid_bytes(msg.goal_id),
            poses=tuple(_pose2d(p.pose) for p in poses),
            frame_id=poses[0].header.frame_id if poses else "",
            behavior_tree=msg.goal.behavior_tree,
            stamp_s=_seconds(poses[0].header.stamp) if poses else 0.0,
        )

    def encode_send_goal_response(self, accepted: bool, stamp_s: float) -> bytes:
        msg = self._t[SEND_GOAL_RESPONSE](accepted=accepted, stamp=self._time(stamp_s))
        return self.serialize(msg, SEND_GOAL_RESPONSE)

    def decode_send_goal_response(self, data: bytes) -> bool:
        return bool(self.deserialize(data, SEND_GOAL_RESPONSE).accepted)

    def encode_get_result_request(self, goal_id: bytes) -> bytes:
        return self.serialize(self._t[GET_RESULT_REQUEST](goal_id=self._uuid(goal_id)), GET_RESULT_REQUEST)

    def decode_get_result_request(self, data: bytes) -> bytes:
        return _uuid_bytes(self.deserialize(data, GET_RESULT_REQUEST).goal_id)

    def encode_get_result_response(self, result: NavResult) -> bytes:
        msg = self._t[GET_RESULT_RESPONSE](
            status=int(result.status), result=self._result(result.error_code, result.error_msg)
        )
        return self.serialize(msg, GET_RESULT_RESPONSE)

    def decode_get_result_response(self, data: bytes) -> NavResult:
        msg = self.deserialize(data, GET_RESULT_RESPONSE)
        status = GoalStatus(msg.status) if msg.status in GoalStatus._value2member_map_ else GoalStatus.UNKNOWN
        if self.distro == "humble":
            return NavResult(status)
        return NavResult(status, int(msg.result.error_code), str(msg.result.error_msg))

    def encode_feedback(self, feedback: NavFeedback, stamp_s: float = 0.0) -> bytes:
        fb = self._t[FEEDBACK](
            current_pose=self._pose_stamped(feedback.current, feedback.frame_id, stamp_s),
            navigation_time=self._duration(feedback.navigation_time_s),
            estimated_time_remaining=self._duration(feedback.estimated_time_remaining_s),
            number_of_recoveries=feedback.number_of_recoveries,
            distance_remaining=float(feedback.distance_remaining),
            number_of_poses_remaining=feedback.number_of_poses_remaining,
        )
        msg = self._t[FEEDBACK_MESSAGE](goal_id=self._uuid(feedback.goal_id), feedback=fb)
        return self.serialize(msg, FEEDBACK_MESSAGE)

    def decode_feedback(self, data: bytes) -> NavFeedback:
        msg = self.deserialize(data, FEEDBACK_MESSAGE)
        fb = msg.feedback
        return NavFeedback(
            goal_id=_uuid_bytes(msg.goal_id),
            current=_pose2d(fb.current_pose.pose),
            frame_id=fb.current_pose.header.frame_id,
            navigation_time_s=_seconds(fb.navigation_time),
            estimated_time_remaining_s=_seconds(fb.estimated_time_remaining),
            number_of_recoveries=int(fb.number_of_recoveries),
            distance_remaining=float(fb.distance_remaining),
            number_of_poses_remaining=int(fb.number_of_poses_remaining),
        )

    def encode_cancel_request(self, goal_id: bytes, stamp_s: float = 0.0) -> bytes:
        """Cancel ``goal_id``; sixteen zero bytes with a zero stamp cancel every goal."""
        msg = self._t[CANCEL_GOAL_REQUEST](goal_info=self._goal_info(goal_id, stamp_s))
        return self.serialize(msg, CANCEL_GOAL_REQUEST)

    def decode_cancel_request(self, data: bytes) -> tuple[bytes, float]:
        info = self.deserialize(data, CANCEL_GOAL_REQUEST).goal_info
        return _uuid_bytes(info.goal_id), _seconds(info.stamp)

    def encode_cancel_response(self, code: CancelCode, goals_canceling: Sequence[bytes] = ()) -> bytes:
        msg = self._t[CANCEL_GOAL_RESPONSE](
            return_code=int(code), goals_canceling=[self._goal_info(g) for g in goals_canceling]
        )
        return self.serialize(msg, CANCEL_GOAL_RESPONSE)

    def decode_cancel_response(self, data: bytes) -> CancelResponse:
        msg = self.deserialize(data, CANCEL_GOAL_RESPONSE)
        code = CancelCode(msg.return_code) if msg.return_code in CancelCode._value2member_map_ else None
        return CancelResponse(
            code=CancelCode.REJECTED if code is None else code,
            goals_canceling=tuple(_uuid_bytes(g.goal_id) for g in msg.goals_canceling),
        )

    def encode_status(self, entries: Sequence[GoalStatusEntry]) -> bytes:
        status_list = [
            self._t["action_msgs/msg/GoalStatus"](
                goal_info=self._goal_info(e.goal_id, e.stamp_s), status=int(e.status)
            )
            for e in entries
        ]
        return self.serialize(self._t[GOAL_STATUS_ARRAY](status_list=status_list), GOAL_STATUS_ARRAY)

    def decode_status(self, data: bytes) -> tuple[GoalStatusEntry, ...]:
        msg = self.deserialize(data, GOAL_STATUS_ARRAY)
        return tuple(
            GoalStatusEntry(
                _uuid_bytes(s.goal_info.goal_id),
                GoalStatus(s.status) if s.status in GoalStatus._value2member_map_ else GoalStatus.UNKNOWN,
                _seconds(s.goal_info.stamp),
            )
            for s in msg.status_list
        )

    # -- telemetry -----------------------------------------------------------------------

    def encode_odometry(self, odom: Odometry) -> bytes:
        import numpy as np

        t = self._t
        vec = t["geometry_msgs/msg/Vector3"]
        msg = t[ODOMETRY](
            header=self._header(odom.frame_id, odom.stamp_s),
            child_frame_id=odom.child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=self._pose(odom.pose), covariance=np.zeros(36, dtype=np.float64)
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=vec(x=float(odom.vx), y=float(odom.vy), z=0.0),
                    angular=vec(x=0.0, y=0.0, z=float(odom.wz)),
                ),
                covariance=np.zeros(36, dtype=np.float64),
            ),
        )
        return self.serialize(msg, ODOMETRY)

    def decode_odometry(self, data: bytes) -> Odometry:
        msg = self.deserialize(data, ODOMETRY)
        twist = msg.twist.twist
        return Odometry(
            pose=_pose2d(msg.pose.pose),
            vx=float(twist.linear.x),
            vy=float(twist.linear.y),
            wz=float(twist.angular.z),
            frame_id=msg.header.frame_id,
            child_frame_id=msg.child_frame_id,
            stamp_s=_seconds(msg.header.stamp),
        )

    def encode_battery(self, percentage: float, stamp_s: float, *, voltage: float = math.nan) -> bytes:
        """sensor_msgs/BatteryState with ``percentage`` on ROS's 0..1 scale."""
        import numpy as np

        cls = self._t[BATTERY_STATE]
        nan = math.nan
        msg = cls(
            header=self._header("base_link", stamp_s),
            voltage=voltage,
            temperature=nan,
            current=nan,
            charge=nan,
            capacity=nan,
            design_capacity=nan,
            percentage=float(percentage),
            power_supply_status=cls.POWER_SUPPLY_STATUS_DISCHARGING,
            power_supply_health=cls.POWER_SUPPLY_HEALTH_GOOD
            if percentage > 0
            else cls.POWER_SUPPLY_HEALTH_DEAD,
            power_supply_technology=cls.POWER_SUPPLY_TECHNOLOGY_LION,
            present=True,
            cell_voltage=np.zeros(0, dtype=np.float32),
            cell_temperature=np.zeros(0, dtype=np.float32),
            location="",
            serial_number="",
        )
        return self.serialize(msg, BATTERY_STATE)

    def decode_battery(self, data: bytes) -> float:
        """The state of charge, 0..1 (NaN when the robot does not know it)."""
        return float(self.deserialize(data, BATTERY_STATE).percentage)


def _uuid_bytes(uuid: Any) -> bytes:
    return bytes(bytearray(uuid.uuid))


def _seconds(stamp: Any) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def _pose2d(pose: Any) -> Pose2D:
    q = pose.orientation
    return Pose2D(float(pose.position.x), float(pose.position.y), yaw_of(q.z, q.w, q.x, q.y))
