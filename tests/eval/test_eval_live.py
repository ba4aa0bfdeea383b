"""dprl-eval --live: a viewer on loopback watches the batch (/eval/drones, one entity per episode) and the chosen
episode with the flight log's channels, while the results stay those of the same run without --live."""

from __future__ import annotations

import contextlib
import io
import json
import re
import threading
import time

import pytest

from dprl_flight.cli.eval import main
from dprl_flight.flightlog.live import LiveServer
from tests.flightlog.test_serve import FoxgloveClient

TIMING = ("wall_s", "inference_ms_per_decision", "inference_ms_per_batch")
RATE = 3.0


def _without_timing(doc: dict) -> dict:
    doc = json.loads(json.dumps(doc))
    for key in TIMING:
        doc["metrics"].pop(key, None)
    doc["meta"].pop("command", None)
    return doc


def test_a_viewer_watches_the_batch_and_one_episode_and_the_results_do_not_change(tmp_path):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    common = ["pretrained", "--worlds", "paper:3024", "--episodes", "2", "--no-figure"]
    printed, result = io.StringIO(), {}

    def run() -> None:
        with contextlib.redirect_stdout(printed):
            result["rc"] = main([*common, "--out", str(tmp_path / "live"), "--live", "0", "--live-rate", str(RATE)])

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    end = time.monotonic() + 30
    while "ws://" not in printed.getvalue() and thread.is_alive() and time.monotonic() < end:
        time.sleep(0.01)
    url = re.search(r"ws://127\.0\.0\.1:\d+", printed.getvalue()).group(0)
    client = FoxgloveClient(url)
    try:
        client.pump(lambda c: not thread.is_alive(), timeout=60.0)
    finally:
        client.close()
    thread.join(10.0)
    assert result.get("rc") == 0, printed.getvalue()
    live = json.loads((tmp_path / "live" / "pretrained.json").read_text())

    schemas = {ch["topic"]: ch["schemaName"] for ch in client.channels.values()}
    assert schemas["/eval/drones"] == "foxglove.SceneUpdate" and schemas["/pose"] == "foxglove.PoseInFrame"
    assert {"/camera/depth", "/vehicle/state", "/policy/tick", "/world/obstacles", "/events"} <= set(schemas)
    scenes = [SceneUpdate.FromString(data) for topic, _, data in client.messages if topic == "/eval/drones"]
    assert len(scenes) >= 5
    for scene in scenes:  # one entity per drone (here: per episode), each once
        assert sorted(e.id for e in scene.entities) == ["world0-ep0", "world0-ep1"]
    final = {e.id: {kv.key: kv.value for kv in e.metadata}["state"] for e in scenes[-1].entities}
    ends = {"success": "reached", "crash": "crashed"}
    assert final == {f"world0-ep{e['k']}": ends.get(e["end"], e["end"]) for e in live["episodes"]}
    first = live["episodes"][0]
    poses = [t for topic, t, _ in client.messages if topic == "/pose"]
    assert 0.8 * first["steps"] <= len(poses) <= first["steps"] + 1  # the chosen episode: world 0, k 0
    assert poses == sorted(poses)
    events = [json.loads(data) for topic, _, data in client.messages if topic == "/events"]
    assert events[-1]["kind"] == "end" and events[-1]["text"].startswith("evaluation episode")
    assert (poses[-1] - poses[0]) * 1e-9 == pytest.approx((len(poses) - 1) * 0.1, abs=1e-6)  # simulated time
    # paced to RATE x real time while the chosen episode flew
    assert live["metrics"]["wall_s"] >= 0.95 * first["steps"] * 0.1 / RATE

    assert main([*common, "--out", str(tmp_path / "plain")]) == 0
    plain = json.loads((tmp_path / "plain" / "pretrained.json").read_text())
    assert _without_timing(live) == _without_timing(plain)


def test_a_taken_port_and_a_missing_episode_are_one_line_errors(tmp_path, capsys):
    common = ["pretrained", "--worlds", "paper:3024", "--episodes", "1", "--no-figure", "--out", str(tmp_path)]
    with LiveServer(0) as taken:
        for extra in (["--live", str(taken.port)], ["--live", "0", "--live-episode", "1:0"],
                      ["--live", "0", "--live-episode", "x"], ["--live-rate", "2"]):
            capsys.readouterr()
            assert main([*common, *extra]) == 2, extra
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("dprl-eval: error: "), (extra, err)
