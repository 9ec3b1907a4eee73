"""The shape a clean tube section has in *this* stack, measured from the stack itself.

A blob labelled by a pose is used only when it has the shape of a whole, clean section
(:class:`~zframe.matching.MatchParams` ``shape_tolerance``): a section cut by the slab's
edge, a fluid level or a tube end, split by a bubble or merged with a neighbour has its
centre off the axis. What "the shape of a clean section" is depends on the scanner and
the sequence as much as on the frame: the lumen radius, the in-plane blur (point-spread
function, possibly wider along one image axis) and the slice profile. The nominal model
(the model's tube radius, a rectangular slice of the nominal thickness) is therefore a
**prior only**; the expected shape is measured from the sections of the same stack.

Model
-----
In the slice plane (coordinates ``(u, v)``, mm) a tube whose axis makes the angle
``theta`` with the slice normal and runs along the unit in-plane direction ``d`` cuts a
section whose intensity second-moment matrix (mm^2) is, for a uniformly filled lumen
of radius ``r``, any slice profile of variance ``P`` along the normal and any in-plane
point-spread function of covariance ``B`` (second moments add under convolution)::

    M = C + Q tan^2(theta) d d^T,    C = (r^2 / 4) I + B,    Q = r^2 / 4 + P.

(the disc's ``r^2 / 4`` stretched by ``1 / cos^2`` along ``d``, plus the slab smear
``P tan^2``.) ``C`` (three numbers) and ``Q`` (one) are constants of the stack: ``C`` is
what every section shows across the tube and what a section along the slice normal
shows in every direction; ``Q`` is how much a tilted tube's section grows along its
in-plane direction per unit ``tan^2`` of its tilt (the diagonals' elongation: the lumen
and the slice profile). Both are measured robustly (medians) from the labelled sections:
``C`` from the near-perpendicular ones (tilt under :data:`PERPENDICULAR_TAN2`; the
element-wise median, with the nominal value as :data:`PRIOR_WEIGHT` more votes), ``Q``
from the tilted ones by consensus (the value under which the largest group of sections,
the prior's votes included, is on-shape; then their median), so that a stack with few
sections of one kind leans on the nominal model, one with many decides by itself, and
a majority of damaged sections, which scatter, does not outvote the clean ones, which
agree. A tube of another radius than the others shifts its ``C`` and ``Q``
by the difference of the nominal ``r^2 / 4``.

A section is off-shape when its second moment along ``d`` or across it is outside
``[1 / tol, tol]`` times the one this model predicts. Every visible, clean crossing of
a diagonal is then used whatever the renderer, scanner or sequence, while sections that
differ from the stack's own clean ones (cut, split, merged) are still left out.

The estimates need the clean sections of a group to agree with each other more than
the damaged ones do: when a stack shows no clean diagonal section at all, ``Q`` falls
back to the nominal prior (it joins the largest agreeing group), and the decision falls
to the other checks (residuals, hypotheses, support, motion). The count of sections
each estimate rests on is kept (:class:`StackShape`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import FrameModel
from .plane import SlicePlane
from .robust import _median  # numpy.median's value of a 1-D array, without its overhead
from .transform import RigidTransform

__all__ = ["MIN_AGREEING_SHARE", "MIN_SECTIONS", "PERPENDICULAR_TAN2", "PRIOR_BAND", "PRIOR_WEIGHT", "Section", "StackShape", "measure_sections", "measure_stack_sections", "nominal_shape",
           "off_shape", "off_shape_nominal", "stack_shape"]

#: Sections whose tube makes less than about 10 degrees with the slice normal (``tan^2``
#: below this) measure ``C`` (their elongation term is under 3 % of the disc's); the
#: others measure ``Q``.
PERPENDICULAR_TAN2 = float(np.tan(np.radians(10.0)) ** 2)
#: The stack's estimate replaces the nominal one only when it differs by more than this
#: factor (each eigenvalue of ``C``, and ``Q``): within it the nominal model already
#: describes the stack (the shape tolerance covers the rest), and a stack labelled by a
#: wrong pose cannot tune the check to itself. The issue-23 scans (a 2.2 mm lumen in a
#: 3 mm model) are 0.6-0.7 times the nominal; the shared real scans within 1.15.
PRIOR_BAND = 1.15
#: Fewest sections of a kind (near-perpendicular, tilted) that may set a shape of their own.
MIN_SECTIONS = 10
#: Smallest share of the tilted sections that must agree (be on-shape) under the stack's
#: own ``Q`` for it to replace the nominal one: half or more, not the largest of
#: several scattered groups (a pose that labels the wrong blobs shows no such majority).
MIN_AGREEING_SHARE = 0.5
#: How many sections the nominal prior counts as in each estimate. With up to three
#: sections of a kind the nominal model weighs as much as they do; with many it is
#: outvoted (the issue-23 scans had about 40 diagonal sections).
PRIOR_WEIGHT = 3


@dataclass(frozen=True)
class Section:
    """One labelled section's measured shape and its tube's geometry in its slice.

    Attributes
    ----------
    slice_index, tube : int
        Where it is: slice, model tube index.
    moments : (2, 2) ndarray
        Intensity second-moment matrix in the slice's ``(u, v)`` axes, mm^2.
    direction : (2,) ndarray
        Unit in-plane direction ``d`` of the posed tube axis, ``(u, v)`` (any unit
        vector when the tube is along the normal).
    tan2 : float
        ``tan^2`` of the angle between the tube axis and the slice normal.
    radius_mm : float
        The model's tube radius, mm.
    """

    slice_index: int
    tube: int
    moments: np.ndarray
    direction: np.ndarray
    tan2: float
    radius_mm: float
    #: Measured second moment along ``d``, mm^2 (``d^T moments d``; computed from
    #: ``moments`` and ``direction`` unless given).
    along: float = field(default=None, compare=False)
    #: Measured second moment across ``d`` (in the plane), mm^2 (likewise).
    across: float = field(default=None, compare=False)

    def __post_init__(self):
        if self.along is None:
            d = self.direction
            object.__setattr__(self, "along", float(d @ self.moments @ d))
        if self.across is None:
            w = np.array([-self.direction[1], self.direction[0]])
            object.__setattr__(self, "across", float(w @ self.moments @ w))


def _quad_forms(m, d: np.ndarray) -> np.ndarray:
    """``d_i^T m_i d_i`` for stacked ``d`` ``(n, 2)`` and ``m`` ``(n, 2, 2)`` or one ``(2, 2)``:
    stacked ``matmul``, the same products and sums (bit for bit) as ``float(d @ m @ d)``
    per row."""
    return (np.matmul(d[:, None, :], m) @ d[:, :, None])[:, 0, 0]


def _normal_dirs(d: np.ndarray) -> np.ndarray:
    """The in-plane normals ``(-d_v, d_u)`` of unit directions ``(n, 2)``."""
    return np.stack([-d[:, 1], d[:, 0]], axis=1)


def _outer2(d: np.ndarray) -> np.ndarray:
    """``np.outer(d_i, d_i)`` for every row of ``d`` ``(n, 2)``: ``(n, 2, 2)``."""
    return d[:, :, None] * d[:, None, :]


@dataclass(frozen=True)
class StackShape:
    """The stack's clean-section model ``M = C + Q tan^2 d d^T`` (module docstring).

    Attributes
    ----------
    c : (2, 2) ndarray
        Cross-section moments of a tube of the reference radius, ``(u, v)``, mm^2.
    q : float
        Elongation per unit ``tan^2`` of tilt, mm^2.
    r_ref_mm : float
        The reference (median model) tube radius ``c`` and ``q`` are given for, mm.
    c_prior, q_prior :
        The nominal values (model radius, rectangular slice of the nominal thickness,
        blur estimated as in the nominal model).
    n_c, n_q : int
        Sections each estimate rests on (besides the prior's vote).
    """

    c: np.ndarray
    q: float
    r_ref_mm: float
    c_prior: np.ndarray
    q_prior: float
    n_c: int
    n_q: int

    def predicted(self, s: Section) -> np.ndarray:
        """Predicted moment matrix (mm^2) of a clean section like ``s``."""
        dr = (s.radius_mm**2 - self.r_ref_mm**2) / 4.0
        d = s.direction
        return self.c + dr * np.eye(2) + (self.q + dr) * s.tan2 * np.outer(d, d)

    def ratios(self, s: Section) -> tuple[float, float]:
        """Measured over predicted second moment, along and across the tube."""
        p = self.predicted(s)
        d = s.direction
        w = np.array([-d[1], d[0]])
        return s.along / max(float(d @ p @ d), 1e-9), s.across / max(float(w @ p @ w), 1e-9)

    def ratios_of(self, sections: list[Section]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`ratios` of every section at once (the same values, bit for bit)."""
        d = np.array([s.direction for s in sections], float).reshape(-1, 2)
        dr = np.array([(s.radius_mm**2 - self.r_ref_mm**2) / 4.0 for s in sections])
        tan2 = np.array([s.tan2 for s in sections], float)
        p = (self.c + dr[:, None, None] * np.eye(2)) + ((self.q + dr) * tan2)[:, None, None] * _outer2(d)
        along = np.array([s.along for s in sections], float)
        across = np.array([s.across for s in sections], float)
        return (along / np.maximum(_quad_forms(p, d), 1e-9),
                across / np.maximum(_quad_forms(p, _normal_dirs(d)), 1e-9))


def measure_sections(k: int, assignment, blobs, frame: FrameModel, pose: RigidTransform,
                     plane: SlicePlane) -> list[Section]:
    """The :class:`Section` of every labelled blob of slice ``k`` that has moments.

    ``assignment[t]`` is the index into ``blobs`` of tube ``t``'s blob, or None; a
    blob's ``axes_mm`` are the semi-axes ``2 sqrt(lambda)`` of its intensity-moment
    ellipse and ``angle_deg`` the major axis from the column axis (``u``) toward rows.
    """
    return measure_stack_sections([k], [assignment], [blobs], frame, pose, [plane])


def measure_stack_sections(ks, assignments, blobs, frame: FrameModel, pose: RigidTransform, planes) -> list[Section]:
    """:func:`measure_sections` of several slices (``ks[i]``, its ``assignments[i]``,
    ``blobs[i]``, ``planes[i]``) at once: the sections of each in turn, the same values
    bit for bit (each slice's products with its plane's axes are its own; the rest is
    elementwise over all sections)."""
    all_dirs = pose.apply_vector(frame.directions)  # row by row: the same as posing each slice's tubes
    rows_k, rows_t, chosen, cos_parts, ip_parts, uv_parts = [], [], [], [], [], []
    for k, assignment, bl, plane in zip(ks, assignments, blobs, planes):
        ts = [t for t, c in enumerate(assignment)
              if c is not None and getattr(bl[c], "axes_mm", None) is not None and len(bl[c].axes_mm) == 2
              and np.isfinite(bl[c].axes_mm).all()]
        if not ts:
            continue
        n = plane.normal
        dirs = all_dirs[ts]
        dn = dirs @ n
        ip = dirs - dn[:, None] * n
        cos_parts.append(dn)
        uv_parts.append(np.stack([ip @ plane.u_dir, ip @ plane.v_dir], axis=1))
        rows_k.extend([int(k)] * len(ts))
        rows_t.extend(ts)
        chosen.extend(bl[assignment[t]] for t in ts)
    if not chosen:
        return []
    cos_t = np.minimum(1.0, np.abs(np.concatenate(cos_parts)))
    tan2 = (1.0 - cos_t**2) / np.maximum(cos_t, 1e-6) ** 2
    uv = np.concatenate(uv_parts)
    norm = np.linalg.norm(uv, axis=1, keepdims=True)
    uv = np.where(norm > 1e-6, uv / np.maximum(norm, 1e-12), [1.0, 0.0])
    lam = (np.array([b.axes_mm for b in chosen], float) / 2.0) ** 2  # (n, 2)
    a = np.radians(np.array([float(b.angle_deg) for b in chosen]))
    e1 = np.stack([np.cos(a), np.sin(a)], axis=1)
    e2 = _normal_dirs(e1)
    m = lam[:, 0, None, None] * _outer2(e1) + lam[:, 1, None, None] * _outer2(e2)
    along, across = _quad_forms(m, uv), _quad_forms(m, _normal_dirs(uv))
    radii = frame.radii_mm
    return [Section(k, t, m[i], uv[i], float(tan2[i]), float(radii[t]), float(along[i]), float(across[i]))
            for i, (k, t) in enumerate(zip(rows_k, rows_t))]


def _nominal_blur(sections: list[Section]) -> float:
    """The nominal model's isotropic blur (mm^2): the median excess of the across
    moment over the model disc's ``r^2 / 4`` (bounded below so the disc stays positive)."""
    excess = np.array([s.across - s.radius_mm**2 / 4.0 for s in sections])
    floor = -0.5 * min(s.radius_mm**2 / 4.0 for s in sections)
    return max(_median(excess), floor)


def _consensus_q(tilted: list[Section], c: np.ndarray, q_votes: list, q_prior: float, shift, tol: float) -> float:
    """The elongation ``Q`` under which the most tilted sections (and the prior's votes)
    are on-shape, then the median of those votes.

    Clean sections agree on one ``Q``; damaged ones (cut by a fluid level or a tube
    end, crescents) scatter, mostly shorter. A plain median follows a damaged majority;
    the consensus follows the largest group of sections that agree with each other,
    and the nominal prior joins whichever group it agrees with.
    """
    if not tilted:
        return q_prior
    # Per-section terms once; every candidate's test is then elementwise, in the same
    # floating-point operations (and order) as the per-section formula.
    dcd = _quad_forms(c, np.array([s.direction for s in tilted], float))
    sh = np.array([shift(s) for s in tilted])
    t2 = np.array([s.tan2 for s in tilted])
    along = np.array([s.along for s in tilted])

    tan2 = _median(np.array([s.tan2 for s in tilted], float))
    base = _median(dcd)
    cands = np.array([q for q in sorted(set(q_votes) | {q_prior}) if not q <= 0], float)
    if not len(cands):
        return q_prior
    # Every candidate's test at once (elementwise: the same operations as one at a time).
    ratio = along / np.maximum(dcd + sh + (cands[:, None] + sh) * t2, 1e-9)  # (candidates, sections)
    on = (1 / tol <= ratio) & (ratio <= tol)
    prior_ratio = (base + q_prior * tan2) / np.maximum(base + cands * tan2, 1e-9)
    prior_ok = ((1 / tol <= prior_ratio) & (prior_ratio <= tol)).tolist()
    counts = (on.sum(axis=1) + np.where(prior_ok, PRIOR_WEIGHT, 0)).tolist()

    def prior_agrees(q: float) -> bool:
        ratio = (base + q_prior * tan2) / max(base + q * tan2, 1e-9)
        return 1 / tol <= ratio <= tol

    best = None
    for i, cand in enumerate(cands.tolist()):
        key = (counts[i], -abs(np.log(cand / q_prior)))
        if best is None or key > best[0]:
            best = (key, cand, on[i])
    _, cand, members = best
    votes = [v for v, m in zip(q_votes, members) if m] + ([q_prior] * PRIOR_WEIGHT if prior_agrees(cand) else [])
    return _median(np.array(votes, float)) if votes else float(cand)


def _agreeing_share(tilted: list[Section], c: np.ndarray, q: float, shift, tol: float) -> float:
    """Share of the tilted sections on-shape under ``(c, q)``."""
    if not tilted:
        return 0.0
    sh = np.array([shift(s) for s in tilted])
    pred = (_quad_forms(c, np.array([s.direction for s in tilted], float)) + sh) + (q + sh) * np.array(
        [s.tan2 for s in tilted])
    ratio = np.array([s.along for s in tilted]) / np.maximum(pred, 1e-9)
    return int(np.count_nonzero((1 / tol <= ratio) & (ratio <= tol))) / max(len(tilted), 1)


def stack_shape(sections: list[Section], thickness_mm: float, tol: float = 1.33) -> StackShape:
    """Measure the stack's clean-section model from its labelled sections.

    Parameters
    ----------
    sections : list of Section
        Every labelled section of the stack (all slices, all tubes).
    thickness_mm : float
        Nominal slice thickness (the prior's rectangular profile: ``P = T^2 / 12``).
    tol : float
        The shape tolerance (the consensus on ``Q`` counts the sections within it).

    Returns
    -------
    StackShape
    """
    r_ref = _median(np.array([s.radius_mm for s in sections], float))
    blur = _nominal_blur(sections)
    c_prior = (r_ref**2 / 4.0 + blur) * np.eye(2)
    q_prior = r_ref**2 / 4.0 + thickness_mm**2 / 12.0

    def shift(s: Section) -> float:
        return (s.radius_mm**2 - r_ref**2) / 4.0

    perp = [s for s in sections if s.tan2 < PERPENDICULAR_TAN2]
    # C: element-wise medians of the near-perpendicular sections' moments (their small
    # elongation term removed with the prior's Q), plus the prior's vote.
    if perp:
        sh = np.array([shift(s) for s in perp])
        votes = ((np.array([s.moments for s in perp], float) - sh[:, None, None] * np.eye(2))
                 - ((q_prior + sh) * np.array([s.tan2 for s in perp]))[:, None, None]
                 * _outer2(np.array([s.direction for s in perp], float)))
        votes = np.concatenate([votes, np.broadcast_to(c_prior, (PRIOR_WEIGHT, 2, 2))])
    else:
        votes = np.array([c_prior] * PRIOR_WEIGHT)
    c = np.median(votes, axis=0)
    c = 0.5 * (c + c.T)
    # Q: each tilted section's along-excess over C, per unit tan^2, plus the prior's vote.
    tilted = [s for s in sections if s.tan2 >= PERPENDICULAR_TAN2]
    q_votes = []
    if tilted:
        sh = np.array([shift(s) for s in tilted])
        dcd = _quad_forms(c, np.array([s.direction for s in tilted], float))
        q_votes = (((np.array([s.along for s in tilted]) - dcd) - sh) / np.array([s.tan2 for s in tilted])
                   - sh).tolist()
    q = _consensus_q(tilted, c, q_votes, q_prior, shift, tol)
    # Keep the model physical: positive cross-section, elongation at least the disc's.
    evals, evecs = np.linalg.eigh(c)
    c = evecs @ np.diag(np.maximum(evals, 0.25 * float(np.min(np.diag(c_prior))))) @ evecs.T
    q = max(q, 0.25 * q_prior)
    # The prior stands unless the stack clearly shows another shape (beyond PRIOR_BAND).
    c_evals = np.linalg.eigvalsh(c)
    prior_c = float(c_prior[0, 0])
    if np.all(np.abs(np.log(c_evals / prior_c)) <= np.log(PRIOR_BAND)):
        c = c_prior
    if abs(np.log(q / q_prior)) <= np.log(PRIOR_BAND):
        q = q_prior
    # A shape of its own needs the stack's clean sections to say so by a clear majority.
    if len(perp) < MIN_SECTIONS:
        c = c_prior
    if len(tilted) < MIN_SECTIONS or _agreeing_share(tilted, c, q, shift, tol) < MIN_AGREEING_SHARE:
        q = q_prior
    return StackShape(c, q, r_ref, c_prior, q_prior, len(perp), len(tilted))


def nominal_shape(sections: list[Section], thickness_mm: float) -> StackShape:
    """The nominal model alone (the prior of :func:`stack_shape`: the model's radius, a
    rectangular slice, the blur estimated from the across moments), as judged before
    issue 23; kept for comparisons (``benchmarks/uncertainty_before_after.py``)."""
    model = stack_shape(sections, thickness_mm)
    return StackShape(model.c_prior, model.q_prior, model.r_ref_mm, model.c_prior, model.q_prior, 0, 0)


def off_shape_nominal(sections: list[Section], thickness_mm: float, tol: float):
    """:func:`off_shape` against :func:`nominal_shape` (for comparisons)."""
    return _judge(sections, nominal_shape(sections, thickness_mm), tol) if sections else ({}, None)


def _judge(sections: list[Section], model: StackShape, tol: float) -> tuple[dict[int, set], StackShape]:
    bad: dict[int, set] = {}
    ra, rx = model.ratios_of(sections)
    good = (1 / tol <= ra) & (ra <= tol) & (1 / tol <= rx) & (rx <= tol)
    for s, ok in zip(sections, good.tolist()):
        if not ok:
            bad.setdefault(s.slice_index, set()).add(s.tube)
    return bad, model


def off_shape(sections: list[Section], thickness_mm: float, tol: float) -> tuple[dict[int, set], StackShape | None]:
    """The sections whose shape is off the stack's clean-section model.

    Returns
    -------
    (dict slice -> set of tube indices, StackShape or None)
        The off-shape sections (measured along or across moment outside ``[1/tol, tol]``
        times the prediction), and the model they were judged against.
    """
    if not sections:
        return {}, None
    return _judge(sections, stack_shape(sections, thickness_mm, tol), tol)
