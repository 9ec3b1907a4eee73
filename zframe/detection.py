"""Find bright tube cross-sections in MR slices and give each a sub-pixel centre.

Stage 2 of the pipeline: images -> :class:`Blob` candidates (pixel coordinates ``(row,
col)`` of one slice; the caller maps them to LPS with the slice geometry), ranked by how
likely each is a tube section.

What is a candidate does not depend on one global intensity level (the brightest pixel
of a slice may be a hot pixel, a marker or the patient's thigh), and every size is in
millimetres, so it does not depend on the pixel size either. All thresholds are fields
of :class:`DetectionParams` (unit and reason on each). For one slice
(:func:`detect_slice`):

1. **Impulses.** A pixel brighter than all eight neighbours by ``impulse_snr`` noise
   sigmas is a hot pixel (a blurred image cannot do that) and takes the brightest
   neighbour's value.
2. **Local background.** A grey-level opening of the lightly denoised slice by a square
   wider than any tube section keeps everything a tube section cannot be (anatomy,
   shading, signal falloff); the white top-hat (slice minus opening) is the local
   contrast. The opening and the matched filter (a box about the size of a section) run
   at half resolution when their kernels are ``half_res_open_px`` and
   ``half_res_box_px`` pixels or more.
3. **Local noise.** Robust quantile statistics of the contrast (and of the matched
   filter) in blocks of ``noise_block_mm``, interpolated over the slice: the thresholds
   are multiples of the noise where the candidate is.
4. **Seeds and support.** A candidate's matched-filter peak must stand ``seed_snr`` local
   sigmas above its surroundings; it extends over connected pixels ``support_snr`` sigmas
   above, then is re-cut at ``support_fraction`` of its *own* peak, which parts
   neighbours joined by a faint bridge.
5. **Shape.** Each candidate's half-maximum core is compared with a tube section: a
   tube of radius ``r`` crossing the slice at angle ``theta`` from the normal is an
   ellipse of semi-axes ``r`` and ``r / cos(theta)``. Sections that run into each other
   (a diagonal next to its corner tube, a crescent beside its neighbour) are parted
   where a neck of the core or a valley of the contrast lies between them; fragments of
   one section (a diagonal split by a dark band) are kept or joined as one section.
6. **Score.** ``Blob.score`` in [0, 1] from size, elongation, solidity and contrast;
   blobs are sorted by it, at most ``max_candidates`` kept; every rejection is listed
   with its reason in ``SliceDetections.rejected`` (too small, too large, too
   elongated, faint next to the slice's typical section, cut by the image border).

Across slices, :func:`continuity_scores` says for every blob whether it continues in the
neighbouring slices as a straight line would (a tube is a 3D line; a vessel or a fat fold
rarely is one over three slices with a section that fits its own direction), and
:func:`rank_detections` / :func:`detect_volume` re-rank by both (``Blob.likelihood``).

Two centre methods, selectable so they can be compared:

``"centroid"``
    Background-subtracted intensity moments inside a dilated blob mask (background: the
    median of a ring around the blob). Unbiased on intact blobs (partial volume and blur
    are symmetric about the tube axis' crossing of the slice centre plane), and about five
    times less noisy than a binary centroid.
``"flip"``
    The seed paper's flipping method with an ellipse model: when a blob is damaged (a
    bubble bites into it, or it is cut short), the damaged part is found as the
    blob's deficit against its convex outline, an ellipse is fitted to the intact
    boundary, the intact intensities are mirrored through that centre onto the damaged
    pixels, and the moments of the repaired blob give the centre. Intact blobs are left
    alone, so on them ``flip`` equals ``centroid``.

Every kernel and window is clamped to ``DetectionParams.max_kernel_px`` pixels and to the
image size, so an implausible pixel spacing cannot make a giant kernel (the loaders
refuse such spacings before this stage; this is the stage's own bound).

How one slice is computed: steps 1-3 and the seeds work on whole-slice maps
(:class:`_SliceMaps`); from there every candidate is treated at once, not one by one.
The boxes of the support components are stacked into one small array (a
:class:`_Mosaic`), so that re-cutting, core moments (exact: sums of integers), the
measuring masks, the label image and background rings are a fixed number of array
operations whatever the number of candidates; intensity moments are sums over the
masks' pixel lists. Only what is rare goes through a per-candidate path: a component
that falls apart when re-cut, sections run together, fragments joined, the flip method's
repair. :func:`detect_volume` stacks the boxes of up to four slices in one mosaic (each
slice's maps, seeds, components, thresholds and rejections stay its own), which shares
the fixed cost of those calls; the whole-slice maps are not stacked, as their cost is
per pixel (measured: seven 256 x 256 Gaussian blurs 494 us one by one, 451 us as one
seven-channel call). The results are those of the per-candidate computation, and each
slice's are those it gets alone (``tests/test_detection.py`` holds them to each other).
A slice of exact zeros (the masked-out slices of a masked scan) returns at once;
scipy.ndimage is imported by the rare paths only. ``benchmarks/bench_detection.py``
prints the time per slice against git revision 4de03c4 (c3bf5da and 57bb2bd on request),
stage by stage.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from .choices import CENTRE_METHODS

# scipy.ndimage (a third of a second to import) is imported where the rare paths need it:
# sections run together, fragments joined, the flip repair.

__all__ = [
    "CENTRE_METHODS",
    "Blob",
    "DetectionParams",
    "SliceDetections",
    "continuity_scores",
    "detect_slice",
    "detect_volume",
    "rank_detections",
]


@dataclass(frozen=True)
class DetectionParams:
    """Every threshold of blob detection, with its unit and the reason for its value.

    Sizes are in mm and turned into pixels for each slice's pixel spacing; sizes tied to
    the tube are multiples of the tube radius ``r`` passed to :func:`detect_slice`.

    The fields from ``flip_level`` on were numbers written inline until issue 20; their
    values are unchanged (the same detections), and where no measurement is cited the
    reason given is the geometric one they were chosen for.

    Attributes
    ----------
    smooth_mm : float
        Gaussian sigma (mm) of the light denoising used to binarize and to score
        (centres use the raw data). 0.4 mm halves white noise at 0.5 mm pixels and
        blurs a 3 mm section's edge by less than its partial-volume rim.
    matched_fraction : float
        Half-width of the matched (detection) filter, a box on the denoised contrast, as
        a fraction of ``r``. 0.7 r keeps the box inside any section and averages about
        80 pixels at r = 3 mm, 0.5 mm pixels: 9x the single-pixel SNR, so a tube at SNR 3
        is still found.
    background_margin_mm : float
        The background opening's square is ``2 (r + margin)`` wide: wider than a section
        (minor diameter 2r at any crossing angle) plus its blur and partial-volume rim
        on both sides, so no tube section survives the opening; anything that contains
        such a square (anatomy, shading) is background.
    noise_block_mm : float
        Side of the blocks in which the local noise is measured (mm). 24 mm holds about
        20 tube areas, so one or two sections move the block's quantiles little.
    noise_quantile : float
        The local noise sigma is ``q50 - q(noise_quantile)`` of the block (0.1587 is one
        sigma below the median of a Gaussian): the lower half of the distribution is
        noise even where bright structures cover up to a third of the block.
    noise_floor_fraction : float
        Local sigma never below this fraction of the white-noise sigma expected from the
        slice's pixel-difference noise (masked regions of exact zeros have none).
    relative_floor : float
        Nor below this fraction of the slice's robust intensity scale (noise-free
        images).
    scale_quantile : float
        Quantile of the local contrast that is the slice's robust intensity scale (not
        the maximum: one hot pixel or marker must not set it). 0.999 lands inside the
        tubes when they cover a few thousand pixels.
    impulse_snr : float
        A pixel above all 8 neighbours by this many raw-noise sigmas is an impulse (a
        blurred image cannot make one; Gaussian noise does so with p < 1e-20).
    seed_snr : float
        A candidate's matched-filter peak must exceed its local median by this many
        local sigmas of that filter (white noise gives fewer than 0.01 such peaks per
        256x256 slice).
    support_snr : float
        A candidate extends over connected pixels whose contrast exceeds the local median
        by this many local sigmas ...
    support_fraction : float
        ... and this fraction of the candidate's own peak contrast, whichever is higher:
        the blob mask follows each blob's own level, not the slice's brightest.
    measure_snr : float
        The centre is measured over the candidate's support pixels at least this many
        local sigmas above the local background (and ``support_fraction`` of its peak),
        dilated by the blur rim: at low SNR a mask grown into the noise adds noise to the
        centroid and no signal (at high SNR the peak fraction decides). 4.5 sigma of the
        denoised contrast is about 2 sigma of the raw image at 0.5-0.7 mm pixels;
        measured on 10 clinical phantoms (tube SNR down to 4), mean pose translation
        error 0.0132 mm with the whole support as the mask, 0.0114 mm with this (6 sigma
        gave 0.0115 mm but let the flip method throw a crescent's centre 6 mm off).
    core_fraction : float
        The section outline used for shape is the candidate's half maximum (0.5): for a
        blurred, partial-volume section it is the section's edge in the slab centre.
    max_crossing_deg : float
        Largest angle (degrees) between a tube and the slice normal that scores fully:
        its section has semi-axes ``r`` and ``r / cos``. 55 deg covers z001's 45 deg
        diagonals with 10 deg of tilt.
    max_accept_deg : float
        Largest crossing angle accepted at all (degrees): sections more elongated than
        ``1 / cos`` of it are rejected as bands (a fat fold, a vessel along the slice).
        78 deg keeps a 45 deg diagonal under 30 deg of tilt (elongation 3.9) and the
        reach of :func:`continuity_scores` follows it.
    min_area_fraction : float
        Cores smaller than this fraction of ``pi r^2`` are rejected (noise, hot spots, a
        tube's very end). 0.2 keeps a section half bitten away or cut by the slab end.
    max_area_fraction : float
        Supports larger than this multiple of ``pi r^2`` are rejected (anatomy) unless
        split into sections; 8 holds a section crossing at 78 deg with its blur rim.
    split_fraction : float
        A core larger than this multiple of the section area for ``max_crossing_deg``,
        or longer than this multiple of its major semi-axis (or elongated with concave
        sides), is tried as sections run together ...
    neck_ratio : float
        ... and parted only where the distance transform's pass between two parts is
        below this fraction of the thinner part's maximum (a neck; along an ellipse's
        ridge the ratio is 1; two blurred sections 2r apart give about 0.75) ...
    saddle_ratio : float
        ... or where the contrast's pass between them is below this fraction of the
        dimmer part's peak (a valley between two blurred sections; within one section
        noise at SNR 5 after denoising dips by under 0.1) ...
    saddle_end_fraction : float
        ... the dimmer part's peak being the highest contrast within this fraction of the
        line at its end (the line runs from one part's maximum to the other's) ...
    split_min_area : float
        ... when the whole core holds at least this many ``pi r^2`` (two sections' cores;
        one section's half-maximum core is about 0.75 pi r^2, so a bitten section is
        never parted), every part at least ``split_min_part_area pi r^2``, and, unless
        the whole is longer than any fully scoring section, every part scores higher than the whole (a
        section cut in two by a dark band stays one).
    merge_gap_mm : float
        Two fragments whose supports come within this gap (mm) are tried as one section
        split by a dark band (each at least half ``min_area_fraction``, peaks within a
        factor of two).
    faint_fraction : float
        A candidate whose peak contrast is below this fraction of the slice's typical
        tube-like candidate (the median peak of those scoring >= 0.5, when there are at
        least 3) is rejected as faint: ghosts and ringing next to bright sections. The
        typical candidate, not the brightest pixel: a marker or a hot spot does not set
        it, and within one slice the sections differ by coil shading and partial volume
        only (0.2 keeps a section 5x dimmer than its neighbours).
    size_log_sd, elongation_log_sd : float
        Widths of the score's size term ``exp(-(ln(b/r) / sd)^2 / 2)`` and of the term for
        elongation beyond ``1 / cos(max_crossing_deg)``; 0.3 gives 0.55 at b = 0.7 r, a
        bitten section; 0.5 gives 0.56 at a 75 deg crossing.
    solidity_ref : float
        Solidity (area / convex hull area) at which the score's shape term is 1; crescents
        (about 0.6) keep half the score, they are tube sections too.
    continuity_weight : float
        Weight of cross-slice continuity in ``Blob.likelihood``:
        ``score * (1 - w + w * continuity)``.
    continuity_tolerance_mm : float
        A blob in the next slice continues this one if it lies within ``d tan(theta) +
        tolerance`` (d: slice distance, theta: ``max_accept_deg``); the straightness of
        three consecutive centres is judged on the same scale.
    max_candidates : int
        At most this many blobs per slice are returned, the most tube-like (the matcher's
        work grows with the cube of the count).
    max_components : int
        At most this many connected components per slice are examined, the strongest
        (bounds the work on textured anatomy).
    max_rejected : int
        At most this many rejections are listed per slice.
    max_kernel_px : int
        Every kernel, window and margin is clamped to this many pixels (and to the image):
        a pixel spacing of 2e-5 mm would otherwise ask for kernels of 10^5 pixels.
    flip_defect_ratio : float
        Flip screen: deepest convexity defect of the pixel outline / sqrt(area) below which
        a blob is intact. Measured on the shipped scenarios: intact sections 95% below
        0.11 (digitization and noise), bitten ones all above 0.17.
    flip_solidity : float
        Flip screen: sub-pixel outline solidity above which a blob is intact (intact
        sections: median 0.9998, 5th percentile 0.96 at SNR 8; bitten ones <= 0.96).
    flip_min_deficit : float
        Flip: a convex-hull deficit below this fraction of the hull is not damage.
    flip_min_area_px : int
        Flip: blobs smaller than this (pixels) are too small to fit an ellipse to.
    flip_skip_solidity : float
        Candidates whose half-maximum core is at least this solid are intact: the flip
        screens are not run on them (measured on the bubbles, partial, low-snr and
        clinical scenarios: every section the flip method repaired, 52 of 792, had a core
        solidity <= 0.924; 86 % of the intact ones are above that).
    flip_level : float
        Flip: the blob is binarized at this fraction of the way from its local background
        to its peak (0.5, its half maximum: for a blurred, partial-volume section the
        section's edge in the slab centre, as ``core_fraction``).
    flip_min_outline_px : int
        Flip: at least this many intact outline pixels to fit the ellipse to (an ellipse
        has 5 parameters; one more so that a fit is not exact on noise).
    flip_max_axis_factor : float
        Flip: a fitted ellipse whose full major axis exceeds this multiple of
        ``sqrt(hull area)`` (pixels) is not the section (an intact outline nearly
        straight gives a huge ellipse; a disc gives 1.13): the blob is left alone.
    flip_rim_px : float
        Flip: the fitted ellipse is grown by this many pixels (its blur and
        partial-volume rim) to bound the damaged zone and the repaired measuring mask.
    flip_near_deficit_px : int
        Flip: boundary pixels within this many pixels (dilation steps) of the deficit are
        not part of the intact outline (the bite's own edge).
    flip_zone_px : int
        Flip: the damaged zone is the deficit grown by this many pixels (a bite reaches
        past the chord that closes the convex hull), inside the grown ellipse.
    flip_iterations : int
        Flip: at most this many mirror-and-measure rounds (the mirror centre moves to the
        new centre each round; measured: 2-3 rounds converge).
    flip_tolerance_px : float
        Flip: the rounds stop when the centre moves less than this (pixels, each axis).
    ring_mm : float
        Width (mm) of the ring around each candidate in which its local background is
        measured (the ring's median), and half the margin of its measuring patch. 2.5 mm:
        past the blur and partial-volume rim of a section (about 1 mm), near enough that
        the background is the one under the section (shading varies over tens of mm).
    ring_min_px : int
        The ring is at least this many pixels wide (coarse pixels: the rim alone would
        fill a narrower ring).
    ring_min_samples : int
        A ring of fewer pixels (a candidate boxed in by its neighbours) gives no local
        background: the slice's median is used.
    measure_rim_fraction : float
        The measuring mask is the candidate's measuring pixels dilated by this fraction of
        the ring width (at least one pixel): 0.5 x 2.5 mm catches the blurred,
        partial-volume rim of the section, never a neighbour's pixels.
    half_res_open_px, half_res_box_px : int
        The background opening and the matched filter run at half resolution when their
        full-resolution kernels are at least this many pixels (square side, box side):
        four times less work, the same maps to within the noise (the background is
        smooth by construction, the matched filter averages anyway); smaller kernels
        would lose the box's centre pixel at half resolution.
    half_res_min_size_px : int
        ... and the image is at least this many pixels on its shorter side (the blocks
        of the noise maps still hold enough samples).
    peanut_elongation : float
        A core less solid than ``solidity_ref`` and more elongated than this (axis
        ratio) is tried as sections run together (a peanut). 1.3 is the elongation of a
        section crossing at 40 deg: a less elongated concave core is a bitten section.
    split_peak_spacing : float
        Watershed markers (maxima of the core's distance transform and of the contrast)
        are at least this fraction of ``r`` apart (Chebyshev, pixels): two sections'
        centres lie at least 2r apart, the ridge of one elongated section gives maxima
        closer than that, which are one section.
    split_core_depth : float
        Distance-transform maxima of the core at least this many ``r`` deep (mm) mark
        sections (a section's core is about 0.85 r deep; noise on its outline makes
        shallow maxima).
    split_bright_fraction : float
        Contrast maxima above this fraction of the core's peak mark sections the core
        misses (a dim crescent beside a bright section, below the core's half maximum).
    split_long_factor : float
        A whole longer than this multiple of ``1 / cos(max_crossing_deg)`` times its minor
        axis is longer than any fully scoring section (10 % above, for noise on the
        axes): its parts need not score higher than it to be parted.
    split_min_part_area : float
        Every part of a core parted by a neck only holds at least this many ``pi r^2``
        (a section's half-maximum core is about 0.75 pi r^2; a bitten section's lobes
        are smaller); parts parted by a valley need only ``min_area_fraction``.
    fragment_min_fraction : float
        A fragment tried for joining holds at least this fraction of the smallest
        accepted core (``min_area_fraction pi r^2``): two halves of the smallest section
        are joined, noise specks are not.
    fragment_max_area : float
        ... and at most this many ``pi r^2`` (smaller than a whole section's core,
        about 0.75 pi r^2 at half maximum).
    merge_peak_ratio : float
        Two fragments are joined only when their peaks are within this factor (halves of
        one section, partial volume aside, are about as bright).
    union_axis_factor : float
        Joined fragments must fit a section: minor semi-axis at most this multiple of
        ``r``, major at most this multiple of ``r / cos(max_crossing_deg)`` (30 % for the
        blur rim and the gap between the fragments).
    continuity_elongation_log_sd : float
        Width of the continuity link's elongation term ``exp(-(ln(e / e_expected) /
        sd)^2 / 2)``: 0.25 keeps 0.6 for a section 25 % more elongated than the step to
        its partner says (noise on the axes of a section at SNR 5).
    continuity_area_log_sd : float
        Width of the continuity link's size term (same form, areas): 0.5 keeps 0.6 for a
        partner of 1.65 times the area (partial volume at the tube ends, crescents).
    faint_min_score : float
        The slice's typical tube-like candidate (``faint_fraction``) is the median peak
        of the candidates scoring at least this ...
    faint_min_typical : int
        ... when there are at least this many of them (fewer say nothing typical).
    """

    smooth_mm: float = 0.4
    matched_fraction: float = 0.7
    background_margin_mm: float = 1.5
    noise_block_mm: float = 24.0
    noise_quantile: float = 0.1587
    noise_floor_fraction: float = 1.0
    relative_floor: float = 1e-3
    scale_quantile: float = 0.999
    impulse_snr: float = 10.0
    seed_snr: float = 6.0
    support_snr: float = 2.5
    support_fraction: float = 0.15
    measure_snr: float = 4.5
    core_fraction: float = 0.5
    max_crossing_deg: float = 55.0
    max_accept_deg: float = 78.0
    min_area_fraction: float = 0.2
    max_area_fraction: float = 8.0
    split_fraction: float = 1.3
    neck_ratio: float = 0.85
    saddle_ratio: float = 0.8
    saddle_end_fraction: float = 0.2
    split_min_area: float = 1.25
    merge_gap_mm: float = 2.5
    faint_fraction: float = 0.2
    size_log_sd: float = 0.3
    elongation_log_sd: float = 0.5
    solidity_ref: float = 0.9
    continuity_weight: float = 0.5
    continuity_tolerance_mm: float = 1.5
    max_candidates: int = 24
    max_components: int = 256
    max_rejected: int = 64
    max_kernel_px: int = 64
    flip_defect_ratio: float = 0.10
    flip_solidity: float = 0.985
    flip_min_deficit: float = 0.04
    flip_min_area_px: int = 12
    flip_skip_solidity: float = 0.96
    flip_level: float = 0.5
    flip_min_outline_px: int = 6
    flip_max_axis_factor: float = 3.0
    flip_rim_px: float = 2.0
    flip_near_deficit_px: int = 2
    flip_zone_px: int = 3
    flip_iterations: int = 4
    flip_tolerance_px: float = 1e-3
    ring_mm: float = 2.5
    ring_min_px: int = 2
    ring_min_samples: int = 8
    measure_rim_fraction: float = 0.5
    half_res_open_px: int = 9
    half_res_box_px: int = 5
    half_res_min_size_px: int = 64
    peanut_elongation: float = 1.3
    split_peak_spacing: float = 0.8
    split_core_depth: float = 0.5
    split_bright_fraction: float = 0.3
    split_long_factor: float = 1.1
    split_min_part_area: float = 0.4
    fragment_min_fraction: float = 0.5
    fragment_max_area: float = 0.8
    merge_peak_ratio: float = 2.0
    union_axis_factor: float = 1.3
    continuity_elongation_log_sd: float = 0.25
    continuity_area_log_sd: float = 0.5
    faint_min_score: float = 0.5
    faint_min_typical: int = 3

    def __post_init__(self) -> None:
        for f in self.__dataclass_fields__:
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"DetectionParams.{f} must be a finite number >= 0, got {v!r}")
        if not 0 < self.max_crossing_deg <= self.max_accept_deg < 85:
            raise ValueError("DetectionParams: need 0 < max_crossing_deg <= max_accept_deg < 85, got "
                             f"{self.max_crossing_deg} and {self.max_accept_deg}")
        if not 0 < self.noise_quantile < 0.5 or not 0.5 < self.scale_quantile < 1:
            raise ValueError("DetectionParams.noise_quantile must be in (0, 0.5) and scale_quantile in (0.5, 1)")
        if not 0 < self.support_fraction < self.core_fraction < 1:
            raise ValueError("DetectionParams: need 0 < support_fraction < core_fraction < 1")
        for f in ("max_candidates", "max_components", "max_kernel_px", "flip_iterations", "ring_min_px",
                  "half_res_open_px", "half_res_box_px", "half_res_min_size_px"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"DetectionParams.{f} must be >= 1")
        for f in ("size_log_sd", "elongation_log_sd", "continuity_elongation_log_sd", "continuity_area_log_sd",
                  "split_peak_spacing", "merge_peak_ratio"):
            if not getattr(self, f) > 0:
                raise ValueError(f"DetectionParams.{f} must be > 0")

    @property
    def max_elongation(self) -> float:
        """Largest section axis ratio that scores fully, ``1 / cos(max_crossing_deg)``."""
        return 1.0 / math.cos(math.radians(self.max_crossing_deg))

    @property
    def max_accept_elongation(self) -> float:
        """Largest section axis ratio accepted, ``1 / cos(max_accept_deg)``."""
        return 1.0 / math.cos(math.radians(self.max_accept_deg))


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
        Area of the blob's measuring pixels before dilation (see
        ``DetectionParams.measure_snr``), mm^2.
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
    score : float
        How much this blob looks like a tube section in its own slice, 0..1: size and
        elongation of its half-maximum core against the tube radius, solidity, contrast
        over the local noise (see :class:`DetectionParams`).
    continuity : float
        Cross-slice continuity, 0..1 (:func:`continuity_scores`); NaN until computed.
    snr : float
        Matched-filter peak over the local noise of that filter, in sigmas.
    core_axes_mm : (2,) ndarray
        Semi-axes (major, minor) of the half-maximum core, mm (from its binary moments).
    solidity : float
        Core area over its convex hull's area.
    split : bool
        Parted from a neighbouring section it ran into: its centre is less certain on the
        side of the cut.
    merged : bool
        Joined from fragments of one section split by a dark band.
    likelihood : float
        The ranking key: ``score`` from :func:`detect_slice`; ``score * (1 - w + w *
        continuity)`` after :func:`rank_detections` (``w``:
        ``DetectionParams.continuity_weight``).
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
    score: float = 1.0
    continuity: float = float("nan")
    snr: float = float("inf")
    core_axes_mm: np.ndarray | None = None
    solidity: float = 1.0
    split: bool = False
    merged: bool = False
    likelihood: float = 1.0



@dataclass(frozen=True)
class SliceDetections:
    """All candidates of one slice and the statistics that chose them.

    Attributes
    ----------
    blobs : list of Blob
        Candidates, most tube-like first (``score``, or ``likelihood`` once ranked across
        slices).
    background : float
        Median intensity of the slice (a robust global level, for reports).
    noise_sigma : float
        Raw image noise sigma from pixel differences (robust to smooth structure).
    threshold_low, threshold_high : float
        Median over the slice of the local support and seed levels, in contrast above the
        local background (intensity units of the denoised and matched-filtered slices).
    rejected : list of (centre_rc, reason)
        Candidates seen and not kept, with why.
    scale : float
        Robust intensity scale of the slice's local contrast (``scale_quantile``).
    n_impulses : int
        Hot pixels replaced before detection.
    params : DetectionParams or None
        The parameters used.
    """

    blobs: list[Blob]
    background: float
    noise_sigma: float
    threshold_low: float
    threshold_high: float
    rejected: list[tuple[np.ndarray, str]] = field(default_factory=list)  # (centre_rc, reason)
    scale: float = float("nan")
    n_impulses: int = 0
    params: DetectionParams | None = None


# ============================================================================ statistics
#: Pixels sampled (a regular grid) for a slice's global statistics: its median, its
#: pixel-difference noise and its intensity scale. About 64 x 64 samples fix a median and
#: a 0.999 quantile well, at a fraction of the cost of the whole slice.
_GLOBAL_SAMPLES = 4096
#: At most about this many samples per block of the local noise maps: a block's 0.16
#: quantile is then known to a few percent.
_BLOCK_SAMPLES = 256
#: Blocks of the local noise maps are at least this many pixels wide.
_MIN_BLOCK_PX = 16
#: Share of sampled pixels sitting exactly on the median above which a slice counts as
#: masked (exact zeros outside a mask): pairs of such pixels carry no noise.
_MASKED_SHARE = 0.2
#: Fewer pixel-difference pairs than this give no noise estimate (sigma 0).
_MIN_NOISE_PAIRS = 16


def _subsample(image: np.ndarray, n: int = _GLOBAL_SAMPLES) -> np.ndarray:
    step = max(1, int(np.sqrt(image.size / n)))
    return image[::step, ::step]


def _robust_background(image: np.ndarray) -> tuple[float, float]:
    """Background level (median) and raw noise sigma of one slice.

    The noise comes from differences of horizontal neighbours (white noise survives
    differencing, smooth structure and anatomy mostly do not): ``1.4826 MAD / sqrt 2``.
    Pairs that both sit on a masked level (many exact repeats of the median value) are
    left out, so a masked image does not give a zero noise.
    """
    step = max(1, int(np.sqrt(image.size / _GLOBAL_SAMPLES)))
    a, b = image[::step, 0:-1:step], image[::step, 1::step]
    bg = _median(a.ravel())
    d = b - a
    masked = a == bg
    if np.count_nonzero(masked) > _MASKED_SHARE * masked.size:
        d = d[~(masked & (b == bg))]
    else:
        d = d.ravel()
    if d.size < _MIN_NOISE_PAIRS:
        return bg, 0.0
    return bg, 1.4826 * _median(np.abs(d - _median(d))) / np.sqrt(2.0)


@lru_cache(maxsize=16)
def _block_samples(shape: tuple[int, int], block: int) -> tuple[np.ndarray, int, int]:
    """Flat indices ``(nr * nc, n)`` of the samples of each noise block of a slice of
    ``shape`` (a regular grid, at most about ``_BLOCK_SAMPLES`` per block of ``block``
    pixels, row by row within the block), and the block grid's shape ``(nr, nc)``."""
    rows, cols = shape
    nr, nc = max(1, rows // block), max(1, cols // block)
    step = max(1, int(np.ceil(np.sqrt((rows // nr) * (cols // nc) / _BLOCK_SAMPLES))))
    r, c = np.arange(0, rows, step), np.arange(0, cols, step)
    br, bc = len(r) // nr, len(c) // nc
    index = (r[: nr * br].reshape(nr, 1, br, 1) * cols + c[: nc * bc].reshape(1, nc, 1, bc)).reshape(nr * nc, br * bc)
    index.flags.writeable = False
    return index, nr, nc


def _block_stats(maps, block: int, quantile: float, floors, ks):
    """Local median and noise sigma (``q50 - q(quantile)``, at least the map's floor) of
    each map in blocks of about ``block`` pixels. One ``(median grid, sigma grid,
    threshold grid, level)`` per map (float32 grids): the threshold ``median + k sigma``
    and its median over the blocks (the slice's typical level). All maps share one
    partition call."""
    index, nr, nc = _block_samples(maps[0].shape, block)
    tiles = np.empty((len(maps) * nr * nc, index.shape[1]), maps[0].dtype)
    for i, a in enumerate(maps):
        a.ravel().take(index, out=tiles[i * nr * nc : (i + 1) * nr * nc])
    n = tiles.shape[1]
    kq, km = int(quantile * (n - 1)), (n - 1) // 2
    tiles.partition((kq, km), axis=1)
    part = tiles
    out = []
    for i, (floor, k) in enumerate(zip(floors, ks)):
        rows_i = slice(i * nr * nc, (i + 1) * nr * nc)
        med = part[rows_i, km].reshape(nr, nc).astype(np.float32)
        sig = np.maximum(part[rows_i, km] - part[rows_i, kq], floor).reshape(nr, nc).astype(np.float32)
        thr = med + np.float32(k) * sig
        out.append((med, sig, thr, _median(thr.ravel())))
    return out


def _upsample(grid: np.ndarray, shape: tuple[int, int], out: np.ndarray | None = None) -> np.ndarray:
    """A block grid bilinearly interpolated to the slice's ``shape`` (``cv2.resize``),
    written into ``out`` when given."""
    import cv2

    if grid.size == 1:
        out = np.empty(shape, grid.dtype) if out is None else out
        out.fill(grid.flat[0])
        return out
    return cv2.resize(grid, shape[::-1], dst=out, interpolation=cv2.INTER_LINEAR)


def _grid_at(grids: np.ndarray, shape, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Bilinear values of block grids (``(n_maps, gr, gc)``, float64) at pixel positions
    ``(y, x)`` (row, col) of a slice of ``shape``, as ``cv2.resize`` would give:
    ``(n_maps, n_points)``. (The same float64 operations as the per-axis formula
    ``(v + 0.5) gr / rows - 0.5``, clipped to the grid, in fewer numpy calls.)"""
    gr, gc = grids.shape[-2:]
    last, dims, size = _grid_consts(gr, gc, shape[0], shape[1])
    v = np.array([y, x], float).reshape(2, -1)
    v += 0.5
    v *= dims
    v /= size
    v -= 0.5
    np.minimum(np.maximum(v, 0.0, out=v), last, out=v)  # (np.clip's overhead is several times this)
    i0 = v.astype(np.intp)
    f = v - i0
    i1 = np.minimum(i0 + 1, last.astype(np.intp))
    flat = grids.reshape(len(grids), gr * gc)
    r0, r1 = i0[0] * gc, i1[0] * gc
    fy, fx = f
    gx = 1 - fx
    return (1 - fy) * (gx * flat[:, r0 + i0[1]] + fx * flat[:, r0 + i1[1]]) + fy * (
        gx * flat[:, r1 + i0[1]] + fx * flat[:, r1 + i1[1]])


@lru_cache(maxsize=16)
def _grid_consts(gr: int, gc: int, rows: int, cols: int):
    """The constants of :func:`_grid_at` for a ``(gr, gc)`` grid over ``(rows, cols)``
    pixels: the last grid index, the grid's and the slice's size, ``(2, 1)`` float64
    columns (read only)."""
    out = (np.array([[gr - 1], [gc - 1]], float), np.array([[gr], [gc]], float), np.array([[rows], [cols]], float))
    for a in out:
        a.flags.writeable = False
    return out


def _box_centres(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (row, col), pixels, of ``(n, 4)`` boxes ``(r0, r1, c0, c1)`` (end exclusive)."""
    return (boxes[:, 0] + boxes[:, 1] - 1) / 2, (boxes[:, 2] + boxes[:, 3] - 1) / 2


# ============================================================================ filters
def _clamp_px(value: float, hi: int, lo: float = 0.0) -> float:
    return float(min(max(value, lo), hi))


def _gaussian(img: np.ndarray, sigma_r: float, sigma_c: float, max_px: int = 64) -> np.ndarray:
    """Gaussian smoothing (sigmas in pixels, edge pixels repeated); OpenCV for speed.
    Kernels are at most ``2 max_px + 1`` pixels wide (sigmas clamped accordingly)."""
    import cv2

    sigma_r, sigma_c = _clamp_px(sigma_r, max_px / 4, 1e-3), _clamp_px(sigma_c, max_px / 4, 1e-3)
    kr = 2 * int(np.ceil(4 * sigma_r)) + 1
    kc = 2 * int(np.ceil(4 * sigma_c)) + 1
    return cv2.GaussianBlur(img, (kc, kr), sigmaX=sigma_c, sigmaY=sigma_r, borderType=cv2.BORDER_REPLICATE)


def _filter_gain(sigma_r: float, sigma_c: float, box: tuple[int, int] = (1, 1), max_px: int = 64) -> float:
    """Factor by which :func:`_gaussian` (then a normalized ``box``, pixels) scales white
    noise's sigma: the norm of the combined kernel (exact)."""
    import cv2

    g = 1.0
    for s, k in zip((sigma_r, sigma_c), box):
        s = _clamp_px(s, max_px / 4, 1e-3)
        w = cv2.getGaussianKernel(2 * int(np.ceil(4 * s)) + 1, s).ravel()
        w = np.convolve(w, np.full(int(k), 1.0 / int(k)))
        g *= float(np.sqrt((w**2).sum()))
    return g


def _dilate(mask: np.ndarray, ar: int, ac: int) -> np.ndarray:
    """Binary dilation by an elliptical element of semi-axes (ar, ac) pixels (OpenCV: fast)."""
    import cv2

    m = mask.view(np.uint8) if mask.flags.c_contiguous else mask.astype(np.uint8)
    return cv2.dilate(m, _ellipse_kernel(ar, ac), borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)


@lru_cache(maxsize=64)
def _ellipse_struct(ar: int, ac: int) -> np.ndarray:
    y, x = np.ogrid[-ar : ar + 1, -ac : ac + 1]
    return (y / max(ar, 1e-9)) ** 2 + (x / max(ac, 1e-9)) ** 2 <= 1.0 + 1e-9


@lru_cache(maxsize=64)
def _ellipse_kernel(ar: int, ac: int) -> np.ndarray:
    return _ellipse_struct(ar, ac).astype(np.uint8)


_NEIGHBOURS_8 = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _remove_impulses(img: np.ndarray, img32: np.ndarray, sigma: float, k: float):
    """Replace pixels brighter than all 8 neighbours by ``k sigma`` with the brightest
    neighbour, in both the float64 image and its float32 copy. Returns the two images
    (copies only when something changed) and the count.

    A pixel above all its neighbours by ``k sigma`` is above its left and right ones by as
    much (float32 subtraction is monotonic), so that test on two shifted views finds the
    few candidates and the 8-neighbour test runs on them only. A border pixel never
    qualifies (its neighbours, the edge repeated, include itself)."""
    if sigma <= 0:
        return img, img32, 0
    thr = np.float32(k * sigma)  # what ``float32 array > python float`` compares against
    inner = img32[1:-1]
    d = np.subtract(inner[:, 1:], inner[:, :-1])  # np.diff: d[:, x] = img[x + 1] - img[x]; -d is img[x] - img[x + 1], exactly
    cand = np.flatnonzero((d[:, :-1] > thr) & (d[:, 1:] < -thr))
    if cand.size == 0:
        return img, img32, 0
    y, x = np.divmod(cand, img32.shape[1] - 2)
    y, x = y + 1, x + 1
    nb = np.max([img32[y + dy, x + dx] for dy, dx in _NEIGHBOURS_8], axis=0)
    hot = img32[y, x] - nb > thr
    n = int(np.count_nonzero(hot))
    if n == 0:
        return img, img32, 0
    y, x, nb = y[hot], x[hot], nb[hot]
    img, img32 = img.copy(), img32.copy()
    img[y, x] = nb
    img32[y, x] = nb
    return img, img32, n


# ============================================================================ one slice: maps
@dataclass(frozen=True)
class _Geometry:
    """Pixel sizes of one slice's kernels, windows and areas, derived from the parameters
    (all clamped to ``DetectionParams.max_kernel_px`` and to the image)."""

    sr: float  # pixel spacing (row, col), mm
    sc: float
    r: float  # tube radius, mm
    smooth_px: tuple[float, float]  # Gaussian sigma (row, col), pixels
    box_px: tuple[int, int]  # matched-filter box, full resolution
    open_px: tuple[int, int]  # background opening square, full resolution
    block_px: int  # noise block side
    ring_px: tuple[int, int]  # background ring width (a patch's margin: twice it)
    rim_px: tuple[int, int]  # dilation of the measuring pixels
    reach_px: tuple[int, int]  # rim + ring: how far a candidate's measurement reaches beyond its box
    section_area: float  # pi r^2, mm^2
    max_section_area: float  # pi r^2 / cos(max_crossing_deg), mm^2
    max_elongation: float  # DetectionParams.max_elongation
    max_accept_elongation: float  # DetectionParams.max_accept_elongation
    max_support_px: float  # supports above this many pixels are anatomy
    half: bool  # background opening and matched filter at half resolution
    work_open_px: tuple[int, int]  # the opening square at the working resolution
    work_box_px: tuple[int, int]  # the matched box at the working resolution
    gain_smooth: float  # white-noise gain of the smoothing
    gain_matched: float  # ... and of smoothing + matched box (approximate at half resolution)


@lru_cache(maxsize=32)
def _geometry(shape: tuple[int, int], spacing: tuple[float, float], r: float, p: DetectionParams) -> _Geometry:
    """The kernels of one slice's shape, pixel spacing (mm) and tube radius (mm); cached,
    so the slices of a volume derive them once."""
    sr, sc = spacing
    kmax = int(p.max_kernel_px)
    half_open = r + p.background_margin_mm  # half-width of the opening square, mm
    open_px = (2 * int(_clamp_px(np.ceil(half_open / sr), min(kmax, shape[0] // 2), 1)) + 1,
               2 * int(_clamp_px(np.ceil(half_open / sc), min(kmax, shape[1] // 2), 1)) + 1)
    box_px = (2 * int(_clamp_px(round(p.matched_fraction * r / sr), kmax // 2, 0)) + 1,
              2 * int(_clamp_px(round(p.matched_fraction * r / sc), kmax // 2, 0)) + 1)
    ring_px = (int(_clamp_px(np.ceil(p.ring_mm / sr), kmax, p.ring_min_px)),
               int(_clamp_px(np.ceil(p.ring_mm / sc), kmax, p.ring_min_px)))
    rim_px = (max(1, int(ring_px[0] * p.measure_rim_fraction)), max(1, int(ring_px[1] * p.measure_rim_fraction)))
    half = (min(open_px) >= p.half_res_open_px and min(box_px) >= p.half_res_box_px
            and min(shape) >= p.half_res_min_size_px)
    if half:
        work_open = (open_px[0] // 2 | 1, open_px[1] // 2 | 1)
        work_box = (box_px[0] // 2 | 1, box_px[1] // 2 | 1)
        box_full = (2 * work_box[0], 2 * work_box[1])
    else:
        work_open, work_box, box_full = open_px, box_px, box_px
    smooth_px = (p.smooth_mm / sr, p.smooth_mm / sc)
    section = np.pi * r * r
    return _Geometry(
        sr, sc, r, smooth_px, box_px, open_px,
        int(_clamp_px(round(p.noise_block_mm / min(sr, sc)), max(shape), _MIN_BLOCK_PX)),
        ring_px, rim_px, (rim_px[0] + ring_px[0], rim_px[1] + ring_px[1]), section, section * p.max_elongation,
        p.max_elongation, p.max_accept_elongation,
        p.max_area_fraction * section / (sr * sc),
        half, work_open, work_box,
        _filter_gain(*smooth_px, max_px=kmax), _filter_gain(*smooth_px, box_full, kmax),
    )


@dataclass(frozen=True, eq=False)
class _SliceMaps:
    """One slice's full-size maps and statistics, pixel (row, col) of that slice."""

    image: np.ndarray  # the slice, impulses replaced (float32 or float64): centres
    smooth: np.ndarray  # lightly denoised, float32: peaks and the flip screens
    contrast: np.ndarray  # smooth minus the local background (white top-hat), float32
    matched: np.ndarray  # matched filter of the contrast, float32
    background: float  # the slice's median
    noise_sigma: float  # raw noise sigma (pixel differences)
    scale: float  # robust intensity scale of the contrast
    n_impulses: int
    support: np.ndarray | None = None  # float32: 1 where the contrast is above the local support level
    seeds: np.ndarray | None = None  # flat indices of the seeds, row-major
    grids: np.ndarray | None = None  # (4, gr, gc) float64: median, sigma of contrast; of matched
    level_support: float = np.inf  # medians over the slice of the support and seed levels
    level_seed: float = np.inf


def _contrast_and_matched(smooth32: np.ndarray, g: _Geometry) -> tuple[np.ndarray, np.ndarray]:
    """White top-hat of the denoised slice (minus a grey opening by a square wider than any
    section) and its matched filter (a box about a section's size), float32. At half
    resolution when ``g.half``: four times less work, the same maps (the background is
    smooth by construction and the matched filter averages anyway)."""
    import cv2

    square = _rect_kernel(g.work_open_px)
    if not g.half:
        back = cv2.morphologyEx(smooth32, cv2.MORPH_OPEN, square, borderType=cv2.BORDER_REPLICATE)
        contrast = np.subtract(smooth32, back, out=back)
        return contrast, cv2.blur(contrast, g.box_px[::-1], borderType=cv2.BORDER_REPLICATE)
    rows, cols = smooth32.shape
    small = cv2.resize(smooth32, (cols // 2, rows // 2), interpolation=cv2.INTER_AREA)
    back = cv2.morphologyEx(small, cv2.MORPH_OPEN, square, borderType=cv2.BORDER_REPLICATE)
    m_small = cv2.blur(small - back, g.work_box_px[::-1], borderType=cv2.BORDER_REPLICATE)
    up = cv2.resize(back, (cols, rows), interpolation=cv2.INTER_LINEAR)
    return np.subtract(smooth32, up, out=up), cv2.resize(m_small, (cols, rows), interpolation=cv2.INTER_LINEAR)


@lru_cache(maxsize=16)
def _rect_kernel(size_rc: tuple[int, int]) -> np.ndarray:
    import cv2

    return cv2.getStructuringElement(cv2.MORPH_RECT, size_rc[::-1])


def _slice_maps(img: np.ndarray, g: _Geometry, p: DetectionParams) -> _SliceMaps:
    """Impulses, local background, matched filter, intensity scale and local noise of one
    slice (steps 1-3 of the module docstring). Without a positive scale (a blank slice)
    the maps stop there (``support`` None)."""
    bg, sigma = _robust_background(img)
    if _all_zero(img, bg, sigma):
        # A slice of exact zeros (masked out): every map is zero, so is the scale.
        return _SliceMaps(img, img, img, img, bg, sigma, 0.0, 0)
    img, img32, n_imp = _remove_impulses(img, img.astype(np.float32, copy=False), sigma, p.impulse_snr)
    smooth32 = _gaussian(img32, *g.smooth_px, p.max_kernel_px)
    contrast, matched = _contrast_and_matched(smooth32, g)
    scale = _scale(contrast, p.scale_quantile)
    if not scale > 0:
        return _SliceMaps(img, smooth32, contrast, matched, bg, sigma, scale, n_imp)
    # Local noise of both maps, with floors from the raw noise and the intensity scale.
    floor = p.relative_floor * scale
    floor_c = max(p.noise_floor_fraction * sigma * g.gain_smooth, floor)
    floor_m = max(p.noise_floor_fraction * sigma * g.gain_matched, floor * g.gain_matched / g.gain_smooth)
    (med_c, sig_c, thr_c, lvl_c), (med_m, sig_m, thr_m, lvl_m) = _block_stats(
        (contrast, matched), g.block_px, p.noise_quantile, (floor_c, floor_m), (p.support_snr, p.seed_snr))
    grids = np.array([med_c, sig_c, med_m, sig_m], np.float64)
    support, seeds = _support_and_seeds(contrast, matched, thr_c, thr_m)
    return _SliceMaps(img, smooth32, contrast, matched, bg, sigma, scale, n_imp, support, seeds, grids, lvl_c, lvl_m)


def _scale(contrast: np.ndarray, quantile: float) -> float:
    """The slice's robust intensity scale: the ``quantile`` order statistic (index
    ``int(quantile (n - 1))``, no interpolation) of the subsampled contrast.

    ``np.partition`` at that index (near the top) takes ten times as long when a block of
    the samples ties below it: a masked slice's thousands of exact zeros (230 against 18
    us for 4096 float32 samples on CoverTemplateMasked's frame slices; the half-resolution
    background leaves small negative contrasts beside them). When a quarter or more of the
    samples are zeros the same order statistic is taken from the negated samples (where
    the partition is quick; it is the slow one when values tie at the top, a saturated
    slice, which the direct partition handles): the same value either way, exactly."""
    sub = _subsample(contrast).ravel()
    k = int(quantile * (sub.size - 1))
    if 4 * np.count_nonzero(sub == 0) <= sub.size:
        return float(np.partition(sub, k)[k])
    j = sub.size - 1 - k
    return float(-np.partition(np.negative(sub), j)[j])


def _all_zero(img: np.ndarray, bg: float, sigma: float) -> bool:
    """The slice holds exact zeros only (a masked-out slice of a masked volume). Its
    median and noise are zero then, so the full test runs on such slices only."""
    return sigma == 0 and bg == 0 and not img.any()


def _support_and_seeds(contrast: np.ndarray, matched: np.ndarray, thr_c: np.ndarray, thr_m: np.ndarray):
    """The support (contrast above its local level, as float32 1/0: the canvas on which
    the components are marked) and the seeds (flat indices): local maxima of the matched
    filter above its local seed level inside the support (its halo around a bright
    section must not seed the noise specks of the section's rim). One full-size buffer
    serves every step."""
    import cv2

    buf = _upsample(thr_c, contrast.shape)
    support = contrast > buf
    seeds = matched > _upsample(thr_m, contrast.shape, buf)
    seeds &= matched >= cv2.dilate(matched, _RECT3, dst=buf)
    seeds &= support
    np.copyto(buf, support)
    return buf, np.flatnonzero(seeds)


# ============================================================================ one slice: components
#: Rows of ``_SliceMaps.grids``.
_MED_C, _SIG_C, _MED_M, _SIG_M = range(4)


@dataclass(frozen=True, eq=False)
class _Components:
    """The support components reached from the seeds, strongest seed first."""

    canvas: np.ndarray  # float32: 0 off the support, 1 support not reached, -id on component id
    ids: np.ndarray  # (n,) component ids, 1..n
    boxes: np.ndarray  # (n, 4) bounding boxes (r0, r1, c0, c1), end exclusive
    local: np.ndarray  # (4, n) the grids (median, sigma of contrast; of matched) at each box centre

    def slices(self, i: int) -> tuple[slice, slice]:
        r0, r1, c0, c1 = self.boxes[i]
        return slice(int(r0), int(r1)), slice(int(c0), int(c1))


def _components(maps: _SliceMaps, p: DetectionParams, rejected: list) -> _Components:
    """The support component of each seed (step 4), strongest seed first (z of the matched
    filter over its local noise); components beyond ``max_components`` are listed in
    ``rejected``. Marks the components on ``maps.support`` (its canvas, in place)."""
    import cv2

    canvas = maps.support  # 1 = support, marked here with -id = component id
    sy, sx = np.divmod(maps.seeds, maps.matched.shape[1])
    at_m, at_s = _grid_at(maps.grids[_MED_M:], maps.matched.shape, sy, sx)
    order = np.argsort(-((maps.matched[sy, sx] - at_m) / at_s), kind="stable")
    boxes = []
    # floodFill's own mask, allocated once per slice (cv2 would allocate one per call):
    # it marks what each fill took, which no later fill could reach anyway.
    fill_mask = np.zeros((canvas.shape[0] + 2, canvas.shape[1] + 2), np.uint8)
    for y, x in zip(sy[order].tolist(), sx[order].tolist()):
        if canvas[y, x] != 1.0:
            continue  # already part of a stronger seed's component
        if len(boxes) >= p.max_components:
            if len(rejected) < p.max_rejected:
                rejected.append((np.array([y, x], float), f"beyond the {p.max_components} strongest components"))
            continue
        _, _, _, (x0, y0, w, h) = cv2.floodFill(canvas, fill_mask, (x, y), -float(len(boxes) + 1), 0, 0, 8)
        boxes.append((y0, y0 + h, x0, x0 + w))
    boxes = np.array(boxes, np.intp).reshape(-1, 4)
    local = _grid_at(maps.grids, maps.matched.shape, *_box_centres(boxes))
    return _Components(canvas, np.arange(1, len(boxes) + 1), boxes, local)


_RECT3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True, eq=False)
class _Mosaic:
    """Boxes of one or more slices stacked one under the other in a small array (box ``i``
    at rows ``top[i] .. top[i] + h[i]``, columns ``0 .. w[i]``), ``gap`` rows apart, so
    that one array operation treats every candidate at once. Neighbourhood operations
    reach no further than ``gap`` rows, so boxes do not see each other; per-box reductions
    are ``ufunc.reduceat`` over the rows of each box. Box ``i`` lies in slice ``src[i]``
    (an index into the list of slices :meth:`gather` reads; 0 for a single slice)."""

    boxes: np.ndarray  # (n, 4) r0, r1, c0, c1 in its slice (end exclusive)
    spans: list  # (top, bottom, width) of each box in the mosaic, Python ints
    owner: np.ndarray  # (rows,) box index of each mosaic row, -1 in the gaps
    bounds: np.ndarray  # (2n,) row bounds of the boxes and gaps, for ufunc.reduceat
    local_rows: np.ndarray  # (rows,) row within its box (float64; meaningless in the gaps)
    row_box: np.ndarray  # (rows,) box index of each row, 0 in the gaps (to spread per-box values)
    shape: tuple[int, int]
    copies: list  # (mosaic rows, mosaic cols, slice rows, slice cols, slice) of each box

    @classmethod
    def of(cls, boxes: np.ndarray, gap: int, src=None) -> _Mosaic:
        boxes = np.asarray(boxes, np.intp).reshape(-1, 4)
        src = [0] * len(boxes) if src is None else src
        spans, copies, who, reps, t = [], [], [], [], 0
        for i, ((r0, r1, c0, c1), k) in enumerate(zip(boxes.tolist(), src)):
            spans.append((t, t + r1 - r0, c1 - c0))
            copies.append((slice(t, t + r1 - r0), slice(0, c1 - c0), slice(r0, r1), slice(c0, c1), k))
            who += (i, -1)
            reps += (r1 - r0, gap)  # a gap after the last box too: reduceat needs a row past it
            t += r1 - r0 + gap
        owner = np.array(who).repeat(reps)
        box = np.maximum(owner, 0)
        bounds = np.array([v for sp in spans for v in sp[:2]])
        local = (np.arange(t) - bounds[0::2][box]).astype(np.float64)  # (meaningless in the gaps)
        return cls(boxes, spans, owner, bounds, local, box, (t, max(sp[2] for sp in spans)), copies)

    def gather(self, images, fill, dtype=None) -> np.ndarray:
        """The boxes of ``images`` (the slices, a sequence indexed by ``src``, of one dtype;
        or one slice), ``fill`` around them."""
        images = (images,) if isinstance(images, np.ndarray) else images
        out = np.empty(self.shape, images[0].dtype if dtype is None else dtype)
        out.fill(fill)
        for mr, mc, ir, ic, k in self.copies:
            out[mr, mc] = images[k][ir, ic]
        return out

    def view(self, a: np.ndarray, i: int) -> np.ndarray:
        """Box ``i`` of a mosaic array (a view, the box's own shape)."""
        t, b, w = self.spans[i]
        return a[t:b, :w]

    def reduce(self, ufunc: np.ufunc, per_row: np.ndarray) -> np.ndarray:
        """``ufunc`` over the rows of each box of a per-row array (last axis): ``(..., n)``."""
        return ufunc.reduceat(per_row, self.bounds, axis=-1)[..., ::2]

    def pixels(self, mask: np.ndarray, slice_cols: int):
        """The pixels of a mosaic mask, box after box (raster order within each): their
        box, row and column within the box, and flat index in the box's slice
        (``slice_cols`` columns): four ``(k,)`` arrays."""
        rows, cols = np.divmod(mask.ravel().nonzero()[0], mask.shape[1])
        box = self.row_box[rows]
        y = rows - self.bounds[0::2][box]
        return box, y, cols, (self.boxes[box, 0] + y) * slice_cols + self.boxes[box, 2] + cols


def _check_inputs(image, pixel_spacing_mm, tube_radius_mm, centre_method):
    if centre_method not in CENTRE_METHODS:
        raise ValueError(f"centre_method must be one of {CENTRE_METHODS}, got {centre_method!r}")
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 3:
        raise ValueError(f"image must be a 2D array of at least 3x3 pixels, got shape {img.shape}")
    if img.dtype.kind not in "iuf":  # real numbers (not bool, complex, objects, text, times)
        raise TypeError(f"image must hold real numbers, got dtype {img.dtype}")
    try:
        sr, sc = (float(s) for s in pixel_spacing_mm)
    except (TypeError, ValueError):
        raise ValueError(f"pixel_spacing_mm must be two numbers (row, col) in mm, got {pixel_spacing_mm!r}") from None
    if not (math.isfinite(sr) and math.isfinite(sc) and sr > 0 and sc > 0):
        raise ValueError(f"pixel_spacing_mm must be two finite positive numbers (mm), got {pixel_spacing_mm!r}")
    r = float(tube_radius_mm)
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"tube_radius_mm must be a finite positive number (mm), got {tube_radius_mm!r}")
    # Measured in float64 patch by patch; float32 (and integer) data keep their dtype here.
    img = img if img.dtype in (np.float32, np.float64) else img.astype(np.float64)
    if not np.isfinite(img).all():
        raise ValueError(f"image holds {int((~np.isfinite(img)).sum())} NaN or infinite pixel value(s)")
    return img, (sr, sc), r


_DEFAULT_PARAMS = DetectionParams()


def detect_slice(
    image: np.ndarray,
    pixel_spacing_mm: tuple[float, float],
    tube_radius_mm: float = 3.0,
    centre_method: str = "centroid",
    *,
    params: DetectionParams | None = _DEFAULT_PARAMS,
) -> SliceDetections:
    """Detect tube cross-sections in one slice, independently of any other slice.

    Parameters
    ----------
    image : (rows, cols) ndarray
        One slice, real-world intensities (finite), indexed ``[row, col]``.
    pixel_spacing_mm : (row_spacing, col_spacing)
        DICOM PixelSpacing order (distance between rows, between columns), mm.
    tube_radius_mm : float
        Nominal fluid radius of the frame's tubes (size prior for the candidates), mm.
    centre_method : {"centroid", "flip"}
        How each blob's centre is measured (see module docstring).
    params : DetectionParams, optional
        Thresholds (default ``DetectionParams()``; None means the same).

    Returns
    -------
    SliceDetections
        Candidates in pixel coordinates ``(row, col)`` of this slice, most tube-like first
        (``score``). Deterministic: the same slice always gives the same detections, so a
        caller may cache them per slice (:func:`detect_volume` only adds the cross-slice
        ranking).

    Examples
    --------
    A disc of radius 3 mm (6 pixels of 0.5 mm) with a soft edge, centred at (40.3, 52.7):

    >>> rr, cc = np.mgrid[0:96, 0:112]
    >>> img = 5.0 + 100.0 / (1.0 + np.exp((np.hypot(rr - 40.3, cc - 52.7) - 6.0) / 0.6))
    >>> det = detect_slice(img, (0.5, 0.5), tube_radius_mm=3.0)
    >>> len(det.blobs), np.round(det.blobs[0].centre_rc, 2).tolist()
    (1, [40.3, 52.7])
    """
    p = params if params is not None else _DEFAULT_PARAMS
    checked, out = [_check_inputs(image, pixel_spacing_mm, tube_radius_mm, centre_method)], [None]
    _detect_batch(checked, [0], checked[0][0].shape, centre_method, p, out)  # a batch of one
    return out[0]


#: Slices of at most this many pixels in all have their candidates measured together
#: (:func:`_detect_many`; a larger slice goes alone): four 256 x 256 slices share the
#: per-call cost of the candidate stages, and the maps held at once stay four such slices'
#: worth (about 1.6 MB each: five float32 maps and the label image), whatever the size of
#: the volume. Measured (tracemalloc) on a 20-slice 256 x 256 localization: peak 3.9 MiB
#: one slice at a time, 7.3 MiB four at a time, 14.4 MiB eight at a time.
_BATCH_PIXELS = 4 * 256 * 256


def _detect_many(images, pixel_spacing_mm, tube_radius_mm, centre_method: str,
                 p: DetectionParams) -> list[SliceDetections]:
    """:func:`detect_slice` of each image (one pixel spacing, radius, centre method and
    parameters), in order. Each slice's maps, seeds and components are its own (steps
    1-4); the candidate stages (regions, measuring patches, flip screens, blobs) run on
    one mosaic of the boxes of consecutive slices of one shape and dtype, up to
    ``_BATCH_PIXELS`` pixels, so their fixed cost per call is shared; every per-slice
    quantity (thresholds, rejections and their order, the faint level, the ranking) stays
    the slice's own: each slice's detections are those it gets alone, bit for bit."""
    out: list = []
    chunks: list = []  # consecutive images of at most _BATCH_PIXELS pixels (at least one image)
    for img in images:
        size = int(np.prod(np.shape(img)))
        if not chunks or chunks[-1][0] + size > _BATCH_PIXELS:
            chunks.append([0, []])
        chunks[-1][0] += size
        chunks[-1][1].append(img)
    for _, chunk in chunks:  # inputs checked (and converted) chunk by chunk
        checked = [_check_inputs(img, pixel_spacing_mm, tube_radius_mm, centre_method) for img in chunk]
        done: list = [None] * len(checked)
        groups: dict = {}
        for i, (img, _, _) in enumerate(checked):
            groups.setdefault((img.shape, img.dtype.str), []).append(i)
        for (shape, _), idx in groups.items():
            _detect_batch(checked, idx, shape, centre_method, p, done)
        out += done
    return out


def _detect_batch(checked: list, idx: list, shape, centre_method: str, p: DetectionParams, out: list) -> None:
    """The slices ``checked[i]`` for ``i`` in ``idx`` (one shape and dtype), their
    detections written to ``out[i]`` (see :func:`_detect_many`)."""
    _, spacing, r = checked[idx[0]]
    g = _geometry(shape, spacing, r, p)
    live = []  # (i, maps, components, rejected) of the slices with a positive scale
    for i in idx:
        maps = _slice_maps(checked[i][0], g, p)
        if maps.support is None:
            out[i] = SliceDetections([], maps.background, maps.noise_sigma, np.inf, np.inf, [], 0.0, maps.n_impulses, p)
            continue
        rejected: list[tuple[np.ndarray, str]] = []
        live.append((i, maps, _components(maps, p, rejected), rejected))
    if not live:
        return
    regions_of, batch = _regions_many([(comps, maps, rejected) for _, maps, comps, rejected in live], g, p)
    items = []
    for k, ((_, maps, comps, rejected), regions) in enumerate(zip(live, regions_of)):
        regions = _merge_fragments(regions, g, p)
        labels = _label_image(regions, comps, batch, maps, p, k)
        items.append((_select(regions, shape, g, p, rejected), labels, maps))
    measured = _measure_many(items, g, p, centre_method)
    for (i, maps, _, rejected), blobs in zip(live, measured):
        blobs.sort(key=lambda b: (-b.likelihood, -b.signal))
        for b in blobs[int(p.max_candidates):]:
            if len(rejected) < p.max_rejected:
                rejected.append((b.centre_rc, f"ranked below the {p.max_candidates} most tube-like candidates"))
        out[i] = SliceDetections(blobs[: int(p.max_candidates)], maps.background, maps.noise_sigma,
                                 maps.level_support, maps.level_seed, rejected, maps.scale, maps.n_impulses, p)


# ============================================================================ one slice: regions
@dataclass
class _Region:
    """One candidate before measurement: its support mask inside the slice ``sl``."""

    sl: tuple
    mask: np.ndarray  # support, bool, shape of sl
    core: np.ndarray  # half-maximum core, bool
    peak: float  # contrast above the local median
    snr: float  # matched-filter z at its peak
    axes: np.ndarray  # core semi-axes (major, minor), mm
    solidity: float
    area: float  # core area, mm^2
    support_area: float  # mm^2
    split: bool = False
    merged: bool = False
    comp: int = -1  # the component whose whole support (re-cut) this is; -1: a part, a join, or a fallback

    def centre_guess(self) -> np.ndarray:
        rr, cc = np.nonzero(self.mask)
        return np.array([self.sl[0].start + rr.mean(), self.sl[1].start + cc.mean()])


def _regions(comps: _Components, maps: _SliceMaps, g: _Geometry, p: DetectionParams,
             rejected: list) -> tuple[list[_Region], _Batch | None]:
    """Candidates of every support component of one slice, in component order (step 5),
    and the components measured at once (:class:`_Batch`): :func:`_regions_many` of the
    one slice."""
    regions, batch = _regions_many([(comps, maps, rejected)], g, p)
    return regions[0], batch


def _regions_many(items: list, g: _Geometry, p: DetectionParams) -> tuple[list[list[_Region]], _Batch | None]:
    """Candidates of every support component of each slice (``items``: ``(components,
    maps, rejected)`` of each), in component order (step 5; see :func:`_regions_of`), and
    the components measured at once (:class:`_Batch`). The common case, a component that
    stays one piece when re-cut at the fraction of its own peak, is measured for all
    components of all the slices at once on a mosaic of their boxes (:class:`_Mosaic`);
    the others go through :func:`_regions_of` one by one. Both give the same regions, bit
    for bit; a region's ``comp`` is its box in the batch. Rejections go to each slice's
    own list, in component order."""
    import cv2

    counts = [len(comps.ids) for comps, _, _ in items]
    n = sum(counts)
    out: list[list[_Region]] = [[] for _ in items]
    if n == 0:
        return out, None
    if len(items) == 1:
        comps = items[0][0]
        boxes, ids, local = comps.boxes, comps.ids, comps.local
    else:
        boxes = np.concatenate([comps.boxes for comps, _, _ in items])
        ids = np.concatenate([comps.ids for comps, _, _ in items])
        local = np.concatenate([comps.local for comps, _, _ in items], axis=1)
    src = [k for k, c in enumerate(counts) for _ in range(c)]
    b_c, s_c, b_m, s_m = local.astype(np.float32)  # as ``np.float32(value)`` of each
    mos = _Mosaic.of(boxes, 1, src)  # one empty row: 8-connected pieces do not cross it
    row = mos.row_box
    cvals = mos.gather([maps.contrast for _, maps, _ in items], 0.0) - b_c[row][:, None]
    comp = mos.gather([comps.canvas for comps, _, _ in items], 0.0) == (-ids[row]).astype(np.float32)[:, None]  # never in the gaps (0)
    peak = mos.reduce(np.maximum, np.where(comp, cvals, -np.inf).max(axis=1))
    peak64 = peak.astype(np.float64)
    sub = comp & (cvals >= (p.support_fraction * peak64).astype(np.float32)[row][:, None])
    core = sub & (cvals >= (p.core_fraction * peak64).astype(np.float32)[row][:, None])
    meas = sub & (cvals >= (p.measure_snr * local[_SIG_C]).astype(np.float32)[row][:, None])
    none = mos.reduce(np.add, np.count_nonzero(meas, axis=1)) == 0  # then all of the support measures
    meas |= sub & none[row][:, None]
    _, _, stats, _ = cv2.connectedComponentsWithStats(sub.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    piece_of = mos.owner[stats[1:, cv2.CC_STAT_TOP]]
    pieces = np.bincount(piece_of, minlength=n)
    stats_row = np.zeros(n, np.intp)
    stats_row[piece_of] = np.arange(1, len(piece_of) + 1)  # of the one piece, where there is one
    whole = ((pieces == 1) & (peak > 0)).tolist()
    shapes = _core_shapes(core, mos, whole, g)
    m_peak = mos.reduce(np.maximum, np.where(sub, mos.gather([maps.matched for _, maps, _ in items], 0.0),
                                             -np.inf).max(axis=1))
    snr = ((m_peak - b_m) / s_m).tolist()  # the peak of the matched z ``(matched - b_m) / s_m``: a monotonic map
    count = mos.reduce(np.add, np.count_nonzero(sub, axis=1)).tolist()
    area_px = stats[stats_row, cv2.CC_STAT_AREA].tolist()
    peaks = peak64.tolist()
    for i, (r0, r1, c0, c1) in enumerate(boxes.tolist()):
        k = src[i]
        comps, maps, rejected = items[k]
        sl = (slice(r0, r1), slice(c0, c1))
        if not whole[i]:
            out[k] += _regions_of(comps.canvas[sl] == -ids[i], sl, maps.contrast[sl] - b_c[i],
                                  (maps.matched[sl] - b_m[i]) / s_m[i], g, p, rejected)
            continue
        if area_px[i] > g.max_support_px:
            _reject_too_large(stats[stats_row[i]], r0 - mos.spans[i][0], c0, g, p, rejected)
            continue
        axes, solidity, area = shapes[i]
        reg = _Region(sl, mos.view(sub, i), mos.view(core, i), peaks[i], snr[i], axes, solidity, area,
                      count[i] * g.sr * g.sc, comp=i)
        if _may_be_sections(reg, g, p):
            out[k] += _split_sections(reg, mos.view(cvals, i), (maps.matched[sl] - b_m[i]) / s_m[i], g, p)
        else:
            out[k].append(reg)
    pix_box, _, _, pix_at = mos.pixels(sub, items[0][1].contrast.shape[1])
    first = np.cumsum([0] + counts)
    return out, _Batch(mos, sub, meas, pix_box, pix_at, meas[sub], np.searchsorted(pix_box, first).tolist())


#: ``DBL_EPSILON``, as OpenCV's moments test the mass against it.
_DBL_EPSILON = sys.float_info.epsilon
#: Label of the pixels outside a mosaic's patches: neither unclaimed (0) nor any candidate.
_OUTSIDE = np.iinfo(np.int32).max


@dataclass(frozen=True, eq=False)
class _Batch:
    """The components measured at once (:func:`_regions_many`): their mosaic, each one's
    re-cut support and its measuring pixels (``measure_snr`` local sigmas up, or all of
    the support where none are), for drawing the label images without a loop: the
    support's pixels box after box (their box, flat index in the box's slice, whether
    they measure) and where each slice's pixels start in that list."""

    mosaic: _Mosaic
    support: np.ndarray
    measure: np.ndarray
    pixel_box: np.ndarray
    pixel_at: np.ndarray
    pixel_measures: np.ndarray
    slice_starts: list  # len(slices) + 1 offsets into the pixel lists


def _core_shapes(core: np.ndarray, mos: _Mosaic, which: list, g: _Geometry) -> list:
    """:func:`_core_shape` of the core of every box of a mosaic (``None`` where not
    ``which``). The binary moments are sums of integers, exact in float64, and central
    moments follow OpenCV's formulas: the same numbers as ``cv2.moments``."""
    import cv2

    u8 = core.view(np.uint8)
    x = np.arange(core.shape[1], dtype=np.float64)
    y = mos.local_rows
    c0, c1, c2 = u8.sum(axis=1, dtype=np.float64), u8 @ x, u8 @ (x * x)
    m00, m10, m20, m01, m11, m02 = mos.reduce(np.add, np.array([c0, c1, c2, c0 * y, c1 * y, c0 * y * y])).tolist()
    sr, sc = g.sr, g.sc
    out = []
    for i, n in enumerate(m00):
        if not which[i] or n == 0:
            out.append(None if not which[i] else (np.zeros(2), 0.0, 0.0))
            continue
        inv = 1.0 / n
        cx, cy = m10[i] * inv, m01[i] * inv
        mu20, mu11, mu02 = m20[i] - m10[i] * cx, m11[i] - m10[i] * cy, m02[i] - m01[i] * cy
        # Central second moments; a pixel is a square, not a point (+ s^2 / 12).
        axes, _ = _ellipse_axes(mu02 / n * sr * sr + sr * sr / 12.0, mu20 / n * sc * sc + sc * sc / 12.0, mu11 / n * sr * sc)
        hull = cv2.convexHull(cv2.findNonZero(mos.view(u8, i)))
        # Pixel-centre hull grown by half a pixel all round approximates the covered area.
        hull_area = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0
        out.append((axes, float(min(1.0, n / max(hull_area, 1.0))), float(n * sr * sc)))
    return out


def _reject_too_large(stats_row, r0: int, c0: int, g: _Geometry, p: DetectionParams, rejected: list) -> None:
    """List a support piece (``cv2`` stats row, in a box whose origin is (r0, c0)) as too large."""
    import cv2

    if len(rejected) < p.max_rejected:
        x, y, w, h = stats_row[:4]
        rejected.append((np.array([r0 + y + (h - 1) / 2, c0 + x + (w - 1) / 2]),
                         f"too large ({stats_row[cv2.CC_STAT_AREA] * g.sr * g.sc:.0f} mm2 > "
                         f"{p.max_area_fraction * g.section_area:.0f} mm2)"))


def _core_shape(core: np.ndarray, sr: float, sc: float) -> tuple[np.ndarray, float, float]:
    """Semi-axes (major, minor) in mm, solidity and area (mm^2) of a binary core."""
    import cv2

    u8 = core.view(np.uint8)
    m = cv2.moments(u8, binaryImage=True)
    n = m["m00"]
    if n == 0:
        return np.zeros(2), 0.0, 0.0
    # Central second moments; a pixel is a square, not a point (+ s^2 / 12).
    axes, _ = _ellipse_axes(m["mu02"] / n * sr * sr + sr * sr / 12.0, m["mu20"] / n * sc * sc + sc * sc / 12.0,
                            m["mu11"] / n * sr * sc)
    hull = cv2.convexHull(cv2.findNonZero(u8))
    # Pixel-centre hull grown by half a pixel all round approximates the covered area.
    hull_area = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0
    return axes, float(min(1.0, n / max(hull_area, 1.0))), float(n * sr * sc)


def _make_region(sl, mask, cvals, zm_patch, g, p, split=False) -> _Region | None:
    if not mask.any():
        return None
    peak = float(cvals[mask].max())
    core = mask & (cvals >= p.core_fraction * peak)
    axes, solidity, area = _core_shape(core, g.sr, g.sc)
    return _Region(sl, mask, core, peak, float(zm_patch[mask].max()), axes, solidity, area,
                   float(mask.sum()) * g.sr * g.sc, split)


def _regions_of(comp, sl, cvals, zpatch, g: _Geometry, p: DetectionParams, rejected: list) -> list[_Region]:
    """Candidates inside one support component (``comp``: its mask in the box ``sl``):
    re-cut at the fraction of their own peak, seeded, and parted when sections ran
    together. ``cvals``: contrast above the local background; ``zpatch``: matched z.
    Pieces larger than ``max_area_fraction`` sections are rejected at once (anatomy),
    with the reason appended to ``rejected``."""
    import cv2

    peak = float(cvals[comp].max())
    sub = comp & (cvals >= p.support_fraction * peak)
    m, sub_lab, stats, _ = cv2.connectedComponentsWithStats(sub.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    m -= 1
    out = []
    for j in range(1, m + 1):
        if stats[j, cv2.CC_STAT_AREA] > g.max_support_px:
            _reject_too_large(stats[j], sl[0].start, sl[1].start, g, p, rejected)
            continue
        mask = sub_lab == j if m > 1 else sub
        if m > 1:
            if zpatch[mask].max() <= p.seed_snr:
                continue  # a faint fringe of a brighter neighbour, not a seed of its own
            # Its own level, now that it is apart from the brighter one (grown by one pixel).
            own = float(cvals[mask].max())
            mask = mask | (comp & (cvals >= p.support_fraction * own) & _dilate(mask, 1, 1) & (sub_lab == 0))
        reg = _make_region(sl, mask, cvals, zpatch, g, p)
        if reg is not None:
            out += _split_sections(reg, cvals, zpatch, g, p) if _may_be_sections(reg, g, p) else [reg]
    return out


def _too_big(reg: _Region, g: _Geometry, p: DetectionParams) -> bool:
    return (reg.area > p.split_fraction * g.max_section_area
            or reg.axes[0] > p.split_fraction * g.r * g.max_elongation)


def _maybe_merged(reg: _Region, g: _Geometry, p: DetectionParams) -> bool:
    """Larger or longer than one section, or elongated with concave sides (a peanut)."""
    return _too_big(reg, g, p) or (reg.solidity < p.solidity_ref and reg.axes[0] > p.peanut_elongation * reg.axes[1])


def _may_be_sections(reg: _Region, g: _Geometry, p: DetectionParams) -> bool:
    """Worth trying to part: looks merged, holds two sections' cores, is not anatomy."""
    return (_maybe_merged(reg, g, p) and reg.area >= p.split_min_area * g.section_area
            and reg.support_area <= p.max_area_fraction * g.section_area)


def _split_sections(reg: _Region, cvals, zpatch, g: _Geometry, p: DetectionParams) -> list[_Region]:
    """Part a core that looks like sections run together: watershed of the contrast from
    the maxima of the core's distance transform and of the contrast itself, then
    neighbouring parts are joined again unless the straight line between their maxima
    crosses a neck of the core (``neck_ratio``) or a valley of the contrast
    (``saddle_ratio``); an ellipse's ridge has neither. Returned whole unless every final
    part is a plausible section (at least ``split_min_part_area pi r^2`` when parted by a
    neck only, a bitten section's lobes are not sections; ``min_area_fraction`` when
    parted by a valley: a crescent beside a section is a tube section of its own). Called
    on candidates :func:`_may_be_sections` says are worth it."""
    import cv2
    from skimage.segmentation import watershed

    from scipy import ndimage as ndi

    dt = ndi.distance_transform_edt(reg.core, sampling=(g.sr, g.sc))
    peaks = _split_markers(reg, dt, cvals, g, p)
    if len(peaks) < 2:
        return [reg]
    markers = np.zeros(reg.mask.shape, np.int32)
    markers[peaks[:, 0], peaks[:, 1]] = np.arange(1, len(peaks) + 1)
    # Grow over the whole support by the intensity valleys (the cut between two touching
    # sections is where their blurred profiles meet).
    parts = watershed(-cvals, markers, mask=reg.mask)
    grown = cv2.dilate(parts.astype(np.float32), _RECT3).astype(parts.dtype)  # scipy's grey_dilation, 3 x 3
    boundary = (grown != parts) & (parts > 0)
    # The distinct (part, neighbour) label pairs along the parts' boundaries, sorted.
    key = np.unique(parts[boundary].astype(np.int64) * (len(peaks) + 1) + grown[boundary])
    pairs = list(zip(*(v.tolist() for v in np.divmod(key, len(peaks) + 1))))
    root_of, valley_of = _join_parts(pairs, peaks, dt, cvals, p)
    roots = sorted(set(root_of[1:]))
    if len(roots) < 2:
        return [reg]
    labels = np.array(root_of)[parts]
    out = []
    whole = _score(reg, g, p)
    one_too_long = reg.axes[0] > p.split_long_factor * g.max_elongation * reg.axes[1]  # longer than any full-scoring section
    for k in roots:
        part = _make_region(reg.sl, labels == k, cvals, zpatch, g, p, split=True)
        min_area = (p.min_area_fraction if valley_of[k] else p.split_min_part_area) * g.section_area
        # Each part must be a section, and look more like one than the whole does (a
        # section cut in two by a dark band is one section: its halves score lower than it).
        if (part is None or part.area < min_area or _too_big(part, g, p)
                or (not one_too_long and _score(part, g, p) <= whole)):
            return [reg]
        out.append(part)
    return out


def _split_markers(reg: _Region, dt: np.ndarray, cvals: np.ndarray, g: _Geometry, p: DetectionParams) -> np.ndarray:
    """Watershed markers ``(k, 2)`` (row, col of the region's box): maxima of the core's
    distance transform ``dt`` (mm) at least ``split_core_depth r`` deep, and contrast
    maxima above ``split_bright_fraction`` of the peak away from all of them (sections
    the core misses), all ``split_peak_spacing r`` apart."""
    min_px = max(1, int(round(p.split_peak_spacing * g.r / max(g.sr, g.sc))))
    peaks = _local_maxima(dt, min_px, p.split_core_depth * g.r)
    bright = _local_maxima(np.where(reg.mask, cvals, 0.0), min_px, p.split_bright_fraction * reg.peak)
    if len(bright):
        far = [q for q in bright if not len(peaks) or np.abs(peaks - q).max(axis=1).min() >= min_px]
        peaks = np.vstack([peaks.reshape(-1, 2)] + ([np.array(far)] if far else []))
    return peaks


#: Samples per pixel along the line between two markers, at least ``_LINE_MIN_SAMPLES``.
_LINE_SAMPLES_PER_PX, _LINE_MIN_SAMPLES = 2, 3
#: The contrast along that line is averaged over this many samples (noise on one sample
#: is not a valley).
_LINE_SMOOTH = 3


def _join_parts(pairs: list, peaks: np.ndarray, dt: np.ndarray, cvals: np.ndarray, p: DetectionParams):
    """Union-find over the watershed parts: neighbouring parts (``pairs`` of labels) are
    one section unless the straight line between their markers crosses a neck of the core
    (the distance transform dips below ``neck_ratio`` of its ends) or a valley of the
    contrast (below ``saddle_ratio`` of the dimmer end's peak, each end the first or last
    ``saddle_end_fraction`` of the line). Returns the root label of each label (index
    0 .. k) and which roots were parted from a neighbour by a valley."""
    group = list(range(len(peaks) + 1))

    def root(i):
        while group[i] != i:
            i = group[i]
        return i

    cuts = []
    lines = []
    for k1, k2 in pairs:
        a, b = peaks[k1 - 1].astype(float), peaks[k2 - 1].astype(float)
        n = max(_LINE_MIN_SAMPLES, int(_LINE_SAMPLES_PER_PX * np.abs(b - a).max()) + 1)
        lines.append(a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, n)[None])
    # Every line sampled in one call per map (each sample is interpolated on its own).
    from scipy import ndimage as ndi

    ends = np.cumsum([line.shape[1] for line in lines])[:-1]
    every = np.concatenate(lines, axis=1) if lines else np.zeros((2, 0))
    d_lines = np.split(ndi.map_coordinates(dt, every, order=1), ends)
    c_lines = np.split(ndi.map_coordinates(cvals, every, order=1), ends)
    for (k1, k2), d_line, c_raw in zip(pairs, d_lines, c_lines):
        c_line = np.convolve(c_raw, np.ones(_LINE_SMOOTH) / _LINE_SMOOTH, mode="valid")
        end = max(1, int(len(c_line) * p.saddle_end_fraction))
        d_ends = min(d_line[0], d_line[-1])
        neck = d_ends > 0 and d_line.min() < p.neck_ratio * d_ends
        valley = c_line.min() < p.saddle_ratio * min(c_line[:end].max(), c_line[-end:].max())
        if not (neck or valley):
            group[root(k2)] = root(k1)  # neither a neck nor a valley: one section
        else:
            cuts.append((k1, k2, valley))
    valley_of = np.zeros(len(peaks) + 1, bool)
    for k1, k2, valley in cuts:
        if valley and root(k1) != root(k2):
            valley_of[root(k1)] = valley_of[root(k2)] = True
    return [0] + [root(k) for k in range(1, len(peaks) + 1)], valley_of


def _local_maxima(a: np.ndarray, min_px: int, threshold: float) -> np.ndarray:
    """Pixels ``(row, col)`` that are the maximum of their ``2 min_px + 1`` square and
    above ``threshold``, strongest first, none within ``min_px`` (Chebyshev) of a stronger
    one (what skimage's ``peak_local_max`` returns, without its overhead)."""
    import cv2

    a32 = a.astype(np.float32)
    k = np.ones((2 * min_px + 1, 2 * min_px + 1), np.uint8)
    cand = np.argwhere((a32 >= cv2.dilate(a32, k, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf))
                       & (a32 > threshold))
    if len(cand) < 2:
        return cand
    cand = cand[np.argsort(-a32[cand[:, 0], cand[:, 1]], kind="stable")]
    keep = []
    for q in cand:
        if all(np.abs(q - k2).max() > min_px for k2 in keep):
            keep.append(q)
    return np.array(keep)


def _merge_fragments(regions: list[_Region], g: _Geometry, p: DetectionParams) -> list[_Region]:
    """Join pairs of fragments that together make one tube section (a diagonal section
    split by a dark band): both smaller than a section, within ``merge_gap_mm``, and the
    union's core fits a section better than either part."""
    small = [k for k, reg in enumerate(regions) if p.fragment_min_fraction * p.min_area_fraction * g.section_area
             <= reg.area < p.fragment_max_area * g.section_area and not reg.split]
    if len(small) < 2:
        return regions
    gap_px = (max(1, int(np.ceil(p.merge_gap_mm / g.sr))), max(1, int(np.ceil(p.merge_gap_mm / g.sc))))
    used: set[int] = set()
    out = list(regions)
    for ia, a in enumerate(small):
        for b in small[ia + 1:]:
            if a in used or b in used or not _may_join(regions[a], regions[b], gap_px, p):
                continue
            ra, rb = regions[a], regions[b]
            union = _union(ra, rb, gap_px, g, p)
            if union is not None and _score(union, g, p) > max(_score(ra, g, p), _score(rb, g, p)):
                out[a], out[b] = union, None
                used.update((a, b))
    return [r for r in out if r is not None]


def _may_join(ra: _Region, rb: _Region, gap_px: tuple[int, int], p: DetectionParams) -> bool:
    """Peaks within ``merge_peak_ratio`` and boxes within the gap (pixels, row and col)."""
    if max(ra.peak, rb.peak) > p.merge_peak_ratio * min(ra.peak, rb.peak):
        return False
    (ar, ac), (br, bc) = ra.sl, rb.sl
    return not (ar.start > br.stop + gap_px[0] or br.start > ar.stop + gap_px[0]
                or ac.start > bc.stop + gap_px[1] or bc.start > ac.stop + gap_px[1])


def _union(ra: _Region, rb: _Region, gap_px, g: _Geometry, p: DetectionParams) -> _Region | None:
    sl = tuple(slice(min(x.start, y.start), max(x.stop, y.stop)) for x, y in zip(ra.sl, rb.sl))
    shape = (sl[0].stop - sl[0].start, sl[1].stop - sl[1].start)
    ma, mb = np.zeros(shape, bool), np.zeros(shape, bool)
    ma[ra.sl[0].start - sl[0].start: ra.sl[0].stop - sl[0].start, ra.sl[1].start - sl[1].start: ra.sl[1].stop - sl[1].start] = ra.mask
    mb[rb.sl[0].start - sl[0].start: rb.sl[0].stop - sl[0].start, rb.sl[1].start - sl[1].start: rb.sl[1].stop - sl[1].start] = rb.mask
    if not (_dilate(ma, *gap_px) & mb).any():
        return None
    core = np.zeros(shape, bool)
    for reg, m in ((ra, ma), (rb, mb)):
        c = np.zeros(shape, bool)
        c[reg.sl[0].start - sl[0].start: reg.sl[0].stop - sl[0].start, reg.sl[1].start - sl[1].start: reg.sl[1].stop - sl[1].start] = reg.core
        core |= c
    axes, solidity, area = _core_shape(core, g.sr, g.sc)
    if axes[1] > p.union_axis_factor * g.r or axes[0] > p.union_axis_factor * g.r * g.max_elongation:
        return None
    # The band between the fragments belongs to the section: close the gap in the mask.
    from scipy import ndimage as ndi

    mask = ndi.binary_closing(ma | mb, structure=_ellipse_struct(*gap_px), border_value=0) | ma | mb
    return _Region(sl, mask, core, max(ra.peak, rb.peak), max(ra.snr, rb.snr), axes, solidity, area,
                   float(mask.sum()) * g.sr * g.sc, merged=True)


def _reject_reason(reg: _Region, g: _Geometry, p: DetectionParams) -> str | None:
    if reg.area < p.min_area_fraction * g.section_area:
        return f"too small ({reg.area:.1f} mm2 < {p.min_area_fraction * g.section_area:.1f} mm2)"
    if reg.support_area > p.max_area_fraction * g.section_area:
        return f"too large ({reg.support_area:.0f} mm2 > {p.max_area_fraction * g.section_area:.0f} mm2)"
    elong = reg.axes[0] / max(reg.axes[1], 1e-9)
    if elong > g.max_accept_elongation:
        return f"too elongated for a tube section (axes {reg.axes[0]:.1f} x {reg.axes[1]:.1f} mm)"
    return None


def _score(reg: _Region, g: _Geometry, p: DetectionParams) -> float:
    """Tube-likeness of one candidate in [0, 1] (see :class:`DetectionParams`)."""
    a, b = float(reg.axes[0]), max(float(reg.axes[1]), 1e-9)
    s_size = math.exp(-0.5 * (math.log(b / g.r) / p.size_log_sd) ** 2)
    over = max(0.0, math.log(a / b) - math.log(g.max_elongation))
    s_elong = math.exp(-0.5 * (over / p.elongation_log_sd) ** 2)
    s_sol = min(1.0, reg.solidity / p.solidity_ref) ** 2
    s_snr = 1.0 - math.exp(-0.5 * (reg.snr / p.seed_snr) ** 2)
    return s_size * s_elong * s_sol * s_snr


# ============================================================================ one slice: selection
def _label_image(regions: list[_Region], comps: _Components, batch: _Batch | None, maps: _SliceMaps,
                 p: DetectionParams, k: int = 0) -> np.ndarray:
    """Label image for the measurement (int32, the slice's shape): candidate ``j`` (1-based,
    in ``regions`` order) marks its measuring pixels (its support at least ``measure_snr``
    local sigmas up, or all of it when none are) ``j`` and the rest of its support ``-j``
    (left out of its mask and of every ring).

    The candidates that are their component's whole re-cut support (the common case) are
    drawn from ``batch`` in one step, the others (parts, joins) one by one after them.
    Drawn in order, one by one, a later candidate overwrites an earlier one where their
    masks overlap; when none overlap the order does not matter, and where one does every
    candidate is drawn again one by one, in order: the same image either way. ``k``: the
    slice's place in the batch (:func:`_regions_many`)."""
    final = np.zeros(maps.contrast.shape, np.int32)
    if not regions:
        return final
    if batch is None:
        _label_loop(final, regions, range(1, len(regions) + 1), maps, p)
        return final
    label = np.zeros(len(batch.mosaic.boxes), np.int32)
    rest = []
    for j, reg in enumerate(regions, start=1):
        if reg.comp >= 0:
            label[reg.comp] = j
        else:
            rest.append(j)
    lo, hi = batch.slice_starts[k], batch.slice_starts[k + 1]  # this slice's support pixels
    lab = label[batch.pixel_box[lo:hi]]
    final.ravel()[batch.pixel_at[lo:hi]] = np.where(batch.pixel_measures[lo:hi], lab, -lab)
    if rest:
        todo = [regions[j - 1] for j in rest]
        if not _label_loop(final, todo, rest, maps, p, free_only=True):
            final.fill(0)
            _label_loop(final, regions, range(1, len(regions) + 1), maps, p)
    return final


def _label_loop(final: np.ndarray, regions: list[_Region], labels, maps: _SliceMaps, p: DetectionParams,
                free_only: bool = False) -> bool:
    """Draw ``regions`` (labels ``labels``) on ``final`` one by one, in order (see
    :func:`_label_image`). With ``free_only``, stop and return False at the first region
    whose mask covers a pixel already drawn; True when all are drawn."""
    boxes = np.array([(r.sl[0].start, r.sl[0].stop, r.sl[1].start, r.sl[1].stop) for r in regions], np.intp)
    at_c, at_sc = _grid_at(maps.grids[:_MED_M], maps.contrast.shape, *_box_centres(boxes))
    for j, reg, b_c, s_c in zip(labels, regions, at_c, at_sc):
        view = final[reg.sl]
        if free_only and view[reg.mask].any():
            return False
        meas = reg.mask & (maps.contrast[reg.sl] - np.float32(b_c) >= np.float32(p.measure_snr * s_c))
        if not meas.any():
            meas = reg.mask
        view[reg.mask] = -j
        view[meas] = j
    return True


def _select(regions: list[_Region], shape, g: _Geometry, p: DetectionParams, rejected: list) -> list:
    """``(label, region, score)`` of the candidates kept (step 6); the others are listed in
    ``rejected`` with why: too small, too large, too elongated, faint beside the slice's
    typical section, cut by the image border."""
    scores = [_score(reg, g, p) for reg in regions]
    typical = [reg.peak for reg, s in zip(regions, scores) if s >= p.faint_min_score]
    faint = p.faint_fraction * _median(np.array(typical)) if len(typical) >= p.faint_min_typical else -np.inf
    keep = []
    for j, (reg, score) in enumerate(zip(regions, scores), start=1):
        why = _reject_reason(reg, g, p)
        if why is None and reg.peak < faint:
            why = f"faint (peak {reg.peak:.3g} < {p.faint_fraction} x {faint / p.faint_fraction:.3g}, the typical candidate)"
        if why is None and _cut_by_border(reg.sl, g.ring_px, shape):
            why = "touches the image border"
        if why is not None:
            if len(rejected) < p.max_rejected:
                rejected.append((reg.centre_guess(), why))
            continue
        keep.append((j, reg, score))
    return keep


def _cut_by_border(sl, ring_px, shape) -> bool:
    """A candidate whose box (with the measuring margin) leaves the image and that touches
    the image edge is cut by the field of view: not a whole tube section."""
    pr, pc = ring_px
    out = sl[0].start < 2 * pr or sl[1].start < 2 * pc or sl[0].stop + 2 * pr > shape[0] or sl[1].stop + 2 * pc > shape[1]
    edge = sl[0].start == 0 or sl[1].start == 0 or sl[0].stop == shape[0] or sl[1].stop == shape[1]
    return out and edge


# ============================================================================ one slice: centres
@dataclass(frozen=True, eq=False)
class _Patches:
    """The measuring patches of the kept candidates (box + rim + ring, clipped to the
    slice) on one mosaic, and each candidate's background and sums, all at once
    (per-candidate values ``(n,)``, in ``kept`` order)."""

    mosaic: _Mosaic
    inner: np.ndarray  # mosaic: measuring pixels dilated by the rim, never onto another candidate's pixels
    inner_at: np.ndarray  # flat mosaic indices of the inner pixels, patch after patch
    inner_box: np.ndarray  # their patch
    inner_smooth: np.ndarray  # the denoised slice there, float32
    local_bg: list  # ring median, or the slice's median when the ring has too few pixels
    sums: np.ndarray  # (16, n) raw moments (see _patches), float64
    peak: list  # peak of the denoised slice over the measuring pixels
    bbox: np.ndarray  # (n, 4) r0, c0, r1, c1 of the measuring pixels in the patch (end exclusive)


def _patches(kept: list, labels: np.ndarray, maps: _SliceMaps, g: _Geometry, p: DetectionParams) -> _Patches:
    """:func:`_patches_many` of one slice."""
    return _patches_many([(kept, labels, maps)], g, p)


def _patches_many(items: list, g: _Geometry, p: DetectionParams) -> _Patches:
    """Masks, local backgrounds and raw moments of every kept candidate of each slice
    (``items``: ``(kept, labels, maps)`` of each) in one pass, candidates in slice order.

    In each patch the candidate's measuring pixels (its label) are dilated by the rim
    onto unclaimed pixels and its own support (``inner``); the ring around that, on
    unclaimed pixels only, gives the local background (its median; the slice's median
    where the ring is too small). ``sums`` holds, per patch, the raw moments (m00, m10,
    m01) of the background-subtracted intensity ``w`` inside ``inner``, those up to second
    order of ``max(w, 0)`` and of ``inner`` itself (x: column, y: row within the patch),
    and the count of measuring pixels. The masks are drawn on the mosaic; the
    intensities are read at their pixels only, in their own slices."""
    pr, pc = g.ring_px
    src = [k for k, (kept, _, _) in enumerate(items) for _ in kept]
    shape = items[0][1].shape
    boxes = [b for kept, _, _ in items for b in _patch_boxes(kept, g.reach_px, shape)]
    mos = _Mosaic.of(boxes, pr + 1, src)  # the ring (pr rows) cannot reach the next patch
    lab = mos.gather([labels for _, labels, _ in items], _OUTSIDE)
    own = np.array([j for kept, _, _ in items for j, _, _ in kept], np.int32)[mos.row_box][:, None]
    mask = lab == own
    unclaimed = lab == 0
    inner = _dilate(mask, *g.rim_px) & (unclaimed | mask | (lab == -own))
    ring = _dilate(inner, pr, pc) & ~inner & unclaimed
    n = len(src)
    cols = shape[1]
    images = [maps.image for _, _, maps in items]
    firsts = np.searchsorted(src, np.arange(1, len(items)))  # first candidate of each slice after the first
    ring_box, _, _, ring_at = mos.pixels(ring, cols)
    local_bg = _ring_medians(_take(images, ring_at, ring_box, firsts).astype(np.float64),
                             np.bincount(ring_box, minlength=n), [items[k][2].background for k in src],
                             p.ring_min_samples)
    box, y, x, at = mos.pixels(inner, cols)
    counts = np.bincount(box, minlength=n)
    inner_at = inner.ravel().nonzero()[0]
    meas = mask.ravel().take(inner_at)
    smooth = _take([maps.smooth for _, _, maps in items], at, box, firsts)
    # Per inner pixel: w, w x, w y; w+ = max(w, 0) and its moments to second order; the
    # pixel's own (1, x, y, x^2, x y, y^2); whether it measures.
    t = np.empty((16, len(inner_at)))
    w, wx, wy, pos, px, py, pxx, pxy, pyy, one, xx, yy, x2, xy, y2, m = t
    np.subtract(_take(images, at, box, firsts), np.array(local_bg)[box], out=w)
    xx[:], yy[:] = x, y
    np.multiply(w, xx, out=wx), np.multiply(w, yy, out=wy), np.maximum(w, 0.0, out=pos)
    np.multiply(pos, xx, out=px), np.multiply(pos, yy, out=py)
    np.multiply(px, xx, out=pxx), np.multiply(px, yy, out=pxy), np.multiply(py, yy, out=pyy)
    one.fill(1.0), np.multiply(xx, xx, out=x2), np.multiply(xx, yy, out=xy), np.multiply(yy, yy, out=y2)
    m[:] = meas
    sums = _per_box(np.add, t, counts, 0.0)
    peak = _per_box(np.maximum, np.where(meas, smooth, -np.inf), counts, -np.inf).tolist()
    yx = t[10:12]
    lo = _per_box(np.minimum, np.where(meas, yx[::-1], np.inf), counts, 0.0)
    hi = _per_box(np.maximum, np.where(meas, yx[::-1], -np.inf), counts, -1.0) + 1
    bbox = np.where(np.isfinite(lo[0]), np.concatenate([lo, hi]), 0).T.astype(np.intp)
    return _Patches(mos, inner, inner_at, box, smooth, local_bg, sums, peak, bbox)


def _take(images: list, at: np.ndarray, box: np.ndarray, firsts: np.ndarray) -> np.ndarray:
    """The values of ``images`` (slices of one dtype) at the flat indices ``at`` of pixels
    listed box after box (``box``, ascending), the boxes of slice ``k`` from
    ``firsts[k - 1]`` on (the first slice's from 0): one ``take`` per slice."""
    if len(images) == 1:
        return images[0].ravel().take(at)
    parts = np.split(at, np.searchsorted(box, firsts))
    return np.concatenate([img.ravel().take(part) for img, part in zip(images, parts)])


def _patch_boxes(kept: list, margin: tuple[int, int], shape: tuple[int, int]) -> list:
    """Boxes ``(r0, r1, c0, c1)`` (Python ints) of the kept regions grown by ``margin``
    pixels (row, col) and clipped to the slice."""
    (mr, mc), (rows, cols) = margin, shape
    return [(max(reg.sl[0].start - mr, 0), min(reg.sl[0].stop + mr, rows), max(reg.sl[1].start - mc, 0),
             min(reg.sl[1].stop + mc, cols)) for _, reg, _ in kept]


def _per_box(ufunc: np.ufunc, values: np.ndarray, counts: np.ndarray, empty: float) -> np.ndarray:
    """``ufunc`` over consecutive groups of the last axis of ``values`` (group ``i``
    holds ``counts[i]`` items): ``(..., n)``, ``empty`` for empty groups."""
    if values.shape[-1] == 0:
        return np.full(values.shape[:-1] + (len(counts),), empty)
    start = np.minimum(counts.cumsum() - counts, values.shape[-1] - 1)
    return np.where(counts > 0, ufunc.reduceat(values, start, axis=-1), empty)


def _ring_medians(vals: np.ndarray, counts: np.ndarray, fallback: list, min_count: int) -> list:
    """Median of each consecutive group of ``vals`` (group ``i`` holds ``counts[i]``
    values), as :func:`_median`; ``fallback[i]`` for groups of fewer than ``min_count``."""
    out, end = [], 0
    for k, f in zip(counts.tolist(), fallback):
        out.append(_median(vals[end : end + k]) if k >= min_count else f)
        end += k
    return out


def _measure(kept: list, labels: np.ndarray, maps: _SliceMaps, g: _Geometry, p: DetectionParams,
             centre_method: str) -> list[Blob]:
    """A :class:`Blob` for each kept candidate (``(label, region, score)``), measured on
    its patch (:func:`_patches`), by ``centre_method`` (intact cores, at least
    ``flip_skip_solidity`` solid, by their centroid); candidates without positive mass
    are dropped. :func:`_measure_many` of one slice."""
    return _measure_many([(kept, labels, maps)], g, p, centre_method)[0]


def _measure_many(items: list, g: _Geometry, p: DetectionParams, centre_method: str) -> list[list[Blob]]:
    """:func:`_measure` of each slice (``items``: ``(kept, labels, maps)`` of each), every
    candidate of every slice on one mosaic of patches (:func:`_patches_many`): one list
    of blobs per slice."""
    out: list[list[Blob]] = [[] for _ in items]
    src = [k for k, (kept, _, _) in enumerate(items) for _ in kept]
    if not src:
        return out
    kept = [c for cands, _, _ in items for c in cands]
    maps_of = [items[k][2] for k in src]
    pt = _patches_many(items, g, p)
    flip = _flip_suspects(pt, kept, p) if centre_method == "flip" else [False] * len(kept)
    for k, b in zip(src, _blobs(kept, pt, _flip_centres(pt, kept, flip, maps_of, g, p), maps_of, g)):
        if b is not None:
            out[k].append(b)
    return out


def _flip_centres(pt: _Patches, kept: list, flip: list, maps_of: list, g: _Geometry, p: DetectionParams) -> list:
    """The flip method's ``(centre_rc, damage_fraction)`` for each suspect with positive
    mass (:func:`_flip_centre`), ``None`` for the others and where it finds the blob
    intact. ``maps_of[i]``: the maps of candidate ``i``'s slice."""
    mass = pt.sums[0].tolist()
    out = []
    for i, (_, reg, _) in enumerate(kept):
        if not flip[i] or not math.isfinite(mass[i]) or mass[i] <= 0:
            out.append(None)
            continue
        bg, peak = pt.local_bg[i], pt.peak[i]
        out.append(_flip_centre(*_flip_patch(pt, i, reg, maps_of[i], g), bg + p.flip_level * (peak - bg), bg, p))
    return out


def _blobs(kept: list, pt: _Patches, flipped: list, maps_of: list, g: _Geometry) -> list[Blob | None]:
    """The :class:`Blob` of each kept candidate, from its patch's sums and its flipped
    centre (``flipped[i]``, or ``None``: the centroid); ``None`` for a candidate without
    positive mass. ``maps_of[i]``: the maps of candidate ``i``'s slice."""
    origins = pt.mosaic.boxes[:, [0, 2]].tolist()
    bboxes = pt.bbox.tolist()
    sr, sc = g.sr, g.sc
    blobs: list[Blob | None] = []
    for i, ((_, reg, score), sums) in enumerate(zip(kept, pt.sums.T.tolist())):
        mass, m10, m01 = sums[:3]
        if not math.isfinite(mass) or mass <= 0:
            blobs.append(None)
            continue
        cy, cx = m01 / mass, m10 / mass  # patch (row, col)
        cov, (vyy, vxx, vxy) = _centroid_spread(cy, cx, sums[3:], maps_of[i].noise_sigma ** 2, mass)
        r0, c0 = origins[i]
        centroid = np.array([cy + r0, cx + c0])
        centre, damage = (centroid, None) if flipped[i] is None else flipped[i]
        bg, peak = pt.local_bg[i], pt.peak[i]
        # Semi-axes of a uniform ellipse with these second moments (mm): a = 2 sqrt(lambda).
        axes, angle = _ellipse_axes(vyy * sr * sr, vxx * sc * sc, vxy * sr * sc)
        by, bx, by1, bx1 = bboxes[i]
        blobs.append(_new_blob(
            centre, centroid, sums[-1] * sr * sc, mass * sr * sc, peak - bg, axes, angle, damage is not None,
            float(damage or 0.0), (r0 + by, c0 + bx, r0 + by1, c0 + bx1), cov, score, math.nan, reg.snr, reg.axes,
            reg.solidity, reg.split, reg.merged, score,
        ))
    return blobs


#: Blob's fields, in order (:func:`_new_blob`).
_BLOB_FIELDS = tuple(Blob.__dataclass_fields__)


def _new_blob(*values) -> Blob:
    """``Blob(*values)`` (every field, in order), by filling its ``__dict__``: Blob has no
    ``__post_init__``, and a frozen dataclass' ``__init__`` sets each of its 19 fields
    through ``object.__setattr__`` (a third of the cost this way; it runs once per blob)."""
    new = object.__new__(Blob)
    new.__dict__.update(zip(_BLOB_FIELDS, values))
    return new


def _flip_suspects(pt: _Patches, kept: list, p: DetectionParams) -> list:
    """Which kept candidates the flip method must look at: cores less solid than
    ``flip_skip_solidity`` whose blob, binarized at ``flip_level`` between the local
    background and the peak inside the measuring mask, fails the quickest screen
    (:func:`_flip_outline`, run here on the mosaic, where the blob's outline is the same
    as in its own patch)."""
    out = []
    above = None
    for i, (_, reg, _) in enumerate(kept):
        bg, peak = pt.local_bg[i], pt.peak[i]
        level = bg + p.flip_level * (peak - bg)
        if reg.solidity >= p.flip_skip_solidity:
            out.append(False)
            continue
        if not level >= bg:  # pixels outside the mask would be "above": the full patch decides
            out.append(True)
            continue
        if above is None:
            above = np.zeros(pt.inner.shape, np.uint8)
            levels = np.array([b + p.flip_level * (t - b) for b, t in zip(pt.local_bg, pt.peak)], np.float32)
            above.ravel()[pt.inner_at] = pt.inner_smooth > levels[pt.inner_box]
        out.append(_flip_outline(pt.mosaic.view(above, i), p) is not None)
    return out


def _flip_patch(pt: _Patches, i: int, reg: _Region, maps: _SliceMaps, g: _Geometry):
    """The flip method's inputs for patch ``i``: its image (float64) and denoised patches
    with a margin of two ring widths around the region's box (clipped to the slice), the
    measuring mask in that patch, and the patch's origin in the slice."""
    rows, cols = maps.image.shape
    pr, pc = g.ring_px
    r0, c0 = max(reg.sl[0].start - 2 * pr, 0), max(reg.sl[1].start - 2 * pc, 0)
    r1, c1 = min(reg.sl[0].stop + 2 * pr, rows), min(reg.sl[1].stop + 2 * pc, cols)
    inner = np.zeros((r1 - r0, c1 - c0), bool)
    m = pt.mosaic.view(pt.inner, i)
    b = pt.mosaic.boxes[i]
    inner[b[0] - r0 : b[0] - r0 + m.shape[0], b[2] - c0 : b[2] - c0 + m.shape[1]] = m
    return maps.image[r0:r1, c0:c1].astype(np.float64), maps.smooth[r0:r1, c0:c1], inner, (r0, c0)


def _centroid_spread(cy: float, cx: float, sums: list, sig2: float, mass: float):
    """Noise covariance of the centroid (pixels^2: ``sigma^2 sum (p - c)(p - c)^T /
    mass^2`` over the measuring mask) and the second moments (row variance, column
    variance, covariance; pixels^2) of the positive part about the centroid, from the raw
    moments of :func:`_patches` (central moments as OpenCV forms them)."""
    p00, p10, p01, p20, p11, p02, b00, b10, b01, b20, b11, b02, _ = sums
    _, mu20, mu11, mu02 = _central(b00, b10, b01, b20, b11, b02)
    dy, dx = b01 / b00 - cy, b10 / b00 - cx
    spread = np.array([[mu02 + b00 * dy * dy, mu11 + b00 * dx * dy], [mu11 + b00 * dx * dy, mu20 + b00 * dx * dx]])
    _, nu20, nu11, nu02 = _central(p00, p10, p01, p20, p11, p02)
    py, px = p01 / p00 - cy, p10 / p00 - cx
    return sig2 * spread / mass**2, (nu02 / p00 + py * py, nu20 / p00 + px * px, nu11 / p00 + px * py)


def _central(m00: float, m10: float, m01: float, m20: float, m11: float, m02: float):
    """``(m00, mu20, mu11, mu02)`` from raw moments, as ``cv2.moments`` computes them."""
    inv = 1.0 / m00 if abs(m00) > _DBL_EPSILON else 0.0
    cx, cy = m10 * inv, m01 * inv
    return m00, m20 - m10 * cx, m11 - m10 * cy, m02 - m01 * cy


def _ellipse_axes(vyy: float, vxx: float, vxy: float) -> tuple[np.ndarray, float]:
    """Semi-axes (major, minor) ``2 sqrt(lambda)`` of the second moments (row variance
    ``vyy``, column variance ``vxx``, covariance ``vxy``) and the major axis' angle,
    degrees from the column axis toward rows."""
    half_tr, det = 0.5 * (vyy + vxx), vyy * vxx - vxy * vxy
    root = math.sqrt(max(half_tr * half_tr - det, 0.0))
    l1, l2 = max(half_tr + root, 0.0), max(half_tr - root, 0.0)
    angle = 0.5 * math.degrees(math.atan2(2.0 * vxy, vxx - vyy))
    return np.array([2.0 * math.sqrt(l1), 2.0 * math.sqrt(l2)]), angle


def _median(v: np.ndarray) -> float:
    """Median of a 1D array (np.partition; a fraction of np.median's overhead)."""
    n = v.size
    part = v.copy()
    part.partition(((n - 1) // 2, n // 2))
    return 0.5 * float(part[(n - 1) // 2] + part[n // 2])


def _centroid(values, rows, cols):
    """Intensity centroid (row, col) of pixel lists (values, their rows and columns);
    ``None`` when there is no (finite, positive) mass."""
    mass = values.sum()
    if not np.isfinite(mass) or mass <= 0:
        return None
    return np.array([(values * rows).sum() / mass, (values * cols).sum() / mass])


def _flip_outline(above: np.ndarray, p: DetectionParams):
    """The flip method's quickest screen: the longest outer pixel outline of the binarized
    blob ``above`` (uint8), or ``None`` when there is none or its deepest convexity
    defect, relative to the blob's size, is below ``flip_defect_ratio`` (intact). Only
    the shape of ``above`` matters, not where it sits in its array."""
    import cv2

    outer, _ = cv2.findContours(above, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not outer:
        return None
    cnt = max(outer, key=len)
    if len(cnt) >= 4:
        try:
            defects = cv2.convexityDefects(cnt, cv2.convexHull(cnt, returnPoints=False))
        except cv2.error:  # self-touching pixel outline: leave it to the finer screen
            depth = np.inf
        else:
            defects = np.zeros((0, 4)) if defects is None else np.asarray(defects).reshape(-1, 4)
            depth = float(defects[:, 3].max()) / 256.0 if len(defects) else 0.0  # fixed point, 1/256 px
        if depth / np.sqrt(max(int(above.sum()), 1)) < p.flip_defect_ratio:
            return None
    return cnt


def _flip_centre(patch, spatch, inner, origin, level, local_bg, p: DetectionParams):
    """The flipping method. Returns ``(centre_rc, damage_fraction)`` or ``None`` if intact.

    Written here (not a library call) because it is the seed paper's own idea: find the
    damaged part as the deficit of the binarized blob against its convex hull, fit an
    ellipse to the intact boundary only, mirror intact intensities through the ellipse
    centre onto the damaged pixels, and take the moments of the repaired blob.

    Parameters
    ----------
    patch : (h, w) ndarray
        Raw intensities (float64) of the candidate's patch (pixel (row, col) of the patch).
    spatch : (h, w) ndarray
        The denoised slice on the same patch (float32).
    inner : (h, w) bool ndarray
        The candidate's measuring mask.
    origin : (row, col)
        Pixel of the slice at patch (0, 0).
    level, local_bg : float
        Binarization level and local background (intensity units of ``spatch``).
    """
    # Only this blob's own measuring pixels: a neighbouring section in the patch must not
    # look like part of it (on isolated blobs nothing above the half level lies outside).
    spatch = np.where(inner, spatch, local_bg)
    above = (spatch > level).astype(np.uint8)
    cnt = _flip_outline(above, p)
    if cnt is None or _flip_outline_solid(spatch, level, p):
        return None
    damage = _flip_deficit(above, cnt, p)
    if damage is None:
        return None
    binary, hull, deficit, frac = damage
    ellipse = _flip_ellipse(binary, deficit, hull, p)
    if ellipse is None:
        return None
    c = _flip_repair(patch, inner, deficit, ellipse, local_bg, p)
    return None if c is None else (c + np.array(origin, float), frac)


def _flip_outline_solid(spatch: np.ndarray, level: float, p: DetectionParams) -> bool:
    """Finer screen (most blobs are intact): the longest sub-pixel iso-contour at the
    binarization level is more solid than ``flip_solidity`` (or there is none)."""
    import cv2
    from skimage.measure import find_contours

    contours = find_contours(spatch, level)
    if not contours:
        return True
    outline = max(contours, key=len).astype(np.float32)
    hull_area = cv2.contourArea(cv2.convexHull(outline))
    return bool(hull_area > 0 and cv2.contourArea(outline) / hull_area > p.flip_solidity)


_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)  # 4-neighbourhood (scipy.ndimage's default)
_SQUARE2 = np.ones((2, 2), np.uint8)


def _binary(op, mask: np.ndarray, kernel: np.ndarray, iterations: int = 1, anchor=(-1, -1)) -> np.ndarray:
    """``cv2.erode`` / ``cv2.dilate`` of a bool mask with zeros beyond the border (as
    ``scipy.ndimage``'s binary morphology, whose results these equal)."""
    import cv2

    return op(mask.view(np.uint8), kernel, anchor=anchor, iterations=iterations, borderType=cv2.BORDER_CONSTANT,
              borderValue=0).view(bool)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``scipy.ndimage.binary_fill_holes``: background not 4-connected to the border is filled."""
    import cv2

    pad = np.ones((mask.shape[0] + 2, mask.shape[1] + 2), np.uint8)  # the background, one pixel all round
    np.logical_not(mask, out=pad[1:-1, 1:-1].view(bool))
    cv2.floodFill(pad, None, (0, 0), 2, 0, 0, 4)
    return mask | (pad[1:-1, 1:-1] == 1)


def _flip_deficit(above: np.ndarray, cnt, p: DetectionParams):
    """The blob (largest 4-connected piece of ``above``, holes filled), its convex hull
    (pixel centres inside the hull of its outline ``cnt``), the deficit between them
    (opened by a 2 x 2 square: a one-pixel staircase along a straight or convex edge is
    not damage) and the deficit's share of the hull; ``None`` when the blob is too small
    or the deficit below ``flip_min_deficit``."""
    import cv2

    binary = _fill_holes(above.view(bool))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(binary.view(np.uint8), connectivity=4, ltype=cv2.CV_32S)
    if n <= 1:
        return None
    if n > 2:  # the largest piece (the first of equal ones, as scipy.ndimage.label numbers them)
        binary = lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if int(binary.sum()) < p.flip_min_area_px:
        return None
    hull = cv2.fillConvexPoly(np.zeros(binary.shape, np.uint8), cv2.convexHull(cnt), 1).view(bool) | binary
    deficit = hull & ~binary
    deficit = _binary(cv2.dilate, _binary(cv2.erode, deficit, _SQUARE2), _SQUARE2, anchor=(0, 0))
    frac = float(deficit.sum()) / float(hull.sum())
    if frac < p.flip_min_deficit:
        return None
    return binary, hull, deficit, frac


def _flip_ellipse(binary: np.ndarray, deficit: np.ndarray, hull: np.ndarray, p: DetectionParams):
    """Ellipse ``(x, y, full axis 1, full axis 2, angle_deg)`` (patch pixels, OpenCV's
    order) fitted to the blob's boundary pixels away from the deficit (its intact
    outline); ``None`` with too few of them or a fit larger than the blob allows."""
    import cv2

    edge = binary & ~_binary(cv2.erode, binary, _CROSS)
    intact = edge & ~_binary(cv2.dilate, deficit, _CROSS, p.flip_near_deficit_px)
    ys, xs = np.nonzero(intact)
    if ys.size < p.flip_min_outline_px:
        return None
    (ex, ey), (ax1, ax2), ang = cv2.fitEllipse(np.stack([xs, ys], axis=1).astype(np.float32))
    if not (np.isfinite(ex) and np.isfinite(ey)) or max(ax1, ax2) > p.flip_max_axis_factor * np.sqrt(hull.sum()):
        return None
    return ex, ey, ax1, ax2, ang


def _flip_repair(patch, inner, deficit, ellipse, local_bg: float, p: DetectionParams) -> np.ndarray | None:
    """Mirror intact intensities through the centre onto the damaged zone (near the
    deficit, inside the fitted ellipse grown by ``flip_rim_px``: a bite reaches past the
    chord that closes the convex hull, so the deficit alone would miss the outer part of
    the missing section) and take the moments of the repaired blob, moving the mirror
    centre until it settles (``flip_iterations``, ``flip_tolerance_px``). The centre,
    patch (row, col), or ``None`` without mass."""
    import cv2
    from scipy import ndimage as ndi

    ex, ey, ax1, ax2, ang = ellipse
    c = np.array([ey, ex], float)  # patch (row, col)
    local_r, local_c = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]]
    t = np.radians(ang)
    dx, dy = local_c - ex, local_r - ey
    xe = dx * np.cos(t) + dy * np.sin(t)
    ye = -dx * np.sin(t) + dy * np.cos(t)
    grown = (xe / (ax1 / 2 + p.flip_rim_px)) ** 2 + (ye / (ax2 / 2 + p.flip_rim_px)) ** 2 <= 1.0
    zone = _binary(cv2.dilate, deficit, _CROSS, p.flip_zone_px) & grown
    meas = inner | _binary(cv2.dilate, grown, _CROSS)  # and the pixel just outside it
    # The mirrored intensities are needed on the zone only (it lies inside the measuring
    # mask: the grown ellipse is): sampled there, written over the zone's measuring pixels.
    rows, cols = local_r[meas], local_c[meas]
    zr, zc, at = local_r[zone], local_c[zone], np.flatnonzero(zone[meas])
    own = patch[zone]
    base = patch[meas] - local_bg
    for _ in range(int(p.flip_iterations)):
        mirrored = ndi.map_coordinates(patch, [2 * c[0] - zr, 2 * c[1] - zc], order=1, mode="nearest")
        take = mirrored > own
        values = base.copy()
        values[at[take]] = mirrored[take] - local_bg
        cen = _centroid(values, rows, cols)
        if cen is None:
            return None
        done = np.abs(cen - c).max() < p.flip_tolerance_px
        c = cen
        if done:
            break
    return c


# ============================================================================ across slices
def continuity_scores(
    detections: Mapping[int, SliceDetections],
    volume,
    tube_radius_mm: float = 3.0,
    params: DetectionParams | None = None,
) -> dict[int, np.ndarray]:
    """How well each blob continues in the neighbouring slices as a straight tube would.

    A tube is a 3D line: its section in slice ``k +- 1`` lies within ``d tan(theta)`` of
    its section in slice ``k`` (``d``: distance between the slices along the normal,
    ``theta`` up to ``max_accept_deg``), moves along the section's own long axis by
    ``d tan(theta)`` where the section's elongation is ``1 / cos(theta)``, keeps its
    size, three consecutive sections are collinear, and in slice ``k +- 2`` the section
    is where the first step points (a winding vessel or a changing fold is not).

    Parameters
    ----------
    detections : mapping slice index -> SliceDetections
        Detections of (some) slices of ``volume`` (blob centres in pixel (row, col) of
        their slice, as :func:`detect_slice` gives them); neighbours are the slices
        ``k - 1`` and ``k + 1`` when present in the mapping. Cheap next to the detection
        (a few array operations per pair of neighbouring slices), so a caller that
        caches per-slice detections can recompute it whenever a slice arrives.
    volume : zframe.volume.Volume
        Slice geometry (``pixel_to_lps``, ``normal``, ``row_dir``, ``col_dir``, LPS mm);
        only read.
    tube_radius_mm : float
        Tube radius, mm (unused; kept for the signature's stability).
    params : DetectionParams, optional
        ``max_accept_deg``, ``continuity_tolerance_mm``, the link widths and
        ``solidity_ref`` (default ``DetectionParams()``).

    Returns
    -------
    dict slice index -> (n_blobs,) ndarray
        Continuity in [0, 1] for each blob of that slice, in ``blobs`` order: the mean
        over the slices ``k +- 1`` and ``k +- 2`` that exist of the best link's quality
        (1 = a section of the same size exactly where a straight tube would put it),
        times a straightness factor when both neighbours are linked. NaN for a slice
        without detected neighbour slices (a single slice).

    Examples
    --------
    Three slices 3 mm apart with one blob each on a line tilted 20 degrees, and a stray
    blob in the middle slice:

    >>> from zframe.volume import Volume
    >>> vol = Volume(np.zeros((3, 64, 64), np.float32), np.array([[0, 0, z] for z in (0., 3., 6.)]),
    ...              np.array([1., 0, 0]), np.array([0, 1., 0]), (0.5, 0.5), 3.0)
    >>> step = 3.0 * np.tan(np.radians(20)) / 0.5            # pixels per slice along columns
    >>> def blob(rc): return Blob(np.array(rc), np.array(rc), 28.3, 1.0, 1.0, np.array([3.2, 3.0]), 0.0)
    >>> dets = {k: SliceDetections([blob([30.0, 20 + k * step])], 0.0, 1.0, 0.0, 0.0) for k in range(3)}
    >>> dets[1] = replace(dets[1], blobs=dets[1].blobs + [blob([50.0, 50.0])])
    >>> s = continuity_scores(dets, vol)
    >>> [bool(s[k][0] > 0.9) for k in range(3)], bool(s[1][1] == 0)
    ([True, True, True], True)
    """
    p = params if params is not None else _DEFAULT_PARAMS
    normal = np.asarray(volume.normal, float)
    level = np.asarray(volume.origins_lps, float) @ normal  # slice positions along the normal, mm
    tubes = {k: _SliceTubes.of(detections[k].blobs, k, volume, p) for k in sorted(int(k) for k in detections)}
    return {k: _continuity_of(k, tubes, level, normal, p) for k in tubes}


@dataclass(frozen=True, eq=False)
class _SliceTubes:
    """What continuity needs of one slice's blobs (LPS mm): centres ``(n, 3)``, core
    elongation (NaN for a damaged section: elongation and direction say nothing for a
    crescent or a bite, "no evidence either way"), area (mm^2) and major-axis direction
    ``(n, 3)``."""

    pts: np.ndarray
    elong: np.ndarray
    areas: np.ndarray
    dirs: np.ndarray

    @classmethod
    def of(cls, blobs, k: int, volume, p: DetectionParams) -> _SliceTubes:
        if not blobs:  # a slice without blobs (a masked-out slice)
            return cls(np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))
        rc = np.array([b.centre_rc for b in blobs], float).reshape(-1, 2)
        pts = np.asarray(volume.pixel_to_lps(k, rc[:, 0], rc[:, 1]), float).reshape(-1, 3)
        ax = np.array([b.core_axes_mm if b.core_axes_mm is not None else b.axes_mm for b in blobs], float).reshape(-1, 2)
        intact = np.array([b.solidity >= p.solidity_ref and not b.damaged for b in blobs], bool)
        elong = np.where(intact, ax[:, 0] / np.maximum(ax[:, 1], 1e-9), np.nan)
        areas = np.maximum(np.array([b.area_mm2 for b in blobs], float), 1e-9)
        # Major-axis direction in LPS (angle_deg: from the column axis toward rows).
        ang = np.radians([b.angle_deg for b in blobs])
        row_dir, col_dir = np.asarray(volume.row_dir, float), np.asarray(volume.col_dir, float)
        return cls(pts, elong, areas, (np.cos(ang)[:, None] * row_dir + np.sin(ang)[:, None] * col_dir).reshape(-1, 3))


def _continuity_of(k: int, tubes: dict, level: np.ndarray, normal: np.ndarray, p: DetectionParams) -> np.ndarray:
    """Continuity (n,) of slice ``k``'s blobs (see :func:`continuity_scores`)."""
    n = len(tubes[k].pts)
    if not any(j in tubes for j in (k - 1, k + 1)):
        return np.full(n, np.nan)
    if n == 0:
        return np.zeros(0)  # what the links give a slice without blobs
    tol = float(p.continuity_tolerance_mm)
    terms, links = [], {}  # one quality (n,) per neighbour slice that exists
    for s in (-1, 1):
        j1, j2 = k + s, k + 2 * s
        if j1 not in tubes:
            continue
        d1 = abs(float(level[j1] - level[k]))
        q1, off1 = _link(tubes[k], tubes[j1], d1, normal, p)
        terms.append(q1)
        links[s] = (q1, off1, d1)
        if j2 in tubes:
            terms.append(_link_two(tubes[k], tubes[j2], q1, off1 * (abs(float(level[j2] - level[k])) / max(d1, 1e-9)),
                                   normal, p))
    qual = np.add.reduce(np.array(terms), axis=0) / len(terms)  # np.mean's arithmetic
    if len(links) == 2 and n:
        # Straightness: the section lies on the chord between its two partners.
        (q1, o1, d1), (q2, o2, d2) = links[-1], links[1]
        w = d2 / max(d1 + d2, 1e-9)
        dev = _norm(w * o1 + (1.0 - w) * o2)
        both = (q1 > 0) & (q2 > 0)
        qual = np.where(both, qual * np.exp(-0.5 * (dev / tol) ** 2), qual)
    return _unit(qual)


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm along the last axis, as ``np.linalg.norm(v, axis=-1)`` computes it
    for real arrays (``sqrt(add.reduce(v * v))``), without its call overhead."""
    return np.sqrt(np.add.reduce(v * v, axis=-1))


def _unit(x: np.ndarray) -> np.ndarray:
    """``x`` clipped to [0, 1] (what ``np.clip(x, 0, 1)`` gives, NaN kept, without its
    call overhead)."""
    return np.minimum(np.maximum(x, 0.0), 1.0)


def _in_plane(a: _SliceTubes, b: _SliceTubes, normal: np.ndarray) -> np.ndarray:
    """In-plane offsets ``(n, m, 3)`` from each blob of ``a`` to each of ``b``, LPS mm."""
    delta = b.pts[None, :, :] - a.pts[:, None, :]
    return delta - (delta @ normal)[..., None] * normal


def _size_term(a: _SliceTubes, b: _SliceTubes, p: DetectionParams) -> np.ndarray:
    """``(n, m)``: partners of about the same size (``continuity_area_log_sd``)."""
    return np.exp(-0.5 * (np.log(a.areas[:, None] / b.areas[None, :]) / p.continuity_area_log_sd) ** 2)


def _link_two(a: _SliceTubes, b: _SliceTubes, q1: np.ndarray, pred: np.ndarray, normal: np.ndarray,
              p: DetectionParams) -> np.ndarray:
    """Two slices away a straight tube is where the first step points (``pred``, (n, 3)):
    the quality of the best blob of ``b`` there, times the first link's ``q1``."""
    if not len(a.pts) or not len(b.pts):
        return np.zeros(len(a.pts))
    dev = _norm(_in_plane(a, b, normal) - pred[:, None, :])
    tol = float(p.continuity_tolerance_mm)
    return q1 * (np.exp(-0.5 * (dev / tol) ** 2) * _size_term(a, b, p)).max(axis=1)


def _link(a: _SliceTubes, b: _SliceTubes, d: float, normal: np.ndarray, p: DetectionParams):
    """Best partner in the neighbouring slice ``b`` (``d`` mm away along the normal) of
    each blob of ``a``: quality (n,) and the in-plane offset to it (n, 3), LPS mm (see
    :func:`continuity_scores`)."""
    n = len(a.pts)
    if not n or not len(b.pts):
        return np.zeros(n), np.zeros((n, 3))
    tol, tan_max = float(p.continuity_tolerance_mm), math.tan(math.radians(p.max_accept_deg))
    delta = _in_plane(a, b, normal)
    dist = _norm(delta)
    # Within reach of a tube crossing at up to max_accept_deg ...
    q_reach = _unit((d * tan_max + tol - dist) / tol)
    # ... with the elongation that crossing angle gives, 1 / cos(atan(dist / d)) ...
    e_exp = np.sqrt(1.0 + (dist / max(d, 1e-6)) ** 2)
    e_mean = np.sqrt(a.elong[:, None] * b.elong[None, :])
    q_el = np.exp(-0.5 * (np.log(e_mean / e_exp) / p.continuity_elongation_log_sd) ** 2)
    # ... stepping along the section's long axis once the step is long enough to show ...
    cosang = np.abs(np.einsum("nmc,nc->nm", delta, a.dirs)) / np.maximum(dist, 1e-9)
    shows = _unit((dist - tol) / tol)
    q_dir = 1.0 - shows * (1.0 - cosang**2)
    unknown = ~np.isfinite(e_mean)  # a damaged section on either side
    q_el, q_dir = np.where(unknown, 1.0, q_el), np.where(np.isfinite(a.elong)[:, None], q_dir, 1.0)
    # ... and of about the same size.
    qual = q_reach * q_el * q_dir * _size_term(a, b, p)
    best = np.argmax(qual, axis=1)
    return qual[np.arange(n), best], delta[np.arange(n), best]


def _ranked(b: Blob, continuity: float, likelihood: float) -> Blob:
    """``dataclasses.replace(b, continuity=..., likelihood=...)`` (a new Blob, ``b``
    unchanged), by copying its fields: Blob has no ``__post_init__`` for replace to run,
    and this is a fraction of replace's cost (it runs once per blob and volume)."""
    new = object.__new__(Blob)
    new.__dict__.update(b.__dict__)
    new.__dict__["continuity"], new.__dict__["likelihood"] = continuity, likelihood
    return new


def rank_detections(
    detections: Mapping[int, SliceDetections],
    continuity: Mapping[int, np.ndarray],
    max_candidates: int | None = None,
    weight: float | None = None,
) -> dict[int, SliceDetections]:
    """Re-rank each slice's blobs by their own score and their cross-slice continuity.

    Parameters
    ----------
    detections : mapping slice index -> SliceDetections
        Per-slice detections (pixel (row, col) of each slice).
    continuity : mapping slice index -> (n_blobs,) ndarray
        :func:`continuity_scores` of those detections (NaN: no evidence).
    max_candidates : int, optional
        Keep at most this many blobs per slice (the rest are listed in ``rejected``).
    weight : float, optional
        ``w`` below; default each slice's ``params.continuity_weight``.

    Returns
    -------
    dict slice index -> SliceDetections
        New detections whose blobs carry their ``continuity`` and are sorted by
        ``Blob.likelihood = score * (1 - w + w * continuity)``, most tube-like first; a
        NaN continuity leaves ``likelihood = score``. The inputs are not changed.
    """
    out = {}
    for k, det in detections.items():
        c = np.asarray(continuity.get(k, np.full(len(det.blobs), np.nan)), float)
        if c.shape != (len(det.blobs),):
            raise ValueError(f"slice {k}: {c.size} continuity values for {len(det.blobs)} blobs")
        w = float(weight if weight is not None else (det.params or DetectionParams()).continuity_weight)
        blobs = [_ranked(b, float(ci), b.score * (1.0 - w + w * float(ci)) if np.isfinite(ci) else b.score)
                 for b, ci in zip(det.blobs, c)]
        blobs.sort(key=lambda b: (-b.likelihood, -b.signal))
        rejected = list(det.rejected)
        if max_candidates is not None and len(blobs) > max_candidates:
            rejected += [(b.centre_rc, f"ranked below the {max_candidates} most tube-like candidates (with continuity)")
                         for b in blobs[max_candidates:]]
            blobs = blobs[:max_candidates]
        out[k] = replace(det, blobs=blobs, rejected=rejected)
    return out


def detect_volume(
    volume,
    tube_radius_mm: float = 3.0,
    centre_method: str = "centroid",
    *,
    slices=None,
    params: DetectionParams | None = _DEFAULT_PARAMS,
) -> dict[int, SliceDetections]:
    """Detect every slice (:func:`detect_slice`, each on its own), then rank the blobs by
    score and cross-slice continuity (:func:`continuity_scores`, :func:`rank_detections`).
    The candidate stages of up to four slices run on one mosaic (faster; each slice's
    detections are still exactly what :func:`detect_slice` gives it).

    Each slice keeps up to twice ``max_candidates`` until continuity is known, then the
    ``max_candidates`` most likely (``Blob.likelihood``).

    Parameters
    ----------
    volume : zframe.volume.Volume
        The slices (``voxels[k]``, pixel (row, col)), their pixel spacing and geometry.
    tube_radius_mm : float
        Nominal tube radius, mm.
    centre_method : {"centroid", "flip"}
        How each blob's centre is measured.
    slices : iterable of int, optional
        Slice indices (0-based) to detect; default all.
    params : DetectionParams, optional
        Thresholds (default ``DetectionParams()``; ``LocalizeParams.detection`` passes
        through here).

    Returns
    -------
    dict slice index -> SliceDetections
        Pixel coordinates (row, col) of each slice; ``Blob.continuity`` filled in.
    """
    p = params if params is not None else _DEFAULT_PARAMS
    wide = replace(p, max_candidates=2 * int(p.max_candidates))
    ks = range(volume.n_slices) if slices is None else [int(k) for k in slices]
    # Each slice's detections are detect_slice's; the slices' candidate stages run together.
    dets = dict(zip(ks, _detect_many([volume.voxels[k] for k in ks], volume.pixel_spacing_mm, tube_radius_mm,
                                     centre_method, wide)))
    dets = {k: replace(d, params=p) for k, d in dets.items()}
    return rank_detections(dets, continuity_scores(dets, volume, tube_radius_mm, p), int(p.max_candidates))
