"""The body of one performer: sensor orientations to the segments' world orientations and the
joints' local rotations, with the resets (pose calibration) that make them mean the default pose.

The thesis's client kept three layers of data, and :class:`PoseSolver` keeps the first two:

1. the sensors' own orientations (sensor-to-earth, ENU);
2. the joint-local rotations of the nested skeleton: for each joint,
   ``c = inverse(t) ⊗ h`` with ``t`` the world orientation of its parent's
   segment and ``h`` its own (thesis chapter III); a joint without a sensor
   takes its parent's orientation.

Pose calibration (:meth:`PoseSolver.reset`): with the wearer standing in the
H-Anim default pose, the current sensor orientations become the reference.
A segment's world orientation in the X3D frame is then
``W = C^-1 ⊗ S ⊗ S0^-1 ⊗ C``, with ``S0`` the reference and ``C`` the
rotation from the avatar's frame into ENU (:data:`~hanim_tools.quat.Q_ENU_FROM_X3D`
turned about the vertical by the wearer's heading, taken from the root
sensor, which is worn facing forward). Each sensor's mounting on its segment
and the wearer's heading drop out. Until then each sensor is assumed aligned
with its segment and the wearer to face north: ``W = Q_ENU_FROM_X3D^-1 ⊗ S``.
"""

from __future__ import annotations

import numpy as np

from hanim_tools import quat
from hanim_tools.skeleton import ANDY15_PARENTS

__all__ = ["PoseSolver", "heading_of"]

_FORWARD = np.array([0.0, 0.0, 1.0])  # the avatar's forward (+Z) in a segment (= sensor) frame


def heading_of(q_sensor: np.ndarray) -> np.ndarray:
    """The rotation about ENU's vertical that turns north into the sensor's forward direction.

    The sensor's forward is its +Z axis (the segment's forward when the
    sensor is aligned with it), projected on the horizontal plane.
    """
    f = quat.rotate(q_sensor, _FORWARD)
    theta = np.arctan2(-f[0], f[1])
    return quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), theta)


class PoseSolver:
    """Sensor orientations to joint rotations for a skeleton given by its parent numbers (parents first).

    The default is the thesis's 15 joints; the streaming driver builds one
    from the server's welcome, so any skeleton and sensor count streams.
    """

    def __init__(self, parents: tuple[int, ...] = ANDY15_PARENTS) -> None:
        self.parents = parents
        self.n = len(parents)
        self.pending_reset = None  # a reset notice for this skeleton, taken at its next frame
        self._full = False
        self._left = quat.identity((self.n,))  # per sensor, earth frame: heading corrections
        self._right = quat.identity((self.n,))  # per sensor: the inverse reference, then C
        self._c = quat.Q_ENU_FROM_X3D.copy()
        self._c_inv = quat.conjugate(self._c)

    @property
    def calibrated(self) -> bool:
        """A full reset (pose calibration) has been made."""
        return self._full

    def reset(self, sensors: np.ndarray, present: np.ndarray | None = None, kind: str = "full") -> list[int]:
        """A reset on the sensors' current orientations (n, 4); returns the sensors it changed.

        ``full``: the current pose is the default pose (each sensor's mounting and the wearer's
        heading, from the root sensor, drop out). ``yaw``: the heading only: each segment is turned
        about the vertical so that it faces forward, keeping its tilt and the mounting found by
        the last full reset (for trackers whose heading drifts). ``mounting``: with the wearer bent
        forward at hips and knees (the "skiing" pose), each segment that turned by 15° or more
        about a horizontal axis is taken to have turned about its side-to-side axis; the
        rotation about the vertical that would make it so is the sensor's heading mounting
        error (a tracker without a magnetometer cannot tell it from heading), and is removed.
        """
        live = np.ones(self.n, dtype=bool) if present is None else np.asarray(present, dtype=bool)
        s = quat.normalize(np.where(live[:, None], np.asarray(sensors, dtype=float), quat.identity((self.n,))))
        if kind == "full":
            heading = heading_of(s[0]) if live[0] else quat.identity()
            self._c = quat.multiply(heading, quat.Q_ENU_FROM_X3D)
            self._c_inv = quat.conjugate(self._c)
            self._right = np.where(live[:, None], quat.multiply(quat.conjugate(s), self._c), self._right)
            self._left = np.where(live[:, None], quat.identity((self.n,)), self._left)
            self._full = True
            return [int(k) for k in np.flatnonzero(live)]
        w = self._world(s)
        changed: list[int] = []
        for k in np.flatnonzero(live):
            if kind == "yaw":
                f = quat.rotate(w[k], np.array([0.0, 0.0, 1.0]))
                if np.hypot(f[0], f[2]) < 0.3:  # facing up or down: its side axis gives the heading
                    side = quat.rotate(w[k], np.array([1.0, 0.0, 0.0]))
                    f = np.array([-side[2], 0.0, side[0]])
                turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), -np.arctan2(f[0], f[2]))
                self._left[k] = quat.multiply(quat.multiply(quat.multiply(self._c, turn), self._c_inv), self._left[k])
                changed.append(int(k))
            elif kind == "mounting":
                rv = quat.to_rotvec(w[k])
                angle = np.linalg.norm(rv)
                if angle < np.radians(15) or np.hypot(rv[0], rv[2]) < 0.5 * angle:
                    continue
                psi = np.arctan2(-rv[2], rv[0])  # the axis's angle about +Y from +X
                psi = (psi + np.pi / 2) % np.pi - np.pi / 2  # bent forward or back: +-X alike
                yaw = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), psi)
                c_yaw = quat.multiply(quat.multiply(self._c, yaw), self._c_inv)
                self._left[k] = quat.multiply(quat.conjugate(c_yaw), self._left[k])
                self._right[k] = quat.multiply(self._right[k], yaw)
                changed.append(int(k))
            else:
                raise ValueError(f"reset kind must be full, yaw or mounting, got {kind!r}")
        return changed

    def _world(self, s: np.ndarray) -> np.ndarray:
        return quat.multiply(self._c_inv, quat.multiply(quat.multiply(self._left, s), self._right))

    def world(self, sensors: np.ndarray, present: np.ndarray | None = None) -> np.ndarray:
        """Segment world orientations (n, 4) in the X3D frame: ``C^-1 ⊗ L ⊗ S ⊗ R`` per sensor.

        ``L`` (earth frame) holds yaw-reset heading corrections; ``R`` is ``S0^-1 ⊗ C`` after a
        full reset (``S0`` the reference), with mounting corrections after it, and identity
        before any reset (each sensor taken as aligned with its segment).
        """
        w = self._world(quat.normalize(np.asarray(sensors, dtype=float)))
        if present is not None and not np.all(present):
            for j in range(self.n):  # parents first: a joint without a sensor follows its parent
                if not present[j]:
                    p = self.parents[j]
                    w[j] = w[p] if p >= 0 else quat.identity()
        return w

    def local(self, world: np.ndarray) -> np.ndarray:
        """Joint-local rotations: inverse(parent's world) ⊗ own world; the root keeps its world."""
        parent = np.array([p if p >= 0 else j for j, p in enumerate(self.parents)])
        loc = quat.multiply(quat.conjugate(world[parent]), world)
        roots = np.array([p < 0 for p in self.parents])
        loc[roots] = world[roots]
        return quat.canonical(loc)

    def pose(self, sensors: np.ndarray, present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(segment world orientations, joint-local rotations), each (n, 4), of the sensors' orientations."""
        w = self.world(sensors, present)
        return w, self.local(w)
