"""The node's registration objects, and their delivery to an archive (PACS).

For every **complete** series whose pose passed its checks, the node writes
``OUT/<series>/registration.dcm``, the pose as a DICOM Spatial Registration object
(:mod:`zframe.spatial_registration`: its matrix maps scan LPS to Z-frame frame mm), and,
with ``--store-to AE@HOST:PORT``, sends it there with a C-STORE (pynetdicom as SCU).

- *Complete*: the job says so (``SeriesJob.complete``: nothing arrived for ``idle_s``;
  a series still arriving when the node stopped is not complete). A failed pose or an
  incomplete series gets no object, and a ``registration.dcm`` left from an earlier state
  of the series is removed (what the archive already holds stays there: a C-STORE
  cannot be taken back; the log says so).
- A series found in ``OUT`` at start (its pose is not sent to the robot: the robot may
  have moved since) gets its object all the same: the object records where the frame
  was *in those images*, which does not go stale.
- *Never blocking*: writing the file costs a few milliseconds, after the pose went to
  the robot; the C-STORE runs on its own thread (:class:`RegistrationPublisher`), one
  object after the other, each with up to ``1 + len(STORE_RETRY_DELAYS_S)`` attempts.
- *Retries*: an archive that cannot be reached, refuses or drops the association, does
  not answer within ``timeout_s`` or answers "out of resources" (0xA7xx) is tried again
  after each delay in :data:`STORE_RETRY_DELAYS_S`; a refusal of the object itself
  (0xA9xx, 0xCxxx, the SOP class not accepted) is final. One log line per attempt and
  one for the outcome (logger ``zframe.scanner``).
- At stop, the objects still waiting get the rest of the stop timeout; any left are
  logged with the ``storescu`` line that sends them by hand. An object the archive did
  not take does not change the node's exit code (that counts poses the *robot* did not
  get); it is an ERROR line and :attr:`RegistrationPublisher.store_errors`.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from .store import write_atomic

__all__ = [
    "REGISTRATION_NAME",
    "STORE_RETRY_DELAYS_S",
    "STORE_TIMEOUT_S",
    "ArchiveTarget",
    "RegistrationConfig",
    "RegistrationPublisher",
    "StoreAttempt",
    "parse_store_to",
    "store_registration",
]

log = logging.getLogger("zframe.scanner")

#: File name of the registration object in ``OUT/<series>/``.
REGISTRATION_NAME = "registration.dcm"
#: Waits (s) before the 2nd, 3rd, ... C-STORE attempt of one object: an archive
#: restarting or briefly overloaded gets about 2 minutes in all.
STORE_RETRY_DELAYS_S = (2.0, 5.0, 15.0, 30.0, 60.0)
#: Seconds to connect, to negotiate the association and to wait for each answer.
STORE_TIMEOUT_S = 30.0

_AE_RE = re.compile(r"^[\x20-\x5b\x5d-\x7e]{1,16}$")  # printable ASCII, no backslash, 16 at most


@dataclass(frozen=True)
class ArchiveTarget:
    """A DICOM archive (Storage SCP): its AE title, host and port."""

    ae_title: str
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.ae_title}@{host}:{self.port}"


def _check_ae_title(title: str, what: str) -> str:
    if not _AE_RE.match(title or "") or not title.strip():
        raise InputError(f"{what}: AE title {title!r} must be 1-16 printable ASCII characters, not all spaces, "
                         "without a backslash")
    return title.strip()


def parse_store_to(text: str) -> ArchiveTarget:
    """``AE@HOST:PORT`` (``AE@[::1]:PORT`` for IPv6) -> :class:`ArchiveTarget`;
    :class:`InputError` saying what is wrong otherwise.

    >>> parse_store_to("PACS@10.1.2.3:104")
    ArchiveTarget(ae_title='PACS', host='10.1.2.3', port=104)
    >>> str(parse_store_to("ORTHANC@[::1]:4242"))
    'ORTHANC@[::1]:4242'
    """
    what = f"--store-to {text!r}"
    ae, at, rest = str(text).partition("@")
    if not at or not rest:
        raise InputError(f"{what}: give the archive as AE@HOST:PORT, e.g. PACS@10.1.2.3:104")
    ae = _check_ae_title(ae, what)
    if rest.startswith("["):
        host, close, port_text = rest[1:].partition("]")
        if not close or not port_text.startswith(":"):
            raise InputError(f"{what}: an IPv6 address goes in brackets: AE@[ADDRESS]:PORT")
        port_text = port_text[1:]
    else:
        host, colon, port_text = rest.rpartition(":")
        if not colon or ":" in host:
            raise InputError(f"{what}: give the archive as AE@HOST:PORT (an IPv6 address in brackets)")
    if not host.strip():
        raise InputError(f"{what}: the host is empty")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise InputError(f"{what}: the port must be a number from 1 to 65535, got {port_text!r}")
    return ArchiveTarget(ae, host.strip(), port)


@dataclass(frozen=True)
class RegistrationConfig:
    """What the node does with the registration object of each complete, ok series.

    Parameters
    ----------
    frame_uid : str, optional
        The Z-frame Frame of Reference UID (default: derived from the frame model,
        :func:`zframe.spatial_registration.frame_of_reference_uid`).
    store_to : ArchiveTarget, optional
        The archive to C-STORE it to (none: the file is only written).
    calling_ae_title : str
        This node's AE title in the association.
    retry_delays_s : tuple of float
        Waits before the 2nd, 3rd, ... attempt (:data:`STORE_RETRY_DELAYS_S`).
    timeout_s : float
        Connection, association and answer timeout of one attempt, seconds.
    """

    frame_uid: str | None = None
    store_to: ArchiveTarget | None = None
    calling_ae_title: str = "ZFRAME"
    retry_delays_s: tuple = STORE_RETRY_DELAYS_S
    timeout_s: float = STORE_TIMEOUT_S

    def __post_init__(self) -> None:
        from ..spatial_registration import check_frame_uid

        if self.frame_uid is not None:
            object.__setattr__(self, "frame_uid", check_frame_uid(self.frame_uid))
        object.__setattr__(self, "calling_ae_title", _check_ae_title(self.calling_ae_title, "calling AE title"))
        delays = tuple(float(d) for d in self.retry_delays_s)
        if any(not d >= 0 for d in delays):
            raise InputError(f"retry delays must be seconds >= 0, got {self.retry_delays_s!r}")
        object.__setattr__(self, "retry_delays_s", delays)
        if not self.timeout_s > 0:
            raise InputError(f"the C-STORE timeout must be a positive number of seconds, got {self.timeout_s!r}")


@dataclass(frozen=True)
class StoreAttempt:
    """The outcome of one C-STORE attempt: ``ok``; ``retry`` (worth another attempt);
    ``detail`` for the log."""

    ok: bool
    retry: bool
    detail: str


def _status_text(code: int) -> str:
    try:
        from pynetdicom.status import code_to_category

        return f"0x{code:04X} ({code_to_category(code)})"
    except Exception:  # pragma: no cover - pynetdicom without the helper
        return f"0x{code:04X}"


def store_registration(dataset, target: ArchiveTarget, calling_ae_title: str = "ZFRAME",
                       timeout_s: float = STORE_TIMEOUT_S) -> StoreAttempt:
    """One C-STORE of ``dataset`` (a Spatial Registration) to ``target``; never raises
    for what the network or the archive does."""
    from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian
    from pynetdicom import AE

    from ..spatial_registration import SPATIAL_REGISTRATION_STORAGE

    ae = AE(ae_title=calling_ae_title)
    ae.add_requested_context(SPATIAL_REGISTRATION_STORAGE, [ExplicitVRLittleEndian, ImplicitVRLittleEndian])
    ae.connection_timeout = ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = timeout_s
    try:
        assoc = ae.associate(target.host, target.port, ae_title=target.ae_title)
    except Exception as exc:  # a host name that does not resolve, ...
        return StoreAttempt(False, True, f"cannot connect ({type(exc).__name__}: {exc})")
    if not assoc.is_established:
        if assoc.is_rejected:
            why = "association rejected"
        elif assoc.is_aborted:
            why = "association aborted"
        else:
            why = "no association (archive not reachable or not answering)"
        return StoreAttempt(False, True, why)
    from .dimse_routing import route_by_kind

    route_by_kind(assoc)  # (else, on a loaded CPU, the reactor can drop the archive's C-STORE response)
    try:
        try:
            status = assoc.send_c_store(dataset)
        except ValueError as exc:  # no accepted presentation context for the SOP class
            return StoreAttempt(False, False, f"the archive does not accept Spatial Registration Storage ({exc})")
        except Exception as exc:
            return StoreAttempt(False, True, f"C-STORE failed ({type(exc).__name__}: {exc})")
        if status is None or "Status" not in status:
            return StoreAttempt(False, True, "no answer to the C-STORE (connection lost or timed out)")
        code = int(status.Status)
    finally:
        if assoc.is_established:
            assoc.release()
    if code == 0x0000 or code in (0xB000, 0xB006, 0xB007):
        return StoreAttempt(True, False, f"status {_status_text(code)}")
    retry = (code & 0xFF00) == 0xA700  # out of resources: may pass later
    return StoreAttempt(False, retry, f"refused with status {_status_text(code)}")


_STOP = object()


class RegistrationPublisher:
    """Writes each complete, ok series' ``registration.dcm`` and C-STOREs it to the
    archive on its own thread (see the module docstring).

    Parameters
    ----------
    config : RegistrationConfig, optional
        None: the default (frame UID per model, no archive).
    store : callable, optional
        ``store(dataset, target, calling_ae_title, timeout_s) -> StoreAttempt``
        (default :func:`store_registration`; replaceable in tests).
    """

    def __init__(self, config: RegistrationConfig | None = None, store=store_registration):
        self.config = config or RegistrationConfig()
        self._store = store
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._deadline: float | None = None
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="zframe-archive", daemon=True)
        self.stored = 0
        self.store_errors = 0
        self._started = False

    @property
    def target(self) -> ArchiveTarget | None:
        return self.config.store_to

    def start(self) -> None:
        if self.target is not None and not self._started:
            self._started = True
            self._thread.start()

    # ------------------------------------------------------------------ per series
    def publish(self, folder: Path, job, volume, loc, what: str) -> tuple[Path, ...]:
        """Write (or remove a stale) ``folder/registration.dcm`` for one localized job and
        queue it for the archive. Never raises; returns the paths written."""
        path = Path(folder) / REGISTRATION_NAME
        try:
            return self._publish(path, job, volume, loc, what)
        except Exception:  # a defect here must not cost the node anything else
            log.exception("%s: unexpected error while writing %s; the node carries on", what, REGISTRATION_NAME)
            return ()

    def _publish(self, path: Path, job, volume, loc, what: str) -> tuple[Path, ...]:
        from ..spatial_registration import registration_bytes, registration_from_localization

        ok = loc is not None and loc.ok and volume is not None
        complete = bool(getattr(job, "complete", True))
        if not ok or not complete:
            if path.exists():
                path.unlink()
                log.info("%s: %s of an earlier state removed (this one has %s)%s", what, REGISTRATION_NAME,
                         "no valid pose" if not ok else "an incomplete series",
                         "; an archive that received it keeps it" if self.target is not None else "")
            if ok:
                log.warning("%s: %s not written: the series was still arriving when the node stopped", what,
                            REGISTRATION_NAME)
            return ()
        try:
            ds = registration_from_localization(volume, loc, self.config.frame_uid)
            write_atomic(path, registration_bytes(ds))
        except InputError as exc:
            log.warning("%s: %s not written: %s", what, REGISTRATION_NAME, exc)
            return ()
        except OSError as exc:
            log.error("%s: %s NOT written (%s)", what, REGISTRATION_NAME, exc.strerror or exc)
            return ()
        log.info("%s: wrote %s (Spatial Registration %s, scan LPS -> frame %s)", what, REGISTRATION_NAME,
                 ds.SOPInstanceUID, ds.FrameOfReferenceUID)
        if self.target is not None:
            self._queue.put((ds, path, what))
        return (path,)

    # ------------------------------------------------------------------ thread
    def close(self, timeout_s: float) -> list[Path]:
        """Give the waiting objects at most ``timeout_s`` more, then stop; return the
        files the archive did not get (each also logged)."""
        if not self._started:
            return []
        with self._lock:
            self._deadline = time.monotonic() + max(0.0, float(timeout_s))
        self._stop.set()
        self._queue.put(_STOP)
        self._thread.join(max(0.0, float(timeout_s)) + 1.0)
        if self._thread.is_alive():
            log.error("archive %s: a C-STORE was still under way when the stop timeout ran out", self.target)
        left = []
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                left.append(item)
        for _, path, what in left:
            self._not_stored(what, path, "the node stopped before it was sent")
        log.info("archive %s: %d registration object(s) stored, %d NOT stored", self.target, self.stored,
                 self.store_errors)
        return [path for _, path, _ in left]

    def _not_stored(self, what: str, path: Path, why: str) -> None:
        t = self.target
        with self._lock:
            self.store_errors += 1
        log.error("%s: %s NOT stored in %s: %s; send it by hand: storescu -aec %s %s %d %s", what,
                  REGISTRATION_NAME, t, why, t.ae_title, t.host, t.port, path)

    def _past_deadline(self, wait: float = 0.0) -> bool:
        with self._lock:
            return self._deadline is not None and time.monotonic() + wait > self._deadline

    def _wait(self, delay: float) -> bool:
        """Wait ``delay`` seconds before a retry; False (at once) when the node is
        stopping and the wait would end after its stop deadline."""
        end = time.monotonic() + delay
        if self._past_deadline(delay):
            return False
        if not self._stop.wait(delay):
            return True
        rest = max(0.0, end - time.monotonic())  # the node began to stop meanwhile
        if self._past_deadline(rest):
            return False
        time.sleep(rest)
        return True

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if self._past_deadline():
                self._not_stored(item[2], item[1], "the node stopped before it was sent")
                continue
            self._deliver(*item)

    def _deliver(self, ds, path: Path, what: str) -> None:
        cfg, t = self.config, self.target
        delays = (0.0, *cfg.retry_delays_s)
        for attempt, delay in enumerate(delays, 1):
            if delay and not self._wait(delay):
                self._not_stored(what, path, f"the node stopped: attempt {attempt} of {len(delays)} would come "
                                 "after its stop timeout")
                return
            try:
                result = self._store(ds, t, cfg.calling_ae_title, cfg.timeout_s)
            except Exception as exc:  # a defect in the store function: still one outcome line
                result = StoreAttempt(False, False, f"unexpected {type(exc).__name__}: {exc}")
            if result.ok:
                with self._lock:
                    self.stored += 1
                log.info("%s: %s stored in %s (attempt %d of %d, %s, SOP instance %s)", what, REGISTRATION_NAME,
                         t, attempt, len(delays), result.detail, ds.SOPInstanceUID)
                return
            last = attempt == len(delays) or not result.retry
            stopping = not last and self._past_deadline(delays[attempt])
            log.warning("%s: %s C-STORE to %s, attempt %d of %d: %s%s", what, REGISTRATION_NAME, t, attempt,
                        len(delays), result.detail,
                        "" if last or stopping else f"; retrying in {delays[attempt]:g} s")
            if last:
                self._not_stored(what, path, result.detail if not result.retry else
                                 f"{len(delays)} attempts failed, the last: {result.detail}")
                return
            if stopping:
                self._not_stored(what, path, f"the node stopped: attempt {attempt + 1} of {len(delays)} would come "
                                 "after its stop timeout")
                return
