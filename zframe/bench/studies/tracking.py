"""Tracking a moving frame (issue 22): error against time, the delay to notice a move,
false moves on a still frame, and the tradeoff the seed paper names (images in the
window vs error vs lag), compared with re-running ``localize`` on the last N images and
with single-image poses.

Each trial renders one moving-frame sequence (:mod:`zframe.phantom.trajectory`: the
`paper` scan's slab visited again and again, each image at the frame's pose at its own
time, its own noise) and runs every method on the same images, image by image:

- ``tracker``: :class:`zframe.tracking.Tracker` with its defaults; ``tracker wN``: the
  same with at most N images in its window (the paper's tradeoff);
- ``localize last N``: ``localize`` on the volume of the last N images (one per slab
  position), at every image;
- ``single image``: ``localize`` on each image alone.

A pose counts where the method vouches for it: the tracker's ``settled`` poses,
``localize``'s ok ones. Per trial and method: the error at the end of every still phase
(the worst of them), the RMS error over every vouched-for pose against the truth *at
its image*, the **lag** (images after a step until the pose is within ``LAG_MM`` /
``LAG_DEG`` of the new truth and stays there), the **delay** (images after a step until
the tracker says ``moving``; 0 = the first image after it) and the **false moves**
(updates called ``moving`` on a frame that did not move).
"""

from __future__ import annotations

import math

import numpy as np

from ..method_grid import grid
from ..registry import Condition, Study, register_layout, register_study
from ..report import _figure
from ..trials import base_row, register_measure

#: A pose is "on the new truth" after a move when within these of it (RMS displacement
#: of the tube end points, mm; rotation, degrees).
LAG_MM, LAG_DEG = 0.1, 0.1
#: Window sizes of the tradeoff (``tracker wN``) and of ``localize last N``.
WINDOWS = (1, 3, 7)
LAST_N = (3, 7)
METHODS = ("tracker",) + tuple(f"tracker w{n}" for n in WINDOWS) + tuple(f"localize last {n}" for n in LAST_N) \
    + ("single image",)

_STILL = {"kind": "still", "images": 14}


def _step(shift=(0, 0, 0), rot=(0, 0, 0)):
    return [_STILL, {"kind": "step", "shift_mm": list(shift), "rotate_deg": list(rot)}, _STILL]


#: label -> trajectory (phases)
TRAJECTORIES = {
    "still, 3 passes": [{"kind": "still", "images": 21}],
    "step 0.5 mm along S": _step(shift=(0, 0, 0.5)),
    "step 0.5 mm along L": _step(shift=(0.5, 0, 0)),
    "step 0.5 deg about L": _step(rot=(0.5, 0, 0)),
    "ramp 2 mm over 7 images": [_STILL, {"kind": "ramp", "images": 7, "shift_mm": [1.4, 1.4, 0],
                                         "rotate_deg": [0, 0, 1.0]}, _STILL],
    "drift 0.5 mm, 40 s period": [{"kind": "drift", "images": 28, "amplitude_mm": [0, 0.5, 0], "period_s": 40.0}],
    "step 0.5 deg about L, low SNR": _step(rot=(0.5, 0, 0)),
}
#: Conditions on another scenario than `paper` (label -> scenario).
SCENARIOS = {"step 0.5 deg about L, low SNR": "low-snr"}


@register_study
def tracking() -> Study:
    variants = grid(method="multi-slice", centre_method="flip", robust=True)[:1]
    conds = tuple(Condition(label, variants, SCENARIOS.get(label, "paper"), measure="tracking")
                  for label in TRAJECTORIES)
    return Study(
        "tracking", "Tracking a moving frame: error against time, delay, false moves, window size",
        "Each trial renders a moving-frame sequence (the `paper` scan's 7-slice slab scanned again and again, one "
        "image a second, each at the frame's pose at its own time) and runs every method on the same images: the "
        f"tracker (default window, and at most {', '.join(map(str, WINDOWS))} images), `localize` on the last "
        f"{' and '.join(map(str, LAST_N))} images, and `localize` on each image alone. A pose counts where the "
        "method vouches for it (the tracker's settled poses, localize's ok ones). Lag: images after a step until "
        f"the pose is within {LAG_MM} mm / {LAG_DEG} deg of the new truth (RMS over the tube end points) and stays; "
        "delay: images until the tracker says moving (0: the first image after the step). The last condition "
        "repeats a step on the `low-snr` scan (SNR 5, a tissue background and a skin marker), where one or two "
        "images cannot show it.",
        conds, layout="tracking", groups=("issue-22",),
    )


def _truth_phase_bounds(traj) -> tuple[list[int], list[int]]:
    """(first image after each step or ramp start, last image of each still phase)."""
    starts, ends, i = [], [], 0
    for ph in traj.phases:
        if ph["kind"] == "step":
            starts.append(i)
        elif ph["kind"] == "ramp":
            starts.append(i)
        n = int(ph.get("images", 0))
        if ph["kind"] == "still" and n:
            ends.append(i + n - 1)
        i += n
    return starts, ends


def _notices(res) -> list[tuple[int, int]]:
    """(image, first image after the move it names) of each move the tracker noticed:
    the first update of each ``moving`` run, or a new ``moved_at`` within one."""
    out, prev = [], None
    for j, (_pose, state, _ms, moved_at) in enumerate(res):
        if state == "moving":
            m = moved_at if moved_at is not None else j
            if prev is None or m != prev:
                out.append((j, int(m)))
            prev = m
        else:
            prev = None
    return out


def _run_tracker(tp, window: int | None):
    from ...tracking import SliceGeometry, Tracker, TrackParams

    params = TrackParams() if window is None else TrackParams(max_window_images=window)
    tr = Tracker(tp.scenario.frame, params=params)
    out = []
    for im, t in zip(tp.images, tp.times_s):
        v = im.volume
        geo = SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)
        up = tr.update(v.voxels[0], geo, float(t))
        out.append((up.frame_to_lps if up.state == "settled" else None, up.state, up.latency_ms, up.moved_at))
        tr.refit()  # the trust stages of an early answer, in the time before the next image (as deployed)
    return out


def _run_localize(tp, last: int | None):
    import time

    from ...localization import localize
    from ...tracking.images import SliceGeometry, TrackedImage, window_volume

    ims = []
    out = []
    for i, im in enumerate(tp.images):
        v = im.volume
        ims.append(TrackedImage(i, None, v.voxels[0], SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir,
                                                                     v.pixel_spacing_mm, v.slice_thickness_mm)))
        group, seen = [], set()
        for x in reversed(ims):  # the last images, one per position
            key = round(x.geometry.position_mm, 3)
            if key not in seen:
                seen.add(key)
                group.append(x)
            if len(group) >= (last or 1):
                break
        vol, _ = window_volume(group)
        t0 = time.perf_counter()
        try:
            loc = localize(vol, frame=tp.scenario.frame)
            pose = loc.pose if loc.ok else None
        except Exception:  # noqa: BLE001 - a crash is a refusal here
            pose = None
        out.append((pose, "ok" if pose is not None else "refused", 1e3 * (time.perf_counter() - t0), None))
    return out


@register_measure("tracking")
def measure_tracking(task) -> list[dict]:
    """One moving-frame sequence, every method (module docstring)."""
    from ...consistency import pose_difference
    from ...phantom.trajectory import render_trajectory

    label = task.condition.label
    tp = render_trajectory(task.scenario, TRAJECTORIES[label], seed=task.seeds[0])
    frame = tp.images[0].frame
    truths = tp.poses
    starts, ends = _truth_phase_bounds(tp.trajectory)
    # Images at which the frame had not moved since the image before the one before:
    # a tracker calling one of them moving is a false move (a real move may be noticed
    # on the image after it and the next).
    moved = [False] + [pose_difference(frame, a, b)[0] > 1e-9 for a, b in zip(truths[1:], truths[:-1])]
    still = [j for j in range(len(truths)) if not moved[j] and not (j > 0 and moved[j - 1])]
    rows = []
    variant = task.condition.variants[0]
    for method in METHODS:
        if method.startswith("tracker"):
            res = _run_tracker(tp, None if method == "tracker" else int(method.split("w")[-1]))
        elif method.startswith("localize last"):
            res = _run_localize(tp, int(method.split()[-1]))
        else:
            res = _run_localize(tp, 1)
        errs = []
        for (pose, _state, _ms, _m), truth in zip(res, truths):
            errs.append(pose_difference(frame, pose, truth) if pose is not None else (math.nan, math.nan))
        errs = np.array(errs, float)
        valid = np.isfinite(errs[:, 0])
        end_mm = max((errs[e, 0] for e in ends), default=math.nan)
        end_deg = max((errs[e, 1] for e in ends), default=math.nan)
        lag = delay = math.nan
        if starts:
            s = starts[0]
            stop = next((e for e in ends if e >= s), len(res) - 1)
            good = valid & (errs[:, 0] <= LAG_MM) & (errs[:, 1] <= LAG_DEG)
            lag = next((float(j - s) for j in range(s, stop + 1) if good[j:stop + 1].all()), math.inf)
        false_moves = n_still = math.nan
        if method.startswith("tracker"):
            events = _notices(res)
            changes = [j for j in range(len(truths)) if moved[j]]
            false_moves, last = 0.0, -1
            for j, m in events:
                real = [c for c in changes if last < c <= m]
                if real:
                    if starts and min(real) <= starts[0] <= m and not np.isfinite(delay):
                        delay = float(j - starts[0])
                else:
                    false_moves += 1.0
                last = m
            if starts and not np.isfinite(delay):
                delay = math.inf  # never noticed
            n_still = float(len(still)) if still else math.nan
            if not still:
                false_moves = math.nan
        row = base_row(task, variant)
        row.update(
            track_method=method, n_slices_used=int(valid.sum()), n_slices=len(res),
            translation_error_mm=end_mm, rotation_error_deg=end_deg, tre_mm=math.nan,
            residual_rms_mm=math.nan, ok=bool(np.isfinite(end_mm)) if ends else bool(valid.any()),
            error="" if valid.any() else "no valid pose", seconds=float(np.median([r[2] for r in res])) / 1e3,
            track_rms_mm=float(np.sqrt(np.mean(errs[valid, 0] ** 2))) if valid.any() else math.nan,
            track_max_mm=float(np.max(errs[valid, 0])) if valid.any() else math.nan,
            track_lag_images=lag, track_delay_images=delay, track_false_moves=false_moves,
            track_noticed=(math.nan if not (starts and method.startswith("tracker")) else float(np.isfinite(delay))),
            track_still_images=n_still, track_valid_share=float(valid.mean()),
            track_errors_mm=";".join("" if not np.isfinite(e) else f"{e:.5f}" for e in errs[:, 0]),
            track_window=float(int(method.split("w")[-1]) if method.startswith("tracker w") else
                               (int(method.split()[-1]) if method.startswith("localize") else
                                (1.0 if method == "single image" else 16.0))),
        )
        rows.append(row)
    return rows


# ====================================================================== report


def _median(v, keep_inf: bool = False):
    """Median of the finite values (with ``keep_inf``: infinity, "never", counts too)."""
    v = [x for x in v if x is not None and (np.isfinite(x) or (keep_inf and x == math.inf))]
    return float(np.median(v)) if v else math.nan


def _fmt(x, spec=".3f"):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "never"
    return format(x, spec)


def _noticed(rows) -> str:
    """Median delay (a move never noticed counts as never) and in how many trials the
    move was noticed at all."""
    rows = [r for r in rows if np.isfinite(r.get("track_noticed", math.nan))]
    if not rows:
        return "-"
    d = [r["track_delay_images"] if r["track_noticed"] else math.inf for r in rows]
    hit = sum(bool(r["track_noticed"]) for r in rows)
    return f"{_fmt(_median(d, True), '.1f')} ({hit}/{len(rows)} noticed)"


def _clopper_pearson(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    from scipy.stats import beta

    if n == 0:
        return math.nan, math.nan
    a = (1 - conf) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


@register_layout("tracking")
def section_tracking(doc, study: Study, rows, groups, figures: dict) -> None:
    """Per condition: each method's errors, lag, delay and false moves; the tradeoff
    figure; error against time; paired comparisons (Wilcoxon, Holm)."""
    from ..stats import holm, paired_comparison

    mine = [r for r in rows if r["study"] == study.name]
    if not mine:
        doc.p("No trials.")
        return
    methods = list(dict.fromkeys(r.get("track_method") for r in mine))
    for cond in study.conditions:
        rs = [r for r in mine if r["condition"] == cond.label]
        table = []
        for m in methods:
            mr = [r for r in rs if r.get("track_method") == m]
            fm = [r["track_false_moves"] for r in mr if np.isfinite(r.get("track_false_moves", math.nan))]
            ns = [r["track_still_images"] for r in mr if np.isfinite(r.get("track_false_moves", math.nan))]
            false_text = "-"
            if fm:
                lo, hi = _clopper_pearson(int(sum(fm)), int(sum(ns)))
                false_text = f"{int(sum(fm))}/{int(sum(ns))} (95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)"
            table.append([m, str(len(mr)), _fmt(_median(r["track_valid_share"] for r in mr), ".2f"),
                          _fmt(_median(r["translation_error_mm"] for r in mr), ".4f"),
                          _fmt(_median(r["rotation_error_deg"] for r in mr), ".4f"),
                          _fmt(_median(r["track_rms_mm"] for r in mr), ".4f"),
                          _fmt(_median(r["track_max_mm"] for r in mr), ".3f"),
                          _fmt(_median((r["track_lag_images"] for r in mr), True), ".1f"),
                          _noticed(mr), false_text])
        doc.h(3, cond.label)
        doc.table(["method", "trials", "images with a pose", "end of still phases (mm)", "(deg)",
                   "RMS over poses (mm)", "worst pose (mm)", "lag (images)", "delay (images)",
                   "false moves"], table)
    doc.p("Medians over trials. End of still phases: the worst of the errors at the last image of each still phase "
          "(RMS displacement of the tube end points, and rotation). RMS / worst over poses: every pose the method "
          "vouched for, against the truth at its image. False moves: updates called moving where the frame had not "
          "moved (a notice naming no real change since the last one), with a Clopper-Pearson interval; "
          "delay: median over trials, a move never noticed counting as never.")
    # Paired comparisons (Wilcoxon on the same images), two families fixed in advance,
    # Holm within each: the worst pose vouched for, tracker against localize on the last
    # 7 images, where the frame moves; the end-of-phase error, tracker against single
    # images, where it holds still.
    families = [
        ("worst pose vouched for (mm), where the frame moves", "track_max_mm", "localize last 7",
         [c.label for c in study.conditions if c.label.startswith(("step", "ramp"))]),
        ("error at the end of the still phases (mm)", "translation_error_mm", "single image",
         [c.label for c in study.conditions if not c.label.startswith("drift")]),
    ]
    for title, col, other, conds in families:
        tests, labels = [], []
        for cond in conds:
            a = {r["trial"]: r[col] for r in mine if r["condition"] == cond and r.get("track_method") == "tracker"}
            b = {r["trial"]: r[col] for r in mine if r["condition"] == cond and r.get("track_method") == other}
            tests.append(paired_comparison(a, b))
            labels.append(cond)
        adj = holm([t.p for t in tests])
        lines = []
        for cond, t, p in zip(labels, tests, adj):
            if t.n == 0:
                continue
            if not np.isfinite(p) or p >= 0.05:
                verdict = "tie (no significant difference)" if np.isfinite(p) else "too few trials to tell"
            else:
                verdict = "tracker lower" if t.median_diff < 0 else f"{other} lower"
            lines.append(f"{cond}: tracker / {other} lower in {t.a_lower} / {t.b_lower} trials, median difference "
                         f"{t.median_diff:+.4f} mm, Holm-adjusted p = {_fmt(p, '.2g')}: {verdict}")
        if lines:
            doc.p(f"{title[0].upper() + title[1:]}: tracker against {other} (Wilcoxon signed-rank on the same images, "
                  f"Holm over these {len(lines)}):")
            doc.bullets(lines)
    png = _tradeoff_png(mine, study)
    if png:
        _figure(doc, figures, "tracking_tradeoff.png", png,
                "Images in the window against error on a still frame and lag after a 0.5 mm step (medians).")
    png = _timeline_png(mine, study)
    if png:
        _figure(doc, figures, "tracking_timeline.png", png,
                "Error against the truth at each image (median over trials) for the first step condition.")


def _tradeoff_png(rows, study) -> bytes | None:
    from ..plots import _figure as fig_new, _png

    still = study.conditions[0].label
    step = study.conditions[1].label
    ms = [f"tracker w{n}" for n in WINDOWS] + ["tracker"]
    xs = [float(n) for n in WINDOWS] + [16.0]
    err = [_median(r["translation_error_mm"] for r in rows if r["condition"] == still and r["track_method"] == m)
           for m in ms]
    lag = [_median(r["track_lag_images"] for r in rows if r["condition"] == step and r["track_method"] == m)
           for m in ms]
    if not any(np.isfinite(err)):
        return None
    fig = fig_new(8.0, 3.4)
    a, b = fig.subplots(1, 2)
    a.plot(xs, err, "o-")
    a.set_xlabel("images in the window (at most)")
    a.set_ylabel("end error, still frame (mm)")
    a.set_xscale("log", base=2)
    b.plot(xs, [x if np.isfinite(x) else np.nan for x in lag], "o-", color="C1")
    b.set_xlabel("images in the window (at most)")
    b.set_ylabel("lag after a step (images)")
    b.set_xscale("log", base=2)
    for ax in (a, b):
        ax.grid(alpha=0.3)
    return _png(fig)


def _timeline_png(rows, study) -> bytes | None:
    from ..plots import _figure as fig_new, _png

    cond = study.conditions[1].label
    fig = fig_new(8.0, 3.6)
    ax = fig.subplots()
    drawn = False
    for m in ("tracker", "localize last 7", "localize last 3", "single image"):
        series = [r["track_errors_mm"] for r in rows if r["condition"] == cond and r["track_method"] == m]
        if not series:
            continue
        arr = np.array([[float(x) if x else np.nan for x in s.split(";")] for s in series], float)
        import warnings

        with warnings.catch_warnings():  # images without a pose in any trial: NaN, not drawn
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(arr, axis=0)
        ax.plot(np.arange(arr.shape[1]), med, ".-", label=m)
        drawn = True
    if not drawn:
        return None
    ax.set_yscale("log")
    ax.set_xlabel("image (acquisition order)")
    ax.set_ylabel("error at its image (mm)")
    ax.set_title(cond, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _png(fig)
