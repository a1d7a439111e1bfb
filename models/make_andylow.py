#!/usr/bin/env python3
"""Generate hanim_tools/data/AndyLow.wrl (models/AndyLow.wrl links to it): the project's stand-in for the 1998 "AndyLow".

The original AndyLow is not ours to ship, so this script builds a humanoid
with the same structure and the same defect the thesis had to repair:

* VRML97 with H-Anim 1.1 PROTO declarations (Joint, Segment, Site, Humanoid);
* exactly the thesis's 15 joints and segments (Figure 11), nested as H-Anim
  specifies;
* a cartoon-style low-poly body about 1.75 m tall in the H-Anim default pose
  (standing, facing +z, +y up, left side +x, arms at the sides);
* each segment one closed (watertight) IndexedFaceSet with its own Material;
* every vertex in one global frame and every joint ``center`` left at
  ``0 0 0`` -- so a rotated joint turns its segment about the humanoid's
  origin instead of its connection point, which hanim-rebase repairs.

Run ``python models/make_andylow.py`` (or ``make model``) to regenerate; the
output is deterministic. Change the body by editing ``SEGMENTS`` below.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

# One tapered, elliptical body per segment: (y_bottom, y_top) in metres, the
# centre (x, z) of its cross-sections, the radii (rx, rz) at the bottom and
# at the top, the number of sectors around and of rings along it, and a
# bulge that rounds the profile (0 = straight taper, 1 = ellipsoid).
# Right-side segments are the mirror images (x -> -x) of the left ones.
SEGMENTS = {
    #  name         y0     y1     cx     cz      rx0    rz0    rx1    rz1   sec rings bulge
    "pelvis":     (0.840, 1.000, 0.000, 0.000, 0.150, 0.100, 0.165, 0.105, 10, 4, 0.6),
    "l_thigh":    (0.460, 0.920, 0.095, 0.005, 0.058, 0.060, 0.082, 0.085, 8, 5, 0.3),
    "l_calf":     (0.080, 0.500, 0.095, -0.005, 0.040, 0.042, 0.060, 0.062, 8, 5, 0.4),
    "l_hindfoot": (0.000, 0.090, 0.095, 0.050, 0.048, 0.115, 0.040, 0.080, 8, 3, 0.5),
    "l5":         (0.980, 1.480, 0.000, 0.000, 0.150, 0.095, 0.185, 0.105, 10, 6, 0.5),
    "skull":      (1.500, 1.750, 0.000, 0.010, 0.085, 0.095, 0.060, 0.070, 10, 6, 1.0),
    "l_upperarm": (1.160, 1.460, 0.235, 0.000, 0.040, 0.042, 0.050, 0.052, 8, 4, 0.5),
    "l_forearm":  (0.900, 1.180, 0.240, 0.005, 0.032, 0.034, 0.042, 0.044, 8, 4, 0.4),
    "l_hand":     (0.720, 0.910, 0.242, 0.010, 0.022, 0.045, 0.026, 0.050, 8, 4, 0.9),
}

# Joint name, segment name, children: thesis Figure 11.
SKELETON = (
    "HumanoidRoot", "pelvis", (
        ("l_hip", "l_thigh", (("l_knee", "l_calf", (("l_ankle", "l_hindfoot", ()),)),)),
        ("r_hip", "r_thigh", (("r_knee", "r_calf", (("r_ankle", "r_hindfoot", ()),)),)),
        ("vl5", "l5", (
            ("skullbase", "skull", ()),
            ("l_shoulder", "l_upperarm", (("l_elbow", "l_forearm", (("l_wrist", "l_hand", ()),)),)),
            ("r_shoulder", "r_upperarm", (("r_elbow", "r_forearm", (("r_wrist", "r_hand", ()),)),)),
        )),
    ),
)

COLORS = {  # cartoon palette: diffuseColor, specularColor, shininess
    "skin": ((0.93, 0.73, 0.58), (0.2, 0.15, 0.1), 0.15),
    "shirt": ((0.85, 0.25, 0.15), (0.3, 0.3, 0.3), 0.3),
    "pants": ((0.15, 0.25, 0.55), (0.1, 0.1, 0.2), 0.1),
    "shoes": ((0.25, 0.18, 0.12), (0.3, 0.3, 0.3), 0.5),
}
PALETTE = {
    "pelvis": "pants", "thigh": "pants", "calf": "pants", "hindfoot": "shoes", "l5": "shirt",
    "skull": "skin", "upperarm": "shirt", "forearm": "shirt", "hand": "skin",
}


def fmt(v: float) -> str:
    text = f"{v:.4f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def body(spec, mirror: bool) -> tuple[list[tuple[float, float, float]], list[tuple[int, int, int]]]:
    """A closed mesh: ``rings`` elliptical rings between two pole vertices.

    Faces are counter-clockwise seen from outside (VRML's ccw TRUE); the
    mirrored copy reverses them so the right side faces outward too.
    """
    y0, y1, cx, cz, rx0, rz0, rx1, rz1, sectors, rings, bulge = spec
    points = [(cx, y0, cz)]
    for r in range(rings):
        t = (r + 0.5) / rings  # never at the poles themselves
        # Blend a straight taper with an ellipsoid profile for rounded ends.
        round_ = math.sin(math.pi * t)
        scale = (1.0 - bulge) + bulge * round_
        rx = (rx0 + (rx1 - rx0) * t) * scale
        rz = (rz0 + (rz1 - rz0) * t) * scale
        y = y0 + (y1 - y0) * t
        for s in range(sectors):
            a = 2.0 * math.pi * s / sectors
            points.append((cx + rx * math.sin(a), y, cz + rz * math.cos(a)))
    points.append((cx, y1, cz))
    top = len(points) - 1
    faces = []

    def ring(r: int, s: int) -> int:
        return 1 + r * sectors + s % sectors

    for s in range(sectors):  # bottom fan
        faces.append((0, ring(0, s + 1), ring(0, s)))
    for r in range(rings - 1):
        for s in range(sectors):
            a, b = ring(r, s), ring(r, s + 1)
            c, d = ring(r + 1, s + 1), ring(r + 1, s)
            faces.append((a, b, c))
            faces.append((a, c, d))
    for s in range(sectors):  # top fan
        faces.append((top, ring(rings - 1, s), ring(rings - 1, s + 1)))
    if mirror:  # x -> -x turns the faces inside out; reversing them turns them back
        points = [(-x, y, z) for x, y, z in points]
        faces = [(a, c, b) for a, b, c in faces]
    return points, faces


def segment_spec(name: str):
    if name.startswith("r_"):
        return SEGMENTS["l_" + name[2:]], True
    return SEGMENTS[name], False


def color_of(name: str) -> str:
    base = name[2:] if name[:2] in ("l_", "r_") else name
    return PALETTE[base]


PROTOS = """\
# H-Anim 1.1 prototypes (ISO/IEC 19774 draft, 1999), as the 1998 AndyLow used them.
PROTO Joint [
  exposedField SFVec3f    center           0 0 0
  exposedField MFNode     children         []
  exposedField MFFloat    llimit           []
  exposedField SFRotation limitOrientation 0 0 1 0
  exposedField SFString   name             ""
  exposedField SFRotation rotation         0 0 1 0
  exposedField SFVec3f    scale            1 1 1
  exposedField SFRotation scaleOrientation 0 0 1 0
  exposedField MFFloat    stiffness        [ 0 0 0 ]
  exposedField SFVec3f    translation      0 0 0
  exposedField MFFloat    ulimit           []
]
{
  Transform {
    children IS children
    translation IS translation
    rotation IS rotation
    scale IS scale
    scaleOrientation IS scaleOrientation
    center IS center
  }
}

PROTO Segment [
  field        SFVec3f  bboxCenter       0 0 0
  field        SFVec3f  bboxSize         -1 -1 -1
  exposedField SFVec3f  centerOfMass     0 0 0
  exposedField MFNode   children         []
  exposedField SFNode   coord            NULL
  exposedField MFNode   displacers       []
  exposedField SFFloat  mass             0
  exposedField MFFloat  momentsOfInertia [ 0 0 0 0 0 0 0 0 0 ]
  exposedField SFString name             ""
  eventIn      MFNode   addChildren
  eventIn      MFNode   removeChildren
]
{
  Group {
    addChildren IS addChildren
    bboxCenter IS bboxCenter
    bboxSize IS bboxSize
    children IS children
    removeChildren IS removeChildren
  }
}

PROTO Site [
  exposedField MFNode     children    []
  exposedField SFString   name        ""
  exposedField SFVec3f    translation 0 0 0
  exposedField SFRotation rotation    0 0 1 0
]
{
  Transform {
    children IS children
    translation IS translation
    rotation IS rotation
  }
}

PROTO Humanoid [
  field        SFVec3f    bboxCenter       0 0 0
  field        SFVec3f    bboxSize         -1 -1 -1
  exposedField SFVec3f    center           0 0 0
  exposedField MFNode     humanoidBody     []
  exposedField MFString   info             []
  exposedField MFNode     joints           []
  exposedField SFString   name             ""
  exposedField SFRotation rotation         0 0 1 0
  exposedField SFVec3f    scale            1 1 1
  exposedField SFRotation scaleOrientation 0 0 1 0
  exposedField MFNode     segments         []
  exposedField MFNode     sites            []
  exposedField SFVec3f    translation      0 0 0
  exposedField SFString   version          "1.1"
  exposedField MFNode     viewpoints       []
]
{
  Transform {
    bboxCenter IS bboxCenter
    bboxSize IS bboxSize
    center IS center
    rotation IS rotation
    scale IS scale
    scaleOrientation IS scaleOrientation
    translation IS translation
    children [
      Group { children IS viewpoints }
      Group { children IS humanoidBody }
    ]
  }
}
"""


def segment_text(name: str, indent: str) -> str:
    spec, mirror = segment_spec(name)
    points, faces = body(spec, mirror)
    diffuse, specular, shininess = COLORS[color_of(name)]
    pts = ",\n".join(f"{indent}        " + " ".join(fmt(c) for c in p) for p in points)
    idx = ",\n".join(f"{indent}        {a}, {b}, {c}, -1" for a, b, c in faces)
    extra = ""
    if name == "skull":
        top = max(p[1] for p in points)
        extra = (f"\n{indent}  DEF hanim_skull_vertex_pt Site {{ name \"skull_vertex_pt\" "
                 f"translation 0 {fmt(top)} {fmt(spec[3])} }}")
    return f"""{indent}DEF hanim_{name} Segment {{
{indent}  name "{name}"
{indent}  children [
{indent}    Shape {{
{indent}      appearance Appearance {{
{indent}        material Material {{
{indent}          diffuseColor {' '.join(fmt(c) for c in diffuse)}
{indent}          specularColor {' '.join(fmt(c) for c in specular)}
{indent}          shininess {fmt(shininess)}
{indent}        }}
{indent}      }}
{indent}      geometry IndexedFaceSet {{
{indent}        creaseAngle 0.5
{indent}        coord Coordinate {{ point [
{pts}
{indent}        ] }}
{indent}        coordIndex [
{idx}
{indent}        ]
{indent}      }}
{indent}    }}{extra}
{indent}  ]
{indent}}}"""


def joint_text(node, depth: int) -> str:
    name, segment, children = node
    ind = "  " * depth
    kids = [segment_text(segment, ind + "    ")] + [joint_text(c, depth + 2) for c in children]
    body_ = "\n".join(kids)
    return f"""{ind}DEF hanim_{name} Joint {{
{ind}  name "{name}"
{ind}  center 0 0 0
{ind}  children [
{body_}
{ind}  ]
{ind}}}"""


def walk(node):
    name, segment, children = node
    yield name, segment
    for c in children:
        yield from walk(c)


def build() -> str:
    joints = list(walk(SKELETON))
    joint_uses = "\n".join(f"    USE hanim_{j}" for j, _ in joints)
    seg_uses = "\n".join(f"    USE hanim_{s}" for _, s in joints)
    return f"""#VRML V2.0 utf8 AndyLow stand-in, generated by models/make_andylow.py
# A low-poly cartoon humanoid in the H-Anim 1.1 style of 1998: every segment's
# vertices are in one global frame and every Joint center is 0 0 0.

{PROTOS}
WorldInfo {{
  title "AndyLow (hanim-tools stand-in)"
  info [ "Generated by models/make_andylow.py for hanim-tools" ]
}}
NavigationInfo {{ type [ "EXAMINE", "ANY" ] headlight TRUE }}

DEF Andy Humanoid {{
  name "Andy"
  version "1.1"
  info [
    "humanoidVersion=AndyLow stand-in 1.0"
    "authorName=hanim-tools"
    "copyright=generated by hanim-tools models/make_andylow.py"
    "usageRestrictions=free to use with hanim-tools"
    "height=1.75"
  ]
  humanoidBody [
{joint_text(SKELETON, 2)}
  ]
  joints [
{joint_uses}
  ]
  segments [
{seg_uses}
  ]
  sites [ USE hanim_skull_vertex_pt ]
  viewpoints [
    DEF Front_view Viewpoint {{ position 0 0.95 3.2 description "Front" }}
  ]
}}
"""


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else Path(__file__).resolve().parents[1] / "hanim_tools" / "data" / "AndyLow.wrl"
    out.write_text(build(), encoding="utf-8", newline="\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
