"""The scanner node (``zframe listen`` / ``zframe watch``) on loopback, driven by
pynetdicom's own client (an AE as SCU) and pyigtl servers standing in for the robot.

Every wait polls with a generous timeout (the machine may be loaded); nothing asserts
on a fixed sleep.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset

pynetdicom = pytest.importorskip("pynetdicom")
pyigtl = pytest.importorskip("pyigtl")

from hypothesis import given, settings
from hypothesis import strategies as st
from pynetdicom import AE
from pynetdicom.sop_class import EnhancedMRImageStorage, MRImageStorage, Verification

from zframe import report
from zframe.cli import main
from zframe.errors import InputError
from zframe.igtl import IgtlAckError, IgtlLink, send_transform
from zframe.phantom import load_scenario, render, write_phantom
from zframe.scanner import FolderWatcher, Limits, NodeConfig, safe_name
from zframe.scanner import scp as scp_module
from zframe.scanner.dimse_routing import route_by_kind
from zframe.scanner.pipeline import OUT_MARKER, failed_localization
from zframe.scanner.store import OutsideOutputError, confined
from zframe.transform import RigidTransform, rotation_error_deg
from enhanced_mr import enhanced_mr
from netutil import free_port, wait_for
from nodelog import make_node, node_log  # noqa: F401 (fixtures)

WAIT_S = 90.0  # generous: a loaded 2-core machine
IDLE_S = 0.3


# ----------------------------------------------------------------------------- helpers
def _wait_for(predicate, what: str, timeout: float = WAIT_S):
    return wait_for(predicate, what, timeout, poll_s=0.02)


class _Series:
    def __init__(self, folder: Path, phantom):
        self.folder = folder
        self.phantom = phantom
        self.files = sorted(folder.glob("*.dcm"))
        ds = pydicom.dcmread(self.files[0], stop_before_pixels=True)
        self.uid = str(ds.SeriesInstanceUID)
        self.description = str(ds.SeriesDescription)

    def result(self, out: Path) -> Path:
        return out / safe_name(self.uid) / "result.json"


@pytest.fixture(scope="module")
def series(tmp_path_factory):
    """Three small phantom series (the paper's 7-slice protocol), seeds 1-3."""
    root = tmp_path_factory.mktemp("phantoms")
    out = {}
    for seed in (1, 2, 3):
        ph = render(load_scenario("paper"), seed)
        write_phantom(ph, root / f"seed{seed}")
        out[seed] = _Series(root / f"seed{seed}" / "dicom", ph)
    return out


def _associate(port: int, ae_title: str = "SCANNER", called: str = "ZFRAME", tls=None, evt_handlers=None,
               commitment: bool = False):
    from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian
    from pynetdicom.sop_class import StorageCommitmentPushModel

    ae = AE(ae_title=ae_title)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = WAIT_S
    for sop in (MRImageStorage, EnhancedMRImageStorage):  # either encoding, as scanners offer
        ae.add_requested_context(sop, [ExplicitVRLittleEndian])
        ae.add_requested_context(sop, [ImplicitVRLittleEndian])
    ae.add_requested_context(Verification)
    if commitment:
        ae.add_requested_context(StorageCommitmentPushModel)
    assoc = ae.associate("127.0.0.1", port, ae_title=called, tls_args=tls, evt_handlers=evt_handlers)
    if assoc.is_established:
        route_by_kind(assoc)  # pynetdicom's reactor must not take a C-STORE response (test_item1_..._descheduled)
    return assoc


def _push(port: int, items, ae_title: str = "SCANNER") -> list[int]:
    assoc = _associate(port, ae_title)
    assert assoc.is_established, "association not established"
    try:
        return [int(assoc.send_c_store(item).Status) for item in items]
    finally:
        assoc.release()


def _result(path: Path) -> dict:
    _wait_for(path.is_file, f"{path}")
    return json.loads(path.read_text())


def _assert_pose_is_truth(result: dict, s: _Series) -> None:
    assert result["status"] == "ok", result["error"]
    pose = RigidTransform.from_matrix(np.array(result["frame_to_lps"]))
    truth = s.phantom.frame_to_lps
    assert np.linalg.norm(pose.translation - truth.translation) < 0.2
    assert rotation_error_deg(pose, truth) < 0.2


def _pose_txt(path: Path) -> np.ndarray:
    text = path.read_text()
    assert text.startswith("#")  # the header says what the matrix maps
    return np.loadtxt(path)


# ----------------------------------------------------------------------------- names
@settings(max_examples=200, deadline=None)
@given(st.text(max_size=80))
def test_safe_name_is_one_safe_component(text):
    name = safe_name(text)
    assert name and name not in (".", "..") and not name.startswith(".")
    assert "/" not in name and "\\" not in name and "\0" not in name
    assert len(name) <= 64
    assert safe_name(text) == name


def test_safe_name_keeps_uids_and_separates_the_rest():
    uid = "1.2.840.113619.2.55.3.604688119.969.1268071029.320"
    assert safe_name(uid) == uid
    hostile = ["../x", "..", ".", "a/b", "a\\b", "", "1.2/../../3", "A" * 200, "a" * 200 + "b", "1.2..3"]
    names = [safe_name(h) for h in hostile]
    assert len(set(names)) == len(hostile)
    assert safe_name("ABC") != safe_name("abc")  # distinct also on case-insensitive disks


def test_confined_refuses_a_symlink_out(tmp_path):
    root = (tmp_path / "out").resolve()
    root.mkdir()
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (root / "1.2.3").symlink_to(outside)
    with pytest.raises(OutsideOutputError):
        confined(root, "1.2.3", "dicom")
    with pytest.raises(OutsideOutputError):
        confined(root, "..", "x")
    assert confined(root, "1.2.4", "dicom") == root / "1.2.4" / "dicom"


def test_failed_result_has_the_localize_json_schema(series):
    from zframe import io
    from zframe.localization import localize

    cfg = NodeConfig(out_dir=Path("unused"))
    real = report.result_dict(localize(io.load(series[1].folder)))
    failed = report.result_dict(failed_localization("cannot load", cfg))
    assert set(failed) == set(real)
    assert failed["status"] == "failed" and failed["error"] == "cannot load"
    assert failed["frame_to_lps"] is None


def test_report_is_not_drawn_over_a_series_that_changed(series, tmp_path, node_log):
    from zframe.scanner.pipeline import Localizer, SeriesJob, _Report

    s = series[1]
    loc = failed_localization("x", NodeConfig(out_dir=tmp_path))
    job = SeriesJob(s.uid, safe_name(s.uid), s.folder, s.description, 7, 1, time.monotonic(), False)
    Localizer(NodeConfig(out_dir=tmp_path))._write_report(_Report(job, "series X", tmp_path, loc, b"not its digest"))
    assert not (tmp_path / "report.html").exists()
    assert "report.html not written: the series changed since it was localized" in node_log.text()


def test_waiting_reports_are_never_dropped_the_oldest_deferred(tmp_path, node_log):
    """Beyond MAX_QUEUED_REPORTS waiting reports the oldest lets its localization go (to
    be localized again when drawn): every report stays queued, memory stays bounded."""
    from zframe.scanner.pipeline import MAX_QUEUED_REPORTS, Localizer, _Report

    loc = Localizer(NodeConfig(out_dir=tmp_path))  # not started: nothing drains the queue
    for i in range(MAX_QUEUED_REPORTS + 5):
        loc._reports.put(_Report(None, f"series S{i}", tmp_path, object(), b""))
    waiting = loc._reports.drain()
    assert [r.what for r in waiting] == [f"series S{i}" for i in range(MAX_QUEUED_REPORTS + 5)]
    assert [r.loc is None for r in waiting] == [True] * 5 + [False] * MAX_QUEUED_REPORTS
    text = node_log.text()
    assert all(f"series S{i}: report.html deferred" in text for i in range(5))
    assert "series S5: report.html deferred" not in text


def test_out_folder_of_user_data_is_refused_not_written_into(tmp_path, series):
    """A non-empty --out that no node made (here: a phantom's folder, whose dicom/ looks
    like a stored series) is refused before anything is written; a new folder is marked
    and accepted again later."""
    from zframe.scanner.pipeline import prepare_out_dir

    data = tmp_path / "data"
    write_phantom(series[1].phantom, data / "ph")
    before = sorted(p.relative_to(data) for p in data.rglob("*"))
    with pytest.raises(InputError, match="not a zframe node's output folder"):
        prepare_out_dir(data)
    assert sorted(p.relative_to(data) for p in data.rglob("*")) == before
    fresh = tmp_path / "fresh"
    assert prepare_out_dir(fresh) == fresh.resolve() and (fresh / OUT_MARKER).is_file()
    (fresh / "1.2.3").mkdir()
    assert prepare_out_dir(fresh) == fresh.resolve()  # its own folder, now not empty


def test_config_rejects_bad_values_before_start(tmp_path):
    for kwargs, words in [({"idle_s": 0}, "idle-s"), ({"series_filter": "("}, "regular expression"),
                          ({"frame": "no-such-frame"}, "--frame"), ({"z_toward": "Q"}, "z-toward"),
                          ({"x_toward": "Q"}, "x-toward"), ({"x_toward": 3}, "x-toward"),
                          ({"igtl_name": "X" * 17, "igtl_ack_s": 1.0}, "acknowledgement")]:
        with pytest.raises(InputError, match=words):
            NodeConfig(out_dir=tmp_path, **kwargs)


def test_node_hints_decide_a_turn_the_images_cannot(tmp_path):
    """One diagonal tube empty: without --x-toward the node fails naming the ambiguity
    (no pose.txt); with the frame's true +x direction it writes the true pose."""
    from zframe.localization import localize

    ph = render(load_scenario("paper", missing_tubes=["P2"]), 1)
    assert not localize(ph.volume).ok  # the images alone cannot decide (tested in test_never_wrong)
    write_phantom(ph, tmp_path / "ph")
    x = ph.frame_to_lps.rotation[:, 0]
    i = int(np.argmax(np.abs(x)))
    letter = ("LR", "PA", "SI")[i][int(x[i] < 0)]
    for x_toward, ok in ((None, False), (letter, True)):
        out = tmp_path / f"out-{x_toward}"
        watcher = FolderWatcher(tmp_path / "ph" / "dicom", NodeConfig(out_dir=out, idle_s=IDLE_S, report=False,
                                                                      x_toward=x_toward))
        watcher.start()
        try:
            _wait_for(lambda out=out: any(out.glob("*/result.json")), "result.json")
            result_path = next(out.glob("*/result.json"))
            result = _result(result_path)
        finally:
            watcher.stop()
        pose_txt = result_path.parent / "pose.txt"
        if ok:
            assert result["status"] == "ok", result["error"]
            pose = RigidTransform.from_matrix(_pose_txt(pose_txt))
            assert rotation_error_deg(pose, ph.frame_to_lps) < 0.2
            assert np.linalg.norm(pose.translation - ph.frame_to_lps.translation) < 0.2
        else:
            assert result["status"] == "failed" and "--x-toward" in result["error"]
            assert not pose_txt.exists()


# ----------------------------------------------------------------------------- listen
def test_c_echo(make_node, node_log):
    node = make_node()
    assoc = _associate(node.address[1])
    assert assoc.is_established
    assert int(assoc.send_c_echo().Status) == 0x0000
    assoc.release()
    node_log.wait_for("C-ECHO from AE 'SCANNER'")


def test_series_by_c_store_is_localized_and_stored_as_sent(make_node, node_log, series, tmp_path):
    from zframe import io

    s = series[1]
    node = make_node(report=True)
    statuses = _push(node.address[1], s.files)
    assert statuses == [0x0000] * len(s.files)
    out = tmp_path / "out" / safe_name(s.uid)
    result = _result(out / "result.json")
    _assert_pose_is_truth(result, s)
    # pose.txt is the same frame -> LPS matrix; report.html follows
    np.testing.assert_allclose(_pose_txt(out / "pose.txt"), np.array(result["frame_to_lps"]), atol=1e-8)
    _wait_for((out / "report.html").is_file, "report.html")
    assert "<html" in (out / "report.html").read_text()[:2000].lower()
    # every instance is on disk under its SOPInstanceUID, with the voxels that were sent
    stored = sorted((out / "dicom").iterdir())
    assert len(stored) == len(s.files)
    np.testing.assert_array_equal(io.load(out / "dicom").voxels, io.load(s.folder).voxels)
    assert not list((tmp_path / "out" / ".incoming").iterdir())
    node_log.wait_for("due (7 instance(s)")
    node_log.wait_for("pose ready")
    assert result["complete"] is True and result["incomplete_reasons"] == [] and result["revision"] == 1
    # the scanner sends one instance again, the same: success, nothing changes (no new revision)
    before = (out / "dicom" / f"{safe_name(str(pydicom.dcmread(s.files[0]).SOPInstanceUID))}.dcm").stat()
    assert _push(node.address[1], s.files[:1]) == [0x0000]
    node_log.wait_for("already stored, same content (nothing changes)")
    node_log.wait_for("released: 0 instance(s) stored, 1 identical")
    assert node.stop() == 0
    assert node_log.text().count("pose ready") == 1
    assert len(list((out / "dicom").iterdir())) == len(s.files)
    after = (out / "dicom" / f"{safe_name(str(pydicom.dcmread(s.files[0]).SOPInstanceUID))}.dcm").stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)  # the first copy kept


def test_other_content_under_a_stored_sop_instance_uid_is_refused_the_first_copy_kept(make_node, node_log,
                                                                                     series, tmp_path):
    """Issue 19, item 2: the same SOP Instance UIDs with other pixels are refused (0x0111,
    a log line); the stored copies, the result and the pose stay; no new revision."""
    s = series[2]
    node = make_node()
    out = tmp_path / "out" / safe_name(s.uid)
    assert _push(node.address[1], s.files) == [0] * 7
    _assert_pose_is_truth(_result(out / "result.json"), s)
    before = {p.name: p.read_bytes() for p in (out / "dicom").iterdir()}
    blank = []
    for f in s.files:
        ds = pydicom.dcmread(f)
        ds.PixelData = bytes(len(ds.PixelData))
        blank.append(ds)
    assert _push(node.address[1], blank) == [scp_module.STATUS_DUPLICATE_SOP_INSTANCE] * 7
    line = node_log.wait_for("refused (0x0111)")
    assert "is stored with other content (PixelData differs); the first copy is kept" in line
    assert {p.name: p.read_bytes() for p in (out / "dicom").iterdir()} == before
    assert node.stop() == 0
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "ok" and result["revision"] == 1 and (out / "pose.txt").is_file()


def test_a_refused_instance_after_the_pose_makes_an_incomplete_revision(make_node, node_log, series, tmp_path,
                                                                        monkeypatch):
    """An instance of a localized series refused (disk full): the series was not complete
    after all: revision 2 is incomplete (no pose.txt, nothing sent), revision 1's files
    move to revisions/1/; once the instance is stored, revision 3 is complete."""
    s = series[2]
    node = make_node()
    out = tmp_path / "out" / safe_name(s.uid)
    assert _push(node.address[1], s.files[:6]) == [0] * 6
    first = _result(out / "result.json")
    assert first["revision"] == 1 and first["status"] == "ok"

    def failing(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(scp_module, "write_new", failing)
    assert _push(node.address[1], s.files[6:]) == [scp_module.STATUS_OUT_OF_RESOURCES]
    second = _wait_for(lambda: (lambda r: r if r.get("revision") == 2 else None)(
        json.loads((out / "result.json").read_text())), "revision 2")
    assert second["status"] == "incomplete" and second["complete"] is False and second["frame_to_lps"] is None
    assert any("was refused (0xA700: cannot write in" in r for r in second["incomplete_reasons"])
    assert not (out / "pose.txt").exists()
    assert json.loads((out / "revisions" / "1" / "result.json").read_text())["revision"] == 1
    assert (out / "revisions" / "1" / "pose.txt").is_file()
    node_log.wait_for(f"series {s.uid} ('{s.description}') revision 2: INCOMPLETE (6 instance(s))")
    monkeypatch.undo()
    assert _push(node.address[1], s.files[6:]) == [0]
    third = _wait_for(lambda: (lambda r: r if r.get("revision") == 3 else None)(
        json.loads((out / "result.json").read_text())), "revision 3")
    _assert_pose_is_truth(third, s)
    assert third["complete"] and third["instances"] == 7 and (out / "pose.txt").is_file()
    assert node.stop() == 0


def test_series_that_cannot_be_loaded_gets_a_failed_result(make_node, node_log, series, tmp_path):
    s = series[3]
    tilted = pydicom.dcmread(s.files[1])
    tilted.ImageOrientationPatient = ["0", "1", "0", "0", "0", "-1"]  # a sagittal slice in an axial series
    node = make_node()
    assert _push(node.address[1], [s.files[0], tilted]) == [0, 0]
    result = _result(s.result(tmp_path / "out"))
    assert result["status"] == "failed" and result["frame_to_lps"] is None
    assert str(tmp_path / "out" / safe_name(s.uid) / "dicom") in result["error"]
    real_keys = set(report.result_dict(failed_localization("x", NodeConfig(out_dir=tmp_path))))
    assert set(result) - real_keys == {"complete", "incomplete_reasons", "revision", "instances"}
    assert real_keys <= set(result)
    assert not (tmp_path / "out" / safe_name(s.uid) / "pose.txt").exists()
    node_log.wait_for("FAILED (2 instance(s))")


def test_two_concurrent_associations(make_node, node_log, series, tmp_path):
    node = make_node()
    port = node.address[1]
    both_open = threading.Barrier(2, timeout=WAIT_S)
    statuses = {}

    def push(seed):
        assoc = _associate(port, ae_title=f"SCANNER{seed}")
        assert assoc.is_established
        both_open.wait()  # both associations are established before either sends
        try:
            statuses[seed] = [int(assoc.send_c_store(f).Status) for f in series[seed].files]
        finally:
            assoc.release()

    threads = [threading.Thread(target=push, args=(seed,)) for seed in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    assert statuses == {1: [0] * 7, 2: [0] * 7}
    for seed in (1, 2):
        _assert_pose_is_truth(_result(series[seed].result(tmp_path / "out")), series[seed])
    lines = node_log.lines
    first_release = next(i for i, ln in enumerate(lines) if "released" in ln)
    assert sum("accepted" in ln for ln in lines[:first_release]) == 2


def _enhanced_mr(s: _Series, path: Path) -> Path:
    """The classic series `s` as one Enhanced MR Image Storage instance (a new series)."""
    from pydicom.uid import generate_uid

    return enhanced_mr(s.files, path, generate_uid(entropy_srcs=[s.uid, "enhanced-series"]),
                       generate_uid(entropy_srcs=[s.uid, "enhanced-sop"]))


def test_enhanced_mr_instance_is_localized(make_node, series, tmp_path):
    s = series[3]
    path = _enhanced_mr(s, tmp_path / "enhanced.dcm")
    uid = str(pydicom.dcmread(path, stop_before_pixels=True).SeriesInstanceUID)
    node = make_node()
    assert _push(node.address[1], [path]) == [0x0000]
    _assert_pose_is_truth(_result(tmp_path / "out" / safe_name(uid) / "result.json"), s)


def _raw_file_with_bad_rows(src: Path, dst: Path) -> Path:
    """A DICOM file whose Rows element claims 3 bytes for a 2-byte US: undecodable."""
    raw = src.read_bytes()
    i = raw.find(b"\x28\x00\x10\x00US\x02\x00")
    assert i > 0
    dst.write_bytes(raw[:i] + b"\x28\x00\x10\x00US\x03\x00\x00\x01\x00" + raw[i + 10:])
    return dst


def test_broken_datasets_between_two_good_series(make_node, node_log, series, tmp_path, monkeypatch):
    from pynetdicom import _config

    node = make_node()
    s1, s2, s3 = series[1], series[2], series[3]
    truncated = pydicom.dcmread(s3.files[0])
    truncated.PixelData = truncated.PixelData[: len(truncated.PixelData) // 2]
    no_series = pydicom.dcmread(s3.files[1])
    del no_series.SeriesInstanceUID
    wrong_class = pydicom.dcmread(s3.files[2])
    wrong_class.SOPClassUID = "1.2.840.10008.5.1.4.1.1.2"  # CT Image Storage, sent as MR (file meta)
    wrong_class_path = tmp_path / "wrong_class.dcm"
    pydicom.dcmwrite(wrong_class_path, wrong_class, enforce_file_format=False)  # file meta still says MR
    bad_rows = _raw_file_with_bad_rows(s3.files[3], tmp_path / "bad_rows.dcm")
    # send the files as they are on disk, not decoded and re-encoded by the client
    monkeypatch.setattr(_config, "STORE_SEND_CHUNKED_DATASET", True)

    # one association each, as a scanner pushes series: the broken ones between two good series
    assert _push(node.address[1], s1.files) == [0] * 7
    statuses = _push(node.address[1], [bad_rows, truncated, no_series, wrong_class_path])
    assert _push(node.address[1], s2.files) == [0] * 7
    assert statuses == [scp_module.STATUS_CANNOT_DECODE, scp_module.STATUS_PIXEL_DATA_SHORT,
                        scp_module.STATUS_MISSING_ATTRIBUTE, scp_module.STATUS_SOP_CLASS_MISMATCH]
    for s in (s1, s2):
        _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)
    assert not (tmp_path / "out" / safe_name(s3.uid)).exists()  # nothing refused was kept
    text = node_log.text()
    assert "dataset cannot be decoded" in text
    assert "truncated: Pixel Data holds 65536 bytes, its header needs 131072" in text
    assert "refused (0xC212): missing SeriesInstanceUID" in text
    assert "refused (0xA900)" in text
    node_log.wait_for("released: 0 instance(s) stored, 0 identical cop(ies) of stored ones, 4 refused")


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_disk_full_or_no_permission_is_a_refusal_not_a_crash(make_node, node_log, series, tmp_path,
                                                             monkeypatch, code):
    node = make_node()
    s = series[1]

    def failing(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(scp_module, "write_new", failing)
    assert _push(node.address[1], s.files[:2]) == [scp_module.STATUS_OUT_OF_RESOURCES] * 2
    words = "disk full" if code == errno.ENOSPC else os.strerror(code)
    line = node_log.wait_for(f"cannot write in {tmp_path / 'out'}: {words}")
    assert f"refused (0xA700) (series {s.uid})" in line
    assert not list((tmp_path / "out" / safe_name(s.uid) / "dicom").glob("*"))
    monkeypatch.undo()  # the disk has room again: the node carries on
    assert _push(node.address[1], s.files) == [0] * 7  # the refused ones stored: complete after all
    _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)


def test_symlink_in_out_cannot_send_writes_elsewhere(make_node, node_log, series, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / OUT_MARKER).write_text("the node's own folder\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    s = series[1]
    (out / safe_name(s.uid)).symlink_to(elsewhere)
    node = make_node(out=out)
    assert _push(node.address[1], s.files[:1]) == [scp_module.STATUS_OUTSIDE_OUTPUT]
    assert list(elsewhere.iterdir()) == []
    node_log.wait_for("refused (0xA701)")


def test_allow_ae_rejects_other_callers(make_node, node_log):
    node = make_node(allow_ae=["SCANNER"])
    intruder = _associate(node.address[1], ae_title="INTRUDER")
    assert intruder.is_rejected
    node_log.wait_for("association from AE 'INTRUDER'")
    assert "rejected (calling AE title not in --allow-ae SCANNER)" in node_log.text()
    ok = _associate(node.address[1], ae_title="SCANNER")
    assert ok.is_established and int(ok.send_c_echo().Status) == 0
    ok.release()


def test_series_filter_stores_but_does_not_localize_other_series(make_node, node_log, series, tmp_path):
    node = make_node(series_filter=r"seed 2$")
    out = tmp_path / "out"
    assert _push(node.address[1], series[1].files) == [0] * 7  # does not match: kept, not localized
    assert _push(node.address[1], series[2].files) == [0] * 7
    _assert_pose_is_truth(_result(series[2].result(out)), series[2])
    # series 1 was complete before series 2 and the worker keeps order: had it been
    # localized, its result would exist by now.
    assert len(list((out / safe_name(series[1].uid) / "dicom").iterdir())) == 7
    assert not series[1].result(out).exists()
    assert "does not match --series-filter: stored, not localized" in node_log.text()


def test_series_left_by_an_earlier_run_is_localized_at_start(make_node, node_log, series, tmp_path):
    s = series[3]
    stored = tmp_path / "out" / safe_name(s.uid) / "dicom"
    stored.mkdir(parents=True)
    for f in s.files:
        shutil.copy(f, stored / f.name)
    (tmp_path / "out" / OUT_MARKER).write_text("an earlier run's\n")
    (tmp_path / "out" / ".incoming").mkdir()
    (tmp_path / "out" / ".incoming" / ".IM.dcm.x.part").write_bytes(b"half")
    make_node()
    _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)
    assert "stored by an earlier run without an up-to-date result" in node_log.text()
    assert not list((tmp_path / "out" / ".incoming").iterdir())


# ----------------------------------------------------------------------------- OpenIGTLink
@pytest.fixture
def igtl_servers():
    """Factory of pyigtl servers on loopback (stopped at teardown; signal handlers,
    which pyigtl replaces, restored)."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    servers = []

    def make(port=None):
        srv = pyigtl.OpenIGTLinkServer(port=port or free_port(), local_server=True)
        servers.append(srv)
        return srv

    yield make
    for srv in servers:
        srv.stop()
    for s, h in saved.items():
        signal.signal(s, h)


class _Echo:
    """A robot controller: echoes each TRANSFORM `name` back as ACK_<name>, optionally
    with its translation moved by `offset_mm`."""

    def __init__(self, server, name="ZFrameToScanner", offset_mm=0.0):
        self.server, self.name, self.offset = server, name, offset_mm
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            msg = self.server.wait_for_message(self.name, timeout=0.05)
            if msg is not None:
                m = np.array(msg.matrix, dtype=float)
                m[0, 3] += self.offset
                self.server.send_message(pyigtl.TransformMessage(m, device_name="ACK_" + self.name), wait=False)

    def close(self):
        self.stop.set()
        self.thread.join(5)


def test_pose_goes_to_openigtlink_and_again_after_the_receiver_restarts(make_node, series, tmp_path,
                                                                         igtl_servers, node_log):
    server = igtl_servers()
    port = server.port
    node = make_node(igtl=("127.0.0.1", port))
    out = tmp_path / "out"
    for i, seed in enumerate((1, 2)):
        if i == 1:  # the robot controller restarts between two series
            server.stop()
            server = _wait_for(lambda: _try_server(igtl_servers, port), "the restarted receiver's port")
        assert _push(node.address[1], series[seed].files) == [0] * 7
        msg = server.wait_for_message("ZFrameToScanner", timeout=WAIT_S)
        assert msg is not None, f"series {seed}: no TRANSFORM received"
        result = _result(series[seed].result(out))
        np.testing.assert_allclose(np.array(msg.matrix, float), np.array(result["frame_to_ras"]), atol=1e-4)
        _assert_pose_is_truth(result, series[seed])
    node_log.wait_for("reconnected to OpenIGTLink 127.0.0.1")
    assert "(the previous connection: closed by the receiver)" in node_log.text()
    assert node.stop() == 0


def _try_server(factory, port):
    try:
        return factory(port)
    except OSError:
        return None


def test_igtl_ack_confirms_the_pose(make_node, series, igtl_servers, node_log):
    server = igtl_servers()
    echo = _Echo(server)
    try:
        node = make_node(igtl=("127.0.0.1", server.port), igtl_ack_s=WAIT_S)
        assert _push(node.address[1], series[1].files) == [0] * 7
        node_log.wait_for("acknowledged (ACK_ZFrameToScanner echo within 1e-06)")
        assert node.stop() == 0
    finally:
        echo.close()


def test_igtl_ack_with_a_different_matrix_is_an_error_in_the_exit_code(make_node, series, igtl_servers, node_log):
    server = igtl_servers()
    echo = _Echo(server, offset_mm=0.01)
    try:
        node = make_node(igtl=("127.0.0.1", server.port), igtl_ack_s=WAIT_S)
        assert _push(node.address[1], series[1].files) == [0] * 7
        line = node_log.wait_for("NOT acknowledged")
        assert line.startswith("ERROR") and "the robot holds a different pose; do not move" in line
        assert node.stop() == 1
    finally:
        echo.close()


def test_link_ack_timeout_closed_connection_and_one_shot(igtl_servers):
    pose = RigidTransform.from_rotvec_deg([5.0, -20.0, 40.0], [12.5, -80.25, 33.0])
    silent = igtl_servers()
    with IgtlLink("127.0.0.1", silent.port) as link:
        with pytest.raises(IgtlAckError, match="no ACK_ZFrameToScanner .* within 0.3 s"):
            link.send_transform(pose, wait_ack_s=0.3)
        for k in range(3):  # one lasting connection: pyigtl's server reads every message on it
            link.send_transform(pose, name=f"Pose{k}")
            assert silent.wait_for_message(f"Pose{k}", timeout=WAIT_S) is not None

    # a receiver that closes the connection after reading
    lsock = socket.socket()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)

    def accept_read_close():
        conn, _ = lsock.accept()
        with conn:
            conn.recv(1024)

    t = threading.Thread(target=accept_read_close, daemon=True)
    t.start()
    with pytest.raises(IgtlAckError, match="closed by the receiver before ACK_ZFrameToScanner"):
        send_transform("127.0.0.1", lsock.getsockname()[1], pose, wait_ack_s=WAIT_S)
    t.join(5)
    lsock.close()

    server = igtl_servers()
    echo = _Echo(server)
    try:
        echoed = send_transform("127.0.0.1", server.port, pose, wait_ack_s=WAIT_S)
        np.testing.assert_allclose(echoed, pose.matrix, atol=1e-4)
    finally:
        echo.close()
    with pytest.raises(InputError, match="too long for an acknowledgement"):
        send_transform("127.0.0.1", server.port, pose, name="X" * 18, wait_ack_s=1.0)


# ----------------------------------------------------------------------------- watch
def test_watch_folder_localizes_exported_series(series, tmp_path, node_log):
    export = tmp_path / "export"
    (export / "old").mkdir(parents=True)
    for f in series[2].files:  # exported before the watcher started
        shutil.copy(f, export / "old" / f.name)
    watcher = FolderWatcher(export, NodeConfig(out_dir=export / "zframe-results", idle_s=IDLE_S, report=False))
    watcher.start()
    names = {}
    try:
        out = export / "zframe-results"
        _assert_pose_is_truth(_result(series[2].result(out)), series[2])
        assert "before this start without an up-to-date result" in node_log.text()
        for seed, sub in ((1, "new"), (3, "old")):  # series 3 lands in the same folder as series 2
            (export / sub).mkdir(exist_ok=True)
            for f in series[seed].files:  # the scanner exports file by file
                name = f"S{seed}_{f.name}"
                names.setdefault(sub, []).append(name)
                shutil.copy(f, export / sub / (name + ".tmp"))
                os.replace(export / sub / (name + ".tmp"), export / sub / name)
            result = _result(series[seed].result(out))
            _assert_pose_is_truth(result, series[seed])
            assert result["input"] == str((export / sub).resolve())
            assert (series[seed].result(out).parent / "pose.txt").is_file()
    finally:
        assert watcher.stop() == 0
    # series 2 was localized once: new files next to it are not a change of it
    assert node_log.text().count(f"series {series[2].uid} ('{series[2].description}'): frame") == 1
    # the watched folder was only read
    assert sorted(p.name for p in export.iterdir()) == ["new", "old", "zframe-results"]
    for sub in ("old", "new"):
        expected = [f.name for f in series[2].files] if sub == "old" else []
        assert sorted(p.name for p in (export / sub).iterdir()) == sorted(expected + names[sub])
    assert all((export / "new" / f"S1_{f.name}").read_bytes() == f.read_bytes() for f in series[1].files)


# ----------------------------------------------------------------------------- CLI, signals
def test_cli_refuses_bad_node_arguments(tmp_path, capsys):
    assert main(["listen", "--port", "0", "--out", str(tmp_path / "o"), "--igtl-ack"]) == 2
    assert "--igtl-ack needs --igtl" in capsys.readouterr().err
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        assert main(["listen", "--port", str(port), "--out", str(tmp_path / "o")]) == 2
    assert "already in use" in capsys.readouterr().err
    assert main(["watch", str(tmp_path / "missing")]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_sigterm_finishes_writes_and_pending_localization(series, tmp_path):
    """A real `zframe listen` process: SIGTERM arrives while a series is being pushed;
    every acknowledged instance is on disk, the series is localized, exit code 0."""
    out = tmp_path / "out"
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.Popen([sys.executable, "-m", "zframe.cli", "listen", "--port", "0", "--out", str(out),
                             "--idle-s", "60", "--no-report"], stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    try:
        line = _wait_for(lambda: next((ln for ln in list(lines) if "listening on" in ln), None), "the node to listen")
        port = int(line.split("listening on 127.0.0.1:")[1].split()[0])
        s = series[1]
        assoc = _associate(port)
        assert assoc.is_established
        acked = []
        for i, f in enumerate(s.files):
            if i == 3:
                proc.send_signal(signal.SIGTERM)  # mid-series: the association is let finish
            status = assoc.send_c_store(f)
            if int(status.Status) == 0:
                acked.append(pydicom.dcmread(f, stop_before_pixels=True).SOPInstanceUID)
        assoc.release()
        assert proc.wait(WAIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
    reader.join(5)
    log = "".join(lines)
    assert "SIGTERM received: stopping" in log
    dicom = out / safe_name(s.uid) / "dicom"
    assert len(acked) >= 3
    for uid in acked:  # nothing acknowledged is lost
        assert (dicom / f"{safe_name(str(uid))}.dcm").is_file()
    result = json.loads((out / safe_name(s.uid) / "result.json").read_text())
    # localized from what arrived; not idle for --idle-s at stop: incomplete, never sent
    assert result["status"] == "incomplete" and result["frame_to_lps"] is None
    assert "it was still arriving when the node stopped" in result["incomplete_reasons"]
    assert "stopped: 1 localization(s)" in log


# ============================================================================= issue 19: a safe node
# Each test names the item it checks. They use short idle times and timeouts; none
# waits on a fixed sleep for its verdict.

def _igtl_count(server, name="ZFrameToScanner", wait_s=0.0):
    got = 0
    end = time.monotonic() + wait_s
    while True:
        msg = server.wait_for_message(name, timeout=0.05)
        if msg is not None:
            got += 1
        elif time.monotonic() >= end:
            return got


def _result_with(path: Path, key: str, value, timeout: float = WAIT_S) -> dict:
    def read():
        try:
            r = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        return r if r.get(key) == value else None

    return _wait_for(read, f"{path} with {key} = {value!r}", timeout)


def test_item1_aborted_association_is_incomplete_never_sent_then_a_clean_resend_is_sent_once(
        make_node, node_log, series, tmp_path, igtl_servers):
    """A-ABORT after 3 of 7: result.json says incomplete with the reason, no pose.txt,
    nothing at the robot. The scanner sends the whole series again over an association it
    releases: revision 2 is complete and its pose arrives once."""
    s = series[1]
    server = igtl_servers()
    node = make_node(igtl=("127.0.0.1", server.port))
    out = tmp_path / "out" / safe_name(s.uid)
    assoc = _associate(node.address[1])
    assert [int(assoc.send_c_store(f).Status) for f in s.files[:3]] == [0] * 3
    assoc.abort()
    first = _result_with(out / "result.json", "revision", 1)
    assert first["status"] == "incomplete" and first["complete"] is False and first["frame_to_lps"] is None
    assert len(first["incomplete_reasons"]) == 1
    assert first["incomplete_reasons"][0].startswith("the association from AE 'SCANNER' at 127.0.0.1:")
    assert first["incomplete_reasons"][0].endswith("that was sending it ended without release (A-ABORT from the "
                                                   "sender, or the connection was lost)")
    assert not (out / "pose.txt").exists()
    node_log.wait_for("INCOMPLETE (3 instance(s))")
    assert _igtl_count(server) == 0
    assert _push(node.address[1], s.files) == [0] * 7  # 3 identical copies, 4 new
    second = _result_with(out / "result.json", "revision", 2)
    _assert_pose_is_truth(second, s)
    assert second["complete"] and second["instances"] == 7
    node_log.wait_for(f"series {s.uid} ('{s.description}') revision 2: sent ZFrameToScanner")
    assert node.stop() == 0
    assert _igtl_count(server, wait_s=0.5) == 1
    assert (out / "revisions" / "1" / "result.json").is_file()


def test_item1_client_killed_mid_series_is_incomplete(tmp_path, series, node_log, make_node):
    """A sending process killed (SIGKILL) after 2 instances: the connection drops without
    release; the series is incomplete."""
    s = series[2]
    node = make_node()
    code = (
        "import sys, time\n"
        "from pynetdicom import AE\n"
        "from pynetdicom.sop_class import MRImageStorage\n"
        "ae = AE(ae_title='KILLED'); ae.add_requested_context(MRImageStorage)\n"
        f"a = ae.associate('127.0.0.1', {node.address[1]}, ae_title='ZFRAME')\n"
        "from zframe.scanner.dimse_routing import route_by_kind; route_by_kind(a)\n"
        f"files = {[str(f) for f in s.files[:2]]!r}\n"
        "print([int(a.send_c_store(f).Status) for f in files], flush=True)\n"
        "time.sleep(600)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "[0, 0]"
        proc.kill()
        proc.wait(WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    result = _result_with(tmp_path / "out" / safe_name(s.uid) / "result.json", "revision", 1)
    assert result["status"] == "incomplete" and result["instances"] == 2
    node_log.wait_for("association from AE 'KILLED'")
    _wait_for(lambda: "ended without release (" in node_log.text(), "the association's end")


def test_item1_refused_writes_leave_the_series_incomplete(make_node, node_log, series, tmp_path, igtl_servers,
                                                          monkeypatch):
    """Disk full after 4 instances (the last 3 refused, the sender releases): incomplete,
    nothing sent."""
    s = series[3]
    server = igtl_servers()
    node = make_node(igtl=("127.0.0.1", server.port))
    real = scp_module.write_new
    calls = []

    def full_after_four(*args, **kwargs):
        calls.append(1)
        if len(calls) > 4:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(*args, **kwargs)

    monkeypatch.setattr(scp_module, "write_new", full_after_four)
    assert _push(node.address[1], s.files) == [0] * 4 + [scp_module.STATUS_OUT_OF_RESOURCES] * 3
    result = _result_with(s.result(tmp_path / "out"), "revision", 1)
    assert result["status"] == "incomplete" and result["instances"] == 4
    assert sum("was refused (0xA700" in r for r in result["incomplete_reasons"]) == 3
    assert node.stop() == 0
    assert _igtl_count(server) == 0


def _with(ds_path: Path, **attrs):
    ds = pydicom.dcmread(ds_path)
    for k, v in attrs.items():
        setattr(ds, k, v)
    return ds


def test_item1_declared_counts_and_gaps(make_node, node_log, series, tmp_path):
    """ImagesInAcquisition declares 7 and 6 arrive; a slice missing from the middle of a
    regular stack (nothing declared): both incomplete. All 7 with the declaration: ok."""
    s1, s2 = series[1], series[2]
    node = make_node()
    declared = [_with(f, ImagesInAcquisition=7, AcquisitionNumber=1) for f in s1.files]
    assert _push(node.address[1], declared[:6]) == [0] * 6
    r1 = _result_with(s1.result(tmp_path / "out"), "revision", 1)
    assert r1["status"] == "incomplete"
    assert "ImagesInAcquisition (0020,1002) declares 7 image(s) for acquisition 1, 6 stored" in r1["incomplete_reasons"]
    gap = s2.files[:3] + s2.files[4:]
    assert _push(node.address[1], gap) == [0] * 6
    r2 = _result_with(s2.result(tmp_path / "out"), "revision", 1)
    assert r2["status"] == "incomplete"
    assert any("1 slice position(s) missing between" in r for r in r2["incomplete_reasons"])
    assert _push(node.address[1], declared[6:]) == [0]
    _assert_pose_is_truth(_result_with(s1.result(tmp_path / "out"), "revision", 2), s1)


def test_item1_completeness_rules_on_headers():
    from zframe.scanner.completeness import InstanceHeader, declared_count_reasons, gap_reasons

    axial = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)

    def stack(zs, numbers=None, **kw):
        numbers = numbers or list(range(1, len(zs) + 1))
        return [InstanceHeader(f"IM{n}", instance_number=n, orientation=axial, positions=((0.0, 0.0, z),), **kw)
                for z, n in zip(zs, numbers)]

    assert gap_reasons(stack([0, 3, 6, 9, 12])) == []
    assert len(gap_reasons(stack([0, 3, 9, 12], numbers=[1, 2, 4, 5]))) == 1  # one missing at 6
    assert "2 slice position(s) missing" in gap_reasons(stack([0, 3, 12, 15], numbers=[1, 2, 5, 6]))[0]
    assert gap_reasons(stack([0, 3, 9, 12])) == []  # numbered without a hole: nothing was numbered at 6
    assert gap_reasons(stack([0, 3, 4.5, 9])) == []  # irregular: nothing inferred
    # two slabs 24 mm apart: numbered 1..6 without a hole, nothing was numbered in between
    assert gap_reasons(stack([0, 3, 6, 30, 33, 36], numbers=[1, 2, 3, 4, 5, 6])) == []
    holes = stack([0, 3, 6, 30, 33, 36], numbers=[1, 2, 3, 12, 13, 14])  # 8 numbers missing in between
    assert len(gap_reasons(holes)) == 1 and "7 slice position(s) missing" in gap_reasons(holes)[0]
    assert len(gap_reasons([h for h in stack([0, 3, 6, 9, 12]) if h.instance_number != 3])) == 1
    assert len(gap_reasons(stack([0, 6, 12], numbers=[1, 3, 5], spacing_between_slices=3.0))) == 2  # every other
    assert gap_reasons(stack([0, 6], spacing_between_slices=6.0)) == []
    assert declared_count_reasons(stack([0, 3], number_of_slices=3))[0].startswith("NumberOfSlices (0054,0081)")
    enh = InstanceHeader("E", number_of_frames=7, per_frame_groups=6, orientation=axial,
                         positions=tuple((0.0, 0.0, 3.0 * k) for k in range(6)))
    assert "NumberOfFrames (0028,0008) is 7, it holds 6" in declared_count_reasons([enh])[0]


def test_item1_a_series_trickling_in_over_one_association_gives_one_pose(make_node, node_log, series, tmp_path,
                                                                         igtl_servers):
    """Instances 2.5 idle periods apart over one association: the series is held while the
    association is sending it; one localization, one pose, after the release."""
    s = series[1]
    server = igtl_servers()
    node = make_node(igtl=("127.0.0.1", server.port), idle_s=0.2)
    assoc = _associate(node.address[1])
    for f in s.files:
        assert int(assoc.send_c_store(f).Status) == 0
        time.sleep(0.5)  # slower than --idle-s: the trickle itself (the verdict waits on the result below)
    assert not s.result(tmp_path / "out").exists()
    assoc.release()
    _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)
    assert node.stop() == 0
    assert node_log.text().count("pose ready") == 1 and _igtl_count(server, wait_s=0.3) == 1


def test_item1_unattributed_refusal_taints_the_association_s_series(make_node, node_log, series, tmp_path):
    """An instance whose Series Instance UID cannot be read, refused on the association of a
    good series: that series may be missing it: incomplete."""
    s = series[3]
    node = make_node()
    stray = pydicom.dcmread(series[1].files[0])
    del stray.SeriesInstanceUID
    assert _push(node.address[1], [*s.files, stray]) == [0] * 7 + [scp_module.STATUS_MISSING_ATTRIBUTE]
    result = _result_with(s.result(tmp_path / "out"), "revision", 1)
    assert result["status"] == "incomplete"
    assert any("could not be attributed to a series" in r for r in result["incomplete_reasons"])


def _commitment_request(path: Path) -> Dataset:
    """An N-ACTION Storage Commitment request (a new Transaction UID) for the instance in ``path``."""
    from pydicom.uid import generate_uid

    h = pydicom.dcmread(path, stop_before_pixels=True)
    item = Dataset()
    item.ReferencedSOPClassUID, item.ReferencedSOPInstanceUID = h.SOPClassUID, h.SOPInstanceUID
    req = Dataset()
    req.TransactionUID = generate_uid()
    req.ReferencedSOPSequence = [item]
    return req


class _DescheduledCheckpoint(threading.Event):
    """An association's reactor checkpoint whose reactor thread, once past it, is
    descheduled for ``delay_s`` (a loaded CPU) before it reads the DIMSE queue."""

    def __init__(self, reactor: threading.Thread, delay_s: float):
        super().__init__()
        self.set()
        self._reactor, self._delay_s = reactor, delay_s

    def wait(self, timeout=None):
        passed = super().wait(timeout)
        if threading.current_thread() is self._reactor:
            time.sleep(self._delay_s)
        return passed


def _deschedule(assoc, delay_s: float) -> None:
    """Thread timing of a loaded machine on ``assoc`` (pynetdicom, either side): its reactor
    pauses ``delay_s`` past its checkpoint and a send_*() call reads its response
    ``2 * delay_s`` after sending, so that the response arrives while the reactor is about
    to read the queue."""
    assoc._reactor_checkpoint = _DescheduledCheckpoint(assoc, delay_s)
    get = assoc.dimse.get_msg

    def late(block=False):
        if block:
            time.sleep(2 * delay_s)
        return get(block)

    assoc.dimse.get_msg = late


def test_item1_every_c_store_response_reaches_a_sender_whose_threads_are_descheduled(make_node, node_log, series,
                                                                                      tmp_path):
    """The sender's reactor thread descheduled past its checkpoint on every loop (as under
    xdist at load 12-15): every C-STORE is answered and its response reaches send_c_store,
    none is taken and dropped by the reactor ("Received unexpected C-STORE service
    message"), nothing waits for a timeout."""
    s = series[2]
    node = make_node()
    assoc = _associate(node.address[1])
    assoc.dimse_timeout = 20.0  # a lost response fails here, not at the node's 60 s network timeout
    _deschedule(assoc, 0.05)
    assert [int(getattr(assoc.send_c_store(f), "Status", -1)) for f in s.files] == [0] * 7
    assoc.release()
    _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)
    assert "7 instance(s) stored" in node_log.wait_for("released: ")


def test_item8_the_commitment_report_s_response_reaches_the_node_whose_reactor_is_descheduled(make_node, node_log,
                                                                                           series):
    """The node's association reactor descheduled past its checkpoint on every loop: the
    N-EVENT-REPORT the node sends from its own thread gets its response (acknowledged),
    the reactor does not take it and the node does not wait its DIMSE timeout."""
    from pynetdicom import evt
    from pynetdicom.sop_class import StorageCommitmentPushModel

    s = series[2]
    node = make_node(limits=Limits(dimse_timeout_s=20.0))
    assoc = _associate(node.address[1], commitment=True, evt_handlers=[(evt.EVT_N_EVENT_REPORT,
                                                                        lambda event: (0x0000, None))])
    assert int(assoc.send_c_store(s.files[0]).Status) == 0
    (acceptor,) = [a for a in node._server.active_associations if a.is_established]
    _deschedule(acceptor, 0.05)
    status, _ = assoc.send_n_action(_commitment_request(s.files[0]), 1, StorageCommitmentPushModel,
                                    "1.2.840.10008.1.20.1.1")
    assert int(status.Status) == 0
    line = node_log.wait_for("1 of 1 instance(s) committed")
    assoc.release()
    assert line.endswith("N-EVENT-REPORT (event type 1) acknowledged")


def test_item8_a_c_store_sent_while_the_node_waits_for_its_commitment_report_is_answered(make_node, node_log,
                                                                                       series):
    """The scanner answers the N-EVENT-REPORT 1 s late and sends a C-STORE meanwhile on the
    same association: the node's report thread waits for the report's response, not the
    C-STORE request (which would then never be answered); the C-STORE is stored and
    answered, the report acknowledged."""
    from pynetdicom import evt
    from pynetdicom.sop_class import StorageCommitmentPushModel

    s = series[3]
    node = make_node(limits=Limits(dimse_timeout_s=20.0))
    reported = threading.Event()

    def slow_answer(event):
        reported.set()
        time.sleep(1.0)
        return 0x0000, None

    assoc = _associate(node.address[1], commitment=True, evt_handlers=[(evt.EVT_N_EVENT_REPORT, slow_answer)])
    assoc.dimse_timeout = 20.0
    assert int(assoc.send_c_store(s.files[0]).Status) == 0
    status, _ = assoc.send_n_action(_commitment_request(s.files[0]), 1, StorageCommitmentPushModel,
                                    "1.2.840.10008.1.20.1.1")
    assert int(status.Status) == 0
    _wait_for(reported.is_set, "the N-EVENT-REPORT at the scanner")
    assert int(getattr(assoc.send_c_store(s.files[1]), "Status", -1)) == 0
    line = node_log.wait_for("1 of 1 instance(s) committed")
    assoc.release()
    assert line.endswith("N-EVENT-REPORT (event type 1) acknowledged")
    assert "2 instance(s) stored" in node_log.wait_for("released: ")


def test_item1_watch_half_written_and_vanished_files(series, tmp_path, node_log):
    """watch: a file cut short (its header readable, pixels not all there) and a file that is
    not readable at all in the folder make the series incomplete; once the files are whole,
    a new revision is complete."""
    export = tmp_path / "export"
    export.mkdir()
    watcher = FolderWatcher(export, NodeConfig(out_dir=tmp_path / "res", idle_s=0.3, report=False))
    watcher.start()
    try:
        s = series[2]
        for f in s.files[:-1]:
            shutil.copy(f, export / f.name)
        last = s.files[-1].read_bytes()
        (export / s.files[-1].name).write_bytes(last[: len(last) - 5000])  # the copy stalls mid-pixels
        r = _result_with(s.result(tmp_path / "res"), "revision", 1)
        assert r["status"] == "incomplete"
        assert any(f"{s.files[-1].name} is cut short" in x for x in r["incomplete_reasons"]), r["incomplete_reasons"]
        (export / s.files[-1].name).write_bytes(last)  # the copy completes
        _assert_pose_is_truth(_result_with(s.result(tmp_path / "res"), "revision", 2), s)
        s3 = series[3]
        sub = export / "s3"
        sub.mkdir()
        for f in s3.files[:-1]:
            shutil.copy(f, sub / f.name)
        (sub / s3.files[-1].name).write_bytes(s3.files[-1].read_bytes()[:100])  # not even a header yet
        r3 = _result_with(s3.result(tmp_path / "res"), "revision", 1)
        assert r3["status"] == "incomplete"
        assert any("cannot be read as DICOM (half-written" in x for x in r3["incomplete_reasons"])
    finally:
        watcher.stop()


def test_item2_called_ae_and_host_bound_allow_list(make_node, node_log, series, tmp_path):
    node = make_node(allow_ae=["SCANNER@127.0.0.0/8", "MR1@10.9.8.7"])
    port = node.address[1]
    wrong_called = _associate(port, called="NOTZFRAME")
    assert wrong_called.is_rejected
    node_log.wait_for("rejected (it called AE 'NOTZFRAME'; this node is 'ZFRAME')")
    spoof = _associate(port, ae_title="MR1")  # the right title, from the wrong host
    assert spoof.is_rejected
    node_log.wait_for("rejected (AE 'MR1' is allowed only from 10.9.8.7)")
    ok = _associate(port)
    assert ok.is_established and int(ok.send_c_echo().Status) == 0
    ok.release()
    only_elsewhere = make_node(out=tmp_path / "out2", allow_ae=["MR1@10.9.8.7"])
    refused = _associate(only_elsewhere.address[1], ae_title="MR1")
    assert not refused.is_established
    node_log.wait_for("refused: no --allow-ae entry allows that address (MR1@10.9.8.7)")


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA, a server certificate for 127.0.0.1 and a client certificate it signed, plus a
    client certificate signed by another CA (openssl; skipped without it)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl (the command) is needed to make test certificates")
    d = tmp_path_factory.mktemp("pki")
    for ca in ("ca", "other"):
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem",
                 "-days", "2", "-subj", f"/CN=zframe test {ca}", cwd=d)
    (d / "san.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    for name, ca in (("server", "ca"), ("client", "ca"), ("stranger", "other")):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
                 "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "san.cnf", cwd=d)
    return d


def _client_tls(pki, who=None):
    import ssl

    ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(pki / "ca.pem"))
    if who:
        ctx.load_cert_chain(str(pki / f"{who}.pem"), str(pki / f"{who}.key"))
    return ctx, "127.0.0.1"


def test_item2_tls_with_client_certificates(make_node, node_log, series, tmp_path, pki):
    """--tls-cert/--tls-key/--tls-ca: a client with a certificate the CA signed stores a
    series; one without a certificate, with another CA's, or without TLS cannot associate;
    a client that never finishes its handshake does not hold up the others."""
    s = series[1]
    node = make_node(tls={"tls_cert": pki / "server.pem", "tls_key": pki / "server.key", "tls_ca": pki / "ca.pem"})
    port = node.address[1]
    stall = socket.create_connection(("127.0.0.1", port))  # TCP open, no handshake: must not block the rest
    try:
        for who in (None, "stranger"):
            bad = _associate(port, tls=_client_tls(pki, who))
            assert not bad.is_established
        plain = _associate(port)
        assert not plain.is_established
        good = _associate(port, tls=_client_tls(pki, "client"))
        assert good.is_established
        assert [int(good.send_c_store(f).Status) for f in s.files] == [0] * 7
        good.release()
    finally:
        stall.close()
    _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)
    text = node_log.text()
    assert "TLS handshake failed" in text and "a client certificate signed by --tls-ca is required" in text
    assert "accepted over TLSv1" in text and "client certificate commonName=client" in text


def test_item2_dcmtk_storescu_and_echoscu(make_node, node_log, series, tmp_path):
    """DCMTK's clients against the node: echoscu to the wrong AE title is rejected, storescu
    stores a series that is localized."""
    storescu, echoscu = Path("/usr/bin/storescu"), Path("/usr/bin/echoscu")
    if not (storescu.is_file() and echoscu.is_file()):
        pytest.skip("DCMTK (storescu, echoscu) is not installed (Debian package dcmtk)")
    s = series[2]
    node = make_node()
    port = str(node.address[1])
    bad = subprocess.run([str(echoscu), "-aet", "SCANNER", "-aec", "OTHER", "127.0.0.1", port],
                         capture_output=True, text=True, timeout=WAIT_S)
    assert bad.returncode != 0
    node_log.wait_for("rejected (it called AE 'OTHER'")
    ok = subprocess.run([str(storescu), "-aet", "SCANNER", "-aec", "ZFRAME", "127.0.0.1", port,
                         *[str(f) for f in s.files]], capture_output=True, text=True, timeout=WAIT_S)
    assert ok.returncode == 0, ok.stderr
    _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)


# 60 (slow: 8 s, the regime of 30, beyond the 16 allowed to wait) runs in .ci/run's slow step
@pytest.mark.parametrize("idle_sockets", [12, 30, pytest.param(60, marks=pytest.mark.slow)])
def test_item3_idle_sockets_never_lock_a_scanner_out(make_node, node_log, series, tmp_path, idle_sockets):
    """Idle TCP connections pile up (more than the 16 allowed to wait): a scanner still
    associates and stores at once, while they are open (the ACSE timeout is set far out,
    so it is not what lets the scanner in); each waiting socket is closed in turn."""
    s = series[1]
    node = make_node(limits=Limits(acse_timeout_s=30.0))
    port = node.address[1]
    idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(idle_sockets)]
    try:
        _wait_for(lambda: node.waiting_connections == min(idle_sockets, 16) or None, "the idle sockets")
        t0 = time.monotonic()
        assert _push(port, s.files) == [0] * 7
        elapsed = time.monotonic() - t0
        assert node.waiting_connections >= min(idle_sockets, 16) - 1  # the idle ones are still there
        print(f"{idle_sockets} idle sockets: 7 C-STOREs in {elapsed:.2f} s (load {os.getloadavg()[0]:.1f})")
    finally:
        for sock in idle:
            sock.close()
    _assert_pose_is_truth(_result(s.result(tmp_path / "out")), s)


def test_item3_an_idle_connection_is_closed_after_the_acse_timeout(make_node):
    node = make_node(limits=Limits(acse_timeout_s=0.3))
    sock = socket.create_connection(("127.0.0.1", node.address[1]))
    sock.settimeout(WAIT_S)
    try:
        assert sock.recv(1) == b""  # closed by the node
    finally:
        sock.close()


def _deflate_bomb(path: Path, side: int) -> Path:
    """An MR image of side x side 16-bit zeros, Deflated Explicit VR Little Endian, written by
    streaming (the test never holds the inflated data)."""
    import zlib

    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.filebase import DicomBytesIO
    from pydicom.filewriter import write_dataset, write_file_meta_info
    from pydicom.uid import DeflatedExplicitVRLittleEndian, generate_uid

    ds = Dataset()
    ds.SOPClassUID = MRImageStorage
    ds.SOPInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.Modality = "MR"
    ds.Rows = ds.Columns = side
    ds.SamplesPerPixel, ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 1, 16, 16, 15, 0
    ds.PhotometricInterpretation = "MONOCHROME2"
    body = DicomBytesIO()
    body.is_little_endian, body.is_implicit_VR = True, False
    write_dataset(body, ds)
    n = side * side * 2
    head = body.getvalue() + b"\xe0\x7f\x10\x00OW\x00\x00" + n.to_bytes(4, "little")
    c = zlib.compressobj(9, zlib.DEFLATED, -zlib.MAX_WBITS)
    parts = [c.compress(head)]
    zeros = bytes(2**20)
    for _ in range(n // len(zeros)):
        parts.append(c.compress(zeros))
    parts.append(c.flush())
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID = ds.SOPClassUID, ds.SOPInstanceUID
    meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    with open(path, "wb") as fh:
        fh.write(b"\x00" * 128 + b"DICM")
        write_file_meta_info(fh, meta, enforce_standard=True)
        fh.write(b"".join(parts))
    return path


def _vm_hwm_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmHWM")


def test_item4_a_deflate_bomb_does_not_grow_the_node(tmp_path, monkeypatch):
    """A 0.5 MB deflated upload of 512 MiB of zeros, sent to a real `zframe listen` process
    four times over four associations: refused (0xA700, bound 64 MiB), and the node's
    peak resident memory grows by far less than one inflated copy."""
    if not Path("/proc/self/status").is_file():
        pytest.skip("needs /proc to read the node's peak memory")
    from pynetdicom import _config
    from pydicom.uid import DeflatedExplicitVRLittleEndian

    bomb = _deflate_bomb(tmp_path / "bomb.dcm", 16384)
    assert bomb.stat().st_size < 2**20
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "zframe.cli", "listen", "--port", "0", "--out", str(out),
                             "--idle-s", "0.3", "--no-report"], stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, MPLBACKEND="Agg"))
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True).start()
    try:
        line = _wait_for(lambda: next((ln for ln in list(lines) if "listening on" in ln), None), "the node")
        port = int(line.split("listening on 127.0.0.1:")[1].split()[0])
        assert _push(port, []) == []  # warm: one association's worth of imports and threads
        before = _vm_hwm_mib(proc.pid)
        monkeypatch.setattr(_config, "STORE_SEND_CHUNKED_DATASET", True)  # send the deflated bytes as they are
        statuses = []

        def send():
            ae = AE(ae_title="SCANNER")
            ae.add_requested_context(MRImageStorage, [DeflatedExplicitVRLittleEndian])
            a = ae.associate("127.0.0.1", port, ae_title="ZFRAME")
            statuses.append(int(a.send_c_store(bomb).Status))
            a.release()

        threads = [threading.Thread(target=send) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(WAIT_S)
        after = _vm_hwm_mib(proc.pid)
        print(f"node peak RSS {before:.0f} MiB before, {after:.0f} MiB after 4 deflate bombs of 512 MiB each "
              f"({bomb.stat().st_size / 1e6:.2f} MB deflated)")
        assert statuses == [scp_module.STATUS_OUT_OF_RESOURCES] * 4
        assert after - before < 100, (before, after)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(WAIT_S)
    log = "".join(lines)
    assert "inflates to more than 64 MiB (--max-dataset-mb)" in log


def test_item4_a_data_set_over_the_bound_is_aborted_while_receiving(make_node, node_log, series):
    """An uncompressed data set larger than --max-dataset-mb: the association is aborted as
    its PDUs arrive (the node never holds more than the bound plus one PDU)."""
    node = make_node(limits=Limits(max_dataset_bytes=2**17))  # 128 KiB
    big = _with(series[1].files[0], Rows=2048, Columns=2048)
    big.PixelData = bytes(2048 * 2048 * 2)  # 8 MiB
    assoc = _associate(node.address[1])
    status = assoc.send_c_store(big)
    assert "Status" not in status  # no answer: the node dropped the association
    _wait_for(lambda: not assoc.is_established, "the client to see the association end")
    line = node_log.wait_for("ended without release (the node aborted it: a data set of more than 0.125 MiB")
    assert "(--max-dataset-mb); aborted while receiving it" in line


def test_item5_a_receiver_that_accepts_and_closes_is_an_undelivered_pose(make_node, node_log, series,
                                                                        monkeypatch):
    """Without --igtl-ack: a receiver that accepts each connection and closes it at once
    took nothing: 'NOT delivered', exit code 1."""
    from zframe.scanner import pipeline

    monkeypatch.setattr(pipeline, "IGTL_RETRY_DELAYS_S", (0.05, 0.05))
    lsock = socket.socket()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(8)
    stop = threading.Event()

    def accept_close():
        lsock.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = lsock.accept()
            except OSError:
                continue
            conn.close()

    t = threading.Thread(target=accept_close, daemon=True)
    t.start()
    try:
        node = make_node(igtl=("127.0.0.1", lsock.getsockname()[1]))
        assert _push(node.address[1], series[1].files) == [0] * 7
        line = node_log.wait_for("pose NOT delivered to OpenIGTLink")
        assert line.startswith("ERROR") and "closed the connection before it took the ZFrameToScanner" in line
        assert node.stop() == 1
        assert "sent ZFrameToScanner" not in node_log.text()
    finally:
        stop.set()
        t.join(5)
        lsock.close()


def test_item6_network_text_cannot_forge_a_log_line(make_node, node_log, series, tmp_path, capfd):
    """A Series Instance UID and description holding a newline, a carriage return and an
    ANSI escape: every log line stays one line, the characters shown escaped; also on the
    CLI's stderr handler."""
    from zframe.cli import _node_logging

    logger = logging.getLogger("zframe.scanner")
    _node_logging(False)
    node = make_node()
    evil_uid = "1.2.3\nFAKE zframe INFO: series 1.2.3: localized ok"
    ds = _with(series[1].files[0], SeriesInstanceUID=evil_uid, SeriesDescription="x\r\x1b[2Jy\u2028z")
    assert _push(node.address[1], [ds]) == [0]
    node_log.wait_for("FAKE")
    assert node.stop() == 0
    lines = node_log.lines
    assert not any("\n" in ln or "\r" in ln or "\x1b" in ln or "\u2028" in ln for ln in lines)
    assert any("1.2.3\\nFAKE zframe INFO" in ln for ln in lines)
    for h in [h for h in logger.handlers if getattr(h, "_zframe_node", False)]:
        logger.removeHandler(h)
    logger.propagate = True
    err = capfd.readouterr().err
    assert not any(ln.startswith("FAKE") for ln in err.splitlines())
    assert "\\x1b[2J" in err


def test_item7_no_qa_report_is_dropped_at_stop(make_node, node_log, series, tmp_path):
    """Two series pushed and the node stopped as soon as their poses are written: every
    QA report is drawn before the node exits (poses first, reports after)."""
    node = make_node(report=True)
    for seed in (1, 2):
        assert _push(node.address[1], series[seed].files) == [0] * 7
    for seed in (1, 2):
        _result(series[seed].result(tmp_path / "out"))
    assert node.stop() == 0
    for seed in (1, 2):
        assert (series[seed].result(tmp_path / "out").parent / "report.html").is_file()
    assert "2 QA report(s) written, 0 left to the next start" in node_log.text()


def test_item7_reports_left_by_a_hurried_stop_are_drawn_at_the_next_start(make_node, node_log, series, tmp_path):
    s = series[1]
    out = tmp_path / "out"
    node = make_node(out=out, report=True)
    node.localizer.hurry()  # as a second SIGTERM would: no report is drawn in this run
    assert _push(node.address[1], s.files) == [0] * 7
    _result(s.result(out))
    node.stop()
    folder = s.result(out).parent
    assert not (folder / "report.html").exists()
    again = make_node(out=out, report=True)
    _wait_for((folder / "report.html").is_file, "the report drawn by the next start")
    assert "its QA report was not drawn by the earlier run: drawing it" in node_log.text()
    again.stop()


def test_item8_storage_commitment_reports_what_is_on_disk(make_node, node_log, series, tmp_path):
    """N-ACTION (Storage Commitment Push Model) for the 7 stored instances and one never
    sent: the N-EVENT-REPORT on the same association lists 7 committed and 1 failed
    (0x0112 no such instance)."""
    from pydicom.uid import generate_uid
    from pynetdicom import evt
    from pynetdicom.sop_class import StorageCommitmentPushModel

    s = series[2]
    node = make_node()
    reports = []

    def on_report(event):
        reports.append((event.event_type, event.event_information))
        return 0x0000, None

    assoc = _associate(node.address[1], commitment=True, evt_handlers=[(evt.EVT_N_EVENT_REPORT, on_report)])
    assert [int(assoc.send_c_store(f).Status) for f in s.files] == [0] * 7
    req = Dataset()
    req.TransactionUID = generate_uid()
    refs = []
    for f in s.files:
        h = pydicom.dcmread(f, stop_before_pixels=True)
        item = Dataset()
        item.ReferencedSOPClassUID, item.ReferencedSOPInstanceUID = h.SOPClassUID, h.SOPInstanceUID
        refs.append(item)
    ghost = Dataset()
    ghost.ReferencedSOPClassUID, ghost.ReferencedSOPInstanceUID = MRImageStorage, generate_uid()
    req.ReferencedSOPSequence = [*refs, ghost]
    status, _ = assoc.send_n_action(req, 1, StorageCommitmentPushModel, "1.2.840.10008.1.20.1.1")
    assert int(status.Status) == 0
    _wait_for(lambda: reports, "the N-EVENT-REPORT")
    # the handler above has answered once the node logs the outcome; a scanner releases after that
    line = node_log.wait_for("7 of 8 instance(s) committed, 1 failed")
    assoc.release()
    event_type, info = reports[0]
    assert event_type == 2 and str(info.TransactionUID) == str(req.TransactionUID)
    assert sorted(str(i.ReferencedSOPInstanceUID) for i in info.ReferencedSOPSequence) == \
        sorted(str(i.ReferencedSOPInstanceUID) for i in refs)
    assert [(str(i.ReferencedSOPInstanceUID), int(i.FailureReason)) for i in info.FailedSOPSequence] == \
        [(str(ghost.ReferencedSOPInstanceUID), 0x0112)]
    assert line.endswith("N-EVENT-REPORT (event type 2) acknowledged")


def test_item1_a_series_continued_after_a_restart_is_one_series_of_seven(make_node, node_log, series, tmp_path):
    """3 instances stored by an earlier run, the rest sent after a restart: the recovered
    localization is not sent (revision 1); the continued series is revision 2 from 7
    instances, each counted once."""
    s = series[3]
    out = tmp_path / "out"
    first = make_node(out=out)
    assert _push(first.address[1], s.files[:3]) == [0] * 3
    _result_with(s.result(out), "revision", 1)
    first.stop()
    (s.result(out)).unlink()  # as if the earlier run stopped before localizing
    second = make_node(out=out)
    _result_with(s.result(out), "revision", 1)
    node_log.wait_for("3 instance(s) stored by an earlier run without an up-to-date result")
    assert _push(second.address[1], s.files) == [0] * 7  # 3 identical copies, 4 new
    result = _result_with(s.result(out), "revision", 2)
    _assert_pose_is_truth(result, s)
    assert result["instances"] == 7 and result["complete"]


def test_dimse_routing_leaves_an_unknown_pynetdicom_alone():
    """A DIMSE provider not built as route_by_kind expects is left as it is (False), not
    half-patched: the node then logs that the race stays."""
    from types import SimpleNamespace

    from zframe.scanner.dimse_routing import route_by_kind

    odd = SimpleNamespace(dimse=SimpleNamespace(get_msg=lambda block=False: (None, None)))
    assert route_by_kind(odd) is False and not hasattr(odd.dimse, "_zframe_routed")
    assert route_by_kind(SimpleNamespace()) is False
