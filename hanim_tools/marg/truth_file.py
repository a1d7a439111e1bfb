"""The simulator's ground truth, written in bounded memory.

An hour of truth is 360,000 samples of fifteen sensors, about 1.4 GB of arrays: simulated in one go
and compressed in memory it took 3.9 GB. Here the motion is simulated a minute at a time; each
per-sample array's rows go to a scratch file beside the output as they come, and the ``.npz`` (a zip
of ``.npy`` members, as ``np.savez_compressed`` writes it) is then streamed from them, member by
member. Memory stays that of one minute, whatever the duration. A duration of a minute or less is
one piece, the same truth :func:`sim.simulate` gives.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from hanim_tools.marg import sim

__all__ = ["PIECE_SECONDS", "write_truth"]

PIECE_SECONDS = 60.0
_PER_SAMPLE = ("t", "q_sensor", "q_segment", "q_local", "gyr", "acc", "mag", "counts", "positions", "contact")
_BLOCK = 4 << 20


def _pieces(total: int, rate_hz: float):
    step = max(1, int(round(PIECE_SECONDS * rate_hz)))
    for first in range(0, total, step):
        yield first, min(step, total - first)


def _member(zf: zipfile.ZipFile, name: str):
    return zf.open(name + ".npy", "w", force_zip64=True)


@contextlib.contextmanager
def _scratch_folder(scratch: str | Path | None) -> Iterator[Path]:
    """A fresh folder for the scratch files, removed however the block ends.

    Its name is chosen before it is made, so that a Ctrl-C at any moment after ``mkdir`` (inside
    ``tempfile.mkdtemp``, before its name came back, it left a ``hanim-truth-*`` folder beside the
    output once) is cleaned up by the ``finally``.
    """
    folder = Path(scratch if scratch is not None else tempfile.gettempdir()) / f"hanim-truth-{secrets.token_hex(6)}"
    ours = True
    try:
        try:
            os.mkdir(folder, 0o700)
        except OSError:
            ours = False  # not made, or not ours: nothing to remove
            raise
        yield folder
    finally:
        if ours:
            shutil.rmtree(folder, ignore_errors=True)


def write_truth(out: BinaryIO, motion: sim.Motion, *, rate_hz: float, duration: float, model: sim.SensorModel,
                disturbance=None, progress: Callable[[str, float, float], None] | None = None,
                scratch: str | Path | None = None, compresslevel: int = 1) -> int:
    """Simulate ``duration`` s of ``motion`` and write its truth file (``.npz``) to ``out``; the samples.

    ``progress(stage, done, total)`` hears of each piece simulated ("simulate") and each byte
    compressed ("write"). ``scratch``: the folder for the scratch files (default the system's).
    """
    total = max(1, int(round(duration * rate_hz)))
    with _scratch_folder(scratch) as tmp:
        rows = {name: open(Path(tmp) / name, "wb") for name in _PER_SAMPLE}
        headers: dict[str, dict] = {}
        static: dict[str, np.ndarray] = {}
        try:
            for first, n in _pieces(total, rate_hz):
                rec = sim.simulate(motion, rate_hz=rate_hz, duration=n / rate_hz, start=first / rate_hz,
                                   model=model, disturbance=disturbance)
                arrays = rec.save()
                if not static:
                    static = {k: v for k, v in arrays.items() if k not in _PER_SAMPLE}
                for name in _PER_SAMPLE:
                    a = np.ascontiguousarray(arrays[name])
                    if name not in headers:
                        headers[name] = np.lib.format.header_data_from_array_1_0(a)
                    rows[name].write(a.tobytes())
                del rec, arrays
                if progress is not None:
                    progress("simulate", first + n, total)
        finally:
            for fh in rows.values():
                fh.close()
        size = sum((Path(tmp) / name).stat().st_size for name in _PER_SAMPLE)
        written = 0
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel,
                             allowZip64=True) as zf:
            for name in _PER_SAMPLE:
                header = dict(headers[name])
                header["shape"] = (total, *header["shape"][1:])
                with _member(zf, name) as member, open(Path(tmp) / name, "rb") as src:
                    np.lib.format.write_array_header_1_0(member, header)
                    while block := src.read(_BLOCK):
                        member.write(block)
                        written += len(block)
                        if progress is not None:
                            progress("write", written, size)
            for name, value in static.items():
                with _member(zf, name) as member:
                    np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
    return total
