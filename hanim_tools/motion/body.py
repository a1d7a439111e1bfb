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

import functools

import re
from dataclasses import dataclass

import numpy as np

from hanim_tools import quat
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS, sole_points

__all__ = ["PoseSolver", "heading_of", "Body", "Pose", "PoseFilter", "FilterParams", "yaw_of", "TRACKER_SETS", "world_of", "local_of"]

_FORWARD = np.array([0.0, 0.0, 1.0])  # the avatar's forward (+Z) in a segment (= sensor) frame


def world_of(local: np.ndarray, parents) -> np.ndarray:
    """Segment world orientations (..., J, 4) from joint-local rotations (..., J, 4), parents first."""
    w = np.array(local, dtype=float)
    for j, p in enumerate(parents):
        if p >= 0:
            w[..., j, :] = quat.multiply(w[..., p, :], w[..., j, :])
    return w


@functools.lru_cache(maxsize=64)
def _parent_index(parents: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's parent (a root its own) and which joints are roots, made once per skeleton."""
    return (np.array([p if p >= 0 else j for j, p in enumerate(parents)], dtype=np.intp),
            np.array([p < 0 for p in parents], dtype=bool))


def local_of(world: np.ndarray, parents) -> np.ndarray:
    """Joint-local rotations (J, 4), canonical, from segment world orientations (J, 4): inverse(parent's
    world) ⊗ own world; the root keeps its world. The inverse of :func:`world_of`."""
    parent, roots = _parent_index(tuple(parents))
    loc = quat.multiply(quat.conjugate(world[parent]), world)
    loc[roots] = world[roots]
    return quat.canonical(loc)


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

    @property
    def inverse_frame(self) -> np.ndarray:
        """``C^-1``: the rotation from the earth frame (ENU) into the avatar's world frame."""
        return self._c_inv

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
        return local_of(world, self.parents)

    def pose(self, sensors: np.ndarray, present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(segment world orientations, joint-local rotations), each (n, 4), of the sensors' orientations."""
        w = self.world(sensors, present)
        return w, self.local(w)


# -- the whole body: resets, the rules for joints without a sensor, smoothing, the root -----------------

_Y = np.array([0.0, 1.0, 0.0])
_SPINE = re.compile(r"^v[ltc]\d+$")
_ANKLES = {"l": ("l_ankle", "l_talocrural"), "r": ("r_ankle", "r_talocrural")}


# Sets of sensors (trackers) by the joints of the thesis's 15-joint skeleton they are worn on; the joints
# of the skeleton without one follow Body's rules. The benchmark (bench/bench_body.py) gives the error of
# each set's inferred joints against the simulator's truth.
TRACKER_SETS = {
    "full": tuple(ANDY15_NAMES),
    "body11": ("HumanoidRoot", "vl5", "skullbase", "l_hip", "l_knee", "r_hip", "r_knee",
               "l_shoulder", "l_elbow", "r_shoulder", "r_elbow"),
    "legs8": ("HumanoidRoot", "vl5", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle"),
    "lower6": ("HumanoidRoot", "vl5", "l_hip", "l_knee", "r_hip", "r_knee"),
    "lower5": ("vl5", "l_hip", "l_knee", "r_hip", "r_knee"),
}


def yaw_of(world: np.ndarray) -> np.ndarray:
    """The rotation (w, x, y, z) about the X3D world's vertical (+Y) that turns +Z to where the segment
    faces, its forward (+Z) axis projected on the floor (its side axis when it faces up or down)."""
    f = quat.rotate(world, np.array([0.0, 0.0, 1.0]))
    if np.hypot(f[0], f[2]) < 0.3:
        side = quat.rotate(world, np.array([1.0, 0.0, 0.0]))
        f = np.array([-side[2], 0.0, side[0]])
    return quat.from_axis_angle(_Y, np.arctan2(f[0], f[2]))


@dataclass(frozen=True)
class FilterParams:
    """Smoothing and prediction of the body's pose, as SlimeVR offers: ``smoothing`` in [0, 1) is the
    weight of the past in an exponential filter of every segment's orientation and of the root (a
    delay of about smoothing / (1 - smoothing) frames); ``prediction`` (seconds) turns each segment on
    by its angular velocity and moves the root on by its velocity, that far ahead."""

    smoothing: float = 0.0
    prediction: float = 0.0


class PoseFilter:
    """The smoothing and prediction of :class:`FilterParams`, one update per frame."""

    def __init__(self, params: FilterParams | None = None) -> None:
        self.params = params or FilterParams()
        if not 0.0 <= self.params.smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {self.params.smoothing}")
        if not 0.0 <= self.params.prediction <= 0.5:
            raise ValueError(f"prediction must be 0 to 0.5 s, got {self.params.prediction}")
        self._world: np.ndarray | None = None
        self._root: np.ndarray | None = None
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def active(self) -> bool:
        return self.params.smoothing > 0 or self.params.prediction > 0

    def reset(self) -> None:
        """Forget the past (after a full reset the pose jumps: no smoothing across it)."""
        self._world = self._root = self._prev = None

    def update(self, world: np.ndarray, root: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        if self._world is None:
            self._world, self._root = world.copy(), root.copy()
        else:
            a = 1.0 - p.smoothing
            self._world = quat.slerp(self._world, world, np.full(len(world), a))
            self._root = self._root + a * (root - self._root)
        out_w, out_r = self._world, self._root
        if p.prediction > 0 and self._prev is not None and dt > 0:
            pw, pr = self._prev
            omega = quat.to_rotvec(quat.multiply(self._world, quat.conjugate(pw))) / dt  # world frame
            out_w = quat.multiply(quat.from_rotvec(omega * p.prediction), self._world)
            out_r = self._root + (self._root - pr) / dt * p.prediction
        self._prev = (self._world.copy(), self._root.copy())
        return out_w, out_r


@dataclass
class Pose:
    """One solved frame of a body: segment world orientations and joint-local rotations (n, 4), X3D
    frame; the root joint's place (3,), metres, the floor at y = 0; which joints were inferred (n,);
    which feet stand ([left, right]); whether a full reset calibrated it."""

    world: np.ndarray
    local: np.ndarray
    root: np.ndarray
    inferred: np.ndarray
    contact: list
    calibrated: bool


class Body:
    """One performer's body: the sensors' orientations in, the pose out (:meth:`solve`).

    ``names`` and ``parents`` give the skeleton (parents first); ``offsets`` (J, 3) each joint's
    default-pose offset from its parent (metres), which the root's motion needs: without them, or
    without two ankle joints, the root stays at its rest place. ``soles`` (k, 3): the contact points of
    a foot from its ankle, in the foot's frame. Joints without a sensor follow these rules, and are
    marked inferred:

    * the root (the pelvis): level, facing as the spine's first joint with a sensor (the chest), else
      as the mean of the thighs;
    * a spine joint (``vl*``, ``vt*``, ``vc*``) between two joints with sensors: the turn between them
      shared evenly along the spine (slerp of their world orientations);
    * a shoulder, the skull base, an ankle: level, turned as its parent faces (an arm hangs at rest, the
      head looks ahead, a foot stands flat facing where the shin faces);
    * any other: its parent's orientation (a straight joint).

    :data:`TRACKER_SETS` names the sets of sensors this is measured with (docs/body.md).
    """

    def __init__(self, names, parents, offsets=None, *, rate: float = 100.0, soles=None,
                 filter: FilterParams | None = None, root_options=None) -> None:
        from hanim_tools.motion.root import RootOptions, RootTracker

        self.names = tuple(names)
        self.parents = tuple(parents)
        self.n = len(self.parents)
        self.rate = rate
        self.solver = PoseSolver(self.parents)
        self.filter = PoseFilter(filter)
        index = {n: k for k, n in enumerate(self.names)}
        feet = [next((index[a] for a in _ANKLES[s] if a in index), None) for s in ("l", "r")]
        self.ankles = feet
        self.offsets = None if offsets is None else np.asarray(offsets, dtype=float)
        self.tracker = None
        if self.offsets is not None and None not in feet:
            pts = np.asarray(soles, dtype=float) if soles is not None else None
            if pts is None:
                pts = sole_points(self.offsets)
            self.tracker = RootTracker(self.parents, self.offsets, [(a, pts) for a in feet], rate,
                                       root_options or RootOptions())
        self.rest_root = self.offsets[0].copy() if self.offsets is not None else np.zeros(3)
        self._rules = self._rule_table()
        self._last_world = quat.identity((self.n,))

    @property
    def calibrated(self) -> bool:
        return self.solver.calibrated

    def reset(self, sensors: np.ndarray, present: np.ndarray | None = None, kind: str = "full") -> list[int]:
        """A reset (:meth:`PoseSolver.reset`) on the sensors' current orientations; a full one also puts
        the body back at the room's origin, standing (where the performer stands is where the avatar is)."""
        changed = self.solver.reset(sensors, present, kind)
        if kind == "full":
            if self.tracker is not None:
                self.tracker.reset_place()
            self.filter.reset()
        return changed

    def earth_to_world(self, v: np.ndarray) -> np.ndarray:
        """Earth-frame (ENU) vectors (..., 3) in the body's world frame (X3D axes, the wearer's heading at
        the full reset as forward)."""
        return quat.rotate(self.solver.inverse_frame, np.asarray(v, dtype=float))

    def _rule_table(self) -> list[str]:
        rules = []
        for j, name in enumerate(self.names):
            base = name[2:] if name[:2] in ("l_", "r_") else name
            if self.parents[j] < 0:
                rules.append("root")
            elif _SPINE.match(name):
                rules.append("spine")
            elif base in ("shoulder", "ankle", "talocrural") or name == "skullbase":
                rules.append("level")
            else:
                rules.append("follow")
        return rules

    def _infer(self, w: np.ndarray, present: np.ndarray) -> np.ndarray:
        """Fill in the joints without a sensor (parents first), by the rules; returns which were."""
        inferred = ~present.copy()
        children: dict[int, list[int]] = {}
        for j, p in enumerate(self.parents):
            children.setdefault(p, []).append(j)
        for j in range(self.n):
            if present[j]:
                continue
            p = self.parents[j]
            rule = self._rules[j]
            parent_w = w[p] if p >= 0 else quat.identity()
            if rule == "root":
                w[j] = self._root_facing(w, present, children.get(j, []))
            elif rule == "spine":
                # the turn between the parent and the next joint with a sensor up the spine, shared
                # evenly by the sensorless spine joints between them (this one and those above it)
                k, between = j, 1
                target = None
                while target is None:
                    up = [c for c in children.get(k, []) if self._rules[c] == "spine" or self.names[c] == "skullbase"]
                    if not up:
                        break
                    k = up[0]
                    if present[k]:
                        target = k
                    elif self._rules[k] == "spine":
                        between += 1
                    else:
                        break
                w[j] = parent_w if target is None else quat.slerp(parent_w, w[target], 1.0 / (between + 1))
            elif rule == "level":
                w[j] = yaw_of(parent_w)
            else:
                w[j] = parent_w
        return inferred

    def _root_facing(self, w: np.ndarray, present: np.ndarray, children: list[int]) -> np.ndarray:
        """A root without a sensor: level, facing as its first spine child with a sensor, else as the mean
        of its other children with one (the thighs), else forward."""
        spine = [c for c in children if self._rules[c] == "spine" and present[c]]
        if spine:
            return yaw_of(w[spine[0]])
        legs = [c for c in children if present[c]]
        if not legs:
            return quat.identity()
        f = sum(quat.rotate(yaw_of(w[c]), np.array([0.0, 0.0, 1.0])) for c in legs)
        return quat.from_axis_angle(_Y, np.arctan2(f[0], f[2]))

    def solve(self, sensors: np.ndarray, present: np.ndarray | None = None, dt: float | None = None,
              angular_speed: np.ndarray | None = None, force: np.ndarray | None = None) -> Pose:
        """The pose of one frame: the sensors' orientations (n, 4) (sensor-to-earth, ENU), which joints
        have a sensor (n,); optionally each sensor's angular speed (n,) and specific force in the earth
        frame (n, 3), m/s² (NaN where unknown), for the root's stance and flight."""
        live = np.ones(self.n, dtype=bool) if present is None else np.asarray(present, dtype=bool)
        w = self.solver._world(quat.normalize(np.asarray(sensors, dtype=float)))
        inferred = self._infer(w, live) if not live.all() else np.zeros(self.n, dtype=bool)
        dt = 1.0 / self.rate if dt is None else dt
        root = self.rest_root.copy() if self.tracker is None else self.tracker.root.copy()
        contact = [False, False]
        if self.tracker is not None:
            if dt > 0:  # a new instant (a heartbeat of the same one moves nothing)
                mag = None if force is None else np.linalg.norm(np.asarray(force, dtype=float), axis=1)
                up = None if force is None or not np.isfinite(force[0]).all() else float(force[0][2])
                root = self.tracker.update(w, dt, angular_speed, mag, up)
            contact = self.tracker.contact
        if self.filter.active and dt > 0:
            w, root = self.filter.update(w, root, dt)
        return Pose(w, self.solver.local(w), root, inferred, contact, self.calibrated)
