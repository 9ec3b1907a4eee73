"""A visual QA report of one localization: a single self-contained HTML file.

The report is what a person looks at before trusting a pose to move a robot. It shows,
in this order:

- a status banner (OK, or FAILED with the reason);
- the pose, frame -> LPS and frame -> RAS (4x4, mm), the frame origin, the residuals;
- the warnings (from loading and from the fit);
- every slice that shows something: the image, cropped to the frame's neighbourhood,
  with the **detected** centres (``+``), the centres the **pose predicts** (``x``), the
  tube labels (P1 ... P7), and the candidates that were **not used** (hollow squares:
  blobs left unassigned, and candidates the detector rejected with a reason);
- a table of every slice (used / skipped / rejected, with the reason);
- a 3D view of the posed model tubes (segments in LPS) with the measured centres, like
  Fig. 4 of the seed paper;
- the per-fiducial residual table.

Images are PNG (matplotlib, Agg canvas, no pyplot global state) embedded as base64
data URIs, so the file can be mailed or archived on its own. Nothing here changes a
result.
"""

from __future__ import annotations

import html
from dataclasses import dataclass

import numpy as np

from .figures import png_data_uri
from .geometry import FrameModel
from .localization import Localization
from .report import slice_ranges
from .volume import Volume

__all__ = ["html_report", "crop_box", "slice_figure_png", "view3d_png"]

_MAX_SLICE_IMAGES = 40  # beyond this, slices are listed in the table only
_MARGIN_MM = 12.0  # crop margin around the frame (or the candidates)

# Marker styles, shared by the figures and the legend text.
_DETECTED = dict(marker="+", color="#00e5ff", ms=11, mew=1.6, ls="none")
_PREDICTED = dict(marker="x", color="#ffb000", ms=8, mew=1.6, ls="none")
_OUTLIER = dict(marker="+", color="#ff3df5", ms=11, mew=1.6, ls="none")
_REJECTED = dict(marker="s", mfc="none", mec="#ff4040", ms=9, mew=1.2, ls="none")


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


def slice_figure_png(volume: Volume, loc: Localization, k: int, box=None) -> str:
    """One slice, cropped, with detected / predicted / unused centres; a PNG data URI.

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

    Returns
    -------
    str
        ``data:image/png;base64,...``
    """
    from matplotlib.figure import Figure

    frame = _frame_model(loc)
    r0, c0, r1, c1 = box if box is not None else crop_box(volume, loc)
    img = np.asarray(volume.voxels[k], float)[r0:r1, c0:c1]
    finite = img[np.isfinite(img)]
    lo, hi = (np.percentile(finite, [1, 99.8]) if finite.size else (0.0, 1.0))
    if hi <= lo:
        hi = lo + 1.0
    sr, sc = volume.pixel_spacing_mm
    fig = Figure(figsize=(3.6, 3.6 * ((r1 - r0) * sr) / max((c1 - c0) * sc, 1e-6) + 0.35))
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.96 - 0.35 / fig.get_figheight()))
    # extent in pixel index coordinates: pixel centres at integers
    ax.imshow(img, cmap="gray", vmin=lo, vmax=hi, interpolation="nearest",
              extent=(c0 - 0.5, c1 - 0.5, r1 - 0.5, r0 - 0.5), aspect=sr / sc)
    marks = _slice_marks(volume, loc, frame, k)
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
    title = f"slice {k}  ({pos:+.1f} mm)  {status.status if status else ''}"
    fig.suptitle(title, fontsize=9, y=0.995, va="top")
    return png_data_uri(fig, dpi=100)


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
.banner{padding:.8em 1em;border-radius:6px;font-size:1.15em;font-weight:600;margin:.8em 0}
.ok{background:#dff3df;border:2px solid #2e7d32;color:#1b5e20}
.failed{background:#fde2e2;border:2px solid #c62828;color:#8e0000}
table{border-collapse:collapse;font-size:.88em;margin:.4em 0}
td,th{border:1px solid #ccc;padding:.18em .5em;text-align:right}
th{background:#f2f2f2} td.l,th.l{text-align:left}
tr.bad td{background:#ffd9d9} tr.warn td{background:#fff6dc} tr.skip td{color:#777}
pre.m{background:#f7f7f7;border:1px solid #ddd;padding:.5em;font-size:.88em;display:inline-block;margin:.2em 1em .2em 0}
.grid{display:flex;flex-wrap:wrap;gap:8px} .cell{border:1px solid #ddd;padding:4px;background:#fafafa}
.cell img{display:block} .cell .cap{font-size:.78em;max-width:360px;color:#333}
.warn li{color:#8a4b00} .muted{color:#666;font-size:.9em} .legend span{margin-right:1.2em}
.mat{display:flex;flex-wrap:wrap}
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


def _vec(v) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in v) + ")"


def _pose_section(loc: Localization) -> str:
    parts = ["<h2>Pose</h2>"]
    if loc.pose is None:
        parts.append("<p>No pose was found.</p>")
    else:
        if not loc.ok:
            parts.append("<p class='banner failed' style='font-size:1em'>This pose FAILED its quality "
                         "check and must not be used; it is shown only to help find the cause.</p>")
        t = loc.pose.translation
        tr = loc.frame_to_ras.translation
        parts.append(
            f"<p>Frame origin at LPS ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) mm = RAS "
            f"({tr[0]:.3f}, {tr[1]:.3f}, {tr[2]:.3f}) mm; frame z axis in LPS "
            f"{_vec(loc.pose.rotation[:, 2])}.</p>"
        )
        parts.append("<div class='mat'>")
        parts.append(_matrix_pre("frame -> LPS (DICOM patient, mm)", loc.pose.matrix))
        parts.append(_matrix_pre("frame -> RAS (3D Slicer, mm)", loc.frame_to_ras.matrix))
        parts.append("</div>")
    n_in = sum(f.inlier for f in loc.fiducials)
    parts.append(
        "<table><tr><th class='l'>frame</th><th class='l'>method</th><th class='l'>centres</th>"
        "<th>slices used</th><th>centres in fit</th><th>residual RMS (mm)</th><th>residual max (mm)</th></tr>"
        f"<tr><td class='l'>{_e(loc.frame)}</td><td class='l'>{_e(loc.method)}</td>"
        f"<td class='l'>{_e(loc.centre_method)}</td><td>{_e(slice_ranges(loc.slices_used) or 'none')}</td>"
        f"<td>{n_in} of {len(loc.fiducials)}</td><td>{_fmt(loc.residual_rms_mm)}</td>"
        f"<td>{_fmt(loc.residual_max_mm)}</td></tr></table>"
    )
    return "\n".join(parts)


def _slice_table(volume: Volume, loc: Localization) -> str:
    rows = ["<table><tr><th>slice</th><th>position (mm)</th><th class='l'>status</th><th>candidates</th>"
            "<th>tubes matched</th><th class='l'>reason</th></tr>"]
    pos = volume.slice_positions_mm
    for s in loc.slice_status:
        cls = "" if s.status == "used" else (" class='bad'" if s.status == "rejected" else " class='skip'")
        rows.append(
            f"<tr{cls}><td>{s.index}</td><td>{pos[s.index]:+.2f}</td><td class='l'>{_e(s.status)}</td>"
            f"<td>{s.n_candidates}</td><td>{s.n_matched}</td><td class='l'>{_e(s.reason)}</td></tr>"
        )
    rows.append("</table>")
    return "\n".join(rows)


def _fiducial_table(loc: Localization, limit_mm: float) -> str:
    if not loc.fiducials:
        return "<p>No tube centres were measured.</p>"
    rows = ["<table><tr><th>slice</th><th class='l'>tube</th><th>row, col (px)</th><th>measured LPS (mm)</th>"
            "<th>predicted LPS (mm)</th><th>residual (mm)</th><th class='l'>in fit</th></tr>"]
    for f in sorted(loc.fiducials, key=lambda f: (f.slice, f.tube)):
        if not f.inlier or f.residual_mm > 3 * limit_mm:
            cls = " class='bad'"
        elif f.residual_mm > limit_mm:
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
    meta = volume.meta or {}
    extra = ""
    if meta.get("SeriesInstanceUID"):
        extra = (f"<tr><th class='l'>series</th><td class='l'>{_e(meta.get('SeriesInstanceUID'))} "
                 f"{_e(repr(meta.get('SeriesDescription', '')))}</td></tr>")
    return (
        "<h2>Input</h2><table>"
        f"<tr><th class='l'>source</th><td class='l'>{_e(source or volume.source)}</td></tr>{extra}"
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


def html_report(volume: Volume, loc: Localization, source: str = "") -> str:
    """The QA report of one localization as a self-contained HTML document.

    Parameters
    ----------
    volume : Volume
        The volume that was localized (slice indices in ``loc`` refer to it).
    loc : Localization
        The result of :func:`zframe.localization.localize`, successful or not.
    source : str, optional
        What the input was (path), shown in the title.

    Returns
    -------
    str
        One HTML document; every image is an embedded PNG data URI, no external
        resource is referenced.
    """
    from . import __version__ as version

    src = source or volume.source
    if loc.ok:
        banner = (f"<div class='banner ok'>OK &mdash; frame {_e(loc.frame)} localized from "
                  f"{len(loc.slices_used)} slice(s), residual RMS {_fmt(loc.residual_rms_mm)} mm, "
                  f"max {_fmt(loc.residual_max_mm)} mm</div>")
    else:
        banner = f"<div class='banner failed'>FAILED &mdash; {_e(loc.error or 'no valid pose')}</div>"
    sr, sc = volume.pixel_spacing_mm
    limit = max(0.75, sr, sc)

    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>zframe QA: {_e(src)}</title><style>{_CSS}</style></head><body>",
        f"<h1>zframe QA report</h1><div class='muted'>{_e(src)} &middot; zframe {_e(version)}</div>",
        banner,
        _pose_section(loc),
        "<h2>Warnings</h2>",
    ]
    if loc.warnings:
        parts.append("<ul class='warn'>" + "".join(f"<li>{_e(w)}</li>" for w in loc.warnings) + "</ul>")
    else:
        parts.append("<p class='muted'>none</p>")
    parts.append(_input_section(volume, src))

    parts.append("<h2>Slices</h2>")
    parts.append(
        "<p class='legend muted'><span style='color:#00a8c0'><b>+</b> detected centre (in the fit)</span>"
        "<span style='color:#d000c8'><b>+</b> detected, rejected by the fit</span>"
        "<span style='color:#c08000'><b>&times;</b> centre the pose predicts</span>"
        "<span style='color:#d02020'><b>&#9633;</b> candidate not used</span>"
        "Labels: tube names. Edge letters: patient directions (L/R, A/P, S/I).</p>"
    )
    draw, dropped = _slices_to_draw(loc)
    if draw:
        box = None
        try:
            box = crop_box(volume, loc)
        except Exception:  # pragma: no cover - defensive; slice_figure_png recomputes
            box = None
        status = {s.index: s for s in loc.slice_status}
        parts.append("<div class='grid'>")
        for k in draw:
            s = status.get(k)
            cap = f"slice {k}: {s.status}" if s else f"slice {k}"
            if s is not None:
                cap += f", {s.n_candidates} candidate(s), {s.n_matched} tube(s) matched"
                if s.reason:
                    cap += f" &mdash; {_e(s.reason)}"
            res = [f.residual_mm for f in loc.fiducials if f.slice == k and f.inlier]
            if res:
                cap += f"; residual RMS {float(np.sqrt(np.mean(np.square(res)))):.2f} mm, max {max(res):.2f} mm"
            unused = [(rc, why) for rc, why in _slice_marks(volume, loc, _frame_model(loc), k).unused]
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
    parts.append(f"<p class='muted'>In-plane distance between each measured centre and where the posed "
                 f"tube crosses the slice. Amber: above {limit:.2f} mm (the RMS limit); red: above "
                 f"{3 * limit:.2f} mm (the largest residual allowed) or left out of the fit.</p>")
    parts.append(_fiducial_table(loc, limit))
    parts.append("</body></html>\n")
    return "\n".join(parts)
