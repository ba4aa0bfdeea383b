"""benchmarks/pool_compare.py: per-seed SR and the pooled paired difference, checked on hand-written episode rows."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("pool_compare",
                                               Path(__file__).parents[2] / "benchmarks" / "pool_compare.py")
pool_compare = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pool_compare)


def _report(folder: Path, name: str, ends: list[str]) -> None:
    """One policy's compare report: the same outcomes on both world sets, episodes (world 0, k)."""
    for tag in ("train", "random"):
        rows = [{"world": 0, "k": k, "end": e} for k, e in enumerate(ends)]
        (folder / f"{name}-{tag}.json").write_text(json.dumps({"episodes": rows}))


def test_pooled_difference_pairs_seed_i_with_seed_i(tmp_path, capsys):
    s, c = "success", "crash"
    _report(tmp_path, "A0", [s, s, c, c])   # 50 %
    _report(tmp_path, "A1", [s, s, s, c])   # 75 %
    _report(tmp_path, "B0", [s, c, c, c])   # 25 %: differences 0, -1, 0, 0
    _report(tmp_path, "B1", [s, s, s, s])   # 100 %: differences 0, 0, 0, +1
    out_json = tmp_path / "pooled.json"
    assert pool_compare.main([str(tmp_path), "A=A0,A1", "B=B0,B1", "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert "training world: B: SR 62.5 % (seeds 25 / 100), B - A: +0.0 points" in printed
    out = json.loads(out_json.read_text())
    for label in ("training world", "random worlds"):
        a, b = out[label]["A"], out[label]["B"]
        assert a["sr_per_seed"] == [0.5, 0.75] and a["sr_mean"] == 0.625 and "minus_A" not in a
        d = b["minus_A"]
        assert d["pairs"] == 8 and d["difference"] == 0.0
        # normal interval over the 8 paired differences (one -1, one +1): sd = sqrt(2 / 7)
        half = 1.96 * (2 / 7) ** 0.5 / 8 ** 0.5
        assert d["difference_95"] == pytest.approx([-half, half])


def test_bad_input_names_the_problem(tmp_path):
    _report(tmp_path, "A0", ["success"])
    with pytest.raises(SystemExit, match="different numbers of seeds"):
        pool_compare.main([str(tmp_path), "A=A0", "B=B0,B1"])
    with pytest.raises(SystemExit, match="B0-train.json: no such report"):
        pool_compare.main([str(tmp_path), "A=A0", "B=B0"])
    for tag in ("train", "random"):  # other worlds than A0's: nothing to pair
        (tmp_path / f"C0-{tag}.json").write_text(json.dumps({"episodes": [{"world": 1, "k": 0, "end": "success"}]}))
    with pytest.raises(SystemExit, match="C against A: the two evaluations share no episode"):
        pool_compare.main([str(tmp_path), "A=A0", "C=C0"])
    with pytest.raises(SystemExit, match="expected METHOD=NAME"):
        pool_compare.main([str(tmp_path), "A0"])
