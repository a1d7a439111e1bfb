#!/usr/bin/env python3
"""Estimator throughput: QUEST in batch, and the streaming path for 15 sensors at 100 Hz.

* QUEST batch: samples per second of ``quest()`` on one million samples
  (one thread; numpy here does not parallelise these element-wise operations).
* Streaming: the CPU time (process time) of decoding, calibrating and
  estimating 15 sensors' datagrams sample by sample, as the server does,
  for 60 s of simulated 100 Hz data, as a share of one core.

Run ``python bench/bench_throughput.py``; it rewrites its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import machine, write_section  # noqa: E402
from hanim_tools.marg import quest, sim  # noqa: E402
from hanim_tools.marg.bank import SensorBank  # noqa: E402
from hanim_tools.marg.frames import Decoder  # noqa: E402


def quest_rate(n: int, repeat: int) -> float:
    rng = np.random.default_rng(0)
    acc = rng.normal(size=(n, 3)) + [0, 0, 9.8]
    mag = rng.normal(size=(n, 3)) * 5 + [0, 25, -43]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        quest(acc, mag)
        times.append(time.perf_counter() - t0)
    return n / statistics.median(times)


def streaming_share(estimator: str, seconds: float, layout: str) -> float:
    rec = sim.simulate(sim.builtin_motion("walk"), duration=seconds)
    # The datagrams of each sample instant (one tick of the sensors' clock), as the
    # adapters send them: one per sensor, or one 15-channel frame.
    ticks = [[d for _, d in g] for _, g in sim.udp_datagrams(rec, layout, 0)]
    bank = SensorBank(rec.calibration, rec.rate_hz, estimator=estimator)
    dec = Decoder()
    t0 = time.process_time()
    for grams in ticks:
        samples = []
        for d in grams:
            samples.extend(dec.feed(d))
        if samples:
            bank.update([s.sensor for s in samples], [s.counts for s in samples])
    cpu = time.process_time() - t0
    return 100.0 * cpu / seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    rate = quest_rate(1_000_000, 5)
    print(f"quest batch: {rate / 1e6:.2f} M samples/s", flush=True)
    rows = []
    for est in ("vqf", "quest"):
        for layout in ("frame", "sensor"):
            share = streaming_share(est, args.seconds, layout)
            rows.append((est, layout, share))
            print(f"streaming {est} {layout}: {share:.2f}% of one core", flush=True)
    lines = ["## Estimator throughput", "",
             f"Command: `python bench/bench_throughput.py --seconds {args.seconds:g}` on {machine()}.", "",
             f"QUEST batch on 1,000,000 samples: **{rate / 1e6:.2f} M samples/s** (median of 5; target at least 1 M/s).",
             "", "Streaming path (decode the datagrams of each sample instant, calibrate, estimate: what the",
             f"server does per tick) for 15 sensors at 100 Hz, CPU time over {args.seconds:g} s of data, as a share",
             "of one core:", "",
             "| estimator | layout | share of one core |", "| --- | --- | ---: |"]
    lines += [f"| {e}{' (default)' if e == 'vqf' else ''} | {lay} | {s:.2f}% |" for e, lay, s in rows]
    vqf_worst = max(s for e, _, s in rows if e == "vqf")
    lines += ["", f"Target: the default estimator's streaming path under 2% of one core (got {vqf_worst:.2f}% at worst)."]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("bench_throughput", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
