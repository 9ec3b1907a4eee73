"""A visual QA report of one localization: a single self-contained HTML file, a record a
physicist can file.

The report is what a person looks at before trusting a pose to move a robot. In order:

- the record: date, zframe version, input, and the command line (or the library call's
  arguments, ``loc.request``);
- the verdict (OK, or FAILED with the reason) with every quality check beside it: the
  measured value, its limit, and how the residual limit was derived
  (``loc.limits.describe()``);
- the settings: frame model, solver, centre method, outlier rejection, hints, slice choice;
- the pose, frame -> LPS and frame -> RAS (4x4, mm), its rotation angles about the LPS
  and RAS axes (convention stated), and its uncertainty (SDs, target error);
- the hypotheses weighed: every pose the frame's symmetries allow, and why each was
  excluded or kept; the motion test;
- the warnings, the outlier warning naming the centres it means;
- the residuals as a chart per slice and per tube, and a slice x tube grid;
- every slice that shows something: the image cropped to the frame, with the detected
  centres (``+``), the centres the pose predicts (``x``), the tube labels and the
  candidates that were not used (hollow squares), and below it a zoomed inset per blob
  (zoom factor stated) where sub-millimetre residuals can be seen;
- the slice table, a 3D view of the posed tubes with the measured centres (like Fig. 4
  of the seed paper), and the per-fiducial table (folded).

Images are PNG (matplotlib, Agg canvas, no pyplot global state) embedded as base64
data URIs, so the file can be mailed or archived on its own. Nothing here changes a
result.
"""

from __future__ import annotations

import datetime as _dt
import html
import math
from dataclasses import dataclass

import numpy as np

from .figures import png_data_uri
from .geometry import FrameModel
from .localization import Localization
from .report import (
    EULER_CONVENTION,
    hypothesis_rows,
    outlier_text,
    rotation_angles_deg,
    slice_ranges,
    warning_texts,
)
from .volume import Volume

__all__ = ["html_report", "crop_box", "residual_chart_png", "slice_figure_png", "view3d_png"]

_MAX_SLICE_IMAGES = 40  # beyond this, slices are listed in the table only
_MARGIN_MM = 12.0  # crop margin around the frame (or the candidates)

# Marker styles, shared by the figures and the legend text.
_DETECTED = dict(marker="+", color="#00e5ff", ms=11, mew=1.6, ls="none")
_PREDICTED = dict(marker="x", color="#ffb000", ms=8, mew=1.6, ls="none")
_OUTLIER = dict(marker="+", color="#ff3df5", ms=11, mew=1.6, ls="none")
_REJECTED = dict(marker="s", mfc="none", mec="#ff4040", ms=9, mew=1.2, ls="none")

# Slice figure geometry (inches at _DPI): the slice image, then rows of blob insets.
_DPI = 100
_FIG_W_IN = 3.6
_INSETS_PER_ROW = 4
_INSET_IN = 0.84
_INSET_TITLE_IN = 0.17
_INSET_HALF_RADII = 0.8  # inset half-width, in tube radii: most of the section, zoomed well in


def _letters(v: np.ndarray) -> str:
    """Patient direction letters (LPS) a unit vector points toward, largest first."""
    names = (("L", "R"), ("P", "A"), ("S", "I"))
    order = np.argsort(-np.abs(v))
    out = ""
    for i in order:
        if abs(v[i]) > 0.25:
            out += names[i][0] if v[i] > 0 else names[i][1]
    return out or "?"


def _frame_model(loc: Localization) -> FrameModel | None:
    return loc.frame_model


def _tube_crossings(volume: Volume, loc: Localization, frame: FrameModel | None, k: int):
    """Pose-predicted ``(name, (r, c))`` of each tube crossing slice ``k``'s centre plane.

    Fiducials carry their own predicted centre (used as is); the other tubes are
    intersected with the plane, and kept only where the crossing lies on the tube
    segment (a tube that ends before the slice is not drawn).
    """
    out: dict[str, np.ndarray] = {}
    for f in loc.fiducials:
        if f.slice == k:
            out[f.tube] = volume.lps_to_pixel(k, f.predicted_lps)
    if loc.pose is None or frame is None:
        return out
    plane = volume.plane(k)
    point, normal = plane.origin_lps, plane.normal
    for t in frame.tubes:
        if t.name in out:
            continue
        a, b = loc.pose.apply(t.start), loc.pose.apply(t.end)
        d = b - a
        denom = float(d @ normal)
        if abs(denom) < 1e-9:
            continue
        s = float((point - a) @ normal) / denom
        if -1e-6 <= s <= 1 + 1e-6:
            out[t.name] = volume.lps_to_pixel(k, a + s * d)
    return out


def crop_box(volume: Volume, loc: Localization, margin_mm: float = _MARGIN_MM) -> tuple[int, int, int, int]:
    """Pixel box ``(r0, c0, r1, c1)`` (end exclusive) around the frame, shared by all slices.

    With a pose: the posed frame's tube end points projected into the image plane. Without
    one: the detected candidates of every slice. Failing both: the whole image. A margin
    of ``margin_mm`` is added; the box is squared up and clipped to the image.

    Parameters
    ----------
    volume : Volume
        The volume that was localized.
    loc : Localization
        Its result.
    margin_mm : float
        Extra border, mm.

    Returns
    -------
    tuple of int
        ``(r0, c0, r1, c1)``.
    """
    _, rows, cols = volume.shape
    pts = []
    frame = _frame_model(loc)
    if loc.pose is not None and frame is not None:
        ends = np.vstack([loc.pose.apply(frame.starts), loc.pose.apply(frame.ends)])
        pts.append(volume.lps_to_pixel(0, ends))
    for f in loc.fiducials:
        pts.append(np.asarray(f.centre_rc, float)[None])
    if not pts:
        for det in loc.detections.values():
            for b in det.blobs:
                pts.append(np.asarray(b.centre_rc, float)[None])
    if not pts:
        return 0, 0, rows, cols
    rc = np.vstack(pts)
    rc = rc[np.isfinite(rc).all(axis=1)]
    if not len(rc):
        return 0, 0, rows, cols
    sr, sc = volume.pixel_spacing_mm
    lo = rc.min(0) - [margin_mm / sr, margin_mm / sc]
    hi = rc.max(0) + [margin_mm / sr, margin_mm / sc]
    # Square in millimetres, so circles look round and the slices line up.
    half_mm = max((hi[0] - lo[0]) * sr, (hi[1] - lo[1]) * sc) / 2
    mid = (lo + hi) / 2
    lo = mid - [half_mm / sr, half_mm / sc]
    hi = mid + [half_mm / sr, half_mm / sc]
    r0, c0 = int(max(0, np.floor(lo[0]))), int(max(0, np.floor(lo[1])))
    r1, c1 = int(min(rows, np.ceil(hi[0]) + 1)), int(min(cols, np.ceil(hi[1]) + 1))
    if r1 - r0 < 8 or c1 - c0 < 8:  # the frame is off the image: show everything
        return 0, 0, rows, cols
    return r0, c0, r1, c1


@dataclass
class _SliceMarks:
    detected: list  # (name, rc, inlier)
    predicted: dict  # name -> rc
    unused: list  # (rc, reason)


def _slice_marks(volume: Volume, loc: Localization, frame: FrameModel | None, k: int) -> _SliceMarks:
    """What to draw on slice ``k``: detected centres, predicted centres, unused candidates.

    Detected centres are the fiducials of that slice; for a slice that was matched but
    not fitted (skipped, or a failed localization) the matched blobs stand in, so the
    reader sees what the matcher thought. Unused candidates are the blobs assigned to
    no tube plus the candidates the detector rejected (with its reason).
    """
    det = loc.detections.get(k)
    m = loc.matches.get(k)
    names = frame.tube_names if frame is not None else []
    detected = [(f.tube, np.asarray(f.centre_rc, float), f.inlier) for f in loc.fiducials if f.slice == k]
    used_blobs = set()
    if m is not None and det is not None:
        for ti, bi in enumerate(m.assignment):
            if bi is None or bi >= len(det.blobs):
                continue
            used_blobs.add(bi)
            if not any(f.slice == k for f in loc.fiducials):
                name = names[ti] if ti < len(names) else f"T{ti + 1}"
                detected.append((name, np.asarray(det.blobs[bi].centre_rc, float), True))
    unused = []
    if det is not None:
        for i, b in enumerate(det.blobs):
            if i not in used_blobs:
                unused.append((np.asarray(b.centre_rc, float), "not assigned to a tube"))
        for rc, why in det.rejected:
            unused.append((np.asarray(rc, float), str(why)))
    return _SliceMarks(detected, _tube_crossings(volume, loc, frame, k), unused)


def _inset_half_mm(loc: Localization) -> float:
    """Half-width (mm) of a blob inset: the tube's section and a thin rim around it."""
    radii = loc.frame_model.radii_mm if loc.frame_model is not None else [3.0]
    return _INSET_HALF_RADII * float(np.median(radii))


def inset_zoom(volume: Volume, loc: Localization, box=None) -> float:
    """How many times larger a blob inset shows the image than the slice image above it
    (screen pixels per mm, inset / slice)."""
    r0, c0, r1, c1 = box if box is not None else crop_box(volume, loc)
    sr, sc = volume.pixel_spacing_mm
    main_px_per_mm = 0.96 * _FIG_W_IN * _DPI / max((c1 - c0) * sc, 1e-6)
    inset_px_per_mm = _INSET_IN * _DPI / (2 * _inset_half_mm(loc))
    return inset_px_per_mm / main_px_per_mm


def _window(img: np.ndarray) -> tuple[float, float]:
    finite = img[np.isfinite(img)]
    lo, hi = (np.percentile(finite, [1, 99.8]) if finite.size else (0.0, 1.0))
    return float(lo), float(hi if hi > lo else lo + 1.0)


def slice_figure_png(volume: Volume, loc: Localization, k: int, box=None, insets: bool = True) -> str:
    """One slice, cropped, with detected / predicted / unused centres, and below it one
    zoomed inset per detected blob (:func:`inset_zoom` says how much larger); a PNG data URI.

    Parameters
    ----------
    volume : Volume
        The localized volume.
    loc : Localization
        Its result.
    k : int
        Slice index (0-based, as in ``loc.slice_status``).
    box : tuple of int, optional
        Crop ``(r0, c0, r1, c1)``; default :func:`crop_box`.
    insets : bool
        Draw the blob insets.

    Returns
    -------
    str
        ``data:image/png;base64,...``
    """
    from matplotlib.figure import Figure

    frame = _frame_model(loc)
    r0, c0, r1, c1 = box if box is not None else crop_box(volume, loc)
    full = np.asarray(volume.voxels[k], float)
    img = full[r0:r1, c0:c1]
    lo, hi = _window(img)
    sr, sc = volume.pixel_spacing_mm
    marks = _slice_marks(volume, loc, frame, k)
    blobs = sorted(marks.detected, key=lambda d: d[0]) if insets else []
    n_rows = math.ceil(len(blobs) / _INSETS_PER_ROW)
    title_in = 0.3
    main_w = 0.96 * _FIG_W_IN
    main_h = main_w * ((r1 - r0) * sr) / max((c1 - c0) * sc, 1e-6)
    inset_row_in = _INSET_IN + _INSET_TITLE_IN + 0.06
    fig_h = title_in + main_h + 0.05 + n_rows * inset_row_in + (0.05 if n_rows else 0.02)
    fig = Figure(figsize=(_FIG_W_IN, fig_h))
    ax = fig.add_axes((0.02, (fig_h - title_in - main_h) / fig_h, main_w / _FIG_W_IN, main_h / fig_h))
    # extent in pixel index coordinates: pixel centres at integers
    ax.imshow(img, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest",
              extent=(c0 - 0.5, c1 - 0.5, r1 - 0.5, r0 - 0.5), aspect=sr / sc)
    inside = lambda rc: r0 - 0.5 <= rc[0] <= r1 - 0.5 and c0 - 0.5 <= rc[1] <= c1 - 0.5  # noqa: E731
    for rc, _why in marks.unused:
        if inside(rc):
            ax.plot(rc[1], rc[0], **_REJECTED)
    for name, rc in marks.predicted.items():
        if inside(rc):
            ax.plot(rc[1], rc[0], **_PREDICTED)
    label_at = {}
    for name, rc, inlier in marks.detected:
        ax.plot(rc[1], rc[0], **(_DETECTED if inlier else _OUTLIER))
        label_at[name] = rc
    for name, rc in marks.predicted.items():
        label_at.setdefault(name, rc)
    off = 4.0 / sc  # label offset, ~4 mm to the right
    for name, rc in label_at.items():
        if inside(rc):
            ax.text(rc[1] + off, rc[0] - off, name, color="white", fontsize=8, fontweight="bold",
                    ha="left", va="bottom",
                    bbox=dict(boxstyle="round,pad=0.1", fc="black", ec="none", alpha=0.55))
    ax.set_xlim(c0 - 0.5, c1 - 0.5)
    ax.set_ylim(r1 - 0.5, r0 - 0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    # patient directions at the image edges
    right, down = _letters(volume.row_dir), _letters(volume.col_dir)
    left, up = _letters(-volume.row_dir), _letters(-volume.col_dir)
    kw = dict(transform=ax.transAxes, color="yellow", fontsize=8, fontweight="bold")
    ax.text(0.99, 0.5, right, ha="right", va="center", **kw)
    ax.text(0.01, 0.5, left, ha="left", va="center", **kw)
    ax.text(0.5, 0.01, down, ha="center", va="bottom", **kw)
    ax.text(0.5, 0.99, up, ha="center", va="top", **kw)
    status = next((s for s in loc.slice_status if s.index == k), None)
    pos = float(volume.slice_positions_mm[k])
    fig.text(0.5, 1 - 0.04 / fig_h, f"slice {k}  ({pos:+.1f} mm)  {status.status if status else ''}",
             fontsize=9, ha="center", va="top")
    # one inset per detected blob: the same grey window, zoomed around its centre
    half = _inset_half_mm(loc)
    hr, hc = half / sr, half / sc
    residual = {f.tube: f.residual_mm for f in loc.fiducials if f.slice == k}
    gap = (_FIG_W_IN - _INSETS_PER_ROW * _INSET_IN) / (_INSETS_PER_ROW + 1)
    for i, (name, rc, inlier) in enumerate(blobs):
        row, col = divmod(i, _INSETS_PER_ROW)
        bottom = fig_h - title_in - main_h - 0.05 - (row + 1) * inset_row_in + 0.03
        iax = fig.add_axes(((gap + col * (_INSET_IN + gap)) / _FIG_W_IN, bottom / fig_h,
                            _INSET_IN / _FIG_W_IN, _INSET_IN / fig_h))
        iax.imshow(full, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest",
                   extent=(-0.5, full.shape[1] - 0.5, full.shape[0] - 0.5, -0.5), aspect=sr / sc)
        pred = marks.predicted.get(name)
        if pred is not None:
            iax.plot([pred[1], rc[1]], [pred[0], rc[0]], color="#ffb000", lw=0.8)
            iax.plot(pred[1], pred[0], **{**_PREDICTED, "ms": 9, "mew": 1.2})
        iax.plot(rc[1], rc[0], **{**(_DETECTED if inlier else _OUTLIER), "ms": 12, "mew": 1.2})
        iax.set_xlim(rc[1] - hc, rc[1] + hc)
        iax.set_ylim(rc[0] + hr, rc[0] - hr)
        iax.set_xticks([])
        iax.set_yticks([])
        for spine in iax.spines.values():
            spine.set_edgecolor("#ff3df5" if not inlier else "#888888")
        r = residual.get(name)
        text = f"{name} {r:.2f} mm" if r is not None else name
        iax.set_title(text + ("" if inlier else " out"), fontsize=7, pad=1.5,
                      color="#b0009c" if not inlier else "black")
    return png_data_uri(fig, dpi=_DPI)


def residual_chart_png(loc: Localization) -> str | None:
    """The in-plane residual of every centre, per slice (left, coloured by tube) and as
    the RMS per tube (right), with the RMS limit and the largest residual allowed; a PNG
    data URI, or None without centres."""
    from matplotlib.figure import Figure

    fids = loc.fiducials
    if not fids:
        return None
    names = loc.frame_model.tube_names
    colour = {n: f"C{i % 10}" for i, n in enumerate(names)}
    fig = Figure(figsize=(7.6, 2.9))
    ax = fig.add_axes((0.075, 0.17, 0.6, 0.72))
    bx = fig.add_axes((0.75, 0.17, 0.23, 0.72))
    slices = sorted({f.slice for f in fids})
    spread = np.linspace(-0.28, 0.28, max(len(names), 1))
    offset = {n: spread[i] for i, n in enumerate(names)}
    for n in names:
        mine = [f for f in fids if f.tube == n]
        if not mine:
            continue
        x = np.array([f.slice + offset[n] for f in mine])
        y = np.array([f.residual_mm for f in mine])
        inl = np.array([f.inlier for f in mine], bool)
        ax.scatter(x[inl], y[inl], s=16, color=colour[n], label=n, zorder=3)
        if (~inl).any():
            ax.scatter(x[~inl], y[~inl], s=26, facecolors="none", edgecolors=colour[n], linewidths=1.2, zorder=3)
    lim = loc.limits
    top = max(f.residual_mm for f in fids)
    if lim is not None:
        ax.axhline(lim.rms_mm, color="#c62828", ls="--", lw=1)
        ax.text(slices[-1] + 0.45, lim.rms_mm, f"RMS limit {lim.rms_mm:.2f}", color="#c62828", fontsize=7,
                ha="right", va="bottom")
        if lim.max_mm <= 1.3 * max(top, lim.rms_mm):
            ax.axhline(lim.max_mm, color="#c62828", ls=":", lw=1)
            ax.text(slices[-1] + 0.45, lim.max_mm, f"largest allowed {lim.max_mm:.2f}", color="#c62828",
                    fontsize=7, ha="right", va="bottom")
        top = max(top, lim.rms_mm)
    ax.set_ylim(0, top * 1.18 + 1e-3)
    ax.set_xlim(slices[0] - 0.5, slices[-1] + 0.5)
    ax.set_xticks(slices)
    ax.set_xlabel("slice", fontsize=8)
    ax.set_ylabel("in-plane residual (mm)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("each centre (hollow: left out of the fit)", fontsize=8)
    ax.legend(fontsize=6.5, ncol=min(len(names), 9), loc="upper center", bbox_to_anchor=(0.5, -0.13),
              frameon=False, handletextpad=0.1, columnspacing=0.8)
    rms = []
    for n in names:
        r = [f.residual_mm for f in fids if f.tube == n and f.inlier]
        rms.append(float(np.sqrt(np.mean(np.square(r)))) if r else 0.0)
    bx.bar(range(len(names)), rms, color=[colour[n] for n in names])
    if lim is not None:
        bx.axhline(lim.rms_mm, color="#c62828", ls="--", lw=1)
    bx.set_xticks(range(len(names)))
    bx.set_xticklabels(names, fontsize=7, rotation=0)
    bx.tick_params(labelsize=7)
    bx.set_ylim(0, max(max(rms), lim.rms_mm if lim is not None else 0) * 1.18 + 1e-3)
    bx.set_title("RMS per tube (in the fit)", fontsize=8)
    bx.grid(axis="y", alpha=0.3)
    return png_data_uri(fig, dpi=_DPI)


def view3d_png(volume: Volume, loc: Localization) -> str | None:
    """3D view (LPS, mm): posed model tubes as segments, measured and predicted centres.

    Returns ``None`` when there is nothing to draw (no pose and no centres).
    """
    from matplotlib.figure import Figure

    frame = _frame_model(loc)
    pts = np.array([f.lps for f in loc.fiducials], float).reshape(-1, 3)
    if loc.pose is None and not len(pts):
        return None
    fig = Figure(figsize=(7.2, 6.0))
    ax = fig.add_subplot(projection="3d")
    if loc.pose is not None and frame is not None:
        for i, t in enumerate(frame.tubes):
            a, b = loc.pose.apply(t.start), loc.pose.apply(t.end)
            ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], color=f"C{i % 10}", lw=2.0, alpha=0.8)
            # parallel tubes labelled at their end, diagonals half-way (their ends are shared)
            at = b + 0.04 * (b - a) if t.is_parallel else a + 0.5 * (b - a)
            ax.text(*at, " " + t.name, fontsize=9, fontweight="bold", color=f"C{i % 10}")
        o = loc.pose.translation
        for axis, col in zip(range(3), ("red", "green", "blue")):
            e = o + 15.0 * loc.pose.rotation[:, axis]
            ax.plot([o[0], e[0]], [o[1], e[1]], [o[2], e[2]], color=col, lw=1.2)
        ax.text(*o, " frame origin", fontsize=7)
    if len(pts):
        inl = np.array([f.inlier for f in loc.fiducials], bool)
        ax.scatter(pts[inl, 0], pts[inl, 1], pts[inl, 2], s=14, c="black", depthshade=False,
                   label="measured centres")
        if (~inl).any():
            ax.scatter(pts[~inl, 0], pts[~inl, 1], pts[~inl, 2], s=30, c="magenta", marker="^",
                       depthshade=False, label="rejected by the fit")
    # outline of the slices used (their centre planes, cropped to the frame box)
    box = crop_box(volume, loc, margin_mm=2.0)
    r0, c0, r1, c1 = box
    for k in loc.slices_used:
        corners = volume.pixel_to_lps(k, np.array([r0, r0, r1 - 1, r1 - 1, r0]),
                                      np.array([c0, c1 - 1, c1 - 1, c0, c0]))
        ax.plot(corners[:, 0], corners[:, 1], corners[:, 2], color="grey", lw=0.5, alpha=0.5)
    ax.set_xlabel("L (mm)")
    ax.set_ylabel("P (mm)")
    ax.set_zlabel("S (mm)")
    try:
        ax.set_box_aspect((1, 1, 1))
        allp = [pts] if len(pts) else []
        if loc.pose is not None and frame is not None:
            allp.append(loc.pose.apply(frame.starts))
            allp.append(loc.pose.apply(frame.ends))
        p = np.vstack(allp)
        mid, half = (p.max(0) + p.min(0)) / 2, (p.max(0) - p.min(0)).max() / 2 * 1.1 + 1
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
    except Exception:  # pragma: no cover - older matplotlib without set_box_aspect
        pass
    ax.view_init(elev=22, azim=-60)
    if len(pts):
        ax.legend(loc="upper left", fontsize=8)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.98)
    return png_data_uri(fig, dpi=100)


# ---------------------------------------------------------------------- HTML


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1.2em auto;max-width:1150px;
color:#1b1b1b;padding:0 1em}
h1{font-size:1.5em;margin:.2em 0} h2{font-size:1.15em;border-bottom:1px solid #ccc;margin-top:1.6em}
.banner{padding:.8em 1em;border-radius:6px;font-size:1.15em;font-weight:600;margin:.8em 0 .4em}
.ok{background:#dff3df;border:2px solid #2e7d32;color:#1b5e20}
.failed{background:#fde2e2;border:2px solid #c62828;color:#8e0000}
table{border-collapse:collapse;font-size:.88em;margin:.4em 0}
td,th{border:1px solid #ccc;padding:.18em .5em;text-align:right;vertical-align:top}
th{background:#f2f2f2} td.l,th.l{text-align:left}
tr.bad td{background:#ffd9d9} tr.warn td{background:#fff6dc} tr.skip td{color:#777}
td.pass{color:#1b5e20;font-weight:600} td.fail{color:#b71c1c;font-weight:700}
td.g0{background:#e3f4e3} td.g1{background:#fff1c9} td.g2{background:#ffc9c9} td.out{background:#f3d0f0}
pre.m{background:#f7f7f7;border:1px solid #ddd;padding:.5em;font-size:.88em;display:inline-block;margin:.2em 1em .2em 0}
code.cmd{background:#f4f4f4;border:1px solid #ddd;padding:.1em .3em;font-size:.86em;word-break:break-all}
.grid{display:flex;flex-wrap:wrap;gap:8px} .cell{border:1px solid #ddd;padding:4px;background:#fafafa}
.cell img{display:block} .cell .cap{font-size:.78em;max-width:360px;color:#333}
.warn li{color:#8a4b00} .muted{color:#666;font-size:.9em} .legend span{margin-right:1.2em}
.mat{display:flex;flex-wrap:wrap} .two{display:flex;flex-wrap:wrap;gap:1.5em;align-items:flex-start}
details summary{cursor:pointer;color:#333;margin:.4em 0}
"""


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _matrix_pre(title: str, m: np.ndarray) -> str:
    rows = "\n".join(" ".join(f"{v: 11.6f}" for v in row) for row in np.asarray(m, float))
    return f"<div><div class='muted'>{_e(title)}</div><pre class='m'>{_e(rows)}</pre></div>"


def _fmt(v, nd=3) -> str:
    if v is None:
        return "&ndash;"
    try:
        v = float(v)
    except (TypeError, ValueError):
        return _e(v)
    return "&infin;" if not np.isfinite(v) else f"{v:.{nd}f}"


def _vec(v, nd=2) -> str:
    return "(" + ", ".join(f"{float(x):.{nd}f}" for x in v) + ")"


def _rows(pairs) -> str:
    """A two-column table of (label, HTML value) pairs."""
    return "<table>" + "".join(f"<tr><th class='l'>{_e(k)}</th><td class='l'>{v}</td></tr>" for k, v in pairs) \
        + "</table>"


def library_call(loc: Localization) -> str:
    """The library call that reproduces this result from its volume, from ``loc.request``."""
    req = dict(loc.request)
    args = [f"frame={loc.frame!r}", f"method={req.get('method')!r}", f"centre_method={req.get('centre_method')!r}"]
    if req.get("slices_given"):
        idx = list(req.get("slices", ()))
        contiguous = idx and idx == list(range(idx[0], idx[-1] + 1))
        args.append(f"slices={f'{idx[0]}:{idx[-1] + 1}' if contiguous else idx}" if not contiguous
                    else f"slices='{idx[0]}:{idx[-1] + 1}'")
    for key in ("z_toward", "x_toward", "near"):
        if req.get(key) is not None:
            args.append(f"{key}={req[key]!r}")
    if not req.get("robust", True):
        args.append("robust=False")
    q = loc.params.quality
    if q.max_rms_mm is not None:
        args.append(f"max_rms_mm={q.max_rms_mm!r}")
    u = loc.uncertainty
    if u is not None and not np.allclose(u.target_frame_mm, (0.0, 0.0, 100.0)):
        args.append(f"target_frame_mm={tuple(round(float(v), 3) for v in u.target_frame_mm)}")
    return f"zframe.localize(volume, {', '.join(args)})"


def _record_section(volume: Volume, loc: Localization, source: str, command: str | None, created) -> str:
    from . import __version__ as version

    when = created if created is not None else _dt.datetime.now().astimezone()
    stamp = when.isoformat(timespec="seconds") if isinstance(when, _dt.datetime) else str(when)
    run = (f"<code class='cmd'>{_e(command)}</code>" if command
           else f"library call <code class='cmd'>{_e(library_call(loc))}</code>")
    meta = volume.meta or {}
    pairs = [("date", _e(stamp)), ("zframe", _e(version)), ("input", _e(source or volume.source)), ("run", run)]
    for key, label in (("PatientID", "patient ID"), ("StudyDate", "study date"), ("SeriesDescription", "series"),
                       ("SeriesInstanceUID", "series UID")):
        if meta.get(key):
            pairs.append((label, _e(meta[key])))
    if command:
        pairs.append(("as a library call", f"<code class='cmd'>{_e(library_call(loc))}</code>"))
    return _rows(pairs)


def _check_cells(c, loc: Localization) -> tuple[str, str]:
    """(measured, limit) of one check, with units."""
    name = c.name
    if name == "frame still" and loc.motion is not None:
        m = loc.motion
        if m.split_after is None:
            return "no split tested", "&ndash;"
        return (f"{m.effect_mm:.2f} mm / {m.effect_deg:.2f} deg between slices {_e(_span(m.first_group))} and "
                f"{_e(_span(m.second_group))}, p = {m.p_value:.1e}",
                f"moved only if p &lt; {m.threshold_p:.1e} and &ge; {loc.params.consistency.min_effect_mm:g} mm "
                f"or {loc.params.consistency.min_effect_deg:g} deg")
    if name in ("supporting centres",):
        return _fmt(c.value, 0), f"&ge; {_fmt(c.limit, 0)}"
    if name == "agreeing fraction":
        return f"{100 * float(c.value):.0f} %", f"&ge; {100 * float(c.limit):.0f} %"
    return f"{_fmt(c.value, 2)} mm", f"&le; {_fmt(c.limit, 2)} mm"


def _span(idx) -> str:
    idx = sorted(idx)
    return "" if not idx else (f"{idx[0]}" if len(idx) == 1 else f"{idx[0]}-{idx[-1]}")


def _verdict_section(loc: Localization) -> str:
    if loc.ok:
        banner = (f"<div class='banner ok'>OK &mdash; frame {_e(loc.frame)} localized from "
                  f"{len(loc.slices_used)} slice(s), residual RMS {_fmt(loc.residual_rms_mm)} mm, "
                  f"max {_fmt(loc.residual_max_mm)} mm; every check passed</div>")
    else:
        banner = f"<div class='banner failed'>FAILED &mdash; {_e(loc.error or 'no valid pose')}</div>"
    parts = [banner]
    checks = loc.verdict.checks
    if checks:
        rows = ["<table><tr><th class='l'>check</th><th class='l'>measured</th><th class='l'>limit</th>"
                "<th class='l'>result</th></tr>"]
        for c in checks:
            measured, limit = _check_cells(c, loc)
            res = "<td class='l pass'>pass</td>" if c.passed else "<td class='l fail'>FAIL</td>"
            rows.append(f"<tr><td class='l'>{_e(c.name)}</td><td class='l'>{measured}</td>"
                        f"<td class='l'>{limit}</td>{res}</tr>")
        rows.append("</table>")
        parts.append("".join(rows))
    else:
        parts.append("<p class='muted'>No check was run: the pipeline stopped before a pose could be judged.</p>")
    if loc.limits is not None:
        parts.append(f"<p class='muted'>How the residual limits were derived: {_e(loc.limits.describe())} "
                     "(mm; see zframe.verdict).</p>")
    return "\n".join(parts)


def _settings_section(volume: Volume, loc: Localization) -> str:
    f = loc.frame_model
    req = loc.request
    cal = f.metadata.get("calibration") if isinstance(f.metadata, dict) else None
    model = (f"{_e(f.name)}: {len(f.tubes)} tubes ({len(f.parallel_tubes)} parallel, {len(f.diagonal_tubes)} "
             f"diagonal: {_e(', '.join(f.tube_names))})")
    if f.description:
        model += f"<br><span class='muted'>{_e(f.description)}</span>"
    if isinstance(cal, dict):
        model += f"<br>calibrated model ({_e(cal.get('date', 'date not given'))})"
    else:
        model += "<br>nominal model (not calibrated to this frame)"
    fit = loc.stages.fit
    robust = "on" if req.get("robust", True) else "off (--plain)"
    if fit is not None and getattr(fit, "threshold_mm", None) is not None:
        robust += f"; centres farther than {fit.threshold_mm:.2f} mm from the pose were left out"
    hints = [f"--{k.replace('_', '-')} {req[k]}" for k in ("z_toward", "x_toward", "near") if req.get(k) is not None]
    searched = list(req.get("slices", ()))
    if req.get("slices_given"):
        choice = f"slices {_e(slice_ranges(searched))} searched (given), of 0-{volume.n_slices - 1}"
    else:
        choice = f"automatic: all {volume.n_slices} slices searched, every slice whose tubes the pose explains used"
    q = loc.params.quality
    limits = _e(loc.limits.describe()) if loc.limits is not None else "not derived (no pose)"
    u = loc.uncertainty
    pairs = [
        ("frame model", model),
        ("solver", f"{_e(req.get('method'))} with {_e(req.get('centre_method'))} centres; outlier rejection "
                   f"{_e(robust)}"),
        ("hints", _e(", ".join(hints)) if hints else "none"),
        ("slice choice", f"{choice}; used: {_e(slice_ranges(loc.slices_used) or 'none')}"),
        ("quality limits", f"{limits}; at least {q.min_inliers} centres, {100 * q.min_inlier_fraction:.0f} % of "
                           "the labelled ones agreeing"
                           + (f"; 95 % target bound &le; {q.max_tre_95_mm:.2f} mm" if q.max_tre_95_mm else "")),
    ]
    if u is not None:
        pairs.append(("uncertainty target", f"frame {_e(_vec(u.target_frame_mm, 1))} mm"))
    return "<h2>Settings</h2>" + _rows(pairs)


def _pose_section(loc: Localization) -> str:
    parts = ["<h2>Pose</h2>"]
    if loc.pose is None:
        parts.append("<p>No pose was found.</p>")
        return "\n".join(parts)
    if not loc.ok:
        parts.append("<p class='banner failed' style='font-size:1em'>This pose FAILED its quality "
                     "check and must not be used; it is shown only to help find the cause.</p>")
    t = loc.pose.translation
    tr = loc.frame_to_ras.translation
    parts.append(
        f"<p>Frame origin at LPS ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) mm = RAS "
        f"({tr[0]:.3f}, {tr[1]:.3f}, {tr[2]:.3f}) mm; frame z axis in LPS "
        f"{_vec(loc.pose.rotation[:, 2], 4)}.</p>"
    )
    parts.append("<div class='mat'>")
    parts.append(_matrix_pre("frame -> LPS (DICOM patient, mm)", loc.pose.matrix))
    parts.append(_matrix_pre("frame -> RAS (3D Slicer, mm)", loc.frame_to_ras.matrix))
    parts.append("</div>")
    lps = rotation_angles_deg(loc.pose.rotation)
    ras = rotation_angles_deg(loc.frame_to_ras.rotation)
    parts.append(
        "<div class='two'><div><table><tr><th class='l'>rotation (deg)</th><th>about x</th><th>about y</th>"
        "<th>about z</th><th>in all</th></tr>"
        f"<tr><td class='l'>LPS axes (DICOM)</td><td>{lps[0]:+.3f}</td><td>{lps[1]:+.3f}</td><td>{lps[2]:+.3f}</td>"
        f"<td>{loc.pose.rotation_angle_deg:.3f}</td></tr>"
        f"<tr><td class='l'>RAS axes (3D Slicer)</td><td>{ras[0]:+.3f}</td><td>{ras[1]:+.3f}</td>"
        f"<td>{ras[2]:+.3f}</td><td>{loc.frame_to_ras.rotation_angle_deg:.3f}</td></tr></table>"
        f"<div class='muted'>Convention: {_e(EULER_CONVENTION)}; &ldquo;in all&rdquo;: the single rotation "
        "from those axes to the frame's.</div></div>"
    )
    parts.append(_uncertainty_table(loc) + "</div>")
    n_in = sum(f.inlier for f in loc.fiducials)
    parts.append(
        "<table><tr><th class='l'>frame</th><th class='l'>method</th><th class='l'>centres</th>"
        "<th>slices used</th><th>centres in fit</th><th>residual RMS (mm)</th><th>residual max (mm)</th></tr>"
        f"<tr><td class='l'>{_e(loc.frame)}</td><td class='l'>{_e(loc.method)}</td>"
        f"<td class='l'>{_e(loc.centre_method)}</td><td>{_e(slice_ranges(loc.slices_used) or 'none')}</td>"
        f"<td>{n_in} of {len(loc.fiducials)}</td><td>{_fmt(loc.residual_rms_mm)}</td>"
        f"<td>{_fmt(loc.residual_max_mm)}</td></tr></table>"
    )
    # --- issue 11: the pose's error bar (zframe.uncertainty) ---
    u = getattr(loc, "uncertainty", None)
    if loc.ok and u is not None:
        tgt = ", ".join(f"{v:g}" for v in u.target_frame_mm)
        parts.append(
            f"<p>Uncertainty (1 SD along / about LPS x, y, z): frame origin "
            f"({', '.join(f'{v:.3g}' for v in u.translation_sd_mm)}) mm, "
            f"rotation ({', '.join(f'{v:.3g}' for v in u.rotation_sd_deg)}) deg. TRE at frame ({_e(tgt)}) mm: RMS {_fmt(u.tre_rms_mm)} mm, "
            f"95% bound {_fmt(u.tre_95_mm)} mm (first order, noise measured from the residuals; a frame that "
            "differs from its model beyond per-tube offsets, or scanner distortion, is not in it).</p>")
    return "\n".join(parts)


def _uncertainty_table(loc: Localization) -> str:
    u = loc.uncertainty
    if u is None or not loc.ok:
        why = "no accepted pose" if not loc.ok else "too few centres to measure the noise"
        return f"<div><p class='muted'>Uncertainty: not given ({why}).</p></div>"
    t, r = u.translation_sd_mm, u.rotation_sd_deg
    noise = ", ".join(f"{k} {v:.3f}" for k, v in sorted(u.noise_sd_mm.items()))
    return (
        "<div><table><tr><th class='l'>uncertainty (1 SD)</th><th>LPS x</th><th>LPS y</th><th>LPS z</th></tr>"
        f"<tr><td class='l'>frame origin (mm)</td><td>{t[0]:.3f}</td><td>{t[1]:.3f}</td><td>{t[2]:.3f}</td></tr>"
        f"<tr><td class='l'>rotation about (deg)</td><td>{r[0]:.3f}</td><td>{r[1]:.3f}</td><td>{r[2]:.3f}</td></tr>"
        "</table>"
        f"<div>Target error at frame {_e(_vec(u.target_frame_mm, 0))} mm: RMS <b>{u.tre_rms_mm:.3f} mm</b>, "
        f"95 % bound <b>{u.tre_95_mm:.3f} mm</b>.</div>"
        f"<div class='muted'>From the fit's Jacobian, noise measured from the residuals (per centre coordinate, "
        f"mm: {_e(noise)}; shared per tube {u.tube_sd_mm:.3f}; {u.n_centres} centres, {u.dof:.0f} degrees of "
        "freedom). Not covered: a common shift of every centre, scanner scale or non-linearity.</div></div>"
    )


def _hypotheses_section(loc: Localization) -> str:
    parts = ["<h2>Hypotheses weighed</h2>"]
    rows = hypothesis_rows(loc)
    if not rows:
        parts.append("<p class='muted'>None: no pose was fitted.</p>")
        return "\n".join(parts)
    rep = loc.hypotheses
    how = {"images": "the images decided"}.get(rep.decided_by, f"decided by {rep.decided_by.replace('_', '-')}"
                                               if rep.decided_by else "undecided")
    parts.append(f"<p class='muted'>Poses the frame model's symmetries allow for the same blobs "
                 f"({len(rows)} weighed; {_e(how)}). Penalty: centres a pose leaves unexplained plus tubes it "
                 "predicts where the image is dark.</p>")
    t = ["<table><tr><th class='l'>pose</th><th>turn from the reported (deg)</th><th>centres explained</th>"
         "<th>dark crossings</th><th>penalty</th><th class='l'>outcome</th><th class='l'>why</th></tr>"]
    for r in rows:
        cls = "" if r["outcome"] == "reported" else " class='skip'"
        t.append(f"<tr{cls}><td class='l'>{_e(r['symmetry'])}</td><td>{_fmt(r['rotation_from_reported_deg'], 1)}</td>"
                 f"<td>{r['explained_centres']}</td><td>{r['absent_crossings']}</td><td>{r['penalty']}</td>"
                 f"<td class='l'>{_e(r['outcome'])}</td><td class='l'>{_e(r['why'])}</td></tr>")
    t.append("</table>")
    parts.append("".join(t))
    return "\n".join(parts)


def _motion_section(loc: Localization) -> str:
    parts = ["<h2>Motion test</h2>"]
    m = loc.motion
    if m is None:
        parts.append("<p class='muted'>Not run (no accepted set of centres).</p>")
        return "\n".join(parts)
    verdict = ("<b>the frame moved</b> between these groups" if m.moved
               else "no motion: the strongest split is below the limit")
    parts.append(f"<p>{_e(m.describe())}: {verdict}.</p>")
    parts.append("<p class='muted'>Every split of the slices into those before and after a point is tested "
                 "(an F test on the fit's residuals, Bonferroni over the splits); a split counts as motion only "
                 f"when significant and at least {loc.params.consistency.min_effect_mm:g} mm or "
                 f"{loc.params.consistency.min_effect_deg:g} deg.</p>")
    return "\n".join(parts)


def _warnings_section(loc: Localization) -> str:
    parts = ["<h2>Warnings</h2>"]
    texts = warning_texts(loc)
    if texts:
        parts.append("<ul class='warn'>" + "".join(f"<li>{_e(w)}</li>" for w in texts) + "</ul>")
    else:
        parts.append("<p class='muted'>none</p>")
    named = outlier_text(loc)
    if named and not any("rejected as outliers" in w for w in loc.warnings):
        parts.append(f"<p>Centres left out of the fit: {_e(named)}.</p>")
    return "\n".join(parts)


def _residual_grid(loc: Localization) -> str:
    """Slice x tube table of residuals, coloured against the limits."""
    if not loc.fiducials:
        return ""
    names = loc.frame_model.tube_names
    cells = {(f.slice, f.tube): f for f in loc.fiducials}
    lim = loc.limits
    rows = ["<table><tr><th>slice</th>" + "".join(f"<th>{_e(n)}</th>" for n in names)
            + "<th>slice RMS</th><th class='l'>status</th></tr>"]
    status = {s.index: s for s in loc.slice_status}
    for k in sorted({f.slice for f in loc.fiducials}):
        tds = []
        for n in names:
            f = cells.get((k, n))
            if f is None:
                tds.append("<td class='muted'>&middot;</td>")
                continue
            if not f.inlier:
                cls = "out"
            elif lim is None:
                cls = "g0"
            else:
                cls = "g0" if f.residual_mm <= lim.rms_mm else ("g1" if f.residual_mm <= lim.max_mm else "g2")
            tds.append(f"<td class='{cls}'>{f.residual_mm:.2f}{'' if f.inlier else '*'}</td>")
        r = [cells[(k, n)].residual_mm for n in names if (k, n) in cells and cells[(k, n)].inlier]
        s = status.get(k)
        rows.append(f"<tr><td>{k}</td>{''.join(tds)}<td>{_fmt(np.sqrt(np.mean(np.square(r))) if r else None, 2)}"
                    f"</td><td class='l'>{_e(s.status if s else '')}</td></tr>")
    rows.append("</table>")
    legend = ("<p class='muted'>mm; green: within the RMS limit, amber: above it, red: above the largest residual "
              "allowed; * (violet): left out of the fit; &middot;: no centre.</p>")
    return "".join(rows) + legend


def _slice_table(volume: Volume, loc: Localization) -> str:
    rows = ["<table><tr><th>slice</th><th>position (mm)</th><th class='l'>status</th><th>candidates</th>"
            "<th>centres</th><th class='l'>reason</th></tr>"]
    pos = volume.slice_positions_mm
    for s in loc.slice_status:
        cls = "" if s.status == "used" else (" class='bad'" if s.status == "rejected" else " class='skip'")
        rows.append(
            f"<tr{cls}><td>{s.index}</td><td>{pos[s.index]:+.2f}</td><td class='l'>{_e(s.status)}</td>"
            f"<td>{s.n_candidates}</td><td>{s.n_matched}</td><td class='l'>{_e(s.reason)}</td></tr>"
        )
    rows.append("</table><p class='muted'>centres: in the fit (used), labelled but all rejected (rejected), or "
                "matched by the pattern (skipped).</p>")
    return "\n".join(rows)


def _fiducial_table(loc: Localization) -> str:
    if not loc.fiducials:
        return "<p>No tube centres were measured.</p>"
    lim = loc.limits
    rows = ["<table><tr><th>slice</th><th class='l'>tube</th><th>row, col (px)</th><th>measured LPS (mm)</th>"
            "<th>predicted LPS (mm)</th><th>residual (mm)</th><th class='l'>in fit</th></tr>"]
    for f in sorted(loc.fiducials, key=lambda f: (f.slice, f.tube)):
        if not f.inlier or (lim is not None and f.residual_mm > lim.max_mm):
            cls = " class='bad'"
        elif lim is not None and f.residual_mm > lim.rms_mm:
            cls = " class='warn'"
        else:
            cls = ""
        rows.append(
            f"<tr{cls}><td>{f.slice}</td><td class='l'>{_e(f.tube)}</td>"
            f"<td>{f.centre_rc[0]:.2f}, {f.centre_rc[1]:.2f}</td><td>{_vec(f.lps)}</td>"
            f"<td>{_vec(f.predicted_lps)}</td><td>{_fmt(f.residual_mm)}</td>"
            f"<td class='l'>{'yes' if f.inlier else 'no (outlier)'}</td></tr>"
        )
    rows.append("</table>")
    return "\n".join(rows)


def _input_section(volume: Volume, source: str) -> str:
    sr, sc = volume.pixel_spacing_mm
    sp = volume.slice_spacing_mm
    n = volume.normal
    return (
        "<h2>Input</h2><table>"
        f"<tr><th class='l'>source</th><td class='l'>{_e(source or volume.source)}</td></tr>"
        f"<tr><th class='l'>matrix</th><td class='l'>{volume.n_slices} slices &times; {volume.shape[1]} rows "
        f"&times; {volume.shape[2]} columns</td></tr>"
        f"<tr><th class='l'>pixel spacing</th><td class='l'>{sr:.4g} &times; {sc:.4g} mm (row, column)</td></tr>"
        f"<tr><th class='l'>slices</th><td class='l'>{volume.slice_thickness_mm:.3g} mm thick, "
        f"{'%.3g mm apart (median)' % sp if sp is not None else 'single slice'}</td></tr>"
        f"<tr><th class='l'>orientation</th><td class='l'>columns grow toward {_letters(volume.row_dir)}, "
        f"rows toward {_letters(volume.col_dir)}, slice normal {_vec(n)} ({_letters(n)})</td></tr>"
        "</table>"
    )


def _slices_to_draw(loc: Localization) -> tuple[list[int], int]:
    """Slices worth an image: used / rejected ones and skipped ones with candidates."""
    keep = [s.index for s in loc.slice_status if s.status != "skipped" or s.n_candidates > 0]
    dropped = max(0, len(keep) - _MAX_SLICE_IMAGES)
    if dropped:
        used = [k for k in keep if k in loc.slices_used]
        rest = [k for k in keep if k not in loc.slices_used]
        keep = sorted((used + rest)[:_MAX_SLICE_IMAGES])
    return keep, dropped


def _figure_or_note(fn, *args) -> str:
    """An <img> for a figure, or a visible note when drawing it failed (never raises)."""
    try:
        uri = fn(*args)
    except Exception as exc:  # the report must still be written; say what is missing
        return f"<p class='failed'>could not draw this figure ({_e(type(exc).__name__)}: {_e(exc)})</p>"
    if uri is None:
        return "<p class='muted'>nothing to draw.</p>"
    return f"<img alt='figure' src='{uri}'>"


def slice_caption(loc: Localization, k: int) -> str:
    """What happened to slice ``k``, from ``loc.slice_status`` (HTML-escaped)."""
    s = next((s for s in loc.slice_status if s.index == k), None)
    if s is None:
        return f"slice {k}"
    if s.status == "used":
        cap = f"slice {k}: used, {s.n_matched} centre(s) in the fit of {s.n_candidates} candidate(s)"
        res = [f.residual_mm for f in loc.fiducials if f.slice == k and f.inlier]
        if res:
            cap += f"; residual RMS {float(np.sqrt(np.mean(np.square(res)))):.2f} mm, max {max(res):.2f} mm"
        out = [f.tube for f in loc.fiducials if f.slice == k and not f.inlier]
        if out:
            cap += f"; left out: {', '.join(out)}"
        if s.reason:
            cap += f" ({s.reason})"
    elif s.status == "rejected":
        cap = (f"slice {k}: REJECTED: none of its {s.n_matched} labelled centre(s) agrees with the pose, so all "
               f"were left out of the fit ({s.n_candidates} candidate(s))")
        if s.reason and not s.reason.startswith("all its centres"):
            cap += f"; {s.reason}"
    else:
        cap = f"slice {k}: skipped, {s.n_candidates} candidate(s): {s.reason}"
    return _e(cap)


def html_report(volume: Volume, loc: Localization, source: str = "", command: str | None = None,
                created: _dt.datetime | None = None) -> str:
    """The QA report of one localization as a self-contained HTML document.

    Parameters
    ----------
    volume : Volume
        The volume that was localized (slice indices in ``loc`` refer to it).
    loc : Localization
        The result of :func:`zframe.localize`, successful or not.
    source : str, optional
        What the input was (path), shown in the title.
    command : str, optional
        The command line that made it; without it the report gives the library call
        (from ``loc.request``).
    created : datetime, optional
        The date printed (default: now, local time with its UTC offset).

    Returns
    -------
    str
        One HTML document; every image is an embedded PNG data URI, no external
        resource is referenced.
    """
    src = source or volume.source
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>zframe QA: {_e(src)}</title><style>{_CSS}</style></head><body>",
        "<h1>zframe QA report</h1>",
        _record_section(volume, loc, src, command, created),
        _verdict_section(loc),
        _settings_section(volume, loc),
        _pose_section(loc),
        _hypotheses_section(loc),
        _motion_section(loc),
        _warnings_section(loc),
        "<h2>Residuals</h2>",
        "<p class='muted'>In-plane distance between each measured centre and where the posed tube crosses "
        "its slice.</p>",
    ]
    if loc.fiducials:
        parts.append(_figure_or_note(residual_chart_png, loc))
        parts.append(_residual_grid(loc))
    else:
        parts.append("<p>No tube centres were measured.</p>")
    parts.append(_input_section(volume, src))

    parts.append("<h2 id='slices'>Slices</h2>")
    draw, dropped = _slices_to_draw(loc)
    box = None
    if draw:
        try:
            box = crop_box(volume, loc)
        except Exception:  # pragma: no cover - defensive; slice_figure_png recomputes
            box = None
    zoom_note = ""
    if draw and loc.fiducials:
        try:
            zoom = inset_zoom(volume, loc, box)
            zoom_note = (f" Below each slice, one inset per blob, <b>&times;{zoom:.1f}</b> the slice image "
                         f"(&plusmn;{_inset_half_mm(loc):.1f} mm around the detected centre; the line joins it to "
                         "the predicted centre), titled with its residual.")
        except Exception:  # pragma: no cover - defensive
            zoom_note = ""
    parts.append(
        "<p class='legend muted'><span style='color:#00a8c0'><b>+</b> detected centre (in the fit)</span>"
        "<span style='color:#d000c8'><b>+</b> detected, left out of the fit</span>"
        "<span style='color:#c08000'><b>&times;</b> centre the pose predicts</span>"
        "<span style='color:#d02020'><b>&#9633;</b> candidate not used</span>"
        f"Labels: tube names. Edge letters: patient directions (L/R, A/P, S/I).{zoom_note}</p>"
    )
    if draw:
        parts.append("<div class='grid'>")
        for k in draw:
            cap = slice_caption(loc, k)
            unused = _slice_marks(volume, loc, _frame_model(loc), k).unused
            if unused:
                reasons = sorted({why for _, why in unused})
                cap += f"<br>not used: {len(unused)} candidate(s) ({_e('; '.join(reasons[:4]))})"
            parts.append(f"<div class='cell'>{_figure_or_note(slice_figure_png, volume, loc, k, box)}"
                         f"<div class='cap'>{cap}</div></div>")
        parts.append("</div>")
        if dropped:
            parts.append(f"<p class='muted'>{dropped} more slice(s) with candidates are listed below, "
                         "without images.</p>")
    else:
        parts.append("<p>No slice showed any candidate.</p>")
    parts.append(_slice_table(volume, loc))

    parts.append("<h2>3D view (LPS, mm)</h2>")
    parts.append("<p class='muted'>Posed model tubes (coloured segments, frame axes x red, y green, "
                 "z blue, 15 mm), measured centres (black), outlines of the slices used (grey).</p>")
    parts.append(_figure_or_note(view3d_png, volume, loc))

    parts.append("<h2>Fiducials</h2>")
    parts.append(f"<details><summary>every centre: pixel position, measured and predicted LPS, residual "
                 f"({len(loc.fiducials)} rows)</summary>")
    parts.append(_fiducial_table(loc))
    parts.append("</details>")
    parts.append("</body></html>\n")
    return "\n".join(parts)
