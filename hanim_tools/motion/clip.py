"""The motion model every exporter shares: a skeleton, sample times and a rotation per joint.

A :class:`Clip` is what a recording, ``hanim-sim --out`` ground truth or a list of poses from
the Python API becomes: joint names with their parents (parents first), the times of the samples
(seconds from the first), the joint-local rotations of the nested skeleton at each (w, x, y, z,
in the X3D frame: the same rotations the MotionUpdater's ``set_pose`` takes), and optionally the
root's translation. Clips are resampled (:meth:`Clip.resampled`, slerp), cut to a time range
(:meth:`Clip.between`), put on a humanoid's skeleton (:meth:`Clip.on`), and reduced to keyframes
within an angle bound (:func:`keyframes`), since an hour at 100 Hz is 360,000 frames.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.quat import angle_between
from hanim_tools.skeleton import ANDY15_PARENTS

__all__ = ["Clip", "slerp", "keyframes", "angle_between"]


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions ``a`` and ``b`` (broadcast), ``t`` in [0, 1]."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    t = np.asarray(t, dtype=float)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(small, 1.0, s))
    wb = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, s))
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


@dataclass
class Clip:
    """Motion on a skeleton. ``rotations`` (T, J, 4) joint-local w, x, y, z (X3D frame);
    ``times`` (T,) seconds, increasing; ``translation`` (T, 3) of the root from where it rests
    (metres), or None; ``rest_root`` (3,): where the performer's root rests (metres, the floor at
    y = 0), which scales the translation to a humanoid of other proportions, or None."""

    names: list[str]
    parents: list[int]
    rate: float
    times: np.ndarray
    rotations: np.ndarray
    translation: np.ndarray | None = None
    rest_root: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=float).reshape(-1)
        self.rotations = np.asarray(self.rotations, dtype=float)
        T, J = len(self.times), len(self.names)
        if self.rotations.shape != (T, J, 4):
            raise HanimError(f"a clip of {T} samples and {J} joints needs rotations of shape ({T}, {J}, 4), "
                             f"got {self.rotations.shape}")
        if len(self.parents) != J or any(not (-1 <= p < k) for k, p in enumerate(self.parents)):
            raise HanimError("a clip's parents must name one parent per joint, parents first (-1 for the root)")
        if T and np.any(np.diff(self.times) <= 0):
            raise HanimError("a clip's sample times must increase")
        if not 0 < self.rate <= 10000:
            raise HanimError(f"a clip's rate must be in Hz, got {self.rate}")
        if not np.isfinite(self.rotations).all():
            raise HanimError("a clip's rotations must be finite")
        # unit already (a long take, checked a piece at a time): no copy
        if any(not np.allclose(np.linalg.norm(self.rotations[a:a + 65536], axis=-1), 1.0, rtol=0, atol=1e-6)
               for a in range(0, T, 65536)):
            norms = np.linalg.norm(self.rotations, axis=-1, keepdims=True)
            self.rotations = self.rotations / np.where(norms == 0, 1.0, norms)
        if self.translation is not None:
            self.translation = np.asarray(self.translation, dtype=float).reshape(T, 3)
            if not np.isfinite(self.translation).all():
                raise HanimError("a clip's translation must be finite")
        if self.rest_root is not None:
            self.rest_root = np.asarray(self.rest_root, dtype=float).reshape(3)

    @property
    def frames(self) -> int:
        return len(self.times)

    def turning(self) -> list[int]:
        """The joints whose rotation is not the identity at some sample."""
        return [k for k in range(len(self.names)) if not np.allclose(np.abs(self.rotations[:, k, 0]), 1.0, atol=1e-12)]

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0]) if len(self.times) else 0.0

    # -- construction ---------------------------------------------------------
    @classmethod
    def from_truth(cls, data: Mapping[str, np.ndarray]) -> Clip:
        """From ``hanim-sim --out`` ground truth (the npz arrays): its joint-local orientations."""

        try:
            names = [str(n) for n in data["joints"]]
            rot = np.asarray(data["q_local"], dtype=float)
            t = np.asarray(data["t"], dtype=float)
            rate = float(data["rate_hz"])
        except KeyError as exc:
            raise HanimError(f"not hanim-sim ground truth: no {exc.args[0]!r} array") from None
        translation = None
        pos, off = data.get("positions"), data.get("offsets")
        if pos is not None and off is not None and np.shape(pos) == (len(t), len(names), 3):
            translation = np.asarray(pos, dtype=float)[:, 0] - np.asarray(off, dtype=float)[0]
        rest = None if off is None else np.asarray(off, dtype=float)[0]
        return cls(names, list(ANDY15_PARENTS), rate, t - t[0], rot, translation, rest)

    # -- operations -----------------------------------------------------------
    def sample(self, t: np.ndarray) -> np.ndarray:
        """Rotations (len(t), J, 4) at times ``t`` (slerp between samples, held at the ends)."""
        t = np.clip(np.asarray(t, dtype=float).reshape(-1), self.times[0], self.times[-1])
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, max(self.frames - 2, 0))
        if self.frames == 1:
            return np.repeat(self.rotations[:1], len(t), axis=0)
        span = self.times[i + 1] - self.times[i]
        u = np.clip((t - self.times[i]) / span, 0.0, 1.0)
        return slerp(self.rotations[i], self.rotations[i + 1], np.repeat(u[:, None], len(self.names), axis=1))

    def resampled(self, rate: float) -> Clip:
        """The clip at ``rate`` Hz, from its first sample to its last."""
        n = int(np.floor(self.duration * rate + 1e-9)) + 1
        t = self.times[0] + np.arange(n) / rate
        tr = None
        if self.translation is not None:
            tr = np.stack([np.interp(t, self.times, self.translation[:, k]) for k in range(3)], axis=1)
        return dataclasses.replace(self, rate=float(rate), times=t - t[0], rotations=self.sample(t), translation=tr)

    def block(self, a: int, b: int) -> Clip:
        """Samples ``a`` to ``b`` (indices) as they are (times not shifted): a piece of a long take,
        without copying the rest."""
        return Clip(self.names, self.parents, self.rate, self.times[a:b], self.rotations[a:b],
                    None if self.translation is None else self.translation[a:b], self.rest_root)

    def between(self, start: float | None = None, end: float | None = None) -> Clip:
        """The samples from ``start`` to ``end`` seconds (of the clip's time), times from 0 again."""
        lo = -np.inf if start is None else start
        hi = np.inf if end is None else end
        keep = (self.times >= lo - 1e-9) & (self.times <= hi + 1e-9)
        if not keep.any():
            raise HanimError(f"no samples between {start} s and {end} s (the clip lasts {self.duration:.3f} s)")
        t = self.times[keep]
        return dataclasses.replace(self, times=t - t[0], rotations=self.rotations[keep],
                                   translation=None if self.translation is None else self.translation[keep])

    def on(self, names: Sequence[str], parents: Sequence[int], mapping: Mapping[str, str] | None = None) -> Clip:
        """The clip on another skeleton (a humanoid's joints): each joint takes the clip's joint of its
        name (or of ``mapping[name]``), the others hold the identity. At least one must match."""
        mapping = dict(mapping or {})
        if list(names) == list(self.names) and not mapping:  # the same skeleton: nothing to copy
            return Clip(list(names), list(parents), self.rate, self.times, self.rotations, self.translation,
                        self.rest_root)
        index = {n: k for k, n in enumerate(self.names)}
        rot = np.tile(quat.identity(), (self.frames, len(names), 1))
        matched = 0
        for k, n in enumerate(names):
            src = index.get(mapping.get(n, n))
            if src is not None:
                rot[:, k] = self.rotations[:, src]
                matched += 1
        if not matched:
            raise HanimError(f"none of the clip's joints ({', '.join(self.names[:5])}...) is a joint of the "
                             "humanoid; map them with --joints")
        return Clip(list(names), list(parents), self.rate, self.times, rot, self.translation, self.rest_root)


def keyframes(values: np.ndarray, times: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the samples to keep so that slerp between kept samples stays within ``tolerance``
    radians of every sample of one joint's rotations ``values`` (T, 4); the first and last are kept.

    Removal in passes, every step vectorised over the whole take: in each pass every other inner
    kept sample is a candidate (so a candidate's neighbours stay kept during the pass), and it goes
    when slerp between its neighbours stays within the bound at every sample between them. Passes
    repeat until none goes: about twice the log of the longest run, O(T) each.
    """
    values = np.asarray(values, dtype=float)
    times = np.asarray(times, dtype=float)
    T = len(values)
    if T <= 2 or tolerance <= 0:
        return np.arange(T)
    kept = np.arange(T)
    while True:
        removed = False
        for first in (1, 2):
            if len(kept) <= 2:
                return kept
            cand = np.arange(first, len(kept) - 1, 2)  # positions in ``kept``, never adjacent
            if not len(cand):
                continue
            a, b = kept[cand - 1], kept[cand + 1]
            lengths = b - a - 1  # samples strictly between the neighbours (the candidate among them)
            starts = np.cumsum(lengths) - lengths
            idx = np.arange(lengths.sum()) - np.repeat(starts, lengths) + np.repeat(a, lengths) + 1
            owner = np.repeat(np.arange(len(cand)), lengths)
            u = (times[idx] - times[a[owner]]) / (times[b[owner]] - times[a[owner]])
            err = angle_between(slerp(values[a[owner]], values[b[owner]], u), values[idx])
            worst = np.maximum.reduceat(err, starts)  # every length is at least 1: the candidate
            drop = cand[worst <= tolerance]
            if len(drop):
                kept = np.delete(kept, drop)
                removed = True
        if not removed:
            return kept
