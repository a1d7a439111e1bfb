"""A raw sensor recording made into motion offline: the samples of every sensor per instant, fused into
orientations (by VQF's offline estimator by default, which looks ahead), then the body (a full reset in
the default pose, the joints, the root from the feet) as a clip to export.

Raw recordings are ``hanim-record --sensor-port``'s MCAP files (every datagram that reached the sensor
ports) and ``hanim-sim --raw``'s byte streams; sensor k drives joint k of the thesis's 15 joints, as
``hanim-serve`` has it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hanim_tools import files, quat
from hanim_tools.errors import HanimError
from hanim_tools.marg.calibration import Calibration
from hanim_tools.marg.estimators import ESTIMATORS, OFFLINE_ESTIMATORS, estimate_orientation
from hanim_tools.marg.frames import CounterClock, Decoder
from hanim_tools.motion.body import Body, FilterParams
from hanim_tools.motion.clip import Clip
from hanim_tools.motion.proportions import BodyDescription
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS, sole_points

__all__ = ["NoSamples", "RawSamples", "RawBody", "raw_samples", "fuse", "still_instant", "solve_raw", "solve_fused",
           "raw_clip", "fit_body", "RAW_ESTIMATORS"]

log = logging.getLogger(__name__)

RAW_ESTIMATORS = (*OFFLINE_ESTIMATORS, *ESTIMATORS)
STILL_RATE = 0.15  # rad/s: every sensor turning slower than this is standing still
MIN_WALK = 8.0  # seconds of walking after the reset that a leg fit needs
_MCAP = b"\x89MCAP0\r\n"


class NoSamples(HanimError):
    """The file holds no MARG sample at all (it is not a raw recording)."""


@dataclass
class RawSamples:
    """Every sensor's raw counts per sample instant: ``counts`` (N, S, 9) (NaN where a sample is
    missing), ``present`` (N, S), at ``rate`` Hz from the first instant."""

    counts: np.ndarray
    present: np.ndarray
    rate: float

    @property
    def instants(self) -> int:
        return len(self.counts)


def _unwrap(counters: list[int]) -> np.ndarray:
    """16-bit sample counters in arrival order as sample numbers (each step taken as the shorter way)."""
    c = np.asarray(counters, dtype=np.int64)
    d = (np.diff(c) + 32768) % 65536 - 32768
    return np.concatenate([[0], np.cumsum(d)]) + c[0]


MAX_LEAP = 100  # instants: a counter leaping further forward (or back) is a break, kept as one instant


def _bounded(number: np.ndarray, samples: int) -> np.ndarray:
    """Sample numbers whose instants are bounded by the samples that exist: where the numbers span more
    than twice as many instants as there are samples (a hostile file leaped 32,767 a sample: 1.3 KB asked
    for 3.27 GB), each leap of more than :data:`MAX_LEAP` instants, either way, is taken as a break of one
    instant. A recording that lost samples here and there keeps its timing."""
    span = int(number.max() - number.min()) + 1
    if span <= 2 * samples + 1000:
        return number
    order = np.argsort(number, kind="stable")
    d = np.diff(number[order])
    d = np.where(d > MAX_LEAP, 1, d)
    out = np.empty_like(number)
    out[order] = np.concatenate([[0], np.cumsum(d)]) + number[order[0]]
    log.warning("the sample counters leap (%d instants for %d samples); each leap of more than %d instants is "
                "taken as a break", span, samples, MAX_LEAP)
    return out


def raw_samples(path: str, *, rate: float | None = None, sensors: int = 15) -> RawSamples:
    """The samples of a raw recording (MCAP of ``hanim-record --sensor-port``, or a byte stream of either
    MARG layout); ``rate`` (Hz) overrides the recording's (a byte stream says none: 100)."""
    from hanim_tools.recording.mcap_io import read_sensors

    with files.open_binary(path, "recording") as f:
        head = f.read(8)
    got: list = []
    if head == _MCAP:
        rec = read_sensors(path)
        setup = rec.setup
        layout = setup.get("layout", "sensor")
        clock = CounterClock()
        decoders: dict[int, Decoder] = {}
        for k, _, data in rec.datagrams:
            dec = decoders.get(k)
            if dec is None:
                dec = decoders[k] = Decoder(k, clock) if layout == "compact" else Decoder()
            got += dec.feed(data)
        r = setup.get("rate", 100.0)
        rate = rate or (float(r) if type(r) in (int, float) and 1 <= r <= 10000 else 100.0)
    else:
        got = Decoder().feed(files.read_bytes(path, "recording"))
        rate = rate or 100.0
    got = [s for s in got if s.sensor < sensors]
    if not got:
        raise NoSamples(f"{path}: no MARG samples in the recording")
    number = _bounded(_unwrap([s.counter for s in got]), len(got))
    first = number.min()
    n = int(number.max() - first) + 1
    if n > 10_000_000:
        raise HanimError(f"{path}: its sample counters span {n} instants; not one recording")
    counts = np.full((n, sensors, 9), np.nan)
    present = np.zeros((n, sensors), dtype=bool)
    for s, i in zip(got, number - first):
        counts[i, s.sensor] = s.counts
        present[i, s.sensor] = True
    return RawSamples(counts, present, float(rate))


def fuse(samples: RawSamples, calibration: Calibration | None, estimator: str = "vqf-offline"):
    """Orientations (N, S, 4) (sensor-to-earth, ENU), angular speeds (N, S) and specific forces in the
    earth frame (N, S, 3) of every sensor per instant (NaN where a sensor has no sample: its orientation
    then holds the one before)."""
    if estimator not in RAW_ESTIMATORS:
        raise HanimError(f"unknown estimator {estimator!r}; expected one of {', '.join(RAW_ESTIMATORS)}")
    cal = calibration or Calibration()
    n, s = samples.present.shape
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, s, 1))
    rate = np.full((n, s), np.nan)
    force = np.full((n, s, 3), np.nan)
    for j in range(s):
        have = samples.present[:, j]
        if not have.any():
            continue
        g, a, m = cal[j].apply(samples.counts[have, j])
        q = estimate_orientation(g, a, m, rate_hz=samples.rate, estimator=estimator)
        idx = np.maximum.accumulate(np.where(have, np.arange(n), -1))
        rows = np.cumsum(have) - 1
        quats[idx >= 0, j] = q[rows[idx >= 0]]
        rate[have, j] = np.linalg.norm(g, axis=1)
        force[have, j] = quat.rotate(q, a)
    return quats, rate, force


def still_instant(rate: np.ndarray, present: np.ndarray, fs: float, seconds: float = 1.0) -> int | None:
    """The last instant of the first ``seconds`` in which every sensor heard turns slower than
    :data:`STILL_RATE` (the default pose a performer holds for a reset), or None."""
    live = present.any(axis=0)
    calm = np.all(np.where(present[:, live], rate[:, live] < STILL_RATE, True), axis=1) & present[:, live].any(axis=1)
    need = max(1, int(round(seconds * fs)))
    run = 0
    for i, ok in enumerate(calm):
        run = run + 1 if ok else 0
        if run >= need:
            return i
    return None


@dataclass
class RawBody:
    """A raw recording solved: from the reset on, per instant, the segments' world orientations and the
    joints' local rotations (n, J, 4), the root's place (n, 3), each foot's stance (n, 2) and the pelvis
    sensor's specific force in the body's world frame (n, 3); the :class:`Body` that solved it."""

    world: np.ndarray
    local: np.ndarray
    root: np.ndarray
    contact: np.ndarray
    pelvis_force: np.ndarray
    rate: float
    reset_index: int
    body: Body


def solve_raw(path: str, calibration: Calibration | None = None, *, estimator: str = "vqf-offline",
              reset_at: float | None = None, body: BodyDescription | None = None, smoothing: float = 0.0,
              rate: float | None = None, root_options=None) -> RawBody:
    """A raw recording fused by ``estimator`` and solved by a body of ``body``'s proportions, with a full
    reset at ``reset_at`` seconds (default: the end of the first second in which every sensor keeps
    still, the default pose)."""
    samples = raw_samples(path, rate=rate)
    quats, speed, force = fuse(samples, calibration, estimator)
    fs = samples.rate
    if reset_at is None:
        r = still_instant(speed, samples.present, fs)
        if r is None:
            raise HanimError(f"{path}: no second in which every sensor keeps still (the default pose for the "
                             "reset): record a standing start (hanim-sim --hold 3), give the sensors' --calibration "
                             "(a gyroscope's bias looks like turning), or say when the performer stood in it with "
                             "--reset-at SECONDS")
    else:
        r = int(round(reset_at * fs))
        if not 0 <= r < samples.instants:
            raise HanimError(f"--reset-at {reset_at:g} s is outside the recording (0 to "
                             f"{(samples.instants - 1) / fs:.2f} s)")
    got = solve_fused(quats, samples.present, speed, force, fs, r, body, smoothing=smoothing,
                      root_options=root_options)
    log.info("%s: %d instants at %g Hz fused by %s, reset at %.2f s", path, samples.instants, fs, estimator, r / fs)
    return got


def solve_fused(quats: np.ndarray, present: np.ndarray, speed: np.ndarray, force: np.ndarray, fs: float, r: int,
                body: BodyDescription | None = None, *, smoothing: float = 0.0, root_options=None) -> RawBody:
    """Fused sensors (orientations (N, 15, 4) ENU, which are there (N, 15), angular speeds (N, 15), specific
    forces in the earth frame (N, 15, 3)) solved by a body of ``body``'s proportions with a full reset at
    instant ``r``, from it on."""
    desc = body or BodyDescription()
    b = Body(ANDY15_NAMES, ANDY15_PARENTS, desc.offsets(), rate=fs, filter=FilterParams(smoothing),
             root_options=root_options)
    live = present.any(axis=0)
    b.reset(quats[r], live)
    n = len(quats) - r
    J = len(ANDY15_NAMES)
    world, local = np.empty((n, J, 4)), np.empty((n, J, 4))
    root, contact = np.empty((n, 3)), np.zeros((n, 2), dtype=bool)
    for i in range(n):
        k = r + i
        pose = b.solve(quats[k], live, 1.0 / fs, speed[k], force[k])
        world[i], local[i], root[i], contact[i] = pose.world, pose.local, pose.root, pose.contact
    return RawBody(world, local, root, contact, b.earth_to_world(force[r:, 0]), fs, r, b)


def raw_clip(path: str, calibration: Calibration | None = None, *, estimator: str = "vqf-offline",
             reset_at: float | None = None, body: BodyDescription | None = None, smoothing: float = 0.0,
             rate: float | None = None) -> Clip:
    """A raw recording as the body's motion (:func:`solve_raw`), the frames from the reset on."""
    got = solve_raw(path, calibration, estimator=estimator, reset_at=reset_at, body=body, smoothing=smoothing,
                    rate=rate)
    n = len(got.local)
    rest = got.body.rest_root
    return Clip(list(ANDY15_NAMES), list(ANDY15_PARENTS), got.rate, np.arange(n) / got.rate,
                quat.canonical(got.local), got.root - rest, rest)


def fit_body(path: str, calibration: Calibration | None = None, *, estimator: str = "vqf-offline",
             reset_at: float | None = None, body: BodyDescription | None = None, rate: float | None = None):
    """The performer's thigh and shank lengths fitted from a raw recording of them walking
    (:func:`hanim_tools.motion.fit.fit_legs`): (their body description, the fit). ``body`` gives the
    height and the lengths to start from (default Andy's)."""
    from hanim_tools.motion.fit import fit_legs
    from hanim_tools.motion.root import RootOptions

    desc = body or BodyDescription()
    # planted feet: the fit's equations hold where a sole point keeps still
    got = solve_raw(path, calibration, estimator=estimator, reset_at=reset_at, body=desc, rate=rate,
                    root_options=RootOptions(rolling=False))
    after = len(got.local) / got.rate
    if after < MIN_WALK:
        # the first still second was the walk's end: the documented command, without a standing start, reset
        # there and fitted nothing ("the fitted legs are not a person's")
        raise HanimError(f"{path}: only {after:.1f} s of the recording follow its reset at {got.reset_index / got.rate:.2f} s "
                         "(the first second in which every sensor keeps still): record a standing start in the "
                         f"default pose (hanim-sim --hold 3), then {MIN_WALK:g} s or more of walking, or give "
                         "--reset-at")
    off = desc.offsets()
    j = {n: k for k, n in enumerate(ANDY15_NAMES)}
    legs = [(j[f"{s}_hip"], j[f"{s}_knee"], j[f"{s}_ankle"]) for s in ("l", "r")]
    soles = sole_points(off)
    fit = fit_legs(got.world, got.pelvis_force, got.contact, parents=ANDY15_PARENTS, offsets=off, legs=legs,
                   soles=soles, rate=got.rate)
    lengths = dict(desc.lengths)
    lengths.update(thigh=round(fit.thigh, 4), shank=round(fit.shank, 4))
    return BodyDescription(desc.height, lengths), fit
