"""Match the candidates of one slice to the frame model's tubes, by the frame's geometry.

Stage 3 of the pipeline: blob centres (in-plane mm of one slice) -> tube labels.

Why this works for any pose and any model with at least three non-collinear tubes
along frame z: a plane cuts parallel lines in a pattern that is an *affine* image of
their cross-section in the frame's xy plane (projection along frame z onto the slice).
So three candidates taken as three parallel tubes fix a 2D affine map, which predicts
where the other parallel tubes must be; each diagonal tube then must lie on the image
of the segment between its end points' xy positions. Hypotheses are enumerated for
all ordered candidate triples at once (vectorized), which makes the matcher
indifferent to in-plane rotation, tolerant of tilt (the affine absorbs the stretch),
of extra blobs (they are simply not chosen) and of a missing tube (other model
triples are tried too).

The 2D map's orientation sign tells whether frame +z points along the slice normal
(+1) or against it (-1). For frames with a symmetry (z001 is unchanged by a 180 degree
turn about its y axis) both signs explain the slice equally well; the matcher then
prefers +1 and the localizer resolves the twin with a direction hint.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations, permutations

import numpy as np

from .geometry import FrameModel

__all__ = ["SliceMatch", "match_slice"]


@dataclass(frozen=True)
class SliceMatch:
    """Tube labels of one slice's candidates.

    Attributes
    ----------
    assignment : list[int | None]
        For each model tube (model order), the index of its candidate, or ``None``.
    affine : (2, 3) ndarray
        Frame xy (mm) -> in-plane slice coordinates (mm) map found for the parallel tubes.
    orientation : int
        +1 when frame +z points along the slice normal, -1 against it.
    residual_mm : float
        RMS distance of matched parallel tubes to the refined affine prediction and of
        matched diagonals to their predicted segment, mm.
    """

    assignment: list
    affine: np.ndarray
    orientation: int
    residual_mm: float

    @property
    def n_matched(self) -> int:
        return sum(a is not None for a in self.assignment)


def _affine_from_triples(model3: np.ndarray, image3: np.ndarray) -> np.ndarray:
    """Batched exact 2D affine maps: model3 (3, 2) -> image3 (T, 3, 2). Returns (T, 2, 3)."""
    m = np.hstack([model3, np.ones((3, 1))])  # (3, 3)
    minv = np.linalg.inv(m)
    # A^T = minv @ image  => (T, 3, 2)
    at = np.einsum("ij,tjk->tik", minv, image3)
    return np.transpose(at, (0, 2, 1))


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
    tolerance_mm: float = 3.0,
    max_stretch: float = 1.6,
    prefer_orientation: int = +1,
    weights: np.ndarray | None = None,
    hint_affine: np.ndarray | None = None,
) -> SliceMatch | None:
    """Label one slice's candidate centres with the frame's tubes.

    Parameters
    ----------
    centres_mm : (n, 2) ndarray
        Candidate centres in the slice's in-plane coordinates, mm: ``(u, v)`` along the
        slice's row direction and column direction (any consistent right-handed pair).
    frame : FrameModel
    tolerance_mm : float
        How far a candidate may lie from its predicted position.
    max_stretch : float
        Largest singular value of the affine accepted (a slice tilted by ``theta`` to
        the tubes stretches the pattern by ``1 / cos(theta)``; 1.6 allows about 50 deg).
    prefer_orientation : {+1, -1}
        Orientation kept when both explain the slice equally well (symmetric frames).
    weights : (n,) ndarray, optional
        Candidate strengths (e.g. integrated signal); used only to break ties.
    hint_affine : (2, 3) ndarray, optional
        A neighbouring slice's affine. When it alone labels every tube, with the
        preferred orientation, the enumeration is skipped (parallel slices see the
        parallel tubes at the same place; only the diagonals move).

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
    n = len(pts)
    par_idx = [i for i, t in enumerate(frame.tubes) if t.is_parallel]
    diag_idx = [i for i, t in enumerate(frame.tubes) if not t.is_parallel]
    if n < 3:
        return None
    if hint_affine is not None:
        guess = _refine(pts, frame, par_idx, diag_idx, np.asarray(hint_affine, float), tolerance_mm, weights)
        if guess is not None and guess.n_matched == len(frame.tubes) and guess.orientation == prefer_orientation:
            return guess
    par_xy = np.array([frame.tubes[i].start[:2] for i in par_idx])
    d_start = np.array([frame.tubes[i].start[:2] for i in diag_idx]).reshape(-1, 2)
    d_end = np.array([frame.tubes[i].end[:2] for i in diag_idx]).reshape(-1, 2)
    cand = np.array(list(permutations(range(n), 3)))  # (T, 3)
    best = None
    for model_triple in combinations(range(len(par_idx)), 3):
        m3 = par_xy[list(model_triple)]
        if abs(np.linalg.det(np.hstack([m3, np.ones((3, 1))]))) < 1e-6:
            continue
        aff = _affine_from_triples(m3, pts[cand])  # (T, 2, 3)
        lin = aff[:, :, :2]
        sv = np.linalg.svd(lin, compute_uv=False)
        det = np.linalg.det(lin)
        ok = (sv[:, 0] <= max_stretch) & (sv[:, 1] >= 1.0 / max_stretch)
        if not ok.any():
            continue
        aff, det, _trip = aff[ok], det[ok], cand[ok]
        pred_par = np.einsum("tij,pj->tpi", aff[:, :, :2], par_xy) + aff[:, None, :, 2]  # (T, P, 2)
        dpar = np.linalg.norm(pred_par[:, :, None, :] - pts[None, None], axis=-1)  # (T, P, n)
        par_hit = dpar.min(-1) < tolerance_mm
        score = par_hit.sum(-1).astype(float)
        if len(diag_idx):
            a = np.einsum("tij,pj->tpi", aff[:, :, :2], d_start) + aff[:, None, :, 2]
            b = np.einsum("tij,pj->tpi", aff[:, :, :2], d_end) + aff[:, None, :, 2]
            dd, tt = _segment_distance(pts, a, b)
            # Stay clear of the segment ends: those are the parallel tubes themselves.
            margin = tolerance_mm / np.maximum(np.linalg.norm(b - a, axis=-1), 1e-9)[..., None]
            dd = np.where((tt > margin) & (tt < 1 - margin), dd, np.inf)
            score = score + (dd.min(-1) < tolerance_mm).sum(-1)
        # Orientation preference and compactness break ties between equal counts.
        tie = 0.01 * (np.sign(det) == prefer_orientation) - 1e-4 * dpar.min(-1).clip(max=tolerance_mm).sum(-1)
        if hint_affine is not None:
            # A partial pattern can be symmetric (one diagonal missing): prefer the
            # labelling closest to the neighbouring slice's, so slices agree.
            shift = np.linalg.norm(pred_par - (par_xy @ hint_affine[:, :2].T + hint_affine[:, 2])[None], axis=-1)
            tie = tie - 1e-3 * np.minimum(shift.mean(-1), 9.0)
        j = int(np.argmax(score + tie))
        if best is None or score[j] + tie[j] > best[0]:
            best = (score[j] + tie[j], aff[j], int(np.sign(det[j])))
        if score[j] == len(frame.tubes) and np.sign(det[j]) == prefer_orientation:
            break  # every tube explained: other model triples cannot do better
    if best is None:
        return None
    return _refine(pts, frame, par_idx, diag_idx, best[1], tolerance_mm, weights)


def _refine(pts, frame, par_idx, diag_idx, aff, tol, weights):
    """Assign greedily from one hypothesis, refit the affine on all matched parallels."""
    par_xy = np.array([frame.tubes[i].start[:2] for i in par_idx])
    for _ in range(2):
        assignment: list = [None] * len(frame.tubes)
        used: set[int] = set()
        pred = par_xy @ aff[:, :2].T + aff[:, 2]
        d = np.linalg.norm(pred[:, None, :] - pts[None], axis=-1)
        residuals = []
        for flat in np.argsort(d, axis=None):
            p, c = np.unravel_index(flat, d.shape)
            if d[p, c] >= tol:
                break
            if assignment[par_idx[p]] is not None or c in used:
                continue
            assignment[par_idx[p]] = int(c)
            used.add(int(c))
            residuals.append(d[p, c])
        matched = [(k, assignment[i]) for k, i in enumerate(par_idx) if assignment[i] is not None]
        if len(matched) >= 3:
            src = np.hstack([par_xy[[k for k, _ in matched]], np.ones((len(matched), 1))])
            dst = pts[[c for _, c in matched]]
            sol, *_ = np.linalg.lstsq(src, dst, rcond=None)
            aff = sol.T
    for i in diag_idx:
        t = frame.tubes[i]
        a = aff[:, :2] @ t.start[:2] + aff[:, 2]
        b = aff[:, :2] @ t.end[:2] + aff[:, 2]
        dd, tt = _segment_distance(pts, a[None, None], b[None, None])
        dd, tt = dd[0, 0], tt[0, 0]
        margin = tol / max(float(np.linalg.norm(b - a)), 1e-9)
        dd = np.where((tt > margin) & (tt < 1 - margin), dd, np.inf)
        for c in np.argsort(dd):
            if dd[c] >= tol:
                break
            if int(c) in used:
                continue
            assignment[i] = int(c)
            used.add(int(c))
            residuals.append(dd[c])
            break
    if sum(a is not None for a in assignment) < 3:
        return None
    orientation = int(np.sign(np.linalg.det(aff[:, :2]))) or 1
    rms = float(np.sqrt(np.mean(np.square(residuals)))) if residuals else 0.0
    return SliceMatch(assignment, aff, orientation, rms)
