"""Tracking (issue 22): the tracker against moving-frame phantoms with a known pose per
image, the replay reader, the IGTL IMAGE server's bad-input handling, and the live
loop (pyigtl sender -> ``zframe track --igtl-listen`` -> pyigtl receiver)."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from zframe.consistency import pose_difference
from zframe.errors import InputError
from zframe.localization import localize
from zframe.phantom.trajectory import render_trajectory, write_trajectory
from zframe.tracking import SliceGeometry, Tracker
from zframe.tracking.replay import acquisition_order, replay_images

REPO = Path(__file__).resolve().parents[1]
# A smaller field of view than the paper's 256x256 keeps the renders quick; the frame
# (60 mm) and its random offset (5 mm) stay well inside 96 mm.
SMALL = {"rows": 192, "cols": 192, "n_slices": 5}


def _geo(v, k=0):
    return SliceGeometry(v.origins_lps[k], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)


def _run(tp, tracker=None):
    """Track ``tp`` image by image as ``zframe track`` does: each update (the answer),
    then the window's refit with its image when it was deferred (``Tracker.refit``)."""
    tracker = tracker or Tracker(tp.scenario.frame)
    ups = []
    for im, t in zip(tp.images, tp.times_s):
        ups.append(tracker.update(im.volume.voxels[0], _geo(im.volume), float(t)))
        tracker.refit()
    return tracker, ups


def _last(tracker, ups):
    """The last image's update after its refit (the refit's, when it was deferred)."""
    return tracker.refitted if ups[-1].pending else ups[-1]


def _err(tp, up):
    return pose_difference(tp.images[up.index].frame, up.frame_to_lps, tp.images[up.index].frame_to_lps)


@pytest.fixture(scope="module")
def step_track():
    traj = [{"kind": "still", "images": 6}, {"kind": "step", "shift_mm": [0.5, 0.0, 0.0], "rotate_deg": [0, 0, 0]},
            {"kind": "still", "images": 5}, {"kind": "step", "shift_mm": [0.0, 0.0, 0.0], "rotate_deg": [0, 0.5, 0]},
            {"kind": "still", "images": 5}]
    tp = render_trajectory("paper", traj, seed=4, **SMALL)
    return tp, _run(tp)[1]


def _steps(tp):
    """Image indices just after each step of the trajectory."""
    out, i = [], 0
    for ph in tp.trajectory.phases:
        if ph["kind"] == "step":
            out.append(i)
        i += ph.get("images", 0)
    return out


def test_still_frame_settled_pose_equals_localize_on_the_same_slices():
    tp = render_trajectory("paper", [{"kind": "still", "images": 5}], seed=7, **SMALL)
    tracker, ups = _run(tp)
    last = _last(tracker, ups)
    assert last.state == "settled" and last.slices == (0, 1, 2, 3, 4) and last.pending == ()
    vol, idx = tracker.window_volume()
    assert idx == [0, 1, 2, 3, 4]
    _check_equals_localize(tp, last, vol)


def test_after_repeated_passes_the_window_is_the_newest_image_per_position_and_equals_localize():
    tp = render_trajectory("paper", [{"kind": "still", "images": 8}], seed=8, **SMALL)
    tracker, ups = _run(tp)
    last = _last(tracker, ups)
    assert last.state == "settled" and last.slices == (3, 4, 5, 6, 7)
    vol, idx = tracker.window_volume()
    assert sorted(idx) == [3, 4, 5, 6, 7]
    pts = np.vstack([tracker.frame_model.starts, tracker.frame_model.ends])
    loc = localize(vol, frame="z001")
    assert loc.ok and np.abs(loc.pose.apply(pts) - last.frame_to_lps.apply(pts)).max() < 1e-6


def _check_equals_localize(tp, last, vol):
    loc = localize(vol, frame="z001")
    assert loc.ok
    pts = np.vstack([loc.frame_model.starts, loc.frame_model.ends])
    assert np.abs(loc.pose.apply(pts) - last.frame_to_lps.apply(pts)).max() < 1e-6  # mm
    # ... and equals localize on the same images loaded as one series would be:
    from zframe.volume import Volume

    stack = Volume(np.stack([im.volume.voxels[0] for im in tp.images]),
                   np.array([im.volume.origins_lps[0] for im in tp.images]), vol.row_dir, vol.col_dir,
                   vol.pixel_spacing_mm, vol.slice_thickness_mm)
    loc2 = localize(stack, frame="z001")
    assert np.abs(loc2.pose.apply(pts) - last.frame_to_lps.apply(pts)).max() < 1e-6
    assert last.uncertainty is not None and last.uncertainty.tre_95_mm == pytest.approx(loc.uncertainty.tre_95_mm)


def test_step_of_half_a_mm_and_half_a_degree_noticed_within_two_images(step_track):
    tp, ups = step_track
    for s in _steps(tp):
        states = [u.state for u in ups[s:s + 2]]
        assert "moving" in states, (s, states)
        assert ups[s - 1].state == "settled"


def test_settled_window_never_mixes_images_from_before_and_after_a_move(step_track):
    tp, ups = step_track
    bounds = [0] + _steps(tp) + [len(ups)]
    phase = np.searchsorted(bounds, np.arange(len(ups)), side="right") - 1
    for u in ups:
        if u.state == "settled":
            assert len({int(phase[k]) for k in u.slices}) == 1, (u.index, u.slices)


def test_settled_poses_track_the_truth(step_track):
    tp, ups = step_track
    settled = [u for u in ups if u.state == "settled"]
    assert len(settled) >= 12
    for u in settled:
        mm, deg = _err(tp, u)
        assert mm < 0.3 and deg < 0.5, (u.index, mm, deg)
    for end in [s - 1 for s in _steps(tp)] + [len(ups) - 1]:  # the end of each still phase
        mm, deg = _err(tp, ups[end])
        assert ups[end].state == "settled" and mm < 0.05 and deg < 0.1, (end, mm, deg)


def test_after_a_move_the_pose_comes_from_the_new_images_and_tightens(step_track):
    tp, ups = step_track
    s = _steps(tp)[0]
    after = [u for u in ups[s:s + 5] if u.frame_to_lps is not None]
    assert all(min(u.slices) >= s for u in after)
    tre = [u.uncertainty.tre_95_mm for u in after if u.uncertainty is not None]
    assert tre[-1] < tre[0]
    assert tre[0] > ups[s - 1].uncertainty.tre_95_mm  # fewer images: a larger, honest bound


def _track_both(tp):
    """The same images through a tracker that answers still images before the window's
    trust stages (``defer_refit=True``) and one that refits first (``defer_refit=False``)."""
    from zframe.tracking import TrackParams

    fast = Tracker(tp.scenario.frame, params=TrackParams(defer_refit=True))
    slow = Tracker(tp.scenario.frame, params=TrackParams(defer_refit=False))
    out = []
    for im, t in zip(tp.images, tp.times_s):
        answer = fast.update(im.volume.voxels[0], _geo(im.volume), float(t))
        refit = fast.refit()
        window = fast.window_volume()  # (the window after the refit: the answer's, when the checks passed)
        out.append((answer, window, refit, slow.update(im.volume.voxels[0], _geo(im.volume), float(t))))
    return out


def _same_pose(a, b):
    if a is None or b is None:
        return a is None and b is None
    return bool(np.array_equal(a.matrix, b.matrix))


def test_an_answer_before_the_trust_stages_is_the_refit_first_update(step_track):
    """Answering before the trust stages must keep every decision of the refit-first
    tracker: after each refit the two are the same (state, pose bit for bit, window);
    an early answer says settled with the pose of the window *with* its image (not one
    image behind), which is the refit-first tracker's pose at that image, bit for bit,
    and ``localize`` on its ``slices`` (1e-6 mm); its uncertainty is labelled as the
    last full refit's."""
    tp, _ = step_track
    pts, prev, deferred = None, None, 0
    for k, (answer, (vol, idx), refit, slow) in enumerate(_track_both(tp)):
        done = refit if refit is not None else answer
        assert (done.state, done.slices, done.moved_at, done.pending) == (slow.state, slow.slices, slow.moved_at, ()), k
        assert _same_pose(done.frame_to_lps, slow.frame_to_lps), k
        if refit is None:
            assert answer.pending == () and answer.pose_from in ("refit", None)
            assert answer.uncertainty_from == () and answer.to_dict()["uncertainty_from"] in ("pose", None)
        else:
            deferred += 1
            assert answer.state == "settled" and answer.pending == (answer.index,), k
            assert answer.pose_from == "warm refit, checks pending" and answer.to_dict()["pending"] == [answer.index]
            # Current: the answer is the refit-first tracker's update at this image.
            assert (answer.state, answer.slices) == (slow.state, slow.slices) and answer.index in answer.slices, k
            assert _same_pose(answer.frame_to_lps, slow.frame_to_lps), k
            assert answer.slices == tuple(sorted(idx)) and answer.n_centres == slow.n_centres, k
            # Its uncertainty: the last full refit's, and said so.
            assert prev.state == "settled" and answer.uncertainty.to_dict() == prev.uncertainty.to_dict(), k
            assert answer.uncertainty_from == prev.slices and answer.to_dict()["uncertainty_from"] == list(prev.slices)
            if pts is None:  # (an answer against localize on its slices: a refit's pose, not a prediction)
                model = Tracker("z001").frame_model
                pts = np.vstack([model.starts, model.ends])
                loc = localize(vol, frame="z001")
                assert loc.ok and np.abs(loc.pose.apply(pts) - answer.frame_to_lps.apply(pts)).max() < 1e-6
        prev = slow
    assert deferred >= 8  # most still images of a settled window are answered before the trust stages


def test_still_frame_is_not_called_moving():
    tp = render_trajectory("paper", {"phases": [{"kind": "still", "images": 12}], "order": "interleaved"}, seed=11,
                           **SMALL)
    _, ups = _run(tp)
    assert [u.state for u in ups].count("moving") == 0
    assert ups[-1].state == "settled" and len(ups[-1].slices) == 5  # one image per slab position


def test_ramp_is_moving_and_never_settled_across_it():
    traj = [{"kind": "still", "images": 4}, {"kind": "ramp", "images": 4, "shift_mm": [3.0, 0, 0],
                                             "rotate_deg": [0, 0, 2.0]}, {"kind": "still", "images": 3}]
    tp = render_trajectory("paper", traj, seed=5, **SMALL)
    _, ups = _run(tp)
    states = [u.state for u in ups]
    assert states[4:8] == ["moving"] * 4, states
    assert states[-1] == "settled"
    for u in ups[4:8]:
        assert u.slices in ((), (u.index,)) or min(u.slices) == u.index


def test_a_stream_that_loses_the_frame_says_lost_and_gives_no_pose():
    tp = render_trajectory("paper", [{"kind": "still", "images": 4}], seed=2, **SMALL)
    tracker, ups = _run(tp)
    assert ups[-1].state == "settled"
    v = tp.images[0].volume
    noise = np.random.default_rng(0).normal(0, 50, v.voxels[0].shape).astype(np.float32)
    up = tracker.update(noise, _geo(v), 10.0)
    assert up.state == "lost" and up.frame_to_lps is None and up.frame_to_ras is None and up.slices == ()
    d = up.to_dict()
    assert d["frame_to_lps"] is None and d["state"] == "lost"
    # ... and finds it again when it is back.
    again = [tracker.update(im.volume.voxels[0], _geo(im.volume), 11.0 + i) for i, im in enumerate(tp.images)]
    assert again[-1].state == "settled"


def test_tracker_refuses_bad_input_and_keeps_its_state():
    tp = render_trajectory("paper", [{"kind": "still", "images": 2}], seed=2, **SMALL)
    tracker, ups = _run(tp)
    v = tp.images[0].volume
    with pytest.raises(InputError, match="before the previous image"):
        tracker.update(v.voxels[0], _geo(v), 0.5)
    with pytest.raises(InputError, match="2D"):
        tracker.update(np.zeros(5), _geo(v), 3.0)
    with pytest.raises(InputError, match="one SliceGeometry per slice"):
        tracker.update(np.zeros((2, 8, 8)), _geo(v), 3.0)
    with pytest.raises(InputError, match="orientation"):
        SliceGeometry([0, 0, 0], [1, 0, 0], [1, 0, 0], (0.5, 0.5), 3.0)
    with pytest.raises(InputError, match="singular"):
        SliceGeometry.from_ijk_to_lps(np.diag([1.0, 1.0, 0.0, 1.0]))
    assert tracker.state == "settled" and tracker.n_images == 2


# ---------------------------------------------------------------------- replay


@pytest.fixture(scope="module")
def written(tmp_path_factory, step_track):
    tp, _ = step_track
    out = tmp_path_factory.mktemp("trajectory")
    write_trajectory(tp, out, nifti=True)
    return tp, out


def test_replay_reads_repeated_positions_in_acquisition_order(written, tmp_path):
    tp, out = written
    # Shuffle the file names: the order must come from the acquisition times.
    shuffled = tmp_path / "dicom"
    shuffled.mkdir()
    files = sorted((out / "dicom").glob("*.dcm"))
    perm = np.random.default_rng(1).permutation(len(files))
    for f, j in zip(files, perm):
        (shuffled / f"X{j:04d}.dcm").write_bytes(f.read_bytes())
    images = list(replay_images(shuffled))
    assert len(images) == len(tp.images)
    for im, ph, t in zip(images, tp.images, tp.times_s):
        assert im.time_s == pytest.approx(t, abs=1e-5)
        assert np.allclose(im.geometry.origin_lps, ph.volume.origins_lps[0], atol=1e-4)
    # the same positions recur (several passes over the slab)
    pos = [round(im.geometry.position_mm, 3) for im in images]
    assert len(set(pos)) == SMALL["n_slices"] < len(pos)


def test_replay_orders_by_instance_number_without_times():
    import pydicom

    a, b = pydicom.Dataset(), pydicom.Dataset()
    a.InstanceNumber, b.InstanceNumber = 2, 1
    order, times, rule = acquisition_order([a, b])
    assert order == [1, 0] and times == [None, None] and rule is None
    a.AcquisitionTime, b.AcquisitionTime = "120000.5", "120001"
    order, times, rule = acquisition_order([a, b])
    assert order == [0, 1] and times == pytest.approx([0.0, 0.5]) and rule == "AcquisitionTime"


def test_nifti_time_series_replays_like_the_dicom_series(written):
    tp, out = written
    nii = list(replay_images(out / "series.nii.gz"))
    n_pass = len(tp.images) // SMALL["n_slices"]
    assert len(nii) == n_pass * SMALL["n_slices"]
    for im, ph, t in zip(nii, tp.images, tp.times_s):
        assert im.time_s == pytest.approx(t)
        assert np.allclose(im.geometry.origin_lps, ph.volume.origins_lps[0], atol=1e-3)
        assert np.allclose(im.pixels, ph.volume.voxels[0], rtol=1e-6, atol=1e-3)


def _cli(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "zframe.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_cli_replay_writes_one_update_per_image(written, tmp_path):
    tp, out = written
    jsonl = tmp_path / "track.jsonl"
    r = _cli("track", out / "dicom", "--replay", "--out", jsonl, "--report", tmp_path / "track.html")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in jsonl.read_text().splitlines()]
    assert [x["index"] for x in lines] == list(range(len(tp.images)))
    for key in ("index", "time_s", "state", "frame_to_lps", "frame_to_ras", "uncertainty", "slices", "latency_ms",
                "pose_from", "pending"):
        assert all(key in x for x in lines)
    # Which updates were answered before the window's refit with their image, honestly:
    for x in lines:
        assert x["pose_from"] == (None if x["frame_to_lps"] is None else
                                  "warm refit, checks pending" if x["pending"] else "refit"), x
        assert x["pending"] in ([], [x["index"]]) and (not x["pending"] or (x["state"] == "settled"
                                                                            and x["index"] in x["slices"]))
        assert x["uncertainty_from"] == (None if x["uncertainty"] is None else "pose" if not x["pending"] else
                                         x["uncertainty_from"]) and (not x["pending"] or
                                                                     x["index"] not in x["uncertainty_from"]), x
    assert any(x["pending"] for x in lines) and any(x["pose_from"] == "refit" for x in lines)
    # --refit-first: every stage before each update; the same states and poses, none pending.
    slow = _cli("track", out / "dicom", "--replay", "--out", tmp_path / "slow.jsonl", "--refit-first")
    assert slow.returncode == 0, slow.stderr
    slow = [json.loads(x) for x in (tmp_path / "slow.jsonl").read_text().splitlines()]
    assert all(x["pending"] == [] and x["pose_from"] in ("refit", None) for x in slow)
    assert [(x["state"], x["frame_to_lps"], x["slices"]) for x in slow] == \
        [(x["state"], x["frame_to_lps"], x["slices"]) for x in lines]
    ras = np.array(lines[-1]["frame_to_ras"])
    lps = np.array(lines[-1]["frame_to_lps"])
    assert np.allclose(np.diag([-1, -1, 1, 1]) @ lps, ras)
    assert "<img" in (tmp_path / "track.html").read_text()
    # outputs are never replaced without --force, and never written into the input
    again = _cli("track", out / "dicom", "--replay", "--out", jsonl)
    assert again.returncode == 2 and "already exists" in again.stderr
    inside = _cli("track", out / "dicom", "--replay", "--out", out / "dicom" / "t.jsonl")
    assert inside.returncode == 2 and "inside the input folder" in inside.stderr


def test_cli_refuses_bad_arguments(tmp_path):
    r = _cli("track", "--replay")
    assert r.returncode == 2 and "needs the SERIES" in r.stderr
    r = _cli("track", tmp_path / "missing", "--replay")
    assert r.returncode == 2 and "no such file" in r.stderr
    r = _cli("track", tmp_path / "missing", "--replay", "--refit-first", "--answer-first")
    assert r.returncode == 2 and "not allowed with argument" in r.stderr
    (tmp_path / "empty").mkdir()
    r = _cli("track", tmp_path / "empty", "--replay")
    assert r.returncode == 2 and "no DICOM images" in r.stderr


# ---------------------------------------------------------------------- IGTL IMAGE input


def _image_message(pixels, geo: SliceGeometry, ts=None, **kw):
    import pyigtl

    m = geo.ijk_to_lps()
    msg = pyigtl.ImageMessage(np.asarray(pixels)[None], ijk_to_world_matrix=m, world_coordinate_system="lps",
                              timestamp=ts, device_name=kw.get("name", "Image"))
    return msg


def _raw(mtype: str, body: bytes, version=1, ts=0.0, crc=None, device="Image"):
    import pyigtl.messages as pm

    sec = int(ts)
    head = struct.pack("> H 12s 20s I I Q Q", version, mtype.encode(), device.encode(), sec, 0, len(body),
                       pm.CRC64(body) if crc is None else crc)
    return head + body


def _image_body(size=(8, 8, 1), stype=10, comps=1, matrix=None, data=None, sub=None):
    mat = matrix if matrix is not None else [0.5, 0, 0, 0, 0.5, 0, 0, 0, 3.0, 0, 0, 0]
    sub = sub or (0, 0, 0) + tuple(size)
    head = struct.pack("> H B B B B H H H 12f H H H H H H", 1, comps, stype, 2, 2, *size, *mat, *sub)
    if data is None:
        item = {2: 1, 3: 1, 4: 2, 5: 2, 6: 4, 7: 4, 10: 4, 11: 8}.get(stype, 4)
        data = b"\0" * (int(np.prod(size)) * item * comps)
    return head + data


@pytest.mark.parametrize("body, message", [
    (_image_body(stype=12), "scalar type 12 is not supported"),
    (_image_body(comps=3), "3 components"),
    (_image_body(data=b"\0" * 10), "needs 256 bytes"),
    (_image_body(matrix=[0.0] * 12), "all-zero matrix"),
    (_image_body(matrix=[0.5, 0, 0, 0.5, 0, 0, 0, 0, 3.0, 0, 0, 0]), "singular"),
    (_image_body(sub=(1, 0, 0, 7, 8, 1)), "subvolume"),
    (_image_body(matrix=[float("nan")] + [0.0] * 11), "NaN"),
])
def test_decode_image_refuses_bad_messages(body, message):
    from zframe.tracking.igtl_server import decode_image

    with pytest.raises(InputError, match=message):
        decode_image({"version": 1}, body)


def test_image_server_survives_hostile_senders(caplog):
    import logging

    from zframe.tracking.igtl_server import ImageServer

    caplog.set_level(logging.INFO, logger="zframe.tracking")
    good = _raw("IMAGE", _image_body())
    with ImageServer(0, queue_size=2, max_body_bytes=1 << 20, body_timeout_s=0.5) as server:
        addr = ("127.0.0.1", server.port)
        with socket.create_connection(addr) as s:  # bad ones first, each with a log line
            s.sendall(_raw("IMAGE", _image_body(stype=12)))
            s.sendall(_raw("IMAGE", _image_body(), crc=12345))
            s.sendall(_raw("STATUS", b"\0" * 30))  # another type: ignored
            for _ in range(5):  # a flood: the queue keeps the newest 2
                s.sendall(good)
            s.sendall(good[:80])  # then the sender vanishes mid-message
        with socket.create_connection(addr) as s:  # a body claimed far beyond the limit
            s.sendall(struct.pack("> H 12s 20s I I Q Q", 1, b"IMAGE", b"Big", 0, 0, 1 << 40, 0))
            time.sleep(0.3)
        deadline = time.monotonic() + 5
        while server.rejected < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        got = [server.get(0.5), server.get(0.5), server.get(0.1)]
    text = caplog.text
    assert server.rejected == 3 and server.dropped == 3 and server.received == 5
    assert got[0] is not None and got[1] is not None and got[2] is None
    assert "scalar type 12" in text and "CRC mismatch" in text and "dropped the oldest" in text
    assert "disconnected in the middle" in text and "connection closed" in text


def test_image_server_decodes_what_pyigtl_sends():
    from zframe.tracking.igtl_server import decode_image

    geo = SliceGeometry([10.0, -20.0, 5.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], (0.6, 0.5), 2.5)
    pix = np.arange(12 * 10, dtype=np.uint16).reshape(12, 10)
    payload = _image_message(pix, geo).pack()
    import pyigtl

    header = pyigtl.MessageBase.parse_header(payload[:58])
    pixels, geos = decode_image({"version": header["header_version"]}, payload[58:])
    assert pixels.shape == (1, 12, 10) and np.array_equal(pixels[0], pix)
    g = geos[0]
    assert np.allclose(g.origin_lps, geo.origin_lps, atol=1e-4) and np.allclose(g.row_dir, geo.row_dir)
    assert g.pixel_spacing_mm == pytest.approx(geo.pixel_spacing_mm) and g.slice_thickness_mm == pytest.approx(2.5)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_igtl_link_send_writes_any_messages_together_and_reconnects():
    """IgtlLink.send (PoseStream's way out): pyigtl messages and packed bytes, in order,
    on a socket with Nagle off; a receiver that closed is reconnected once."""
    import threading

    import pyigtl

    from zframe.igtl import IgtlError, IgtlLink

    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    got: list[bytes] = []

    def serve(n_conns):
        for k in range(n_conns):
            conn, _ = srv.accept()
            data = b""
            conn.settimeout(5)
            while len(data) < sizes[k]:
                chunk = conn.recv(1 << 16)
                if not chunk:
                    break
                data += chunk
            got.append(data)
            conn.close()

    string = pyigtl.StringMessage("settled index=3", device_name="ZFrameToScannerState")
    tf = pyigtl.TransformMessage(np.eye(4), device_name="ZFrameToScanner").pack()
    sizes = [len(tf) + len(string.pack()), len(tf)]
    th = threading.Thread(target=serve, args=(2,), daemon=True)
    th.start()
    with IgtlLink("127.0.0.1", port, timeout_s=5) as link:
        assert link.send(tf, string) == sizes[0]
        assert link._sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
        deadline = time.monotonic() + 5
        while link.connected and time.monotonic() < deadline:  # the receiver closes after reading
            time.sleep(0.01)
        assert link.send(tf) == sizes[1]  # over a new connection
        th.join(5)
        assert link.connections == 2
        with pytest.raises(TypeError):
            link.send("not a message")
    assert [len(g) for g in got] == sizes
    first = pyigtl.MessageBase.parse_header(got[0][:58])
    assert first["message_type"] == "TRANSFORM" and got[0][:len(tf)] == tf
    second = pyigtl.MessageBase.parse_header(got[0][len(tf):len(tf) + 58])
    assert second["message_type"] == "STRING" and second["device_name"] == "ZFrameToScannerState"
    srv.close()
    with pytest.raises(IgtlError, match="no OpenIGTLink server"):
        IgtlLink("127.0.0.1", port, timeout_s=1).send(tf)


@pytest.mark.slow
def test_live_igtl_stream_matches_the_replay_of_the_same_images(tmp_path):
    """pyigtl sends IMAGE messages of a moving phantom to ``zframe track --igtl-listen``;
    a pyigtl receiver gets the TRANSFORMs (and the state); each equals the replay."""
    import signal

    import pyigtl

    from zframe.tracking.igtl_server import decode_image

    traj = [{"kind": "still", "images": 3}, {"kind": "step", "shift_mm": [0.6, 0, 0], "rotate_deg": [0, 0, 0]},
            {"kind": "still", "images": 3}]
    tp = render_trajectory("paper", traj, seed=9, rows=192, cols=192, n_slices=3)
    messages = [_image_message(im.volume.voxels[0].astype(np.float32), _geo(im.volume), ts=1000.0 + t)
                for im, t in zip(tp.images, tp.times_s)]
    # The replay: the same images as the server decodes them.
    replay = Tracker("z001")
    expected = []
    for m in messages:
        payload = m.pack()
        pixels, geos = decode_image({"version": 1}, payload[58:])
        expected.append(replay.update(pixels, geos, pyigtl.MessageBase.parse_header(payload[:58])["timestamp"]))
    p_in, p_out = _free_port(), _free_port()
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    receiver = pyigtl.OpenIGTLinkServer(port=p_out, local_server=True)
    for s, h in old.items():
        signal.signal(s, h)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    jsonl = tmp_path / "live.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "zframe.cli", "track", "--igtl-listen", str(p_in), "--igtl",
                             f"127.0.0.1:{p_out}", "--igtl-every", "--out", str(jsonl), "--max-images",
                             str(len(messages))], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # wait for the listener
            try:
                socket.create_connection(("127.0.0.1", p_in), timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        sender = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=p_in)
        received = []
        for i, m in enumerate(messages):
            if i == 3:  # an image stamped before the last one: refused with a log line, the track goes on
                sender.send_message(_image_message(tp.images[0].volume.voxels[0].astype(np.float32),
                                                   _geo(tp.images[0].volume), ts=5.0), wait=True)
            sender.send_message(m, wait=True)
            state = receiver.wait_for_message("ZFrameToScannerState", timeout=60)
            assert state is not None and f"index={i} " in state.string, (i, state and state.string)
            tf = receiver.wait_for_message("ZFrameToScanner", timeout=0.5) if "pose=sent" in state.string else None
            received.append((state.string, tf))
        sender.stop()
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        receiver.stop()
    assert proc.returncode == 0, err
    assert "before the previous image" in err
    assert any(e.state == "moving" for e in expected) and expected[-1].state == "settled"
    for exp, (state, tf) in zip(expected, received):
        assert state.startswith(exp.state + " ")
        if exp.frame_to_ras is None:
            assert tf is None
            continue
        assert tf is not None and tf.metadata.get("ZFrameIndex") == str(exp.index)
        assert tf.metadata.get("TransformStatus") == ("OK" if exp.state == "settled" else "INVALID")
        assert tf.metadata.get("ZFramePoseFrom") == exp.pose_from  # (an early answer says so)
        assert np.abs(np.asarray(tf.matrix) - exp.frame_to_ras.matrix).max() < 1e-4  # float32 on the wire
    lines = [json.loads(x) for x in jsonl.read_text().splitlines()]
    assert [x["state"] for x in lines] == [e.state for e in expected]
    assert all(x["delivery_ms"] > 0 for x in lines)


# seed 21 by default; 24 and 27 (replicates of the same case) in .ci/run's slow step
@pytest.mark.parametrize("seed", [21, pytest.param(24, marks=pytest.mark.slow), pytest.param(27, marks=pytest.mark.slow)])
def test_a_second_step_soon_after_a_first_is_never_settled_at_the_old_pose(seed):
    """Two 0.5 mm steps two images apart: after the first the window holds one or two
    images, too little to tell a second step from an artefact (its test is weak), so the
    image that spoils its fit is left out without the old pose vouched for at it. Every
    settled pose is within the issue's 0.3 mm of the truth at its image (before: the old
    pose was called settled at the first image after the second step, 0.50 mm off)."""
    step = {"kind": "step", "shift_mm": [0.5, 0, 0], "rotate_deg": [0, 0, 0]}
    traj = [{"kind": "still", "images": 10}, step, {"kind": "still", "images": 2}, step,
            {"kind": "still", "images": 6}]
    tp = render_trajectory("paper", traj, seed=seed, **SMALL)
    _, ups = _run(tp)
    settled = [u for u in ups if u.ok]
    assert len(settled) >= 12 and ups[-1].ok
    worst = max(_err(tp, u)[0] for u in settled)
    assert worst < 0.3, [(u.index, u.state, round(_err(tp, u)[0], 3)) for u in settled]
    left = [u for u in ups if u.state == "acquiring" and u.index > 10]
    # (left out: by the thin window's rule, or as an image in doubt: MotionParams.doubt_alpha)
    assert all(u.frame_to_lps is None and ("rests on too little" in u.reason or "in doubt" in u.reason) for u in left)


def test_an_image_that_cannot_show_the_frame_is_lost_and_the_track_relocks_at_once():
    tp = render_trajectory("paper", [{"kind": "still", "images": 6}], seed=3, **SMALL)
    tracker, ups = _run(tp)
    assert ups[-1].state == "settled"
    v = tp.images[0].volume
    g = _geo(v)
    beyond = SliceGeometry(g.origin_lps + 80.0 * g.normal, g.row_dir, g.col_dir, g.pixel_spacing_mm,
                           g.slice_thickness_mm)  # 80 mm past the frame: no tube can be in it
    noise = np.random.default_rng(1).normal(0, 30, v.voxels[0].shape).astype(np.float32)
    up = tracker.update(noise, beyond, 20.0)
    assert up.state == "lost" and up.frame_to_lps is None and "cannot show the frame" in up.reason
    back = tracker.update(tp.images[2].volume.voxels[0], _geo(tp.images[2].volume), 21.0)
    assert back.state == "settled" and len(back.slices) == SMALL["n_slices"]


@pytest.mark.slow
def test_a_step_too_small_for_two_noisy_images_is_noticed_by_the_window_split():
    # Low SNR: one image cannot show a 0.5 degree tilt about L (its own rotation is
    # uncertain by about as much); the images after it together can.
    traj = [{"kind": "still", "images": 10}, {"kind": "step", "shift_mm": [0, 0, 0], "rotate_deg": [0.5, 0, 0]},
            {"kind": "still", "images": 8}]
    tp = render_trajectory("low-snr", traj, seed=5)
    _, ups = _run(tp)
    states = [u.state for u in ups]
    assert "moving" not in states[:10]
    noticed = [u for u in ups[10:] if u.state == "moving"]
    assert noticed and noticed[0].index <= 13 and noticed[0].moved_at == 10, states
    for u in ups[noticed[0].index + 1:]:
        if u.state == "settled":
            assert min(u.slices) >= 10
    mm, deg = _err(tp, ups[-1])
    assert mm < 0.1 and deg < 0.1


def test_cli_phantom_trajectory_writes_images_in_acquisition_order(tmp_path):
    import pydicom

    spec = tmp_path / "move.json"
    spec.write_text(json.dumps({"phases": [{"kind": "still", "images": 2},
                                           {"kind": "step", "shift_mm": [1, 0, 0], "rotate_deg": [0, 0, 0]},
                                           {"kind": "still", "images": 2}], "order": "interleaved",
                                "image_time_s": 0.5}))
    r = _cli("phantom", tmp_path / "out", "--trajectory", spec, "--slices", "3", "--rows", "160", "--cols", "160")
    assert r.returncode == 0, r.stderr
    truth = json.loads((tmp_path / "out" / "truth.json").read_text())
    assert [im["slab_index"] for im in truth["images"]] == [0, 2, 1, 0]
    assert [im["time_s"] for im in truth["images"]] == [0.0, 0.5, 1.0, 1.5]
    moved = np.array(truth["images"][2]["frame_to_lps"])[:3, 3] - np.array(truth["images"][1]["frame_to_lps"])[:3, 3]
    assert np.allclose(moved, [1, 0, 0])
    files = sorted((tmp_path / "out" / "dicom").glob("*.dcm"))
    ds = [pydicom.dcmread(f) for f in files]
    assert [int(d.InstanceNumber) for d in ds] == [1, 2, 3, 4]
    assert [d.AcquisitionTime for d in ds] == sorted(d.AcquisitionTime for d in ds)
    assert ds[0].ImagePositionPatient == ds[3].ImagePositionPatient  # a repeated position
    bad = _cli("phantom", tmp_path / "bad", "--trajectory", "wobble")
    assert bad.returncode == 2 and "neither a shipped trajectory" in bad.stderr


def test_replay_joins_series_of_one_stream_and_finds_a_lone_nifti(written, tmp_path):
    import pydicom

    tp, out = written
    split = tmp_path / "split"
    split.mkdir()
    for i, f in enumerate(sorted((out / "dicom").glob("*.dcm"))):
        ds = pydicom.dcmread(f)
        ds.SeriesInstanceUID = "1.2.826.0.1.3680043.8.498." + ("2" if i % 2 else "1")  # two series, one stream
        ds.save_as(split / f.name)
    warnings = []
    images = list(replay_images(split, warnings=warnings))
    assert len(images) == len(tp.images) and any("together" in w for w in warnings)
    assert [im.time_s for im in images] == pytest.approx(list(tp.times_s), abs=1e-5)
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / "series.nii.gz").write_bytes((out / "series.nii.gz").read_bytes())
    warnings = []
    assert len(list(replay_images(lone, warnings=warnings))) > 0 and "NIfTI" in warnings[0]


def test_track_params_are_checked():
    from zframe.tracking import MotionParams, TrackParams

    with pytest.raises(ValueError, match="alpha"):
        MotionParams(alpha=0.0)
    with pytest.raises(ValueError, match="settle_images"):
        TrackParams(settle_images=0)
    with pytest.raises(ValueError, match="warm"):
        TrackParams(warm="yes")
    with pytest.raises(TypeError, match="TrackParams"):
        Tracker("z001", params={"settle_images": 2})
    with pytest.raises(ValueError, match="centre_method"):
        Tracker("z001", centre_method="median")


def test_an_unexpected_failure_inside_the_tracker_costs_one_lost_update(monkeypatch, caplog):
    import logging

    from zframe.tracking import stages

    from zframe.tracking import TrackParams

    tp = render_trajectory("paper", [{"kind": "still", "images": 4}], seed=2, **SMALL)
    # (defer_split_margin=1: every still image of a settled window is answered first)
    tracker, ups = _run(tp, Tracker("z001", params=TrackParams(defer_refit=True, defer_split_margin=1.0)))
    assert ups[-1].state == "settled"

    def broken(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(stages, "refine", broken)
    monkeypatch.setattr(stages, "warm", broken)
    caplog.set_level(logging.ERROR, logger="zframe.tracking")
    up = tracker.update(tp.images[0].volume.voxels[0], _geo(tp.images[0].volume), 10.0)
    # A still image of a settled window is answered before the trust stages, which fail
    # (the answer's pose is the window's warm refit with it); the failure costs the refit's update.
    assert up.pending == (4,) and up.state == "settled" and tracker.pending
    up = tracker.refit()
    assert up.state == "lost" and up.frame_to_lps is None and "boom" in up.reason and "boom" in caplog.text
    assert not tracker.pending and tracker._fit is None  # (the track starts afresh)
    monkeypatch.undo()
    again = [tracker.update(im.volume.voxels[0], _geo(im.volume), 11.0 + i) for i, im in enumerate(tp.images)]
    assert again[-1].state == "settled" and again[-1].index == 8


def test_trust_stages_that_overturn_an_early_answer_are_reported_with_the_next_image(monkeypatch):
    """An early answer (the warm refit with the image, split-tested) whose later stages
    find what it could not (here: localize's consistency test, made to see a move) is
    overturned by its refit, and the next update says ``moving`` with the refit's
    ``moved_at``: the notice is never lost from the state stream."""
    from zframe.tracking import stages

    tp = render_trajectory("paper", [{"kind": "still", "images": 8}], seed=2, **SMALL)
    tracker, ups = _run(tp)
    assert ups[-1].state == "settled"
    real = stages.warm

    def disagree(volume, detections, labels, prior, settings, start=None):
        fit, why = real(volume, detections, labels, prior, settings, start=start)
        return replace(fit, ok=False, moved=True, error="slices 0-1 and 2-4 want poses 0.6 mm apart"), why

    from dataclasses import replace

    monkeypatch.setattr(stages, "warm", disagree)
    v = tp.images[3].volume
    answer = tracker.update(v.voxels[0], _geo(v), 20.0)
    assert answer.state == "settled" and answer.pending == (8,) and answer.pose_from == "warm refit, checks pending"
    done = tracker.refit()
    assert done.state == "moving" and done.pending == () and "disagree" in done.reason
    monkeypatch.undo()
    v = tp.images[4].volume
    nxt = tracker.update(v.voxels[0], _geo(v), 21.0)
    assert nxt.state == "moving" and nxt.moved_at == done.moved_at and "after its answer" in nxt.reason, nxt.reason


# ---------------------------------------------------------------------- the warm route


def _window_vs_localize(tracker, frame="z001"):
    """The tracker's window fit against localize on the window's images: (pose gap at the
    tube end points mm, |TRE95 difference| mm, both ok?)."""
    fit = tracker._fit
    vol, _ = tracker.window_volume()
    loc = localize(vol, frame=frame)
    pts = np.vstack([tracker.frame_model.starts, tracker.frame_model.ends])
    gap = float(np.abs(loc.pose.apply(pts) - fit.pose.apply(pts)).max())
    tre = abs(loc.uncertainty.tre_95_mm - fit.uncertainty.tre_95_mm)
    return gap, tre, (loc.ok, fit.ok)


@pytest.mark.parametrize("order", ["sequential", "interleaved"])
def test_still_frames_are_refitted_by_the_warm_route_and_equal_localize(order):
    """How often the warm route is taken on still frames, and that every refit (warm or
    not) is localize's on the window: pose to 1e-6 mm, the same TRE bound and verdict."""
    routes, gaps = [], []
    for seed in (3, 9):
        tp = render_trajectory("paper", {"phases": [{"kind": "still", "images": 12}], "order": order}, seed=seed,
                               **SMALL)
        tracker = Tracker("z001")
        for im, t in zip(tp.images, tp.times_s):
            warm_before, before = tracker.route_counts["warm"], sum(tracker.route_counts.values())
            up = tracker.update(im.volume.voxels[0], _geo(im.volume), float(t))
            up = tracker.refit() or up  # (the refit of a still image answered before it)
            if sum(tracker.route_counts.values()) == before:
                continue
            routes.append("warm" if tracker.route_counts["warm"] > warm_before else "localize")
            gap, tre, (loc_ok, fit_ok) = _window_vs_localize(tracker)
            gaps.append(gap)
            assert gap < 1e-6 and tre < 1e-6 and loc_ok == fit_ok, (seed, up.index, routes[-1], gap, tre)
            assert up.state == "settled" and up.frame_to_lps is tracker._fit.pose
    print(f"{order}: {routes.count('warm')} of {len(routes)} still refits by the warm route, worst gap "
          f"{max(gaps):.1e} mm")
    assert len(routes) == 22 and routes.count("warm") >= 20


def _settled_window(seed=5, images=6):
    tp = render_trajectory("paper", [{"kind": "still", "images": images}], seed=seed, **SMALL)
    tracker, ups = _run(tp)
    assert ups[-1].state == "settled"
    from zframe.plane import SliceStack
    from zframe.tracking import stages

    vol, ordered, raw = tracker._volume()
    known = tracker._fit.labels_by_image({w.image.index: w.detections for w in tracker._window})
    labels = {k: known[im.index] for k, im in enumerate(ordered)}
    return tracker, stages, SliceStack.from_volume(vol), raw, labels


def test_the_warm_route_is_closed_where_localize_could_end_elsewhere(monkeypatch):
    import dataclasses

    tracker, stages, stack, raw, labels = _settled_window()
    pose, settings = tracker._fit.pose, tracker.settings
    start, why = stages.warm_start(stack, raw, labels, pose, settings)
    assert start is not None and why == ""
    # The ranking would cut candidates: it decides which blobs the stages see.
    cap = settings.detection.max_candidates
    crowded = dict(raw)
    crowded[1] = dataclasses.replace(raw[1], blobs=list(raw[1].blobs) * (cap // len(raw[1].blobs) + 1))
    assert stages.warm_start(stack, crowded, labels, pose, settings)[1].startswith(f"more than {cap} candidates")
    # A label the refitted pose does not make (a tube left unlabelled in one slice).
    k = next(k for k, a in labels.items() if sum(c is not None for c in a) >= 5)
    t = next(t for t, c in enumerate(labels[k]) if c is not None)
    changed = dict(labels)
    changed[k] = tuple(None if i == t else c for i, c in enumerate(labels[k]))
    assert stages.warm_start(stack, raw, changed, pose, settings)[1] == "the labels changed at the refitted pose"
    # A residual near the outlier threshold (here: every one, with the margin made 100 %).
    monkeypatch.setattr(stages, "INLIER_MARGIN", 1.0)
    assert stages.warm_start(stack, raw, labels, pose, settings)[1].startswith("a residual within 100%")


def test_an_image_whose_candidates_the_ranking_would_cut_is_refitted_by_localize():
    from scipy.ndimage import gaussian_filter

    tp = render_trajectory("paper", [{"kind": "still", "images": 4}], seed=6, n_slices=3)
    tracker, ups = _run(tp)
    assert ups[-1].state == "settled"
    v = tp.images[1].volume
    img = v.voxels[0].copy()
    # Tube-sized bright discs in a band along the image's edges, away from the frame:
    # more candidates than the cross-slice ranking keeps.
    n = img.shape[0]
    yy, xx = np.mgrid[:n, :n]
    r_px = tracker.settings.radius_mm / v.pixel_spacing_mm[0]
    dots = np.zeros_like(img)
    for i in range(14, n - 14, 18):
        for r, c in ((14, i), (n - 15, i), (i, 14), (i, n - 15)):
            dots[(yy - r) ** 2 + (xx - c) ** 2 <= r_px**2] = 1.0
    img = img + gaussian_filter(dots, 1.0) * float(np.percentile(img, 99.5))
    up = tracker.update(img, _geo(v), 10.0)
    up = tracker.refit() or up
    assert len(tracker._window[-1].detections.blobs) > tracker.settings.detection.max_candidates
    assert any(k.startswith("localize: more than") for k in tracker.route_counts), dict(tracker.route_counts)
    assert up.state == "settled"
    gap, tre, (loc_ok, fit_ok) = _window_vs_localize(tracker)
    assert gap < 1e-6 and tre < 1e-6 and loc_ok and fit_ok
