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
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pyigtl

from .errors import InputError
from .transform import RigidTransform

__all__ = [
    "DEFAULT_NAME",
    "DEFAULT_PORT",
    "IgtlError",
    "check_device_name",
    "parse_host_port",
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


class IgtlError(InputError, ConnectionError):
    """The pose could not be delivered to the OpenIGTLink server.

    A :class:`~zframe.errors.InputError` (so the CLI reports it in one line and exits
    with 2) and a :class:`ConnectionError` (so robot code can catch network failures
    the usual way).
    """


def parse_host_port(text: str) -> tuple[str, int]:
    """Split ``"HOST:PORT"`` (``--igtl`` argument) into ``(host, port)``.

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
            raise InputError(f"--igtl expects [IPV6]:PORT, {example}, got {text!r}")
        port_text = rest[1:]
    else:
        host, sep, port_text = raw.rpartition(":")
        if not sep:
            raise InputError(f"--igtl expects HOST:PORT, {example}, got {text!r}")
        if ":" in host:
            raise InputError(f"--igtl: put an IPv6 address in brackets, [::1]:{DEFAULT_PORT}; "
                             f"got {text!r}")
    if not host:
        raise InputError(f"--igtl: missing host before ':', {example}, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise InputError(f"--igtl: port must be an integer, {example}, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise InputError(f"--igtl: port must be in 1-65535, got {port} in {text!r}")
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


def send_transform(
    host: str,
    port: int,
    matrix_ras_4x4,
    name: str = DEFAULT_NAME,
    timeout_s: float = 5.0,
) -> None:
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

    Returns after the whole message has been handed to the operating system and the
    connection has been closed in the orderly way (FIN, not reset), so a listening
    server receives it. OpenIGTLink has no acknowledgement for TRANSFORM messages, so
    this cannot prove that the server *used* it.

    Raises
    ------
    IgtlError
        Nothing listens at ``host:port``, the host is unknown or does not answer within
        ``timeout_s``, or the connection fails while sending.
    InputError
        Bad ``name``.
    """
    name = check_device_name(name)
    if isinstance(matrix_ras_4x4, RigidTransform):
        pose = matrix_ras_4x4
    else:
        pose = RigidTransform.from_matrix(np.asarray(matrix_ras_4x4, dtype=float))
    if not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
        raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s!r}")
    payload = pyigtl.TransformMessage(pose.matrix, timestamp=time.time(),
                                      device_name=name).pack()
    where = f"{host}:{port}"
    hint = "start Slicer's OpenIGTLinkIF server or the robot controller, or check --igtl"
    try:
        sock = socket.create_connection((host, int(port)), timeout=timeout_s)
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
    with sock:
        try:
            sock.settimeout(timeout_s)
            sock.sendall(payload)
            # Half-close: the server sees our FIN after the complete message.
            sock.shutdown(socket.SHUT_WR)
        except TimeoutError:
            raise IgtlError(f"OpenIGTLink server at {where} did not accept the {name} message "
                            f"within {timeout_s:g} s") from None
        except OSError as exc:
            raise IgtlError(f"connection to OpenIGTLink server at {where} failed while sending "
                            f"{name} ({exc.strerror or exc})") from None
        _drain(sock, min(_DRAIN_S, float(timeout_s)))
