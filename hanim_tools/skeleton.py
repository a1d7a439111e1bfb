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
