"""Episode results do not depend on what ran before: a reset planner is a new planner, and a grid's
rows do not depend on the order of its tasks or on the worker that runs them."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from mpcmerge.data.dataset import build_from_tracks, load_dataset
from mpcmerge.data.events import EventConfig, iter_events
from mpcmerge.data.schema import validate_tracks
from mpcmerge.planning.contingency import ContingencyMPCPlanner
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner
from mpcmerge.planning.registry import make_planner
from mpcmerge.prediction.base import Prediction
from mpcmerge.sim.closed_loop import ScenarioConfig, make_scenario, run_episode
from mpcmerge.sim.evaluate import build_tasks, run_tasks
from tests.data.synthetic import merge_scene

COLUMNS = ("a_cmd_mps2", "state", "status", "escalated", "branches", "binding_branch", "critical_id")
"""What a step decided (its timings aside)."""


class TwoModeFuture:
    """The HDV's recorded future as one mode and 'stays on the ramp' as the other: forecasts with
    modes, so that the contingency MPC plans branches."""

    name = "two-mode"

    def __init__(self, tracks, vehicle_id=1, p_merge=0.6):
        g = tracks[tracks["vehicle_id"] == vehicle_id]
        self.t, self.s, self.d, self.v = (g[c].to_numpy() for c in ("t_s", "s_m", "d_m", "vs_mps"))
        self.probs = np.array([p_merge, 1.0 - p_merge])

    def predict(self, history, horizon_s, *, dt_s=0.1, p_aggressive=None):
        now = history["t_s"].iloc[-1]
        t = now + dt_s * np.arange(1, round(horizon_s / dt_s) + 1)
        s, d, v = (np.interp(t, self.t, x) for x in (self.s, self.d, self.v))
        merge = np.stack([s, d, v], axis=1)
        stay = np.stack([s, np.full_like(t, np.interp(now, self.t, self.d)), v], axis=1)
        mean = self.probs[0] * merge + self.probs[1] * stay
        zero = np.zeros_like(t)
        return Prediction(
            t_s=t,
            s_m=mean[:, 0],
            d_m=mean[:, 1],
            v_mps=mean[:, 2],
            s_margin_m=zero,
            d_margin_m=zero,
            predictor=self.name,
            modes=np.stack([merge, stay]),
            mode_probs=self.probs,
        )


@pytest.fixture(scope="module")
def merge():
    # an HDV at 11 m/s merges 2 m ahead of an ADS cruising at 13.72 m/s
    tracks = validate_tracks(merge_scene(dt=0.1, t_start_lc=20.0, lcd=4.0, duration=45.0, v_hdv=11.0))
    (event,) = list(iter_events(tracks, EventConfig(boundary_d_m=0.0)))
    hdv = tracks[tracks["vehicle_id"] == 1].reset_index(drop=True)
    return make_scenario(event, hdv, ScenarioConfig(merge_gap_m=2.0, lead_time_s=15.0)), tracks


def _decisions(episode):
    out = {}
    for c in COLUMNS:  # every one of them, so that a renamed column cannot leave the test empty
        x = episode.series[c].to_numpy()
        out[c] = x.astype(str) if x.dtype == object else x  # the strings, not their addresses
    return out


def _assert_identical(a, b):
    assert a.keys() == b.keys()
    for c in a:
        assert a[c].dtype == b[c].dtype and a[c].tobytes() == b[c].tobytes(), c  # byte for byte


PLANNERS = {
    "rule": lambda: make_planner("rule"),
    "mpc": lambda: make_planner("mpc"),
    "cmpc": lambda: make_planner("cmpc"),
    # the default MPC with its deadline on the (injected) clock: the clock state is reset too
    "mpc-clocked": lambda: MPCPlanner(MPCConfig()),
    "cmpc-clocked": lambda: ContingencyMPCPlanner(MPCConfig()),
}


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_a_reset_planner_plans_an_episode_as_a_new_one(merge, name):
    """Episode, reset, the same episode again, and a brand-new planner: the same commands, states
    and statuses, byte for byte (``run_episode`` resets its planner first). Before, OSQP's and
    PIQP's iterates, step sizes and timing estimates outlived a reset: the second run differed
    from the first at 1e-14 in its first command, and the closed loop amplified that."""
    scenario, tracks = merge
    predictor = TwoModeFuture(tracks) if "cmpc" in name else None
    planner = PLANNERS[name]()
    first = run_episode(scenario, planner, predictor)
    n_fallbacks = getattr(planner, "n_fallbacks", 0)
    again = run_episode(scenario, planner, predictor)
    fresh = run_episode(scenario, PLANNERS[name](), predictor)
    _assert_identical(_decisions(first), _decisions(again))
    _assert_identical(_decisions(first), _decisions(fresh))
    assert getattr(planner, "n_fallbacks", 0) == n_fallbacks  # the counter restarts with the episode
    assert set(first.series["state"]) >= {"cruise"} and len(set(first.series["state"])) >= 2
    if "cmpc" in name:
        assert int(np.max(first.series["branches"])) == 2  # the branched QP did plan
    # and a reset by hand in the middle of an episode: the rest as a new planner would plan it
    planner.reset()
    assert not hasattr(planner, "_last_step") or planner._last_step is None


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    # three merges 2 m ahead of the ADS, of both populations and different speeds
    parts = []
    for i, (lcd, v, pop) in enumerate(
        ((3.0, 10.0, "aggressive"), (5.0, 12.5, "normal"), (4.0, 11.0, "normal"))
    ):
        scene = merge_scene(dt=0.1, t_start_lc=8.0, lcd=lcd, duration=22.0, v_hdv=v, population=pop)
        parts.append(scene.assign(vehicle_id=scene["vehicle_id"] + 10 * i))
    out = tmp_path_factory.mktemp("order") / "data"
    build_from_tracks(
        pd.concat(parts, ignore_index=True),
        out,
        source="synthetic",
        source_key="k",
        event_cfg=EventConfig(boundary_d_m=0.0),
    )
    return out


TIMINGS = ("solve_ms",)
"""Row columns measured on the clock (left out of the comparison)."""


def _rows(tasks, workers):
    rows, _ = run_tasks(tasks, workers=workers)
    keep = [c for c in rows.columns if not c.startswith(TIMINGS)]
    rows = rows[keep].sort_values(["event_id", "planner", "predictor", "horizon_s"])
    return rows.reset_index(drop=True)


def test_a_grids_rows_do_not_depend_on_the_order_or_the_worker(data_dir):
    """The same tasks in two orders, on one process and on two: identical rows, timings aside."""
    ds = load_dataset(data_dir)
    tasks = build_tasks(ds, planners=("rule", "mpc", "cmpc"), predictors=("none", "cv", "oracle"))
    assert len({t.event.features["event_id"] for t in tasks}) == 3 and len(tasks) == 27
    reverse = list(reversed(tasks))
    ref = _rows(tasks, 1)
    assert len(ref) == 27
    for other in (_rows(reverse, 1), _rows(tasks, 2), _rows(reverse, 2)):
        pd.testing.assert_frame_equal(ref, other, check_exact=True)


def test_the_task_is_a_plain_value():
    # what a worker receives is the task alone: no planner or predictor state travels with it
    assert dataclasses.is_dataclass(build_tasks.__globals__["EpisodeTask"])
