"""What answering a still image before the window's refit costs the motion detection
(issue 22's speed change, ``TrackParams.defer_refit``): the bench study ``tracking``'s
0.5 deg step about L, on ``paper`` (SNR 20: the move tests see it) and on ``low-snr``
(SNR 5: only the window's split test can, some images later), seeds 1-8, each sequence
tracked in both modes on the same images (the answer first, then ``Tracker.refit`` after
each update as ``zframe track`` runs it; and the refit first). Per mode: steps noticed,
the delay (images after the step until the first ``moving`` update), false moves before
the step, and the worst settled pose of each trial (RMS displacement of the tube end
points, mm). Every figure is measured in the run that prints it.

    python benchmarks/tracking_answer_first.py [--seeds 8]
"""

from __future__ import annotations

import argparse
import os

import numpy as np


def run(scenario: str, traj, seed: int, defer: bool, step: int) -> tuple:
    from zframe.consistency import pose_difference
    from zframe.phantom.trajectory import render_trajectory
    from zframe.tracking import SliceGeometry, Tracker, TrackParams

    tp = render_trajectory(scenario, traj, seed=seed)
    tr = Tracker("z001", params=TrackParams(defer_refit=defer))
    worst, notice, false = 0.0, None, 0
    for im, t in zip(tp.images, tp.times_s):
        v = im.volume
        up = tr.update(v.voxels[0], SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir, v.pixel_spacing_mm,
                                                  v.slice_thickness_mm), float(t))
        tr.refit()
        if up.state == "moving" and up.index < step:
            false += 1
        if up.state == "moving" and up.index >= step and notice is None:
            notice = up.index - step
        if up.state == "settled":
            worst = max(worst, pose_difference(im.frame, up.frame_to_lps, im.frame_to_lps)[0])
    return notice, false, worst


def main(argv=None) -> int:
    from zframe.bench.studies.tracking import TRAJECTORIES

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args(argv)
    print(f"zframe tracker, the answer first vs the refit first (load average {os.getloadavg()[0]:.2f})")
    for name, scenario in (("step 0.5 deg about L", "paper"), ("step 0.5 deg about L, low SNR", "low-snr")):
        traj = TRAJECTORIES[name]
        step = int(traj[0]["images"])
        rows = {d: [run(scenario, traj, seed, d, step) for seed in range(1, args.seeds + 1)] for d in (True, False)}
        for defer, label in ((True, "answer first"), (False, "refit first")):
            r = rows[defer]
            delays = [x[0] for x in r if x[0] is not None]
            print(f"  {name} ({scenario}), {label}: noticed {len(delays)}/{len(r)} (delays {delays}), false moves "
                  f"{sum(x[1] for x in r)}, worst settled pose per trial (mm) {[round(x[2], 3) for x in r]}, median "
                  f"{np.median([x[2] for x in r]):.3f}")
        higher = sum(a[2] > b[2] + 1e-9 for a, b in zip(rows[True], rows[False]))
        print(f"    the answer first's worst settled pose higher in {higher} of {len(rows[True])} trials")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
