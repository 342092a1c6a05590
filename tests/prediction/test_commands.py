import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from mpcmerge.exceptions import ConfigError, ModelFormatError
from mpcmerge.prediction.commands import add_commands
from tests.prediction import TINY_TRANSFORMER, TINY_WINDOWS, synthetic_folder

TINY_CONFIG = {
    "split": [0.4, 0.2, 0.2, 0.2],  # 5 vehicles a style: 1 validation, 1 calibration, 1 test each
    "windows": {**TINY_WINDOWS, "window_choices_s": [1.0, 2.0]},
    "interaction": {"d_model": 16, "n_heads": 2, "n_encoder_layers": 1, "d_ff": 32, "n_modes": 3},
    "decoding_modes": ["direct", "rollout"],  # the previous transformers and the LSTM, for comparison
    "per_style": True,
    "train_lstm": True,
    "transformer": TINY_TRANSFORMER,
    "lstm": {"hidden_size": 8, "n_layers": 1, "step_embedding": 4},
    "train": {"max_epochs": 2, "batch_size": 64, "max_train_windows": None},
    "selection_horizons_s": [1.0, 3.0],
}


def parser():
    p = argparse.ArgumentParser(prog="mpcmerge")
    add_commands(p.add_subparsers(dest="group", required=True))
    return p


def run(argv):
    args = parser().parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    data = synthetic_folder(root / "data", n_events=10)
    cfg = root / "cfg.json"
    cfg.write_text(json.dumps(TINY_CONFIG))
    models = root / "models"
    assert (
        run(["predict", "train", "--data", str(data), "--out", str(models), "--config", str(cfg), "--quiet"])
        == 0
    )
    return root, data, models


def test_commands_module_imports_no_torch():
    code = "import sys, mpcmerge.prediction, mpcmerge.prediction.commands; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_train_writes_the_model_folder(trained, capsys):
    _, _, models = trained
    index = json.loads((models / "index.json").read_text())
    assert set(index["models"]) == {
        "transformer",
        "transformer_direct",
        "transformer_rollout",
        f"transformer_{index['selection']['best_decoding']}_normal",
        f"transformer_{index['selection']['best_decoding']}_aggressive",
        "lstm",
    }
    split = {k: set(v) for k, v in index["split"].items()}
    assert (
        not (split["train"] & split["test"])
        and not (split["val"] & split["test"])
        and not (split["train"] & split["val"])
    )
    assert len(split["test"]) == 2 and index["default"] in (*index["models"], "transformer_per_style")
    for info in index["models"].values():
        assert (models / info["file"]).is_file()
    from mpcmerge.prediction import load_default_predictor, load_models

    bundle = load_models(models)
    assert {"cv", "cv_hold_d", "ca", "no_motion", "transformer_per_style"} <= set(bundle.predictors)
    assert bundle.predictors["cv"].margins is not None and bundle.predictors["cv"].max_horizon_s == 30.0
    assert load_default_predictor(models).name == bundle.default.name


def test_evaluate_writes_metrics_and_figures(trained, capsys):
    root, data, models = trained
    out = root / "eval"
    assert (
        run(
            [
                "predict",
                "evaluate",
                "--data",
                str(data),
                "--model",
                str(models),
                "--out",
                str(out),
                "--bootstrap",
                "50",
                "--quiet",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "test vehicles" in printed and "transformer" in printed
    m = json.loads((out / "metrics.json").read_text())
    for key in ("horizons_s", "rmse_m", "ci95_m", "by_style", "table2_normalised_mse", "n_test_vehicles"):
        assert key in m
    assert m["n_test_vehicles"] == 2
    for name in ("transformer", "cv", "ca", "lstm", "no_motion", "oracle"):
        assert name in m["rmse_m"]
    assert set(m["rmse_m"]["transformer"]) == {"1.0", "2.0", "3.0"}
    assert "30.0" in m["rmse_m"]["cv"] and "30.0" not in m["rmse_m"]["transformer"]
    assert m["rmse_m"]["oracle"]["1.0"] == pytest.approx(0.0, abs=1e-6)
    lo, hi = m["ci95_m"]["cv"]["1.0"]
    assert lo <= m["rmse_m"]["cv"]["1.0"] <= hi
    assert set(m["by_style"]) == {"normal", "aggressive"}
    t2 = m["table2_normalised_mse"]
    assert (
        set(t2["ours"]["default"]["by_window"]) == {"1.0", "2.0"} and t2["paper"]["normal"]["6.67"] == 0.0314
    )
    assert "ratio_transformer_over_lstm" in m["horizon_claim"]
    for png in ("prediction_fig8.png", "prediction_rmse_horizon.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "metrics.md").read_text().startswith("# Trajectory prediction")
    # same seed, same metrics
    out2 = root / "eval2"
    run(
        [
            "predict",
            "evaluate",
            "--data",
            str(data),
            "--model",
            str(models),
            "--out",
            str(out2),
            "--bootstrap",
            "50",
            "--quiet",
            "--no-figures",
        ]
    )
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m2["rmse_m"] == m["rmse_m"] and m2["ci95_m"] == m["ci95_m"]


def test_errors_name_the_problem(trained, tmp_path):
    _, data, models = trained
    with pytest.raises(ModelFormatError, match=r"index\.json missing"):
        run(
            [
                "predict",
                "evaluate",
                "--data",
                str(data),
                "--model",
                str(tmp_path),
                "--out",
                str(tmp_path / "o"),
            ]
        )
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"windows": {"horizon": 3}}))
    with pytest.raises(ConfigError, match="unknown WindowConfig key"):
        run(["predict", "train", "--data", str(data), "--out", str(tmp_path / "m"), "--config", str(bad)])
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in models.iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    (broken / "lstm.pt").write_bytes(b"\x00" * 64)
    from mpcmerge.prediction import load_models

    with pytest.raises(ModelFormatError, match=r"lstm\.pt: not a readable"):
        load_models(broken)
    assert np.isfinite(1.0)
