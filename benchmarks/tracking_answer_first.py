"""What answering a still image before the window's trust stages costs the tracking
(issue 22's speed change, ``TrackParams.defer_refit``): the bench study ``tracking``'s
trajectories (a still frame, steps of 0.5 mm / 0.5 deg, a ramp, a drift, on ``paper``;
the 0.5 deg step again on ``low-snr``: SNR 5, where one or two images cannot show it),
seeds 1-8, each sequence tracked in both modes on the same images: the answer first
(the window with the image refitted from the pose and split-tested, answered, then
``Tracker.refit`` after each update as ``zframe track`` runs it: hypotheses, consistency,
uncertainty, judge) and the refit first (every stage before the answer).

Per mode: steps noticed, the delay (images after the step until the first ``moving``
update), false moves before the step, and the worst settled pose of each trial (RMS
displacement of the tube end points, mm). Paired over the trials (the same images): in
how many the answer first's worst is higher / lower, and the Wilcoxon signed-rank
p-value of the differences (a tie when not significant, or when every difference is
zero). Per image: how many answers came before their trust stages, how many updates say
another state or pose than the refit first's at the same image, and the largest pose
gap between the two. Every figure is measured in the run that prints it.

    python benchmarks/tracking_answer_first.py [--seeds 8] [--conditions "step 0.5 deg about L, low SNR"]
"""

from __future__ import annotations

import argparse
import os

import numpy as np


def run(scenario: str, traj, seed: int, step: int | None, margin: float | None = None,
        order: str = "sequential") -> dict:
    """One trial in both modes on the same images (the answer first: ``"fast"``; the
    refit first: ``"slow"``)."""
    from zframe.consistency import pose_difference
    from zframe.phantom.trajectory import render_trajectory
    from zframe.tracking import SliceGeometry, Tracker, TrackParams

    tp = render_trajectory(scenario, {"phases": traj, "order": order}, seed=seed)
    fast = TrackParams(defer_refit=True) if margin is None else TrackParams(defer_refit=True, defer_split_margin=margin)
    trackers = {"fast": Tracker("z001", params=fast),
                "slow": Tracker("z001", params=TrackParams(defer_refit=False))}
    out = {m: {"worst": 0.0, "notice": None, "false": 0} for m in trackers}
    early, differ, gap = 0, 0, 0.0
    for im, t in zip(tp.images, tp.times_s):
        v = im.volume
        geo = SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)
        ups = {}
        for m, tr in trackers.items():
            ups[m] = up = tr.update(v.voxels[0], geo, float(t))
            tr.refit()
            r = out[m]
            if step is not None and up.state == "moving":
                if up.index < step:
                    r["false"] += 1
                elif r["notice"] is None:
                    r["notice"] = up.index - step
            if step is None and up.state == "moving":
                r["false"] += 1
            if up.state == "settled":
                r["worst"] = max(r["worst"], pose_difference(im.frame, up.frame_to_lps, im.frame_to_lps)[0])
        a, b = ups["fast"], ups["slow"]
        early += bool(a.pending)
        same_pose = (a.frame_to_lps is None) == (b.frame_to_lps is None)
        if same_pose and a.frame_to_lps is not None:
            d = pose_difference(im.frame, a.frame_to_lps, b.frame_to_lps)[0]
            gap = max(gap, d)
            same_pose = d <= 1e-9
        differ += not (same_pose and a.state == b.state)
    out["images"], out["early"], out["differ"], out["gap"] = len(tp.images), early, differ, gap
    return out


def _wilcoxon(d) -> float:
    """Two-sided Wilcoxon signed-rank p-value of the paired differences ``d`` (1.0 when
    every difference is zero: nothing to rank)."""
    from scipy.stats import wilcoxon

    d = np.asarray(d, float)
    if not np.any(np.abs(d) > 1e-12):
        return 1.0
    return float(wilcoxon(d, zero_method="wilcox").pvalue)


def main(argv=None) -> int:
    from zframe.bench.studies.tracking import SCENARIOS, TRAJECTORIES

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--conditions", nargs="*", default=list(TRAJECTORIES),
                    help="trajectories of the bench study tracking (default: all)")
    ap.add_argument("--split-margin", type=float, default=None,
                    help="TrackParams.defer_split_margin of the answer first (default: the default's)")
    ap.add_argument("--order", choices=["sequential", "interleaved"], default="sequential",
                    help="the slab's slice order in each pass (default sequential)")
    args = ap.parse_args(argv)
    from zframe.tracking import TrackParams

    margin = TrackParams().defer_split_margin if args.split_margin is None else args.split_margin
    print(f"zframe tracker, the answer first (defer_split_margin {margin:g}) vs the refit first, {args.order} "
          f"slices (load average {os.getloadavg()[0]:.2f})")
    all_early = all_differ = all_images = 0
    for name in args.conditions:
        traj, scenario = TRAJECTORIES[name], SCENARIOS.get(name, "paper")
        # (the first image after a step or the start of a ramp; None: no onset, every
        # "moving" update counted: false moves on a still frame, the drift's on a drift)
        step = int(traj[0]["images"]) if len(traj) > 1 and traj[1].get("kind") in ("step", "ramp") else None
        rows = [run(scenario, traj, seed, step, args.split_margin, args.order) for seed in range(1, args.seeds + 1)]
        for m, label in (("fast", "answer first"), ("slow", "refit first")):
            r = [x[m] for x in rows]
            delays = [x["notice"] for x in r if x["notice"] is not None]
            noticed = f"noticed {len(delays)}/{len(r)} (delays {delays}), " if step is not None else ""
            worst = [x["worst"] for x in r]
            false = "false moves" if step is not None or name.startswith("still") else "moving updates"
            print(f"  {name} ({scenario}), {label}: {noticed}{false} {sum(x['false'] for x in r)}, worst settled "
                  f"pose per trial (mm) {[round(w, 3) for w in worst]}, median {np.median(worst):.3f}, over 0.3 mm "
                  f"in {sum(w > 0.3 for w in worst)}")
        d = [x["fast"]["worst"] - x["slow"]["worst"] for x in rows]
        early, differ, images = (sum(x[k] for x in rows) for k in ("early", "differ", "images"))
        all_early, all_differ, all_images = all_early + early, all_differ + differ, all_images + images
        print(f"    paired: the answer first's worst settled pose higher in {sum(v > 1e-9 for v in d)}, lower in "
              f"{sum(v < -1e-9 for v in d)} of {len(d)} trials (median difference {np.median(d):+.4f} mm, Wilcoxon "
              f"p = {_wilcoxon(d):.2g}); {early} of {images} images answered before their trust stages, {differ} "
              f"updates with another state or pose than the refit first's (largest pose gap "
              f"{max(x['gap'] for x in rows):.2g} mm)")
    print(f"  in all: {all_early} of {all_images} images answered before their trust stages; {all_differ} updates "
          f"differ from the refit first's (load average {os.getloadavg()[0]:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
