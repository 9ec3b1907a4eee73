"""From stored instances to a pose at the robot: when is a series complete, and what is
done with it then.

- :class:`NodeConfig`: what the node localizes and where it sends the pose (validated
  when made, so a bad argument fails before the node starts).
- :class:`SeriesTracker`: thread-safe bookkeeping of the series that arrive, and the
  network's evidence about their completeness. DICOM has no end-of-series message, so
  a series is *due* when nothing of it changed for ``idle_s`` seconds and no open
  association is still sending it (its last instance stored on that association was
  one of this series); it is then *complete* unless something says otherwise:
  an association that carried it ended without an orderly release (A-ABORT, the
  connection lost, a timeout), an instance of it was refused (disk full, undecodable),
  an instance the node could not attribute to a series was refused on an association
  that carried it, a file of it vanished or cannot be read (``watch``), or its own
  headers (:mod:`.completeness`: declared counts, gaps in a regular stack). Network
  evidence is cleared when the missing instance is stored after all, or when a later
  association carrying the series ends in an orderly release.
- :class:`Localizer`: one worker thread that localizes due series off the network
  thread and writes, per series, in ``OUT/<series>/``:

  - ``result.json``: the ``zframe localize --json`` document
    (``zframe.report.result_json``) plus ``complete``, ``incomplete_reasons``,
    ``revision`` and ``instances``; an incomplete series has status ``incomplete``,
    no accepted pose (``frame_to_lps``/``frame_to_ras`` null, the partial pose, if
    any, under ``rejected_frame_to_lps``) and is never sent;
  - ``pose.txt``: the 4x4 frame -> LPS matrix (``zframe.report.pose_text``), only for a
    complete series whose pose passed its checks, written before ``result.json``;
  - ``report.html``: the QA report (``zframe.qa.html_report``) of a complete series,
    drawn by a second thread behind the poses;
  - ``registration.dcm``: the pose as a DICOM Spatial Registration, for a complete
    series with an ok pose only (:mod:`.archive`, which C-STOREs it to ``--store-to``).

  Every localization of a series after its first is a new **revision** (the series
  changed: more instances, evidence cleared): ``result.json`` says ``"revision": n``,
  the log says ``series UID revision n``, and the files of revision n-1 move to
  ``OUT/<series>/revisions/<n-1>/`` first. Each complete revision's pose is sent once.

  :meth:`Localizer.on_complete` is the one place a complete, localized series is
  handed on (OpenIGTLink); its files are written by then. ``registration.dcm`` follows
  (:meth:`~.archive.RegistrationPublisher.publish` is told whether the revision is
  complete, and removes a stale one otherwise).

Nothing here raises into the network thread: every failure is one log line (logger
``zframe.scanner``, text from the network escaped by :mod:`.logtext`) and, for a pose
that could not be delivered, a count that the node turns into its exit code.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..choices import CENTRE_METHODS, DIRECTIONS, SOLVE_METHODS
from ..errors import InputError
from ..igtl import DEFAULT_NAME, IgtlAckError, IgtlError, IgtlLink, ack_name, check_device_name
from . import completeness
from .archive import RegistrationConfig, RegistrationPublisher
from .logtext import install as _install_escaping
from .store import OutsideOutputError, confined, write_atomic
from .tracks import TrackConfig

__all__ = [
    "DEFAULT_IDLE_S",
    "IGTL_RETRY_DELAYS_S",
    "MAX_QUEUED_REPORTS",
    "OUT_MARKER",
    "REVISIONS_DIR",
    "STOP_TIMEOUT_S",
    "Localizer",
    "Node",
    "NodeConfig",
    "SeriesJob",
    "SeriesOutcome",
    "SeriesTracker",
    "failed_localization",
    "prepare_out_dir",
]

log = _install_escaping(logging.getLogger("zframe.scanner"))

#: Seconds without a new instance after which a series is complete (the issue's default;
#: scanners push a series' instances within well under a second of each other).
DEFAULT_IDLE_S = 5.0
#: Waits (s) before the 2nd, 3rd, ... OpenIGTLink delivery attempt of one pose when the
#: receiver cannot be reached (it may be restarting); 3.5 s in all, then it is an error.
IGTL_RETRY_DELAYS_S = (0.5, 1.0, 2.0)
#: Seconds a stopping node gives its pending localizations before it exits anyway
#: (the instances stay stored; the next start localizes them).
STOP_TIMEOUT_S = 30.0
#: Folder (inside ``OUT/<series>/``) where earlier revisions' files are kept.
REVISIONS_DIR = "revisions"
_RESULT_FILES = ("result.json", "pose.txt", "report.html", "registration.dcm")

_METHODS, _CENTRES, _DIRECTIONS = SOLVE_METHODS, CENTRE_METHODS, DIRECTIONS


@dataclass(frozen=True)
class NodeConfig:
    """What a node (``zframe listen`` / ``zframe watch``) does with a complete series.

    Parameters
    ----------
    out_dir : Path
        Output folder; everything the node writes is inside it.
    idle_s : float
        Seconds without a change after which a series is complete.
    frame, method, centre_method, z_toward
        Passed to :func:`zframe.localization.localize` (``frame``: model name or file).
    series_filter : str, optional
        Regular expression; only series whose SeriesDescription it matches
        (``re.search``) are localized.
    igtl : (host, port), optional
        OpenIGTLink receiver of the ``frame_to_ras`` pose (mm, frame -> patient RAS).
    igtl_name : str
        Device name of the TRANSFORM message.
    igtl_ack_s : float, optional
        Wait this long (s) for the receiver's echo ``ACK_<igtl_name>`` of each pose and
        check it equals what was sent (:data:`zframe.igtl.ACK_TOLERANCE`).
    stop_timeout_s : float
        Bound (s) on the pending localizations finished when the node stops.
    report : bool
        Draw ``report.html`` for each series (about 1-2 s of CPU each, on its own
        thread, behind the poses).
    registration : RegistrationConfig, optional
        ``registration.dcm`` (the pose as a DICOM Spatial Registration) for each complete
        series with an ok pose, and the archive it is C-STOREd to
        (:mod:`zframe.scanner.archive`); None: the default (written, not sent).
    track : TrackConfig, optional
        ``zframe listen --track`` (the DICOM node only): each stored instance of a wanted series also goes to a
        :class:`zframe.Tracker` (one per series), each update to ``OUT/<series>/track.jsonl``
        (:mod:`zframe.scanner.tracks`); None: no tracking.

    Raises
    ------
    InputError
        A value the node could not work with (unknown frame, bad regular expression,
        device name too long, non-positive time), so it fails before it starts.
    """

    out_dir: Path
    idle_s: float = DEFAULT_IDLE_S
    frame: str = "z001"
    method: str = "multi-slice"
    centre_method: str = "flip"
    z_toward: str = "S"
    x_toward: str | None = None
    series_filter: str | None = None
    igtl: tuple[str, int] | None = None
    igtl_name: str = DEFAULT_NAME
    igtl_ack_s: float | None = None
    stop_timeout_s: float = STOP_TIMEOUT_S
    report: bool = True
    registration: RegistrationConfig | None = None
    track: TrackConfig | None = None
    _pattern: re.Pattern | None = field(default=None, init=False, repr=False, compare=False)
    _frame_model: object = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        from ..geometry import load_frame

        object.__setattr__(self, "out_dir", Path(self.out_dir))
        for name in ("idle_s", "stop_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError(f"--{name.replace('_', '-')} must be a positive number of seconds, got {value!r}")
        if self.igtl_ack_s is not None and not (math.isfinite(self.igtl_ack_s) and self.igtl_ack_s > 0):
            raise InputError(f"--igtl-ack timeout must be a positive number of seconds, got {self.igtl_ack_s!r}")
        if self.method not in _METHODS:
            raise InputError(f"--method must be one of {', '.join(_METHODS)}, got {self.method!r}")
        if self.centre_method not in _CENTRES:
            raise InputError(f"--centre must be one of {', '.join(_CENTRES)}, got {self.centre_method!r}")
        if not (isinstance(self.z_toward, str) and len(self.z_toward.strip()) == 1
                and self.z_toward.strip().upper() in _DIRECTIONS):
            raise InputError(f"--z-toward must be one of {', '.join(_DIRECTIONS)} (patient directions), "
                             f"got {self.z_toward!r}")
        if self.x_toward is not None and not (isinstance(self.x_toward, str) and len(self.x_toward.strip()) == 1
                                              and self.x_toward.strip().upper() in _DIRECTIONS):
            raise InputError(f"--x-toward must be one of {', '.join(_DIRECTIONS)} (patient directions), "
                             f"got {self.x_toward!r}")
        if self.series_filter is not None:
            try:
                object.__setattr__(self, "_pattern", re.compile(self.series_filter))
            except re.error as exc:
                raise InputError(f"--series-filter {self.series_filter!r} is not a regular expression ({exc})") from None
        check_device_name(self.igtl_name)
        if self.igtl_ack_s is not None:
            ack_name(self.igtl_name)
        try:
            object.__setattr__(self, "_frame_model", load_frame(self.frame))
        except (InputError, ValueError, TypeError) as exc:
            raise InputError(f"--frame {self.frame!r}: {exc}") from None

    def wants(self, description: str) -> bool:
        """True when a series with this SeriesDescription is to be localized."""
        return self._pattern is None or self._pattern.search(description or "") is not None

    def tracker_kwargs(self) -> dict:
        """Keyword arguments for :class:`zframe.Tracker` (``--track``): the frame and hints
        ``localize`` gets."""
        kwargs = self.localize_kwargs()
        return {k: kwargs[k] for k in ("frame", "centre_method", "z_toward", "x_toward") if k in kwargs}

    def localize_kwargs(self) -> dict:
        """Keyword arguments for :func:`zframe.localization.localize`."""
        kwargs = {"frame": self._frame_model, "method": self.method, "centre_method": self.centre_method,
                  "z_toward": self.z_toward.strip().upper()}
        if self.x_toward is not None:
            kwargs["x_toward"] = self.x_toward.strip().upper()
        return kwargs


@dataclass(frozen=True)
class SeriesJob:
    """One localization of one series (one revision), as handed to the :class:`Localizer`.

    ``last_change`` is on the :func:`time.monotonic` clock; ``send`` says whether the
    pose may go to the robot (not for a series found in the output folder at start);
    ``problems`` are the network's reasons why the series is incomplete (the headers
    are checked again by the worker); ``files`` are the instances the node stored or saw.
    """

    uid: str
    key: str
    source: Path
    description: str
    n_instances: int
    generation: int
    last_change: float
    send: bool
    complete: bool = True
    reason_not_sent: str = ""
    files: tuple[Path, ...] = ()
    problems: tuple[str, ...] = ()
    revision: int = 1


@dataclass(frozen=True)
class SeriesOutcome:
    """What became of one :class:`SeriesJob`."""

    uid: str
    key: str
    ok: bool
    error: str | None
    latency_s: float
    sent: bool | None  # None: no delivery was asked for this pose
    files: tuple[Path, ...]
    complete: bool = True
    revision: int = 1
    reasons: tuple[str, ...] = ()


@dataclass
class _State:
    uid: str
    key: str
    source: Path
    description: str
    wanted: bool
    files: dict = field(default_factory=dict)  # file name (listen) or path (watch) -> Path
    last_change: float = 0.0
    generation: int = 0
    done_generation: int = 0
    queued: bool = False
    queued_generation: int = 0
    send: bool = True
    not_sent_reason: str = ""
    holds: set = field(default_factory=set)  # associations whose current series this is
    problems: dict = field(default_factory=dict)  # (kind, ident) -> reason
    revision: int = 0  # revisions handed to the worker so far


class SeriesTracker:
    """Which series have arrived, which are due, and what says they are incomplete
    (thread-safe; see the module doc for the rules).

    Parameters
    ----------
    idle_s : float
        Seconds without a change after which a series is due.
    clock : callable
        Monotonic clock (seconds); replaceable in tests.
    """

    def __init__(self, idle_s: float, clock=time.monotonic):
        self.idle_s = float(idle_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._series: dict[str, _State] = {}
        self._carried: dict[object, set] = {}  # association -> series it carried
        self._tainted: dict[object, str] = {}  # association -> why every series it carries is incomplete

    # ------------------------------------------------------------------ changes
    def _state(self, uid, key, source, description, wanted, live=True, not_sent_reason="") -> tuple[_State, bool]:
        s = self._series.get(uid)
        if s is None:
            s = self._series[uid] = _State(uid, key, Path(source), description, wanted, send=live,
                                           not_sent_reason="" if live else not_sent_reason)
            return s, True
        s.source, s.description, s.wanted = Path(source), description, wanted
        if live and not s.send:
            s.send, s.not_sent_reason = True, ""
        return s, False

    @staticmethod
    def _handed(s: _State) -> int:
        return max(s.done_generation, s.queued_generation if s.queued else 0)

    def _bump(self, s: _State, now: float) -> str:
        handed = self._handed(s)
        state = "reopened" if handed and s.generation == handed else ""
        s.generation += 1
        s.last_change = now
        return state

    def _carry(self, s: _State, via) -> None:
        if via is None:
            return
        for other in self._series.values():  # the association moved on to this series
            other.holds.discard(via)
        s.holds.add(via)
        self._carried.setdefault(via, set()).add(s.uid)
        if via in self._tainted:
            s.problems[("unattributed", via)] = self._tainted[via]

    def touch(self, uid: str, *, key: str, source: Path, description: str, wanted: bool,
              file: tuple[str, Path] | None = None, files=None, live: bool = True,
              not_sent_reason: str = "", via=None) -> str:
        """Record a change of series ``uid``: ``file`` ``(name, path)`` stored (``listen``),
        or ``files`` (``{id: path}``) now making up the series (``watch``); ``via`` the
        association that sent it (it now *holds* the series).

        ``live`` is false for data found at start-up (their pose is not sent unless new
        data of the series arrive while the node runs). Returns ``"new"`` for a new
        series, ``"reopened"`` for the first change of a series already localized (or
        being localized), else ``""``.
        """
        now = self._clock()
        with self._lock:
            s, new = self._state(uid, key, source, description, wanted, live, not_sent_reason)
            if file is not None:
                ident, path = file
                s.files[ident] = Path(path)
                s.problems.pop(("refused", ident), None)
            if files is not None:
                s.files = {str(i): Path(p) for i, p in dict(files).items()}
                for k in [k for k in s.problems if k[0] == "vanished" and k[1] in s.files]:
                    del s.problems[k]
            self._carry(s, via)
            state = self._bump(s, now)
            return "new" if new else state

    def carry(self, uid: str, via) -> None:
        """Association ``via`` sent an instance of ``uid`` that was already stored, the
        same: it holds the series (nothing changed)."""
        with self._lock:
            s = self._series.get(uid)
            if s is not None:
                self._carry(s, via)

    def hold(self, uid: str) -> None:
        """Delay the completion of ``uid`` (something that may belong to it is still being
        written) without recording a change: a series already handed to the worker
        is not localized again for it."""
        now = self._clock()
        with self._lock:
            s = self._series.get(uid)
            if s is not None and s.generation > self._handed(s):
                s.last_change = now

    def problem(self, uid: str, kind: str, ident, reason: str, *, change: bool = False, key: str | None = None,
                source: Path | None = None, description: str = "", wanted: bool = True, via=None) -> None:
        """Record why ``uid`` is incomplete. ``change``: something was sent for the series
        (a refused instance): it is due again (a new revision) even if it was localized.
        With ``key``/``source`` an unknown series is recorded (its first instance was
        refused)."""
        now = self._clock()
        with self._lock:
            s = self._series.get(uid)
            if s is None:
                if key is None:
                    return
                s, _ = self._state(uid, key, source, description, wanted)
            s.problems[(kind, ident)] = reason
            self._carry(s, via)
            if change:
                self._bump(s, now)

    def resolve(self, uid: str, kind: str, ident) -> None:
        with self._lock:
            s = self._series.get(uid)
            if s is not None and s.problems.pop((kind, ident), None) is not None:
                self._bump(s, self._clock())

    def resolve_all(self, kind: str, ident) -> None:
        """Clear one kind of evidence from every series (a file readable again)."""
        now = self._clock()
        with self._lock:
            for s in self._series.values():
                if s.problems.pop((kind, ident), None) is not None:
                    self._bump(s, now)

    def unattributed(self, via, reason: str) -> list[str]:
        """An instance whose series is unknown was refused on association ``via``: every
        series it carried, and every series it carries later, is incomplete. Returns
        the series marked so far."""
        with self._lock:
            self._tainted[via] = reason
            uids = sorted(self._carried.get(via, ()))
            for uid in uids:
                s = self._series.get(uid)
                if s is not None:
                    s.problems[("unattributed", via)] = reason
            return uids

    def association_ended(self, via, clean: bool, reason: str = "") -> tuple[list[str], list[str]]:
        """Association ``via`` ended: an orderly release (``clean``) clears, for every
        series it carried, the evidence other associations left (they are due again);
        any other end makes the series it was sending incomplete (``reason``).
        Returns (series made incomplete, series cleared)."""
        now = self._clock()
        tainted, cleared = [], []
        with self._lock:
            carried = self._carried.pop(via, set())
            taint = self._tainted.pop(via, None)
            for s in self._series.values():
                if via in s.holds:
                    s.holds.discard(via)
                    if not clean:
                        s.problems[("association", via)] = reason
                        tainted.append(s.uid)
            if clean and taint is None:
                for uid in sorted(carried):
                    s = self._series.get(uid)
                    if s is None:
                        continue
                    gone = [k for k in s.problems if k[0] in ("association", "unattributed") and k[1] != via]
                    for k in gone:
                        del s.problems[k]
                    if gone:
                        self._bump(s, now)
                        cleared.append(uid)
        return tainted, cleared

    def set_revision(self, uid: str, revision: int) -> None:
        """Revisions of ``uid`` made before this start (from its ``result.json``)."""
        with self._lock:
            s = self._series.get(uid)
            if s is not None:
                s.revision = max(s.revision, int(revision))

    def mark_done(self, uid: str) -> None:
        """Treat everything recorded so far for ``uid`` as localized (an up-to-date result
        from an earlier run)."""
        with self._lock:
            s = self._series.get(uid)
            if s is not None:
                s.done_generation = s.generation

    # ------------------------------------------------------------------ hand-out
    def _job(self, s: _State, complete: bool = True) -> SeriesJob:
        send = s.send and complete
        reason = s.not_sent_reason if not s.send else ("" if complete else "it was still arriving when the node stopped")
        problems = tuple(dict.fromkeys(s.problems.values()))
        if not complete:
            problems += ("it was still arriving when the node stopped",)
        s.revision += 1
        return SeriesJob(s.uid, s.key, s.source, s.description, len(s.files), s.generation, s.last_change, send,
                         complete, reason, tuple(s.files.values()), problems, s.revision)

    def due(self) -> list[SeriesJob]:
        """Series due since their last localization, oldest first (marked queued): idle
        for ``idle_s``, held by no open association, with at least one instance."""
        now = self._clock()
        jobs = []
        with self._lock:
            for s in self._series.values():
                if (s.wanted and not s.queued and s.generation > s.done_generation and s.files and not s.holds
                        and now - s.last_change >= self.idle_s):
                    s.queued, s.queued_generation = True, s.generation
                    jobs.append(self._job(s))
        return sorted(jobs, key=lambda j: j.last_change)

    def pending(self) -> list[SeriesJob]:
        """At stop: every wanted series not yet localized in its latest state, due or not
        (one not due is incomplete: never sent), oldest first (marked queued)."""
        now = self._clock()
        jobs = []
        with self._lock:
            for s in self._series.values():
                if s.wanted and not s.queued and s.generation > s.done_generation and s.files:
                    s.queued, s.queued_generation = True, s.generation
                    jobs.append(self._job(s, complete=now - s.last_change >= self.idle_s and not s.holds))
        return sorted(jobs, key=lambda j: j.last_change)

    def done(self, job: SeriesJob) -> None:
        """The localization of ``job`` has finished (whatever its outcome)."""
        with self._lock:
            s = self._series.get(job.uid)
            if s is not None:
                s.done_generation = max(s.done_generation, job.generation)
                s.queued = False

    def waiting(self) -> int:
        """Number of wanted series whose latest state is not localized yet."""
        with self._lock:
            return sum(1 for s in self._series.values()
                       if s.wanted and s.files and s.generation > s.done_generation)

    def holders(self) -> set:
        """Associations currently holding a series."""
        with self._lock:
            return {via for s in self._series.values() for via in s.holds}

    def __len__(self) -> int:
        with self._lock:
            return len(self._series)

    def __contains__(self, uid: str) -> bool:
        with self._lock:
            return uid in self._series


def failed_localization(error: str, config: NodeConfig):
    """A failed :class:`~zframe.localization.Localization` for a series that could not even
    be loaded, so that its ``result.json`` has the ``--json`` schema like any other
    (:meth:`~zframe.localization.Localization.failed`)."""
    from ..localization import Localization

    kwargs = config.localize_kwargs()
    return Localization.failed(kwargs.pop("frame"), error, **kwargs)


_STOP = object()
_REPORT_YIELD_S = 0.05  # the report thread's check for a localization waiting (s)
#: Most QA reports waiting to be drawn with their localization kept in memory (about
#: 60 kB each). Beyond, the oldest waiting one keeps only its series' name and is drawn
#: from a new localization of the stored instances (deterministic; checked against its
#: result.json): no report is dropped, and memory stays bounded whatever the backlog.
MAX_QUEUED_REPORTS = 128


@dataclass
class _Report:
    job: SeriesJob
    what: str
    folder: Path
    loc: object | None  # None: localize again when drawing (a deferred report)
    digest: bytes | None


class _ReportQueue:
    """Reports waiting to be drawn, oldest first; :meth:`put` never drops one (beyond
    :data:`MAX_QUEUED_REPORTS` the oldest kept localization is let go)."""

    def __init__(self):
        self._items: collections.deque = collections.deque()
        self._cond = threading.Condition()

    def put(self, item: _Report) -> None:
        with self._cond:
            self._items.append(item)
            held = [r for r in self._items if r.loc is not None]
            for r in held[:max(0, len(held) - MAX_QUEUED_REPORTS)]:
                r.loc, r.digest = None, None
                log.info("%s: report.html deferred (%d QA reports are waiting): it will be drawn from the stored "
                         "instances localized again", r.what, len(self._items))
            self._cond.notify_all()

    def get(self, timeout: float | None = None):
        with self._cond:
            if not self._cond.wait_for(lambda: self._items, timeout):
                return None
            return self._items.popleft()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def drain(self) -> list[_Report]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items


class Localizer:
    """The worker thread: localizes each submitted :class:`SeriesJob`, writes its results
    and hands a complete series on (:meth:`on_complete`). One thread, so series are
    handled in arrival order and the network threads never wait for a localization.
    A second thread draws the QA reports, behind the poses.

    Parameters
    ----------
    config : NodeConfig
    on_done : callable, optional
        Called with each job when it has been handled (``SeriesTracker.done``).
    """

    def __init__(self, config: NodeConfig, on_done=None):
        self.config = config
        self._root = config.out_dir.resolve()
        self._on_done = on_done
        self._queue: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="zframe-localizer", daemon=True)
        self._reports = _ReportQueue()
        self._report_thread = threading.Thread(target=self._run_reports, name="zframe-reports", daemon=True)
        self._reports_stop = threading.Event()  # no more reports will be queued: finish and return
        self._reports_hurry = threading.Event()  # stop after the report being drawn
        self._report_busy = False
        self._link = IgtlLink(*config.igtl) if config.igtl else None
        self._lock = threading.Lock()
        self._current: SeriesJob | None = None
        self.outcomes: list[SeriesOutcome] = []
        self.registrations = RegistrationPublisher(config.registration)
        self.delivery_errors = 0
        self.write_errors = 0
        self.reports_written = 0
        self.reports_left = 0

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        self._thread.start()
        self._report_thread.start()
        self.registrations.start()

    def submit(self, job: SeriesJob) -> None:
        self._queue.put(job)

    def hurry(self) -> None:
        """Stop drawing QA reports after the current one (a second stop signal): those
        left are drawn by the next start."""
        self._reports_hurry.set()

    def close(self, timeout_s: float) -> list[SeriesJob]:
        """Finish the queued jobs within ``timeout_s`` (the poses first), then every
        waiting QA report (until :meth:`hurry`); return the jobs left unlocalized."""
        end = time.monotonic() + timeout_s
        self._queue.put(_STOP)
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self.registrations.close(max(0.0, end - time.monotonic()))
        left = []
        if self._thread.is_alive():
            with self._lock:
                if self._current is not None:
                    left.append(self._current)
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is not _STOP:
                    left.append(item)
        if self._thread.is_alive():  # a localization outlived the stop timeout: the reports wait for the next start
            self._reports_hurry.set()
        waiting = len(self._reports) + int(self._report_busy)
        if waiting and self._report_thread.is_alive() and not self._reports_hurry.is_set():
            log.info("stopping: the poses are done; drawing the %d QA report(s) still waiting (a second "
                     "SIGTERM/SIGINT leaves them to the next start)", waiting)
        self._reports_stop.set()
        while self._report_thread.is_alive():
            self._report_thread.join(0.2)
        rest = self._reports.drain()
        self.reports_left = len(rest)
        if rest:
            log.warning("stopping: %d QA report(s) not drawn yet (their result.json is written): the next start "
                        "draws them", len(rest))
        if self._link is not None:
            self._link.close()
        return left

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is _STOP:
                return
            with self._lock:
                self._current = job
            try:
                outcome = self.process(job)
                with self._lock:
                    self.outcomes.append(outcome)
            except Exception:  # never let one series stop the node
                log.exception("series %s: unexpected error while localizing; the node carries on", job.uid)
            finally:
                with self._lock:
                    self._current = None
                if self._on_done is not None:
                    self._on_done(job)

    # ------------------------------------------------------------------ one series
    @staticmethod
    def describe(job: SeriesJob) -> str:
        """``series UID ('description') [revision n]`` for log lines."""
        return (f"series {job.uid}" + (f" ({job.description!r})" if job.description else "")
                + (f" revision {job.revision}" if job.revision > 1 else ""))

    def process(self, job: SeriesJob) -> SeriesOutcome:
        """Check, localize one series and write and hand on its results (see the module doc)."""
        from .. import io, report
        from ..localization import localize

        cfg = self.config
        what = self.describe(job)
        reasons = list(job.problems)
        found, _headers = completeness.assess(job.files)
        reasons += found
        volume, loc, error = None, None, None
        try:
            volume = io.load(job.source, series=job.uid)
            loc = localize(volume, **cfg.localize_kwargs())
        except InputError as exc:
            error = f"{job.source}: {exc}"
        except Exception as exc:  # a defect, not the data: still a result, never a crash
            log.debug("localize raised", exc_info=True)
            error = f"unexpected {type(exc).__name__} while localizing: {exc}"
        if volume is not None:
            reasons += [w for w in volume.warnings if w.startswith("skipped unreadable")]
        reasons = list(dict.fromkeys(reasons))
        complete = not reasons
        ok = loc is not None and loc.ok

        written: list[Path] = []
        try:
            folder = confined(self._root, job.key)
            folder.mkdir(exist_ok=True)
            self._archive(folder, job)
            pose_path, result_path = folder / "pose.txt", folder / "result.json"
            if ok and complete:
                written.append(write_atomic(pose_path, report.pose_text(loc, str(job.source))))
            elif pose_path.exists():
                pose_path.unlink()  # a pose from an earlier state of this series no longer holds
            text = self._result_text(job, loc, error, reasons)
            written.append(write_atomic(result_path, text))
        except (OSError, OutsideOutputError) as exc:
            with self._lock:
                self.write_errors += 1
            log.error("%s: results NOT written (%s); the instances stay stored in %s",
                      what, getattr(exc, "strerror", None) or exc, job.source)
            folder = None
        latency = time.monotonic() - job.last_change
        if not complete:
            partial = ("its instances gave a pose, which is not used" if ok else
                       f"localizing what is there failed too: {loc.verdict.describe('cli') if loc is not None else error}")
            log.warning("%s: INCOMPLETE (%d instance(s)): %s; NOT sent (%s)", what, job.n_instances,
                        "; ".join(reasons), partial)
        elif ok:
            n_in = sum(1 for f in loc.fiducials if f.inlier)
            log.info("%s: frame %s localized from %d instance(s): %d centres on slices %s, residual RMS "
                     "%.3f mm; pose ready %.2f s after its last instance", what, loc.frame, job.n_instances,
                     n_in, report.slice_ranges(loc.slices_used) or "none", loc.residual_rms_mm, latency)
        else:
            log.warning("%s: FAILED (%d instance(s)): %s", what, job.n_instances,
                        loc.verdict.describe("cli") if loc is not None else error)

        sent = None
        if ok and complete and folder is not None:
            sent = self.on_complete(job, what, loc, folder)
        elif self._link is not None and folder is not None:
            log.info("%s: nothing sent to OpenIGTLink (%s)", what, "incomplete series" if not complete
                     else "no valid pose")
        if folder is not None:  # after the pose went to the robot; the C-STORE runs on its own thread
            written.extend(self.registrations.publish(folder, dataclasses.replace(job, complete=complete), volume,
                                                      loc, what))

        if loc is not None and complete and folder is not None and cfg.report:
            # The QA report (~1 s of drawing) must not hold back the next series' pose: it
            # is drawn by its own thread, from the series reloaded, and only if the voxels
            # are still those localized.
            self._reports.put(_Report(job, what, folder, loc, volume.digest()))
        return SeriesOutcome(job.uid, job.key, ok, loc.error if loc is not None else error, latency, sent,
                             tuple(written), complete, job.revision, tuple(reasons))

    def on_complete(self, job: SeriesJob, what: str, loc, folder: Path) -> bool | None:
        """The one place a complete series with an accepted pose is handed on; its
        ``result.json`` and ``pose.txt`` are written. Returns whether the pose was
        delivered (None: no delivery configured)."""
        if self._link is None:
            return None
        if not job.send:
            log.warning("%s: pose NOT sent to OpenIGTLink: %s (push the series again, or use "
                        "zframe localize --igtl)", what, job.reason_not_sent)
            return False
        return self._deliver(what, loc)

    def _result_text(self, job: SeriesJob, loc, error: str | None, reasons: list[str]) -> str:
        from .. import report

        source = str(job.source)
        try:
            d = report.result_dict(loc if loc is not None else failed_localization(error, self.config), source,
                                   style="cli")
        except Exception:  # the result types changed shape: still say, in JSON, what happened
            log.exception("cannot build the full result; writing status and error only")
            d = {"status": "failed", "error": error, "input": source}
        d["complete"] = not reasons
        d["incomplete_reasons"] = list(reasons)
        d["revision"] = job.revision
        d["instances"] = job.n_instances
        if reasons:
            d["localization_status"], d["localization_error"] = d.get("status"), d.get("error")
            if d.get("frame_to_lps") is not None:
                d["rejected_frame_to_lps"] = d["frame_to_lps"]
            d["status"] = "incomplete"
            d["error"] = ("incomplete series, not sent to the robot: " + "; ".join(reasons)
                          + " (send the whole series again)")
            for k in ("frame_to_lps", "frame_to_ras", "rotation_deg"):
                if k in d:
                    d[k] = None
        return json.dumps(d, indent=2) + "\n"

    def _archive(self, folder: Path, job: SeriesJob) -> None:
        """Keep the files of the revision before ``job`` in ``revisions/<n>/`` (hard links,
        so ``result.json`` stays in place until the new one replaces it; a stale
        ``report.html`` is removed: the new revision draws its own)."""
        present = [folder / n for n in _RESULT_FILES if (folder / n).is_file()]
        if not present or job.revision <= 1:
            return
        n = job.revision - 1
        try:
            n = int(json.loads((folder / "result.json").read_text()).get("revision", n))
        except (OSError, ValueError, AttributeError, TypeError):
            pass
        dest = folder / REVISIONS_DIR / str(n)
        k = 1
        while dest.exists():
            k += 1
            dest = folder / REVISIONS_DIR / f"{n}-{k}"
        dest.mkdir(parents=True)
        for p in present:
            try:
                os.link(p, dest / p.name)
            except OSError:  # no hard links here: a copy
                import shutil

                shutil.copy2(p, dest / p.name)
        if (folder / "report.html").is_file():
            (folder / "report.html").unlink()

    # ------------------------------------------------------------------ QA reports
    def _localizer_busy(self) -> bool:
        with self._lock:
            return self._current is not None or not self._queue.empty()

    def _run_reports(self) -> None:
        while True:
            if self._reports_hurry.is_set():
                return
            item = self._reports.get(timeout=0.1)
            if item is None:
                if self._reports_stop.is_set() and not len(self._reports):
                    return
                continue
            self._report_busy = True
            try:
                while self._localizer_busy() and self._thread.is_alive() and not self._reports_hurry.is_set():
                    time.sleep(_REPORT_YIELD_S)  # a pose waiting to be computed goes first
                if self._reports_hurry.is_set():
                    self._reports.put(item)  # not drawn: counted as left to the next start
                    return
                self._write_report(item)
            except Exception:
                log.exception("series %s: unexpected error while writing report.html; the node carries on",
                              item.job.uid)
            finally:
                self._report_busy = False

    def defer_report(self, job: SeriesJob, folder: Path) -> None:
        """Queue the QA report of a complete series whose result.json an earlier run wrote
        without its report: drawn from the stored instances localized again."""
        self._reports.put(_Report(job, self.describe(job), folder, None, None))

    def _write_report(self, item: _Report) -> None:
        from .. import io
        from ..localization import localize
        from ..qa import html_report

        job, what, folder = item.job, item.what, item.folder
        try:
            volume = io.load(job.source, series=job.uid)
        except Exception as exc:
            log.error("%s: report.html NOT written: the series cannot be read again (%s)", what, exc)
            return
        try:
            result = json.loads((folder / "result.json").read_text())
        except (OSError, ValueError):
            result = {}
        if result.get("revision", 1) != job.revision:
            log.info("%s: report.html not written: revision %s replaced it (its localization writes one)", what,
                     result.get("revision"))
            return
        loc = item.loc
        if loc is None:
            loc = localize(volume, **self.config.localize_kwargs())
            expected = result.get("frame_to_lps")
            got = loc.pose.matrix.tolist() if loc.ok and loc.pose is not None else None
            if (expected is None) != (got is None) or (got is not None and max(
                    abs(a - b) for ra, rb in zip(expected, got) for a, b in zip(ra, rb)) > 1e-9):
                log.error("%s: report.html NOT written: localized again, the series gives another result than "
                          "its result.json", what)
                return
        elif volume.digest() != item.digest:
            log.info("%s: report.html not written: the series changed since it was localized (its next "
                     "localization writes one)", what)
            return
        try:
            write_atomic(folder / "report.html", html_report(volume, loc, source=str(job.source)), durable=False)
            with self._lock:
                self.reports_written += 1
        except OSError as exc:
            with self._lock:
                self.write_errors += 1
            log.error("%s: report.html NOT written (%s)", what, exc.strerror or exc)
        except Exception as exc:  # a figure that cannot be drawn must not lose anything else
            log.error("%s: report.html NOT written (unexpected %s: %s)", what, type(exc).__name__, exc)

    # ------------------------------------------------------------------ OpenIGTLink
    def _log_connection(self, before: int) -> None:
        link = self._link
        if link.connections > before:
            if link.connections == 1:
                log.info("connected to OpenIGTLink %s:%d", link.host, link.port)
            else:
                log.info("reconnected to OpenIGTLink %s:%d (the previous connection: %s)", link.host, link.port,
                         link.previous_loss)

    def _deliver(self, what: str, loc) -> bool:
        cfg = self.config
        host, port = cfg.igtl
        delays = (0.0, *IGTL_RETRY_DELAYS_S)
        last = None
        for attempt, delay in enumerate(delays, 1):
            if delay:
                time.sleep(delay)
            before = self._link.connections
            try:
                self._link.send_transform(loc.frame_to_ras, name=cfg.igtl_name, wait_ack_s=cfg.igtl_ack_s)
            except IgtlAckError as exc:
                with self._lock:
                    self.delivery_errors += 1
                log.error("%s: OpenIGTLink %s NOT acknowledged by %s:%d: %s", what, cfg.igtl_name, host, port, exc)
                return False
            except IgtlError as exc:
                last = exc
                self._log_connection(before)
                if attempt < len(delays):
                    log.warning("%s: OpenIGTLink delivery attempt %d of %d failed (%s); retrying in %g s",
                                what, attempt, len(delays), exc, delays[attempt])
                continue
            self._log_connection(before)
            how = (f", acknowledged (ACK_{cfg.igtl_name} echo within 1e-06)" if cfg.igtl_ack_s
                   else ", taken by the receiver's TCP (no --igtl-ack: whether the robot used it is not known)")
            log.info("%s: sent %s (frame_to_ras) to OpenIGTLink %s:%d%s", what, cfg.igtl_name, host, port, how)
            return True
        with self._lock:
            self.delivery_errors += 1
        log.error("%s: pose NOT delivered to OpenIGTLink %s:%d after %d attempts: %s",
                  what, host, port, len(delays), last)
        return False


#: The file that marks a folder as a node's ``--out`` (written when the node first uses
#: an empty or new folder). The node treats every ``OUT/<name>/dicom/`` as a series to
#: localize and writes its results beside it, so it refuses a non-empty folder without
#: this mark: a user's data folder is never taken for one.
OUT_MARKER = ".zframe-node"


def prepare_out_dir(path: Path) -> Path:
    """Create the output folder if needed and check that the node can write there and
    that it is the node's own (empty, new, or marked with :data:`OUT_MARKER`).

    Returns the resolved folder; raises :class:`~zframe.errors.InputError` otherwise.
    """
    import tempfile

    from .. import __version__

    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {path}: cannot create the folder ({exc.strerror or exc})") from None
    if not path.is_dir():
        raise InputError(f"--out {path}: exists and is not a folder")
    marker = path / OUT_MARKER
    try:
        if not marker.is_file():
            if any(path.iterdir()):
                raise InputError(
                    f"--out {path.resolve()}: holds files but is not a zframe node's output folder (no {OUT_MARKER} "
                    "file): the node would take its subfolders for received series and write results into them. "
                    "Give a new or empty folder, or the --out of an earlier zframe listen / watch")
            marker.write_text(f"zframe {__version__} node output folder: OUT/<series>/dicom/ holds what was "
                              "received, OUT/<series>/ the results. Safe to delete with the folder.\n")
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise InputError(f"--out {path}: cannot write there ({exc.strerror or exc})") from None
    return path.resolve()


class Node:
    """What ``zframe listen`` and ``zframe watch`` share: the tracker, the worker, a
    periodic tick that hands due series to the worker, and the stop sequence.

    Subclasses implement :meth:`_open` (start taking data in), :meth:`_close_input`
    (stop taking data in, finishing what is in progress) and may extend :meth:`_tick`.
    """

    def __init__(self, config: NodeConfig):
        self.config = config
        self.tracker = SeriesTracker(config.idle_s)
        self.localizer = Localizer(config, on_done=self.tracker.done)
        self._stop_event = threading.Event()
        self._ticker: threading.Thread | None = None
        self._started = False
        self._stopped = False
        self.root: Path | None = None

    @property
    def tick_s(self) -> float:
        """Seconds between checks for due series: a fifth of ``idle_s``, 0.02-0.5 s."""
        return min(0.5, max(0.02, self.config.idle_s / 5.0))

    @property
    def exit_code(self) -> int:
        """0, or 1 when a pose could not be delivered or was not acknowledged."""
        return 1 if self.localizer.delivery_errors else 0

    def start(self) -> None:
        """Prepare the output folder, start taking data in and the worker."""
        if self._started:
            raise RuntimeError("node already started")
        self.root = prepare_out_dir(self.config.out_dir)
        self._open()
        self._started = True
        self.localizer.start()
        self._recover()
        self._ticker = threading.Thread(target=self._tick_loop, name="zframe-series-ticker", daemon=True)
        self._ticker.start()

    def _open(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _close_input(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _recover(self) -> None:
        """Find data left from before this start (nothing by default)."""

    def _recovered(self, uid: str, folder: Path, files, description: str, *, key: str, source: Path,
                   what: str) -> None:
        """A series found at start: localized unless an up-to-date result exists (its
        pose is then not sent: it may be stale); a complete result without its QA
        report gets the report drawn."""
        wanted = self.config.wants(description)
        files = dict(files)
        self.tracker.touch(uid, key=key, source=source, description=description, wanted=wanted, files=files,
                           live=False, not_sent_reason=f"it was {what}")
        result = folder / "result.json"
        try:
            newest = max(Path(p).stat().st_mtime_ns for p in files.values())
            up_to_date = result.is_file() and result.stat().st_mtime_ns >= newest
            previous = json.loads(result.read_text()) if result.is_file() else {}
        except (OSError, ValueError):
            up_to_date, previous = False, {}
        revision = previous.get("revision", 1) if isinstance(previous, dict) else 1
        if result.is_file():
            self.tracker.set_revision(uid, revision if isinstance(revision, int) else 1)
        if not wanted:
            self.tracker.mark_done(uid)
        elif up_to_date:
            self.tracker.mark_done(uid)
            report = folder / "report.html"
            if (self.config.report and previous.get("status") == "ok" and previous.get("complete", True)
                    and (not report.is_file() or report.stat().st_mtime_ns < result.stat().st_mtime_ns)):
                log.info("series %s: its QA report was not drawn by the earlier run: drawing it", uid)
                self.localizer.defer_report(SeriesJob(uid, key, source, description, len(files), 0, 0.0, False,
                                                      files=tuple(files.values()),
                                                      revision=revision if isinstance(revision, int) else 1),
                                            folder)
        else:
            log.info("series %s: %d instance(s) %s without an up-to-date result: localizing them (the pose will "
                     "not be sent)", uid, len(files), what)

    def _tick(self) -> None:
        for job in self.tracker.due():
            log.info("%s: due (%d instance(s), nothing new for %g s): localizing", Localizer.describe(job),
                     job.n_instances, self.config.idle_s)
            self.localizer.submit(job)

    def _tick_loop(self) -> None:
        while not self._stop_event.wait(self.tick_s):
            try:
                self._tick()
            except Exception:  # a defect in one tick must not stop the node
                log.exception("unexpected error while checking for due series; carrying on")

    def hurry(self) -> None:
        """A second stop request: QA reports not drawn yet are left to the next start."""
        self.localizer.hurry()

    def stop(self) -> int:
        """Stop taking data in, finish the writes in progress and the pending
        localizations (within ``config.stop_timeout_s``), then the waiting QA reports
        (until :meth:`hurry`), and return :attr:`exit_code`. Safe to call more than once."""
        if not self._started or self._stopped:
            return self.exit_code
        self._stopped = True
        self._stop_event.set()
        try:
            self._close_input()
        except Exception:  # the pending localizations below must run regardless
            log.exception("stopping: unexpected error while closing the input; finishing the pending series")
        if self._ticker is not None:
            self._ticker.join()
        self._tick()  # what became due meanwhile keeps its normal path (and is sent)
        for job in self.tracker.pending():
            if not job.complete:
                log.warning("series %s: still arriving at stop (%d instance(s)): localizing what arrived; it is "
                            "incomplete and its pose will not be sent", job.uid, job.n_instances)
            self.localizer.submit(job)
        left = self.localizer.close(self.config.stop_timeout_s)
        for job in left:
            log.error("series %s: not localized within the %g s stop timeout; its instances are stored in %s "
                      "and the next start localizes them", job.uid, self.config.stop_timeout_s, job.source)
        outcomes = list(self.localizer.outcomes)
        n_ok = sum(o.ok and o.complete for o in outcomes)
        n_inc = sum(not o.complete for o in outcomes)
        log.info("stopped: %d localization(s) (%d ok, %d incomplete, %d failed), %d pose delivery error(s), "
                 "%d write error(s), %d QA report(s) written, %d left to the next start", len(outcomes), n_ok,
                 n_inc, len(outcomes) - n_ok - n_inc, self.localizer.delivery_errors, self.localizer.write_errors,
                 self.localizer.reports_written, self.localizer.reports_left)
        return self.exit_code
