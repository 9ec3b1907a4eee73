"""``zframe.load_registration`` and ``localize --sro`` against hostile files: each gets an
InputError naming the file and the attribute (never a traceback, never a pose from a
matrix that is not one), and nothing is read without a bound (a deflate bomb, a huge
file). The scan comes from the independent renderer (``tests/independent_renderer.py``)."""

from __future__ import annotations

import copy
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import independent_renderer as ir
from zframe.errors import InputError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def registration(tmp_path_factory):
    import zframe
    from zframe.spatial_registration import registration_bytes, registration_from_localization

    d = tmp_path_factory.mktemp("sro")
    rng = np.random.default_rng(11)
    truth = ir.random_pose(rng)
    tubes = ir.frame_tubes("z001")
    images = [(ir.render_slice(s, truth, tubes, rng), s) for s in ir.slab(truth[:3, 3], (0, 0, 1), (1, 0, 0), 7)]
    ir.write_series(images, d / "dicom", seed=11)
    volume = zframe.load(d / "dicom")
    loc = zframe.localize(volume)
    assert loc.ok, loc.error
    path = d / "pose.dcm"
    path.write_bytes(registration_bytes(registration_from_localization(volume, loc)))
    return path, loc, d


def _load(path):
    import zframe

    return zframe.load_registration(path)


def _matrix_element(ds):
    return ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence[0]


def _save(ds, path) -> Path:
    ds.save_as(path, enforce_file_format=True)
    return path


def test_the_written_object_reads_back(registration):
    path, loc, _ = registration
    reg = _load(path)
    assert reg.exact and np.abs(reg.frame_to_lps.matrix - loc.pose.matrix).max() < 1e-12


def test_a_deflate_bomb_is_refused_before_it_is_inflated(registration, tmp_path):
    """A few kB on disk that inflate past 16 MiB: refused, bounded memory (before: pydicom
    inflated the whole data set: a 400 kB file took 0.9 GB)."""
    import pydicom
    from pydicom.uid import DeflatedExplicitVRLittleEndian

    from zframe.spatial_registration import MAX_REGISTRATION_BYTES

    path, _, _ = registration
    ds = pydicom.dcmread(path)
    ds.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    ds.add_new(0x00091010, "OB", b"\0" * (MAX_REGISTRATION_BYTES + (1 << 20)))
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=True)
    bomb = tmp_path / "bomb.dcm"
    bomb.write_bytes(buf.getvalue())
    assert bomb.stat().st_size < MAX_REGISTRATION_BYTES // 100
    with pytest.raises(InputError, match="bomb.dcm: its deflated data set inflates to more than"):
        _load(bomb)
    # the same object, deflated but small, still reads
    small = pydicom.dcmread(path)
    small.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    assert _load(_save(small, tmp_path / "deflated.dcm")).exact


def test_a_file_too_large_for_a_registration_is_not_read(registration, tmp_path):
    path, _, _ = registration
    big = tmp_path / "big.dcm"
    big.write_bytes(path.read_bytes())
    with open(big, "r+b") as fh:  # sparse: costs no disk
        fh.truncate(64 * 2**20)
    with pytest.raises(InputError, match="more than a Spatial Registration object holds"):
        _load(big)


def _mutations():
    def sop_class(ds):
        ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4"

    def no_sequence(ds):
        del ds.RegistrationSequence

    def empty_matrix_sequence(ds):
        import pydicom

        ds.RegistrationSequence[0].MatrixRegistrationSequence[0].MatrixSequence = pydicom.Sequence([])

    def affine_type(ds):
        _matrix_element(ds).FrameOfReferenceTransformationMatrixType = "AFFINE"

    def scaled(ds):  # 1 % scale, exact copy removed
        m = np.array([float(v) for v in _matrix_element(ds).FrameOfReferenceTransformationMatrix]).reshape(4, 4)
        m[:3, :3] *= 1.01
        _matrix_element(ds).FrameOfReferenceTransformationMatrix = [f"{v:.10g}" for v in m.ravel()]
        del ds[ds.private_block(0x0071, "ZFRAME POSE 1").get_tag(0x09)]

    def sheared(ds):
        m = np.array([float(v) for v in _matrix_element(ds).FrameOfReferenceTransformationMatrix]).reshape(4, 4)
        m[0, 1] += 0.05
        _matrix_element(ds).FrameOfReferenceTransformationMatrix = [f"{v:.10g}" for v in m.ravel()]
        del ds[ds.private_block(0x0071, "ZFRAME POSE 1").get_tag(0x09)]

    def reflection(ds):
        m = np.array([float(v) for v in _matrix_element(ds).FrameOfReferenceTransformationMatrix]).reshape(4, 4)
        m[:3, 0] *= -1
        _matrix_element(ds).FrameOfReferenceTransformationMatrix = [f"{v:.10g}" for v in m.ravel()]
        del ds[ds.private_block(0x0071, "ZFRAME POSE 1").get_tag(0x09)]

    def projective(ds):
        m = [float(v) for v in _matrix_element(ds).FrameOfReferenceTransformationMatrix]
        m[12] = 0.5
        _matrix_element(ds).FrameOfReferenceTransformationMatrix = [f"{v:.10g}" for v in m]

    def fifteen(ds):
        _matrix_element(ds).FrameOfReferenceTransformationMatrix = ["1"] * 15

    def edited_copy(ds):  # the standard matrix moved 1 mm, the exact copy left
        m = [float(v) for v in _matrix_element(ds).FrameOfReferenceTransformationMatrix]
        m[3] += 1.0
        _matrix_element(ds).FrameOfReferenceTransformationMatrix = [f"{v:.10g}" for v in m]

    def no_frame_uid(ds):
        del ds.FrameOfReferenceUID

    return [
        (sop_class, "SOPClassUID \\(0008,0016\\) is MR Image Storage"),
        (no_sequence, "RegistrationSequence \\(0070,0308\\) registers 0"),
        (empty_matrix_sequence, "MatrixSequence \\(0070,030A\\) holds 0"),
        (affine_type, "MatrixType \\(0070,030C\\) is AFFINE"),
        (scaled, "not rigid: rotation is not orthonormal"),
        (sheared, "not rigid: rotation is not orthonormal"),
        (reflection, "not rigid: .*reflection"),
        (projective, "not rigid: bottom row"),
        (fifteen, "must hold 16 finite numbers, got 15 values"),
        (edited_copy, "disagree by"),
        (no_frame_uid, "no FrameOfReferenceUID"),
    ]


@pytest.mark.parametrize("mutate, message", _mutations(), ids=[f.__name__ for f, _ in _mutations()])
def test_hostile_objects_are_refused_naming_file_and_attribute(registration, tmp_path, mutate, message):
    import pydicom

    path, _, _ = registration
    ds = copy.deepcopy(pydicom.dcmread(path))
    mutate(ds)
    bad = _save(ds, tmp_path / "bad.dcm")
    with pytest.raises(InputError, match=message) as err:
        _load(bad)
    assert str(err.value).startswith(str(bad))


def _patched(path: Path, value: bytes) -> bytes:
    """The file with the matrix's DS value bytes replaced (explicit VR little endian)."""
    raw = path.read_bytes()
    k = raw.index(b"\x06\x30\xc6\x00DS")
    n = int.from_bytes(raw[k + 6:k + 8], "little")
    value = value + b" " * (len(value) % 2)
    return raw[:k + 6] + len(value).to_bytes(2, "little") + value + raw[k + 8 + n:]


@pytest.mark.parametrize("value, message", [
    (b"\\".join([b"abc"] * 16), "is not 16 numbers"),
    (b"\\".join([b"nan"] * 16), "got 16 NaN or infinite values"),
    (b"\\".join([b"1e999"] * 16), "NaN or infinite"),
    (b"", "is not 16 numbers"),
])
def test_malformed_decimal_strings_are_refused(registration, tmp_path, value, message):
    path, _, _ = registration
    bad = tmp_path / "ds.dcm"
    bad.write_bytes(_patched(path, value))
    with pytest.raises(InputError, match=message):
        _load(bad)


def test_over_long_decimal_strings_are_read_as_the_numbers_they_hold(registration, tmp_path):
    """A DS longer than 16 characters is out of the standard but unambiguous: the same
    pose (to the digits given), or a refusal; never another pose."""
    import pydicom

    path, loc, _ = registration
    m = np.array([float(v) for v in _matrix_element(pydicom.dcmread(path)).FrameOfReferenceTransformationMatrix])
    bad = tmp_path / "long.dcm"
    bad.write_bytes(_patched(path, b"\\".join(f"{v:.22f}".encode() for v in m)))
    try:
        reg = _load(bad)
    except InputError:
        return
    assert np.abs(reg.frame_to_lps.matrix - loc.pose.matrix).max() < 1e-6


@pytest.mark.parametrize("raw", [b"", b"\0" * 132, b"\0" * 128 + b"DICM" + b"\xff" * 500])
def test_files_that_are_not_registrations_are_refused(tmp_path, raw):
    bad = tmp_path / "junk.dcm"
    bad.write_bytes(raw)
    with pytest.raises(InputError, match="junk.dcm"):
        _load(bad)


def test_truncated_objects_are_refused(registration, tmp_path):
    path, _, _ = registration
    raw = path.read_bytes()
    for cut in (200, len(raw) // 3, len(raw) // 2, len(raw) - 7):
        bad = tmp_path / f"cut{cut}.dcm"
        bad.write_bytes(raw[:cut])
        with pytest.raises(InputError, match=f"cut{cut}.dcm"):
            _load(bad)


def test_localize_sro_refuses_a_nifti_and_never_writes_over_an_input(registration, tmp_path):
    """``--sro`` needs DICOM with a Frame of Reference; its output is checked like the others."""
    import nibabel as nib

    _, _, d = registration
    env = dict(os.environ, PYTHONPATH=str(REPO))

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "zframe.cli", *map(str, args)], capture_output=True, text=True,
                              timeout=300, env=env)

    nii = tmp_path / "scan.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((8, 8, 3), np.float32), np.diag([-0.5, -0.5, 3.0, 1.0])), nii)
    r = cli("localize", nii, "--sro", tmp_path / "x.dcm")
    assert r.returncode == 2 and "Traceback" not in r.stderr and not (tmp_path / "x.dcm").exists()
    first = sorted((d / "dicom").glob("*.dcm"))[0]
    before = first.read_bytes()
    r = cli("localize", d / "dicom", "--sro", first, "--force")
    assert r.returncode == 2 and "never writes" in r.stderr and first.read_bytes() == before
