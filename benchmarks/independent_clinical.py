"""Clinical-look still frames from the tests' independent renderer (tests/independent_renderer.py,
which uses nothing of zframe.phantom): issue 23's protocol (0.625 mm pixels, 2.4 mm slices, 18
axial slices through a z001 frame, or a z003 one on 384 x 384 pixels, at a random pose), anatomy (two thighs, four vessels), the
diagonal tubes filled over part of their length with an air pocket, Gaussian PSF, coil field,
Rician noise. Each scan is localized; printed: the localized share, the coverage of the 95 %
bound at the target (0, 0, 100) frame mm, and the worst true error over its bound (issue 23:
>= 29 of 30 localized, >= 93 % covered, none beyond 2x).

    python benchmarks/independent_clinical.py [--scans 30] [--hard] [--frame z001|z003]

``--hard``: shorter fills (down to 70 % of the length), air pockets up to a fifth of it,
SNR 7-15 instead of 12-25. Every figure is measured in the run that prints it.
"""
import argparse
import sys
from pathlib import Path

import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import independent_renderer as ir
from zframe.localization import localize
from scipy.ndimage import gaussian_filter

TARGET = np.array([0.0, 0.0, 100.0, 1.0])
DIAGONALS = {"z001": (1, 3, 5), "z003": (1, 4, 7)}  # z001 P2, P4, P6; z003 T2, T5, T8
FRAME = "z001"
HARD = False

def fills(tubes, rng):
    starts, ends, r = tubes
    S, E = [], []
    for k, (a, b) in enumerate(zip(starts, ends)):
        if k in DIAGONALS[FRAME]:
            lo, hi = (rng.uniform(0.0, 0.3), rng.uniform(0.7, 1.0)) if HARD else (rng.uniform(0.0, 0.15), rng.uniform(0.85, 1.0))   # fluid over part of the length
            pocket = rng.uniform(0.3, 0.7); half = rng.uniform(0.0, 0.1 if HARD else 0.04)  # an air pocket (maybe none)
            for u0, u1 in ((lo, pocket - half), (pocket + half, hi)):
                if u1 > u0:
                    S.append(a + u0 * (b - a)); E.append(a + u1 * (b - a))
        else:
            S.append(a); E.append(b)
    return np.array(S), np.array(E), r

def anatomy(rng, centre):
    """Thighs (radius 45 mm cylinders along S, lateral) and vessels (r 1.5-2.5 mm)."""
    parts = []
    for side in (-1, 1):
        c = centre + np.array([side * rng.uniform(70, 90), rng.uniform(40, 60), 0.0])
        parts.append((np.array([c - [0, 0, 200]]), np.array([c + [0, 0, 200]]), 45.0, rng.uniform(0.4, 0.7)))
    for _ in range(4):
        ang = rng.uniform(0, 2 * np.pi); d = rng.uniform(45, 70)
        c = centre + np.array([d * np.cos(ang), d * np.sin(ang), 0.0])
        u = np.r_[rng.normal(0, 0.3, 2), 1.0]; u /= np.linalg.norm(u)
        parts.append((np.array([c - 200 * u]), np.array([c + 200 * u]), rng.uniform(1.5, 2.5), rng.uniform(0.6, 1.2)))
    return parts

def scan(seed):
    rng = np.random.default_rng(seed)
    truth = ir.random_pose(rng)
    tubes = ir.frame_tubes(FRAME)
    ends = np.vstack(tubes[:2])
    centre = truth[:3, :3] @ ((ends.max(0) + ends.min(0)) / 2) + truth[:3, 3]
    slices = ir.slab(centre + [0, 0, rng.uniform(-8, 8)], (0, 0, 1), (1, 0, 0), 18, thickness_mm=2.4,
                     shape=(256, 256) if FRAME == "z001" else (384, 384), spacing=(0.625, 0.625))
    filled = fills(tubes, rng)
    anat = anatomy(rng, centre)
    snr = rng.uniform(7, 15) if HARD else rng.uniform(12, 25); psf = rng.uniform(0.6, 1.2)
    images = []
    for s in slices:
        img = 1000.0 * ir.coverage(s, truth, filled, 4, 10)
        for a0, a1, rad, level in anat:
            img = img + 1000.0 * level * ir.coverage(s, np.eye(4), (a0, a1, rad), 2, 4)
        sigma = psf / 2.3548
        img = gaussian_filter(img, (sigma / 0.625, sigma / 0.625), mode="constant")
        rows, cols = s.shape
        y, x = np.mgrid[0:rows, 0:cols]; y = (y - rows / 2) / rows; x = (x - cols / 2) / cols
        img = img * (1.0 + 0.25 * (0.8 * x - 0.5 * y) - 0.15 * (x**2 + y**2))
        sn = 1000.0 / snr
        images.append((np.hypot(img + rng.normal(0, sn, img.shape), rng.normal(0, sn, img.shape)), s))
    return truth, images

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--scans", type=int, default=30)
ap.add_argument("--hard", action="store_true")
ap.add_argument("--frame", choices=sorted(DIAGONALS), default="z001")
args = ap.parse_args()
n, HARD, FRAME = args.scans, args.hard, args.frame
ok = within = 0; worst = 0.0; fails = []
for i in range(n):
    truth, images = scan(7000 + i)
    loc = localize(ir.volume_of(images), frame=FRAME)
    if not loc.ok:
        fails.append((i, str(loc.error)[:110])); print(i, "FAILED", str(loc.error)[:110], flush=True); continue
    ok += 1
    err = float(np.linalg.norm((loc.pose.matrix @ TARGET - truth @ TARGET)[:3])); b = loc.uncertainty.tre_95_mm
    within += err <= b; worst = max(worst, err / b)
    print(i, f"err {err:.3f} bound {b:.3f} ratio {err/b:.2f}", flush=True)
print(f"localized {ok}/{n}; within bound {within}/{ok} = {100*within/max(ok,1):.1f} %; worst ratio {worst:.2f}")
