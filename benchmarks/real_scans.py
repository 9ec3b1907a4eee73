"""Localize the two real scans in ../shared/data/real and compare with 3D Slicer's pose.

Prints, for each method, the frame -> RAS translation, its difference from the pose the
Slicer ZFrameRegistration module reports (quoted in the data's README; slices 6-10),
the rotation between the two, and the in-plane residual RMS; then the stability of the
default pose across slice subsets. Every figure is computed in this run.

    python benchmarks/real_scans.py [DATA_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from zframe import io
from zframe.localization import localize
from zframe.transform import RigidTransform, rotation_error_deg

# Quoted from ../shared/data/real/README.md: the Slicer module's frame -> RAS for
# CoverTemplateMasked.nrrd over its slice range [6, 11).
SLICER_FRAME_TO_RAS = np.array([
    [0.99994, -0.00972, 0.00429, -6.81095],
    [0.00965, 0.99982, 0.01638, 17.53946],
    [-0.00444, -0.01634, 0.99986, -102.25649],
    [0.0, 0.0, 0.0, 1.0],
])


def main(argv: list[str]) -> int:
    data = Path(argv[0]) if argv else Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    cover = data / "CoverTemplateMasked.nrrd"
    if not cover.is_file():
        print(f"real scans not found in {data}")
        return 2
    slicer = RigidTransform.from_matrix(SLICER_FRAME_TO_RAS, tol=1e-3)
    vol = io.load(cover)
    sr, sc = vol.pixel_spacing_mm
    print(f"{cover.name}, slices 6:11 (Slicer's range); half a pixel = {sr / 2:.3f} x {sc / 2:.3f} mm")
    print(f"{'method':<14}{'frame->RAS translation (mm)':>32}{'minus Slicer (mm)':>28}{'rot vs Slicer':>15}{'RMS':>8}")
    for method in ("single-image", "line-fit", "multi-slice"):
        loc = localize(vol, slices="6:11", method=method)
        t = loc.frame_to_ras.translation
        d = t - slicer.translation
        rot = rotation_error_deg(loc.frame_to_ras, slicer)
        print(f"{method:<14}{np.array2string(t, precision=3):>32}{np.array2string(d, precision=3):>28}"
              f"{rot:>13.3f} deg{loc.residual_rms_mm:>7.3f}")
    print("\nstability of the default (automatic slices, multi-slice) pose across slice subsets:")
    for path in sorted(data.glob("*.nrrd")):
        frame = "z003" if "z003" in path.name else "z001"
        v = io.load(path)
        ref = localize(v, frame=frame)
        if not ref.ok:
            print(f"  {path.name} (--frame {frame}): FAILED: {ref.error}")
            continue
        used = ref.slices_used
        u = ref.uncertainty
        print(f"  {path.name} (--frame {frame}): {len(used)} slices used ({used[0]}-{used[-1]}), "
              f"{sum(f.inlier for f in ref.fiducials)} centres, RMS {ref.residual_rms_mm:.3f} mm, median "
              f"{np.median([f.residual_mm for f in ref.fiducials if f.inlier]):.3f} mm; "
              f"predicted TRE 95% at 100 mm along +z: {u.tre_95_mm:.2f} mm")
        print("    per-tube mean residual (mm): " + ", ".join(
            f"{t} {np.mean([f.residual_mm for f in ref.fiducials if f.tube == t and f.inlier]):.2f}"
            for t in ref.frame_model.tube_names if any(f.tube == t and f.inlier for f in ref.fiducials)))
        n = len(used)
        halves = (f"{used[0]}:{used[n // 2]}", f"{used[n // 2]}:{used[-1] + 1}")
        odd = [k for k in used if k % 2]
        even = [k for k in used if not k % 2]
        for sub in (*halves, odd, even):
            b = localize(v, frame=frame, slices=sub)
            label = sub if isinstance(sub, str) else ("odd" if sub == odd else "even")
            if not b.ok:
                print(f"    slices {label:>7}: FAILED: {b.error[:100]}")
                continue
            dt = np.linalg.norm(b.pose.translation - ref.pose.translation)
            print(f"    slices {label:>7}: origin moves {dt:.3f} mm, rotation {rotation_error_deg(b.pose, ref.pose):.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
