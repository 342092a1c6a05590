import json

import pytest

from mpcmerge.demo import STAGE_FILE, DemoConfig, _run_stage, _stage_key, run_demo


def test_a_stage_runs_once_per_key_and_again_when_its_outputs_change(tmp_path):
    calls = []

    def work():
        calls.append(1)
        (tmp_path / "out.txt").write_text(f"run {len(calls)}")

    walls = {}
    _run_stage("s", tmp_path, "k1", False, work, walls)
    assert calls == [1] and _stage_key(tmp_path) == "k1"
    _run_stage("s", tmp_path, "k1", False, work, walls)
    assert calls == [1] and walls["s"].startswith("cached")
    _run_stage("s", tmp_path, "k2", False, work, walls)  # a changed input
    assert len(calls) == 2
    (tmp_path / "out.txt").write_text("edited")  # a changed output: the record no longer holds
    assert _stage_key(tmp_path) is None
    _run_stage("s", tmp_path, "k2", False, work, walls)
    assert len(calls) == 3
    _run_stage("s", tmp_path, "k2", True, work, walls)  # --force
    assert len(calls) == 4


def test_an_interrupted_stage_is_not_taken_for_complete(tmp_path):
    def fails():
        (tmp_path / "partial.txt").write_text("half")
        raise RuntimeError("interrupted")

    (tmp_path / STAGE_FILE).write_text(json.dumps({"key": "k", "files": {}}))
    with pytest.raises(RuntimeError):
        _run_stage("s", tmp_path, "k2", False, fails, {})
    assert _stage_key(tmp_path) is None
    (tmp_path / STAGE_FILE).write_text("{not json")
    assert _stage_key(tmp_path) is None  # a damaged record means: redo


@pytest.mark.slow
def test_the_demo_end_to_end_on_a_short_simulation(tmp_path):
    cfg = DemoConfig(
        out=str(tmp_path / "demo"),
        sim_minutes=6.0,
        style_repeats=20,
        max_epochs=1,
        plan_events=4,
        traffic_events=2,
        workers=1,
        cosim_minutes=3.5,
    )
    first = run_demo(cfg)
    report = (tmp_path / "demo" / "report.md").read_text()
    assert "## Closed loop" in report and "transformer" in report
    assert "## Closed loop in recorded traffic" in report
    assert "## Closed loop inside SUMO (reactive traffic)" in report and "| mpc + transformer |" in report
    assert (tmp_path / "demo" / "report.html").read_text().startswith("<!DOCTYPE html>")
    again = run_demo(cfg)
    assert all(str(v).startswith("cached") for k, v in again["walls"].items() if k != "total")
    assert first["summary"] == again["summary"]


def test_the_command_line_and_the_library_have_the_same_defaults():
    # the demo calls the library (GridSpec, evaluate_to_folder) with the command line's defaults
    from mpcmerge.cli import build_parser
    from mpcmerge.sim.commands import _spec
    from mpcmerge.sim.outputs import GridSpec

    args = build_parser().parse_args(["plan", "evaluate", "--data", "d", "--out", "o"])
    spec = _spec(
        args,
        planners=tuple(args.planners),
        predictors=tuple(args.predictors),
        horizons_s=tuple(args.horizons),
        paper_horizons=args.paper_horizons,
        figures=not args.no_figures,
    )
    assert spec == GridSpec()
    recorded = build_parser().parse_args(
        ["plan", "evaluate", "--data", "d", "--out", "o", "--traffic", "recorded"]
    )
    assert _spec(recorded).traffic == "recorded" and _spec(recorded).sensor_range_m == 150.0
    from mpcmerge.style.evaluate import StyleEvalConfig

    style = build_parser().parse_args(["style", "evaluate", "--data", "d", "--out", "o"])
    default = StyleEvalConfig()
    assert (style.repeats, style.max_time_s, style.seed, style.C) == (
        default.n_repeats,
        default.max_time_s,
        default.random_state,
        default.C,
    )


def test_the_demo_command_has_the_library_defaults():
    from mpcmerge.cli import build_parser
    from mpcmerge.demo import DemoConfig

    args = build_parser().parse_args(["demo"])
    default = DemoConfig()
    assert (args.out, args.events, args.workers, args.cosim_minutes) == (
        default.out,
        default.plan_events,
        default.workers,
        default.cosim_minutes,
    )
