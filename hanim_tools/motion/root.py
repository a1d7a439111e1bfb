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
   kept. The vertical velocity is followed all along by a complementary filter: the pelvis sensor's
   vertical specific force minus g, integrated, drawn towards the velocity of the chain's height with
   the time constant ``velocity_tau`` (the push of a jump is too quick for the chain's height alone: a
   filtered orientation lags it). With no foot standing otherwise (no accelerometer: trackers), the
   root stays where it was and the lowest foot is put on the floor.

Sans-I/O and numpy: one :meth:`RootTracker.update` per frame.
"""

from __future__ import annotations

import functools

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
    speed_window: int = 6  # frames over which that speed is measured (an estimate's jitter averages out)
    moving_speed: float = 0.25  # m/s: a standing foot moving faster has lifted
    lift: float = 0.06  # m: a foot this far above the other's lowest point does not stand
    velocity_tau: float = 0.3  # s: how fast the vertical velocity is drawn to the chain's (with an accelerometer)
    velocity_window: int = 7  # frames of the root's height fitted (a parabola) for the take-off velocity, without
    roll: float = 0.003  # m: a standing foot's contact point this much lower than its anchor takes the anchor
    coast: float = 0.4  # s: with no foot standing (and no flight), the root keeps its pace this long
    strike_gap: float = 0.03  # m: with none standing, a foot this much lower than the other lands at once
    handover: float = 0.02  # m: the other foot this much lower than the one standing takes the weight
    strike_speed: float = 2.5  # m/s: ... and moving slower than this over the floor
    rolling: bool = True  # the rules for real feet (above); False: a foot stands only while it keeps still
    # (the leg fit wants planted feet, whose pivot is a sole point: motion.fit)


@functools.lru_cache(maxsize=16)
def _chains(parents: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's parent (the root its own) and which joints' offsets add up to its place: ``A[j, i]``
    is 1 where ``i`` is ``j`` or an ancestor below the root."""
    n = len(parents)
    a = np.zeros((n, n))
    for j in range(n):
        i = j
        while parents[i] >= 0:
            a[j, i] = 1.0
            i = parents[i]
    return np.array([max(p, 0) for p in parents]), a


def fk_positions(parents, offsets: np.ndarray, world: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """Joint places (J, 3) relative to the root joint, from segment world orientations (J, 4) (X3D
    frame) and each joint's default-pose offset from its parent (J, 3); parents first. Each offset turned
    by its parent's segment at once, then summed along the chains (a loop of 15 small products cost more).
    ``R``: the segments' rotation matrices, when the caller has them."""
    up, chains = _chains(tuple(parents))
    R = quat.to_matrix(world) if R is None else R
    return chains @ np.einsum("jab,jb->ja", R[up], offsets)


@dataclass
class _Foot:
    ankle: int  # the ankle joint, whose segment is the foot
    points: np.ndarray  # (k, 3) contact points in the foot's frame, from the ankle
    stance: bool = False
    still: int = 0  # consecutive still frames
    anchor: np.ndarray | None = None  # the world place of its lowest contact point when it began to stand
    anchor_point: int = 0
    since: float = 0.0  # when it began to stand (the tracker's clock)


@dataclass
class _FrameState:
    """One frame's feet, root-relative (:meth:`RootTracker._frame`)."""

    dt: float
    angular_speed: np.ndarray | None
    contacts: list  # (k, 3) each foot's contact points
    lowest: list  # each foot's lowest point's index
    low: list  # each foot's lowest point (3,)
    heights: np.ndarray
    floor: float
    w: np.ndarray  # each foot's turning, rad/s
    a: np.ndarray  # each foot's specific force off gravity, m/s^2
    high: np.ndarray  # each foot raised above the other
    pelvis_force: float | None
    falling: bool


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
        self._vz: float | None = None  # the vertical velocity, from the pelvis's accelerometer and the chain
        self._up: float | None = None  # the pelvis's vertical specific force at the last frame
        self._prev_root = self.root.copy()
        self._prev_low: list | None = None
        self._places: list = [deque(maxlen=self.options.speed_window + 1) for _ in self._feet]
        self._standing_set: tuple = ()
        self._clock = 0.0
        self._coasting = 0.0  # seconds with no foot standing and no flight
        self._walked = False  # the root's last pace came from standing feet

    @property
    def contact(self) -> list[bool]:
        return [f.stance for f in self._feet]

    def update(self, world: np.ndarray, dt: float | None = None, angular_speed: np.ndarray | None = None,
               force: np.ndarray | None = None, pelvis_up: float | None = None) -> np.ndarray:
        """The root's place after one frame: segment world orientations (J, 4) (X3D frame); ``angular_speed``
        (J,): each segment's sensor's angular speed (rad/s) where known (NaN where not), else from
        the orientations; ``force`` (J,): the magnitude of each sensor's specific force (m/s², NaN
        where unknown); ``pelvis_up``: the root sensor's specific force along the vertical (m/s²)."""
        dt = 1.0 / self.rate if dt is None or dt <= 0 else dt
        fr = self._frame(world, dt, angular_speed, force)
        # the pelvis's vertical acceleration over the frame (the mean of its two ends' specific force, less g)
        lift = None if pelvis_up is None else 0.5 * (pelvis_up + (pelvis_up if self._up is None else self._up)) - GRAVITY
        standing, handed = self._lifts(fr)
        root = self._carried(fr, standing)
        root = self._landings(fr, root, standing, handed)
        standing = [k for k, f in enumerate(self._feet) if f.stance]
        root = self._unsupported(fr, root, standing, lift)
        self._remember(fr, root, standing, lift, pelvis_up)
        return root

    def _frame(self, world: np.ndarray, dt: float, angular_speed, force) -> _FrameState:
        """What one frame's feet are doing, root-relative: their contact points, heights, turning, force."""
        o = self.options
        R = quat.to_matrix(world)
        rel = fk_positions(self.parents, self.offsets, world, R)
        contacts = [rel[f.ankle] + f.points @ R[f.ankle].T for f in self._feet]  # (k, 3) each, root-relative
        lowest = [int(np.argmin(c[:, 1])) for c in contacts]
        low = [c[i] for c, i in zip(contacts, lowest)]
        heights = np.array([p[1] for p in low])
        floor = heights.min() if len(heights) else 0.0
        rates = self._rates(world, dt, angular_speed)
        w = np.array([rates[f.ankle] for f in self._feet])
        a = np.array([0.0 if force is None or np.isnan(force[f.ankle]) else abs(force[f.ankle] - GRAVITY)
                      for f in self._feet])
        pelvis_force = None if force is None or np.isnan(force[0]) else float(force[0])
        falling = o.rolling and pelvis_force is not None and pelvis_force < o.free_fall
        return _FrameState(dt, angular_speed, contacts, lowest, low, heights, floor, w, a, heights - floor > o.lift,
                           pelvis_force, falling)

    def _lifts(self, fr: _FrameState) -> tuple[list[int], int]:
        """1. Standing feet that lift: turning, accelerating, raised, or moving against another standing
        foot (of two, the one that turns and accelerates more is the one that moves). A foot that turns while
        it is the only one standing rolls (heel strike to flat, heel off to the ball): it carries the root
        until another lands, its anchor passing to the point it rolls onto. The pelvis in free fall lifts
        every foot (a run's flight, a jump). Returns the feet still standing and the one the weight passed to
        (-1: none)."""
        o, feet = self.options, self._feet
        carried = sum(f.stance for f in feet) if o.rolling else 2
        handed = -1
        for k, f in enumerate(feet):
            if f.stance and (fr.falling or fr.high[k] or (carried > 1 and (fr.w[k] > o.moving_rate
                                                                          or fr.a[k] > 2 * o.still_force))):
                f.stance, f.anchor, f.still = False, None, 0
        standing = [k for k, f in enumerate(feet) if f.stance]
        if o.rolling and len(standing) == 1 and len(feet) > 1 and not fr.falling:
            # the weight passes: the other foot came lower than the standing one's contact (a heel that strikes
            # as the trailing foot leaves on its toes), which no foot on the floor allows
            k = standing[0]
            j = int(np.argmin(fr.heights))
            if j != k and fr.heights[k] - fr.heights[j] > o.handover:
                feet[k].stance, feet[k].anchor, feet[k].still = False, None, 0
                standing = []
                handed = j
        for k in standing if o.rolling else ():
            f, c = feet[k], fr.contacts[k]
            if fr.lowest[k] != f.anchor_point and c[fr.lowest[k], 1] < c[f.anchor_point, 1] - o.roll:
                # rolled onto another contact point: it is on the floor now, where the anchored one put it
                f.anchor = f.anchor + (c[fr.lowest[k]] - c[f.anchor_point]) * np.array([1, 0, 1])
                f.anchor_point = fr.lowest[k]
        if len(standing) >= 2 and self._prev_low is not None:
            self._apart(fr, standing)
        return standing, handed

    def _apart(self, fr: _FrameState, standing: list[int]) -> None:
        """Two standing feet moving apart: the one that moves lifts (removed from ``standing``)."""
        o, feet = self.options, self._feet
        k, j = standing[:2]
        apart = (fr.low[k] - fr.low[j]) - (self._prev_low[k] - self._prev_low[j])
        if np.hypot(apart[0], apart[2]) / fr.dt <= o.moving_speed:
            return
        # the one that moves: the one that turns and accelerates more, as its sensor says; without a sensor on
        # either (inferred feet, level) the one clearly higher, else the one that has stood longer (in a walk
        # the trailing foot leaves, the one that landed last stays)
        speed, w, a, heights = fr.angular_speed, fr.w, fr.a, fr.heights
        sensed = speed is not None and not np.isnan(speed[feet[k].ankle]) and not np.isnan(speed[feet[j].ankle])
        if sensed and abs((w[k] + a[k]) - (w[j] + a[j])) > 1e-3:
            m = k if w[k] + a[k] > w[j] + a[j] else j
        elif abs(heights[k] - heights[j]) > 0.01:
            m = k if heights[k] > heights[j] else j
        else:
            m = k if feet[k].since <= feet[j].since else j
        feet[m].stance, feet[m].anchor, feet[m].still = False, None, 0
        standing.remove(m)

    def _carried(self, fr: _FrameState, standing: list[int]) -> np.ndarray:
        """2. The root where the standing feet put it (its place as it was without one)."""
        root = self.root.copy()
        if standing:
            feet = self._feet
            horiz = np.mean([feet[k].anchor - fr.contacts[k][feet[k].anchor_point] for k in standing], axis=0)
            root[0], root[2] = horiz[0], horiz[2]
            root[1] = -min(fr.heights[k] for k in standing)
        return root

    def _landings(self, fr: _FrameState, root: np.ndarray, standing: list[int], handed: int) -> np.ndarray:
        """3. Feet that land: calm for two frames, and (another foot standing) still where it puts them; with
        nothing standing, the clearly lowest foot at once."""
        o = self.options
        for k, f in enumerate(self._feet):
            if f.stance:
                continue
            speed = np.nan
            past = self._places[k]
            if past:
                p0, t0 = past[0]
                d = (root + fr.low[k]) - p0
                speed = float(np.hypot(d[0], d[2])) / (self._clock + fr.dt - t0)
            placed = speed if standing else np.nan  # placed by a standing foot: a still foot shows it
            calm = fr.w[k] < o.still_rate and fr.a[k] < o.still_force and not fr.high[k] and (
                np.isnan(placed) or placed < o.still_speed)
            f.still = f.still + 1 if calm else 0
            # With nothing standing and nothing flying, the clearly lowest foot takes the weight at once, where
            # it is: a real heel strikes and rolls (turning fast) for a tenth of a second before it calms (and
            # slow over the floor, the root going on at its pace: a foot swinging through a run's flight is the
            # lower one too)
            struck = (o.rolling and not standing and not fr.falling and len(self._feet) > 1
                      and fr.heights[k] == fr.floor
                      and (np.sort(fr.heights)[1] - fr.floor > o.strike_gap or k == handed)
                      and (np.isnan(speed) or speed < o.strike_speed))
            if f.still >= 2 or struck:
                f.stance = True
                f.since = self._clock
                f.anchor_point = fr.lowest[k]
                place = root + fr.contacts[k][f.anchor_point]
                f.anchor = np.array([place[0], 0.0, place[2]])
                if not standing:
                    root[1] = -fr.heights[k]
        return root

    def _unsupported(self, fr: _FrameState, root: np.ndarray, standing: list[int], lift) -> np.ndarray:
        """4. Nothing stands: a flight (the pelvis in free fall), or the lowest foot on the floor, the root
        keeping its pace a while."""
        o, dt = self.options, fr.dt
        if standing:
            self.flying = False
        elif fr.pelvis_force is not None and fr.pelvis_force < o.free_fall:
            if not self.flying:  # the take-off: the vertical velocity the legs gave it
                self.flying = True
                self.velocity = self._takeoff_velocity(dt)
                if self._vz is not None:
                    self.velocity[1] = self._vz
            v0 = float(self.velocity[1])
            self.velocity[1] += (-GRAVITY if lift is None else lift) * dt
            step = self.velocity * dt
            step[1] = 0.5 * (v0 + self.velocity[1]) * dt
            root = root + step
            root[1] = max(root[1], -fr.floor)  # never under the floor
        else:
            # between one foot's lift and the next one's landing (a real heel strike rolls before it calms)
            # the body goes on as it went, for up to ``coast`` seconds, then stops: the root stood still here,
            # and a captured walk came out a third short
            self._coasting += dt
            if o.rolling and self._coasting <= o.coast and self._walked:
                root[0] += self.velocity[0] * dt
                root[2] += self.velocity[2] * dt
            root[1] = -fr.floor
            self.flying = False
        return root

    def _remember(self, fr: _FrameState, root: np.ndarray, standing: list[int], lift, pelvis_up) -> None:
        """The frame's velocity, the vertical velocity's filter, and what the next frame compares with."""
        o, dt = self.options, fr.dt
        if standing or self.flying:
            self._coasting = 0.0
            self._walked = bool(standing)  # a pace to keep comes from feet, not from a flight
        if not self.flying and (standing or self._coasting > o.coast):
            self.velocity = (root - self._prev_root) / dt
        if lift is not None:
            if self._vz is None or self.flying:
                self._vz = float(self.velocity[1])
            else:
                self._vz += lift * dt
                if standing:  # the chain's height means something only while a foot stands
                    self._vz += min(1.0, dt / o.velocity_tau) * (float(self.velocity[1]) - self._vz)
        self._up = pelvis_up
        self._heights.append((root[1], dt))
        self._prev_root = root.copy()
        self._prev_low = fr.low
        self._clock += dt
        now_standing = tuple(k for k, f in enumerate(self._feet) if f.stance)
        for k, past in enumerate(self._places):
            if now_standing != self._standing_set:
                past.clear()  # placed by other feet now: a new baseline
            past.append((root + fr.low[k], self._clock))
        self._standing_set = now_standing
        self.root = root

    def _rates(self, world: np.ndarray, dt: float, angular_speed: np.ndarray | None) -> np.ndarray:
        """Each segment's angular speed: the sensor's where known, else from the change of its orientation."""
        prev, self._prev_world = self._prev_world, world.copy()
        unknown = None if angular_speed is None else np.isnan(angular_speed)
        if unknown is not None and not unknown.any():
            return angular_speed  # every segment's sensor says it: nothing to estimate
        est = np.zeros(len(world)) if prev is None else quat.angle_between(world, prev) / dt
        return est if unknown is None else np.where(unknown, est, angular_speed)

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
        self._coasting = 0.0
        self._vz = self._up = None
        for f in self._feet:
            f.stance, f.anchor, f.still = False, None, 0
