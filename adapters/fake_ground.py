"""A fake Nav2 ground robot in its own process, speaking Zenoh as zenoh-bridge-ros2dds would.

It listens on one Zenoh endpoint (``--zenoh tcp/127.0.0.1:PORT``), as the bridge on a robot
does, and serves under its namespace:

- ``NS/navigate_through_poses/_action/{send_goal,cancel_goal,get_result}``: the
  NavigateThroughPoses action's queryables (``get_result`` replies when the goal ends);
- ``NS/navigate_through_poses/_action/{feedback,status}``: the action's topics;
- ``NS/odom`` (nav_msgs/Odometry, 20 Hz wall; its odom frame coincides with the map frame)
  and ``NS/battery_state`` (sensor_msgs/BatteryState, 0..1 percentage).

It drives kinematically through the goal's poses at ``--speed`` metres per mission second,
with ``--time-scale`` mission seconds per wall second, and drains its battery as
:class:`adapters.sim.SimulatedRobot` does. Faults (``--fault KIND:SECONDS[:DURATION]``)
count SECONDS in mission time from when the ground station first subscribes to its
odometry (as a simulated robot's count from ``connect()``), and follow the simulated robot:

- ``link_loss``: silent (no topics, no replies) and holding; its goal is aborted, and a
  waiting get_result hears so when the link returns;
- ``failed_leg``: the current goal (or the next one) is ABORTED part-way;
- ``no_path``: the current goal (or the next one) is ABORTED by its planner, with Nav2's
  NO_VALID_PATH error code (308, which Jazzy's result carries; Humble's has no code);
- ``stuck``: stops moving but keeps reporting;
- ``flat_battery``: the battery empties; the goal is aborted and new goals are rejected.

The action server behaves as Nav2's (nav2_util::SimpleActionServer behind bt_navigator, on
rclcpp_action and rcl_action):

- a goal that arrives while another runs preempts it: the new goal is accepted and replied
  to first, and the old one is aborted (with an empty result) on the next tick, as Nav2's
  behaviour tree picks the pending goal up. Over the bridge the two replies may cross, so
  ``--preempt-result before`` answers the old goal's waiting get_result first and replies
  to the new send_goal a moment later (``after``, the default, is Nav2's own order);
- a cancel names one goal with a zero stamp (ERROR_NONE while it runs, ERROR_GOAL_TERMINATED
  once it has ended, ERROR_UNKNOWN_GOAL_ID for a goal never seen or long forgotten), or every
  goal accepted at or before a non-zero stamp, or every goal with a zero id and stamp. Its
  reply goes out before the goal's CANCELED result, as the result waits for the tree to halt.
  ``--cancel-code N`` answers a cancel of a running goal with N, and makes the robot agree:
  1 (ERROR_REJECTED) keeps driving; 2 (ERROR_UNKNOWN_GOAL_ID) forgets the goal as a restarted
  Nav2 would (it stops, and a waiting get_result goes unanswered, so the next one hears
  UNKNOWN); 3 (ERROR_GOAL_TERMINATED) aborts the goal just before the cancel is read;
- get_result answers at once for a goal that has ended, UNKNOWN for one it does not know,
  and otherwise when the goal ends.

It prints ``READY namespace=NS`` once serving and exits 0 on SIGTERM or SIGINT. Run it as
``python -m adapters.fake_ground`` or ``choral sim ground``. Zenoh and rosbags are imported
when it runs, so building the CLI's parser stays cheap.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from .argtypes import positive as _positive
from .ros_messages import (
    NO_VALID_PATH,
    CancelCode,
    GoalStatus,
    GoalStatusEntry,
    Nav2Codec,
    NavFeedback,
    NavResult,
    Odometry,
    Pose2D,
    action_keys,
    codec,
    ros_key,
)
from .sim import Fault, FaultKind
from .sim import parse_fault as sim_fault
from .sitl import serve_until_signalled

PUBLISH_HZ = 20.0  # odometry, wall time
FEEDBACK_EVERY = 2  # ticks between feedback messages (10 Hz)
BATTERY_EVERY = 10  # ticks between battery messages (2 Hz)
STATUS_EVERY = 10
BATTERY_PER_M = 1.0 / 3000.0
BATTERY_PER_S = 1.0 / 20000.0
KEEP_FINISHED = 16  # finished goals remembered for get_result and the status topic
PREEMPT_GAP_S = 0.1  # wall seconds between the two replies of a preemption


def parse_fault(text: str) -> Fault:
    """``KIND:SECONDS[:DURATION]``, e.g. ``link_loss:20`` or ``stuck:10:5``."""
    try:
        return sim_fault(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"expected finite X,Y, got {text!r}")
    return x, y


def _endpoint(text: str) -> str:
    if "/" not in text or not text.split("/", 1)[1]:
        raise argparse.ArgumentTypeError(f"expected a Zenoh endpoint like tcp/127.0.0.1:7447, got {text!r}")
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--zenoh", type=_endpoint, required=True, metavar="ENDPOINT", help="endpoint to listen on"
    )
    parser.add_argument(
        "--connect",
        type=_endpoint,
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="a peer to join (repeatable)",
    )
    parser.add_argument("--namespace", required=True, help="the robot's ROS namespace, e.g. ugv1")
    parser.add_argument("--start", type=_point, default=(0.0, 0.0), metavar="X,Y", help="start position")
    parser.add_argument("--speed", type=_positive, default=0.5, help="metres per mission second")
    parser.add_argument("--time-scale", type=_positive, default=1.0, help="mission seconds per wall second")
    parser.add_argument("--distro", choices=["humble", "jazzy"], default="humble")
    parser.add_argument(
        "--fault",
        type=parse_fault,
        action="append",
        default=[],
        metavar="KIND:SECONDS[:DURATION]",
        help="inject a fault (repeatable); SECONDS count from the ground station's first subscription",
    )
    parser.add_argument("--reject-goals", action="store_true", help="reject every goal")
    parser.add_argument(
        "--preempt-result",
        choices=["before", "after"],
        default="after",
        help="answer a preempted goal's waiting get_result before or after replying to the goal"
        " that preempts it (default after, Nav2's order)",
    )
    parser.add_argument(
        "--cancel-code",
        type=int,
        choices=[1, 2, 3],
        metavar="N",
        help="answer cancels of a running goal with CancelGoal return code N (1 rejected: it drives"
        " on; 2 unknown goal: it forgets the goal; 3 goal terminated: it aborts the goal first)",
    )
    parser.add_argument("--exit-after", type=_positive, metavar="S", help="exit after S wall seconds")


@dataclass(slots=True)
class _Goal:
    goal_id: bytes
    poses: tuple[Pose2D, ...]
    started_s: float
    next: int = 0
    status: GoalStatus = GoalStatus.EXECUTING
    error_msg: str = ""
    error_code: int = 0  # Nav2's error code (Jazzy results carry it)


@dataclass(slots=True)
class _State:
    x: float
    y: float
    yaw: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    battery: float = 1.0
    link_up: bool = True
    stuck: bool = False
    dead: bool = False
    fail_next_leg: bool = False
    goal: _Goal | None = None
    pending: _Goal | None = None  # accepted, taking over from ``goal`` at ``preempt_at``
    preempt_at: float = 0.0  # monotonic
    deferred: list[tuple[float, Any, bytes]] = field(default_factory=list)  # (when, query, reply)
    finished: dict[bytes, _Goal] = field(default_factory=dict)
    waiting: dict[bytes, list[Any]] = field(default_factory=dict)  # goal id -> get_result queries


class FakeNav2Robot:
    """The fake robot's state and its Zenoh handlers; :meth:`serve` runs it until told to stop."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.namespace: str = args.namespace
        self.time_scale: float = args.time_scale
        self.speed: float = args.speed
        x, y = args.start
        self.state = _State(x=x, y=y)
        self.faults: tuple[Fault, ...] = tuple(args.fault)
        self.phase = [0] * len(self.faults)  # 0 pending, 1 active, 2 over
        self.lock = threading.Lock()
        self.t0 = 0.0
        self.faults_t0: float | None = None  # mission time the ground station first listened
        self.session: Any = None
        self.codec: Nav2Codec | None = None
        self.keys = action_keys(self.namespace)
        self._declared: list[Any] = []
        self._pub: dict[str, Any] = {}

    # -- time ------------------------------------------------------------------------

    def now(self) -> float:
        """Mission seconds since start."""
        return (time.monotonic() - self.t0) * self.time_scale

    # -- Zenoh handlers (Zenoh threads) -----------------------------------------------

    def _on_send_goal(self, query: Any) -> None:
        codec = self._codec()
        with self.lock:
            s = self.state
            if not s.link_up:
                query.drop()
                return
            try:
                goal = codec.decode_send_goal_request(_payload(query))
            except Exception as e:  # a malformed request gets an error reply
                query.reply_err(f"malformed send_goal request: {e}".encode())
                query.drop()
                return
            accepted = not (self.args.reject_goals or s.dead or not goal.poses)
            reply = codec.encode_send_goal_response(accepted, self.now())
            new = _Goal(goal.goal_id, goal.poses, self.now())
            if not accepted or (s.goal is None and s.pending is None):
                if accepted:
                    s.goal = new
                query.reply(self.keys.send_goal, reply)
                query.drop()
            elif self.args.preempt_result == "after":  # Nav2: reply, then abort the old goal on the next tick
                if s.pending is not None:  # the pending slot is taken: Nav2 aborts the goal in it
                    self._finish(s.pending, GoalStatus.ABORTED)
                s.pending, s.preempt_at = new, time.monotonic() + PREEMPT_GAP_S
                query.reply(self.keys.send_goal, reply)
                query.drop()
            else:  # the old goal's result overtakes the reply, as the bridge may deliver them
                self._take_over(new)
                s.deferred.append((time.monotonic() + PREEMPT_GAP_S, query, reply))
        if accepted:
            self._publish_status()

    def _take_over(self, goal: _Goal) -> None:
        """``goal`` preempts the current one, which Nav2 aborts with an empty result (lock held)."""
        s = self.state
        for old in (s.goal, s.pending):
            if old is not None and old is not goal:
                self._finish(old, GoalStatus.ABORTED)
        s.goal, s.pending = goal, None

    def _forget(self, goal: _Goal) -> None:
        """Drop ``goal`` without ending it, as a restarted Nav2 would (lock held)."""
        s = self.state
        if s.goal is goal:
            s.goal = None
        if s.pending is goal:
            s.pending = None
        s.vx = s.vy = 0.0
        for q in s.waiting.pop(goal.goal_id, []):
            q.drop()  # unanswered: the ground station asks again and hears UNKNOWN

    def _on_cancel_goal(self, query: Any) -> None:
        codec = self._codec()
        with self.lock:
            s = self.state
            if not s.link_up:
                query.drop()
                return
            goal_id, stamp = codec.decode_cancel_request(_payload(query))
            running = [g for g in (s.goal, s.pending) if g is not None]
            canceling: list[_Goal] = []
            if goal_id != bytes(16) and stamp == 0.0:  # exactly this goal
                goal = next((g for g in running if g.goal_id == goal_id), None)
                if goal is None:
                    known = goal_id in s.finished
                    code = CancelCode.GOAL_TERMINATED if known else CancelCode.UNKNOWN_GOAL_ID
                elif self.args.cancel_code == CancelCode.REJECTED:
                    code = CancelCode.REJECTED
                elif self.args.cancel_code == CancelCode.UNKNOWN_GOAL_ID:
                    self._forget(goal)
                    code = CancelCode.UNKNOWN_GOAL_ID
                elif self.args.cancel_code == CancelCode.GOAL_TERMINATED:
                    self._finish(goal, GoalStatus.ABORTED, "the goal ended before the cancel arrived")
                    code = CancelCode.GOAL_TERMINATED
                else:
                    code, canceling = CancelCode.NONE, [goal]
            else:  # every goal accepted at or before the stamp (all of them for a zero stamp)
                limit = math.inf if stamp == 0.0 else stamp
                canceling = [g for g in running if g.started_s <= limit or g.goal_id == goal_id]
                code = CancelCode.NONE
            reply = codec.encode_cancel_response(code, [g.goal_id for g in canceling])
            query.reply(self.keys.cancel_goal, reply)
            query.drop()
            for g in canceling:  # the result follows the reply, once the tree has halted
                self._finish(g, GoalStatus.CANCELED, "canceled")
        self._publish_status()

    def _on_get_result(self, query: Any) -> None:
        codec = self._codec()
        with self.lock:
            goal_id = codec.decode_get_result_request(_payload(query))
            running = {g.goal_id for g in (self.state.goal, self.state.pending) if g is not None}
            if self.state.link_up and (done := self.state.finished.get(goal_id)) is not None:
                reply = codec.encode_get_result_response(
                    NavResult(GoalStatus(done.status), done.error_code, done.error_msg)
                )
            elif self.state.link_up and goal_id not in running:
                reply = codec.encode_get_result_response(NavResult(GoalStatus.UNKNOWN))
            else:  # answered when the goal ends (or the link returns)
                self.state.waiting.setdefault(goal_id, []).append(query)
                return
        query.reply(self.keys.get_result, reply)
        query.drop()

    # -- the robot (the main thread, or a handler holding the lock) -------------------

    def _finish(self, goal: _Goal, status: GoalStatus, why: str = "", error: int = 0) -> None:
        """End ``goal`` with ``status`` (and Nav2's ``error`` code); called with the lock held."""
        goal.status, goal.error_msg, goal.error_code = status, why, error
        if self.state.goal is goal:
            self.state.goal = None
        if self.state.pending is goal:
            self.state.pending = None
        self.state.vx = self.state.vy = 0.0
        self.state.finished[goal.goal_id] = goal
        while len(self.state.finished) > KEEP_FINISHED:
            del self.state.finished[next(iter(self.state.finished))]
        if self.state.link_up:
            self._answer_waiting(goal)

    def _answer_waiting(self, goal: _Goal) -> None:
        queries = self.state.waiting.pop(goal.goal_id, [])
        if not queries:
            return
        reply = self._codec().encode_get_result_response(
            NavResult(GoalStatus(goal.status), goal.error_code, goal.error_msg)
        )
        for q in queries:
            try:
                q.reply(self.keys.get_result, reply)
            except Exception as e:  # the querier may have given up: nothing to answer
                print(f"get_result reply failed: {e}", file=sys.stderr)
            q.drop()

    def _apply_faults(self, elapsed: float, now: float) -> None:
        s = self.state
        for i, f in enumerate(self.faults):
            if self.phase[i] == 0 and elapsed >= f.at_s:
                if f.kind in (FaultKind.FAILED_LEG, FaultKind.NO_PATH) and s.goal is None:
                    continue  # fails the next leg driven
                self.phase[i] = 1
                print(f"fault {f.kind.value} at {elapsed:.1f} s", file=sys.stderr, flush=True)
                if f.kind is FaultKind.LINK_LOSS:
                    s.link_up = False
                    if s.goal is not None:  # holds where it is, as a lost-link failsafe would
                        self._finish(s.goal, GoalStatus.ABORTED, "the link to the ground station was lost")
                elif f.kind is FaultKind.STUCK:
                    s.stuck = True
                elif f.kind is FaultKind.FLAT_BATTERY:
                    s.battery = 0.0
                elif f.kind is FaultKind.FAILED_LEG and s.goal is not None:
                    self._finish(s.goal, GoalStatus.ABORTED, "a leg of the route failed")
                elif f.kind is FaultKind.NO_PATH and s.goal is not None:
                    where = f"no valid path on from ({s.x:.1f}, {s.y:.1f})"
                    self._finish(s.goal, GoalStatus.ABORTED, where, NO_VALID_PATH)
            if self.phase[i] == 1 and f.duration_s is not None and elapsed >= f.at_s + f.duration_s:
                self.phase[i] = 2
                if f.kind is FaultKind.LINK_LOSS:
                    s.link_up = True
                    for goal_id in [g for g in s.waiting if g in s.finished]:
                        self._answer_waiting(s.finished[goal_id])
                elif f.kind is FaultKind.STUCK:
                    s.stuck = False

    def _move(self, dt: float) -> bool:
        """Drive ``dt`` mission seconds along the goal; True when a pose was reached."""
        s = self.state
        goal = s.goal
        if goal is None or s.stuck or s.dead:
            s.vx = s.vy = 0.0
            return False
        x0, y0 = s.x, s.y
        budget = self.speed * dt
        reached = False
        while budget > 0 and goal.next < len(goal.poses):
            p = goal.poses[goal.next]
            d = math.hypot(p.x - s.x, p.y - s.y)
            if d > 1e-9:
                s.yaw = math.atan2(p.y - s.y, p.x - s.x)
            if d <= budget:
                s.x, s.y = p.x, p.y
                budget -= d
                goal.next += 1
                reached = True
            else:
                s.x += (p.x - s.x) * budget / d
                s.y += (p.y - s.y) * budget / d
                budget = 0.0
        travelled = math.hypot(s.x - x0, s.y - y0)
        s.vx = s.vy = 0.0
        if dt > 0 and travelled > 0:
            s.vx = self.speed * math.cos(s.yaw)
            s.vy = self.speed * math.sin(s.yaw)
        s.battery = max(0.0, s.battery - travelled * BATTERY_PER_M)
        if goal.next >= len(goal.poses):
            s.yaw = goal.poses[-1].yaw
            self._finish(goal, GoalStatus.SUCCEEDED)
        return reached

    def _preempt(self) -> None:
        """Carry out a preemption whose moment has come (lock held)."""
        s = self.state
        wall = time.monotonic()
        if s.pending is not None and wall >= s.preempt_at:
            self._take_over(s.pending)
        due = [d for d in s.deferred if d[0] <= wall]
        s.deferred = [d for d in s.deferred if d[0] > wall]
        for _, query, reply in due:
            if s.link_up:  # a reply due while the link is down is lost
                query.reply(self.keys.send_goal, reply)
            query.drop()

    def _tick(self, dt: float, now: float) -> bool:
        with self.lock:
            self._preempt()
            if self.faults_t0 is None and self._pub["odom"].matching_status.matching:
                self.faults_t0 = now
            if self.faults_t0 is not None:
                self._apply_faults(now - self.faults_t0, now)
            reached = self._move(dt)
            s = self.state
            s.battery = max(0.0, s.battery - dt * BATTERY_PER_S)
            if s.battery <= 0.0 and not s.dead:
                s.dead = True
                if s.goal is not None:
                    self._finish(s.goal, GoalStatus.ABORTED, "the battery is flat")
            return reached

    # -- publishing ------------------------------------------------------------------

    def _put(self, topic: str, payload: bytes) -> None:
        if self.state.link_up:
            self._pub[topic].put(payload)

    def _publish_odometry(self, now: float) -> None:
        s = self.state
        odom = Odometry(Pose2D(s.x, s.y, s.yaw), s.vx, s.vy, 0.0, "odom", "base_link", now)
        self._put("odom", self._codec().encode_odometry(odom))

    def _publish_battery(self, now: float) -> None:
        self._put("battery", self._codec().encode_battery(self.state.battery, now))

    def _publish_feedback(self, now: float) -> None:
        s = self.state
        goal = s.goal
        if goal is None:
            return
        remaining = 0.0
        x, y = s.x, s.y
        for p in goal.poses[goal.next :]:
            remaining += math.hypot(p.x - x, p.y - y)
            x, y = p.x, p.y
        feedback = NavFeedback(
            goal_id=goal.goal_id,
            current=Pose2D(s.x, s.y, s.yaw),
            frame_id="map",
            navigation_time_s=now - goal.started_s,
            estimated_time_remaining_s=remaining / self.speed,
            number_of_recoveries=0,
            distance_remaining=remaining,
            number_of_poses_remaining=len(goal.poses) - goal.next,
        )
        self._put("feedback", self._codec().encode_feedback(feedback, now))

    def _publish_status(self) -> None:
        with self.lock:
            goals = [*self.state.finished.values()]
            goals += [g for g in (self.state.goal, self.state.pending) if g is not None]
            entries = [GoalStatusEntry(g.goal_id, GoalStatus(g.status), g.started_s) for g in goals]
            self._put("status", self._codec().encode_status(entries))

    # -- lifecycle -------------------------------------------------------------------

    def _codec(self) -> Nav2Codec:
        assert self.codec is not None
        return self.codec

    def open(self) -> None:
        import zenoh

        self.codec = codec(self.args.distro)
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps([self.args.zenoh]))
        config.insert_json5("connect/endpoints", json.dumps(list(self.args.connect)))
        self.session = zenoh.open(config)
        s = self.session
        self._pub = {
            "odom": s.declare_publisher(ros_key(self.namespace, "odom")),
            "battery": s.declare_publisher(ros_key(self.namespace, "battery_state")),
            "feedback": s.declare_publisher(self.keys.feedback),
            "status": s.declare_publisher(self.keys.status),
        }
        self._declared = [
            s.declare_queryable(self.keys.send_goal, self._on_send_goal),
            s.declare_queryable(self.keys.cancel_goal, self._on_cancel_goal),
            s.declare_queryable(self.keys.get_result, self._on_get_result),
        ]

    def close(self) -> None:
        for q in self._declared:
            q.undeclare()
        for p in self._pub.values():
            p.undeclare()
        self._declared, self._pub = [], {}
        with self.lock:
            waiting, self.state.waiting = self.state.waiting, {}
            deferred, self.state.deferred = self.state.deferred, []
        for queries in waiting.values():
            for q in queries:
                q.drop()
        for _, q, _ in deferred:
            q.drop()
        if self.session is not None:
            self.session.close()
            self.session = None

    def serve(self, stop: threading.Event) -> None:
        """Tick at 20 Hz wall until ``stop`` is set or ``--exit-after`` has passed."""
        period = 1.0 / PUBLISH_HZ
        self.t0 = time.monotonic()
        deadline = None if self.args.exit_after is None else self.t0 + self.args.exit_after
        last = self.now()
        tick = 0
        print(f"READY namespace={self.namespace}", flush=True)
        next_wake = time.monotonic()
        while not stop.is_set():
            next_wake += period
            if stop.wait(max(0.0, next_wake - time.monotonic())):
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
            now = self.now()
            reached = self._tick(now - last, now)
            last, tick = now, tick + 1
            with self.lock:
                self._publish_odometry(now)
                if reached or tick % FEEDBACK_EVERY == 0:
                    self._publish_feedback(now)
                if tick % BATTERY_EVERY == 0:
                    self._publish_battery(now)
            if reached or tick % STATUS_EVERY == 0:
                self._publish_status()


def run(args: argparse.Namespace) -> int:
    serve_until_signalled(FakeNav2Robot(args))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m adapters.fake_ground", description="A fake Nav2 ground robot over Zenoh."
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


def _payload(query: Any) -> bytes:
    payload = query.payload
    return b"" if payload is None else bytes(payload.to_bytes())


if __name__ == "__main__":
    sys.exit(main())
