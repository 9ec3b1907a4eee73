"""Track the frame as it moves: a pose from every image as it arrives.

:class:`Tracker` keeps a **window**: the images since the last move, at most one per
slice position (a repeated position replaces the older image: the newest view of that
plane), at most ``TrackParams.max_window_images``. Each new image is

1. detected once (:func:`zframe.tracking.stages.detect`);
2. labelled where the current pose puts the tubes and tested for a move, alone and with
   the image before it (:func:`zframe.tracking.motion.test_move`);
3. still: added to the window, and the window's pose refitted from the current one with
   ``localize``'s own stages: by the warm route when it is open
   (:func:`zframe.tracking.stages.warm`: the window's labels refitted from the pose, then
   every stage after refine), else the whole pipeline on the window
   (:func:`zframe.tracking.stages.refine`), the same pose either way; moved: the window
   restarts with the images after the move, and the pose comes from them alone
   (refitted from the old pose, or found from scratch when the step is too large for
   the old pose to label the tubes), with the larger uncertainty of fewer images.

A still image of a settled, well-supported window is **answered before** ``localize``'s
**trust stages** (by default; ``TrackParams(defer_refit=False)``, ``zframe track
--refit-first``, waits for them): once it passed the move tests, the window with it is
refitted from the pose (:func:`zframe.tracking.stages.warm_start`: its centres,
labelled where the pose puts the tubes, refitted by ``localize``'s estimator, the labels
a fixed point at the refitted pose, no residual near the outlier threshold: the fit
``localize``'s refine stage reaches) and tested for a split in time
(:func:`zframe.tracking.motion.test_split`),
and the update says ``settled`` with *that* pose: current, with this image (``slices``
include it; ``pose_from`` is ``"warm refit, checks pending"``, ``pending`` names the
image), its uncertainty the last full refit's (``uncertainty_from`` names its images:
without this image, so wider while the window grows, about the same once it is full).
``localize``'s later stages on that fit
(hypotheses, consistency, uncertainty, judge) run in :meth:`Tracker.refit` (the
caller's idle time, after the answer went out) or at the start of the next update; when
they pass (they do for every image of ``benchmarks/tracking_answer_first.py``) the
settled pose is the answer's, bit for bit, and equals ``localize`` on its ``slices``.
What only they can show (an image that spoils the window's checks, a move along the
slab) is reported with the next image. The tracker's decisions are the refit-first
tracker's either way: the next image is tested against the full refit.

The state says what the pose is worth:

``acquiring``
    No pose yet, or a pose from fewer than ``settle_images`` images since the stream
    started (or since the frame was lost); or, for one image, none: the image spoilt the
    fit of a settled window whose pose rests on too little to tell an artefact from a
    move (a parameter on one slice's centres, :mod:`zframe.support`), so that pose is
    not vouched for at this image (a well-supported window leaves such an image out
    once and stays settled; two in a row restart it); or, for one image, none: the
    image passed the move test only just while wanting a pose far from the window's
    (:attr:`zframe.tracking.motion.MoveTest.doubt`), so the window's pose is not
    vouched for at it (the image joins the window, whose refit with it the next image's
    tests and the window's split test build on); the next image decides.
``settled``
    The window holds ``settle_images`` or more images that agree on one pose, and it
    passed ``localize``'s quality checks. The window never holds images from before and
    after a noticed move.
``moving``
    A move was noticed and the frame has not been seen still since: the pose (if any)
    comes from the images after the move alone. A move noticed with the image before
    (the pair test, or two images in a row the window could not vouch for) is reported
    ``moving`` at that update, with the pose of those two images.
``lost``
    This image does not show the frame: it shows no frame where the pose puts it and
    none elsewhere, or it cannot show it (the pose puts fewer than ``min_centres`` tubes
    in its view: beyond the tubes' ends, out of the field of view). No pose: never an
    old one as current. The last window is kept, so the next image that shows the frame
    is tested against it and settles at once if the frame held still (after
    ``lost_after_images`` such images in a row the frame is found from scratch).

Poses map frame coordinates to LPS (mm); ``frame_to_ras`` is the same with the target
in RAS. Times are seconds on the caller's clock.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np

from ..errors import InputError
from ..geometry import FrameModel, load_frame
from ..localization import LocalizeParams
from ..matching import CrossingStatus, label_by_pose
from ..observations import from_labels
from ..plane import SliceStack
from ..solving import in_plane_residuals_mm
from ..transform import RigidTransform
from . import stages
from .images import SAME_POSITION_MM, SliceGeometry, TrackedImage, same_grid, window_volume
from .motion import MotionParams, MoveTest, test_move, test_split

__all__ = ["STATES", "TrackParams", "TrackUpdate", "Tracker"]

log = logging.getLogger("zframe.tracking")

#: The states of a track, in the order a stream usually meets them.
STATES = ("acquiring", "settled", "moving", "lost")


@dataclass(frozen=True)
class TrackParams:
    """Settings of the tracker (each with its unit and reason).

    Attributes
    ----------
    motion : MotionParams
        The move test (false-move probability, smallest step, noise floor).
    settle_images : int
        Images at one pose before it is called settled (2: the image that showed the
        move, and one more that agrees with it; a ramp never gets two).
    max_window_images : int
        Most images in the window (the oldest leaves first): bounds the cost of a refit
        and the lag under a drift too slow for the move test. 16 covers a 7-slice slab
        twice.
    lost_after_images : int
        Consecutive images that cannot show the frame (the pose puts fewer than
        ``motion.min_centres`` tubes in view: slices beyond the tubes' ends or outside the
        field of view) after which the last window is forgotten and the frame is found
        from scratch: 8, a 7-slice slab's worth and one more. Each such image is reported
        ``lost`` (it carries no evidence either way); an image that *should* show the
        frame and does not is a loss of the window at once.
    min_expected_tubes : int
        An image in which the pose puts at least this many tubes in view, and that shows
        fewer than ``motion.min_centres`` of them, says the frame is not where the pose
        puts it: the frame is looked for in that image alone, and lost if not found (4:
        the fewest tubes that fix a slice's pattern; fewer may just be tube ends or air).
    clock_jump_images : int
        Images in a row stamped before the last accepted image after which the tracker
        takes the clock as having jumped (one wild timestamp, a sender restarted with
        its own clock) rather than the images as out of order: the earlier ones are
        refused (a log line each), this one restarts the track and is taken (3: one or
        two late images are reordering; three in a row are a clock).
    localize : LocalizeParams
        ``localize``'s settings, used by every stage.
    warm : bool
        Refit the window of a still image by the warm route when it is open
        (:func:`zframe.tracking.stages.warm`: the same pose as ``localize`` on the
        window, without its ranking, seeding and refining); False: always ``localize``.
    defer_refit : bool
        Answer a still image of a settled, well-supported window before ``localize``'s
        trust stages (True, the default): :meth:`Tracker.update` returns once the image
        passed the move tests, the window with it was refitted from the pose (the warm
        start, :func:`zframe.tracking.stages.warm_start`) and not split in time: that
        pose, with the image in ``slices`` and ``pending``, the last full refit's
        uncertainty (``uncertainty_from``). The hypotheses, consistency, uncertainty and
        judge stages on that fit run in :meth:`Tracker.refit` (a caller's idle time) or,
        at the latest, at the start of the next update; what they find (the image
        spoiling the window's checks, a move along the slab) is reported with the next
        image instead of this one. On ``benchmarks/tracking_answer_first.py`` (every
        trajectory of the bench study ``tracking``, seeds 1-8) no update differs from the
        refit first's. An image whose warm start is closed, or whose split test is near
        a move (``defer_split_margin``), is refitted first. False: every update runs
        every stage before it returns (``zframe track --refit-first``).
    defer_split_margin : float
        An image is answered before the trust stages only when the window's split test
        with it (run before the answer) is at least this many times the test's limit
        from calling a move; otherwise every stage runs first (localize's own
        consistency test then speaks on the same image too). 1 (the default): only a
        split that calls a move stops the answer first; on the trajectories of
        ``benchmarks/tracking_answer_first.py`` (sequential and interleaved slices, seeds
        1-8) no update differs from the refit first's with 1 nor with 1000; a larger
        margin only refits more images first (sequential slices, at 79a256a: 1057 of
        1568 images answered early with 1, 895 with 1000).
    """

    motion: MotionParams = MotionParams()
    settle_images: int = 2
    max_window_images: int = 16
    lost_after_images: int = 8
    min_expected_tubes: int = 4
    clock_jump_images: int = 3
    localize: LocalizeParams = LocalizeParams()
    warm: bool = True
    defer_refit: bool = True
    defer_split_margin: float = 1.0

    def __post_init__(self):
        for name in ("settle_images", "max_window_images", "lost_after_images", "min_expected_tubes",
                     "clock_jump_images"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"TrackParams.{name} must be a positive integer, got {v!r}")
        if not (isinstance(self.defer_split_margin, (int, float)) and not isinstance(self.defer_split_margin, bool)
                and np.isfinite(self.defer_split_margin) and self.defer_split_margin >= 1):
            raise ValueError(f"TrackParams.defer_split_margin must be a number >= 1, got {self.defer_split_margin!r}")
        for name in ("warm", "defer_refit"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"TrackParams.{name} must be True or False, got {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class TrackUpdate:
    """What the tracker knows after one update.

    Attributes
    ----------
    index : int
        0-based index of the (last) image of the update, in acquisition order.
    time_s : float or None
        Its acquisition time, s.
    state : str
        ``acquiring``, ``settled``, ``moving`` or ``lost`` (module docstring).
    frame_to_lps : RigidTransform or None
        The current pose, frame -> LPS (mm); None when there is none.
    uncertainty : PoseUncertainty or None
        Its uncertainty (:mod:`zframe.uncertainty`).
    slices : tuple of int
        Indices of the images the pose rests on (the window).
    latency_ms : float
        Time from the call to this result, ms.
    reason : str
        Why this state, in words.
    move : MoveTest or None
        The move test of this image (alone), if one was run.
    moved_at : int or None
        With a noticed move: the first image after it.
    n_centres : int
        Centres the pose rests on.
    residual_rms_mm : float or None
    images : tuple of int
        Indices of the images of this update (a multi-slice message gives several).
    pending : tuple of int
        Images whose trust stages have not run yet (``TrackParams.defer_refit``): the
        pose is the window's fit *with* them (the window's centres refitted from the
        last pose, the fit ``localize``'s refine stage reaches; its split test in time
        passed), and ``localize``'s later stages on it (hypotheses, consistency,
        uncertainty, judge) run after the answer (:meth:`Tracker.refit`); when they
        pass, the settled pose is this one, bit for bit. Empty: the pose is the
        window's full refit with every image of the update (or there is no pose).
    timings_ms : dict
        Milliseconds per stage of this update.
    uncertainty_from : tuple of int
        With ``pending``: the images of the full refit whose uncertainty this is (the
        last one, without the pending image: its covariance, wider than the window's
        with it while the window grows, about the same once the window is full and the
        new image replaced another); empty: the uncertainty is the pose's own.
    """

    index: int
    time_s: float | None
    state: str
    frame_to_lps: RigidTransform | None
    uncertainty: object
    slices: tuple
    latency_ms: float
    reason: str = ""
    move: MoveTest | None = None
    moved_at: int | None = None
    n_centres: int = 0
    residual_rms_mm: float | None = None
    images: tuple = ()
    timings_ms: dict = field(default_factory=dict)
    pending: tuple = ()
    uncertainty_from: tuple = ()

    @property
    def pose_from(self) -> str | None:
        """Where the pose comes from: ``"refit"`` (the window's full refit with this
        update's image(s): ``localize`` on ``slices``), ``"warm refit, checks pending"``
        (the window's centres with the ``pending`` image refitted from the last pose,
        split test passed, ``localize``'s later stages still to run: ``localize`` on
        ``slices`` when they pass), or None (no pose)."""
        if self.frame_to_lps is None:
            return None
        return "warm refit, checks pending" if self.pending else "refit"

    @property
    def frame_to_ras(self) -> RigidTransform | None:
        """The pose with its target in RAS (3D Slicer's convention), frame -> RAS (mm)."""
        return None if self.frame_to_lps is None else self.frame_to_lps.target_lps_to_ras()

    @property
    def ok(self) -> bool:
        """A settled pose (the one a robot may act on)."""
        return self.state == "settled" and self.frame_to_lps is not None

    def to_dict(self) -> dict:
        """The JSON object of one update (``--out track.jsonl``): mm, degrees, LPS / RAS."""
        def mat(t):
            return None if t is None else [[round(float(v), 9) for v in row] for row in t.matrix]

        u = self.uncertainty
        return {
            "index": int(self.index),
            "time_s": None if self.time_s is None else round(float(self.time_s), 6),
            "state": self.state,
            "frame_to_lps": mat(self.frame_to_lps),
            "frame_to_ras": mat(self.frame_to_ras),
            "uncertainty": None if u is None else u.to_dict(),
            "slices": [int(k) for k in self.slices],
            "latency_ms": round(float(self.latency_ms), 3),
            "reason": self.reason,
            "moved_at": self.moved_at,
            "move_test": None if self.move is None else {
                "evidence": self.move.evidence, "moved": self.move.moved, "step_mm": round(self.move.step_mm, 6),
                "step_deg": round(self.move.step_deg, 6), "statistic": round(self.move.statistic, 4),
                "p_value": float(f"{self.move.p_value:.3e}"), "n_centres": self.move.n_centres,
                "doubt": self.move.doubt},
            "n_centres": int(self.n_centres),
            "residual_rms_mm": None if self.residual_rms_mm is None else round(float(self.residual_rms_mm), 6),
            "images": [int(i) for i in self.images],
            "pose_from": self.pose_from,
            "pending": [int(i) for i in self.pending],
            "uncertainty_from": None if u is None else (
                "pose" if not self.uncertainty_from else [int(i) for i in self.uncertainty_from]),
            "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
        }


@dataclass(eq=False)
class _Entry:
    image: TrackedImage
    detections: object  # SliceDetections (before cross-slice ranking)


class Tracker:
    """Follow a Z-frame through a stream of images (module docstring).

    Parameters
    ----------
    frame : str or FrameModel
        The frame model (``"z001"``, a JSON path, a model).
    centre_method : {"flip", "centroid"}
    z_toward, x_toward :
        ``localize``'s hints for the frame's symmetries (used when a pose is found from
        scratch; later poses follow the one found).
    target_frame_mm : (3,) array_like
        Where the uncertainty's target error is given (frame mm).
    params : TrackParams

    Examples
    --------
    >>> import numpy as np
    >>> from zframe.phantom import load_scenario, render
    >>> from zframe.tracking import SliceGeometry, Tracker
    >>> ph = render(load_scenario("paper", n_slices=5), seed=1)
    >>> v = ph.volume
    >>> tracker = Tracker("z001")
    >>> for k in range(v.n_slices):
    ...     geo = SliceGeometry(v.origins_lps[k], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)
    ...     up = tracker.update(v.voxels[k], geo, time_s=float(k))
    >>> up.state, up.slices, up.pose_from  # the window with image 4, refitted from the pose
    ('settled', (0, 1, 2, 3, 4), 'warm refit, checks pending')
    >>> done = tracker.refit()  # localize's checks on it (the caller's idle time)
    >>> done.pose_from, bool(np.array_equal(done.frame_to_lps.matrix, up.frame_to_lps.matrix))
    ('refit', True)
    >>> bool(np.linalg.norm(up.frame_to_lps.translation - ph.frame_to_lps.translation) < 0.1)
    True
    """

    def __init__(self, frame: str | FrameModel = "z001", centre_method: str = "flip", z_toward="S",
                 x_toward=None, target_frame_mm=(0.0, 0.0, 100.0), params: TrackParams | None = None):
        if params is None:
            params = TrackParams()
        elif not isinstance(params, TrackParams):
            raise TypeError(f"params must be a TrackParams, not {type(params).__name__}")
        from ..detection import CENTRE_METHODS

        if centre_method not in CENTRE_METHODS:
            raise ValueError(f"centre_method must be one of {', '.join(CENTRE_METHODS)}, got {centre_method!r}")
        from ..hypotheses import PoseHints

        PoseHints.from_args(z_toward, x_toward)  # a bad hint is a ValueError now, not one per image
        self.params = params
        self.frame_model = load_frame(frame)
        self.settings = stages.Settings(self.frame_model, centre_method, params.localize, z_toward=z_toward,
                                        x_toward=x_toward, target_frame_mm=tuple(float(v) for v in target_frame_mm))
        #: How the window of each still image was refitted, over the tracker's life:
        #: ``"warm"`` (:func:`stages.warm`) or ``"localize: <why the warm route was
        #: closed>"`` (the whole pipeline on the window).
        self.route_counts: Counter = Counter()
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything: the next image starts a new track."""
        self._n = 0
        self._last_time: float | None = None
        self._window: list[_Entry] = []
        self._since_change = 0       # images at the window's pose since its first
        self._fit: stages.WindowFit | None = None
        self._prev: tuple | None = None  # (entry, fit before it, its centres) for the two-image test
        self._state = "acquiring"
        self._blind = 0
        self._moved_at: int | None = None
        self._image_of = np.zeros(0, int)
        self._spoilt: _Entry | None = None  # the image left out of the window last (if the one before)
        self._late = 0  # images refused in a row as stamped before the last accepted one
        self._pending: tuple | None = None  # a still image answered before the window's refit with it
        self._overturned: TrackUpdate | None = None  # that refit, when it found a move the answer could not
        self._decides = False  # the last image was in doubt: the next one decides with every stage first
        self.last: TrackUpdate | None = None
        #: The update the last deferred refit gave (:meth:`refit`), or None.
        self.refitted: TrackUpdate | None = None

    @property
    def state(self) -> str:
        """The state of the last update (``acquiring`` before the first)."""
        return self.last.state if self.last is not None else self._state

    @property
    def n_images(self) -> int:
        """Images received so far."""
        return self._n

    @property
    def pending(self) -> bool:
        """An image was answered before the window's refit with it (:meth:`refit` runs it)."""
        return self._pending is not None

    def refit(self) -> TrackUpdate | None:
        """Run the deferred refit of the window with the last still image, if one is
        pending (``TrackParams.defer_refit``); :meth:`update` runs it first otherwise.

        Returns
        -------
        TrackUpdate or None
            What the update of that image would have said had it waited for the refit
            (its pose is the refit's, ``pending`` empty; its state may differ from the
            answer's: the window's split test or an image that spoils its fit), or None
            when nothing was pending. The next update goes on from it.
        """
        if self._pending is None:
            return None
        t0 = time.perf_counter()
        e, args, warm = self._pending
        self._pending = None
        try:
            update = self._complete(e, *args, warm=warm)
        except Exception as exc:  # noqa: BLE001 - as in update(): the stream goes on, without a doubtful pose
            update = self._failed(e, exc)
        t1 = time.perf_counter()
        update = _with(update, latency_ms=1e3 * (t1 - t0), images=(e.image.index,),
                       timings_ms={"refit": 1e3 * (t1 - t0), **self._fit_timings()})
        self.refitted = update
        # The answer said settled; the refit with its image found a move (the window's
        # split or consistency test): the next update says so, whatever it finds.
        self._overturned = update if update.state == "moving" else None
        return update

    def window_volume(self):
        """The window's images as a Volume (sorted by position) and their stream indices:
        ``localize`` on this volume is what a settled pose equals (after :meth:`refit`,
        or of an update's ``slices`` when it has ``pending`` images: the window of its
        pose)."""
        if not self._window:
            return None, []
        vol, ordered = window_volume([e.image for e in self._window])
        return vol, [im.index for im in ordered]

    # ------------------------------------------------------------------ input
    def update(self, image, geometry, time_s: float | None = None) -> TrackUpdate:
        """Take one image (or a few acquired together) and return what is known now.

        Parameters
        ----------
        image : (rows, cols) or (n, rows, cols) array_like
            Grey levels, ``[row, col]`` as in DICOM.
        geometry : SliceGeometry or sequence of SliceGeometry
            Each slice's placement (LPS mm).
        time_s : float, optional
            Acquisition time, s; must not decrease along the stream.

        Returns
        -------
        TrackUpdate
            For the last image given.

        Raises
        ------
        InputError
            An image or placement that cannot be used (the track is unchanged; an image
            stamped before the last one is counted toward ``clock_jump_images``).
        """
        t0 = time.perf_counter()
        before = self.refit()  # (the last image's refit, if the caller's idle time did not run it)
        t_refit = time.perf_counter()
        pixels = np.asarray(image)
        if pixels.dtype.kind not in "iuf" or pixels.ndim not in (2, 3) or min(pixels.shape) < 1:
            raise InputError(f"image must be a 2D (rows, cols) or 3D (n, rows, cols) array of real numbers, got "
                             f"{pixels.dtype} {pixels.shape}")
        if min(pixels.shape[-2:]) < 3:  # (the blob detector's minimum)
            raise InputError(f"image of {pixels.shape[-2]}x{pixels.shape[-1]} pixels: too small to show a tube "
                             "(at least 3x3)")
        pixels = pixels.reshape((-1,) + pixels.shape[-2:]).astype(np.float32)
        geos = [geometry] if isinstance(geometry, SliceGeometry) else list(geometry)
        if len(geos) != len(pixels) or not all(isinstance(g, SliceGeometry) for g in geos):
            raise InputError(f"geometry must be one SliceGeometry per slice ({len(pixels)}), got {geometry!r}")
        if time_s is not None:
            try:
                time_s = float(time_s)
            except (TypeError, ValueError):
                raise InputError(f"time_s must be a number of seconds, got {time_s!r}") from None
            if not np.isfinite(time_s):
                raise InputError(f"time_s must be finite, got {time_s!r}")
            if self._last_time is not None and time_s < self._last_time:
                self._late += 1
                if self._late < self.params.clock_jump_images:
                    raise InputError(f"time {time_s:.6f} s is before the previous image's {self._last_time:.6f} s: "
                                     "images must arrive in acquisition order (image dropped; "
                                     f"{self.params.clock_jump_images} in a row restart the track)")
                log.warning("image %d: %d images in a row stamped before %.6f s: the clock jumped (a wild "
                            "timestamp or a restarted sender); the track starts afresh", self._n, self._late,
                            self._last_time)
                n = self._n
                self.reset()
                self._n = n
            self._late = 0
        bad = ~np.isfinite(pixels)
        if bad.any():
            pixels = np.where(bad, 0.0, pixels).astype(np.float32)
        entries = []
        for k in range(len(pixels)):
            im = TrackedImage(self._n + k, time_s, pixels[k], geos[k])
            det = stages.detect(im.pixels, im.geometry.pixel_spacing_mm, self.settings)
            entries.append(_Entry(im, det))
        t_det = time.perf_counter()
        self._n += len(entries)
        if time_s is not None:
            self._last_time = time_s
        update = None
        for k, e in enumerate(entries):
            try:
                # (only the last image of an update may be answered before its refit)
                update = self._step(e, defer=self.params.defer_refit and k == len(entries) - 1)
            except Exception as exc:  # noqa: BLE001 - a stream must not die, nor keep a doubtful pose
                self._pending = None
                update = self._failed(e, exc)
        t1 = time.perf_counter()
        timings = {"detect": 1e3 * (t_det - t_refit), "track": 1e3 * (t1 - t_det)}
        if before is not None:
            timings["refit of the image before"] = 1e3 * (t_refit - t0)
        if not update.pending:  # (an answer before the refit: the last fit's stage times are not this update's)
            timings.update(self._fit_timings())
        timings.update(update.timings_ms)
        turned, self._overturned = self._overturned, None
        if turned is not None and update.state == "settled" and self._moved_at is not None:
            # The move found after the last answer went out is reported now: this update
            # is "moving" (its pose, from the images after the move, agrees with them; the
            # next one settles), so a receiver of states never misses the notice.
            update = _with(update, state="moving", moved_at=turned.moved_at, pending=(),
                           reason=f"image {turned.index}'s refit, after its answer: {turned.reason}; now: "
                                  f"{update.reason}")
            self._state = "moving"
        update = _with(update, latency_ms=1e3 * (t1 - t0), images=tuple(e.image.index for e in entries),
                       timings_ms=timings)
        self.last = update
        return update

    def _fit_timings(self) -> dict:
        return {k: 1e3 * v for k, v in (self._fit.timings_s if self._fit else {}).items() if isinstance(v, float)}

    def _failed(self, e: _Entry, exc: Exception) -> TrackUpdate:
        """A failure inside the stages is a bug, but the images keep coming: say so,
        report no pose for this image, and start the track afresh."""
        log.error("image %d: unexpected %s in the tracker (%s); the track starts afresh", e.image.index,
                  type(exc).__name__, exc, exc_info=log.isEnabledFor(logging.DEBUG))
        n, last_time = self._n, self._last_time
        self.reset()
        self._n, self._last_time = n, last_time
        return TrackUpdate(e.image.index, e.image.time_s, "lost", None, None, (), 0.0,
                           f"unexpected {type(exc).__name__} in the tracker: {exc}; the track starts afresh")

    # ------------------------------------------------------------------ one image
    def _step(self, e: _Entry, defer: bool = False) -> TrackUpdate:
        if self._window:
            why = same_grid(self._window[0].image.geometry, e.image.geometry, self._window[0].image.shape,
                            e.image.shape)
            if why:  # a new grid cannot share the window's volume; the pose still labels it
                self._window, self._prev = [], None
        if self._fit is None or self._fit.pose is None:
            return self._find(e)
        prior = self._fit.pose
        obs, expected, assignment = self._label(e, prior)
        test = test_move(self.frame_model, prior, self._noise(self._fit), obs, self.params.motion)
        if not test.evidence:
            if expected >= self.params.min_expected_tubes:
                return self._moved(e, test, f"the frame is not where the pose puts it in this image ({expected} "
                                            f"tubes predicted in view, {test.n_centres} found there)")
            # This image cannot show the frame (beyond the tubes' ends, out of view): no
            # pose is current, but the window is kept, so that the next image showing the
            # frame is tested against it (and settles at once if the frame held still).
            self._blind += 1
            if self._blind >= self.params.lost_after_images:
                return self._lose(e, test, f"no image of the last {self._blind} could show the frame; it will be "
                                           "found from scratch")
            return self._report(e, "lost", f"this image cannot show the frame ({expected} tube(s) of it in view by "
                                           "the last pose); no pose until an image shows it", test, pose_ok=False,
                                keep_state=True)
        self._blind = 0
        if test.moved:
            return self._moved(e, test, f"moved: {test.describe()}")
        pair = None
        if self._prev is not None and self._prev[1] is not None and self._prev[1].pose is not None:
            # The image before and this one together, against the pose before the image
            # before (its centres as labelled then; this image's as labelled now: the
            # two poses are within a step the move test let pass).
            prev_entry, prev_fit, obs_a = self._prev
            pair = test_move(self.frame_model, prev_fit.pose, self._noise(prev_fit), _concat(obs_a, obs),
                             self.params.motion)
            if pair.moved:
                return self._moved(e, pair, f"moved (the last two images together): {pair.describe()}",
                                   also=prev_entry)
        doubt = test if test.doubt else (pair if pair is not None and pair.doubt else None)
        warm = None
        decides, self._decides = self._decides, False
        if defer and doubt is None and not decides and self._can_defer():
            answer, warm = self._answer_early(e, prior, test, obs, assignment)
            if answer is not None:
                return answer
        return self._complete(e, prior, test, obs, assignment, doubt, doubt is test, warm=warm)

    def _answer_early(self, e: _Entry, prior: RigidTransform, test: MoveTest, obs, assignment):
        """The answer before the trust stages (``TrackParams.defer_refit``): the window
        with this image refitted from the pose (:func:`stages.warm_start`, the fit
        ``localize``'s refine stage reaches) and its split test in time; when both
        pass, the update says settled at that pose, and ``localize``'s later stages on
        it (hypotheses, consistency, uncertainty, judge) run in :meth:`refit`.

        Returns (update or None, what the refit starts from: :class:`_Warm`)."""
        t0 = time.perf_counter()
        window = _joined(self._window, e, self.params.max_window_images)
        vol, ordered, raw = self._volume(window)
        labels, why = self._warm_labels(window, ordered, e, assignment)
        if labels is None:
            return None, _Warm(None, why)
        stack = SliceStack.from_volume(vol)
        start, why = stages.warm_start(stack, raw, labels, prior, self.settings)
        if start is None:
            return None, _Warm(None, why)
        t_start = time.perf_counter()
        inliers = start.fit.inliers
        kept = start.observations.select(inliers)
        image_of = np.array([im.index for im in ordered], int)
        split = test_split(self.frame_model, start.pose, kept, image_of[start.observations.slice_index[inliers]],
                           self.params.motion)
        t_split = time.perf_counter()
        if split.moved or split.p_value < min(1.0, self.params.defer_split_margin * split.threshold_p):
            return None, _Warm(start, "", split)  # (the refit now: its split test is near a move, or finds one)
        self._pending = (e, (prior, test, obs, assignment), _Warm(start, "", split))
        r = np.linalg.norm(in_plane_residuals_mm(start.pose, self.frame_model, kept), axis=1)
        slices = tuple(sorted(int(i) for i in image_of))
        last = self._fit
        return TrackUpdate(
            e.image.index, e.image.time_s, "settled", start.pose, last.uncertainty, slices, 0.0,
            f"still: image {e.image.index} agrees with the settled pose (move tests alone and with the image "
            f"before); the window with it refitted from that pose (the fit localize's refine stage reaches) and "
            f"not split in time (p = {split.p_value:.1e}, limit {split.threshold_p:.1e}); localize's checks on it "
            f"follow (the uncertainty is the last full refit's, of images {_span(sorted(last.images))})",
            test, None, int(np.count_nonzero(inliers)), float(np.sqrt(np.mean(np.square(r)))) if len(r) else None,
            pending=(e.image.index,), uncertainty_from=tuple(sorted(int(i) for i in last.images)),
            timings_ms={"warm start": 1e3 * (t_start - t0), "split test": 1e3 * (t_split - t_start)}), None

    def _can_defer(self) -> bool:
        """The answer may be tried before the trust stages: the warm route is on, the
        window is settled, its pose is its full refit (the window unchanged since), it
        rests on enough that an image spoiling its fit leaves the pose as it is (not a
        thin window: ``zframe.support``), and no image was left out just before (the
        next one decides a move then). (The warm start and the split test with the
        image decide next: :meth:`_answer_early`.)"""
        fit = self._fit
        return (self.params.warm and self._state == "settled" and fit is not None and fit.ok and self._spoilt is None
                and bool(self._window) and tuple(sorted(fit.images)) == tuple(sorted(w.image.index for w in self._window))
                and not _thin(fit.uncertainty))

    def _complete(self, e: _Entry, prior: RigidTransform, test: MoveTest, obs, assignment,
                  doubt: MoveTest | None = None, alone: bool = True, warm=None) -> TrackUpdate:
        """A still image (its move tests passed) joins the window, which is refitted; one
        in doubt (``doubt``: :attr:`MoveTest.doubt`) joins it too, without a pose vouched
        for at it."""
        before = (list(self._window), self._since_change, self._prev)
        self._prev = (e, self._fit, obs)
        self._add(e)
        self._since_change += 1
        fit = self._fit_window(prior, (e, assignment), warm)
        if fit is None or not fit.ok:
            if fit is not None and fit.moved:  # the window itself shows two poses: restart from this image
                return self._moved(e, test, f"the window's slices disagree: {fit.error}")
            why = fit.error if fit is not None else "no fit"
            if self._fit.ok and self._spoilt is None:
                # The window was good without this image and the move test let it pass: an
                # image that spoils the fit (an artefact, a partial view) is left out once.
                # Two in a row restart the window with them (a change the test missed).
                self._window, self._since_change, self._prev = before
                self._spoilt = e
                vol, ordered, _ = self._volume()
                self._image_of = np.array([im.index for im in ordered], int)
                thin = _thin(self._fit.uncertainty)
                if self._state == "settled" and thin:
                    # A window whose pose rests on too little (a parameter on one slice's
                    # centres: its uncertainty is widened, zframe.support) cannot tell an
                    # artefact from a move its test is too weak to see: its pose is not
                    # vouched for at this image. The next image decides (it agrees: settled
                    # again; it spoils the fit too: a move).
                    return self._report(e, "acquiring", f"image {e.image.index} left out: with it the window's pose "
                                        f"failed its checks ({why}), and the window's pose rests on too little "
                                        f"({thin}) to tell an artefact from a move; no pose until the next image",
                                        test, pose_ok=False, keep_state=True)
                return self._report(e, self._state, f"image {e.image.index} left out: with it the window's pose "
                                    f"failed its checks ({why}); the pose is the window's without it", test)
            if self._spoilt is not None:
                spoilt, self._spoilt = self._spoilt, None
                return self._moved(e, test, f"two images in a row spoil the window's pose ({why})", also=spoilt)
            self._fit = fit if (fit is not None and fit.pose is not None) else self._fit
            state = "moving" if self._moved_at is not None and self._state == "moving" else "acquiring"
            return self._report(e, state, f"the window's pose failed its checks: {why}", test, pose_ok=False)
        split = warm.split if warm is not None and _same_fit(fit, warm.fit) else None
        if split is None:  # (the early answer's split test holds when the fit is its warm start's)
            split = test_split(self.frame_model, fit.pose, fit.observations.select(fit.inliers),
                               self._image_of[fit.observations.slice_index[fit.inliers]], self.params.motion)
        if split.moved:
            self._spoilt = None
            return self._restart(e, fit, split)
        self._spoilt = None
        self._fit = fit
        if doubt is not None:
            return self._doubt(e, test, doubt, alone)
        return self._report(e, self._settle_state(), self._settle_reason(), test)

    def _doubt(self, e: _Entry, test: MoveTest, doubt: MoveTest, alone: bool) -> TrackUpdate:
        """This image passed the move tests, but only just, and wants a pose far from the
        window's (``MoveTest.doubt``): a step it shows too weakly to call. (An image that
        spoils the window's fit, or a split of the window, is handled by that rule
        first.) It joins the window as any still image (its evidence counts for the
        next image's pair test and the window's split test), but the window's pose is
        not vouched for at it: no pose for this image; the next image decides."""
        self._decides = True  # (the next image is not answered before its trust stages)
        state = "moving" if self._state == "moving" else "acquiring"
        which = "this image" if alone else "this image and the one before together"
        return self._report(e, state, f"in doubt: {which} passed the move test but only just: {doubt.describe()} "
                            f"(move limit p < {self.params.motion.alpha:.0e}, doubt below "
                            f"{self.params.motion.doubt_alpha:.0e}); no pose is vouched for at image "
                            f"{e.image.index}; the next image decides", test, pose_ok=False, keep_state=True)

    def _restart(self, e: _Entry, fit: stages.WindowFit, split) -> TrackUpdate:
        """The window's newest images want another pose than its older ones: a move
        before image ``split.first_after``, too small for one or two images to show. The
        window restarts with the images after it."""
        first = int(split.first_after)
        self._spoilt = None
        self._window = [w for w in self._window if w.image.index >= first]
        self._since_change = len(self._window)
        self._moved_at, self._prev = first, None
        self._state = "moving"
        new = self._fit_window(fit.pose)
        reason = f"moved: {split.describe()}"
        if new is None or not new.ok:
            self._fit = None
            return self._report(e, "moving", f"{reason}; the images after it do not yet give a pose "
                                f"({new.error if new is not None else 'no fit'})", None, pose_ok=False)
        self._fit = new
        return self._report(e, "moving", reason, None)

    # ------------------------------------------------------------------ helpers
    def _label(self, e: _Entry, pose: RigidTransform):
        """Centres of one image labelled by ``pose``, how many tubes it predicts in view,
        and the labels (blob index per model tube, or None)."""
        g = e.image.geometry
        planes = {0: g.plane(e.image.shape)}
        labels = label_by_pose(planes, {0: e.detections}, self.frame_model, pose, g.slice_thickness_mm,
                               self.params.localize.match)
        lab = labels[0]
        obs = from_labels(planes, {0: e.detections}, {0: lab.assignment})
        expected = sum(s in (CrossingStatus.SEEN, CrossingStatus.NO_BLOB) for s in lab.status)
        return obs, expected, tuple(lab.assignment)

    def _noise(self, fit: stages.WindowFit):
        """The window's noise and pose covariance for the move test (its uncertainty, or
        its residual RMS when the uncertainty could not be measured)."""
        if fit.uncertainty is not None:
            return fit.uncertainty
        rms = fit.rms_mm if fit.rms_mm is not None else self.params.motion.noise_floor_mm
        n = fit.n_centres
        return SimpleNamespace(noise_sd_mm={"all": rms}, tube_sd_mm=0.0, covariance=None,
                               dof=max(2 * n - 6, 1) if n else np.inf)

    def _add(self, e: _Entry) -> None:
        """Into the window: replacing an image at the same position, oldest out beyond the cap."""
        self._window = _joined(self._window, e, self.params.max_window_images)

    def _volume(self, window: list | None = None):
        """The window's (or ``window``'s) volume, its images in volume order, and their
        detections by volume slice."""
        window = self._window if window is None else window
        vol, ordered = window_volume([w.image for w in window])
        by_index = {w.image.index: w for w in window}
        raw = {k: by_index[im.index].detections for k, im in enumerate(ordered)}
        return vol, ordered, raw

    def _fit_window(self, prior: RigidTransform | None, new: tuple | None = None, warm=None
                    ) -> stages.WindowFit | None:
        """The window's pose: by the warm route when ``new`` (the image just added and its
        labels by ``prior``) and the last fit's labels of the other images open it
        (:func:`stages.warm`), else ``localize`` on the window (with ``prior`` as the
        ``near`` hint when that fails without it). ``warm``: the warm fit of this window
        already made, or the route found closed (:class:`_Warm`)."""
        vol, ordered, raw = self._volume()
        self._image_of = np.array([im.index for im in ordered], int)  # window slice -> image index
        images = tuple(int(i) for i in self._image_of)
        fit = None
        if prior is not None and new is not None and self.params.warm and self._fit is not None:
            if warm is not None and warm.fit is None:
                why = warm.why
            else:  # (the early answer's warm start, when it made one)
                fit, why = self._warm(vol, ordered, raw, prior, new, None if warm is None else warm.fit)
            self.route_counts["warm" if fit is not None else f"localize: {why}"] += 1
        if prior is not None and fit is None:
            fit = stages.refine(vol, raw, prior, self.settings)
        if fit is not None and (fit.ok or fit.moved):
            return replace(fit, images=images)
        return replace(stages.acquire(vol, raw, self.settings, near=prior), images=images)

    def _warm(self, vol, ordered, raw, prior, new, start=None):
        entry, assignment = new
        labels, why = self._warm_labels(self._window, ordered, entry, assignment)
        if labels is None:
            return None, why
        return stages.warm(vol, raw, labels, prior, self.settings, start=start)

    def _warm_labels(self, window: list, ordered, entry: _Entry, assignment):
        """The warm route's labels of ``window`` (volume slice -> blob per tube): the last
        fit's of its images, ``assignment`` for ``entry``; or None and why not."""
        known = self._fit.labels_by_image({w.image.index: w.detections for w in window})
        labels = {}
        for k, im in enumerate(ordered):
            if im.index == entry.image.index:
                labels[k] = assignment
            elif im.index in known:
                labels[k] = known[im.index]
            else:
                return None, f"image {im.index} has no labels from the last fit"
        return labels, ""

    def _find(self, e: _Entry) -> TrackUpdate:
        """No pose: look for the frame in the images gathered since it was lost (this one
        included; partial views of several images may give a pose none gives alone),
        else in this image alone."""
        self._spoilt = None
        self._add(e)
        self._since_change += 1
        fit = self._fit_window(None)
        if (fit is None or not fit.ok) and len(self._window) > 1:
            gathered = list(self._window)
            self._window = [e]
            alone = self._fit_window(None)
            if alone is not None and alone.ok:
                fit, self._since_change = alone, 1
            else:
                self._window = gathered  # keep gathering (at most max_window_images)
        if fit is None or not fit.ok:
            self._fit, self._prev = None, None
            state = "lost" if self._state in ("lost", "settled", "moving") else "acquiring"
            why = fit.error if fit is not None and fit.error else "no fit"
            return self._report(e, state, why if why.startswith("no frame found") else f"no frame found: {why}",
                                None, pose_ok=False)
        self._fit = fit
        self._blind = 0
        self._prev = None
        if self._state == "lost":
            self._state = "acquiring"
        return self._report(e, self._settle_state(), self._settle_reason(), None)

    def _moved(self, e: _Entry, test: MoveTest, reason: str, also: _Entry | None = None) -> TrackUpdate:
        """A move before ``also`` (or ``e``): the window restarts with the images after it."""
        prior = self._fit.pose if self._fit is not None else None
        self._window, self._prev, self._blind, self._spoilt = [], None, 0, None
        first = also if also is not None else e
        self._moved_at = first.image.index
        for x in ([also] if also is not None else []) + [e]:
            if not self._window or same_grid(self._window[0].image.geometry, x.image.geometry,
                                             self._window[0].image.shape, x.image.shape) is None:
                self._add(x)
        self._since_change = len(self._window)
        self._state = "moving"
        fit = self._fit_window(prior)
        if fit is None or not fit.ok:
            # Not enough in the new images alone for a pose that passes the checks.
            found = fit is not None and fit.pose is not None and fit.n_centres >= self.params.motion.min_centres
            # An image whose centres the move test measured shows the frame, moved, even
            # when they are too few for a pose of their own (an edge slice): moving, no pose.
            seen = test is not None and test.evidence and test.moved
            self._fit = None
            if not (found or seen):  # (the new images stay: the next ones may complete the view)
                self._state = "lost"
                return self._report(e, "lost", f"{reason}; the frame was not found again "
                                    f"({fit.error if fit is not None else 'no fit'})", test, pose_ok=False)
            return self._report(e, "moving", f"{reason}; the new images do not yet give a pose "
                                f"({fit.error if fit is not None else 'no fit'})", test, pose_ok=False)
        self._fit = fit
        self._prev = None
        state = self._settle_state()
        if also is not None and state == "settled":
            # The move was noticed only now, but began at the image before (the pair test,
            # or two images spoiling the fit): this update is the notice, ``moving`` with
            # ``moved_at`` and the pose of the two images after the move, so that a
            # receiver of states never misses it; the next image that agrees settles it.
            state = "moving"
        return self._report(e, state, reason, test)

    def _lose(self, e: _Entry, test: MoveTest, reason: str) -> TrackUpdate:
        self._window, self._prev, self._fit, self._since_change, self._spoilt = [], None, None, 0, None
        self._state = "lost"
        return self._report(e, "lost", reason, test, pose_ok=False)

    def _settle_state(self) -> str:
        if self._since_change >= self.params.settle_images and self._fit is not None and self._fit.ok:
            return "settled"
        if self._moved_at is not None and self._state in ("moving", "settled"):
            return "moving"
        return "acquiring"

    def _settle_reason(self) -> str:
        n = len(self._window)
        if self._since_change >= self.params.settle_images:
            return f"still: {self._since_change} images agree; the pose rests on {n} image(s)"
        return f"{self._since_change} image(s) at this pose; {self.params.settle_images} settle it"

    def _report(self, e: _Entry, state: str, reason: str, test: MoveTest | None, pose_ok: bool = True,
                keep_state: bool = False):
        if not keep_state:  # (an image that cannot show the frame leaves the track's state as it was)
            self._state = state
        fit = self._fit if pose_ok else None
        has = fit is not None and fit.pose is not None and state != "lost"
        slices = tuple(sorted(w.image.index for w in self._window)) if has else ()
        return TrackUpdate(e.image.index, e.image.time_s, state, fit.pose if has else None,
                           fit.uncertainty if has else None, slices, 0.0, reason, test,
                           self._moved_at if state == "moving" else None,
                           fit.n_centres if has else 0, fit.rms_mm if has else None)


def _thin(uncertainty) -> str:
    """The pose parameters ``uncertainty`` says rest on too little (one slice's
    centres: :attr:`zframe.support.PoseSupport.thin`), named, or "" when none does."""
    support = getattr(uncertainty, "support", None)
    return ", ".join(str(getattr(p, "name", p)) for p in (getattr(support, "thin", None) or ()))


@dataclass(frozen=True, eq=False)
class _Warm:
    """What the early answer made of the window with its image, for the refit: the warm
    start (:func:`stages.warm_start`) or None and why the route is closed, and the split
    test of that start."""

    fit: object
    why: str = ""
    split: object = None


def _same_fit(fit: stages.WindowFit, start) -> bool:
    """The window fit is the warm start's: the same pose, centres and inliers (then the
    split test of one is the other's)."""
    if start is None or fit.pose is None or fit.observations is None or fit.inliers is None:
        return False
    return (np.array_equal(fit.pose.matrix, start.pose.matrix) and np.array_equal(fit.inliers, start.fit.inliers)
            and np.array_equal(fit.observations.centre_lps, start.observations.centre_lps)
            and np.array_equal(fit.observations.slice_index, start.observations.slice_index))


def _joined(window: list, e: _Entry, cap: int) -> list:
    """``window`` with ``e``: an image at the same position replaced, the oldest out beyond ``cap``."""
    pos = e.image.geometry.position_mm
    out = [w for w in window if abs(w.image.geometry.position_mm - pos) > SAME_POSITION_MM] + [e]
    return out[-cap:] if len(out) > cap else out


def _span(images) -> str:
    return ", ".join(str(int(i)) for i in images)


def _with(update: TrackUpdate, **changes) -> TrackUpdate:
    import dataclasses

    return dataclasses.replace(update, **changes)


def _concat(a, b):
    """Two Observations as one (rows of ``a`` then ``b``)."""
    from ..observations import Observations

    def cat(x, y):
        if x is None or y is None:
            return None
        return np.concatenate([x, y])

    return Observations(np.concatenate([a.slice_index, b.slice_index + 1]), np.concatenate([a.tube, b.tube]),
                        np.concatenate([a.centre_lps, b.centre_lps]),
                        np.concatenate([a.plane_point_lps, b.plane_point_lps]),
                        np.concatenate([a.u_dir, b.u_dir]), np.concatenate([a.v_dir, b.v_dir]),
                        cat(a.cov_uv, b.cov_uv), cat(a.candidate, b.candidate))
