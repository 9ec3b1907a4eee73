"""Find bright tube cross-sections in one 2D slice and give each a sub-pixel centre.

Stage 2 of the pipeline: images -> :class:`Blob` candidates (pixel coordinates of one
slice; the caller maps them to LPS with the slice geometry).

Preprocessing is chosen from the data, in millimetres, so it does not depend on pixel
size: the background level and noise come from robust statistics of the slice, the
denoising kernel and the size limits are in mm, and the binarization is a hysteresis
threshold between "clearly above noise" and "a good fraction of the brightest signal".

Two centre methods, selectable so they can be compared:

``"centroid"``
    Background-subtracted intensity moments inside a dilated blob mask. Unbiased on
    intact blobs (partial volume and blur are symmetric about the tube axis' crossing
    of the slice centre plane), and about five times less noisy than a binary centroid.
``"flip"``
    The seed paper's flipping method with an ellipse model: when a blob is damaged (a
    bubble bites into it, or it is cut short), the damaged part is found as the
    blob's deficit against its convex outline, an ellipse is fitted to the intact
    boundary, the intact intensities are mirrored through that centre onto the damaged
    pixels, and the moments of the repaired blob give the centre. Intact blobs are left
    alone, so on them ``flip`` equals ``centroid``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy import ndimage as ndi

__all__ = ["CENTRE_METHODS", "Blob", "SliceDetections", "detect_slice"]

CENTRE_METHODS = ("centroid", "flip")


@dataclass(frozen=True)
class Blob:
    """A bright candidate in one slice. Pixel coordinates ``(row, col)`` of that slice.

    Attributes
    ----------
    centre_rc : (2,) ndarray
        Sub-pixel centre, (row, column), pixels, by the chosen centre method.
    centroid_rc : (2,) ndarray
        Plain background-subtracted intensity centroid (always computed, for QA).
    area_mm2 : float
        Area of the binarized blob, mm^2.
    signal : float
        Integrated background-subtracted intensity, intensity x mm^2.
    peak : float
        Peak (denoised) value above the local background.
    axes_mm : (2,) ndarray
        Semi-axes (major, minor) of the intensity-moment ellipse, mm.
    angle_deg : float
        Orientation of the major axis, degrees from the column axis toward rows.
    damaged : bool
        The flip method found and repaired a damaged part (bubble, cut).
    damage_fraction : float
        Fraction of the blob's convex outline found missing.
    bbox : tuple
        ``(r0, c0, r1, c1)`` pixel bounding box of the blob mask (end exclusive).
    centre_cov_rc : (2, 2) ndarray or None
        Covariance of the intensity centroid due to image noise, pixels^2, (row, col)
        order: ``sigma^2 sum (p - c)(p - c)^T / mass^2`` over the measuring mask. It
        says how far each centre can be trusted, and in which direction (elongated
        sections are less certain along their long axis).
    """

    centre_rc: np.ndarray
    centroid_rc: np.ndarray
    area_mm2: float
    signal: float
    peak: float
    axes_mm: np.ndarray
    angle_deg: float
    damaged: bool = False
    damage_fraction: float = 0.0
    bbox: tuple = ()
    centre_cov_rc: np.ndarray | None = None


@dataclass(frozen=True)
class SliceDetections:
    """All candidates of one slice and the statistics that chose them."""

    blobs: list[Blob]
    background: float
    noise_sigma: float
    threshold_low: float
    threshold_high: float
    rejected: list[tuple[np.ndarray, str]] = field(default_factory=list)  # (centre_rc, reason)


def _robust_background(image: np.ndarray) -> tuple[float, float]:
    """Background level and noise sigma from robust statistics of the slice.

    Masked images (many exact zeros outside a region) would give a zero MAD; the
    noise is then measured on the non-zero pixels, and failing that on the
    pixel-to-pixel differences.
    """
    # A sparser grid (still >= 4096 pixels) keeps the statistics robust at a fraction
    # of the cost.
    step = max(1, int(np.sqrt(image.size / 4096)))
    flat = image[::step, ::step].ravel()
    bg = float(np.median(flat))
    sigma = 1.4826 * float(np.median(np.abs(flat - bg)))
    if sigma <= 0:
        # Pixel-to-pixel differences between neighbours that are both off the masked
        # level: white noise survives differencing, smooth structure mostly does not.
        a, b = image[:, :-1], image[:, 1:]
        keep = (a != bg) & (b != bg)
        if keep.sum() > 16:
            d = (b - a)[keep]
            sigma = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2)
    return bg, sigma


def detect_slice(
    image: np.ndarray,
    pixel_spacing_mm: tuple[float, float],
    tube_radius_mm: float = 3.0,
    centre_method: str = "centroid",
) -> SliceDetections:
    """Detect tube cross-sections in one slice.

    Parameters
    ----------
    image : (rows, cols) ndarray
        One slice, real-world intensities.
    pixel_spacing_mm : (row_spacing, col_spacing)
        DICOM PixelSpacing order, mm.
    tube_radius_mm : float
        Nominal fluid radius of the frame's tubes (size prior for the candidates).
    centre_method : {"centroid", "flip"}
        How each blob's centre is measured (see module docstring).

    Returns
    -------
    SliceDetections
        Candidates sorted by decreasing integrated signal.
    """
    if centre_method not in CENTRE_METHODS:
        raise ValueError(f"centre_method must be one of {CENTRE_METHODS}, got {centre_method!r}")
    img = np.asarray(image, np.float64)
    sr, sc = (float(s) for s in pixel_spacing_mm)
    pix_area = sr * sc
    bg, sigma = _robust_background(img)
    # Denoise for binarization only (centres use the raw data): 0.4 mm Gaussian.
    smooth = _gaussian(img, 0.4 / sr, 0.4 / sc)
    sigma_s = sigma * 0.5 if sigma > 0 else 0.0  # the kernel roughly halves white noise
    peak = float(smooth.max())
    span = peak - bg
    if span <= 0:
        return SliceDetections([], bg, sigma, np.inf, np.inf)
    high = bg + max(8.0 * sigma_s, 0.35 * span)
    low = bg + max(4.0 * sigma_s, 0.15 * span)
    strong = smooth > high
    weak = smooth > low
    lab_weak, n_weak = ndi.label(weak, structure=np.ones((3, 3)))
    if n_weak == 0:
        return SliceDetections([], bg, sigma, low, high)
    keep_labels = np.unique(lab_weak[strong])
    keep_labels = keep_labels[keep_labels > 0]
    tube_area = np.pi * tube_radius_mm**2
    min_area, max_area = 0.2 * tube_area, 8.0 * tube_area
    blobs: list[Blob] = []
    rejected: list[tuple[np.ndarray, str]] = []
    objects = ndi.find_objects(lab_weak)
    ring_px = (max(2, int(np.ceil(2.5 / sr))), max(2, int(np.ceil(2.5 / sc))))
    for lab in keep_labels:
        sl = objects[lab - 1]
        mask_small = lab_weak[sl] == lab
        area = float(mask_small.sum()) * pix_area
        centre_guess = np.array(
            [(sl[0].start + sl[0].stop - 1) / 2.0, (sl[1].start + sl[1].stop - 1) / 2.0]
        )
        if area < min_area:
            rejected.append((centre_guess, f"too small ({area:.1f} mm2)"))
            continue
        if area > max_area:
            rejected.append((centre_guess, f"too large ({area:.1f} mm2)"))
            continue
        blob = _measure_blob(img, smooth, lab_weak, lab, sl, ring_px, (sr, sc), bg, sigma, centre_method)
        if blob is None:
            rejected.append((centre_guess, "touches the image border"))
            continue
        blobs.append(blob)
    blobs.sort(key=lambda b: -b.signal)
    return SliceDetections(blobs, bg, sigma, low, high, rejected)


def _measure_blob(img, smooth, labels, lab, sl, ring_px, spacing, bg_global, sigma, centre_method):
    sr, sc = spacing
    rows, cols = img.shape
    pr, pc = ring_px
    r0, r1 = sl[0].start - 2 * pr, sl[0].stop + 2 * pr
    c0, c1 = sl[1].start - 2 * pc, sl[1].stop + 2 * pc
    if r0 < 0 or c0 < 0 or r1 > rows or c1 > cols:
        # Clip, but a blob cut by the field of view is not a whole tube section.
        if sl[0].start == 0 or sl[1].start == 0 or sl[0].stop == rows or sl[1].stop == cols:
            return None
        r0, c0, r1, c1 = max(r0, 0), max(c0, 0), min(r1, rows), min(c1, cols)
    patch = img[r0:r1, c0:c1]
    spatch = smooth[r0:r1, c0:c1]
    lab_patch = labels[r0:r1, c0:c1]
    mask = lab_patch == lab
    # Dilated measuring mask: catches the blurred, partial-volume rim of the section.
    inner = _dilate(mask, max(1, pr // 2), max(1, pc // 2))
    outer = _dilate(inner, pr, pc)
    ring = outer & ~inner & (lab_patch == 0)
    local_bg = float(np.median(patch[ring])) if ring.sum() >= 8 else bg_global
    w = patch - local_bg
    pix_r, pix_c = np.nonzero(inner)
    centroid, mass, cov = _moments(w[pix_r, pix_c], pix_r + r0, pix_c + c0)
    if centroid is None:
        return None
    dr, dc = pix_r + r0 - centroid[0], pix_c + c0 - centroid[1]
    spread = np.array([[dr @ dr, dr @ dc], [dr @ dc, dc @ dc]])
    centre_cov = (sigma**2) * spread / mass**2
    centre = centroid
    damaged, damage = False, 0.0
    if centre_method == "flip":
        level = local_bg + 0.5 * (float(spatch[mask].max()) - local_bg)
        flipped = _flip_centre(patch, spatch, level, local_bg, inner, (r0, c0))
        if flipped is not None:
            centre, damage = flipped
            damaged = True
    evals, evecs = np.linalg.eigh(cov * np.array([[sr * sr, sr * sc], [sr * sc, sc * sc]]))
    evals = np.clip(evals, 0, None)
    # Semi-axes of a uniform ellipse with these second moments: a = 2 sqrt(lambda).
    axes = 2.0 * np.sqrt(evals[::-1])
    major = evecs[:, 1]
    angle = float(np.degrees(np.arctan2(major[0], major[1])))
    ys, xs = np.nonzero(mask)
    return Blob(
        centre_rc=np.asarray(centre, float),
        centroid_rc=np.asarray(centroid, float),
        area_mm2=float(mask.sum()) * sr * sc,
        signal=float(mass) * sr * sc,
        peak=float(spatch[mask].max()) - local_bg,
        axes_mm=axes,
        angle_deg=angle,
        damaged=damaged,
        damage_fraction=float(damage),
        bbox=(r0 + int(ys.min()), c0 + int(xs.min()), r0 + int(ys.max()) + 1, c0 + int(xs.max()) + 1),
        centre_cov_rc=centre_cov,
    )


def _gaussian(img: np.ndarray, sigma_r: float, sigma_c: float) -> np.ndarray:
    """Gaussian smoothing (sigmas in pixels, edge pixels repeated); OpenCV for speed."""
    import cv2

    kr = 2 * int(np.ceil(4 * sigma_r)) + 1
    kc = 2 * int(np.ceil(4 * sigma_c)) + 1
    return cv2.GaussianBlur(img, (kc, kr), sigmaX=sigma_c, sigmaY=sigma_r, borderType=cv2.BORDER_REPLICATE)


def _dilate(mask: np.ndarray, ar: int, ac: int) -> np.ndarray:
    """Binary dilation by an elliptical element of semi-axes (ar, ac) pixels (OpenCV: fast)."""
    import cv2

    kernel = _ellipse_struct(ar, ac).astype(np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0


@lru_cache(maxsize=64)
def _ellipse_struct(ar: int, ac: int) -> np.ndarray:
    y, x = np.ogrid[-ar : ar + 1, -ac : ac + 1]
    return (y / max(ar, 1e-9)) ** 2 + (x / max(ac, 1e-9)) ** 2 <= 1.0 + 1e-9


def _moments(values, rows, cols):
    """Intensity moments of pixel lists: centroid (row, col), mass, and the second
    moments of the positive part (pixels^2). ``None`` centroid when there is no mass."""
    mass = values.sum()
    if not np.isfinite(mass) or mass <= 0:
        return None, 0.0, None
    cr = (values * rows).sum() / mass
    ccn = (values * cols).sum() / mass
    pos = np.clip(values, 0, None)
    pm = pos.sum()
    dr, dc = rows - cr, cols - ccn
    cov = np.array(
        [[(pos * dr * dr).sum(), (pos * dr * dc).sum()], [(pos * dr * dc).sum(), (pos * dc * dc).sum()]]
    ) / pm
    return np.array([cr, ccn]), mass, cov


def _flip_centre(patch, spatch, level, local_bg, inner, origin):
    """The flipping method. Returns ``(centre_rc, damage_fraction)`` or ``None`` if intact.

    Written here (not a library call) because it is the seed paper's own idea: find the
    damaged part as the deficit of the binarized blob against its convex hull, fit an
    ellipse to the intact boundary only, mirror intact intensities through the ellipse
    centre onto the damaged pixels, and take the moments of the repaired blob.
    """
    import cv2
    from skimage.measure import find_contours

    above = (spatch > level).astype(np.uint8)
    # Quickest screen: the deepest convexity defect of the pixel outline, relative to
    # the blob's size. Measured on the shipped scenarios: intact sections 95% below
    # 0.11 (digitization and noise), bitten ones all above 0.17.
    outer, _ = cv2.findContours(above, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not outer:
        return None
    cnt = max(outer, key=len)
    if len(cnt) >= 4:
        try:
            defects = cv2.convexityDefects(cnt, cv2.convexHull(cnt, returnPoints=False))
        except cv2.error:  # self-touching pixel outline: leave it to the finer screen
            defects = None
            depth = np.inf
        else:
            defects = np.zeros((0, 4)) if defects is None else np.asarray(defects).reshape(-1, 4)
            depth = float(defects[:, 3].max()) / 256.0 if len(defects) else 0.0  # fixed point, 1/256 px
        if depth / np.sqrt(max(int(above.sum()), 1)) < 0.10:
            return None
    # Finer screen (most blobs are intact): solidity of the longest sub-pixel
    # iso-contour at the binarization level. Measured on the shipped scenarios, intact
    # sections give a median of 0.9998 (5th percentile 0.96 at SNR 8), bitten ones <= 0.96.
    contours = find_contours(spatch, level)
    if not contours:
        return None
    outline = max(contours, key=len).astype(np.float32)
    hull_area = cv2.contourArea(cv2.convexHull(outline))
    if hull_area > 0 and cv2.contourArea(outline) / hull_area > 0.985:
        return None
    hull_pts = cv2.convexHull(cnt)
    binary = ndi.binary_fill_holes(above.astype(bool))
    lab, n = ndi.label(binary)
    if n == 0:
        return None
    if n > 1:
        sizes = ndi.sum(binary, lab, range(1, n + 1))
        binary = lab == (1 + int(np.argmax(sizes)))
    area = int(binary.sum())
    if area < 12:
        return None
    # Pixels whose centres lie in the convex hull of the blob's pixel centres.
    hull = cv2.fillConvexPoly(np.zeros(binary.shape, np.uint8), hull_pts, 1).astype(bool) | binary
    deficit = hull & ~binary
    # A one-pixel staircase along a straight or convex edge is not damage: open it away.
    deficit = ndi.binary_opening(deficit, structure=np.ones((2, 2)))
    frac = float(deficit.sum()) / float(hull.sum())
    if frac < 0.04:
        return None
    # Boundary pixels of the blob that do not touch the deficit are the intact outline.
    edge = binary & ~ndi.binary_erosion(binary)
    near_deficit = ndi.binary_dilation(deficit, iterations=2)
    intact = edge & ~near_deficit
    ys, xs = np.nonzero(intact)
    if ys.size < 6:
        return None
    pts = np.stack([xs, ys], axis=1).astype(np.float32)
    (ex, ey), (ax1, ax2), ang = cv2.fitEllipse(pts)  # full axes, (x, y) order, degrees
    if not (np.isfinite(ex) and np.isfinite(ey)) or max(ax1, ax2) > 3 * np.sqrt(hull.sum()):
        return None
    c = np.array([ey, ex], float)  # patch (row, col)
    local_r, local_c = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]]
    # The damaged zone: near the deficit and inside the fitted ellipse grown by the blur
    # rim. A bite reaches past the chord that closes the convex hull, so the deficit
    # alone would miss the outer part of the missing section.
    t = np.radians(ang)
    dx, dy = local_c - ex, local_r - ey
    xe = dx * np.cos(t) + dy * np.sin(t)
    ye = -dx * np.sin(t) + dy * np.cos(t)
    grown = (xe / (ax1 / 2 + 2.0)) ** 2 + (ye / (ax2 / 2 + 2.0)) ** 2 <= 1.0
    zone = ndi.binary_dilation(deficit, iterations=3) & grown
    meas = inner | ndi.binary_dilation(grown, iterations=1)
    repaired = patch.astype(np.float64).copy()
    for _ in range(4):
        src_r, src_c = 2 * c[0] - local_r, 2 * c[1] - local_c
        mirrored = ndi.map_coordinates(patch, [src_r, src_c], order=1, mode="nearest")
        repaired = np.where(zone & (mirrored > patch), mirrored, patch)
        cen, _, _ = _moments((repaired - local_bg)[meas], local_r[meas], local_c[meas])
        if cen is None:
            return None
        if np.abs(cen - c).max() < 1e-3:
            c = cen
            break
        c = cen
    return c + np.array(origin, float), frac
