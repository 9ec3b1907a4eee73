"""localize on 7-image windows that straddle a move of the tracking study's kind (the
`paper` slab scanned again and again, one image at a time, the frame at its pose at each
image's time; seeds 0-3): how many moving windows it calls ok, the worst ok pose against
the truth at the window's last image (RMS displacement of the tube end points, mm), and
how many of those errors exceed the pose's own 95 % TRE bound at frame (0, 0, 100) mm,
and twice it (a rough comparison: two different measures of the same pose error). Also
the error against the closest truth of any image in the window ("nearest": a pose of the
frame at some moment of the series, as when the larger still group of a step is kept).

    python benchmarks/ramp_windows.py [shipped | old | noharm | noshift] [TRAJECTORY ...] [--seeds N]

TRAJECTORY: ``ramp`` (the tracking study's "ramp 2 mm over 7 images", the default),
``ramp1`` / ``ramp05`` (the same ramp scaled to 1 mm / 0.5 mm of shift, 0.5 / 0.25 deg),
``steps`` (the study's three steps, 0.5 mm / 0.5 deg), ``still`` (the study's still
frame: every window, its ok count and false refusals), or any label of
:data:`zframe.bench.studies.tracking.TRAJECTORIES`; ``all``: ramp ramp1 ramp05 steps still.

old: ConsistencyParams(error_model=False, harm_confidence=None, slice_shift=False), the
motion test before issue 23; noharm: the error model without the harm rule; noshift:
the shipped test without the slices-move-together alternative (issue 23's test).
"""
import dataclasses
import sys
import time

import numpy as np

from zframe.bench.studies.tracking import TRAJECTORIES
from zframe.consistency import ConsistencyParams, pose_difference
from zframe.localization import LocalizeParams, localize
from zframe.phantom.trajectory import render_trajectory
from zframe.tracking.images import SliceGeometry, TrackedImage, window_volume

RAMP = "ramp 2 mm over 7 images"
STEPS = ("step 0.5 mm along S", "step 0.5 mm along L", "step 0.5 deg about L")


def _scaled_ramp(f):
    phases = []
    for ph in TRAJECTORIES[RAMP]:
        ph = dict(ph)
        if ph["kind"] == "ramp":
            ph["shift_mm"] = [f * x for x in ph["shift_mm"]]
            ph["rotate_deg"] = [f * x for x in ph["rotate_deg"]]
        phases.append(ph)
    return phases


NAMED = {"ramp": (RAMP, TRAJECTORIES[RAMP]), "ramp1": ("ramp 1 mm over 7 images", _scaled_ramp(0.5)),
         "ramp05": ("ramp 0.5 mm over 7 images", _scaled_ramp(0.25)), "still": ("still, 3 passes",
                                                                             TRAJECTORIES["still, 3 passes"])}


def windows(traj, seed, params):
    """(image index, moving, ok, error at the last image, nearest error, bound, kept a group) per 7-image window."""
    tp = render_trajectory("paper", traj, seed=seed)
    truths, frame = tp.poses, tp.images[0].frame
    ims, rows, seconds = [], [], []
    for i, im in enumerate(tp.images):
        v = im.volume
        ims.append(TrackedImage(i, None, v.voxels[0], SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir,
                                                                    v.pixel_spacing_mm, v.slice_thickness_mm)))
        group, seen = [], set()
        for x in reversed(ims):
            key = round(x.geometry.position_mm, 3)
            if key not in seen:
                seen.add(key)
                group.append(x)
            if len(group) >= 7:
                break
        if len(group) < 7:
            continue
        vol, _ = window_volume(group)
        t0 = time.process_time()
        loc = localize(vol, frame=tp.scenario.frame, params=params)
        seconds.append(time.process_time() - t0)
        idx = [g.index for g in group]
        moving = len({tuple(np.round(truths[j].matrix.ravel(), 6)) for j in idx}) > 1
        err = pose_difference(frame, loc.pose, truths[i])[0] if loc.pose is not None else None
        near = min(pose_difference(frame, loc.pose, truths[j])[0] for j in idx) if loc.pose is not None else None
        b = loc.uncertainty.tre_95_mm if (loc.ok and loc.uncertainty is not None) else None
        kept = any("were left out" in w for w in (loc.warnings or ()))
        rows.append((i, moving, loc.ok, err, near, b, kept))
    return rows, seconds


def summary(name, rows):
    mov = [r for r in rows if r[1]]
    still = [r for r in rows if not r[1]]
    ok = [r for r in mov if r[2]]
    worst = max([r[3] for r in ok], default=float("nan"))
    worst_near = max([r[4] for r in ok], default=float("nan"))
    over = sum(r[3] > r[5] for r in ok)
    over2 = sum(r[3] > 2 * r[5] for r in ok)
    over_near = sum(r[4] > r[5] for r in ok)
    kept = sum(r[6] for r in ok)
    med = float(np.median([r[5] for r in ok])) if ok else float("nan")
    print(f"  {name}: moving windows {len(mov)}, ok {len(ok)} ({kept} keeping a still group); worst ok error "
          f"{worst:.3f} mm at the last image, {worst_near:.3f} mm nearest; beyond bound {over}/{len(ok)} "
          f"(beyond 2x {over2}; nearest beyond bound {over_near}); median bound {med:.3f} mm")
    for r in ok:
        if r[3] > r[5]:
            print(f"    beyond its bound: image {r[0]}, error {r[3]:.3f} mm at the last image ({r[4]:.3f} nearest), "
                  f"bound {r[5]:.3f} mm{', a still group kept' if r[6] else ''}")
    if still:
        s_ok = [r for r in still if r[2]]
        print(f"  {name}: still windows {len(still)}, ok {len(s_ok)}, worst ok error "
              f"{max([r[3] for r in s_ok], default=float('nan')):.3f} mm, beyond bound {sum(r[3] > r[5] for r in s_ok)}")


def main(argv):
    variant = argv[0] if argv and argv[0] in ("shipped", "old", "noharm", "noshift") else "shipped"
    argv = argv[1:] if argv and argv[0] == variant else argv
    seeds = 4
    if "--seeds" in argv:
        k = argv.index("--seeds")
        seeds = int(argv[k + 1])
        argv = argv[:k] + argv[k + 2:]
    names = argv or ["ramp"]
    if names == ["all"]:
        names = ["ramp", "ramp1", "ramp05", "steps", "still"]
    params = LocalizeParams()
    cons = {"old": lambda: ConsistencyParams(error_model=False, harm_confidence=None, slice_shift=False),
            "noharm": lambda: ConsistencyParams(harm_confidence=None),
            "noshift": lambda: ConsistencyParams(slice_shift=False)}.get(variant, lambda: None)()
    if cons is not None:
        params = dataclasses.replace(params, consistency=cons)
    print(variant, f"(seeds 0-{seeds - 1})")
    cpu = []
    for name in names:
        labels = [NAMED[name]] if name in NAMED else (
            [(s, TRAJECTORIES[s]) for s in STEPS] if name == "steps" else [(name, TRAJECTORIES[name])])
        allrows = []
        for label, traj in labels:
            rows = []
            for seed in range(seeds):
                r, s = windows(traj, seed, params)
                rows += r
                cpu += s
            if len(labels) > 1:
                summary(label, rows)
            allrows += rows
        summary(name if len(labels) > 1 else labels[0][0], allrows)
    print(f"  localize CPU per window: median {np.median(cpu) * 1e3:.1f} ms, min {np.min(cpu) * 1e3:.1f} ms "
          f"({len(cpu)} windows)")


if __name__ == "__main__":
    main(sys.argv[1:])
