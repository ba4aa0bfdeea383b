"""benchmarks/failure_analysis.py --compare: earlier outputs' generalisation cells side by side."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("failure_analysis",
                                               Path(__file__).parents[2] / "benchmarks" / "failure_analysis.py")
failure_analysis = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(failure_analysis)


def _output(folder: Path, srs: dict) -> None:
    folder.mkdir(parents=True)
    cells = [{"cell": name, "episodes": 100, "sr": sr, "sr_95": [sr - 0.05, sr + 0.05]} for name, sr in srs.items()]
    (folder / "generalisation.json").write_text(json.dumps({"meta": {}, "cells": cells}))


def test_compare_draws_and_tables_each_cell_of_each_output(tmp_path, capsys):
    _output(tmp_path / "a", {"paper": 0.82, "dense": 0.60})
    _output(tmp_path / "b", {"paper": 0.90, "dense": 0.64})
    failure_analysis.compare([f"base={tmp_path / 'a'}", f"mix={tmp_path / 'b'}"], tmp_path / "out")
    table = capsys.readouterr().out.splitlines()
    assert table[0] == "| worlds | base | mix |"
    assert table[2:] == ["| paper | 82% | 90% |", "| dense | 60% | 64% |"]
    assert (tmp_path / "out" / "generalisation_compare.png").stat().st_size > 10_000


def test_compare_names_a_bad_entry_and_different_cells(tmp_path):
    _output(tmp_path / "a", {"paper": 0.8})
    _output(tmp_path / "b", {"other": 0.8})
    with pytest.raises(SystemExit, match=r"--compare nothing: expected NAME=DIR"):
        failure_analysis.compare(["nothing"], tmp_path / "out")
    with pytest.raises(SystemExit, match="not have the same cells"):
        failure_analysis.compare([f"a={tmp_path / 'a'}", f"b={tmp_path / 'b'}"], tmp_path / "out")
