"""Every command on empty, missing, foreign and tiny inputs, and every numeric option out of range.

Each case must end with exit status 2 and one line ``mpcmerge: error: ...`` naming the path or the
option and what is valid (argparse's usage error for a value refused at parse time), never a
traceback, and before any work starts. The library's own errors are the ones of the loaders; these
tests check the command boundary.
"""

import argparse
import errno
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpcmerge.cli import main
from mpcmerge.data.dataset import build_from_tracks
from mpcmerge.data.events import EventConfig
from mpcmerge.exceptions import ConfigError
from mpcmerge.options import (
    existing_file,
    nonnegative_float,
    nonnegative_int,
    output_file,
    output_folder,
    positive_float,
    positive_int,
    probability,
    random_seed,
    require_events,
)
from tests.data.synthetic import merge_scene


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    """Input folders of every kind (all tiny: built in well under a second)."""
    root = tmp_path_factory.mktemp("inputs")
    (root / "empty").mkdir()
    foreign = root / "foreign"
    foreign.mkdir()
    (foreign / "README.md").write_text("# another project\n")
    (foreign / "prices.csv").write_text("date,price\n2020-01-01,3.5\n2020-01-02,3.7\n")
    (root / "a_file.txt").write_text("not a folder\n")
    (root / "foreign.json").write_text(json.dumps({"x": 1}))
    cfg = EventConfig(boundary_d_m=0.0)
    build_from_tracks(merge_scene(), root / "one_event", source="synthetic", source_key="1", event_cfg=cfg)
    build_from_tracks(  # three vehicles, the HDV never changes lane
        merge_scene(t_start_lc=1000.0), root / "no_event", source="synthetic", source_key="0", event_cfg=cfg
    )
    # model folders with a file missing or damaged (the format fields are right, so the loader
    # gets as far as the missing file)
    from mpcmerge.prediction.config import PipelineConfig
    from mpcmerge.prediction.training.pipeline import INDEX_FORMAT, INDEX_FORMAT_VERSION

    index = {
        "format": INDEX_FORMAT,
        "format_version": INDEX_FORMAT_VERSION,
        "models": {"transformer": {"file": "transformer.pt"}},
        "config": PipelineConfig().to_dict(),
        "default": "transformer",
        "split": {"train": [], "val": [], "test": [1]},
    }
    no_pt = root / "model_without_checkpoint"
    no_pt.mkdir()
    (no_pt / "index.json").write_text(json.dumps(index))
    (no_pt / "baselines.json").write_text("{}")
    no_index = root / "model_without_index"
    no_index.mkdir()
    (no_index / "baselines.json").write_text("{}")
    bad_index = root / "model_with_bad_index"
    bad_index.mkdir()
    (bad_index / "index.json").write_text("{not json")
    return root


def run(argv, capsys):
    """``main(argv)``: (exit status, stderr, parsed by argparse?)."""
    try:
        status = main([str(a) for a in argv])
        usage = False
    except SystemExit as exc:  # argparse's usage error
        status, usage = exc.code, True
    return status, capsys.readouterr().err, usage


def assert_one_line_error(status, err, *fragments):
    assert status == 2, err
    assert "Traceback" not in err and "unexpected" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("mpcmerge: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, err)


def assert_usage_error(status, err, option, *fragments):
    assert status == 2, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines[0].startswith("usage: mpcmerge"), err
    last = lines[-1]
    assert last.startswith("mpcmerge ") and f": error: argument {option}: " in last, err
    for fragment in fragments:
        assert fragment in last, (fragment, err)


# --- data folders: missing, empty, foreign, a file, no merge event -------------------------------

DATA_COMMANDS = {
    "data figure": lambda d, o: ["data", "figure", "--data", d, "--out", o / "x.png"],
    "style evaluate": lambda d, o: ["style", "evaluate", "--data", d, "--out", o],
    "predict train": lambda d, o: ["predict", "train", "--data", d, "--out", o, "--quiet"],
    "plan simulate": lambda d, o: ["plan", "simulate", "--data", d, "--out", o, "--planner", "rule"],
    "plan evaluate": lambda d, o: ["plan", "evaluate", "--data", d, "--out", o, "--workers", "1"],
    "sweep": lambda d, o: ["sweep", "--data", d, "--out", o, "--workers", "1"],
}


@pytest.mark.parametrize("kind", ["missing", "empty", "foreign", "a_file.txt"])
@pytest.mark.parametrize("command", list(DATA_COMMANDS))
def test_a_folder_that_is_not_a_data_folder_is_named(fx, tmp_path, capsys, command, kind):
    data = fx / kind
    status, err, _ = run(DATA_COMMANDS[command](data, tmp_path / "out"), capsys)
    assert_one_line_error(status, err, str(data))
    assert "data folder" in err and "mpcmerge data simulate" in err  # what it is and how to make one
    out = tmp_path / "out"
    if command in ("predict train", "sweep"):  # these make their folder (and lock) before loading
        assert not out.exists() or all(p.name.startswith(".") for p in out.iterdir())
    else:
        assert not out.exists()


@pytest.mark.parametrize(
    ("command", "fragment"),
    [
        ("data figure", "at least 1 is needed to plot one"),
        ("style evaluate", "at least 10 are needed"),
        ("predict train", "at least 1 is needed to split the vehicles"),
        ("plan simulate", "at least 1 is needed to replay"),
        ("plan evaluate", "at least 1 is needed to replay"),
        ("sweep", "at least 1 is needed to replay"),
    ],
)
def test_a_data_folder_without_merge_events_says_how_many_are_needed(fx, tmp_path, capsys, command, fragment):
    status, err, _ = run(DATA_COMMANDS[command](fx / "no_event", tmp_path / "out"), capsys)
    assert_one_line_error(status, err, "0 ", "event(s)", fragment)
    assert not (tmp_path / "out").exists()


def test_predict_train_on_a_folder_without_merge_events_is_no_longer_a_traceback(fx, tmp_path, capsys):
    # formerly `ValueError: need at least one array to concatenate` from the vehicle split
    out = tmp_path / "models"
    status, err, _ = run(["predict", "train", "--data", fx / "no_event", "--out", out], capsys)
    assert_one_line_error(
        status, err, "predict train", str(fx / "no_event"), "0 merge event(s) of 3 vehicle(s)"
    )
    assert not out.exists()  # stopped before the model folder was made


def test_tiny_data_folders_that_are_too_small_say_so(fx, tmp_path, capsys):
    status, err, _ = run(["style", "evaluate", "--data", fx / "one_event", "--out", tmp_path / "s"], capsys)
    assert_one_line_error(status, err, "1 event(s) is too few", "at least 10")
    status, err, _ = run(["predict", "train", "--data", fx / "one_event", "--out", tmp_path / "m"], capsys)
    assert_one_line_error(status, err, "predict train", "split is empty", "only 1 events")
    assert not (tmp_path / "m").exists()  # the library refused before making the model folder


# --- data read: the input path ------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ngsim", "highd", "commonroad", "sumo-fcd"])
@pytest.mark.parametrize("kind", ["missing", "empty", "foreign", "one_event"])
def test_data_read_names_the_input_and_what_the_format_reads(fx, tmp_path, capsys, fmt, kind):
    status, err, _ = run(["data", "read", "--format", fmt, "--out", tmp_path / "out", fx / kind], capsys)
    assert_one_line_error(status, err, f"--format {fmt}", str(fx / kind), "expected")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("fmt", ["ngsim", "commonroad", "sumo-fcd"])
def test_data_read_of_a_foreign_file_is_a_format_error(fx, tmp_path, capsys, fmt):
    csv = fx / "foreign" / "prices.csv"
    status, err, _ = run(["data", "read", "--format", fmt, "--out", tmp_path / "out", csv], capsys)
    assert_one_line_error(status, err, str(csv))


# --- model folders and model files --------------------------------------------------------------

MODEL_COMMANDS = {
    "predict evaluate": lambda d, m, o: [
        "predict",
        "evaluate",
        "--data",
        d,
        "--model",
        m,
        "--out",
        o,
        "--quiet",
    ],
    "plan simulate": lambda d, m, o: [
        *("plan", "simulate", "--data", d, "--out", o, "--planner", "mpc", "--predictor", "transformer"),
        *("--model", m, "--workers", "1"),
    ],
    "sweep": lambda d, m, o: [
        *("sweep", "--data", d, "--out", o, "--predictors", "transformer", "--model", m, "--workers", "1"),
    ],
    "cosim": lambda d, m, o: [
        "cosim",
        "--out",
        o,
        "--planners",
        "mpc",
        "--predictors",
        "transformer",
        "--model",
        m,
    ],
}


@pytest.mark.parametrize(
    ("kind", "fragment"),
    [
        ("missing", ""),
        ("empty", ""),
        ("foreign", ""),
        ("model_without_checkpoint", "transformer.pt: checkpoint file does not exist"),
        ("model_with_bad_index", "index.json: not valid JSON"),
    ],
)
@pytest.mark.parametrize("command", list(MODEL_COMMANDS))
def test_a_model_folder_missing_files_is_named(fx, tmp_path, capsys, command, kind, fragment):
    model = fx / kind
    status, err, _ = run(MODEL_COMMANDS[command](fx / "one_event", model, tmp_path / "out"), capsys)
    assert_one_line_error(status, err, str(model), fragment)


def test_predict_evaluate_of_a_folder_without_index(fx, tmp_path, capsys):
    model = fx / "model_without_index"
    status, err, _ = run(MODEL_COMMANDS["predict evaluate"](fx / "one_event", model, tmp_path / "o"), capsys)
    assert_one_line_error(status, err, str(model), "index.json missing", "mpcmerge predict train")


STYLE_MODEL_COMMANDS = {
    "plan simulate": lambda d, s, o: [
        *("plan", "simulate", "--data", d, "--out", o, "--planner", "rule", "--predictor", "cv"),
        *("--style-model", s, "--workers", "1"),
    ],
    "sweep": lambda d, s, o: ["sweep", "--data", d, "--out", o, "--style-model", s, "--workers", "1"],
    "sweep --cosim": lambda d, s, o: ["sweep", "--cosim", "--out", o, "--style-model", s],
    "cosim": lambda d, s, o: [
        "cosim",
        "--out",
        o,
        "--planners",
        "mpc",
        "--predictors",
        "cv",
        "--style-model",
        s,
    ],
}


@pytest.mark.parametrize("command", list(STYLE_MODEL_COMMANDS))
def test_a_style_model_that_is_not_one_is_refused_before_any_run(fx, tmp_path, capsys, command):
    build = STYLE_MODEL_COMMANDS[command]
    for kind, fragment in (("missing.json", "does not exist"), ("empty", "is a folder, not a file")):
        status, err, _ = run(build(fx / "one_event", fx / kind, tmp_path / "out"), capsys)
        assert_usage_error(status, err, "--style-model", fragment)
    for kind in ("foreign.json", "a_file.txt"):  # files, but not style classifiers
        status, err, _ = run(build(fx / "one_event", fx / kind, tmp_path / "out"), capsys)
        assert_one_line_error(status, err, str(fx / kind))
    assert not (tmp_path / "out").exists()


# --- numeric options out of range ---------------------------------------------------------------


def _cases():
    d, o = "{data}", "{out}"
    plan = ["plan", "simulate", "--data", d, "--out", o, "--planner", "rule"]
    grid = ["plan", "evaluate", "--data", d, "--out", o]
    sweep = ["sweep", "--data", d, "--out", o]
    cases = [
        (["data", "simulate", "--out", o], "--minutes", ["-1", "0", "nan", "inf"]),
        (["data", "simulate", "--out", o], "--seed", ["-1", "4294967296", "1.5"]),
        (["style", "evaluate", "--data", d, "--out", o], "--max-time-s", ["-1", "0", "nan", "inf"]),
        (["style", "evaluate", "--data", d, "--out", o], "--C", ["0", "-1", "nan"]),
        (["style", "evaluate", "--data", d, "--out", o], "--seed", ["-1"]),
        (["predict", "train", "--data", d, "--out", o], "--horizon-s", ["-1", "0", "nan", "inf"]),
        (["predict", "train", "--data", d, "--out", o], "--threads", ["0", "-2"]),
        (["predict", "train", "--data", d, "--out", o], "--max-epochs", ["0", "-1", "two"]),
        (["predict", "train", "--data", d, "--out", o], "--seed", ["-1"]),
        (["predict", "evaluate", "--data", d, "--model", d, "--out", o], "--bootstrap", ["0", "-1"]),
        (["predict", "evaluate", "--data", d, "--model", d, "--out", o], "--seed", ["-1"]),
        (plan, "--events", ["0", "-1"]),
        (plan, "--workers", ["0", "-1"]),
        (plan, "--n-boot", ["0", "-1"]),
        (plan, "--seed", ["-1"]),
        (plan, "--horizon", ["-1", "nan", "inf"]),
        (plan, "--sensor-range", ["0", "-1", "nan"]),
        (plan, "--prediction-interval", ["-1", "nan"]),
        (grid, "--horizons", ["-1", "nan"]),
        (grid, "--workers", ["0"]),
        (grid, "--events", ["0"]),
        (["cosim", "--out", o], "--minutes", ["-1", "0", "nan"]),
        (["cosim", "--out", o], "--ads-every", ["0", "-2", "inf"]),
        (["cosim", "--out", o], "--workers", ["0"]),
        (["cosim", "--out", o], "--seed", ["-1"]),
        (sweep, "--events", ["0", "-1"]),
        (sweep, "--workers", ["0", "-1"]),
        (sweep, "--batch-size", ["0"]),
        (sweep, "--n-boot", ["0", "-1"]),
        (sweep, "--seed", ["-1"]),
        (sweep, "--prediction-interval", ["-1"]),
        (["sweep", "--cosim", "--out", o], "--seeds", ["-1"]),
        (["sweep", "--cosim", "--out", o], "--minutes", ["0", "nan"]),
        (["sweep", "--cosim", "--out", o], "--ads-every", ["-1"]),
        (["demo", "--out", o], "--events", ["-1"]),
        (["demo", "--out", o], "--workers", ["0", "-1"]),
        (["demo", "--out", o], "--cosim-minutes", ["-1", "nan"]),
    ]
    return [
        pytest.param(argv, option, value, id=f"{' '.join(argv[:2])} {option} {value}")
        for argv, option, values in cases
        for value in values
    ]


@pytest.mark.parametrize(("argv", "option", "value"), _cases())
def test_an_option_out_of_range_is_a_usage_error_naming_it(fx, tmp_path, capsys, argv, option, value):
    out = tmp_path / "out"
    args = [a.format(data=fx / "one_event", out=out) for a in argv]
    status, err, usage = run([*args, option, value], capsys)
    assert usage
    assert_usage_error(status, err, option, repr(value), "expected")
    assert not out.exists()  # refused before any work


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["demo", "--cosim-minutes", "2"], "DemoConfig.cosim_minutes=2.0"),  # shorter than the warm-up
        (["cosim", "--minutes", "2"], "no time of the 2.0 min run"),
        (["style", "evaluate", "--data", "{data}", "--repeats", "5"], "at least 20"),
        (["sweep", "--data", "{data}", "--param", "dt_s=0"], "ScenarioConfig.dt_s must be positive"),
        (["sweep", "--data", "{data}", "--horizons", "10", "-1"], "horizons must be positive and finite"),
        (["sweep", "--data", "{data}", "--horizons", "nan"], "horizons must be positive and finite"),
        (["sweep", "--data", "{data}", "--param", "merge_gap_m=nan"], "not a finite number"),
    ],
)
def test_values_checked_by_the_library_fail_before_any_work(fx, tmp_path, capsys, argv, fragment):
    out = tmp_path / "out"
    args = [a.format(data=fx / "one_event") for a in argv]
    status, err, usage = run([*args, "--out", out], capsys)
    assert not usage
    assert_one_line_error(status, err, fragment)
    assert not out.exists()


# --- output paths -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["data", "simulate", "--minutes", "0.1"],
        ["style", "evaluate", "--data", "{data}"],
        ["predict", "train", "--data", "{data}"],
        ["predict", "evaluate", "--data", "{data}", "--model", "{data}"],
        ["plan", "simulate", "--data", "{data}", "--planner", "rule"],
        ["plan", "evaluate", "--data", "{data}"],
        ["cosim"],
        ["sweep", "--data", "{data}"],
        ["demo"],
    ],
    ids=lambda a: " ".join(a[:2]),
)
def test_an_output_folder_that_is_a_file_is_a_usage_error(fx, capsys, argv):
    args = [a.format(data=fx / "one_event") for a in argv]
    for out, fragment in (
        (fx / "a_file.txt", "is a file; expected a folder"),
        (fx / "a_file.txt" / "sub", "is a file"),
    ):
        status, err, _ = run([*args, "--out", out], capsys)
        assert_usage_error(status, err, "--out", fragment)


def test_data_figure_output_under_a_file_or_at_a_folder(fx, capsys):
    base = ["data", "figure", "--data", fx / "one_event", "--out"]
    status, err, _ = run([*base, fx / "a_file.txt" / "x.png"], capsys)
    assert_usage_error(status, err, "--out", "is a file, so", "x.png")
    status, err, _ = run([*base, fx / "empty"], capsys)
    assert_usage_error(status, err, "--out", "is a folder; expected a file name")


@pytest.fixture
def failing_figure(monkeypatch):
    """``data figure`` whose writer raises the given exception."""

    def install(exc):
        def plot_event(*args, **kwargs):
            raise exc

        monkeypatch.setattr("mpcmerge.data.figures.plot_event", plot_event)

    return install


def test_a_permission_error_on_an_output_names_the_path(fx, tmp_path, capsys, failing_figure):
    target = tmp_path / "figs" / "x.png"
    failing_figure(PermissionError(errno.EACCES, "Permission denied", str(target)))
    status, err, _ = run(["data", "figure", "--data", fx / "one_event", "--out", target], capsys)
    assert_one_line_error(status, err, f"{target}: Permission denied", "check its permissions")


def test_a_full_disk_names_the_output_even_without_a_file_name(fx, tmp_path, capsys, failing_figure):
    target = tmp_path / "x.png"
    failing_figure(OSError(errno.ENOSPC, "No space left on device"))
    status, err, _ = run(["data", "figure", "--data", fx / "one_event", "--out", target], capsys)
    assert_one_line_error(status, err, f"writing {target}: No space left on device", "free some space")


def test_a_bug_is_still_one_line_and_the_traceback_is_shown_with_verbose(
    fx, tmp_path, capsys, failing_figure
):
    failing_figure(TypeError("boom\nsecond line"))
    argv = ["data", "figure", "--data", fx / "one_event", "--out", tmp_path / "x.png"]
    status, err, _ = run(argv, capsys)
    lines = err.strip().splitlines()
    assert status == 1 and len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("mpcmerge: error: unexpected TypeError: boom; second line")
    status, err, _ = run(["-v", *argv], capsys)
    assert status == 1 and "Traceback (most recent call last)" in err
    assert err.strip().splitlines()[-1].startswith("mpcmerge: error: unexpected TypeError")


def test_a_multi_line_library_error_is_printed_on_one_line(fx, tmp_path, capsys, failing_figure):
    failing_figure(ConfigError("first part\n  second part"))
    status, err, _ = run(["data", "figure", "--data", fx / "one_event", "--out", tmp_path / "x.png"], capsys)
    assert_one_line_error(status, err, "first part; second part")


def test_config_files_that_are_not_files_are_usage_errors(fx, tmp_path, capsys):
    for command in (["data", "simulate"], ["predict", "train", "--data", str(fx / "one_event")]):
        for path, fragment in ((fx / "missing.json", "does not exist"), (fx / "empty", "is a folder")):
            status, err, _ = run([*command, "--out", tmp_path / "o", "--config", path], capsys)
            assert_usage_error(status, err, "--config", fragment)
        status, err, _ = run(
            [*command, "--out", tmp_path / "o", "--config", fx / "foreign" / "README.md"], capsys
        )
        assert_one_line_error(status, err, "README.md: not valid JSON")


# --- the DemoConfig checks behind `mpcmerge demo` -----------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("workers", 0),
        ("style_repeats", 5),
        ("max_epochs", 0),
        ("seed", -1),
        ("plan_events", 0),
        ("traffic_events", -3),
        ("max_train_windows", 0),
        ("plan_horizon_s", math.nan),
        ("sim_minutes", -1.0),
        ("cosim_minutes", 3.0),
        ("out", ""),
    ],
)
def test_demo_config_refuses_values_that_would_fail_a_later_stage(field, value):
    from mpcmerge.demo import DemoConfig

    with pytest.raises(ConfigError, match=field if field != "sim_minutes" else "minutes"):
        DemoConfig(**{field: value})
    DemoConfig(plan_events=None, cosim_minutes=None, traffic_events=None, max_train_windows=None)


# --- the argparse types themselves --------------------------------------------------------------


def test_the_types_accept_their_range_and_name_it_otherwise(tmp_path):
    assert positive_int("3") == 3 and nonnegative_int("0") == 0 and random_seed("4294967295") == 2**32 - 1
    assert positive_float("1e-3") == 1e-3 and nonnegative_float("0") == 0.0 and probability("0.9") == 0.9
    for func, bad, fragment in [
        (positive_int, "0", "an integer >= 1"),
        (positive_int, "1.5", "an integer >= 1"),
        (nonnegative_int, "-1", "an integer >= 0"),
        (random_seed, "-1", "from 0 to 4294967295"),
        (positive_float, "0", "> 0"),
        (positive_float, "-inf", "not a finite number"),
        (nonnegative_float, "nan", "not a finite number"),
        (probability, "0", "strictly between 0 and 1"),
        (probability, "1", "strictly between 0 and 1"),
        (probability, "1.5", "strictly between 0 and 1"),
        (probability, "x", "strictly between 0 and 1"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=fragment):
            func(bad)
        with pytest.raises(argparse.ArgumentTypeError, match=repr(bad).replace(".", r"\.")):
            func(bad)
    (tmp_path / "f").write_text("x")
    assert existing_file(str(tmp_path / "f")) == str(tmp_path / "f")
    assert output_folder(str(tmp_path / "new" / "deeper")) == str(tmp_path / "new" / "deeper")
    assert output_file(str(tmp_path / "f")) == str(tmp_path / "f")  # an existing file is replaced
    assert not (tmp_path / "new").exists()  # checking makes nothing
    for func in (output_folder, output_file):
        with pytest.raises(argparse.ArgumentTypeError, match="empty path"):
            func("")


@settings(max_examples=60, deadline=None)
@given(
    st.one_of(
        st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str), st.text(max_size=6)
    )
)
def test_a_number_type_returns_a_value_in_range_or_refuses(text):
    for func, ok in (
        (positive_float, lambda v: math.isfinite(v) and v > 0),
        (nonnegative_float, lambda v: math.isfinite(v) and v >= 0),
        (probability, lambda v: 0 < v < 1),
        (positive_int, lambda v: isinstance(v, int) and v >= 1),
        (random_seed, lambda v: isinstance(v, int) and 0 <= v < 2**32),
    ):
        try:
            value = func(text)
        except argparse.ArgumentTypeError:
            continue
        assert ok(value), (func.__name__, text, value)


def test_require_events_leaves_other_folders_to_the_loader(fx):
    require_events(fx / "missing", 1, "x", "to y")  # no manifest: the loader's error says what is missing
    require_events(fx / "foreign", 1, "x", "to y")
    require_events(fx / "one_event", 1, "x", "to y")
    with pytest.raises(
        ConfigError, match=r"x: the data folder .* holds 1 merge event\(s\) of 3 vehicle\(s\); at least 2"
    ):
        require_events(fx / "one_event", 2, "x", "to y")


# --- the real entry point -----------------------------------------------------------------------


def _entry_point() -> list[str]:
    script = Path(sys.executable).with_name("mpcmerge")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "mpcmerge"]


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["predict", "train", "--data", "{no_event}", "--out", "{out}"], "0 merge event(s)"),
        (["data", "read", "--format", "ngsim", "--out", "{out}", "{empty}"], "is a folder"),
    ],
    ids=["predict train without events", "data read of a folder"],
)
def test_the_installed_command_prints_no_traceback(fx, tmp_path, argv, fragment):
    args = [a.format(no_event=fx / "no_event", empty=fx / "empty", out=tmp_path / "out") for a in argv]
    proc = subprocess.run([*_entry_point(), *args], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpcmerge: error: ") and fragment in lines[0]
