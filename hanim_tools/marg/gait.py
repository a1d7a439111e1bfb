"""Body motions with a moving root for the simulator: walks (along a line, with turns), a crouch, a jump.

Each is built the way a body moves, not as angles over time: the feet are placed on the floor
(footprints, flat, still while they carry weight), the pelvis moves over them, and the legs reach
from the hips to the feet by inverse kinematics. So the ground truth is physically consistent: a
stance foot does not slide, a foot in stance is on the floor, the root's path is what the legs make
it, and a jump's flight is ballistic. Everything is vectorized over the sample times.

Frames and conventions as the simulator's (:mod:`.sim`): X3D world, Y up, the humanoid facing +Z
and its left at +X; joint-local rotations (w, x, y, z) relative to the parent, identity = the
default pose; the skeleton is given by its default-pose joint offsets (15, 3), so a performer of
other proportions walks with its own legs.

The leg: the thigh's vector ``a`` (hip to knee) and the shank's ``b`` (knee to ankle), in their
segments' frames. A knee flexion ``k`` about the shank's x axis makes ``|a + Rx(k) b| = d`` for the
hip-to-ankle distance ``d``: with ``C = a_y b_y + a_z b_z`` and ``S = a_z b_y - a_y b_z``,
``a · Rx(k) b = C cos k + S sin k = R cos(k - φ)``, solved in closed form. The hip's rotation relative
to the pelvis is then ``Rz(abduction) ⊗ Rx(flexion)``, which puts the leg's vector on the target
direction (two angles, two unknowns), and the ankle takes whatever turns the foot flat and to its
heading. The rebased Andy's knee is bent back a little in the default pose (φ = 9.7°: the leg is
longest at k = φ), so a leg shorter than in the default pose has k > 2φ; each motion starts in the
default pose and first bends the knees to 2φ with the feet where they stand (the pelvis rises 3 mm
and comes back), which keeps every joint's motion smooth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.skeleton import ANDY15, ANDY15_OFFSETS, ANDY15_PARENTS, ankle_height

__all__ = ["Path", "walk", "crouch", "jump", "GRAVITY", "leg_ik"]

GRAVITY = 9.81
_J = {s.joint: s.number for s in ANDY15}
_Y = np.array([0.0, 1.0, 0.0])


def _smooth(x):
    """0 -> 1 smoothly (C2) for x in [0, 1], clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


# -- paths ---------------------------------------------------------------------------------------------------


@dataclass
class Path:
    """A path on the floor from the origin heading +Z: straight pieces ``("line", length)`` and turns
    ``("arc", radius, degrees)`` (positive: to the left, towards +X)."""

    pieces: tuple

    @property
    def length(self) -> float:
        return float(sum(p[1] if p[0] == "line" else p[1] * np.radians(abs(p[2])) for p in self.pieces))

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 3) on the floor (y = 0) and headings (N,) (radians about +Y from +Z) at arc
        lengths ``s`` (clamped to the path)."""
        raw = np.asarray(s, dtype=float)
        s = np.clip(raw, 0.0, self.length)
        pos = np.zeros((len(s), 3))
        head = np.zeros(len(s))
        start, h0, p0 = 0.0, 0.0, np.zeros(3)
        for piece in self.pieces:
            if piece[0] == "line":
                n = piece[1]
                sel = (s >= start) & (s <= start + n)
                u = s[sel] - start
                fwd = np.array([np.sin(h0), 0.0, np.cos(h0)])
                pos[sel] = p0 + u[:, None] * fwd
                head[sel] = h0
                p1, h1 = p0 + n * fwd, h0
            else:
                r, deg = piece[1], piece[2]
                turn = np.radians(deg)
                n = r * abs(turn)
                sel = (s >= start) & (s <= start + n)
                u = s[sel] - start
                side = 1.0 if deg > 0 else -1.0
                left = np.array([np.cos(h0), 0.0, -np.sin(h0)])  # +X side when heading +Z
                centre = p0 + side * r * left
                ang = h0 + side * u / r
                # a point on the circle: centre - side * r * left(ang)
                pos[sel] = centre - side * r * np.stack([np.cos(ang), np.zeros_like(ang), -np.sin(ang)], axis=1)
                head[sel] = ang
                h1 = h0 + side * n / r
                p1 = centre - side * r * np.array([np.cos(h1), 0.0, -np.sin(h1)])
            start += n
            p0, h0 = p1, h1
        beyond = raw - s  # before the start or past the end: straight on along the heading there
        pos += beyond[:, None] * np.stack([np.sin(head), np.zeros_like(head), np.cos(head)], axis=1)
        return pos, head


def _yaw(heading: np.ndarray) -> np.ndarray:
    return quat.from_axis_angle(np.broadcast_to(_Y, (*np.shape(heading), 3)), heading)


# -- the legs ------------------------------------------------------------------------------------------------


def leg_ik(hip: np.ndarray, ankle: np.ndarray, pelvis: np.ndarray, thigh: np.ndarray, shank: np.ndarray):
    """Hip (relative to the pelvis) and knee rotations (N, 4) that put the ankle at ``ankle`` (N, 3),
    world) from the hip at ``hip`` (N, 3), with the pelvis's world orientation ``pelvis`` (N, 4); the
    thigh and shank vectors in their own frames. Raises HanimError when the ankle is out of reach."""
    a, b = np.asarray(thigh, float), np.asarray(shank, float)
    d = quat.rotate(quat.conjugate(pelvis), ankle - hip)  # the target in the pelvis's frame
    dist2 = np.sum(d * d, axis=1)
    C = a[1] * b[1] + a[2] * b[2]
    S = a[2] * b[1] - a[1] * b[2]
    R = np.hypot(C, S)
    val = (dist2 - a @ a - b @ b) / 2.0 / R
    if np.any(val > 1.0 + 1e-9):
        far = float(np.sqrt(dist2.max()))
        raise HanimError(f"the simulated leg cannot reach its foot ({far:.3f} m from the hip, the leg is "
                         f"{np.linalg.norm(a + b):.3f} m)")
    k = np.arctan2(S, C) + np.arccos(np.clip(val, -1.0, 1.0))  # the knee bent forward, k >= phi
    return _hip_for(d, k, a, b)


def knee_for(thigh: np.ndarray, shank: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Knee flexions that go from the default pose (``w`` 0) to the start of the IK branch (``w`` 1: 2φ)."""
    a, b = np.asarray(thigh, float), np.asarray(shank, float)
    return 2 * np.arctan2(a[2] * b[1] - a[1] * b[2], a[1] * b[1] + a[2] * b[2]) * np.asarray(w, float)


def leg_length(thigh: np.ndarray, shank: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Hip-to-ankle distance at knee flexion ``k``."""
    a, b = np.asarray(thigh, float), np.asarray(shank, float)
    k = np.asarray(k, float)
    ck, sk = np.cos(k), np.sin(k)
    v = np.stack([np.full_like(k, a[0] + b[0]), a[1] + b[1] * ck - b[2] * sk, a[2] + b[1] * sk + b[2] * ck], axis=-1)
    return np.linalg.norm(v, axis=-1)


def _hip_for(d: np.ndarray, k: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Hip and knee rotations for knee flexion ``k`` with the leg pointing at ``d`` (pelvis frame)."""
    ck, sk = np.cos(k), np.sin(k)
    v = np.stack([np.full_like(k, a[0] + b[0]), a[1] + b[1] * ck - b[2] * sk, a[2] + b[1] * sk + b[2] * ck], axis=1)
    # flexion about x: vy sin f + vz cos f = d_z
    rp = np.hypot(v[:, 1], v[:, 2])
    psi = np.arctan2(v[:, 2], v[:, 1])
    s = np.arcsin(np.clip(d[:, 2] / rp, -1.0, 1.0))
    # vy sin f + vz cos f = rp sin(f + psi): two solutions; the hip's is the smaller turn
    f1, f2 = np.angle(np.exp(1j * (s - psi))), np.angle(np.exp(1j * (np.pi - s - psi)))
    f = np.where(np.abs(f1) <= np.abs(f2), f1, f2)
    cf, sf = np.cos(f), np.sin(f)
    w = np.stack([v[:, 0], v[:, 1] * cf - v[:, 2] * sf, v[:, 1] * sf + v[:, 2] * cf], axis=1)
    ab = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(w[:, 1], w[:, 0])
    x, z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    hip_q = quat.multiply(quat.from_axis_angle(np.broadcast_to(z, (len(k), 3)), ab),
                          quat.from_axis_angle(np.broadcast_to(x, (len(k), 3)), f))
    knee_q = quat.from_axis_angle(np.broadcast_to(x, (len(k), 3)), k)
    return hip_q, knee_q


def _pose(n: int, offsets, pelvis_pos, pelvis_q, feet: dict[str, tuple[np.ndarray, np.ndarray]],
          arms: np.ndarray | None = None, spine_yaw: np.ndarray | None = None, knees: np.ndarray | None = None,
          frozen: np.ndarray | None = None, elbows: np.ndarray | None = None):
    """Joint-local rotations (n, 15, 4) and the root's displacement (n, 3) for a pelvis pose and the feet:
    ``feet[side] = (ankle positions (n, 3), foot world orientations (n, 4))``. ``knees`` (n,): where not
    NaN, the knee flexion to use (the hip then points the leg at the ankle: the pelvis height must fit,
    :func:`_settle`); ``frozen`` (n,) bool: samples where each leg keeps the last pose before (a flight)."""
    off = np.asarray(offsets, dtype=float)
    local = quat.identity((n, 15))
    local[:, 0] = pelvis_q
    for side in ("l", "r"):
        hip_j, knee_j, ankle_j = _J[f"{side}_hip"], _J[f"{side}_knee"], _J[f"{side}_ankle"]
        hip = pelvis_pos + quat.rotate(pelvis_q, off[hip_j])
        ankle, foot_q = feet[side]
        a, b = off[knee_j], off[ankle_j]
        free = np.zeros(n, dtype=bool) if knees is None else ~np.isnan(knees)
        if frozen is not None:
            free &= ~frozen
        ik = ~free if frozen is None else ~free & ~frozen
        hq, kq = quat.identity((n,)), quat.identity((n,))
        if ik.any():
            hq[ik], kq[ik] = leg_ik(hip[ik], ankle[ik], pelvis_q[ik], a, b)
        if free.any():
            d = quat.rotate(quat.conjugate(pelvis_q[free]), ankle[free] - hip[free])
            hq[free], kq[free] = _hip_for(d, knees[free], a, b)
        if frozen is not None and frozen.any():
            last = np.maximum.accumulate(np.where(~frozen, np.arange(n), 0))
            hq[frozen], kq[frozen] = hq[last[frozen]], kq[last[frozen]]
        shank_world = quat.multiply(quat.multiply(pelvis_q, hq), kq)
        aq = quat.multiply(quat.conjugate(shank_world), foot_q)
        if frozen is not None and frozen.any():
            aq[frozen] = aq[last[frozen]]
        local[:, hip_j], local[:, knee_j], local[:, ankle_j] = hq, kq, aq
    if spine_yaw is not None:
        local[:, _J["vl5"]] = _yaw(spine_yaw)
        local[:, _J["skullbase"]] = _yaw(-spine_yaw * 0.5)
    if arms is not None:
        x = np.array([1.0, 0.0, 0.0])
        for side, sign in (("l", 1.0), ("r", -1.0)):
            local[:, _J[f"{side}_shoulder"]] = quat.from_axis_angle(np.broadcast_to(x, (n, 3)), sign * arms)
            bend = np.full(n, -0.25) if elbows is None else elbows
            local[:, _J[f"{side}_elbow"]] = quat.from_axis_angle(np.broadcast_to(x, (n, 3)), bend)
    return quat.normalize(local), pelvis_pos - off[0]


def _rest_feet(offsets) -> dict[str, np.ndarray]:
    """Each ankle's position in the default pose (the root at its offset)."""
    off = np.asarray(offsets, dtype=float)
    return {s: off[0] + off[_J[f"{s}_hip"]] + off[_J[f"{s}_knee"]] + off[_J[f"{s}_ankle"]] for s in ("l", "r")}


# -- walking ---------------------------------------------------------------------------------------------


@dataclass
class _Gait:
    """A walk: the pelvis's progress in strides ``c(t)`` and each foot's stance and swing intervals."""

    path: Path
    stride: float
    speed: float
    start: float
    ramp: float
    strides: int

    def __post_init__(self) -> None:
        # Speed ramps up and down smoothly; the walk ends with the pelvis over both feet at `strides`.
        cruise = self.strides * self.stride / self.speed - self.ramp
        if cruise < 0:
            raise HanimError("the path is too short for a walk")
        self.end = self.start + cruise + 2 * self.ramp
        grid = np.linspace(self.start, self.end, 20001)
        v = self.speed * np.minimum(_smooth((grid - self.start) / self.ramp), _smooth((self.end - grid) / self.ramp))
        dist = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * np.diff(grid))])
        self._grid, self._c = grid, dist / dist[-1] * self.strides
        self._v = v

    def c(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self._grid, self._c, left=0.0, right=float(self.strides))

    def v(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self._grid, self._v, left=0.0, right=0.0)

    def footprints(self, side: str) -> list[tuple[float, float, float]]:
        """(c when the foot lands, c when it lifts, arc length of its footprint) for each step of a foot;
        the first stands from the start, the last to the end."""
        K, inf = self.strides, float("inf")
        if side == "l":  # stance k: [k - 0.3, k + 0.3] on footprint k strides
            return [(-inf, 0.3, 0.0)] + [(k - 0.3, k + 0.3, k * self.stride) for k in range(1, K)] + \
                [(K - 0.3, inf, K * self.stride)]
        # the right foot: its first step a short one, then stance k: [k + 0.2, k + 0.8] on k + 0.5 strides
        steps = [(-inf, 0.0, 0.0)] + [(k + 0.2, k + 0.8, (k + 0.5) * self.stride) for k in range(0, K)]
        return steps + [(K - 0.05, inf, K * self.stride)]

    def foot(self, side: str, t: np.ndarray, lateral: float, ahead: float = 0.0):
        """A foot's point under its ankle (N, 3) on or above the floor, its heading (N,) and whether it
        stands (N,); footprints ``lateral`` metres to the side of the path and ``ahead`` in front."""
        c = self.c(t)
        steps = self.footprints(side)
        sole = np.zeros((len(t), 3))
        head = np.zeros(len(t))
        stance = np.zeros(len(t), dtype=bool)
        for (land, lift, s), (nland, _, ns) in zip(steps, steps[1:] + [(None, None, None)]):
            sel = (c >= land) & (c <= lift)
            p, h = self._placed(np.full(int(sel.sum()), s + ahead), lateral)
            sole[sel], head[sel], stance[sel] = p, h, True
            if nland is None:
                continue
            sw = (c > lift) & (c < nland)
            if sw.any():
                u = (c[sw] - lift) / (nland - lift)
                pa, ha = self._placed(np.full(int(sw.sum()), s + ahead), lateral)
                pb, hb = self._placed(np.full(int(sw.sum()), ns + ahead), lateral)
                e = _smooth(u)
                sole[sw] = pa + (pb - pa) * e[:, None]
                sole[sw, 1] = 0.07 * np.sin(np.pi * u) ** 2
                head[sw] = ha + (np.angle(np.exp(1j * (hb - ha)))) * e
        return sole, head, stance

    def _placed(self, s: np.ndarray, lateral: float) -> tuple[np.ndarray, np.ndarray]:
        pos, head = self.path.at(s)
        left = np.stack([np.cos(head), np.zeros_like(head), -np.sin(head)], axis=1)
        return pos + lateral * left, head


def walk(t: np.ndarray, offsets=ANDY15_OFFSETS, path: Path | None = None, speed: float = 0.9,
         stride: float | None = None, start: float = 1.0):
    """A walk along ``path`` (default 12 m straight): (local (N, 15, 4), root displacement (N, 3),
    stance (N, 2) of the left and right foot). The performer stands ``start`` seconds, walks, and stands
    again at the end with the feet side by side. Stride (a foot's step) the leg's length by default."""
    t = np.asarray(t, dtype=float)
    off = np.asarray(offsets, dtype=float)
    path = path or Path((("line", 12.0),))
    leg = float(np.linalg.norm(off[_J["l_knee"]]) + np.linalg.norm(off[_J["l_ankle"]]))
    stride = stride or 1.0 * leg
    strides = max(2, int(path.length / stride))
    stride = path.length / strides
    gait = _Gait(path, stride, speed, start, ramp=1.2, strides=strides)
    rest = _rest_feet(off)
    h_ankle = ankle_height(off)
    c = gait.c(t)
    v = gait.v(t) / speed
    feet, stance = {}, []
    for side in ("l", "r"):
        sole, head, st = gait.foot(side, t, rest[side][0], rest[side][2] - off[0, 2])
        feet[side] = (sole + np.array([0.0, h_ankle, 0.0]), _yaw(head))
        stance.append(st)
    s_pelvis = c * stride
    ppos, phead = path.at(s_pelvis)
    # The pelvis: lower while walking (the feet stay flat, so the legs need the room), highest over a
    # stance foot; it turns a little with the steps, and the trunk turns back.
    drop = 0.075 * leg / 0.797
    height = off[0, 1] - drop * v + 0.012 * v * np.cos(4 * np.pi * c)
    pelvis_pos = ppos + height[:, None] * _Y
    swing = np.radians(4.0) * v * np.sin(2 * np.pi * c)
    pelvis_q = _yaw(phead + swing)
    arms = np.radians(18.0) * v * np.sin(2 * np.pi * c)
    t2 = min(0.8, start - 0.1)
    pelvis_pos, knees = _settle(t, off, pelvis_pos, feet["l"][0], 0.2, t2)
    elbows = -0.25 * _smooth((t - 0.2) / (t2 - 0.2))  # from the default pose, as the knees
    local, root = _pose(len(t), off, pelvis_pos, pelvis_q, feet, arms=arms, spine_yaw=-swing, knees=knees,
                        elbows=elbows)
    return local, root, np.stack(stance, axis=1)


def crouch(t: np.ndarray, offsets=ANDY15_OFFSETS, depth: float = 0.3):
    """Stand 1.5 s, go down ``depth`` metres in 1.5 s, hold 1.5 s, rise in 1.5 s, stand."""
    t = np.asarray(t, dtype=float)
    off = np.asarray(offsets, dtype=float)
    down = depth * (_smooth((t - 1.5) / 1.5) - _smooth((t - 4.5) / 1.5))
    return _standing(t, off, down)


def jump(t: np.ndarray, offsets=ANDY15_OFFSETS, height: float = 0.2, dip: float = 0.18, leave: float = 0.06):
    """Stand 1.5 s, dip ``dip`` metres, push off, fly (ballistic: the body rises ``height`` metres), land
    and absorb, stand up again: (local, root displacement, stance). The feet leave the floor with the
    pelvis ``leave`` metres below its standing height and the knees still bent (flat feet cannot push
    to a straight leg), keep that pose in the air, and land in it."""
    t = np.asarray(t, dtype=float)
    off = np.asarray(offsets, dtype=float)
    v0 = np.sqrt(2 * GRAVITY * height)
    t_dip, t_push = 1.5, 2.2
    rise = dip - leave
    T = 0.15  # push-off: from the dip (at rest) to the take-off height at v0, a cubic in time
    b = (v0 * T - 2 * rise) / T ** 3
    a = (3 * rise - v0 * T) / T ** 2
    t_off = t_push + T
    flight = 2 * v0 / GRAVITY
    t_land = t_off + flight
    absorb, depth = 0.25, 0.15
    y = np.zeros_like(t)
    sel = (t >= t_dip) & (t < t_push)
    y[sel] = -dip * _smooth((t[sel] - t_dip) / (t_push - t_dip))
    sel = (t >= t_push) & (t < t_off)
    tau = t[sel] - t_push
    y[sel] = -dip + a * tau ** 2 + b * tau ** 3
    air = (t >= t_off) & (t < t_land)
    tau = t[air] - t_off
    y[air] = -leave + v0 * tau - GRAVITY * tau ** 2 / 2
    sel = (t >= t_land) & (t < t_land + absorb)
    tau = t[sel] - t_land  # from (-leave, -v0) to (-depth, 0): a cubic
    drop = depth - leave
    ba = (2 * drop - v0 * absorb) / absorb ** 3  # y = -leave - v0 tau + aa tau^2 + ba tau^3
    aa = (v0 * absorb - drop - ba * absorb ** 3) / absorb ** 2
    y[sel] = -leave - v0 * tau + aa * tau ** 2 + ba * tau ** 3
    sel = t >= t_land + absorb
    y[sel] = -depth * (1 - _smooth((t[sel] - t_land - absorb) / 0.8))
    return _standing(t, off, -y, air, leave)


def _settle(t: np.ndarray, off: np.ndarray, pelvis_pos: np.ndarray, ankle_l: np.ndarray,
            t1: float = 0.2, t2: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """The knees bend from the default pose to the IK branch (:func:`knee_for`) between ``t1`` and ``t2``
    with the feet where they are, and the pelvis's height follows the legs' length: (pelvis positions,
    knee flexions, NaN where the IK decides)."""
    w = _smooth((t - t1) / (t2 - t1))
    before = t < t2
    knees = np.full(len(t), np.nan)
    a, b = off[_J["l_knee"]], off[_J["l_ankle"]]
    knees[before] = knee_for(a, b, w[before])
    hip = pelvis_pos[before] + off[_J["l_hip"]]  # the pelvis level and facing +Z before the motion
    d = ankle_l[before] - hip
    horiz = d[:, 0] ** 2 + d[:, 2] ** 2
    length = leg_length(a, b, knees[before])
    pelvis_pos = pelvis_pos.copy()
    pelvis_pos[before, 1] = ankle_l[before, 1] + np.sqrt(length ** 2 - horiz) - off[_J["l_hip"], 1]
    return pelvis_pos, knees


def _standing(t: np.ndarray, off: np.ndarray, down: np.ndarray, air: np.ndarray | None = None,
              leave: float = 0.0):
    """The feet where they stand in the default pose (flat, facing +Z) and the pelvis ``down`` metres
    lower; in the ``air`` the legs keep the pose they had as they left the floor with the pelvis
    ``leave`` metres down, and the feet come with the body."""
    n = len(t)
    rest = _rest_feet(off)
    legs_down = down.copy()
    if air is not None:
        legs_down[air] = leave  # the pose of the take-off, the same for every sample in the air
    pelvis_pos = np.tile(off[0], (n, 1)) - legs_down[:, None] * _Y
    pelvis_q = quat.identity((n,))
    pelvis_pos, knees = _settle(t, off, pelvis_pos, np.tile(rest["l"], (n, 1)))
    feet = {s: (np.tile(rest[s], (n, 1)), quat.identity((n,))) for s in ("l", "r")}
    local, root = _pose(n, off, pelvis_pos, pelvis_q, feet, knees=knees)
    if air is not None:
        root[air, 1] = -down[air]
    on = np.ones((n, 2), dtype=bool) if air is None else np.repeat(~air[:, None], 2, axis=1)
    return local, root, on


def check_parents() -> None:  # pragma: no cover - the skeleton's order is what _pose assumes
    assert ANDY15_PARENTS[_J["l_knee"]] == _J["l_hip"]
