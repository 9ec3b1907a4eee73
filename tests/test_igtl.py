"""OpenIGTLink delivery over loopback: a pyigtl server (what Slicer-side code sees), a
raw TCP server parsing the bytes itself, and the failure cases."""

from __future__ import annotations

import signal
import socket
import struct
import threading
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from zframe.errors import InputError
from zframe.igtl import IgtlError, parse_host_port, send_transform
from zframe.transform import RigidTransform
from netutil import free_port


def _pose() -> RigidTransform:
    return RigidTransform.from_rotvec_deg([12.0, -30.0, 75.0], [-14.25, 102.5, -48.125])


@pytest.fixture
def igtl_server():
    """A pyigtl OpenIGTLinkServer on a free loopback port (restores signal handlers,
    which pyigtl replaces)."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    port = free_port()
    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    try:
        yield server, port
    finally:
        server.stop()
        for s, h in saved.items():
            signal.signal(s, h)


def test_pyigtl_server_receives_matrix_and_name(igtl_server):
    server, port = igtl_server
    pose = _pose()
    send_transform("127.0.0.1", port, pose.matrix, name="ZFrameToScanner")
    msg = server.wait_for_message("ZFrameToScanner", timeout=5)
    assert msg is not None, "message did not arrive"
    assert msg.message_type == "TRANSFORM"
    assert msg.device_name == "ZFrameToScanner"
    # float32 on the wire: ~1e-5 mm at 100 mm.
    np.testing.assert_allclose(np.asarray(msg.matrix, float), pose.matrix, atol=1e-4)
    assert abs(msg.timestamp - time.time()) < 60


def test_rigidtransform_and_custom_name_accepted(igtl_server):
    server, port = igtl_server
    pose = _pose()
    send_transform("localhost", port, pose, name="RobotBase")
    msg = server.wait_for_message("RobotBase", timeout=5)
    assert msg is not None
    np.testing.assert_allclose(np.asarray(msg.matrix, float), pose.matrix, atol=1e-4)


class _RawServer:
    """Accepts one connection, optionally sends junk first (like a chatty server),
    records every byte until EOF."""

    def __init__(self, greet_bytes: int = 0, read_delay_s: float = 0.0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.sock.settimeout(5)
        self.port = self.sock.getsockname()[1]
        self.data = b""
        self.got_eof = threading.Event()
        self.greet_bytes, self.read_delay_s = greet_bytes, read_delay_s
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        conn, _ = self.sock.accept()
        with conn:
            conn.settimeout(5)
            if self.greet_bytes:
                conn.sendall(b"\0" * self.greet_bytes)
            time.sleep(self.read_delay_s)
            while True:
                chunk = conn.recv(4096)
                if not chunk:
                    self.got_eof.set()
                    return
                self.data += chunk

    def close(self):
        self.thread.join(5)
        self.sock.close()


def _parse_transform(data: bytes):
    """Independent parse of an OpenIGTLink v1 TRANSFORM message (protocol layout)."""
    version, mtype, dname, _ts, body_size, _crc = struct.unpack(">H12s20sQQQ", data[:58])
    body = data[58:]
    assert version == 1
    assert len(body) == body_size == 48
    v = struct.unpack(">12f", body)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = v[0:3], v[3:6], v[6:9], v[9:12]
    return mtype.rstrip(b"\0").decode(), dname.rstrip(b"\0").decode(), m


@pytest.mark.parametrize("greet_bytes, delay", [(0, 0.0), (200_000, 0.2)])
def test_whole_message_delivered_before_return(greet_bytes, delay):
    """When send_transform returns the peer has (or will read) the complete message and
    an orderly EOF, also when the server talks first and reads late. (Linux keeps data
    queued before a reset, so this cannot show the reset that the drain in igtl.py
    avoids on other systems; it shows the drain does not break delivery.)"""
    srv = _RawServer(greet_bytes=greet_bytes, read_delay_s=delay)
    try:
        pose = _pose()
        send_transform("127.0.0.1", srv.port, pose.matrix, name="ZFrameToScanner")
        assert srv.got_eof.wait(5), "server never saw the end of the message"
        mtype, dname, m = _parse_transform(srv.data)
        assert (mtype, dname) == ("TRANSFORM", "ZFrameToScanner")
        np.testing.assert_allclose(m, pose.matrix, atol=1e-4)
    finally:
        srv.close()


def test_closed_port_fails_fast_with_clear_message():
    port = free_port()  # nothing listens there any more
    t0 = time.monotonic()
    with pytest.raises(IgtlError) as info:
        send_transform("127.0.0.1", port, np.eye(4))
    assert time.monotonic() - t0 < 2.0
    msg = str(info.value)
    assert msg == (f"no OpenIGTLink server listening at 127.0.0.1:{port}: start Slicer's "
                   f"OpenIGTLinkIF server or the robot controller, or check --igtl")
    assert "\n" not in msg
    # The CLI maps InputError to exit code 2; robot code may catch ConnectionError.
    assert isinstance(info.value, InputError) and isinstance(info.value, ConnectionError)


def test_connect_timeout_and_unknown_host_are_reported(monkeypatch):
    def fake_timeout(*args, **kwargs):
        raise TimeoutError("timed out")

    monkeypatch.setattr(socket, "create_connection", fake_timeout)
    with pytest.raises(IgtlError, match="no answer .* within 0.5 s"):
        send_transform("192.0.2.1", 18944, np.eye(4), timeout_s=0.5)

    def fake_gai(*args, **kwargs):
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    monkeypatch.setattr(socket, "create_connection", fake_gai)
    with pytest.raises(IgtlError, match="cannot resolve OpenIGTLink host 'nosuchhost'"):
        send_transform("nosuchhost", 18944, np.eye(4))


def test_bad_name_and_matrix_rejected_before_connecting():
    with pytest.raises(InputError, match="1-20 ASCII"):
        send_transform("127.0.0.1", 1, np.eye(4), name="X" * 21)
    with pytest.raises(InputError, match="ASCII"):
        send_transform("127.0.0.1", 1, np.eye(4), name="Zrahmen\u00e4")
    with pytest.raises(ValueError, match="reflection"):
        send_transform("127.0.0.1", 1, np.diag([1.0, 1, -1, 1]))


@pytest.mark.parametrize(
    "text, expected",
    [("localhost:18944", ("localhost", 18944)), (" 10.0.0.5:1 ", ("10.0.0.5", 1)),
     ("[::1]:65535", ("::1", 65535)), ("robot-ctl.local:18945", ("robot-ctl.local", 18945))],
)
def test_parse_host_port_good(text, expected):
    assert parse_host_port(text) == expected


@pytest.mark.parametrize(
    "text, words",
    [("localhost", "HOST:PORT"), (":18944", "missing host"), ("host:abc", "integer"),
     ("host:0", "1-65535"), ("host:70000", "1-65535"), ("::1:18944", "brackets"),
     ("[::1]18944", r"\[IPV6\]:PORT"), ("", "HOST:PORT")],
)
def test_parse_host_port_bad(text, words):
    with pytest.raises(InputError, match=words):
        parse_host_port(text)


def _accept_and_close_server():
    """A receiver that accepts every connection and closes it at once (it took nothing)."""
    lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(8)
    lsock.settimeout(0.1)
    stop = threading.Event()

    def run():
        while not stop.is_set():
            try:
                conn, _ = lsock.accept()
            except OSError:
                continue
            conn.close()

    t = threading.Thread(target=run, daemon=True)
    t.start()

    def close():
        stop.set()
        t.join(5)
        lsock.close()

    return lsock.getsockname()[1], close


def test_a_receiver_that_accepts_and_closes_did_not_get_the_pose():
    """Issue 19, item 5: without an acknowledgement, a message counts as sent only once the
    receiver's TCP took it on a live connection; one that closes at once did not."""
    from zframe.igtl import IgtlLink

    port, close = _accept_and_close_server()
    try:
        with pytest.raises(IgtlError, match="closed the connection before it took the ZFrameToScanner"):
            send_transform("127.0.0.1", port, _pose())
        with IgtlLink("127.0.0.1", port, timeout_s=2.0) as link:
            for _ in range(3):  # a race with the receiver's close is decided the same way every time
                with pytest.raises(IgtlError, match="NOT delivered"):
                    link.send_transform(_pose())
    finally:
        close()


def test_a_live_receiver_is_confirmed_by_tcp(igtl_server):
    from zframe.igtl import IgtlLink

    server, port = igtl_server
    with IgtlLink("127.0.0.1", port) as link:
        link.send_transform(_pose())
        assert link.tcp_confirmed  # Linux: SIOCOUTQ drained on an open connection
    assert server.wait_for_message("ZFrameToScanner", timeout=5) is not None
