import dataclasses
import importlib.util
import json
import sys

import pandas as pd
import pytest

from mpcmerge.cli import main
from mpcmerge.data.dataset import build_from_tracks, load_dataset
from mpcmerge.data.events import EventConfig
from mpcmerge.exceptions import ConfigError, DataFormatError
from mpcmerge.sweep import (
    CONTEXT_FILE,
    PARQUET_FILE,
    ROWS_FILE,
    SUMMARY_FILE,
    Sweep,
    parse_param,
    read_rows,
    run_sweep,
)
from tests.data.synthetic import merge_scene

HAVE_RAY = importlib.util.find_spec("ray") is not None


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    # two merges 2 m ahead of the ADS (as in tests/sim/test_evaluate.py), short episodes
    a = merge_scene(dt=0.1, t_start_lc=8.0, lcd=3.0, duration=20.0, v_hdv=10.0, population="aggressive")
    b = merge_scene(dt=0.1, t_start_lc=8.0, lcd=5.0, duration=20.0, v_hdv=12.5, population="normal")
    b = b.assign(vehicle_id=b["vehicle_id"] + 10)
    out = tmp_path_factory.mktemp("sweep") / "data"
    build_from_tracks(
        pd.concat([a, b], ignore_index=True),
        out,
        source="synthetic",
        source_key="k",
        event_cfg=EventConfig(boundary_d_m=0.0),
    )
    return out


def _spec(data_dir, **kw):
    # 2 events × 2 planners × oracle × 2 gaps = 8 cells
    base = {
        "planners": ("rule", "mpc"),
        "predictors": ("oracle",),
        "params": {"merge_gap_m": [2, 4]},
        "n_boot": 50,
    }
    return Sweep(data=str(data_dir), **{**base, **kw})


def _same(a: pd.DataFrame, b: pd.DataFrame) -> None:
    """Rows equal but for the wall-clock columns (solve times)."""
    cols = [c for c in a.columns if not c.startswith("solve_ms")]
    assert list(a.columns) == list(b.columns)
    pd.testing.assert_frame_equal(a[cols], b[cols])


@pytest.fixture(scope="module")
def reference(data_dir, tmp_path_factory):
    """An uninterrupted sweep, in this process."""
    return run_sweep(_spec(data_dir), tmp_path_factory.mktemp("ref"), workers=1)


def test_spec_cells_and_stable_keys(data_dir):
    ds = load_dataset(data_dir)
    spec = Sweep(
        data=str(data_dir),
        planners=["rule", "mpc"],
        predictors=["none", "oracle"],
        horizons_s=[5, 10],
        params={"v0_mps": [13.72, 12], "merge_gap_m": [4]},
    )
    assert spec.params == {"merge_gap_m": (4.0,), "v0_mps": (13.72, 12.0)}  # sorted by name, floats
    cells = spec.cells(ds)
    # per event and placement: none once, oracle at two horizons; 2 planners, 2 placements, 2 events
    assert len(cells) == 2 * 3 * 2 * 2
    keys = [c.key for c in cells]
    assert len(set(keys)) == len(keys)
    assert "mpc/oracle/h=5.0/e=1/merge_gap_m=4.0" in keys  # v0 at its default is left out
    assert "rule/none/h=10.0/e=0/v0_mps=12.0/merge_gap_m=4.0" in keys  # ScenarioConfig field order
    again = Sweep(
        data=str(data_dir),
        planners=("rule", "mpc"),
        predictors=("none", "oracle"),
        horizons_s=(5.0, 10.0),
        params={"merge_gap_m": (4.0,), "v0_mps": (13.72, 12.0)},
    )
    assert [c.key for c in again.cells(ds)] == keys
    cell = next(c for c in cells if c.key == "rule/none/h=10.0/e=0/v0_mps=12.0/merge_gap_m=4.0")
    assert cell.params == (("merge_gap_m", 4.0), ("v0_mps", 12.0))
    assert cell.task.scenario_config.v0_mps == 12.0 and cell.task.scenario_config.merge_gap_m == 4.0
    # the default placement given explicitly is the default cell
    plain = Sweep(data=str(data_dir), planners=["rule"], predictors=["cv"]).cells(ds)
    explicit = Sweep(data=str(data_dir), planners=["rule"], predictors=["cv"], params={"merge_gap_m": [2.0]})
    assert (
        [c.key for c in plain]
        == [c.key for c in explicit.cells(ds)]
        == ["rule/cv/h=10.0/e=0", "rule/cv/h=10.0/e=1"]
    )


def test_outputs_of_a_sweep(reference):
    rows = reference.rows
    assert reference.n_cells == 8 and reference.n_run == 8 and reference.n_skipped == 0
    assert list(rows["cell"]) == sorted(rows["cell"])
    assert list(rows.columns[:7]) == [
        "cell",
        "planner",
        "predictor",
        "horizon_s",
        "event_id",
        "population",
        "merge_gap_m",
    ]
    assert set(rows["merge_gap_m"]) == {2.0, 4.0}
    out = reference.out_dir
    _same(pd.read_parquet(out / PARQUET_FILE), rows)
    summary = json.loads((out / SUMMARY_FILE).read_text())
    assert [g["params"] for g in summary["groups"]] == [{"merge_gap_m": 2.0}, {"merge_gap_m": 4.0}]
    assert all(g["n_episodes"] == 4 and len(g["runs"]) == 2 for g in summary["groups"])
    context = json.loads((out / CONTEXT_FILE).read_text())
    assert context["context"]["data_key"] and context["spec"]["params"] == {"merge_gap_m": [2.0, 4.0]}
    assert len((out / ROWS_FILE).read_text().splitlines()) == 8


def test_interrupted_sweep_resumes_to_the_same_rows(data_dir, reference, tmp_path):
    spec = _spec(data_dir)

    def stop_after_3(done, total):
        if done >= 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path, workers=1, progress=stop_after_3)
    rows_file = tmp_path / ROWS_FILE
    assert len(read_rows(rows_file)) == 3
    # a crash in the middle of writing a line leaves a partial last line
    with open(rows_file, "a") as fh:
        fh.write('{"cell": "mpc/oracle/h=10.0/e=1", "planner": "mp')
    assert len(read_rows(rows_file)) == 3
    seen = []
    resumed = run_sweep(spec, tmp_path, workers=1, progress=lambda d, t: seen.append((d, t)))
    assert (resumed.n_skipped, resumed.n_run) == (3, 5)
    assert seen[0] == (3, 8) and seen[-1] == (8, 8)
    _same(resumed.rows, reference.rows)
    assert resumed.summary["groups"][0]["table3"] == reference.summary["groups"][0]["table3"]
    lines = rows_file.read_text().splitlines()
    assert len(lines) == 8 and all(json.loads(line)["cell"] for line in lines)
    # all finished: nothing runs, the same outputs
    again = run_sweep(spec, tmp_path, workers=1)
    assert (again.n_skipped, again.n_run) == (8, 0)
    _same(again.rows, reference.rows)
    # a narrower spec in the same folder reuses the finished cells
    narrow = run_sweep(_spec(data_dir, planners=("mpc",), params={"merge_gap_m": [4]}), tmp_path)
    assert (narrow.n_cells, narrow.n_run) == (2, 0)


def test_corrupt_rows_file_is_a_clear_error(tmp_path):
    from mpcmerge.sweep.store import _encode

    path = tmp_path / ROWS_FILE
    path.write_bytes(_encode({"cell": "a", "x": 1}) + b"not json\n" + _encode({"cell": "b", "x": 2}))
    with pytest.raises(DataFormatError, match="line 2"):
        read_rows(path)
    path.write_bytes(_encode({"cell": "a", "x": float("inf")}) + b'{"cell": "b"')
    rows = read_rows(path)
    assert list(rows) == ["a"] and rows["a"]["x"] == float("inf")
    path.write_text('{"cell": "a", "x": 1}\n')  # a line without its CRC-32
    with pytest.raises(DataFormatError, match=r"line 1 .*no '_crc32' check field"):
        read_rows(path)


def test_process_pool_gives_the_same_rows(data_dir, reference, tmp_path):
    two = run_sweep(_spec(data_dir), tmp_path, backend="process", workers=2)
    assert two.n_run == 8
    _same(two.rows, reference.rows)
    assert [g["table3"] for g in two.summary["groups"]] == [g["table3"] for g in reference.summary["groups"]]


@pytest.mark.skipif(not HAVE_RAY, reason='ray is not installed (pip install "mpcmerge[distributed]")')
# Ray's node start-up leaves /dev/null handles and its monitor subprocesses to the garbage collector
@pytest.mark.filterwarnings("ignore:unclosed file:ResourceWarning")
@pytest.mark.filterwarnings(r"ignore:subprocess \d+ is still running:ResourceWarning")
def test_ray_local_instance_gives_the_same_rows(data_dir, reference, tmp_path):
    result = run_sweep(_spec(data_dir), tmp_path, backend="ray", workers=2, batch_size=2)
    assert result.n_run == 8
    _same(result.rows, reference.rows)
    assert [g["table3"] for g in result.summary["groups"]] == [
        g["table3"] for g in reference.summary["groups"]
    ]
    assert len(read_rows(tmp_path / ROWS_FILE)) == 8


def test_missing_ray_is_a_clear_error(data_dir, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    with pytest.raises(ConfigError, match=r'pip install "mpcmerge\[distributed\]"'):
        run_sweep(_spec(data_dir), tmp_path, backend="ray")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("merge_gap_m", "expected NAME=V1,V2"),
        ("merge_gap_m=", "expected NAME=V1,V2"),
        ("=1,2", "expected NAME=V1,V2"),
        ("merge_gap_m=1,x", "'x' is not a number"),
        ("merge_gap_m=1,nan", "not a finite number"),
        ("merge_gap_m=1,1", "repeats a value"),
        ("gap=1,2", "unknown sweep parameter 'gap'"),
    ],
)
def test_malformed_param(text, message):
    with pytest.raises(ConfigError, match=message):
        parse_param(text)


def test_parse_param():
    assert parse_param("merge_gap_m=1, 2,4") == ("merge_gap_m", (1.0, 2.0, 4.0))
    assert parse_param("actuator_lag_s=0,0.3") == ("actuator_lag_s", (0.0, 0.3))


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"planners": ["pid"]}, "unknown planner 'pid'"),
        ({"predictors": ["oracle", "lstm"]}, "unknown predictor 'lstm'"),
        ({"predictors": ["transformer"]}, "--model"),
        ({"planners": ["rule", "rule"]}, "planner 'rule' is given twice"),
        ({"planners": []}, "at least one planner"),
        ({"horizons_s": [0.0]}, "positive"),
        ({"n_events": 0}, "must be positive"),
        ({"params": {"v0_mps": [-1.0]}}, r"ScenarioConfig.v0_mps must be positive"),
        ({"params": {"merge_gap_m": 3}}, "expected a list of values"),
        ({"params": {"colour": [1]}}, "unknown sweep parameter 'colour'"),
    ],
)
def test_bad_spec(data_dir, kw, message):
    with pytest.raises(ConfigError, match=message):
        Sweep(data=str(data_dir), **kw)


def test_bad_run_arguments(data_dir, tmp_path):
    spec = _spec(data_dir)
    with pytest.raises(ConfigError, match="unknown backend 'dask'"):
        run_sweep(spec, tmp_path, backend="dask")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="workers must be at least 1"):
        run_sweep(spec, tmp_path, workers=0)
    with pytest.raises(ConfigError, match="--address is for the Ray backend"):
        run_sweep(spec, tmp_path, address="auto")
    with pytest.raises(ConfigError, match="data folder does not exist"):
        run_sweep(_spec(tmp_path / "nowhere"), tmp_path / "out")
    with pytest.raises(ConfigError, match=r"events \[7\] are not in the data folder"):
        run_sweep(_spec(data_dir, event_ids=[7]), tmp_path / "out")


def test_output_folder_of_another_sweep(data_dir, reference, tmp_path):
    stored = json.loads((reference.out_dir / CONTEXT_FILE).read_text())
    stored["context"]["data_key"] = "0123456789abcdef"
    (tmp_path / CONTEXT_FILE).write_text(json.dumps(stored))
    with pytest.raises(ConfigError, match="holds the rows of another sweep"):
        run_sweep(_spec(data_dir), tmp_path)


def test_one_sweep_per_folder(data_dir, tmp_path):
    import fcntl

    with open(tmp_path / ".sweep.lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        with pytest.raises(ConfigError, match="another sweep is writing to this folder"):
            run_sweep(_spec(data_dir), tmp_path)


def test_rows_of_other_code_are_kept_with_a_warning(data_dir, reference, tmp_path, caplog):
    stored = json.loads((reference.out_dir / CONTEXT_FILE).read_text())
    stored["code_keys"] = ["0123456789abcdef"]
    (tmp_path / CONTEXT_FILE).write_text(json.dumps(stored))
    (tmp_path / ROWS_FILE).write_bytes((reference.out_dir / ROWS_FILE).read_bytes())
    with caplog.at_level("WARNING", logger="mpcmerge.sweep"):
        result = run_sweep(_spec(data_dir), tmp_path)
    assert result.n_run == 0 and "another version of the mpcmerge code" in caplog.text
    codes = json.loads((tmp_path / CONTEXT_FILE).read_text())["code_keys"]
    assert codes[0] == "0123456789abcdef" and len(codes) == 2


def test_cli_runs_and_resumes(data_dir, tmp_path, capsys):
    argv = [
        *("sweep", "--data", str(data_dir), "--out", str(tmp_path), "--planners", "rule"),
        *("--predictors", "none", "oracle", "--param", "merge_gap_m=2,4", "--workers", "1", "--n-boot", "20"),
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "sweep of 8 cells on process: 8 run" in printed and "[merge_gap_m=4]" in printed
    assert len(pd.read_parquet(tmp_path / PARQUET_FILE)) == 8
    assert main(argv) == 0
    assert "0 run in" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--param", "merge_gap_m:1,2"], "expected NAME=V1,V2"),
        (["--param", "merge_gap_m=1", "--param", "merge_gap_m=2"], "given twice"),
        (["--planners", "rule", "--horizons", "-1"], "positive"),
    ],
)
def test_cli_bad_input_exits_2(data_dir, tmp_path, capsys, extra, message):
    assert main(["sweep", "--data", str(data_dir), "--out", str(tmp_path), *extra]) == 2
    assert message in capsys.readouterr().err


def test_cli_missing_data_folder(tmp_path, capsys):
    assert main(["sweep", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "data folder does not exist" in capsys.readouterr().err


def test_prediction_interval_reaches_the_workers_and_guards_the_folder(data_dir, reference, tmp_path):
    spec = _spec(data_dir, planners=("mpc",), params={}, prediction_interval_s=0.5)
    assert spec.to_json()["prediction_interval_s"] == 0.5
    res = run_sweep(spec, tmp_path / "slow", workers=1)
    assert (res.rows["prediction_interval_s"] == 0.5).all()
    assert (res.rows["prediction_model_share"] < 0.6).all()
    with pytest.raises(ConfigError, match="prediction_interval_s"):  # the folder holds the 0.5 s rows
        run_sweep(_spec(data_dir, planners=("mpc",), params={}), tmp_path / "slow")


# -- co-simulation cells ----------------------------------------------------------------------------


COSIM = {
    "seeds": (42, 7),
    "planners": ("sumo", "mpc"),
    "predictors": ("none",),
    "minutes": 2.5,
    "warmup_s": 60.0,
}


@pytest.fixture(scope="module")
def cosim_pool(tmp_path_factory):
    pytest.importorskip("libsumo")
    from mpcmerge.sweep.cosim import CosimSweep, run_cosim_sweep

    out = tmp_path_factory.mktemp("cosim_pool")
    seen: list[tuple[int, int]] = []
    spec = CosimSweep(**COSIM)
    result = run_cosim_sweep(spec, out, workers=2, progress=lambda d, t: seen.append((d, t)))
    return spec, result, seen


def test_cosim_cells_give_the_rows_of_mpcmerge_cosim_and_resume(cosim_pool, tmp_path):
    from mpcmerge.sim.cosim_outputs import cosim_to_folder
    from mpcmerge.sweep.cosim import run_cosim_sweep

    spec, pool, seen = cosim_pool
    assert (pool.n_cells, pool.n_run, seen[-1]) == (4, 4, (4, 4))
    rows = pool.rows
    assert set(rows["cell"]) == {f"cosim/{p}/none/seed={s}" for p in ("sumo", "mpc") for s in (42, 7)}
    ref, _ = cosim_to_folder(tmp_path / "ref", spec.config(42), ["sumo", "mpc"], ["none"], figures=False)
    mine = rows[rows["seed"] == 42].drop(columns=["cell", "seed"])
    theirs = pd.read_parquet(tmp_path / "ref" / "encounters.parquet")
    order = ["planner", "t_start_s", "ads_id"]
    pd.testing.assert_frame_equal(
        mine.sort_values(order).reset_index(drop=True)[theirs.columns],
        theirs.sort_values(order).reset_index(drop=True),
    )  # the rows of `mpcmerge cosim`
    by_seed = {g["seed"]: {r["planner"]: r for r in g["runs"]} for g in pool.summary["groups"]}
    assert by_seed[42]["mpc"]["n_encounters"] == {r["planner"]: r for r in ref["runs"]}["mpc"]["n_encounters"]
    assert by_seed[7]["mpc"] != by_seed[42]["mpc"]  # another seed, other traffic
    again = run_cosim_sweep(spec, pool.out_dir, workers=2)
    assert (again.n_run, again.n_skipped) == (0, 4)  # resumed: nothing to redo
    pd.testing.assert_frame_equal(again.rows, rows)
    with pytest.raises(ConfigError, match="another sweep"):
        run_cosim_sweep(dataclasses.replace(spec, minutes=3.0), pool.out_dir)


@pytest.mark.skipif(not HAVE_RAY, reason='ray is not installed (pip install "mpcmerge[distributed]")')
@pytest.mark.filterwarnings("ignore:unclosed file:ResourceWarning")
@pytest.mark.filterwarnings(r"ignore:subprocess \d+ is still running:ResourceWarning")
def test_cosim_cells_on_ray_give_the_same_rows(cosim_pool, tmp_path):
    from mpcmerge.sweep.cosim import run_cosim_sweep

    spec, pool, _ = cosim_pool
    on_ray = run_cosim_sweep(spec, tmp_path, backend="ray", workers=2)
    assert on_ray.n_run == 4
    pd.testing.assert_frame_equal(on_ray.rows, pool.rows)


def test_cosim_sweep_options_are_checked_before_sumo_starts(tmp_path, capsys):
    from mpcmerge.cli import main
    from mpcmerge.sim.cosim import CosimConfig
    from mpcmerge.sweep.cosim import CosimSweep

    assert CosimSweep().config(42) == CosimConfig()  # the defaults of `mpcmerge cosim`
    with pytest.raises(ConfigError, match="distinct seeds"):
        CosimSweep(seeds=(1, 1))
    assert main(["sweep", "--cosim", "--out", str(tmp_path / "a"), "--predictors", "oracle"]) == 2
    assert "oracle" in capsys.readouterr().err
    assert main(["sweep", "--cosim", "--out", str(tmp_path / "b"), "--data", "d"]) == 2
    assert "--data is for closed-loop sweeps" in capsys.readouterr().err
    assert main(["sweep", "--out", str(tmp_path / "c")]) == 2
    assert "needs --data" in capsys.readouterr().err
    assert main(["sweep", "--data", "d", "--out", str(tmp_path / "d"), "--planners", "sumo"]) == 2
    assert "for --cosim sweeps" in capsys.readouterr().err
    assert not any((tmp_path / x).exists() for x in "abcd")
