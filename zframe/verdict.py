"""Judge a fitted pose: the quality limits the data can support, and each check's outcome.

Stage 7 of the pipeline: everything the earlier stages found -> a :class:`Verdict`
(ok, or the reasons the pose must not be used), with its limits beside it.

How far can a correct pose leave the centres from the model tubes? The expected
in-plane residual RMS is the root sum of squares of:

- **noise**: the detections' own centre noise (RMS of ``sqrt(trace(cov) / 2)``);
- **model tolerance**: how far the physical frame's tubes may be from its model
  (``model_tolerance_mm``; a calibrated model states its own, from its calibration);
- **distortion**: residual gradient non-linearity across the frame, proportional to
  its size (``distortion_per_mm`` times the RMS distance of the tube ends from the
  frame centre);
- **oblique smear**: a real slice profile is not the nominal rectangle, so an oblique
  tube's section centre is uncertain along its in-plane direction by about
  ``oblique_smear`` of the slice thickness times the tangent of its angle to the normal.

The RMS limit is ``rms_margin`` times that expected figure (unless the caller fixes it
with ``max_rms_mm``), the largest single residual may be ``max_residual_factor`` times
the limit, and the result records every term, so that the limit shown beside the
verdict is the one applied.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .fixes import Failure, Fix, Reason
from .geometry import SECTION_COS_FLOOR, FrameModel
from .observations import Observations
from .robust import RobustFit
from .solving import SOLVERS, in_plane_residuals_mm
from .transform import RigidTransform

__all__ = ["Check", "QualityLimits", "QualityParams", "Verdict", "judge", "quality_checks", "quality_limits"]


@dataclass(frozen=True)
class QualityParams:
    """Quality limits (mm unless stated); see the module docstring.

    Attributes
    ----------
    max_rms_mm : float or None
        Fixed in-plane residual RMS limit; None derives it from the data.
    model_tolerance_mm : float
        RMS distance by which a nominal (uncalibrated) model's tubes may miss the
        physical frame's. 0.35: measured on the shared real z001 scans, whose per-tube
        mean residuals reach 0.36 mm. A model with a ``calibration`` block gives its own
        (``calibration.model_tolerance_mm``).
    distortion_per_mm : float
        Residual geometric distortion per mm of distance from the frame centre (0.004:
        0.2 mm at 50 mm, within the specification of clinical scanners' gradient
        non-linearity after correction).
    oblique_smear : float
        Fraction of the slice thickness by which an oblique section's centre is
        uncertain along the tube, per unit tangent of its angle to the normal.
    rms_margin : float
        The RMS limit is this multiple of the expected RMS.
    max_residual_factor : float
        The largest residual may be this multiple of the RMS limit.
    min_inliers : int
        Fewest centres that may support a pose.
    min_inlier_fraction : float
        Fewest of the labelled centres that must agree with the pose.
    max_tre_95_mm : float or None
        Largest 95 % error bound at the uncertainty target accepted, mm (None: not
        checked). 5 mm at the default target (100 mm along frame +z): beyond it the
        slices do not determine the pose (one slice of a partial view); the shared
        real scans give 1.4-1.7 mm (z001, nominal model) and 2.1 mm (z003), the
        phantoms 0.03-1.2 mm.
    best_fit_rms_factor, best_fit_rms_slack_mm, best_fit_shift_mm : float
        A line-fit or single-image pose fails when it leaves an RMS above ``factor x``
        the maximum-likelihood (multi-slice) fit's ``+ slack`` on the same centres while
        lying more than ``shift`` mm from it: a weakly constrained view once let line-fit
        settle 14 mm off with residuals under the RMS limit.
    """

    max_rms_mm: float | None = None
    model_tolerance_mm: float = 0.35
    distortion_per_mm: float = 0.004
    oblique_smear: float = 0.1
    rms_margin: float = 2.0
    max_residual_factor: float = 3.0
    min_inliers: int = 6
    min_inlier_fraction: float = 0.7
    max_tre_95_mm: float | None = 5.0
    best_fit_rms_factor: float = 2.0
    best_fit_rms_slack_mm: float = 0.05
    best_fit_shift_mm: float = 0.1

    def __post_init__(self):
        for name in ("max_rms_mm", "max_tre_95_mm"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not np.isfinite(v) or v <= 0):
                raise ValueError(f"{name} must be a positive finite number of mm or None, got {v!r}")
        for name in ("model_tolerance_mm", "distortion_per_mm", "oblique_smear", "rms_margin",
                     "max_residual_factor", "min_inlier_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"QualityParams.{name} must be a non-negative finite number, got {v!r}")
        if not (isinstance(self.min_inliers, int) and self.min_inliers >= 4):
            raise ValueError("QualityParams.min_inliers must be an integer >= 4")


@dataclass(frozen=True)
class QualityLimits:
    """The limits applied and where they came from (mm)."""

    rms_mm: float
    max_mm: float
    expected_rms_mm: float
    noise_mm: float
    model_mm: float
    distortion_mm: float
    smear_mm: float
    derived: bool

    def describe(self) -> str:
        if not self.derived:
            return f"RMS limit {self.rms_mm:.2f} mm (given), largest residual {self.max_mm:.2f} mm"
        return (f"RMS limit {self.rms_mm:.2f} mm = {self.rms_mm / max(self.expected_rms_mm, 1e-12):.1f} x expected "
                f"{self.expected_rms_mm:.2f} mm (noise {self.noise_mm:.2f}, model {self.model_mm:.2f}, distortion "
                f"{self.distortion_mm:.2f}, oblique smear {self.smear_mm:.2f}); largest residual {self.max_mm:.2f} mm")


@dataclass(frozen=True)
class Check:
    """One quality check: ``passed``, the measured ``value`` and its ``limit``;
    ``message`` says what failed (naming no flag), ``fixes`` what would help."""

    name: str
    passed: bool
    value: float | None = None
    limit: float | None = None
    message: str = ""
    fixes: tuple[Fix, ...] = ()


@dataclass(frozen=True)
class Verdict:
    """The judgement of a localization.

    ``ok`` only when a pose was found and every check passed; otherwise ``failure``
    says why (a :class:`~zframe.fixes.Reason`, the finding, the fixes) and ``error``
    is that in words for a Python caller (:meth:`describe` for other readers).
    """

    ok: bool
    failure: Failure | None = None
    checks: tuple[Check, ...] = ()
    limits: QualityLimits | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def reason(self) -> Reason | None:
        return None if self.failure is None else self.failure.reason

    @property
    def fixes(self) -> tuple[Fix, ...]:
        return () if self.failure is None else self.failure.fixes

    @property
    def error(self) -> str | None:
        """Why not, and what would decide, naming :func:`zframe.localize`'s parameters."""
        return self.describe("python")

    def describe(self, style: str = "python") -> str | None:
        """The failure in words for ``style``: ``"python"`` (parameter names), ``"cli"``
        (command-line flags) or ``"prose"`` (the QA report); None when ok."""
        if self.ok:
            return None
        return "no valid pose" if self.failure is None else self.failure.text(style)


def model_tolerance_mm(frame: FrameModel, params: QualityParams) -> float:
    """The frame model's own tolerance (a calibrated model's) or the nominal one."""
    cal = frame.metadata.get("calibration") if isinstance(frame.metadata, dict) else None
    if isinstance(cal, dict):
        v = cal.get("model_tolerance_mm")
        if isinstance(v, (int, float)) and np.isfinite(v) and v >= 0:
            return float(v)
    return params.model_tolerance_mm


def quality_limits(frame: FrameModel, obs: Observations, pose, thickness_mm: float,
                   params: QualityParams) -> QualityLimits:
    """The residual limits this scan of this frame supports (see the module docstring)."""
    if obs.cov_uv is not None and len(obs):
        noise = float(np.sqrt(np.mean(np.trace(obs.cov_uv, axis1=1, axis2=2) / 2.0)))
    else:
        noise = 0.0
    model = model_tolerance_mm(frame, params)
    pts = np.vstack([frame.starts, frame.ends]) - frame.centre
    distortion = params.distortion_per_mm * float(np.sqrt(np.mean(np.sum(pts**2, axis=1))))
    if len(obs) and pose is not None:
        dirs = pose.apply_vector(frame.directions[obs.tube])
        cos_t = np.abs((dirs * obs.normal).sum(1)).clip(SECTION_COS_FLOOR, 1.0)
        tan_t = np.sqrt(1.0 - cos_t**2) / cos_t
        smear = params.oblique_smear * thickness_mm * float(np.sqrt(np.mean(tan_t**2)))
    else:
        smear = 0.0
    expected = float(np.sqrt(noise**2 + model**2 + distortion**2 + smear**2))
    if params.max_rms_mm is not None:
        rms = float(params.max_rms_mm)
        derived = False
    else:
        rms = params.rms_margin * expected
        derived = True
    return QualityLimits(rms, params.max_residual_factor * rms, expected, noise, model, distortion, smear, derived)


def quality_checks(frame: FrameModel, fit: RobustFit, obs: Observations, thickness_mm: float, method: str,
                   motion=None, uncertainty=None, params: QualityParams = QualityParams(), best=None
                   ) -> tuple[list[Check], QualityLimits]:
    """Every quality check of a fitted pose, and the limits they applied.

    Parameters
    ----------
    frame : FrameModel
    fit : RobustFit
        The pose (frame -> LPS) and the centres it kept (``fit.inliers``).
    obs : Observations
        The labelled centres (LPS mm) the fit was made from.
    thickness_mm : float
        Slice thickness (the oblique-smear term of the limits).
    method : str
        The solver (a pose not from the maximum-likelihood fit must agree with it).
    motion : MotionTest, optional
        The motion test (:mod:`zframe.consistency`): the frame must be still.
    uncertainty : PoseUncertainty, optional
        The pose's error bound at the target (``params.max_tre_95_mm``).
    params : QualityParams
    best : PoseFit or FailedFit, optional
        The maximum-likelihood (multi-slice) fit of the kept centres from ``fit.pose``,
        when the caller has it (else computed here for a line-fit or single-image pose).
    """
    inl = fit.inliers
    kept = obs.select(inl)
    limits = quality_limits(frame, kept, fit.pose, thickness_mm, params)
    r = np.linalg.norm(in_plane_residuals_mm(fit.pose, frame, kept), axis=1) if len(kept) else np.zeros(0)
    rms = float(np.sqrt(np.mean(r**2))) if r.size else float("inf")
    rmax = float(r.max()) if r.size else float("inf")
    n_in, n_all = int(inl.sum()), len(inl)
    checks = [
        Check("residual RMS", rms <= limits.rms_mm, rms, limits.rms_mm,
              f"in-plane residual RMS {rms:.2f} mm exceeds {limits.rms_mm:.2f} mm"),
        Check("largest residual", rmax <= limits.max_mm, rmax, limits.max_mm,
              f"largest residual {rmax:.2f} mm exceeds {limits.max_mm:.2f} mm"),
        Check("supporting centres", n_in >= params.min_inliers, n_in, params.min_inliers,
              f"only {n_in} centres support the pose (at least {params.min_inliers} needed)"),
        Check("agreeing fraction", n_in >= params.min_inlier_fraction * n_all, n_in / max(n_all, 1),
              params.min_inlier_fraction, f"only {n_in} of {n_all} labelled centres agree with the pose"),
    ]
    if motion is not None and getattr(motion, "kind", "step") == "drift":
        # (a frame moving through the series: no group of slices holds one still pose)
        checks.append(Check("frame still", not motion.moved, motion.effect_mm, None,
                            motion.describe(),
                            (Fix("rescan_still"),)))
    elif motion is not None:
        groups = tuple(_range_spec(g) for g in (motion.first_group, motion.second_group) if g)
        checks.append(Check("frame still", not motion.moved, motion.effect_mm, None,
                            f"the frame moved between slices {motion.split_after} and "
                            f"{motion.second_group[0] if motion.second_group else '?'}: {motion.describe()}",
                            (Fix("rescan_still"), Fix("slices", tuple(g for g in groups if g)))))
    if uncertainty is not None and params.max_tre_95_mm is not None:
        tre95 = float(getattr(uncertainty, "tre_95_mm", np.nan))
        checks.append(Check("target error bound", bool(tre95 <= params.max_tre_95_mm), tre95, params.max_tre_95_mm,
                            f"the 95% error bound at the target, {tre95:.2f} mm, exceeds {params.max_tre_95_mm:.2f} mm:"
                            " the slices do not determine the pose well enough"))
    if method != "multi-slice" and len(kept) >= _AGREEMENT_MIN_CENTRES:
        checks.append(_agreement_check(frame, kept, fit.pose, rms, method, params, best))
    return checks, limits


#: Fewest centres for which a line-fit or single-image pose is compared with the
#: maximum-likelihood fit of the same centres (six residual pairs over six parameters).
_AGREEMENT_MIN_CENTRES = 6


def _range_spec(group) -> str:
    """``"START:END"`` of a run of consecutive slices (``""`` when it has a gap)."""
    g = sorted(int(k) for k in group)
    return f"{g[0]}:{g[-1] + 1}" if g == list(range(g[0], g[-1] + 1)) else ""


def _agreement_check(frame: FrameModel, obs: Observations, pose: RigidTransform, rms: float, method: str,
                     params: QualityParams, best=None) -> Check:
    """A pose from a method that is not the maximum-likelihood fit must explain its
    centres nearly as well as that fit does: a weakly constrained view can let line-fit
    or single-image settle millimetres away while its residuals stay small."""
    if best is None:
        best = SOLVERS["multi-slice"].from_estimate(frame, obs, pose)
    if not best:
        return Check("agrees with the best fit", True, None, None, "")
    r_best = np.linalg.norm(in_plane_residuals_mm(best.pose, frame, obs), axis=1)
    rms_best = float(np.sqrt(np.mean(r_best**2)))
    moved = float(np.linalg.norm(best.pose.translation - pose.translation))
    limit = params.best_fit_rms_factor * rms_best + params.best_fit_rms_slack_mm
    ok = not (rms > limit and moved > params.best_fit_shift_mm)
    return Check("agrees with the best fit", ok, rms, limit,
                 f"the {method} pose leaves an in-plane RMS of {rms:.2f} mm where the best fit of the same "
                 f"centres leaves {rms_best:.2f} mm, {moved:.2f} mm away", (Fix("method", ("multi-slice",)),))


def judge(checks, limits: QualityLimits | None, warnings=(), note: str | None = None) -> Verdict:
    """The verdict of a pose's checks: ok when every one passed, else a
    :class:`~zframe.fixes.Failure` (``Reason.QUALITY``) naming each failed check, with
    their fixes. ``note`` (the slices left out as disagreeing, if any) is added when
    the agreeing fraction failed."""
    failed = [c for c in checks if not c.passed]
    if not failed:
        return Verdict(True, None, tuple(checks), limits, tuple(warnings))
    detail = "pose failed its quality check: " + "; ".join(c.message for c in failed)
    if note and any(c.name == "agreeing fraction" for c in failed):
        detail += f" ({note})"
    fixes = tuple(dict.fromkeys(f for c in failed for f in c.fixes))
    return Verdict(False, Failure(Reason.QUALITY, detail, fixes), tuple(checks), limits, tuple(warnings))
