"""Bad input to the command-line tools, as a hostile probe gave it (issue 32, "Bad input, still"): each is one line
on stderr naming the file or flag, exit status 2, no traceback; sizes beyond the documented limits are refused
before anything is built; an evaluation that runs a while shows its progress. In-process `main(argv)` calls."""

from __future__ import annotations

import argparse
import time

import pytest

from dprl_flight.cli import argparse_message

# ------------------------------------------------------------------------------------------------ helpers


def _run(main, argv) -> int:
    """main(argv)'s exit status, whether it returns it or argparse raises SystemExit."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def _one_line(capsys, prog: str) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err and "usage:" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def deep_world(tmp_path_factory):
    """A world file nested 100 000 deep: json.loads raised RecursionError (a traceback, exit 1) in five tools."""
    path = tmp_path_factory.mktemp("deep") / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    return path


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory):
    from dprl_flight.flightlog.writer import FlightLogWriter

    path = tmp_path_factory.mktemp("log") / "flight.mcap"
    with FlightLogWriter(path) as log:
        for i in range(3):
            log.pose(1_000_000_000 + i * 100_000_000, [0.1 * i, 0.0, 2.0], 0.0)
    return path


# ------------------------------------------------------------------------------------ a world nested too deep


def _deep_world_argv(tool: str, world, tmp_path, flight_log) -> tuple:
    if tool == "dprl-fly":
        from dprl_flight.cli.fly import main

        return main, ["--mavlink", "udpout:127.0.0.1:9", "--policy", "pretrained", "--goal", "10", "0", "5",
                      "--world", str(world)]
    if tool == "dprl-sitl":
        from dprl_flight.cli.sitl import main

        return main, ["--mavlink", "udpin:127.0.0.1:9", "--world", str(world)]
    if tool == "dprl-eval":
        from dprl_flight.cli.eval import main

        return main, ["map-planner", "--worlds", str(world), "--out", str(tmp_path / "eval")]
    if tool == "dprl-replay":
        from dprl_flight.cli.replay import main

        return main, [str(flight_log), "--world", str(world)]
    from dprl_flight.cli.sim import main

    return main, ["world", "--show", str(world), "--png", str(tmp_path / "top.png")]


@pytest.mark.parametrize("tool", ["dprl-fly", "dprl-sitl", "dprl-eval", "dprl-replay", "dprl-sim"])
def test_a_world_nested_100000_deep_is_one_line_in_every_tool(tool, deep_world, flight_log, tmp_path, capsys):
    main, argv = _deep_world_argv(tool, deep_world, tmp_path, flight_log)
    assert _run(main, argv) == 2
    line = _one_line(capsys, tool)
    assert str(deep_world) in line and "not valid JSON: nested too deeply" in line, line


# --------------------------------------------------------------------------------------- argparse's mistakes


def _cli(name: str):
    import importlib

    return importlib.import_module(f"dprl_flight.cli.{name}").main


FLY = ["--mavlink", "udpout:127.0.0.1:9", "--policy", "pretrained", "--goal", "10", "0", "5"]
ARGPARSE_CASES = [
    ("fly", [*FLY, "--max-time", "abc"], "dprl-fly: error: --max-time: 'abc' is not a number"),
    ("fly", [*FLY, "--takeoff-alt", "nan"], "dprl-fly: error: --takeoff-alt: expected a finite number, got 'nan'"),
    ("fly", [*FLY, "--mission"], "dprl-fly: error: --mission: not allowed with --goal"),
    ("fly", ["--policy", "pretrained", "--mission"], "dprl-fly: error: the following arguments are required: "
                                                    "--mavlink"),
    ("eval", ["pretrained", "--worlds", "paper:0", "--out", "o", "--episodes", "0"],
     "dprl-eval: error: --episodes: expected an integer >= 1, got 0"),
    ("eval", ["pretrained", "--worlds", "paper:0", "--out", "o", "--jobs", "two"],
     "dprl-eval: error: --jobs: 'two' is not an integer"),
    ("eval", ["compare", "A=pretrained", "--out", "o", "--episodes", "-5"],
     "dprl-eval compare: error: --episodes: expected an integer >= 1, got -5"),
    ("eval", ["logs"], "dprl-eval logs: error: the following arguments are required: folder"),
    ("sitl", ["--mavlink", "udpin:127.0.0.1:9", "--speedup", "0"],
     "dprl-sitl: error: --speedup: expected a number > 0, got 0"),
    ("sitl", ["--mavlink", "udpin:127.0.0.1:9", "--rate", "fast"], "dprl-sitl: error: --rate: 'fast' is not a number"),
    ("sim", ["bench", "--envs", "abc"], "dprl-sim: error: --envs: 'abc' is not an integer"),
    ("sim", ["world", "--seed", "x", "--out", "w.json"], "dprl-sim: error: --seed: 'x' is not an integer"),
    ("train", ["--out", "run", "--total-steps", "1e3"], "dprl-train: error: --total-steps: '1e3' is not an integer"),
    ("train", ["bench", "--updates", "0"], "dprl-train bench: error: --updates: expected an integer >= 1, got 0"),
    ("demo", ["--seed", "-1"], "dprl-demo: error: --seed: expected an integer >= 0, got -1"),
    ("replay", ["f.mcap", "--serve", "--rate", "abc"], "dprl-replay: error: --rate: 'abc' is not a number"),
    ("replay", ["f.mcap", "--serve", "--rate", "0"], "dprl-replay: error: --rate: expected a number > 0, got 0"),
    ("replay", ["f.mcap", "--serve", "--rate", "inf"], "dprl-replay: error: --rate: expected a finite number, got "
                                                        "'inf'"),
    ("replay", ["f.mcap", "--rate", "2"], "dprl-replay: error: --rate, --loop and --no-wait go with --serve"),
    ("replay", ["f.mcap", "--serve", "--png", "x.png"], "dprl-replay: error: --serve plays the log back; --world, "
                                                         "--policy, --json and --png are for its metrics"),
    ("replay", [], "dprl-replay: error: the following arguments are required: flight"),
    ("export", ["onnx", "--random", "--out", "a.onnx", "--opset", "x"],
     "dprl-export onnx: error: --opset: 'x' is not an integer"),
    ("export", ["onnx", "--random", "--out", "a.onnx", "--observations", "0"],
     "dprl-export onnx: error: --observations: expected an integer >= 1, got 0"),
    ("export", ["onnx", "--random", "--out", "a.onnx", "--atol", "nan"],
     "dprl-export onnx: error: --atol: expected a finite number, got 'nan'"),
    ("export", ["onnx", "--random", "--out", "a.onnx", "--atol", "-1"],
     "dprl-export onnx: error: --atol: expected a number >= 0, got -1"),
    ("export", ["onnx", "--random", "--out", "a.onnx", "--seed", "1.5"],
     "dprl-export onnx: error: --seed: '1.5' is not an integer"),
    ("export", ["onnx", "--random", "--out", "a.onnx", "--seed", str(2**64)],
     "dprl-export onnx: error: --seed: expected an integer below 2**64, got 18446744073709551616"),
    ("export", ["onnx", "--random"], "dprl-export onnx: error: the following arguments are required: --out"),
]


@pytest.mark.parametrize("cli, argv, line", ARGPARSE_CASES,
                         ids=[f"{c}:{' '.join(a[-2:])}" for c, a, _ in ARGPARSE_CASES])
def test_an_argparse_mistake_is_one_line_naming_the_flag(cli, argv, line, capsys):
    assert _run(_cli(cli), argv) == 2
    assert _one_line(capsys, line.split(": error")[0]) == line


def test_argparse_message_rewording():
    from dprl_flight.cli import positive_int

    assert argparse_message("argument -s/--seed: invalid int value: 'x'") == "--seed: 'x' is not an integer"
    assert argparse_message("argument --pose: invalid float value: '1,2'") == "--pose: '1,2' is not a number"
    assert argparse_message("argument --p: invalid policy_path value: 'x'") == "--p: 'x' is not a valid policy_path"
    assert argparse_message("unrecognized arguments:\n --bogus") == "unrecognized arguments: --bogus"
    with pytest.raises(argparse.ArgumentTypeError, match="is not an integer"):
        positive_int("1" * 5000)  # beyond int()'s 4300 digits: the same message, shortened


# ------------------------------------------------------------------------------------------ dprl-eval's limits


EVAL_LIMITS = [
    (["--worlds", "paper:0-999999999"], "--worlds paper:0-999999999: 1000000000 worlds, more than the limit of 1000"),
    (["--worlds", "paper:0", "--episodes", "1000000000"],
     "--episodes 1000000000: 1000000000 episodes in 1 world, more than the limit of 20000"),
    (["--worlds", "random:0-99", "--episodes", "201"], "--episodes 201: 20100 episodes in 100 worlds, more than"),
    (["--worlds", "paper:0-9", "--episodes", "11", "--log-mcap"],
     "--log-mcap: 110 episodes to log, more than the limit of 100"),
    (["--worlds", "paper:0", "--through", "bridge", "--jobs", "65"], "--jobs 65, more than the limit of 64"),
    (["compare", "A=pretrained", "--random-worlds", "random:0-1000"], "--random-worlds random:0-1000: 1001 worlds"),
    (["compare", "A=pretrained", "--episodes", "20001"], "--episodes 20001: 20001 episodes in 1 world"),
]


@pytest.mark.parametrize("argv, words", EVAL_LIMITS, ids=[" ".join(a[-2:]) for a, _ in EVAL_LIMITS])
def test_dprl_eval_refuses_sizes_beyond_its_limits_at_once(argv, words, tmp_path, capsys):
    """Observed: --worlds paper:0-999999999 and --episodes 1000000000 ran silently (385 MB and growing at 60 s)."""
    from dprl_flight.cli.eval import main

    argv = (["pretrained"] if argv[0] != "compare" else []) + argv + ["--out", str(tmp_path / "eval")]
    t0 = time.perf_counter()
    assert _run(main, argv) == 2
    assert time.perf_counter() - t0 < 5.0  # before any world or policy is built
    line = _one_line(capsys, "dprl-eval")
    assert words in line and line.endswith("--force runs it anyway"), line
    assert not (tmp_path / "eval").exists()


def test_world_set_size_counts_without_expanding_and_force_lifts_the_limits():
    from dprl_flight.cli.eval import _check_sizes, _eval_parser
    from dprl_flight.eval.evaluate import parse_seeds, world_set_size

    t0 = time.perf_counter()
    assert world_set_size("paper:0-999999999,5") == 1_000_000_001  # a list of them would take ~36 GB
    assert time.perf_counter() - t0 < 0.5
    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]
    args = _eval_parser().parse_args(["pretrained", "--worlds", "paper:0-4999", "--episodes", "100", "--out", "o",
                                      "--log-mcap", "--force"])
    _check_sizes(args, [args.worlds])  # no refusal: --force runs it


# --------------------------------------------------------------------------------------------- progress


def test_an_evaluation_that_runs_a_while_shows_its_progress(tmp_path, capsys, monkeypatch):
    """Observed: a long evaluation printed nothing until its end. The bar appears after PROGRESS_DELAY_S (here 0)."""
    from dprl_flight.cli.eval import main
    from dprl_flight.eval import evaluate

    monkeypatch.setattr(evaluate, "PROGRESS_DELAY_S", 0.0)
    argv = ["map-planner", "--worlds", "paper:3024", "--episodes", "3", "--out", str(tmp_path / "eval"),
            "--no-figure", "--set", "episode.max_steps=30"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "map-planner" in err and "/3" in err and "episode" in err, err
