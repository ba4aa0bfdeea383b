"""Write deploy/foxglove/dprl-flight.json: the layout for dprl-flight's flights, live or recorded, in the classic
Studio layout format that both Lichtblick and Foxglove import (Layouts -> Import from file; docs/foxglove.md).

    .venv/bin/python deploy/foxglove/make_layout.py           # (re)write the layout file
    .venv/bin/python deploy/foxglove/make_layout.py --check   # exit 1 if the file is not what this script writes

The classic format (Lichtblick's LayoutData, which its import validates: util/layout.ts validateLayoutData) is
    {"configById": {panel id: config}, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
     "layout": a mosaic tree: a panel id, or {"direction": "row" | "column", "first", "second", "splitPercentage"}}
with panel ids "<panel type>!<name>" (types "3D", "Image", "Plot", "RosOut" (the Log panel), "RawMessages").
foxglove-sdk's own layout JSON (version + content tree) is a newer format that only Foxglove reads: Lichtblick
refuses it ("missing or invalid fields: configById, globalVariables, playbackConfig"). So the panels' configs are
built with foxglove-sdk's typed builders (foxglove.layouts: checked field names, camelCase JSON) and placed here
in the classic tree.

The panels use the flight log's topics (dprl_flight/flightlog/writer.py): a 3-D view following base_link (obstacles,
the path (/trajectory with /trajectory/recent, which reaches the vehicle), pose, the transforms and the depth image
placed by the camera calibration; /eval/drones for dprl-eval --live), the depth image (/camera/depth_mm: the
viewers colour-map 16-bit depth only), plots of speed, goal distance and commanded vs actual velocity, the /log
panel and the raw /events.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).resolve().with_name("dprl-flight.json")
MAX_RANGE_MM = 50_000  # the simulator camera's depth range (dprl_flight.config.CameraConfig.max_range), in mm
# /camera/depth_mm is 16UC1 mm with 0 = no data: the colour map spans 0 .. max range, so "no data" (the sky) takes
# the near end's colour; turbo's near end is dark violet, distinct enough from the blue of the nearest real returns
DEPTH_TOPIC = "/camera/depth_mm"
ACTUAL_COLOURS = ("#e6194b", "#3cb44b", "#4363d8")  # vx, vy, vz actual: red, green, blue
COMMANDED_COLOURS = ("#f58231", "#808000", "#911eb4")  # commanded: orange, olive, purple (Lichtblick draws no dashes)
PATH_COLOURS = ("#4363d8", "#f58231")  # the path from its start (blue) to the vehicle (orange)
# the classic panel type of each foxglove-sdk panel type
CLASSIC_PANEL_TYPES = {"ThreeDee": "3D", "Log": "RosOut", "Image": "Image", "Plot": "Plot",
                       "RawMessages": "RawMessages"}
# where the two apps read a panel's title from its config (Foxglove and older Lichtblick; Lichtblick since its rename)
TITLE_KEYS = ("foxglovePanelTitle", "lichtblickPanelTitle")


def three_d() -> fl.ThreeDeePanel:
    return fl.ThreeDeePanel(title="3-D: obstacles, path, depth", config=fl.ThreeDeeConfig(
        follow_tf="base_link", fixed_frame="world", follow_mode="follow-position",
        camera_state=fl.ThreeDeeCameraState(distance=30.0, perspective=True, phi=55.0, theta_offset=-90.0),
        layers={"grid": fl.BaseRendererGridLayerSettings(instance_id="grid", frame_id="world", size=200.0,
                                                          divisions=40.0)},
        topics={
            "/world/obstacles": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            "/eval/drones": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            "/trajectory": fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.15,
                                                            gradient=PATH_COLOURS),
            # the path since the last /trajectory, in the colour /trajectory ends with: one line up to the vehicle
            "/trajectory/recent": fl.BaseRendererPosesTopicSettings(
                visible=True, type="line", line_width=0.15, gradient=(PATH_COLOURS[1], PATH_COLOURS[1])),
            "/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", arrow_scale=(2.0, 0.3, 0.3),
                                                      color="#f58231"),
            "/tf": fl.BaseRendererBaseSettings(visible=True),
            "/tf_static": fl.BaseRendererBaseSettings(visible=True),
            "/camera/calibration": fl.BaseRendererCameraTopicSettings(visible=True, distance=1.0, width=0.05),
            DEPTH_TOPIC: fl.BaseRendererImageTopicSettings(
                visible=True, camera_info_topic="/camera/calibration", distance=5.0, render_mode="default",
                color_mode="colormap", color_map="turbo", min_value=0.0, max_value=MAX_RANGE_MM),
        }))


def depth_image() -> fl.ImagePanel:
    return fl.ImagePanel(title="depth (mm, turbo 0-50 m; no data = darkest)", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic=DEPTH_TOPIC, calibration_topic="/camera/calibration",
                                      color_mode="colormap", color_map="turbo", min_value=0.0,
                                      max_value=MAX_RANGE_MM)))


def series(value: str, label: str, colour: str | None = None, **kwargs) -> fl.PlotSeries:
    # enabled: Lichtblick draws no series without it
    return fl.PlotSeries(value=value, label=label, color=colour, enabled=True, timestamp_method="receiveTime",
                         **kwargs)


def plot(title: str, paths: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=paths, show_legend=True, legend_display="top", show_plot_values_in_legend=False,
        show_x_axis_labels=True, show_y_axis_labels=True, is_synced=True, x_axis_val="timestamp",
        y_axis_label=y_label, sidebar_dimension=240))


def velocity_plot() -> fl.PlotPanel:
    paths = []
    for i, (axis, actual, commanded) in enumerate(zip("xyz", ACTUAL_COLOURS, COMMANDED_COLOURS)):
        paths.append(series(f"/vehicle/state.commanded_velocity_enu[{i}]", f"v{axis} commanded", commanded,
                            line_style="dashed"))
        paths.append(series(f"/vehicle/state.velocity_enu[{i}]", f"v{axis} actual", actual))
    return plot("commanded vs actual velocity (ENU, m/s)", paths, "m/s")


def panels() -> dict[str, fl.BasePanel]:
    """Panel id -> panel."""
    return {
        "3D!scene": three_d(),
        "Image!depth": depth_image(),
        "Plot!speed": plot("speed", [series("/vehicle/state.speed", "speed (m/s)", "#4363d8")], "m/s"),
        "Plot!goal_distance": plot("goal distance", [series("/vehicle/state.goal_distance", "goal distance (m)",
                                                            "#3cb44b")], "m"),
        "Plot!velocity": velocity_plot(),
        "RosOut!log": fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render="/log", min_log_level=1,
                                                                    search_terms=[], show_level=True,
                                                                    show_time=True)),
        "RawMessages!events": fl.RawMessagesPanel(title="events", config=fl.RawMessagesConfig(
            topic_path="/events", expansion="all", diff_enabled=False, diff_method="custom", diff_topic_path="",
            show_full_message_for_diff=False)),
    }


def split(direction: str, first, second, first_percent: float) -> dict:
    """A mosaic node: `first` left of (row) or above (column) `second`, taking `first_percent` of the space."""
    return {"direction": direction, "first": first, "second": second, "splitPercentage": round(first_percent, 3)}


def mosaic() -> dict:
    plots = split("column", "Plot!speed", split("column", "Plot!goal_distance", "Plot!velocity", 40.0), 100 / 3.5)
    left = split("column", "3D!scene", split("row", "RosOut!log", "RawMessages!events", 50.0), 75.0)
    right = split("column", "Image!depth", plots, 100 / 3)
    return split("row", left, right, 60.0)


def classic_config(panel_id: str, panel: fl.BasePanel) -> dict:
    """The panel's config as the SDK writes it (camelCase), with its title where the apps read it."""
    sdk = json.loads(fl.Layout(content=panel).to_json())["content"]
    if CLASSIC_PANEL_TYPES.get(sdk["panelType"]) != panel_id.split("!")[0]:
        raise ValueError(f"{panel_id}: a {sdk['panelType']} panel is classic "
                         f"{CLASSIC_PANEL_TYPES.get(sdk['panelType'])!r}")
    config = dict(sdk.get("config", {}))
    for key in TITLE_KEYS:
        config[key] = sdk["title"]
    return config


def layout() -> dict:
    """The classic layout (Lichtblick's LayoutData, Foxglove's classic layout file)."""
    return {"configById": {pid: classic_config(pid, p) for pid, p in panels().items()},
            "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0}, "layout": mosaic()}


def render() -> str:
    """The layout file's text: indented JSON with a final newline."""
    return json.dumps(layout(), indent=2) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="compare with the committed file instead of writing it")
    p.add_argument("--out", type=Path, default=OUT, help=f"where to write (default {OUT.name} beside this script)")
    args = p.parse_args(argv)
    text = render()
    if args.check:
        same = args.out.is_file() and args.out.read_text() == text
        print(f"{args.out}: {'up to date' if same else 'differs from make_layout.py: run it again'}")
        return 0 if same else 1
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
