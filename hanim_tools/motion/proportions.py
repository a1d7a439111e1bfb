"""A performer's proportions: height, and the lengths of the segments where they are known.

The skeleton the sensors drive is the thesis's 15 joints on the rebased Andy (1.75 m). A performer is
described by their height and, where measured (or fitted from a recording, :mod:`.fit`), the lengths
of their thighs, shanks, upper arms and forearms; what is not given follows from the height by the
ratios of Andy's own segments (the table :data:`RATIOS`, segment length over height), which is the
model every viewer shows. The body's offsets (:meth:`BodyDescription.offsets`) keep each segment's
direction in the default pose and take its length, so the foot contact and the root's motion
(:mod:`.root`) use the performer's legs.

For comparison, Winter's anthropometric table (Biomechanics and Motor Control of Human Movement,
4th ed., 2009, after Drillis and Contini) gives the thigh 0.245 and the shank 0.246 of the height
(hip to knee, knee to ankle); Andy's are 0.238 and 0.218: a cartoon's short shins.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from hanim_tools import jsonin
from hanim_tools.errors import HanimError
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS

__all__ = ["BodyDescription", "RATIOS", "ANDY_HEIGHT", "SEGMENTS"]

ANDY_HEIGHT = 1.75  # metres: the bundled AndyLow
_OFF = np.array(ANDY15_OFFSETS, dtype=float)
_J = {n: k for k, n in enumerate(ANDY15_NAMES)}
# A segment by the joint at its far end, per side: its length is that joint's offset from the segment's own joint.
SEGMENTS = {"thigh": ("l_knee", "r_knee"), "shank": ("l_ankle", "r_ankle"), "upper_arm": ("l_elbow", "r_elbow"),
            "forearm": ("l_wrist", "r_wrist")}
RATIOS = {name: float(np.linalg.norm(_OFF[_J[ends[0]]])) / ANDY_HEIGHT for name, ends in SEGMENTS.items()}


@dataclass
class BodyDescription:
    """``height`` (metres; None: Andy's 1.75) and ``lengths`` of segments (metres) by name: ``thigh``,
    ``shank``, ``upper_arm``, ``forearm``."""

    height: float | None = None
    lengths: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.height is not None and not 0.5 <= self.height <= 2.6:
            raise HanimError(f"a performer's height must be 0.5 to 2.6 m, got {self.height}")
        for name, value in self.lengths.items():
            if name not in SEGMENTS:
                raise HanimError(f"no segment {name!r} in a body description (there are: {', '.join(SEGMENTS)})")
            if not 0.05 <= float(value) <= 1.2:
                raise HanimError(f"the {name} must be 0.05 to 1.2 m long, got {value}")

    def length(self, segment: str) -> float:
        """A segment's length: as given, else from the height by Andy's ratio."""
        if segment in self.lengths:
            return float(self.lengths[segment])
        return RATIOS[segment] * (self.height or ANDY_HEIGHT)

    def offsets(self) -> np.ndarray:
        """The 15 joints' default-pose offsets (15, 3) of this body: Andy's scaled by the height, each
        described segment to its length (along its default direction), the root raised or lowered so the
        feet stand on the floor."""
        scale = (self.height or ANDY_HEIGHT) / ANDY_HEIGHT
        off = _OFF * scale
        for name, (left, right) in SEGMENTS.items():
            if name in self.lengths:
                for j in (_J[left], _J[right]):
                    off[j] *= self.lengths[name] / np.linalg.norm(off[j])
        legs = off[_J["l_hip"]] + off[_J["l_knee"]] + off[_J["l_ankle"]]
        ankle = _OFF[0, 1] + (_OFF[_J["l_hip"]] + _OFF[_J["l_knee"]] + _OFF[_J["l_ankle"]])[1]
        off[0, 1] = ankle * scale - legs[1]  # the ankle as high above the floor as Andy's, scaled
        return off

    @property
    def is_default(self) -> bool:
        return self.height is None and not self.lengths

    def to_json(self) -> dict:
        out: dict = {"height": round(self.height or ANDY_HEIGHT, 4)}
        out["lengths"] = {k: round(self.length(k), 4) for k in SEGMENTS}
        return out

    @classmethod
    def from_json(cls, data, where: str = "body description") -> BodyDescription:
        if not isinstance(data, dict):
            raise HanimError(f"{where}: a body description is an object with a height and lengths")
        height = data.get("height")
        lengths = data.get("lengths", {})
        if height is not None and type(height) not in (int, float):
            raise HanimError(f"{where}: the height must be a number (metres)")
        if not isinstance(lengths, dict) or not all(type(v) in (int, float) for v in lengths.values()):
            raise HanimError(f"{where}: lengths must map segment names to metres")
        return cls(float(height) if height is not None else None, {str(k): float(v) for k, v in lengths.items()})

    @classmethod
    def loads(cls, text: str, where: str = "body description") -> BodyDescription:
        try:
            data = jsonin.loads(text)
        except (ValueError, RecursionError) as exc:
            raise HanimError(f"{where}: not JSON: {exc}") from None
        return cls.from_json(data, where)

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=1) + "\n"
