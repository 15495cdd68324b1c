"""The Foxglove layout of the view, built with the SDK's own layout types (``foxglove.layouts``).

``deploy/foxglove-layout.json`` is this module's output (``python -m services.foxglove.layout -o FILE``; a test
keeps the two equal): a 3D panel following ``base`` with the arm's geometry and the wrench arrows; plots of
the pose error, the effective stiffness and the estimated force; and tabs with the events log, the
controller's parameters and a goal for the trajectory service. Topics are the keys of the default robot
(``lab/iiwa``), the same live and in a recording, so one layout serves both.
"""

from __future__ import annotations

import argparse
import json
import sys

import foxglove.layouts as fl

from common.keys import Keys
from services.foxglove.core import GEOMETRY_TOPIC, LOG_TOPIC, WRENCH_TOPIC

KEYS = Keys()
_AXES = ("x", "y", "z")
_PALETTE = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4")


def _topic(relative: str) -> str:
    return f"{KEYS.prefix}/{relative}"


def _series(topic: str, field: str, labels: tuple[str, ...], first: int = 0) -> list[fl.PlotSeries]:
    """One series per element of an array field, ``<topic>.<field>[i]``, coloured and labelled."""
    return [fl.PlotSeries(value=f"{_topic(topic)}.{field}[{first + i}]", label=label, enabled=True,
                          color=_PALETTE[(first + i) % len(_PALETTE)], timestamp_method="receiveTime")
            for i, label in enumerate(labels)]


def _plot(title: str, series: list[fl.PlotSeries]) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True, legend_display="floating",
                                                          is_synced=True, x_axis_val="timestamp"))


#: Every message path the layout plots: (relative key, field) pairs, checked against the schemas by a test.
PLOTS = {
    "pose error [m, rad]": _series("controller/status", "pose_error",
                                   tuple(f"e_{a}" for a in _AXES) + tuple(f"e_r{a}" for a in _AXES)),
    "stiffness (effective) [N/m, N m/rad]": _series("controller/status", "stiffness_effective",
                                                    tuple(f"K_{a}" for a in _AXES) + tuple(f"K_r{a}" for a in _AXES)),
    "estimated force on the tool, base frame [N]": _series("ft/wrench", "wrench_tool_base", tuple(f"F_{a}" for a in _AXES)),
}
GOAL_EXAMPLE = {"goal_id": "foxglove", "frame": "relative_base",
                "pose": {"position_m": [0.0, 0.03, 0.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}}


def build_layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(title="arm", config=fl.ThreeDeeConfig(
        follow_tf="base",
        topics={_topic(GEOMETRY_TOPIC): fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                _topic(WRENCH_TOPIC): fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=True, axis_size=0.08)),
    ))
    plots = [fl.SplitItem(content=_plot(title, series)) for title, series in PLOTS.items()]
    tabs = fl.TabContainer(tabs=[
        fl.TabItem(title="events", content=fl.LogPanel(title="events", config=fl.LogConfig(
            topic_to_render=_topic(LOG_TOPIC), min_log_level=1, show_name=True))),
        fl.TabItem(title="parameters", content=fl.ParametersPanel(title="controller config")),
        fl.TabItem(title="goal", content=fl.ServiceCallPanel(title="trajectory goal", config=fl.ServiceCallConfig(
            service_name=_topic("trajectory/goal"), request_payload=json.dumps(GOAL_EXAMPLE, indent=2),
            button_text="send goal", timeout_seconds=5.0))),
    ])
    right = fl.SplitContainer(direction="column", items=[*plots, fl.SplitItem(content=tabs)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(proportion=3, content=three_d),
                                                                       fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """The layout as the file holds it: indented JSON with a final newline."""
    return json.dumps(json.loads(build_layout().to_json()), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.foxglove.layout", description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", help="write the layout here (default: standard output)")
    args = parser.parse_args(argv)
    text = layout_json()
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
