"""The pose as a DICOM Spatial Registration object (issue 25): which way its matrix maps,
the round trip, the references, what is refused, and validation by tools no one here
wrote: dicom3tools' ``dciodvfy``, DCMTK's ``dcmdump`` and ``storescu``, and an Orthanc
archive started on loopback ports (each test skips, naming the tool, where it is
missing; ``.ci/run`` installs them). The node's background C-STORE is tested with a
stand-in store function (retries, never blocking) and end to end into Orthanc.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pydicom
import pytest

import zframe
from zframe.cli import main
from zframe.errors import InputError
from zframe.geometry import load_frame
from zframe.phantom import load_scenario, render, write_phantom
from zframe.scanner.archive import (
    REGISTRATION_NAME,
    ArchiveTarget,
    RegistrationConfig,
    RegistrationPublisher,
    StoreAttempt,
    parse_store_to,
    store_registration,
)
from zframe.spatial_registration import (
    PRIVATE_CREATOR,
    PRIVATE_GROUP,
    SPATIAL_REGISTRATION_STORAGE,
    RegistrationQuality,
    frame_of_reference_uid,
    load_registration,
    registration_bytes,
    registration_dataset,
    registration_from_localization,
    series_reference,
)
from zframe.transform import RigidTransform
from netutil import free_port, wait_for

WAIT_S = 120.0  # generous: a loaded 2-core machine


def _wait_for(predicate, what: str, timeout: float = WAIT_S):
    return wait_for(predicate, what, timeout, poll_s=0.05)


def _tool(name: str, package: str) -> str:
    path = shutil.which(name) or (f"/usr/sbin/{name}" if os.access(f"/usr/sbin/{name}", os.X_OK) else None)
    if path is None:
        pytest.skip(f"{name} is not installed (Debian package {package}; .ci/run installs it)")
    return path


def _stored_matrix(ds) -> np.ndarray:
    """The FrameOfReferenceTransformationMatrix as stored, read with pydicom only."""
    m = ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0]
    assert m.FrameOfReferenceTransformationMatrixType == "RIGID"
    return np.array([float(v) for v in m.FrameOfReferenceTransformationMatrix]).reshape(4, 4)


# A pose worked out by hand: the frame turned 90 degrees about LPS z, its origin at
# LPS (10, 20, 30). Frame point (1, 0, 0) is then at LPS (10, 21, 30).
HAND_POSE = RigidTransform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [10.0, 20.0, 30.0])
HAND_FRAME_POINT = np.array([1.0, 0.0, 0.0])
HAND_LPS_POINT = np.array([10.0, 21.0, 30.0])
HAND_QUALITY = RegistrationQuality("ok", 0.25, 1.5, (0.0, 0.0, 100.0), "test", "z001", None, "multi-slice")


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """A phantom DICOM series (the paper's 7-slice protocol), loaded and localized."""
    root = tmp_path_factory.mktemp("sro")
    ph = render(load_scenario("paper"), 1)
    write_phantom(ph, root / "ph")
    volume = zframe.load(root / "ph" / "dicom")
    loc = zframe.localize(volume)
    assert loc.ok, loc.error
    return SimpleNamespace(root=root, dicom=root / "ph" / "dicom", phantom=ph, volume=volume, loc=loc,
                           files=sorted((root / "ph" / "dicom").glob("*.dcm")))


@pytest.fixture(scope="module")
def sro_file(scan):
    """``zframe localize --sro`` of the phantom series."""
    path = scan.root / "pose.dcm"
    assert main(["localize", str(scan.dicom), "--sro", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def hand_file(scan):
    """The hand-made pose as a Spatial Registration of the phantom series."""
    path = scan.root / "hand.dcm"
    ds = registration_dataset(HAND_POSE, series_reference(scan.volume), HAND_QUALITY,
                              frame_of_reference_uid(load_frame("z001")))
    path.write_bytes(registration_bytes(ds))
    return path


# ----------------------------------------------------------------------------- direction
def test_matrix_maps_scan_lps_to_frame_on_a_point_worked_out_by_hand(hand_file, scan):
    """PS3.3 C.20.2 / PS3.17 O.3: the matrix registers the referenced images (Source RCS,
    the scan's LPS) to the object's own frame of reference (the Z-frame's): M maps
    LPS (10, 21, 30) to frame (1, 0, 0), and not the other way round."""
    ds = pydicom.dcmread(hand_file)
    m = _stored_matrix(ds)
    assert np.allclose(m @ [*HAND_LPS_POINT, 1.0], [*HAND_FRAME_POINT, 1.0], atol=1e-12)
    assert not np.allclose(m @ [*HAND_FRAME_POINT, 1.0], [*HAND_LPS_POINT, 1.0], atol=1.0)
    # the frames of reference say the same: the item is the scan's, the object's the frame's
    assert ds.RegistrationSequence[0].FrameOfReferenceUID == scan.volume.meta["FrameOfReferenceUID"]
    assert ds.FrameOfReferenceUID == frame_of_reference_uid(load_frame("z001"))
    assert ds.RegistrationSequence[0].MatrixRegistrationSequence[0].FrameOfReferenceTransformationComment \
        .startswith("maps scan LPS mm to z001 frame mm")
    reg = load_registration(hand_file)
    assert np.allclose(reg.frame_to_lps.apply(HAND_FRAME_POINT), HAND_LPS_POINT, atol=1e-12)


def test_localized_object_maps_the_true_tube_positions_into_the_frame(sro_file, scan):
    """The object of a real localization: every tube end of the frame, placed in LPS by
    the phantom's *true* pose, comes back to its frame coordinates through the stored
    matrix (to the localization's error, well under 0.2 mm)."""
    m = _stored_matrix(pydicom.dcmread(sro_file))
    frame = load_frame("z001")
    pts = np.vstack([frame.starts, frame.ends])
    lps = scan.phantom.frame_to_lps.apply(pts)
    back = (m @ np.c_[lps, np.ones(len(lps))].T).T[:, :3]
    assert np.abs(back - pts).max() < 0.2


# ----------------------------------------------------------------------------- round trip
def test_round_trip_is_exact_and_carries_the_quality(sro_file, scan):
    reg = zframe.load_registration(sro_file)
    loc = scan.loc
    assert reg.exact  # the private float64 copy, checked against the DS matrix
    err = np.abs(reg.frame_to_lps.matrix - loc.pose.matrix).max()
    assert err <= 1e-12, err
    assert (reg.frame_to_lps.source, reg.frame_to_lps.target) == ("frame", "lps")
    q = reg.quality
    assert q.verdict == "ok" and q.frame_model == "z001" and q.method == "multi-slice"
    assert q.residual_rms_mm == loc.residual_rms_mm
    assert q.tre_95_mm == loc.uncertainty.tre_95_mm
    assert q.tre_target_frame_mm == tuple(float(v) for v in loc.uncertainty.target_frame_mm)
    assert q.zframe_version == zframe.__version__
    ds = pydicom.dcmread(sro_file)
    assert "ok" in ds.ContentDescription and "TRE95" in ds.ContentDescription


def test_ds_alone_round_trips_to_1e9_and_every_ds_fits_16_characters(scan, tmp_path):
    """Without zframe's private copy (an archive that strips private data, another
    reader), the 16-character DS matrix alone gives the pose back to 1e-9 for poses up to
    2 m from the patient origin (the module docstring's bound)."""
    series = series_reference(scan.volume)
    uid = frame_of_reference_uid(load_frame("z001"))
    rng = np.random.default_rng(25)

    def worst_error(n: int, distance_mm) -> float:
        worst = 0.0
        for i in range(n):
            q = rng.normal(size=4)
            rot = RigidTransform.from_quaternion(q / np.linalg.norm(q)).rotation
            t = rng.normal(size=3)
            t *= distance_mm() / np.linalg.norm(t)
            pose = RigidTransform(rot, t)
            ds = registration_dataset(pose, series, HAND_QUALITY, uid)
            ds.remove_private_tags()
            path = tmp_path / f"p{i}.dcm"
            path.write_bytes(registration_bytes(ds))
            raw = pydicom.dcmread(path)
            strings = raw.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0][0x3006, 0x00C6]
            assert all(len(str(v)) <= 16 for v in strings.value)
            reg = load_registration(path)
            assert not reg.exact and reg.quality is None
            worst = max(worst, float(np.abs(reg.frame_to_lps.matrix - pose.matrix).max()))
        return worst

    near = worst_error(60, lambda: rng.uniform(0, 2000.0))
    assert near < 1e-9, near  # guaranteed by the digits within 6 m
    far = worst_error(100, lambda: 9999.0)  # the largest slice position zframe accepts is 10 m
    assert far < 1.6e-9, far  # the worst case from the digits at 10 m
    print(f"DS-only round trip: 60 poses |t| <= 2000 mm: max element error {near:.3g}; "
          f"100 poses |t| = 9999 mm: {far:.3g}")


def test_an_archive_that_re_encodes_in_implicit_vr_loses_nothing(sro_file, tmp_path):
    """Implicit VR files carry no VRs: zframe's private elements decode through the VRs
    zframe registers with pydicom for its creator."""
    ds = pydicom.dcmread(sro_file)
    ds.file_meta.TransferSyntaxUID = pydicom.uid.ImplicitVRLittleEndian
    path = tmp_path / "implicit.dcm"
    ds.save_as(path, enforce_file_format=True)
    a, b = load_registration(sro_file), load_registration(path)
    assert b.exact and b.quality == a.quality
    assert np.array_equal(a.frame_to_lps.matrix, b.frame_to_lps.matrix)


def test_an_edited_matrix_is_refused(sro_file, tmp_path):
    ds = pydicom.dcmread(sro_file)
    m = ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0]
    values = list(m.FrameOfReferenceTransformationMatrix)
    values[3] = f"{float(values[3]) + 0.5:.6f}"  # the x translation moved by 0.5 mm
    m.FrameOfReferenceTransformationMatrix = values
    path = tmp_path / "edited.dcm"
    ds.save_as(path)
    with pytest.raises(InputError, match="disagree"):
        load_registration(path)


@pytest.mark.parametrize("change, match", [
    (lambda ds: setattr(ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0],
                        "FrameOfReferenceTransformationMatrixType", "AFFINE"), "not RIGID"),
    (lambda ds: setattr(ds, "SOPClassUID", "1.2.840.10008.5.1.4.1.1.4"), "not Spatial Registration"),
    (lambda ds: ds.RegistrationSequence.append(ds.RegistrationSequence[0]), "exactly one"),
    (lambda ds: setattr(ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0],
                        "FrameOfReferenceTransformationMatrix", ["2"] + ["0"] * 4 + ["1"] + ["0"] * 4 + ["1"]
                        + ["0"] * 4 + ["1"]), "not rigid"),
])
def test_what_load_registration_refuses(hand_file, tmp_path, change, match):
    ds = pydicom.dcmread(hand_file)
    ds.remove_private_tags()
    change(ds)
    path = tmp_path / "bad.dcm"
    ds.save_as(path)
    with pytest.raises(InputError, match=match):
        load_registration(path)
    with pytest.raises(InputError, match="not a readable DICOM"):
        load_registration(Path(__file__))


# ----------------------------------------------------------------------------- contents
def test_object_references_the_series_and_files_into_its_study(sro_file, scan):
    ds = pydicom.dcmread(sro_file)
    images = [pydicom.dcmread(f, stop_before_pixels=True) for f in scan.files]
    want = [(str(d.SOPClassUID), str(d.SOPInstanceUID)) for d in images]
    item = ds.RegistrationSequence[0]
    got = [(str(r.ReferencedSOPClassUID), str(r.ReferencedSOPInstanceUID)) for r in item.ReferencedImageSequence]
    assert sorted(got) == sorted(want) and len(got) == len(scan.files)
    series = ds.ReferencedSeriesSequence[0]
    assert series.SeriesInstanceUID == images[0].SeriesInstanceUID
    assert sorted((str(r.ReferencedSOPClassUID), str(r.ReferencedSOPInstanceUID))
                  for r in series.ReferencedInstanceSequence) == sorted(want)
    assert ds.SOPClassUID == SPATIAL_REGISTRATION_STORAGE and ds.Modality == "REG"
    assert ds.StudyInstanceUID == images[0].StudyInstanceUID and ds.PatientID == images[0].PatientID
    assert ds.SeriesInstanceUID != images[0].SeriesInstanceUID
    code = item.MatrixRegistrationSequence[0].RegistrationTypeCodeSequence[0]
    assert (code.CodeValue, code.CodingSchemeDesignator) == ("125022", "DCM")
    assert ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR)[0x01].value == "ok"
    reg = load_registration(sro_file)
    assert reg.series_uid == images[0].SeriesInstanceUID and sorted(reg.instances) == sorted(want)


def test_frame_uid_is_stable_per_geometry(tmp_path):
    z001 = load_frame("z001")
    uid = frame_of_reference_uid(z001)
    assert uid == frame_of_reference_uid(load_frame("z001"))
    assert pydicom.uid.UID(uid).is_valid and uid.startswith("2.25.")
    assert uid != frame_of_reference_uid(load_frame("z004"))
    data = z001.to_dict() if hasattr(z001, "to_dict") else None
    if data is None:
        data = json.loads((Path(zframe.__file__).parents[1] / "phantoms" / "frames" / "z001.json").read_text())
    data["name"] = "z001-renamed"
    renamed = tmp_path / "renamed.json"
    renamed.write_text(json.dumps(data))
    assert frame_of_reference_uid(load_frame(str(renamed))) == uid  # the same coordinates, the same frame
    data["tubes"][0]["start"][0] += 0.01
    data["tubes"][0]["end"][0] += 0.01
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps(data))
    assert frame_of_reference_uid(load_frame(str(moved))) != uid  # 10 um moved: another frame


def test_sro_frame_uid_is_used_and_checked(scan, tmp_path, capsys):
    path = tmp_path / "given.dcm"
    assert main(["localize", str(scan.dicom), "--sro", str(path), "--sro-frame-uid", "1.2.3.4.5"]) == 0
    assert pydicom.dcmread(path).FrameOfReferenceUID == "1.2.3.4.5"
    assert load_registration(path).frame_uid == "1.2.3.4.5"
    capsys.readouterr()
    assert main(["localize", str(scan.dicom), "--sro", str(tmp_path / "x.dcm"), "--sro-frame-uid", "1.02"]) == 2
    assert "is not a DICOM UID" in capsys.readouterr().err
    scan_for = scan.volume.meta["FrameOfReferenceUID"]
    assert main(["localize", str(scan.dicom), "--sro", str(tmp_path / "x.dcm"), "--sro-frame-uid", scan_for]) == 2
    assert "the scan's own" in capsys.readouterr().err
    assert not (tmp_path / "x.dcm").exists()


# ----------------------------------------------------------------------------- refusals
def test_nifti_input_is_refused_with_the_reason(scan, tmp_path, capsys):
    write_phantom(scan.phantom, tmp_path / "n", nifti=True)
    out = tmp_path / "n.dcm"
    assert main(["localize", str(tmp_path / "n" / "volume.nii.gz"), "--sro", str(out)]) == 2
    err = capsys.readouterr().err
    assert "NIfTI" in err and "Frame of Reference" in err
    assert not out.exists()


def test_dicom_without_frame_of_reference_is_refused(scan, tmp_path, capsys):
    folder = tmp_path / "nofor"
    folder.mkdir()
    for f in scan.files:
        ds = pydicom.dcmread(f)
        del ds.FrameOfReferenceUID
        ds.save_as(folder / f.name)
    out = tmp_path / "nofor.dcm"
    assert main(["localize", str(folder), "--sro", str(out)]) == 2
    assert "FrameOfReferenceUID (0020,0052)" in capsys.readouterr().err
    assert not out.exists()


def test_failed_pose_writes_no_object(tmp_path, capsys):
    ph = render(load_scenario("paper", missing_tubes=["P2"]), 1)  # a turn the images cannot decide
    write_phantom(ph, tmp_path / "amb")
    out = tmp_path / "amb.dcm"
    assert main(["localize", str(tmp_path / "amb" / "dicom"), "--sro", str(out)]) == 1
    assert "not written: --sro" in capsys.readouterr().out
    assert not out.exists()
    with pytest.raises(ValueError, match="accepted pose"):
        registration_dataset(HAND_POSE, series_reference(zframe.load(tmp_path / "amb" / "dicom")),
                             RegistrationQuality("failed", None, None, None, None, None, None, None), "1.2.3")


def test_existing_output_is_not_replaced_without_force(sro_file, scan, capsys):
    before = sro_file.read_bytes()
    assert main(["localize", str(scan.dicom), "--sro", str(sro_file)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert sro_file.read_bytes() == before
    assert main(["localize", str(scan.dicom), "--sro", str(scan.files[0])]) == 2  # never an input
    assert "input" in capsys.readouterr().err


# ----------------------------------------------------------------------------- validators
def test_dciodvfy_reports_no_error(sro_file, hand_file):
    exe = _tool("dciodvfy", "dicom3tools")
    for path in (sro_file, hand_file):
        run = subprocess.run([exe, str(path)], capture_output=True, text=True, timeout=120)
        lines = (run.stdout + run.stderr).splitlines()
        errors = [ln for ln in lines if ln.startswith("Error")]
        warnings = [ln for ln in lines if "Warning" in ln]
        print(f"dciodvfy {path.name}: {len(errors)} error(s), {len(warnings)} warning(s):", *warnings, sep="\n  ")
        assert "SpatialRegistration" in run.stdout + run.stderr  # it recognised the IOD
        assert not errors, "\n".join(lines)
        assert run.returncode == 0


def test_dcmdump_reads_the_matrix(hand_file):
    exe = _tool("dcmdump", "dcmtk")
    run = subprocess.run([exe, "+L", str(hand_file)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "SpatialRegistrationStorage" in run.stdout
    line = next(ln for ln in run.stdout.splitlines() if ln.strip().startswith("(3006,00c6) DS"))
    values = re.search(r"\[(.*)\]", line).group(1).split("\\")
    m = np.array([float(v) for v in values]).reshape(4, 4)
    assert np.allclose(m, _stored_matrix(pydicom.dcmread(hand_file)), atol=0)
    assert np.allclose(m @ [*HAND_LPS_POINT, 1.0], [*HAND_FRAME_POINT, 1.0], atol=1e-12)
    assert re.search(r"\(0020,0052\) UI \[2\.25\.", run.stdout)


# ----------------------------------------------------------------------------- Orthanc
class _Orthanc:
    def __init__(self, root: Path):
        exe = _tool("Orthanc", "orthanc")
        self.http_port, self.dicom_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        config = {
            "Name": "zframe-test", "StorageDirectory": str(root / "db"), "IndexDirectory": str(root / "db"),
            "HttpPort": self.http_port, "DicomPort": self.dicom_port, "DicomAet": "ORTHANC",
            "RemoteAccessAllowed": False, "AuthenticationEnabled": False, "DicomAlwaysAllowStore": True,
            "DicomCheckCalledAet": True, "Plugins": [], "SaveJobs": False, "ConcurrentJobs": 1,
            "HttpThreadsCount": 4, "DicomModalities": {}, "OrthancPeers": {},
        }
        (root / "orthanc.json").write_text(json.dumps(config))
        self.log = open(root / "orthanc.log", "wb")
        self.proc = subprocess.Popen([exe, str(root / "orthanc.json")], cwd=root, stdout=self.log,
                                     stderr=subprocess.STDOUT)
        self.root = root
        try:
            _wait_for(self._up, "Orthanc to answer on its REST port", 60)
        except AssertionError:
            self.close()
            raise AssertionError(f"Orthanc did not start:\n{(root / 'orthanc.log').read_text()[-3000:]}") from None

    def _up(self) -> bool:
        if self.proc.poll() is not None:
            raise AssertionError(f"Orthanc exited ({self.proc.returncode}):\n"
                                 f"{(self.root / 'orthanc.log').read_text()[-3000:]}")
        try:
            return json.loads(self.get("/system"))["DicomAet"] == "ORTHANC"
        except OSError:
            return False

    def get(self, path: str) -> bytes:
        with urllib.request.urlopen(self.url + path, timeout=30) as r:
            return r.read()

    def find(self, sop_uid: str) -> str | None:
        req = urllib.request.Request(self.url + "/tools/lookup", data=sop_uid.encode(), method="POST")
        with urllib.request.urlopen(req, timeout=30) as r:
            hits = [h["ID"] for h in json.loads(r.read()) if h["Type"] == "Instance"]
        return hits[0] if hits else None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()


@pytest.fixture(scope="module")
def orthanc(tmp_path_factory):
    server = _Orthanc(tmp_path_factory.mktemp("orthanc"))
    yield server
    server.close()


def _served_matrix(server: _Orthanc, sop_uid: str) -> tuple[list[str], np.ndarray]:
    """The matrix as Orthanc serves it: its /tags (strings) and its /file (parsed)."""
    oid = _wait_for(lambda: server.find(sop_uid), f"Orthanc to hold {sop_uid}", 60)
    tags = json.loads(server.get(f"/instances/{oid}/tags?simplify"))
    text = tags["RegistrationSequence"][0]["MatrixRegistrationSequence"][0]["MatrixSequence"][0][
        "FrameOfReferenceTransformationMatrix"]
    assert tags["SOPClassUID"] == SPATIAL_REGISTRATION_STORAGE
    from io import BytesIO

    served = pydicom.dcmread(BytesIO(server.get(f"/instances/{oid}/file")))
    return text.split("\\"), _stored_matrix(served)


def test_orthanc_receives_a_plain_c_store_and_serves_the_same_matrix(orthanc, hand_file):
    exe = _tool("storescu", "dcmtk")
    run = subprocess.run([exe, "-aec", "ORTHANC", "127.0.0.1", str(orthanc.dicom_port), str(hand_file)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    ds = pydicom.dcmread(hand_file)
    strings, m = _served_matrix(orthanc, str(ds.SOPInstanceUID))
    written = [str(v) for v in ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0]
               .FrameOfReferenceTransformationMatrix]
    assert strings == written  # character for character
    assert np.array_equal(m, _stored_matrix(ds))
    assert np.allclose(m @ [*HAND_LPS_POINT, 1.0], [*HAND_FRAME_POINT, 1.0], atol=1e-12)


def test_zframe_listen_store_to_puts_the_object_in_orthanc(orthanc, scan, tmp_path):
    """A real `zframe listen --store-to ORTHANC@127.0.0.1:PORT` process: a series pushed
    to it ends up in Orthanc as a Spatial Registration with the matrix of the node's
    registration.dcm, which holds the node's pose."""
    from pynetdicom import AE
    from pynetdicom.sop_class import MRImageStorage

    out, port = tmp_path / "out", free_port()
    proc = subprocess.Popen([sys.executable, "-m", "zframe.cli", "listen", "--port", str(port), "--out", str(out),
                             "--idle-s", "2", "--no-report", "--store-to", f"ORTHANC@127.0.0.1:{orthanc.dicom_port}"],
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, MPLBACKEND="Agg"))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    try:
        _wait_for(lambda: any("listening on" in ln for ln in list(lines)), "the node to listen")
        ae = AE(ae_title="SCANNER")
        ae.add_requested_context(MRImageStorage)
        assoc = ae.associate("127.0.0.1", port, ae_title="ZFRAME")
        assert assoc.is_established
        from zframe.scanner.dimse_routing import route_by_kind

        route_by_kind(assoc)  # (pynetdicom's reactor could drop a response on a loaded CPU)
        assert [int(assoc.send_c_store(f).Status) for f in scan.files] == [0] * len(scan.files)
        assoc.release()
        _wait_for(lambda: any("stored in ORTHANC@" in ln for ln in list(lines)), "the C-STORE to Orthanc")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(WAIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
    reader.join(5)
    log = "".join(lines)
    assert f"registration.dcm stored in ORTHANC@127.0.0.1:{orthanc.dicom_port} (attempt 1 of 6" in log, log
    reg_path = next(out.glob(f"*/{REGISTRATION_NAME}"))
    ds = pydicom.dcmread(reg_path)
    strings, m = _served_matrix(orthanc, str(ds.SOPInstanceUID))
    assert strings == [str(v) for v in ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0]
                       .FrameOfReferenceTransformationMatrix]
    result = json.loads((reg_path.parent / "result.json").read_text())
    pose = load_registration(reg_path).frame_to_lps.matrix
    assert np.abs(pose - np.array(result["frame_to_lps"])).max() < 1e-6
    assert np.abs(np.linalg.inv(m) - pose).max() < 1e-9  # what Orthanc serves is the pose's inverse


# ----------------------------------------------------------------------------- the node's publisher
@pytest.fixture
def node_log():
    logger = logging.getLogger("zframe.scanner")
    lines: list[str] = []

    class _H(logging.Handler):
        def emit(self, record):
            lines.append(f"{record.levelname} {record.getMessage()}")

    handler = _H(logging.DEBUG)
    old = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    yield lines
    logger.removeHandler(handler)
    logger.setLevel(old)


def _job(complete=True):
    return SimpleNamespace(complete=complete, uid="1.2.3", send=True)


def test_parse_store_to():
    assert parse_store_to("PACS@10.1.2.3:104") == ArchiveTarget("PACS", "10.1.2.3", 104)
    assert parse_store_to("ORTHANC@[::1]:4242") == ArchiveTarget("ORTHANC", "::1", 4242)
    for bad, match in (("10.1.2.3:104", "AE@HOST:PORT"), ("PACS@host", "AE@HOST:PORT"), ("PACS@h:0", "port"),
                       ("A" * 17 + "@h:104", "AE title"), ("PA\\CS@h:104", "AE title"), ("PACS@:104", "host")):
        with pytest.raises(InputError, match=match):
            parse_store_to(bad)


def test_complete_ok_series_only_and_stale_object_removed(scan, tmp_path, node_log):
    pub = RegistrationPublisher(RegistrationConfig())
    folder = tmp_path / "series"
    folder.mkdir()
    assert pub.publish(folder, _job(complete=False), scan.volume, scan.loc, "series A") == ()
    assert not (folder / REGISTRATION_NAME).exists()
    assert any("still arriving" in ln for ln in node_log)
    (path,) = pub.publish(folder, _job(), scan.volume, scan.loc, "series A")
    assert load_registration(path).frame_to_lps.is_close(scan.loc.pose, 1e-9, 1e-9)
    failed = SimpleNamespace(ok=False, pose=None)
    assert pub.publish(folder, _job(), scan.volume, failed, "series A") == ()
    assert not path.exists()  # the object of an earlier state no longer holds
    assert any("of an earlier state removed" in ln for ln in node_log)


def test_store_retries_with_a_log_line_per_attempt(scan, tmp_path, node_log):
    answers = [StoreAttempt(False, True, "no association"), StoreAttempt(False, True, "refused with status 0xA700"),
               StoreAttempt(True, False, "status 0x0000")]
    calls = []

    def store(ds, target, calling, timeout):
        calls.append((ds.SOPInstanceUID, target, calling))
        return answers[len(calls) - 1]

    cfg = RegistrationConfig(store_to=ArchiveTarget("PACS", "127.0.0.1", 104), calling_ae_title="NODE1",
                             retry_delays_s=(0.01, 0.01, 0.01))
    pub = RegistrationPublisher(cfg, store=store)
    pub.start()
    pub.publish(tmp_path, _job(), scan.volume, scan.loc, "series B")
    _wait_for(lambda: pub.stored == 1, "the third attempt to succeed", 30)
    assert pub.close(5) == [] and pub.store_errors == 0
    assert [c[2] for c in calls] == ["NODE1"] * 3
    text = "\n".join(node_log)
    assert "attempt 1 of 4: no association; retrying in 0.01 s" in text
    assert "attempt 2 of 4: refused with status 0xA700; retrying" in text
    assert "stored in PACS@127.0.0.1:104 (attempt 3 of 4" in text


def test_a_refused_object_is_not_retried_and_the_log_says_how_to_send_it(scan, tmp_path, node_log):
    calls = []

    def store(ds, target, calling, timeout):
        calls.append(1)
        return StoreAttempt(False, False, "refused with status 0xA900")

    pub = RegistrationPublisher(RegistrationConfig(store_to=ArchiveTarget("PACS", "h", 104),
                                                   retry_delays_s=(0.01,) * 5), store=store)
    pub.start()
    (path,) = pub.publish(tmp_path, _job(), scan.volume, scan.loc, "series C")
    _wait_for(lambda: pub.store_errors == 1, "the refusal", 30)
    pub.close(5)
    assert len(calls) == 1
    assert any(f"NOT stored in PACS@h:104: refused with status 0xA900; send it by hand: storescu -aec PACS h 104 "
               f"{path}" in ln for ln in node_log)


def test_the_archive_never_holds_back_the_next_series(scan, tmp_path, node_log):
    """While an archive hangs on the first object, the next series' object is written
    (publish returns) and waits its turn; at stop, what is still waiting is reported."""
    release = threading.Event()
    started = threading.Event()

    def store(ds, target, calling, timeout):
        started.set()
        release.wait(60)
        return StoreAttempt(True, False, "status 0x0000")

    pub = RegistrationPublisher(RegistrationConfig(store_to=ArchiveTarget("PACS", "h", 104)), store=store)
    pub.start()
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    pub.publish(a, _job(), scan.volume, scan.loc, "series 1")
    assert started.wait(30)
    (second,) = pub.publish(b, _job(), scan.volume, scan.loc, "series 2")  # the first store still hangs
    assert second.is_file() and not release.is_set()
    release.set()
    _wait_for(lambda: pub.stored == 2, "both stores", 30)
    pub.close(5)

    hang, started = threading.Event(), threading.Event()

    def hanging(*args):
        started.set()
        hang.wait(60)
        return StoreAttempt(False, True, "timed out")

    pub2 = RegistrationPublisher(RegistrationConfig(store_to=ArchiveTarget("PACS", "h", 104)), store=hanging)
    pub2.start()
    pub2.publish(a, _job(), scan.volume, scan.loc, "series 3")
    pub2.publish(b, _job(), scan.volume, scan.loc, "series 4")
    assert started.wait(30)
    left = pub2.close(0.2)  # series 3's first attempt hangs past the stop timeout; series 4 never starts
    assert left == [b / REGISTRATION_NAME]
    assert any("a C-STORE was still under way" in ln for ln in node_log)
    hang.set()  # the hung attempt fails at last: its retry would come after the deadline
    _wait_for(lambda: pub2.store_errors == 2, "the hung object's outcome", 30)
    assert sum(ln.startswith("ERROR") and "NOT stored in" in ln for ln in node_log) == 2
    assert not any("retrying" in ln for ln in node_log if "series 3" in ln)  # no retry promised at stop


def test_store_to_a_closed_port_is_a_retryable_failure(hand_file):
    attempt = store_registration(pydicom.dcmread(hand_file), ArchiveTarget("PACS", "127.0.0.1", free_port()),
                                 timeout_s=5)
    assert not attempt.ok and attempt.retry
