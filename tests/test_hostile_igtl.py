"""``zframe track --igtl-listen`` against hostile senders (issue 22's "Bad input"):
each bad message costs a log line and the tracker keeps going; memory stays bounded
(voxels per image, bytes waiting, senders at once); no traceback, no hang. The good
images are frames drawn by the independent renderer (``tests/independent_renderer.py``).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import independent_renderer as ir
from zframe.errors import InputError

REPO = Path(__file__).resolve().parents[1]
pyigtl = pytest.importorskip("pyigtl")


def _raw(mtype: str, body: bytes, version=1, sec=0, crc=None, device="Image") -> bytes:
    import pyigtl.messages as pm

    head = struct.pack("> H 12s 20s I I Q Q", version, mtype.encode(), device.encode(), sec, 0, len(body),
                       pm.CRC64(body) if crc is None else crc)
    return head + body


def _body(size=(8, 8, 1), stype=10, matrix=None, data=None, coord=2):
    mat = matrix if matrix is not None else [0.5, 0, 0, 0, 0.5, 0, 0, 0, 3.0, 0, 0, 0]
    head = struct.pack("> H B B B B H H H 12f H H H H H H", 1, 1, stype, 2, coord, *size, *mat, 0, 0, 0, *size)
    if data is None:
        item = {2: 1, 3: 1, 4: 2, 5: 2, 6: 4, 7: 4, 10: 4, 11: 8}.get(stype, 4)
        data = b"\0" * (int(np.prod(size)) * item)
    return head + data


def _decode(body, **kw):
    from zframe.tracking.igtl_server import decode_image

    return decode_image({"version": 1}, body, **kw)


@pytest.mark.parametrize("stype, item", [(2, 1), (3, 1), (4, 2), (5, 2), (6, 4), (7, 4), (10, 4), (11, 8)])
def test_every_scalar_type_with_a_wrong_size_is_refused(stype, item):
    for n in (8 * 8 * item - 1, 8 * 8 * item + item, 0):
        with pytest.raises(InputError, match="bytes of pixel data"):
            _decode(_body(stype=stype, data=b"\0" * n))
    pixels, _ = _decode(_body(stype=stype))
    assert pixels.shape == (1, 8, 8) and pixels.dtype == np.float32


@pytest.mark.parametrize("stype", [0, 1, 8, 9, 12, 13, 255])
def test_unsupported_scalar_types_are_refused(stype):
    with pytest.raises(InputError, match=f"scalar type {stype} is not supported"):
        _decode(_body(stype=stype))


@pytest.mark.parametrize("matrix, message", [
    ([0.5, 0.1, 0, 0, 0.5, 0, 0, 0, 3.0, 0, 0, 0], "orientation|sheared"),  # in-plane axes not perpendicular
    ([0.5, 0, 0, 0, 0.5, 0, 0.3, 0, 3.0, 0, 0, 0], "sheared"),            # slice axis off the normal
    ([0.5, 0, 0, 0, 0.5, 0, 0, 0, 0.0, 0, 0, 0], "singular"),             # no slice axis
    ([0.0] * 9 + [1.0, 2.0, 3.0], "all-zero|no placement|singular"),       # centre only
    ([float("inf")] + [0.0] * 11, "NaN or infinite"),
    ([0.5, 0, 0, 0, 0.5, 0, 0, 0, 3.0, 1e30, 0, 0], "origin|position|plausible"),  # far outside any scanner
])
def test_bad_placements_are_refused(matrix, message):
    with pytest.raises(InputError, match=message):
        _decode(_body(matrix=matrix))


def test_an_image_larger_than_the_voxel_limit_is_refused_before_decoding():
    """Memory bound: a uint8 message of 2^24+ voxels would be 4x that as float32 (before:
    any image up to the 128 MiB body limit was decoded, 512 MiB of float32)."""
    with pytest.raises(InputError, match="more than zframe's limit of 32"):
        _decode(_body(size=(8, 8, 1), stype=3), max_voxels=32)
    # the default limit is the loaders' (zframe.io.MAX_VOXELS): a header alone shows it
    from zframe.io._common import MAX_VOXELS

    side = int(np.ceil(np.sqrt(MAX_VOXELS + 1)))
    head = struct.pack("> H B B B B H H H 12f H H H H H H", 1, 1, 3, 2, 2, side, side, 1,
                       0.5, 0, 0, 0, 0.5, 0, 0, 0, 3.0, 0, 0, 0, 0, 0, 0, side, side, 1)
    with pytest.raises(InputError, match="voxels, more than zframe's limit"):
        _decode(head + b"\0" * (side * side))


def test_nan_and_infinite_pixels_are_zeroed():
    data = np.full(64, np.nan, dtype="<f4")
    data[::3] = np.inf
    data[1::3] = 5.0
    pixels, _ = _decode(_body(data=data.tobytes()))
    assert np.isfinite(pixels).all() and pixels.max() == 5.0


@pytest.mark.parametrize("value", ["nan", "-3", "inf", "0", "abc", "1e9"])
def test_metadata_slice_thickness_is_checked(value):
    key, val = b"SliceThickness", value.encode()
    meta = struct.pack("> H", 1) + struct.pack("> H H I", len(key), 3, len(val)) + key + val
    content = _body()
    ext = struct.pack("> H H I I", 12, 2 + 8, len(meta) - 10, 0)
    with pytest.raises(InputError, match="SliceThickness|slice thickness"):
        from zframe.tracking.igtl_server import decode_image

        decode_image({"version": 2}, ext + content + meta)


def _wait(pred, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_the_queue_is_bounded_in_bytes_and_drops_the_oldest(caplog):
    from zframe.tracking.igtl_server import ImageServer

    caplog.set_level(logging.INFO, logger="zframe.tracking")
    msg = _raw("IMAGE", _body(size=(32, 32, 1)))  # 4 KiB of float32 each
    with ImageServer(0, queue_size=100, max_queue_bytes=3 * 32 * 32 * 4) as server:
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            for _ in range(10):
                s.sendall(msg)
            assert _wait(lambda: server.received == 10)
        assert server.waiting == 3 and server.dropped == 7
        seqs = [server.get(0.5).sequence for _ in range(3)]
    assert seqs == [8, 9, 10]  # the newest kept
    assert "dropped the oldest waiting image" in caplog.text


def test_senders_beyond_the_limit_are_closed_and_the_others_served(caplog):
    from zframe.tracking.igtl_server import ImageServer

    caplog.set_level(logging.INFO, logger="zframe.tracking")
    with ImageServer(0, max_connections=2) as server:
        addr = ("127.0.0.1", server.port)
        a, b = socket.create_connection(addr), socket.create_connection(addr)
        assert _wait(lambda: server.connections == 2)
        c = socket.create_connection(addr)
        c.settimeout(5)
        assert c.recv(10) == b""  # closed by the server
        assert "refused" in caplog.text
        a.sendall(_raw("IMAGE", _body()))
        assert server.get(5) is not None
        a.close()
        time.sleep(0.5)
        d = socket.create_connection(addr)  # a place freed: served again
        d.sendall(_raw("IMAGE", _body()))
        assert server.get(5) is not None
        for s in (b, c, d):
            s.close()


def test_a_sender_that_stalls_after_a_header_is_dropped_and_others_served(caplog):
    from zframe.tracking.igtl_server import ImageServer

    caplog.set_level(logging.INFO, logger="zframe.tracking")
    with ImageServer(0, body_timeout_s=0.5) as server:
        addr = ("127.0.0.1", server.port)
        stall = socket.create_connection(addr)
        stall.sendall(_raw("IMAGE", _body())[:58])  # the header, then nothing
        half = socket.create_connection(addr)
        half.sendall(_raw("IMAGE", _body())[:100])  # half a body, then nothing
        stall.settimeout(5)
        half.settimeout(5)
        assert stall.recv(10) == b"" and half.recv(10) == b""  # both closed by the server
        with socket.create_connection(addr) as ok:
            ok.sendall(_raw("IMAGE", _body()))
            assert server.get(5) is not None
    assert "no body" in caplog.text and "stalled" in caplog.text


# ---------------------------------------------------------------------- the CLI, live


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _igtl_image(pixels, sl: ir.Slice, ts: float) -> bytes:
    """A pyigtl IMAGE message of one rendered slice (LPS), packed."""
    m = np.eye(4)
    m[:3, 0] = sl.row_dir * sl.spacing[1]
    m[:3, 1] = sl.col_dir * sl.spacing[0]
    m[:3, 2] = sl.normal * sl.thickness_mm
    m[:3, 3] = sl.origin
    msg = pyigtl.ImageMessage(np.asarray(pixels, np.float32)[None], ijk_to_world_matrix=m,
                              world_coordinate_system="lps", timestamp=ts, device_name="Scan")
    return msg.pack()


def test_the_live_tracker_survives_a_hostile_stream(tmp_path):
    """Good images of a still frame with hostile messages between them, from three
    connections: every bad one is logged, every good one gives an update, the track
    settles, and nothing crashes."""
    rng = np.random.default_rng(21)
    truth = ir.random_pose(rng)
    slices = ir.slab(truth[:3, 3], (0, 0, 1), (1, 0, 0), 5, shape=(192, 192))
    tubes = ir.frame_tubes("z001")
    good = [_igtl_image(ir.render_slice(sl, truth, tubes, rng), sl, 1000.0 + i) for i, sl in enumerate(slices * 2)]
    nan_pixels = ir.render_slice(slices[0], truth, tubes, rng)
    nan_pixels[:5, :5] = np.nan
    port = _free_port()
    out = tmp_path / "live.jsonl"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    n_good = len(good) + 1
    proc = subprocess.Popen([sys.executable, "-m", "zframe.cli", "track", "--igtl-listen", str(port), "--out",
                             str(out), "--max-images", str(n_good)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert _wait(lambda: _connects(port), 60)
        s = socket.create_connection(("127.0.0.1", port))
        for i, g in enumerate(good):
            s.sendall(g)
            time.sleep(0.05)
            if i == 1:
                s.sendall(_raw("IMAGE", _body(stype=12), sec=1001))
                s.sendall(_raw("IMAGE", _body(data=b"\0" * 7), sec=1001))
                s.sendall(_raw("IMAGE", _body(matrix=[0.5, 0, 0, 0.5, 0, 0, 0, 0, 3, 0, 0, 0]), sec=1001))
                s.sendall(_raw("IMAGE", _body(), crc=1))
                s.sendall(_raw("TRANSFORM", b"\0" * 48))
                s.sendall(_raw("IMAGE", _body(size=(64, 1, 1)), sec=1001))  # a 1-pixel-high image
                s.sendall(_raw("IMAGE", _body(size=(8, 8, 1), stype=10,  # float32 values near its limit
                                              data=np.full(64, 3e38, "<f4").tobytes()), sec=1001))
            if i == 3:  # a big claim on another connection, and a sender that vanishes mid-message
                with socket.create_connection(("127.0.0.1", port)) as big:
                    big.sendall(struct.pack("> H 12s 20s I I Q Q", 1, b"IMAGE", b"Big", 0, 0, 1 << 50, 0))
                with socket.create_connection(("127.0.0.1", port)) as cut:
                    cut.sendall(good[0][:300])
            if i == 5:
                s.sendall(_igtl_image(nan_pixels, slices[0], 1005.5))
                s.sendall(_igtl_image(nan_pixels, slices[0], 10.0))  # out of order: refused
        s.close()
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr[-3000:]
    assert "Traceback" not in stderr
    for text in ("scalar type 12", "needs 256 bytes", "singular", "CRC mismatch", "claims a", "disconnected in the "
                 "middle", "before the previous image", "too small to show a tube", "beyond any grey level"):
        assert text in stderr, text
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == n_good and [x["index"] for x in lines] == list(range(n_good))
    assert lines[-1]["state"] == "settled"
    for x in lines:
        if x["state"] == "settled":
            d = np.linalg.norm(np.asarray(x["frame_to_lps"])[:3, 3] - truth[:3, 3])
            assert d < 0.3, (x["index"], d)


def _connects(port) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


# ---------------------------------------------------------------------- timestamps


def test_one_wild_timestamp_does_not_stop_the_track():
    from zframe.tracking import SliceGeometry, Tracker

    rng = np.random.default_rng(5)
    truth = ir.random_pose(rng)
    slices = ir.slab(truth[:3, 3], (0, 0, 1), (1, 0, 0), 3, shape=(192, 192))
    tubes = ir.frame_tubes("z001")
    tracker = Tracker("z001")

    def geo(sl):
        return SliceGeometry(sl.origin, sl.row_dir, sl.col_dir, sl.spacing, sl.thickness_mm)

    for i, sl in enumerate(slices):
        tracker.update(ir.render_slice(sl, truth, tubes, rng), geo(sl), 100.0 + i)
    tracker.update(ir.render_slice(slices[0], truth, tubes, rng), geo(slices[0]), 4.0e9)  # a garbage stamp
    refused = 0
    for i in range(10):
        sl = slices[i % 3]
        try:
            tracker.update(ir.render_slice(sl, truth, tubes, rng), geo(sl), 104.0 + i)
        except InputError:
            refused += 1
    assert refused <= 2 and tracker.state == "settled"


@pytest.mark.parametrize("args, message", [
    (["--slice-thickness", "nan"], "--slice-thickness nan: nan is not a finite number"),
    (["--slice-thickness", "0"], "outside the plausible range"),
    (["--igtl", "no-such-host.invalid:18944"], "does not resolve"),
    (["--igtl", "localhost:99999"], "--igtl|port"),
])
def test_live_arguments_that_cannot_work_are_refused_at_once(args, message):
    """Before: a NaN thickness was accepted and every message then refused one by one."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "zframe.cli", "track", "--igtl-listen", "0", "--max-images", "1",
                        *args], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert any(m in r.stderr for m in message.split("|")), r.stderr


def test_images_too_small_or_with_absurd_values_are_refused():
    """Before: a 1 x 64 image reached the detector, whose ValueError escaped
    ``Tracker.update`` (not an InputError) and ended ``zframe track --igtl-listen``."""
    from zframe.tracking import SliceGeometry, Tracker

    for size in [(64, 1, 1), (1, 64, 1), (2, 2, 1)]:
        with pytest.raises(InputError, match="too small to show a tube"):
            _decode(_body(size=size))
    with pytest.raises(InputError, match="beyond any grey level"):
        _decode(_body(data=np.full(64, 3e38, "<f4").tobytes()))
    geo = SliceGeometry([0.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], (0.5, 0.5), 3.0)
    with pytest.raises(InputError, match="too small"):
        Tracker("z001").update(np.zeros((2, 64)), geo, 0.0)


def test_a_device_name_cannot_forge_a_log_line(caplog):
    """Before: a device name holding a newline or an ANSI escape went into the log as is."""
    from zframe.tracking.igtl_server import ImageServer

    caplog.set_level(logging.INFO, logger="zframe.tracking")
    with ImageServer(0) as server:
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            s.sendall(_raw("IMAGE", _body(stype=12), device="X\nFAKE INFO: ok\x1b[2J"))
            assert _wait(lambda: server.rejected == 1)
    line = next(r.getMessage() for r in caplog.records if "scalar type 12" in r.getMessage())
    assert "\n" not in line and "\x1b" not in line and "X\\x0aFAKE INFO: ok\\x1b[2J" in line


def test_a_port_in_use_leaves_the_users_file_alone(tmp_path):
    """Before: --out (with --force) was emptied, then the listener failed to bind."""
    mine = tmp_path / "mine.jsonl"
    mine.write_text("the user's own track\n")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        env = dict(os.environ, PYTHONPATH=str(REPO))
        r = subprocess.run([sys.executable, "-m", "zframe.cli", "track", "--igtl-listen", str(taken.getsockname()[1]),
                            "--out", str(mine), "--force"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "cannot listen" in r.stderr and "Traceback" not in r.stderr
    assert mine.read_text() == "the user's own track\n"
