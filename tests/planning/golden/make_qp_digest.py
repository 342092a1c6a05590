"""Digest of the QP data of every stored one-vehicle step (``one_vehicle_qp.npz``).

Usage (from the repository root, at any commit that has ``MPCPlanner.qp_data``)::

    python -m tests.planning.golden.make_qp_digest

For each step of ``one_vehicle.npz`` a reset ``MPCPlanner()`` builds the QP data of the stored
observation and forecast (``qp_data``: the linear cost ``q`` and the bounds ``l, u``); the file keeps
16 fixed random projections of ``[q, l, u]`` (bounds clipped to ±1e7) and their norm. Unlike the
commands, which pass through OSQP's iterations and its termination test (a last-bit difference of
the floating-point arithmetic between CPUs can end a warm-started solve at another iteration), the
QP data are a direct computation: the digest of the scene planners on one-vehicle scenes must match
the one made with the planners of commit c63de1f (one-vehicle planners, before scenes) to 1e-9
relative on any machine.

It imports only names that exist at c63de1f and after (run it there from a worktree with this file
copied in).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpcmerge.planning.base import Observation, SurroundingVehicle, VehicleState
from mpcmerge.planning.mpc import MPCPlanner
from mpcmerge.prediction.base import Prediction

HERE = Path(__file__).parent
SEQUENCES = HERE / "one_vehicle.npz"
OUT = HERE / "one_vehicle_qp.npz"
N_PROJ = 16
CLIP = 1e7


def sequences(path: Path = SEQUENCES):
    z = np.load(path)
    for k in range(int(z["n_sequences"])):
        yield {n[len(f"s{k}_") :]: z[n] for n in z.files if n.startswith(f"s{k}_")}


def observation(t: float, ego: np.ndarray, hdv: np.ndarray, boundary: float, ego_len: float) -> Observation:
    """The observation of one stored step: the ADS and the one HDV."""
    other = SurroundingVehicle(
        vehicle_id=int(hdv[0]),
        state=VehicleState(s_m=float(hdv[1]), v_mps=float(hdv[2])),
        d_m=float(hdv[3]),
        length_m=float(hdv[4]),
        in_ego_lane=bool(hdv[5]),
    )
    return Observation(
        t_s=float(t),
        ego=VehicleState(s_m=float(ego[0]), v_mps=float(ego[1]), a_mps2=float(ego[2])),
        others=(other,),
        ego_length_m=ego_len,
        lane_boundary_d_m=boundary,
    )


def prediction(arr: np.ndarray) -> Prediction:
    """A stored forecast (6 rows: t, s, d, v, s margin, d margin)."""
    return Prediction(*(arr[j] for j in range(6)), predictor="stored")


def step_inputs(seq: dict[str, np.ndarray], i: int) -> tuple[Observation, Prediction | None]:
    obs = observation(
        seq["t"][i], seq["ego"][i], seq["hdv"][i], float(seq["boundary"]), float(seq["ego_length"])
    )
    return obs, (prediction(seq["pred"][i].astype(float)) if seq["has_pred"][i] else None)


def qp_vectors(planner: MPCPlanner, seq: dict[str, np.ndarray]) -> np.ndarray:
    """``[q, l, u]`` of each step of ``seq`` (bounds clipped), from a reset planner."""
    rows = []
    for i in range(len(seq["t"])):
        planner.reset()
        data = planner.qp_data(*step_inputs(seq, i))
        rows.append(
            np.concatenate([data.q, np.clip(data.lower, -CLIP, CLIP), np.clip(data.upper, -CLIP, CLIP)])
        )
    return np.asarray(rows)


def digest(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    proj = np.random.default_rng(20261217).standard_normal((vectors.shape[1], N_PROJ))
    return vectors @ proj, np.linalg.norm(vectors, axis=1)


def main() -> None:
    planner = MPCPlanner()
    arrays = {}
    for k, seq in enumerate(sequences()):
        arrays[f"s{k}_proj"], arrays[f"s{k}_norm"] = digest(qp_vectors(planner, seq))
    np.savez_compressed(OUT, **arrays)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
