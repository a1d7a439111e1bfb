"""The feet of captured motion: when each stands, and the root's path that keeps a standing foot still.

A capture knows where its joints were, not when a foot carried weight; and once it is scaled onto other
proportions (:mod:`.retarget`) its standing feet slide. For the simulator's truth
(:func:`hanim_tools.recording.load.captured_motion`) each foot's stance is found from its height and
speed (:func:`foot_contacts`), and the root's horizontal path is made the one that keeps each standing
foot's contact point still (:func:`lock_feet`). Quaternions (w, x, y, z); metres; the X3D frame.
"""

from __future__ import annotations

import numpy as np

from hanim_tools import quat
from hanim_tools.motion.retarget import Target

__all__ = ["foot_contacts", "lock_feet"]


def foot_contacts(W: np.ndarray, P: np.ndarray, tgt: Target, soles: np.ndarray, rate: float, *,
                  height: float = 0.04, speed: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    """Which foot stands on the floor at each frame of a captured motion, from its height and speed: each
    foot's lowest sole point (``soles`` (k, 3) in the foot's frame, from the ankle) within ``height`` metres
    of the floor and moving slower than ``speed`` m/s over the floor. The floor is the height the feet
    stand at: the median of the lowest sole points on the frames where a foot is at its slowest. Returns
    the contacts (T, 2, left then right) and the floor's height (metres, in the clip's frame)."""
    n = tgt.h11
    ankles = [n.index("l_ankle"), n.index("r_ankle")]
    T = W.shape[0]
    low = np.empty((T, 2, 3))
    for i, a in enumerate(ankles):
        pts = P[:, a, None, :] + quat.rotate(W[:, a, None, :], np.broadcast_to(soles, (T, len(soles), 3)))
        low[:, i] = pts[np.arange(T), np.argmin(pts[:, :, 1], axis=1)]
    v = np.zeros((T, 2))
    if T > 1:
        d = np.linalg.norm(np.diff(low[:, :, [0, 2]], axis=0), axis=2) * rate
        v[1:-1] = 0.5 * (d[1:] + d[:-1])
        v[0], v[-1] = d[0], d[-1]
    slow = v <= np.percentile(v, 25)
    floor = float(np.median(low[:, :, 1][slow]))
    contact = (low[:, :, 1] - floor <= height) & (v <= speed)
    return contact, floor


def lock_feet(W: np.ndarray, P: np.ndarray, tgt: Target, soles: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """The root's horizontal path (T, 3; its height kept) that keeps each standing foot where it stood: a
    capture scaled onto other proportions (other thighs, shanks and feet than the performer's) slides its
    standing feet (7 to 8 cm/s for the Bandai Namco walks on Andy), which no person does. While feet stand
    (``contact`` (T, 2), left then right), the root is where the chain from each one's anchored contact point
    (the lowest of ``soles``, taken again as the foot rolls from heel to ball) puts it, the mean of the
    standing feet's; between stances it moves as the scaled capture's root does (footskate cleanup, Kovar,
    Schreiner and Gleicher 2002, without the inverse kinematics: the legs keep the capture's angles)."""
    n = tgt.h11
    ankles = [n.index("l_ankle"), n.index("r_ankle")]
    T = W.shape[0]
    rel = np.empty((T, 2, len(soles), 3))
    for i, a in enumerate(ankles):
        rel[:, i] = (P[:, a, None, :] - P[:, 0, None, :]
                     + quat.rotate(W[:, a, None, :], np.broadcast_to(soles, (T, len(soles), 3))))
    low = np.argmin(rel[..., 1], axis=2)  # (T, 2)
    out = P[:, 0].copy()
    anchors: list = [None, None]
    for t in range(T):
        if t:
            out[t, [0, 2]] = out[t - 1, [0, 2]] + (P[t, 0, [0, 2]] - P[t - 1, 0, [0, 2]])
        for i in range(2):
            if not contact[t, i]:
                anchors[i] = None
            elif anchors[i] is not None and low[t, i] != anchors[i][0]:
                k0, place = anchors[i]  # rolled: the new point is where the chain from the old one puts it
                anchors[i] = (low[t, i], place + rel[t, i, low[t, i]] - rel[t, i, k0])
        held = [i for i in range(2) if contact[t, i] and anchors[i] is not None]
        if held:
            out[t, [0, 2]] = np.mean([anchors[i][1][[0, 2]] - rel[t, i, anchors[i][0]][[0, 2]] for i in held], axis=0)
        for i in range(2):
            if contact[t, i] and anchors[i] is None:
                anchors[i] = (low[t, i], out[t] + rel[t, i, low[t, i]])
    return out
