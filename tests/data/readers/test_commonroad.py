"""Tests of the CommonRoad reader on a small scenario written with commonroad-io (XML 2020a)."""

# commonroad-io is optional: it is imported inside the helpers, after pytest.importorskip

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpcmerge.data.readers.commonroad import read_commonroad
from mpcmerge.exceptions import DataFormatError
from mpcmerge.types import LaneRole

REPO = Path(__file__).resolve().parents[3]
N = 20
LANE_W = 3.5


def _rect(length: float, width: float) -> Any:
    try:  # commonroad-io >= 2026
        from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape

        return RectObstacleShape(width=width, length=length)
    except ImportError:  # commonroad-io 2023-2025
        from commonroad.geometry.shape import Rectangle

        return Rectangle(length=length, width=width)


def _write_scenario(path: Path, dt: float = 0.1) -> Path:
    """Mainline lanelet 1 (y 0..3.5) left of the on-ramp lanelet 2 (y -3.5..0), both along x.

    Obstacle 10 drives on the ramp and merges left into lanelet 1; obstacle 11 stays on lanelet 1.
    """
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.util import FileFormat
    from commonroad.planning.planning_problem import PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet, LaneletType
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, Tag
    from commonroad.scenario.state import InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory

    xs = np.array([0.0, 250.0, 500.0])

    def lanelet(lid: int, right_y: float, kind: Any, **adjacent: Any) -> Any:
        def line(y: float) -> np.ndarray:
            return np.column_stack([xs, np.full(3, y)])

        return Lanelet(
            line(right_y + LANE_W),
            line(right_y + LANE_W / 2),
            line(right_y),
            lid,
            lanelet_type={kind},
            **adjacent,
        )

    scenario = Scenario(dt=dt)
    scenario.add_objects(
        [
            lanelet(
                1, 0.0, LaneletType.MAIN_CARRIAGE_WAY, adjacent_right=2, adjacent_right_same_direction=True
            ),
            lanelet(2, -LANE_W, LaneletType.ACCESS_RAMP, adjacent_left=1, adjacent_left_same_direction=True),
        ]
    )
    shape = _rect(4.5, 1.8)

    def obstacle(oid: int, x0: float, y0: float, speed: float, vy: float) -> Any:
        theta = float(np.arctan2(vy, speed))
        v = float(np.hypot(speed, vy))
        init = InitialState(
            time_step=0,
            position=np.array([x0, y0]),
            orientation=theta,
            velocity=v,
            acceleration=0.5,
            yaw_rate=0.0,
            slip_angle=0.0,
        )
        states = [
            KSState(
                time_step=k,
                position=np.array([x0 + speed * dt * k, y0 + vy * dt * k]),
                steering_angle=0.0,
                velocity=v,
                orientation=theta,
            )
            for k in range(1, N)
        ]
        return DynamicObstacle(
            oid, ObstacleType.CAR, shape, init, TrajectoryPrediction(Trajectory(1, states), shape)
        )

    lateral = LANE_W / ((N - 1) * dt)  # from the ramp centre to the mainline centre in the track
    scenario.add_objects(
        [obstacle(10, 20.0, -LANE_W / 2, 20.0, lateral), obstacle(11, 60.0, LANE_W / 2, 25.0, 0.0)]
    )
    writer = CommonRoadFileWriter(
        scenario,
        PlanningProblemSet(),
        author="mpcmerge tests",
        affiliation="mpcmerge",
        source="handcrafted",
        tags={Tag.HIGHWAY},
        file_format=FileFormat.XML,
    )
    writer.write_to_file(str(path), OverwriteExistingFile.ALWAYS)
    return path


def test_read_commonroad_scenario(tmp_path: Path) -> None:
    pytest.importorskip("commonroad")
    path = _write_scenario(tmp_path / "ZAM_Merge-1_1_T-1.xml")
    assert 'commonRoadVersion="2020a"' in path.read_text()
    df = read_commonroad(path)
    assert sorted(df["vehicle_id"].unique()) == [10, 11]
    v10 = df.query("vehicle_id == 10")
    assert v10["t_s"].to_numpy() == pytest.approx(np.arange(N) * 0.1)
    assert (np.diff(v10["s_m"].to_numpy()) > 0).all()
    assert v10["vs_mps"].to_numpy() == pytest.approx(np.full(N, 20.0), abs=1e-3)
    assert (v10["vd_mps"] > 0).all()
    assert (np.diff(v10["d_m"].to_numpy()) > 0).all(), "a left lane change increases d"
    assert list(v10["lane"].iloc[[0, -1]]) == [2, 1]
    assert list(v10["lane_role"].iloc[[0, -1]]) == ["ramp", "mainline"]  # from the laneletType
    assert v10["a_mps2"].iloc[0] == pytest.approx(0.5)
    assert v10["length_m"].iloc[0] == pytest.approx(4.5)
    assert v10["width_m"].iloc[0] == pytest.approx(1.8)
    assert set(df["leader_id"]) == {-1}


def test_read_commonroad_reference_lanelets_and_roles(tmp_path: Path) -> None:
    pytest.importorskip("commonroad")
    path = _write_scenario(tmp_path / "scenario.xml", dt=0.04)
    df = read_commonroad(path, lanelet_roles={2: LaneRole.ACCELERATION}, reference_lanelets=[2])
    v10 = df.query("vehicle_id == 10")
    assert np.diff(v10["t_s"].to_numpy()) == pytest.approx(np.full(N - 1, 0.04))
    assert v10["d_m"].iloc[0] == pytest.approx(0.0, abs=1e-6)  # starts on the ramp centre line
    assert v10["d_m"].iloc[-1] == pytest.approx(LANE_W, abs=1e-3)
    assert v10["s_m"].iloc[0] == pytest.approx(20.0)
    assert v10["lane_role"].iloc[0] == "acceleration"
    with pytest.raises(DataFormatError, match=r"scenario\.xml: reference lanelet 7"):
        read_commonroad(path, reference_lanelets=[7])


def test_read_commonroad_bad_file(tmp_path: Path) -> None:
    pytest.importorskip("commonroad")
    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad")
    with pytest.raises(DataFormatError, match=r"bad\.xml: not a readable CommonRoad XML scenario"):
        read_commonroad(bad)
    with pytest.raises(FileNotFoundError):
        read_commonroad(tmp_path / "missing.xml")


def test_missing_commonroad_gives_install_hint(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "commonroad.common.file_reader", None)  # makes the import fail
    with pytest.raises(ImportError, match=r"pip install 'mpcmerge\[commonroad\]'"):
        read_commonroad(tmp_path / "any.xml")


def test_importing_the_readers_does_not_import_commonroad(monkeypatch: pytest.MonkeyPatch) -> None:
    # with commonroad unimportable, fresh copies of the package and of the reader module still load
    monkeypatch.setitem(sys.modules, "commonroad", None)
    readers_dir = REPO / "mpcmerge" / "data" / "readers"
    for name, file in (("_fresh_readers", "__init__.py"), ("_fresh_commonroad_reader", "commonroad.py")):
        spec = importlib.util.spec_from_file_location(name, readers_dir / file)
        assert spec is not None
        assert spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, name, module)  # dataclasses look their module up
        spec.loader.exec_module(module)
        assert "read_commonroad" in dir(module)


# -- a merge found with no option: the US-101 topology ------------------------------------------------

SEG = 200.0  # length of each of the three road sections [m]


def _write_us101_like(
    path: Path,
    dt: float = 0.1,
    *,
    ids: dict[int, int] | None = None,
    first_step: int = 0,
    follower_x0: float = 10.0,
    obstacle_offset: int = 0,
    planning_problem: bool = False,
    rotate: bool = False,
) -> Path:
    """A five-lane mainline in three sections (lanelets 11-15, 21-25, 31-35; 11 rightmost), an
    on-ramp (41, no neighbour) feeding an auxiliary lane (26, right of 21) that leaves by an off-ramp
    (42). Every lanelet's type is `unknown`. Obstacle 110 comes down the ramp, settles in the
    auxiliary lane and changes left into lanelet 21; 111 drives in the middle lane; 112 follows in
    the rightmost lane, starting at ``follower_x0``.

    ``ids`` renumbers lanelets (another numbering of the same road); ``first_step`` writes the
    obstacles from that time step on, renumbered from 0 (a later window of the same recording);
    ``obstacle_offset`` is added to the obstacle ids (another recording); ``planning_problem`` adds
    one (a planning-problem variant of the file); ``rotate`` turns the scene by 180 degrees (the road
    runs to -x)."""
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.util import FileFormat
    from commonroad.planning.planning_problem import PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet, LaneletType
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, Tag
    from commonroad.scenario.state import InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory

    w = LANE_W
    ids = ids or {}
    turn = -1.0 if rotate else 1.0

    def strip(lid: int, x0: float, y_right0: float, y_right1: float, **links: Any) -> Any:
        x = np.array([x0, x0 + SEG / 2, x0 + SEG])
        yr = np.linspace(y_right0, y_right1, 3)
        for key in ("predecessor", "successor"):
            if key in links:
                links[key] = [ids.get(k, k) for k in links[key]]
        for key in ("adjacent_left", "adjacent_right"):
            if key in links:
                links[key] = ids.get(links[key], links[key])
        return Lanelet(
            turn * np.column_stack([x, yr + w]),
            turn * np.column_stack([x, yr + w / 2]),
            turn * np.column_stack([x, yr]),
            ids.get(lid, lid),
            lanelet_type={LaneletType.UNKNOWN},
            **links,
        )

    lanelets = []
    for sec in range(3):
        for k in range(1, 6):
            lid = 10 * (sec + 1) + k
            links: dict[str, Any] = {}
            if sec > 0:
                links["predecessor"] = [lid - 10]
            if sec < 2:
                links["successor"] = [lid + 10]
            if k < 5:
                links.update(adjacent_left=lid + 1, adjacent_left_same_direction=True)
            if k > 1:
                links.update(adjacent_right=lid - 1, adjacent_right_same_direction=True)
            elif sec == 1:
                links.update(adjacent_right=26, adjacent_right_same_direction=True)
            lanelets.append(strip(lid, SEG * sec, (k - 1) * w, (k - 1) * w, **links))
    lanelets.append(
        strip(
            26,
            SEG,
            -w,
            -w,
            predecessor=[41],
            successor=[42],
            adjacent_left=21,
            adjacent_left_same_direction=True,
        )
    )
    lanelets.append(strip(41, 0.0, -4 * w, -w, successor=[26]))
    lanelets.append(strip(42, 2 * SEG, -w, -4 * w, predecessor=[26]))
    scenario = Scenario(dt=dt)
    scenario.add_objects(lanelets)
    shape = _rect(4.5, 1.8)
    n = 150
    t = dt * np.arange(n)

    def path_of(oid: int) -> tuple[np.ndarray, np.ndarray]:
        if oid == 110:  # down the ramp's centre, 3 s in the auxiliary lane, a 3 s change into 21
            x = 50.0 + 20.0 * t
            y = np.where(x < SEG, -3.5 * w + 3.0 * w * x / SEG, -0.5 * w)
            u = np.clip((x - 260.0) / 60.0, 0.0, 1.0)
            return x, y + w * (10 * u**3 - 15 * u**4 + 6 * u**5)
        if oid == 111:
            return 25.0 * t, np.full(n, 2.5 * w)
        return follower_x0 + 20.0 * t, np.full(n, 0.5 * w)

    obstacles = []
    for oid in (110, 111, 112):
        x, y = path_of(oid)
        x, y = turn * x, turn * y
        vx, vy = np.gradient(x, t), np.gradient(y, t)
        theta, v = np.arctan2(vy, vx), np.hypot(vx, vy)
        k0 = first_step
        init = InitialState(
            time_step=0, position=np.array([x[k0], y[k0]]), orientation=float(theta[k0]),
            velocity=float(v[k0]), acceleration=0.0, yaw_rate=0.0, slip_angle=0.0,
        )  # fmt: skip
        states = [
            KSState(
                time_step=k - k0,
                position=np.array([x[k], y[k]]),
                steering_angle=0.0,
                velocity=float(v[k]),
                orientation=float(theta[k]),
            )
            for k in range(k0 + 1, n)
        ]
        obstacles.append(
            DynamicObstacle(
                oid + obstacle_offset,
                ObstacleType.CAR,
                shape,
                init,
                TrajectoryPrediction(Trajectory(1, states), shape),
            )
        )
    scenario.add_objects(obstacles)
    problems = PlanningProblemSet()
    if planning_problem:
        from commonroad.common.util import Interval
        from commonroad.planning.goal import GoalRegion
        from commonroad.planning.planning_problem import PlanningProblem
        from commonroad.scenario.state import CustomState

        start = InitialState(
            time_step=0, position=turn * np.array([5.0, 1.5 * w]), orientation=0.0, velocity=20.0,
            acceleration=0.0, yaw_rate=0.0, slip_angle=0.0,
        )  # fmt: skip
        goal = CustomState(time_step=Interval(50, 100 + first_step))
        problems.add_planning_problem(PlanningProblem(900 + first_step, start, GoalRegion([goal])))
    CommonRoadFileWriter(
        scenario, problems, author="mpcmerge tests", affiliation="mpcmerge", source="handcrafted",
        tags={Tag.HIGHWAY}, file_format=FileFormat.XML,
    ).write_to_file(str(path), OverwriteExistingFile.ALWAYS)  # fmt: skip
    return path


def test_roles_and_reference_are_found_in_the_lanelet_network(tmp_path: Path) -> None:
    pytest.importorskip("commonroad")
    from mpcmerge.data.events import extract_events
    from mpcmerge.data.readers.commonroad import read_commonroad_with_layout

    path = _write_us101_like(tmp_path / "USA_US101-1_1_T-1.xml")
    tracks, layouts = read_commonroad_with_layout(path)
    layout = layouts[str(path)]
    assert layout.reference == (11, 21, 31)
    roles = {k: r.value for k, r in layout.roles.items()}
    assert roles[26] == "acceleration" and roles[41] == "ramp" and roles[42] == "ramp"
    assert {roles[10 * s + k] for s in (1, 2, 3) for k in range(1, 6)} == {"mainline"}
    assert "acceleration" in layout.describe() and "11 -> 21 -> 31" in layout.describe()
    v10 = tracks.query("vehicle_id == 110")
    assert set(v10["lane_role"]) == {"ramp", "acceleration", "mainline"}
    assert v10["d_m"].iloc[-1] == pytest.approx(0.0, abs=0.05)  # ends on the reference: lanelet 21's centre
    events = extract_events(tracks)  # no option at all
    assert list(events["vehicle_id"]) == [110]
    (ev,) = events.to_dict(orient="records")
    # the boundary is estimated between the two samples of the lane change (0.1 s, ~0.2 m apart)
    # lanelets 11 -> 21 -> 31 are one lane, named by its first lanelet
    assert ev["target_lane"] == 11 and ev["boundary_d_m"] == pytest.approx(-LANE_W / 2, abs=0.15)
    assert ev["t_LCP_s"] == pytest.approx((290.0 - 50.0) / 20.0, abs=0.1)  # halfway through the change


def test_overrides_and_a_folder_of_scenarios(tmp_path: Path) -> None:
    pytest.importorskip("commonroad")
    from mpcmerge.data.readers.commonroad import FOLDER_ID_STRIDE, read_commonroad_with_layout

    folder = tmp_path / "scenarios"
    folder.mkdir()
    _write_us101_like(folder / "a.xml")
    _write_us101_like(folder / "b.xml", obstacle_offset=1000)  # other obstacles: another recording
    tracks, layouts = read_commonroad_with_layout(folder, lanelet_roles={26: LaneRole.MAINLINE})
    assert len(layouts) == 2 and all(lay.roles[26] is LaneRole.MAINLINE for lay in layouts.values())
    ids = [110, 111, 112]
    assert sorted(tracks["vehicle_id"].unique()) == ids + [FOLDER_ID_STRIDE + 1000 + k for k in ids]
    first = tracks.query("vehicle_id == 110")["t_s"]
    second = tracks.query(f"vehicle_id == {FOLDER_ID_STRIDE + 1110}")["t_s"]
    assert second.min() > first.max() + 59.0  # end to end in time: no vehicle neighbours another file's
    x_axis, _ = read_commonroad_with_layout(folder / "a.xml", reference_lanelets=[])
    assert x_axis.query("vehicle_id == 111")["d_m"].iloc[0] == pytest.approx(2.5 * LANE_W)
    with pytest.raises(FileNotFoundError, match="no CommonRoad scenario"):
        read_commonroad_with_layout(tmp_path)


def test_data_read_finds_the_merge_with_no_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("commonroad")
    from mpcmerge.cli import main

    path = _write_us101_like(tmp_path / "USA_US101-1_1_T-1.xml")
    out = tmp_path / "data"
    assert main(["data", "read", "--format", "commonroad", "--out", str(out), str(path)]) == 0
    printed = capsys.readouterr().out
    assert "acceleration lanelets 26" in printed and "11 -> 21 -> 31" in printed
    assert "road: lane 11 mainline 0-600 m;" in printed and "lane 41 acceleration 0-400 m -> 11;" in printed
    assert "merge events       1" in printed
    bad = ["data", "read", "--format", "commonroad", "--out", str(out), "--lanelet-roles", "26=lane", "--"]
    bad.append(str(path))
    assert main(bad) == 2
    assert "expected ID=ROLE" in capsys.readouterr().err
    given = ["--lanelet-roles", "26=mainline", "--reference-lanelets", "21"]
    assert (
        main(
            ["data", "read", "--format", "commonroad", "--out", str(tmp_path / "d2"), *given, "--", str(path)]
        )
        == 0
    )
    assert "merge events       0" in capsys.readouterr().out  # the override: no acceleration lane, no merge
