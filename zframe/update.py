"""A fast update of a known pose from one or a few new slices (the streaming driver's step).

A tracker that follows the frame slice by slice knows a pose already (and its
uncertainty). For each new slice it does not need the whole pipeline: it labels the new
slice's blobs where the known pose puts the tubes (:func:`zframe.matching.label_by_pose`),
measures how far those centres are from that pose relative to their noise, refits
warm-started at the known pose, and judges (:func:`update_pose`):

- **distance**: the in-plane residuals ``r`` of the new centres under the prior pose,
  against their covariance ``C = N + J Sigma J^T``: ``N`` the centre noise the prior
  fit measured from its own residuals (per tube kind, plus the error shared by the
  centres of one tube, :class:`~zframe.uncertainty.PoseUncertainty`), ``J Sigma J^T``
  the prior pose's own uncertainty seen at the new centres (``J`` the residuals'
  Jacobian, :func:`zframe.solving.residual_jacobian`). ``chi2 = r^T C^-1 r`` follows a
  chi-square law with ``2n`` degrees of freedom while the frame is still;
- **judge**: moved when its upper tail probability is below ``UpdateParams.alpha``;
- **refit**: still, the prior's centres and the new ones together (the labels of the new
  slices refined until they settle, :func:`zframe.refine.settle`); moved, the new
  centres alone, warm-started at the prior pose (when they determine a pose).

The settled pose of a tracker is not this: it is :func:`zframe.localization.localize_detections`
on the cached detections of the still slices, which equals :func:`zframe.localize` on
those slices (for a still slice, from a warm-started refit of the whole window's
labels, :func:`zframe.tracking.stages.warm`, when that is the fit ``localize``'s refine
reaches). Spaces: poses frame -> LPS (mm), centres LPS mm.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .distributions import chi2_sf  # scipy.stats' chi2.sf, without importing it
from .fixes import Failure, Reason
from .matching import MatchParams, PoseLabels
from .observations import Observations
from .plane import SliceStack
from .refine import LabelledFit, label_observations, settle
from .robust import Estimator
from .slices import slice_ranges
from .solving import FailedFit, in_plane_residuals_mm, residual_jacobian
from .transform import RigidTransform
from .uncertainty import PoseUncertainty

__all__ = ["PoseUpdate", "Prior", "UpdateParams", "update_pose"]


@dataclass(frozen=True)
class UpdateParams:
    """How an update is judged.

    Attributes
    ----------
    alpha : float
        Probability of calling a still frame moved at one update (1e-4: a tracker
        updating at each of 1,000 slices raises about one false alarm in ten runs).
    min_centres : int
        Fewest new centres that are tested at all (fewer: ``moved`` is False and the
        p-value NaN).
    """

    alpha: float = 1e-4
    min_centres: int = 2

    def __post_init__(self):
        if not (isinstance(self.alpha, float) and 0 < self.alpha < 1):
            raise ValueError(f"UpdateParams.alpha must be a probability in (0, 1), got {self.alpha!r}")
        if not (isinstance(self.min_centres, int) and self.min_centres >= 1):
            raise ValueError(f"UpdateParams.min_centres must be a positive integer, got {self.min_centres!r}")


@dataclass(frozen=True, eq=False)
class Prior:
    """What is known before the update.

    Attributes
    ----------
    pose : RigidTransform
        frame -> LPS (mm).
    uncertainty : PoseUncertainty
        Its covariance and the centre noise its fit measured.
    observations : Observations or None
        The centres it was fitted to (LPS mm; inliers only), refitted with the new ones.
    """

    pose: RigidTransform
    uncertainty: PoseUncertainty
    observations: Observations | None = None

    @classmethod
    def from_localization(cls, loc) -> Prior:
        """The prior of a successful :class:`~zframe.localization.Localization`."""
        if not loc.ok or loc.uncertainty is None:
            raise ValueError("a prior needs a successful localization with an uncertainty")
        fit, obs = loc.stages.fit, loc.stages.observations
        return cls(loc.pose, loc.uncertainty, obs.select(fit.inliers))


@dataclass(frozen=True, eq=False)
class PoseUpdate:
    """The result of :func:`update_pose`.

    Attributes
    ----------
    prior : Prior
    labels : mapping slice -> PoseLabels
        The new slices labelled by the prior pose.
    observations : Observations
        Their labelled centres (LPS mm).
    distances : (n,) ndarray
        Each new centre's Mahalanobis distance from the prior pose (its own 2x2 block
        of ``C``; about 1.2 on average for a still frame).
    chi2 : float
        ``r^T C^-1 r`` of all new centres together.
    dof : int
        ``2 n``.
    p_value : float
        Upper tail probability of ``chi2`` (NaN when fewer than ``min_centres``).
    moved : bool
        ``p_value < alpha``: the new centres disagree with the prior pose beyond noise.
    fit : LabelledFit
        The warm-started refit (module docstring); falsy when there is none.
    failure : Failure or None
        No centre of the frame where the prior pose puts it in the new slices.
    """

    prior: Prior
    labels: Mapping[int, PoseLabels]
    observations: Observations
    distances: np.ndarray
    chi2: float
    dof: int
    p_value: float
    moved: bool
    fit: LabelledFit
    failure: Failure | None = None

    @property
    def pose(self) -> RigidTransform | None:
        """The refitted pose (frame -> LPS), None without a fit."""
        return self.fit.pose if self.fit else None


def _noise_covariance(obs: Observations, frame, u: PoseUncertainty) -> np.ndarray:
    """``(2n, 2n)`` in-plane noise covariance of centres (mm^2): per tube kind, plus the
    error shared by all centres of one tube (as the prior fit measured them)."""
    sd = u.noise_sd_mm
    kind_sd = np.array([sd.get("all", sd.get("parallel" if frame.tubes[int(t)].is_parallel else "diagonal", 0.0))
                        for t in obs.tube], float)
    same = (obs.tube[:, None] == obs.tube[None, :]).astype(float) * u.tube_sd_mm**2
    return np.kron(same + np.diag(kind_sd**2), np.eye(2))  # rows (centre, u / v)


def _distance(obs: Observations, frame, prior: Prior) -> tuple[np.ndarray, float]:
    """Per-centre Mahalanobis distances and the joint ``chi2`` of the new centres."""
    pose, u = prior.pose, prior.uncertainty
    r = in_plane_residuals_mm(pose, frame, obs).ravel()
    jac = residual_jacobian(pose, frame, obs)
    cov = _noise_covariance(obs, frame, u) + jac @ u.covariance @ jac.T
    cov += 1e-12 * np.eye(len(r))  # a zero noise estimate must not make C singular
    chi2 = float(r @ np.linalg.solve(cov, r))
    blocks = [cov[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(len(obs))]
    d = np.array([np.sqrt(r[2 * i:2 * i + 2] @ np.linalg.solve(b, r[2 * i:2 * i + 2])) for i, b in enumerate(blocks)])
    return d, chi2


def update_pose(prior: Prior, stack: SliceStack, detections: Mapping, estimator: Estimator,
                match: MatchParams = MatchParams(), params: UpdateParams = UpdateParams()) -> PoseUpdate:
    """Update a known pose from new slices (module docstring).

    Parameters
    ----------
    prior : Prior
        The pose known before (frame -> LPS), its uncertainty and its centres.
    stack : SliceStack
        The new slices (indices distinct from the prior's slices).
    detections : mapping slice -> SliceDetections
        Their candidate blobs.
    estimator : Estimator
        The solver the prior was fitted with (:meth:`zframe.robust.Estimator.named`).
    match : MatchParams
        Labelling by a pose (``tolerance_mm``, ...) and ``relabel_rounds``.
    params : UpdateParams

    Returns
    -------
    PoseUpdate
    """
    frame = estimator.frame
    labels, obs = label_observations(stack, detections, frame, prior.pose, match)
    n = len(obs)
    if n == 0:
        nothing = Failure(Reason.NOT_FOUND, f"no tube of the frame where the prior pose puts it in slice(s) "
                          f"{slice_ranges(stack.indices)}")
        return PoseUpdate(prior, labels, obs, np.zeros(0), 0.0, 0, float("nan"), False,
                          LabelledFit(labels, obs, FailedFit(estimator.method, "no new centre")), nothing)
    distances, chi2 = _distance(obs, frame, prior)
    tested = n >= params.min_centres
    p = float(chi2_sf(chi2, 2 * n)) if tested else float("nan")
    moved = bool(tested and p < params.alpha)
    fixed = None if moved else prior.observations
    start_obs = obs if fixed is None else Observations.concat([fixed, obs])
    start = estimator(start_obs, prior.pose)
    fit = (settle(stack, detections, estimator, LabelledFit(labels, start_obs, start), match, fixed) if start
           else LabelledFit(labels, start_obs, start))
    return PoseUpdate(prior, labels, obs, distances, chi2, 2 * n, p, moved, fit)
