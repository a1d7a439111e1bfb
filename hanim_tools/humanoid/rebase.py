"""The rebase step: find each joint's connection point and nest the skeleton.

Thesis chapter III (Figure 12). For each segment and axis, with ``lo`` and
``hi`` the smallest and largest vertex coordinate and ``length = hi - lo``,
the connection point is measured from the edge nearest the humanoid's
origin::

    case 1, |hi| <  |lo|:  connection = hi - length * ratio
    case 2, otherwise:     connection = lo + length * ratio

The connection becomes the joint's position in the humanoid frame. Two
layouts are written:

``local`` (the thesis's Andy)
    each segment's vertices are shifted by ``-connection`` so the joint is
    their local origin; each joint's ``translation`` is its connection minus
    its parent's; every ``center`` is zero.
``centers`` (H-Anim 2.0's BASIC configuration)
    vertices stay in the humanoid frame; each joint's ``center`` is its
    connection; every ``translation`` is zero.

Either way, at zero rotations every vertex lands where it was in the source.
All geometry work is numpy over whole arrays; the Python loops run over
joints, never over vertices.
"""

from __future__ import annotations

import dataclasses
import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Literal

import numpy as np

from hanim_tools import jsonin
from hanim_tools import scene
from hanim_tools.errors import RebaseError
from hanim_tools.humanoid.model import Humanoid, Joint, Segment, baked
from hanim_tools.skeleton import ANDY15, ANDY15_CANDIDATES, default_ratio, to_hanim11, to_hanim20

__all__ = ["RebaseOptions", "rebase", "connection_points", "reduce_to_andy15", "load_rig"]

log = logging.getLogger(__name__)


@dataclass
class RebaseOptions:
    """What the rebase step does.

    ``ratios`` maps a segment (or joint) name to its (x, y, z) ratios and
    overrides :func:`~hanim_tools.skeleton.default_ratio`. ``pivot`` is
    ``"auto"`` (the default: the source's joint centers where it set them, the
    thesis's ratio rule where it did not, so a humanoid animated about its
    centers plays as it did), ``"ratio"`` (the thesis's rule for every joint) or
    ``"center"`` (as auto: the name of the source's centers, kept for scripts).
    ``names`` is ``"1.1"``, ``"2.0"`` or ``None`` (keep the source's).
    """

    ratios: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    pivot: Literal["auto", "ratio", "center"] = "auto"
    layout: Literal["local", "centers"] = "local"
    joints: Literal["all", "andy15"] = "all"
    names: Literal["1.1", "2.0"] | None = None

    def __post_init__(self) -> None:
        if self.pivot not in ("auto", "ratio", "center"):
            raise RebaseError(f"pivot must be 'auto', 'ratio' or 'center', got {self.pivot!r}")
        if self.layout not in ("local", "centers"):
            raise RebaseError(f"layout must be 'local' or 'centers', got {self.layout!r}")
        if self.joints not in ("all", "andy15"):
            raise RebaseError(f"joints must be 'all' or 'andy15', got {self.joints!r}")
        if self.names not in (None, "1.1", "2.0"):
            raise RebaseError(f"names must be '1.1' or '2.0', got {self.names!r}")
        for name, r in self.ratios.items():
            r = tuple(float(v) for v in r)
            if len(r) != 3 or not all(0.0 <= v <= 1.0 for v in r):
                raise RebaseError(f"ratios of {name} must be three numbers in [0, 1], got {r}")
            self.ratios[name] = r


def load_rig(text: str, filename: str = "<rig>") -> dict[str, tuple[float, float, float]]:
    """Per-segment ratios from a rig file (TOML or JSON, by the file name).

    The file has a table ``ratios`` mapping segment names to ``[x, y, z]``
    (or a single number, which sets y and keeps the defaults for x and z)::

        [ratios]
        l_thigh = [0.5, 0.85, 0.5]
        skull = 0.05
    """
    try:
        data = jsonin.loads(text) if filename.endswith(".json") else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise RebaseError(f"{filename}: cannot read rig file: {exc}") from exc
    table = data.get("ratios")
    if not isinstance(table, dict):
        raise RebaseError(f"{filename}: rig file needs a table 'ratios' of segment names")
    return {name: parse_ratio(name, value, filename) for name, value in table.items()}


def parse_ratio(name: str, value, where: str = "") -> tuple[float, float, float]:
    """A ratio triple from a number (y only) or a list of three numbers."""
    try:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            x, _, z = default_ratio(name)
            return (x, float(value), z)
        if isinstance(value, (list, tuple)) and len(value) == 3:
            return tuple(float(v) for v in value)  # type: ignore[return-value]
    except (TypeError, ValueError):
        pass
    raise RebaseError(f"{where}: ratio of {name} must be a number or three numbers, got {value!r}")


def connection_points(lo: np.ndarray, hi: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """The thesis's connection points, vectorized over segments.

    ``lo``, ``hi``: (S, 3) per-segment minimum and maximum vertex coordinates
    in the humanoid frame (metres); ``ratio``: (S, 3). Returns (S, 3).
    """
    length = hi - lo
    case1 = np.abs(hi) < np.abs(lo)
    return np.where(case1, hi - length * ratio, lo + length * ratio)


def _ratio_for(joint: Joint, options: RebaseOptions) -> tuple[float, float, float]:
    seg = joint.segment.name if joint.segment is not None else joint.name
    for key in (seg, joint.name):
        if key in options.ratios:
            return options.ratios[key]
    return default_ratio(seg)


def reduce_to_andy15(h: Humanoid) -> Humanoid:
    """The humanoid reduced to the thesis's 15 joints (:data:`ANDY15`).

    Each kept joint is the first of its :data:`ANDY15_CANDIDATES` the source
    has (matched by 1.1 or 2.0 name); it takes the table's joint and segment
    names. Every other joint is dropped and its segment's meshes and sites
    are merged into the segment of its nearest kept ancestor. A kept joint
    goes under its nearest kept ancestor in the skeleton as it is, and the
    file's root joint is HumanoidRoot, whatever its name; where that differs
    from the thesis's hierarchy, one warning says so. Only a joint of the 15
    the file has no joint for is refused. Works on a humanoid-frame model (as
    :func:`~hanim_tools.humanoid.extract.from_scene` gives).
    """
    chosen, differences = _choose_andy15(h)
    kept: dict[str, Joint] = {}
    stack: list[tuple[Joint, Joint | None]] = [(h.root, None)]
    while stack:
        src, keeper = stack.pop()
        name = chosen.get(id(src))
        if name is not None:
            new = _kept_joint(src, name, keeper)
            if keeper is not None:
                if keeper.name != _SPECS[name].parent:  # kept under its nearest kept ancestor, as the file has it
                    differences.append(f"{name} under {keeper.name} (the thesis: under {_SPECS[name].parent})")
                keeper.children.append(new)
            kept[name] = new
            keeper = new
        else:
            assert keeper is not None
            _absorb(keeper, src)
        stack.extend((c, keeper) for c in reversed(src.children))
    for j in kept.values():
        j.children.sort(key=lambda c: _SPECS[c.name].number)
    out = _copy_humanoid(h, kept["HumanoidRoot"])
    out.order = [s.joint for s in ANDY15]
    if differences:
        text = f"{h.source}: reduced to andy15 as its skeleton is, which differs from the thesis's: " + \
            "; ".join(differences)
        log.warning("%s", text)
        out.warnings.append(text)
    return out


_SPECS = {s.joint: s for s in ANDY15}


def _choose_andy15(h: Humanoid) -> tuple[dict[int, str], list[str]]:
    """Which of the file's joints stands for each of the 15 (by ``id``), and
    the differences from the thesis's hierarchy found while choosing."""
    present = {to_hanim11(j.name): j for j in h.root.walk()}
    chosen: dict[int, str] = {}
    differences: list[str] = []
    for spec in ANDY15:
        for cand in ANDY15_CANDIDATES[spec.joint]:
            if cand in present and id(present[cand]) not in chosen:
                chosen[id(present[cand])] = spec.joint
                break
        else:
            if spec.joint == "HumanoidRoot":  # the root the file has stands for it
                continue
            looked = ", ".join(ANDY15_CANDIDATES[spec.joint][:4])
            raise RebaseError(f"cannot reduce {h.name} to andy15: it has no joint for "
                              f"{spec.joint} (looked for {looked}{'...' if len(ANDY15_CANDIDATES[spec.joint]) > 4 else ''})")
    if chosen.get(id(h.root)) != "HumanoidRoot":
        # The file's own root is the humanoid's root; a joint named for HumanoidRoot below it is merged into it.
        for key in [k for k, v in chosen.items() if v == "HumanoidRoot"]:
            del chosen[key]
        if id(h.root) in chosen:
            raise RebaseError(f"cannot reduce {h.name} to andy15: its root joint {h.root.name} is the file's "
                              f"{chosen[id(h.root)]}, which cannot be HumanoidRoot")
        chosen[id(h.root)] = "HumanoidRoot"
        differences.append(f"HumanoidRoot is the file's root {h.root.name}")
    return chosen, differences


def _kept_joint(src: Joint, name: str, keeper: Joint | None) -> Joint:
    """A copy of the file's joint ``src`` under its andy15 name and segment name."""
    new = Joint(name=name, center=src.center.copy(), has_center=src.has_center,
                llimit=src.llimit, ulimit=src.ulimit, stiffness=src.stiffness,
                limit_orientation=src.limit_orientation, parent=keeper,
                skin_index=src.skin_index, skin_weight=src.skin_weight, source_def=src.source_def,
                displacers=list(src.displacers), extras=dict(src.extras))
    if src.segment is not None:
        s = src.segment
        new.segment = dataclasses.replace(s, name=_SPECS[name].segment, meshes=list(s.meshes),
                                          sites=list(s.sites), displacers=list(s.displacers),
                                          kept=list(s.kept))
    return new


def _absorb(target: Joint, src: Joint) -> None:
    """A dropped joint's skin and segment merged into the kept joint ``target``."""
    if src.skin_index is not None and len(src.skin_index):
        idx = np.concatenate([target.skin_index if target.skin_index is not None else [], src.skin_index])
        w = np.concatenate([target.skin_weight if target.skin_weight is not None else [],
                            src.skin_weight if src.skin_weight is not None else np.ones(len(src.skin_index))])
        uniq, inv = np.unique(idx.astype(np.int64), return_inverse=True)
        target.skin_index, target.skin_weight = uniq, np.bincount(inv, weights=w)
    if src.segment is None:
        return
    if target.segment is None:
        target.segment = Segment(_SPECS[target.name].segment)
    t, s = target.segment, src.segment
    t.meshes.extend(s.meshes)
    t.kept.extend(s.kept)
    t.sites.extend(s.sites)
    if s.coord is not None:
        # The merged displacers index the concatenated coord points.
        offset = 0 if t.coord is None else len(t.coord)
        t.coord = s.coord.copy() if t.coord is None else np.concatenate([t.coord, s.coord])
        for d in s.displacers:
            moved = scene.Node(d.type, def_name=d.def_name, line=d.line, column=d.column)
            moved.fields = dict(d.fields)
            if "coordIndex" in moved.fields:
                moved.fields["coordIndex"] = np.asarray(moved.fields["coordIndex"], dtype=np.int64) + offset
            t.displacers.append(moved)


def _copy_humanoid(h: Humanoid, root: Joint) -> Humanoid:
    return dataclasses.replace(h, root=root, info=list(h.info), view_sites=list(h.view_sites),
                               warnings=list(h.warnings))


# How close (relative) a connection point must be to the joint's own place for the place to be kept.
_SNAP = 1e-8
MAX_COORDINATE = 1e15  # units: a joint farther from the origin overflows single precision arithmetic (USD)


def note_conversion(result: Humanoid, source: Humanoid, options: RebaseOptions, version: str) -> None:
    """Put in ``result``'s info the one conversion entry hanim-rebase writes: the tool's version, the
    source file and the rule each joint got (``auto`` is the ratio rule for a source that sets no center).
    Converting hanim-rebase's own output again replaces the entry, so the bytes repeat."""
    pivot = "ratio" if options.pivot == "auto" and not any(j.has_center for j in source.root.walk()) else options.pivot
    result.info = [i for i in result.info if not i.startswith("conversion=hanim-rebase ")]
    result.info.append(f"conversion=hanim-rebase {version} from {PurePath(source.source).name}: layout={options.layout} "
                       f"pivot={pivot} joints={options.joints}")


def rebase(h: Humanoid, options: RebaseOptions | None = None) -> Humanoid:
    """The rebased humanoid (a new model; ``h`` is not changed).

    ``h`` may be as authored (:func:`~hanim_tools.humanoid.extract.from_scene`,
    the X3D reader): it is :func:`~hanim_tools.humanoid.model.baked` first.
    """
    options = options or RebaseOptions()
    animated = {r.to_node for r in h.routes}
    if options.pivot == "ratio" and any(j.source_def in animated and j.has_center for j in h.root.walk()):
        log.warning("%s: the scene animates joints; with --pivot ratio they turn about the rebased joint "
                    "positions, not the source's centers (--pivot center keeps the motion exact)", h.source)
    h = baked(h)
    if options.joints == "andy15":
        h = reduce_to_andy15(h)
    joints = list(h.root.walk())
    unused = set(options.ratios) - {j.name for j in joints} - {
        j.segment.name for j in joints if j.segment is not None}
    if unused:
        raise RebaseError(f"ratios given for segments the humanoid does not have: {', '.join(sorted(unused))}")
    index = {id(j): i for i, j in enumerate(joints)}
    world = _joint_places(h, joints, index, options)
    new_joints = [_rebased_joint(j, world[i], world[index[id(j.parent)]] if j.parent is not None else np.zeros(3),
                                 options) for i, j in enumerate(joints)]
    for i, j in enumerate(joints):
        for c in j.children:
            child = new_joints[index[id(c)]]
            child.parent = new_joints[i]
            new_joints[i].children.append(child)
    out = _copy_humanoid(h, new_joints[0])
    if h.order is not None:
        rename = {j.name: new_joints[i].name for i, j in enumerate(joints)}
        out.order = [rename.get(n, n) for n in h.order]
    return out


def _bounds(joints: list[Joint]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each joint's segment's lowest and highest vertex coordinates, and whether it has any."""
    n = len(joints)
    lo = np.zeros((n, 3))
    hi = np.zeros((n, 3))
    has_geom = np.zeros(n, dtype=bool)
    for i, j in enumerate(joints):
        if j.segment is not None and j.segment.vertex_count:
            pts = [m.points for m in j.segment.meshes if len(m.points)] + \
                [k.points for k in j.segment.kept if len(k.points)]
            lo[i] = np.min([p.min(axis=0) for p in pts], axis=0)
            hi[i] = np.max([p.max(axis=0) for p in pts], axis=0)
            has_geom[i] = True
    return lo, hi, has_geom


def _joint_places(h: Humanoid, joints: list[Joint], index: dict[int, int], options: RebaseOptions) -> np.ndarray:
    """Where each joint goes in the humanoid frame: its connection point, or its center as ``--pivot``
    and the geometry say; (n, 3). A place beyond :data:`MAX_COORDINATE` is refused."""
    lo, hi, has_geom = _bounds(joints)
    conn = connection_points(lo, hi, np.array([_ratio_for(j, options) for j in joints], dtype=float))
    world = np.zeros((len(joints), 3))
    for i, j in enumerate(joints):  # parents come before children (depth first)
        use_center = (options.pivot != "ratio" and j.has_center) or not has_geom[i]
        if use_center and (j.has_center or j.parent is None):
            world[i] = j.center
        elif use_center:
            world[i] = world[index[id(j.parent)]]
        elif j.has_center and np.all(np.abs(conn[i] - j.center) <= _SNAP * max(1.0, float(np.abs(hi[i]).max()))):
            # The joint already sits at its connection point to the precision files are written in
            # (an output of this rebase read again): keep it exactly, so converting again gives the same bytes.
            world[i] = j.center
        else:
            world[i] = conn[i]
    far = np.abs(world).max(axis=1) > MAX_COORDINATE
    if far.any() or not np.isfinite(world).all():
        k = int(np.flatnonzero(far | ~np.isfinite(world).all(axis=1))[0])
        # (centers at +-3.4e38 wrote -6.8e+38 to X3D and inf to USD, exit 0)
        raise RebaseError(f"{h.source}: joint {joints[k].name!r} sits at {world[k].tolist()}: beyond "
                          f"{MAX_COORDINATE:g} units, no place a humanoid can be written at")
    return world


def _rebased_joint(j: Joint, place: np.ndarray, parent_place: np.ndarray, options: RebaseOptions) -> Joint:
    """The joint at ``place`` in the layout and with the names ``options`` ask for; its segment moved
    into its frame (children are linked by the caller)."""
    if options.layout == "local":
        translation, center, shift = place - parent_place, np.zeros(3), -place
    else:
        translation, center, shift = np.zeros(3), place.copy(), np.zeros(3)
    seg = None
    if j.segment is not None:
        s = j.segment
        T = np.eye(4)
        T[:3, 3] = shift
        seg = s.moved(T, [m.shifted(shift) if shift.any() else m for m in s.meshes],
                      [dataclasses.replace(t, translation=t.translation + shift) for t in s.sites])
    name = j.name
    if options.names == "2.0":
        name = to_hanim20(name)
    elif options.names == "1.1":
        name = to_hanim11(name)
    return Joint(
        name=name, center=center, translation=translation, rotation=j.rotation, scale=j.scale,
        scale_orientation=j.scale_orientation, llimit=j.llimit, ulimit=j.ulimit,
        limit_orientation=j.limit_orientation, stiffness=j.stiffness, segment=seg,
        has_center=options.layout == "centers", skin_index=j.skin_index, skin_weight=j.skin_weight,
        source_def=j.source_def, displacers=list(j.displacers), extras=dict(j.extras),
        translation_offset=translation + j.translation_offset,
    )
