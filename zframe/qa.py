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
- every slice that shows something: the image cropped to the frame, with every candidate
  accounted for (:func:`zframe.report.section_accounts`: in the fit, outlier, left out
  before the fit and why, not labelled; the caption's counts add up), marks told apart by
  shape and colour-blind-safe colour (:data:`_MARKS`), the centres the pose predicts, the
  tube labels placed without overlap, and below it an inset per section (±3 tube radii:
  the section's edge, the tube's radius around the predicted centre, the residual as an
  arrow ten times its length);
- the slice table, a 3D view of the posed tubes with the measured centres (like Fig. 4
  of the seed paper), and the per-fiducial table (folded).

Figures are inline SVG drawn from the numbers (no matplotlib: a report is a picture of
data already computed, and SVG marks cost microseconds), over the image crops as small
8-bit PNGs embedded as base64 data URIs, so the file can be mailed or archived on its
own. Nothing here changes a result.
"""

from __future__ import annotations

import datetime as _dt
import html
import math
from dataclasses import dataclass

import numpy as np

from .figures import OKABE_ITO, SERIES_COLOURS, Svg, gray_png_data_uri, place_labels
from .geometry import FrameModel
from .localization import Localization
from .report import (
    SectionAccount,
    section_accounts,
    section_totals,
    sections_sentence,
    slice_reason,
    EULER_CONVENTION,
    hypothesis_rows,
    outlier_text,
    rotation_angles_deg,
    slice_ranges,
    warning_texts,
)
from .volume import Volume

__all__ = ["html_report", "crop_box", "inset_zoom", "motion_words", "residual_chart_svg", "slice_figure_svg",
           "view3d_svg"]

_MAX_SLICE_IMAGES = 40  # beyond this, slices are listed in the table only
_MARGIN_MM = 12.0  # crop margin around the frame (or the candidates)

# Marks, told apart by shape first and colour second (Okabe-Ito colours: readable with
# every common colour-vision deficiency). Shared by the figures and the legend.
_MARKS = {
    "used": ("plus", OKABE_ITO["sky"], "detected centre, in the fit"),
    "outlier": ("triangle", OKABE_ITO["vermillion"], "detected centre, left out by the fit (outlier)"),
    "left_out": ("diamond", OKABE_ITO["purple"], "section left out before the fit (off-shape, cut by a tube end, "
                                                 "crowded)"),
    "predicted": ("cross", OKABE_ITO["yellow"], "where the pose puts the tube"),
    "unlabelled": ("square", OKABE_ITO["orange"], "candidate where no tube crosses (not labelled)"),
    "refused": ("circle", "#bbbbbb", "spot the detector refused (faint, small, ...)"),
}

# Slice figure geometry, in screen pixels.
_MAIN_W_PX = 340.0
_INSETS_PER_ROW = 3
_INSET_PX = 104.0
_INSET_GAP_PX = 8.0
_INSET_TITLE_PX = 13.0
_INSET_HALF_RADII = 3.0  # inset half-width, in tube radii: the whole section and its edge
_ARROW_SCALE = 10.0  # the residual arrow in an inset is this many times the residual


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
        for det in loc.stages.detections.values():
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
    detected: list  # (name, rc, inlier): the centres of the fit (or, without one, the matcher's)
    predicted: dict  # name -> rc
    left_out: list  # (name, rc, why): sections the pose's labelling refused
    unlabelled: list  # rc: candidates where no tube crosses
    refused: list  # (rc, why): spots the detector refused

    @property
    def unused(self) -> list:
        """Every mark that is not a centre of the fit: ``(rc, why)``."""
        return ([(rc, f"{name} {why}") for name, rc, why in self.left_out]
                + [(rc, "not assigned to a tube") for rc in self.unlabelled] + list(self.refused))


def _slice_marks(volume: Volume, loc: Localization, frame: FrameModel | None, k: int,
                 account: SectionAccount | None = None) -> _SliceMarks:
    """What to draw on slice ``k``: detected, predicted, left-out, unlabelled and refused.

    Detected centres are the fiducials of that slice; for a slice that was matched but
    not fitted (a failed localization) the matched blobs stand in, so the reader sees what
    the matcher thought. The other candidates are those of :func:`zframe.report.section_accounts`.
    """
    det = loc.stages.detections.get(k)
    m = loc.stages.matches.get(k)
    frame = frame if frame is not None else _frame_model(loc)
    names = frame.tube_names if frame is not None else []
    if account is None:
        account = next((a for a in section_accounts(loc) if a.slice == k), None)
    detected = [(f.tube, np.asarray(f.centre_rc, float), f.inlier) for f in loc.fiducials if f.slice == k]
    blobs = det.blobs if det is not None else []
    left = []
    unlabelled = []
    if account is not None:
        left = [(name, np.asarray(blobs[i].centre_rc, float), why)
                for (name, why), i in zip(account.left_out, account.left_out_candidates)]
        unlabelled_idx = list(account.unlabelled_candidates)
    else:
        unlabelled_idx = list(range(len(blobs)))
    if not detected and m is not None and det is not None:
        matched = set()
        for ti, bi in enumerate(m.assignment):
            if bi is None or bi >= len(blobs):
                continue
            matched.add(bi)
            name = names[ti] if ti < len(names) else f"T{ti + 1}"
            detected.append((name, np.asarray(blobs[bi].centre_rc, float), True))
        unlabelled_idx = [i for i in unlabelled_idx if i not in matched]
    unlabelled = [np.asarray(blobs[i].centre_rc, float) for i in unlabelled_idx]
    refused = [(np.asarray(rc, float), str(why)) for rc, why in (det.rejected if det is not None else [])]
    return _SliceMarks(detected, _tube_crossings(volume, loc, frame, k), left, unlabelled, refused)


def _inset_half_mm(loc: Localization) -> float:
    """Half-width (mm) of a blob inset: the tube's whole section and its edge."""
    radii = loc.frame_model.radii_mm if loc.frame_model is not None else [3.0]
    return _INSET_HALF_RADII * float(np.median(radii))


def inset_zoom(volume: Volume, loc: Localization, box=None) -> float:
    """How many times larger a blob inset shows the image than the slice image above it
    (screen pixels per mm, inset / slice)."""
    r0, c0, r1, c1 = box if box is not None else crop_box(volume, loc)
    sr, sc = volume.pixel_spacing_mm
    main_px_per_mm = _MAIN_W_PX / max((c1 - c0) * sc, 1e-6)
    inset_px_per_mm = _INSET_PX / (2 * _inset_half_mm(loc))
    return inset_px_per_mm / main_px_per_mm


def _window(img: np.ndarray) -> tuple[float, float]:
    finite = img[np.isfinite(img)]
    lo, hi = (np.percentile(finite, [1, 99.8]) if finite.size else (0.0, 1.0))
    return float(lo), float(hi if hi > lo else lo + 1.0)


def _mark(svg: Svg, key: str, x: float, y: float, size: float = 11.0, width: float = 1.6) -> None:
    kind, colour, _ = _MARKS[key]
    # a dark outline under each mark keeps it visible on bright and dark pixels alike
    svg.marker(kind, x, y, size, "#000000", width + 1.6)
    svg.marker(kind, x, y, size, colour, width)


def slice_figure_svg(volume: Volume, loc: Localization, k: int, box=None, insets: bool = True,
                     account: SectionAccount | None = None) -> str:
    """One slice, cropped to the frame, with every mark of :data:`_MARKS`, and below it one
    inset per detected or left-out section (``±3`` tube radii: the whole section and its
    edge, the tube's radius drawn around the predicted centre, the residual as an arrow
    :data:`_ARROW_SCALE` times its length); an inline SVG element.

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
        Draw the insets.
    account : SectionAccount, optional
        The slice's :func:`zframe.report.section_accounts` entry (computed if not given).

    Returns
    -------
    str
        ``<svg ...>...</svg>``; the image pixels are embedded PNG data URIs.
    """
    frame = _frame_model(loc)
    r0, c0, r1, c1 = box if box is not None else crop_box(volume, loc)
    full = np.asarray(volume.voxels[k], float)
    img = full[r0:r1, c0:c1]
    lo, hi = _window(img)
    sr, sc = volume.pixel_spacing_mm
    marks = _slice_marks(volume, loc, frame, k, account)
    scale = _MAIN_W_PX / max((c1 - c0) * sc, 1e-6)  # screen px per mm
    main_h = (r1 - r0) * sr * scale
    title_h = 18.0
    sections = sorted([(n, rc, "used" if inl else "outlier") for n, rc, inl in marks.detected]
                      + [(n, rc, "left_out") for n, rc, _ in marks.left_out]) if insets else []
    n_rows = math.ceil(len(sections) / _INSETS_PER_ROW)
    row_h = _INSET_PX + _INSET_TITLE_PX + _INSET_GAP_PX
    height = title_h + main_h + (6.0 + n_rows * row_h if n_rows else 2.0)
    status = next((s for s in loc.slice_status if s.index == k), None)
    pos = float(volume.slice_positions_mm[k])
    svg = Svg(_MAIN_W_PX, height, title=f"slice {k}")
    svg.text(_MAIN_W_PX / 2, 13, f"slice {k}  ({pos:+.1f} mm)  {status.status if status else ''}", size=12,
             anchor="middle")

    def to_xy(rc):  # pixel (row, col) -> screen, pixel centres at integers
        return (float(rc[1]) - c0 + 0.5) * sc * scale, title_h + (float(rc[0]) - r0 + 0.5) * sr * scale

    svg.image(gray_png_data_uri(img, lo, hi), 0, title_h, _MAIN_W_PX, main_h)
    inside = lambda rc: r0 - 0.5 <= rc[0] <= r1 - 0.5 and c0 - 0.5 <= rc[1] <= c1 - 0.5  # noqa: E731
    for rc, _why in marks.refused:
        if inside(rc):
            _mark(svg, "refused", *to_xy(rc), size=7, width=1.0)
    for rc in marks.unlabelled:
        if inside(rc):
            _mark(svg, "unlabelled", *to_xy(rc))
    for _name, rc, _why in marks.left_out:
        if inside(rc):
            _mark(svg, "left_out", *to_xy(rc), size=12)
    for _name, rc in marks.predicted.items():
        if inside(rc):
            _mark(svg, "predicted", *to_xy(rc), size=9)
    label_at = {}
    for name, rc, inlier in marks.detected:
        _mark(svg, "used" if inlier else "outlier", *to_xy(rc), size=12)
        label_at[name] = rc
    for name, rc, _why in marks.left_out:
        label_at.setdefault(name, rc)
    for name, rc in marks.predicted.items():
        label_at.setdefault(name, rc)
    shown = [(n, rc) for n, rc in label_at.items() if inside(rc)]
    anchors = [to_xy(rc) for _, rc in shown]
    marks_boxes = [(x - 6, y - 6, x + 6, y + 6) for x, y in anchors]
    for (name, _), (x, y, anchor) in zip(shown, place_labels(anchors, [n for n, _ in shown], 10.0, gap=7.0,
                                                             keep_out=marks_boxes)):
        svg.text(x, y, name, size=10, colour="#ffffff", anchor=anchor, weight="bold", halo="#000000")
    # patient directions at the image edges
    right, down = _letters(volume.row_dir), _letters(volume.col_dir)
    left, up = _letters(-volume.row_dir), _letters(-volume.col_dir)
    kw = dict(size=10, colour=OKABE_ITO["yellow"], weight="bold", halo="#000000")
    svg.text(_MAIN_W_PX - 3, title_h + main_h / 2, right, anchor="end", **kw)
    svg.text(3, title_h + main_h / 2, left, **kw)
    svg.text(_MAIN_W_PX / 2, title_h + main_h - 4, down, anchor="middle", **kw)
    svg.text(_MAIN_W_PX / 2, title_h + 12, up, anchor="middle", **kw)
    # the insets: the same grey window, around each section
    half = _inset_half_mm(loc)
    hr, hc = half / sr, half / sc
    px_mm = _INSET_PX / (2 * half)
    residual = {f.tube: f.residual_mm for f in loc.fiducials if f.slice == k}
    left_why = {name: why for name, _, why in marks.left_out}
    radius = {t.name: t.radius_mm for t in frame.tubes} if frame is not None else {}
    gap = (_MAIN_W_PX - _INSETS_PER_ROW * _INSET_PX) / (_INSETS_PER_ROW + 1)
    for i, (name, rc, kind) in enumerate(sections):
        row, col = divmod(i, _INSETS_PER_ROW)
        x0 = gap + col * (_INSET_PX + gap)
        y0 = title_h + main_h + 6.0 + row * row_h + _INSET_TITLE_PX
        ra, rb = int(np.floor(rc[0] - hr)), int(np.ceil(rc[0] + hr)) + 1
        ca, cb = int(np.floor(rc[1] - hc)), int(np.ceil(rc[1] + hc)) + 1
        patch = np.full((rb - ra, cb - ca), np.nan)
        ia, ib, ja, jb = max(ra, 0), min(rb, full.shape[0]), max(ca, 0), min(cb, full.shape[1])
        if ia < ib and ja < jb:
            patch[ia - ra:ib - ra, ja - ca:jb - ca] = full[ia:ib, ja:jb]

        def inset_xy(p, rc=rc):
            return (x0 + _INSET_PX / 2 + (float(p[1]) - rc[1]) * sc * px_mm,
                    y0 + _INSET_PX / 2 + (float(p[0]) - rc[0]) * sr * px_mm)

        # the patch's pixel edges in inset coordinates, then clipped to the inset square
        px0, py0 = inset_xy((ra - 0.5, ca - 0.5))
        px1, py1 = inset_xy((rb - 0.5, cb - 0.5))
        clip = f"clip{k}_{i}"
        svg.add(f"<clipPath id='{clip}'><rect x='{x0:.2f}' y='{y0:.2f}' width='{_INSET_PX}' "
                f"height='{_INSET_PX}'/></clipPath><g clip-path='url(#{clip})'>")
        svg.image(gray_png_data_uri(patch, lo, hi), px0, py0, px1 - px0, py1 - py0)
        pred = marks.predicted.get(name)
        if pred is not None:
            px, py = inset_xy(pred)
            r_px = radius.get(name, 3.0) * px_mm
            svg.circle(px, py, r_px, OKABE_ITO["yellow"], 1.0, dash="3 2")  # the tube's edge, as posed
            _mark(svg, "predicted", px, py, size=9, width=1.3)
            mx, my = inset_xy(rc)
            if kind == "left_out":  # not in the fit: its true offset, not magnified
                svg.line(px, py, mx, my, OKABE_ITO["purple"], 1.0, dash="2 2")
            else:
                ex, ey = px + (mx - px) * _ARROW_SCALE, py + (my - py) * _ARROW_SCALE
                svg.line(px, py, ex, ey, "#000000", 3.0)
                svg.line(px, py, ex, ey, OKABE_ITO["yellow"], 1.4)
        _mark(svg, kind, *inset_xy(rc), size=13, width=1.3)
        svg.add("</g>")
        svg.rect(x0, y0, _INSET_PX, _INSET_PX, colour=_MARKS[kind][1] if kind != "used" else "#888888",
                 width=1.5 if kind != "used" else 1.0)
        r = residual.get(name)
        why = left_why.get(name, "left out").split(" (")[0]
        words = {"used": "", "outlier": " outlier", "left_out": f" {why}"}[kind]
        text = (f"{name} {r:.2f} mm" if r is not None else name) + words
        svg.text(x0 + _INSET_PX / 2, y0 - 3, text, size=9.5, anchor="middle",
                 colour="#000000" if kind == "used" else "#8e0000")
    return svg.render()


def _nice_ticks(top: float, n: int = 5) -> list[float]:
    """Round tick values from 0 to at most ``top``."""
    raw = max(top, 1e-9) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return [i * step for i in range(int(top / step + 1e-9) + 1)]


def residual_chart_svg(loc: Localization) -> str | None:
    """Every centre's in-plane residual per slice (left) and the RMS per tube (right), on
    one shared millimetre scale: single residuals against the largest residual allowed,
    the RMS per tube against the RMS limit. Centres in the fit are filled circles, those
    the fit left out hollow triangles (shape, not only colour); colour names the tube. An
    inline SVG element, or None without centres."""
    fids = loc.fiducials
    if not fids:
        return None
    names = loc.frame_model.tube_names
    colour = {n: SERIES_COLOURS[i % len(SERIES_COLOURS)] for i, n in enumerate(names)}
    lim = loc.limits
    inl_res = [f.residual_mm for f in fids if f.inlier]
    rms = []
    for n in names:
        r = [f.residual_mm for f in fids if f.tube == n and f.inlier]
        rms.append(float(np.sqrt(np.mean(np.square(r)))) if r else None)
    # one scale for both panels; an outlier far above is drawn at the top edge with its value
    top = max(inl_res + [lim.max_mm, lim.rms_mm] if lim is not None else inl_res + [0.1]) * 1.12
    W, H = 780.0, 300.0
    left = (58.0, 30.0, 520.0, 230.0)  # x0, y0, x1, y1
    right = (600.0, 30.0, 770.0, 230.0)
    svg = Svg(W, H, title="residuals")

    def y_of(v, panel):
        return panel[3] - min(v, top) / top * (panel[3] - panel[1])

    ticks = _nice_ticks(top)
    for panel in (left, right):
        svg.rect(panel[0], panel[1], panel[2] - panel[0], panel[3] - panel[1], colour="#888888", width=0.8)
        for t in ticks:
            y = y_of(t, panel)
            svg.line(panel[0], y, panel[2], y, "#dddddd", 0.8)
            svg.text(panel[0] - 4, y + 3.5, f"{t:g}", size=9, anchor="end")
    svg.text(14, (left[1] + left[3]) / 2, "", size=9)
    svg.add(f"<text x='14' y='{(left[1] + left[3]) / 2:.1f}' font-size='10' text-anchor='middle' "
            f"transform='rotate(-90 14 {(left[1] + left[3]) / 2:.1f})'>in-plane residual (mm)</text>")
    slices = sorted({f.slice for f in fids})
    span = max(len(slices), 1)
    slot = (left[2] - left[0]) / span
    x_slice = {k: left[0] + (i + 0.5) * slot for i, k in enumerate(slices)}
    spread = np.linspace(-0.32, 0.32, max(len(names), 1)) * slot
    offset = {n: spread[i] for i, n in enumerate(names)}
    for k in slices:
        svg.text(x_slice[k], left[3] + 13, str(k), size=9, anchor="middle")
    svg.text((left[0] + left[2]) / 2, left[3] + 27, "slice", size=10, anchor="middle")
    svg.text((left[0] + left[2]) / 2, left[1] - 8, "each centre: filled = in the fit, hollow triangle = left out by "
             "the fit", size=10, anchor="middle")
    for f in fids:
        x = x_slice[f.slice] + offset[f.tube]
        y = y_of(f.residual_mm, left)
        if f.inlier:
            svg.circle(x, y, 3.2, colour[f.tube], 1.0, fill=colour[f.tube])
        else:
            svg.marker("triangle", x, y, 9, colour[f.tube], 1.4)
        if f.residual_mm > top:
            svg.text(x + 5, y + 10, f"{f.residual_mm:.1f}", size=8, colour="#8e0000")
    if lim is not None:
        y = y_of(lim.max_mm, left)
        svg.line(left[0], y, left[2], y, OKABE_ITO["vermillion"], 1.3, dash="5 3")
        svg.text(left[2] - 3, y - 3, f"largest residual allowed {lim.max_mm:.2f} mm", size=9, anchor="end",
                 colour="#8e2a00")
    # right: RMS per tube against the RMS limit
    slot_r = (right[2] - right[0]) / max(len(names), 1)
    for i, n in enumerate(names):
        x = right[0] + (i + 0.5) * slot_r
        svg.text(x, right[3] + 13, n, size=9, anchor="middle")
        if rms[i] is None:
            svg.text(x, right[3] - 4, "-", size=9, anchor="middle")
            continue
        y = y_of(rms[i], right)
        svg.rect(x - 0.35 * slot_r, y, 0.7 * slot_r, right[3] - y, fill=colour[n])
    if lim is not None:
        y = y_of(lim.rms_mm, right)
        svg.line(right[0], y, right[2], y, OKABE_ITO["vermillion"], 1.3, dash="5 3")
        svg.text(right[2] - 2, y - 3, f"RMS limit {lim.rms_mm:.2f}", size=9, anchor="end", colour="#8e2a00")
    svg.text((right[0] + right[2]) / 2, right[1] - 8, "RMS per tube (centres in the fit)", size=10,
             anchor="middle")
    # legend: tube colours
    x = left[0]
    for n in names:
        svg.circle(x + 4, H - 22, 3.2, colour[n], 1.0, fill=colour[n])
        svg.text(x + 10, H - 18.5, n, size=9)
        x += 16 + 6 * len(n)
    return svg.render()


#: The 3D view's direction: elevation and azimuth (deg) of the eye over the LPS axes.
_VIEW_ELEV_DEG, _VIEW_AZIM_DEG = 22.0, -60.0


def _view_axes(elev_deg: float = _VIEW_ELEV_DEG, azim_deg: float = _VIEW_AZIM_DEG) -> np.ndarray:
    """Rows: screen right, screen up, toward the eye, as LPS unit vectors."""
    e, a = np.radians(elev_deg), np.radians(azim_deg)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    up = np.cross(eye, right)
    return np.stack([right, up, eye])


def view3d_svg(volume: Volume, loc: Localization) -> str | None:
    """3D view (LPS, mm, orthographic): posed model tubes, measured centres (filled: in the
    fit; hollow triangles: left out), the frame axes and the outlines of the slices used,
    every label placed clear of the others. An inline SVG element, or None when there is
    nothing to draw (no pose and no centres)."""
    frame = _frame_model(loc)
    pts = np.array([f.lps for f in loc.fiducials], float).reshape(-1, 3)
    if loc.pose is None and not len(pts):
        return None
    view = _view_axes()
    posed = loc.pose is not None and frame is not None
    every = [pts]
    if posed:
        every += [loc.pose.apply(frame.starts), loc.pose.apply(frame.ends)]
    box = crop_box(volume, loc, margin_mm=2.0)
    r0, c0, r1, c1 = box
    outlines = []
    for k in loc.slices_used:
        outlines.append(volume.pixel_to_lps(k, np.array([r0, r0, r1 - 1, r1 - 1]), np.array([c0, c1 - 1, c1 - 1, c0])))
    allp = np.vstack([p for p in every + outlines if len(p)])
    scr = allp @ view[:2].T
    lo, hi = scr.min(0), scr.max(0)
    W, H, pad = 720.0, 540.0, 50.0
    s = min((W - 2 * pad) / max(hi[0] - lo[0], 1e-6), (H - 2 * pad) / max(hi[1] - lo[1], 1e-6))
    mid = (lo + hi) / 2

    def xy(p):
        q = np.asarray(p, float) @ view[:2].T
        return W / 2 + (q[..., 0] - mid[0]) * s, H / 2 - (q[..., 1] - mid[1]) * s

    svg = Svg(W, H, title="3D view")
    for c in outlines:
        x, y = xy(c)
        svg.polyline(list(zip(x, y)), "#9e9e9e", 0.8, closed=True, opacity=0.7)
    anchors, texts, colours = [], [], []
    if posed:
        segs = []
        for i, t in enumerate(frame.tubes):
            a, b = loc.pose.apply(t.start), loc.pose.apply(t.end)
            segs.append((float(((a + b) / 2) @ view[2]), i, a, b))
        for _depth, i, a, b in sorted(segs):  # far first
            (xa, ya), (xb, yb) = xy(a), xy(b)
            col = SERIES_COLOURS[i % len(SERIES_COLOURS)]
            svg.line(xa, ya, xb, yb, col, 3.0, opacity=0.85)
            t = frame.tubes[i]
            at = b if t.is_parallel else (a + b) / 2  # diagonals half-way (their ends are shared)
            anchors.append(tuple(float(v) for v in xy(at)))
            texts.append(t.name)
            colours.append(col)
        o = loc.pose.translation
        ox, oy = xy(o)
        for axis, (col, lab) in enumerate(((OKABE_ITO["vermillion"], "x"), (OKABE_ITO["green"], "y"),
                                           (OKABE_ITO["blue"], "z"))):
            ex, ey = xy(o + 15.0 * loc.pose.rotation[:, axis])
            svg.line(ox, oy, ex, ey, col, 2.0)
            anchors.append((float(ex), float(ey)))
            texts.append(f"frame {lab}")
            colours.append(col)
    if len(pts):
        inl = np.array([f.inlier for f in loc.fiducials], bool)
        x, y = xy(pts)
        for xi, yi, ok in zip(x, y, inl):
            if ok:
                svg.circle(xi, yi, 2.6, "#000000", 1.0, fill="#000000")
            else:
                svg.marker("triangle", xi, yi, 10, OKABE_ITO["vermillion"], 1.6)
    keep_out = [(float(a) - 3, float(b) - 3, float(a) + 3, float(b) + 3) for a, b in zip(*xy(pts))] if len(pts) else []
    for (x, y, anchor), text, col in zip(place_labels(anchors, texts, 11.0, gap=5.0, keep_out=keep_out[:200]),
                                         texts, colours):
        svg.text(x, y, text, size=11, colour=col, anchor=anchor, weight="bold", halo="#ffffff")
    # orientation triad and scale bar, bottom left
    bx, by = 40.0, H - 40.0
    for vec, lab in ((np.eye(3)[0], "L"), (np.eye(3)[1], "P"), (np.eye(3)[2], "S")):
        d = vec @ view[:2].T
        ex, ey = bx + 26 * d[0], by - 26 * d[1]
        svg.line(bx, by, ex, ey, "#333333", 1.4)
        svg.text(ex + 3 * np.sign(d[0] or 1), ey - 2, lab, size=10, anchor="middle", weight="bold")
    bar = 20.0 * s
    svg.line(W - 30 - bar, H - 20, W - 30, H - 20, "#333333", 2.0)
    svg.text(W - 30 - bar / 2, H - 26, "20 mm", size=10, anchor="middle")
    return svg.render()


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
svg.fig{display:block} svg.mk{vertical-align:middle}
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
        args.append(f"params=zframe.LocalizeParams(quality=zframe.verdict.QualityParams(max_rms_mm={q.max_rms_mm!r}))")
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
        return (_e(motion_words(loc)),
                f"motion: p &lt; {m.threshold_p:.1e} and &ge; {loc.params.consistency.min_effect_mm:g} mm "
                f"or {loc.params.consistency.min_effect_deg:g} deg")
    if name in ("supporting centres",):
        return _fmt(c.value, 0), f"&ge; {_fmt(c.limit, 0)}"
    if name == "agreeing fraction":
        return f"{100 * float(c.value):.0f} %", f"&ge; {100 * float(c.limit):.0f} %"
    return f"{_fmt(c.value, 2)} mm", f"&le; {_fmt(c.limit, 2)} mm"


def _p(p: float) -> str:
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def motion_words(loc: Localization) -> str:
    """The motion test in plain words, its statistic second: ``"no significant motion
    (p = 0.2)"``, ``"a small, significant difference ... below what counts as motion"``, or
    ``"the frame moved ..."``."""
    m = loc.motion
    if m is None:
        return "not run"
    if m.split_after is None:
        return "no split of the slices to test"
    if m.moved and getattr(m, "kind", "step") == "drift":
        shown = list(m.displaced) or [k for k, _ in m.slice_shift_mm]
        return (f"the frame moved while the series was acquired: slices {slice_ranges(shown)} displaced together "
                f"by up to {m.effect_mm:.2f} mm (p = {_p(m.p_value)})")
    groups = f"slices {slice_ranges(m.first_group)} and {slice_ranges(m.second_group)}"
    size = f"{m.effect_mm:.2f} mm / {m.effect_deg:.2f} deg"
    if m.moved:
        return f"the frame moved between {groups} ({size}; p = {_p(m.p_value)})"
    if m.p_value >= m.threshold_p:
        return (f"no significant motion (p = {_p(m.p_value)}; the strongest split, between {groups}, is within the "
                "noise)")
    return (f"no motion: {groups} differ significantly (p = {_p(m.p_value)}) but only by {size}, below what counts as "
            "motion")


def _verdict_section(loc: Localization, accounts=None) -> str:
    if loc.ok:
        n = len(loc.slices_used)
        banner = (f"<div class='banner ok'>OK &mdash; frame {_e(loc.frame)} localized from "
                  f"{n} slice{'s' if n != 1 else ''}, residual RMS {_fmt(loc.residual_rms_mm)} mm, "
                  f"max {_fmt(loc.residual_max_mm)} mm; every check passed</div>")
    else:
        banner = f"<div class='banner failed'>FAILED &mdash; {_e(loc.verdict.describe('prose'))}</div>"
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
    if loc.stages.detections:
        totals = section_totals(accounts if accounts is not None else section_accounts(loc))
        parts.append(f"<p>Sections: {_e(sections_sentence(totals))} (the slice table below counts them slice by "
                     "slice).</p>")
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
        f"<tr><td class='l'>{_e(loc.frame)}</td><td class='l'>{_e(loc.request.method)}</td>"
        f"<td class='l'>{_e(loc.request.centre_method)}</td><td>{_e(slice_ranges(loc.slices_used) or 'none')}</td>"
        f"<td>{n_in} of {len(loc.fiducials)} labelled ({sum(len(d.blobs) for d in loc.stages.detections.values())} "
        f"candidates)</td><td>{_fmt(loc.residual_rms_mm)}</td>"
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
    words = _e(motion_words(loc))
    parts.append(f"<p><b>{words}</b>.</p>" if m.moved else f"<p>{words}.</p>")
    parts.append(f"<p class='muted'>The test's own words: {_e(m.describe())}.</p>")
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
                cls, mark = "out", "*"
            elif lim is not None and f.residual_mm > lim.max_mm:
                cls, mark = "g2", "!"
            else:
                cls, mark = "g0", ""
            tds.append(f"<td class='{cls}'>{f.residual_mm:.2f}{mark}</td>")
        r = [cells[(k, n)].residual_mm for n in names if (k, n) in cells and cells[(k, n)].inlier]
        s = status.get(k)
        srms = float(np.sqrt(np.mean(np.square(r)))) if r else None
        rcls = "" if srms is None or lim is None else (" class='g1'" if srms > lim.rms_mm else "")
        rows.append(f"<tr><td>{k}</td>{''.join(tds)}<td{rcls}>{_fmt(srms, 2)}"
                    f"</td><td class='l'>{_e(s.status if s else '')}</td></tr>")
    rows.append("</table>")
    limits = (f" (largest residual allowed {lim.max_mm:.2f} mm, RMS limit {lim.rms_mm:.2f} mm)" if lim is not None
              else "")
    legend = ("<p class='muted'>mm; each centre against the largest residual allowed: green within it, red ! above "
              "it; the slice RMS against the RMS limit (amber above it); * (violet): left out of the fit; "
              f"&middot;: no centre{limits}.</p>")
    return "".join(rows) + legend


def _legend() -> str:
    """The marks of the slice figures, each drawn as it appears there, with its meaning."""
    out = []
    for key in ("used", "outlier", "left_out", "predicted", "unlabelled", "refused"):
        kind, colour, words = _MARKS[key]
        svg = Svg(16, 16, css_class="mk")
        svg.rect(0, 0, 16, 16, fill="#555555")
        _mark(svg, key, 8, 8, size=11 if key != "refused" else 7, width=1.5)
        out.append(f"<span>{svg.render()} {_e(words)}</span>")
    return " ".join(out)


def _slice_table(volume: Volume, loc: Localization, accounts=None) -> str:
    accounts = {a.slice: a for a in (accounts if accounts is not None else section_accounts(loc))}
    rows = ["<table><tr><th>slice</th><th>position (mm)</th><th class='l'>status</th><th>candidates</th>"
            "<th>in the fit</th><th>outliers</th><th>left out before the fit</th><th>not labelled</th>"
            "<th class='l'>reason</th></tr>"]
    pos = volume.slice_positions_mm
    for s in loc.slice_status:
        a = accounts.get(s.index)
        cls = "" if s.status == "used" else (" class='bad'" if s.status == "rejected" else " class='skip'")
        counts = (f"<td>{a.found}</td><td>{a.used}</td><td>{a.outliers}</td><td>{len(a.left_out)}</td>"
                  f"<td>{a.unlabelled}</td>" if a is not None else f"<td>{s.n_candidates}</td>" + "<td></td>" * 4)
        reason = slice_reason(s, a) if a is not None else (s.reason or "")
        rows.append(f"<tr{cls}><td>{s.index}</td><td>{pos[s.index]:+.2f}</td><td class='l'>{_e(s.status)}</td>"
                    f"{counts}<td class='l'>{_e(reason)}</td></tr>")
    if accounts:
        rows.append("<tr><th class='l' colspan='3'>all slices</th>" + "".join(
            f"<th>{v}</th>" for v in _total_cells(accounts.values())) + f"<th class='l'>{_e(sections_sentence(section_totals(accounts.values())))}</th></tr>")
    rows.append("</table><p class='muted'>Every candidate the detector kept is counted once: in the fit, left out "
                "by the fit (outlier), left out before the fit by the pose's labelling (off-shape, cut by a tube "
                "end, crowded), or not labelled (no tube crosses there).</p>")
    return "\n".join(rows)


def _total_cells(accounts) -> list[int]:
    acc = list(accounts)
    return [sum(a.found for a in acc), sum(a.used for a in acc), sum(a.outliers for a in acc),
            sum(len(a.left_out) for a in acc), sum(a.unlabelled for a in acc)]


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


def _figure_or_note(fn, *args, **kwargs) -> str:
    """A figure (inline SVG), or a visible note when drawing it failed (never raises)."""
    try:
        svg = fn(*args, **kwargs)
    except Exception as exc:  # the report must still be written; say what is missing
        return f"<p class='failed'>could not draw this figure ({_e(type(exc).__name__)}: {_e(exc)})</p>"
    if svg is None:
        return "<p class='muted'>nothing to draw.</p>"
    return svg


def slice_caption(loc: Localization, k: int, account: SectionAccount | None = None) -> str:
    """What happened to slice ``k`` and to each of its candidates (the counts add up to the
    candidates found; :func:`zframe.report.section_accounts`), HTML-escaped."""
    s = next((s for s in loc.slice_status if s.index == k), None)
    if s is None:
        return f"slice {k}"
    if account is None:
        account = next((a for a in section_accounts(loc) if a.slice == k), None)
    where = account.describe() if account is not None else f"{s.n_candidates} candidate(s)"
    if s.status == "used":
        cap = f"slice {k}: used. {where}"
        res = [f.residual_mm for f in loc.fiducials if f.slice == k and f.inlier]
        if res:
            cap += f". Residual RMS {float(np.sqrt(np.mean(np.square(res)))):.2f} mm, max {max(res):.2f} mm"
        if s.reason:
            cap += f" ({s.reason})"
    elif s.status == "rejected":
        cap = (f"slice {k}: REJECTED: none of its {s.n_matched} labelled centre(s) agrees with the pose, so all "
               f"were left out of the fit. {where}")
        if s.reason and not s.reason.startswith("all its centres"):
            cap += f"; {s.reason}"
    else:
        cap = f"slice {k}: skipped ({s.reason or 'no reason recorded'}). {where}"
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
    accounts = section_accounts(loc)
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>zframe QA: {_e(src)}</title><style>{_CSS}</style></head><body>",
        "<h1>zframe QA report</h1>",
        _record_section(volume, loc, src, command, created),
        _verdict_section(loc, accounts),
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
        parts.append(_figure_or_note(residual_chart_svg, loc))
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
            zoom_note = (f" Below each slice, one inset per section, <b>&times;{zoom:.1f}</b> the slice image "
                         f"(&plusmn;{_inset_half_mm(loc):.1f} mm = &plusmn;{_INSET_HALF_RADII:g} tube radii around "
                         "the detected centre, so the section's edge shows), titled with its residual; the dashed "
                         "circle is the tube's radius around the predicted centre, and the arrow from it is the "
                         f"residual drawn <b>&times;{_ARROW_SCALE:g}</b> its length.")
        except Exception:  # pragma: no cover - defensive
            zoom_note = ""
    parts.append(f"<p class='legend muted'>{_legend()} Labels: tube names. Edge letters: patient directions "
                 f"(L/R, A/P, S/I).{zoom_note}</p>")
    by_slice = {a.slice: a for a in accounts}
    if draw:
        parts.append("<div class='grid'>")
        for k in draw:
            cap = slice_caption(loc, k, by_slice.get(k))
            parts.append(f"<div class='cell'>{_figure_or_note(slice_figure_svg, volume, loc, k, box, account=by_slice.get(k))}"
                         f"<div class='cap'>{cap}</div></div>")
        parts.append("</div>")
        if dropped:
            parts.append(f"<p class='muted'>{dropped} more slice(s) with candidates are listed below, "
                         "without images.</p>")
    else:
        parts.append("<p>No slice showed any candidate.</p>")
    parts.append(_slice_table(volume, loc, accounts))

    parts.append("<h2>3D view (LPS, mm)</h2>")
    parts.append("<p class='muted'>Posed model tubes (coloured segments, labelled), the frame's axes (15 mm), "
                 "measured centres (black dots: in the fit; triangles: left out by the fit), outlines of the slices "
                 "used (grey); orthographic, the L/P/S arrows show the patient axes.</p>")
    parts.append(_figure_or_note(view3d_svg, volume, loc))

    parts.append("<h2>Fiducials</h2>")
    parts.append(f"<details><summary>every centre: pixel position, measured and predicted LPS, residual "
                 f"({len(loc.fiducials)} rows)</summary>")
    parts.append(_fiducial_table(loc))
    parts.append("</details>")
    parts.append("</body></html>\n")
    return "\n".join(parts)
