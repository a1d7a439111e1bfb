"""Joint profiles: the thesis's 15 joints, H-Anim 1.1 <-> 2.0 names, LOA sets.

The numbers 0..14 of :data:`ANDY15` are the sensor/joint numbering of the
whole system (thesis Figure 11): the streaming parts index sensors, frames
and the MotionUpdater Script's ``set_pose`` by them.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "JointSpec",
    "ANDY15",
    "ANDY15_NAMES",
    "ANDY15_PARENTS",
    "H20_NAMES",
    "to_hanim20",
    "to_hanim11",
    "ANDY15_CANDIDATES",
    "LOA1_JOINTS",
    "default_ratio",
    "UNITY_BONES",
    "tpose_rest",
    "world_pose",
    "children_of",
    "SOLE",
    "ankle_height",
    "sole_points",
]


@dataclass(frozen=True)
class JointSpec:
    number: int
    joint: str  # H-Anim 1.1 name, as in the thesis
    segment: str
    parent: str | None


ANDY15: tuple[JointSpec, ...] = (
    JointSpec(0, "HumanoidRoot", "pelvis", None),
    JointSpec(1, "l_hip", "l_thigh", "HumanoidRoot"),
    JointSpec(2, "l_knee", "l_calf", "l_hip"),
    JointSpec(3, "l_ankle", "l_hindfoot", "l_knee"),
    JointSpec(4, "r_hip", "r_thigh", "HumanoidRoot"),
    JointSpec(5, "r_knee", "r_calf", "r_hip"),
    JointSpec(6, "r_ankle", "r_hindfoot", "r_knee"),
    JointSpec(7, "vl5", "l5", "HumanoidRoot"),
    JointSpec(8, "skullbase", "skull", "vl5"),
    JointSpec(9, "l_shoulder", "l_upperarm", "vl5"),
    JointSpec(10, "l_elbow", "l_forearm", "l_shoulder"),
    JointSpec(11, "l_wrist", "l_hand", "l_elbow"),
    JointSpec(12, "r_shoulder", "r_upperarm", "vl5"),
    JointSpec(13, "r_elbow", "r_forearm", "r_shoulder"),
    JointSpec(14, "r_wrist", "r_hand", "r_elbow"),
)
ANDY15_NAMES: tuple[str, ...] = tuple(j.joint for j in ANDY15)
# Parent number of each joint; -1 for the root.
ANDY15_PARENTS: tuple[int, ...] = tuple(
    -1 if j.parent is None else ANDY15_NAMES.index(j.parent) for j in ANDY15
)

# H-Anim 1.1 names that ISO/IEC 19774 (H-Anim 2.0) renamed; all others are kept.
H20_NAMES: dict[str, str] = {
    "HumanoidRoot": "humanoid_root",
    "l_ankle": "l_talocrural",
    "r_ankle": "r_talocrural",
    "l_wrist": "l_radiocarpal",
    "r_wrist": "r_radiocarpal",
}
_H11_NAMES = {v: k for k, v in H20_NAMES.items()}


def to_hanim20(name: str) -> str:
    """The H-Anim 2.0 name of a joint given by its 1.1 (or 2.0) name."""
    return H20_NAMES.get(name, name)


def to_hanim11(name: str) -> str:
    """The H-Anim 1.1 name of a joint given by its 2.0 (or 1.1) name."""
    return _H11_NAMES.get(name, name)


_SPINE_UP = (
    [f"vl{i}" for i in range(5, 0, -1)] + [f"vt{i}" for i in range(12, 0, -1)]
)

# The reduction of a richer skeleton to ANDY15 (``--joints andy15``): each kept
# joint is the first of its candidates (1.1 names) present in the source.
# The torso joint vl5 is the lowest spine joint the source has, which is how
# a skeleton with only vl1 (such as Nancy) keeps a torso. Every other source
# joint is dropped and its geometry merged into its nearest kept ancestor.
ANDY15_CANDIDATES: dict[str, tuple[str, ...]] = {
    "HumanoidRoot": ("HumanoidRoot",),
    "l_hip": ("l_hip",),
    "l_knee": ("l_knee",),
    "l_ankle": ("l_ankle",),
    "r_hip": ("r_hip",),
    "r_knee": ("r_knee",),
    "r_ankle": ("r_ankle",),
    "vl5": tuple(_SPINE_UP),
    "skullbase": ("skullbase",),
    "l_shoulder": ("l_shoulder",),
    "l_elbow": ("l_elbow",),
    "l_wrist": ("l_wrist",),
    "r_shoulder": ("r_shoulder",),
    "r_elbow": ("r_elbow",),
    "r_wrist": ("r_wrist",),
}

# H-Anim 2.0 level of articulation 1 (ISO/IEC 19774-1, Annex A): 18 joints.
LOA1_JOINTS: frozenset[str] = frozenset(
    {
        "humanoid_root", "sacroiliac", "l_hip", "l_knee", "l_talocrural",
        "l_metatarsophalangeal_2", "r_hip", "r_knee", "r_talocrural",
        "r_metatarsophalangeal_2", "vl5", "skullbase", "l_shoulder", "l_elbow",
        "l_radiocarpal", "r_shoulder", "r_elbow", "r_radiocarpal",
    }
)

_HANGING = (
    "thigh", "calf", "hindfoot", "midproximal", "middistal", "forefoot", "upperarm",
    "forearm", "hand", "carpal", "metacarpal", "phalanx", "tarsal", "metatarsal",
)
_RISING = ("skull", "head", "neck", "torso", "chest", "thorax", "abdomen")


def default_ratio(segment: str) -> tuple[float, float, float]:
    """The thesis's default (x, y, z) ratios for a segment, by its H-Anim name.

    0.5 across (x and z). Along y: 0.9 for a segment that hangs below its
    joint (limbs), 0.1 for one that rises above it (spine and skull), 0.5 for
    the pelvis and anything unrecognised.
    """
    base = segment.lower()
    if base.startswith(("l_", "r_")):
        base = base[2:]
    if base in ("pelvis", "sacrum"):
        return (0.5, 0.5, 0.5)
    if any(base.startswith(h) for h in _HANGING) or base.endswith(("_phalanx",)):
        return (0.5, 0.9, 0.5)
    if (
        any(base.startswith(r) for r in _RISING)
        or (len(base) >= 2 and base[0] in "ltc" and base[1:].isdigit())
    ):
        return (0.5, 0.1, 0.5)
    return (0.5, 0.5, 0.5)


# Andy's default-pose joint translations (metres, X3D frame, each relative to its
# parent; the root's from the humanoid origin), as hanim-rebase computes them for
# the bundled models/AndyLow.wrl (a test keeps the two in step). The simulator
# uses them for the body's kinematics.
ANDY15_OFFSETS: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.92, 0.0),
    (0.095, -0.046, 0.005),
    (0.0, -0.416, -0.01),
    (0.0, -0.377, 0.055),
    (-0.095, -0.046, 0.005),
    (0.0, -0.416, -0.01),
    (0.0, -0.377, 0.055),
    (0.0, 0.11, 0.0),
    (0.0, 0.495, 0.01),
    (0.235, 0.4, 0.0),
    (0.005, -0.278, 0.005),
    (0.002, -0.261, 0.005),
    (-0.235, 0.4, 0.0),
    (-0.005, -0.278, 0.005),
    (-0.002, -0.261, 0.005),
)
__all__ += ["ANDY15_OFFSETS"]


# -- Unity's humanoid bones, and the T-pose ------------------------------------------------------------

_BODY = {
    "HumanoidRoot": "Hips",
    "vl5": "Spine",
    "vt12": "Chest",
    "vt1": "UpperChest",
    "vc7": "Neck",
    "skullbase": "Head",
    "temporomandibular": "Jaw",
}
_SIDED = {
    "sternoclavicular": "Shoulder",
    "shoulder": "UpperArm",
    "elbow": "LowerArm",
    "wrist": "Hand",
    "hip": "UpperLeg",
    "knee": "LowerLeg",
    "ankle": "Foot",
    "metatarsophalangeal_2": "Toes",
    "eyeball_joint": "Eye",
    "carpometacarpal_1": "ThumbProximal",
    "metacarpophalangeal_1": "ThumbIntermediate",
    "carpal_interphalangeal_1": "ThumbDistal",
}
for _n, _finger in ((2, "Index"), (3, "Middle"), (4, "Ring"), (5, "Little")):
    _SIDED[f"metacarpophalangeal_{_n}"] = f"{_finger}Proximal"
    _SIDED[f"carpal_proximal_interphalangeal_{_n}"] = f"{_finger}Intermediate"
    _SIDED[f"carpal_distal_interphalangeal_{_n}"] = f"{_finger}Distal"

# H-Anim joint (its 1.1 name; 2.0 names are looked up through skeleton.to_hanim11) -> Unity bone.
UNITY_BONES: dict[str, str] = {
    **_BODY,
    **{f"{s}_{j}": f"{side}{b}" for s, side in (("l", "Left"), ("r", "Right")) for j, b in _SIDED.items()},
}

_SIDE_AXIS = {"l": (1.0, 0.0, 0.0), "r": (-1.0, 0.0, 0.0)}  # T-pose arms, X3D frame


def tpose_rest(names, parents, places):
    """Each joint's rest rotation (n, 4) that turns a T-pose into the humanoid's default pose: for each
    arm chain (a shoulder joint and everything below it) the shortest rotation taking the avatar's side
    axis to the direction of its upper arm (shoulder to elbow, ``places`` (n, 3) in the default pose);
    the identity elsewhere. A humanoid already in the T-pose gets identities. ``names`` are H-Anim 1.1."""
    import numpy as np

    from hanim_tools import quat

    names = list(names)
    n = len(names)
    rest = np.tile(quat.identity(), (n, 1))
    at = np.asarray(places, dtype=float)
    for side in ("l", "r"):
        if f"{side}_shoulder" not in names or f"{side}_elbow" not in names:
            continue
        sh, el = names.index(f"{side}_shoulder"), names.index(f"{side}_elbow")
        d = at[el] - at[sh]
        if np.linalg.norm(d) < 1e-9:
            continue
        r = quat.arc(np.array(_SIDE_AXIS[side]), d / np.linalg.norm(d))
        for k in range(n):
            j = k
            while j >= 0 and j != sh:
                j = parents[j]
            if j == sh:
                rest[k] = r
    return rest


# -- the feet --------------------------------------------------------------------------------------------

# Where the sole of a foot is, from its ankle, in the foot's frame, less the ankle's height: heel and ball
# of the foot (the rebased Andy's), the body's contact points with the floor.
SOLE = ((0.0, 0.0, -0.05), (0.0, 0.0, 0.13))


def ankle_height(offsets) -> float:
    """The ankle's height above the floor in the default pose of a 15-joint skeleton's ``offsets`` (J, 3)
    (the floor is where the soles are)."""
    j = {n: k for k, n in enumerate(ANDY15_NAMES)}
    return float(sum(offsets[j[n]][1] for n in ("HumanoidRoot", "l_hip", "l_knee", "l_ankle")))


def children_of(parents) -> list[list[int]]:
    """Each joint's children, in order, from a skeleton's parent numbers (-1 for the root)."""
    out: list[list[int]] = [[] for _ in parents]
    for k, p in enumerate(parents):
        if p >= 0:
            out[p].append(k)
    return out


def world_pose(local, places, parents):
    """World orientations (..., J, 4) and world places (..., J, 3) of a skeleton given by its ``parents``
    (parents first, -1 for the root): ``local`` each joint's rotation in its parent's frame (..., J, 4),
    ``places`` each joint's place in its parent's frame (..., J, 3, or (J, 3) for every instant; the
    root's in the world). The one forward kinematics of the simulator, the BVH reader and the retargeter."""
    import numpy as np

    from hanim_tools import quat

    local = np.asarray(local, dtype=float)
    world = np.empty_like(local)
    pos = np.empty(local.shape[:-1] + (3,))
    places = np.broadcast_to(np.asarray(places, dtype=float), pos.shape)
    for k, p in enumerate(parents):
        if p < 0:
            world[..., k, :] = local[..., k, :]
            pos[..., k, :] = places[..., k, :]
        else:
            world[..., k, :] = quat.multiply(world[..., p, :], local[..., k, :])
            pos[..., k, :] = pos[..., p, :] + quat.rotate(world[..., p, :], places[..., k, :])
    return world, pos


def sole_points(offsets):
    """The soles' contact points (2, 3) from the ankle, in the foot's frame, of a 15-joint skeleton."""
    import numpy as np

    return np.array(SOLE) + np.array([0.0, -ankle_height(offsets), 0.0])
