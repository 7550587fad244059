"""The Foxglove layout that opens the whole view at once, for a team of named robots.

``config/foxglove-layout.json`` is this layout for the demo's and the example configs' team
(uav1, ugv1, ugv2). For another team: ``python -m choral_daemon.view.layout NAME... >
my-layout.json``, then import it in Foxglove (Layouts > Import from file).

A 3D panel in the planning frame (top-down) shows the map in its class colours, the survey's
coverage path and camera coverage, blocked areas, the plan's routes, the driven tracks, the
targets and the robots; a Map panel shows the drones' LocationFix; a plot shows each robot's
battery; state transitions show the mission's phase and each robot's link; a log shows the
decisions and another every event; the latest plan's summary sits beside them.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import foxglove.layouts as fl

from . import channels as ch

#: The demo's and the example configs' team.
TEAM = ("uav1", "ugv1", "ugv2")


def _hex(colour: ch.RGBA) -> str:
    return "#" + "".join(f"{round(v * 255):02x}" for v in colour[:3])


def scene_topics(robots: Sequence[str]) -> dict[str, fl.BaseRendererTopicSettings]:
    """What the 3D panel shows, bottom to top."""
    grid = fl.BaseRendererGridTopicSettings(visible=True, color_mode="rgba-fields")
    topics: dict[str, fl.BaseRendererTopicSettings] = {
        ch.GRID: grid,
        ch.DISTANCE: fl.BaseRendererGridTopicSettings(
            visible=False, color_mode="colormap", color_field="distance", color_map="turbo", min_value=0.0
        ),
        ch.SURVEY_COVERAGE: fl.BaseRendererGridTopicSettings(visible=True, color_mode="rgba-fields"),
    }
    for topic in (ch.SURVEY_PATH, ch.BLOCKED, ch.PLAN_ROUTES, ch.DRIVEN, ch.TARGETS, ch.ROBOTS):
        topics[topic] = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    for i, name in enumerate(robots):
        topics[ch.robot_topic(name, "pose")] = fl.BaseRendererPoseTopicSettings(
            visible=False, type="arrow", color=_hex(ch.robot_colour(i))
        )
    return topics


def layout(robots: Sequence[str] = TEAM) -> fl.Layout:
    scene = fl.ThreeDeePanel(
        title="mission",
        config=fl.ThreeDeeConfig(
            follow_tf=ch.FRAME,
            topics=scene_topics(robots),
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=60.0, target=(18.0, 12.0, 0.0)),
            scene=fl.BaseRendererSceneSettings(background_color="#1e1e24", label_scale_factor=1.0),
        ),
    )
    drones = fl.MapPanel(
        title="drones on the map",
        config=fl.MapConfig(
            layer="map",
            topic_colors={ch.robot_topic(n, "fix"): _hex(ch.robot_colour(i)) for i, n in enumerate(robots)},
        ),
    )
    battery = fl.PlotPanel(
        title="battery",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(
                    value=f"{ch.robot_topic(n, 'status')}.battery", label=n, color=_hex(ch.robot_colour(i))
                )
                for i, n in enumerate(robots)
            ],
            min_y_value=0.0,
            max_y_value=1.0,
            show_legend=True,
        ),
    )
    states = fl.StateTransitionsPanel(
        title="phase and links",
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(value=f"{ch.MISSION_STATUS}.phase", label="phase"),
                *[
                    fl.StateTransitionsSeries(value=f"{ch.robot_topic(n, 'status')}.link", label=n)
                    for n in robots
                ],
            ]
        ),
    )
    decisions = fl.LogPanel(
        title="decisions", config=fl.LogConfig(topic_to_render=ch.DECISIONS, show_name=True)
    )
    events = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=ch.EVENTS, show_name=True))
    plan = fl.RawMessagesPanel(title="latest plan", config=fl.RawMessagesConfig(topic_path=ch.PLAN_SUMMARY))
    right = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=1.2, content=drones),
            fl.SplitItem(proportion=1, content=battery),
            fl.SplitItem(proportion=1, content=states),
        ],
    )
    bottom = fl.SplitContainer(
        direction="row",
        items=[
            fl.SplitItem(proportion=1.2, content=decisions),
            fl.SplitItem(proportion=1, content=events),
            fl.SplitItem(proportion=0.8, content=plan),
        ],
    )
    top = fl.SplitContainer(
        direction="row",
        items=[fl.SplitItem(proportion=2.2, content=scene), fl.SplitItem(proportion=1, content=right)],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="column",
            items=[fl.SplitItem(proportion=2.3, content=top), fl.SplitItem(proportion=1, content=bottom)],
        )
    )


def layout_json(robots: Sequence[str] = TEAM) -> str:
    """The layout as the file Foxglove imports (indented, one trailing newline)."""
    import json

    return json.dumps(json.loads(layout(robots).to_json()), indent=2) + "\n"


if __name__ == "__main__":
    sys.stdout.write(layout_json(sys.argv[1:] or TEAM))
