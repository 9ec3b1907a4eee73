"""``zframe listen``: a DICOM Storage SCP (pynetdicom) that stores each MR instance it is
sent and localizes each series once it is complete.

Services: MR Image Storage and Enhanced MR Image Storage (C-STORE), Verification
(C-ECHO), in the uncompressed transfer syntaxes (pynetdicom's defaults; a scanner then
sends uncompressed). C-STORE status, as PS3.4 Annex B.2.3 and pynetdicom's own storescp:

========  ==================================================================
``0x0000``  success: the instance is in ``OUT/<series>/dicom/`` (written and flushed)
``0xA700``  refused, out of resources: the file could not be written (disk full,
            permission denied, read-only file system); the sender may retry
``0xA701``  refused: the path would leave the output folder (a symlink in it)
``0xA900``  the dataset's SOP Class UID is not the one of its presentation context
``0xC210``  cannot understand: the dataset cannot be decoded
``0xC211``  cannot understand: unexpected error while handling it (a defect; logged)
``0xC212``  cannot understand: a required attribute is missing (SOP Instance UID,
            Series Instance UID, Rows, Columns, Pixel Data)
``0xC213``  cannot understand: uncompressed Pixel Data shorter than Rows x Columns x
            samples x bytes x frames (a transfer cut short)
========  ==================================================================

Instances are written to ``OUT/.incoming/`` first, flushed, and renamed into
``OUT/<series>/dicom/<SOPInstanceUID>.dcm`` (the bytes as received, with the file meta
information pynetdicom builds from the association).

Failures carry an Error Comment (0000,0902) saying what was wrong. Every event (an
association accepted, rejected, released or aborted, a C-ECHO, an instance stored or
refused) is one log line on the ``zframe.scanner`` logger.
"""

from __future__ import annotations

import errno
import logging
import threading
import time

from pydicom.dataset import Dataset

from ..errors import InputError
from .pipeline import Node, NodeConfig
from .store import OutsideOutputError, confined, safe_name, write_atomic

__all__ = [
    "ASSOCIATION_GRACE_S",
    "DEFAULT_AE_TITLE",
    "DEFAULT_PORT",
    "STATUS_CANNOT_DECODE",
    "STATUS_HANDLER_ERROR",
    "STATUS_MISSING_ATTRIBUTE",
    "STATUS_OUTSIDE_OUTPUT",
    "STATUS_OUT_OF_RESOURCES",
    "STATUS_PIXEL_DATA_SHORT",
    "STATUS_SOP_CLASS_MISMATCH",
    "STATUS_SUCCESS",
    "StorageSCP",
]

log = logging.getLogger("zframe.scanner")

STATUS_SUCCESS = 0x0000
STATUS_OUT_OF_RESOURCES = 0xA700
STATUS_OUTSIDE_OUTPUT = 0xA701
STATUS_SOP_CLASS_MISMATCH = 0xA900
STATUS_CANNOT_DECODE = 0xC210
STATUS_HANDLER_ERROR = 0xC211
STATUS_MISSING_ATTRIBUTE = 0xC212
STATUS_PIXEL_DATA_SHORT = 0xC213

#: The usual DICOM port for a storage node (11112; 104 needs root).
DEFAULT_PORT = 11112
DEFAULT_AE_TITLE = "ZFRAME"
#: Seconds a stopping node lets open associations finish before aborting them (the
#: sender then re-sends what it was not acknowledged).
ASSOCIATION_GRACE_S = 5.0
#: Seconds a stopping node waits for instance writes in progress to finish.
WRITE_GRACE_S = 10.0

_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
_ENHANCED_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4.1"
_PIXEL_KEYWORDS = ("PixelData", "FloatPixelData", "DoubleFloatPixelData")
_INCOMING = ".incoming"  # temporary files, on the same file system as the series folders
_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT} if hasattr(errno, "EDQUOT") else {errno.ENOSPC}


def _status(code: int, comment: str = "") -> Dataset:
    ds = Dataset()
    ds.Status = code
    if comment:
        ds.ErrorComment = comment[:64]  # LO: 64 characters
    return ds


def _peer(assoc) -> str:
    r = assoc.requestor
    return f"AE {r.ae_title!r} at {r.address}:{r.port}"


def _pixel_shortfall(ds, transfer_syntax: str) -> str:
    """Why native Pixel Data is shorter than its header says ("" when it is not, or when
    the check does not apply: encapsulated or bit-packed data)."""
    from pydicom.uid import UID

    if "PixelData" not in ds or UID(transfer_syntax).is_encapsulated:
        return ""
    bits = int(ds.get("BitsAllocated", 0) or 0)
    if bits <= 0 or bits % 8:
        return ""
    frames = int(ds.get("NumberOfFrames", 1) or 1)
    need = int(ds.Rows) * int(ds.Columns) * int(ds.get("SamplesPerPixel", 1) or 1) * (bits // 8) * frames
    have = len(ds.PixelData)
    return f"Pixel Data holds {have} bytes, its header needs {need}" if have < need else ""


class _InFlight:
    """Counts handler calls in progress so that a stop can wait for them."""

    def __init__(self):
        self._n = 0
        self._cond = threading.Condition()

    def __enter__(self):
        with self._cond:
            self._n += 1

    def __exit__(self, *exc):
        with self._cond:
            self._n -= 1
            self._cond.notify_all()

    def wait_idle(self, timeout_s: float) -> int:
        """Wait until nothing is in progress (or timeout); return how many still are."""
        with self._cond:
            self._cond.wait_for(lambda: self._n == 0, timeout_s)
            return self._n


class StorageSCP(Node):
    """The DICOM node of ``zframe listen``.

    Parameters
    ----------
    config : NodeConfig
        Output folder, completion idle time, localization and OpenIGTLink settings.
    host : str
        Address to bind; ``127.0.0.1`` (this machine only) unless the scanner is on
        another host.
    port : int
        TCP port; 0 picks a free one (see :attr:`address` after :meth:`start`).
    ae_title : str
        This node's AE title (1-16 characters).
    allow_ae : sequence of str
        If given, only associations whose *calling* AE title is listed are accepted
        (pynetdicom's ``require_calling_aet``); others are rejected.

    ``start()`` binds and returns at once (the server runs in pynetdicom's threads,
    one per association); ``stop()`` stops accepting, lets open associations finish
    (:data:`ASSOCIATION_GRACE_S`), waits for writes in progress, localizes what is
    pending and returns the exit code.
    """

    def __init__(self, config: NodeConfig, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 ae_title: str = DEFAULT_AE_TITLE, allow_ae=()):
        super().__init__(config)
        from pynetdicom import AE
        from pynetdicom.sop_class import EnhancedMRImageStorage, MRImageStorage, Verification

        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise InputError(f"--port must be an integer in 0-65535, got {port!r}")
        self.host, self.port = host, port
        try:
            self._ae = AE(ae_title=ae_title)
            if allow_ae:
                self._ae.require_calling_aet = list(allow_ae)
        except ValueError as exc:
            raise InputError(f"AE title: {exc}") from None
        for sop in (MRImageStorage, EnhancedMRImageStorage, Verification):
            self._ae.add_supported_context(sop)
        self.ae_title = self._ae.ae_title
        self.allow_ae = tuple(self._ae.require_calling_aet)
        self._server = None
        self._inflight = _InFlight()
        self._counts: dict[int, list[int]] = {}  # id(assoc) -> [stored, refused]
        self._counts_lock = threading.Lock()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) actually bound (the port is chosen by the system for port 0)."""
        if self._server is None:
            return self.host, self.port
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    # ------------------------------------------------------------------ life cycle
    def _open(self) -> None:
        from pynetdicom import evt

        handlers = [
            (evt.EVT_C_STORE, self._on_store),
            (evt.EVT_C_ECHO, self._on_echo),
            (evt.EVT_ACCEPTED, self._on_accepted),
            (evt.EVT_REJECTED, self._on_rejected),
            (evt.EVT_RELEASED, self._on_released),
            (evt.EVT_ABORTED, self._on_aborted),
        ]
        try:
            self._server = self._ae.start_server((self.host, self.port), block=False, evt_handlers=handlers)
        except PermissionError:
            raise InputError(f"--port {self.port}: permission denied on {self.host} (ports below 1024 need "
                             f"root; use e.g. --port {DEFAULT_PORT})") from None
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise InputError(f"--port {self.port}: already in use on {self.host} (another DICOM node?); "
                                 f"choose another port") from None
            raise InputError(f"cannot listen on {self.host}:{self.port} ({exc.strerror or exc}); "
                             f"check --host and --port") from None
        host, port = self.address
        c = self.config
        allowed = f", callers {', '.join(self.allow_ae)} only" if self.allow_ae else ""
        igtl = (f", poses to OpenIGTLink {c.igtl[0]}:{c.igtl[1]} as {c.igtl_name}"
                + (f" (ACK within {c.igtl_ack_s:g} s)" if c.igtl_ack_s else "")) if c.igtl else ""
        log.info("listening on %s:%d as AE %r%s; storing in %s; a series is complete after %g s "
                 "without a new instance; frame %s%s%s", host, port, self.ae_title, allowed, self.root,
                 c.idle_s, c.frame, f", series matching {c.series_filter!r}" if c.series_filter else "", igtl)

    def _close_input(self) -> None:
        if self._server is None:
            return
        self._server.shutdown()  # no new associations; open ones carry on for now
        end = time.monotonic() + ASSOCIATION_GRACE_S
        while self._server.active_associations and time.monotonic() < end:
            time.sleep(0.05)
        for assoc in self._server.active_associations:
            log.warning("stopping: aborting the association from %s (still open after %g s); it is told "
                        "nothing more was stored", _peer(assoc), ASSOCIATION_GRACE_S)
            assoc.abort()
        busy = self._inflight.wait_idle(WRITE_GRACE_S)
        if busy:
            log.error("stopping: %d instance write(s) still in progress after %g s", busy, WRITE_GRACE_S)

    def _recover(self) -> None:
        """Series stored by an earlier run without an up-to-date result: localize them
        (their pose is not sent: it may be stale)."""
        import pydicom

        root = self.root
        incoming = root / _INCOMING
        if incoming.is_dir() and not incoming.is_symlink():
            left = list(incoming.glob("*.part"))
            for part in left:  # writes cut short by a crash: never acknowledged
                try:
                    part.unlink()
                except OSError:
                    pass
            if left:
                log.info("removed %d unfinished instance write(s) left in %s by an earlier run (never "
                         "acknowledged; the sender re-sends them)", len(left), incoming)
        for series_dir in sorted(p for p in root.iterdir()
                                 if p.is_dir() and not p.is_symlink() and not p.name.startswith(".")):
            dicom = series_dir / "dicom"
            if not dicom.is_dir():
                continue
            files = [f for f in dicom.iterdir() if f.is_file() and not f.name.startswith(".")]
            if not files:
                continue
            newest = max(f.stat().st_mtime_ns for f in files)
            result = series_dir / "result.json"
            up_to_date = result.is_file() and result.stat().st_mtime_ns >= newest
            uid, desc = series_dir.name, ""
            for f in files:
                try:
                    ds = pydicom.dcmread(f, stop_before_pixels=True,
                                         specific_tags=["SeriesInstanceUID", "SeriesDescription"])
                    uid = str(ds.get("SeriesInstanceUID", uid) or uid)
                    desc = str(ds.get("SeriesDescription", "") or "")
                    break
                except Exception:
                    continue
            wanted = self.config.wants(desc)
            self.tracker.touch(uid, key=series_dir.name, source=dicom, description=desc, wanted=wanted,
                               instances=len(files), live=False, not_sent_reason="it was stored before this start")
            if up_to_date or not wanted:
                self.tracker.mark_done(uid)
            else:
                log.info("series %s: %d instance(s) stored by an earlier run without an up-to-date result: "
                         "localizing them (the pose will not be sent)", uid, len(files))

    # ------------------------------------------------------------------ events
    def _count(self, assoc, stored: bool) -> None:
        with self._counts_lock:
            c = self._counts.setdefault(id(assoc), [0, 0])
            c[0 if stored else 1] += 1

    def _take_counts(self, assoc) -> tuple[int, int]:
        with self._counts_lock:
            c = self._counts.pop(id(assoc), [0, 0])
        return c[0], c[1]

    def _on_accepted(self, event) -> None:
        assoc = event.assoc
        acc = len(assoc.accepted_contexts)
        rej = len(assoc.rejected_contexts)
        note = "" if acc else ": none of its presentation contexts is supported (MR, Enhanced MR, Verification)"
        log.info("association from %s to %r accepted (%d presentation context(s) accepted, %d rejected)%s",
                 _peer(assoc), assoc.acceptor.ae_title, acc, rej, note)

    def _on_rejected(self, event) -> None:
        assoc = event.assoc
        title = str(assoc.requestor.ae_title).strip()
        if self.allow_ae and title not in self.allow_ae:
            why = f"calling AE title not in --allow-ae {' '.join(self.allow_ae)}"
        else:
            why = f"{self._ae.maximum_associations} associations already open, or a user identity refused"
        log.warning("association from %s rejected (%s)", _peer(assoc), why)

    def _on_released(self, event) -> None:
        stored, refused = self._take_counts(event.assoc)
        log.info("association from %s released: %d instance(s) stored, %d refused", _peer(event.assoc),
                 stored, refused)

    def _on_aborted(self, event) -> None:
        stored, refused = self._take_counts(event.assoc)
        log.warning("association from %s aborted: %d instance(s) stored, %d refused", _peer(event.assoc),
                    stored, refused)

    def _on_echo(self, event) -> int:
        log.info("C-ECHO from %s: success", _peer(event.assoc))
        return STATUS_SUCCESS

    def _refuse(self, event, code: int, comment: str, level=logging.ERROR) -> Dataset:
        self._count(event.assoc, stored=False)
        log.log(level, "C-STORE from %s refused (0x%04X): %s", _peer(event.assoc), code, comment)
        return _status(code, comment)

    def _on_store(self, event) -> Dataset:
        with self._inflight:
            try:
                return self._store(event)
            except Exception as exc:  # a defect must not take the node down, nor be acknowledged
                log.debug("C-STORE handler error", exc_info=True)
                return self._refuse(event, STATUS_HANDLER_ERROR, f"unexpected {type(exc).__name__}: {exc}")

    def _store(self, event) -> Dataset:
        # 1. Understand the dataset (pydicom decodes lazily: any access may raise).
        try:
            ds = event.dataset
            sop_class = str(ds.get("SOPClassUID", "") or "")
            sop_uid = str(ds.get("SOPInstanceUID", "") or "")
            series_uid = str(ds.get("SeriesInstanceUID", "") or "")
            desc = str(ds.get("SeriesDescription", "") or "")
            number = ds.get("InstanceNumber", None)
            missing = [k for k in ("Rows", "Columns") if ds.get(k, None) in (None, "")]
            if not any(k in ds for k in _PIXEL_KEYWORDS):
                missing.append("PixelData")
            short = "" if missing else _pixel_shortfall(ds, str(event.context.transfer_syntax))
        except Exception as exc:
            text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            return self._refuse(event, STATUS_CANNOT_DECODE, f"dataset cannot be decoded: {text[:300]}")
        if not sop_uid:
            missing.insert(0, "SOPInstanceUID")
        if not series_uid:
            missing.insert(0, "SeriesInstanceUID")
        if missing:
            return self._refuse(event, STATUS_MISSING_ATTRIBUTE, f"missing {', '.join(missing)}")
        if short:
            return self._refuse(event, STATUS_PIXEL_DATA_SHORT, f"truncated: {short}")
        context_sop = str(event.context.abstract_syntax)
        if sop_class and sop_class != context_sop:
            return self._refuse(event, STATUS_SOP_CLASS_MISMATCH,
                                f"SOPClassUID {sop_class} sent under context {context_sop}")

        # 2. Write it, atomically and flushed, inside the output folder.
        key = safe_name(series_uid)
        try:
            dicom = confined(self.root, key, "dicom")
            tmp = confined(self.root, _INCOMING)
            dicom.mkdir(parents=True, exist_ok=True)
            tmp.mkdir(exist_ok=True)
            target = confined(self.root, key, "dicom", safe_name(sop_uid) + ".dcm")
            replaced = target.exists()
            write_atomic(target, event.encoded_dataset(include_meta=True), tmp_dir=tmp)
        except OutsideOutputError as exc:
            return self._refuse(event, STATUS_OUTSIDE_OUTPUT, f"not written: {exc}")
        except OSError as exc:
            kind = "disk full" if exc.errno in _DISK_ERRNOS else (exc.strerror or str(exc))
            return self._refuse(event, STATUS_OUT_OF_RESOURCES,
                                f"cannot write in {self.root}: {kind}")

        # 3. Only now is it acknowledged, and the series counted.
        wanted = self.config.wants(desc)
        state = self.tracker.touch(series_uid, key=key, source=dicom, description=desc, wanted=wanted,
                                   instances=0 if replaced else 1)
        self._count(event.assoc, stored=True)
        notes = []
        if state == "reopened" and wanted:
            notes.append("the series was already localized: it will be localized again when complete")
        if state == "new":
            notes.append(f"new series{f' {desc!r}' if desc else ''}, stored in {dicom}")
            if not wanted:
                notes.append("its description does not match --series-filter: stored, not localized")
        if replaced:
            notes.append("replaced an earlier copy of this instance")
        log.info("stored instance %s of series %s from %s%s", number if number is not None else "?",
                 series_uid, _peer(event.assoc), f" ({'; '.join(notes)})" if notes else "")
        return _status(STATUS_SUCCESS)
