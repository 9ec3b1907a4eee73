"""An OpenIGTLink server that receives IMAGE messages (``zframe track --igtl-listen PORT``).

Scanner bridges and 3D Slicer push images as OpenIGTLink IMAGE messages; each carries
its placement: the 3x3 axis matrix (columns: the i, j, k axes times their spacing) and
the image *centre*, in RAS or LPS (pyigtl's and the protocol's convention; the origin
is the centre minus half the extent along each axis). One message may hold one slice
or several (``k`` > 1). The slice thickness is the k axis's spacing unless
``slice_thickness_mm`` is given (or the message's metadata hold ``SliceThickness``).

Every message is checked before it is used, and a bad one costs a log line, never the
server: an unknown or vector scalar type, a size that does not match the data, a
subvolume, a missing (all-zero), singular or sheared matrix, a CRC mismatch, a body
larger than ``max_body_bytes`` (the connection is closed: the stream cannot be trusted
past it), a sender that disconnects or stalls mid-message. Other message types
(STATUS, GET_*, TRANSFORM, ...) are ignored.

Received images wait in a bounded queue (``queue_size`` images, ``max_queue_bytes`` of
pixels); when the tracker falls behind, the **oldest** waiting image is dropped, counted
and logged, so the socket is always read (never blocked by the tracker) and the pose is
as fresh as the tracker can make it. An image of more voxels than the loaders' limit
(``zframe.io.MAX_VOXELS``) is refused before it is decoded, and at most
``max_connections`` senders are served at once, so memory stays bounded. The listening socket binds ``127.0.0.1`` by default.
"""

from __future__ import annotations

import collections
import logging
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .images import SliceGeometry

__all__ = ["ImageServer", "ReceivedImage", "decode_image"]

log = logging.getLogger("zframe.tracking")

_HEADER = struct.Struct("> H 12s 20s I I Q Q")  # version, type, device, time s, time frac, body size, CRC
_IMAGE_HEAD = struct.Struct("> H B B B B H H H 12f H H H H H H")  # 72 bytes
#: OpenIGTLink IMAGE scalar types (the protocol's codes) zframe reads.
SCALAR_TYPES = {2: np.int8, 3: np.uint8, 4: np.int16, 5: np.uint16, 6: np.int32, 7: np.uint32, 10: np.float32,
                11: np.float64}
#: A message body larger than this is refused and its connection closed (bytes): a
#: 1024 x 1024 x 16 float64 image is 128 MiB; more is not an image the tracker can use
#: in real time, and buffering it would let one sender exhaust memory.
MAX_BODY_BYTES = 128 * 1024 * 1024
#: A sender that sends nothing for this long in the middle of a message is dropped, s.
BODY_TIMEOUT_S = 5.0
#: Images waiting in the queue hold at most this many bytes (their float32 pixels):
#: beyond it the oldest are dropped as when the queue is full, so a flood of large
#: images cannot exhaust memory (256 MiB: 32 waiting images of 1024 x 1024 x 2).
MAX_QUEUE_BYTES = 256 * 1024 * 1024
#: Largest pixel magnitude accepted: MR grey levels are far below it; beyond it (up to
#: float32's 3.4e38) differences between pixels overflow, and such values come from a
#: scalar type or byte order that does not match the data.
MAX_ABS_PIXEL = 1e30
#: Smallest image side accepted, pixels (the blob detector's 3 x 3 minimum).
MIN_IMAGE_SIDE = 3
#: Senders connected at once; one more is closed at once with a log line (each holds a
#: thread and up to ``max_body_bytes`` of a message being received). 8: a scanner
#: bridge, Slicer and a few tools.
MAX_CONNECTIONS = 8


@dataclass(frozen=True, eq=False)
class ReceivedImage:
    """One IMAGE message, decoded: pixels ``(n, rows, cols)`` float32, one geometry per
    slice (LPS), the message's timestamp (s since 1970), device name, and when its last
    byte arrived (``time.perf_counter()``)."""

    pixels: np.ndarray
    geometries: list
    time_s: float
    device: str
    received_at: float
    peer: str = ""
    sequence: int = 0


def _log_safe(raw: bytes) -> str:
    """A name from the network (message type, device) as printable ASCII: any other byte
    as ``\\xNN`` (a backslash doubled), so a newline or an ANSI escape in it cannot forge
    or hide a log line."""
    return "".join(chr(b) if 0x20 <= b < 0x7F and b != 0x5C else ("\\\\" if b == 0x5C else f"\\x{b:02x}")
                   for b in raw)


def _ts(sec: int, frac: int) -> float:
    return sec + frac / 2.0**32


def decode_image(header: dict, body: bytes, slice_thickness_mm: float | None = None,
                 max_voxels: int | None = None) -> tuple:
    """``(pixels (n, rows, cols) float32, [SliceGeometry per slice])`` of an IMAGE body.

    ``max_voxels``: the most voxels an image may have (default: the loaders' limit,
    ``zframe.io.MAX_VOXELS`` or ``ZFRAME_MAX_VOXELS``), checked before any is decoded.

    Raises :class:`~zframe.errors.InputError` naming what is wrong.
    """
    from ..io._common import MAX_VOXELS_ENV, _voxel_limit

    limit = _voxel_limit(max_voxels)
    version = header["version"]
    meta = {}
    start, end = 0, len(body)
    if version >= 2:
        if len(body) < 12:
            raise InputError("IMAGE body shorter than the version-2 extended header")
        ext_size, meta_head, meta_body, _msg_id = struct.unpack("> H H I I", body[:12])
        start = ext_size
        end = len(body) - (meta_head + meta_body)
        if not (12 <= start <= end):
            raise InputError(f"IMAGE extended header sizes ({ext_size}, {meta_head}, {meta_body}) do not fit the "
                             f"{len(body)}-byte body")
        meta = _metadata(body[end:], meta_head)
    content = body[start:end]
    if len(content) < _IMAGE_HEAD.size:
        raise InputError(f"IMAGE content is {len(content)} bytes, shorter than its {_IMAGE_HEAD.size}-byte header")
    v = _IMAGE_HEAD.unpack(content[:_IMAGE_HEAD.size])
    _ver, comps, stype, endian, coord = v[0:5]
    size = np.array(v[5:8], int)  # i, j, k
    mat = np.array(v[8:20], float)
    sub_off, sub_size = v[20:23], np.array(v[23:26], int)
    if comps != 1:
        raise InputError(f"IMAGE with {comps} components per voxel (a vector or colour image); send one grey level")
    if stype not in SCALAR_TYPES:
        raise InputError(f"IMAGE scalar type {stype} is not supported (int8..uint32, float32, float64: "
                         f"{sorted(SCALAR_TYPES)})")
    if endian not in (1, 2):
        raise InputError(f"IMAGE endianness code {endian} is neither 1 (big) nor 2 (little)")
    if coord not in (1, 2):
        raise InputError(f"IMAGE coordinate system code {coord} is neither 1 (RAS) nor 2 (LPS)")
    if (size < 1).any():
        raise InputError(f"IMAGE size {size.tolist()} has an empty axis")
    if min(size[0], size[1]) < MIN_IMAGE_SIDE:
        raise InputError(f"IMAGE of {size[0]}x{size[1]} pixels per slice: too small to show a tube (at least "
                         f"{MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE})")
    if tuple(sub_off) != (0, 0, 0) or (sub_size != size).any():
        raise InputError(f"IMAGE holds a subvolume (offset {list(sub_off)}, size {sub_size.tolist()} of "
                         f"{size.tolist()}); send whole images")
    if int(np.prod(size)) > limit:
        raise InputError(f"IMAGE of {size[0]}x{size[1]}x{size[2]} = {int(np.prod(size)):,} voxels, more than "
                         f"zframe's limit of {limit:,} (raise {MAX_VOXELS_ENV} if such images are real)")
    dtype = np.dtype(SCALAR_TYPES[stype]).newbyteorder(">" if endian == 1 else "<")
    n_bytes = int(np.prod(size)) * dtype.itemsize
    data = content[_IMAGE_HEAD.size:]
    if len(data) != n_bytes:
        raise InputError(f"IMAGE of {size[0]}x{size[1]}x{size[2]} {dtype.name} needs {n_bytes} bytes of pixel data, "
                         f"the message holds {len(data)}")
    if not np.isfinite(mat).all():
        raise InputError("IMAGE matrix holds NaN or infinite values")
    axes = np.column_stack([mat[0:3], mat[3:6], mat[6:9]])  # columns: i, j, k axes (times spacing)
    if not np.any(axes):
        raise InputError("IMAGE has no placement (an all-zero matrix): the image cannot be put in the scanner's space")
    centre = mat[9:12]
    with np.errstate(over="ignore", invalid="ignore"):  # an absurd placement is refused below, by name
        origin = centre - axes @ ((size - 1) / 2.0)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = axes, origin
    if coord == 1:  # RAS -> LPS
        m = np.diag([-1.0, -1.0, 1.0, 1.0]) @ m
    thickness = slice_thickness_mm
    if thickness is None and "SliceThickness" in meta:
        try:
            thickness = float(meta["SliceThickness"])
        except ValueError:
            raise InputError(f"IMAGE metadata SliceThickness {meta['SliceThickness']!r} is not a number") from None
    geos = [SliceGeometry.from_ijk_to_lps(m, thickness, k=k) for k in range(int(size[2]))]
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32's range -> inf -> zeroed below
        pixels = np.frombuffer(data, dtype=dtype).reshape(int(size[2]), int(size[1]), int(size[0])).astype(np.float32)
    if not np.isfinite(pixels).all():
        pixels = np.where(np.isfinite(pixels), pixels, 0.0).astype(np.float32)
    peak = float(np.abs(pixels).max())
    if peak > MAX_ABS_PIXEL:
        raise InputError(f"IMAGE pixel values reach {peak:.3g}, beyond any grey level ({MAX_ABS_PIXEL:g}): "
                         "the scalar type or byte order does not match the data")
    return pixels, geos


def _metadata(raw: bytes, head_size: int) -> dict:
    out = {}
    try:
        (count,) = struct.unpack("> H", raw[:2])
        pos = 2 + 8 * count
        for i in range(count):
            klen, _enc, vlen = struct.unpack("> H H I", raw[2 + 8 * i: 10 + 8 * i])
            key = raw[pos:pos + klen].decode("utf-8", "replace")
            pos += klen
            out[key] = raw[pos:pos + vlen].decode("utf-8", "replace")
            pos += vlen
    except struct.error:
        return {}
    return out


class ImageServer:
    """Receive IMAGE messages on ``host:port`` into a bounded queue (module docstring).

    Use ``with ImageServer(port) as server:`` (or :meth:`start` / :meth:`stop`), then
    :meth:`get` the images in arrival order.
    """

    def __init__(self, port: int, host: str = "127.0.0.1", queue_size: int = 32,
                 slice_thickness_mm: float | None = None, max_body_bytes: int = MAX_BODY_BYTES,
                 body_timeout_s: float = BODY_TIMEOUT_S, max_queue_bytes: int = MAX_QUEUE_BYTES,
                 max_connections: int = MAX_CONNECTIONS, max_voxels: int | None = None):
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise InputError(f"--igtl-listen: port must be an integer in 0-65535, got {port!r}")
        if not (isinstance(queue_size, int) and queue_size >= 1):
            raise InputError(f"queue size must be a positive integer, got {queue_size!r}")
        self.host, self._port = host, port
        self.queue_size = queue_size
        self.slice_thickness_mm = slice_thickness_mm
        self.max_body_bytes = int(max_body_bytes)
        self.body_timeout_s = float(body_timeout_s)
        self.max_queue_bytes = int(max_queue_bytes)
        self.max_connections = int(max_connections)
        self.max_voxels = max_voxels
        self._queued_bytes = 0
        self._queue: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: set = set()
        #: Counters: images queued, dropped (queue full), messages refused, connections.
        self.received = 0
        self.dropped = 0
        self.rejected = 0
        self.connections = 0
        self._seq = 0

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> int:
        return self._sock.getsockname()[1] if self._sock is not None else self._port

    def start(self) -> ImageServer:
        try:
            sock = socket.create_server((self.host, self._port), reuse_port=False)
        except OSError as exc:
            raise InputError(f"--igtl-listen {self.host}:{self._port}: cannot listen ({exc.strerror or exc}); "
                             "is the port in use?") from None
        sock.settimeout(0.2)
        self._sock = sock
        t = threading.Thread(target=self._accept_loop, name="zframe-igtl-accept", daemon=True)
        t.start()
        self._threads.append(t)
        log.info("listening for OpenIGTLink IMAGE messages on %s:%d", self.host, self.port)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        for c in list(self._conns):
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for t in self._threads:
            t.join(2.0)
        with self._cond:
            self._cond.notify_all()

    def __enter__(self):
        return self if self._sock is not None else self.start()  # (already started: just managed)

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ queue
    def get(self, timeout_s: float | None = None) -> ReceivedImage | None:
        """The oldest waiting image, or None after ``timeout_s`` (or when stopped)."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                if self._stop.is_set():
                    return None
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left if left is not None else 0.5)
            item = self._queue.popleft()
            self._queued_bytes -= item.pixels.nbytes
            return item

    @property
    def waiting(self) -> int:
        with self._cond:
            return len(self._queue)

    def _put(self, item: ReceivedImage) -> None:
        with self._cond:
            while self._queue and (len(self._queue) >= self.queue_size
                                   or self._queued_bytes + item.pixels.nbytes > self.max_queue_bytes):
                old = self._queue.popleft()
                self._queued_bytes -= old.pixels.nbytes
                self.dropped += 1
                log.warning("the tracker is behind: dropped the oldest waiting image (%s #%d; %d dropped so far)",
                            old.device, old.sequence, self.dropped)
            self._queue.append(item)
            self._queued_bytes += item.pixels.nbytes
            self.received += 1
            self._cond.notify_all()

    # ------------------------------------------------------------------ network
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, addr = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            peer = f"{addr[0]}:{addr[1]}"
            open_now = sum(1 for c in list(self._conns) if c.fileno() != -1)  # (readers discard their own)
            if open_now >= self.max_connections:
                log.warning("OpenIGTLink sender %s refused: %d senders are connected already (the most at once)",
                            peer, open_now)
                try:
                    conn.close()
                except OSError:
                    pass
                continue
            self.connections += 1
            log.info("OpenIGTLink sender connected from %s", peer)
            t = threading.Thread(target=self._read_loop, args=(conn, peer), name=f"zframe-igtl-{peer}", daemon=True)
            self._conns.add(conn)
            t.start()
            self._threads.append(t)

    def _recv_exact(self, conn, n: int, peer: str, what: str) -> bytes | None:
        buf = bytearray()
        last = time.monotonic()
        while len(buf) < n:
            if self._stop.is_set():
                return None
            try:
                chunk = conn.recv(min(n - len(buf), 1 << 20))
            except TimeoutError:
                if buf and time.monotonic() - last > self.body_timeout_s:
                    log.warning("%s stalled in the middle of a %s (%d of %d bytes for %.0f s): connection closed",
                                peer, what, len(buf), n, self.body_timeout_s)
                    return None
                if not buf and what != "message header":
                    if time.monotonic() - last > self.body_timeout_s:
                        log.warning("%s sent a header but no body for %.0f s: connection closed", peer,
                                    self.body_timeout_s)
                        return None
                continue
            except OSError as exc:
                log.warning("%s: connection lost (%s)", peer, exc.strerror or exc)
                return None
            if not chunk:
                if buf or what != "message header":
                    log.warning("%s disconnected in the middle of a %s (%d of %d bytes): message dropped",
                                peer, what, len(buf), n)
                else:
                    log.info("OpenIGTLink sender %s disconnected", peer)
                return None
            buf += chunk
            last = time.monotonic()
        return bytes(buf)

    def _read_loop(self, conn: socket.socket, peer: str) -> None:
        import pyigtl.messages as pm

        conn.settimeout(0.2)
        try:
            while not self._stop.is_set():
                raw = self._recv_exact(conn, _HEADER.size, peer, "message header")
                if raw is None:
                    return
                version, mtype, dev, sec, frac, size, crc = _HEADER.unpack(raw)
                mtype = _log_safe(mtype.rstrip(b"\0 "))
                dev = _log_safe(dev.rstrip(b"\0 "))
                if size > self.max_body_bytes:
                    self.rejected += 1
                    log.warning("%s: a %s message '%s' claims a %d-byte body, more than %d: connection closed "
                                "(the stream cannot be followed past it)", peer, mtype, dev, size,
                                self.max_body_bytes)
                    return
                body = self._recv_exact(conn, size, peer, f"{mtype} message body") if size else b""
                if body is None:
                    return
                arrived = time.perf_counter()
                if mtype != "IMAGE":
                    log.debug("%s: ignored a %s message '%s'", peer, mtype, dev)
                    continue
                self._seq += 1
                if pm.CRC64(body) != crc:
                    self.rejected += 1
                    log.warning("%s: IMAGE '%s' #%d has a CRC mismatch: dropped", peer, dev, self._seq)
                    continue
                try:
                    pixels, geos = decode_image({"version": version}, body, self.slice_thickness_mm,
                                                self.max_voxels)
                except InputError as exc:
                    self.rejected += 1
                    log.warning("%s: IMAGE '%s' #%d refused: %s", peer, dev, self._seq, exc)
                    continue
                self._put(ReceivedImage(pixels, geos, _ts(sec, frac), dev, arrived, peer, self._seq))
        finally:
            self._conns.discard(conn)
            try:
                conn.close()
            except OSError:
                pass
