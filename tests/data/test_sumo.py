import subprocess

import numpy as np
import pandas as pd
import pytest
import sumolib

from mpcmerge.data.dataset import load_dataset
from mpcmerge.data.schema import validate_tracks
from mpcmerge.data.sumo.fcd import read_sumo_fcd
from mpcmerge.data.sumo.runner import simulate
from mpcmerge.data.sumo.scenario import ScenarioConfig, build_network, sumo_binary, write_routes
from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import Population
from tests.data.conftest import SHORT


def test_network_geometry(tmp_path):
    cfg = ScenarioConfig(lane_width_m=3.5, accel_lane_length_m=250.0)
    net = sumolib.net.readNet(str(build_network(cfg, tmp_path)))
    accel = net.getEdge("accel")
    assert accel.getLaneNumber() == 4
    # through lanes keep their y on every edge; the acceleration lane lies right of lane 1
    for edge in ("main_in", "accel", "main_out"):
        e = net.getEdge(edge)
        offset = 1 if edge == "accel" else 0
        for k in range(3):
            ys = {round(y, 6) for _, y in e.getLane(k + offset).getShape()}
            assert ys == {-1.75 - 3.5 * (2 - k)}
    assert {round(y, 6) for _, y in accel.getLane(0).getShape()} == {cfg.boundary_y_m - 1.75}
    # the acceleration lane has no outgoing connection: every ramp vehicle must change lane
    assert accel.getLane(0).getOutgoing() == []
    x0, x1 = accel.getLane(0).getShape()[0][0], accel.getLane(0).getShape()[-1][0]
    assert 230.0 < x1 - x0 <= 250.0  # junction shapes take a few metres


def test_routes_are_seeded_and_carry_populations(tmp_path):
    cfg = ScenarioConfig(minutes=5.0, seed=3)
    a = write_routes(cfg, tmp_path / "a.rou.xml")
    b = write_routes(cfg, tmp_path / "b.rou.xml")
    assert a == b and (tmp_path / "a.rou.xml").read_bytes() == (tmp_path / "b.rou.xml").read_bytes()
    c = write_routes(ScenarioConfig(minutes=5.0, seed=4), tmp_path / "c.rou.xml")
    assert (tmp_path / "c.rou.xml").read_bytes() != (tmp_path / "a.rou.xml").read_bytes()
    n_agg = sum(p is Population.AGGRESSIVE for p in c.values())
    assert 0.35 < n_agg / len(c) < 0.65
    # demand: 3000 + 800 veh/h over 5 minutes, Poisson
    assert abs(len(a) - (3000 + 800) / 12) < 4 * np.sqrt(3800 / 12)


def test_short_simulation_tracks(short_dataset):
    folder, summary = short_dataset
    ds = load_dataset(folder)
    tr = ds.tracks
    assert summary["sim_dt_s"] == pytest.approx(0.033)
    assert summary["dt_s"] == pytest.approx(0.033)
    assert set(tr["population"]) == {"normal", "aggressive"}
    assert set(tr["lane_role"]) == {"mainline", "acceleration", "ramp"}
    # lateral motion is continuous inside the straight section (sublane model, global y)
    straight = tr[tr["s_m"] > SHORT.merge_x_m - 50]
    jumps = straight.groupby("vehicle_id")["d_m"].diff().abs().max()
    assert jumps <= 0.3
    # speeds stay within the speed limit times the largest speed factor
    assert tr["v_mps"].max() <= SHORT.mainline_speed_mps * 1.3 + 1e-6
    assert summary["n_events"] >= 1
    ev = ds.events
    assert (ev["t_A_s"] < ev["t_LCP_s"]).all() and (ev["t_LCP_s"] < ev["t_B_s"]).all()
    assert (ev["LCD_s"] > 1.0).all() and (ev["LCD_s"] < 15.0).all()


def test_cli_sumo_with_fcd_output_equals_libsumo(tmp_path):
    cfg = ScenarioConfig(minutes=1.0, seed=11)
    lib = simulate(cfg, tmp_path / "lib").tracks
    work = tmp_path / "cli"
    net = build_network(cfg, work)
    pops = write_routes(cfg, work / "merge.rou.xml")
    fcd = work / "fcd.xml"
    subprocess.run(
        [
            sumo_binary("sumo"), "-n", str(net), "-r", str(work / "merge.rou.xml"),
            "--step-length", "0.033", "--lateral-resolution", "0.7", "--seed", "11", "--end", "60",
            "--time-to-teleport", "120", "--collision.action", "remove", "--collision.check-junctions",
            "true",
            "--no-step-log", "true", "--no-warnings", "true", "--precision", "6",
            "--fcd-output", str(fcd), "--fcd-output.attributes", "x,y,angle,speed,lane,acceleration,speedLat",
        ],
        check=True,
        capture_output=True,
    )  # fmt: skip
    cli = read_sumo_fcd(fcd, cfg, routes=work / "merge.rou.xml")
    assert set(cli["population"]) == {p.value for p in pops.values()}
    assert len(cli) == len(lib)
    for col in ("vehicle_id", "lane", "lane_role", "population"):
        assert (cli[col].to_numpy() == lib[col].to_numpy()).all()
    for col in ("t_s", "s_m", "d_m", "v_mps", "a_mps2", "vd_mps"):
        np.testing.assert_allclose(cli[col], lib[col], atol=2e-5)


def test_fcd_reader_errors(tmp_path):
    p = tmp_path / "x.xml"
    p.write_text("<fcd-export></fcd-export>")
    with pytest.raises(DataFormatError, match="holds no vehicle states"):
        read_sumo_fcd(p)
    p.write_text('<fcd-export><timestep time="0.0"><vehicle id="1" x="0" y="0"/></timestep></fcd-export>')
    with pytest.raises(DataFormatError, match="lacks the attribute 'angle'"):
        read_sumo_fcd(p)
    p.write_text("<fcd-export><timestep")
    with pytest.raises(DataFormatError, match="not valid XML"):
        read_sumo_fcd(p)
    p.write_text(
        '<fcd-export><timestep time="0.0"><vehicle id="1" x="0" y="0" angle="90" speed="1" lane="zzz_0"/>'
        "</timestep></fcd-export>"
    )
    with pytest.raises(DataFormatError, match=r"column 'lane'.*zzz_0"):
        read_sumo_fcd(p)


def test_fcd_reader_defaults_missing_attributes(tmp_path):
    # no acceleration, speedLat, length: derived from the data, default dimensions
    rows = []
    for i in range(10):
        t = i * 0.1
        rows.append(
            f'<timestep time="{t:.1f}"><vehicle id="5" x="{100 + 20 * t + 2.3}" y="-1.75" angle="90" '
            f'speed="{20 + 1.0 * t}" lane="main_in_2"/></timestep>'
        )
    p = tmp_path / "f.xml"
    p.write_text("<fcd-export>" + "".join(rows) + "</fcd-export>")
    tr = validate_tracks(read_sumo_fcd(p))
    np.testing.assert_allclose(tr["a_mps2"], 1.0, atol=1e-9)
    np.testing.assert_allclose(tr["s_m"], 100 + 20 * tr["t_s"], atol=1e-9)  # centre = front - 4.6/2
    assert (tr["lane"] == 3).all()
    np.testing.assert_allclose(tr["d_m"], 8.75)
    assert (tr["population"] == "").all()


def _frames_equal(a: pd.DataFrame, b: pd.DataFrame) -> None:
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True))


def test_the_networks_road_matches_the_scenario(tmp_path):
    """The road of the default network (sumolib): three main lanes, the ramp and acceleration lane
    as lane 0, which converges, ends at the acceleration lane's end and merges into lane 1."""
    from mpcmerge.data.sumo.road import road_from_net
    from mpcmerge.data.sumo.runner import lane_table
    from mpcmerge.types import LaneRole

    cfg = ScenarioConfig()
    road = road_from_net(build_network(cfg, tmp_path), lane_table(cfg), origin_y_m=cfg.boundary_y_m)
    w = cfg.lane_width_m
    assert road.lane_ids == [0, 1, 2, 3]
    assert [road.lane(k).role for k in range(4)] == [LaneRole.ACCELERATION] + [LaneRole.MAINLINE] * 3
    for k in (1, 2, 3):
        lane = road.lane(k)
        assert lane.start_s == 0.0 and lane.end_s == pytest.approx(
            cfg.accel_end_x_m + cfg.downstream_length_m
        )
        np.testing.assert_allclose(lane.right_d, (k - 1) * w, atol=1e-6)
        np.testing.assert_allclose(lane.left_d, k * w, atol=1e-6)
        assert lane.merges_into is None and lane.speed_limit_mps == pytest.approx(cfg.mainline_speed_mps)
    acc = road.lane(0)
    assert acc.merges_into == 1 and acc.end_s == pytest.approx(cfg.accel_end_x_m - 4.0, abs=4.0)
    assert road.merge_point(0) == (acc.end_s, 1)
    assert road.centre_d(0, cfg.merge_x_m + 10.0) == pytest.approx(-w / 2, abs=1e-6)  # parallel part
    start = cfg.merge_x_m - cfg.ramp_length_m + 1.0
    assert road.centre_d(0, start) < -cfg.ramp_offset_m  # the ramp starts far to the right
    assert road.lane_at(cfg.merge_x_m + 50.0, -1.0) == 0 and road.lane_at(cfg.merge_x_m + 50.0, 1.0) == 1


def test_a_bad_network_is_a_data_format_error_naming_the_file(tmp_path):
    from mpcmerge.data.sumo.road import road_from_net
    from mpcmerge.data.sumo.runner import lane_table

    cfg = ScenarioConfig()
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='x'><lane id='x_0' shape='0,0 1,1'")
    with pytest.raises(DataFormatError, match=r"bad\.net\.xml: not a readable SUMO network"):
        road_from_net(bad, lane_table(cfg), origin_y_m=0.0)
    with pytest.raises(DataFormatError, match=r"missing\.net\.xml: no such SUMO network file"):
        road_from_net(tmp_path / "missing.net.xml", lane_table(cfg), origin_y_m=0.0)
    net = build_network(cfg, tmp_path / "net")
    with pytest.raises(
        DataFormatError, match=r"merge\.net\.xml: <lane id='accel_0'> is not in the site's lane table"
    ):
        road_from_net(net, {k: v for k, v in lane_table(cfg).items() if k != "accel_0"}, origin_y_m=0.0)


def test_a_simulated_folder_holds_its_road(short_dataset):
    folder, summary = short_dataset
    ds = load_dataset(folder)
    assert ds.road is not None and ds.road.lane_ids == [0, 1, 2, 3]
    assert summary["road"]["lanes"] == [0, 1, 2, 3]
    # every track row of a main lane lies on its road lane
    rows = ds.tracks[(ds.tracks["lane_role"] == "mainline")].sample(200, random_state=0)
    got = [ds.road.lane_at(s, d) for s, d in zip(rows["s_m"], rows["d_m"], strict=True)]
    assert (np.array(got) == rows["lane"].to_numpy()).mean() > 0.95


def test_the_taper_network_and_its_road(tmp_path):
    """The taper network: 33 m/s, a straight ramp that joins at an angle, a 100 m parallel
    acceleration lane and a taper in which lane 0 narrows from 3.5 to 2 m before it ends (its
    centre moves 0.75 m left); the lane table names every lane netconvert made, internal ones too."""
    from mpcmerge.data.sumo.road import road_from_net
    from mpcmerge.data.sumo.runner import lane_table
    from mpcmerge.types import LaneRole

    cfg = ScenarioConfig.preset("taper")
    assert cfg.mainline_speed_mps == 33.0 and cfg.network == "taper"
    assert ScenarioConfig.preset("default").to_dict() == ScenarioConfig().to_dict()
    assert "network" not in ScenarioConfig().to_dict()  # the default's cache key as before
    net_path = build_network(cfg, tmp_path)
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    table = lane_table(cfg)
    ids = {ln.getID() for e in net.getEdges(withInternal=True) for ln in e.getLanes()}
    assert ids <= set(table), sorted(ids - set(table))
    assert net.getEdge("taper4").getLane(0).getOutgoing() == []
    assert net.getEdge("taper4").getLane(0).getWidth() == pytest.approx(2.0)
    road = road_from_net(net_path, table, origin_y_m=cfg.boundary_y_m)
    w = cfg.lane_width_m
    acc = road.lane(0)
    assert acc.role is LaneRole.ACCELERATION and acc.merges_into == 1
    assert acc.end_s == pytest.approx(cfg.merge_end_x_m, abs=10.0)
    parallel = road.centre_d(0, cfg.merge_x_m + 50.0)
    assert parallel == pytest.approx(-w / 2, abs=1e-6)
    assert road.centre_d(0, acc.end_s - 1.0) == pytest.approx(parallel + 0.75, abs=0.05)  # it narrowed
    assert road.lane(0).left(acc.end_s - 1.0) == pytest.approx(0.0, abs=1e-6)  # on the main road's edge
    # the ramp before the acceleration lane joins at an angle: its centre moves all along
    x_ramp = np.linspace(cfg.merge_x_m - cfg.ramp_length_m + 20.0, cfg.merge_x_m - 20.0, 5)
    assert np.all(np.diff([road.centre_d(0, x) for x in x_ramp]) > 1.0)
    assert road.lane(1).speed_limit_mps == pytest.approx(33.0)
    with pytest.raises(Exception, match="unknown network 'ring'"):
        ScenarioConfig.preset("ring")
