"""The shifted warm start (``SolverConfig.warm_start``: the last solution moved by the steps elapsed)."""

import dataclasses
import warnings

import numpy as np

from mpcmerge.planning.config import RealTimeConfig
from mpcmerge.planning.mpc import MPCConfig, MPCPlanner, SolverFallbackWarning
from tests.planning.golden.make_one_vehicle import OUT as GOLDEN
from tests.planning.golden.make_qp_digest import step_inputs

OSQP_ONLY = {"realtime": RealTimeConfig(bounded_solver=None, deadline_ms=None)}
"""OSQP's own warm-started solves, as the stored sequences were made (the default also takes the
bounded solver on cold steps: tests/planning/test_deadline.py)."""


class _Unshifted(MPCPlanner):
    """The unshifted warm start, for comparison: OSQP continues from the previous step's solution,
    one step out of phase with the new horizon (what the planner did before the shift)."""

    def _shift_iterate(self, obs):
        return False


def _sequence(k):
    z = np.load(GOLDEN)
    return {n[len(f"s{k}_") :]: z[n] for n in z.files if n.startswith(f"s{k}_")}


def _steps(seq, *, time_scale=1.0):
    for i in range(len(seq["t"])):
        obs, pred = step_inputs(seq, i)
        if time_scale != 1.0:
            obs = dataclasses.replace(obs, t_s=obs.t_s * time_scale)
        if pred is not None and time_scale != 1.0:
            pred = dataclasses.replace(pred, t_s=obs.t_s + (pred.t_s - seq["t"][i]))
        yield obs, pred


def _run(planner, steps):
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        for obs, pred in steps:
            out.append(planner.plan(obs, pred))
    return out


def test_shifted_warm_start_needs_fewer_iterations_for_the_same_decisions():
    """Three stored sequences (oracle, CV, none): same states and statuses, far fewer iterations."""
    total = {False: 0, True: 0}
    for k in (0, 4, 7):
        seq = _sequence(k)
        runs = {
            s: _run((MPCPlanner if s else _Unshifted)(MPCConfig(**OSQP_ONLY)), _steps(seq))
            for s in (False, True)
        }
        assert [r.state for r in runs[True]] == [r.state for r in runs[False]]
        assert [r.status for r in runs[True]] == [r.status for r in runs[False]]
        da = np.abs([a.accel_mps2 - b.accel_mps2 for a, b in zip(runs[True], runs[False], strict=True)])
        assert np.max(da) < 0.25  # both within OSQP's tolerance of the same optimum
        assert np.median(da) < 0.01
        for s in (False, True):
            total[s] += sum(r.iterations for r in runs[s])
    assert total[True] < 0.75 * total[False], total


def test_no_shift_when_the_step_is_not_a_whole_number_of_qp_steps():
    """Observations 0.15 s apart (QP steps of 0.1 s): the solve starts from OSQP's own iterate."""
    seq = _sequence(4)
    steps = list(_steps(seq, time_scale=1.5))[:40]
    plain = _run(_Unshifted(MPCConfig(**OSQP_ONLY)), steps)
    shifted = _run(MPCPlanner(MPCConfig(**OSQP_ONLY)), steps)
    assert [r.accel_mps2 for r in shifted] == [r.accel_mps2 for r in plain]
    assert [r.iterations for r in shifted] == [r.iterations for r in plain]


def _spy(planner):
    calls = []
    original = planner._solver.warm_start

    def spy(**kw):
        calls.append(kw)
        return original(**kw)

    planner._solver.warm_start = spy
    return calls


def test_reset_forgets_the_step_to_shift():
    """After ``reset()`` the first solve starts from a new OSQP workspace's iterate (zero); the next
    ones are shifted."""
    steps = list(_steps(_sequence(0)))[:14]
    planner = MPCPlanner(MPCConfig(**OSQP_ONLY))
    calls = _spy(planner)
    _run(planner, steps[:10])
    assert len(calls) == 9  # every step but the first
    old = planner._solver
    planner.reset()
    assert planner._last_step is None and planner._solver is not old  # set up anew
    calls = _spy(planner)
    _run(planner, steps[10:11])
    assert len(calls) == 0
    _run(planner, steps[11:14])
    assert len(calls) == 3


def test_shift_moves_the_plan_forward_and_reexpresses_stations():
    seq = _sequence(0)
    steps = list(_steps(seq))[:12]
    planner = MPCPlanner(MPCConfig(**OSQP_ONLY))
    _run(planner, steps[:11])
    x, _, origin, t_prev = planner._last_step
    lay, n = planner.layout, planner.layout.n_steps
    calls = _spy(planner)
    obs = steps[11][0]
    assert round((obs.t_s - t_prev) / planner.config.dt_s, 9) == 1
    planner._shift_iterate(obs)
    captured = calls[0]
    xs = captured["x"][: 3 * (n + 1)].reshape(n + 1, 3)
    old = x[: 3 * (n + 1)].reshape(n + 1, 3)
    np.testing.assert_allclose(xs[:-1, 0], old[1:, 0] - (obs.ego.s_m - origin))
    np.testing.assert_allclose(xs[:-1, 1:], old[1:, 1:])
    assert xs[-1, 0] == np.float64(old[-1, 0] + old[-1, 1] * planner.config.dt_s - (obs.ego.s_m - origin))
    assert xs[-1, 1] == old[-1, 1]
    jerk = captured["x"][lay.j(0) : lay.j(n - 1) + 1]
    np.testing.assert_allclose(jerk[:-1], x[lay.j(1) : lay.j(n - 1) + 1])
    y = captured["y"]
    old_y = planner._last_step[1]
    np.testing.assert_allclose(y[lay.rows_headway][:-1], old_y[lay.rows_headway][1:])
    np.testing.assert_allclose(y[lay.rows_dyn][:-3], old_y[lay.rows_dyn][3:])
    np.testing.assert_allclose(y[lay.rows_init], old_y[lay.rows_init])
