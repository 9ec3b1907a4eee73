"""How often the tracker's warm route is taken on still frames, and that it gives
``localize``'s pose (issue 22: "on a still frame, the settled pose from N slices equals
``localize`` on those N slices, to 1e-6 mm").

For each scenario and seed, a still-frame sequence (the scenario's slab scanned again and
again, in sequential or interleaved order) is tracked image by image. At every still
image whose window is refitted (:func:`zframe.tracking.stages.warm`), this records the
route the tracker took (``warm``, or ``localize`` and why the warm route was closed) and
compares the tracker's result with ``localize`` on the window's images
(:meth:`Tracker.window_volume`): the pose at the tube end points (mm), the 95 % target
error bound, and whether both vouch for it (settled / ok).

Where the warm route was closed by one of its checks, it also computes what the route
would have given without that check, and compares that with ``localize`` too: how often
the checks caught a real disagreement, and how often they were only cautious. And how
many updates were answered before the trust stages (the default,
``TrackParams.defer_refit``), and how many of those answers the refit after them changed
(another state, or a pose not bit for bit the answer's).

    python benchmarks/tracking_warm_route.py [--seeds 4] [--images 21]
        [--scenarios paper,low-snr,clinical,oblique,bubbles,partial,as-built]

Every figure is measured in the run that prints it.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter

import numpy as np


def _geo(v):
    from zframe.tracking import SliceGeometry

    return SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)


def _unchecked(stack, detections, labels, prior, settings, fit=None):
    """The warm route without its checks (for comparison only): the labels' centres
    refitted from ``prior`` (or ``fit``, that refit already made), settled by
    relabelling, then localize's stages after refine."""
    from zframe.localization import localize_detections
    from zframe.observations import from_labels
    from zframe.refine import LabelledFit, settle
    from zframe.robust import Estimator
    from zframe.tracking.stages import _request

    frame = settings.frame
    est = Estimator.named("multi-slice", frame, settings.params.robust)
    if fit is None:
        none = (None,) * len(frame.tubes)
        obs = from_labels(stack.planes, detections, {k: labels.get(k, none) for k in stack.indices})
        if len(obs) == 0:
            return None
        f = est(obs, prior)
        if not f:
            return None
        fit = LabelledFit({}, obs, f)
    start = settle(stack, detections, est, fit, settings.params.match)
    return localize_detections(stack, detections, frame, _request(len(stack.indices), settings), settings.params,
                               start=start)


def run(scenario: str, seed: int, images: int, order: str) -> dict:
    from zframe.localization import localize
    from zframe.phantom.trajectory import render_trajectory
    from zframe.tracking import Tracker, stages

    tp = render_trajectory(scenario, {"phases": [{"kind": "still", "images": images}], "order": order}, seed=seed)
    tracker = Tracker(tp.scenario.frame)
    pts = np.vstack([tracker.frame_model.starts, tracker.frame_model.ends])
    closed = []  # (reason, unchecked Localization) of this update, when the route was closed

    real_fit, real_settled = stages.warm_fit, stages.warm_settled

    def spy_fit(stack, detections, labels, prior, settings):
        # (the route is decided by these two, once per still image: in the early answer,
        # the refit, or both: warm_start calls them in turn)
        fit, why = real_fit(stack, detections, labels, prior, settings)
        if fit is None:
            closed.append((why, _unchecked(stack, detections, labels, prior, settings)))
        return fit, why

    def spy_settled(stack, detections, fit, settings):
        start, why = real_settled(stack, detections, fit, settings)
        if start is None:
            closed.append((why, _unchecked(stack, detections, None, None, settings, fit)))
        return start, why

    out = Counter()
    worst = {"warm": 0.0, "localize": 0.0, "answer": 0.0}
    worst_tre = 0.0
    caught, cautious = Counter(), Counter()
    stages.warm_fit, stages.warm_settled = spy_fit, spy_settled
    try:
        for im, t in zip(tp.images, tp.times_s):
            closed.clear()
            warm_before, before = tracker.route_counts["warm"], sum(tracker.route_counts.values())
            up = tracker.update(im.volume.voxels[0], _geo(im.volume), float(t))
            done = tracker.refit()  # (a still image answered before the trust stages: they run now)
            if up.pending:
                out["early answers"] += 1
                if done is None or done.state != up.state or done.frame_to_lps is None or \
                        not np.array_equal(done.frame_to_lps.matrix, up.frame_to_lps.matrix):
                    out["answers their refit changed"] += 1
                    if done is not None and done.frame_to_lps is not None:
                        gap = float(np.abs(done.frame_to_lps.apply(pts) - up.frame_to_lps.apply(pts)).max())
                        worst["answer"] = max(worst["answer"], gap)
            if sum(tracker.route_counts.values()) == before:
                continue  # no still-image refit (the first image, a move, an image that cannot show the frame)
            route = "warm" if tracker.route_counts["warm"] > warm_before else "localize"
            out[route] += 1
            fit = tracker._fit  # the window's fit after this update, and the window it rests on
            vol, _ = tracker.window_volume()
            if fit is None or vol is None:
                continue
            loc = localize(vol, frame=tp.scenario.frame)
            if loc.ok != fit.ok:
                out["vouching differs"] += 1
            if fit.pose is not None and loc.pose is not None:
                d = float(np.abs(loc.pose.apply(pts) - fit.pose.apply(pts)).max())
                worst[route] = max(worst[route], d)
                if d > 1e-6:
                    out[f"{route} differs from localize"] += 1
                if fit.uncertainty is not None and loc.uncertainty is not None:
                    worst_tre = max(worst_tre, abs(fit.uncertainty.tre_95_mm - loc.uncertainty.tre_95_mm))
            elif (fit.pose is None) != (loc.pose is None):
                out[f"{route} differs from localize"] += 1
            for why, alt in closed:
                key = why.split(" (")[0].split(":")[0]
                if alt is None or alt.pose is None or loc.pose is None:
                    same = (alt is None or alt.pose is None) == (loc.pose is None)
                else:
                    same = float(np.abs(loc.pose.apply(pts) - alt.pose.apply(pts)).max()) <= 1e-6 and \
                        alt.ok == loc.ok
                (cautious if same else caught)[key] += 1
    finally:
        stages.warm_fit, stages.warm_settled = real_fit, real_settled
    return {"counts": out, "routes": dict(tracker.route_counts), "worst": worst, "worst_tre": worst_tre,
            "caught": caught, "cautious": cautious}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--images", type=int, default=21, help="images per sequence (3 passes over a 7-slice slab)")
    ap.add_argument("--scenarios", default="paper,low-snr,clinical,oblique,bubbles,partial,as-built")
    args = ap.parse_args(argv)
    t0 = time.time()
    print(f"zframe tracker warm route on still frames: {args.seeds} seeds x (sequential, interleaved) x "
          f"{args.images} images per scenario (load average {os.getloadavg()[0]:.2f})")
    print("  scenario     refits  warm  localize  warm share  worst |warm - localize| mm  worst |localize route - "
          "localize| mm  worst TRE95 diff mm  disagreements  early answers (changed by their refit)  closed by "
          "(caught / cautious)")
    total = Counter()
    for scenario in args.scenarios.split(","):
        agg, caught, cautious = Counter(), Counter(), Counter()
        worst = {"warm": 0.0, "localize": 0.0, "answer": 0.0}
        worst_tre = 0.0
        for seed in range(1, args.seeds + 1):
            for order in ("sequential", "interleaved"):
                r = run(scenario, seed, args.images, order)
                agg.update(r["counts"])
                caught.update(r["caught"])
                cautious.update(r["cautious"])
                worst = {k: max(worst[k], r["worst"][k]) for k in worst}
                worst_tre = max(worst_tre, r["worst_tre"])
        n = agg["warm"] + agg["localize"]
        dis = agg["warm differs from localize"] + agg["localize differs from localize"] + agg["vouching differs"]
        why = "; ".join(f"{k} {caught[k]}/{cautious[k]}" for k in sorted(set(caught) | set(cautious))) or "-"
        print(f"  {scenario:12s} {n:6d} {agg['warm']:5d} {agg['localize']:9d} {agg['warm'] / max(n, 1):10.1%}  "
              f"{worst['warm']:25.1e}  {worst['localize']:35.1e}  {worst_tre:17.1e}  {dis:13d}  "
              f"{agg['early answers']:13d} ({agg['answers their refit changed']}, worst gap {worst['answer']:.1e} mm)  "
              f"{why}")
        total.update({"refits": n, "warm": agg["warm"], "disagreements": dis, "early": agg["early answers"],
                      "changed": agg["answers their refit changed"]})
    print(f"  all: {total['warm']} of {total['refits']} still-image refits by the warm route "
          f"({total['warm'] / max(total['refits'], 1):.1%}); {total['disagreements']} disagreement(s) with localize; "
          f"{total['early']} answered before the trust stages, {total['changed']} of them changed by their refit "
          f"({time.time() - t0:.0f} s, load average {os.getloadavg()[0]:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
