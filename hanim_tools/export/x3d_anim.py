"""X3D out with the motion in it: the humanoid (as hanim-rebase writes it) and its animation.

X3D 4.0: an ``HAnimMotion`` (ISO/IEC 19775-1 26.3.x, H-Anim 2.0 motion data) in the humanoid's
``motions``: ``joints`` names the animated joints, ``channels`` gives each ``3 Zrotation Xrotation
Yrotation`` (the root ``6 Xposition Yposition Zposition ...`` when the clip moves it), ``values``
holds one frame after another in degrees (as BVH does), ``frameDuration`` is one sample
period; the clip is resampled to an even rate first. Every joint has its H-Anim 2.0 name there (the root
``humanoid_root``, which is how an HAnimMotion can reach it; the ankles ``l_talocrural``). X3D 3.3: a ``TimeSensor`` (``cycleInterval``
the clip's duration, looping) with one ``OrientationInterpolator`` per animated joint, its keys
reduced to the ``tolerance`` (radians, 0: every sample), each ROUTEd to ``hanim_<joint>.set_rotation``.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import re

import numpy as np
from lxml import etree

from hanim_tools import quat
from hanim_tools.exchange.numfmt import format_floats
from hanim_tools.exchange.x3d_writer import X3DOptions, joint_def, to_x3d
from hanim_tools.humanoid.model import Humanoid
from hanim_tools.motion.clip import Clip, keyframes
from hanim_tools.export.bvh import euler_degrees
from hanim_tools.export.skeleton import root_translation
from hanim_tools.skeleton import to_hanim20

__all__ = ["to_x3d_motion", "write_x3d_motion", "CLOCK"]

CLOCK = "hanim_motion_clock"


BLOCK = 20_000  # samples formatted at a time: an hour's values never sit in memory as one string


def to_x3d_motion(clip: Clip, h: Humanoid, *, version: str = "4.0", tolerance: float = 0.0,
                  title: str | None = None) -> bytes:
    out = io.BytesIO()
    write_x3d_motion(clip, h, out, version=version, tolerance=tolerance, title=title)
    return out.getvalue()


def _floats(rows, n: int, group: int = 1):
    """Blocks of text of ``rows(a, b)`` (the numbers of samples a to b) for samples 0 to n, spaced as one
    attribute (``group`` numbers between commas, as format_floats spells them)."""
    for a in range(0, n, BLOCK):
        text = format_floats(rows(a, min(a + BLOCK, n)), group=group)
        yield (("," if group > 1 else "") + " " + text if a else text).encode()


def write_x3d_motion(clip: Clip, h: Humanoid, out, *, version: str = "4.0", tolerance: float = 0.0,
                     title: str | None = None) -> None:
    """The X3D file into a binary stream: the document with a mark in each long attribute, then the numbers
    a block at a time where the marks are."""
    if version == "4.0" and h.root.name == "HumanoidRoot":
        clip, h = _with_hanim20_names(clip, h)
    doc = etree.fromstring(to_x3d(h, X3DOptions(version=version, title=title)))
    streams: dict[str, object] = {}

    def mark(generator) -> str:
        key = f"@@hanim-values-{len(streams)}@@"
        streams[key] = generator
        return key

    if version == "4.0":
        # After the skeleton and the lists (the schema puts motions among the humanoid's node fields).
        doc.find("Scene").find(".//HAnimHumanoid").append(_hanim_motion(clip, h, mark))
    else:
        _interpolators(doc.find("Scene"), clip, h, tolerance, mark)
    text = etree.tostring(doc.getroottree(), xml_declaration=True, encoding="UTF-8", pretty_print=True)
    for piece in re.split(rb"(@@hanim-values-\d+@@)", text):
        gen = streams.get(piece.decode("ascii", "replace")) if piece.startswith(b"@@hanim-values-") else None
        if gen is None:
            out.write(piece)
        else:
            for block in gen:
                out.write(block)


def _with_hanim20_names(clip: Clip, h: Humanoid) -> tuple[Clip, Humanoid]:
    """The clip and the humanoid with every joint under its H-Anim 2.0 name.

    H-Anim 2.0 (X3D 4.0) names the root humanoid_root, and an HAnimMotion addresses joints by name:
    browsers take the 1.1 name HumanoidRoot as that one (X_ITE maps it so), which leaves a root actually
    named HumanoidRoot unreachable. The 4.0 file names it as H-Anim 2.0 does. Every joint takes its 2.0
    name then, not the root alone: a file that named the root humanoid_root and the others l_ankle,
    l_wrist mixed the two versions.
    """
    h = copy.deepcopy(h)
    for j in h.root.walk():
        j.name = to_hanim20(j.name)
    if h.order is not None:  # the joints list keeps its order (renamed, the root had gone last)
        h.order = [to_hanim20(n) for n in h.order]
    return dataclasses.replace(clip, names=[to_hanim20(n) for n in clip.names]), h


def _hanim_motion(clip: Clip, h: Humanoid, mark):
    """X3D 4.0: one HAnimMotion of the turning joints (and the root's place), evenly sampled."""
    animated = clip.turning() or [0]  # an HAnimMotion needs one joint at least
    if not np.allclose(np.diff(clip.times), 1.0 / clip.rate, rtol=1e-6, atol=1e-9):
        clip = clip.resampled(clip.rate)
    place = root_translation(clip, h)  # the root joint's translation per sample, humanoid units
    channels = ["6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if k == 0 and place is not None
                else "3 Zrotation Xrotation Yrotation" for k in animated]

    def values(a: int, b: int) -> np.ndarray:
        angles = euler_degrees(clip.rotations[a:b][:, animated])  # (n, A, 3) Z, X, Y
        cols = [np.concatenate([place[a:b], angles[:, i]], axis=1) if k == 0 and place is not None
                else angles[:, i] for i, k in enumerate(animated)]
        return np.concatenate(cols, axis=1).reshape(-1)

    motion = etree.Element("HAnimMotion", DEF="hanim_motion", description="motion", containerField="motions")
    motion.set("joints", " ".join(clip.names[k] for k in animated))
    motion.set("channels", " ".join(channels))
    motion.set("values", mark(_floats(values, clip.frames)))
    motion.set("frameDuration", format_floats([1.0 / clip.rate]))
    motion.set("loop", "true")
    motion.set("enabled", "true")
    return motion


def _interpolators(scene, clip: Clip, h: Humanoid, tolerance: float, mark) -> None:
    """X3D 3.3: a TimeSensor, an interpolator per turning joint (keyframes within ``tolerance``) and the
    root's PositionInterpolator, ROUTEd to the joints, put into ``scene`` before its Script."""
    animated = clip.turning() or [0]
    place = root_translation(clip, h)
    duration = max(clip.duration, 1.0 / clip.rate)
    clock = etree.Element("TimeSensor", DEF=CLOCK, cycleInterval=format_floats([duration]), loop="true")
    script = scene.find("Script")
    at = list(scene).index(script) if script is not None else len(scene)
    scene.insert(at, clock)
    at += 1
    routes = []
    for k in animated:
        keep = keyframes(clip.rotations[:, k], clip.times, tolerance)
        interp = etree.Element("OrientationInterpolator", DEF=f"{joint_def(clip.names[k])}_motion")
        interp.set("key", mark(_floats(lambda a, b, keep=keep: clip.times[keep[a:b]] / duration, len(keep))))
        interp.set("keyValue", mark(_floats(lambda a, b, keep=keep, k=k: quat.to_axis_angle(
            clip.rotations[keep[a:b], k]), len(keep), group=4)))
        scene.insert(at, interp)
        at += 1
        routes.append((CLOCK, "fraction_changed", interp.get("DEF"), "set_fraction"))
        routes.append((interp.get("DEF"), "value_changed", joint_def(clip.names[k]), "set_rotation"))
    if place is not None:
        pos = etree.Element("PositionInterpolator", DEF=f"{joint_def(clip.names[0])}_motion_position")
        pos.set("key", mark(_floats(lambda a, b: clip.times[a:b] / duration, clip.frames)))
        pos.set("keyValue", mark(_floats(lambda a, b: place[a:b], clip.frames, group=3)))
        scene.insert(at, pos)
        routes.append((CLOCK, "fraction_changed", pos.get("DEF"), "set_fraction"))
        routes.append((pos.get("DEF"), "value_changed", joint_def(clip.names[0]), "set_translation"))
    for a, b, c, d in routes:
        etree.SubElement(scene, "ROUTE", fromNode=a, fromField=b, toNode=c, toField=d)
