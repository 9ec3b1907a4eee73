"""What each degree of freedom of a pose rests on, and the error a thin support hides.

A least-squares pose is only as good as the centres that decide each of its parameters.
The frame's position along its own z axis and, in a single slice, its tilts are decided
by the diagonal tubes alone: when the diagonals' sections are left out (off-shape,
crowded, cut), that parameter can rest on one or two centres. Such a centre's error
then goes into the pose whole and leaves **no residual** (the pose moves until the
centre fits), so the noise measured from the residuals (:mod:`zframe.uncertainty`)
cannot show it and the bound is too tight: the issue-23 scan was 0.6 mm off along frame
z with a 0.26 mm bound, its z position resting on one biased diagonal centre.

This module counts, for each pose parameter, the independent centres and slices it
rests on, and when one rests on fewer than :data:`MIN_CENTRES` centres or on the
centres of one slice (:data:`MIN_SLICES`), it says so and widens the uncertainty by a
**systematic per-centre error** that the residuals cannot measure there, sized from
what the other centres show the model and the images are off by (see
:func:`systematic_sd_mm`). The widened bound then goes to the verdict's target-error
check (``QualityParams.max_tre_95_mm``), which refuses a pose whose bound exceeds it.

The residuals do not start checking those centres all at once at :data:`MIN_CENTRES`:
with ``N`` of them the spread about their own fit has about ``N - 1`` degrees of
freedom, and an error the ``N`` centres **share** (air along the top of a short fill,
a tube off its model: every section of the tube moved alike) leaves none. So a
parameter resting on fewer than :data:`FULL_CENTRES` centres or :data:`FULL_SLICES`
slices gets a share of the same widening (:attr:`ParameterSupport.weight`: 1 below the
minimum, falling linearly to 0 at half again the minimum), and the systematic error is
taken either independent from centre to centre or shared by each diagonal tube's
centres (which the frame z position and tilts absorb whole), whichever moves the target
more (the residuals cannot tell which: :func:`systematic_pose_covariance`). Measured on
the bench ``uncertainty`` study's "few diagonal crossings" condition (diagonals filled
over 9 mm of their length, seen in 2-3 slices each): two poses whose frame z or tilt
rested on 3.3-3.6 centres in 2.7-3.1 slices, 0.6 mm and 1.5 deg off, with bounds their
true TRE exceeded 1.08x and 1.75x, and no widening at all.

Counting
--------
The pose parameters here are the frame's own: rotations about frame x, y, z and
translations along frame x, y, z, about and of the frame centre (the model's bounding-box
centre). With ``A = J^T J`` from the whitened Jacobian ``J`` of the in-plane residuals
with respect to them, parameter ``j`` has variance ``V_j = (A^-1)_jj``; without centre
(or slice) ``i`` it would have ``V_j^(-i)`` (a rank-2 downdate, Woodbury). The share of
parameter ``j``'s information that ``i`` carries is ``s_ij = 1 - V_j / V_j^(-i)``: 1 when
``i`` alone decides ``j`` (without it ``j`` is undetermined), ``1 / N`` for one of ``N``
centres that weigh alike. The number of independent centres ``j`` rests on is
``1 / max_i s_ij``; the same with whole slices removed counts the slices.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .geometry import FrameModel
from .observations import Observations
from .solving import in_plane_residuals_mm, residual_jacobian
from .transform import RigidTransform
from .uncertainty import PoseUncertainty, _Parts, _kind, _summary, _target_jacobian, _whitening

__all__ = ["FULL_CENTRES", "FULL_SLICES", "MIN_CENTRES", "MIN_SLICES", "PARAMETER_NAMES", "ParameterSupport",
           "PoseSupport", "SupportedUncertainty", "assess_support", "pose_support", "shape_bias_fraction",
           "systematic_covariances", "systematic_pose_covariance", "systematic_sd_mm"]

#: A pose parameter resting on fewer independent centres than this is thinly supported:
#: two centres can each be biased without a residual to show it (the pose fits both
#: exactly); from three on, one biased centre leaves residuals in the others.
MIN_CENTRES = 3.0
#: A parameter resting on fewer effective slices than this rests on one slice: an error
#: shared by that slice (its position, a local distortion) is then not averaged at all.
MIN_SLICES = 1.5
#: From this many independent centres (slices) on, a parameter's centres are taken as
#: checked by their residuals, and no systematic widening is added; between the minimum
#: and this the widening's weight falls linearly (:attr:`ParameterSupport.weight`).
#: Half again the minimum: at 3 equal centres their spread about their own fit has 2
#: degrees of freedom, at 4.5 it has 3.5 (where the 95 % prediction factor of a 3D
#: error with an estimated scale, ``sqrt(3 F(3, dof) / chi2(3))``, has fallen from 2.7
#: to 1.7). An empirical setting, measured on the bench ``uncertainty`` study (README,
#: issue 23): the issue-protocol phantoms' parameters rest on 6 or more centres and 4.6
#: or more slices (not widened); with air along the diagonals many rest on 3-6 centres
#: and 2.4-5 slices, already covered (49 of 50) without a widening, which a ramp to
#: twice the minimum widened 2.3x (median bound) and this one 5 %.
FULL_CENTRES = 1.5 * MIN_CENTRES
FULL_SLICES = 1.5 * MIN_SLICES
#: Names of the frame-axis pose parameters, in order.
PARAMETER_NAMES = ("rotation about frame x", "rotation about frame y", "rotation about frame z",
                   "position along frame x", "position along frame y", "position along frame z")


@dataclass(frozen=True)
class ParameterSupport:
    """What one pose parameter rests on.

    Attributes
    ----------
    name : str
        One of :data:`PARAMETER_NAMES`.
    centres : float
        Effective number of independent centres deciding it (participation ratio).
    slices : float
        Effective number of slices deciding it.
    tubes : tuple of str
        Tubes whose centres carry at least 10 % of its variance, largest share first.
    """

    name: str
    centres: float
    slices: float
    tubes: tuple

    @property
    def thin(self) -> bool:
        return self.centres < MIN_CENTRES or self.slices < MIN_SLICES

    @property
    def weight(self) -> float:
        """Share (0-1) of the systematic widening this parameter's support calls for: 1
        when thin, 0 from :data:`FULL_CENTRES` centres and :data:`FULL_SLICES` slices
        on, linear in between (the larger of the two ramps)."""
        by_centres = (FULL_CENTRES - self.centres) / (FULL_CENTRES - MIN_CENTRES)
        by_slices = (FULL_SLICES - self.slices) / (FULL_SLICES - MIN_SLICES)
        return float(np.clip(max(by_centres, by_slices), 0.0, 1.0))

    def describe(self) -> str:
        why = []
        if self.centres < MIN_CENTRES:
            why.append(f"{self.centres:.1f} independent centre(s)")
        if self.slices < MIN_SLICES:
            why.append("the centres of one slice")
        if not why:  # partly checked: say both counts
            why.append(f"only {self.centres:.1f} independent centres in {self.slices:.1f} slices")
        return f"the {self.name} rests on {' and '.join(why)} ({', '.join(self.tubes) or 'no tube'})"


@dataclass(frozen=True)
class PoseSupport:
    """Support of every pose parameter, and the systematic term used when thin.

    Attributes
    ----------
    parameters : tuple of ParameterSupport
        In :data:`PARAMETER_NAMES` order.
    systematic_sd_mm : float
        Per-centre systematic error SD per in-plane axis (mm) added to the uncertainty
        when a parameter is thin or partly checked (0 when none is).
    source : str
        Where ``systematic_sd_mm`` comes from, and how it was added.
    """

    parameters: tuple
    systematic_sd_mm: float = 0.0
    source: str = ""

    @property
    def thin(self) -> tuple:
        return tuple(p for p in self.parameters if p.thin)

    @property
    def partly_checked(self) -> tuple:
        """The parameters with a share of the systematic widening (the thin ones too)."""
        return tuple(p for p in self.parameters if p.weight > 0)

    @property
    def weight(self) -> float:
        """The widening's weight: the largest of the parameters' (0 when none calls for it)."""
        return max((p.weight for p in self.parameters), default=0.0)

    def describe(self) -> str:
        """One sentence for the result's warnings (empty when every parameter is checked)."""
        if not self.partly_checked:
            return ""
        full = self.weight >= 1.0
        residual, share = ("no residual", "") if full else ("little residual", f"{self.weight:.0%} of ")
        return ("; ".join(p.describe() for p in self.partly_checked)
                + f": its error leaves {residual}, so the uncertainty is widened by {share}a systematic "
                  f"error of up to {self.systematic_sd_mm:.2f} mm SD per centre ({self.source}); to decide it, scan "
                  "more slices through the diagonal tubes (a thicker slab or more slices) and check they are filled")

    def to_dict(self) -> dict:
        return {
            "parameters": [{"name": p.name, "centres": round(float(p.centres), 2), "slices": round(float(p.slices), 2),
                            "tubes": list(p.tubes), "thin": bool(p.thin), "weight": round(p.weight, 3)}
                           for p in self.parameters],
            "systematic_sd_mm": round(float(self.systematic_sd_mm), 6),
            "systematic_weight": round(float(self.weight), 3),
            "source": self.source,
        }


def _frame_parameter_map(frame: FrameModel, pose: RigidTransform) -> np.ndarray:
    """``T`` (6x6) with ``(w, dt) = T (a, b)``: ``(w, dt)`` the LPS parameters of
    :mod:`zframe.uncertainty`, ``a`` a rotation about the frame axes through the frame
    centre (rad), ``b`` a shift of the frame centre along the frame axes (mm)."""
    r = pose.rotation
    rc = r @ np.asarray(frame.centre, float)
    skew = np.array([[0.0, -rc[2], rc[1]], [rc[2], 0.0, -rc[0]], [-rc[1], rc[0], 0.0]])
    t = np.zeros((6, 6))
    t[:3, :3] = r
    t[3:, :3] = -skew @ r
    t[3:, 3:] = r
    return t


def _information_shares(jac: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """``s[g, j] = 1 - V_j / V_j^(-g)``: the share of parameter ``j``'s information
    carried by the residual rows of group ``g`` (``groups``: one label per row); 1 where
    the other rows leave ``j`` undetermined."""
    a = jac.T @ jac
    scale = np.sqrt(np.maximum(np.diag(a), 1e-300))  # rad and mm columns on one footing
    norm = np.outer(scale, scale)
    var = np.diag(np.linalg.pinv(a / norm)) / scale**2
    labels, group = np.unique(groups, return_inverse=True)
    # Every group's information without it at once (one batched eigh; LAPACK per matrix):
    # each group's J_g^T J_g as the sum of its rows' outer products.
    order = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[order], np.arange(len(labels)))
    own = np.add.reduceat((jac[:, :, None] * jac[:, None, :])[order].reshape(len(jac), -1), starts, axis=0)
    without = (a - own.reshape(len(labels), *a.shape)) / norm
    evals, evecs = np.linalg.eigh(without)
    null = evals < 1e-10 * np.maximum(evals.max(axis=1, keepdims=True), 1e-300)
    undetermined = ((np.abs(evecs) > 1e-6) & null[:, None, :]).any(axis=2)
    inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, evals))
    var_without = np.einsum("gjk,gk,gjk->gj", evecs, inv, evecs) / scale**2
    # An undetermined parameter's ratio is computed and discarded (np.where evaluates both
    # sides): its overflow is not a warning the caller can act on.
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        out = np.where(undetermined, 1.0, 1.0 - var / np.maximum(var_without, 1e-300))
    return np.clip(out, 0.0, 1.0)


def pose_support(frame: FrameModel, obs: Observations, pose: RigidTransform, whitening: np.ndarray | None = None
                 ) -> PoseSupport:
    """Count the centres and slices each frame-axis pose parameter rests on.

    Parameters
    ----------
    frame : FrameModel
    obs : Observations
        The centres the fit kept (LPS mm).
    pose : RigidTransform
        frame -> LPS, mm.
    whitening : (N, 2, 2) ndarray, optional
        The solver's whitening (default: the multi-slice solver's rule).

    Returns
    -------
    PoseSupport
        With ``systematic_sd_mm`` 0 (see :func:`assess_support`).
    """
    n = len(obs)
    w = _whitening(pose, frame, obs) if whitening is None else np.asarray(whitening, float)
    jac = residual_jacobian(pose, frame, obs).reshape(n, 2, 6)
    jac = np.einsum("nij,njk->nik", w, jac).reshape(2 * n, 6) @ _frame_parameter_map(frame, pose)
    rows_centre = np.repeat(np.arange(n), 2)
    by_centre = _information_shares(jac, rows_centre)  # (n, 6)
    by_slice = _information_shares(jac, np.repeat(np.asarray(obs.slice_index), 2))
    tubes = np.asarray(obs.tube)
    params = []
    for j, name in enumerate(PARAMETER_NAMES):
        share = by_centre[:, j]
        per_tube = {int(t): float(share[tubes == t].sum()) for t in np.unique(tubes)}
        total = max(sum(per_tube.values()), 1e-300)
        names = tuple(frame.tubes[t].name for t, x in sorted(per_tube.items(), key=lambda kv: -kv[1])
                      if x >= 0.1 * total)
        params.append(ParameterSupport(name, 1.0 / max(float(share.max()), 1e-12),
                                       1.0 / max(float(by_slice[:, j].max()), 1e-12), names))
    return PoseSupport(tuple(params))


def systematic_sd_mm(frame: FrameModel, obs: Observations, pose: RigidTransform) -> tuple[float, str]:
    """The per-centre systematic error SD (mm, per in-plane axis) that the checkable
    centres show, and where it comes from.

    The largest of: the spread of the per-tube mean residuals (an error each tube's
    centres share: the frame off its model, shading, a partial fill; RMS over tubes
    with 2+ centres of the mean residual vector, per axis), the RMS residual of a centre
    (per axis), and, for a calibrated frame, the calibration's own residual RMS after
    its fit (``metadata["calibration"]``, per axis).
    """
    res = in_plane_residuals_mm(pose, frame, obs)
    tubes = np.asarray(obs.tube)
    means = [res[tubes == t].mean(axis=0) for t in np.unique(tubes) if (tubes == t).sum() >= 2]
    cands = []
    if means:
        cands.append((float(np.sqrt(np.mean(np.square(means)))), "the spread of the per-tube mean residuals"))
    if len(res):
        cands.append((float(np.sqrt(np.mean(np.square(res)))), "the RMS residual of a centre"))
    calib = frame.metadata.get("calibration") if isinstance(frame.metadata, dict) else None
    if isinstance(calib, dict):
        resid = calib.get("residuals") if isinstance(calib.get("residuals"), dict) else {}
        after = resid.get("rms_after_mm", calib.get("residual_rms_after_mm"))
        if isinstance(after, (int, float)) and np.isfinite(after):
            cands.append((float(after) / np.sqrt(2.0), "the frame calibration's residuals"))
    if not cands:
        return 0.0, "no residuals"
    return max(cands)


def shape_bias_fraction(shape_tolerance: float) -> float:
    """The largest centre shift, as a fraction of the section's semi-axis, of a section
    whose second moment along an axis is cut to ``1 / shape_tolerance`` of a whole one
    (the most a cut the shape check lets through can move the centre): for a uniform
    profile ``[-a, a]`` cut to ``[-a, a - c]``, the moment falls by ``((2a - c) / 2a)^2``
    and the centre moves by ``c / 2``, so the shift is ``(1 - 1 / sqrt(tol)) a``.

    >>> round(shape_bias_fraction(1.33), 3)
    0.133
    """
    return float(1.0 - 1.0 / np.sqrt(max(float(shape_tolerance), 1.0)))


def systematic_covariances(frame: FrameModel, obs: Observations, pose: RigidTransform, thickness_mm: float,
                           shape_tolerance: float) -> tuple[np.ndarray, float, str]:
    """Per-centre systematic error covariances ``(N, 2, 2)`` (mm^2, slice ``(u, v)``)
    for a thinly supported pose, its largest SD (mm) and a description.

    Two parts, added: the error the checkable centres show (:func:`systematic_sd_mm`,
    isotropic), and the bias a section that passed the shape check may still carry, a
    shift uniform within ``+- shape_bias_fraction(tol) a`` along each axis (``a`` the
    section's nominal semi-axis: the tube radius across, ``2 sqrt((r / cos)^2 / 4 +
    T^2 tan^2 / 12)`` along a tilted tube's in-plane direction). A centre that decides a
    parameter alone is checked by nothing else: it is given no more credit than that.
    """
    sd_res, source = systematic_sd_mm(frame, obs, pose)
    n = obs.normal
    dirs = pose.apply_vector(frame.directions[obs.tube])
    cos_t = np.clip(np.abs((dirs * n).sum(1)), 1e-3, 1.0)
    tan2 = (1.0 - cos_t**2) / cos_t**2
    r = frame.radii_mm[obs.tube]
    along = 2.0 * np.sqrt((r / cos_t) ** 2 / 4.0 + thickness_mm**2 * tan2 / 12.0)
    ip = dirs - (dirs * n).sum(1)[:, None] * n
    d = np.stack([(ip * obs.u_dir).sum(1), (ip * obs.v_dir).sum(1)], axis=1)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(norm > 1e-6, d / np.maximum(norm, 1e-12), [1.0, 0.0])
    f = shape_bias_fraction(shape_tolerance)
    var_across = (f * r) ** 2 / 3.0
    var_along = (f * along) ** 2 / 3.0
    cov = (sd_res**2 + var_across)[:, None, None] * np.eye(2) + (var_along - var_across)[:, None, None] * \
        np.einsum("ni,nj->nij", d, d)
    largest = float(np.sqrt(np.max(sd_res**2 + var_along)))
    return cov, largest, (f"{source}, {sd_res:.2f} mm, and the bias a section within the shape check may carry, "
                          f"up to {f:.0%} of its semi-axis")


@dataclass(frozen=True, eq=False)
class SupportedUncertainty(PoseUncertainty):
    """A pose uncertainty with what each pose parameter rests on (``support``); its JSON
    block adds ``"support"``, and re-targeting keeps it."""

    support: PoseSupport | None = None

    def to_dict(self) -> dict:
        out = super().to_dict()
        if self.support is not None:
            out["support"] = self.support.to_dict()
        return out

    def at_target(self, target_frame_mm) -> SupportedUncertainty:
        return _with_support(super().at_target(target_frame_mm), self.support)


def _with_support(u: PoseUncertainty, support: PoseSupport) -> SupportedUncertainty:
    values = {f.name: getattr(u, f.name) for f in dataclasses.fields(PoseUncertainty)}
    return SupportedUncertainty(**values, support=support)


def _sqrt_psd(cov: np.ndarray) -> np.ndarray:
    """Symmetric square roots of ``(N, 2, 2)`` positive semi-definite matrices."""
    evals, evecs = np.linalg.eigh(cov)
    return np.einsum("nij,nj,nkj->nik", evecs, np.sqrt(np.clip(evals, 0.0, None)), evecs)


def systematic_pose_covariance(gain: np.ndarray, whitening: np.ndarray, cov: np.ndarray, shared_by: np.ndarray,
                               target_jacobian: np.ndarray) -> tuple[np.ndarray, str]:
    """The pose covariance (6x6, the parameters of ``gain``) of per-centre systematic
    errors of covariance ``cov`` (``(N, 2, 2)``, mm^2, slice ``(u, v)``), taken either
    **independent** from centre to centre or **shared** by the centres with one label
    in ``shared_by`` (one error per label, ``cov_i^(1/2) z_label`` in centre ``i``; a
    negative label: the centre's own), whichever gives the target the larger variance;
    and which it was.

    The residuals cannot tell the two apart where a parameter rests on few centres (an
    error that a tube's sections share moves the pose until they fit; independent ones
    do too), and they act differently: a shared one shifts without tilting,
    independent ones at the slab's two ends tilt. The target's variance is linear in
    the correlation between them, so its worst case is one of the two ends.

    ``gain`` is ``(6, N, 2)``: the least-squares pose change per whitened residual;
    ``whitening`` ``(N, 2, 2)``; ``target_jacobian`` ``(3, 6)``.
    """
    per = np.einsum("ani,nij,njk->ank", gain, whitening, _sqrt_psd(cov))  # (6, N, 2)
    independent = np.einsum("ank,bnk->ab", per, per)
    labels = np.asarray(shared_by, int)
    own = labels < 0
    labels = np.where(own, labels.max(initial=0) + 1 + np.arange(len(labels)), labels)
    _, group = np.unique(labels, return_inverse=True)
    by_group = np.zeros((per.shape[0], group.max(initial=-1) + 1, 2))
    np.add.at(by_group, (slice(None), group), per)
    shared = np.einsum("atk,btk->ab", by_group, by_group)
    a = np.asarray(target_jacobian, float)
    if np.trace(a @ shared @ a.T) > np.trace(a @ independent @ a.T):
        return 0.5 * (shared + shared.T), "shared by each diagonal tube's centres"
    return 0.5 * (independent + independent.T), "independent from centre to centre"


def assess_support(frame: FrameModel, obs: Observations, pose: RigidTransform, uncertainty, thickness_mm: float,
                   shape_tolerance: float | None = 1.33):
    """Count what the pose rests on; widen ``uncertainty`` when a parameter is thin or
    partly checked.

    Parameters
    ----------
    frame : FrameModel
    obs : Observations
        The fit's inlier centres (LPS mm).
    pose : RigidTransform
        frame -> LPS, mm.
    uncertainty : PoseUncertainty
        From :func:`zframe.uncertainty.pose_uncertainty` on the same centres.
    thickness_mm : float
        Slice thickness (the sections' nominal length along a tilted tube).
    shape_tolerance : float or None
        The labelling's shape check (``MatchParams.shape_tolerance``; None: no check,
        taken as 1.33, the default).

    Returns
    -------
    (SupportedUncertainty, str)
        The uncertainty (widened by ``weight G S G^T``, ``G`` the least-squares gain
        of the whitened fit, ``S`` the whitened :func:`systematic_covariances`, either
        independent or shared by each diagonal tube's centres as
        :func:`systematic_pose_covariance` chooses, ``weight`` the support's
        :attr:`PoseSupport.weight`) with its support, and the sentence for the
        warnings ("" when every parameter is checked).
    """
    w = _whitening(pose, frame, obs)
    support = pose_support(frame, obs, pose, w)
    weight = support.weight
    if weight <= 0.0:
        return _with_support(uncertainty, support), ""
    tol = 1.33 if shape_tolerance is None else float(shape_tolerance)
    cov, largest, source = systematic_covariances(frame, obs, pose, thickness_mm, tol)
    n = len(obs)
    jac = np.einsum("nij,njk->nik", w, residual_jacobian(pose, frame, obs).reshape(n, 2, 6)).reshape(2 * n, 6)
    gain = (np.linalg.pinv(jac.T @ jac) @ jac.T).reshape(6, n, 2)  # LPS parameters, whitened residuals
    # A diagonal tube's sections can share an error (air along its top, a partial fill)
    # that the frame z position and tilts absorb whole; a parallel tube's shared error is
    # measured by the per-tube variance component (zframe.uncertainty) instead.
    diagonal = np.array([_kind(frame.tubes[int(t)]) == "diagonal" for t in obs.tube], bool)
    extra, how = systematic_pose_covariance(gain, w, cov, np.where(diagonal, obs.tube, -1),
                                            _target_jacobian(pose, np.asarray(uncertainty.target_frame_mm, float)))
    support = dataclasses.replace(support, systematic_sd_mm=largest, source=f"{source}; {how}")
    p = uncertainty.parts
    k = len(p.scales)
    scale_cov = np.zeros((k + 1, k + 1))
    scale_cov[:k, :k] = p.scale_cov
    parts = _Parts(np.append(p.scales, weight), scale_cov, np.concatenate([p.unit_covs, extra[None]]))
    widened = _summary(parts, uncertainty.frame_to_lps, uncertainty.target_frame_mm, uncertainty.noise_sd_mm,
                       uncertainty.tube_sd_mm, uncertainty.n_centres)
    return _with_support(widened, support), support.describe()
