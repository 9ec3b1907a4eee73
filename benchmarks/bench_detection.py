"""Blob detection: speed per slice and recall on clinical-like slices, before and after.

Usage::

    python benchmarks/bench_detection.py [--baseline REV] [--runs 20] [--seeds 3]

"Before" is ``zframe/detection.py`` at git revision ``--baseline`` (default ``93d9c00``,
the detector that thresholded at fractions of the slice's brightest pixel), loaded from
``git show`` into a private module; "after" is the installed ``zframe.detection``. Both
run in this process on the same slices, interleaved, so load on the machine hits both.

Printed, every figure measured in this run:

- **ms per slice** (median over ``--runs`` passes; min of two interleaved rounds) for a
  ``paper`` phantom slice (256 x 256 at 0.5 mm, 7 tubes) and a slice of the ``clinical``
  scenario (256 x 256 at 0.625 mm, thighs beside the frame), for both centre methods,
  and the ratio after / before (below 1: faster).
- **recall** on ``--seeds`` volumes of the phantom generator's ``clinical`` scenario
  (unmasked 3D gradient-echo look: textured thighs with a fat rim as bright as the
  tubes, vessels, falloff to 30 % along the slab, tube SNR 15 down to 4-5, air pockets
  making crescents in the first slices): the share of visible crossings (truth.json's
  ``visible``) with a returned candidate within 2 mm, overall and per half of the slab,
  the share of slices showing >= 5 tubes where >= 5 were found, and the number of
  candidates per slice. Centre method ``flip`` (the default of ``localize``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from zframe import detection as new_detection
from zframe import phantom as P

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "93d9c00"


def clinical_volume(seed: int = 0):
    """The phantom generator's ``clinical`` scenario (see the module docstring).

    Returns
    -------
    volume : zframe.volume.Volume
    truth_rc : (K, n_tubes, 2) ndarray
        Truth crossings, pixel ``(row, col)``; NaN where absent.
    visible : (K, n_tubes) bool ndarray
        truth.json's ``visible`` flag (inside the image, fill >= 0.5, CNR >= 3).
    """
    ph = P.render(P.load_scenario("clinical"), seed=seed)
    _, truth_rc = ph.crossings()
    visible = np.array([[bool(t["visible"]) for t in row["tubes"]] for row in ph.truth["crossings"]])
    return ph.volume, truth_rc, visible


def recall(dets, truth_rc, visible, spacing, tol_mm: float = 2.0):
    """(found, visible) per slice: visible crossings with a candidate within ``tol_mm``."""
    sr, sc = spacing
    found = np.zeros(visible.shape, bool)
    for k, det in dets.items():
        if not det.blobs:
            continue
        c = np.array([b.centre_rc for b in det.blobs])
        for t in np.flatnonzero(visible[k]):
            d = np.hypot((c[:, 0] - truth_rc[k, t, 0]) * sr, (c[:, 1] - truth_rc[k, t, 1]) * sc)
            found[k, t] = d.min() <= tol_mm
    return found


def load_baseline(rev: str):
    """``zframe/detection.py`` at git revision ``rev`` as a private module."""
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:zframe/detection.py"],
                         check=True, capture_output=True, text=True).stdout
    tmp = Path(tempfile.mkdtemp()) / "zframe_detection_baseline.py"
    tmp.write_text(src)
    spec = importlib.util.spec_from_file_location("zframe_detection_baseline", tmp)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _time(mod, slices, spacing, centre_method, runs):
    """Median wall and process-CPU time of one call, ms (CPU time counts OpenCV's worker
    threads too, and is less disturbed than wall time when other jobs share the cores)."""
    wall, cpu = [], []
    for _ in range(runs):
        for img in slices:
            t0, c0 = time.perf_counter(), time.process_time()
            mod.detect_slice(img, spacing, 3.0, centre_method)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision of the 'before' detector")
    ap.add_argument("--runs", type=int, default=20, help="timing passes over the slices")
    ap.add_argument("--seeds", type=int, default=3, help="clinical-like volumes for the recall")
    args = ap.parse_args(argv)
    old = load_baseline(args.baseline)
    paper = P.render(P.load_scenario("paper"), seed=0).volume
    volumes = [clinical_volume(seed) for seed in range(args.seeds)]
    clin = volumes[0][0]
    sets = {
        "paper slice (256x256, 0.5 mm)": ([paper.voxels[3]], paper.pixel_spacing_mm),
        "clinical slice (256x256, 0.625 mm)": ([clin.voxels[10]], clin.pixel_spacing_mm),
    }
    print(f"detection speed, ms per slice (median of {args.runs} runs, best of 2 interleaved rounds; "
          f"CPU = process CPU time, wall = elapsed; machine load average {os.getloadavg()[0]:.1f})")
    print(f"{'slice':<36} {'centre':<9} {'CPU before':>10} {'after':>7} {'ratio':>6}   {'wall before':>11} "
          f"{'after':>7} {'ratio':>6}")
    for name, (slices, spacing) in sets.items():
        for cm in ("centroid", "flip"):
            rounds = [(_time(old, slices, spacing, cm, args.runs), _time(new_detection, slices, spacing, cm, args.runs))
                      for _ in range(2)]
            wb, wa = min(r[0][0] for r in rounds), min(r[1][0] for r in rounds)
            cb, ca = min(r[0][1] for r in rounds), min(r[1][1] for r in rounds)
            print(f"{name:<36} {cm:<9} {cb:10.2f} {ca:7.2f} {ca / cb:6.2f}   {wb:11.2f} {wa:7.2f} {wa / wb:6.2f}")
    print()
    n_vis = sum(int(v.sum()) for _, _, v in volumes)
    print(f"recall on {args.seeds} 'clinical' phantoms (seeds 0-{args.seeds - 1}, {n_vis} visible crossings; "
          "found = a candidate within 2 mm)")
    print(f"{'detector':<8} {'all':>7} {'first half':>11} {'second half':>12} {'slices >=5 found':>17} "
          f"{'cand/slice':>11}")
    for label, mod in (("before", old), ("after", new_detection)):
        founds, viss, halves, cands = [], [], [], []
        for vol, rc, vis in volumes:
            dets = {k: mod.detect_slice(vol.voxels[k], vol.pixel_spacing_mm, 3.0, "flip") for k in range(vol.n_slices)}
            founds.append(recall(dets, rc, vis, vol.pixel_spacing_mm))
            viss.append(vis)
            halves.append(np.arange(vol.n_slices) < vol.n_slices // 2)
            cands += [len(d.blobs) for d in dets.values()]
        found, vis, half = np.concatenate(founds), np.concatenate(viss), np.concatenate(halves)
        seen = vis.sum(1) >= 5
        good = (found.sum(1) >= 5)[seen]
        print(f"{label:<8} {found[vis].mean():7.1%} {found[half][vis[half]].mean():11.1%} "
              f"{found[~half][vis[~half]].mean():12.1%} {good.mean():10.1%} ({good.sum()}/{seen.sum()}) "
              f"{np.mean(cands):11.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
