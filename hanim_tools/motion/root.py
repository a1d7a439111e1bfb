"""Where the body is: the root carried through the room by the foot that stands, the floor under the
lowest foot, and a flight that follows gravity.

Sensors measure orientations, not places, so the root's place comes from the legs: a foot that
carries weight does not move (the zero-velocity condition of foot-mounted inertial navigation), so
while it stands the root is wherever the kinematic chain from that foot puts it. Each frame:

1. the joints' places relative to the root, from the segments' world orientations and the body's
   offsets (forward kinematics), and each foot's contact points (heel and ball, in the foot's frame);
2. each foot's stance: its segment turns slower than ``still_rate``; where the sensor's specific force
   is known, the foot is not accelerating (its magnitude within ``still_force`` of gravity); where
   another foot stands, the place the chain from it gives this foot moves slower than
   ``still_speed``; for two frames in a row; never a foot more than ``lift`` metres above the other.
   A standing foot lifts when it turns faster than ``moving_rate``, accelerates, or (another foot
   standing) moves faster than ``moving_speed``;
3. a foot that begins to stand is anchored where it is; while feet stand, the root's horizontal place
   is the anchors' minus the chain to them (the mean of the standing feet), and its height puts the
   lowest standing foot's lowest contact point on the floor (y = 0);
4. with no foot standing and the pelvis in free fall (its specific force under ``free_fall``: a
   jump), the root flies: the vertical velocity it had as the feet left, minus g t; the horizontal one
   kept. With no foot standing otherwise (no accelerometer: trackers), the root stays where it was and
   the lowest foot is put on the floor.

Sans-I/O and numpy: one :meth:`RootTracker.update` per frame.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hanim_tools import quat

__all__ = ["RootTracker", "RootOptions", "fk_positions", "GRAVITY"]

GRAVITY = 9.81


@dataclass(frozen=True)
class RootOptions:
    still_rate: float = 1.0  # rad/s: a foot turning slower may stand
    moving_rate: float = 2.0  # rad/s: a standing foot turning faster has lifted
    still_force: float = 2.0  # m/s²: a standing foot's specific force is gravity within this
    free_fall: float = 3.0  # m/s²: a pelvis whose specific force is below this is flying
    still_speed: float = 0.02  # m/s: a foot moving slower (placed by the other, standing, foot) may stand
    moving_speed: float = 0.25  # m/s: a standing foot moving faster has lifted
    lift: float = 0.06  # m: a foot this far above the other's lowest point does not stand
    velocity_window: int = 7  # frames of the root's height fitted (a parabola) for the take-off velocity


def fk_positions(parents, offsets: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Joint places (J, 3) relative to the root joint, from segment world orientations (J, 4) (X3D
    frame) and each joint's default-pose offset from its parent (J, 3); parents first."""
    R = quat.to_matrix(world)
    pos = np.zeros((len(parents), 3))
    for j, p in enumerate(parents):
        if p >= 0:
            pos[j] = pos[p] + R[p] @ offsets[j]
    return pos


@dataclass
class _Foot:
    ankle: int  # the ankle joint, whose segment is the foot
    points: np.ndarray  # (k, 3) contact points in the foot's frame, from the ankle
    stance: bool = False
    still: int = 0  # consecutive still frames
    anchor: np.ndarray | None = None  # the world place of its lowest contact point when it began to stand
    anchor_point: int = 0


@dataclass
class RootTracker:
    """The root's world place (metres, X3D frame, the floor at y = 0) frame by frame."""

    parents: tuple
    offsets: np.ndarray  # (J, 3)
    feet: list  # [(ankle joint index, (k, 3) contact points from the ankle in the foot's frame), ...]
    rate: float = 100.0
    options: RootOptions = field(default_factory=RootOptions)

    def __post_init__(self) -> None:
        self.offsets = np.asarray(self.offsets, dtype=float)
        self._feet = [_Foot(a, np.asarray(p, dtype=float)) for a, p in self.feet]
        self.rest = self.offsets[0].copy()
        self.root = self.rest.copy()
        self.velocity = np.zeros(3)
        self.flying = False
        self._prev_world: np.ndarray | None = None
        self._heights: deque = deque(maxlen=self.options.velocity_window)
        self._prev_root = self.root.copy()
        self._prev_low: list | None = None
        self._prev_place: list = [None] * len(self._feet)

    @property
    def contact(self) -> list[bool]:
        return [f.stance for f in self._feet]

    def update(self, world: np.ndarray, dt: float | None = None, gyr: np.ndarray | None = None,
               force: np.ndarray | None = None, pelvis_force: float | None = None) -> np.ndarray:
        """The root's place after one frame: segment world orientations (J, 4) (X3D frame); ``gyr``
        (J,): each segment's sensor's angular speed (rad/s) where known (NaN where not), else from
        the orientations; ``force`` (J,): the magnitude of each sensor's specific force (m/s², NaN
        where unknown); ``pelvis_force``: the root sensor's."""
        o = self.options
        dt = 1.0 / self.rate if dt is None or dt <= 0 else dt
        rel = fk_positions(self.parents, self.offsets, world)
        R = quat.to_matrix(world)
        contacts = [rel[f.ankle] + f.points @ R[f.ankle].T for f in self._feet]  # (k, 3) each, root-relative
        lowest = [int(np.argmin(c[:, 1])) for c in contacts]
        low = [c[i] for c, i in zip(contacts, lowest)]
        heights = np.array([p[1] for p in low])
        floor = heights.min() if len(heights) else 0.0
        rates = self._rates(world, dt, gyr)
        feet = self._feet
        w = np.array([rates[f.ankle] for f in feet])
        a = np.array([0.0 if force is None or np.isnan(force[f.ankle]) else abs(force[f.ankle] - GRAVITY)
                      for f in feet])
        high = heights - floor > o.lift
        # 1. Standing feet that lift: turning, accelerating, raised, or moving against another standing foot
        # (of two, the one that turns and accelerates more is the one that moves).
        for k, f in enumerate(feet):
            if f.stance and (w[k] > o.moving_rate or a[k] > 2 * o.still_force or high[k]):
                f.stance, f.anchor, f.still = False, None, 0
        standing = [k for k, f in enumerate(feet) if f.stance]
        if len(standing) >= 2 and self._prev_low is not None:
            k, j = standing[:2]
            apart = (low[k] - low[j]) - (self._prev_low[k] - self._prev_low[j])
            if np.hypot(apart[0], apart[2]) / dt > o.moving_speed:
                m = k if w[k] + a[k] >= w[j] + a[j] else j
                feet[m].stance, feet[m].anchor, feet[m].still = False, None, 0
                standing.remove(m)
        # 2. The root where the standing feet put it.
        root = self.root.copy()
        if standing:
            horiz = np.mean([feet[k].anchor - contacts[k][feet[k].anchor_point] for k in standing], axis=0)
            root[0], root[2] = horiz[0], horiz[2]
            root[1] = -min(heights[k] for k in standing)
        # 3. Feet that land: calm for two frames, and (another foot standing) still where it puts them.
        for k, f in enumerate(feet):
            if f.stance:
                continue
            speed = np.nan
            if standing and self._prev_place[k] is not None:
                d = (root + low[k]) - self._prev_place[k]
                speed = float(np.hypot(d[0], d[2])) / dt
            calm = w[k] < o.still_rate and a[k] < o.still_force and not high[k] and (
                np.isnan(speed) or speed < o.still_speed)
            f.still = f.still + 1 if calm else 0
            if f.still >= 2:
                f.stance = True
                f.anchor_point = lowest[k]
                place = root + contacts[k][f.anchor_point]
                f.anchor = np.array([place[0], 0.0, place[2]])
                if not standing:
                    root[1] = -heights[k]
        standing = [k for k, f in enumerate(feet) if f.stance]
        # 4. Nothing stands: a flight (the pelvis in free fall), or the lowest foot on the floor.
        if standing:
            self.flying = False
        elif pelvis_force is not None and pelvis_force < o.free_fall:
            if not self.flying:  # the take-off: the vertical velocity the legs gave it, fitted over a few frames
                self.flying = True
                self.velocity = self._takeoff_velocity(dt)
            self.velocity[1] -= GRAVITY * dt
            root = root + self.velocity * dt
            root[1] = max(root[1], -floor)  # never under the floor
        else:
            root[1] = -floor
            self.flying = False
        if not self.flying:
            self.velocity = (root - self._prev_root) / dt
        self._heights.append((root[1], dt))
        self._prev_root = root.copy()
        self._prev_low = low
        self._prev_place = [root + p for p in low]
        self.root = root
        return root

    def _rates(self, world: np.ndarray, dt: float, gyr: np.ndarray | None) -> np.ndarray:
        """Each segment's angular speed: the sensor's where known, else from the change of its orientation."""
        if self._prev_world is None:
            est = np.zeros(len(world))
        else:
            est = quat.angle_between(world, self._prev_world) / dt
        self._prev_world = world.copy()
        if gyr is None:
            return est
        return np.where(np.isnan(gyr), est, gyr)

    def _takeoff_velocity(self, dt: float) -> np.ndarray:
        """The root's velocity at take-off: horizontal as the last frames had it, vertical from a parabola
        fitted to the last few heights, at the last (the legs' push accelerates it: a line would lag)."""
        v = self.velocity.copy()
        hs = list(self._heights)
        if len(hs) >= 4:
            t = np.cumsum([0.0] + [d for _, d in hs[1:]])
            y = np.array([h for h, _ in hs])
            c = np.polyfit(t - t[-1], y, 2)
            v[1] = float(c[1])
        return v

    def reset_place(self) -> None:
        """Back to the room's origin, standing (the feet re-anchored at the next frame)."""
        self.root = self.rest.copy()
        self._prev_root = self.root.copy()
        self.velocity = np.zeros(3)
        for f in self._feet:
            f.stance, f.anchor, f.still = False, None, 0
