"""Nav2 messages in CDR: round trips, and agreement with an independent CDR implementation.

The pycdr2 types below are written from the message definitions (nav2_msgs, action_msgs,
geometry_msgs, nav_msgs), not from adapters.ros_messages, so that a layout mistake in
either shows up as a disagreement.
"""

# No ``from __future__ import annotations`` here: pycdr2 reads the field types at runtime.
import math
from dataclasses import dataclass

import pytest
from pycdr2 import IdlStruct
from pycdr2.types import array, float32, float64, int8, int16, int32, sequence, uint8, uint16, uint32

from adapters.ros_messages import (
    DISTROS,
    CancelCode,
    GoalStatus,
    GoalStatusEntry,
    NavFeedback,
    NavGoal,
    NavResult,
    Odometry,
    Pose2D,
    action_keys,
    codec,
    ros_key,
    yaw_of,
)

GOAL_ID = bytes(range(1, 17))
OTHER_ID = bytes(range(101, 117))

# -- an independent description of the wire format ----------------------------------------


@dataclass
class Time(IdlStruct, typename="builtin_interfaces/msg/Time"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs/msg/Header"):
    stamp: Time
    frame_id: str


@dataclass
class Point(IdlStruct, typename="geometry_msgs/msg/Point"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs/msg/Quaternion"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs/msg/Pose"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs/msg/PoseStamped"):
    header: Header
    pose: Pose


@dataclass
class UUID(IdlStruct, typename="unique_identifier_msgs/msg/UUID"):
    uuid: array[uint8, 16]


@dataclass
class Goal(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_Goal"):
    poses: sequence[PoseStamped]
    behavior_tree: str


@dataclass
class SendGoalRequest(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_SendGoal_Request"):
    goal_id: UUID
    goal: Goal


@dataclass
class SendGoalResponse(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_SendGoal_Response"):
    accepted: bool
    stamp: Time


@dataclass
class Empty(IdlStruct, typename="std_msgs/msg/Empty"):
    structure_needs_at_least_one_member: uint8


@dataclass
class HumbleResult(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_Result"):
    result: Empty


@dataclass
class JazzyResult(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_Result"):
    error_code: uint16
    error_msg: str


@dataclass
class HumbleGetResultResponse(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_GetResult_Response"):
    status: int8
    result: HumbleResult


@dataclass
class JazzyGetResultResponse(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_GetResult_Response"):
    status: int8
    result: JazzyResult


@dataclass
class Duration(IdlStruct, typename="builtin_interfaces/msg/Duration"):
    sec: int32
    nanosec: uint32


@dataclass
class Feedback(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_Feedback"):
    current_pose: PoseStamped
    navigation_time: Duration
    estimated_time_remaining: Duration
    number_of_recoveries: int16
    distance_remaining: float32
    number_of_poses_remaining: int16


@dataclass
class FeedbackMessage(IdlStruct, typename="nav2_msgs/action/NavigateThroughPoses_FeedbackMessage"):
    goal_id: UUID
    feedback: Feedback


@dataclass
class GoalInfo(IdlStruct, typename="action_msgs/msg/GoalInfo"):
    goal_id: UUID
    stamp: Time


@dataclass
class CancelGoalRequest(IdlStruct, typename="action_msgs/srv/CancelGoal_Request"):
    goal_info: GoalInfo


@dataclass
class CancelGoalResponse(IdlStruct, typename="action_msgs/srv/CancelGoal_Response"):
    return_code: int8
    goals_canceling: sequence[GoalInfo]


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs/msg/Vector3"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs/msg/Twist"):
    linear: Vector3
    angular: Vector3


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs/msg/PoseWithCovariance"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs/msg/TwistWithCovariance"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class OdometryMsg(IdlStruct, typename="nav_msgs/msg/Odometry"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


def quaternion(yaw: float) -> Quaternion:
    return Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def odometry_cdr(x: float, y: float, *, vx: float = 0.0, stamp: int = 0) -> bytes:
    """nav_msgs/Odometry from the independent types (for fakes written in tests)."""
    return OdometryMsg(
        Header(Time(stamp, 0), "odom"),
        "base_link",
        PoseWithCovariance(Pose(Point(x, y, 0.0), quaternion(0.0)), [0.0] * 36),
        TwistWithCovariance(Twist(Vector3(vx, 0.0, 0.0), Vector3(0.0, 0.0, 0.0)), [0.0] * 36),
    ).serialize()


# -- names -----------------------------------------------------------------------------------


def test_ros_names_map_to_keys_as_the_bridge_does() -> None:
    assert ros_key("/ugv1", "/odom") == "ugv1/odom"
    assert ros_key("ugv1", "battery_state") == "ugv1/battery_state"
    assert ros_key("", "/odom") == "odom"
    keys = action_keys("/ugv1")
    assert keys.send_goal == "ugv1/navigate_through_poses/_action/send_goal"
    assert keys.cancel_goal == "ugv1/navigate_through_poses/_action/cancel_goal"
    assert keys.get_result == "ugv1/navigate_through_poses/_action/get_result"
    assert keys.feedback == "ugv1/navigate_through_poses/_action/feedback"
    assert keys.status == "ugv1/navigate_through_poses/_action/status"


def test_unknown_distribution_is_refused() -> None:
    with pytest.raises(ValueError, match="kilted"):
        codec("kilted")


@pytest.mark.parametrize("yaw", [0.0, 0.5, -2.0, math.pi - 1e-6])
def test_yaw_survives_a_quaternion(yaw: float) -> None:
    q = quaternion(yaw)
    assert yaw_of(q.z, q.w) == pytest.approx(yaw)


# -- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("distro", DISTROS)
def test_goal_request_round_trips(distro: str) -> None:
    c = codec(distro)
    goal = NavGoal(GOAL_ID, (Pose2D(1.5, -2.0, 0.25), Pose2D(3.0, 4.0, -1.0)), "map", "tree.xml", 12.5)
    data = c.encode_send_goal_request(goal)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR, little endian
    back = c.decode_send_goal_request(data)
    assert back.goal_id == GOAL_ID
    assert back.frame_id == "map" and back.behavior_tree == "tree.xml"
    assert back.stamp_s == pytest.approx(12.5)
    assert [(p.x, p.y) for p in back.poses] == [(1.5, -2.0), (3.0, 4.0)]
    assert [p.yaw for p in back.poses] == pytest.approx([0.25, -1.0])


@pytest.mark.parametrize("distro", DISTROS)
@pytest.mark.parametrize("status", list(GoalStatus))
def test_results_round_trip(distro: str, status: GoalStatus) -> None:
    c = codec(distro)
    result = NavResult(status, 9 if distro == "jazzy" else 0, "blocked" if distro == "jazzy" else "")
    assert c.decode_get_result_response(c.encode_get_result_response(result)) == result
    assert c.decode_get_result_request(c.encode_get_result_request(GOAL_ID)) == GOAL_ID


@pytest.mark.parametrize("distro", DISTROS)
def test_the_other_messages_round_trip(distro: str) -> None:
    c = codec(distro)
    assert c.decode_send_goal_response(c.encode_send_goal_response(True, 3.0)) is True
    assert c.decode_send_goal_response(c.encode_send_goal_response(False, 3.0)) is False
    assert c.decode_cancel_request(c.encode_cancel_request(GOAL_ID, 2.5)) == (GOAL_ID, 2.5)
    response = c.decode_cancel_response(c.encode_cancel_response(CancelCode.NONE, [GOAL_ID, OTHER_ID]))
    assert response.code is CancelCode.NONE and response.goals_canceling == (GOAL_ID, OTHER_ID)
    entries = (
        GoalStatusEntry(GOAL_ID, GoalStatus.EXECUTING, 1.0),
        GoalStatusEntry(OTHER_ID, GoalStatus.ABORTED),
    )
    assert c.decode_status(c.encode_status(entries)) == entries
    feedback = NavFeedback(GOAL_ID, Pose2D(1.0, 2.0, 0.5), "map", 4.0, 6.0, 1, 3.0, 2)
    back = c.decode_feedback(c.encode_feedback(feedback, 4.0))
    assert back.number_of_poses_remaining == 2 and back.distance_remaining == pytest.approx(3.0)
    assert (back.current.x, back.current.y, back.current.yaw) == pytest.approx((1.0, 2.0, 0.5))
    odom = Odometry(Pose2D(1.0, -1.0, 2.0), 0.5, 0.0, 0.1, "odom", "base_link", 7.25)
    back_odom = c.decode_odometry(c.encode_odometry(odom))
    assert back_odom.pose.yaw == pytest.approx(2.0)
    assert (back_odom.pose.x, back_odom.pose.y, back_odom.vx, back_odom.wz) == pytest.approx(
        (1.0, -1.0, 0.5, 0.1)
    )
    assert back_odom.stamp_s == pytest.approx(7.25)
    assert c.decode_battery(c.encode_battery(0.75, 1.0)) == pytest.approx(0.75)


# -- agreement with pycdr2 -------------------------------------------------------------------


@pytest.mark.parametrize("distro", DISTROS)
def test_goal_request_reads_the_same_with_pycdr2(distro: str) -> None:
    goal = NavGoal(GOAL_ID, (Pose2D(1.5, -2.0, 0.25), Pose2D(3.0, 4.0, -1.0)), "map", "bt", 12.5)
    msg = SendGoalRequest.deserialize(codec(distro).encode_send_goal_request(goal))
    assert bytes(msg.goal_id.uuid) == GOAL_ID
    assert msg.goal.behavior_tree == "bt"
    assert [p.header.frame_id for p in msg.goal.poses] == ["map", "map"]
    assert [(p.header.stamp.sec, p.header.stamp.nanosec) for p in msg.goal.poses] == [(12, 500_000_000)] * 2
    assert [(p.pose.position.x, p.pose.position.y) for p in msg.goal.poses] == [(1.5, -2.0), (3.0, 4.0)]
    q = msg.goal.poses[0].pose.orientation
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0.0, 0.0, math.sin(0.125), math.cos(0.125)))


@pytest.mark.parametrize("distro", DISTROS)
def test_pycdr2_replies_decode(distro: str) -> None:
    c = codec(distro)
    assert c.decode_send_goal_response(SendGoalResponse(True, Time(5, 0)).serialize()) is True
    if distro == "humble":
        raw = HumbleGetResultResponse(int(GoalStatus.ABORTED), HumbleResult(Empty(0))).serialize()
        assert c.decode_get_result_response(raw) == NavResult(GoalStatus.ABORTED)
    else:
        raw = JazzyGetResultResponse(int(GoalStatus.ABORTED), JazzyResult(104, "no path")).serialize()
        assert c.decode_get_result_response(raw) == NavResult(GoalStatus.ABORTED, 104, "no path")
    fb = FeedbackMessage(
        UUID(list(GOAL_ID)),
        Feedback(
            PoseStamped(Header(Time(1, 0), "map"), Pose(Point(2.0, 3.0, 0.0), quaternion(1.0))),
            Duration(2, 0),
            Duration(8, 0),
            0,
            4.5,
            3,
        ),
    )
    back = c.decode_feedback(fb.serialize())
    assert back.goal_id == GOAL_ID and back.number_of_poses_remaining == 3
    assert (back.current.x, back.current.y, back.current.yaw) == pytest.approx((2.0, 3.0, 1.0))
    assert back.navigation_time_s == 2.0 and back.estimated_time_remaining_s == 8.0
    cancel = CancelGoalResponse(int(CancelCode.NONE), [GoalInfo(UUID(list(GOAL_ID)), Time(0, 0))])
    response = c.decode_cancel_response(cancel.serialize())
    assert response.code is CancelCode.NONE and response.goals_canceling == (GOAL_ID,)
    request = CancelGoalRequest.deserialize(c.encode_cancel_request(GOAL_ID, 1.25))
    assert bytes(request.goal_info.goal_id.uuid) == GOAL_ID
    assert (request.goal_info.stamp.sec, request.goal_info.stamp.nanosec) == (1, 250_000_000)
    odom = c.decode_odometry(odometry_cdr(4.0, -2.0, vx=0.5, stamp=3))
    assert (odom.pose.x, odom.pose.y, odom.vx, odom.stamp_s, odom.frame_id) == (4.0, -2.0, 0.5, 3.0, "odom")
