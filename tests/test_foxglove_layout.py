"""deploy/foxglove/dprl-flight.json: a layout in the classic Studio format that Lichtblick's import accepts (and
Foxglove's), what deploy/foxglove/make_layout.py writes, naming only topics and fields that the flight log (and
dprl-eval --live) carries."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

from dprl_flight.flightlog import writer

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "deploy" / "foxglove" / "dprl-flight.json"
EVAL_TOPICS = {"/eval/drones"}  # dprl-eval --live's own scene (dprl_flight/eval/live.py), not a flight log topic
CLASSIC_PANEL_TYPES = {"3D", "Image", "Plot", "RosOut", "RawMessages"}


def _generator():
    spec = importlib.util.spec_from_file_location("make_layout", ROOT / "deploy" / "foxglove" / "make_layout.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _strings(node):
    """Every string in the layout, dictionary keys included (the 3-D panel keys its settings by topic)."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield k
            yield from _strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from _strings(v)
    elif isinstance(node, str):
        yield node


def _leaves(node):
    """The panel ids of a mosaic tree."""
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def _is_object(value) -> bool:
    return isinstance(value, dict)


def lichtblick_import_errors(data) -> list[str]:
    """Lichtblick's check of an imported layout (packages/suite-base/src/util/layout.ts, validateLayoutData), ported:
    configById and globalVariables objects, playbackConfig an object with a number speed, userNodes (if present)
    an object, layout (if present) a panel id or a mosaic node, version (if present) a number."""
    if not _is_object(data):
        return ["expected an object"]
    errors = [f"missing or invalid {f}" for f in ("configById", "globalVariables") if not _is_object(data.get(f))]
    playback = data.get("playbackConfig")
    if not _is_object(playback) or isinstance(playback.get("speed"), bool) or not isinstance(
            playback.get("speed"), (int, float)):
        errors.append("missing or invalid playbackConfig")
    if "userNodes" in data and not _is_object(data["userNodes"]):
        errors.append("invalid userNodes")
    if data.get("layout") is not None and not isinstance(data["layout"], (str, dict)):
        errors.append("invalid layout")
    if data.get("version") is not None and not isinstance(data["version"], (int, float)):
        errors.append("invalid version")
    return errors


def _check_mosaic(node) -> None:
    if isinstance(node, str):
        return
    assert set(node) <= {"direction", "first", "second", "splitPercentage"}, node
    assert node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100, node
    _check_mosaic(node["first"])
    _check_mosaic(node["second"])


def test_the_layout_is_what_the_generator_writes(tmp_path):
    assert LAYOUT.read_text() == _generator().render()
    assert _generator().main(["--check"]) == 0
    other = tmp_path / "other.json"
    other.write_text("{}")
    assert _generator().main(["--check", "--out", str(other)]) == 1


def test_the_layout_is_in_the_classic_format_lichtblick_imports():
    doc = json.loads(LAYOUT.read_text())
    assert lichtblick_import_errors(doc) == []
    # foxglove-sdk's newer format (version + content), which Lichtblick refuses, fails the same check
    sdk = json.loads(_generator().fl.Layout(content=_generator().three_d()).to_json())
    assert lichtblick_import_errors(sdk) == ["missing or invalid configById", "missing or invalid globalVariables",
                                             "missing or invalid playbackConfig"]
    assert set(doc) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}
    assert doc["globalVariables"] == {} and doc["userNodes"] == {} and doc["playbackConfig"] == {"speed": 1.0}
    _check_mosaic(doc["layout"])
    panel_ids = _leaves(doc["layout"])
    assert len(panel_ids) == len(set(panel_ids))
    assert set(panel_ids) == set(doc["configById"]), "every panel in the mosaic has a config, and only those"
    for panel_id, config in doc["configById"].items():
        assert re.fullmatch(r"[A-Za-z0-9]+![A-Za-z0-9_]+", panel_id), panel_id
        assert panel_id.split("!")[0] in CLASSIC_PANEL_TYPES, panel_id
        assert _is_object(config) and config["foxglovePanelTitle"] == config["lichtblickPanelTitle"] != ""


def test_the_layout_has_the_panels_and_names_only_topics_the_flight_log_writes():
    doc = json.loads(LAYOUT.read_text())
    by_id = doc["configById"]
    kinds = sorted(pid.split("!")[0] for pid in by_id)
    assert kinds == ["3D", "Image", "Plot", "Plot", "Plot", "RawMessages", "RosOut"], kinds
    three_d = next(c for pid, c in by_id.items() if pid.startswith("3D!"))
    assert three_d["followTf"] == "base_link"
    assert {"/world/obstacles", "/trajectory", "/trajectory/recent", "/pose", "/tf", "/camera/depth_mm"} <= set(
        three_d["topics"])
    # the viewers scale a 32FC1 image by 255 (solid white): only the 16UC1 image is shown, colour-mapped in mm
    assert "/camera/depth" not in three_d["topics"]
    depth_3d = three_d["topics"]["/camera/depth_mm"]
    assert depth_3d["cameraInfoTopic"] == "/camera/calibration" and depth_3d["colorMode"] == "colormap"
    image = next(c for pid, c in by_id.items() if pid.startswith("Image!"))["imageMode"]
    assert image["imageTopic"] == "/camera/depth_mm" and image["colorMode"] == "colormap"
    assert image["colorMap"] in ("turbo", "rainbow") and image["minValue"] == 0 and image["maxValue"] == 50_000
    assert next(c for pid, c in by_id.items() if pid.startswith("RosOut!"))["topicToRender"] == "/log"
    assert next(c for pid, c in by_id.items() if pid.startswith("RawMessages!"))["topicPath"] == "/events"

    known = set(writer.TOPICS.values()) | EVAL_TOPICS
    state_fields = set(writer.JSON_SCHEMAS["/vehicle/state"]["properties"])
    paths = [s for s in _strings(doc) if s.startswith("/")]
    assert paths
    for path in paths:
        m = re.fullmatch(r"(/[A-Za-z0-9_/]+)(?:\.([A-Za-z_][A-Za-z0-9_]*)(\[\d+\])?)?", path)
        assert m, path
        assert m.group(1) in known, f"{path}: topic {m.group(1)} is not one the flight log writes"
        if m.group(2):
            assert m.group(1) == "/vehicle/state" and m.group(2) in state_fields, path


def test_every_plot_series_is_enabled_and_commanded_and_actual_velocity_differ_in_colour():
    doc = json.loads(LAYOUT.read_text())
    series = [s for pid, c in doc["configById"].items() if pid.startswith("Plot!") for s in c["paths"]]
    assert series and all(s["enabled"] is True for s in series)  # Lichtblick draws no series without it
    assert all(s["timestampMethod"] in ("receiveTime", "headerStamp") for s in series)
    by_value = {s["value"]: s for s in series}
    assert {"/vehicle/state.speed", "/vehicle/state.goal_distance"} <= set(by_value)
    colours = []
    for i in range(3):
        commanded = by_value[f"/vehicle/state.commanded_velocity_enu[{i}]"]
        actual = by_value[f"/vehicle/state.velocity_enu[{i}]"]
        assert re.fullmatch(r"#[0-9a-f]{6}", commanded["color"]) and re.fullmatch(r"#[0-9a-f]{6}", actual["color"])
        colours += [commanded["color"], actual["color"]]
    assert len(set(colours)) == 6, colours  # Lichtblick ignores lineStyle: colour alone tells them apart
