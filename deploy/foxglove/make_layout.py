"""Write deploy/foxglove/dprl-flight.json: the Foxglove layout for dprl-flight's flights, live or recorded.

    .venv/bin/python deploy/foxglove/make_layout.py           # (re)write the layout file
    .venv/bin/python deploy/foxglove/make_layout.py --check   # exit 1 if the file is not what this script writes

Built with foxglove-sdk's typed layout builders (foxglove.layouts), so the file is a layout the app reads. The
panels use the flight log's topics (dprl_flight/flightlog/writer.py): a 3-D view following base_link (obstacles,
trajectory, pose, the transforms and the depth image placed by the camera calibration; /eval/drones for
dprl-eval --live), the depth image, plots of speed, goal distance and commanded vs actual velocity, the /log
panel and the raw /events. Import it in the Foxglove app: Layouts -> Import from file (docs/foxglove.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).resolve().with_name("dprl-flight.json")
MAX_RANGE_M = 50.0  # the simulator camera's depth range (dprl_flight.config.CameraConfig.max_range)
XYZ_COLOURS = ("#e6194b", "#3cb44b", "#4363d8")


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
                                                            gradient=("#4363d8", "#f58231")),
            "/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", arrow_scale=(2.0, 0.3, 0.3),
                                                      color="#f58231"),
            "/tf": fl.BaseRendererBaseSettings(visible=True),
            "/tf_static": fl.BaseRendererBaseSettings(visible=True),
            "/camera/calibration": fl.BaseRendererCameraTopicSettings(visible=True, distance=1.0, width=0.05),
            "/camera/depth": fl.BaseRendererImageTopicSettings(
                visible=True, camera_info_topic="/camera/calibration", distance=5.0, render_mode="default",
                color_mode="colormap", color_map="turbo", min_value=0.0, max_value=MAX_RANGE_M),
        }))


def depth_image() -> fl.ImagePanel:
    return fl.ImagePanel(title="depth (m, turbo 0-50)", config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic="/camera/depth", calibration_topic="/camera/calibration", color_mode="colormap",
        color_map="turbo", min_value=0.0, max_value=MAX_RANGE_M)))


def plot(title: str, series: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True, legend_display="top",
                                                          y_axis_label=y_label, x_axis_val="timestamp"))


def velocity_plot() -> fl.PlotPanel:
    series = []
    for i, (axis, colour) in enumerate(zip("xyz", XYZ_COLOURS)):
        series.append(fl.PlotSeries(value=f"/vehicle/state.commanded_velocity_enu[{i}]", label=f"v{axis} commanded",
                                    color=colour, line_style="dashed", timestamp_method="receiveTime"))
        series.append(fl.PlotSeries(value=f"/vehicle/state.velocity_enu[{i}]", label=f"v{axis} actual",
                                    color=colour, timestamp_method="receiveTime"))
    return plot("commanded vs actual velocity (ENU, m/s)", series, "m/s")


def layout() -> fl.Layout:
    plots = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=plot("speed", [fl.PlotSeries(value="/vehicle/state.speed", label="speed (m/s)",
                                                          timestamp_method="receiveTime")], "m/s")),
        fl.SplitItem(content=plot("goal distance", [fl.PlotSeries(value="/vehicle/state.goal_distance",
                                                                  label="goal distance (m)",
                                                                  timestamp_method="receiveTime")], "m")),
        fl.SplitItem(proportion=1.5, content=velocity_plot()),
    ])
    events = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render="/log", show_level=True,
                                                                           show_time=True))),
        fl.SplitItem(content=fl.RawMessagesPanel(title="events", config=fl.RawMessagesConfig(
            topic_path="/events", expansion="all"))),
    ])
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=three_d()),
        fl.SplitItem(proportion=1, content=events),
    ])
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=depth_image()),
        fl.SplitItem(proportion=2, content=plots),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=right)]))


def render() -> str:
    """The layout file's text: the SDK's JSON, indented, with a final newline."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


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
