"""The stages after detection, composed: labelled slices in, a judged pose out.

One function per stage, each over frozen values (docs/pipeline.md says what each takes
and gives):

1. **seed** (:func:`zframe.matching.find_seeds`): each slice's pattern -> tube labels;
   the clearest slices seed the search;
2. **refine** (:func:`zframe.refine.refine`): fit the seeds, relabel every slice by the
   pose, refit until the labels settle;
3. **choose** (:func:`choose_pose`): every pose the frame's symmetries allow, weighed
   by the images (:mod:`zframe.hypotheses`), decided by the images or a hint; slices
   whose centres mostly disagree left out (:mod:`zframe.robust`); did the frame move
   between slices (:mod:`zframe.consistency`)? A pose refitted after slices were left
   out is weighed again;
4. **uncertainty** (:func:`zframe.uncertainty.fit_uncertainty`);
5. **judge** (:func:`zframe.verdict.quality_checks`, :func:`zframe.verdict.judge`).

:func:`run_stages` composes them for :func:`zframe.localize` (which detects first) and
for :func:`zframe.localization.localize_detections` (a caller that detected the slices
itself). A stage that cannot go on returns a :class:`~zframe.fixes.Failure` (a reason,
the finding, the fixes that would decide), never text for one reader.

Spaces: poses frame -> LPS (mm); centres LPS mm; blob positions pixels of their slice.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field

from .consistency import ConsistencyParams, MotionTest, detect_motion, keep_larger_group, rejected_group_note
from .detection import DetectionParams
from .fixes import Failure, Reason
from .geometry import FrameModel
from .hypotheses import Evidence, HypothesisParams, HypothesisReport, PoseHints, weigh_hypotheses
from .motion_evidence import confirm_motion
from .matching import MatchParams, Seeding, find_seeds, seed_need
from .observations import Observations
from .plane import SliceStack
from .refine import LabelledFit, refine
from .robust import Estimator, RobustFit, RobustParams, drop_disagreeing_slices
from .solving import SOLVERS
from .support import assess_support
from .uncertainty import DEFAULT_TARGET_FRAME_MM, PoseUncertainty, UncertaintyParams, fit_uncertainty
from .verdict import QualityParams, Verdict, judge, quality_checks

__all__ = ["Choice", "LocalizeParams", "Request", "StageClock", "Stages", "choose_pose", "run_stages"]


@dataclass(frozen=True)
class LocalizeParams:
    """Every setting of :func:`zframe.localize`, one frozen dataclass per stage (units in
    each; the defaults are documented where they are defined).

    Attributes
    ----------
    detection : DetectionParams
        Blob detection (:mod:`zframe.detection`).
    match : MatchParams
        Pattern matching, seeds, labelling by a pose, relabel rounds.
    robust : RobustParams
        Outlier rejection, slices left out whole.
    hypotheses : HypothesisParams
        Weighing the poses the frame's symmetries allow; the hints.
    consistency : ConsistencyParams
        The motion test.
    uncertainty : UncertaintyParams
        The pose's covariance.
    quality : QualityParams
        The quality limits (``max_rms_mm`` fixes the residual limit).
    """

    detection: DetectionParams = DetectionParams()
    match: MatchParams = MatchParams()
    robust: RobustParams = RobustParams()
    hypotheses: HypothesisParams = HypothesisParams()
    consistency: ConsistencyParams = ConsistencyParams()
    uncertainty: UncertaintyParams = UncertaintyParams()
    quality: QualityParams = QualityParams()

    def to_dict(self) -> dict:
        """Plain nested dict (for the JSON result and results.csv)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, eq=False)
class Request(Mapping):
    """The arguments that shaped a localization (read-only; a mapping of the JSON
    ``request`` block: method, centre method, slices, robust and the hints given).

    Attributes
    ----------
    method : str
        The solver (:data:`zframe.choices.SOLVE_METHODS`).
    centre_method : str
        The blob centre method (:data:`zframe.choices.CENTRE_METHODS`).
    slices : tuple of int
        The slices searched.
    slices_given : bool
        Whether the caller chose them (else every slice was searched).
    robust : bool
        Outlier rejection on.
    hints : PoseHints
        ``z_toward``, ``x_toward``, ``near`` (frame -> LPS) and how they were given.
    target_frame_mm : (3,) tuple
        Where the uncertainty is given as a target error, frame mm.
    frame_spec : str or None
        The frame model as named by the caller (a shipped name or a file), None when a
        :class:`~zframe.geometry.FrameModel` was given.
    """

    method: str = "multi-slice"
    centre_method: str = "flip"
    slices: tuple = ()
    slices_given: bool = False
    robust: bool = True
    hints: PoseHints = PoseHints()
    target_frame_mm: tuple = DEFAULT_TARGET_FRAME_MM
    frame_spec: str | None = None

    def _view(self) -> dict:
        return {"method": self.method, "centre_method": self.centre_method, "slices": tuple(self.slices),
                "slices_given": self.slices_given, "robust": bool(self.robust), **self.hints.labels}

    def __getitem__(self, key):
        return self._view()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._view())

    def __len__(self) -> int:
        return len(self._view())


@dataclass(frozen=True, eq=False)
class Stages:
    """What each stage produced (read-only; mappings are keyed by slice index).

    Attributes
    ----------
    slices : tuple of int
        The slices searched.
    detections : mapping slice -> SliceDetections
    matches : mapping slice -> SliceMatch
        The pattern matcher's labels (slices where it found a pattern).
    seeds : tuple of int
        Slices whose patterns seeded the search.
    labels : mapping slice -> PoseLabels
        Labels by the final pose.
    observations : Observations or None
        The labelled centres of the final fit.
    fit : RobustFit or None
        The final fit (``fit.inliers`` marks the centres kept).
    hypotheses : HypothesisReport or None
    motion : MotionTest or None
    uncertainty : PoseUncertainty or None
        The pose's uncertainty (:mod:`zframe.uncertainty`).
    timings_s : dict
        Seconds per stage (``detect``, ``match``, ``solve``, ``hypotheses``,
        ``consistency``, ``uncertainty``, ``judge``, ``total``).
    """

    slices: tuple
    detections: Mapping
    matches: Mapping
    seeds: tuple = ()
    labels: Mapping = field(default_factory=dict)
    observations: Observations | None = None
    fit: RobustFit | None = None
    hypotheses: HypothesisReport | None = None
    motion: MotionTest | None = None
    uncertainty: PoseUncertainty | None = None
    timings_s: Mapping = field(default_factory=dict)


class StageClock:
    """Seconds spent per stage name (``with clock("match"): ...`` adds up)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


@dataclass(frozen=True, eq=False)
class Choice:
    """The pose the images (or a hint) chose, after slices that disagree were left out.

    Attributes
    ----------
    chosen : LabelledFit
        The pose reported (or shown as rejected), its centres and labels.
    report : HypothesisReport
        The weighing that decided (the second one, when the pose was refitted).
    motion : MotionTest or None
    warnings : tuple of str
    group_note : str or None
        How far the slices left out as disagreeing are from the pose (if any were).
    failure : Failure or None
        Why no pose was chosen.
    """

    chosen: LabelledFit
    report: HypothesisReport
    motion: MotionTest | None = None
    warnings: tuple = ()
    group_note: str | None = None
    failure: Failure | None = None


def choose_pose(evidence: Evidence, first: LabelledFit, hints: PoseHints, robust: bool,
                params: LocalizeParams = LocalizeParams(), clock: StageClock | None = None) -> Choice:
    """The choose stage: weigh the alternatives of ``first``, leave out the slices whose
    centres mostly disagree, test for motion (keeping the larger still group), and weigh
    a refitted pose again. ``robust``: whether slices and groups may be left out."""
    clock = clock or StageClock()
    est, frame = evidence.estimator, evidence.frame
    with clock("hypotheses"):
        report = weigh_hypotheses(evidence, first, hints)
    chosen = report.chosen_hypothesis
    if chosen is None:
        shown = report.shown
        return Choice(LabelledFit(shown.labels, shown.observations, shown.fit), report, failure=report.failure)
    warnings = []
    if report.decided_by not in ("images", "z_toward"):
        warnings.append(f"the images allow {len(report.remaining)} poses; {report.decided_by.replace('_', '-')} "
                        "chose this one")
    fit, obs, labels = chosen.fit, chosen.observations, chosen.labels
    with clock("consistency"):
        if robust:
            fit = drop_disagreeing_slices(est, obs, fit, params.robust.slice_outlier_share)
        warnings.extend(fit.notes)
        kept = obs.select(fit.inliers)
        motion = detect_motion(frame, kept, fit.pose, params.consistency)
        motion, note = confirm_motion(frame, kept, fit.pose, motion, params.consistency)  # every tube shows it?
        if note:
            warnings.append(note)
        if motion.moved and robust:
            fit, motion, note = keep_larger_group(est, obs, fit, motion, params.consistency)
            if note:
                warnings.append(note)
            kept = obs.select(fit.inliers)
    result = LabelledFit(labels, obs, fit)
    left_out = sorted(set(obs.slices) - set(kept.slices))
    if fit is not chosen.fit:
        # Slices or a group were left out after the hypotheses were weighed, and the pose
        # was refitted from the rest: weigh that pose's alternatives too (the slices left
        # out may be the very ones that told the alternatives apart).
        with clock("hypotheses"):
            report = weigh_hypotheses(evidence, result, hints)
        if report.chosen_hypothesis is None or report.chosen != 0:
            why = report.failure or Failure(Reason.CHANGED_AFTER_REFIT, "the images prefer another pose to the one "
                                            "left after some slices were set aside")
            why = dataclasses.replace(why, detail=f"{why.detail} (after slice(s) {', '.join(map(str, left_out))} "
                                      "were left out as disagreeing with the others)")
            return Choice(result, report, motion, tuple(warnings), None, why)
    group_note = None
    if left_out:
        group_note = rejected_group_note(est, obs, fit, left_out, kept.slices, params.consistency)
        warnings.append(group_note + "; they were not used")
    if len(kept.slices) == 1:
        warnings.append(f"only one slice ({kept.slices[0]}) shows the frame: the pose rests on a single image and is "
                        "less precise; prefer 5+ slices through the frame")
    return Choice(result, report, motion, tuple(warnings), group_note)


def run_stages(stack: SliceStack, detections: Mapping, frame: FrameModel, request: Request,
               params: LocalizeParams = LocalizeParams(), clock: StageClock | None = None,
               warnings=(), start: LabelledFit | None = None) -> tuple[Stages, Verdict]:
    """Every stage after detection (module docstring): the slices' planes and pixels,
    each slice's candidate blobs (``detections``: :func:`zframe.detection.detect_volume`'s
    output for these slices) -> what each stage produced and the verdict.
    ``warnings``: earlier ones (the volume's), kept first.

    ``start``: a refined fit of these slices that the caller already has (a streaming
    caller's fit warm-started at its last pose, labels settled by
    :func:`zframe.refine.settle` with the same estimator): stages 2-3 (seed, refine) are
    skipped and the others run on it. The result is the one without ``start`` when
    ``start`` is the fit stage 3 would reach (the caller's to make sure of; no matches
    or seeds are recorded)."""
    clock = clock or StageClock()
    warnings = list(warnings)
    stages = Stages(stack.indices, detections, {})
    estimator = Estimator.named(request.method, frame, params.robust if request.robust else None)
    if start is not None:
        first = start
    else:
        with clock("match"):
            seeding = find_seeds(stack.planes, detections, frame, params.match)
        stages = dataclasses.replace(stages, matches=seeding.matches, seeds=seeding.seeds)
        if not seeding:
            return stages, _failed(_not_found(detections, frame, len(stack.indices), seed_need(frame, params.match)),
                                   warnings)
        if seeding.mirrored:
            warnings.append(f"slice(s) {', '.join(map(str, seeding.mirrored))}: frame pattern seen mirrored relative "
                            "to the other slices; not used as seeds")
        with clock("solve"):
            first = refine(stack, detections, estimator, seeding.labels, params.match)
        if not first:
            return (dataclasses.replace(stages, observations=first.observations),
                    _failed(_unsolved(request.method, first.fit.message, seeding, frame, params.match), warnings))
    evidence = Evidence(stack, detections, estimator, params.hypotheses, params.match)
    choice = choose_pose(evidence, first, request.hints, request.robust, params, clock)
    c = choice.chosen
    stages = dataclasses.replace(stages, labels=c.labels, observations=c.observations, fit=c.fit,
                                 hypotheses=choice.report, motion=choice.motion)
    warnings.extend(choice.warnings)
    if choice.failure is not None:
        return stages, _failed(choice.failure, warnings)
    with clock("uncertainty"):
        # A pose from another estimator is compared with, and its uncertainty widened by
        # its offset from, the maximum-likelihood fit of the same centres: fitted once.
        best = (None if request.method == "multi-slice" else
                SOLVERS["multi-slice"].from_estimate(frame, c.observations.select(c.fit.inliers), c.fit.pose))
        uncertainty = fit_uncertainty(frame, c.observations, c.fit, request.method, request.target_frame_mm,
                                      params.uncertainty, best)
        if uncertainty is not None:  # what each parameter rests on; widened when thin (zframe.support)
            uncertainty, note = assess_support(frame, c.observations.select(c.fit.inliers), c.fit.pose, uncertainty,
                                               stack.thickness_mm, params.match.shape_tolerance)
            if note:
                warnings.append(note)
    with clock("judge"):
        checks, limits = quality_checks(frame, c.fit, c.observations, stack.thickness_mm, request.method,
                                        choice.motion, uncertainty, params.quality, best)
        verdict = judge(checks, limits, warnings, choice.group_note)
    return dataclasses.replace(stages, uncertainty=uncertainty), verdict


def _failed(failure: Failure, warnings) -> Verdict:
    return Verdict(False, failure, (), None, tuple(warnings))


def _not_found(detections: Mapping, frame: FrameModel, n_searched: int, need: int) -> Failure:
    strongest = None
    for k, det in detections.items():
        for b in det.blobs:
            if strongest is None or b.signal > strongest[1].signal:
                strongest = (k, b)
    if strongest is None:
        return Failure(Reason.NOT_FOUND, f"no frame found: searched {n_searched} slice(s) and found no bright "
                       "candidate blob")
    k, b = strongest
    return Failure(Reason.NOT_FOUND, (
        f"no frame found: searched {n_searched} slice(s); the strongest candidate was in slice {k} at "
        f"row {b.centre_rc[0]:.1f}, column {b.centre_rc[1]:.1f} ({b.area_mm2:.0f} mm2), and no slice showed "
        f"the {frame.name} pattern ({need}+ of {len(frame.tubes)} tubes, one of them diagonal)"))


def _unsolved(method: str, message: str, seeding: Seeding, frame: FrameModel, params: MatchParams) -> Failure:
    """The estimator found no pose from the seeds; when they are partial views only,
    what to scan."""
    detail = f"cannot solve the pose with {method}: {message}"
    matches, seeds, n, need = seeding.matches, seeding.seeds, len(frame.tubes), seed_need(frame, params)
    if not any(matches[k].n_matched >= need for k in seeds):
        most = max(matches[k].n_matched for k in seeds)
        detail += (f"; only partial views of the frame were found (at most {most} of its {n} tubes in slice(s) "
                   f"{', '.join(str(k) for k in seeds if matches[k].n_matched == most)}), too little to start "
                   f"from: scan slices that cut {need}+ tubes, and check that the tubes are filled and in the "
                   "field of view")
    return Failure(Reason.UNSOLVED, detail)
