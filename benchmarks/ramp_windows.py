"""localize on 7-image windows that straddle the tracking study's ramp (2 mm / 1 deg over 7
images, `paper`, seeds 0-3): how many moving windows it calls ok, the worst ok pose against
the truth at the window's last image (RMS displacement of the tube end points, mm), and how
many of those errors exceed the pose's own 95 % TRE bound at frame (0, 0, 100) mm (a rough
comparison: two different measures of the same pose error).

    python benchmarks/ramp_windows.py [shipped | old | noharm]

old: ConsistencyParams(error_model=False, harm_confidence=None), the motion test before
issue 23; noharm: the error model without the harm rule.
"""
import numpy as np, sys
from zframe.phantom.trajectory import render_trajectory
from zframe.bench.studies.tracking import TRAJECTORIES
from zframe.tracking.images import SliceGeometry, TrackedImage, window_volume
from zframe.localization import localize, LocalizeParams
from zframe.consistency import pose_difference, ConsistencyParams
import dataclasses
variant = sys.argv[1] if len(sys.argv) > 1 else "shipped"
params = LocalizeParams()
if variant == "old":
    params = dataclasses.replace(params, consistency=ConsistencyParams(error_model=False, harm_confidence=None))
if variant == "noharm":
    params = dataclasses.replace(params, consistency=ConsistencyParams(harm_confidence=None))
rows = []
for seed in range(4):
    tp = render_trajectory("paper", TRAJECTORIES["ramp 2 mm over 7 images"], seed=seed)
    truths = tp.poses; frame = tp.images[0].frame
    ims = []
    for i, im in enumerate(tp.images):
        v = im.volume
        ims.append(TrackedImage(i, None, v.voxels[0], SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)))
        group, seen = [], set()
        for x in reversed(ims):
            key = round(x.geometry.position_mm, 3)
            if key not in seen:
                seen.add(key); group.append(x)
            if len(group) >= 7: break
        if len(group) < 7: continue
        vol, _ = window_volume(group)
        loc = localize(vol, frame=tp.scenario.frame, params=params)
        idx = [g.index for g in group]
        moving = len(set(np.round([truths[j].translation[0] for j in idx], 4))) > 1
        if not moving: continue
        err_last = pose_difference(frame, loc.pose, truths[i])[0] if loc.pose is not None else None
        b = loc.uncertainty.tre_95_mm if (loc.ok and loc.uncertainty is not None) else None
        rows.append((seed, i, loc.ok, err_last, b))
ok = [r for r in rows if r[2]]
print(variant, "moving windows", len(rows), "ok", len(ok), "worst ok err", max([r[3] for r in ok], default=None))
print("  err > bound:", sum(r[3] > r[4] for r in ok), "of", len(ok), "; median bound", np.median([r[4] for r in ok]) if ok else None)
