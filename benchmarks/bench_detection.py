"""Blob detection: speed per slice and recall on clinical-like slices, before and after.

Usage::

    python benchmarks/bench_detection.py [--baseline REV] [--runs 15] [--seeds 3]

"Before" is ``zframe/detection.py`` at git revision ``--baseline`` (default ``4de03c4``,
main's detector when the issue-21 ``detfast`` work started; ``c3bf5da`` is where the
issue-21 detection work began, ``57bb2bd`` the per-candidate detector of main when issue
21 was filed), loaded from ``git show``
into a private module; "after" is the imported ``zframe.detection``. Both run in this
process on the same slices, alternating slice by slice (which goes first alternates too),
so load on the machine hits both alike.

Printed, every figure measured in this run:

- **ms per 256 x 256 slice** for the 7 slices of a ``paper`` phantom (0.5 mm pixels,
  7 tubes), the 20 slices of a ``clinical`` one (0.625 mm, thighs beside the frame) and
  the 20 slices of the real ``CoverTemplateMasked.nrrd`` (0.70 mm; 7 slices hold the
  frame, 13 are masked to exact zeros), for both centre methods: the mean over the
  slices of each slice's median (and minimum) wall time over ``--runs`` passes, its CPU
  time (``time.process_time``: this process's threads, OpenCV's workers included), and
  the ratio before / after (above 1: faster), beside the machine's load average and
  OpenCV's thread count. The issue-21 target is 0.5 ms per slice.
- **per volume**: ``detect_volume`` (every slice, then cross-slice continuity and
  ranking: what ``localize`` runs) on the paper and real volumes, median and min ms.
- **where the time goes** (after, flipping centres): each stage of ``detect_slice``
  timed in the flow of the call (the minimum over the runs of each stage), ms per slice
  and share, on the paper slices and on the real scan's 7 frame slices; the whole-slice
  maps split into their steps.
- **same results**: on those slices, blob counts before and after, the largest centre
  difference (pixels), blobs whose flags (damaged, split, merged), score, covariance or
  box differ, and slices whose rejections differ.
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
from zframe import io as zio
from zframe import phantom as P

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "4de03c4"
REAL = REPO.parent / "shared" / "data" / "real" / "CoverTemplateMasked.nrrd"
#: The real scan's slices that hold the frame (0-based; the others are masked to zeros).
REAL_FRAME_SLICES = range(5, 12)
TARGET_MS = 0.5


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
    spec = importlib.util.spec_from_file_location("zframe._detection_baseline", tmp)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "zframe"  # its relative imports (zframe.choices) from this tree
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def time_pair(old, new, slices, spacing, centre_method, runs):
    """Per slice and run, wall and CPU seconds of one ``detect_slice`` call by each module:
    ``{"before": (runs, n, 2), "after": (runs, n, 2)}`` (last axis: wall, CPU), alternating
    the two modules (and which goes first) slice by slice."""
    out = {"before": np.zeros((runs, len(slices), 2)), "after": np.zeros((runs, len(slices), 2))}
    for r in range(runs):
        for k, img in enumerate(slices):
            pair = (("before", old), ("after", new))
            for label, mod in pair if (r + k) % 2 else pair[::-1]:
                t0, c0 = time.perf_counter(), time.process_time()
                mod.detect_slice(img, spacing, 3.0, centre_method)
                out[label][r, k] = time.perf_counter() - t0, time.process_time() - c0
    return out


#: The stages of one detect_slice call, in order, as :func:`stage_times` names them.
STAGES = ("inputs", "noise+impulses", "smoothing", "background+matched", "scale+noise blocks", "support+seeds",
          "components", "regions", "labels+select", "patches", "flip screens", "flip centres", "blobs")


def stage_times(img, spacing, centre_method, d=new_detection):
    """One ``detect_slice(img, spacing, 3.0, centre_method)`` of module ``d`` (after),
    stage by stage, each timed in the flow of the call: ``(seconds per stage (len
    STAGES,), the blobs)``. It runs the module's own stage functions in detect_slice's
    order (the whole-slice maps as _slice_maps computes them); the caller checks that the
    blobs equal detect_slice's, so this stays the computation it times."""
    p = d._DEFAULT_PARAMS
    t = [time.perf_counter()]

    def lap():
        t.append(time.perf_counter())

    im, sp, r = d._check_inputs(img, spacing, 3.0, centre_method)
    g = d._geometry(im.shape, sp, r, p)
    lap()
    bg, sigma = d._robust_background(im)
    if d._all_zero(im, bg, sigma):
        return np.r_[np.diff(t), np.zeros(len(STAGES) - 1)], []
    im, im32, _ = d._remove_impulses(im, im.astype(np.float32, copy=False), sigma, p.impulse_snr)
    lap()
    smooth = d._gaussian(im32, *g.smooth_px, p.max_kernel_px)
    lap()
    contrast, matched = d._contrast_and_matched(smooth, g)
    lap()
    scale = d._scale(contrast, p.scale_quantile)
    floor = p.relative_floor * scale
    floors = (max(p.noise_floor_fraction * sigma * g.gain_smooth, floor),
              max(p.noise_floor_fraction * sigma * g.gain_matched, floor * g.gain_matched / g.gain_smooth))
    (mc, sc, tc, lc), (mm, sm, tm_, lm) = d._block_stats((contrast, matched), g.block_px, p.noise_quantile, floors,
                                                        (p.support_snr, p.seed_snr))
    grids = np.array([mc, sc, mm, sm], np.float64)
    lap()
    support, seeds = d._support_and_seeds(contrast, matched, tc, tm_)
    maps = d._SliceMaps(im, smooth, contrast, matched, bg, sigma, scale, 0, support, seeds, grids, lc, lm)
    lap()
    rejected: list = []
    comps = d._components(maps, p, rejected)
    lap()
    regions, batch = d._regions(comps, maps, g, p, rejected)
    regions = d._merge_fragments(regions, g, p)
    lap()
    labels = d._label_image(regions, comps, batch, maps, p)
    kept = d._select(regions, im.shape, g, p, rejected)
    lap()
    blobs = []
    if kept:
        pt = d._patches(kept, labels, maps, g, p)
        lap()
        flip = d._flip_suspects(pt, kept, p) if centre_method == "flip" else [False] * len(kept)
        lap()
        flipped = d._flip_centres(pt, kept, flip, [maps] * len(kept), g, p)
        lap()
        blobs = [b for b in d._blobs(kept, pt, flipped, [maps] * len(kept), g) if b is not None]
        blobs.sort(key=lambda b: (-b.likelihood, -b.signal))
        lap()
    dt = np.diff(t)
    return np.r_[dt, np.zeros(len(STAGES) - len(dt))], blobs


def breakdown(slices, spacing, centre_method, runs):
    """Per stage, the mean over the slices of each slice's minimum over ``runs`` passes
    (ms), and the minimum of the whole detect_slice (ms per slice)."""
    best = np.full((len(slices), len(STAGES)), np.inf)
    whole = np.full(len(slices), np.inf)
    for _ in range(runs):
        for k, img in enumerate(slices):
            dt, blobs = stage_times(img, spacing, centre_method)
            best[k] = np.minimum(best[k], dt)
            t0 = time.perf_counter()
            ref = new_detection.detect_slice(img, spacing, 3.0, centre_method).blobs
            whole[k] = min(whole[k], time.perf_counter() - t0)
            assert [b.centre_rc.tolist() for b in blobs[: len(ref)]] == [b.centre_rc.tolist() for b in ref]
    return 1e3 * best.mean(axis=0), 1e3 * whole.mean()


def same_results(old, new, slices, spacing, centre_method):
    """Blob counts before and after, the largest centre difference (pixels) between blobs
    in the same rank, the blobs whose flags, score, covariance or box differ, and the
    slices whose rejections (reasons) differ."""
    n_old = n_new = n_diff = n_rej = 0
    worst = 0.0
    for img in slices:
        da, db = old.detect_slice(img, spacing, 3.0, centre_method), new.detect_slice(img, spacing, 3.0, centre_method)
        a, b = da.blobs, db.blobs
        n_old, n_new = n_old + len(a), n_new + len(b)
        n_rej += [w for _, w in da.rejected] != [w for _, w in db.rejected]
        if len(a) != len(b):
            worst = float("inf")
            continue
        for x, y in zip(a, b):
            worst = max(worst, float(np.abs(x.centre_rc - y.centre_rc).max()))
            n_diff += ((x.damaged, x.split, x.merged, x.score, x.bbox) != (y.damaged, y.split, y.merged, y.score, y.bbox)
                       or not np.array_equal(x.centre_cov_rc, y.centre_cov_rc))
    return n_old, n_new, worst, n_diff, n_rej


def volume_times(old, new, volumes, runs):
    """``detect_volume`` (flip) per volume, alternating the two modules: ``{name:
    {label: (median ms, min ms)}}``."""
    out = {}
    for name, vol in volumes.items():
        t = {"before": [], "after": []}
        for r in range(runs):
            pair = (("before", old), ("after", new))
            for label, mod in pair if r % 2 else pair[::-1]:
                t0 = time.perf_counter()
                mod.detect_volume(vol, 3.0, "flip")
                t[label].append(time.perf_counter() - t0)
        out[name] = {k: (1e3 * float(np.median(v)), 1e3 * min(v)) for k, v in t.items()}
    return out


def main(argv=None) -> int:
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision of the 'before' detector")
    ap.add_argument("--runs", type=int, default=15, help="timing passes over the slices")
    ap.add_argument("--seeds", type=int, default=3, help="clinical-like volumes for the recall")
    args = ap.parse_args(argv)
    old = load_baseline(args.baseline)
    paper = P.render(P.load_scenario("paper"), seed=0).volume
    volumes = [clinical_volume(seed) for seed in range(args.seeds)]
    clin = volumes[0][0]
    sets = {
        "paper, 7 slices (256x256, 0.5 mm)": (list(paper.voxels), paper.pixel_spacing_mm),
        "clinical, 20 slices (256x256, 0.625 mm)": (list(clin.voxels), clin.pixel_spacing_mm),
    }
    real = zio.load(REAL) if REAL.is_file() else None
    if real is not None:
        sets[f"real {REAL.stem}, 20 slices (0.70 mm)"] = (list(real.voxels), real.pixel_spacing_mm)
    load0 = os.getloadavg()[0]
    print(f"detection speed, ms per 256 x 256 slice ({args.runs} runs; before = {args.baseline}, after = this tree; "
          f"OpenCV threads {cv2.getNumThreads()}; load average {load0:.1f} at start)")
    print(f"{'slices':<48} {'centre':<9} {'wall median':>11} {'':>7} {'':>6}  {'wall min':>8} {'':>7} {'':>6}  "
          f"{'CPU median':>10} {'':>7} {'':>6}")
    print(f"{'':<48} {'':<9} {'before':>11} {'after':>7} {'ratio':>6}  {'before':>8} {'after':>7} {'ratio':>6}  "
          f"{'before':>10} {'after':>7} {'ratio':>6}")
    checks = []
    for name, (slices, spacing) in sets.items():
        for cm in ("flip", "centroid"):
            t = time_pair(old, new_detection, slices, spacing, cm, args.runs)
            med = {k: 1e3 * np.median(v, axis=0).mean(axis=0) for k, v in t.items()}  # (wall, CPU)
            low = {k: 1e3 * v.min(axis=0).mean(axis=0) for k, v in t.items()}
            print(f"{name:<48} {cm:<9} {med['before'][0]:11.3f} {med['after'][0]:7.3f} "
                  f"{med['before'][0] / med['after'][0]:6.2f}  {low['before'][0]:8.3f} {low['after'][0]:7.3f} "
                  f"{low['before'][0] / low['after'][0]:6.2f}  {med['before'][1]:10.3f} {med['after'][1]:7.3f} "
                  f"{med['before'][1] / med['after'][1]:6.2f}")
            checks.append((name, cm, *same_results(old, new_detection, slices, spacing, cm)))
    print(f"load average at the end {os.getloadavg()[0]:.1f}; target {TARGET_MS} ms per slice (median wall, idle)")
    vols = {"paper (7 slices)": paper} | ({"real (20 slices)": real} if real is not None else {})
    vt = volume_times(old, new_detection, vols, max(5, args.runs // 2))
    print("detect_volume (every slice, then continuity and ranking; flip), ms per volume, median (min): "
          + "; ".join(f"{n} {v['before'][0]:.1f} ({v['before'][1]:.1f}) -> {v['after'][0]:.1f} ({v['after'][1]:.1f}), "
                      f"{v['before'][0] / v['after'][0]:.2f}x" for n, v in vt.items()))
    print()
    parts = {"paper": sets["paper, 7 slices (256x256, 0.5 mm)"]}
    if real is not None:
        parts["real frame slices 5-11"] = ([real.voxels[k] for k in REAL_FRAME_SLICES], real.pixel_spacing_mm)
    rows = {name: breakdown(sl, sp, "flip", args.runs) for name, (sl, sp) in parts.items()}
    print("where the time goes (after, flip): each stage's minimum in the flow of detect_slice, ms per slice (share "
          "of their sum); the whole call's minimum below")
    print(f"  {'stage':<22}" + "".join(f" {n:>24}" for n in rows))
    for j, stage in enumerate(STAGES):
        print(f"  {stage:<22}" + "".join(f" {v[0][j]:14.3f} ({v[0][j] / v[0].sum():5.1%})" for v in rows.values()))
    print(f"  {'sum of the stages':<22}" + "".join(f" {v[0].sum():14.3f}        " for v in rows.values()))
    print(f"  {'detect_slice (min)':<22}" + "".join(f" {v[1]:14.3f}        " for v in rows.values()))
    print()
    print("same results on those slices (blobs before / after, largest centre difference in the same rank (px), "
          "blobs whose flags, score, covariance or box differ, slices whose rejections differ)")
    for name, cm, n_old, n_new, worst, n_diff, n_rej in checks:
        print(f"{name:<48} {cm:<9} {n_old:5d} / {n_new:<5d} {worst:9.2e} {n_diff:5d} {n_rej:5d}")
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
