"""Blob detection: speed per slice and recall on clinical-like slices, before and after.

Usage::

    python benchmarks/bench_detection.py [--baseline REV] [--runs 20] [--seeds 3]

"Before" is ``zframe/detection.py`` at git revision ``--baseline`` (default ``93d9c00``,
the detector that thresholded at fractions of the slice's brightest pixel), loaded from
``git show`` into a private module; "after" is the installed ``zframe.detection``. Both
run in this process on the same slices, interleaved, so load on the machine hits both.

Printed, every figure measured in this run:

- **ms per slice** (median over ``--runs`` passes; min of two interleaved rounds) for a
  ``paper`` phantom slice (256 x 256 at 0.5 mm, 7 tubes) and a 256 x 256 clinical-like
  slice (below), for both centre methods, and the ratio after / before (below 1:
  faster).
- **recall**: the share of visible tube crossings (truth fill >= 0.5, inside the image)
  with a returned candidate within 2 mm, on ``--seeds`` clinical-like volumes, per
  slice group (bright end, dim end) and overall, and the share of slices where at least
  5 of the 7 crossings were found; also the number of candidates per slice.

Clinical-like volumes (until the phantom generator's own ``clinical`` scenario is used):
the noise-free ``paper`` geometry at 0.625 mm, 20 slices of 2 mm with the slab running
3-5 mm past the tube ends, then, in numpy: two large bright textured regions (the
thighs, level 0.7-0.9 of the tube fluid, texture changing over ~4 mm along the slab,
with a 4 mm fat rim at 1.1) left and right of the frame and partly outside the field of
view, three vessel-like bright discs winding across slices, a 3x falloff of all signal from the first slice to the last, an
in-plane coil gradient, crescent-shaped sections in the first two slices (an air pocket
bites 40 % of each section), one hot pixel at 10x and one 3 mm marker at 3x the tube
signal, then Rician noise at SNR 15 of the tube signal (5 at the dim end).
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from zframe import detection as new_detection
from zframe import phantom as P

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "93d9c00"


def clinical_like(seed: int = 0, snr: float = 15.0, falloff: float = 3.0):
    """A clinical-like volume with known tube crossings (see the module docstring).

    Returns
    -------
    volume : zframe.volume.Volume
        20 slices of 256 x 256 at 0.625 mm (float32).
    truth_rc : (20, 7, 2) ndarray
        Truth crossings, pixel ``(row, col)``; NaN where absent.
    visible : (20, 7) bool ndarray
        Crossings inside the image with at least half a section of fluid in the slab.
    """
    rng = np.random.default_rng(seed)
    sc = P.load_scenario(
        "paper", snr=None, rows=256, cols=256, pixel_spacing_mm=[0.625, 0.625], n_slices=20,
        slice_thickness_mm=2.0, slab_offset_mm=float(rng.uniform(13.0, 15.0)), psf_fwhm_mm=0.7,
        coil_shading=0.15, max_tilt_deg=8.0,
    )
    ph = P.render(sc, seed=int(rng.integers(2**31)))
    vol = ph.volume
    _, truth_rc = ph.crossings()
    fill = np.array([[t["fill"] for t in row["tubes"]] for row in ph.truth["crossings"]])
    visible = np.isfinite(truth_rc[..., 0]) & (fill >= 0.5)
    K, R, C = vol.voxels.shape
    sr, scol = vol.pixel_spacing_mm
    S = float(sc.signal)
    rr, cc = np.mgrid[0:R, 0:C].astype(np.float64)
    centre = np.nanmean(truth_rc.reshape(-1, 2), axis=0)
    # Thighs: ellipses left and right of the frame, partly outside the field of view,
    # with a texture that changes over about 4 mm along the slab.
    anatomy = np.zeros((K, R, C))
    for side in (-1, 1):
        cy = centre[0] + rng.uniform(-10, 10)
        cx = centre[1] + side * (38.0 + rng.uniform(0, 6)) / scol + side * 40.0 / scol
        ay, ax = rng.uniform(45, 60) / sr, rng.uniform(32, 40) / scol
        d = np.hypot((rr - cy) / ay, (cc - cx) / ax)
        tex = ndi.gaussian_filter(rng.normal(size=(K, R, C)), (4.0 / sc.slice_thickness_mm, 3.0 / sr, 3.0 / scol))
        tex /= tex.std()
        inside = d <= 1.0
        rim = inside & (d > 1.0 - 4.0 / (ax * scol))
        anatomy += np.where(inside, S * (rng.uniform(0.7, 0.9) + 0.12 * tex), 0.0)
        anatomy[:, rim] = S * 1.1
    anatomy = ndi.gaussian_filter(anatomy, (0, 0.5, 0.5))
    vox = vol.voxels.astype(np.float64) + anatomy
    # Vessels: bright discs of 1.5-2.5 mm radius winding across slices, two in the thighs.
    for i in range(3):
        side = -1 if i == 0 else 1
        y0 = centre[0] + rng.uniform(-30, 30) / sr
        x0 = centre[1] + side * rng.uniform(50, 60) / scol if i < 2 else centre[1] + rng.uniform(-10, 10) / scol
        if i == 2:
            y0 = centre[0] + side * 42.0 / sr
        rad = rng.uniform(1.5, 2.5) / sr
        amp, period, phase = rng.uniform(2.0, 4.0) / sr, rng.uniform(8, 14), rng.uniform(0, 2 * np.pi)
        for k in range(K):
            wy, wx = amp * np.sin(2 * np.pi * k / period + phase), amp * np.cos(2 * np.pi * k / period + phase)
            d = np.hypot(rr - (y0 + wy), cc - (x0 + wx))
            vox[k] += S * 1.2 * np.clip(rad + 0.5 - d, 0.0, 1.0)
    # Crescents in the first two slices: an air pocket bites each visible section.
    for k in (0, 1):
        for t in range(truth_rc.shape[1]):
            if visible[k, t]:
                y, x = truth_rc[k, t]
                bite = np.hypot(rr - (y - 2.2 / sr), cc - (x + 0.3 / scol)) <= 2.6 / sr
                vox[k][bite] *= 0.15
    # Falloff along the slab and an in-plane coil gradient.
    vox *= np.linspace(1.0, 1.0 / falloff, K)[:, None, None]
    vox *= (1.0 + 0.25 * (cc - C / 2) / C)[None]
    # One hot pixel at 10x and one 3 mm marker at 3x the tube signal, in a middle slice.
    km = K // 2
    vox[km, int(centre[0]) + 20, int(centre[1])] = 10 * S
    d = np.hypot(rr - (centre[0] - 30 / sr), cc - (centre[1] + 5 / scol))
    vox[km] += 3 * S * np.clip(1.5 / sr + 0.5 - d, 0.0, 1.0)
    # Rician noise.
    sigma = S / snr
    vox = np.hypot(vox + rng.normal(0, sigma, vox.shape), rng.normal(0, sigma, vox.shape))
    return replace(vol, voxels=vox.astype(np.float32)), truth_rc, visible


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
    ts = []
    for _ in range(runs):
        for img in slices:
            t0 = time.perf_counter()
            mod.detect_slice(img, spacing, 3.0, centre_method)
            ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision of the 'before' detector")
    ap.add_argument("--runs", type=int, default=20, help="timing passes over the slices")
    ap.add_argument("--seeds", type=int, default=3, help="clinical-like volumes for the recall")
    args = ap.parse_args(argv)
    old = load_baseline(args.baseline)
    paper = P.render(P.load_scenario("paper"), seed=0).volume
    clin, truth_rc, visible = clinical_like(0)
    sets = {
        "paper slice (256x256, 0.5 mm)": ([paper.voxels[3]], paper.pixel_spacing_mm),
        "clinical-like slice (256x256, 0.625 mm)": ([clin.voxels[10]], clin.pixel_spacing_mm),
    }
    print(f"detection speed, ms per slice (median of {args.runs} runs, best of 2 interleaved rounds)")
    print(f"{'slice':<42} {'centre':<9} {'before':>8} {'after':>8} {'ratio':>6}")
    for name, (slices, spacing) in sets.items():
        for cm in ("centroid", "flip"):
            rounds = [(_time(old, slices, spacing, cm, args.runs), _time(new_detection, slices, spacing, cm, args.runs))
                      for _ in range(2)]
            before, after = min(r[0] for r in rounds), min(r[1] for r in rounds)
            print(f"{name:<42} {cm:<9} {before:8.2f} {after:8.2f} {after / before:6.2f}")
    print()
    print(f"recall on {args.seeds} clinical-like volumes (20 slices each; crossing found = candidate within 2 mm)")
    print(f"{'detector':<8} {'all':>7} {'slices 0-9':>11} {'slices 10-19':>13} {'slices >=5 of 7':>16} "
          f"{'cand/slice':>11}")
    tot = {"before": [], "after": []}
    for seed in range(args.seeds):
        vol, rc, vis = (clin, truth_rc, visible) if seed == 0 else clinical_like(seed)
        for label, mod in (("before", old), ("after", new_detection)):
            dets = {k: mod.detect_slice(vol.voxels[k], vol.pixel_spacing_mm, 3.0, "flip") for k in range(vol.n_slices)}
            tot[label].append((recall(dets, rc, vis, vol.pixel_spacing_mm), vis,
                               np.mean([len(d.blobs) for d in dets.values()])))
    for label in ("before", "after"):
        found = np.concatenate([f for f, _, _ in tot[label]])
        vis = np.concatenate([v for _, v, _ in tot[label]])
        half = np.concatenate([np.arange(len(f)) < 10 for f, _, _ in tot[label]])
        seen = vis.sum(1) >= 5
        good = (found.sum(1) >= 5)[seen]
        print(f"{label:<8} {found.sum() / vis.sum():7.1%} {found[half].sum() / vis[half].sum():11.1%} "
              f"{found[~half].sum() / vis[~half].sum():13.1%} {good.mean():16.1%} "
              f"{np.mean([c for _, _, c in tot[label]]):11.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
