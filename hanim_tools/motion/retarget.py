"""Captured motion onto any H-Anim humanoid: joints matched by name, the rest poses aligned by each
bone's direction, the root's path scaled by leg length.

**Matching.** A target joint takes the source joint of its own H-Anim name (1.1 or 2.0) where the
source has one; then the conventions real files use, through :func:`canonical`: H-Anim's, Unity's
HumanBodyBones (``LeftUpperLeg``), Mixamo's (``mixamorig:LeftUpLeg``), CMU's (``LHipJoint``,
``LowerBack``), Blender's (``thigh.L``, ``upper_arm.R``) and the Bandai Namco set (``UpperLeg_L``): the
side from a prefix or suffix, the limb from a table of synonyms. The torso is matched as a chain, not by
name: the source's joints from the hips to the head are paired in order with the humanoid's (its
``vl5`` or ``vl1``, ``vt``, ``vc`` joints), since ``Spine`` is the lowest vertebra in Mixamo's files and a
middle one in CMU's. A caller's ``mapping`` (target -> source) comes first of all. A target joint with no
source follows its parent (its local rotation stays the rest's); source joints with no target are
dropped, their rotations still carried by the world orientations of the joints below them.

**Rest alignment.** Each target joint's world orientation is its source joint's times a constant:
``W_k(t) = G_j(t) ⊗ Q_k``, with ``Q_k = G_j(ref)⁻¹ ⊗ R_k``, where ``R_k`` is the target's orientation that
matches the source at a reference pose: the root turned so its spine and its hip line (from left to
right hip) lie as the source's, each other joint turned from its parent's by the shortest rotation that
lays its bone (to its matched child, or its segment's far point for a leaf) along the source's, or, where
it has a left and a right child (the chest and its shoulders), so that both its bone and the line between
them do. The reference is the source's rest pose (every channel zero) when that is a person's pose (no
bone more than 120° from the humanoid's: a T-pose, an A-pose, the humanoid's own default pose), and
otherwise the frame of the clip nearest the humanoid's default pose (files whose rest lays every bone
along an axis, as the Bandai Namco set does). So a T-pose clip drives an arms-down humanoid, and a clip
written from a humanoid reads back onto it exactly.

**The root's path.** The source root's world place, in metres (:func:`~.bvh_reader.guess_unit` or the
caller's unit), times the ratio of the humanoid's leg length (hip to knee to ankle) to the source's: the
humanoid walks the source's steps at its own size, its feet on the floor (``y = 0`` in both).

Quaternions are (w, x, y, z), Hamilton, active; the BVH world is taken as X3D's (Y up; the humanoid's
heading in the clip is the source's).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.humanoid.bones import end_site, humanoid_scale, skeleton_of
from hanim_tools.humanoid.model import Humanoid
from hanim_tools.motion.bvh_reader import UNITS, Bvh, guess_unit
from hanim_tools.motion.clip import Clip
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS, children_of, sole_points, to_hanim11, world_pose

__all__ = ["canonical", "retarget", "RetargetReport", "Target", "target_of", "skeleton_target", "pose_of",
           "MAX_REST_SWING"]

MAX_REST_SWING = np.radians(120.0)

# limb synonyms (lower case, separators removed) -> the H-Anim 1.1 joint without its side
_LIMBS: dict[str, str] = {}
for _base, _words in {
    "hip": ("upleg", "upperleg", "thigh", "hip", "femur", "legupper", "thighbone"),
    "knee": ("leg", "lowerleg", "lowleg", "shin", "calf", "knee", "tibia", "leglower", "crus"),
    "ankle": ("foot", "ankle", "talocrural"),
    "metatarsophalangeal_2": ("toebase", "toes", "toe", "ball", "metatarsophalangeal2"),
    "sternoclavicular": ("shoulder", "clavicle", "collar", "collarbone", "sternoclavicular"),
    "shoulder": ("arm", "upperarm", "humerus", "armupper"),
    "elbow": ("forearm", "lowerarm", "elbow", "armlower", "radius"),
    "wrist": ("hand", "wrist", "radiocarpal"),
}.items():
    for _w in _words:
        _LIMBS[_w] = _base
_ROOT_WORDS = ("hips", "hip", "pelvis", "humanoidroot")
_HEAD_WORDS = ("head", "skull", "skullbase")
_NECK = re.compile(r"neck", re.IGNORECASE)
_PREFIX = re.compile(r"^.*[:|]")  # a namespace (mixamorig:, Armature|)


def _words(name: str) -> tuple[str | None, str]:
    """A joint name's side ("l", "r" or None) and its base, lower case without separators."""
    n = _PREFIX.sub("", name.strip())
    n = re.sub(r"^mixamorig\d*_?", "", n, flags=re.IGNORECASE)
    side = None
    m = re.match(r"^(Left|Right)(?=[A-Z_ .\-]|$)", n) or re.match(r"^(left|right)[_ .\-]", n, re.IGNORECASE)
    if m:
        side, n = m.group(1)[0].lower(), n[m.end():]
    else:
        m = re.search(r"([_ .\-])(l|r|left|right)$", n, re.IGNORECASE) or re.search(r"(Left|Right)$", n)
        if m and m.start() > 0:
            side, n = m.group(2 if m.lastindex and m.lastindex >= 2 else 1)[0].lower(), n[:m.start()]
        else:
            m = re.match(r"^([lrLR])[_ .\-]", n) or re.match(r"^([LR])(?=[A-Z])", n)
            if m:
                side, n = m.group(1).lower(), n[m.end():]
    base = re.sub(r"[_ .\-]", "", n).lower()
    return side, base


def canonical(name: str) -> str | None:
    """The H-Anim 1.1 name of a joint named in any of the conventions of the module's tables, or None:
    ``mixamorig:LeftForeArm`` -> ``l_elbow``, ``UpperLeg_R`` -> ``r_hip``, ``thigh.L`` -> ``l_hip``,
    ``Hips`` -> ``HumanoidRoot``, ``Head`` -> ``skullbase``. Spine and neck joints are matched as a chain
    (:func:`retarget`), not here."""
    direct = to_hanim11(name.strip())
    if re.fullmatch(r"[lr]_[a-z0-9_]+|HumanoidRoot|sacroiliac|skullbase|v[lct]\d+", direct):
        return direct
    side, base = _words(name)
    base = re.sub(r"\d+$", "", base) if base.rstrip("0123456789") in ("toe", "foot") else base
    if side is not None:
        limb = _LIMBS.get(base)
        if limb is None and base.endswith("joint"):
            return None  # CMU's LHipJoint: the pelvis's offset to the hip, no H-Anim joint
        return f"{side}_{limb}" if limb else None
    if base in _ROOT_WORDS:
        return "HumanoidRoot"
    if base in _HEAD_WORDS:
        return "skullbase"
    return None


@dataclass
class Target:
    """A humanoid's skeleton as the retargeter needs it: joint names (as the humanoid has them) with
    their H-Anim 1.1 forms, parents, each joint's place in the default pose (J, 3, metres, the humanoid's
    frame), and each leaf's bone direction (its segment's far point; (J, 3), zero where none)."""

    names: list[str]
    parents: list[int]
    places: np.ndarray
    leaf_dirs: np.ndarray

    @property
    def h11(self) -> list[str]:
        return [to_hanim11(n) for n in self.names]


def target_of(h: Humanoid) -> Target:
    """The :class:`Target` of a rebased humanoid in the local layout."""

    names, parents, offsets = skeleton_of(h)
    s = humanoid_scale(h)
    places = np.zeros_like(offsets)
    for k, p in enumerate(parents):
        places[k] = offsets[k] * s + (places[p] if p >= 0 else 0.0)
    joints = list(h.root.walk())
    leaf = np.zeros_like(places)
    has_child = {p for p in parents if p >= 0}
    for k, j in enumerate(joints):
        if k not in has_child and j.segment is not None and j.segment.vertex_count:
            leaf[k] = end_site(j, quat.identity(), s)
    return Target(names, parents, places, leaf)


def skeleton_target(offsets) -> Target:
    """The :class:`Target` of the 15-joint skeleton of ``offsets`` (15, 3, metres; a performer's
    proportions, :meth:`~.proportions.BodyDescription.offsets`), which has no segments: each foot's bone
    to its toe's sole point, each hand's along its forearm, the head's straight up."""
    off = np.asarray(offsets, dtype=float)
    names, parents = list(ANDY15_NAMES), list(ANDY15_PARENTS)
    places = np.zeros_like(off)
    for k, p in enumerate(parents):
        places[k] = off[k] + (places[p] if p >= 0 else 0.0)
    leaf = np.zeros_like(places)
    toe = sole_points(off)[1]
    for side in "lr":
        leaf[names.index(f"{side}_ankle")] = toe
        w, e = names.index(f"{side}_wrist"), names.index(f"{side}_elbow")
        leaf[w] = places[w] - places[e]
    leaf[names.index("skullbase")] = (0.0, 0.2, 0.0)
    return Target(names, parents, places, leaf)


@dataclass
class RetargetReport:
    """What :func:`retarget` did: ``matched`` (target, source) pairs, ``dropped`` source joints,
    ``inferred`` target joints that follow their parent, ``reference`` ("rest" or "frame N"), the source's
    ``unit`` and the root path's ``scale`` (metres of the humanoid per unit of the file)."""

    matched: list[tuple[str, str]] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    inferred: list[str] = field(default_factory=list)
    reference: str = "rest"
    unit: str = "cm"
    scale: float = 1.0

    def lines(self) -> list[str]:
        out = [f"matched {len(self.matched)}: " + ", ".join(f"{t} <- {s}" for t, s in self.matched)]
        if self.inferred:
            out.append(f"following their parent ({len(self.inferred)}): {', '.join(self.inferred)}")
        if self.dropped:
            out.append(f"dropped ({len(self.dropped)}): {', '.join(self.dropped)}")
        out.append(f"rest aligned at the source's {self.reference}; lengths in {self.unit}, the root's path "
                   f"scaled by {self.scale:.4g} m per unit")
        return out


def _path(parents: list[int], a: int, b: int) -> list[int] | None:
    """The joints from ``a`` down to ``b`` (both included), or None when b is not below a."""
    out = [b]
    while out[-1] != a:
        p = parents[out[-1]]
        if p < 0:
            return None
        out.append(p)
    return out[::-1]


def _match(src: Bvh, tgt: Target, mapping: Mapping[str, str]) -> dict[int, int]:
    """target joint -> source joint."""
    sname = {n: k for k, n in enumerate(src.names)}
    out: dict[int, int] = {}
    taken: set[int] = set()
    for k, n in enumerate(tgt.names):
        m = mapping.get(n) or mapping.get(to_hanim11(n))
        if m is not None:
            if m not in sname:
                raise HanimError(f"the map names {m!r} for {n}, which the clip does not have")
            out[k] = sname[m]
            taken.add(sname[m])
    canon = [canonical(n) for n in src.names]
    # a ROOT above the hips (joint_Root) is no joint of the body
    by_canon: dict[str, int] = {}
    for j, c in enumerate(canon):
        if c is not None and c not in by_canon:
            by_canon[c] = j
    if "HumanoidRoot" not in by_canon:
        by_canon["HumanoidRoot"] = 0
    h11 = tgt.h11
    for k, n in enumerate(h11):
        if k in out:
            continue
        j = by_canon.get(n)
        if j is not None and j not in taken:
            out[k] = j
            taken.add(j)
    # the torso as a chain: source joints between the root and the head, paired in order with the target's
    t_root, s_root = 0, out.get(0, by_canon["HumanoidRoot"])
    t_head = h11.index("skullbase") if "skullbase" in h11 else None
    s_head = out.get(t_head) if t_head is not None else None
    if t_head is not None and s_head is not None:
        tp = _path(tgt.parents, t_root, t_head)
        sp = _path(src.parents, s_root, s_head)
        if tp and sp:
            for pick in (lambda n: not re.match(r"vc\d", n), lambda n: bool(re.match(r"vc\d", n))):
                tj = [k for k in tp[1:-1] if k not in out and pick(h11[k])]
                neck_src = pick("vc1")
                sj = [j for j in sp[1:-1] if j not in taken and bool(_NECK.search(src.names[j])) == neck_src]
                if not tj or not sj:
                    continue
                for i, k in enumerate(tj):
                    j = sj[round(i * (len(sj) - 1) / max(len(tj) - 1, 1))] if len(tj) > 1 else sj[0]
                    if j not in taken:
                        out[k] = j
                        taken.add(j)
    # every match must keep the hierarchy's order: a target joint's source below its target parent's
    for k in sorted(out):
        p = tgt.parents[k]
        while p >= 0 and p not in out:
            p = tgt.parents[p]
        if p >= 0 and _path(src.parents, out[p], out[k]) is None:
            raise HanimError(f"{src.filename}: {tgt.names[k]} <- {src.names[out[k]]} is not below "
                             f"{tgt.names[p]} <- {src.names[out[p]]} in the clip: map them with --map")
    return out


def _frame(a1: np.ndarray, a2: np.ndarray) -> np.ndarray | None:
    """An orthonormal frame (3, 3; columns) from a primary and a secondary direction, or None."""
    n1 = np.linalg.norm(a1)
    if n1 < 1e-9:
        return None
    e1 = a1 / n1
    s = a2 - np.dot(a2, e1) * e1
    ns = np.linalg.norm(s)
    if ns < 1e-6 * max(np.linalg.norm(a2), 1e-12) or ns < 1e-9:
        return None
    e2 = s / ns
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def _align(t1, t2, s1, s2) -> tuple[np.ndarray, float] | None:
    """The rotation taking directions (t1, t2) onto (s1, s2), as frames, and its angle."""
    ft, fs = _frame(t1, t2), _frame(s1, s2)
    if ft is None or fs is None:
        return None
    q = quat.from_matrix(fs @ ft.T)
    return q, float(2 * np.arccos(np.clip(abs(q[0]), 0, 1)))


class _Solve:
    """The target's orientations R (J, 4) matching one source pose (world places P (Js, 3))."""

    def __init__(self, tgt: Target, match: dict[int, int], src_children: list[list[int]], src: Bvh, unit_scale):
        self.tgt, self.match, self.src = tgt, match, src
        self.tchildren = children_of(tgt.parents)
        self.src_children = src_children

    def _matched_children(self, k: int) -> list[int]:
        """The target joint's nearest matched descendants, one per child branch."""
        out = []
        for c in self.tchildren[k]:
            stack = [c]
            while stack:
                j = stack.pop()
                if j in self.match:
                    out.append(j)
                else:
                    stack.extend(self.tchildren[j])
        return out

    def _source_leaf(self, j: int, G: np.ndarray, P: np.ndarray) -> np.ndarray | None:
        """A source joint's bone without a matched child: to its first child, or its End Site."""
        for c in self.src_children[j]:
            d = P[c] - P[j]
            if np.linalg.norm(d) > 1e-9:
                return d
        end = self.src.ends.get(j)
        if end is not None and np.linalg.norm(end) > 1e-9:
            return quat.rotate(G[j], end)
        return None

    def __call__(self, G: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, float]:
        """Target world orientations (J, 4) at the source pose (world orientations G (Js, 4), places P),
        and the largest bone swing it took."""
        tgt, match = self.tgt, self.match
        h11 = tgt.h11
        R = np.tile(quat.identity(), (len(tgt.names), 1))
        worst = 0.0
        for k, p in enumerate(tgt.parents):
            Rp = R[p] if p >= 0 else quat.identity()
            if k not in match:
                R[k] = Rp
                continue
            j = match[k]
            kids = self._matched_children(k)
            central = [c for c in kids if not re.match(r"[lr]_", h11[c])]
            sided = {h11[c]: c for c in kids if re.match(r"[lr]_", h11[c])}
            pair = next(((sided[n], sided["r" + n[1:]]) for n in sorted(sided)
                         if n.startswith("l_") and "r" + n[1:] in sided), None)
            if central:
                t1 = tgt.places[central[0]] - tgt.places[k]
                s1 = P[match[central[0]]] - P[j]
            elif kids:
                t1 = np.mean([tgt.places[c] - tgt.places[k] for c in kids], axis=0)
                s1 = np.mean([P[match[c]] - P[j] for c in kids], axis=0)
            else:
                t1, s1 = tgt.leaf_dirs[k], self._source_leaf(j, G, P)
                if s1 is None or np.linalg.norm(t1) < 1e-9:
                    R[k] = Rp
                    continue
            t1 = quat.rotate(Rp, t1)
            got = None
            if pair is not None:
                t2 = quat.rotate(Rp, tgt.places[pair[0]] - tgt.places[pair[1]])
                s2 = P[match[pair[0]]] - P[match[pair[1]]]
                got = _align(t1, t2, s1, s2)
            if got is None:
                if np.linalg.norm(s1) < 1e-9 or np.linalg.norm(t1) < 1e-9:
                    R[k] = Rp
                    continue
                a, b = t1 / np.linalg.norm(t1), s1 / np.linalg.norm(s1)
                q = quat.arc(a, b)
                got = q, float(np.arccos(np.clip(np.dot(a, b), -1, 1)))
            q, angle = got
            if p >= 0:  # the root's own turn is its heading, not a swing
                worst = max(worst, angle)
            R[k] = quat.normalize(quat.multiply(q, Rp))
        return R, worst


def _leg_length(parents, places, hip: int | None, ankle: int | None) -> float | None:
    if hip is None or ankle is None:
        return None
    path = _path(parents, hip, ankle)
    if path is None or len(path) < 2:
        return None
    return float(sum(np.linalg.norm(places[b] - places[a]) for a, b in zip(path, path[1:])))


def _snap_rate(rate: float) -> float:
    r = round(rate)
    return float(r) if r > 0 and abs(rate - r) < 1e-4 * rate else float(rate)


def retarget(src: Bvh, tgt: Target, *, mapping: Mapping[str, str] | None = None, unit: str | None = None,
             reference: str | int = "auto") -> tuple[Clip, RetargetReport]:
    """The BVH's motion on the target skeleton: a :class:`~.clip.Clip` of its joint-local rotations (X3D
    frame), the root's translation from where it rests (metres, scaled to the target's legs) and its rest
    place; and a :class:`RetargetReport`. ``unit`` is the file's (:data:`~.bvh_reader.UNITS`; default by
    :func:`~.bvh_reader.guess_unit`); ``reference`` "auto", "rest" or a frame number (module docstring)."""
    unit = unit or guess_unit(src)
    if unit not in UNITS:
        raise HanimError(f"unknown BVH unit {unit!r}; expected one of {', '.join(UNITS)}")
    if src.frames == 0:
        raise HanimError(f"{src.filename}: the MOTION holds no frames")
    match = _match(src, tgt, dict(mapping or {}))
    if 0 not in match:
        raise HanimError(f"{src.filename}: no joint of the clip is the humanoid's root")
    report = RetargetReport(unit=unit)
    report.matched = [(tgt.names[k], src.names[j]) for k, j in sorted(match.items())]
    used = set(match.values())
    report.dropped = [n for j, n in enumerate(src.names) if j not in used]
    report.inferred = [n for k, n in enumerate(tgt.names) if k not in match]
    solve = _Solve(tgt, match, src.children(), src, UNITS[unit])
    G_rest = np.tile(quat.identity(), (len(src.names), 1))
    P_rest = src.rest_places()
    if reference == "auto":
        R_ref, swing = solve(G_rest, P_rest)
        if swing <= MAX_REST_SWING:
            G_ref, report.reference = G_rest, "rest pose"
        else:
            f = _nearest_default(src, solve)
            G, P = src.world(f, f + 1)
            R_ref, _ = solve(G[0], P[0])
            G_ref, report.reference = G[0], f"frame {f} (its rest pose is not a person's: a bone {np.degrees(swing):.0f}° off)"
    elif reference == "rest":
        R_ref, _ = solve(G_rest, P_rest)
        G_ref = G_rest
    else:
        f = int(reference)
        if not 0 <= f < src.frames:
            raise HanimError(f"{src.filename}: no frame {f} (it has {src.frames})")
        G, P = src.world(f, f + 1)
        R_ref, _ = solve(G[0], P[0])
        G_ref, report.reference = G[0], f"frame {f}"
    # W_k(t) = G_j(t) Q_k, Q_k = G_j(ref)^-1 R_k; a joint with no source: its parent's (local identity)
    Q = {k: quat.multiply(quat.conjugate(G_ref[j]), R_ref[k]) for k, j in match.items()}
    m = UNITS[unit]
    h11 = tgt.h11
    legs = []
    for side in "lr":
        t_len = _leg_length(tgt.parents, tgt.places, *(h11.index(f"{side}_{n}") if f"{side}_{n}" in h11 else None
                                                       for n in ("hip", "ankle")))
        ks = [h11.index(f"{side}_{n}") if f"{side}_{n}" in h11 else None for n in ("hip", "ankle")]
        if t_len and all(k is not None and k in match for k in ks):
            s_len = _leg_length(src.parents, P_rest * m, match[ks[0]], match[ks[1]])
            if s_len and s_len > 1e-6:
                legs.append(t_len / s_len)
    ratio = float(np.mean(legs)) if legs else 1.0
    report.scale = ratio * m
    T, J = src.frames, len(tgt.names)
    rotations = np.empty((T, J, 4))
    translation = np.empty((T, 3))
    rest_root = tgt.places[0] / ratio if ratio > 0 else tgt.places[0]
    BLOCK = 20_000
    for a in range(0, T, BLOCK):
        G, P = src.world(a, a + BLOCK)
        W = np.empty((G.shape[0], J, 4))
        for k, p in enumerate(tgt.parents):
            if k in match:
                W[:, k] = quat.multiply(G[:, match[k]], Q[k])
            else:
                W[:, k] = W[:, p] if p >= 0 else quat.identity()
            rotations[a:a + BLOCK, k] = W[:, k] if p < 0 else quat.multiply(quat.conjugate(W[:, p]), W[:, k])
        translation[a:a + BLOCK] = P[:, match[0]] * m - rest_root
    rate = _snap_rate(src.rate)
    clip = Clip(list(tgt.names), list(tgt.parents), rate, np.arange(T) / rate, quat.canonical(quat.normalize(rotations)),
                translation, rest_root)
    return clip, report


def _nearest_default(src: Bvh, solve: _Solve) -> int:
    """The frame whose pose needs the least swing to reach from the humanoid's default pose."""
    T = src.frames
    step = max(1, T // 400)  # a long take: every n-th frame is near enough
    best, best_f = np.inf, 0
    for a in range(0, T, 2000):
        G, P = src.world(a, min(T, a + 2000))
        for i in range(0, G.shape[0], step):
            _, swing = solve(G[i], P[i])
            if swing < best - 1e-9:
                best, best_f = swing, a + i
    return best_f


def pose_of(clip: Clip, tgt: Target) -> tuple[np.ndarray, np.ndarray]:
    """A clip on the target's joints as world orientations (T, J, 4) and world places (T, J, 3, metres): the
    root at its rest place plus the clip's translation scaled as the exporters scale it (the target's hip
    height over ``clip.rest_root``'s)."""
    T, J = clip.rotations.shape[:2]
    ratio = 1.0
    if clip.rest_root is not None and clip.rest_root[1] > 0.1 and tgt.places[0][1] > 0.01:
        ratio = tgt.places[0][1] / clip.rest_root[1]
    places = np.empty((T, J, 3))
    for k, p in enumerate(tgt.parents):
        if p >= 0:
            places[:, k] = tgt.places[k] - tgt.places[p]
        else:
            places[:, k] = tgt.places[k] + (0.0 if clip.translation is None else clip.translation * ratio)
    return world_pose(clip.rotations, places, tgt.parents)
