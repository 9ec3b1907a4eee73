"""The stages of ``localize``, as the tracker calls them (a thin adapter, no second copy).

Since the pipeline's stages became public (``docs/pipeline.md``), the tracker composes
them directly:

:func:`detect`
    One new image -> its candidate blobs (:func:`zframe.detection.detect_slice`, with
    room for twice ``max_candidates`` until the cross-slice ranking, as
    :func:`zframe.detection.detect_volume` does). Run once per image, as it arrives.
:func:`rank`
    The window's detections ranked by score and continuity across the window's slices
    (:func:`zframe.detection.continuity_scores`, :func:`~zframe.detection.rank_detections`):
    exactly the detections ``detect_volume`` makes on the window's volume.
:func:`acquire` / :func:`refine`
    :func:`zframe.localization.localize_detections` on the window: every stage after
    detection (seeds, refine, hypotheses, consistency, uncertainty, judge), which equals
    ``localize`` on the window's volume. ``acquire`` passes the prior pose (if any) as
    the ``near`` hint; ``refine`` uses ``localize``'s default hints, so that a settled
    pose *is* ``localize``'s.
:func:`warm`
    The settled update's route: the window's centres labelled where the last pose put
    them (the old images' labels kept, the new image's by that pose), refitted
    warm-started at it, relabelled at the new pose (:func:`zframe.refine.settle`, the
    labels must not change), then every stage after refine
    (``localize_detections(..., start=)``: hypotheses, consistency, uncertainty,
    judge). It skips ranking, seeding and refining from the seeds, and is taken only
    when those could not end elsewhere (:func:`warm_start` says when); otherwise the
    tracker runs :func:`refine`.

The tracker's move tests are its own (:mod:`.motion`: what one or two images can show,
and the window's split in time). Poses: frame -> LPS (mm).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..detection import DetectionParams, SliceDetections, continuity_scores, detect_slice, rank_detections
from ..geometry import FrameModel
from ..localization import Localization, LocalizeParams, localize_detections, make_request
from ..observations import Observations, from_labels
from ..plane import SliceStack
from ..refine import LabelledFit, settle
from ..robust import Estimator
from ..solving import in_plane_residuals_mm
from ..transform import RigidTransform
from ..volume import Volume

__all__ = ["INLIER_MARGIN", "Settings", "WindowFit", "acquire", "detect", "rank", "refine", "warm", "warm_fit",
           "warm_settled", "warm_start"]

#: The warm route is taken only when every centre's residual is at least this fraction
#: of the outlier threshold away from it (the threshold of :func:`zframe.robust.robust_fit`
#: at the refitted pose): then a fit that starts elsewhere (``localize``'s, from the
#: seeds) keeps the same centres. 0.25: the threshold itself moves by a few per cent
#: between fits of one window (it is five robust sigmas of the residuals).
INLIER_MARGIN = 0.25


@dataclass(frozen=True)
class Settings:
    """What every stage call needs: the frame model and ``localize``'s settings.

    ``x_toward`` / ``z_toward`` are ``localize``'s hints (used when a pose is acquired);
    ``target_frame_mm`` is where the uncertainty's target error is given (frame mm).
    """

    frame: FrameModel
    centre_method: str = "flip"
    params: LocalizeParams = LocalizeParams()
    detection: DetectionParams = DetectionParams()
    z_toward: object = "S"
    x_toward: object = None
    target_frame_mm: tuple = (0.0, 0.0, 100.0)

    @property
    def radius_mm(self) -> float:
        return float(np.median(self.frame.radii_mm))


@dataclass(frozen=True, eq=False)
class WindowFit:
    """A pose of the window's slices and how it was judged.

    Attributes
    ----------
    ok : bool
        The pose passed every check of ``localize`` (``error`` is None).
    error : str or None
    pose : RigidTransform or None
        frame -> LPS, mm (a rejected pose when not ok, if any).
    observations : Observations or None
        The labelled centres (window volume slice indices).
    inliers : (N,) bool or None
    uncertainty : PoseUncertainty or None
    moved : bool
        The motion test inside the window found two groups of slices wanting different
        poses.
    warnings : tuple of str
    how : str
        ``"acquire"`` / ``"refine"`` (the whole pipeline, with or without the prior as
        the ``near`` hint) or ``"warm"`` (:func:`warm`).
    localization : Localization or None
        What the stages made (``localize``'s result on the window).
    rms_mm : float or None
        In-plane residual RMS of the kept centres, mm.
    timings_s : dict
        Seconds per stage.
    labels : dict or None
        Window slice -> blob index per model tube (or None), by the final pose, into the
        detections the stages used (``localization.stages.detections``).
    images : tuple of int
        Window slice -> the stream index of its image (set by the tracker).
    """

    ok: bool
    error: str | None
    pose: RigidTransform | None
    observations: Observations | None = None
    inliers: np.ndarray | None = None
    uncertainty: object = None
    moved: bool = False
    warnings: tuple = ()
    how: str = "refine"
    localization: Localization | None = None
    rms_mm: float | None = None
    timings_s: dict = field(default_factory=dict)
    labels: dict | None = None
    images: tuple = ()

    @property
    def slices_used(self) -> list[int]:
        """Window-volume slices with a centre kept by the fit."""
        if self.observations is None or self.inliers is None:
            return []
        return sorted({int(k) for k in self.observations.slice_index[self.inliers]})

    @property
    def n_centres(self) -> int:
        return 0 if self.inliers is None else int(np.count_nonzero(self.inliers))

    def labels_by_image(self, raw: dict) -> dict:
        """The fit's labels keyed by image (stream index) as indices into each image's own
        detections (``raw``: image -> SliceDetections, before the cross-slice ranking,
        which only reorders and cuts them); images missing from ``raw``, or with a
        labelled blob not among their own, are left out."""
        if self.labels is None or not self.images:
            return {}
        used = self.localization.stages.detections if self.localization is not None else None
        out = {}
        for k, assignment in self.labels.items():
            image = self.images[k]
            own = raw.get(image)
            if own is None:
                continue
            if used is None or used[k] is own:
                out[image] = tuple(assignment)
                continue
            where = {tuple(b.centre_rc): i for i, b in enumerate(own.blobs)}
            mapped = tuple(None if c is None else where.get(tuple(used[k].blobs[c].centre_rc)) for c in assignment)
            if sum(c is not None for c in mapped) == sum(c is not None for c in assignment):
                out[image] = mapped
        return out


def detect(pixels: np.ndarray, pixel_spacing_mm, settings: Settings) -> SliceDetections:
    """Candidate blobs of one image (pixels ``[row, col]``), before cross-slice ranking."""
    p = settings.detection
    wide = replace(p, max_candidates=2 * int(p.max_candidates))
    det = detect_slice(pixels, pixel_spacing_mm, settings.radius_mm, settings.centre_method, params=wide)
    return replace(det, params=p)


def rank(volume: Volume, detections: dict, settings: Settings) -> dict:
    """``detections`` (window slice -> SliceDetections from :func:`detect`) ranked by
    continuity across the window's slices: exactly what ``detect_volume`` gives on
    ``volume``."""
    p = settings.detection
    return rank_detections(detections, continuity_scores(detections, volume, settings.radius_mm, p),
                           int(p.max_candidates))


def _window_fit(loc: Localization, how: str, t0: float, extra: dict | None = None) -> WindowFit:
    st = loc.stages
    fit = st.fit
    labels = {k: tuple(lab.assignment) for k, lab in st.labels.items()} if st.labels else None
    return WindowFit(loc.ok, loc.error, loc.pose, st.observations, None if fit is None else fit.inliers,
                     loc.uncertainty, bool(loc.motion is not None and loc.motion.moved), tuple(loc.warnings), how,
                     loc, loc.residual_rms_mm,
                     {how: time.perf_counter() - t0, **(extra or {}),
                      **{k: float(v) for k, v in st.timings_s.items()}}, labels)


def _request(n_slices: int, settings: Settings, near=None):
    return make_request(n_slices, settings.frame, "multi-slice", settings.centre_method,
                        z_toward=settings.z_toward, x_toward=settings.x_toward, near=near,
                        target_frame_mm=settings.target_frame_mm)


def acquire(volume: Volume, detections: dict, settings: Settings, near: RigidTransform | None = None) -> WindowFit:
    """``localize`` on the window, from the images' own detections (each detected once,
    when it arrived): :func:`zframe.localization.localize_detections`, which equals
    ``localize`` on the window's volume. ``near`` (a prior pose) is passed as the hint
    of that name (only when the images cannot decide a symmetry)."""
    t0 = time.perf_counter()
    loc = localize_detections(volume, rank(volume, detections, settings), settings.frame,
                              _request(volume.n_slices, settings, near), settings.params)
    return _window_fit(loc, "acquire", t0)


def refine(volume: Volume, detections: dict, prior: RigidTransform, settings: Settings) -> WindowFit:
    """The window's pose given a prior: ``localize`` on the window's images, from their
    own detections, with the default hints (so that a settled pose *is* ``localize``'s
    on those images; the symmetries are weighed again, by the same images). The prior
    is the tracker's (it labelled the new image for the move test). The route of a
    still image when the warm one (:func:`warm`) is closed."""
    t0 = time.perf_counter()
    loc = localize_detections(volume, rank(volume, detections, settings), settings.frame,
                              _request(volume.n_slices, settings), settings.params)
    return _window_fit(loc, "refine", t0)


def warm(volume: Volume, detections: dict, labels: dict, prior: RigidTransform, settings: Settings,
         start: LabelledFit | None = None) -> tuple[WindowFit | None, str]:
    """The window's pose by the warm route (module docstring), or why it cannot be taken.

    Parameters
    ----------
    volume : Volume
        The window's images (:func:`~zframe.tracking.images.window_volume`).
    detections : dict
        Window slice -> the image's own SliceDetections (:func:`detect`, not ranked).
    labels : dict
        Window slice -> blob index per model tube (or None): where the tracker's last
        pose put the tubes (the old images' labels of the last fit, the new image's
        labelled by that pose).
    prior : RigidTransform
        That pose, frame -> LPS (mm).
    settings : Settings
    start : LabelledFit, optional
        :func:`warm_start`'s fit of these same arguments, when the caller already made
        it (the tracker's early answer, :meth:`~zframe.tracking.Tracker.update` with
        ``TrackParams(defer_refit=True)``): not made again.

    Returns
    -------
    (WindowFit or None, str)
        The fit ``localize`` makes of the window when the route is open
        (:func:`warm_start` says when), else None and the reason it is not. After the
        start, the stages are ``localize``'s own (``localize_detections(..., start=)``:
        the hypotheses the frame's symmetries allow, slices left out, the motion test,
        the uncertainty, the verdict).
    """
    t0 = time.perf_counter()
    stack = SliceStack.from_volume(volume)
    if start is None:
        start, why = warm_start(stack, detections, labels, prior, settings)
        if start is None:
            return None, why
    t_start = time.perf_counter()
    loc = localize_detections(stack, detections, settings.frame, _request(volume.n_slices, settings), settings.params,
                              start=start)
    return _window_fit(loc, "warm", t0, {"warm start": t_start - t0}), ""


def warm_start(stack: SliceStack, detections: dict, labels: dict, prior: RigidTransform, settings: Settings
               ) -> tuple[LabelledFit | None, str]:
    """The refined fit ``localize``'s refine stage would reach on the window, from the
    labels where the last pose put the tubes, or None and why it may not be.

    The labels' centres are refitted warm-started at ``prior`` (the estimator of
    ``localize``, with its outlier rejection) and relabelled at the refitted pose
    (:func:`zframe.refine.settle`). That fit is the one ``localize`` reaches from the
    seeds when what this skips could not end elsewhere:

    - no image has more candidates than the cross-slice ranking keeps
      (``DetectionParams.max_candidates``): the ranking then only reorders them, and
      every stage sees the same blobs;
    - the labels at the refitted pose are the labels it was fitted to (a fixed point of
      relabelling, where ``localize``'s refine stops too), reached without a change of
      labels from the last pose;
    - every centre's residual is at least :data:`INLIER_MARGIN` of the outlier
      threshold away from it, so the outlier decisions do not depend on where the fit
      started.

    Parameters and spaces as :func:`warm` (``stack``: the window's slices).
    """
    fit, why = warm_fit(stack, detections, labels, prior, settings)
    if fit is None:
        return None, why
    return warm_settled(stack, detections, fit, settings)


def warm_fit(stack: SliceStack, detections: dict, labels: dict, prior: RigidTransform, settings: Settings
             ) -> tuple[LabelledFit | None, str]:
    """:func:`warm_start` without its last check (the labels a fixed point at the
    refitted pose, :func:`warm_settled`): the labels' centres refitted from ``prior``,
    no image more crowded than the ranking keeps, no residual near the outlier
    threshold. Its pose is :func:`warm_start`'s whenever that check passes (the fit of
    the same centres; relabelling that changes nothing refits nothing). Returns the fit
    (``labels`` of the result empty) or None and why not. Spaces as :func:`warm`."""
    params = settings.params
    cap = int(settings.detection.max_candidates)
    crowded = [k for k, d in detections.items() if len(d.blobs) > cap]
    if crowded:
        return None, f"more than {cap} candidates in window slice(s) {crowded}: the ranking decides"
    frame = settings.frame
    estimator = Estimator.named("multi-slice", frame, params.robust)
    none = (None,) * len(frame.tubes)
    obs = from_labels(stack.planes, detections, {k: labels.get(k, none) for k in stack.indices})
    if len(obs) == 0:
        return None, "no centre where the pose puts the tubes"
    fit = estimator(obs, prior)
    if not fit:
        return None, f"no warm fit ({fit.message})"
    r = np.linalg.norm(in_plane_residuals_mm(fit.pose, frame, obs), axis=1)
    thr = float(fit.threshold_mm)
    if np.any(np.abs(r - thr) < INLIER_MARGIN * thr):
        return None, f"a residual within {INLIER_MARGIN:.0%} of the outlier threshold ({thr:.3f} mm)"
    return LabelledFit({}, obs, fit), ""


def warm_settled(stack: SliceStack, detections: dict, fit: LabelledFit, settings: Settings
                 ) -> tuple[LabelledFit | None, str]:
    """:func:`warm_fit`'s fit relabelled at its pose (:func:`zframe.refine.settle`): the
    start of ``localize``'s later stages when the labels are the ones it was fitted to
    (then its pose and centres are ``fit``'s), else None and why not."""
    estimator = Estimator.named("multi-slice", settings.frame, settings.params.robust)
    start = settle(stack, detections, estimator, fit, settings.params.match)
    if start.observations is not fit.observations:
        return None, "the labels changed at the refitted pose"
    return start, ""
