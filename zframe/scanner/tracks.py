"""``zframe listen --track``: an update per received instance, one track per series.

Each MR instance the node stores (written and flushed, then acknowledged: :mod:`.scp`)
of a series it localizes (``--series-filter``) is also handed to a
:class:`zframe.Tracker`, and every update the tracker gives is one line of
``OUT/<series>/track.jsonl`` (the schema of ``zframe track --out``:
:meth:`zframe.tracking.TrackUpdate.to_dict`, plus ``source``, ``sop_instance_uid``,
``instance_number`` and ``delivery_ms``, the time from the instance's acknowledgement to
its line) and, with ``--track-igtl HOST:PORT``, a TRANSFORM + state STRING sent by the
same :class:`zframe.tracking.output.PoseStream` as ``zframe track --igtl``. The series'
localization (``result.json``, ``pose.txt``, the pose to ``--igtl``) is unchanged.

Design:

- **One track per series** (SeriesInstanceUID). A series is what the scanner, the node's
  files and the replay share: ``OUT/<series>/track.jsonl`` equals ``zframe track
  OUT/<series>/dicom --replay --out`` of the same instances when they arrived in
  acquisition order (the same states and poses). A real-time sequence pushes its
  instances one at a time into one series, repeated slab positions included (the
  tracker keeps the newest image per position). A repeated scan is a new series and
  starts a new track: it settles after ``TrackParams.settle_images`` images (2) if the
  frame held still, and no pose of it rests on images of another series (minutes old,
  other parameters, a table reset within the same frame of reference). Instances of a
  series in another FrameOfReferenceUID than its first are not tracked (a log line).
- **Arrival order.** Instances are tracked in the order they were stored. ``time_s`` is
  the instance's acquisition time (the replay's rule: AcquisitionDateTime, else
  AcquisitionDate/Time, else ContentDate/Time; :func:`zframe.tracking.replay.acquisition_order`)
  minus that of the series' first instance (the first whose header reads, as in the
  replay). An instance acquired *before* the
  last one tracked (it arrived out of order) is not tracked: the tracker refuses it (a
  log line naming it; it is stored and localized with its series as usual), and three
  such in a row are taken as a clock jump and restart the track (the tracker's
  ``clock_jump_images``). Its replay, which sorts by acquisition time, then differs.
- **The C-STORE never waits for the tracker.** The network thread only appends
  ``(series, file name, time of acknowledgement)`` to a bounded queue (``--track-queue``, default 32 instances;
  the pixels stay on disk, so each entry is a few hundred bytes) and returns its
  status; one worker thread reads each file and runs the tracker. A flood faster than
  the tracker drops the **oldest** waiting instance (a log line and a count each: it is
  stored and localized with its series, only not tracked), so memory and the
  association's time are bounded whatever the sender does. A stream that shows no frame
  says ``lost`` (the tracker's rule): never an old pose as current.
- **Bounded trackers.** At most ``max_series`` (``--track-series``, default 4) series
  are tracked at once (each holds its window, up to 16 images); a new series beyond
  closes the track of the one updated least recently. More instances of a series whose
  track was closed (or was written by an earlier run) start a new track in
  ``track-2.jsonl``, ``track-3.jsonl``, ...: no track file is ever overwritten or
  appended to by another track.
- **One stream.** ``--track-igtl`` carries the updates of the newest tracked series (a
  scan that starts takes the stream over: the robot follows the scan in progress);
  the updates of an older series still arriving are written to its track.jsonl only
  (a log line when it loses the stream).
- **Bad instances.** One the tracker cannot read (geometry, pixels: ``zframe.io``'s
  checks) gets a log line and no update; the track goes on with the next. Instances
  the node refuses (:mod:`.scp`) never reach it.

At stop the waiting instances are tracked within :data:`TRACK_STOP_S` (the rest are
counted in a log line), the track files are flushed to the disk and closed.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from .store import FILE_MODE, OutsideOutputError, confined

__all__ = ["DEFAULT_TRACK_NAME", "TRACK_STOP_S", "SeriesTracks", "TrackConfig", "track_file_name"]

log = logging.getLogger("zframe.scanner")

#: TRANSFORM device name of ``--track-igtl`` (distinct from ``--igtl-name``, the name of
#: a complete series' pose: a receiver must not take a tracking update for it).
DEFAULT_TRACK_NAME = "ZFrameTrack"
#: Seconds a stopping node spends tracking the instances still waiting.
TRACK_STOP_S = 10.0
#: Header tags the worker reads for an instance's time and its frame of reference.
_TIME_TAGS = ["AcquisitionDateTime", "AcquisitionDate", "AcquisitionTime", "ContentDate", "ContentTime",
              "InstanceNumber", "FrameOfReferenceUID", "SOPInstanceUID"]


@dataclass(frozen=True)
class TrackConfig:
    """What ``zframe listen --track`` does (module doc).

    Parameters
    ----------
    queue : int
        Instances waiting for the tracker at most (the oldest is dropped beyond).
    max_series : int
        Series tracked at once (a new one closes the least recently updated track).
    igtl : (host, port), optional
        OpenIGTLink receiver of the updates (TRANSFORM ``frame_to_ras`` + state STRING,
        :class:`zframe.tracking.output.PoseStream`).
    igtl_name : str
        Its TRANSFORM device name.
    igtl_every : bool
        A TRANSFORM for every update with a pose (default: settled poses only; the
        state STRING goes with every update).
    """

    queue: int = 32
    max_series: int = 4
    igtl: tuple[str, int] | None = None
    igtl_name: str = DEFAULT_TRACK_NAME
    igtl_every: bool = False

    def __post_init__(self) -> None:
        from ..igtl import check_device_name

        for name, flag in (("queue", "--track-queue"), ("max_series", "--track-series")):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 10_000):
                raise InputError(f"{flag} must be an integer in 1-10000, got {v!r}")
        check_device_name(self.igtl_name)


def track_file_name(n: int) -> str:
    """The name of a series' ``n``-th track file (1-based).

    >>> track_file_name(1), track_file_name(2)
    ('track.jsonl', 'track-2.jsonl')
    """
    return "track.jsonl" if n == 1 else f"track-{n}.jsonl"


@dataclass(frozen=True)
class _Item:
    """One stored instance waiting for the tracker (its pixels stay on disk)."""

    uid: str
    key: str
    path: Path
    queued_at: float  # time.perf_counter() when it was acknowledged


class _Track:
    """One series' tracker and track file."""

    def __init__(self, uid: str, key: str, tracker, writer, path: Path):
        self.uid, self.key = uid, key
        self.tracker = tracker
        self.writer = writer
        self.path = path
        self.first = None  # the header of the track's first instance (time origin, frame of reference)
        self.frame_of_reference = ""
        self.last_used = 0
        self.updates = 0
        self.states: collections.Counter = collections.Counter()
        self.last_state = ""


class SeriesTracks:
    """The worker of ``listen --track`` (module doc): :meth:`offer` from the C-STORE
    handler (never blocks), one thread runs the trackers.

    Parameters
    ----------
    config : TrackConfig
    root : Path
        The node's output folder (resolved); track files go to ``root/<key>/``.
    tracker_kwargs : dict
        :class:`zframe.Tracker` arguments (frame, centre_method, z_toward, x_toward).
    """

    def __init__(self, config: TrackConfig, root: Path, tracker_kwargs: dict):
        self.config = config
        self.root = Path(root)
        self._tracker_kwargs = dict(tracker_kwargs)
        self._queue: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self._deadline = math.inf
        self._busy = False
        self._tracks: dict[str, _Track] = {}
        self._files: collections.Counter = collections.Counter()  # uid -> track files opened this run
        self._clock = 0
        self._streaming: str | None = None  # the series whose updates go to --track-igtl
        self._stream = None
        self._thread = threading.Thread(target=self._run, name="zframe-tracker", daemon=True)
        #: Counters: instances queued, dropped (queue full), tracked (an update), not tracked
        #: (unreadable, out of order, another frame of reference), updates written.
        self.queued = 0
        self.dropped = 0
        self.tracked = 0
        self.skipped = 0
        self.updates = 0
        self.write_errors = 0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        if self.config.igtl is not None:
            from ..tracking.output import PoseStream

            host, port = self.config.igtl
            self._stream = PoseStream(host, port, self.config.igtl_name, every=self.config.igtl_every)
        self._thread.start()

    def offer(self, uid: str, key: str, path: Path) -> None:
        """A stored, acknowledged instance of series ``uid`` (folder ``key``): queue it for
        the tracker. O(1), never waits for the tracker; beyond ``config.queue`` waiting,
        the oldest is dropped (a log line)."""
        item = _Item(uid, key, Path(path), time.perf_counter())
        dropped = None
        with self._cond:
            if self._closing:
                dropped, n = item, None
            else:
                self._queue.append(item)
                self.queued += 1
                if len(self._queue) > self.config.queue:
                    dropped = self._queue.popleft()
                    self.dropped += 1
                n = self.dropped
                self._cond.notify()
        if dropped is not None and n is not None:
            log.warning("series %s: the tracker is behind: instance %s NOT tracked (the oldest of %d waiting, "
                        "--track-queue %d; %d dropped so far); it is stored and localized with its series",
                        dropped.uid, dropped.path.name, self.config.queue + 1, self.config.queue, n)
        elif dropped is not None:
            log.warning("series %s: instance %s stored while the node stops: not tracked", uid, item.path.name)

    def waiting(self) -> int:
        """Instances queued or being tracked now."""
        with self._cond:
            return len(self._queue) + int(self._busy)

    def close(self, timeout_s: float = TRACK_STOP_S) -> int:
        """Track what is waiting within ``timeout_s``, then close every track file and the
        stream. Returns the instances left untracked."""
        with self._cond:
            self._closing = True
            self._deadline = time.monotonic() + timeout_s
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout_s + 5.0)
        with self._cond:
            left = len(self._queue)
            self._queue.clear()
        if left:
            log.warning("stopping: %d received instance(s) NOT tracked within %g s (they are stored)", left,
                        timeout_s)
        if not self._thread.is_alive():  # (else the worker still holds them: it closes nothing it uses)
            for t in list(self._tracks.values()):
                self._close_track(t, "the node stopped")
            if self._stream is not None:
                self._stream.close()
        sent = (f"; {self._stream.sent} update(s) sent to OpenIGTLink {self._stream.where} ({self._stream.failed} "
                f"failed)") if self._stream is not None else ""
        log.info("tracking stopped: %d instance(s) queued, %d tracked (%d update(s)), %d not tracked (unreadable, out "
                 "of order, another frame of reference), %d dropped (the tracker behind), %d left at stop%s", self.queued,
                 self.tracked, self.updates, self.skipped, self.dropped, left, sent)
        return left

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue or time.monotonic() > self._deadline:
                    return
                item = self._queue.popleft()
                self._busy = True
            try:
                self._track(item)
            except Exception:  # a defect in one instance must not stop the tracks
                log.exception("series %s: unexpected error while tracking instance %s; the track goes on",
                              item.uid, item.path.name)
            finally:
                with self._cond:
                    self._busy = False

    def _track(self, item: _Item) -> None:
        import pydicom

        from ..tracking.replay import acquisition_order, replay_images

        name = f"series {item.uid} instance {item.path.name}"
        try:
            head = pydicom.dcmread(item.path, stop_before_pixels=True, specific_tags=_TIME_TAGS)
        except Exception as exc:  # a file the node stored but that cannot be read back
            self.skipped += 1
            log.warning("%s: NOT tracked (its header cannot be read: %s: %s); the track goes on", name,
                        type(exc).__name__, exc)
            return
        track = self._track_of(item)
        if track is None:
            self.skipped += 1
            return
        for_uid = str(head.get("FrameOfReferenceUID", "") or "").strip()
        if track.first is None:  # the time origin, as the replay's: the first instance whose header reads
            track.first, track.frame_of_reference = head, for_uid
        elif for_uid and track.frame_of_reference and for_uid != track.frame_of_reference:
            self.skipped += 1
            log.warning("%s: NOT tracked: its FrameOfReferenceUID (0020,0052) %s is not the track's %s (positions "
                        "in one mean nothing in another); the track goes on", name, for_uid,
                        track.frame_of_reference)
            return
        warnings: list = []
        try:
            images = list(replay_images(item.path, warnings=warnings))  # (zframe.io's reader and checks)
        except InputError as exc:
            self.skipped += 1
            log.warning("%s: NOT tracked (%s); the track goes on", name, exc)
            return
        except Exception as exc:  # a defect of the reader, not the data: still one line, and the track goes on
            self.skipped += 1
            log.warning("%s: NOT tracked (unexpected %s: %s); the track goes on", name, type(exc).__name__, exc)
            return
        for w in warnings:  # (what the reader assumed: e.g. no slice thickness in a multi-frame file)
            log.warning("%s: %s", name, w)
        order, times, _rule = acquisition_order([track.first, head])
        t0 = None
        if times[0] is not None:  # seconds from the track's first instance (negative: acquired before it)
            t0 = times[1] if order == [0, 1] else -times[1]
        number = head.get("InstanceNumber", None)
        extra = {"sop_instance_uid": str(head.get("SOPInstanceUID", "") or ""),
                 "instance_number": None if number is None else _int_or_none(number)}
        n_updates = 0
        for im in images:
            t = None if (t0 is None or im.time_s is None) else t0 + im.time_s  # (+ a frame's offset in its file)
            try:
                up = track.tracker.update(im.pixels, im.geometry, t)
            except InputError as exc:
                self.skipped += 1
                log.warning("%s: NOT tracked (%s); it is stored and localized with its series", im.source, exc)
                continue
            self._emit(track, up, dict(extra, source=im.source), item.queued_at)
            n_updates += 1
        if not self._backlog():
            track.tracker.refit()  # (a deferred refit, if the tracker was built for one: in the idle time)
        self.tracked += n_updates > 0

    def _backlog(self) -> bool:
        with self._cond:
            return bool(self._queue)

    def _emit(self, track: _Track, up, extra: dict, queued_at: float) -> None:
        if self._stream is not None and track.uid == self._streaming:
            try:
                self._stream.send(up)  # (first: the receiver is waiting; a failure is logged and counted)
            except Exception as exc:  # a defect of the stream must not cost the track its line
                log.error("series %s: update %d NOT sent to OpenIGTLink %s (unexpected %s: %s)", track.uid,
                          up.index, self._stream.where, type(exc).__name__, exc)
        extra["delivery_ms"] = round(1e3 * (time.perf_counter() - queued_at), 3)
        try:
            track.writer.write(up, extra)
        except (OSError, ValueError) as exc:
            self.write_errors += 1
            log.error("series %s: update %d NOT written to %s (%s)", track.uid, up.index, track.path,
                      getattr(exc, "strerror", None) or exc)
        track.updates += 1
        self.updates += 1
        track.states[up.state] += 1
        change = up.state != track.last_state
        track.last_state = up.state
        t = up.frame_to_lps.translation if up.frame_to_lps is not None else None
        log.info("series %s track: image %d %s%s (%.1f ms to track, %.1f ms from acknowledgement)%s", track.uid,
                 up.index, up.state, "" if t is None else f" at ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) mm LPS",
                 up.latency_ms, extra["delivery_ms"], f": {up.reason}" if change and up.reason else "")

    def _track_of(self, item: _Item) -> _Track | None:
        """The open track of ``item``'s series, or a new one (its file created, the least
        recently updated track closed beyond ``max_series``); None when no file can be
        made (logged)."""
        self._clock += 1
        track = self._tracks.get(item.uid)
        if track is None:
            while len(self._tracks) >= self.config.max_series:
                old = min(self._tracks.values(), key=lambda t: t.last_used)
                self._close_track(old, f"{self.config.max_series} newer series are tracked (--track-series); "
                                       f"more instances of it start a new track file")
            track = self._open_track(item)
            if track is None:
                return None
            self._tracks[item.uid] = track
            if self._stream is not None and self._streaming != item.uid:
                if self._streaming in self._tracks:
                    log.info("series %s: its track updates no longer go to OpenIGTLink %s (series %s started)",
                             self._streaming, self._stream.where, item.uid)
                self._streaming = item.uid
        track.last_used = self._clock
        return track

    def _open_track(self, item: _Item) -> _Track | None:
        from ..tracking import Tracker
        from ..tracking.output import JsonlWriter

        try:
            path = None
            n = self._files[item.uid]
            while path is None:  # the first name no earlier track (this run's or an earlier run's) holds
                n += 1
                candidate = confined(self.root, item.key, track_file_name(n))
                try:
                    fd = os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0),
                                 FILE_MODE)
                except FileExistsError:
                    continue
                os.close(fd)
                path = candidate
            self._files[item.uid] = n
            writer = JsonlWriter(path, force=True)  # (the empty file just made for this track)
        except (OSError, OutsideOutputError, InputError) as exc:
            self.write_errors += 1
            log.error("series %s: NOT tracked: no track file can be made in %s (%s)", item.uid,
                      self.root / item.key, getattr(exc, "strerror", None) or exc)
            return None
        tracker = Tracker(**self._tracker_kwargs)
        earlier = f" ({n - 1} earlier track file(s) of this series kept)" if n > 1 else ""
        log.info("series %s: tracking each instance into %s%s%s", item.uid, path, earlier,
                 f"; updates to OpenIGTLink {self._stream.where} as {self.config.igtl_name}"
                 if self._stream is not None else "")
        return _Track(item.uid, item.key, tracker, writer, path)

    def _close_track(self, track: _Track, why: str) -> None:
        self._tracks.pop(track.uid, None)
        try:
            track.writer.close()
        except OSError as exc:
            self.write_errors += 1
            log.error("series %s: %s not closed cleanly (%s)", track.uid, track.path, exc.strerror or exc)
        counts = ", ".join(f"{track.states[s]} {s}" for s in ("acquiring", "settled", "moving", "lost")
                           if track.states[s])
        log.info("series %s: track closed (%s): %d update(s)%s in %s", track.uid, why, track.updates,
                 f" ({counts})" if counts else "", track.path)
        if self._streaming == track.uid:
            self._streaming = None


def _int_or_none(value):
    try:
        return int(value)
    except (TypeError, ValueError):
        return None
