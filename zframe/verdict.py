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

from .geometry import FrameModel
from .observations import Observations

__all__ = ["Check", "QualityLimits", "QualityParams", "Verdict", "quality_limits"]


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
    """One quality check: ``passed``, the measured ``value`` and its ``limit``."""

    name: str
    passed: bool
    value: float | None = None
    limit: float | None = None
    message: str = ""


@dataclass(frozen=True)
class Verdict:
    """The judgement of a localization.

    ``ok`` only when a pose was found and every check passed; ``error`` says why not.
    """

    ok: bool
    error: str | None
    checks: tuple[Check, ...] = ()
    limits: QualityLimits | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)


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
        cos_t = np.abs((dirs * obs.normal).sum(1)).clip(0.2, 1.0)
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
