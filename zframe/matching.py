"""Label candidate blobs with the frame model's tubes: by the slice's pattern, or by a pose.

Stage 3 of the pipeline: blob centres -> tube labels. Two ways:

:func:`match_slice`, the pattern matcher (no pose needed)
    A plane cuts parallel lines in a pattern that is an *affine* image of their
    cross-section in the frame's xy plane (projection along frame z onto the slice). So
    three candidates taken as three parallel tubes fix a 2D affine map, which predicts
    where the other parallel tubes must be; each diagonal tube then must lie on the
    image of the segment between its end points' xy positions. Hypotheses are
    enumerated for all ordered candidate triples and all model triples of parallel
    tubes at once (vectorized), which makes the matcher indifferent to in-plane
    rotation, tolerant of tilt (the affine absorbs the stretch), of extra blobs (they
    are not chosen) and of a missing tube (other model triples are tried too). Nothing
    in it is specific to one frame: any model with three non-collinear parallel tubes
    works (z001's seven tubes, z003's nine).

    The 2D map's orientation sign tells whether frame +z points along the slice normal
    (+1) or against it (-1). A partial pattern can fit several labellings equally (the
    frame's symmetries): the matcher returns one, preferring the orientation and the
    neighbouring slice's labelling it is given; :mod:`zframe.hypotheses` weighs the
    alternatives on the whole stack.
:func:`label_by_pose`
    Given a pose, each tube's predicted crossing of each slice labels the nearest blob
    within tolerance. Also says, for every (slice, tube), why nothing was labelled:
    the crossing is outside the image, near the tube's end, crowded by another tube's
    crossing, or simply has no blob (the evidence :mod:`zframe.hypotheses` weighs).

Coordinates: candidate centres in a slice's in-plane mm ``(u, v)``
(:class:`~zframe.plane.SlicePlane`); model coordinates in frame mm.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations, permutations

import numpy as np

from .geometry import SECTION_COS_FLOOR, FrameModel
from .plane import SlicePlane
from .section_shape import measure_stack_sections, off_shape
from .transform import RigidTransform

__all__ = ["CrossingStatus", "MatchParams", "PoseLabels", "Seeding", "SliceMatch", "agree_orientation", "find_seeds",
           "label_by_pose", "match_slice", "match_stack", "seed_need", "seed_slices", "slice_centres_uv"]


@dataclass(frozen=True)
class MatchParams:
    """Labelling settings (mm unless stated).

    Attributes
    ----------
    tolerance_mm : float
        How far a candidate may lie from where a hypothesis puts its tube. 3 mm: the
        frame's tubes are tens of millimetres apart, and a nominal model can be off by
        about a millimetre on a real frame (as-built errors, gradient non-linearity).
    max_stretch : float
        Largest singular value of the slice pattern's affine map accepted (a slice
        tilted by ``theta`` to the tubes stretches the pattern by ``1 / cos(theta)``;
        1.6 allows about 50 degrees).
    max_candidates : int or None
        Candidates per slice the pattern matcher considers, strongest first (None: the
        number of tubes plus 8). Bounds the enumeration on slices full of anatomy.
    crowd_gap_mm : float
        Beyond twice the tube radius, how close two predicted crossings may be before
        their sections run into one blob (blur and partial-volume rim): such crossings
        are not labelled by a pose, since neither centre would be clean (measured on the
        clinical phantoms: such centres are 1.7-2.9 mm off, the others 0.06 mm).
    end_tilt_deg : float
        A tube crossing the slices within this angle of their normal keeps an unbiased
        in-plane centre when the slab runs past its end (only its brightness drops);
        a more oblique tube's section is cut on one side there, so crossings whose
        section reaches past the tube's end are not labelled by a pose.
    shape_tolerance : float or None
        A blob labelled by a pose must have the section's shape: its intensity second
        moments along and across the tube's in-plane direction within this factor of the
        predicted ones, the expected shape of each tube's section measured from the
        stack's own sections with the nominal model as a prior (:mod:`zframe.section_shape`:
        blur, slice profile and lumen as this scanner shows them). A section cut by the
        slab's edge, a fluid level or a tube end, split by a bubble or merged with a
        neighbour is off-shape and its centre off the axis (on the shipped phantoms such
        centres are 0.4-0.8 mm off, the others 0.02-0.06 mm): not labelled. None: no check.
    section_rim_mm : float
        A crossing is inside the image when its elongated section plus this rim (blur
        and partial volume, mm) and one more pixel stay inside it.
    seed_min_tubes : int or None
        Tubes a slice's pattern must show (one diagonal among them) to seed the search;
        None: the model's tube count minus 2, at least 4.
    seed_min_partial : int
        When fewer than two slices meet ``seed_min_tubes``, partial views showing this
        many tubes (one diagonal among them) seed too: four is the fewest that fix a
        slice's pattern (three parallel tubes fix the affine map, a diagonal its height).
    relabel_rounds : int
        Relabel-by-the-pose and refit rounds at most (:func:`zframe.refine.refine`; they
        stop when the labels settle).
    """

    tolerance_mm: float = 3.0
    max_stretch: float = 1.6
    max_candidates: int | None = None
    crowd_gap_mm: float = 2.0
    end_tilt_deg: float = 3.0
    shape_tolerance: float | None = 1.33
    section_rim_mm: float = 1.0
    seed_min_tubes: int | None = None
    seed_min_partial: int = 4
    relabel_rounds: int = 4

    def __post_init__(self):
        for name in ("tolerance_mm", "max_stretch", "crowd_gap_mm", "end_tilt_deg"):
            if not _number_above(getattr(self, name), 0.0, strict=True):
                raise ValueError(f"MatchParams.{name} must be a positive finite number, got {getattr(self, name)!r}")
        if self.max_stretch < 1:
            raise ValueError("MatchParams.max_stretch must be at least 1")
        if self.shape_tolerance is not None and not _number_above(self.shape_tolerance, 1.0, strict=True):
            raise ValueError("MatchParams.shape_tolerance must be a number > 1 or None")
        if not _number_above(self.section_rim_mm, 0.0):
            raise ValueError("MatchParams.section_rim_mm must be a non-negative finite number")
        for name, low, optional in (("max_candidates", 3, True), ("seed_min_tubes", 3, True),
                                    ("seed_min_partial", 3, False), ("relabel_rounds", 1, False)):
            v = getattr(self, name)
            if not (v is None and optional) and not (isinstance(v, int) and v >= low):
                raise ValueError(f"MatchParams.{name} must be an integer >= {low}{' or None' if optional else ''}, "
                                 f"got {v!r}")


def _number_above(v, low: float, strict: bool = False) -> bool:
    """A finite real number (not a bool) at least (``strict``: above) ``low``."""
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
    return bool(ok and (v > low if strict else v >= low))


@dataclass(frozen=True)
class SliceMatch:
    """Tube labels of one slice's candidates from the pattern matcher.

    Attributes
    ----------
    assignment : tuple of (int or None)
        For each model tube (model order), the index of its candidate, or ``None``.
    affine : (2, 3) ndarray
        Frame xy (mm) -> in-plane slice coordinates (mm) map of the parallel tubes.
    orientation : int
        +1 when frame +z points along the slice normal, -1 against it.
    residual_mm : float
        RMS distance of matched parallel tubes to the refined affine prediction and of
        matched diagonals to their predicted segment, mm.
    """

    assignment: tuple
    affine: np.ndarray
    orientation: int
    residual_mm: float

    @property
    def n_matched(self) -> int:
        return sum(a is not None for a in self.assignment)

    def n_diagonals(self, frame: FrameModel) -> int:
        return sum(a is not None and not frame.tubes[i].is_parallel for i, a in enumerate(self.assignment))


#: Tie-breaks between pattern hypotheses that match the same number of tubes. They
#: only order equal counts (together they stay below 0.03, far below one tube): the
#: preferred orientation first, then the most compact fit (per mm of the summed
#: distances of the parallel tubes, each capped at the tolerance), then, given a
#: neighbouring slice's affine, the smallest mean shift from its prediction (per mm,
#: capped at 9 mm).
_TIE_ORIENTATION = 0.01
_TIE_COMPACT_PER_MM = 1e-4
_TIE_HINT_PER_MM = 1e-3
_TIE_HINT_CAP_MM = 9.0


def _parallel_xy(frame: FrameModel, idx) -> np.ndarray:
    """xy (frame mm) where the parallel tubes ``idx`` meet the plane through the frame
    centre: their projection along frame z (exact for tubes along z, the best single
    point for a calibrated tube tilted by a fraction of a degree)."""
    z = frame.centre[2]
    s, d = frame.starts[idx], frame.directions[idx]
    return (s + ((z - s[:, 2]) / d[:, 2])[:, None] * d)[:, :2]


def _affine_from_triples(model3: np.ndarray, image3: np.ndarray) -> np.ndarray:
    """Batched exact 2D affine maps: model3 (3, 2) -> image3 (T, 3, 2). Returns (T, 2, 3).

    ``inv(m) @ image3`` written out term by term (``einsum("ij,tjk->tik")``'s sums in its
    order, so the same bits, at half its cost)."""
    inv = np.linalg.inv(np.hstack([model3, np.ones((3, 1))]))
    at = (inv[None, :, 0, None] * image3[:, None, 0, :] + inv[None, :, 1, None] * image3[:, None, 1, :]
          + inv[None, :, 2, None] * image3[:, None, 2, :])
    return np.transpose(at, (0, 2, 1))


def _map_points(aff: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points ``xy`` ``(P, 2)`` under each affine map ``aff`` ``(T, 2, 3)``: ``(T, P, 2)``
    (``einsum("tij,pj->tpi", aff[:, :, :2], xy) + aff[:, None, :, 2]`` term by term: the
    same bits)."""
    return (aff[:, None, :, 0] * xy[None, :, None, 0] + aff[:, None, :, 1] * xy[None, :, None, 1]) + aff[:, None, :, 2]


def _segment_distance(points, a, b):
    """Distances (T, d, n) and parameters t of points (n, 2) to segments a, b (T, d, 2)."""
    ab = b - a
    ab2 = np.maximum((ab**2).sum(-1), 1e-12)
    ap = points[None, None, :, :] - a[:, :, None, :]
    t = (ap * ab[:, :, None, :]).sum(-1) / ab2[:, :, None]
    tc = np.clip(t, 0.0, 1.0)
    closest = a[:, :, None, :] + tc[..., None] * ab[:, :, None, :]
    return np.linalg.norm(points[None, None] - closest, axis=-1), t


def match_slice(
    centres_mm: np.ndarray,
    frame: FrameModel,
    params: MatchParams = MatchParams(),
    prefer_orientation: int = +1,
    hint_affine: np.ndarray | None = None,
) -> SliceMatch | None:
    """Label one slice's candidate centres with the frame's tubes, from the pattern alone.

    Parameters
    ----------
    centres_mm : (n, 2) ndarray
        Candidate centres in the slice's in-plane mm ``(u, v)``, strongest first (only the
        first ``params.max_candidates`` are considered).
    frame : FrameModel
    params : MatchParams
    prefer_orientation : {+1, -1}
        Orientation kept when both explain the slice equally well (symmetric frames).
    hint_affine : (2, 3) ndarray, optional
        A neighbouring slice's affine. When it alone labels every tube with the preferred
        orientation, the enumeration is skipped (parallel slices see the parallel tubes
        at the same place); otherwise it breaks ties toward the same labelling.

    Returns
    -------
    SliceMatch or None
        ``None`` when no hypothesis matches at least three tubes.

    Examples
    --------
    >>> from zframe.geometry import load_frame
    >>> frame = load_frame("z001")
    >>> pts = frame.crossings_frame([0, 0, 5.0], [0, 0, 1])[:, :2]   # an ideal slice
    >>> rng = np.random.default_rng(1); order = rng.permutation(7)
    >>> m = match_slice(pts[order], frame)
    >>> [int(order[i]) for i in m.assignment] == list(range(7)), m.orientation
    (True, 1)
    """
    pts = np.asarray(centres_mm, float).reshape(-1, 2)
    cap = params.max_candidates if params.max_candidates is not None else len(frame.tubes) + 8
    pts = pts[:cap]
    n = len(pts)
    tol = params.tolerance_mm
    pat = _pattern(frame)
    par_idx, diag_idx = pat.par_idx, pat.diag_idx
    if n < 3:
        return None
    hint = None if hint_affine is None else np.asarray(hint_affine, float)
    if hint is not None:
        guess = _refine(pts, frame, par_idx, diag_idx, hint, tol)
        if guess is not None and guess.n_matched == len(frame.tubes) and guess.orientation == prefer_orientation:
            return guess
    par_xy = pat.par_xy
    cand = np.array(list(permutations(range(n), 3)))  # (T, 3)
    best = None
    for model_triple in combinations(range(len(par_idx)), 3):
        m3 = par_xy[list(model_triple)]
        if abs(np.linalg.det(np.hstack([m3, np.ones((3, 1))]))) < 1e-6:
            continue
        scored = _best_of_triple(pts, _affine_from_triples(m3, pts[cand]), frame, par_xy, diag_idx, params,
                                 prefer_orientation, hint)
        if scored is None:
            continue
        value, aff, complete = scored
        if best is None or value > best[0]:
            best = (value, aff)
        if complete:
            break  # every tube explained: other model triples cannot do better
    if best is None:
        return None
    return _refine(pts, frame, par_idx, diag_idx, best[1], tol)


#: Relative margin (of the larger singular value) within which the closed-form singular
#: values of :func:`_plausible_stretch` are not trusted to fall on the same side of a
#: limit as LAPACK's: those maps are decided by ``numpy.linalg.svd`` itself. Both are
#: within a few ulps (about 1e-15 relative) of the exact values, so 1e-9 is far wider
#: than any disagreement could be.
_STRETCH_EXACT_MARGIN = 1e-9


def _plausible_stretch(m: np.ndarray, max_stretch: float) -> np.ndarray:
    """Which of the 2 x 2 maps ``m`` ``(T, 2, 2)`` stretch by at most ``max_stretch``
    and shrink by at most ``1 / max_stretch`` (largest singular value <= max_stretch,
    smallest >= its inverse): the same mask as ``numpy.linalg.svd``'s singular values
    give, at a fraction of its cost (one LAPACK call per map).

    The singular values of ``[[a, b], [c, d]]`` are ``q + r`` and ``|q - r|`` with
    ``q = |((a + d) / 2, (c - b) / 2)|`` and ``r = |((a - d) / 2, (c + b) / 2)|``; a map
    whose value lies within ``_STRETCH_EXACT_MARGIN`` of a limit is decided by
    ``numpy.linalg.svd``, so the mask is LAPACK's exactly.

    >>> rng = np.random.default_rng(3); m = rng.normal(size=(500, 2, 2))
    >>> sv = np.linalg.svd(m, compute_uv=False)
    >>> bool(np.array_equal(_plausible_stretch(m, 1.6), (sv[:, 0] <= 1.6) & (sv[:, 1] >= 1 / 1.6)))
    True
    """
    a, b, c, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
    q = np.hypot(0.5 * (a + d), 0.5 * (c - b))
    r = np.hypot(0.5 * (a - d), 0.5 * (c + b))
    big, small = q + r, np.abs(q - r)
    lo = 1.0 / max_stretch
    ok = (big <= max_stretch) & (small >= lo)
    slack = _STRETCH_EXACT_MARGIN * np.maximum(big, 1.0)
    unsure = (np.abs(big - max_stretch) <= slack) | (np.abs(small - lo) <= slack) | ~np.isfinite(big)
    if unsure.any():
        sv = np.linalg.svd(m[unsure], compute_uv=False)
        ok[unsure] = (sv[:, 0] <= max_stretch) & (sv[:, 1] >= lo)
    return ok


def _best_of_triple(pts, aff, frame: FrameModel, par_xy, diag_idx, params: MatchParams, prefer_orientation: int,
                    hint) -> tuple[float, np.ndarray, bool] | None:
    """The best of the affine maps ``aff`` ``(T, 2, 3)`` (frame xy mm -> slice uv mm, one
    per candidate triple taken as one model triple): its score (tubes within tolerance
    plus the tie-breaks), the map, and whether it explains every tube with the preferred
    orientation. None when no map's stretch is plausible."""
    tol = params.tolerance_mm
    ok = _plausible_stretch(aff[:, :, :2], params.max_stretch)
    if not ok.any():
        return None
    aff = aff[ok]
    det = np.linalg.det(aff[:, :, :2])
    pred_par = _map_points(aff, par_xy)  # (T, P, 2)
    dpar = np.linalg.norm(pred_par[:, :, None, :] - pts[None, None], axis=-1)  # (T, P, n)
    score = (dpar.min(-1) < tol).sum(-1).astype(float)
    if diag_idx:
        pat = _pattern(frame)
        d_start, d_end = pat.diag_start, pat.diag_end
        a = _map_points(aff, d_start)
        b = _map_points(aff, d_end)
        dd, tt = _segment_distance(pts, a, b)
        # Stay clear of the segment ends: those are the parallel tubes themselves.
        margin = tol / np.maximum(np.linalg.norm(b - a, axis=-1), 1e-9)[..., None]
        dd = np.where((tt > margin) & (tt < 1 - margin), dd, np.inf)
        score = score + (dd.min(-1) < tol).sum(-1)
    # Orientation preference and compactness break ties between equal counts.
    tie = (_TIE_ORIENTATION * (np.sign(det) == prefer_orientation)
           - _TIE_COMPACT_PER_MM * dpar.min(-1).clip(max=tol).sum(-1))
    if hint is not None:
        shift = np.linalg.norm(pred_par - (par_xy @ hint[:, :2].T + hint[:, 2])[None], axis=-1)
        tie = tie - _TIE_HINT_PER_MM * np.minimum(shift.mean(-1), _TIE_HINT_CAP_MM)
    j = int(np.argmax(score + tie))
    complete = bool(score[j] == len(frame.tubes) and np.sign(det[j]) == prefer_orientation)
    return score[j] + tie[j], aff[j], complete


@dataclass(frozen=True, eq=False)
class _Pattern:
    """A frame's constants for the pattern matcher: parallel and diagonal tube indices,
    the parallel tubes' xy at the frame centre, the diagonals' end points' xy (frame mm)."""

    par_idx: list
    diag_idx: list
    par_xy: np.ndarray
    diag_start: np.ndarray
    diag_end: np.ndarray


@lru_cache(maxsize=16)
def _pattern(frame: FrameModel) -> _Pattern:
    par = [i for i, t in enumerate(frame.tubes) if t.is_parallel]
    diag = [i for i, t in enumerate(frame.tubes) if not t.is_parallel]
    return _Pattern(par, diag, _parallel_xy(frame, par), frame.starts[diag, :2].reshape(-1, 2),
                    frame.ends[diag, :2].reshape(-1, 2))


def _greedy_pairs(d: np.ndarray, tol: float):
    """``(row, column, distance)`` of a distance matrix, nearest first, below ``tol``."""
    order = np.argsort(d, axis=None)
    dist = d.ravel()[order]
    n = int(np.searchsorted(dist, tol, side="left"))  # d < tol (NaN and inf sort last)
    rows, cols = np.divmod(order[:n], d.shape[1])
    return zip(rows.tolist(), cols.tolist(), dist[:n].tolist())


def _least_squares_affine(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The ``(2, 3)`` affine map of least squares from ``src`` ``(m, 3)`` (xy, 1) onto
    ``dst`` ``(m, 2)``: the normal equations, or the minimum-norm solution when they are
    singular (collinear points)."""
    try:
        return np.linalg.solve(src.T @ src, src.T @ dst).T
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(src, dst, rcond=None)[0].T


def _refine(pts, frame, par_idx, diag_idx, aff, tol) -> SliceMatch | None:
    """Assign greedily from one hypothesis, refit the affine on all matched parallels."""
    pat = _pattern(frame)
    par_xy = pat.par_xy
    assignment: list = [None] * len(frame.tubes)
    used: set[int] = set()
    residuals: list[float] = []
    for _ in range(2):
        assignment = [None] * len(frame.tubes)
        used = set()
        residuals = []
        pred = par_xy @ aff[:, :2].T + aff[:, 2]
        d = np.linalg.norm(pred[:, None, :] - pts[None], axis=-1)
        for p, c, dist in _greedy_pairs(d, tol):
            if assignment[par_idx[p]] is not None or c in used:
                continue
            assignment[par_idx[p]] = c
            used.add(c)
            residuals.append(dist)
        matched = [(k, assignment[i]) for k, i in enumerate(par_idx) if assignment[i] is not None]
        if len(matched) >= 3:
            src = np.hstack([par_xy[[k for k, _ in matched]], np.ones((len(matched), 1))])
            aff = _least_squares_affine(src, pts[[c for _, c in matched]])
    if diag_idx:
        a = pat.diag_start @ aff[:, :2].T + aff[:, 2]  # (D, 2)
        b = pat.diag_end @ aff[:, :2].T + aff[:, 2]
        dd, tt = _segment_distance(pts, a[None], b[None])
        dd, tt = dd[0], tt[0]  # (D, n)
        margin = tol / np.maximum(np.linalg.norm(b - a, axis=-1), 1e-9)[:, None]
        dd = np.where((tt > margin) & (tt < 1 - margin), dd, np.inf)
        for row, i in enumerate(diag_idx):
            order = np.argsort(dd[row])
            for c, dist in zip(order.tolist(), dd[row][order].tolist()):
                if dist >= tol:
                    break
                if c in used:
                    continue
                assignment[i] = c
                used.add(c)
                residuals.append(dist)
                break
    if sum(a is not None for a in assignment) < 3:
        return None
    orientation = int(np.sign(np.linalg.det(aff[:, :2]))) or 1
    rms = float(np.sqrt(np.mean(np.square(residuals)))) if residuals else 0.0
    return SliceMatch(tuple(assignment), aff, orientation, rms)


# ---------------------------------------------------------------------- a stack's patterns


@dataclass(frozen=True, eq=False)
class Seeding:
    """The pattern stage over a stack of slices: what starts the search.

    Attributes
    ----------
    matches : mapping slice -> SliceMatch
        Each slice's pattern labels (slices where the matcher found one).
    seeds : tuple of int
        Slices whose patterns are clear enough to seed the search (:func:`seed_slices`).
    labels : mapping slice -> tuple
        The seeds' labels (blob index per model tube, or None) that agree on the
        frame's orientation; a seed seen mirrored is re-matched with the majority's
        orientation, or left out (``mirrored``).
    mirrored : tuple of int
        Seeds left out because their pattern was seen mirrored.
    """

    matches: Mapping[int, SliceMatch]
    seeds: tuple
    labels: Mapping[int, tuple]
    mirrored: tuple = ()

    def __bool__(self) -> bool:
        return bool(self.seeds)


def slice_centres_uv(plane: SlicePlane, detections) -> np.ndarray:
    """``(n, 2)`` in-plane mm ``(u, v)`` of a slice's candidate centres, in their order."""
    return plane.pixel_to_uv(np.array([b.centre_rc for b in detections.blobs]))


def match_stack(planes: Mapping[int, SlicePlane], detections: Mapping, frame: FrameModel,
                params: MatchParams = MatchParams()) -> dict[int, SliceMatch]:
    """Pattern-match each slice (ascending), the last clear neighbour's affine as a hint."""
    out = {}
    last = None
    for k in sorted(planes):
        blobs = detections[k].blobs
        if len(blobs) < 3:
            continue
        m = match_slice(slice_centres_uv(planes[k], detections[k]), frame, params, hint_affine=last)
        if m is None:
            continue
        out[k] = m
        if m.n_matched >= len(frame.tubes) - 1:
            last = m.affine
    return out


def seed_need(frame: FrameModel, params: MatchParams = MatchParams()) -> int:
    """Tubes a slice must show to seed the search (``seed_min_tubes``; default the
    model's tube count minus 2, at least 4)."""
    return params.seed_min_tubes if params.seed_min_tubes is not None else max(4, len(frame.tubes) - 2)


def seed_slices(matches: Mapping[int, SliceMatch], frame: FrameModel, params: MatchParams = MatchParams()) -> list[int]:
    """Slices whose patterns show :func:`seed_need` tubes, one diagonal among them; when
    fewer than two do, partial views of ``seed_min_partial`` tubes seed too."""
    need = seed_need(frame, params)
    seeds = [k for k, m in matches.items() if m.n_matched >= need and m.n_diagonals(frame) > 0]
    if len(seeds) >= 2 or not matches:
        return sorted(seeds)
    relaxed = [k for k, m in matches.items() if m.n_matched >= params.seed_min_partial and m.n_diagonals(frame) > 0]
    return sorted(set(seeds) | set(relaxed))


def agree_orientation(seeds, matches: Mapping[int, SliceMatch], planes: Mapping[int, SlicePlane], detections,
                      frame: FrameModel, params: MatchParams = MatchParams()) -> dict[int, tuple]:
    """Seed labels that agree on the frame's orientation (the majority's); the odd ones
    re-matched with the majority's orientation, or left out."""
    votes = [matches[k].orientation for k in seeds]
    major = 1 if votes.count(1) >= votes.count(-1) else -1
    labels = {}
    for k in seeds:
        m = matches[k]
        if m.orientation != major:
            m2 = match_slice(slice_centres_uv(planes[k], detections[k]), frame, params, prefer_orientation=major)
            if m2 is None or m2.orientation != major or m2.n_matched < m.n_matched:
                continue
            m = m2
        labels[k] = m.assignment
    return labels


def find_seeds(planes: Mapping[int, SlicePlane], detections: Mapping, frame: FrameModel,
               params: MatchParams = MatchParams()) -> Seeding:
    """The pattern stage: :func:`match_stack`, :func:`seed_slices`, :func:`agree_orientation`.
    Falsy when no slice seeds the search."""
    matches = match_stack(planes, detections, frame, params)
    seeds = seed_slices(matches, frame, params)
    labels = agree_orientation(seeds, matches, planes, detections, frame, params) if seeds else {}
    return Seeding(matches, tuple(seeds), labels, tuple(sorted(set(seeds) - set(labels))))


# ---------------------------------------------------------------------- by pose


class CrossingStatus:
    """Why a (slice, tube) crossing was or was not labelled by a pose (string constants)."""

    SEEN = "seen"          #: a blob was labelled
    NO_BLOB = "no blob"    #: should be visible, but no candidate within tolerance
    OUTSIDE = "outside"    #: outside the image (or too close to its edge to be whole)
    END = "tube end"       #: the slab reaches past the tube's end: the section is cut
    CROWDED = "crowded"    #: another tube's section runs into it
    MISSHAPEN = "off-shape"  #: a blob is there, but not the section's shape (cut, split, merged)
    PARALLEL = "in plane"  #: the tube runs along the slice


@dataclass(frozen=True)
class PoseLabels:
    """One slice labelled by a pose.

    Attributes
    ----------
    assignment : tuple of (int or None)
        For each model tube, the index of its blob, or None.
    status : tuple of str
        For each model tube, a :class:`CrossingStatus` value.
    predicted_rc : (n_tubes, 2) ndarray
        Where the pose puts each tube's crossing of the slice's centre plane, pixels
        (row, column); NaN for tubes in the plane.
    """

    assignment: tuple
    status: tuple
    predicted_rc: np.ndarray


def section_extent_mm(frame: FrameModel, pose: RigidTransform, plane: SlicePlane, thickness_mm: float):
    """For each tube: the crossing of its posed axis with the slice's centre plane (LPS),
    the crossing's position along the tube from its start (mm), and how far along the
    tube the slab's section reaches on either side of it (mm).

    A slab of thickness ``T`` cuts a tube at angle ``theta`` to its normal over
    ``T / (2 cos theta) + r tan theta`` on each side of the centre-plane crossing: the
    section is whole only when that stays inside the tube's two ends.
    """
    starts = pose.apply(frame.starts)
    dirs = pose.apply_vector(frame.directions)
    cross = plane.line_crossings_lps(starts, dirs)
    along = ((cross - starts) * dirs).sum(1)
    cos_t = np.abs(dirs @ plane.normal).clip(1e-6, 1.0)
    tan_t = np.sqrt(np.maximum(1.0 - cos_t**2, 0.0)) / cos_t
    reach = thickness_mm / (2.0 * cos_t) + frame.radii_mm * tan_t
    return cross, along, reach


def label_by_pose(
    planes: Mapping[int, SlicePlane],
    detections: Mapping,
    frame: FrameModel,
    pose: RigidTransform,
    thickness_mm: float,
    params: MatchParams = MatchParams(),
) -> dict[int, PoseLabels]:
    """Label every slice's blobs by where ``pose`` puts the tubes.

    Parameters
    ----------
    planes : mapping slice -> SlicePlane
    detections : mapping slice -> SliceDetections
    frame : FrameModel
    pose : RigidTransform
        frame -> LPS, mm.
    thickness_mm : float
        Slice thickness (decides whether a section near a tube's end is whole).
    params : MatchParams
        ``tolerance_mm``, ``crowd_gap_mm``, ``end_tilt_deg``, ``section_rim_mm`` and
        ``shape_tolerance`` are used.

    Returns
    -------
    dict slice -> PoseLabels
        Only the slices in ``planes``; each candidate is labelled at most once, nearest
        first.
    """
    ks = list(planes)
    if not ks:
        return {}
    g = _crossing_geometry([planes[k] for k in ks], frame, pose, thickness_mm, params)
    blobs = [detections[k].blobs if detections.get(k) is not None else () for k in ks]
    status = g.status.copy()
    assignment = np.full(status.shape, -1, int)
    _assign_nearest_stack(g, blobs, [planes[k] for k in ks], status, assignment, params.tolerance_mm)
    if params.shape_tolerance is not None:
        # The expected shape is measured from the stack's own sections (zframe.section_shape).
        sections = measure_stack_sections(range(len(ks)), [[None if c < 0 else c for c in row]
                                                           for row in assignment.tolist()], blobs, frame, pose,
                                          [planes[k] for k in ks])
        for i, bad in off_shape(sections, thickness_mm, params.shape_tolerance)[0].items():
            for t in bad:
                assignment[i, t] = -1
                status[i, t] = CrossingStatus.MISSHAPEN
    return {k: PoseLabels(tuple(None if c < 0 else c for c in assignment[i].tolist()), tuple(status[i]),
                          g.pred_rc[i]) for i, k in enumerate(ks)}


def _assign_nearest_stack(g, blobs: list, planes: list, status: np.ndarray, assignment: np.ndarray,
                          tol: float) -> None:
    """Label each crossing still free (``NO_BLOB``) with the nearest unused candidate of
    its slice within ``tol`` mm, nearest pairs first (in place; ``assignment`` ``(K, T)``
    of blob indices, -1 for none). The slices are independent: one pass over all their
    pairs, in order of distance, is each slice's own greedy order."""
    n_c = max((len(b) for b in blobs), default=0)
    if n_c == 0:
        return
    cand = np.full((len(blobs), n_c, 2), np.nan)
    for i, (b, p) in enumerate(zip(blobs, planes)):
        if len(b):
            sr, sc = p.spacing_mm
            rc = np.array([x.centre_rc for x in b], float)
            cand[i, :len(b), 0], cand[i, :len(b), 1] = rc[:, 1] * sc, rc[:, 0] * sr
    d = np.sqrt(((g.uv[:, :, None, :] - cand[:, None, :, :]) ** 2).sum(-1))  # (K, T, C)
    d[status != CrossingStatus.NO_BLOB] = np.inf
    d[~np.isfinite(d)] = np.inf
    order = np.argsort(d, axis=None, kind="stable")
    dist = d.ravel()[order]
    n = int(np.searchsorted(dist, tol, side="right"))  # d <= tol
    ks, rest = np.divmod(order[:n], d.shape[1] * d.shape[2])
    ts, cs = np.divmod(rest, d.shape[2])
    taken = set()
    for k, t, c in zip(ks.tolist(), ts.tolist(), cs.tolist()):
        if assignment[k, t] < 0 and (k, c) not in taken:
            assignment[k, t] = c
            taken.add((k, c))
            status[k, t] = CrossingStatus.SEEN


@dataclass(frozen=True, eq=False)
class _Crossings:
    """Where the posed tubes cross a stack's slices (``K`` slices, ``T`` tubes): in-plane
    mm ``uv`` ``(K, T, 2)``, pixels ``pred_rc``, ``|cos|`` of each tube to each normal
    ``(K, T)``, the posed directions ``dirs`` ``(T, 3)`` and the status of each crossing
    before any blob is labelled (``(K, T)`` of :class:`CrossingStatus` strings)."""

    uv: np.ndarray
    pred_rc: np.ndarray
    cos: np.ndarray
    dirs: np.ndarray
    status: np.ndarray


def _crossing_geometry(planes: list, frame: FrameModel, pose: RigidTransform, thickness_mm: float,
                       params: MatchParams) -> _Crossings:
    """Every (slice, tube) crossing at once (see :func:`section_extent_mm` for the
    section's reach past the crossing)."""
    starts = pose.apply(frame.starts)  # (T, 3)
    dirs = pose.apply_vector(frame.directions)
    origin = np.array([p.origin_lps for p in planes])  # (K, 3)
    normal = np.array([p.normal for p in planes])
    u_dir, v_dir = np.array([p.u_dir for p in planes]), np.array([p.v_dir for p in planes])
    spacing = np.array([p.spacing_mm for p in planes], float)  # (K, 2): row, column
    shape = np.array([p.shape for p in planes], float)
    denom = normal @ dirs.T  # (K, T)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((origin * normal).sum(1)[:, None] - normal @ starts.T) / denom
    cross = starts[None] + lam[..., None] * dirs[None]  # (K, T, 3)
    cross[np.abs(denom) < 1e-12] = np.nan
    along = ((cross - starts[None]) * dirs[None]).sum(-1)
    cos_c = np.abs(denom).clip(1e-6, 1.0)
    tan_t = np.sqrt(np.maximum(1.0 - cos_c**2, 0.0)) / cos_c
    reach = thickness_mm / (2.0 * cos_c) + frame.radii_mm[None] * tan_t
    rel = cross - origin[:, None]
    uv = np.stack([(rel * u_dir[:, None]).sum(-1), (rel * v_dir[:, None]).sum(-1)], axis=-1)  # (K, T, 2)
    pred_rc = np.stack([uv[..., 1] / spacing[:, None, 0], uv[..., 0] / spacing[:, None, 1]], axis=-1)
    cos_t = np.abs(denom)
    tilted = cos_t < np.cos(np.radians(params.end_tilt_deg))
    margin = np.where(tilted, reach, 0.0)
    lengths = np.array([t.length_mm for t in frame.tubes])
    in_tube = (along >= margin) & (along <= lengths[None] - margin)
    radii = frame.radii_mm
    extent_px = ((radii[None] / np.maximum(cos_t, SECTION_COS_FLOOR) + params.section_rim_mm)
                 / spacing.min(1)[:, None] + 1.0)
    with np.errstate(invalid="ignore"):
        inside = ((pred_rc[..., 0] >= extent_px) & (pred_rc[..., 0] <= shape[:, None, 0] - 1 - extent_px)
                  & (pred_rc[..., 1] >= extent_px) & (pred_rc[..., 1] <= shape[:, None, 1] - 1 - extent_px))
    gap = np.linalg.norm(uv[:, :, None] - uv[:, None], axis=-1)  # (K, T, T)
    gap[:, np.arange(len(radii)), np.arange(len(radii))] = np.inf
    crowded = (gap < (radii[:, None] + radii[None, :]) + params.crowd_gap_mm).any(-1)
    status = np.full(denom.shape, CrossingStatus.NO_BLOB, dtype=object)
    status[crowded] = CrossingStatus.CROWDED
    status[~in_tube] = CrossingStatus.END
    status[~inside] = CrossingStatus.OUTSIDE
    status[~np.isfinite(cross).all(-1)] = CrossingStatus.PARALLEL
    return _Crossings(uv, pred_rc, cos_t, dirs, status)
