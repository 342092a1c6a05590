"""The road in the closed loops: recorded traffic with a data folder's road, lane_cv, IDM."""

import numpy as np
import pytest

from mpcmerge.data.dataset import build_from_tracks, load_dataset
from mpcmerge.data.events import EventConfig
from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.registry import make_planner
from mpcmerge.prediction.registry import make_predictor
from mpcmerge.road import Lane, Road
from mpcmerge.sim.closed_loop import make_scenario, run_episode
from mpcmerge.sim.evaluate import run_grid
from mpcmerge.sim.traffic import TrafficIndex, recorded_traffic
from mpcmerge.types import LaneRole
from tests.data.synthetic import LANE_W
from tests.sim.test_traffic import _scene_tracks


def _road():
    lanes = [Lane(0, LaneRole.ACCELERATION, [0.0, 400.0], [-LANE_W] * 2, [0.0] * 2, 33.0, merges_into=1)]
    lanes += [
        Lane(k, LaneRole.MAINLINE, [0.0, 3000.0], [(k - 1) * LANE_W] * 2, [k * LANE_W] * 2, 33.0)
        for k in (1, 2)
    ]
    return Road(tuple(lanes), source="synthetic")


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    base = tmp_path_factory.mktemp("roadloops")
    out = {}
    for name, road in (("band", None), ("road", _road())):
        out[name] = base / name
        build_from_tracks(
            _scene_tracks(),
            out[name],
            source="synthetic",
            source_key="traffic",
            event_cfg=EventConfig(boundary_d_m=0.0),
            road=road,
        )
    return out


def _episode(folder, planner="rule", predictor=None):
    ds = load_dataset(folder)
    (event,) = ds.merge_events()
    track = ds.tracks[ds.tracks["vehicle_id"] == 1].reset_index(drop=True)
    scenario = make_scenario(event, track)
    n = int(np.floor((scenario.t1_s - scenario.t0_s) / 0.1 + 1e-9)) + 1
    index = TrafficIndex.from_tracks(ds.tracks, ds.events, ds.road)
    times = scenario.t0_s + 0.1 * np.arange(n)
    traffic = recorded_traffic(index, event, times, ego_s0_m=scenario.ego0.s_m, ego_length_m=4.6)
    return run_episode(scenario, make_planner(planner), predictor, None, traffic), traffic


def test_the_folder_keeps_its_road_and_the_loop_gives_it_to_the_planner(folders):
    assert load_dataset(folders["band"]).road is None
    road = load_dataset(folders["road"]).road
    assert road is not None and road.to_dict() == _road().to_dict()
    _, traffic = _episode(folders["road"])
    assert traffic.road is not None and traffic.ego_lane_id == 1


def test_with_the_road_a_merging_body_is_in_the_lane_before_its_centre_crosses(folders):
    """The merging HDV (width from the tracks) counts as in the ADS's lane from the first step its
    body reaches 0.1 m over the boundary, not from its centre's crossing (the band's rule)."""
    band, _ = _episode(folders["band"])
    road, traffic = _episode(folders["road"])
    first_band = int(np.argmax(band.series["in_lane"].to_numpy()))
    first_road = int(np.argmax(road.series["in_lane"].to_numpy()))
    d = road.series["d_hdv_m"].to_numpy()
    assert band.series["in_lane"].any() and first_road < first_band
    assert d[first_band] >= 0.0 > d[first_road]  # the body first, the centre later
    half_width = 0.5 * float(traffic.width_m[0])
    assert d[first_road] + half_width > 0.1 >= d[first_road - 1] + half_width


def test_lane_cv_needs_the_road_and_runs_in_the_loop(folders):
    with pytest.raises(ConfigError, match="lane_cv predictor needs the site's road"):
        make_predictor("lane_cv")
    road = load_dataset(folders["road"]).road
    ep, _ = _episode(folders["road"], "mpc", make_predictor("lane_cv", road=road))
    assert ep.metrics["fallbacks"] == 0 and "unwarranted_hard_braking" in ep.metrics


def test_the_grid_runs_idm_and_lane_cv_and_reports_unwarranted_braking(folders):
    ds = load_dataset(folders["road"])
    rows = run_grid(ds, planners=("idm", "mpc"), predictors=("none", "lane_cv"), traffic="recorded")
    assert set(rows["planner"]) == {"idm", "mpc"} and set(rows["predictor"]) == {"none", "lane_cv"}
    assert {"hard_braking", "unwarranted_hard_braking", "unwarranted_hard_braking_at"} <= set(rows.columns)
    from mpcmerge.sim.summary import summarise

    runs = summarise(rows)["runs"]
    entry = runs[0]["unwarranted_hard_braking"]
    assert set(entry) == {"count", "per_100_encounters", "hard_braking", "episodes"}
    with pytest.raises(ConfigError, match="lane_cv predictor needs the site's road"):
        run_grid(load_dataset(folders["band"]), planners=("mpc",), predictors=("lane_cv",))
