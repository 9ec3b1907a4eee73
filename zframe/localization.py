"""``zframe.localize``: volume -> frame pose (frame -> LPS, mm), checked, or a clear failure.

The batch driver of the pipeline (docs/pipeline.md): check the arguments, **detect**
each slice's candidate blobs (:mod:`zframe.detection`), then run the stages after
detection (:func:`zframe.pipeline.run_stages`: seed by the slices' patterns, refine
until the labels settle, choose among the poses the frame's symmetries allow, test for
motion, measure the uncertainty, judge). :func:`localize_detections` is the same from
detections the caller made (and cached); :func:`suggest_frame` tries the other shipped
frame models when one fails (the command line calls it; ``localize`` never does).

The result, :class:`Localization`, keeps the frame model, the parameters, the request,
every stage's output and the verdict; slice statuses and fiducials are derived from
them. Poses map **frame** coordinates to DICOM patient **LPS** (mm); ``frame_to_ras``
is the same pose with the target in RAS (3D Slicer's convention).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .choices import CENTRE_METHODS, SOLVE_METHODS
from .detection import detect_volume
from .errors import InputError, LocalizationError
from .fixes import Failure, Fix, Reason
from .geometry import FrameModel, available_frames, load_frame
from .hypotheses import DIRECTIONS, HypothesisReport, PoseHints
from .matching import CrossingStatus
from .consistency import MotionTest
from .pipeline import LocalizeParams, Request, StageClock, Stages, run_stages
from .plane import SliceStack
from .refine import LabelledFit
from .slices import parse_slices
from .solving import in_plane_residuals_mm
from .transform import RigidTransform
from .uncertainty import DEFAULT_TARGET_FRAME_MM, PoseUncertainty, target_point
from .verdict import QualityLimits, Verdict
from .volume import Volume

__all__ = ["Z_TOWARD", "Fiducial", "LocalizeParams", "Localization", "Request", "SliceStatus", "Stages", "localize",
           "localize_detections", "make_request", "suggest_frame"]

log = logging.getLogger(__name__)

#: Patient directions accepted by ``z_toward`` / ``x_toward`` (unit vectors in LPS).
Z_TOWARD = DIRECTIONS


@dataclass(frozen=True)
class Fiducial:
    """One tube centre used (or rejected) by the fit.

    ``lps`` is the measured centre (mm, LPS); ``predicted_lps`` where the posed tube
    crosses the slice's centre plane; ``residual_mm`` their in-plane distance;
    ``centre_rc`` the centre in pixels (row, column) of its slice; ``flipped`` whether
    the flipping method repaired the blob (a damaged section).
    """

    slice: int
    tube: str
    lps: np.ndarray
    predicted_lps: np.ndarray
    residual_mm: float
    centre_rc: np.ndarray
    inlier: bool = True
    flipped: bool = False


@dataclass(frozen=True)
class SliceStatus:
    """What happened to one slice: ``status`` is "used", "skipped" or "rejected"."""

    index: int
    status: str
    n_candidates: int
    n_matched: int
    reason: str = ""


@dataclass(frozen=True, eq=False)
class Localization:
    """Result of :func:`localize`. ``pose`` is frame -> LPS (mm); ``ok`` only when a pose
    was found and passed every check of its :class:`~zframe.verdict.Verdict`.

    Attributes
    ----------
    frame_model : FrameModel
    params : LocalizeParams
    request : Request
        The arguments that shaped the run (method, centre method, slices, hints, robust).
    stages : Stages
        What each stage produced (detections, matches, labels, observations, fit,
        hypotheses, motion, uncertainty, timings).
    verdict : Verdict
        ``ok``, and otherwise the failure: ``verdict.reason``, ``verdict.fixes``.
    """

    frame_model: FrameModel
    params: LocalizeParams
    request: Request
    stages: Stages
    verdict: Verdict

    @classmethod
    def failed(cls, frame: str | FrameModel, detail: str, reason: Reason = Reason.INPUT, *, method="multi-slice",
               centre_method="flip", z_toward="S", x_toward=None, robust=True,
               params: LocalizeParams | None = None) -> Localization:
        """A failed result that no stage produced (a series that could not be read), with
        the request :func:`localize` would have recorded; ``detail`` says why, in words
        that name no flag."""
        request = Request(method, centre_method, (), False, bool(robust), PoseHints.from_args(z_toward, x_toward),
                          frame_spec=None if isinstance(frame, FrameModel) else str(frame))
        return cls(load_frame(frame), params or LocalizeParams(), request, Stages((), {}, {}),
                   Verdict(False, Failure(reason, detail)))

    # ------------------------------------------------------------ verdict
    @property
    def ok(self) -> bool:
        return self.verdict.ok

    @property
    def error(self) -> str | None:
        """Why not, and what would decide (naming :func:`localize`'s parameters; the
        command line's words: ``verdict.describe("cli")``)."""
        return self.verdict.error

    @property
    def warnings(self) -> tuple[str, ...]:
        return self.verdict.warnings

    @property
    def limits(self) -> QualityLimits | None:
        return self.verdict.limits

    def raise_for_status(self) -> Localization:
        """Return self when ok, else raise :class:`~zframe.errors.LocalizationError`."""
        if not self.ok:
            raise LocalizationError(self.error)
        return self

    def with_uncertainty_at(self, target_frame_mm) -> Localization:
        """The same result with the uncertainty's target errors for another target (frame mm)."""
        u = self.stages.uncertainty
        if u is None:
            return self
        return dataclasses.replace(self, stages=dataclasses.replace(self.stages, uncertainty=u.at_target(target_frame_mm)))

    def with_warning(self, text: str) -> Localization:
        """The same result with one more warning, first."""
        verdict = dataclasses.replace(self.verdict, warnings=(text, *self.verdict.warnings))
        return dataclasses.replace(self, verdict=verdict)

    # ------------------------------------------------------------ pose
    @property
    def pose(self) -> RigidTransform | None:
        """frame -> LPS (mm): the accepted pose, or on failure the rejected one (if any)."""
        fit = self.stages.fit
        return None if fit is None else fit.pose

    @property
    def frame_to_lps(self) -> RigidTransform | None:
        """The same as ``pose``."""
        return self.pose

    @property
    def frame_to_ras(self) -> RigidTransform | None:
        """The pose with its target in RAS (x, y negated): frame -> RAS, mm."""
        return None if self.pose is None else self.pose.target_lps_to_ras()

    @property
    def uncertainty(self) -> PoseUncertainty | None:
        return self.stages.uncertainty

    @property
    def frame(self) -> str:
        """The frame model's name."""
        return self.frame_model.name

    @property
    def hypotheses(self) -> HypothesisReport | None:
        return self.stages.hypotheses

    @property
    def motion(self) -> MotionTest | None:
        return self.stages.motion

    # ------------------------------------------------------------ derived
    @cached_property
    def fiducials(self) -> list[Fiducial]:
        obs, fit = self.stages.observations, self.stages.fit
        if obs is None or fit is None or not len(obs):
            return []
        res = in_plane_residuals_mm(fit.pose, self.frame_model, obs)
        rnorm = np.linalg.norm(res, axis=1)
        predicted = obs.centre_lps - (res[:, :1] * obs.u_dir + res[:, 1:] * obs.v_dir)
        out = []
        for i in range(len(obs)):
            k, c = int(obs.slice_index[i]), int(obs.candidate[i])
            blob = self.stages.detections[k].blobs[c]
            out.append(Fiducial(k, self.frame_model.tubes[int(obs.tube[i])].name, obs.centre_lps[i].copy(),
                                predicted[i], float(rnorm[i]), np.asarray(blob.centre_rc, float).copy(),
                                bool(fit.inliers[i]), bool(blob.damaged)))
        return out

    @cached_property
    def slices_used(self) -> list[int]:
        """Slices with at least one centre kept by the final fit."""
        obs, fit = self.stages.observations, self.stages.fit
        if obs is None or fit is None:
            return []
        return sorted({int(k) for k in obs.slice_index[fit.inliers]})

    @cached_property
    def residual_rms_mm(self) -> float | None:
        r = [f.residual_mm for f in self.fiducials if f.inlier]
        return float(np.sqrt(np.mean(np.square(r)))) if r else None

    @cached_property
    def residual_max_mm(self) -> float | None:
        r = [f.residual_mm for f in self.fiducials if f.inlier]
        return float(max(r)) if r else None

    @cached_property
    def slice_status(self) -> list[SliceStatus]:
        return [_slice_status(self, k) for k in self.stages.slices]


def _slice_status(loc: Localization, k: int) -> SliceStatus:
    st = loc.stages
    det = st.detections.get(k)
    n_cand = 0 if det is None else len(det.blobs)
    lab = st.labels.get(k)
    n_lab = 0 if lab is None else sum(a is not None for a in lab.assignment)
    used = set(loc.slices_used)
    if k in used:
        obs = st.observations
        n_in = int(np.count_nonzero(st.fit.inliers[obs.slice_index == k]))
        reason = "" if k in st.seeds else "tubes labelled by the fitted pose"
        return SliceStatus(k, "used", n_cand, n_in, reason)
    if n_lab:
        return SliceStatus(k, "rejected", n_cand, n_lab, "all its centres disagree with the pose (outliers)")
    if n_cand == 0:
        return SliceStatus(k, "skipped", 0, 0, "no candidate blob")
    if lab is None:
        m = st.matches.get(k)
        if m is None:
            return SliceStatus(k, "skipped", n_cand, 0, "no frame pattern among the candidates")
        return SliceStatus(k, "skipped", n_cand, m.n_matched, f"only {m.n_matched} tubes matched")
    counts: dict[str, int] = {}
    for s in lab.status:
        if s != CrossingStatus.SEEN:
            counts[s] = counts.get(s, 0) + 1
    detail = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    return SliceStatus(k, "skipped", n_cand, 0, f"no tube labelled by the pose ({detail})")



# ====================================================================== arguments


def make_request(n_slices: int, frame, method: str = "multi-slice", centre_method: str = "flip", slices=None,
                 z_toward="S", x_toward=None, near=None, robust: bool = True,
                 target_frame_mm=DEFAULT_TARGET_FRAME_MM) -> Request:
    """The checked arguments of :func:`localize` for a volume of ``n_slices`` slices
    (``ValueError`` / ``TypeError`` naming a bad one; :class:`~zframe.errors.InputError`
    for an unreadable ``near`` JSON)."""
    if method not in SOLVE_METHODS:
        raise ValueError(f"method must be one of {', '.join(SOLVE_METHODS)}, got {method!r}")
    if centre_method not in CENTRE_METHODS:
        raise ValueError(f"centre_method must be one of {', '.join(CENTRE_METHODS)}, got {centre_method!r}")
    if not isinstance(robust, (bool, np.bool_)):
        raise TypeError(f"robust must be True or False, not {robust!r}")
    hints = PoseHints.from_args(z_toward, x_toward, near)
    target = tuple(float(v) for v in target_point(target_frame_mm))
    wanted = parse_slices(slices, n_slices)
    spec = None if isinstance(frame, FrameModel) else str(frame)
    return Request(method, centre_method, tuple(wanted), slices is not None, bool(robust), hints, target, spec)


def _checked_params(params) -> LocalizeParams:
    if params is None:
        return LocalizeParams()
    if not isinstance(params, LocalizeParams):
        raise TypeError(f"params must be a LocalizeParams, not {type(params).__name__}")
    return params


def _checked_volume(volume) -> tuple[Volume, list[str]]:
    if not isinstance(volume, Volume):
        raise TypeError(f"localize needs a zframe.Volume (from zframe.load or zframe.io.load), not "
                        f"{type(volume).__name__}")
    vox = np.asarray(volume.voxels)
    if vox.size == 0:
        raise InputError(f"{volume.source}: the volume has no voxels ({vox.shape})")
    if not np.issubdtype(vox.dtype, np.number) or np.iscomplexobj(vox):
        raise InputError(f"{volume.source}: voxels must be real numbers, got {vox.dtype}")
    bad = ~np.isfinite(vox)
    if bad.any():
        clean = np.where(bad, 0.0, vox)
        vol = dataclasses.replace(volume, voxels=clean)
        return vol, [f"{volume.source}: {int(bad.sum())} NaN/infinite voxel value(s) set to 0"]
    return volume, []


# ====================================================================== stages



# ====================================================================== drivers


def localize(
    volume: Volume,
    frame: str | FrameModel = "z001",
    method: str = "multi-slice",
    centre_method: str = "flip",
    slices=None,
    z_toward="S",
    x_toward=None,
    near=None,
    robust: bool = True,
    params: LocalizeParams | None = None,
    target_frame_mm=DEFAULT_TARGET_FRAME_MM,
) -> Localization:
    """Find the frame's pose (frame -> LPS, mm) in a volume, and judge it.

    Parameters
    ----------
    volume : Volume
        Parallel slices cutting the frame's tubes (:func:`zframe.io.load`).
    frame : str or FrameModel
        Frame model name (``"z001"``), JSON / template path, or model.
    method : {"multi-slice", "line-fit", "single-image"}
        Pose solver, used in every stage (see :mod:`zframe.solving`).
    centre_method : {"flip", "centroid"}
        Blob centre method (see :mod:`zframe.detection`).
    slices : "START:END", slice, list of int, optional
        Slices to search (0-based, END exclusive). Default: all; every slice whose
        tubes the pose explains is used.
    z_toward : str or (3,) array or None
        Patient direction (``L R A P S I``, or an LPS vector) frame +z points toward:
        resolves the frame's 180 degree twin (default ``"S"``).
    x_toward : str or (3,) array, optional
        The same for frame +x: resolves turns about the frame's z axis when a tube is
        empty or outside the field of view.
    near : RigidTransform, 4x4 array or path to a result JSON, optional
        An earlier pose (frame -> LPS) of the same mounted frame, as a hint.
    robust : bool
        Reject outlying centres around the solver (:mod:`zframe.robust`).
    params : LocalizeParams, optional
        Every other setting, one dataclass per stage (``params.quality.max_rms_mm``
        fixes the in-plane residual RMS limit, mm; default: derived from the data).
    target_frame_mm : (3,) array_like
        Where the pose's uncertainty is given as a target error, frame mm (default
        100 mm along frame +z).

    Returns
    -------
    Localization
        Never raises for a frame that is not found; check ``.ok`` and ``.error`` (or call
        ``.raise_for_status()``); ``.verdict.reason`` and ``.verdict.fixes`` say why as
        data. Raises ``TypeError`` / ``ValueError`` for invalid arguments and
        :class:`~zframe.errors.InputError` for unusable input.
    """
    t_start = time.perf_counter()
    volume, warnings = _checked_volume(volume)
    frame_model = load_frame(frame)
    request = make_request(volume.n_slices, frame, method, centre_method, slices, z_toward, x_toward, near, robust,
                           target_frame_mm)
    return _localize(volume, frame_model, request, _checked_params(params), list(volume.warnings) + warnings,
                     t_start)


def _localize(volume: Volume, frame: FrameModel, request: Request, params: LocalizeParams, warnings,
              t_start: float) -> Localization:
    clock = StageClock()
    with clock("detect"):
        detections = detect_volume(volume, float(np.median(frame.radii_mm)), request.centre_method,
                                   slices=request.slices, params=params.detection)
    return _run(SliceStack.from_volume(volume, request.slices), detections, frame, request, params, clock, warnings,
                t_start)


def _run(stack, detections, frame, request, params, clock, warnings, t_start, start=None) -> Localization:
    stages, verdict = run_stages(stack, detections, frame, request, params, clock, warnings, start)
    timings = dict(clock.seconds, total=time.perf_counter() - t_start)
    return Localization(frame, params, request, dataclasses.replace(stages, timings_s=timings), verdict)


def localize_detections(stack: SliceStack | Volume, detections: Mapping, frame: str | FrameModel = "z001",
                        request: Request | None = None, params: LocalizeParams | None = None,
                        start: LabelledFit | None = None) -> Localization:
    """Every stage after detection, on slices the caller detected: the same result as
    :func:`localize` when ``detections`` is ``detect_volume``'s output for those slices.

    Parameters
    ----------
    stack : SliceStack or Volume
        The slices' planes and pixels (a Volume: the slices ``request.slices``, or all).
    detections : mapping slice -> SliceDetections
        Candidate blobs of each slice of the stack (pixels of that slice), ranked as
        :func:`zframe.detection.detect_volume` ranks them.
    frame : str or FrameModel
    request : Request, optional
        The arguments (:func:`make_request`); default: ``localize``'s defaults over the
        stack's slices.
    params : LocalizeParams, optional
    start : LabelledFit, optional
        A refined fit of these slices the caller already has (a tracker's, warm-started
        at its last pose): seeding and refining are skipped
        (:func:`zframe.pipeline.run_stages`); the result is ``localize``'s when ``start``
        is the fit those stages would reach.

    Returns
    -------
    Localization
        ``stages.timings_s`` has no ``detect`` entry.
    """
    t_start = time.perf_counter()
    frame_model = load_frame(frame)
    if isinstance(stack, Volume):
        stack = SliceStack.from_volume(stack, request.slices if request is not None else None)
    missing = [k for k in stack.indices if k not in detections]
    if missing:
        raise ValueError(f"detections: no entry for slice(s) {missing} of the stack")
    if request is None:
        request = Request(slices=stack.indices, frame_spec=None if isinstance(frame, FrameModel) else str(frame),
                          hints=PoseHints.from_args("S"))
    return _run(stack, detections, frame_model, request, _checked_params(params), StageClock(), [], t_start, start)


def suggest_frame(volume: Volume, loc: Localization) -> Localization:
    """When a shipped frame model failed, try the other shipped ones with the same
    request and settings: the result with a ``Fix("frame", (name,))`` first when one
    localizes (the best-fitting, if several), else ``loc`` itself.

    Not tried when ``loc`` is ok, when the images showed the frame but could not decide
    its pose (:attr:`~zframe.fixes.Reason.images_undecided`: another model would not
    help), or when the model was given as a :class:`~zframe.geometry.FrameModel` or is
    not a shipped one.
    """
    failure = loc.verdict.failure
    shipped = available_frames()
    if loc.ok or failure is None or failure.reason.images_undecided or loc.request.frame_spec is None \
            or loc.frame not in shipped:
        return loc
    volume, _ = _checked_volume(volume)
    fits = []
    for name in shipped:
        if name == loc.frame:
            continue
        other = _localize(volume, load_frame(name), loc.request, loc.params, [], time.perf_counter())
        if other.ok:
            fits.append((other.residual_rms_mm, name))
    if not fits:
        return loc
    name = min(fits)[1]
    failure = dataclasses.replace(failure, fixes=(Fix("frame", (name,), loc.frame), *failure.fixes))
    return dataclasses.replace(loc, verdict=dataclasses.replace(loc.verdict, failure=failure))
