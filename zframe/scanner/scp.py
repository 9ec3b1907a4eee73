"""``zframe listen``: a DICOM Storage SCP (pynetdicom) that stores each MR instance it is
sent and localizes each series once it is complete.

Services: MR Image Storage and Enhanced MR Image Storage (C-STORE; uncompressed and
deflated transfer syntaxes), Verification (C-ECHO), Storage Commitment Push Model
(N-ACTION answered by N-EVENT-REPORT, :mod:`.commitment`). C-STORE status, as PS3.4
Annex B.2.3 and pynetdicom's own storescp:

========  ==================================================================
``0x0000``  success: the instance is in ``OUT/<series>/dicom/`` (written and flushed),
            or the same content was already there under its SOP Instance UID
``0x0111``  refused, duplicate SOP instance: another instance is stored under this
            SOP Instance UID (the first copy is kept)
``0xA700``  refused, out of resources: the file could not be written (disk full,
            permission denied, read-only file system), or the data set is larger
            than ``--max-dataset-mb`` (once inflated); the sender may retry
``0xA701``  refused: the path would leave the output folder (a symlink in it)
``0xA900``  the dataset's SOP Class UID is not the one of its presentation context
``0xC210``  cannot understand: the dataset cannot be decoded
``0xC211``  cannot understand: unexpected error while handling it (a defect; logged)
``0xC212``  cannot understand: a required attribute is missing (SOP Instance UID,
            Series Instance UID, Rows, Columns, Pixel Data)
``0xC213``  cannot understand: uncompressed Pixel Data shorter than Rows x Columns x
            samples x bytes x frames (a transfer cut short)
========  ==================================================================

Instances are written to ``OUT/.incoming/`` first, flushed, and linked into
``OUT/<series>/dicom/<SOPInstanceUID>.dcm`` (the bytes as received, with the file meta
information pynetdicom builds from the association), never over an existing file.

Who may associate (:mod:`.access`): the called AE title must be the node's; with
``allow_ae``, only the listed calling AE titles, each from its host or network; with
TLS, over TLS (and with a CA, with a certificate it signed). Limits (:mod:`.server`):
associations and waiting connections at once, ACSE / DIMSE / network timeouts, the
largest data set.

Every refusal also counts against the completeness of its series (or, when its series
cannot be read, of every series its association carried); every association that ends
without an orderly release makes the series it was sending incomplete
(:class:`~.pipeline.SeriesTracker`). Failures carry an Error Comment (0000,0902)
saying what was wrong. Every event is one log line on the ``zframe.scanner`` logger.
"""

from __future__ import annotations

import errno
import logging
import threading
import time
from dataclasses import dataclass

from pydicom.dataset import Dataset

from ..errors import InputError
from .access import parse_allow, tls_context
from .commitment import handle_action, stored_file_finder
from .dataset import DatasetTooLarge, Received, first_difference, pixel_shortfall
from .dimse_routing import route_by_kind
from .pipeline import Node, NodeConfig
from .server import DEFAULT_LIMITS, Limits, NodeServer
from .store import OutsideOutputError, confined, safe_name, write_new
from .tracks import SeriesTracks

__all__ = [
    "ASSOCIATION_GRACE_S",
    "DEFAULT_AE_TITLE",
    "DEFAULT_PORT",
    "STATUS_CANNOT_DECODE",
    "STATUS_DUPLICATE_SOP_INSTANCE",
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
STATUS_DUPLICATE_SOP_INSTANCE = 0x0111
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
#: Seconds the node waits, when a connection closes, for pynetdicom to say whether the
#: association was released (the two are reported by different threads).
_END_SETTLE_S = 1.0

_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
_ENHANCED_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4.1"
_PIXEL_KEYWORDS = ("PixelData", "FloatPixelData", "DoubleFloatPixelData")
_INCOMING = ".incoming"  # temporary files, on the same file system as the series folders
_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT} if hasattr(errno, "EDQUOT") else {errno.ENOSPC}
_SERIES_UID_TAG = 0x0020000E


def _status(code: int, comment: str = "") -> Dataset:
    ds = Dataset()
    ds.Status = code
    if comment:
        ds.ErrorComment = comment[:64]  # LO: 64 characters
    return ds


def _peer(assoc) -> str:
    r = assoc.requestor
    title = r.ae_title or getattr(getattr(r, "primitive", None), "calling_ae_title", "") or "?"
    return f"AE {str(title).strip()!r} at {r.address}:{r.port}"


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:300]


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


@dataclass
class _Assoc:
    """What the node records about one association."""

    assoc: object
    peer: str
    stored: int = 0
    identical: int = 0
    refused: int = 0
    ended: bool = False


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
        This node's AE title (1-16 characters); associations calling another title are
        rejected ("called AE title not recognised").
    allow_ae : sequence of str
        If given, only these callers: ``AE`` (that calling AE title from anywhere) or
        ``AE@HOST`` (only from that address, network or host name); see
        :func:`.access.parse_allow`.
    limits : .server.Limits
        Associations at once, timeouts, largest data set.
    tls_cert, tls_key, tls_ca : path, optional
        Serve DICOM over TLS with this certificate and key; with ``tls_ca``, callers
        must present a certificate signed by it.

    ``start()`` binds and returns at once (the server runs in pynetdicom's threads,
    one per association); ``stop()`` stops accepting, lets open associations finish
    (:data:`ASSOCIATION_GRACE_S`), waits for writes in progress, localizes what is
    pending and returns the exit code.
    """

    def __init__(self, config: NodeConfig, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 ae_title: str = DEFAULT_AE_TITLE, allow_ae=(), *, limits: Limits = DEFAULT_LIMITS,
                 tls_cert=None, tls_key=None, tls_ca=None):
        super().__init__(config)
        from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian
        from pynetdicom import AE
        from pynetdicom.sop_class import (EnhancedMRImageStorage, MRImageStorage, StorageCommitmentPushModel,
                                          Verification)

        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise InputError(f"--port must be an integer in 0-65535, got {port!r}")
        self.host, self.port = host, port
        self.limits = limits
        self.allow = parse_allow(allow_ae)
        if (tls_cert is None) != (tls_key is None):
            raise InputError("--tls-cert and --tls-key go together (the node's certificate and its private key)")
        if tls_ca is not None and tls_cert is None:
            raise InputError("--tls-ca needs --tls-cert and --tls-key (TLS with the node's own certificate)")
        self._tls = tls_context(tls_cert, tls_key, tls_ca) if tls_cert is not None else None
        self.tls_client_auth = tls_ca is not None
        try:
            self._ae = AE(ae_title=ae_title)
        except ValueError as exc:
            raise InputError(f"--ae-title: {exc}") from None
        ae = self._ae
        # Established associations are counted by the node (_on_requested); pynetdicom's
        # own count includes connections that never associate, so it is set out of reach.
        ae.maximum_associations = 10**6
        ae.acse_timeout = limits.acse_timeout_s
        ae.dimse_timeout = limits.dimse_timeout_s
        ae.network_timeout = limits.network_timeout_s
        for sop in (MRImageStorage, EnhancedMRImageStorage):
            ae.add_supported_context(sop)
        ae.add_supported_context(Verification)
        ae.add_supported_context(StorageCommitmentPushModel, [ImplicitVRLittleEndian, ExplicitVRLittleEndian])
        self.ae_title = ae.ae_title
        self.allow_ae = tuple(self.allow.titles())
        self._server: NodeServer | None = None
        self._server_thread: threading.Thread | None = None
        self._inflight = _InFlight()
        self._assocs: dict[object, _Assoc] = {}
        self._assocs_lock = threading.Lock()
        self._stored: dict[str, object] = {}  # SOP Instance UID -> Path (this run), for storage commitment
        self._find = None
        self.tracks: SeriesTracks | None = None  # --track (made at start, in the output folder)

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) actually bound (the port is chosen by the system for port 0)."""
        if self._server is None:
            return self.host, self.port
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    @property
    def waiting_connections(self) -> int:
        """Connections open now that have not asked for an association yet."""
        return self._server.waiting() if self._server is not None else 0

    # ------------------------------------------------------------------ life cycle
    def _open(self) -> None:
        from pynetdicom import evt

        handlers = [
            (evt.EVT_C_STORE, self._on_store),
            (evt.EVT_C_ECHO, self._on_echo),
            (evt.EVT_N_ACTION, self._on_action),
            (evt.EVT_REQUESTED, self._on_requested),
            (evt.EVT_ACCEPTED, self._on_accepted),
            (evt.EVT_REJECTED, self._on_rejected),
            (evt.EVT_RELEASED, self._on_released),
            (evt.EVT_ABORTED, self._on_aborted),
            (evt.EVT_CONN_CLOSE, self._on_conn_close),
            (evt.EVT_PDU_RECV, self._on_pdu),
        ]
        ae = self._ae
        if self.config.track is not None:  # before the first association can store an instance
            self.tracks = SeriesTracks(self.config.track, self.root, self.config.tracker_kwargs())
        try:
            server = NodeServer(ae, (self.host, self.port), ae.ae_title, ae.supported_contexts, handlers,
                                limits=self.limits, allow=self.allow, tls=self._tls,
                                on_refused_host=self._on_refused_host, on_tls_failure=self._on_tls_failure)
        except PermissionError:
            raise InputError(f"--port {self.port}: permission denied on {self.host} (ports below 1024 need "
                             f"root; use e.g. --port {DEFAULT_PORT})") from None
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise InputError(f"--port {self.port}: already in use on {self.host} (another DICOM node?); "
                                 f"choose another port") from None
            raise InputError(f"cannot listen on {self.host}:{self.port} ({exc.strerror or exc}); "
                             f"check --host and --port") from None
        self._server = server
        if self.tracks is not None:
            self.tracks.start()
        self._server_thread = threading.Thread(target=server.serve_forever, name="zframe-dicom-server", daemon=True)
        self._server_thread.start()
        self._find = stored_file_finder(self.root, self._stored, safe_name)
        host, port = self.address
        c, lim = self.config, self.limits
        allowed = f", callers {self.allow} only" if self.allow else ", any calling AE title (no --allow-ae)"
        tls = (" over TLS" + (" (client certificates required)" if self.tls_client_auth else "")) if self._tls \
            else " without TLS"
        igtl = (f", poses to OpenIGTLink {c.igtl[0]}:{c.igtl[1]} as {c.igtl_name}"
                + (f" (ACK within {c.igtl_ack_s:g} s)" if c.igtl_ack_s else "")) if c.igtl else ""
        log.info("listening on %s:%d as AE %r%s%s; storing in %s; a series is due %g s after its last "
                 "instance once no open association is sending it; frame %s%s%s%s; limits: %d associations, ACSE %g s, "
                 "DIMSE %g s, network %g s, data sets up to %g MiB", host, port, self.ae_title, tls, allowed,
                 self.root, c.idle_s, c.frame, f", series matching {c.series_filter!r}" if c.series_filter else "",
                 igtl, self._track_note(), lim.max_associations, lim.acse_timeout_s, lim.dimse_timeout_s,
                 lim.network_timeout_s, lim.max_dataset_bytes / 2**20)

    def _track_note(self) -> str:
        t = self.config.track
        if t is None:
            return ""
        where = (f", updates to OpenIGTLink {t.igtl[0]}:{t.igtl[1]} as {t.igtl_name}"
                 + (" (every pose)" if t.igtl_every else " (settled poses)")) if t.igtl else ""
        return (f"; tracking every instance into OUT/<series>/track.jsonl (up to {t.max_series} series at once, "
                f"{t.queue} instances waiting at most{where})")

    def _close_input(self) -> None:
        if self._server is None:
            return
        self._server.shutdown()  # no new associations; open ones carry on for now
        self._server.close_all_waiting()
        end = time.monotonic() + ASSOCIATION_GRACE_S
        while self._server.established() and time.monotonic() < end:
            time.sleep(0.05)
        for assoc in self._server.active_associations:
            if assoc.is_established:
                log.warning("stopping: aborting the association from %s (still open after %g s); it is told "
                            "nothing more was stored", _peer(assoc), ASSOCIATION_GRACE_S)
                assoc.abort()
            self._end(assoc, bool(assoc.is_released), "the node stopped while it was open")
        busy = self._inflight.wait_idle(WRITE_GRACE_S)
        if busy:
            log.error("stopping: %d instance write(s) still in progress after %g s", busy, WRITE_GRACE_S)
        if self.tracks is not None:
            self.tracks.close()

    def _recover(self) -> None:
        """Series stored by an earlier run without an up-to-date result: localize them
        (their pose is not sent: it may be stale)."""
        import pydicom

        root = self.root
        incoming = root / _INCOMING
        if incoming.is_dir() and not incoming.is_symlink():
            left = [p for p in incoming.iterdir() if p.name.endswith(".part") or p.name.startswith(".inflate-")]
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
            self._recovered(uid, series_dir, {f.name: f for f in files}, desc, key=series_dir.name, source=dicom,
                            what="stored by an earlier run")

    def _tick(self) -> None:
        self._reap()
        super()._tick()

    # ------------------------------------------------------------------ associations
    def _record(self, assoc) -> _Assoc:
        with self._assocs_lock:
            rec = self._assocs.get(assoc)
            if rec is None:
                rec = self._assocs[assoc] = _Assoc(assoc, _peer(assoc))
            return rec

    def _end(self, assoc, clean: bool, reason: str) -> None:
        """Association ``assoc`` is over (once): its counts logged, its series told."""
        with self._assocs_lock:
            rec = self._assocs.get(assoc)
            if rec is None or rec.ended:
                return
            rec.ended = True
            del self._assocs[assoc]
        tainted, cleared = self.tracker.association_ended(
            assoc, clean, f"the association from {rec.peer} that was sending it ended without release ({reason})")
        counts = (f"{rec.stored} instance(s) stored, {rec.identical} identical cop(ies) of stored ones, "
                  f"{rec.refused} refused")
        if clean:
            log.info("association from %s released: %s", rec.peer, counts)
        else:
            log.warning("association from %s ended without release (%s): %s", rec.peer, reason, counts)
        for uid in tainted:
            log.warning("series %s: INCOMPLETE: its association from %s ended without release while sending it "
                        "(%s); its pose will not be sent unless the series is sent again over an association that "
                        "is released", uid, rec.peer, reason)
        for uid in cleared:
            log.info("series %s: sent again over an association that was released: the earlier incomplete "
                     "transfer no longer counts; it will be localized again", uid)

    def _reap(self) -> None:
        """Associations whose thread ended without an event the node saw."""
        with self._assocs_lock:
            dead = [rec for rec in self._assocs.values() if not rec.assoc.is_alive()]
        for rec in dead:
            self._end(rec.assoc, bool(rec.assoc.is_released), "the connection ended")

    def _abort_reason(self, assoc) -> str:
        over = self._server.abort_reason(assoc) if self._server is not None else ""
        if over:
            return f"the node aborted it: {over}"
        try:
            if assoc.dul.idle_timer_expired():
                return f"silent for more than {self.limits.network_timeout_s:g} s (--network-timeout-s): aborted"
        except Exception:
            pass
        if getattr(assoc, "_sent_abort", False):
            return "aborted by the node"
        return "A-ABORT from the sender, or the connection was lost"

    def _on_refused_host(self, address) -> None:
        log.warning("connection from %s:%s refused: no --allow-ae entry allows that address (%s)", address[0],
                    address[1], self.allow)

    def _on_tls_failure(self, address, exc) -> None:
        log.warning("connection from %s:%s closed: TLS handshake failed (%s)%s", address[0], address[1],
                    _first_line(exc), " (a client certificate signed by --tls-ca is required)"
                    if self.tls_client_auth else "")

    def _on_requested(self, event) -> None:
        assoc = event.assoc
        try:
            self._server.forget(assoc.dul.socket.socket)
        except Exception:
            pass
        rq = assoc.requestor.primitive
        calling = str(getattr(rq, "calling_ae_title", "") or "").strip()
        called = str(getattr(rq, "called_ae_title", "") or "").strip()
        address = str(assoc.requestor.address)
        where = f"AE {calling!r} at {address}:{assoc.requestor.port}"
        reject, why = None, ""
        if called != self.ae_title.strip():
            reject, why = (0x01, 0x01, 0x07), f"it called AE {called!r}; this node is {self.ae_title!r}"
        elif not self.allow.allows(calling, address):
            titles = [e for e in self.allow if e.ae_title == calling]
            why = (f"AE {calling!r} is allowed only from {', '.join(e.text.split('@', 1)[1] for e in titles)}"
                   if titles else f"calling AE title not in --allow-ae {self.allow}")
            reject = (0x01, 0x01, 0x03)
        elif self._server.established() >= self.limits.max_associations:
            reject = (0x02, 0x03, 0x02)
            why = f"{self.limits.max_associations} associations already open (--max-associations); try again"
        if reject is None:
            self._record(assoc)
            return
        assoc.acse.send_reject(*reject)
        log.warning("association from %s rejected (%s)", where, why)
        end = time.monotonic() + 1.0  # let the A-ASSOCIATE-RJ go out before the connection is closed
        while assoc.dul.state_machine.current_state not in ("Sta13", "Sta1") and time.monotonic() < end:
            time.sleep(0.005)

    def _on_accepted(self, event) -> None:
        assoc = event.assoc
        if not route_by_kind(assoc):  # the storage commitment report's response is never taken by the reactor
            log.warning("this pynetdicom's DIMSE queue is not the one zframe.scanner.dimse_routing knows: "
                        "a storage commitment report's response may be lost under load")
        rec = self._record(assoc)
        rec.peer = _peer(assoc)
        acc = len(assoc.accepted_contexts)
        rej = len(assoc.rejected_contexts)
        note = "" if acc else ": none of its presentation contexts is supported (MR, Enhanced MR, Verification)"
        tls = ""
        sock = getattr(assoc.dul.socket, "socket", None)
        if hasattr(sock, "version") and callable(sock.version):
            cert = sock.getpeercert() if self.tls_client_auth else None
            subject = ""
            if cert:
                subject = ", ".join("=".join(x) for rdn in cert.get("subject", ()) for x in rdn)
            tls = f" over {sock.version()}" + (f", client certificate {subject}" if subject else "")
        log.info("association from %s to %r accepted%s (%d presentation context(s) accepted, %d rejected)%s",
                 rec.peer, assoc.acceptor.ae_title, tls, acc, rej, note)

    def _on_rejected(self, event) -> None:
        log.warning("association from %s rejected by pynetdicom (its request could not be accepted)",
                    _peer(event.assoc))

    def _on_released(self, event) -> None:
        self._end(event.assoc, True, "")

    def _on_aborted(self, event) -> None:
        self._end(event.assoc, False, self._abort_reason(event.assoc))

    def _on_conn_close(self, event) -> None:
        assoc = event.assoc
        end = time.monotonic() + _END_SETTLE_S
        while not (assoc.is_released or assoc.is_aborted) and time.monotonic() < end and assoc in self._assocs:
            time.sleep(0.01)
        over = self._server.abort_reason(assoc) if self._server is not None else ""
        if assoc.is_released and not over:
            self._end(assoc, True, "")
        else:
            self._end(assoc, False, self._abort_reason(assoc) if assoc.is_aborted or over else
                      "the connection closed without a release")

    def _on_pdu(self, event) -> None:
        if self._server is not None:
            self._server.count_pdu(event.assoc, event.pdu)

    def _on_echo(self, event) -> int:
        log.info("C-ECHO from %s: success", _peer(event.assoc))
        return STATUS_SUCCESS

    def _on_action(self, event):
        return handle_action(event, self._find, _peer(event.assoc))

    # ------------------------------------------------------------------ C-STORE
    def _refuse(self, event, code: int, comment: str, *, series: str = "", sop: str = "", key: str = "",
                description: str = "", level=logging.ERROR, conflict: bool = False) -> Dataset:
        assoc = event.assoc
        self._record(assoc).refused += 1
        where = f" (series {series})" if series else ""
        log.log(level, "C-STORE from %s refused (0x%04X)%s: %s", _peer(assoc), code, where, comment)
        if series:
            kind = "conflict" if conflict else "refused"
            ident = safe_name(sop) + ".dcm" if sop else f"unnamed-{id(event)}"  # the file it would be
            what = f"instance {sop}" if sop else "an instance without SOP Instance UID"
            reason = (f"{what} was sent again with other content (refused; the stored copy is kept)" if conflict
                      else f"{what} was refused (0x{code:04X}: {comment})")
            self.tracker.problem(series, kind, ident, reason, change=not conflict, key=key or safe_name(series),
                                 source=self.root / (key or safe_name(series)) / "dicom", description=description,
                                 wanted=self.config.wants(description), via=assoc)
        else:
            marked = self.tracker.unattributed(
                assoc, f"an instance refused on an association that carried it could not be attributed to a series "
                       f"(0x{code:04X}: {comment}); it may have belonged to this one")
            for uid in marked:
                log.warning("series %s: INCOMPLETE: an instance refused on the same association (0x%04X) may "
                            "belong to it", uid, code)
        return _status(code, comment)

    def _on_store(self, event) -> Dataset:
        with self._inflight:
            try:
                return self._store(event)
            except Exception as exc:  # a defect must not take the node down, nor be acknowledged
                log.debug("C-STORE handler error", exc_info=True)
                return self._refuse(event, STATUS_HANDLER_ERROR, f"unexpected {type(exc).__name__}: {exc}")

    def _salvage_series(self, rx) -> tuple[str, str]:
        """(SeriesInstanceUID, SOPInstanceUID) read from the start of a data set that cannot be
        decoded whole ("" for what cannot be read)."""
        from pydicom.filereader import read_dataset

        try:
            ts = rx.transfer_syntax
            src = rx._source()
            ds = read_dataset(src, ts.is_implicit_VR and not ts.is_deflated, ts.is_little_endian or ts.is_deflated,
                              stop_when=lambda tag, vr, length: tag > _SERIES_UID_TAG)
            return str(ds.get("SeriesInstanceUID", "") or ""), str(ds.get("SOPInstanceUID", "") or "")
        except Exception:
            return "", ""

    def _store(self, event) -> Dataset:
        assoc = event.assoc
        ts = str(event.context.transfer_syntax)
        incoming = confined(self.root, _INCOMING)
        incoming.mkdir(exist_ok=True)
        buffer = event.request.DataSet.getbuffer()
        # 1. Understand the dataset, within the size bound (pydicom decodes lazily: any access may raise).
        try:
            rx = Received(buffer, ts, self.limits.max_dataset_bytes, incoming)
        except DatasetTooLarge as exc:
            return self._refuse(event, STATUS_OUT_OF_RESOURCES, f"refused: {exc}")
        except (ValueError, OSError) as exc:
            return self._refuse(event, STATUS_CANNOT_DECODE, f"dataset cannot be decoded: {_first_line(exc)}")
        with rx:
            try:
                ds = rx.header()
                sop_class = str(ds.get("SOPClassUID", "") or "")
                sop_uid = str(ds.get("SOPInstanceUID", "") or "")
                series_uid = str(ds.get("SeriesInstanceUID", "") or "")
                desc = str(ds.get("SeriesDescription", "") or "")
                number = ds.get("InstanceNumber", None)
                missing = [k for k in ("Rows", "Columns") if ds.get(k, None) in (None, "")]
                if not any(k in ds for k in _PIXEL_KEYWORDS):
                    missing.append("PixelData")
                short = "" if missing else pixel_shortfall(ds, ts)
            except Exception as exc:
                series_uid, sop_uid = self._salvage_series(rx)
                return self._refuse(event, STATUS_CANNOT_DECODE, f"dataset cannot be decoded: {_first_line(exc)}",
                                    series=series_uid, sop=sop_uid)
            key = safe_name(series_uid) if series_uid else ""
            attributed = {"series": series_uid, "sop": sop_uid, "key": key, "description": desc}
            if not sop_uid:
                missing.insert(0, "SOPInstanceUID")
            if not series_uid:
                missing.insert(0, "SeriesInstanceUID")
            if missing:
                return self._refuse(event, STATUS_MISSING_ATTRIBUTE, f"missing {', '.join(missing)}", **attributed)
            if short:
                return self._refuse(event, STATUS_PIXEL_DATA_SHORT, f"truncated: {short}", **attributed)
            context_sop = str(event.context.abstract_syntax)
            if sop_class and sop_class != context_sop:
                return self._refuse(event, STATUS_SOP_CLASS_MISMATCH,
                                    f"SOPClassUID {sop_class} sent under context {context_sop}", **attributed)

            # 2. Write it, atomically and flushed, inside the output folder, never over another copy.
            try:
                dicom = confined(self.root, key, "dicom")
                dicom.mkdir(parents=True, exist_ok=True)
                target = confined(self.root, key, "dicom", safe_name(sop_uid) + ".dcm")
                from pynetdicom.dsutils import encode_file_meta

                head = b"\x00" * 128 + b"DICM" + encode_file_meta(event.file_meta)
                created = write_new(target, [head, buffer], tmp_dir=incoming)
            except OutsideOutputError as exc:
                return self._refuse(event, STATUS_OUTSIDE_OUTPUT, f"not written: {exc}", **attributed)
            except OSError as exc:
                kind = "disk full" if exc.errno in _DISK_ERRNOS else (exc.strerror or str(exc))
                return self._refuse(event, STATUS_OUT_OF_RESOURCES, f"cannot write in {self.root}: {kind}",
                                    **attributed)
            if not created:
                return self._duplicate(event, rx, target, attributed, number)

        # 3. Only now is it acknowledged, and the series counted.
        wanted = self.config.wants(desc)
        self._stored[sop_uid] = target
        state = self.tracker.touch(series_uid, key=key, source=dicom, description=desc, wanted=wanted,
                                   file=(target.name, target), via=assoc)
        self._record(assoc).stored += 1
        if self.tracks is not None and wanted:
            self.tracks.offer(series_uid, key, target)  # (queued: the response never waits for the tracker)
        notes = []
        if state == "reopened" and wanted:
            notes.append("the series was already localized: a new revision will be made when it is complete")
        if state == "new":
            notes.append(f"new series{f' {desc!r}' if desc else ''}, stored in {dicom}")
            if not wanted:
                notes.append("its description does not match --series-filter: stored, not localized")
        log.info("stored instance %s of series %s from %s%s", number if number is not None else "?",
                 series_uid, _peer(assoc), f" ({'; '.join(notes)})" if notes else "")
        return _status(STATUS_SUCCESS)

    def _duplicate(self, event, rx, target, attributed, number) -> Dataset:
        """An instance already stored under this SOP Instance UID: the same content is a
        success (nothing changes), other content is refused (the first copy is kept)."""
        import pydicom

        series_uid, sop_uid = attributed["series"], attributed["sop"]
        try:
            stored = pydicom.dcmread(target)
            new = rx.full()
            diff = first_difference(stored, new)
        except Exception as exc:
            diff = f"(cannot compare: {_first_line(exc)})"
        if diff is None:
            self.tracker.carry(series_uid, event.assoc)
            self._record(event.assoc).identical += 1
            log.info("instance %s of series %s from %s: already stored, same content (nothing changes)",
                     number if number is not None else "?", series_uid, _peer(event.assoc))
            return _status(STATUS_SUCCESS)
        return self._refuse(event, STATUS_DUPLICATE_SOP_INSTANCE,
                            f"SOP Instance UID {sop_uid} is stored with other content ({diff} differs); "
                            f"the first copy is kept", conflict=True, **attributed)
