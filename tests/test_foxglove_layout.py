"""deploy/foxglove/dprl-flight.json: the Foxglove layout parses, is what deploy/foxglove/make_layout.py writes, and
names only topics and fields that the flight log (and dprl-eval --live) carries."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

from dprl_flight.flightlog import writer

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "deploy" / "foxglove" / "dprl-flight.json"
NEW_TOPICS = {"/tf_static", "/camera/calibration", "/log", "/eval/drones"}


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


def _panels(node):
    if isinstance(node, dict):
        if node.get("type") == "panel":
            yield node
        for v in node.values():
            yield from _panels(v)
    elif isinstance(node, list):
        for v in node:
            yield from _panels(v)


def test_the_layout_parses_and_is_what_the_generator_writes(tmp_path):
    doc = json.loads(LAYOUT.read_text())
    assert doc["version"] == 1 and doc["content"]["type"] == "split"
    assert LAYOUT.read_text() == _generator().render()
    assert _generator().main(["--check"]) == 0
    other = tmp_path / "other.json"
    other.write_text("{}")
    assert _generator().main(["--check", "--out", str(other)]) == 1


def test_the_layout_has_the_panels_and_names_only_topics_the_flight_log_writes():
    doc = json.loads(LAYOUT.read_text())
    panels = list(_panels(doc))
    kinds = sorted(p["panelType"] for p in panels)
    assert kinds == ["Image", "Log", "Plot", "Plot", "Plot", "RawMessages", "ThreeDee"], kinds
    by_type = {p["panelType"]: p for p in panels}
    three_d = by_type["ThreeDee"]["config"]
    assert three_d["followTf"] == "base_link"
    assert {"/world/obstacles", "/trajectory", "/pose", "/tf", "/camera/depth"} <= set(three_d["topics"])
    assert three_d["topics"]["/camera/depth"]["cameraInfoTopic"] == "/camera/calibration"
    image = by_type["Image"]["config"]["imageMode"]
    assert image["imageTopic"] == "/camera/depth" and image["colorMode"] == "colormap"
    assert by_type["Log"]["config"]["topicToRender"] == "/log"
    assert by_type["RawMessages"]["config"]["topicPath"] == "/events"

    known = set(writer.TOPICS.values()) | NEW_TOPICS
    schemas = getattr(writer, "JSON_SCHEMAS", None) or writer._JSON_SCHEMAS
    state_fields = set(schemas["/vehicle/state"]["properties"])
    paths = [s for s in _strings(doc) if s.startswith("/")]
    assert paths
    for path in paths:
        m = re.fullmatch(r"(/[A-Za-z0-9_/]+)(?:\.([A-Za-z_][A-Za-z0-9_]*)(\[\d+\])?)?", path)
        assert m, path
        assert m.group(1) in known, f"{path}: topic {m.group(1)} is not one the flight log writes"
        if m.group(2):
            assert m.group(1) == "/vehicle/state" and m.group(2) in state_fields, path
    plotted = {s["value"] for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]}
    assert {"/vehicle/state.speed", "/vehicle/state.goal_distance"} <= plotted
    for i in range(3):
        assert {f"/vehicle/state.commanded_velocity_enu[{i}]", f"/vehicle/state.velocity_enu[{i}]"} <= plotted
