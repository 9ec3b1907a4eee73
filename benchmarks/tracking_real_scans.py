"""False moves on real scans: each of the real volumes in ``/work/shared/data/real/``
(``$ZFRAME_REAL_DATA``) replayed to the tracker one slice at a time, in three orders
(sequential; sequential twice, the same slab scanned again; interleaved, even slices
then odd). The frame did not move, so every move the tracker notices is a false one.

Prints, per scan and order, the updates per state and the moves noticed (the README's
*Tracking* "none on the three real scans").

    python benchmarks/tracking_real_scans.py
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

SCANS = {"CoverTemplateMasked.nrrd": "z001", "MaskedVolume_ZFrameCalibration_testdata.nrrd": "z001",
         "BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd": "z003"}


def orders(n: int) -> dict:
    return {"sequential": list(range(n)), "twice": list(range(n)) * 2,
            "interleaved": list(range(0, n, 2)) + list(range(1, n, 2))}


def replay(volume, frame: str, order) -> list:
    from zframe.tracking import SliceGeometry, Tracker

    tracker = Tracker(frame)
    v = volume
    out = []
    for t, k in enumerate(order):
        where = SliceGeometry(v.origins_lps[k], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)
        out.append(tracker.update(v.voxels[k], where, float(t)).state)
    return out


def main() -> int:
    import zframe

    root = Path(os.environ.get("ZFRAME_REAL_DATA", "/work/shared/data/real"))
    total = 0
    for name, frame in SCANS.items():
        path = root / name
        if not path.exists():
            print(f"  {name}: not found under {root} (set ZFRAME_REAL_DATA)")
            continue
        vol = zframe.load(path)
        for label, order in orders(vol.n_slices).items():
            states = replay(vol, frame, order)
            moves = sum(1 for a, b in zip(["acquiring"] + states, states) if b == "moving" and a != "moving")
            total += moves
            print(f"  {name} ({frame}), {label}, {len(order)} images: {dict(Counter(states))}; moves noticed: {moves}")
    print(f"moves noticed on still real scans (all false): {total}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
