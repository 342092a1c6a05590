"""``predict evaluate`` with the multimodal default: coverage, minADE/minFDE, misses, NLL, Brier."""

import json
import math

import numpy as np
import pytest

from mpcmerge.prediction.evaluation.metrics import (
    box_coverage,
    brier_by_tau,
    margin_sigma,
    mode_scores,
    summarise_scores,
)
from mpcmerge.prediction.margins import MarginTable
from tests.prediction import TINY_TRANSFORMER, TINY_WINDOWS, synthetic_folder

HORIZONS = ("1.0", "2.0", "3.0", "4.0", "5.0")


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from mpcmerge.prediction.config import InteractionConfig, PipelineConfig, TrainConfig, TransformerConfig
    from mpcmerge.prediction.evaluation.evaluate import evaluate_models
    from mpcmerge.prediction.training.pipeline import train_models
    from mpcmerge.prediction.windows import WindowConfig

    root = tmp_path_factory.mktemp("eval_mm")
    data = synthetic_folder(root / "data", n_events=10)
    cfg = PipelineConfig(
        split=(0.4, 0.2, 0.2, 0.2),
        windows=WindowConfig(**{**TINY_WINDOWS, "horizon_s": 5.0}),
        interaction=InteractionConfig(d_model=16, n_heads=2, n_encoder_layers=1, d_ff=32, n_modes=3),
        transformer=TransformerConfig(**TINY_TRANSFORMER),
        train=TrainConfig(max_epochs=1, batch_size=64, max_train_windows=None),
        decoding_modes=("direct",),
        selection_horizons_s=(1.0, 3.0),
    )
    models = root / "models"
    index = train_models(data, models, cfg)
    assert index["default"] == "transformer" and "transformer_direct" in index["models"]
    out = root / "eval"
    metrics = evaluate_models(data, models, out, n_bootstrap=20, figures=True)
    return out, metrics


def test_new_keys_are_written_with_values_in_range(evaluated):
    out, returned = evaluated
    m = json.loads((out / "metrics.json").read_text())
    assert m["rmse_m"] == json.loads(json.dumps(returned["rmse_m"]))
    assert m["default_transformer"] == "transformer" and "transformer_p_unknown" in m["rmse_m"]
    assert "train/val/cal/test" in m["protocol"]["split"] and "40/20/20/20" in m["protocol"]["split"]
    # coverage of the conformal box, both levels, nested boxes
    assert set(m["coverage"]) == {"0.9", "0.95"}
    for lv in ("0.9", "0.95"):
        assert set(m["coverage"][lv]) == set(HORIZONS)
        assert all(0.0 <= v <= 1.0 for v in m["coverage"][lv].values())
    assert all(m["coverage"]["0.95"][h] >= m["coverage"]["0.9"][h] for h in HORIZONS)
    # min over K modes: never above the most likely mode's error (mean |e| <= RMS)
    assert m["min_fde_m"]["K"] == 3 and m["min_ade_m"]["K"] == 3
    for h in HORIZONS:
        assert 0.0 <= m["min_fde_m"][h] <= m["rmse_top_mode_m"][h] + 1e-3
        assert m["min_ade_m"][h] >= 0.0 and 0.0 <= m["miss_rate_2m"][h] <= 1.0
        assert math.isfinite(m["nll"][h])
    # single-trajectory predictors are K = 1 and agree with the existing FDE/ADE
    for name in ("cv", "transformer_direct"):
        assert m["min_fde_by_predictor"][name]["K"] == 1
        for h in HORIZONS:
            assert m["min_fde_by_predictor"][name][h] == pytest.approx(
                m["detail"][name]["fde_m"][h], abs=2e-4
            )
            assert m["min_ade_by_predictor"][name][h] == pytest.approx(
                m["detail"][name]["ade_m"][h], abs=2e-4
            )
    assert m["min_fde_by_predictor"]["transformer"] == m["min_fde_m"]
    assert "30.0" in m["min_fde_by_predictor"]["cv"] and "30.0" not in m["min_fde_m"]
    assert {"cv", "transformer", "transformer_direct"} <= set(m["nll_by_predictor"])
    assert set(m["coverage_by_predictor"]["cv"]) == {"0.95"}
    assert all(0 <= v <= 1 for v in m["miss_rate_2m_by_predictor"]["cv"].values() if v is not None)
    # merge probability
    assert set(m["brier_merge"]) == {"1.0", "2.0", "3.0", "5.0"}
    mp = m["merge_probability"]
    for tau, b in m["brier_merge"].items():
        if mp["n_windows"][tau] == 0:
            assert b is None
            continue
        base = mp["base_rate"][tau]
        assert 0.0 <= b <= 1.0 and 0.0 <= base <= 1.0
        assert mp["brier_climatology"][tau] == pytest.approx(base * (1 - base), abs=2e-4)
        assert 0.0 <= mp["brier_uncalibrated"][tau] <= 1.0
    assert sum(mp["n_windows"].values()) > 0
    # per style
    for style in ("normal", "aggressive"):
        block = m["by_style"][style]
        assert set(block["coverage"]) == {"0.9", "0.95"}
        assert all(0 <= v <= 1 for v in block["coverage"]["0.95"].values())
        assert block["min_fde_m"]["K"] == 3 and "cv" in block["min_fde_by_predictor"]
    # targets at 5 s
    t = m["targets_5s"]
    r = t["min_fde_vs_cv"]
    assert r["limit"] == 0.5 and r["K"] == 3 and r["reference"] == t["cv_variant"]
    assert r["ratio"] == pytest.approx(r["min_fde_m"] / r["reference_fde_m"], rel=1e-3)
    assert r["met"] == (r["ratio"] <= 0.5)
    assert t["vs_previous_transformer"]["reference"] == "transformer_direct"
    assert t["vs_previous_transformer"]["limit"] == 0.8 and "vs_lstm" not in t
    assert "nll" in m["probabilistic_definitions"]


def test_report_and_reliability_figure(evaluated):
    out, m = evaluated
    png = out / "prediction_merge_reliability.png"
    assert str(png) in m["figures"] and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "metrics.md").read_text()
    for title in ("Coverage of the conformal box", "minADE", "minFDE", "Miss rate", "NLL", "Brier score"):
        assert title in md
    assert "minFDE transformer (K = 3) / FDE" in md


def test_mode_scores_on_hand_made_modes():
    # one window, two modes, two steps; the truth sits on mode 1
    truth = np.zeros((1, 2, 4))
    truth[0, :, 0] = [1.0, 2.0]
    modes = np.zeros((1, 2, 2, 4))
    modes[0, 0, :, 0] = [4.0, 5.0]  # 3 m off
    modes[0, 1, :, 0] = [1.0, 2.0]
    probs = np.array([[0.75, 0.25]])
    sigma = np.ones((2, 2))
    sc = mode_scores(
        modes, probs, truth, np.ones((1, 2), bool), step_s=1.0, horizons_s=(1.0, 2.0), sigma=sigma
    )
    out = summarise_scores(sc)
    assert out["min_fde_m"] == {"K": 2, "1.0": 0.0, "2.0": 0.0}
    assert out["min_ade_m"]["2.0"] == 0.0 and out["miss_rate_2m"]["2.0"] == 0.0
    assert out["rmse_top_mode_m"]["2.0"] == pytest.approx(3.0)  # the likelier mode is the wrong one
    lik = 0.75 * np.exp(-4.5) / (2 * np.pi) + 0.25 / (2 * np.pi)
    assert out["nll"]["1.0"] == pytest.approx(-np.log(lik), abs=1e-4)
    # K = 1 misses beyond 2 m
    one = mode_scores(
        modes[:, :1], np.ones((1, 1)), truth, np.ones((1, 2), bool), step_s=1.0, horizons_s=(2.0,)
    )
    assert summarise_scores(one)["miss_rate_2m"]["2.0"] == 1.0 and "nll" not in one.values


def test_box_coverage_uses_each_windows_style_and_brier():
    h = np.array([1.0])
    table = MarginTable(
        h,
        {"all": np.array([1.0]), "normal": np.array([0.5]), "aggressive": np.array([2.0])},
        {"all": np.array([1.0]), "normal": np.array([1.0]), "aggressive": np.array([1.0])},
        0.95,
    )
    err = np.zeros((3, 1, 4))
    err[:, 0, 0] = 0.8  # inside "all" and "aggressive", outside "normal"
    cov = box_coverage(err, np.ones((3, 1), bool), np.array([0, 1, -1]), table, step_s=1.0, horizons_s=(1.0,))
    np.testing.assert_array_equal(cov.values["covered"][:, 0], [0.0, 1.0, 1.0])
    assert margin_sigma(table, 1, 1.0)[0, 0] == pytest.approx(1.0 / 1.959964, rel=1e-5)
    p = np.array([[0.9], [0.2], [0.5]])
    y = np.array([[1.0], [0.0], [1.0]])
    b = brier_by_tau(p, y, np.array([[True], [True], [False]]), [1.0])
    assert b["brier"]["1.0"] == pytest.approx((0.01 + 0.04) / 2)
    assert (
        b["base_rate"]["1.0"] == 0.5 and b["brier_climatology"]["1.0"] == 0.25 and b["n_windows"]["1.0"] == 2
    )
