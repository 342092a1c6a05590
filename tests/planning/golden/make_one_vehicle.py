"""Record the one-vehicle reference sequences that ``tests/planning/test_scene.py`` replays.

Usage (from the repository root, with a data folder of ``mpcmerge data simulate``)::

    python -m tests.planning.golden.make_one_vehicle --data DIR

What it stores (``one_vehicle.npz`` beside this file):

* 10 sequences of 120 consecutive control steps (12 s), each taken from a two-body closed loop
  (``run_episode``) of the MPC behind a recorded merge: 4 with the oracle, 3 with constant velocity
  and growing margins, 3 without prediction. Each sequence starts 1 s before the first step whose
  state is not CRUISE, so it covers AIA, FOLLOW and (for some) RTA.
* Per step: the observation (time, ADS state, the one HDV) and the forecast the closed loop gave the
  planner (or none). The forecasts are asked for 0.2 s beyond the planner's horizon, so that they
  cover every QP step (no extension rule is involved), and are rounded to float32 before use so
  that the file stays small: the file holds exactly what the planners were fed.
* The commands of a fresh ``MPCPlanner()`` and a fresh ``RuleBasedPlanner()`` replaying each
  sequence step by step (acceleration, state, status).

The file was made with the planners of commit c63de1f (one-vehicle planners, before scenes); the
test checks that the scene planners give the same commands on these one-vehicle scenes. Only public
names that exist before and after scenes are used, so the script runs at either commit.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

from mpcmerge.data.dataset import load_dataset
from mpcmerge.planning.base import Observation
from mpcmerge.planning.mpc import MPCPlanner, SolverFallbackWarning
from mpcmerge.planning.rule import RuleBasedPlanner
from mpcmerge.prediction.base import Prediction
from mpcmerge.prediction.models.kinematic import ConstantVelocityPredictor, OraclePredictor
from mpcmerge.sim.closed_loop import make_scenario, run_episode
from mpcmerge.sim.evaluate import select_events
from tests.planning.golden.make_qp_digest import step_inputs

OUT = Path(__file__).with_name("one_vehicle.npz")
STEPS = 120
EXTRA_S = 0.2
FIELDS = ("t_s", "s_m", "d_m", "v_mps", "s_margin_m", "d_margin_m")
KINDS = ("oracle",) * 4 + ("cv",) * 3 + ("none",) * 3


class _Longer:
    """A predictor asked for ``EXTRA_S`` more than the closed loop asks (forecasts cover the horizon)."""

    def __init__(self, inner, margins: bool) -> None:
        self.inner, self.margins, self.name = inner, margins, inner.name

    def predict_arrays(self, t_s, states, horizon_s, *, dt_s=0.1, p_aggressive=None, vehicle_id=None):
        p = self.inner.predict_arrays(
            t_s, states, horizon_s + EXTRA_S, dt_s=dt_s, p_aggressive=p_aggressive, vehicle_id=vehicle_id
        )
        tau = p.t_s - float(t_s[-1])
        s_m = 0.25 * tau if self.margins else p.s_margin_m
        d_m = 0.05 * tau if self.margins else p.d_margin_m
        # rounded to float32: the file stores exactly what the planner gets
        r = lambda x: np.asarray(x, dtype=np.float32).astype(float)  # noqa: E731
        return Prediction(
            t_s=r(p.t_s), s_m=r(p.s_m), d_m=r(p.d_m), v_mps=r(p.v_mps), s_margin_m=r(s_m),
            d_margin_m=r(d_m), predictor=p.predictor,
        )  # fmt: skip


class _Recorder:
    """Delegates to an MPC and keeps what each step received."""

    def __init__(self) -> None:
        self.inner = MPCPlanner()
        self.name, self.config = self.inner.name, self.inner.config
        self.steps: list[tuple[Observation, Prediction | None, str]] = []

    def reset(self) -> None:
        self.inner.reset()
        self.steps = []

    def plan(self, observation, prediction):
        res = self.inner.plan(observation, prediction)
        self.steps.append((observation, prediction, res.state.value))
        return res


def replay(seq: dict[str, np.ndarray], mpc_config=None) -> dict[str, np.ndarray]:
    """Feed one stored sequence to a fresh MPC (of ``mpc_config``, default ``MPCConfig()``) and a
    fresh rule planner (the paper's laws, uncapped, as the planners of the stored sequences); their
    commands and states."""
    mpc = MPCPlanner() if mpc_config is None else MPCPlanner(mpc_config)
    rule = RuleBasedPlanner(keep_to_cruise=False)
    out: dict[str, list] = {k: [] for k in ("mpc_a", "mpc_state", "mpc_status", "rule_a", "rule_state")}
    for i in range(len(seq["t"])):
        obs, pred = step_inputs(seq, i)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            m = mpc.plan(obs, pred)
        r = rule.plan(obs, pred)
        out["mpc_a"].append(m.accel_mps2)
        out["mpc_state"].append(m.state.value)
        out["mpc_status"].append(m.status.value)
        out["rule_a"].append(r.accel_mps2)
        out["rule_state"].append(r.state.value)
    return {k: np.asarray(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="data folder (mpcmerge data simulate)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    ds = load_dataset(args.data)
    events = select_events(ds.merge_events(), 40)
    tracks = {int(v): g.reset_index(drop=True) for v, g in ds.tracks.groupby("vehicle_id")}
    arrays: dict[str, np.ndarray] = {}
    k = 0
    for event in events:
        if k == len(KINDS):
            break
        kind = KINDS[k]
        track = tracks[int(event.features["vehicle_id"])]
        scenario = make_scenario(event, track)
        predictor = None
        if kind == "oracle":
            predictor = _Longer(OraclePredictor(track), margins=False)
        elif kind == "cv":
            predictor = _Longer(ConstantVelocityPredictor(), margins=True)
        rec = _Recorder()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            run_episode(scenario, rec, predictor)
        states = [s for _, _, s in rec.steps]
        busy = [i for i, s in enumerate(states) if s != "cruise"]
        if not busy:
            continue
        start = max(0, busy[0] - 10)
        window = rec.steps[start : start + STEPS]
        if len(window) < STEPS:
            continue
        seq: dict[str, np.ndarray] = {
            "t": np.array([o.t_s for o, _, _ in window]),
            "ego": np.array([[o.ego.s_m, o.ego.v_mps, o.ego.a_mps2] for o, _, _ in window]),
            "hdv": np.array(
                [
                    [h.vehicle_id, h.state.s_m, h.state.v_mps, h.d_m, h.length_m, float(h.in_ego_lane)]
                    for h in (o.others[0] for o, _, _ in window)
                ]
            ),
            "boundary": np.array(window[0][0].lane_boundary_d_m),
            "ego_length": np.array(window[0][0].ego_length_m),
            "has_pred": np.array([p is not None for _, p, _ in window]),
        }
        width = max((len(p.t_s) for _, p, _ in window if p is not None), default=1)
        pred = np.zeros((STEPS, 6, width), dtype=np.float32)
        for i, (_, p, _) in enumerate(window):
            if p is not None:
                if len(p.t_s) != width:
                    raise SystemExit(f"event {event.features['event_id']}: forecasts of unequal length")
                pred[i] = np.stack([getattr(p, f) for f in FIELDS]).astype(np.float32)
        seq["pred"] = pred
        seq.update(replay(seq))
        for name, value in seq.items():
            arrays[f"s{k}_{name}"] = value
        arrays[f"s{k}_event"] = np.array(int(event.features["event_id"]))
        arrays[f"s{k}_kind"] = np.array(kind)
        states_seen = sorted({str(x) for x in seq["mpc_state"]})
        print(f"sequence {k}: event {int(event.features['event_id'])}, {kind}, states {states_seen}")
        k += 1
    arrays["n_sequences"] = np.array(k)
    tmp = Path(args.out).with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(args.out)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
