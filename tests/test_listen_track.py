"""``zframe listen --track`` (issue 22 item 3): a moving-phantom series pushed to the node
one instance at a time gives one update per instance in ``OUT/<series>/track.jsonl``,
the same states and poses as ``zframe track OUT/<series>/dicom --replay --out`` of the
stored images; the node's rules hold (allow-list, refusals, a bounded queue that never
holds back a C-STORE, track files never overwritten).

Senders: pynetdicom's own client, and DCMTK's ``storescu`` (skipped, naming it, when
absent) against the ``zframe listen --track`` command. Every wait polls with a generous
timeout (a loaded machine); nothing asserts on a fixed sleep.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pydicom
import pytest

pynetdicom = pytest.importorskip("pynetdicom")
pyigtl = pytest.importorskip("pyigtl")

from pynetdicom import AE
from pynetdicom.sop_class import EnhancedMRImageStorage, MRImageStorage

from zframe.cli import main
from zframe.consistency import pose_difference
from zframe.phantom.trajectory import render_trajectory, write_trajectory
from zframe.scanner import safe_name
from zframe.scanner.dimse_routing import route_by_kind
from zframe.scanner.tracks import SeriesTracks, TrackConfig
from enhanced_mr import enhanced_mr
from netutil import free_port, wait_for
from nodelog import make_node, node_log  # noqa: F401 (fixtures)

REPO = Path(__file__).resolve().parents[1]
WAIT_S = 90.0  # generous: a loaded 2-core machine
IDLE_S = 0.3
# A step of 1 mm after 6 still images, then 5 still (test_tracking's small field of view).
TRAJ = [{"kind": "still", "images": 6}, {"kind": "step", "shift_mm": [1.0, 0.0, 0.0], "rotate_deg": [0, 0, 0]},
        {"kind": "still", "images": 5}]
SMALL = {"rows": 192, "cols": 192, "n_slices": 5}
# What must agree between the node's track and the replay (timings and delivery differ).
SAME_KEYS = ("index", "time_s", "state", "slices", "moved_at", "n_centres", "images", "pending", "pose_from")


@pytest.fixture(scope="module")
def moving(tmp_path_factory):
    """The moving-phantom series (11 images over a 5-slice slab, repeated positions), as
    ``zframe phantom --trajectory`` writes it, in acquisition order."""
    tp = render_trajectory("paper", TRAJ, seed=4, **SMALL)
    out = tmp_path_factory.mktemp("moving")
    files = write_trajectory(tp, out)["dicom"]
    uid = str(pydicom.dcmread(files[0], stop_before_pixels=True).SeriesInstanceUID)
    return tp, files, uid


def _associate(port: int, ae_title: str = "SCANNER"):
    ae = AE(ae_title=ae_title)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = WAIT_S
    ae.add_requested_context(MRImageStorage)
    ae.add_requested_context(EnhancedMRImageStorage)
    assoc = ae.associate("127.0.0.1", port, ae_title="ZFRAME")
    if assoc.is_established:
        route_by_kind(assoc)  # (the reactor/send race of pynetdicom, fixed on both sides)
    return assoc


def _lines(path: Path) -> list[dict]:
    """The complete lines of a track file being written (a line still being written, not
    yet ended by its newline, is left for the next poll)."""
    if not path.is_file():
        return []
    text = path.read_text()
    return [json.loads(x) for x in text[: text.rfind("\n") + 1].splitlines()]


def _replay(dicom: Path, out: Path) -> list[dict]:
    """``zframe track DICOM --replay --out OUT`` (in this process) and its lines."""
    code = main(["track", str(dicom), "--replay", "--out", str(out)])
    assert code == 0
    return _lines(out)


def _assert_same_track(node: list[dict], replay: list[dict]) -> None:
    """The same updates: states, windows, and poses to 1e-6 mm."""
    assert len(node) == len(replay)
    for a, b in zip(node, replay):
        for k in SAME_KEYS:
            assert a[k] == b[k], (k, a["index"], a[k], b[k])
        for k in ("frame_to_lps", "frame_to_ras"):
            if b[k] is None:
                assert a[k] is None
            else:
                np.testing.assert_allclose(np.array(a[k]), np.array(b[k]), rtol=0, atol=1e-6)
        if b["uncertainty"] is None:
            assert a["uncertainty"] is None
        else:
            assert a["uncertainty"]["tre_95_mm"] == pytest.approx(b["uncertainty"]["tre_95_mm"], abs=1e-9)


def _assert_follows_truth(tp, lines: list[dict]) -> None:
    """The track is worth comparing: it settles, notices the step within 2 images and its
    settled poses are the truth at their image (<= 0.3 mm, the issue's bound)."""
    states = [x["state"] for x in lines]
    step = TRAJ[0]["images"]
    assert "moving" in states[step:step + 2] and states[-1] == "settled" and states[1] == "settled"
    for x in lines:
        if x["state"] == "settled":
            im = tp.images[x["index"]]
            from zframe.transform import RigidTransform

            mm, _deg = pose_difference(im.frame, RigidTransform.from_matrix(np.array(x["frame_to_lps"])),
                                       im.frame_to_lps)
            assert mm <= 0.3, (x["index"], mm)


# ----------------------------------------------------------------------------- pynetdicom
def test_each_instance_pushed_is_one_update_equal_to_the_replay(make_node, node_log, moving, tmp_path):
    """pynetdicom pushes the moving series one C-STORE at a time, each after the line of
    the one before appeared (as a real-time sequence streams); the node's track equals the
    replay of the stored images; a TRANSFORM per settled update reaches the receiver; a
    caller not on the allow-list stores and tracks nothing."""
    tp, files, uid = moving
    receiver = pyigtl.OpenIGTLinkServer(port=free_port(), local_server=True)
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # (pyigtl replaces them)
    try:
        node = make_node(allow_ae=["SCANNER"], track=TrackConfig(igtl=("127.0.0.1", receiver.port)))
        port = node.address[1]
        other = _associate(port, "INTRUDER")
        assert not other.is_established
        node_log.wait_for("association from AE 'INTRUDER'")
        track = tmp_path / "out" / safe_name(uid) / "track.jsonl"
        assoc = _associate(port)
        assert assoc.is_established
        got = []  # (state STRING, TRANSFORM or None) per update, as the robot receives them
        try:
            for i, f in enumerate(files):
                assert int(assoc.send_c_store(pydicom.dcmread(f)).Status) == 0
                wait_for(lambda: len(_lines(track)) == i + 1, f"the update of instance {i}", WAIT_S)
                state = receiver.wait_for_message("ZFrameTrackState", timeout=WAIT_S)
                assert state is not None and f"index={i} " in state.string, (i, state and state.string)
                tf = receiver.wait_for_message("ZFrameTrack", timeout=WAIT_S) if "pose=sent" in state.string else None
                got.append((state.string, tf))
        finally:
            assoc.release()
        node.stop()
    finally:
        receiver.stop()
        for s, h in saved.items():
            signal.signal(s, h)
    lines = _lines(track)
    assert [x["sop_instance_uid"] for x in lines] == [str(pydicom.dcmread(f).SOPInstanceUID) for f in files]
    assert all(x["delivery_ms"] >= 0 for x in lines)
    _assert_follows_truth(tp, lines)
    _assert_same_track(lines, _replay(tmp_path / "out" / safe_name(uid) / "dicom", tmp_path / "replay.jsonl"))
    for x, (state, tf) in zip(lines, got):  # settled poses only (no --track-igtl-every); the state of every update
        assert state.startswith(x["state"] + " ")
        assert (tf is None) == (x["state"] != "settled")
        if tf is not None:
            assert tf.metadata.get("ZFrameIndex") == str(x["index"]) and tf.metadata.get("TransformStatus") == "OK"
            np.testing.assert_allclose(np.asarray(tf.matrix, float), np.array(x["frame_to_ras"]), atol=1e-4)


def test_the_stream_follows_the_newest_series(make_node, node_log, moving, tmp_path):
    """Two series tracked at once: --track-igtl carries the updates of the series that
    started last; the older one's later updates go to its track.jsonl only."""
    tp, files, uid = moving
    second = tmp_path / "second"
    second.mkdir()
    uid2 = pydicom.uid.generate_uid()
    copies = [_broken(f, second / f.name, SeriesInstanceUID=uid2) for f in files[:2]]
    receiver = pyigtl.OpenIGTLinkServer(port=free_port(), local_server=True)
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # (pyigtl replaces them)
    try:
        node = make_node(track=TrackConfig(igtl=("127.0.0.1", receiver.port)))
        states = []
        for f, series, n in [(files[0], uid, 1), (files[1], uid, 2), (copies[0], uid2, 1), (copies[1], uid2, 2),
                             (files[2], uid, 3)]:
            assoc = _associate(node.address[1])
            try:
                assert int(assoc.send_c_store(pydicom.dcmread(f)).Status) == 0
            finally:
                assoc.release()
            track = tmp_path / "out" / safe_name(series) / "track.jsonl"
            wait_for(lambda: len(_lines(track)) == n, f"update {n} of series {series}", WAIT_S)
            msg = receiver.wait_for_message("ZFrameTrackState", timeout=2.0 if series == uid and n == 3 else WAIT_S)
            states.append(None if msg is None else msg.string)
        node.stop()
    finally:
        receiver.stop()
        for s, h in saved.items():
            signal.signal(s, h)
    assert [x and x.split()[1] for x in states] == ["index=0", "index=1", "index=0", "index=1", None]
    assert len(_lines(tmp_path / "out" / safe_name(uid) / "track.jsonl")) == 3
    assert f"series {uid}: its track updates no longer go to OpenIGTLink" in node_log.text()


def _broken(src: Path, dst: Path, **attrs) -> Path:
    ds = pydicom.dcmread(src)
    for k, v in attrs.items():
        if v is None:
            delattr(ds, k)
        else:
            setattr(ds, k, v)
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = pydicom.uid.generate_uid()
    ds.save_as(dst, enforce_file_format=True)
    return dst


def test_a_bad_instance_in_the_middle_is_a_log_line_and_the_track_goes_on(make_node, node_log, moving, tmp_path):
    """In the middle of the series: one instance the node refuses (no Pixel Data: 0xC212)
    and one it stores that cannot be tracked (ImageOrientationPatient all zero); each is
    a log line, the others are tracked, and the track equals the replay of what is stored
    (which skips the untrackable file too); the localization calls the series incomplete."""
    tp, files, uid = moving
    refused = _broken(files[3], tmp_path / "nopixels.dcm", PixelData=None)
    untrackable = _broken(files[3], tmp_path / "badiop.dcm", ImageOrientationPatient=[0, 0, 0, 0, 0, 0])
    node = make_node(track=TrackConfig())
    assoc = _associate(node.address[1])
    assert assoc.is_established
    try:
        statuses = [int(assoc.send_c_store(pydicom.dcmread(f)).Status)
                    for f in [*files[:3], refused, untrackable, *files[3:]]]
    finally:
        assoc.release()
    assert statuses == [0] * 3 + [0xC212, 0] + [0] * (len(files) - 3)
    track = tmp_path / "out" / safe_name(uid) / "track.jsonl"
    wait_for(lambda: len(_lines(track)) == len(files), "an update per good instance", WAIT_S)
    node_log.wait_for("refused (0xC212)")
    line = node_log.wait_for("ImageOrientationPatient (0020,0037): the row direction has length 0")
    assert "NOT tracked" in line and "the track goes on" in line 
    assert safe_name(str(pydicom.dcmread(untrackable, stop_before_pixels=True).SOPInstanceUID)) in line
    node.stop()
    lines = _lines(track)
    assert [x["index"] for x in lines] == list(range(len(files)))
    _assert_follows_truth(tp, lines)
    stored = tmp_path / "out" / safe_name(uid) / "dicom"
    _assert_same_track(lines, _replay(stored, tmp_path / "replay.jsonl"))
    result = json.loads((tmp_path / "out" / safe_name(uid) / "result.json").read_text())
    assert result["status"] == "incomplete"  # (the localization's rule for a refused instance, unchanged)


def test_enhanced_mr_instances_give_an_update_per_frame(make_node, node_log, moving, tmp_path):
    """The moving series as two multi-frame (Enhanced MR) instances, frames timed: an update
    per frame, in frame order, the same as the replay of the two stored files."""
    from pydicom.uid import generate_uid

    tp, files, uid = moving
    series = generate_uid()
    parts = [enhanced_mr(group, tmp_path / f"enhanced{k}.dcm", series, generate_uid(), instance_number=k + 1,
                         frame_times=True) for k, group in enumerate((files[:5], files[5:]))]
    node = make_node(track=TrackConfig())
    assoc = _associate(node.address[1])
    try:
        assert [int(assoc.send_c_store(pydicom.dcmread(f)).Status) for f in parts] == [0, 0]
    finally:
        assoc.release()
    track = tmp_path / "out" / safe_name(series) / "track.jsonl"
    wait_for(lambda: len(_lines(track)) == len(files), "an update per frame", WAIT_S)
    node.stop()
    lines = _lines(track)
    assert [x["time_s"] for x in lines] == pytest.approx(list(tp.times_s), abs=1e-6)
    _assert_follows_truth(tp, lines)
    _assert_same_track(lines, _replay(tmp_path / "out" / safe_name(series) / "dicom", tmp_path / "replay.jsonl"))


def test_images_that_stop_showing_the_frame_are_lost_never_an_old_pose(make_node, node_log, moving, tmp_path):
    """Three images of the frame, then two blank ones at the next slab positions and times
    (the frame gone from view): the track says lost with no pose, as its replay does."""
    tp, files, uid = moving
    blank = []
    for i in (3, 4):
        ds = pydicom.dcmread(files[i])
        ds.PixelData = bytes(len(ds.PixelData))
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = pydicom.uid.generate_uid()
        ds.save_as(tmp_path / f"blank{i}.dcm", enforce_file_format=True)
        blank.append(tmp_path / f"blank{i}.dcm")
    node = make_node(track=TrackConfig())
    assoc = _associate(node.address[1])
    try:
        assert [int(assoc.send_c_store(pydicom.dcmread(f)).Status) for f in [*files[:3], *blank]] == [0] * 5
    finally:
        assoc.release()
    track = tmp_path / "out" / safe_name(uid) / "track.jsonl"
    wait_for(lambda: len(_lines(track)) == 5, "5 updates", WAIT_S)
    node.stop()
    lines = _lines(track)
    assert [x["state"] for x in lines] == ["acquiring", "settled", "settled", "lost", "lost"]
    assert all(x["frame_to_lps"] is None and x["frame_to_ras"] is None for x in lines[3:])
    _assert_same_track(lines, _replay(tmp_path / "out" / safe_name(uid) / "dicom", tmp_path / "replay.jsonl"))


def test_an_instance_acquired_before_the_last_tracked_one_is_not_tracked(make_node, node_log, moving, tmp_path):
    """Arrival order is tracking order: an instance that arrives after a later-acquired one
    is stored (and localized with its series) but not tracked, with a log line."""
    tp, files, uid = moving
    node = make_node(track=TrackConfig())
    assoc = _associate(node.address[1])
    order = [0, 1, 3, 2, 4]
    try:
        assert [int(assoc.send_c_store(pydicom.dcmread(files[i])).Status) for i in order] == [0] * 5
    finally:
        assoc.release()
    track = tmp_path / "out" / safe_name(uid) / "track.jsonl"
    line = node_log.wait_for("before the previous image's")  # (the stored file, named by its SOP Instance UID)
    sop2 = str(pydicom.dcmread(files[2], stop_before_pixels=True).SOPInstanceUID)
    assert safe_name(sop2) in line
    wait_for(lambda: len(_lines(track)) == 4, "4 updates", WAIT_S)
    node.stop()
    lines = _lines(track)
    assert [x["time_s"] for x in lines] == [0.0, 1.0, 3.0, 4.0]
    assert len(list((tmp_path / "out" / safe_name(uid) / "dicom").glob("*.dcm"))) == 5


def test_an_instance_in_another_frame_of_reference_is_not_tracked(make_node, node_log, moving, tmp_path):
    """Positions in one frame of reference mean nothing in another: an instance of the
    series in another FrameOfReferenceUID is stored, not tracked (a log line), and the
    track goes on with the next."""
    tp, files, uid = moving
    other = _broken(files[3], tmp_path / "otherfor.dcm", FrameOfReferenceUID=pydicom.uid.generate_uid())
    node = make_node(track=TrackConfig())
    assoc = _associate(node.address[1])
    try:
        sent = [*files[:3], other, files[3]]
        assert [int(assoc.send_c_store(pydicom.dcmread(f)).Status) for f in sent] == [0] * 5
    finally:
        assoc.release()
    track = tmp_path / "out" / safe_name(uid) / "track.jsonl"
    line = node_log.wait_for("is not the track's")
    assert "NOT tracked: its FrameOfReferenceUID (0020,0052)" in line and "the track goes on" in line
    wait_for(lambda: len(_lines(track)) == 4, "4 updates", WAIT_S)
    node.stop()
    lines = _lines(track)
    assert [x["index"] for x in lines] == [0, 1, 2, 3] and lines[-1]["state"] == "settled"
    assert lines[-1]["sop_instance_uid"] == str(pydicom.dcmread(files[3], stop_before_pixels=True).SOPInstanceUID)


def test_a_series_the_filter_leaves_out_is_stored_not_tracked(make_node, node_log, moving, tmp_path):
    tp, files, uid = moving
    node = make_node(track=TrackConfig(), series_filter="^localizer$")
    assoc = _associate(node.address[1])
    try:
        assert [int(assoc.send_c_store(pydicom.dcmread(f)).Status) for f in files[:2]] == [0, 0]
    finally:
        assoc.release()
    assert node.tracks.queued == 0  # (queued, if at all, before the C-STORE is answered)
    node.stop()
    assert len(list((tmp_path / "out" / safe_name(uid) / "dicom").glob("*.dcm"))) == 2
    assert not (tmp_path / "out" / safe_name(uid) / "track.jsonl").exists()


def test_a_flood_never_holds_back_a_c_store_and_drops_the_oldest(make_node, node_log, moving, tmp_path,
                                                                 monkeypatch):
    """The tracker held up (its worker blocked on its first instance): every C-STORE is
    still answered at once, at most --track-queue instances wait, the oldest waiting are
    dropped (a log line and a count each), and what was dropped is stored all the same."""
    tp, files, uid = moving
    gate, entered = threading.Event(), threading.Event()
    track_one = SeriesTracks._track

    def held(self, item):
        entered.set()
        assert gate.wait(WAIT_S)
        return track_one(self, item)

    monkeypatch.setattr(SeriesTracks, "_track", held)
    node = make_node(track=TrackConfig(queue=2))
    assoc = _associate(node.address[1])
    try:
        assert int(assoc.send_c_store(pydicom.dcmread(files[0])).Status) == 0
        assert entered.wait(WAIT_S)
        peak = 0
        for f in files[1:]:
            assert int(assoc.send_c_store(pydicom.dcmread(f)).Status) == 0  # (answered with the worker blocked)
            peak = max(peak, node.tracks.waiting())
    finally:
        assoc.release()
    assert peak <= 2 + 1  # the queue, and the one being tracked
    n_drop = len(files) - 1 - 2
    assert node.tracks.dropped == n_drop
    assert node_log.text().count("the tracker is behind") == n_drop
    gate.set()
    track = tmp_path / "out" / safe_name(uid) / "track.jsonl"
    wait_for(lambda: len(_lines(track)) == 3, "the 3 instances not dropped", WAIT_S)
    node.stop()
    assert [x["sop_instance_uid"] for x in _lines(track)] == [
        str(pydicom.dcmread(f, stop_before_pixels=True).SOPInstanceUID) for f in (files[0], *files[-2:])]
    assert len(list((tmp_path / "out" / safe_name(uid) / "dicom").glob("*.dcm"))) == len(files)


def test_track_files_are_never_overwritten(make_node, node_log, moving, tmp_path):
    """A track.jsonl left by an earlier run is kept (the new track is track-2.jsonl); with
    one series tracked at a time, a second series closes the first's track, and more of
    the first starts track-3.jsonl."""
    tp, files, uid = moving
    out = tmp_path / "out"
    folder = out / safe_name(uid)
    (folder / "dicom").mkdir(parents=True)
    (out / ".zframe-node").write_text("earlier run\n")
    (folder / "track.jsonl").write_text("earlier\n")
    other = tmp_path / "other"
    other.mkdir()
    second = _broken(files[0], other / "x.dcm", SeriesInstanceUID=pydicom.uid.generate_uid())
    uid2 = str(pydicom.dcmread(second, stop_before_pixels=True).SeriesInstanceUID)
    node = make_node(out=out, track=TrackConfig(max_series=1))
    for group in ([files[0], files[1]], [second], [files[2]]):
        assoc = _associate(node.address[1])
        try:
            assert [int(assoc.send_c_store(pydicom.dcmread(f)).Status) for f in group] == [0] * len(group)
        finally:
            assoc.release()
        wait_for(lambda: node.tracks.waiting() == 0, "the group tracked", WAIT_S)
    wait_for(lambda: (folder / "track-3.jsonl").is_file(), "track-3.jsonl", WAIT_S)
    node.stop()
    assert (folder / "track.jsonl").read_text() == "earlier\n"
    assert [x["index"] for x in _lines(folder / "track-2.jsonl")] == [0, 1]
    assert [x["index"] for x in _lines(folder / "track-3.jsonl")] == [0]
    assert len(_lines(out / safe_name(uid2) / "track.jsonl")) == 1
    assert "earlier track file(s) of this series kept" in node_log.text()


def test_track_options_need_track(tmp_path, capsys):
    code = main(["listen", "--port", "0", "--out", str(tmp_path / "o"), "--track-igtl", "127.0.0.1:1"])
    assert code == 2 and "--track-igtl needs --track" in capsys.readouterr().err
    code = main(["listen", "--port", "0", "--out", str(tmp_path / "o"), "--track", "--track-igtl", "nohost"])
    assert code == 2 and "--track-igtl expects HOST:PORT" in capsys.readouterr().err  # the flag given, named
    code = main(["listen", "--port", "0", "--out", str(tmp_path / "o"), "--track", "--track-queue", "0"])
    assert code == 2 and "--track-queue must be an integer" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- DCMTK storescu
def _dcmtk(name: str) -> str | None:
    """DCMTK's ``name`` on PATH (pynetdicom installs Python apps of the same names)."""
    for folder in os.environ.get("PATH", "").split(os.pathsep) + ["/usr/bin"]:
        exe = shutil.which(name, path=folder or None)
        if exe is None:
            continue
        try:
            out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30).stdout
        except (OSError, subprocess.SubprocessError):
            continue
        if "dcmtk" in out.lower():
            return exe
    return None


def test_dcmtk_storescu_to_zframe_listen_track(moving, tmp_path):
    """The command as a scanner meets it: ``zframe listen --track`` in its own process,
    DCMTK's storescu sending each instance over its own association (a real-time
    sequence pushing images one at a time); SIGTERM stops it; the track equals the replay."""
    storescu = _dcmtk("storescu")
    if storescu is None:
        pytest.skip("DCMTK's storescu is not installed (Debian package dcmtk)")
    tp, files, uid = moving
    port = free_port()
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "zframe.cli", "listen", "--port", str(port), "--out", str(out),
                             "--idle-s", str(IDLE_S), "--no-report", "--track", "--allow-ae", "SCANNER"],
                            stderr=subprocess.PIPE, text=True, env=env)
    lines_err: list[str] = []
    reader = threading.Thread(target=lambda: lines_err.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        wait_for(lambda: any("listening on" in x for x in lines_err), "the node to listen", WAIT_S)
        assert any("tracking every instance" in x for x in lines_err)
        track = out / safe_name(uid) / "track.jsonl"
        for i, f in enumerate(files):
            r = subprocess.run([storescu, "-aet", "SCANNER", "-aec", "ZFRAME", "127.0.0.1", str(port), str(f)],
                               capture_output=True, text=True, timeout=WAIT_S)
            assert r.returncode == 0, r.stderr
            wait_for(lambda: len(_lines(track)) == i + 1, f"the update of instance {i}", WAIT_S)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    reader.join(5)
    assert code == 0, "".join(lines_err[-20:])
    text = "".join(lines_err)
    assert "track closed (the node stopped)" in text and f"{len(files)} update(s)" in text
    lines = _lines(track)
    _assert_follows_truth(tp, lines)
    _assert_same_track(lines, _replay(out / safe_name(uid) / "dicom", tmp_path / "replay.jsonl"))
