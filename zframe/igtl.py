"""Send the Z-frame pose to an OpenIGTLink server (3D Slicer's OpenIGTLinkIF, a robot
controller) as a TRANSFORM message.

The message carries ``frame_to_ras``: the 4x4 matrix mapping Z-frame coordinates (mm) to
patient RAS (mm), the convention Slicer uses for a linear transform node's
"to parent" matrix; received in Slicer it becomes a transform node named after the
message (``ZFrameToScanner`` by default) that can be applied to the frame model.

Why not :class:`pyigtl.OpenIGTLinkClient`: it connects in a background thread that
retries forever (so "nothing listens" never becomes an error), uses a 10 ms connect
timeout (too short for a real network), prints tracebacks and silently drops a message
whose send fails, and its ``send_message(wait=True)`` has no timeout. Here pyigtl encodes
the message (header, CRC-64, body) and a plain blocking socket delivers it, so every
failure becomes one :class:`IgtlError` with a clear message, within ``timeout_s``.

:func:`send_transform` opens one connection per message. A node that sends pose after
pose (``zframe listen``) uses :class:`IgtlLink`, one lasting connection as robot
controllers expect: pyigtl's own ``OpenIGTLinkServer``, for one, serves a single client
connection and never reads a second one. The link reconnects when the receiver closed
the connection (it restarted), and it reads what the receiver sends back, so that it
can wait for the robot's acknowledgement: MRI robot controllers echo the pose they
received as a TRANSFORM named ``ACK_<name>``, which must equal what was sent
(:data:`ACK_TOLERANCE`); a different matrix, or none within the wait, is an
:class:`IgtlAckError`.
"""

from __future__ import annotations

import select
import socket
import struct
import threading
import time

import numpy as np
import pyigtl

from .errors import InputError
from .transform import RigidTransform

__all__ = [
    "ACK_PREFIX",
    "ACK_TOLERANCE",
    "DEFAULT_NAME",
    "DELIVERY_GRACE_S",
    "DEFAULT_PORT",
    "IgtlAckError",
    "IgtlError",
    "IgtlLink",
    "ack_name",
    "check_device_name",
    "parse_host_port",
    "resolve_network_target",
    "send_transform",
]

#: Port 3D Slicer's OpenIGTLinkIF server listens on by default.
DEFAULT_PORT = 18944
#: Default device (message) name of the pose.
DEFAULT_NAME = "ZFrameToScanner"

_MAX_NAME_BYTES = 20  # OpenIGTLink header: 20-byte device name field
# After sending, read (and discard) what the server sends us for at most this long:
# closing a socket with unread incoming data makes the OS send a TCP reset, and a reset
# can make the server drop our message before it has read it.
_DRAIN_S = 0.5
_DRAIN_QUIET_S = 0.05
_HEADER_BYTES = 58  # OpenIGTLink header: version, type, device name, timestamp, body size, CRC
# A message body larger than this from the receiver is not OpenIGTLink we can use (a
# stream of garbage would otherwise make us wait for, and buffer, gigabytes).
_MAX_BODY_BYTES = 64 * 1024 * 1024

#: Seconds a connection must stay open (not reset) after the receiver's TCP acknowledged a
#: message sent without ``wait_ack_s`` before the message counts as delivered: a receiver
#: that accepted the connection and closes it without reading resets it, at once.
DELIVERY_GRACE_S = 0.25

#: Device-name prefix of the receiver's echo of a pose (``ACK_ZFrameToScanner``).
ACK_PREFIX = "ACK_"
#: Largest difference allowed between any of the 12 transmitted entries of the echoed
#: matrix and the matrix as sent on the wire (float32): rotation entries are unitless,
#: translation entries mm. An honest echo of float32 values is exact; anything larger
#: means the robot holds a different pose.
ACK_TOLERANCE = 1e-6


class IgtlError(InputError, ConnectionError):
    """The pose could not be delivered to the OpenIGTLink server.

    A :class:`~zframe.errors.InputError` (so the CLI reports it in one line and exits
    with 2) and a :class:`ConnectionError` (so robot code can catch network failures
    the usual way).
    """


class IgtlAckError(IgtlError):
    """The pose was sent but the receiver did not confirm it: no ``ACK_<name>`` echo
    within the wait, the connection closed first, or the echoed matrix differs from the
    one sent by more than :data:`ACK_TOLERANCE`. Do not move the robot on this pose."""


def parse_host_port(text: str, flag: str = "--igtl") -> tuple[str, int]:
    """Split ``"HOST:PORT"`` (the argument of ``flag``, ``--igtl`` by default) into ``(host, port)``.

    IPv6 addresses go in brackets, ``"[::1]:18944"``.

    Raises
    ------
    InputError
        Missing host or port, a port that is not an integer in 1-65535.

    Examples
    --------
    >>> parse_host_port("localhost:18944")
    ('localhost', 18944)
    >>> parse_host_port("[::1]:18945")
    ('::1', 18945)
    >>> parse_host_port("localhost")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    zframe.errors.InputError: --igtl expects HOST:PORT, e.g. localhost:18944 ..., got 'localhost'
    """
    raw = str(text).strip()
    example = f"e.g. localhost:{DEFAULT_PORT} (Slicer's default port)"
    if raw.startswith("["):
        host, sep, rest = raw[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise InputError(f"{flag} expects [IPV6]:PORT, {example}, got {text!r}")
        port_text = rest[1:]
    else:
        host, sep, port_text = raw.rpartition(":")
        if not sep:
            raise InputError(f"{flag} expects HOST:PORT, {example}, got {text!r}")
        if ":" in host:
            raise InputError(f"{flag}: put an IPv6 address in brackets, [::1]:{DEFAULT_PORT}; "
                             f"got {text!r}")
    if not host:
        raise InputError(f"{flag}: missing host before ':', {example}, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise InputError(f"{flag}: port must be an integer, {example}, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise InputError(f"{flag}: port must be in 1-65535, got {port} in {text!r}")
    return host, port


def check_device_name(name: str) -> str:
    """Return ``name`` if it is a valid OpenIGTLink device name (1-20 ASCII characters,
    e.g. the ``--igtl-name`` argument), else raise :class:`~zframe.errors.InputError`.

    Call it before slow work so that a bad name fails at once.

    >>> check_device_name("ZFrameToScanner")
    'ZFrameToScanner'
    """
    try:
        encoded = name.encode("ascii")
    except (UnicodeEncodeError, AttributeError):
        raise InputError(f"--igtl-name must be ASCII text, got {name!r}") from None
    if not 1 <= len(encoded) <= _MAX_NAME_BYTES or "\0" in name:
        raise InputError(
            f"--igtl-name must be 1-{_MAX_NAME_BYTES} ASCII characters (OpenIGTLink device "
            f"name field), got {name!r} ({len(encoded)} characters)"
        )
    return name


def ack_name(name: str) -> str:
    """The device name of the receiver's acknowledgement of ``name``: ``ACK_<name>``.

    Raises :class:`~zframe.errors.InputError` when that name would not fit the 20-byte
    field (so ``name`` may have at most 16 characters when acknowledgements are used).

    >>> ack_name("ZFrameToScanner")
    'ACK_ZFrameToScanner'
    """
    check_device_name(name)
    full = ACK_PREFIX + name
    if len(full.encode("ascii")) > _MAX_NAME_BYTES:
        raise InputError(f"--igtl-name {name!r} is too long for an acknowledgement: {full!r} has "
                         f"{len(full)} characters, the OpenIGTLink device name field holds "
                         f"{_MAX_NAME_BYTES}; use at most {_MAX_NAME_BYTES - len(ACK_PREFIX)} characters")
    return full


def _drain(sock: socket.socket, budget_s: float) -> None:
    """Read and discard incoming data until EOF, a quiet gap, or the budget runs out."""
    end = time.monotonic() + budget_s
    sock.settimeout(_DRAIN_QUIET_S)
    while time.monotonic() < end:
        try:
            if not sock.recv(65536):
                return  # server closed its side
        except (TimeoutError, BlockingIOError):
            return  # nothing more to read
        except OSError:
            return  # the server reset the connection after reading: our data is through


_POLLRDHUP = getattr(select, "POLLRDHUP", 0x2000)  # Linux: the peer shut its side down
_CLOSED_EVENTS = _POLLRDHUP | select.POLLHUP | select.POLLERR if hasattr(select, "poll") else 0


def _unacknowledged_bytes(sock: socket.socket) -> int | None:
    """Bytes sent on ``sock`` that the receiver's TCP has not acknowledged yet (Linux
    SIOCOUTQ), or None where the system cannot tell."""
    try:
        import fcntl
        import termios

        buf = fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, struct.pack("i", 0))
        return struct.unpack("i", buf)[0]
    except (ImportError, OSError, AttributeError):
        return None


def _peer_closed(sock: socket.socket) -> bool:
    """True when the receiver has closed (or reset) its side of ``sock``."""
    if not _CLOSED_EVENTS:
        return False
    p = select.poll()
    p.register(sock.fileno(), _CLOSED_EVENTS)
    try:
        return any(ev & _CLOSED_EVENTS for _, ev in p.poll(0))
    except OSError:
        return True


def _reset(sock: socket.socket) -> bool:
    """True when ``sock`` was reset (or fully closed): the receiver discarded what it had
    not read. A receiver that only closed its side after reading shows no such event."""
    if not hasattr(select, "poll"):
        return False
    p = select.poll()
    p.register(sock.fileno(), select.POLLERR | select.POLLHUP)
    try:
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0))
    except OSError:
        return True


def _confirm_taken(sock: socket.socket, timeout_s: float, where: str, name: str,
                   alive=lambda reset_only=False: True) -> bool:
    """Wait until the receiver's TCP acknowledged everything sent on ``sock`` on a
    connection the receiver had not closed, and the connection was not reset within
    :data:`DELIVERY_GRACE_S` after (a receiver closing a connection with unread data
    resets it): what TCP can say about delivery without an OpenIGTLink acknowledgement.
    Returns False where the system cannot tell (not Linux); raises :class:`IgtlError`
    when the receiver closed or reset the connection first, or did not acknowledge
    within ``timeout_s``."""
    not_delivered = (f"the OpenIGTLink receiver at {where} closed the connection before it took the {name} "
                     f"message: NOT delivered")
    end = time.monotonic() + timeout_s
    delay = 0.0005
    while True:
        # The acknowledgement first: a receiver that read the message and closed at once
        # sends its ACK with its FIN, and that is a delivery.
        left = _unacknowledged_bytes(sock)
        if left is None:
            return False
        if left == 0:
            break
        if _peer_closed(sock) or not alive():
            raise IgtlError(not_delivered)
        if time.monotonic() > end:
            raise IgtlError(f"the OpenIGTLink receiver at {where} did not take the {name} message within "
                            f"{timeout_s:g} s ({left} bytes not acknowledged by its TCP): NOT delivered")
        time.sleep(delay)
        delay = min(delay * 2, 0.02)
    grace_end = time.monotonic() + min(DELIVERY_GRACE_S, timeout_s)
    while True:
        if _reset(sock) or not alive(reset_only=True):
            raise IgtlError(not_delivered)
        if time.monotonic() >= grace_end:
            return True
        time.sleep(0.01)


def _connect(host: str, port: int, timeout_s: float) -> socket.socket:
    """A connected TCP socket to the OpenIGTLink server, or one :class:`IgtlError`."""
    where = f"{host}:{port}"
    hint = "start Slicer's OpenIGTLinkIF server or the robot controller, or check --igtl"
    try:
        return socket.create_connection((host, int(port)), timeout=timeout_s)
    except ConnectionRefusedError:
        raise IgtlError(f"no OpenIGTLink server listening at {where}: {hint}") from None
    except socket.gaierror as exc:
        raise IgtlError(f"cannot resolve OpenIGTLink host {host!r} ({exc.strerror}): "
                        f"check --igtl") from None
    except TimeoutError:
        raise IgtlError(f"no answer from OpenIGTLink server at {where} within {timeout_s:g} s: "
                        f"{hint}") from None
    except OSError as exc:
        raise IgtlError(f"cannot connect to OpenIGTLink server at {where} "
                        f"({exc.strerror or exc}): {hint}") from None


def _as_pose(matrix_ras_4x4) -> RigidTransform:
    if isinstance(matrix_ras_4x4, RigidTransform):
        return matrix_ras_4x4
    return RigidTransform.from_matrix(np.asarray(matrix_ras_4x4, dtype=float))


def _check_timeout(value, what: str) -> float:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
            and value > 0):
        raise ValueError(f"{what} must be a positive number of seconds, got {value!r}")
    return float(value)


def send_transform(
    host: str,
    port: int,
    matrix_ras_4x4,
    name: str = DEFAULT_NAME,
    timeout_s: float = 5.0,
    wait_ack_s: float | None = None,
) -> np.ndarray | None:
    """Connect, send one OpenIGTLink TRANSFORM message, close.

    Parameters
    ----------
    host, port : str, int
        The OpenIGTLink server (see :func:`parse_host_port`).
    matrix_ras_4x4 : (4, 4) array_like or RigidTransform
        The pose to send, normally ``frame_to_ras`` (frame mm -> patient RAS mm; Slicer's
        convention). Must be a proper rigid transform (validated; ``ValueError`` names
        the defect). Sent as float32, as the protocol specifies (~1e-5 mm at 100 mm).
    name : str
        Device name of the message, 1-20 ASCII characters; Slicer names the transform
        node after it.
    timeout_s : float
        Limit, seconds, for connecting and for sending.
    wait_ack_s : float, optional
        Also wait this long (s) for the receiver's echo ``ACK_<name>`` and check that it
        equals the matrix sent (see :class:`IgtlLink`).

    Returns once the receiver's TCP has acknowledged the whole message on a connection
    it had not closed (Linux; elsewhere once the message was handed to the operating
    system) and the connection has been closed in the orderly way (FIN, not reset):
    ``None``, or with ``wait_ack_s`` the echoed 4x4 matrix. A receiver that accepts and
    closes is an :class:`IgtlError`. The TRANSFORM message itself has no
    acknowledgement in OpenIGTLink, so without ``wait_ack_s`` this cannot prove that
    the server *used* it.

    Raises
    ------
    IgtlError
        Nothing listens at ``host:port``, the host is unknown or does not answer within
        ``timeout_s``, or the connection fails while sending.
    IgtlAckError
        With ``wait_ack_s``: no acknowledgement in time, or a different matrix echoed.
    InputError
        Bad ``name`` (or, with ``wait_ack_s``, a name too long for ``ACK_<name>``).
    """
    name = check_device_name(name)
    pose = _as_pose(matrix_ras_4x4)
    if not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
        raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s!r}")
    payload = pyigtl.TransformMessage(pose.matrix, timestamp=time.time(),
                                      device_name=name).pack()
    if wait_ack_s is not None:
        with IgtlLink(host, port, timeout_s=timeout_s) as link:
            return link.send_transform(pose, name=name, wait_ack_s=wait_ack_s)
    where = f"{host}:{port}"
    sock = _connect(host, port, timeout_s)
    with sock:
        try:
            sock.settimeout(timeout_s)
            sock.sendall(payload)
            _confirm_taken(sock, timeout_s, where, name)
            # Half-close: the server sees our FIN after the complete message.
            sock.shutdown(socket.SHUT_WR)
        except TimeoutError:
            raise IgtlError(f"OpenIGTLink server at {where} did not accept the {name} message "
                            f"within {timeout_s:g} s") from None
        except IgtlError:
            raise
        except OSError as exc:
            raise IgtlError(f"connection to OpenIGTLink server at {where} failed while sending "
                            f"{name} ({exc.strerror or exc})") from None
        _drain(sock, min(_DRAIN_S, float(timeout_s)))


class IgtlLink:
    """A lasting OpenIGTLink client connection that sends TRANSFORM messages
    (:meth:`send_transform`, with their delivery confirmed) or any messages
    (:meth:`send`, a stream's), and reads what the receiver sends back (to find its
    acknowledgements).

    Parameters
    ----------
    host, port : str, int
        The OpenIGTLink server: Slicer's OpenIGTLinkIF or the robot controller.
    timeout_s : float
        Limit, seconds, for connecting and for sending one message.

    The connection is opened on the first message, and opened again when the receiver
    closed it (a restart): a background thread reads the connection, so a closed one is
    noticed at once and the next message goes over a new one. A message whose sending
    fails is sent once more over a new connection. Without ``wait_ack_s`` a message counts
    as sent only once the receiver's TCP acknowledged all of it on a connection the
    receiver had not closed (Linux, SIOCOUTQ; :attr:`tcp_confirmed` says whether that
    could be seen); a receiver that accepted the connection and closed it is an
    :class:`IgtlError`. What TCP cannot show, a receiver that took the bytes and did not
    use them, only the acknowledgement can (``wait_ack_s``).

    Use it from one thread at a time (the node's worker); :meth:`close` when done, or
    ``with IgtlLink(...) as link:``.
    """

    def __init__(self, host: str, port: int, timeout_s: float = 5.0):
        self.host, self.port = str(host), int(port)
        self.timeout_s = _check_timeout(timeout_s, "timeout_s")
        self._where = f"{self.host}:{self.port}"
        self._cond = threading.Condition()
        self._sock: socket.socket | None = None
        self._reader: threading.Thread | None = None
        self._alive = False
        self._closing = False
        self._seq = 0
        self._acks: dict[str, tuple[int, np.ndarray | None]] = {}
        self._lost_reason = ""
        #: Connections opened so far (more than one: the link reconnected).
        self.connections = 0
        #: Why the previous connection ended ("" if none ended yet).
        self.previous_loss = ""
        #: Whether the receiver's TCP was seen to acknowledge the last message sent without
        #: ``wait_ack_s`` (False where the system cannot tell).
        self.tcp_confirmed = False

    def __enter__(self) -> IgtlLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """True while a connection is open and the receiver has not closed it."""
        with self._cond:
            return self._alive

    # ------------------------------------------------------------------ connection
    def _ensure_connected(self) -> socket.socket:
        with self._cond:
            sock = self._sock if self._alive else None
        if sock is not None and not _peer_closed(sock):
            return sock
        if sock is not None:
            with self._cond:
                self._lost_reason = self._lost_reason or "closed by the receiver"
        self._drop()
        sock = _connect(self.host, self.port, self.timeout_s)
        reader = threading.Thread(target=self._read_loop, args=(sock,), daemon=True,
                                  name=f"zframe-igtl-{self._where}")
        with self._cond:
            if self.connections:
                self.previous_loss = self._lost_reason or "closed"
            self._sock, self._reader, self._alive, self._lost_reason = sock, reader, True, ""
            self.connections += 1
        reader.start()
        return sock

    def _drop(self) -> None:
        """Close the current connection (if any) without the orderly goodbye."""
        with self._cond:
            sock, reader = self._sock, self._reader
            self._sock, self._reader, self._alive = None, None, False
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes the reader blocked in recv()
            except OSError:
                pass
            try:
                sock.close()
            except OSError:
                pass
        if reader is not None and reader is not threading.current_thread():
            reader.join(self.timeout_s)

    def close(self) -> None:
        """Close the connection in the orderly way (FIN after the last message)."""
        with self._cond:
            sock, reader = self._sock, self._reader
            self._closing = True
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_WR)
            except OSError:
                pass
            if reader is not None:
                reader.join(_DRAIN_S)  # let the receiver read our last bytes and see the FIN
        self._drop()
        with self._cond:
            self._closing = False

    def _read_loop(self, sock: socket.socket) -> None:
        buf = bytearray()
        reason = "closed by the receiver"
        try:
            while True:
                try:
                    chunk = sock.recv(65536)
                except TimeoutError:
                    with self._cond:
                        if self._closing or self._sock is not sock:
                            return
                    continue
                if not chunk:
                    return
                buf += chunk
                while len(buf) >= _HEADER_BYTES:
                    header = pyigtl.MessageBase.parse_header(bytes(buf[:_HEADER_BYTES]))
                    size = int(header["body_size"])
                    if size > _MAX_BODY_BYTES:
                        reason = f"sent a {size}-byte message body (not OpenIGTLink?)"
                        return
                    if len(buf) < _HEADER_BYTES + size:
                        break
                    body = bytes(buf[_HEADER_BYTES:_HEADER_BYTES + size])
                    del buf[:_HEADER_BYTES + size]
                    self._on_message(header, body)
        except OSError as exc:
            reason = f"connection lost ({exc.strerror or exc})"
        except Exception as exc:  # undecodable header: not an OpenIGTLink peer
            reason = f"sent data that is not OpenIGTLink ({type(exc).__name__}: {exc})"
        finally:
            with self._cond:
                if self._sock is sock:
                    self._alive = False
                    self._lost_reason = reason
                self._cond.notify_all()

    def _on_message(self, header: dict, body: bytes) -> None:
        name = str(header.get("device_name", ""))
        if header.get("message_type") != "TRANSFORM" or not name.startswith(ACK_PREFIX):
            return  # status, tracking data, ...: not ours to use
        try:
            msg = pyigtl.TransformMessage()
            msg.unpack(header, body)
            matrix = np.asarray(msg.matrix, dtype=float)
        except Exception:  # a malformed body: an acknowledgement that confirms nothing
            matrix = None
        with self._cond:
            self._seq += 1
            self._acks[name] = (self._seq, matrix)
            self._cond.notify_all()

    # ------------------------------------------------------------------ sending
    def send_transform(self, matrix_ras_4x4, name: str = DEFAULT_NAME,
                       wait_ack_s: float | None = None) -> np.ndarray | None:
        """Send one TRANSFORM message; with ``wait_ack_s``, wait for and check the echo.

        Parameters
        ----------
        matrix_ras_4x4 : (4, 4) array_like or RigidTransform
            The pose, normally ``frame_to_ras`` (frame mm -> patient RAS mm); validated.
        name : str
            Device name, 1-20 ASCII characters (at most 16 with ``wait_ack_s``).
        wait_ack_s : float, optional
            Seconds to wait for a TRANSFORM named ``ACK_<name>`` arriving after this
            message; its 12 matrix entries must equal the float32 values sent to within
            :data:`ACK_TOLERANCE`.

        Returns
        -------
        numpy.ndarray or None
            The echoed 4x4 matrix with ``wait_ack_s``, else ``None``.

        Raises
        ------
        IgtlError
            Cannot connect, or sending fails also over a new connection.
        IgtlAckError
            No acknowledgement within ``wait_ack_s``, the connection closed before it,
            or the echoed matrix differs (the message says by how much).
        """
        name = check_device_name(name)
        pose = _as_pose(matrix_ras_4x4)
        ack = None
        if wait_ack_s is not None:
            wait_ack_s = _check_timeout(wait_ack_s, "wait_ack_s")
            ack = ack_name(name)
        msg = pyigtl.TransformMessage(pose.matrix, timestamp=time.time(), device_name=name)
        payload = msg.pack()
        wire = np.asarray(msg.matrix, dtype=np.float32).astype(float)  # what the receiver reads
        def confirm(sock):
            if ack is None:
                self.tcp_confirmed = _confirm_taken(
                    sock, self.timeout_s, self._where, name,
                    alive=lambda reset_only=False, sock=sock: self._is_current(sock, reset_only))

        start = self._write(payload, f"the {name} message", f" {name}", confirm)
        if ack is None:
            return None
        echoed = self._wait_ack(ack, start, wait_ack_s)
        if echoed is None:
            raise IgtlAckError(f"{ack} from {self._where} is not a readable TRANSFORM message: the robot's "
                               f"pose is unconfirmed; do not move until it is")
        diff = float(np.max(np.abs(echoed[:3, :4] - wire[:3, :4])))
        if not diff <= ACK_TOLERANCE:
            raise IgtlAckError(f"{ack} from {self._where} differs from the {name} sent by up to {diff:.3g} "
                               f"(limit {ACK_TOLERANCE:g}; mm for translation): the robot holds a different "
                               f"pose; do not move")
        return echoed

    def send(self, *messages) -> int:
        """Send OpenIGTLink messages of any type over the link, in one write.

        Parameters
        ----------
        *messages : pyigtl.MessageBase or bytes
            pyigtl messages (packed here) or messages already packed (header and body).
            They go out together, in this order, as one ``sendall`` on a socket with
            Nagle's algorithm off (``TCP_NODELAY``): a small message (a STRING after a
            TRANSFORM) is not held back waiting for the receiver's acknowledgement of the
            one before.

        Returns
        -------
        int
            Bytes sent.

        Raises
        ------
        IgtlError
            Cannot connect, the receiver did not accept the bytes within ``timeout_s``,
            or sending fails also over a new connection (a link whose receiver went away
            since the last message reconnects once, as :meth:`send_transform` does).
            Unlike :meth:`send_transform`, delivery is not confirmed (no wait for the
            receiver's TCP acknowledgement): this is for streams (a tracker's poses and
            states), where the next message follows at once.
        """
        parts = []
        for m in messages:
            if isinstance(m, (bytes, bytearray, memoryview)):
                parts.append(bytes(m))
            elif isinstance(m, pyigtl.MessageBase):
                parts.append(m.pack())
            else:
                raise TypeError(f"send takes pyigtl messages or packed bytes, not {type(m).__name__}")
        payload = b"".join(parts)
        if not payload:
            return 0
        self._write(payload, "a message", "", nodelay=True)
        return len(payload)

    def _write(self, payload: bytes, what: str, sending: str, confirm=None, nodelay: bool = False) -> int:
        """``sendall(payload)`` over the connection, reconnecting once when the receiver
        went away since the last message; ``confirm(sock)`` runs after the write (its
        :class:`IgtlError` drops the connection: the receiver closed before it took the
        message). Returns the received-message sequence number at the write (for the
        acknowledgement that follows it). ``what`` / ``sending`` name the message in the
        errors."""
        for attempt in (1, 2):
            sock = self._ensure_connected()
            with self._cond:
                start = self._seq
            try:
                if nodelay:
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.sendall(payload)
                if confirm is not None:
                    confirm(sock)
                return start
            except IgtlError:
                with self._cond:
                    self._lost_reason = "closed by the receiver before it took a message"
                self._drop()
                raise
            except TimeoutError:
                self._drop()
                raise IgtlError(f"OpenIGTLink server at {self._where} did not accept {what} "
                                f"within {self.timeout_s:g} s") from None
            except OSError as exc:
                with self._cond:
                    self._lost_reason = f"sending failed ({exc.strerror or exc})"
                self._drop()
                if attempt == 2:
                    raise IgtlError(f"connection to OpenIGTLink server at {self._where} failed while sending"
                                    f"{sending} ({exc.strerror or exc})") from None
        raise AssertionError("not reached")

    def _is_current(self, sock, reset_only: bool = False) -> bool:
        """``sock`` is the open connection (``reset_only``: it was at least not reset; a
        receiver that closed its side after reading did take what was sent)."""
        with self._cond:
            if self._sock is not sock:
                return False
            if self._alive:
                return True
            return reset_only and "reset" not in self._lost_reason.lower() and "lost" not in self._lost_reason

    def _wait_ack(self, ack: str, after_seq: int, wait_s: float) -> np.ndarray | None:
        end = time.monotonic() + wait_s
        with self._cond:
            while True:
                got = self._acks.get(ack)
                if got is not None and got[0] > after_seq:
                    return got[1]
                if not self._alive:
                    why = self._lost_reason or "closed"
                    raise IgtlAckError(f"OpenIGTLink connection to {self._where} {why} before {ack} "
                                       f"arrived: the robot's pose is unconfirmed; do not move until it is")
                left = end - time.monotonic()
                if left <= 0:
                    raise IgtlAckError(f"no {ack} from {self._where} within {wait_s:g} s: the robot did "
                                       f"not confirm the pose; do not move until it does")
                self._cond.wait(left)


#: Seconds a host name may take to resolve at start before the command gives up on it.
RESOLVE_TIMEOUT_S = 5.0


def resolve_network_target(text: str, flag: str, timeout_s: float = RESOLVE_TIMEOUT_S) -> tuple[str, int]:
    """``HOST:PORT`` of a receiver, parsed and its host name resolved now, at start: a name
    that does not resolve is an argument error (exit 2) before any work, not a failure at
    the first pose. Shared by ``localize --igtl``, ``track --igtl`` and the node's ``listen`` / ``watch``.

    Returns ``(host, port)`` as given (the connection resolves it again when it is made).
    Raises :class:`~zframe.errors.InputError` naming ``flag``.
    """
    host, port = parse_host_port(text, flag)  # an InputError naming the flag and the form expected
    outcome: list = []

    def look_up():
        try:
            outcome.append(socket.getaddrinfo(host, port, type=socket.SOCK_STREAM))
        except (OSError, UnicodeError) as exc:
            outcome.append(exc)

    worker = threading.Thread(target=look_up, daemon=True)  # getaddrinfo has no timeout of its own
    worker.start()
    worker.join(timeout_s)
    if not outcome:
        raise InputError(f"{flag} {text}: the host name {host!r} did not resolve within {timeout_s:g} s; check the "
                         "name and this machine's DNS, or give the receiver's IP address")
    if isinstance(outcome[0], Exception):
        why = getattr(outcome[0], "strerror", None) or outcome[0]
        raise InputError(f"{flag} {text}: the host name {host!r} does not resolve ({why}); check the name, or give "
                         "the receiver's IP address")
    return host, port
