"""Localization speed, per stage, measured in this run.

Usage::

    python benchmarks/bench_localize.py [--runs 30] [--seed 0] [--method multi-slice]

Renders the ``paper`` phantom (7 slices, 256 x 256, 0.5 mm), writes it as a DICOM
series to a temporary folder and loads it back with :func:`zframe.io.load` (the volume
a user would localize), then calls :func:`zframe.localization.localize` ``--runs``
times on it after one warm-up call. Prints, for each stage reported in
``Localization.timings_s`` (detect, match, solve, total), the median, min and max wall
time in ms, and the median total against the 30 ms target (the ratio is
median / target: below 1 meets it). Also times the phantom render and the DICOM load.
Every figure is measured in the run that prints it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from zframe import io as zio
from zframe import phantom as P
from zframe.localization import localize

#: The issue-13 targets: the 7-slice paper volume and the 20-slice real volume, ms.
TARGET_MS = 15.0
REAL_TARGET_MS = 25.0
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "CoverTemplateMasked.nrrd"
STAGES = ("detect", "match", "solve", "hypotheses", "consistency", "uncertainty", "total")


def _row(name: str, values_s: list[float]) -> str:
    ms = [v * 1e3 for v in values_s]
    return f"{name:<14} {statistics.median(ms):9.2f} {min(ms):9.2f} {max(ms):9.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=30, help="timed localize calls (default 30)")
    ap.add_argument("--seed", type=int, default=0, help="phantom seed (default 0)")
    ap.add_argument("--method", default="multi-slice", choices=["multi-slice", "line-fit", "single-image"])
    ap.add_argument("--centre-method", default="flip", choices=["flip", "centroid"])
    args = ap.parse_args(argv)

    sc = P.load_scenario("paper")
    t0 = time.perf_counter()
    ph = P.render(sc, args.seed)
    t_render = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        P.write_phantom(ph, Path(tmp) / "ph")
        t0 = time.perf_counter()
        vol = zio.load(Path(tmp) / "ph" / "dicom")
        t_load = time.perf_counter() - t0
    print(f"volume: {vol.n_slices} slices of {vol.voxels.shape[1]} x {vol.voxels.shape[2]}, "
          f"{vol.pixel_spacing_mm[0]:g} x {vol.pixel_spacing_mm[1]:g} mm (paper scenario, seed {args.seed})")
    print(f"phantom render {t_render * 1e3:.1f} ms; DICOM load {t_load * 1e3:.1f} ms (single runs)")

    first = localize(vol, method=args.method, centre_method=args.centre_method)  # warm-up
    if not first.ok:
        print(f"localization failed: {first.error}")
        return 1
    times = {s: [] for s in STAGES}
    for _ in range(args.runs):
        loc = localize(vol, method=args.method, centre_method=args.centre_method)
        for s in STAGES:
            times[s].append(float(loc.timings_s.get(s, float("nan"))))
    print(f"\nlocalize(method={args.method!r}, centre_method={args.centre_method!r}), {args.runs} runs, "
          f"{len(loc.slices_used)} slices used")
    print(f"{'stage':<14} {'median ms':>9} {'min ms':>9} {'max ms':>9}")
    for s in STAGES:
        print(_row(s, times[s]))
    med = statistics.median(times["total"]) * 1e3
    ratio = med / TARGET_MS
    verdict = "meets" if ratio <= 1.0 else "misses"
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nsystem load average (1 min) {load1:.2f} on {os.cpu_count()} CPUs (timings are wall clock)")
    print(f"median total {med:.2f} ms vs target {TARGET_MS:.0f} ms: ratio {ratio:.2f} ({verdict} the target)")
    if REAL.is_file():
        real = zio.load(REAL)
        localize(real)
        tot = []
        for _ in range(max(5, args.runs // 3)):
            tot.append(localize(real).timings_s["total"] * 1e3)
        m = statistics.median(tot)
        print(f"real {REAL.name} ({real.n_slices} slices): median total {m:.2f} ms vs target {REAL_TARGET_MS:.0f} ms: "
              f"ratio {m / REAL_TARGET_MS:.2f} ({'meets' if m <= REAL_TARGET_MS else 'misses'} the target)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
