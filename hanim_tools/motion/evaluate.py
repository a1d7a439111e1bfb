"""The body measured against ground truth (the simulator's, :mod:`hanim_tools.marg.sim`): where the root
went, whether the standing feet stay put and on the floor, how high a jump went, how far each joint's
rotation is from the truth. Used by ``bench/bench_body.py`` and the tests; numpy alone.

Every measure takes the body's pose per sample (joint-local rotations (N, J, 4), the root's place
(N, 3)) for the truth's samples ``index`` (N,), and the truth's own arrays; nothing is compared with the
code's own output.
"""

from __future__ import annotations

import numpy as np

from hanim_tools import quat
from hanim_tools.motion.body import world_of
from hanim_tools.motion.root import fk_positions

__all__ = ["sole_places", "root_report", "joint_errors"]


def sole_places(local: np.ndarray, root: np.ndarray, parents, offsets, ankles, soles) -> np.ndarray:
    """Each foot's lowest sole point in the world per sample (N, len(ankles), 3): ``soles`` (k, 3) the
    sole's points in the foot's frame, from the ankle."""
    world = world_of(local, parents)
    out = np.zeros((len(local), len(ankles), 3))
    for i in range(len(local)):
        rel = fk_positions(parents, offsets, world[i])
        R = quat.to_matrix(world[i])
        for k, a in enumerate(ankles):
            pts = root[i] + rel[a] + soles @ R[a].T
            out[i, k] = pts[np.argmin(pts[:, 1])]
    return out


def root_report(index: np.ndarray, local: np.ndarray, root: np.ndarray, truth, *, parents, ankles, soles,
                rate: float) -> dict:
    """The body's root and feet against ``truth`` (a simulated recording with ``positions``, ``contact``
    and ``offsets``), over the samples ``index``:

    * ``distance``: how far the truth's root went over the floor (m); ``end_error``: the horizontal
      distance between the body's root and the truth's at the last sample (m); ``root_rmse``: the
      root's RMS 3-D error (m);
    * ``stance_speed_median`` / ``_p95``: the horizontal speed (m/s) of each foot's lowest sole point
      on the samples where the truth has that foot standing (both ends of the step);
    * ``stance_height_median`` / ``_p95``: how far (m) that point is from the floor, either way;
    * ``jump_height`` and ``truth_jump_height``: the root's highest rise above its first sample (m).
    """
    idx = np.asarray(index)
    truth_root = truth.positions[idx, 0]
    places = sole_places(local, root, parents, truth.offsets, ankles, soles)
    stand = np.asarray(truth.contact[idx], dtype=bool)
    step = np.diff(idx) == 1  # consecutive samples only
    speed = np.linalg.norm(np.diff(places[:, :, [0, 2]], axis=0), axis=2) * rate
    both = stand[1:] & stand[:-1] & step[:, None]
    heights = np.abs(places[:, :, 1][stand])
    flat = np.diff(truth_root[:, [0, 2]], axis=0)
    e = root[-1] - truth_root[-1]
    return {
        "samples": int(len(idx)),
        "distance": float(np.linalg.norm(flat, axis=1).sum()),
        "end_error": float(np.hypot(e[0], e[2])),
        "root_rmse": float(np.sqrt(np.mean(np.sum((root - truth_root) ** 2, axis=1)))),
        "stance_speed_median": float(np.median(speed[both])) if both.any() else float("nan"),
        "stance_speed_p95": float(np.percentile(speed[both], 95)) if both.any() else float("nan"),
        "stance_height_median": float(np.median(heights)) if heights.size else float("nan"),
        "stance_height_p95": float(np.percentile(heights, 95)) if heights.size else float("nan"),
        "jump_height": float(root[:, 1].max() - root[0, 1]),
        "truth_jump_height": float(truth_root[:, 1].max() - truth_root[0, 1]),
    }


def joint_errors(index: np.ndarray, local: np.ndarray, truth_local: np.ndarray, joints) -> dict[int, float]:
    """Each listed joint's RMS rotation error (degrees) against the truth's joint-local rotations
    (samples ``index`` of ``truth_local`` (M, J, 4))."""
    t = truth_local[np.asarray(index)]
    return {int(j): float(np.degrees(np.sqrt(np.mean(quat.angle_between(local[:, j], t[:, j]) ** 2))))
            for j in joints}
