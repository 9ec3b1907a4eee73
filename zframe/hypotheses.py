"""Which pose do the images support? Every frame-model hypothesis that explains the
blobs, weighed by the evidence, then decided by the images or by a hint, or refused.

Stage 5 of the pipeline: a fitted pose -> the alternatives the frame's symmetries allow
(:mod:`zframe.symmetry`) -> evidence for each -> a chosen pose or an ambiguity.

For the tubes actually seen, every symmetry ``S`` of the model whose domain holds them
gives an alternative pose ``P @ S.inverse()`` that explains the same blobs as well as
``P`` does. So does a partial symmetry whose domain misses a seen tube when blobs the
fit left unlabelled lie on the lines the alternative adds (a tube-like object that
completes the symmetry; fewer than ``penalty_margin`` centres on the missed tubes need
no such blobs). Each alternative is relabelled on every slice and refitted with the
same estimator, then scored by what it predicts:

- **unexplained blobs**: centres labelled under the best hypothesis but not under this
  one (a blob on a tube position this pose does not have);
- **absent tubes**: crossings this pose predicts inside the image, inside the tube
  (not near its end), not crowded by another tube, where no blob was found *and* the
  image is dark: the mean intensity in a disc of 0.6 tube radii is below
  ``absent_contrast`` of the seen tubes' contrast in that slice and at least
  ``absent_sigmas`` noise units below it. A crossing outside the field of view or past
  a tube's end is no evidence either way; a dim tube the detector missed is not
  "absent" either, because its disc is bright;
- **fit**: the whitened residual sum of squares, in units of the best fit's noise.

A hypothesis's penalty is its unexplained blobs plus its absent crossings. The best
has the lowest penalty (then the lowest residual). Another hypothesis is **excluded by
the images** when its penalty is at least ``penalty_margin`` higher or its residuals
are worse by ``chi2_margin`` (in units of the noise variance). Hypotheses within
``same_pose_deg`` of the best are the same pose.

What remains (the best and those not excluded) is decided by hints, which never
override the images: ``z_toward`` (the patient direction frame +z points toward;
default superior), ``x_toward`` (the same for frame +x) and ``near`` (an earlier pose
of the same mounted frame). A hint keeps the poses whose hinted
axis is within ``2 * hint_margin_deg`` of the best-aligned one, and decides nothing when
even that one is more than ``90 - hint_margin_deg`` away (``near``: ``near_max_deg``).
Exactly one pose must remain, or the localization fails with a message naming the
ambiguity and the hint that would resolve it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import choices
from .errors import InputError
from .fixes import Failure, Fix, Reason
from .geometry import FrameModel
from .matching import CrossingStatus, MatchParams, PoseLabels
from .observations import Observations
from .plane import SliceStack
from .refine import LabelledFit, label_observations
from .robust import Estimator, RobustFit
from .solving import ResidualModel, _cross, in_plane_residuals_mm, whitening
from .symmetry import Symmetry, frame_symmetries
from .transform import RigidTransform, rotation_angle_deg

__all__ = [
    "DIRECTIONS",
    "Evidence",
    "Hypothesis",
    "HypothesisParams",
    "HypothesisReport",
    "PoseHints",
    "direction_vector",
    "weigh_hypotheses",
]

#: Patient directions accepted by the ``*_toward`` hints (unit vectors in LPS).
_UNIT_LPS = {"L": (1.0, 0, 0), "R": (-1.0, 0, 0), "A": (0, -1.0, 0), "P": (0, 1.0, 0), "S": (0, 0, 1.0),
             "I": (0, 0, -1.0)}
DIRECTIONS = {k: np.array(_UNIT_LPS[k], float) for k in choices.DIRECTIONS}


def direction_vector(value, name: str) -> np.ndarray:
    """A patient direction letter (``L R A P S I``) or an LPS 3-vector, as a unit vector.

    Raises ``ValueError`` naming the argument otherwise.
    """
    if isinstance(value, str):
        key = value.strip().upper()
        if key not in DIRECTIONS:
            raise ValueError(f"{name} must be one of {', '.join(DIRECTIONS)} (patient directions) "
                             f"or an LPS 3-vector, got {value!r}")
        return DIRECTIONS[key]
    try:
        v = np.asarray(value, float)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) == 0:
        raise ValueError(f"{name} must be a patient direction letter or a nonzero finite LPS 3-vector, got {value!r}")
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class PoseHints:
    """What the user knows about the pose, to choose among poses the images cannot tell
    apart (never to override them).

    Attributes
    ----------
    z_toward, x_toward : (3,) ndarray or None
        Unit LPS directions frame +z / +x point toward (roughly).
    near : RigidTransform or None
        An earlier pose (frame -> LPS) of the same mounted frame.
    labels : dict
        Display names of the hints (``{"z_toward": "S"}``) for messages.
    """

    z_toward: np.ndarray | None = None
    x_toward: np.ndarray | None = None
    near: RigidTransform | None = None
    labels: dict = field(default_factory=dict)

    @classmethod
    def from_args(cls, z_toward=None, x_toward=None, near=None) -> PoseHints:
        """The hints of :func:`zframe.localize`'s arguments: a direction letter or an LPS
        3-vector for ``z_toward`` / ``x_toward``; ``near`` a RigidTransform (frame ->
        LPS), a 4x4 matrix or the path of a zframe result JSON. ``ValueError`` for a bad
        value, :class:`~zframe.errors.InputError` for an unreadable JSON."""
        z = None if z_toward is None else direction_vector(z_toward, "z_toward")
        x = None if x_toward is None else direction_vector(x_toward, "x_toward")
        near_pose, near_label = _near_pose(near)
        labels = {"z_toward": z_toward if isinstance(z_toward, str) or z_toward is None else np.round(z, 3).tolist(),
                  "x_toward": x_toward if isinstance(x_toward, str) or x_toward is None else np.round(x, 3).tolist(),
                  "near": near_label}
        return cls(z, x, near_pose, {k: v for k, v in labels.items() if v is not None})

    def describe(self) -> str:
        """The hints given, in words (``"frame +z toward S, near pose.json"``)."""
        words = {"z_toward": "frame +z toward", "x_toward": "frame +x toward", "near": "near"}
        return ", ".join(f"{words[k]} {v}" for k, v in self.labels.items() if v is not None)


def _near_pose(near) -> tuple[RigidTransform | None, str | None]:
    if near is None:
        return None, None
    if isinstance(near, RigidTransform):
        return near, "pose"
    if isinstance(near, (str, Path)):
        path = Path(near)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: cannot read it as a zframe result JSON for the near pose ({exc})") from None
        m = data.get("frame_to_lps") if isinstance(data, dict) else None
        if m is None and isinstance(data, dict):
            m = data.get("rejected_frame_to_lps")
        try:
            return RigidTransform.from_matrix(m), str(path)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{path}: no valid 'frame_to_lps' 4x4 matrix for the near pose ({exc})") from None
    try:
        return RigidTransform.from_matrix(near), "matrix"
    except (TypeError, ValueError) as exc:
        raise ValueError(f"near must be a RigidTransform, a 4x4 frame -> LPS matrix or a result JSON path ({exc})") \
            from None


@dataclass(frozen=True)
class HypothesisParams:
    """How hypotheses are weighed (see the module docstring).

    Attributes
    ----------
    symmetry_tol_mm : float
        Near-symmetries carrying tubes within this distance of other tubes are weighed
        too (mm).
    penalty_margin : int
        Unexplained blobs plus absent crossings by which another pose must be worse to
        be excluded: 2, so one doubtful crossing (a bubble, a blob at the edge of
        detection) never decides a pose alone.
    chi2_margin : float
        Residual sum of squares, in units of the best fit's noise variance, by which
        another pose must fit worse to be excluded (25: five sigmas).
    absent_contrast : float
        A crossing with no blob is "absent" when its disc contrast is below this
        fraction of the seen tubes' contrast in the slice...
    absent_sigmas : float
        ...and at least this many noise units below it.
    absent_disc_radii : float
        The disc whose mean intensity is the crossing's brightness, in tube radii (0.6:
        well inside the section, clear of its partial-volume rim).
    absent_ring_radii : (float, float)
        Inner and outer radius of the ring whose median is the local background, in
        tube radii (1.6 to 2.4: outside the section's blur, inside the gap to the next
        tube of the shipped frames).
    same_pose_deg : float
        Poses closer than this (rotation, degrees) are the same hypothesis.
    hint_margin_deg : float
        A direction hint decides only when the hinted axis is at least this far from
        perpendicular to it (degrees).
    near_max_deg : float
        ``near`` agrees with a pose within this rotation (degrees) and disagrees beyond
        twice it.
    """

    symmetry_tol_mm: float = 2.0
    penalty_margin: int = 2
    chi2_margin: float = 25.0
    absent_contrast: float = 0.3
    absent_sigmas: float = 5.0
    absent_disc_radii: float = 0.6
    absent_ring_radii: tuple = (1.6, 2.4)
    same_pose_deg: float = 1.0
    hint_margin_deg: float = 30.0
    near_max_deg: float = 30.0


@dataclass(frozen=True, eq=False)
class Hypothesis:
    """One pose the images might support, with its evidence.

    Attributes
    ----------
    symmetry : Symmetry or None
        The model symmetry relating it to the first fit (None: the first fit itself).
    fit : RobustFit
        Its own fit (pose frame -> LPS, inliers).
    observations : Observations
        Its labelled centres.
    labels : dict slice -> PoseLabels
    n_explained : int
        Centres it labels and keeps.
    absent : tuple of (slice, tube index)
        Crossings it predicts visible where the image is dark.
    rss : float
        Whitened residual sum of squares of its inliers (mm^2).
    """

    symmetry: Symmetry | None
    fit: RobustFit
    observations: Observations
    labels: Mapping[int, PoseLabels]
    n_explained: int
    absent: tuple
    rss: float

    @property
    def pose(self) -> RigidTransform:
        return self.fit.pose

    @property
    def n_absent(self) -> int:
        return len(self.absent)


@dataclass(frozen=True, eq=False)
class HypothesisReport:
    """The hypotheses weighed and the decision.

    Attributes
    ----------
    hypotheses : tuple of Hypothesis
        The first fit first.
    best : int
        Index of the hypothesis the images favour.
    remaining : tuple of int
        The best and every other the images cannot exclude (more than
        ``same_pose_deg`` away).
    chosen : int or None
        The hypothesis reported, or None when undecided.
    decided_by : str
        ``"images"``, or the hints that decided (``"z_toward"``, ...), or ``""``.
    failure : Failure or None
        Why no hypothesis was chosen, and what would decide (:mod:`zframe.fixes`).
    penalties : tuple of int
        Unexplained blobs + absent crossings of each hypothesis.
    undecided : tuple of int
        When undecided: the poses neither the images nor the hints exclude (the first is
        the one shown as the rejected pose).
    """

    hypotheses: tuple
    best: int
    remaining: tuple
    chosen: int | None
    decided_by: str
    failure: Failure | None
    penalties: tuple
    undecided: tuple = ()

    @property
    def chosen_hypothesis(self) -> Hypothesis | None:
        return None if self.chosen is None else self.hypotheses[self.chosen]

    @property
    def shown(self) -> Hypothesis:
        """The hypothesis reported: the chosen one, else the first the hints favour
        among those undecided (shown as the rejected pose), else the images' best."""
        if self.chosen is not None:
            return self.hypotheses[self.chosen]
        return self.hypotheses[self.undecided[0] if self.undecided else self.best]


@dataclass(frozen=True, eq=False)
class Evidence:
    """What the hypotheses are weighed against.

    Attributes
    ----------
    stack : SliceStack
        The slices searched: planes (relabelling each alternative) and pixels (its
        absent crossings).
    detections : mapping slice -> SliceDetections
    estimator : Estimator
        The estimator (with its robust wrapper, if any) that made the first fit; its
        ``frame`` is the model.
    params : HypothesisParams
    match : MatchParams
        For relabelling each alternative by its pose.
    """

    stack: SliceStack
    detections: Mapping
    estimator: Estimator
    params: HypothesisParams = HypothesisParams()
    match: MatchParams = MatchParams()

    @property
    def frame(self) -> FrameModel:
        return self.estimator.frame


#: Fewest pixels of the disc and of the ring for a contrast to be measured at all.
_MIN_DISC_PIXELS, _MIN_RING_PIXELS = 3, 8


def _disc_contrast(image: np.ndarray, rc, radius_px: tuple[float, float],
                   params: HypothesisParams) -> tuple[float, float]:
    """Mean over a disc of ``absent_disc_radii`` minus the median of a ring
    (``absent_ring_radii``) around pixel ``rc``, and the noise of that difference. Tube
    radius in pixels (row, column); NaN when the disc or ring is cut off by the image."""
    rr, rcol = radius_px
    r0, c0 = float(rc[0]), float(rc[1])
    inner, outer = params.absent_ring_radii
    reach = outer + 0.1  # the patch: the ring and a tenth of a radius, plus a pixel
    h_r, h_c = int(np.ceil(reach * rr)) + 1, int(np.ceil(reach * rcol)) + 1
    rows, cols = image.shape
    a, b = max(0, int(round(r0)) - h_r), min(rows, int(round(r0)) + h_r + 1)
    c, d = max(0, int(round(c0)) - h_c), min(cols, int(round(c0)) + h_c + 1)
    if b - a < 3 or d - c < 3:
        return np.nan, np.nan
    patch = np.asarray(image[a:b, c:d], float)
    yy, xx = np.mgrid[a:b, c:d]
    rho = np.sqrt(((yy - r0) / rr) ** 2 + ((xx - c0) / rcol) ** 2)
    disc = patch[rho <= params.absent_disc_radii]
    ring = patch[(rho >= inner) & (rho <= outer)]
    if disc.size < _MIN_DISC_PIXELS or ring.size < _MIN_RING_PIXELS:
        return np.nan, np.nan
    bg = float(np.median(ring))
    noise = 1.4826 * float(np.median(np.abs(ring - bg)))
    return float(disc.mean()) - bg, noise * np.sqrt(1.0 / disc.size + np.pi / (2 * ring.size))


def _absent_crossings(stack: SliceStack, frame: FrameModel, labels: Mapping[int, PoseLabels],
                      params: HypothesisParams) -> tuple:
    """(slice, tube) crossings predicted visible, with no blob, where the image is dark."""
    out = []
    sr, sc = stack.pixel_spacing_mm
    r_mm = float(np.median(frame.radii_mm))
    rad = (r_mm / sr, r_mm / sc)
    for k, lab in labels.items():
        missing = [t for t, s in enumerate(lab.status) if s == CrossingStatus.NO_BLOB]
        if not missing:
            continue
        image = stack.images[k]
        seen = [_disc_contrast(image, lab.predicted_rc[t], rad, params)[0]
                for t, s in enumerate(lab.status) if s == CrossingStatus.SEEN]
        seen = [c for c in seen if np.isfinite(c)]
        if not seen:
            continue
        ref = float(np.median(seen))
        if ref <= 0:
            continue
        for t in missing:
            c, noise = _disc_contrast(image, lab.predicted_rc[t], rad, params)
            if not np.isfinite(c):
                continue
            if c < params.absent_contrast * ref and (ref - c) > params.absent_sigmas * max(noise, 1e-12):
                out.append((int(k), int(t)))
    return tuple(out)


def _rss(fit: RobustFit, frame: FrameModel, obs: Observations) -> float:
    sub = obs.select(fit.inliers)
    if len(sub) == 0:
        return float("inf")
    r = ResidualModel(frame, sub)(fit.pose.rotation, fit.pose.translation)
    w = whitening(fit.pose, frame, sub)
    return float(np.sum(np.einsum("nij,nj->ni", w, r) ** 2))


def _rotation_deg(a: RigidTransform, b: RigidTransform) -> float:
    """Angle of the rotation between two poses, degrees (:func:`~zframe.transform.rotation_angle_deg`)."""
    return rotation_angle_deg(a.rotation.T @ b.rotation)


def _evaluate(symmetry, lf: LabelledFit, ev: Evidence) -> Hypothesis:
    fit, obs = lf.fit, lf.observations
    return Hypothesis(symmetry, fit, obs, lf.labels, int(np.count_nonzero(fit.inliers)),
                      _absent_crossings(ev.stack, ev.frame, lf.labels, ev.params), _rss(fit, ev.frame, obs))


def _twin(h: Hypothesis, sym: Symmetry, pose: RigidTransform) -> Hypothesis:
    """The hypothesis an exact symmetry makes of ``h``: the same lines, relabelled, so the
    same labels, fit and evidence (computing them again would give exactly these)."""
    perm = np.array(sym.mapping, int)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    labels = {k: PoseLabels(tuple(lab.assignment[inv[t]] for t in range(len(perm))),
                            tuple(lab.status[inv[t]] for t in range(len(perm))), lab.predicted_rc[inv])
              for k, lab in h.labels.items()}
    fit = dataclasses.replace(h.fit, fit=dataclasses.replace(h.fit.fit, pose=pose))
    return Hypothesis(sym, fit, h.observations.with_tubes(perm[h.observations.tube]), labels, h.n_explained,
                      tuple((k, int(perm[t])) for k, t in h.absent), h.rss)


def weigh_hypotheses(evidence: Evidence, first: LabelledFit, hints: PoseHints) -> HypothesisReport:
    """Weigh every symmetric alternative of a fit and decide (see the module docstring).

    Parameters
    ----------
    evidence : Evidence
        The slices, their detections, the estimator and the settings.
    first : LabelledFit
        The fit to weigh (frame -> LPS), its labelled centres and its per-slice labels.
    hints : PoseHints

    Returns
    -------
    HypothesisReport
    """
    ev, frame, params = evidence, evidence.frame, evidence.params
    hyps = [_evaluate(None, first, ev)]
    seen = first.observations.select(first.fit.inliers).tubes_seen
    inlier_tubes = first.observations.tube[first.fit.inliers]
    free = None  # the blobs the first fit left unlabelled, when needed
    for sym in frame_symmetries(frame, params.symmetry_tol_mm):
        if not seen <= sym.domain:
            free = _unlabelled(ev.stack.planes, ev.detections, first.labels) if free is None else free
            if not _blobs_fill_new_tubes(sym, first.pose, frame, free, inlier_tubes, ev.match.tolerance_mm,
                                         params.penalty_margin):
                continue
        pose = first.pose @ sym.transform.inverse()
        if any(_rotation_deg(pose, h.pose) < params.same_pose_deg for h in hyps):
            continue
        if sym.exact and sym.error_mm < 1e-9:
            hyps.append(_twin(hyps[0], sym, pose))
            continue
        labels, obs = label_observations(ev.stack, ev.detections, frame, pose, ev.match)
        fit = ev.estimator(obs, pose) if len(obs) else None
        if not fit:
            continue
        hyps.append(_evaluate(sym, LabelledFit(labels, obs, fit), ev))
    return _decide(hyps, frame, hints, params)


@dataclass(frozen=True)
class _Unlabelled:
    """The blobs a fit left unlabelled, over the slices that have some: their in-plane
    mm ``uv`` ``(M, 2)`` and slice row ``row`` ``(M,)`` into the slices' plane arrays
    (origin, normal, u, v: ``(S, 3)`` LPS)."""

    uv: np.ndarray
    row: np.ndarray
    origin: np.ndarray
    normal: np.ndarray
    u: np.ndarray
    v: np.ndarray


def _unlabelled(planes: Mapping, detections: Mapping, labels: Mapping[int, PoseLabels]) -> _Unlabelled:
    uv, rows, ps = [], [], []
    for k, plane in planes.items():
        det, lab = detections.get(k), labels.get(k)
        if det is None or not det.blobs:
            continue
        used = {a for a in lab.assignment if a is not None} if lab is not None else set()
        free = [b.centre_rc for i, b in enumerate(det.blobs) if i not in used]
        if free:
            uv.append(plane.pixel_to_uv(np.asarray(free, float)))
            rows += [len(ps)] * len(free)
            ps.append(plane)
    if not ps:
        z = np.zeros((0, 3))
        return _Unlabelled(np.zeros((0, 2)), np.zeros(0, int), z, z, z, z)
    return _Unlabelled(np.concatenate(uv), np.array(rows, int), np.array([p.origin_lps for p in ps]),
                       np.array([p.normal for p in ps]), np.array([p.u_dir for p in ps]),
                       np.array([p.v_dir for p in ps]))


def _blobs_fill_new_tubes(sym: Symmetry, first_pose: RigidTransform, frame: FrameModel, free: _Unlabelled,
                          inlier_tubes: np.ndarray, tol_mm: float, margin: int) -> bool:
    """Could the alternative ``first_pose @ sym.transform.inverse()`` of a partial
    symmetry explain as many centres as the first fit, although the first fit saw tubes
    outside the symmetry's domain?

    Under that pose the tubes carried onto no tube (``lost``) are not explained, and the
    tubes no tube is carried onto (``new``) lie where the first fit has no tube. The
    alternative can only tie when blobs the first fit left unlabelled (``free``) sit on
    those new lines: a bright object that completes the symmetry, such as a catheter or
    a marker along the missing diagonal. A cheap screen, so that only such alternatives
    are relabelled and refitted: the new lines' crossings must meet at least as many
    unlabelled blobs (within ``tol_mm``, in plane; one per line and slice) as the first
    fit has inlier centres on lost tubes (``inlier_tubes``), less ``margin``.
    """
    image = {j for j in sym.mapping if j is not None}
    new = [t for t in range(len(frame.tubes)) if t not in image]
    lost = [i for i, j in enumerate(sym.mapping) if j is None]
    is_lost = np.zeros(len(frame.tubes), bool)
    is_lost[lost] = True
    n_lost = int(np.count_nonzero(is_lost[inlier_tubes]))
    if not new or n_lost < margin:
        return True  # nothing (or too little) to lose: the full evaluation decides
    if len(free.uv) <= n_lost - margin:
        return False  # too few unlabelled blobs in all
    # The alternative pose as raw arrays (a RigidTransform is built only if it is weighed).
    rs, ts = sym.transform.rotation, sym.transform.translation
    rot = first_pose.rotation @ rs.T
    p = (frame.starts[new] - ts) @ rot.T + first_pose.translation  # (n, 3) LPS
    d = frame.directions[new] @ rot.T
    denom = free.normal @ d.T  # (S, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (np.einsum("sj,sj->s", free.origin, free.normal)[:, None] - free.normal @ p.T) / denom
    x = p[None] + lam[..., None] * d[None] - free.origin[:, None, :]  # (S, n, 3), from each plane's origin
    uv_new = np.stack([np.einsum("snj,sj->sn", x, free.u), np.einsum("snj,sj->sn", x, free.v)], axis=-1)
    dist = np.linalg.norm(uv_new[free.row] - free.uv[:, None, :], axis=-1)  # (M, n)
    near = np.where(np.isnan(dist), np.inf, dist) <= tol_mm
    hit = np.zeros(denom.shape, bool)
    m, t = np.nonzero(near)
    hit[free.row[m], t] = True
    return n_lost - int(np.count_nonzero(hit)) < margin


def _decide(hyps: list, frame: FrameModel, hints: PoseHints, params: HypothesisParams) -> HypothesisReport:
    # --- issue 11 (calib): one yardstick for "explained" across hypotheses. Each fit's own
    # outlier threshold scales with its own residuals, so a worse-fitting pose (the twin of
    # an as-built, calibrated frame, ~0.5 mm off everywhere) kept more centres than the
    # right pose (0.1 mm fit, its few bad centres rejected) and won on the count: a
    # confidently flipped pose. A centre now counts as explained by a hypothesis when its
    # residual is within the most lenient of the hypotheses' thresholds. ---
    explained = _explained_counts(hyps, frame)
    n_max = max(explained)
    penalty = [(n_max - e) + h.n_absent for e, h in zip(explained, hyps)]
    best = _best(hyps, penalty)
    b = hyps[best]
    dof = max(2 * b.n_explained - 6, 1)
    sigma2 = max(b.rss / dof, 1e-12)
    remaining = [best]
    for i, h in enumerate(hyps):
        if i == best or _rotation_deg(h.pose, b.pose) < params.same_pose_deg:
            continue
        excluded = (penalty[i] - penalty[best] >= params.penalty_margin
                    or (h.rss - b.rss) / sigma2 >= params.chi2_margin)
        if not excluded:
            remaining.append(i)
    report = dict(hypotheses=tuple(hyps), best=best, remaining=tuple(remaining), penalties=tuple(penalty))
    if len(remaining) == 1:
        return HypothesisReport(chosen=best, decided_by="images", failure=None, **report)
    chosen, decided_by, failure, keep = _apply_hints([hyps[i] for i in remaining], frame, hints, params)
    return HypothesisReport(chosen=None if chosen is None else remaining[chosen], decided_by=decided_by,
                            failure=failure, undecided=tuple(remaining[i] for i in keep), **report)


#: Residual sums of squares equal to this relative precision are one tie (rounding,
#: not evidence), broken in the order the hypotheses were met: the first fit first.
_RSS_TIE = 1e-9


def _best(hyps: list, penalty: list) -> int:
    """The lowest penalty, then the lowest residual sum of squares (ties: the first)."""
    cands = [i for i, p in enumerate(penalty) if p == min(penalty)]
    lowest = min(hyps[i].rss for i in cands)
    return next(i for i in cands if hyps[i].rss <= lowest + _RSS_TIE * abs(lowest))


def _explained_counts(hyps: list, frame: FrameModel) -> list[int]:
    """Per hypothesis, its labelled centres within the most lenient hypothesis's outlier
    threshold (its own inlier count when no fit has a threshold). Issue 11 (calib)."""
    limits = [h.fit.threshold_mm for h in hyps if h.fit.threshold_mm is not None]
    if not limits or len(hyps) == 1:
        return [h.n_explained for h in hyps]
    limit = max(limits)
    out = []
    for h in hyps:
        r = np.linalg.norm(in_plane_residuals_mm(h.pose, frame, h.observations), axis=1)
        out.append(int(np.count_nonzero(r <= limit)))
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two unit vectors, degrees (atan2: exact near 0 and 180 as well)."""
    return float(np.degrees(np.arctan2(np.linalg.norm(_cross(a, b)), float(a @ b))))


def _apply_hints(cands: list, frame: FrameModel, hints: PoseHints, params: HypothesisParams):
    """Keep the poses consistent with every informative hint; one left is chosen.

    For each hint, each pose gets an angle: between the hinted frame axis and the hint
    direction (``z_toward``, ``x_toward``), or the rotation to the ``near`` pose. The hint
    is informative when the smallest angle is at most ``90 - hint_margin_deg`` (``near``:
    ``near_max_deg``); a pose is consistent with it when its angle is within
    ``2 * hint_margin_deg`` of the smallest. An uninformative hint excludes nothing.
    """
    angles = []  # (hint name, per-pose angles, informative limit)
    if hints.z_toward is not None:
        angles.append(("z_toward", [_angle_deg(h.pose.rotation[:, 2], hints.z_toward) for h in cands],
                       90.0 - params.hint_margin_deg))
    if hints.x_toward is not None:
        angles.append(("x_toward", [_angle_deg(h.pose.rotation[:, 0], hints.x_toward) for h in cands],
                       90.0 - params.hint_margin_deg))
    if hints.near is not None:
        angles.append(("near", [_rotation_deg(h.pose, hints.near) for h in cands], params.near_max_deg))
    keep = set(range(len(cands)))
    used = []
    for name, a, limit in angles:
        if min(a) > limit:
            continue  # the hint is nowhere near any pose the images allow: it decides nothing
        ok = {i for i in range(len(cands)) if a[i] <= min(a) + 2 * params.hint_margin_deg}
        if keep - ok:
            used.append(name)
        keep &= ok
    # Poses in order of agreement with the hints (the first is shown when undecided);
    # angles equal to a micro-degree are a tie, kept in the order the poses were met.
    order = sorted(keep or range(len(cands)), key=lambda i: [round(a[i], 6) for _, a, _ in angles])
    if len(keep) == 1:
        return keep.pop(), ",".join(used), None, order
    if not keep:
        return None, "", Failure(Reason.HINTS_DISAGREE, f"the hints ({hints.describe()}) point to different poses "
                                 "among those the images allow", (Fix("check_hints", tuple(hints.labels)),)), order
    return None, "", _ambiguity([cands[i] for i in order], frame, hints, params), order


def _axis_name(axis: np.ndarray) -> str:
    if np.abs(axis).max() > 0.99:
        return ["x", "y", "z"][int(np.argmax(np.abs(axis)))]
    return "(" + ", ".join(f"{a:.2f}" for a in axis) + ")"


def _nearest_letters(axes) -> tuple[str, ...]:
    """The patient direction nearest each axis (unit LPS vectors), when they differ for
    every axis (so each letter decides); ``()`` otherwise (any letter may)."""
    letters = tuple(max(DIRECTIONS, key=lambda k: float(DIRECTIONS[k] @ a)) for a in axes)
    return letters if len(set(letters)) == len(letters) else ()


def _turns(first: Hypothesis, others: list) -> list[str]:
    """How each of ``others`` is turned from ``first``, in words (frame axes)."""
    out = []
    for h in others:
        rel = first.pose.inverse() @ h.pose
        v = rel.as_rotvec()
        out.append(f"{rel.rotation_angle_deg:.0f} deg about the frame's {_axis_name(v / (np.linalg.norm(v) or 1))} axis")
    return out


def _twin_failure(first: Hypothesis, hints: PoseHints, z_fix: Fix) -> Failure:
    """The frame's 180-degree twin, with no z hint or one too near perpendicular."""
    if hints.z_toward is None:
        return Failure(Reason.TWIN, "cannot tell the frame from its 180-degree twin (the frame looks the same "
                       "turned 180 deg about its y axis)", (z_fix,))
    angle = _angle_deg(first.pose.rotation[:, 2], hints.z_toward)
    return Failure(Reason.TWIN, f"cannot tell the frame from its 180-degree twin: its z axis is {angle:.0f} deg "
                   f"from the hint direction ({hints.describe()}), too close to perpendicular", (z_fix,))


def _ambiguity(cands: list, frame: FrameModel, hints: PoseHints, params: HypothesisParams) -> Failure:
    """Why the poses ``cands`` (the hints' favourite first) cannot be told apart, and the
    hints that would decide."""
    first = cands[0]
    alts = _turns(first, cands[1:])
    far = np.cos(np.radians(2 * params.hint_margin_deg))
    z_differ = any(float(h.pose.rotation[:, 2] @ first.pose.rotation[:, 2]) < far for h in cands[1:])
    x_differ = any(float(h.pose.rotation[:, 0] @ first.pose.rotation[:, 0]) < far for h in cands[1:])
    z_fix = Fix("z_toward", _nearest_letters([h.pose.rotation[:, 2] for h in cands]))
    if all(h.symmetry is None or h.symmetry.exact for h in cands) and z_differ:
        return _twin_failure(first, hints, z_fix)
    empties = sorted({n for h in cands if h.symmetry is not None and not h.symmetry.exact
                      for n in h.symmetry.missing_names(frame)})
    why = "the images explain the blobs equally well with the frame turned " + " or ".join(alts)
    if empties:
        why += (f" (tube(s) {', '.join(empties)} would then be empty or out of view, or a bright object along "
                "a line where the frame has no tube imitates one: check that every tube is filled and inside "
                "the field of view, and that nothing tube-like lies against the frame)")
    fixes = [z_fix] if z_differ else []
    if x_differ or not z_differ:
        fixes.append(Fix("x_toward", _nearest_letters([h.pose.rotation[:, 0] for h in cands])))
    fixes.append(Fix("near"))
    given = f"; hints given: {hints.describe()}" if hints.labels else ""
    return Failure(Reason.AMBIGUOUS, f"cannot decide the pose: {why}{given}", tuple(fixes))
